"""One measurement of the throughput benchmark, in a process of its own (run by file path).

    python PATH/_throughput_worker.py JSON_TASK   ->  one JSON line on stdout

It imports `mambaglue_loc` from whichever checkout is first on `sys.path` (the benchmark sets
PYTHONPATH to this checkout or to the `--baseline` one), so it uses only what every version of
the package has: `matching.match_features` and `pipelines.aachen.run`. Threads come from the
environment (OMP_NUM_THREADS) and `torch.set_num_threads`, set before anything runs.
Task kinds: `match` (seconds of one `match_features` call into a fresh file, and the peak RSS of
the process) and `pipeline` (the timings `pipelines.aachen.run` returns).
"""

import json
import resource
import sys
import time
from pathlib import Path


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _cpu_seconds() -> float:
    """CPU time of all threads of this process (user + system): less noisy than wall time on a
    shared machine, but blind to the work of other processes (Ray workers)."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _match(task: dict) -> dict:
    from mambaglue_loc import matching

    matches = Path(task["matches"])
    for stale in (matches, matches.with_name(matches.name + ".partial")):
        stale.unlink(missing_ok=True)
    pairs = [tuple(p) for p in json.loads(Path(task["pairs"]).read_text())]
    rss_before = _rss_mb()
    cpu = _cpu_seconds()
    start = time.perf_counter()
    matching.match_features(
        task["conf"], pairs, task["features"], matches=matches, **task.get("kwargs", {})
    )
    seconds = time.perf_counter() - start
    cpu = _cpu_seconds() - cpu
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    if not task.get("keep"):
        matches.unlink()
    return {
        "seconds": seconds,
        "cpu_seconds": cpu,
        "pairs": len(pairs),
        "rss_before_mb": rss_before,
        "peak_mb": peak,
    }


def _pipeline(task: dict) -> dict:
    from pipelines import aachen

    out = aachen.run(task["matcher"], Path(task["dataset"]), Path(task["outputs"]))
    return {"timings": out["timings"], "recall": out.get("recall")}


def main() -> None:
    task = json.loads(sys.argv[1])
    import torch

    torch.set_num_threads(task["threads"])
    result = {"match": _match, "pipeline": _pipeline}[task["kind"]](task)
    print(json.dumps({"result": result, "threads": torch.get_num_threads()}))


if __name__ == "__main__":
    main()
