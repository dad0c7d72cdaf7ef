"""How well a homography cache's labelled matches agree with SIFT's orientations and descriptors.

    python scripts/audit_labels.py runs/cache/homography-train-<digest>-0of2.h5 [--pairs 300]

For each labelled match, the orientation of the keypoint of image 0 carried into image 1 by the
homography is compared with the orientation detected there, and the labelled partner's rank
among image 1's descriptors (by cosine) is counted. Labels whose orientations disagree pair
descriptors of differently rotated patches: this is what `max_orientation_error` filters out.
"""

from __future__ import annotations

import argparse

import h5py
import numpy as np

from mambaglue_loc.geometry import warp_points
from mambaglue_loc.train.ground_truth import angle_difference, carried_orientations

BINS = ((0, 15), (15, 30), (30, 60), (60, 181))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("cache", help="one shard file of a homography training cache")
    parser.add_argument("--pairs", type=int, default=300)
    args = parser.parse_args()
    errors, ranks, co_located = [], [], []
    with h5py.File(args.cache, "r") as f:
        for key in list(f)[: args.pairs]:
            g = f[key]
            H, m0 = g["H_1from0"][()], g["gt_matches0"][()].astype(int)
            i = np.flatnonzero(m0 >= 0)
            j = m0[i]
            k0, k1 = g["keypoints0"][()][i], g["keypoints1"][()]
            carried = carried_orientations(k0, g["oris0"][()][i], lambda p, H=H: warp_points(p, H))
            errors.append(angle_difference(carried, g["oris1"][()][j]))
            d0 = g["descriptors0"][()][i].astype(np.float32)
            similarity = d0 @ g["descriptors1"][()].astype(np.float32).T
            ranks.append((similarity > similarity[np.arange(len(i)), j][:, None]).sum(1))
            co_located.append((np.linalg.norm(k1[j][:, None] - k1[None], axis=-1) < 0.5).sum(1) > 1)
    error, rank = np.concatenate(errors), np.concatenate(ranks)
    print(
        f"{len(error)} labelled matches in {min(args.pairs, len(errors))} pairs; "
        f"partner has a co-located duplicate: {np.concatenate(co_located).mean():.1%}"
    )
    print("orientation error   share   partner is the descriptor's nearest neighbour")
    for low, high in BINS:
        sel = (error >= low) & (error < high)
        nearest = (rank[sel] == 0).mean() if sel.any() else float("nan")
        print(f"{low:>5}-{min(high, 180):<3} deg     {sel.mean():6.1%}   {nearest:6.1%}")


if __name__ == "__main__":
    main()
