"""Two runs on one output, and a full disk: real processes, real locks, a real file size limit."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from crash_outputs import h5_content

from mambaglue_loc import io
from mambaglue_loc.extraction import extract_features
from mambaglue_loc.lock import LockedError, lock_path, locked
from mambaglue_loc.matching import match_features
from mambaglue_loc.synthetic import confs as scene_confs
from mambaglue_loc.synthetic import generate_scene
from pipelines import aachen

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}

HOLDING_WRITER = """
import sys, time, numpy as np
from mambaglue_loc import io
with io.H5Writer(sys.argv[1]) as w:
    print("ready", flush=True)
    time.sleep(float(sys.argv[2]))
"""


def hold_writer(path: Path, seconds: float = 120) -> subprocess.Popen:
    """A process with an H5Writer open on `path` (as a running step has), for `seconds`."""
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLDING_WRITER, str(path), str(seconds)],
        stdout=subprocess.PIPE,
        env=ENV,
    )
    assert proc.stdout.readline().strip() == b"ready"
    return proc


def kill(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGKILL)
    proc.wait()


def small_features(path: Path, names=("a.jpg", "b.jpg")) -> Path:
    rng = np.random.default_rng(0)
    with io.H5Writer(path) as writer:
        for name in names:
            io.write_features(writer, name, {
                "keypoints": rng.uniform(0, 99, (20, 2)).astype(np.float32),
                "descriptors": rng.random((128, 20)).astype(np.float32),
                "scores": np.ones(20, np.float32),
                "image_size": np.array([100, 100]),
            })  # fmt: skip
    return path


def test_second_matcher_on_the_same_file_stops_naming_the_lock_and_pid(tmp_path):
    features = small_features(tmp_path / "feats.h5")
    pairs = io.write_pairs(tmp_path / "pairs.txt", [("a.jpg", "b.jpg")])
    matches = tmp_path / "matches.h5"
    holder = hold_writer(matches)
    try:
        for _ in range(2):  # the second time without torch's first import: at once, no wait
            start = time.monotonic()
            with pytest.raises(LockedError) as e:
                match_features("nn-ratio", pairs, features, matches=matches)
        assert time.monotonic() - start < 2
        assert f"process {holder.pid}" in str(e.value) and "matches.h5.lock" in str(e.value)
        images = tmp_path / "images"
        images.mkdir()
        cv2.imwrite(str(images / "a.png"), np.zeros((8, 8), np.uint8))
        holder2 = hold_writer(tmp_path / "feats2.h5")
        try:
            with pytest.raises(LockedError, match=f"process {holder2.pid}"):
                extract_features("sift", images, feature_path=tmp_path / "feats2.h5")
        finally:
            kill(holder2)
    finally:
        kill(holder)
    # SIGKILLed: the OS released the lock, its stale file does not block the next writer.
    assert lock_path(matches).exists()
    match_features("nn-ratio", pairs, features, matches=matches)
    assert io.read_matches(matches, "a.jpg", "b.jpg")[0].ndim == 2
    assert not lock_path(matches).exists()  # a clean release removes it


def test_a_waiting_writer_gets_the_lock_when_the_first_one_ends(tmp_path):
    holder = hold_writer(tmp_path / "feats.h5", seconds=1.0)
    start = time.monotonic()
    with locked(tmp_path / "feats.h5", timeout=60):
        waited = time.monotonic() - start
    holder.wait()
    assert 0.3 < waited < 30 and holder.returncode == 0


def test_second_pipeline_on_one_outputs_folder(tmp_path):
    dataset = generate_scene(tmp_path / "dataset", seed=0, **scene_confs["tiny"])
    outputs = tmp_path / "outputs"
    first = subprocess.Popen(
        [sys.executable, "-m", "pipelines.aachen", "--dataset", str(dataset),
         "--outputs", str(outputs), "--num_covis", "3", "--num_loc", "2"],
        cwd=REPO, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        for line in first.stderr:  # the first run holds the folder once it logs a step
            if b"== features" in line:
                break
        with pytest.raises(LockedError, match=f"outputs is being written by process {first.pid}"):
            aachen.run("nn-ratio", dataset, outputs)
    finally:
        kill(first)
    with locked(outputs):  # the killed run's lock does not block
        pass


FILLING_WRITER = """
import resource, signal, sys, numpy as np
from mambaglue_loc import io
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG
resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[3]), int(sys.argv[3])))
try:
    if sys.argv[1] == "h5":
        with io.H5Writer(sys.argv[2]) as w:
            for i in range(1000):
                w.write(f"db/{i}.jpg", {"keypoints": np.full((50000, 2), i, np.float32)})
    else:
        io.write_text_atomic(sys.argv[2], "x" * 10_000_000)
except OSError as e:
    print(e, flush=True)
    sys.exit(3)
"""


@pytest.mark.parametrize("kind", ["h5", "text"])
def test_full_disk_keeps_the_last_complete_output(tmp_path, kind):
    path = tmp_path / ("feats.h5" if kind == "h5" else "pairs.txt")
    if kind == "h5":
        with io.H5Writer(path) as writer:
            writer.write("db/first.jpg", {"keypoints": np.zeros((10, 2), np.float32)})
        before = h5_content(path)
    else:
        io.write_text_atomic(path, "a.jpg b.jpg\n")
        before = path.read_text()
    limit = 3_000_000  # room for a few items, then EFBIG
    proc = subprocess.run(
        [sys.executable, "-c", FILLING_WRITER, kind, str(path), str(limit)],
        capture_output=True, text=True, env=ENV,
    )  # fmt: skip
    assert proc.returncode == 3, proc.stderr[-2000:]  # a clean error, no crash
    assert str(path) in proc.stdout and "too large" in proc.stdout
    if kind == "text":
        assert path.read_text() == before
        assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]  # no temporary file
        return
    assert "'db/" in proc.stdout and "feats.h5.partial, which a rerun resumes" in proc.stdout
    assert h5_content(path) == before  # the output untouched
    partial = tmp_path / "feats.h5.partial"  # closed cleanly before HDF5 hit the limit
    assert h5_content(partial)  # every dataset reads
    done = io.list_images(partial)
    assert "db/first.jpg" in done and 3 <= len(done) < 10
    with io.H5Writer(path) as writer:  # room again: the rerun resumes from it
        assert all(name in writer for name in done)
        writer.write("db/last.jpg", {"keypoints": np.zeros((1, 2), np.float32)})
    assert sorted(io.list_images(path)) == sorted([*done, "db/last.jpg"])
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]
