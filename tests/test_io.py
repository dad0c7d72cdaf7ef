"""io.py: the HDF5 and text files of formats.md, read back with plain h5py."""

import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from mambaglue_loc import io

REPO = Path(__file__).resolve().parents[1]


def features(n: int, dim: int = 128, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "keypoints": rng.uniform(0, [319, 239], (n, 2)).astype(np.float32),
        "descriptors": rng.random((dim, n)).astype(np.float32),
        "scores": rng.random(n).astype(np.float32),
        "scales": rng.random(n).astype(np.float32),
        "oris": rng.random(n).astype(np.float32),
        "image_size": np.array([320, 240]),
        "uncertainty": 2.0,
    }


def test_names_to_pair():
    assert io.names_to_pair("db/1.jpg", "query/day/2.jpg") == "db-1.jpg/query-day-2.jpg"
    assert io.names_to_pair_old("db/1.jpg", "q/2.jpg") == "db-1.jpg_q-2.jpg"


def test_pairs_roundtrip_and_malformed_line(tmp_path):
    path = io.write_pairs(tmp_path / "pairs.txt", [("a/1.jpg", "b/2.jpg"), ("c.jpg", "d.jpg")])
    assert path.read_text() == "a/1.jpg b/2.jpg\nc.jpg d.jpg\n"
    assert io.parse_pairs(path) == [("a/1.jpg", "b/2.jpg"), ("c.jpg", "d.jpg")]
    assert io.parse_retrieval(path) == {"a/1.jpg": ["b/2.jpg"], "c.jpg": ["d.jpg"]}
    bad = tmp_path / "bad.txt"
    bad.write_text("a b\n\nc d e\n")
    with pytest.raises(ValueError, match=r"bad.txt:3"):
        io.parse_pairs(bad)
    with pytest.raises(FileNotFoundError, match="nope.txt"):
        io.parse_pairs(tmp_path / "nope.txt")


def test_atomic_output_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.txt"
    with pytest.raises(RuntimeError), io.atomic_output(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed")
    assert not target.exists() and list(tmp_path.iterdir()) == []


def test_queries_with_intrinsics(tmp_path):
    path = tmp_path / "q.txt"
    path.write_text(
        "query/day/1.jpg SIMPLE_RADIAL 640 480 500 320 240 0.01\n"
        "query/night/2.jpg PINHOLE 640 480 500 510 320 240\n"
    )
    (name0, cam0), (name1, cam1) = io.parse_queries_with_intrinsics(path)
    assert name0 == "query/day/1.jpg" and cam0.model.name == "SIMPLE_RADIAL"
    assert (cam1.width, cam1.height) == (640, 480)
    np.testing.assert_allclose(cam1.params, [500, 510, 320, 240])
    path.write_text("q.jpg PINHOLE 640\n")
    with pytest.raises(ValueError, match=r"q.txt:1"):
        io.parse_queries_with_intrinsics(path)


def test_features_layout_with_plain_h5py(tmp_path):
    path = tmp_path / "feats.h5"
    with io.H5Writer(path) as writer:
        io.write_features(writer, "db/0001.jpg", features(50))
        io.write_features(writer, "query/day/1.jpg", features(0), as_half=False)
    with h5py.File(path, "r") as f:
        assert set(f) == {"db", "query"}
        group = f["db"]["0001.jpg"]
        assert set(group) == {"keypoints", "descriptors", "scores", "scales", "oris", "image_size"}
        assert group["keypoints"].shape == (50, 2) and group["keypoints"].dtype == np.float16
        assert group["descriptors"].shape == (128, 50)
        assert group["descriptors"].dtype == np.float16
        assert group["keypoints"].attrs["uncertainty"] == 2.0
        assert list(group["image_size"][()]) == [320, 240]
        empty = f["query/day/1.jpg"]
        assert empty["keypoints"].shape == (0, 2) and empty["keypoints"].dtype == np.float32
    assert io.list_images(path) == ["db/0001.jpg", "query/day/1.jpg"]
    feats = io.read_features(path, "db/0001.jpg")
    assert feats["keypoints"].dtype == np.float32 and feats["uncertainty"] == 2.0
    np.testing.assert_allclose(feats["keypoints"], features(50)["keypoints"], atol=0.2)
    np.testing.assert_allclose(io.read_keypoints(path, "db/0001.jpg"), feats["keypoints"])


def test_missing_image_and_descriptor_dim(tmp_path):
    path = tmp_path / "feats.h5"
    with io.H5Writer(path) as writer:
        io.write_features(writer, "a.jpg", features(5, dim=64))
    with pytest.raises(KeyError, match=r"b\.jpg.*feats\.h5"):
        io.read_features(path, "b.jpg")
    with pytest.raises(KeyError, match=r"b\.jpg"):
        io.read_keypoints(path, "b.jpg")
    with pytest.raises(ValueError, match=r"a\.jpg.*64-D.*128-D"):
        io.read_features(path, "a.jpg", descriptor_dim=128)
    assert io.read_features(path, "a.jpg", descriptor_dim=64)["descriptors"].shape == (64, 5)


def test_corrupt_and_truncated_files(tmp_path):
    garbage = tmp_path / "garbage.h5"
    garbage.write_bytes(b"not an hdf5 file at all" * 100)
    with pytest.raises(io.CorruptFileError, match="garbage.h5"):
        io.list_images(garbage)
    with pytest.raises(io.CorruptFileError, match="garbage.h5"):
        io.H5Writer(garbage)
    truncated = tmp_path / "truncated.h5"
    with io.H5Writer(truncated) as writer:
        for i in range(20):
            io.write_features(writer, f"db/{i}.jpg", features(500))
    size = truncated.stat().st_size
    with open(truncated, "r+b") as f:
        f.truncate(size // 2)
    with pytest.raises(io.CorruptFileError, match="truncated.h5"):
        io.read_features(truncated, "db/19.jpg")
    with pytest.raises(FileNotFoundError, match="missing.h5"):
        io.read_features(tmp_path / "missing.h5", "a.jpg")


def test_incomplete_item_is_ignored_then_removed(tmp_path):
    path = tmp_path / "feats.h5"
    with io.H5Writer(path) as writer:
        io.write_features(writer, "db/0.jpg", features(5))
    with h5py.File(path, "a") as f:  # what a kill in the middle of an item leaves behind
        f.create_group(io.TMP_GROUP).create_dataset("keypoints", data=np.zeros((3, 2)))
    assert io.list_images(path) == ["db/0.jpg"]
    with io.H5Writer(path) as writer:
        assert "db/0.jpg" in writer
        io.write_features(writer, "db/1.jpg", features(5))
    with h5py.File(path, "r") as f:
        assert io.TMP_GROUP not in f
    assert io.list_images(path) == ["db/0.jpg", "db/1.jpg"]


KILLED_WRITER = """
import sys, time, numpy as np
from mambaglue_loc import io
with io.H5Writer(sys.argv[1]) as w:
    for i in range(100000):
        d = np.full((128, 1000), i % 7, np.float16)
        w.write(f"db/{i:05d}.jpg", {"keypoints": np.zeros((1000, 2), np.float16), "descriptors": d})
        if i == 5:
            print("ready", flush=True)
            if sys.argv[2] == "pause":
                time.sleep(600)
"""


def start_and_kill(path: Path, mode: str, delay: float) -> None:
    """Run a writer of many items into `path`, SIGKILL it `delay` s after its 6th item."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-c", KILLED_WRITER, str(path), mode], stdout=subprocess.PIPE, env=env
    )
    assert proc.stdout.readline().strip() == b"ready"
    time.sleep(delay)
    proc.send_signal(signal.SIGKILL)
    proc.wait()


def test_kill_between_items_resumes_from_the_partial_file(tmp_path):
    path = tmp_path / "feats.h5"
    start_and_kill(path, "pause", 0.2)
    assert not path.exists()  # nothing published yet: a reader never sees a file mid-run
    with io.H5Writer(path) as writer:
        for i in range(6):
            assert f"db/{i:05d}.jpg" in writer
            assert writer.fd[f"db/{i:05d}.jpg"]["descriptors"][0, 0] == i % 7
        writer.write("db/next.jpg", {"keypoints": np.zeros((1, 2))})
    assert len(io.list_images(path)) == 7 and not writer.partial.exists()


def test_kill_mid_write_never_corrupts_the_output(tmp_path):
    path = tmp_path / "feats.h5"
    with io.H5Writer(path) as writer:
        writer.write("db/first.jpg", {"keypoints": np.zeros((1, 2))})
    for delay in (0.1, 0.25, 0.4):  # kills land at different moments of writes and flushes
        start_and_kill(path, "run", delay)
        assert "db/first.jpg" in io.list_images(path)  # the last closed file, readable
        with io.H5Writer(path) as writer:  # resumes, or discards an unreadable partial
            writer.write(f"db/after-{delay}.jpg", {"keypoints": np.zeros((1, 2))})
        names = io.list_images(path)
        assert "db/first.jpg" in names and f"db/after-{delay}.jpg" in names


def test_unreadable_partial_is_discarded_for_the_last_closed_output(tmp_path, caplog):
    path = tmp_path / "feats.h5"
    with io.H5Writer(path) as writer:
        writer.write("db/first.jpg", {"keypoints": np.zeros((1, 2))})
    partial = tmp_path / "feats.h5.partial"
    partial.write_bytes(b"what a kill mid-flush can leave" * 100)
    with caplog.at_level(logging.WARNING), io.H5Writer(path) as writer:
        assert "db/first.jpg" in writer
    assert "Discarding" in caplog.text and "feats.h5.partial" in caplog.text
    assert io.list_images(path) == ["db/first.jpg"] and not partial.exists()


def test_writer_copies_the_output_only_when_it_changes_it(tmp_path):
    path = tmp_path / "feats.h5"
    with io.H5Writer(path) as writer:
        writer.write("db/first.jpg", {"keypoints": np.zeros((1, 2))})
    before = path.stat()
    with io.H5Writer(path) as writer:  # a rerun with nothing to do
        assert "db/first.jpg" in writer and not writer.partial.exists()
    after = path.stat()
    assert (after.st_ino, after.st_mtime_ns) == (before.st_ino, before.st_mtime_ns)
    with io.H5Writer(path) as writer:  # an append works on a copy until it closes
        writer.delete("db/first.jpg")
        assert writer.partial.exists() and io.list_images(path) == ["db/first.jpg"]
    assert io.list_images(path) == [] and not writer.partial.exists()


def test_matches_layout_reversed_and_old_keys(tmp_path):
    path = tmp_path / "matches.h5"
    matches0 = np.array([2, -1, 0, 1])
    with io.H5Writer(path) as writer:
        io.write_matches(writer, "db/a.jpg", "q/b.jpg", matches0, np.array([0.9, 0, 0.5, 0.7]), 3)
        io.write_matches(writer, "big0", "big1", np.array([40000, -1]), np.ones(2), 40001)
    with h5py.File(path, "r") as f:
        group = f["db-a.jpg"]["q-b.jpg"]
        assert set(group) == {"matches0", "matching_scores0"}
        assert group["matches0"].dtype == np.int16
        assert group["matching_scores0"].dtype == np.float16
        assert list(group["matches0"][()]) == [2, -1, 0, 1]
        assert f["big0/big1/matches0"].dtype == np.int32
    m, s = io.read_matches(path, "db/a.jpg", "q/b.jpg")
    np.testing.assert_array_equal(m, [[0, 2], [2, 0], [3, 1]])
    np.testing.assert_allclose(s, [0.9, 0.5, 0.7], atol=1e-3)
    m_rev, s_rev = io.read_matches(path, "q/b.jpg", "db/a.jpg")
    np.testing.assert_array_equal(m_rev, [[2, 0], [0, 2], [1, 3]])
    np.testing.assert_allclose(s_rev, s)
    # An old hloc file: '_' separator, written by plain h5py.
    old = tmp_path / "old.h5"
    with h5py.File(old, "w") as f:
        g = f.create_group(io.names_to_pair_old("x/1.jpg", "y.jpg"))
        g["matches0"] = np.array([-1, 0], np.int16)
        g["matching_scores0"] = np.array([0, 0.5], np.float16)
    np.testing.assert_array_equal(io.read_matches(old, "y.jpg", "x/1.jpg")[0], [[0, 1]])
    with h5py.File(old, "r") as f:
        assert io.has_pair(f, "x/1.jpg", "y.jpg") and not io.has_pair(f, "x/1.jpg", "z.jpg")
    with pytest.raises(KeyError, match=r"z\.jpg.*old\.h5"):
        io.read_matches(old, "x/1.jpg", "z.jpg")
