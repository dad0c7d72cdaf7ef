"""The paper's Tables I-III and its ablation figures, on our data and weights, with one command.

    python -m mambaglue_loc.benchmark.paper [--quick] [--sections homography,pose,...]

Sections (each cached as JSON under `--work`, so a killed run resumes by section, and the
Aachen runs by scene and matcher):
- `homography` (Table I): `eval.homography.evaluate` on its held-out pairs, day and night.
- `pose` (Table II): `eval.pose` on pairs rendered from synthetic scenes, binned by overlap.
- `localization` (Table III): `pipelines.aachen` on several synthetic scenes per matcher, with
  20 retrieved images per query (the README's), so that the matchers, not retrieval, decide.

Each row is an entry (extractor, matcher): SIFT with NN-mutual, NN-ratio and our trained
LightGlue and MambaGlue presets, and LightGlue's RELEASED weights on the features they were
trained for (ALIKED, DISK; labelled "(released)"); each matcher gets its own extractor's
features.
- `ablation` (the figures on the exit threshold alpha and on the layers): one full-depth pass
  per pair and model records every layer's assignment and confidences; the exit test at any
  alpha (without point pruning) and a stop after layer k are then read off that pass.
The full run writes docs/benchmarks.md, docs/benchmarks.json and docs/images/*.png; `--quick`
(the CI size: tiny sizes, textured photos drawn here, a tiny scene) writes under `--work` only.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import logging
import platform
import shlex
import shutil
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from .. import io, matching
from ..eval import homography as ev
from ..eval import pose
from ..matchers import get_matcher
from ..models.mambaglue import filter_matches
from ..presets import merge
from ..train.trainer import load_conf

logger = logging.getLogger(__name__)

RELEASED = " (released)"  # LightGlue's released weights (cvg/LightGlue), not trained here
ENTRIES = (  # (extractor preset, matcher preset, row label)
    ("sift", "nn-mutual", "nn-mutual"),
    ("sift", "nn-ratio", "nn-ratio"),
    ("sift", "lightglue", "lightglue"),
    ("sift", "mambaglue", "mambaglue"),
    ("aliked", "aliked+lightglue", "aliked+lightglue" + RELEASED),
    ("disk", "disk+lightglue", "disk+lightglue" + RELEASED),
)
QUICK_ENTRIES = ENTRIES[:5]  # CI: DISK left out for time (tests/test_learned_features.py has it)
ALPHAS = (0.8, 0.85, 0.9, 0.95, 0.98, 1.0)
SECTIONS = ("homography", "pose", "localization", "ablation")
DEEP_LABEL = "lightglue (deep regressor)"
SIZES = {  # sized for 2 shared CPU cores; the full run's sizes are stated in docs/benchmarks.md
    "full": {
        "homography_pairs": 20,
        "max_keypoints": 1024,
        "ransac_seeds": 4,
        "pose": "default",
        "aachen_seeds": [1, 2],
        # smaller than the default scene (40 db, 15 + 15 queries, 20 pairs each): minutes each;
        # 20 retrieved images per query (the README's), so that retrieval does not decide
        "aachen": {
            "scene": {"conf": "default", "num_db": 24, "num_day": 8, "num_night": 8},
            "num_covis": 5,
            "num_loc": 20,
        },
        "entries": [list(e) for e in ENTRIES],
    },
    "quick": {
        "homography_pairs": 2,
        "max_keypoints": 128,
        "ransac_seeds": 2,
        "pose": "quick",
        "aachen_seeds": [0],
        # the tiny scene of tests/test_pipeline.py: enough keypoints to triangulate and localize
        "aachen": {
            "scene": {"conf": "tiny", "width": 320, "height": 240, "focal": 275.0, "num_db": 10},
            "num_covis": 5,
            "num_loc": 3,
        },
        "entries": [list(e) for e in QUICK_ENTRIES],
    },
}


SECTION_SIZES = {  # the sizes each section depends on: its cache is reused while they hold
    "homography": ("homography_pairs", "max_keypoints", "ransac_seeds", "entries"),
    "pose": ("pose", "entries"),
    "localization": ("aachen_seeds", "aachen", "entries"),
    "ablation": ("homography_pairs", "max_keypoints", "ransac_seeds"),
}


def deep_regressor_conf() -> dict:
    """The LightGlue preset with the deep confidence heads of `lightglue_deep_sift` (its matching
    weights are lightglue_sift's, frozen: configs/train/ablation_lightglue_deep_sift.yaml)."""
    return merge(
        ev.matcher_conf("lightglue"),
        {"model": {"weights": "lightglue_deep_sift", "model": {"confidence_head": "deep"}}},
    )


# ---------------------------------------------------------------------------------------------
# The ablation pass: every layer at once
# ---------------------------------------------------------------------------------------------
class AllLayers(torch.nn.Module):
    """Runs a model at full depth in its training mode (every layer's log assignment and
    confidence logits, no pruning) and keeps, per layer, the matches the model would return
    had it stopped there and the share of confident points its exit test reads. Answers as
    the full-depth model would, so it stands in for the model inside `LearnedMatcher`."""

    def __init__(self, net: torch.nn.Module):
        super().__init__()
        self.net, self.record = net, None

    def forward(self, images: dict) -> dict:
        self.net.train()
        try:
            out = self.net(images)
        finally:
            self.net.eval()
        threshold = self.net.conf["filter_threshold"]
        layers = [filter_matches(la.float(), threshold) for la in out["log_assignments"]]
        ratios = []
        for i, (logits0, logits1) in enumerate(
            zip(out["confidence_logits0"], out["confidence_logits1"], strict=True)
        ):
            lam = self.net.confidence_thresholds[i]
            confident = torch.cat([torch.sigmoid(logits0) > lam, torch.sigmoid(logits1) > lam], 1)
            ratios.append(float(confident.float().mean()))
        self.record = {
            "matches0": [m0[0].cpu().numpy() for m0, _, _, _ in layers],
            "scores0": [s0[0].float().cpu().numpy() for _, _, s0, _ in layers],
            "ratios": ratios,
        }
        m0, _, s0, _ = layers[-1]
        return {"matches0": m0, "matching_scores0": s0, "stop": len(layers)}


def layer_runs(conf: dict, pairs: list, desc: str) -> list[dict]:
    """Per pair: each layer's matches0 / scores0 and each exit test's share of confident points,
    from one full-depth pass of the learned matcher `conf` (called as `match_features` does)."""
    model_conf = dict(conf["model"])
    matcher = get_matcher(model_conf.pop("name"))(model_conf).eval()
    recorder = AllLayers(matcher.net)
    matcher._run = recorder  # the adapter calls the model through `_run`
    runs = []
    for i, (feats0, feats1, _) in enumerate(tqdm(pairs, desc=desc, unit="pair")):
        names = (f"pair{i}/0", f"pair{i}/1")
        matching._match_pair(matcher, feats0, feats1, *names, matcher.descriptor_dim, "cpu")
        runs.append(recorder.record)
    return runs


def exit_layer(ratios: list[float], alpha: float) -> int:
    """Layers run by the exit test at `alpha`: the first layer whose share of confident points
    exceeds alpha, else all (the last layer has no test)."""
    for i, ratio in enumerate(ratios):
        if ratio > alpha:
            return i + 1
    return len(ratios) + 1


def ablation_curves(
    pairs: list, runs: list[dict], ransac_seeds: int, ransac_th: float = 2.0
) -> dict:
    """`ev.summarize` of the model stopped after each layer k (no exit test) and of the exit
    test at each alpha of ALPHAS; each pair's metrics are computed once per layer."""
    n_layers = len(runs[0]["matches0"])
    by_layer = []  # by_layer[k - 1][pair]: the records of the stop after layer k
    for k in range(n_layers):
        stopped = [
            {
                "matches0": r["matches0"][k],
                "scores0": r["scores0"][k],
                "seconds": 0.0,
                "stop": k + 1,
            }
            for r in runs
        ]
        by_layer.append(ev.pair_records(pairs, stopped, "pycolmap", ransac_th, ransac_seeds))

    def summary(records):
        return {k: v for k, v in ev.summarize(records).items() if k != "ms_per_pair"}

    alphas = {}
    for alpha in ALPHAS:
        stops = [exit_layer(r["ratios"], alpha) for r in runs]
        alphas[f"{alpha:g}"] = summary([by_layer[s - 1][i] for i, s in enumerate(stops)])
    return {
        "n_layers": n_layers,
        "layers": {str(k + 1): summary(records) for k, records in enumerate(by_layer)},
        "alpha": alphas,
    }


# ---------------------------------------------------------------------------------------------
# Sections
# ---------------------------------------------------------------------------------------------
def quick_photos(folder: Path, count: int = 3) -> list[str]:
    """Textured stand-ins for the validation photos (CI has no wallpaper packages): colour
    cells under random discs and boxes, named into the validation split of `discover_photos`
    (20%), so that `eval.homography` runs on them."""
    folder.mkdir(parents=True, exist_ok=True)
    names = (f"photo_{k:03d}.png" for k in range(1000))
    val = [n for n in names if int(hashlib.md5(n.encode()).hexdigest(), 16) % 100 < 20]
    for seed, name in enumerate(val[:count]):
        rng = np.random.default_rng(seed)
        h, w = 600, 800
        cells = rng.integers(0, 256, (h // 40, w // 40, 3), dtype=np.uint8)
        image = cv2.resize(cells, (w, h), interpolation=cv2.INTER_CUBIC)
        for _ in range(400):
            colour = tuple(int(v) for v in rng.integers(0, 256, 3))
            x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
            if rng.random() < 0.5:
                cv2.circle(image, (x, y), int(rng.integers(3, 20)), colour, -1)
            else:
                size = rng.integers(4, 40, 2)
                cv2.rectangle(image, (x, y), (x + int(size[0]), y + int(size[1])), colour, -1)
        cv2.imwrite(str(folder / name), image)
    return [str(folder)]


def by_extractor(entries: list) -> dict[str, list[tuple[str, str]]]:
    """The (matcher, label) pairs of the entries, grouped by extractor in the entries' order."""
    groups: dict[str, list[tuple[str, str]]] = {}
    for extractor, matcher, label in entries:
        groups.setdefault(extractor, []).append((matcher, label))
    return groups


def variant_label(label: str, matcher: str, variant: str) -> str:
    """The row label of `ev.matcher_variants`' `variant` of `matcher` for the entry `label`:
    'mambaglue (full depth)', 'aliked+lightglue (released, full depth)'."""
    suffix = variant[len(matcher) :].strip()
    if not suffix:
        return label
    if label.endswith(")") and suffix.startswith("("):
        return f"{label[:-1]}, {suffix[1:]}"
    return f"{label} {suffix}"


def relabel(rows: dict, matchers: list[tuple[str, str]], extractor: str) -> dict:
    """`rows` keyed by variant of preset name, keyed by row label instead, each with its
    `extractor`."""
    out = {}
    for variant, row in rows.items():
        matcher, label = max(
            ((m, lab) for m, lab in matchers if variant.startswith(m)), key=lambda x: len(x[0])
        )
        out[variant_label(label, matcher, variant)] = {**row, "extractor": extractor}
    return out


def homography_section(size: dict, work: Path, photo_dirs: list[str] | None) -> dict:
    """Table I: eval.homography's tables per extractor for its entries' matchers (exit test and
    full depth), merged; every extractor draws from the same photos with the same seed."""
    merged: dict = {}
    for extractor, matchers in by_extractor(size["entries"]).items():
        output = ev.evaluate(
            [m for m, _ in matchers],
            work / f"homography-{extractor}.md",
            num_pairs=size["homography_pairs"],
            max_keypoints=size["max_keypoints"],
            photo_dirs=photo_dirs,
            cache_dir=work.parent / "cache",
            ransac_seeds=size["ransac_seeds"],
            extractor=extractor,
        )
        report = json.loads(output.with_suffix(".json").read_text())
        if not merged:
            merged = {**report, "results": {}, "exit_test": {}, "extractors": []}
        merged["extractors"].append(extractor)
        for key in ("results", "exit_test"):
            for condition, rows in report[key].items():
                merged[key].setdefault(condition, {}).update(relabel(rows, matchers, extractor))
    return merged


def pose_section(size: dict, work: Path) -> dict:
    """Table II: eval.pose per extractor for its entries' matchers, learned ones also at full
    depth; the rendered images are the same for every extractor."""
    conf = pose.confs[size["pose"]]
    out: dict = {"conf": conf, "results": {}}
    for extractor, matchers in by_extractor(size["entries"]).items():
        conf_x = {**conf, "extractor": extractor}
        pairs = pose.pose_pairs(conf_x, work.parent / "cache")
        variants = [
            (variant_label(label, matcher, variant), c)
            for matcher, label in matchers
            for variant, c in ev.matcher_variants([matcher], extractor=extractor)
        ]
        for condition, rows in pose.evaluate_matchers(variants, pairs, conf_x).items():
            rows = {label: {**row, "extractor": extractor} for label, row in rows.items()}
            out["results"].setdefault(condition, {}).update(rows)
        out.setdefault("num_pairs", len(pairs))
        out.setdefault(
            "pairs_per_bin", [sum(p["bin"] == b for p in pairs) for b in range(len(conf["bins"]))]
        )
        out.setdefault("overlap", [p["overlap"] for p in pairs])
    return out


def localization_section(size: dict, work: Path) -> dict:
    """Table III: the Aachen flow per scene seed and entry (each run cached by itself)."""
    from pipelines import aachen

    from ..synthetic import confs as scene_confs
    from ..synthetic import generate_scene

    options = size["aachen"]
    runs: dict[str, dict] = {}
    pair_options = "-".join(f"{k}{options[k]}" for k in ("num_covis", "num_loc") if k in options)
    for seed in size["aachen_seeds"]:
        outputs = work / f"aachen-seed{seed}" / (pair_options or "defaults")
        dataset = None
        if "scene" in options:  # one scene per seed, whatever the pair options
            scene = dict(options["scene"])
            scene = {**scene_confs[scene.pop("conf")], **scene}
            dataset = generate_scene(work / f"aachen-seed{seed}" / "dataset", seed=seed, **scene)
        for extractor, matcher, label in size["entries"]:
            tag = f"{extractor}+{matcher}"
            done = outputs / f"paper-{tag}.json"
            if done.exists():
                runs[f"{seed}/{label}"] = json.loads(done.read_text())
                continue
            for stale in outputs.glob(f"matches-*_{tag}.h5"):
                stale.unlink()  # a killed run's matches would make the timing partial
            out = aachen.run(
                matcher,
                dataset,
                outputs,
                extractor=extractor,
                num_covis=options.get("num_covis"),
                num_loc=options.get("num_loc"),
                conf={"synthetic": {"seed": seed}},
            )
            num_pairs = sum(
                len(io.parse_pairs(p))
                for p in (out["db_pairs"], *outputs.glob(f"pairs-query-vlad*-{extractor}.txt"))
            )
            seconds = out["timings"]["database matching"] + out["timings"]["query matching"]
            result = {
                "extractor": extractor,
                "matcher": matcher,
                "recall": out["recall"],
                "matching_pairs": num_pairs,
                "matching_seconds": seconds,
                "pairs_per_second": num_pairs / seconds,
                "total_seconds": out["timings"]["total"],
            }
            io.write_text_atomic(done, json.dumps(result, indent=2) + "\n")
            runs[f"{seed}/{label}"] = result
    entries = [list(e) for e in size["entries"]]
    return {"seeds": size["aachen_seeds"], "options": options, "entries": entries, "runs": runs}


def ablation_section(size: dict, work: Path, photo_dirs: list[str] | None) -> dict:
    """The alpha and per-layer curves of MambaGlue, LightGlue and LightGlue with the deep
    regressor, on Table I's held-out pairs; each model and condition cached by itself."""
    conf = load_conf(ev.DEFAULT_TRAIN_CONF)
    seed = conf["seed"] + ev.SEED_OFFSET
    models = {
        "mambaglue": ev.matcher_conf("mambaglue"),
        "lightglue": ev.matcher_conf("lightglue"),
        DEEP_LABEL: deep_regressor_conf(),
    }
    n, kpts, seeds = size["homography_pairs"], size["max_keypoints"], size["ransac_seeds"]
    pairs = {
        c: ev.held_out_pairs(conf, c, seed, n, kpts, photo_dirs, work.parent / "cache")[1]
        for c in ev.CONDITIONS
    }
    out: dict[str, dict] = {condition: {} for condition in ev.CONDITIONS}
    for label, model_conf in models.items():  # the deep regressor last: it trains meanwhile
        for condition in ev.CONDITIONS:
            name = f"{label.replace(' ', '_')}-{condition}-{n}-{kpts}-{seeds}.json"
            done = work / "ablation" / name
            if not done.exists():
                runs = layer_runs(model_conf, pairs[condition], f"{label} {condition}")
                curves = ablation_curves(pairs[condition], runs, seeds)
                io.write_text_atomic(done, json.dumps(ev._json_ready(curves)) + "\n")
            out[condition][label] = json.loads(done.read_text())
    return {"num_pairs": size["homography_pairs"], "results": out}


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------
def machine() -> str:
    """CPU model and cores (and the GPU when one is used)."""
    cpu = platform.processor() or "cpu"
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        names = [
            line.split(":", 1)[1].strip()
            for line in cpuinfo.read_text().splitlines()
            if line.startswith("model name")
        ]
        cpu = names[0] if names else cpu
    flags = cpuinfo.read_text() if cpuinfo.exists() else ""
    bf16 = ", AVX-512-BF16" if "avx512_bf16" in flags else ""
    gpu = f", GPU {torch.cuda.get_device_name()}" if torch.cuda.is_available() else ""
    threads = torch.get_num_threads()
    return f"{cpu}{bf16}, {threads} torch thread{'s' if threads != 1 else ''}{gpu}"


def _f(value, digits: int = 1) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def _features(row: dict) -> str:
    """A row's extractor as the tables name it (rows cached before entries existed: SIFT)."""
    return FEATURE_NAMES.get(row.get("extractor", "sift"), row.get("extractor", "sift"))


FEATURE_NAMES = {"sift": "SIFT", "aliked": "ALIKED (n16)", "disk": "DISK"}


def homography_table(report: dict) -> list[str]:
    lines = []
    for condition, rows in report["results"].items():
        lines += [
            "",
            f"**{condition}**",
            "",
            "| matcher | features | PR@3px | matches | LO-RANSAC AUC @1/3/5px | DLT AUC @1/3/5px "
            "| layers |",
            "|---|---|---:|---:|---|---|---:|",
        ]
        for label, m in rows.items():
            aucs = [
                " / ".join(_f(m[f"{e}_auc@{t:g}px"]) for t in ev.AUC_PX) for e in ("robust", "dlt")
            ]
            layers = "–" if m["layers"] is None else f"{m['layers']:.2f} / {m['n_layers']}"
            lines.append(
                f"| {label} | {_features(m)} | {_f(m['precision'])} | {_f(m['matches'])} "
                f"| {aucs[0]} | {aucs[1]} | {layers} |"
            )
    return lines


def pose_table(report: dict) -> list[str]:
    conf = report["conf"]
    bins = " / ".join(f"{lo:g}-{hi:g}" for lo, hi in conf["bins"])
    lines = []
    for condition, rows in report["results"].items():
        lines += [
            "",
            f"**{condition}** (image 1 by {condition})",
            "",
            "| matcher | features | RANSAC AUC @5/10/20° | LO-RANSAC AUC @5/10/20° | LO-RANSAC "
            f"AUC@10° by overlap {bins} | precision | matches | layers | ms/pair |",
            "|---|---|---|---|---|---:|---:|---:|---:|",
        ]
        for label, m in rows.items():
            aucs = [
                " / ".join(_f(m[f"{e}_auc@{t:g}deg"]) for t in pose.AUC_DEGREES)
                for e in pose.ESTIMATORS
            ]
            by_bin = " / ".join(
                _f(m["by_bin"][str(b)]["lo-ransac_auc@10deg"]) if str(b) in m["by_bin"] else "–"
                for b in range(len(conf["bins"]))
            )
            layers = "–" if m["layers"] is None else f"{m['layers']:.2f}"
            lines.append(
                f"| {label} | {_features(m)} | {aucs[0]} | {aucs[1]} | {by_bin} | "
                f"{_f(m['precision'])} | "
                f"{_f(m['matches'])} | {layers} | {_f(m['ms_per_pair'])} |"
            )
    return lines


def localization_summary(report: dict) -> dict:
    """Per entry: recall (mean over scenes) per condition and threshold, and pairs/s."""
    out = {}
    for extractor, _, label in report["entries"]:
        runs = [report["runs"][f"{s}/{label}"] for s in report["seeds"]]
        out[label] = {
            condition: np.mean([r["recall"][condition] for r in runs], 0).tolist()
            for condition in ("day", "night")
        }
        out[label]["extractor"] = extractor
        out[label]["pairs_per_second"] = float(
            sum(r["matching_pairs"] for r in runs) / sum(r["matching_seconds"] for r in runs)
        )
        seeds = report["seeds"]
        out[label]["by_seed"] = {str(s): r["recall"] for s, r in zip(seeds, runs, strict=True)}
    return out


def localization_table(report: dict) -> list[str]:
    lines = [
        "",
        "| matcher | features | day (0.25 m, 2°) / (0.5 m, 5°) / (5 m, 10°) | night, same | "
        "pairs/s | night (0.25 m, 2°) per scene |",
        "|---|---|---|---|---:|---|",
    ]
    for matcher, m in localization_summary(report).items():
        day, night = (" / ".join(_f(v) for v in m[c]) for c in ("day", "night"))
        per_seed = ", ".join(f"{_f(r['night'][0])}" for r in m["by_seed"].values())
        lines.append(
            f"| {matcher} | {_features(m)} | {day} | {night} | {_f(m['pairs_per_second'])} "
            f"| {per_seed} |"
        )
    return lines


def ablation_table(report: dict) -> list[str]:
    lines = []
    for condition, models in report["results"].items():
        lines += [
            "",
            f"**{condition}**: LO-RANSAC / DLT AUC@3px and layers run, by exit threshold α "
            "(no point pruning)",
            "",
            "| model | " + " | ".join(f"α={a:g}" for a in ALPHAS) + " |",
            "|---|" + "---|" * len(ALPHAS),
        ]
        for label, curves in models.items():
            cells = [
                f"{_f(m['robust_auc@3px'])} / {_f(m['dlt_auc@3px'])} ({m['layers']:.2f})"
                for m in (curves["alpha"][f"{a:g}"] for a in ALPHAS)
            ]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        n = max(c["n_layers"] for c in models.values())
        lines += [
            "",
            f"**{condition}**: LO-RANSAC / DLT AUC@3px when stopping after layer k (no exit test)",
            "",
            "| model | " + " | ".join(f"k={k}" for k in range(1, n + 1)) + " |",
            "|---|" + "---|" * n,
        ]
        for label, curves in models.items():
            cells = [
                f"{_f(m['robust_auc@3px'])} / {_f(m['dlt_auc@3px'])}"
                for m in curves["layers"].values()
            ]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


# ---------------------------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------------------------
COLOURS = {"mambaglue": "tab:red", "lightglue": "tab:blue", DEEP_LABEL: "tab:purple"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".partial.png")
    fig.savefig(tmp, dpi=90)
    _pyplot().close(fig)
    return Path(shutil.move(tmp, path))


def figures(results: dict, folder: Path) -> list[Path]:
    """The five figures of the sections present in `results`."""
    plt, paths = _pyplot(), []
    if "ablation" in results:
        ab = results["ablation"]["results"]
        fig, axes = plt.subplots(2, 3, figsize=(12, 6.5), squeeze=False)
        for row, (condition, models) in enumerate(ab.items()):
            for col, t in enumerate(ev.AUC_PX):
                ax = axes[row, col]
                for label, curves in models.items():
                    for est, style in (("robust", "-o"), ("dlt", "--s")):
                        ys = [curves["alpha"][f"{a:g}"][f"{est}_auc@{t:g}px"] for a in ALPHAS]
                        name = f"{label}, {'LO-RANSAC' if est == 'robust' else 'DLT'}"
                        ax.plot(ALPHAS, ys, style, color=COLOURS[label], label=name, ms=3)
                ax.set_title(f"{condition}: AUC@{t:g}px")
                ax.set_xlabel("exit threshold α")
        axes[0, 0].legend(fontsize=6)
        fig.tight_layout()
        paths.append(_save(fig, folder / "paper_alpha_auc.png"))

        fig, axes = plt.subplots(1, 2, figsize=(9, 3.5), squeeze=False)
        for col, (condition, models) in enumerate(ab.items()):
            ax = axes[0, col]
            for label, curves in models.items():
                ys = [curves["alpha"][f"{a:g}"]["layers"] for a in ALPHAS]
                ax.plot(ALPHAS, ys, "-o", color=COLOURS[label], label=label, ms=3)
            ax.set_title(f"{condition}: layers run")
            ax.set_xlabel("exit threshold α")
        axes[0, 0].legend(fontsize=7)
        fig.tight_layout()
        paths.append(_save(fig, folder / "paper_alpha_layers.png"))

        fig, axes = plt.subplots(2, 2, figsize=(9, 6.5), squeeze=False)
        for row, (condition, models) in enumerate(ab.items()):
            ax = axes[row, 0]
            for label, curves in models.items():
                if label == DEEP_LABEL:
                    continue  # the same matching layers as lightglue: the same curve
                ks = [int(k) for k in curves["layers"]]
                for est, style in (("robust", "-o"), ("dlt", "--s")):
                    ys = [m[f"{est}_auc@3px"] for m in curves["layers"].values()]
                    name = f"{label}, {'LO-RANSAC' if est == 'robust' else 'DLT'}"
                    ax.plot(ks, ys, style, color=COLOURS[label], label=name, ms=3)
            ax.set_title(f"{condition}: AUC@3px, stop after layer k")
            ax.set_xlabel("layers k (no exit test)")
            ax = axes[row, 1]
            for label, curves in models.items():
                xs = [curves["alpha"][f"{a:g}"]["layers"] for a in ALPHAS]
                ys = [curves["alpha"][f"{a:g}"]["robust_auc@3px"] for a in ALPHAS]
                ax.plot(xs, ys, "-o", color=COLOURS[label], label=label, ms=3)
            ax.set_title(f"{condition}: LO-RANSAC AUC@3px by layers run (α)")
            ax.set_xlabel("mean layers run")
        axes[0, 0].legend(fontsize=6)
        axes[0, 1].legend(fontsize=6)
        fig.tight_layout()
        paths.append(_save(fig, folder / "paper_per_layer.png"))
    if "pose" in results:
        report = results["pose"]
        bins = report["conf"]["bins"]
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), squeeze=False)
        for col, (condition, rows) in enumerate(report["results"].items()):
            ax = axes[0, col]
            width = 0.8 / len(rows)
            for j, (label, m) in enumerate(rows.items()):
                ys = [
                    m["by_bin"].get(str(b), {}).get("lo-ransac_auc@10deg", 0.0)
                    for b in range(len(bins))
                ]
                ax.bar(np.arange(len(bins)) + j * width, ys, width, label=label)
            ax.set_xticks(np.arange(len(bins)) + 0.4 - width / 2)
            ax.set_xticklabels([f"{lo:g}-{hi:g}" for lo, hi in bins])
            ax.set_xlabel("overlap")
            ax.set_title(f"{condition}: LO-RANSAC pose AUC@10°")
        axes[0, 0].legend(fontsize=6)
        fig.tight_layout()
        paths.append(_save(fig, folder / "paper_pose_overlap.png"))
    if "localization" in results:
        summary = localization_summary(results["localization"])
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), squeeze=False)
        for col, condition in enumerate(("day", "night")):
            ax = axes[0, col]
            width = 0.8 / len(summary)
            for j, (matcher, m) in enumerate(summary.items()):
                ax.bar(np.arange(3) + j * width, m[condition], width, label=matcher)
            ax.set_xticks(np.arange(3) + 0.4 - width / 2)
            ax.set_xticklabels(["0.25 m, 2°", "0.5 m, 5°", "5 m, 10°"])
            ax.set_ylim(0, 105)
            ax.set_title(f"{condition}: localization recall (%)")
        axes[0, 0].legend(fontsize=7)
        fig.tight_layout()
        paths.append(_save(fig, folder / "paper_localization.png"))
    return paths


# ---------------------------------------------------------------------------------------------
# Entry point
# ---------------------------------------------------------------------------------------------
PAPER = {
    "homography": (
        "Paper (Table I, SuperPoint on HPatches; PR / LO-RANSAC AUC@1/5px / DLT AUC@1/5px): "
        "NN+mutual 67.2 / 34.6, 74.5 / 0.4, 3.4; LightGlue 88.9 / 37.2, 78.0 / 35.2, 77.6; "
        "MambaGlue 94.6 / 39.0, 79.3 / 36.9, 78.6."
    ),
    "pose": (
        "Paper (Table II, SuperPoint on MegaDepth-1500; RANSAC AUC@5/10/20° / LO-RANSAC AUC / "
        "ms): NN+mutual 30.0, 45.7, 59.3 / 49.9, 62.6, 72.2 / 5.7; LightGlue 49.8, 66.8, 79.9 / "
        "66.3, 78.8, 87.5 / 44.2; MambaGlue 50.1, 67.5, 80.3 / 65.8, 78.7, 87.6 / 46.3; "
        "LightGlue + exit test 47.1, 65.3, 79.1 / 65.2, 78.1, 87.2 / 31.4; MambaGlue + exit test "
        "49.4, 66.8, 79.9 / 65.4, 78.3, 87.3 / 33.1."
    ),
    "localization": (
        "Paper (Table III, SuperPoint on Aachen Day-Night, its thresholds printed as (0.25 m, 2°) "
        "/ (0.5 m, 5°) / (1.0 m, 10°); day / night / pairs per second): NN+mutual 84.8, 90.3, "
        "93.8 / 65.3, 72.4, 85.7 / 174.3; LightGlue 88.8, 95.0, 98.4 / 85.7, 91.8, 99.0 / 17.2; "
        "MambaGlue 89.0, 95.3, 98.7 / 86.7, 93.9, 100.0 / 16.7."
    ),
    "ablation": (
        "Paper (figures on HPatches with SuperPoint): MambaGlue above LightGlue at every α and "
        "every layer k, and stopping at about the 5th of 9 layers; no numbers printed."
    ),
}
TITLE = "# Benchmarks: the current figures"
MARKERS = ("<!-- paper-benchmark:start -->", "<!-- paper-benchmark:end -->")
NOT_COMPARABLE = (
    "The paper's numbers are on SuperPoint features and real data (HPatches, MegaDepth, Aachen) "
    "with 9 layers trained on millions of pairs; our lightglue and mambaglue are SIFT, 5 layers "
    "trained here on a CPU budget, and the data are synthetic or held-out photos: they orient, "
    "they are not comparable figure for figure."
)
RELEASED_NOTE = (
    "Rows marked (released) are LightGlue's released weights (cvg/LightGlue: 9 layers of width "
    "256, trained by LightGlue's authors for ALIKED aliked-n16 or DISK) run by our model code on "
    "those features; "
    "nothing of them was trained here. Every matcher gets the features of its own extractor "
    "(the features column), at the same keypoint budget."
)


def _scene_words(options: dict) -> str:
    """The Aachen runs' scene and pair options, in words."""
    from ..synthetic import default_conf

    scene = {**default_conf, **options.get("scene", {})}
    words = (
        f"{scene['num_db']} database images, {scene['num_day']} day and {scene['num_night']} "
        f"night queries each at {scene['width']}x{scene['height']} px"
    )
    pairs = [f"{k} {options[k]}" for k in ("num_covis", "num_loc") if options.get(k)]
    return words + (f" ({', '.join(pairs)})" if pairs else "")


def report_markdown(results: dict, meta: dict, images: list[Path], output: Path) -> str:
    """docs/benchmarks.md: every section present, each with its command, machine, date, data."""
    shared = " (shared with other jobs: timings are indicative only)" if meta["shared"] else ""
    header = (
        f"Command: `{meta['command']}` — machine: {meta['machine']}{shared}"
        f" — report written {meta['date']}. Each section states when it was computed and how "
        "long that call took; work cached by an earlier call (a section, an ablation model, an "
        "Aachen run) is read back, not counted again."
    )
    lines = [
        "Written by `python -m mambaglue_loc.benchmark.paper` (the text between these markers "
        "is rewritten by each run; the shipped weights `mambaglue_sift`, `lightglue_sift`, and "
        "`lightglue_deep_sift` for the ablation, and LightGlue's released `aliked_lightglue` and "
        "`disk_lightglue`).",
        "",
        header,
        "",
        NOT_COMPARABLE,
        "",
        RELEASED_NOTE,
    ]
    section_dates = meta["section_dates"]
    if "homography" in results:
        r = results["homography"]
        lines += [
            "",
            "### Table I: homography estimation (held-out photo pairs)",
            "",
            f"Data: {r['num_pairs']} pairs per condition, `eval.homography`'s held-out draw "
            f"(seed {r['seed']}) of {r['photos']['textured_photos']} textured validation photos, "
            f"at most {r['max_keypoints']} keypoints of each row's extractor, every extractor on "
            "the same photos and seed (a pair is redrawn while it has too few true matches for "
            "that extractor, so a rare pair differs); LO-RANSAC (pycolmap, threshold "
            f"{r['ransac_th']:g} px, AUC the mean of {r['ransac_seeds']} seeds) and DLT; learned "
            "presets with the exit test and pruning (their defaults) and at full depth. Metrics as "
            f"[homography.md](homography.md). Computed {section_dates['homography']}.",
            "",
            PAPER["homography"],
            *homography_table(r),
        ]
    if "pose" in results:
        r = results["pose"]
        c = r["conf"]
        lines += [
            "",
            "### Table II: relative pose (pairs rendered from synthetic scenes)",
            "",
            f"Data: {r['num_pairs']} pairs from scenes {c['scene_seeds']} "
            f"({c['pairs_per_bin']} per scene and overlap bin {c['bins']}, pairs per bin "
            f"{r['pairs_per_bin']}), {c['image_size'][0]}x{c['image_size'][1]} px, at most "
            f"{c['max_keypoints']} keypoints of each row's extractor (the same rendered images "
            "for all); image 0 by day, image 1 by day or by night "
            "(same geometry). Essential matrix by OpenCV RANSAC and pycolmap LO-RANSAC "
            f"(threshold {c['ransac_th']:g} px, AUC the mean of {c['ransac_seeds']} seeds); "
            "precision from the rendered depth at 3 px; ms/pair is the matcher alone. "
            f"`mambaglue_loc/eval/pose.py`. Computed {section_dates['pose']}.",
            "",
            PAPER["pose"],
            *pose_table(r),
        ]
    if "localization" in results:
        r = results["localization"]
        lines += [
            "",
            "### Table III: localization (the Aachen flow on synthetic scenes)",
            "",
            f"Data: `pipelines.aachen` on the synthetic scenes of seeds {r['seeds']} with "
            f"{_scene_words(r['options'])}, each row with its extractor; recall in % as the "
            "mean over the scenes, at the project's thresholds (Aachen's (5 m, 10°), not the "
            "paper's printed (1 m, 10°)); pairs/s = database and query pairs matched over the "
            "seconds of both matching steps; the Aachen runs took "
            f"{sum(x['total_seconds'] for x in r['runs'].values()) / 60:.0f} min in all. "
            f"Computed {section_dates['localization']}.",
            "",
            PAPER["localization"],
            *localization_table(r),
        ]
    if "ablation" in results:
        r = results["ablation"]
        lines += [
            "",
            "### Ablations: the exit threshold α, the layers, the deep regressor",
            "",
            f"Data: Table I's first {r['num_pairs']} pairs per condition. One full-depth pass "
            "per pair and model gives every layer's matches; 'stop after layer k' takes layer "
            "k's, the exit test at α takes the first layer whose share of confident points "
            "exceeds α (point pruning off, so α = 1.0 is full depth). "
            f"`{DEEP_LABEL}` is `lightglue_sift` with MambaGlue's deep heads "
            "(`lightglue_deep_sift`, configs/train/ablation_lightglue_deep_sift.yaml). Computed "
            f"{section_dates['ablation']}.",
            "",
            PAPER["ablation"],
            *ablation_table(r),
        ]
    if images:
        lines += ["", "### Figures", ""]
        for path in images:
            rel = Path(path).relative_to(output.parent) if output.parent in path.parents else path
            lines.append(f"![{path.stem}]({rel})")
    return "\n".join(lines) + "\n"


def run(
    quick: bool = False,
    sections: tuple[str, ...] = SECTIONS,
    work: Path | None = None,
    output: Path | None = None,
    photo_dirs: list[str] | None = None,
    shared: bool = False,
    aachen_seeds: list[int] | None = None,
    command: str = "",
) -> Path:
    """Run (or read back from `work`) each section; write the report and figures. Quick runs
    write under `work` only, never into docs/."""
    unknown = set(sections) - set(SECTIONS)
    if unknown:
        raise ValueError(f"Unknown sections {sorted(unknown)}; known: {list(SECTIONS)}")
    size_name = "quick" if quick else "full"
    size = dict(SIZES[size_name])
    if aachen_seeds is not None:
        size["aachen_seeds"] = list(aachen_seeds)
    work = Path(work or f"runs/paper-{size_name}")
    output = Path(output or (work / "benchmarks.md" if quick else "docs/benchmarks.md"))
    if quick and photo_dirs is None:
        photo_dirs = quick_photos(work / "photos")
    start = time.perf_counter()
    results, dates = {}, {}
    builders = {
        "homography": lambda: homography_section(size, work, photo_dirs),
        "pose": lambda: pose_section(size, work),
        "localization": lambda: localization_section(size, work),
        "ablation": lambda: ablation_section(size, work, photo_dirs),
    }
    for name in sections:
        cached, keys = work / f"{name}.json", SECTION_SIZES[name]
        saved = json.loads(cached.read_text()) if cached.exists() else {"size": {}}
        if {k: saved["size"].get(k) for k in keys} != {k: size[k] for k in keys}:
            logger.info("== section %s", name)
            begun = time.perf_counter()
            date = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
            result = builders[name]()
            saved = {
                "size": {k: size[k] for k in keys},
                "date": date,
                "minutes": (time.perf_counter() - begun) / 60,
                "result": result,
            }
            io.write_text_atomic(cached, json.dumps(ev._json_ready(saved), indent=2) + "\n")
        results[name] = saved["result"]
        dates[name] = f"{saved['date']} in {saved['minutes']:.0f} min"
    images = figures(results, output.parent / "images")
    meta = {
        "command": command,
        "machine": machine(),
        "shared": shared,
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "wall_minutes": (time.perf_counter() - start) / 60,
        "size": size,
        "section_dates": dates,
    }
    io.write_text_atomic(
        output.with_suffix(".json"),
        json.dumps(ev._json_ready({"meta": meta, "results": results}), indent=2) + "\n",
    )
    ev.write_section(output, report_markdown(results, meta, images, output), TITLE, MARKERS)
    logger.info("Wrote %s and %d figures", output, len(images))
    return output


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="CI size; nothing written to docs/")
    parser.add_argument("--sections", default=",".join(SECTIONS))
    parser.add_argument("--work", type=Path, default=None, help="cache of the sections' results")
    parser.add_argument("--output", type=Path, default=None, help="the markdown report")
    parser.add_argument("--photo_dirs", default=None, help="comma-separated validation photos")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument(
        "--shared", action="store_true", help="say in the report that other jobs shared the CPU"
    )
    parser.add_argument(
        "--aachen_seeds", default=None, help="comma-separated scene seeds of Table III"
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    raw = sys.argv[1:] if argv is None else argv
    return run(
        args.quick,
        tuple(s.strip() for s in args.sections.split(",") if s.strip()),
        args.work,
        args.output,
        args.photo_dirs.split(",") if args.photo_dirs else None,
        args.shared,
        [int(x) for x in args.aachen_seeds.split(",")] if args.aachen_seeds else None,
        shlex.join(["python", "-m", "mambaglue_loc.benchmark.paper", *raw]),
    )


if __name__ == "__main__":
    main()
