"""Learned features on the CPU: extraction s/image, and LightGlue on its released weights through
our code against kornia's LightGlue (issue 48).

    python -m mambaglue_loc.benchmark.released [--keypoints 2048] [--repeats 11] [--threads T]
        [--output docs/benchmarks.md]

Matching: pairs of a real photograph (the one matplotlib ships) and homographies of it,
ALIKED's 2,048 strongest maxima per image (top-k mode, so every image has exactly that many),
each pair matched by our LightGlue preset (`aliked+lightglue`, precision auto) and by kornia's
LightGlue on the same file of weights, interleaved round by round (`latency.time_interleaved`),
with the exit test and pruning (0.95 / 0.99, both models' defaults) and at full depth. The ratio
is the median of per-round ratios; the matches are compared entry by entry. Extraction: each
extractor preset on one rendered 1280 x 960 view, as `extract_features` runs it (hloc's resize).
The report goes between markers of `--output`; rerunning replaces it.
"""

from __future__ import annotations

import argparse
import functools
import logging
import shlex
import sys
from pathlib import Path

import cv2
import matplotlib.cbook
import numpy as np
import torch

from .. import released
from ..extraction import build_extractor, confs, default_preprocessing, extract_image
from ..io import write_block
from ..matchers.learned import LearnedMatcher
from ..matching import confs as matcher_confs
from ..presets import merge
from .latency import (
    MODES,
    agreement,
    machine_info,
    paired_ratio,
    summarize,
    time_interleaved,
)

logger = logging.getLogger(__name__)

BEGIN, END = "<!-- released:begin -->", "<!-- released:end -->"
EXTRACTORS = ("sift", "aliked", "disk")


def photo_pairs(num_pairs: int, keypoints: int) -> list[tuple[dict, dict]]:
    """ALIKED features (exactly `keypoints` each) of a real photo and `num_pairs` warps of it."""
    from ..extractors import ALIKED

    path = matplotlib.cbook.get_sample_data("grace_hopper.jpg", asfileobj=False)
    image = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    h, w = image.shape[:2]
    extractor = ALIKED({"max_keypoints": keypoints, "detection_threshold": 0.0})
    rng = np.random.default_rng(0)
    corners = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    features0 = extractor(image)
    pairs = []
    for _ in range(num_pairs):
        moved = corners + rng.uniform(-0.08, 0.08, (4, 2)).astype(np.float32) * [w, h]
        H = cv2.getPerspectiveTransform(corners, moved.astype(np.float32))
        pairs.append((features0, extractor(cv2.warpPerspective(image, H, (w, h)))))
    for f in (features0, *(p[1] for p in pairs)):
        f["image_size"] = np.array([w, h], np.float32)
    return pairs


def kornia_lightglue(weights: str = "aliked_lightglue", **conf) -> torch.nn.Module:
    """kornia's LightGlue on a released file of weights, its keys renamed as kornia's own
    loader renames them (its `from_pretrained` would download)."""
    import kornia.feature

    net = kornia.feature.LightGlue(features=None, input_dim=128, **conf).eval()
    state = torch.load(released.weights_path(weights), weights_only=True)
    for i in range(net.conf.n_layers):
        for block in ("self_attn", "cross_attn"):
            old, new = f"{block}.{i}.", f"transformers.{i}.{block}."
            state = {k.replace(old, new) if k.startswith(old) else k: v for k, v in state.items()}
    missing, unexpected = net.load_state_dict(state, strict=False)
    if missing != ["confidence_thresholds"] or any(not k.endswith(".r") for k in unexpected):
        raise ValueError(f"{weights} does not fit kornia's LightGlue: {missing}, {unexpected}")
    return net  # a buffer computed from the conf is missing, the unused log_assignment.{i}.r left


def benchmark_matching(pairs: list, repeats: int) -> dict:
    """Per mode: ours and kornia's ms per pair (each pair a round), their ratio, agreement."""
    conf = matcher_confs["aliked+lightglue"]["model"]
    results = {}
    for mode in MODES:
        ours = LearnedMatcher(
            {k: v for k, v in conf.items() if k != "name"} | {"model": MODES[mode]}
        )
        theirs = kornia_lightglue(**MODES[mode])
        times: dict = {"ours": [], "kornia": []}
        same = []
        for f0, f1 in pairs:
            flat = {  # hloc's flat keys, descriptors D x N
                f"{k}{i}": torch.as_tensor(f[k].T if k == "descriptors" else f[k])
                for i, f in zip("01", (f0, f1), strict=True)
                for k in ("keypoints", "descriptors", "image_size")
            }
            images = {
                f"image{i}": {
                    "keypoints": torch.as_tensor(f["keypoints"])[None],
                    "descriptors": torch.as_tensor(f["descriptors"])[None],
                    "image_size": torch.as_tensor(f["image_size"])[None],
                }
                for i, f in zip("01", (f0, f1), strict=True)
            }

            runs = {
                "ours": functools.partial(_ours, ours, flat),
                "kornia": functools.partial(_kornia, theirs, images),
            }
            pair_times, outputs = time_interleaved(runs, repeats, 1, lambda: None)
            for key in times:
                times[key] += pair_times[key]
            same.append(agreement(outputs["ours"], outputs["kornia"]))
        rows = {key: summarize(seconds) for key, seconds in times.items()}
        results[mode] = {
            **rows,
            "speedup": paired_ratio(rows["kornia"], rows["ours"]),
            "identical": float(np.mean([s["identical"] for s in same])),
            "identical_matched": float(np.mean([s["identical_matched"] for s in same])),
        }
        logger.info("%s: kornia / ours %.2fx", mode, results[mode]["speedup"])
    return results


def _ours(matcher: LearnedMatcher, flat: dict) -> torch.Tensor:
    return matcher(flat)["matches0"]


@torch.inference_mode()
def _kornia(net: torch.nn.Module, images: dict) -> torch.Tensor:
    return net(images)["matches0"][0]


def benchmark_extraction(repeats: int) -> dict:
    """Seconds per image of each extractor preset on one rendered 1280 x 960 view."""
    from ..synthetic import build_scene, intrinsics, render_view, sample_camera_poses

    scene = build_scene(0)
    pose = sample_camera_poses(scene, 1, np.random.default_rng(0))[0]
    rgb, _ = render_view(scene, intrinsics(1280, 960, 1100.0), pose, 1280, 960)
    results = {}
    for name in EXTRACTORS:
        conf = confs[name]
        preprocessing = merge(default_preprocessing, conf.get("preprocessing"))
        extractor = build_extractor(conf, preprocessing)
        image = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if preprocessing["grayscale"] else rgb
        runs = {name: functools.partial(extract_image, extractor, image, preprocessing)}
        times, outputs = time_interleaved(runs, repeats, 1, lambda: None)
        results[name] = {
            **summarize(times[name]),
            "keypoints": len(outputs[name]["keypoints"]),
            "resize_max": preprocessing["resize_max"],
        }
    return results


def render_report(result: dict, command: str, info: dict) -> str:
    machine = "; ".join(f"{k}: {v}" for k, v in info.items())
    lines = [
        "## Learned features on the CPU: extraction, and LightGlue ours vs kornia's",
        "",
        f"Command: `{command}`. Machine: {machine}.",
        "",
        f"Matching: {result['num_pairs']} pairs of a real photograph (matplotlib's "
        f"grace_hopper.jpg, 512 x 600) and homographies of it, ALIKED's {result['keypoints']} "
        "strongest maxima per image; LightGlue's released `aliked_lightglue` weights through "
        "our code (`aliked+lightglue`, precision auto) and through kornia's LightGlue, "
        f"interleaved, {result['repeats']} rounds per pair. Speed-up: median of per-round "
        "ratios kornia / ours (pairs/s ours / kornia's).",
        "",
        "| mode | ours ms/pair | kornia ms/pair | ours pairs/s | speed-up | identical matches0 "
        "(all / matched) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for mode, row in result["matching"].items():
        label = "exit test + pruning" if mode == "exit" else "full depth"
        lines.append(
            f"| {label} | {row['ours']['median']:.0f} | {row['kornia']['median']:.0f} | "
            f"{1000 / row['ours']['median']:.2f} | **{row['speedup']:.2f}x** | "
            f"{100 * row['identical']:.2f}% / {100 * row['identical_matched']:.2f}% |"
        )
    lines += [
        "",
        "Extraction, one rendered 1280 x 960 view, as `extract_features` runs each preset:",
        "",
        "| extractor | resize_max | keypoints | s/image (median, IQR) |",
        "|---|---:|---:|---:|",
    ]
    for name, row in result["extraction"].items():
        lines.append(
            f"| {name} | {row['resize_max']} | {row['keypoints']} | {row['median'] / 1000:.2f} "
            f"({row['q1'] / 1000:.2f}-{row['q3'] / 1000:.2f}) |"
        )
    return "\n".join(lines)


def run(
    output: Path, keypoints: int = 2048, num_pairs: int = 3, repeats: int = 11, command: str = ""
) -> Path:
    result = {
        "keypoints": keypoints,
        "num_pairs": num_pairs,
        "repeats": repeats,
        "matching": benchmark_matching(photo_pairs(num_pairs, keypoints), repeats),
        "extraction": benchmark_extraction(repeats),
    }
    body = render_report(result, command, machine_info("cpu"))
    logger.info("\n%s", body)
    return write_block(output, BEGIN, END, body, "# Benchmarks")


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keypoints", type=int, default=2048)
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=11)
    parser.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    parser.add_argument("--output", type=Path, default=Path("docs/benchmarks.md"))
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    command = shlex.join(["python", "-m", "mambaglue_loc.benchmark.released", *sys.argv[1:]])
    return run(args.output, args.keypoints, args.pairs, args.repeats, command)


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    main()
