"""Hard-pair mining: a training cache of the pairs that trained weights find hardest.

    python scripts/mine_hard_pairs.py --conf CONF --weights W --pool 4000

Most of the shipped weights' night error sits on a few hard pairs (docs/model_card.md), while a
uniform draw spends most steps on pairs they already match. This builds (or reuses) the cache
of the first `--pool` pairs of CONF's data and seed under `--pool_cache_dir` (runs/cache),
scores each pair by the last-layer NLL of `--weights` (the unmatchable terms weighted as in
CONF's first stage; its term of the labelled matches alone is recorded too), and writes the
`data.homography.train_pairs` highest-scoring ones, renumbered from 0, as CONF's own train
cache (`cache_dir`), beside a copy of the pool's validation cache. CONF then trains on it with
`python -m mambaglue_loc.train`. Each file is written whole, then renamed into place.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import shutil
from pathlib import Path

import h5py
import numpy as np
import torch
from tqdm import tqdm

from mambaglue_loc.io import atomic_output, write_text_atomic
from mambaglue_loc.precision import autocast
from mambaglue_loc.train.data import CachedPairs, build_caches, cache_paths
from mambaglue_loc.train.losses import assignment_nll
from mambaglue_loc.train.trainer import build_model, load_conf, ordered_batches

KIND = "homography"


@torch.no_grad()
def pair_nll(
    model, dataset: CachedPairs, precision: str, unmatchable_weight: float
) -> dict[str, np.ndarray]:
    """Last-layer NLL of each pair of `dataset`, full depth: in all (`nll`) and its term of the
    labelled matches alone (`nll_pos`)."""
    model.train()  # the training outputs: every layer, no pruning (no dropout in the model)
    scores: dict[str, list] = {"nll": [], "nll_pos": []}
    batches = ordered_batches(dataset, 8)
    for batch in tqdm(batches, total=math.ceil(len(dataset) / 8), desc="pair NLL"):
        with autocast("cpu", precision):
            outputs = model(batch)
        nll, terms = assignment_nll(
            outputs["log_assignments"][-1].float(),
            batch["gt_matches0"],
            batch["gt_matches1"],
            unmatchable_weight,
        )
        scores["nll"].append(nll.numpy())
        scores["nll_pos"].append(terms["nll_pos"].numpy())
    return {k: np.concatenate(v) for k, v in scores.items()}


def write_subset(sources: list[Path], keys: list[tuple[int, int]], chosen, targets: list[Path]):
    """Copy the pairs `chosen` (indices into `keys`, pairs of (pair index, shard)) into the
    shard files `targets`, renumbered 0, 1, ... in that order; each shard appears whole or
    not at all."""
    with contextlib.ExitStack() as stack:  # closes the files first, then moves them in place
        partial = [stack.enter_context(atomic_output(t)) for t in targets]
        files = [stack.enter_context(h5py.File(p, "r")) for p in sources]
        outs = [stack.enter_context(h5py.File(p, "w")) for p in partial]
        for new, index in enumerate(chosen):
            key, shard = keys[index]
            files[shard].copy(files[shard][str(key)], outs[new % len(outs)], name=str(new))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--conf", required=True, help="the training conf to mine for")
    parser.add_argument("--weights", required=True, help="the weights that score the pairs")
    parser.add_argument("--pool", type=int, required=True, help="pairs scored")
    parser.add_argument("--pool_cache_dir", default="runs/cache")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--set", dest="overrides", nargs="*", default=[], help="conf overrides")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO)
    torch.set_num_threads(args.threads)

    conf = load_conf(args.conf, args.overrides)
    keep = conf["data"][KIND]["train_pairs"]
    pool_conf = load_conf(
        args.conf,
        [
            *args.overrides,
            f"cache_dir={args.pool_cache_dir}",
            f"data.{KIND}.train_pairs={args.pool}",
        ],
    )
    if Path(args.pool_cache_dir).resolve() == Path(conf["cache_dir"]).resolve():
        # the two caches share a name there: writing the kept pairs would destroy the pool
        raise ValueError(
            f"--pool_cache_dir {args.pool_cache_dir} is the conf's own cache_dir; the pool and "
            "the mined cache need folders of their own"
        )
    build_caches(pool_conf, [KIND], conf.get("cache_workers", 1))
    model = build_model(conf["model"])
    model.load_weights(args.weights)
    weight = conf["stages"][0].get("loss_options", {}).get("unmatchable_weight", 0.5)
    max_kpts = conf["data"][KIND]["max_keypoints"]

    pool = CachedPairs(cache_paths(pool_conf, KIND, "train"), max_kpts, args.pool)
    val = CachedPairs(cache_paths(pool_conf, KIND, "val"), max_kpts)
    scores = pair_nll(model, pool, conf["precision"], weight)
    val_nll = pair_nll(model, val, conf["precision"], weight)["nll"]
    nll = scores["nll"]
    chosen = np.argsort(-nll, kind="stable")[:keep]

    write_subset(pool.paths, pool.keys, chosen, cache_paths(conf, KIND, "train"))
    for source, target in zip(val.paths, cache_paths(conf, KIND, "val"), strict=True):
        with atomic_output(target) as partial:
            shutil.copyfile(source, partial)
    summary = {
        "pool": args.pool,
        "kept": keep,
        "pool_nll_mean": float(nll.mean()),
        "kept_nll_mean": float(nll[chosen].mean()),
        "kept_nll_min": float(nll[chosen].min()),
        "val_nll_mean": float(val_nll.mean()),
        "kept_pool_indices": [pool.keys[i][0] for i in chosen],
        "pool_scores": {k: v.round(4).tolist() for k, v in scores.items()},
    }
    out = write_text_atomic(Path(conf["cache_dir"]) / "mined.json", json.dumps(summary))
    logging.info(
        "Kept %d of %d pairs: NLL %.3f (pool %.3f), validation NLL %.3f; %s",
        keep,
        args.pool,
        summary["kept_nll_mean"],
        summary["pool_nll_mean"],
        summary["val_nll_mean"],
        out,
    )


if __name__ == "__main__":
    main()
