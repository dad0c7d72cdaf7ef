"""The training loop: stages, deterministic batches, validation, checkpoints, resume.

`python -m mambaglue_loc.train --conf configs/train/mambaglue_sift.yaml --output runs/NAME`

A run is a list of stages (`matching` on homographies, `matching` on rendered scenes, then
`confidence` with everything else frozen). The batch at global step s is a pure function of
the seed and s, so a resumed run sees exactly the pairs an uninterrupted one would, and the
MambaGlue and LightGlue runs of the same data conf see the same pairs in the same order.
`init_weights` (a shipped name or a path) starts a run from trained weights: fine-tuning.
"""

from __future__ import annotations

import argparse
import csv
import functools
import logging
import math
import os
import time
from collections.abc import Iterator
from pathlib import Path

import torch
import yaml
from tqdm import tqdm

from ..geometry import corner_error, estimate_homography
from ..io import load_torch_file
from ..matching import features_of
from ..models.mambaglue import PRESETS, MambaGlue, filter_matches
from ..precision import autocast
from ..presets import CONFIG_DIR, merge
from .data import CachedPairs, build_caches, cache_paths, extractor_of
from .losses import LOSSES

logger = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------
def load_conf(path: str | Path, overrides: list[str] = ()) -> dict:
    """A training YAML, merged over the file named by its `base:` key, then `key.sub=value`
    overrides (values parsed as YAML; list items addressed by index)."""
    path = Path(path)
    with open(path) as f:
        conf = yaml.safe_load(f) or {}
    if "base" in conf:
        base = path.parent / conf.pop("base")
        conf = merge(load_conf(base), conf)
    for item in overrides:
        key, _, value = item.partition("=")
        *parents, last = key.split(".")
        node = conf
        for part in parents:
            node = node[int(part)] if isinstance(node, list) else node.setdefault(part, {})
        if isinstance(node, list):
            node[int(last)] = yaml.safe_load(value)
        else:
            node[last] = yaml.safe_load(value)
    return conf


def build_model(model_conf: dict) -> MambaGlue:
    """An untrained model of the conf's preset (weights are what training makes)."""
    conf = dict(model_conf)
    preset, features = conf.pop("preset"), conf.pop("features", None)
    return PRESETS[preset].untrained(features, **conf)


# ---------------------------------------------------------------------------------------------
# Batches
# ---------------------------------------------------------------------------------------------
def collate(items: list[dict]) -> dict:
    def stack(values):
        if isinstance(values[0], dict):
            return {k: stack([v[k] for v in values]) for k in values[0]}
        return torch.stack(values)

    return stack(items)


def to_device(batch, device):
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    return batch.to(device)


def ordered_batches(dataset, batch_size: int) -> Iterator[dict]:
    """The items of `dataset` in order, collated `batch_size` at a time (the last batch may be
    smaller): how validation and the diagnostics read a whole split."""
    for start in range(0, len(dataset), batch_size):
        yield collate([dataset[i] for i in range(start, min(start + batch_size, len(dataset)))])


def batch_indices(seed: int, step: int, batch_size: int, size: int) -> list[int]:
    """Indices of the batch at a stage-local step: epochs of seeded permutations."""
    start = step * batch_size
    indices = []
    for position in range(start, start + batch_size):
        epoch, offset = divmod(position, size)
        perm = torch.randperm(size, generator=torch.Generator().manual_seed(seed * 1000 + epoch))
        indices.append(int(perm[offset]))
    return indices


# ---------------------------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------------------------
def match_metrics(log_assignment: torch.Tensor, batch: dict, threshold: float) -> dict:
    """Precision and recall of the predicted matches against the ground truth, and for
    homography pairs the share whose RANSAC homography moves the corners < 3 px."""
    m0 = filter_matches(log_assignment.float(), threshold)[0]
    m0 = m0.masked_fill(~batch["image0"]["mask"], -1)
    gt0 = batch["gt_matches0"]
    predicted = m0 >= 0
    correct = predicted & (m0 == gt0)
    labelled = predicted & (gt0 > -2)
    metrics = {
        "precision": (correct.sum(1) / labelled.sum(1).clamp(min=1)).mean(),
        "recall": (correct.sum(1) / (gt0 >= 0).sum(1).clamp(min=1)).mean(),
        "num_matches": predicted.sum(1).float().mean(),
    }
    if "H_1from0" in batch:
        ok = []
        for b in range(m0.shape[0]):
            valid = predicted[b]
            k0 = batch["image0"]["keypoints"][b][valid].numpy()
            k1 = batch["image1"]["keypoints"][b][m0[b][valid]].numpy()
            H = estimate_homography(k0, k1, "opencv", 3.0)
            size = batch["image0"]["image_size"][b].tolist()
            ok.append(float(corner_error(H, batch["H_1from0"][b].numpy(), size) < 3))
        metrics["H_acc@3px"] = torch.tensor(ok).mean()
    return metrics


@torch.no_grad()
def validate(model, dataset, conf: dict, device, loss_fn) -> dict:
    model.train()  # full-depth training outputs, no pruning; no dropout in the model
    totals: dict[str, float] = {}
    batch_size = conf.get("val_batch_size", 8)
    count = 0
    for batch in ordered_batches(dataset, batch_size):
        batch = to_device(batch, device)
        with autocast(device, conf["precision"]):
            outputs = model(batch)
        _, metrics = loss_fn(outputs, batch)
        metrics.update(
            match_metrics(
                outputs["log_assignments"][-1].cpu(),
                to_device(batch, "cpu"),
                model.conf["filter_threshold"],
            )
        )
        n = batch["gt_matches0"].shape[0]
        for k, v in metrics.items():
            totals[k] = totals.get(k, 0.0) + float(v) * n
        count += n
    return {k: v / count for k, v in totals.items()}


# ---------------------------------------------------------------------------------------------
# Checkpoints and logs
# ---------------------------------------------------------------------------------------------
def save_atomic(obj, path: Path) -> None:
    """torch.save to a temporary file, then rename: a checkpoint is never half-written."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def export_weights(model: MambaGlue, path: Path) -> Path:
    """The shippable file: state dict + the architecture conf it needs."""
    conf = {k: v for k, v in model.conf.items() if k != "weights"}
    save_atomic({"model": model.state_dict(), "conf": conf}, path)
    return path


class MetricsLog:
    """`metrics.csv` in long form (step, stage, split, name, value) and a PNG of the curves."""

    def __init__(self, output: Path, resume_step: int | None):
        self.path = output / "metrics.csv"
        rows = []
        if resume_step is not None and self.path.exists():
            with open(self.path) as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= resume_step]
        self.rows = rows
        self._write_all()

    def _write_all(self):
        tmp = self.path.with_suffix(".tmp")
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, ["step", "stage", "split", "name", "value"])
            writer.writeheader()
            writer.writerows(self.rows)
        os.replace(tmp, self.path)

    def add(self, step: int, stage: str, split: str, metrics: dict) -> None:
        for name, value in metrics.items():
            self.rows.append(
                {
                    "step": step,
                    "stage": stage,
                    "split": split,
                    "name": name,
                    "value": f"{float(value):.6g}",
                }
            )
        self._write_all()

    def plot(self, path: Path) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        names = sorted({r["name"] for r in self.rows})
        cols = 3
        rows_count = math.ceil(len(names) / cols)
        fig, axes = plt.subplots(rows_count, cols, figsize=(12, 3 * rows_count), squeeze=False)
        for ax, name in zip(axes.flat, names, strict=False):
            for split in ("train", "val"):
                rows = [r for r in self.rows if r["name"] == name and r["split"] == split]
                if rows:
                    ax.plot(
                        [int(r["step"]) for r in rows],
                        [float(r["value"]) for r in rows],
                        label=split,
                        marker="." if split == "val" else None,
                    )
            ax.set_title(name)
            ax.legend()
        for ax in list(axes.flat)[len(names) :]:
            ax.axis("off")
        fig.tight_layout()
        fig.savefig(path, dpi=80)
        plt.close(fig)


# ---------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------
def stage_data_conf(conf: dict, stage: dict) -> dict:
    """`conf` with the stage's `data_options` merged into its data set's conf: a stage may label
    its pairs differently (say `negative_threshold`) and then trains on a cache of its own, since
    a cache is named by its data conf."""
    return merge(conf, {"data": {stage["data"]: stage.get("data_options", {})}})


def learning_rate(stage: dict, local_step: int) -> float:
    """Linear warm-up, then cosine decay to a tenth over the stage."""
    if local_step < stage.get("warmup", 0):
        return stage["lr"] * (local_step + 1) / stage["warmup"]
    progress = local_step / max(stage["steps"], 1)
    return stage["lr"] * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * progress)))


def stage_parameters(model: MambaGlue, stage: dict) -> list[torch.nn.Parameter]:
    """Stage `confidence` trains only the confidence heads; the rest trains everything else."""
    confidence = stage["loss"] == "confidence"
    params = []
    for name, param in model.named_parameters():
        trainable = name.startswith("confidence.") == confidence
        param.requires_grad_(trainable)
        if trainable:
            params.append(param)
    return params


def check_features(conf: dict) -> None:
    """Refuse stages whose pairs carry other features than the model's (`model.features`
    against each stage's `data.<set>.extractor`): all are 128-d, so it would train, on the
    wrong descriptors."""
    wanted = conf["model"].get("features", "sift")
    for stage in conf["stages"]:
        extractor = extractor_of(stage_data_conf(conf, stage)["data"][stage["data"]])
        features = features_of(extractor)
        if features != wanted:
            raise ValueError(
                f"Stage {stage['name']} trains on {extractor} pairs ({features} features), the "
                f"model is for {wanted}: set data.{stage['data']}.extractor"
            )


def build_teacher(conf: dict, device) -> MambaGlue | None:
    """The frozen teacher of the distillation term (`teacher`: weights of a LightGlue preset,
    e.g. `released:aliked_lightglue`; a stage's `loss_options.distill_weight` weighs it), in
    train mode for its per-layer outputs (LightGlue has no dropout or batch norm)."""
    if not conf.get("teacher"):
        return None
    features = conf["model"].get("features")
    teacher = PRESETS["lightglue"](features=features, weights=conf["teacher"]).to(device)
    return teacher.requires_grad_(False).train()


def load_init_weights(model: MambaGlue, weights: str | Path, skip: tuple[str, ...] = ()) -> None:
    """Start from trained weights; parameters whose names start with a prefix of `skip` keep
    their initialisation (`init_skip: [confidence.]` gives a preset new confidence heads on
    frozen matching weights). Everything else must fit the model exactly, but for a MambaGlue
    started from a LightGlue's weights (`released:aliked_lightglue`): `start_from_lightglue`."""
    checkpoint = MambaGlue._read_weights(weights)
    if checkpoint.get("conf", {}).get("mixer") == "attention" != model.conf["mixer"]:
        model.start_from_lightglue(checkpoint["model"])  # MambaGlue from a LightGlue
        return
    if not skip:
        model._load_checkpoint(checkpoint)
        return
    state = {k: v for k, v in checkpoint["model"].items() if not k.startswith(skip)}
    try:
        missing, unexpected = model.load_state_dict(state, strict=False)
    except RuntimeError as error:
        raise ValueError(f"Weights {checkpoint['path']} do not fit the model: {error}") from None
    missing = [k for k in missing if not k.startswith(skip)]
    if missing or unexpected:
        raise ValueError(
            f"Weights {checkpoint['path']} do not fit the model outside {list(skip)}: "
            f"missing {missing}, unexpected {unexpected}"
        )


def train(
    conf: dict,
    output: Path,
    resume: bool = False,
    device: str | None = None,
    stop_after: int | None = None,
    max_minutes: float | None = None,
    trust_checkpoint: bool = False,
) -> Path | None:
    """Run (or resume) the training described by `conf` into `output`; returns the weights,
    or None when it stopped early (at global step `stop_after` or after `max_minutes`) with a
    checkpoint that `resume=True` continues from. The checkpoint loads with
    `weights_only=True` (no code in it runs) unless `trust_checkpoint`."""
    deadline = None if max_minutes is None else time.monotonic() + 60 * max_minutes
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    checkpoint_path = output / "checkpoint.pth"
    torch.manual_seed(conf["seed"])
    model = build_model(conf["model"]).to(device)
    step, optimizer_state = 0, None
    if resume and checkpoint_path.exists():
        checkpoint = load_torch_file(
            checkpoint_path, "training checkpoint", map_location=device, trusted=trust_checkpoint
        )
        model.load_state_dict(checkpoint["model"])
        step, optimizer_state = checkpoint["step"], checkpoint["optimizer"]
        logger.info("Resuming %s at step %d", output, step)
    elif resume:
        logger.info("No checkpoint in %s: starting from scratch", output)
    total = sum(s["steps"] for s in conf["stages"])
    if stop_after is not None and not step < stop_after <= total:
        # past it the run would never stop there and would silently train to the end
        raise ValueError(
            f"Cannot stop at step {stop_after}: the run in {output} is at step {step} and its "
            f"stages end at step {total}"
        )
    if step == 0 and conf.get("init_weights"):  # fine-tuning: trained weights, not the init
        load_init_weights(model, conf["init_weights"], tuple(conf.get("init_skip", ())))
        logger.info("Starting from the weights %s", conf["init_weights"])
    check_features(conf)
    teacher = build_teacher(conf, device)
    output.mkdir(parents=True, exist_ok=True)  # only now: a refused run leaves nothing behind
    with open(output / "conf.yaml", "w") as f:
        yaml.safe_dump(conf, f, sort_keys=False)
    log = MetricsLog(output, step if resume else None)
    max_kpts = max(
        stage_data_conf(conf, s)["data"][s["data"]]["max_keypoints"] for s in conf["stages"]
    )
    datasets: dict[Path, dict[str, CachedPairs]] = {}

    def pairs(stage: dict, split: str) -> CachedPairs:
        """A stage's cache, built when first needed (a finished one is only read)."""
        kind, data_conf = stage["data"], stage_data_conf(conf, stage)
        key = cache_paths(data_conf, kind, "train")[0]
        if key not in datasets:
            build_caches(data_conf, [kind], conf.get("cache_workers", 1))
            datasets[key] = {
                s: CachedPairs(
                    cache_paths(data_conf, kind, s),
                    max_kpts,
                    data_conf["data"][kind][f"{s}_pairs"],
                )
                for s in ("train", "val")
            }
        return datasets[key][split]

    progress = tqdm(total=total, initial=step, desc=output.name, smoothing=0.05)
    stage_start = 0
    for stage in conf["stages"]:
        stage_end = stage_start + stage["steps"]
        if step >= stage_end:
            stage_start = stage_end
            continue
        params = stage_parameters(model, stage)
        optimizer = torch.optim.AdamW(params, lr=stage["lr"], weight_decay=0.0)
        if optimizer_state is not None and optimizer_state.get("stage") == stage["name"]:
            optimizer.load_state_dict(optimizer_state["state"])
        optimizer_state = None
        loss_fn = functools.partial(LOSSES[stage["loss"]], **stage.get("loss_options", {}))
        dataset = pairs(stage, "train")
        size = stage.get("train_pairs", len(dataset))  # a stage may use only the first pairs
        if size > len(dataset):
            raise ValueError(
                f"Stage {stage['name']} asks for {size} training pairs; the {stage['data']} "
                f"cache holds {len(dataset)} (data.{stage['data']}.train_pairs, or the "
                "stage's data_options)"
            )
        model.train()
        while step < stage_end:
            local = step - stage_start
            for group in optimizer.param_groups:
                group["lr"] = learning_rate(stage, local)
            indices = batch_indices(conf["seed"], local, stage["batch_size"], size)
            batch = to_device(collate([dataset[i] for i in indices]), device)
            started = time.perf_counter()
            if teacher is not None and stage.get("loss_options", {}).get("distill_weight"):
                with torch.no_grad():
                    batch["teacher_log_assignment"] = teacher(batch)["log_assignments"][-1]
            with autocast(device, conf["precision"]):
                outputs = model(batch)
                loss, metrics = loss_fn(outputs, batch)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            optimizer.step()
            step += 1
            progress.update(1)
            progress.set_postfix(stage=stage["name"], loss=f"{float(loss.detach()):.3f}")
            if step % conf.get("log_every", 10) == 0:
                metrics["lr"] = optimizer.param_groups[0]["lr"]
                metrics["seconds_per_step"] = time.perf_counter() - started
                log.add(step, stage["name"], "train", metrics)
            if step % conf["validate_every"] == 0 or step == stage_end:
                model.eval()
                val = validate(model, pairs(stage, "val"), conf, device, loss_fn)
                model.train()
                log.add(step, stage["name"], "val", val)
                logger.info(
                    "step %d %s val: %s",
                    step,
                    stage["name"],
                    ", ".join(f"{k}={v:.4g}" for k, v in val.items()),
                )
                log.plot(output / "curves.png")
            interrupt = step == stop_after or (deadline is not None and time.monotonic() > deadline)
            if step % conf["checkpoint_every"] == 0 or step == stage_end or interrupt:
                save_atomic(
                    {
                        "model": model.state_dict(),
                        "step": step,
                        "conf": conf,
                        "optimizer": {"stage": stage["name"], "state": optimizer.state_dict()},
                    },
                    checkpoint_path,
                )
            if interrupt:
                progress.close()
                logger.info("Stopped at step %d; continue with --resume", step)
                return None
        stage_start = stage_end
    progress.close()
    log.plot(output / "curves.png")
    return export_weights(model, output / "weights.pth")


def main(argv: list[str] | None = None) -> Path | None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--conf",
        required=True,
        help=f"training YAML, e.g. {CONFIG_DIR / 'train' / 'mambaglue_sift.yaml'}",
    )
    parser.add_argument("--output", required=True, type=Path)
    parser.add_argument("--resume", action="store_true", help="continue from the checkpoint")
    parser.add_argument("--device", default=None, help="cpu | cuda (default: cuda if present)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument(
        "--max_minutes",
        type=float,
        default=None,
        help="stop (with a checkpoint) after this wall time; --resume goes on",
    )
    parser.add_argument(
        "--stop_at",
        type=int,
        default=None,
        help="stop (with a checkpoint) at this global step, e.g. where a branch starts; "
        "--resume goes on",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        nargs="*",
        default=[],
        help="conf overrides, e.g. stages.0.steps=20",
    )
    parser.add_argument(
        "--trust_checkpoint",
        action="store_true",
        help="resume from a checkpoint holding Python objects besides tensors (runs its code)",
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    conf = load_conf(args.conf, args.overrides)
    return train(
        conf,
        args.output,
        args.resume,
        args.device,
        stop_after=args.stop_at,
        max_minutes=args.max_minutes,
        trust_checkpoint=args.trust_checkpoint,
    )
