"""Where the learned presets' wrong matches sit: their error rate split by NN-ratio's on each pair.

    python scripts/error_by_pair_difficulty.py --seed 30000 --num_pairs 200 --thresholds 0.1,0.6

The training issue's precision is a mean over pairs, and a pair with no match counts 0%, so a
few pairs that no matcher gets right can hold the mean below a target however precise the rest
are. This tells those pairs from the ones a preset should do better on. The pairs (the threshold
sweep's draw by default) are binned by NN-ratio's precision on them. For each learned preset
(exit test on) cut at each threshold, and each bin, the table gives:
- the preset's mean precision on the bin's pairs;
- the bin's share of the error rate, in points of 100 - mean precision over all pairs;
- the pairs the cut leaves with no match;
- correct matches per pair, and the median of the pair's labelled matches (the training
  labels: mutual nearest keypoints within 3 px, orientations consistent), which says whether
  correct matches were there to be found, beside the median of the labels that chance alone
  makes: those of the ground truth displaced by about 47 px (the mean over four directions);
- how many labelled matches the descriptors alone point to, per pair (mean): those whose two
  points are each other's nearest descriptor, and those within each other's ten nearest,
  which says how much of the finding is left to the keypoints' geometry.
`--keep_best K` adds rows where each pair keeps at least its K best-scoring mutual matches
whatever the threshold: whether a rule that never empties a pair would close the gap.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from mambaglue_loc.eval import homography as hom
from mambaglue_loc.presets import merge
from mambaglue_loc.train.data import homography_labels

BINS = ((0.0, 0.0), (0.0, 0.5), (0.5, 0.8), (0.8, 0.95), (0.95, 1.0))  # (lo, hi]; first: == 0


CHANCE_SHIFTS = ((40, 25), (-35, 30), (30, -40), (-25, -35))  # pixels in image 1
DESCRIPTOR_RANK = 10


def labelled_matches(pairs: list, data_conf: dict) -> dict[str, np.ndarray]:
    """Per pair: how many training-label matches it has (`labelled`), how many it has by chance
    (`chance`: under the ground truth shifted by `CHANCE_SHIFTS`, mean, where every label is a
    coincidence), and how many labels the descriptors point to: mutual nearest (`nearest`), or
    within each other's `DESCRIPTOR_RANK` nearest (`near`), by cosine similarity."""
    out = {key: [] for key in ("labelled", "chance", "nearest", "near")}
    for feats0, feats1, H_gt in pairs:
        size = tuple(int(v) for v in feats0["image_size"])
        shifted = []
        for dx, dy in ((0, 0), *CHANCE_SHIFTS):
            shift = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]])
            gt0, _ = homography_labels(feats0, feats1, shift @ H_gt, size, data_conf)
            shifted.append(gt0)
        out["labelled"].append(int((shifted[0] >= 0).sum()))
        out["chance"].append(np.mean([(gt0 >= 0).sum() for gt0 in shifted[1:]]))
        rank0, rank1 = descriptor_ranks(feats0, feats1, shifted[0])
        out["nearest"].append(int(((rank0 == 0) & (rank1 == 0)).sum()))
        out["near"].append(int((np.maximum(rank0, rank1) < DESCRIPTOR_RANK).sum()))
    return {key: np.array(values) for key, values in out.items()}


def descriptor_ranks(feats0: dict, feats1: dict, gt0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each labelled match i -> gt0[i]: the rank of the partner among the other image's
    keypoints by descriptor similarity, from image 0's side and from image 1's (0: nearest)."""
    d0, d1 = (f["descriptors"].T for f in (feats0, feats1))  # N x D
    d0 = d0 / np.linalg.norm(d0, axis=1, keepdims=True).clip(min=1e-8)
    d1 = d1 / np.linalg.norm(d1, axis=1, keepdims=True).clip(min=1e-8)
    i = np.flatnonzero(gt0 >= 0)
    j = gt0[i]
    sim = d0[i] @ d1.T  # labels x N1
    true = sim[np.arange(len(i)), j][:, None]
    rank0 = (sim > true).sum(1)
    rank1 = ((d1[j] @ d0.T) > true).sum(1)
    return rank0, rank1


def keep_best(runs: list[dict], threshold: float, k: int) -> list[dict]:
    """`hom.cut_at(runs, threshold)`, with the `k` best-scoring mutual matches of each pair kept
    whatever their score."""
    out = []
    for run, cut in zip(runs, hom.cut_at(runs, threshold), strict=True):
        mutual = run["matches0"] > -1
        best = np.argsort(-np.where(mutual, run["scores0"], -np.inf))[:k]
        best = best[mutual[best]]
        matches0 = cut["matches0"].copy()
        matches0[best] = run["matches0"][best]
        out.append({**cut, "matches0": matches0})
    return out


def rows(
    label: str, counts: np.ndarray, bins: list[np.ndarray], labels: dict[str, np.ndarray]
) -> list[str]:
    prec = hom.pair_precision(counts)
    out = []
    for (lo, hi), sel in zip(((None, None), *BINS), (np.ones(len(prec), bool), *bins), strict=True):
        if not sel.any():
            continue
        name = "all" if lo is None else "0%" if hi == 0 else f"{100 * lo:g}–{100 * hi:g}%"
        out.append(
            f"| {label} | {name} | {int(sel.sum())} | {100 * prec[sel].mean():.1f} |"
            f" {100 * (1 - prec[sel]).sum() / len(prec):.1f} |"
            f" {int((counts[sel, 1] == 0).sum())} | {counts[sel, 0].mean():.1f} |"
            f" {np.median(labels['labelled'][sel]):.0f} | {np.median(labels['chance'][sel]):.0f} |"
            f" {labels['nearest'][sel].mean():.1f} | {labels['near'][sel].mean():.1f} |"
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--matchers", default="mambaglue")
    parser.add_argument("--thresholds", default="0.1,0.6")
    parser.add_argument("--keep_best", type=int, default=0)
    parser.add_argument("--output", default="runs/error_by_pair_difficulty.md")
    args = hom.parse_draw_arguments(parser)
    presets = {name: hom.matcher_conf(name) for name in args.matchers.split(",")}
    conf = hom.load_conf(hom.DEFAULT_TRAIN_CONF)
    thresholds = [float(t) for t in args.thresholds.split(",")]
    header = (
        "| matcher | NN-ratio's precision | pairs | PR@3px | error points | no match |"
        " correct | labelled matches (median) | by chance (median) |"
        f" labels that are descriptor nearest | within {DESCRIPTOR_RANK} nearest |"
    )
    lines = [f"Seed {args.seed}, {args.num_pairs} pairs per condition, 1024 keypoints.", ""]
    for condition in hom.CONDITIONS:
        data_conf, pairs, _ = hom.held_out_pairs(conf, condition, args.seed, args.num_pairs)
        labels = labelled_matches(pairs, data_conf)
        nn_runs, _ = hom.run_matcher(hom.matcher_conf("nn-ratio"), pairs, "nn-ratio")
        nn_counts = hom.match_counts(pairs, nn_runs)
        nn = hom.pair_precision(nn_counts)
        bins = [(nn == 0) if hi == 0 else (nn > lo) & (nn <= hi) for lo, hi in BINS]
        lines += [f"## {condition}", "", header, "|---|---|" + "---:|" * 9]
        lines += rows("nn-ratio", nn_counts, bins, labels)
        for name, preset in presets.items():
            conf_m = merge(preset, {"model": {"model": {"filter_threshold": -1}}})
            runs, _ = hom.run_matcher(conf_m, pairs, name)
            for t in thresholds:
                lines += rows(
                    f"{name} > {t:g}", hom.match_counts(pairs, hom.cut_at(runs, t)), bins, labels
                )
                if args.keep_best:
                    cut = keep_best(runs, t, args.keep_best)
                    lines += rows(
                        f"{name} > {t:g}, best {args.keep_best}",
                        hom.match_counts(pairs, cut),
                        bins,
                        labels,
                    )
        lines.append("")
    print(hom.write_report(lines, Path(args.output)))


if __name__ == "__main__":
    main()
