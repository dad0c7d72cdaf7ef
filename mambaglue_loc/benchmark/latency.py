"""Latency per pair of MambaGlue vs the LightGlue preset, 256 to 4096 keypoints (issue 3).

    python -m mambaglue_loc.benchmark.latency [--features sift|aliked] [--sizes 256 ... 4096]
        [--repeats 11] [--threads T] [--device cpu [cuda]] [--precision fp32 auto bf16]
        [--output docs/latency.md]

One real pair (two nearby views of a synthetic plaza) is cut to exactly K keypoints per image:
the K strongest, which is what the extractor at `max_keypoints=K` returns, padded by jittered
copies when fewer are found. `--features sift` (default): OpenCV SIFT and the training conf's
model size with the shipped SIFT weights; `aliked`: ALIKED and the paper's size (d 256, 9
layers), LightGlue with its released weights and MambaGlue with `mambaglue_aliked` where it is
shipped, else started from those released weights (the same cost). Both presets run
at full depth and with the exit test; configurations are interleaved (each repeat times all of
them, alternating direction) after a warm-up, under `torch.inference_mode`, and the report
gives medians and IQRs, and ratios as the median of the per-round ratios. The Mamba and
self-attention branches are also timed alone, with the exponent p of t ~ K^p fitted on log-log.
The report goes between per-device markers of the output markdown (reruns replace it), the plot
next to it in images/. See docs/latency.md.
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
import shlex
import subprocess
import sys
import time
from collections.abc import Callable
from datetime import date
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from .. import memory
from ..extraction import build_extractor
from ..io import atomic_output, write_block
from ..models import native
from ..models.mambaglue import (
    FEATURES,
    PRESETS,
    RELEASED,
    RELEASED_PREFIX,
    WEIGHTS_DIR,
    MambaGlue,
    read_released_lightglue,
)
from ..precision import autocast, cpu_has_bf16
from ..presets import load_preset
from ..synthetic import build_scene, intrinsics, render_view, sample_camera_poses

logger = logging.getLogger(__name__)

IMAGE_SIZE = (1280, 960)  # (w, h): enough texture for 4096 SIFT keypoints per view
MODES = {
    "full": {"depth_confidence": -1, "width_confidence": -1},
    "exit": {},  # the model's exit test and pruning defaults (0.95 / 0.99)
}
default_conf = {
    "features": "sift",  # sift: the training conf's size; aliked: the paper's (issue 51)
    "sizes": [256, 512, 1024, 2048, 4096],
    "repeats": 11,
    "warmup": 1,
    "threads": None,  # None: torch's default (OMP_NUM_THREADS)
    "devices": ["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"],
    "precisions": ["fp32", "auto", "bf16"],  # others than fp32: at full depth against fp32
    "seed": 0,
    "budget_s": 40.0,  # per size and device: fewer repeats (>= MIN_REPEATS) for slow sizes
    "image_size": IMAGE_SIZE,
    "scene_conf": None,  # synthetic scene overrides (tests use a tiny one)
}
MIN_REPEATS = 3
MARKER = "<!-- latency:{device}:{edge} -->"
PLOT_LINK = "images/latency{suffix}.png"
RELEASED_START = "released (MambaGlue: started from them, its own branch at zero)"


# ---------------------------------------------------------------------------------------------
# Inputs: one real pair, exactly K keypoints per image.
# ---------------------------------------------------------------------------------------------
def render_pair(
    seed: int = 0, size: tuple[int, int] = IMAGE_SIZE, scene_conf: dict | None = None
) -> list[np.ndarray]:
    """Two RGB views of plaza `seed`, 0.5-2.5 m and up to 12 degrees apart (overlapping, so
    that a trained model finds matches and its exit test has something to be confident of)."""
    scene = build_scene(seed, scene_conf)
    rng = np.random.default_rng(seed)
    reference = sample_camera_poses(scene, 1, rng)
    nearby = sample_camera_poses(scene, 1, rng, near=reference)
    w, h = size
    K = intrinsics(w, h, 550.0 * w / 640)
    return [render_view(scene, K, pose, w, h, rng=rng)[0] for pose in (reference[0], nearby[0])]


def exact_size(
    features: dict[str, np.ndarray], k: int, image_size: tuple[int, int], rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """Exactly `k` keypoints: the `k` strongest (features come strongest first), or all of them
    padded by copies jittered by ~1 px with slightly perturbed unit descriptors (RootSIFT's stay
    non-negative)."""
    n = len(features["keypoints"])
    if n == 0:
        raise ValueError("No keypoints in the benchmark image: cannot build inputs")
    if n >= k:
        return {key: value[:k] for key, value in features.items()}
    pad = {key: value[rng.integers(0, n, size=k - n)] for key, value in features.items()}
    jitter = rng.normal(0, 1.0, pad["keypoints"].shape)
    pad["keypoints"] = np.clip(pad["keypoints"] + jitter, 0, np.asarray(image_size) - 1)
    desc = pad["descriptors"] + rng.normal(0, 0.02, pad["descriptors"].shape)
    if (features["descriptors"] >= 0).all():
        desc = np.clip(desc, 0, None)
    pad["descriptors"] = desc / (np.linalg.norm(desc, axis=1, keepdims=True) + 1e-6)
    return {
        key: np.concatenate([features[key], pad[key].astype(features[key].dtype)])
        for key in features
    }


def build_inputs(
    sizes: list[int],
    seed: int = 0,
    image_size: tuple[int, int] = IMAGE_SIZE,
    scene_conf: dict | None = None,
    features: str = "sift",
) -> dict[int, list[dict[str, np.ndarray]]]:
    """`{K: [features0, features1]}` with exactly K keypoints each, from one rendered pair, by
    the extractor preset `features` at full resolution."""
    images = render_pair(seed, image_size, scene_conf)
    extractor_conf = dict(load_preset("extractors", features)["model"])
    extractor_conf["max_keypoints"] = max(sizes)
    extractor = build_extractor({"model": extractor_conf})
    if extractor.grayscale:
        images = [cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) for image in images]
    features = [extractor(image) for image in images]
    logger.info("Found %s keypoints", [len(f["keypoints"]) for f in features])
    rng = np.random.default_rng(seed)
    return {k: [exact_size(f, k, image_size, rng) for f in features] for k in sorted(sizes)}


def model_input(
    pair: list[dict[str, np.ndarray]], image_size: tuple[int, int], device: str
) -> dict[str, dict[str, torch.Tensor]]:
    """A batch of one pair in the model's (LightGlue's) layout."""

    def image(features: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        tensors = {
            key: torch.from_numpy(features[key]).float()[None].to(device)
            for key in ("keypoints", "descriptors", "scales", "oris")
            if key in features
        }
        return {**tensors, "image_size": torch.tensor([image_size], device=device).float()}

    return {"image0": image(pair[0]), "image1": image(pair[1])}


# ---------------------------------------------------------------------------------------------
# Models and timing.
# ---------------------------------------------------------------------------------------------
def model_conf(features: str = "sift") -> dict:
    """The model size: for SIFT the one both presets are trained at (configs/train/sift.yaml,
    `model:`), for learned features the paper's (FEATURES)."""
    if features != "sift":
        return dict(FEATURES[features])
    conf = load_preset("train", "sift")["model"]
    return {k: v for k, v in conf.items() if k not in ("features", "preset")}


def build_model(
    preset: str, mode: str, seed: int = 0, features: str = "sift"
) -> tuple[MambaGlue, str]:
    """The preset in a mode, with its shipped weights if they exist, else LightGlue's released
    ones for learned features (MambaGlue started from them), else seeded random ones (the same
    for both modes); returns the model and where its weights came from."""
    cls, conf = PRESETS[preset], {**model_conf(features), **MODES[mode]}
    if (WEIGHTS_DIR / f"{preset}_{features}.pth").exists():
        return cls(features=features, **MODES[mode]).eval(), "shipped"
    released = f"{features}_lightglue"
    if released in RELEASED:
        if preset == "lightglue":
            return cls(**conf, weights=RELEASED_PREFIX + released).eval(), RELEASED_START
        net = cls(**conf, weights=None)
        net.start_from_lightglue(read_released_lightglue(released)["model"])
        return net.eval(), RELEASED_START
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return cls(**conf, weights=None).eval(), "random"


def synchronizer(device: str) -> Callable[[], None]:
    return torch.cuda.synchronize if torch.device(device).type == "cuda" else (lambda: None)


def time_interleaved(
    runs: dict,
    repeats: int,
    warmup: int,
    synchronize: Callable[[], None],
    budget_s: float | None = None,
) -> tuple[dict, dict]:
    """Seconds per call of each run, the runs interleaved (forward, then backward order) so that
    drifts of the machine's load or clock hit all of them alike; also each run's last output.
    With `budget_s`, the repeats are cut (to no fewer than MIN_REPEATS) so that the timed rounds
    take about that long, judged from the warm-up round: the largest sizes stay affordable."""
    outputs = {}
    start = time.perf_counter()
    for _ in range(warmup):
        for key, run in runs.items():
            outputs[key] = run()
    synchronize()
    if budget_s and warmup:
        round_s = (time.perf_counter() - start) / warmup
        repeats = min(repeats, max(MIN_REPEATS, int(budget_s / max(round_s, 1e-9))))
    times: dict = {key: [] for key in runs}
    keys = list(runs)
    for repeat in range(repeats):
        for key in keys if repeat % 2 == 0 else keys[::-1]:
            synchronize()
            start = time.perf_counter()
            outputs[key] = runs[key]()
            synchronize()
            times[key].append(time.perf_counter() - start)
    return times, outputs


def agreement(matches: torch.Tensor, reference: torch.Tensor) -> dict[str, float | None]:
    """Fraction of identical `matches0` entries: over all keypoints, and over those matched in
    either run (None when neither run matched anything)."""
    same = matches == reference
    matched = (matches > -1) | (reference > -1)
    return {
        "identical": float(same.float().mean()) if same.numel() else None,
        "identical_matched": float(same[matched].float().mean()) if matched.any() else None,
    }


def summarize(seconds: list[float]) -> dict:
    """Median and quartiles in milliseconds, and the seconds of every round (for ratios)."""
    q1, median, q3 = np.percentile(1000 * np.asarray(seconds), [25, 50, 75])
    return {"median": float(median), "q1": float(q1), "q3": float(q3), "seconds": list(seconds)}


def paired_ratio(row: dict, other: dict) -> float:
    """Median over rounds of row's time / other's time in the same round. Why: the runs of a
    round are interleaved, so a drift of the machine's speed between rounds cancels, where a
    ratio of medians keeps it (5-repeat runs moved by 10-15% between idle runs)."""
    return float(np.median(np.asarray(row["seconds"]) / np.asarray(other["seconds"])))


def fit_exponent(sizes: list[int], milliseconds: list[float]) -> float | None:
    """p of t ~ K^p, least squares on log-log; None with fewer than two sizes."""
    if len(sizes) < 2:
        return None
    return float(np.polyfit(np.log(sizes), np.log(milliseconds), 1)[0])


PRECISION_NAMES = {
    "auto": "auto (on the CPU: attention's dot products in bf16, or int8 without BF16)",
    "bf16": "bf16 autocast",
    "fp16": "fp16 autocast",
}


def usable_precisions(device: str, precisions: list[str]) -> list[str]:
    """fp32 first, then the others that really run on `device` (autocast would silently fall
    back to fp32 for bf16 on a CPU without AMX / AVX-512-BF16, or fp16 on a CPU; auto is fp32
    on CUDA and on a CPU without the native bf16 attention)."""
    cuda = torch.device(device).type == "cuda"
    runs = {
        "bf16": cuda or cpu_has_bf16(),
        "fp16": cuda,
        "auto": not cuda and native.attention() is not None,  # fp32 on CUDA
    }
    usable = ["fp32"]
    for precision in precisions:
        if precision == "fp32":
            continue
        if runs.get(precision, False):
            usable.append(precision)
        else:
            logger.warning("Skipping %s on %s: no native support", precision, device)
    return usable


def run_model(net: MambaGlue, data: dict, device: str, precision: str) -> dict:
    with autocast(device, precision):
        return net(data)


def benchmark_device(device: str, inputs: dict, conf: dict) -> dict:
    """All rows for one device: per size, every preset x mode at fp32 and, at full depth, the
    other precisions; then the branches alone. The models are built outside inference mode, as
    `match_features` builds them: their weights then keep the layouts derived from them
    between calls (`kept_while_unchanged`)."""
    models, weights = {}, {}
    for preset in PRESETS:
        for mode in MODES:
            net, weights[preset] = build_model(preset, mode, conf["seed"], conf["features"])
            models[preset, mode] = net.to(device)
    with torch.inference_mode():
        return _measure(device, inputs, conf, models, weights)


def _measure(device: str, inputs: dict, conf: dict, models: dict, weights: dict) -> dict:
    image_size = tuple(conf["image_size"])
    precisions = usable_precisions(device, conf["precisions"])
    sync, rows = synchronizer(device), []
    for size, pair in tqdm(inputs.items(), desc=f"latency {device}"):
        data = model_input(pair, image_size, device)
        runs = {
            (preset, mode, precision): (
                lambda net=net, data=data, precision=precision: run_model(
                    net, data, device, precision
                )
            )
            for (preset, mode), net in models.items()
            for precision in precisions
            if precision == "fp32" or mode == "full"
        }
        times, outputs = time_interleaved(
            runs, conf["repeats"], conf["warmup"], sync, conf["budget_s"]
        )
        for preset, mode, precision in runs:
            out = outputs[preset, mode, precision]
            reference = outputs[preset, mode, "fp32"]["matches0"]
            rows.append(
                {
                    "size": size,
                    "preset": preset,
                    "mode": mode,
                    "precision": precision,
                    **summarize(times[preset, mode, precision]),
                    "stop": int(out["stop"]),
                    "matches": int((out["matches0"] > -1).sum()),
                    "repeats": len(times[preset, mode, precision]),
                    **agreement(out["matches0"], reference),
                }
            )
        memory.trim()
    branches = time_branches(models["mambaglue", "full"], inputs, image_size, device, conf)
    return {"device": device, "rows": rows, "branches": branches, "weights": weights}


def time_branches(
    net: MambaGlue, inputs: dict, image_size: tuple[int, int], device: str, conf: dict
) -> dict:
    """Median ms of the first layer's Mamba and self-attention branches alone on image0's
    states (fp32), per size, and the fitted exponent of each."""
    mixer = net.layers[0].mixer
    sync, medians = synchronizer(device), {"mamba": {}, "self-attention": {}}
    for size, pair in inputs.items():
        image = model_input(pair, image_size, device)["image0"]
        prepared = net._prepare(image, "image0")
        (x, encoding, _), _ = net._embed(prepared, prepared)
        runs = {
            "mamba": lambda x=x: mixer.mamba(x, None),
            "self-attention": lambda x=x, encoding=encoding: mixer.attention(x, encoding, None),
        }
        times, _ = time_interleaved(runs, conf["repeats"], conf["warmup"], sync, conf["budget_s"])
        for name in runs:
            medians[name][size] = summarize(times[name])["median"]
    sizes = sorted(inputs)
    exponents = {name: fit_exponent(sizes, [ms[s] for s in sizes]) for name, ms in medians.items()}
    return {"milliseconds": medians, "exponents": exponents}


# ---------------------------------------------------------------------------------------------
# Report: markdown section between markers, and the plot.
# ---------------------------------------------------------------------------------------------
def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return platform.processor() or "unknown CPU"
    for line in out.splitlines():
        if line.startswith("Model name:"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown CPU"


def machine_info(device: str, features: str = "sift") -> dict[str, str]:
    size = model_conf(features)
    info = {
        "model": f"{features}: d {size['descriptor_dim']}, {size['n_layers']} layers, "
        f"{size['num_heads']} heads",
        "CPU": cpu_model(),
        "CPU flags": cpu_flags(),
        "CPU paths": cpu_paths(),
        "CPU threads (torch)": str(torch.get_num_threads()),
        "native CPU bf16 (AMX / AVX-512-BF16)": "yes" if cpu_has_bf16() else "no",
        "torch": torch.__version__,
        "date": date.today().isoformat(),
    }
    if torch.device(device).type == "cuda":
        info["GPU"] = torch.cuda.get_device_name(device)
    return info


def cpu_paths() -> str:
    """Which kernels run: ours (`native.paths`) and PyTorch's CPU capability."""
    return f"{native.paths()}; PyTorch's kernels: {torch.backends.cpu.get_cpu_capability()}"


def cpu_flags() -> str:
    """The vector and matrix instruction sets of this CPU that the kernels care about (from the
    flags line our kernels' build is keyed by)."""
    line = native._cpu()
    flags = line.split(":", 1)[1].split() if ":" in line else []
    wanted = ("avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_tile")
    return " ".join(flag for flag in wanted if flag in flags) or platform.machine()


def cpu_kind() -> str:
    """The CPU kind a report's section is kept under: '' for AVX-512 (the first kind measured),
    the kernels' target where MAMBAGLUE_MARCH names one (e.g. x86-64-v3: AVX2 emulated), else
    the widest vector set (avx2), so that one kind's figures never overwrite another's."""
    march = os.environ.get("MAMBAGLUE_MARCH")
    if march:
        return march
    flags = cpu_flags().split()
    if "avx512f" in flags:
        return ""
    return "avx2" if "avx2" in flags else platform.machine()


def section_name(device: str, features: str) -> str:
    """The report's section key: the device, the features where they are not SIFT, and the CPU
    kind where it is not AVX-512 (`cpu_kind`)."""
    kind = cpu_kind() if device == "cpu" else ""
    parts = [device, *([features] if features != "sift" else []), *([kind] if kind else [])]
    return ":".join(parts)


def plot_suffix(section: str) -> str:
    return "" if section == "cpu" else f"_{section.replace(':', '_')}"


def _ms(row: dict) -> str:
    return f"{row['median']:.1f} [{row['q1']:.1f}–{row['q3']:.1f}]"


def _pct(fraction: float | None) -> str:
    return "n/a" if fraction is None else f"{fraction:.1%}"


def render_report(result: dict, command: str, info: dict[str, str]) -> str:
    """The markdown of one device's results (without markers)."""
    device, rows = result["device"], result["rows"]
    index = {(r["size"], r["preset"], r["mode"], r["precision"]): r for r in rows}
    sizes = sorted({r["size"] for r in rows})
    lines = [f"### {device.upper()}", "", f"Command: `{command}`", ""]
    lines += [f"- {key}: {value}" for key, value in info.items()]
    random = sorted(p for p, label in result["weights"].items() if label == "random")
    lines.append(
        "- weights: "
        + (
            f"**random** for {', '.join(random)} (no shipped weights in mambaglue_loc/weights/): "
            "timings are valid, but an untrained model's confidence heads are random, so the "
            "exit-test rows say little"
            if random
            else ", ".join(sorted(set(result["weights"].values())))
        )
    )
    full = [index.get((1024, p, "full", "fp32")) for p in PRESETS]
    if all(full):
        ratio = paired_ratio(*full)
        lines += [
            "",
            f"**MambaGlue / LightGlue at 1024 keypoints, full depth, fp32, {device}: "
            f"{ratio:.2f}×** (target ≤ 1.10×).",
        ]
    else:
        lines += ["", "(1024 keypoints not in --sizes: no ratio at 1024.)"]
    lines += [
        "",
        "Time per pair in ms, median [IQR]; ratio: the median over rounds of MambaGlue's time "
        "over LightGlue's in the same round; layers run and matches: MambaGlue / LightGlue.",
        "",
        "| keypoints | mode | MambaGlue ms | LightGlue ms | ratio | layers run | matches "
        "| repeats |",
        "|---:|---|---:|---:|---:|---:|---:|---:|",
    ]
    for size in sizes:
        for mode in MODES:
            m, g = (index[size, p, mode, "fp32"] for p in PRESETS)
            lines.append(
                f"| {size} | {mode} | {_ms(m)} | {_ms(g)} | {paired_ratio(m, g):.2f} "
                f"| {m['stop']} / {g['stop']} | {m['matches']} / {g['matches']} | {m['repeats']} |"
            )
    others = sorted({r["precision"] for r in rows} - {"fp32"})
    for precision in others:
        lines += [
            "",
            f"{PRECISION_NAMES.get(precision, precision)} vs fp32, full depth: time, "
            "speed-up (per round, as the ratio above), and the fraction of image0's "
            "`matches0` that are identical, over all keypoints and over those matched by either "
            "run (n/a: neither matched any).",
            "",
            f"| keypoints | model | fp32 ms | {precision} ms | speed-up | identical matches0 "
            "| identical, matched |",
            "|---:|---|---:|---:|---:|---:|---:|",
        ]
        for size in sizes:
            for preset in PRESETS:
                ref = index[size, preset, "full", "fp32"]
                low = index[size, preset, "full", precision]
                lines.append(
                    f"| {size} | {preset} | {_ms(ref)} | {_ms(low)} "
                    f"| {paired_ratio(ref, low):.2f}× | {_pct(low['identical'])} "
                    f"| {_pct(low['identical_matched'])} |"
                )
    branches = result["branches"]
    names = list(branches["milliseconds"])
    lines += [
        "",
        "Branches of the first mixer alone, one image, fp32, median ms; p fitted on log-log "
        "(t ~ K^p; p ≤ 1 is linear or better).",
        "",
        "| keypoints | " + " | ".join(names) + " |",
        "|---:|" + "---:|" * len(names),
    ]
    for size in sizes:
        cells = " | ".join(f"{branches['milliseconds'][n][size]:.2f}" for n in names)
        lines.append(f"| {size} | {cells} |")
    exps = [branches["exponents"][n] for n in names]
    cells = " | ".join("–" if p is None else f"**{p:.2f}**" for p in exps)
    lines.append(f"| **p** | {cells} |")
    link = PLOT_LINK.format(suffix=plot_suffix(section_name(device, result["features"])))
    lines += ["", f"![latency on {device}]({link})", ""]
    return "\n".join(lines)


def write_section(path: Path, device: str, body: str) -> Path:
    """Put `body` between the device's markers of `path` (replacing what was there), or append
    it with markers; the file is written atomically."""
    begin, end = (MARKER.format(device=device, edge=edge) for edge in ("begin", "end"))
    return write_block(path, begin, end, body, "# Latency")


def plot(result: dict, path: Path) -> Path:
    """Per-pair latency vs keypoints (log-log), and the branches alone with their exponents."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    for preset in PRESETS:
        for mode, style in zip(MODES, ("-", "--"), strict=True):
            rows = [
                r
                for r in result["rows"]
                if (r["preset"], r["mode"], r["precision"]) == (preset, mode, "fp32")
            ]
            left.plot(
                [r["size"] for r in rows],
                [r["median"] for r in rows],
                style,
                marker="o",
                label=f"{preset} ({mode})",
            )
    left.set(xscale="log", yscale="log", xlabel="keypoints per image", ylabel="ms per pair")
    left.set_title(f"Per pair, fp32, {result['device']}")
    branches = result["branches"]
    for name, ms in branches["milliseconds"].items():
        sizes = sorted(ms)
        p = branches["exponents"][name]
        label = name if p is None else f"{name} (p = {p:.2f})"
        right.plot(sizes, [ms[s] for s in sizes], marker="o", label=label)
    right.set(xscale="log", yscale="log", xlabel="keypoints", ylabel="ms")
    right.set_title("One branch of the first mixer, one image")
    for ax in (left, right):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------------------------
def run_benchmark(conf: dict, output: Path, command: str) -> Path:
    """Measure every device of `conf`, write each one's section of `output` and its plot."""
    conf = {**default_conf, **conf}
    for device in conf["devices"]:
        if torch.device(device).type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"Device {device!r} asked for, but CUDA is not available")
    if conf["threads"]:
        torch.set_num_threads(conf["threads"])
    memory.bound_heap()  # the C heap as match_features runs the model (temporaries reused)
    features = conf["features"]
    inputs = build_inputs(
        conf["sizes"], conf["seed"], conf["image_size"], conf["scene_conf"], features
    )
    for device in conf["devices"]:
        result = {**benchmark_device(device, inputs, conf), "features": features}
        section = section_name(device, features)
        plot_path = output.parent / PLOT_LINK.format(suffix=plot_suffix(section))
        plot(result, plot_path)
        info = machine_info(device, features)
        write_section(output, section, render_report(result, command, info))
        logger.info("Wrote the %s latency table to %s, the plot to %s", device, output, plot_path)
    return output


def main(argv: list[str] | None = None) -> Path:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--features",
        choices=["sift", "aliked"],
        default=default_conf["features"],
        help="sift: the training conf's model size; aliked: the paper's",
    )
    parser.add_argument("--sizes", type=int, nargs="+", default=default_conf["sizes"])
    parser.add_argument("--repeats", type=int, default=default_conf["repeats"])
    parser.add_argument("--warmup", type=int, default=default_conf["warmup"])
    parser.add_argument("--threads", type=int, default=default_conf["threads"])
    parser.add_argument("--device", nargs="+", default=default_conf["devices"])
    parser.add_argument(
        "--precision",
        nargs="+",
        default=default_conf["precisions"],
        choices=["fp32", "auto", "bf16", "fp16"],
    )
    parser.add_argument(
        "--budget", type=float, default=default_conf["budget_s"], help="s per size; 0: no cap"
    )
    parser.add_argument("--seed", type=int, default=default_conf["seed"])
    parser.add_argument("--output", type=Path, default=Path("docs/latency.md"))
    args = parser.parse_args(argv)
    if args.repeats < 1 or min(args.sizes) < 1:
        parser.error("--repeats and --sizes must be positive")
    conf = {
        "features": args.features,
        "sizes": args.sizes,
        "repeats": args.repeats,
        "warmup": args.warmup,
        "threads": args.threads,
        "devices": args.device,
        "precisions": args.precision,
        "seed": args.seed,
        "budget_s": args.budget,
    }
    command = shlex.join(["python", "-m", "mambaglue_loc.benchmark.latency", *argv])
    return run_benchmark(conf, args.output, command)


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    main()
