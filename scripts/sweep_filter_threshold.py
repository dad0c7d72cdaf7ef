"""Precision, correct matches and AUC of the learned presets at several filter thresholds.

    python scripts/sweep_filter_threshold.py --seed 30000 --num_pairs 200 --output runs/sweep.md

How the presets' `filter_threshold` was chosen: on a draw of validation homography pairs other
than the evaluation's (`--seed`; the evaluation uses the training seed + 20000), each learned
preset runs once per pair and variant (exit test, full depth) with no threshold, and the
mutual matches are then cut at each threshold — `filter_matches` keeps a mutual match exactly
when its score exceeds the threshold, and neither the exit test nor pruning reads it, so this
equals one evaluation per threshold. NN-ratio on the same pairs is the reference row.

Below each condition's table, the training issue's comparison: each variant's precision at
NN-ratio's number of correct matches (interpolated between the two neighbouring cuts of a
0.02 grid), beside the target of half NN-ratio's wrong matches.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mambaglue_loc.eval import homography as hom
from mambaglue_loc.presets import merge

THRESHOLDS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)


def summary_at(pairs: list, runs: list[dict], threshold: float | None) -> dict:
    """The evaluation's summary of `runs` with the matches at or below `threshold` dropped."""
    if threshold is not None:
        runs = hom.cut_at(runs, threshold)
    return hom.summarize(hom.pair_records(pairs, runs, "pycolmap", 2.0))


def row(label: str, threshold: str, s: dict) -> str:
    layers = "–" if s["layers"] is None else f"{s['layers']:.2f}"
    return (
        f"| {label} | {threshold} | {s['precision']:.1f} | {s['correct']:.1f} | "
        f"{s['matches']:.1f} | {s['robust_auc@5px']:.1f} | {layers} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--matchers", default="lightglue,mambaglue")
    parser.add_argument("--output", default="runs/sweep_filter_threshold.md")
    args = hom.parse_draw_arguments(parser)
    unthresholded = {"model": {"model": {"filter_threshold": -1}}}
    variants = [
        (label, merge(variant_conf, unthresholded))
        for label, variant_conf in hom.matcher_variants(args.matchers.split(","))
    ]
    conf = hom.load_conf(hom.DEFAULT_TRAIN_CONF)
    lines = [f"Seed {args.seed}, {args.num_pairs} pairs per condition, 1024 keypoints.", ""]
    header = "| matcher | threshold | PR@3px | correct | matches | AUC@5px | layers |"
    for condition in hom.CONDITIONS:
        _, pairs, _ = hom.held_out_pairs(conf, condition, args.seed, args.num_pairs)
        lines += [f"## {condition}", "", header, "|---|---:|---:|---:|---:|---:|---:|"]
        nn_runs, _ = hom.run_matcher(hom.matcher_conf("nn-ratio"), pairs, "nn-ratio")
        nn = summary_at(pairs, nn_runs, None)
        lines.append(row("nn-ratio", "–", nn))
        target = 100 - (100 - nn["precision"]) / 2
        at_nn = [
            "",
            f"At NN-ratio's {nn['correct']:.1f} correct matches (target: {target:.1f}% precise):",
            "",
            "| matcher | PR@3px | threshold |",
            "|---|---:|---:|",
        ]
        for label, variant_conf in variants:
            runs, _ = hom.run_matcher(variant_conf, pairs, label)
            for t in THRESHOLDS:
                lines.append(row(label, f"{t:g}", summary_at(pairs, runs, t)))
            at = hom.precision_at_count(pairs, runs, nn["correct"])
            at_nn.append(
                f"| {label} | {at[0]:.1f} | {at[1]:.2f} |" if at else f"| {label} | – | – |"
            )
        lines += [*at_nn, ""]
    print(hom.write_report(lines, Path(args.output)))


if __name__ == "__main__":
    main()
