"""What a training checkpoint has learned, on the trainer's homography validation pairs.

    python scripts/diagnose_checkpoint.py --conf configs/train/mambaglue_sift.yaml \
        --weights runs/mambaglue_sift/weights.pth      # or a checkpoint.pth; "untrained"

Prints, per layer and filter threshold, the geometric precision at 3 px (symmetric error, as
the evaluation counts it) and the correct matches per pair (NN-ratio on the same pairs as the
reference), and the mean matchability of labelled matches against unmatchable points with the
AUC of its ranking (0.5: no separation): a model that has learned context separates the two
and beats its own untrained initialisation on the precision-vs-correct curve.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from mambaglue_loc.eval.homography import CORRECT_PX, reprojection_error
from mambaglue_loc.matchers.nearest_neighbor import NearestNeighbor
from mambaglue_loc.models.mambaglue import filter_matches
from mambaglue_loc.train.data import CachedPairs, cache_paths
from mambaglue_loc.train.losses import ranking_auc
from mambaglue_loc.train.trainer import build_model, load_conf, ordered_batches

THRESHOLDS = (0.05, 0.1, 0.2, 0.3)


def correct_matches(batch: dict, p: int, m0: torch.Tensor) -> tuple[float, int]:
    """Precision and number of correct matches of pair p's matches m0 (input order), with the
    evaluation's symmetric reprojection error and threshold."""
    valid = (m0 >= 0).numpy()
    k0 = batch["image0"]["keypoints"][p].numpy()[valid]
    k1 = batch["image1"]["keypoints"][p].numpy()[m0.numpy()[valid]]
    if not len(k0):
        return 0.0, 0
    error = reprojection_error(k0, k1, batch["H_1from0"][p].numpy())
    correct = int((error < CORRECT_PX).sum())
    return correct / len(k0), correct


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--conf", required=True)
    parser.add_argument(
        "--weights", required=True, help="weights.pth, checkpoint.pth or 'untrained'"
    )
    parser.add_argument("--batch_size", type=int, default=4)
    args = parser.parse_args()
    torch.set_num_threads(1)
    conf = load_conf(args.conf)
    data_conf = conf["data"]["homography"]
    pairs = CachedPairs(
        cache_paths(conf, "homography", "val"), data_conf["max_keypoints"], data_conf["val_pairs"]
    )
    torch.manual_seed(conf["seed"])
    model = build_model(conf["model"])
    if args.weights != "untrained":
        model.load_state_dict(torch.load(args.weights, weights_only=False)["model"])
    model.train()  # the training forward: every layer's assignment
    nn_ratio = NearestNeighbor({"mutual_check": True, "ratio_threshold": 0.8})
    stats, reference, matchability = {}, [], []
    with torch.no_grad():
        for batch in ordered_batches(pairs, args.batch_size):
            outputs = model(batch)
            for p in range(len(batch["H_1from0"])):
                d0, d1 = (batch[f"image{i}"]["descriptors"][p].T for i in (0, 1))
                m0 = nn_ratio({"descriptors0": d0, "descriptors1": d1})["matches0"]
                reference.append(correct_matches(batch, p, m0))
            for layer, log_assignment in enumerate(outputs["log_assignments"]):
                for th in THRESHOLDS:
                    m0 = filter_matches(log_assignment.float(), th)[0]
                    stats.setdefault((layer + 1, th), []).extend(
                        correct_matches(batch, p, m0[p]) for p in range(len(m0))
                    )
            last = outputs["log_assignments"][-1]
            sigma = 1 - last[:, :-1, -1].exp()
            gt = batch["gt_matches0"]
            matchability.append((sigma[gt >= 0], sigma[gt == -1]))
    ref = np.mean(reference, 0)
    print(f"{len(pairs)} validation pairs; nn-ratio: precision {ref[0]:.3f}, correct {ref[1]:.1f}")
    print("layer  threshold  precision  correct")
    for (layer, th), values in stats.items():
        precision, correct = np.mean(values, 0)
        print(f"{layer:5d}  {th:9.2f}  {precision:9.3f}  {correct:7.1f}")
    positive, unmatchable = (torch.cat(side) for side in zip(*matchability, strict=True))
    labels = torch.cat([torch.ones_like(positive), torch.zeros_like(unmatchable)])
    auc = ranking_auc(torch.cat([positive, unmatchable]), labels)
    print(
        f"matchability (last layer): labelled matches {positive.mean():.2f}, unmatchable "
        f"{unmatchable.mean():.2f}, AUC {auc:.3f}"
    )


if __name__ == "__main__":
    main()
