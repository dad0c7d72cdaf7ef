"""Throughput of matching and the pipeline: pairs/s, Ray workers, peak memory, steps (#37, #41).

    python -m mambaglue_loc.benchmark.throughput [--sections pairs ray memory pipeline]
        [--baseline PATH] [--repeats 3] [--threads 2] [--max-pairs N] [--quick]
        [--workdir outputs/throughput] [--output docs/throughput.md]

Every measurement runs in a fresh process (`_throughput_worker.py`, with OMP_NUM_THREADS and
`torch.set_num_threads` set), so threads, allocator state and peak RSS belong to it alone.
- pairs: pairs/s of `match_features` for mambaglue and lightglue on the default scene's query
  pairs (VLAD retrieval, as the pipeline makes them), for this checkout and, with `--baseline`,
  another checkout (e.g. `git worktree add /tmp/base 86aae86`). The variants of a repeat run
  one after another, in alternating order, and ratios are the median of per-repeat ratios, so
  the drift of a shared machine between repeats cancels.
- ray: one process with `--threads` threads against `ray_address="local"` with 1 and 2 workers
  of 1 thread (skipped, with a message, when `match_features` has no `ray_address`).
- memory: peak RSS of `match_features` on 1k and 10k random distinct pairs of 160 images of
  the `large` scene, NN-ratio and MambaGlue (`--memory-keypoints` for MambaGlue's features).
- pipeline: `pipelines.aachen.run` on the default and the `large` scene, its time by step.
Scenes, features and finished measurements are kept in `--workdir` (results.json, keyed by the
checkout's commit), so an interrupted run resumes; the report is rebuilt from all of them.
"""

from __future__ import annotations

import argparse
import hashlib
import inspect
import json
import logging
import os
import platform
import shlex
import shutil
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from .. import io, pairs
from ..extraction import extract_features
from ..presets import load_preset
from ..synthetic import confs as scene_confs
from ..synthetic import default_conf as default_scene_conf
from ..synthetic import generate_scene
from .latency import cpu_flags, cpu_kind, cpu_model, cpu_paths

logger = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[2]  # this checkout
WORKER = Path(__file__).with_name("_throughput_worker.py")
SECTIONS = ("pairs", "ray", "memory", "pipeline")
QUERY_LISTS = (
    "queries/day_time_queries_with_intrinsics.txt",
    "queries/night_time_queries_with_intrinsics.txt",
)
default_conf = {
    "sections": list(SECTIONS),
    "repeats": 3,
    "threads": 2,
    "max_pairs": None,  # None: all query pairs of the default scene
    "matchers": ["mambaglue", "lightglue"],
    "ray_matcher": "mambaglue",
    "memory_pairs": [1000, 10000],
    "memory_images": 160,
    "memory_matchers": ["nn-ratio", "mambaglue"],
    "memory_keypoints": None,  # None: the extractor's 2048; fewer makes MambaGlue's rows fast
    "pipeline_matchers": ["nn-ratio"],
    "scenes": {"pairs": "default", "memory": "large", "pipeline": ["default", "large"]},
}
quick_conf = {  # a CI-size smoke test on the tiny scene: structure, not figures
    "sections": ["pairs", "memory"],  # the tiny scene is too small to triangulate
    "repeats": 2,
    "max_pairs": 8,
    "memory_pairs": [10, 40],
    "memory_images": 12,
    "memory_matchers": ["nn-ratio"],
    "scenes": {"pairs": "tiny", "memory": "tiny", "pipeline": ["tiny"]},
}


# ---------------------------------------------------------------------------------------------
# Inputs: scenes, features, pairs (made once in the workdir).
# ---------------------------------------------------------------------------------------------
def scene(workdir: Path, name: str) -> Path:
    """The synthetic scene `name` (a conf of the generator), seed 0, generated once: a folder
    whose summary has the final counts and this conf is complete (skips rebuilding the scene)."""
    root = workdir / f"scene-{name}"
    summary = root / "scene.json"
    if summary.exists():
        done = json.loads(summary.read_text())
        conf = json.loads(json.dumps({**default_scene_conf, **scene_confs[name]}))
        if "counts" in done and done.get("seed") == 0 and done.get("conf") == conf:
            return root
    return generate_scene(root, seed=0, **scene_confs[name])


def image_names(dataset: Path) -> tuple[list[str], list[str]]:
    """(database names, query names) of a synthetic scene."""
    db = sorted(
        p.relative_to(dataset / "images_upright").as_posix()
        for p in (dataset / "images_upright" / "db").glob("*.jpg")
    )
    queries = [n for q in QUERY_LISTS for n, _ in io.parse_queries_with_intrinsics(dataset / q)]
    return db, queries


def features(workdir: Path, name: str, max_keypoints: int | None = None) -> Path:
    """SIFT features (the pipeline's extractor preset) of every image of scene `name`."""
    dataset = scene(workdir, name)
    conf = load_preset("extractors", "sift")
    suffix = ""
    if max_keypoints:
        conf["model"]["max_keypoints"] = max_keypoints
        suffix = f"-{max_keypoints}"
    db, queries = image_names(dataset)
    path = workdir / f"feats-{name}-sift{suffix}.h5"
    return extract_features(
        conf, dataset / "images_upright", image_list=db + queries, feature_path=path
    )


def query_pairs(workdir: Path, name: str) -> Path:
    """The pipeline's query pairs of scene `name`: VLAD retrieval of `num_loc` database images."""
    conf = load_preset("pipelines", "aachen")
    path = workdir / f"pairs-query-{name}.txt"
    if not path.exists():
        db, queries = image_names(scene(workdir, name))
        pairs.pairs_from_retrieval(
            features(workdir, name),
            path,
            conf["num_loc"],
            query_list=queries,
            db_list=db,
            **conf["retrieval"],
        )
    return path


def random_pairs(names: list[str], count: int, seed: int = 0) -> list[tuple[str, str]]:
    """`count` distinct unordered pairs of `names`, drawn without replacement (seeded)."""
    i, j = np.triu_indices(len(names), 1)
    if count > len(i):
        raise ValueError(f"{len(names)} images have only {len(i)} distinct pairs, not {count}")
    pick = np.sort(np.random.default_rng(seed).choice(len(i), count, replace=False))
    return [(names[i[k]], names[j[k]]) for k in pick]


def pairs_file(workdir: Path, tag: str, pair_list: list[tuple[str, str]]) -> Path:
    """A JSON list of pairs for the workers (written once)."""
    path = workdir / "pairs" / f"{tag}.json"
    if not path.exists():
        io.write_text_atomic(path, json.dumps(pair_list))
    return path


# ---------------------------------------------------------------------------------------------
# Running workers, caching their results.
# ---------------------------------------------------------------------------------------------
def checkout_id(path: Path) -> str:
    """The cache key of a checkout: a hash of the code that is measured (its package and
    pipelines, this benchmark's report code aside), so a rerun after a commit that does not
    touch them reuses the measurements, and any change to them measures again."""
    digest = hashlib.sha1()
    files = sorted(p for d in ("mambaglue_loc", "pipelines") for p in (path / d).rglob("*.py"))
    for file in files:
        if file.resolve() != Path(__file__).resolve():
            digest.update(file.relative_to(path).as_posix().encode() + file.read_bytes())
    return digest.hexdigest()[:12]


def describe_checkout(path: Path) -> str:
    """`path @ commit[+changes]`, for the report."""
    git = ["git", "-C", str(path)]
    try:
        head = subprocess.run(
            git + ["rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            git + ["status", "--porcelain", "--", "mambaglue_loc", "pipelines"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return f"{path} (not a git checkout)"
    return f"{path} @ {head}" + (" + uncommitted changes" if dirty else "")


def run_worker(task: dict, checkout: Path, threads: int, timeout: float | None = None) -> dict:
    """Run one task in a fresh process importing `checkout`'s package; its JSON result."""
    env = {
        **os.environ,
        "PYTHONPATH": str(checkout),
        "OMP_NUM_THREADS": str(threads),
        "MKL_NUM_THREADS": str(threads),
    }
    task = {**task, "threads": threads}
    proc = subprocess.run(
        [sys.executable, str(WORKER), json.dumps(task)],
        cwd=checkout,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    if proc.returncode != 0:
        raise RuntimeError(
            f"Benchmark worker failed in {checkout} on {task['kind']} task "
            f"(exit {proc.returncode}):\n{proc.stderr[-3000:]}"
        )
    return json.loads(proc.stdout.strip().splitlines()[-1])["result"]


class Results:
    """Finished measurements in `workdir/results.json`, saved after each one (resumable). With
    `fresh`, what this run asks for is measured again (the file keeps the other sections'
    results); with `measure=False` nothing is measured: a missing result is None and its row is
    left out."""

    def __init__(self, path: Path, fresh: bool = False, measure: bool = True):
        self.path = path
        self.fresh, self.measure = fresh, measure
        self.measured: set[str] = set()  # in this run
        self.data: dict[str, dict] = json.loads(path.read_text()) if path.exists() else {}

    def get(self, key: str, measure) -> dict | None:
        redo = self.fresh and self.measure and key not in self.measured
        if key in self.data and not redo:
            return self.data[key]
        if not self.measure:
            logger.info("Not measured yet, left out: %s", key)
            return None
        self.data[key] = measure()
        self.measured.add(key)
        io.write_text_atomic(self.path, json.dumps(self.data, indent=1))
        return self.data[key]


def match_task(matcher: str, pairs: Path, feats: Path, matches: Path, **kwargs) -> dict:
    """A worker task: one `match_features` call (with `kwargs`) into a fresh `matches`."""
    return {
        "kind": "match",
        "conf": matcher,
        "pairs": str(pairs),
        "features": str(feats),
        "matches": str(matches),
        "kwargs": kwargs,
    }


def interleaved(variants: dict[str, dict], repeats: int, results: Results, section: str) -> dict:
    """Each variant's worker results per repeat, the variants of a repeat run one after another
    in alternating order (so a drift of the machine's load hits all of them alike)."""
    runs: dict[str, list[dict]] = {name: [] for name in variants}
    names = list(variants)
    for repeat in range(repeats):
        for name in names if repeat % 2 == 0 else names[::-1]:
            v = variants[name]
            key = f"{section}|{name}|{v['id']}|{v['task_key']}|{repeat}"
            logger.info("%s: %s, repeat %d/%d", section, name, repeat + 1, repeats)
            got = results.get(key, lambda v=v: run_worker(v["task"], v["checkout"], v["threads"]))
            runs[name].append(got)
    return {name: got for name, got in runs.items() if None not in got}


def per_repeat_ratio(runs: list[dict], reference: list[dict], key: str = "seconds") -> float:
    """Median over repeats of (pairs/s of a variant / pairs/s of the reference in that repeat)."""
    return float(np.median([r[key] / v[key] for v, r in zip(runs, reference, strict=True)]))


def rate_row(variant: str, runs: list[dict], reference: str, all_runs: dict) -> dict:
    """pairs/s of a variant (median over repeats) and its per-repeat ratios to `reference`, by
    wall time and by the process's CPU time."""
    pairs = runs[0]["pairs"]
    ref = all_runs.get(reference)
    return {
        "variant": variant,
        "pairs": pairs,
        "seconds": [r["seconds"] for r in runs],
        "cpu_seconds": [r["cpu_seconds"] for r in runs],
        "pairs_per_s": float(np.median([pairs / r["seconds"] for r in runs])),
        "reference": reference,
        "ratio": per_repeat_ratio(runs, ref) if ref else None,
        "cpu_ratio": per_repeat_ratio(runs, ref, "cpu_seconds") if ref else None,
    }


# ---------------------------------------------------------------------------------------------
# Sections.
# ---------------------------------------------------------------------------------------------
def section_pairs(conf: dict, workdir: Path, results: Results, checkouts: dict) -> dict:
    """pairs/s of each matcher in each checkout; ratios vs the baseline (or vs lightglue)."""
    name = conf["scenes"]["pairs"]
    pair_list = io.parse_pairs(query_pairs(workdir, name))[: conf["max_pairs"]]
    pfile = pairs_file(workdir, f"query-{name}-{len(pair_list)}", pair_list)
    feats = features(workdir, name)
    variants = {}
    for label, (path, cid) in checkouts.items():
        for matcher in conf["matchers"]:
            task = match_task(matcher, pfile, feats, workdir / "matches" / f"{label}-{matcher}.h5")
            variants[f"{matcher} ({label})"] = {
                "task": task,
                "checkout": path,
                "threads": conf["threads"],
                "id": cid,
                "task_key": f"{pfile.name}|{conf['threads']}",
            }
    runs = interleaved(variants, conf["repeats"], results, "pairs")
    rows = []
    for variant, got in runs.items():
        matcher, label = variant[:-1].split(" (")
        baseline = "baseline" in checkouts
        reference = f"{matcher} (baseline)" if baseline else f"lightglue ({label})"
        rows.append(rate_row(variant, got, reference, runs))
    agreement = {}
    if "baseline" in checkouts:
        for matcher in conf["matchers"]:
            key = "|".join(["agreement", matcher, *(c[1] for c in checkouts.values()), pfile.name])
            got = results.get(
                key, lambda m=matcher: match_agreement(m, pfile, feats, workdir, checkouts, conf)
            )
            if got is not None:
                agreement[matcher] = got
    return {
        "scene": name,
        "threads": conf["threads"],
        "repeats": conf["repeats"],
        "rows": rows,
        "agreement": agreement,
    }


def match_agreement(
    matcher: str, pair_file: Path, feats: Path, workdir: Path, checkouts: dict, conf: dict
) -> dict:
    """How far this checkout's matches are the baseline's: one run of each, then, over all
    pairs, the keypoints of image 0 matched by either run and the share of them that both
    match to the same keypoint (issue 41's tolerance: at least 98%)."""
    files = {}
    for label, (path, _) in checkouts.items():
        files[label] = workdir / "matches" / f"agree-{label}-{matcher}.h5"
        task = match_task(matcher, pair_file, feats, files[label])
        run_worker({**task, "keep": True}, path, conf["threads"])
    either = same = 0
    for name0, name1 in json.loads(pair_file.read_text()):
        this, base = (io.read_matches(files[k], name0, name1)[0] for k in ("this", "baseline"))
        this_map, base_map = dict(this.tolist()), dict(base.tolist())
        matched = this_map.keys() | base_map.keys()
        either += len(matched)
        same += sum(this_map.get(i) == base_map.get(i) for i in matched)
    return {"matched_by_either": either, "identical": same}


def ray_support() -> set[str]:
    """The keyword arguments of this checkout's `match_features` among the Ray ones."""
    from ..matching import match_features

    wanted = {"ray_address", "workers", "threads_per_worker"}
    return wanted & set(inspect.signature(match_features).parameters)


def section_ray(conf: dict, workdir: Path, results: Results, checkouts: dict) -> dict:
    """One process of `threads` threads vs Ray `local` with 1 and 2 workers of 1 thread each."""
    supported = ray_support()
    if not {"ray_address", "workers"} <= supported:
        message = "match_features has no ray_address/workers in this checkout"
        logger.warning(message)
        return {"skipped": message}
    name = conf["scenes"]["pairs"]
    pair_list = io.parse_pairs(query_pairs(workdir, name))[: conf["max_pairs"]]
    pfile = pairs_file(workdir, f"query-{name}-{len(pair_list)}", pair_list)
    path, cid = checkouts["this"]
    feats = features(workdir, name)
    variants = {}
    setups = [(f"1 process x {conf['threads']} threads", {}, conf["threads"])]
    for workers in (1, 2):
        kwargs = {"ray_address": "local", "workers": workers}
        if "threads_per_worker" in supported:
            kwargs["threads_per_worker"] = 1
        setups.append((f"Ray local, {workers} worker(s) x 1 thread", kwargs, 1))
    for label, kwargs, threads in setups:
        matches = workdir / "matches" / f"ray-{label}.h5"
        task = match_task(conf["ray_matcher"], pfile, feats, matches, **kwargs)
        variants[label] = {
            "task": task,
            "checkout": path,
            "threads": threads,
            "id": cid,
            "task_key": f"{pfile.name}",
        }
    runs = interleaved(variants, conf["repeats"], results, "ray")
    rows = [rate_row(label, got, setups[0][0], runs) for label, got in runs.items()]
    return {"scene": name, "matcher": conf["ray_matcher"], "repeats": conf["repeats"], "rows": rows}


def section_memory(conf: dict, workdir: Path, results: Results, checkouts: dict) -> dict:
    """Peak RSS of one `match_features` process per (checkout, matcher, pair count)."""
    name = conf["scenes"]["memory"]
    db, queries = image_names(scene(workdir, name))
    names = (db + queries)[: conf["memory_images"]]
    rows = []
    for matcher in conf["memory_matchers"]:
        keypoints = conf["memory_keypoints"] if matcher == "mambaglue" else None
        feats = features(workdir, name, keypoints)
        for count in conf["memory_pairs"]:
            pfile = pairs_file(
                workdir, f"random-{name}-{len(names)}-{count}", random_pairs(names, count)
            )
            for label, (path, cid) in checkouts.items():
                task = match_task(matcher, pfile, feats, workdir / "matches" / f"memory-{label}.h5")
                key = f"memory|{label}|{cid}|{matcher}|{feats.name}|{pfile.name}|{conf['threads']}"
                logger.info("memory: %s, %s, %d pairs", label, matcher, count)
                got = results.get(key, lambda t=task, p=path: run_worker(t, p, conf["threads"]))
                if got is None:
                    continue
                rows.append(
                    {
                        "checkout": label,
                        "matcher": matcher,
                        "pairs": count,
                        "keypoints": keypoints or 2048,
                        **got,
                    }
                )
    for row in rows:
        first = next(
            r for r in rows if (r["checkout"], r["matcher"]) == (row["checkout"], row["matcher"])
        )
        row["vs_first"] = row["peak_mb"] / first["peak_mb"]
    return {"scene": name, "images": len(names), "threads": conf["threads"], "rows": rows}


def section_pipeline(conf: dict, workdir: Path, results: Results, checkouts: dict) -> dict:
    """Wall time of each step of `pipelines.aachen.run` per scene, from empty outputs."""
    path, cid = checkouts["this"]
    runs = []
    for name in conf["scenes"]["pipeline"]:
        dataset = scene(workdir, name)
        db, queries = image_names(dataset)
        for matcher in conf["pipeline_matchers"]:
            outputs = workdir / "pipeline" / f"{name}-{matcher}"

            def measure(outputs=outputs, matcher=matcher, dataset=dataset) -> dict:
                shutil.rmtree(outputs, ignore_errors=True)
                task = {
                    "kind": "pipeline",
                    "matcher": matcher,
                    "dataset": str(dataset),
                    "outputs": str(outputs),
                }
                return run_worker(task, path, conf["threads"])

            got = results.get(f"pipeline|{cid}|{name}|{matcher}|{conf['threads']}", measure)
            if got is None:
                continue
            runs.append(
                {
                    "scene": name,
                    "images": len(db) + len(queries),
                    "db": len(db),
                    "queries": len(queries),
                    "matcher": matcher,
                    **got,
                }
            )
    return {"threads": conf["threads"], "runs": runs}


# ---------------------------------------------------------------------------------------------
# Report.
# ---------------------------------------------------------------------------------------------
def machine() -> dict[str, str]:
    """CPU model, the vector/matrix flags that matter for torch, the kernels this checkout runs,
    cores, load, date."""
    return {
        "CPU": cpu_model(),
        "flags": cpu_flags(),
        "CPU paths (this checkout)": cpu_paths(),
        "cores": str(os.cpu_count()),
        "python": platform.python_version(),
        "load average (1 min) at start": f"{os.getloadavg()[0]:.1f}",
    }


def rate_line(row: dict, with_cpu: bool = False) -> str:
    """A table line of `rate_row`'s figures (ratios blank where there is no reference)."""

    def ratio(value: float | None) -> str:
        return "" if value is None else f"{value:.2f}x"

    cells = [row["variant"], f"{row['pairs_per_s']:.2f}"]
    cells += [", ".join(f"{x:.1f}" for x in row["seconds"]), ratio(row["ratio"])]
    if with_cpu:
        cells += [", ".join(f"{x:.1f}" for x in row["cpu_seconds"]), ratio(row["cpu_ratio"])]
    return "| " + " | ".join(cells) + " |"


def markers() -> tuple[str, str]:
    """The generated block's markers: one block per CPU kind (`latency.cpu_kind`)."""
    key = ":".join(["throughput", *filter(None, [cpu_kind()])])
    return f"<!-- {key}:begin -->", f"<!-- {key}:end -->"


def render(report: dict) -> str:
    """The generated block: machine and command, then one table per section with results."""
    lines = [
        "Made by `mambaglue_loc/benchmark/throughput.py` (see its "
        "docstring for what each section measures). Regenerate with the command below.",
        "",
    ]
    info = report["machine"]
    lines += [f"- Command: `{report['command']}`", f"- Date: {report['date']}"]
    lines += [f"- {k}: {v}" for k, v in info.items()]
    lines += [f"- Checkouts: {', '.join(f'{k} = {v}' for k, v in report['checkouts'].items())}"]
    if report.get("note"):
        lines += [f"- Note: {report['note']}"]
    s = {k: v for k, v in report["sections"].items() if v.get("rows", v.get("runs", 1))}
    if "pairs" in s:
        p = s["pairs"]
        lines += [
            "",
            "### Pairs per second of match_features",
            "",
            f"The `{p['scene']}` scene's query pairs ({p['rows'][0]['pairs']} pairs), "
            f"{p['threads']} threads, {p['repeats']} interleaved repeats; ratio = median "
            "over repeats of pairs/s / the reference's pairs/s in the same repeat.",
            "",
            "| variant | pairs/s (median) | wall s per run | ratio | CPU s per run | CPU ratio "
            "| vs |",
            "|---|---|---|---|---|---|---|",
        ]
        lines += [rate_line(r, with_cpu=True) + f" {r['reference']} |" for r in p["rows"]]
        for matcher, a in p.get("agreement", {}).items():
            share = a["identical"] / max(a["matched_by_either"], 1)
            lines += [
                "",
                f"Matches of {matcher}, this vs the baseline (one run each): "
                f"{share:.1%} of the {a['matched_by_either']} keypoints of image 0 matched by "
                "either run have the same match in both.",
            ]
    if "ray" in s:
        r = s["ray"]
        lines += ["", "### One process vs Ray workers", ""]
        if "skipped" in r:
            lines.append(f"Skipped: {r['skipped']}.")
        else:
            lines += [
                f"`{r['matcher']}` on the `{r['scene']}` scene's query pairs, "
                f"{r['repeats']} interleaved repeats; ratio vs the one-process row.",
                "",
                "| variant | pairs/s (median) | wall s per run | ratio |",
                "|---|---|---|---|",
            ]
            lines += [rate_line(row) for row in r["rows"]]
    if "memory" in s:
        m = s["memory"]
        lines += [
            "",
            "### Peak memory of match_features",
            "",
            f"Random distinct pairs of {m['images']} images of the `{m['scene']}` scene, "
            f"one process each, {m['threads']} threads; peak RSS of the whole process "
            "(`ru_maxrss`, what `/usr/bin/time -v` reports), RSS after imports before "
            "the call, and the peak relative to the fewest-pairs row.",
            "",
            "| checkout | matcher | keypoints | pairs | peak RSS (MiB) | RSS before (MiB) | "
            "vs fewest pairs | s |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in m["rows"]:
            lines.append(
                f"| {r['checkout']} | {r['matcher']} | {r['keypoints']} | {r['pairs']} | "
                f"{r['peak_mb']:.0f} | {r['rss_before_mb']:.0f} | {r['vs_first']:.2f} | "
                f"{r['seconds']:.0f} |"
            )
    if "pipeline" in s:
        runs = s["pipeline"]["runs"]
        steps = list(dict.fromkeys(k for run in runs for k in run["timings"]))
        head = [f"{r['scene']} ({r['db']} db + {r['queries']} q), {r['matcher']}" for r in runs]
        lines += [
            "",
            "### Pipeline wall time by step (s)",
            "",
            f"`pipelines.aachen.run` from empty outputs, {s['pipeline']['threads']} threads.",
            "",
            "| step | " + " | ".join(head) + " |",
            "|---" * (len(runs) + 1) + "|",
        ]
        for step in steps:
            cells = [
                f"{run['timings'][step]:.1f}" if step in run["timings"] else "" for run in runs
            ]
            lines.append(f"| {step} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


SECTION_FUNCS = {
    "pairs": section_pairs,
    "ray": section_ray,
    "memory": section_memory,
    "pipeline": section_pipeline,
}


def run_benchmark(
    conf: dict,
    workdir: Path,
    output: Path,
    command: str,
    baseline: Path | None = None,
    fresh: bool = False,
    measure: bool = True,
    note: str | None = None,
) -> dict:
    """Measure the chosen sections (reusing finished measurements), write `output`; the report."""
    conf = {**default_conf, **conf}
    workdir.mkdir(parents=True, exist_ok=True)
    results = Results(workdir / "results.json", fresh, measure)
    checkouts = {"this": (ROOT, checkout_id(ROOT))}
    if baseline is not None:
        if not (Path(baseline) / "mambaglue_loc" / "matching.py").exists():
            raise FileNotFoundError(f"--baseline {baseline} is not a mambaglue-loc checkout")
        checkouts["baseline"] = (Path(baseline).resolve(), checkout_id(Path(baseline)))
    report = {
        "command": command,
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": machine(),
        "checkouts": {k: f"{describe_checkout(v[0])}, code {v[1]}" for k, v in checkouts.items()},
        "note": note,
        "sections": {},
    }
    for section in conf["sections"]:
        start = time.perf_counter()
        report["sections"][section] = SECTION_FUNCS[section](conf, workdir, results, checkouts)
        logger.info("Section %s done in %.0f s", section, time.perf_counter() - start)
    report["machine"]["load average (1 min) at end"] = f"{os.getloadavg()[0]:.1f}"
    io.write_block(output, *markers(), render(report), "# Throughput")
    io.write_text_atomic(workdir / "report.json", json.dumps(report, indent=1))
    logger.info("Wrote %s", output)
    return report


def main(argv: list[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sections", nargs="+", choices=SECTIONS, help="default: all")
    parser.add_argument("--baseline", type=Path, help="another checkout, e.g. of 86aae86")
    parser.add_argument("--repeats", type=int, default=default_conf["repeats"])
    parser.add_argument("--threads", type=int, default=default_conf["threads"])
    parser.add_argument("--max-pairs", type=int, help="only the first N query pairs")
    parser.add_argument("--matchers", nargs="+", default=default_conf["matchers"])
    parser.add_argument("--memory-matchers", nargs="+", default=default_conf["memory_matchers"])
    parser.add_argument("--memory-pairs", type=int, nargs="+", default=default_conf["memory_pairs"])
    parser.add_argument("--memory-keypoints", type=int, help="MambaGlue's memory rows (2048)")
    parser.add_argument("--pipeline-matchers", nargs="+", default=default_conf["pipeline_matchers"])
    parser.add_argument(
        "--pipeline-scenes",
        nargs="+",
        choices=["default", "large"],
        help="default: both (MambaGlue on `large` takes about 20 min)",
    )
    parser.add_argument("--quick", action="store_true", help="tiny scene, CI-size smoke test")
    parser.add_argument(
        "--fresh", action="store_true", help="measure again what this run asks for"
    )
    parser.add_argument(
        "--report-only", action="store_true", help="measure nothing: report what is finished"
    )
    parser.add_argument("--note", help="a line for the report, e.g. that the machine was shared")
    parser.add_argument("--workdir", type=Path, default=Path("outputs/throughput"))
    parser.add_argument("--output", type=Path, default=Path("docs/throughput.md"))
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.threads < 1:
        parser.error("--repeats and --threads must be positive")
    conf = {
        "repeats": args.repeats,
        "threads": args.threads,
        "max_pairs": args.max_pairs,
        "matchers": args.matchers,
        "memory_matchers": args.memory_matchers,
        "memory_pairs": args.memory_pairs,
        "memory_keypoints": args.memory_keypoints,
        "pipeline_matchers": args.pipeline_matchers,
    }
    if args.pipeline_scenes:
        conf["scenes"] = {**default_conf["scenes"], "pipeline": args.pipeline_scenes}
    if args.quick:
        conf.update(quick_conf)
    if args.sections:
        conf["sections"] = args.sections
    command = shlex.join(["python", "-m", "mambaglue_loc.benchmark.throughput", *argv])
    return run_benchmark(
        conf,
        args.workdir.resolve(),  # the workers of a baseline checkout run in its folder
        args.output,
        command,
        args.baseline,
        args.fresh,
        not args.report_only,
        args.note,
    )


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    main()
