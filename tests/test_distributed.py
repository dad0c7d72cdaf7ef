"""Extraction and matching through a real two-node Ray cluster on this machine: the same files
as one process, with an actor killed mid-chunk, with the driver killed and rerun, and a clear
error for an address where no cluster answers."""

import itertools
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import toy_scene
from feature_images import write_scene_images
from h5_files import assert_same_files

from mambaglue_loc import distributed, extraction, localization, matching
from mambaglue_loc.extraction import extract_features
from mambaglue_loc.matching import match_features

ray = pytest.importorskip("ray")
from ray.cluster_utils import Cluster  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
WORKERS = dict(workers=2, threads_per_worker=1)


@pytest.fixture(scope="module")
def cluster():
    """A head and a second node, one CPU each plus one spare for a dead driver's actors."""
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 2})
    cluster.add_node(num_cpus=2)
    yield cluster.address
    cluster.shutdown()


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """Rendered images, their features and all pairs between them, made in this process."""
    root = tmp_path_factory.mktemp("scene")
    write_scene_images(root / "images", num_scenes=2)
    features = extract_features("sift", root / "images", root)
    names = extraction.list_image_names(root / "images")
    pairs = list(itertools.combinations(names, 2))
    reference = match_features("mambaglue", pairs, features, matches=root / "reference.h5")
    return root, features, pairs, reference


def _descends_from_us(pid: int) -> bool:
    while pid > 1:
        if pid == os.getpid():
            return True
        try:
            pid = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            return False
    return False


def _busy_actor_pid() -> int | None:
    """The pid of one of this test's actors while it runs a task (its title is then
    `ray::_Worker.run`), other Ray users of the machine left alone."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        if cmdline.startswith(b"ray::_Worker.run") and _descends_from_us(int(entry.name)):
            return int(entry.name)
    return None


def test_extraction_through_the_cluster_is_the_one_process_file(cluster, scene, tmp_path):
    root, features, _, _ = scene
    path = extract_features(
        "sift", root / "images", feature_path=tmp_path / "f.h5", ray_address=cluster, **WORKERS
    )
    assert_same_files(path, features)


def test_matching_through_the_cluster_is_the_one_process_file(cluster, scene, tmp_path):
    _, features, pairs, reference = scene
    path = match_features(
        "mambaglue", pairs, features, matches=tmp_path / "m.h5", ray_address=cluster, **WORKERS
    )
    assert_same_files(path, reference)


def test_actor_killed_mid_chunk_is_replaced_and_the_file_is_the_same(
    cluster, scene, tmp_path, monkeypatch
):
    _, features, pairs, reference = scene
    monkeypatch.setattr(matching, "CHUNK_SIZE", 1)  # many chunks: the kill lands mid-run
    killed: list[int] = []
    finished = threading.Event()

    def kill_one() -> None:
        while not finished.is_set() and not killed:
            pid = _busy_actor_pid()
            if pid is not None:
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
            time.sleep(0.01)

    killer = threading.Thread(target=kill_one)
    killer.start()
    try:
        path = match_features(
            "mambaglue", pairs, features, matches=tmp_path / "m.h5", ray_address=cluster, **WORKERS
        )
    finally:
        finished.set()
        killer.join()
    assert killed, "no actor was seen running a chunk"
    assert_same_files(path, reference)


def test_driver_killed_mid_run_then_rerun_gives_the_same_file(cluster, scene, tmp_path, caplog):
    _, features, pairs, reference = scene
    out = tmp_path / "m.h5"
    code = (
        "from mambaglue_loc import matching; matching.CHUNK_SIZE = 1; "
        f"matching.match_features('mambaglue', {pairs!r}, {str(features)!r}, "
        f"matches={str(out)!r}, ray_address={cluster!r}, workers=2, threads_per_worker=1)"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    driver = subprocess.Popen(
        [sys.executable, "-c", code], cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True
    )
    try:  # the progress bar counts pairs once they are written: kill after two
        progress = ""
        while not re.search(rf"\b([2-{len(pairs) - 1}])/{len(pairs)} \[", progress[-200:]):
            char = driver.stderr.read(1)
            assert char, f"the driver ended before it could be killed: {progress[-2000:]}"
            progress += char
    finally:
        driver.send_signal(signal.SIGKILL)
        driver.wait()
    assert not out.exists() and out.with_name(out.name + ".partial").exists()
    with caplog.at_level("INFO", logger="mambaglue_loc.io"):
        match_features("mambaglue", pairs, features, matches=out, ray_address=cluster, **WORKERS)
    resumed = [r.getMessage() for r in caplog.records if r.getMessage().startswith("Resuming")]
    assert resumed and int(resumed[0].split()[1]) < len(pairs)
    assert_same_files(out, reference)


def test_localization_through_the_cluster_is_the_one_process_file(cluster, tmp_path):
    toy = toy_scene.write_triangulated(tmp_path)
    inputs = (toy["sfm"], toy["queries"], toy["query_pairs"], toy["features"], toy["matches"])
    here = localization.main(*inputs, tmp_path / "here.txt", conf="covis")
    there = localization.main(
        *inputs, tmp_path / "there.txt", conf="covis", ray_address=cluster, **WORKERS
    )
    assert there.read_text() == here.read_text() and len(here.read_text().splitlines()) == 3
    logs = [Path(f"{path}_logs.json").read_text() for path in (here, there)]
    assert logs[0] == logs[1]


@pytest.mark.parametrize("scheme", ["", "ray://"])
def test_unreachable_address_fails_fast_before_any_file(scene, tmp_path, scheme):
    _, features, pairs, _ = scene
    with socket.socket() as s:  # a port where nothing listens
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = f"{scheme}127.0.0.1:{port}"
    start = time.monotonic()
    with pytest.raises(distributed.ClusterUnreachable, match=address):
        match_features("nn-ratio", pairs, features, tmp_path, ray_address=address)
    assert time.monotonic() - start < 2 * distributed.CONNECT_TIMEOUT_S
    assert list(tmp_path.iterdir()) == []
