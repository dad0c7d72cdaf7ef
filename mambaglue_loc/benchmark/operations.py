"""Where a pair's time goes, per operation, against this machine's matrix-product peak (#51).

    python -m mambaglue_loc.benchmark.operations [--features sift|aliked] [--threads T]
        [--size 1024] [--mode full|exit] [--precision fp32|auto] [--repeats 5]
        [--output docs/latency.md]

Both presets (at full depth, or with the exit test and pruning as `match_features` runs them)
on the latency benchmark's pair at 1,024 keypoints (`--size`), under
torch.profiler: each group of operations' time per pair; for the linears and attention also
their FLOPs (from the recorded shapes) and GFLOP/s, against what one large fp32 matrix product
reaches here on the same threads (the practical peak: what is left above it is not there to
win), and attention fused against its two products alone at the same shapes. The table goes
between `<!-- operations:<section>:<size>:<mode>:<threads>:begin/end -->` markers of the output
(`:auto` after `<threads>` under precision auto).
"""

from __future__ import annotations

import argparse
import logging
import shlex
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile

from .. import memory
from ..io import write_block
from ..precision import autocast
from . import latency

logger = logging.getLogger(__name__)

SIZE = 1024
GROUPS = {  # aten op (or record_function) -> group; the rest: element-wise, copies, norms
    "aten::addmm": "linears",
    "aten::_scaled_dot_product_flash_attention_for_cpu": "attention (PyTorch's kernel)",
    "mambaglue::attention": "attention (native kernel)",
    "mambaglue::mamba_branch": "Mamba branch (native kernel)",
    "mambaglue::assignment_maxima": "assignment maxima (native kernel)",
    "aten::bmm": "assignment products",
    "aten::mm": "assignment products",
}
OTHER = "other (element-wise, copies, norms, softmaxes)"
MARKER = "<!-- operations:{key}:{edge} -->"


def group_of(name: str) -> str:
    """The group of an aten op or of one of our record_functions (named with a shape)."""
    return GROUPS.get(name.split(" ")[0], OTHER)


def flops(name: str, shapes: list) -> float:
    """The multiply-adds x 2 of one call, from its input shapes (our native attention: from its
    name, "mambaglue::attention BxMxNxD"); 0 where not counted."""
    if name.startswith("mambaglue::attention "):
        batch, length, keys, e = (int(x) for x in name.split(" ")[1].split("x"))
        return 2.0 * batch * length * keys * 2 * e
    if name == "aten::addmm" and len(shapes) >= 3 and len(shapes[1]) == 2:
        (m, k), (_, n) = shapes[1], shapes[2]
        return 2.0 * m * k * n
    if name in ("aten::mm", "aten::bmm") and len(shapes) >= 2:
        *batch, m, k = shapes[0]
        return 2.0 * float(np.prod(batch or [1])) * m * k * shapes[1][-1]
    if name.startswith("aten::_scaled_dot_product") and len(shapes) >= 3:
        *batch, length, e = shapes[0]
        keys, ev = shapes[1][-2], shapes[2][-1]
        return 2.0 * float(np.prod(batch)) * length * keys * (e + ev)
    return 0.0


def matmul_peak(threads: int, n: int = 2048, repeats: int = 5) -> float:
    """GFLOP/s of the best of `repeats` fp32 n x n x n products on this process's threads."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    best = min(_timed(lambda: torch.mm(a, b)) for _ in range(repeats))
    return 2.0 * n**3 / best / 1e9


def attention_parts(heads: int, size: int, head_dim: int, repeats: int = 5) -> dict[str, float]:
    """GFLOP/s of fp32 attention at one image's shape (heads x size tokens x head_dim), fused
    (PyTorch's kernel) and as its two products alone (q k^T and p v, as MKL's batched matrix
    products, the softmax left out): how fast the fused kernel could be if its softmax were free.
    """
    q, k, v = (torch.randn(1, heads, size, head_dim) for _ in range(3))
    p = torch.softmax(q @ k.transpose(-1, -2), -1)
    runs = {
        "fused": lambda: torch.nn.functional.scaled_dot_product_attention(q, k, v),
        "q k^T": lambda: q @ k.transpose(-1, -2),
        "p v": lambda: p @ v,
    }
    product = 2.0 * heads * size * size * head_dim
    rates = {}
    for name, run in runs.items():
        run()
        best = min(_timed(run) for _ in range(repeats))
        rates[name] = (2 * product if name == "fused" else product) / best / 1e9
    return rates


def _timed(run) -> float:
    start = time.perf_counter()
    run()
    return time.perf_counter() - start


def profile_model(net, data: dict, repeats: int) -> dict[str, dict[str, float]]:
    """Per group: calls, ms and GFLOP per pair, over `repeats` profiled forwards."""
    net(data)  # warm-up
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        for _ in range(repeats):
            net(data)
    groups: dict = defaultdict(lambda: {"calls": 0, "ms": 0.0, "gflop": 0.0})
    total_ms = 0.0
    for event in prof.key_averages(group_by_input_shape=True):
        ms = event.self_cpu_time_total / 1e3 / repeats
        total_ms += ms
        group = groups[group_of(event.key)]
        group["calls"] += event.count / repeats
        group["ms"] += ms
        group["gflop"] += flops(event.key, event.input_shapes) * event.count / repeats / 1e9
    gflop = sum(g["gflop"] for g in groups.values())
    groups["total"] = {"calls": 0, "ms": total_ms, "gflop": gflop}
    return dict(groups)


def render(
    results: dict,
    peak: float,
    size: int,
    mode: str,
    precision: str,
    command: str,
    info: dict[str, str],
    parts: dict[str, float] | None = None,
) -> str:
    lines = [f"Command: `{command}`", ""]
    lines += [f"- {key}: {value}" for key, value in info.items()]
    lines += [
        f"- peak: one 2,048³ fp32 matrix product here, same threads: **{peak:.0f} GFLOP/s**",
        "",
        f"{'Full depth' if mode == 'full' else 'Exit test and pruning'}, {size} keypoints per "
        f"image, precision {precision}, per pair. Profiled: the profiler's own cost inflates "
        "the small operations a little, and the presets run one after the other, not "
        "interleaved: read the shares here, the ratio in the latency table.",
        "",
        "| operation | MambaGlue ms | LightGlue ms | MambaGlue GFLOP | LightGlue GFLOP "
        "| GFLOP/s (MambaGlue) | of peak |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    mamba, light = results["mambaglue"], results["lightglue"]
    names = sorted(
        set(mamba) | set(light), key=lambda n: (n == "total", -mamba.get(n, {}).get("ms", 0))
    )
    empty = {"ms": 0.0, "gflop": 0.0}
    for name in names:
        m, g = mamba.get(name, empty), light.get(name, empty)
        rate = m["gflop"] / (m["ms"] / 1e3) if m["gflop"] and m["ms"] else None
        cells = ["–", "–"] if rate is None else [f"{rate:.0f}", f"{rate / peak:.0%}"]
        label = f"**{name}**" if name == "total" else name
        gflops = [f"{x['gflop']:.1f}" if x["gflop"] else "–" for x in (m, g)]
        lines.append(
            f"| {label} | {m['ms']:.1f} | {g['ms']:.1f} | {gflops[0]} | {gflops[1]} "
            f"| {cells[0]} | {cells[1]} |"
        )
    if parts:
        rates = ", ".join(f"{name} {rate:.0f} ({rate / peak:.0%})" for name, rate in parts.items())
        lines += [
            "",
            f"Attention at one image's shape ({size} tokens, fp32), GFLOP/s (of peak): {rates}; "
            "the fused kernel against its two products run alone as MKL's batched matrix "
            "products, without the softmax.",
        ]
    return "\n".join(lines) + "\n"


def run(
    features: str,
    threads: int | None,
    repeats: int,
    output: Path,
    command: str,
    size: int = SIZE,
    mode: str = "full",
    image_size: tuple[int, int] = latency.IMAGE_SIZE,
    scene_conf: dict | None = None,
    precision: str = "fp32",
) -> Path:
    """Profile both presets on the latency benchmark's pair and write the table to `output`;
    `precision` auto as `match_features` runs them (the native attention kernels)."""
    if threads:
        torch.set_num_threads(threads)
    memory.bound_heap()
    inputs = latency.build_inputs([size], 0, image_size, scene_conf, features)
    data = latency.model_input(inputs[size], image_size, "cpu")
    results = {}
    for preset in latency.PRESETS:
        net, _ = latency.build_model(preset, mode, features=features)  # as match_features does
        with torch.inference_mode(), autocast("cpu", precision):
            results[preset] = profile_model(net, data, repeats)
    peak = matmul_peak(torch.get_num_threads())
    heads = net.conf["num_heads"]  # the presets' attention shapes are the same
    parts = attention_parts(heads, size, net.conf["descriptor_dim"] // heads)
    key = f"{latency.section_name('cpu', features)}:{size}:{mode}:{torch.get_num_threads()}"
    key += "" if precision == "fp32" else f":{precision}"
    info = latency.machine_info("cpu", features)
    body = render(results, peak, size, mode, precision, command, info, parts)
    begin, end = (MARKER.format(key=key, edge=edge) for edge in ("begin", "end"))
    write_block(output, begin, end, body, "# Latency")
    logger.info("Wrote the operations of %s to %s", key, output)
    return output


def main(argv: list[str] | None = None) -> Path:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--features", choices=["sift", "aliked"], default="sift")
    parser.add_argument("--threads", type=int)
    parser.add_argument("--size", type=int, default=SIZE, help="keypoints per image")
    parser.add_argument("--mode", choices=list(latency.MODES), default="full")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--precision", choices=["fp32", "auto"], default="fp32")
    parser.add_argument("--output", type=Path, default=Path("docs/latency.md"))
    args = parser.parse_args(argv)
    command = shlex.join(["python", "-m", "mambaglue_loc.benchmark.operations", *argv])
    return run(
        args.features,
        args.threads,
        args.repeats,
        args.output,
        command,
        args.size,
        args.mode,
        precision=args.precision,
    )


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    main()
