"""Crash anywhere, rerun, same result: the Aachen pipeline SIGKILLed at random moments.

The pipeline runs in a subprocess (its own process group) on the tiny scene; each try picks a
step and a seeded moment inside it, from the step's duration in an uninterrupted run, and
SIGKILLs the whole group then. A round is one try per step in a row on the same outputs
folder, each resuming what the previous left, then a final run. After every kill, every file a
rerun reads must pass `mambaglue_loc.check` (an unreadable `.partial` is allowed: the next
writer discards it); after the final run, every output equals the uninterrupted run's.
MAMBAGLUE_CRASH_KILLS=N sets the number of kills (CI: 8, one round; N / 8 rounds),
MAMBAGLUE_CRASH_SEED the seed; with `-s` it prints where the kills landed.
"""

import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from crash_outputs import outputs_content

from mambaglue_loc import check
from mambaglue_loc.synthetic import confs as scene_confs
from mambaglue_loc.synthetic import generate_scene

REPO = Path(__file__).resolve().parents[1]
KILLS = int(os.environ.get("MAMBAGLUE_CRASH_KILLS", "8"))
SEED = int(os.environ.get("MAMBAGLUE_CRASH_SEED", "0"))
SCENE = {**scene_confs["tiny"], "width": 320, "height": 240, "focal": 275.0, "num_db": 10}
STEPS = (
    "features",
    "database pairs",
    "database matching",
    "triangulation",
    "query retrieval",
    "query matching",
    "localization",
    "evaluation",
)
STEP_LINE = re.compile(r"== (.+?)( done in ([0-9.]+) s)?$")


class Pipeline:
    """One run of the pipeline CLI in its own process group, its step log read as it comes."""

    def __init__(self, dataset: Path, outputs: Path):
        command = [sys.executable, "-m", "pipelines.aachen", "--matcher", "nn-ratio",
                   "--dataset", str(dataset), "--outputs", str(outputs),
                   "--num_covis", "5", "--num_loc", "3"]  # fmt: skip
        env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
        self.proc = subprocess.Popen(
            command, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
            start_new_session=True,
        )  # fmt: skip
        self.started: dict[str, float] = {}
        self.durations: dict[str, float] = {}
        self.tail: list[str] = []
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        for raw in self.proc.stderr:
            line = raw.decode(errors="replace").rstrip()
            self.tail = [*self.tail[-30:], line]
            match = STEP_LINE.search(line)
            if match and match.group(2):
                self.durations[match.group(1)] = float(match.group(3))
            elif match:
                self.started[match.group(1)] = time.monotonic()

    def kill_in(self, step: str, fraction: float, reference: dict[str, float]) -> str:
        """SIGKILL the group `fraction` of the reference duration into `step`; returns the
        step it was in when killed, or 'finished'."""
        while step not in self.started and self.proc.poll() is None:
            time.sleep(0.005)
        if self.proc.poll() is None:
            delay = fraction * max(reference[step], 0.05)
            time.sleep(max(0.0, self.started[step] + delay - time.monotonic()))
        if self.proc.poll() is not None:
            return "finished"
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait()
        self.reader.join()
        running = [s for s in self.started if s not in self.durations]
        return running[-1] if running else "between steps"

    def finish(self) -> None:
        self.proc.wait()
        self.reader.join()
        assert self.proc.returncode == 0, "\n".join(self.tail)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    root = tmp_path_factory.mktemp("crash")
    dataset = generate_scene(root / "dataset", seed=0, **SCENE)
    run = Pipeline(dataset, root / "reference")
    run.finish()
    assert set(run.durations) >= set(STEPS)
    return dataset, run.durations, outputs_content(root / "reference")


def assert_rerun_inputs_valid(outputs: Path, where: str) -> None:
    report = check.check(outputs)
    assert not report.problems, f"after a kill in {where}: {report.problems}"


def test_killed_again_and_again_then_the_same_outputs(reference, tmp_path):
    """Rounds of one kill per step, in order, on one outputs folder (each try resumes what the
    previous left and is killed in the next step's work), then a final run, compared."""
    dataset, durations, expected = reference
    rng = np.random.default_rng(SEED)
    landed: Counter = Counter()
    start = time.monotonic()
    for round_ in range(-(-KILLS // len(STEPS))):
        outputs = tmp_path / f"outputs-{round_}"
        for step in STEPS[: KILLS - round_ * len(STEPS)]:
            where = Pipeline(dataset, outputs).kill_in(step, rng.uniform(0, 1.2), durations)
            landed[where] += 1
            assert_rerun_inputs_valid(outputs, where)
        Pipeline(dataset, outputs).finish()
        got = outputs_content(outputs)
        assert sorted(got) == sorted(expected)
        for name in expected:
            assert got[name] == expected[name], f"{name} differs from the uninterrupted run's"
        assert not list(outputs.glob("*.partial")) and not list(tmp_path.glob("**/*.lock"))
        shutil.rmtree(outputs)
        print(f"round {round_}: {sum(landed.values())} kills in {time.monotonic() - start:.0f} s,"
              f" landed in {dict(landed)}", flush=True)  # fmt: skip
    assert sum(n for w, n in landed.items() if w != "finished") >= KILLS // 2
