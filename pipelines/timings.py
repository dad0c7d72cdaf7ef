"""The step timings both pipelines log and keep in `timings.json`, which the report shows."""

from __future__ import annotations

import contextlib
import json
import logging
import time
from collections.abc import Iterator
from pathlib import Path

from mambaglue_loc.io import write_text_atomic

logger = logging.getLogger("pipelines")

KEPT_RUNS = 20


@contextlib.contextmanager
def timed(step: str, timings: dict[str, float]) -> Iterator[None]:
    """Log the start and duration of a step and record it in `timings`."""
    logger.info("== %s", step)
    start = time.perf_counter()
    yield
    timings[step] = time.perf_counter() - start
    logger.info("== %s done in %.1f s", step, timings[step])


def record_timings(path: Path, pipeline: str, run: str, timings: dict[str, float]) -> Path:
    """Append one run's step timings to `path` (the last `KEPT_RUNS` are kept), for the report."""
    runs = json.loads(path.read_text())["runs"] if path.exists() else []
    finished = time.strftime("%Y-%m-%d %H:%M:%S")
    runs.append({"pipeline": pipeline, "run": run, "finished": finished, "steps": timings})
    return write_text_atomic(path, json.dumps({"runs": runs[-KEPT_RUNS:]}, indent=1))
