"""Workers in this process (`distributed.Cluster(None).map` with `workers` > 1): results in
task order, one worker object per thread, the thread count set for the block and restored,
errors raised on the caller, and the matches file the same as from one worker."""

import itertools
import threading
import time

import pytest
import torch
from feature_images import write_scene_images
from h5_files import assert_same_files

from mambaglue_loc import distributed, extraction, io, matching
from mambaglue_loc.extraction import extract_features
from mambaglue_loc.matching import CHUNK_IMAGES, chunk_pairs, match_features
from mambaglue_loc.models.mambaglue import MambaGlue


class _Recorder:
    """A worker that says which instance and thread ran each task, and the torch threads."""

    built: list["_Recorder"] = []

    def __init__(self):
        self.busy = False
        _Recorder.built.append(self)

    def __call__(self, payload, shared):
        if payload == "fail":
            raise ValueError("task fails")
        if self.busy:
            raise AssertionError("one worker object ran two tasks at once")
        self.busy = True
        time.sleep(0.01)  # long enough for every thread to take tasks
        self.busy = False
        return payload, shared["x"], id(self), threading.get_ident(), torch.get_num_threads()


def _tasks(n):
    return [distributed.Task(i, needs=("x",)) for i in range(n)]


def test_threads_keep_order_and_own_their_worker():
    _Recorder.built = []
    before = torch.get_num_threads()
    out = list(
        distributed.Cluster(None).map(
            _Recorder, _tasks(24), lambda key: 7, workers=3, threads_per_worker=1
        )
    )
    assert [o[0] for o in out] == list(range(24)) and {o[1] for o in out} == {7}
    assert len(_Recorder.built) == 3
    assert {o[2] for o in out} <= {id(w) for w in _Recorder.built}
    assert len({o[2] for o in out}) > 1 and len({o[3] for o in out}) > 1
    assert {o[4] for o in out} == {1}
    assert torch.get_num_threads() == before


class _SharedRecorder:
    """A worker that says it is thread-safe: the threads share one, and call it at once."""

    thread_safe = True
    built = 0

    def __init__(self):
        _SharedRecorder.built += 1
        self.running, self.most = 0, 0
        self.lock = threading.Lock()

    def __call__(self, payload, shared):
        with self.lock:
            self.running += 1
            self.most = max(self.most, self.running)
        time.sleep(0.02)
        with self.lock:
            self.running -= 1
        return payload, self


def test_a_thread_safe_worker_is_shared():
    _SharedRecorder.built = 0
    out = list(distributed.Cluster(None).map(_SharedRecorder, _tasks(12), lambda key: 0, workers=3))
    assert [o[0] for o in out] == list(range(12))
    assert _SharedRecorder.built == 1 and len({id(o[1]) for o in out}) == 1
    assert out[0][1].most > 1  # the threads ran it side by side


class _Alone(_SharedRecorder):
    """A worker whose own kernels fill the cores: by default its tasks run one at a time."""

    side_by_side = False


@pytest.mark.parametrize("cls", [_SharedRecorder, _Alone])
def test_default_workers_one_per_core_unless_the_worker_runs_alone(cls):
    if distributed.cores() < 2 or torch.cuda.is_available():
        pytest.skip("one core (or a GPU): one worker in any case")
    out = list(distributed.Cluster(None).map(cls, _tasks(8), lambda key: 0, workers=None))
    assert [o[0] for o in out] == list(range(8))
    assert out[0][1].most == (1 if cls is _Alone else 2)


def test_an_error_in_a_task_reaches_the_caller_and_restores_threads():
    before = torch.get_num_threads()
    tasks = _tasks(6) + [distributed.Task("fail", needs=("x",))] + _tasks(6)
    results = distributed.Cluster(None).map(
        _Recorder, tasks, lambda key: 0, workers=2, threads_per_worker=1
    )
    got = []
    with pytest.raises(ValueError, match="task fails"):
        for result in results:
            got.append(result[0])
    assert got == list(range(6))
    assert torch.get_num_threads() == before


def test_bad_worker_count():
    with pytest.raises(ValueError, match="at least 1"):
        list(distributed.Cluster(None).map(_Recorder, _tasks(2), lambda key: 0, workers=0))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    write_scene_images(root / "images", num_scenes=2)
    features = extract_features("sift", root / "images", root)
    pairs = list(itertools.combinations(extraction.list_image_names(root / "images"), 2))
    return features, pairs


@pytest.mark.parametrize("conf", ["mambaglue", "nn-ratio"])
def test_match_features_on_threads_writes_the_one_worker_file(scene, tmp_path, conf, monkeypatch):
    """Both runs on one torch thread per worker: the same arithmetic, so the same bytes. The
    threads share one matcher, whose cache encodes each image once."""
    features, pairs = scene
    monkeypatch.setattr(matching, "CHUNK_SIZE", 2)  # several chunks, run side by side
    encoded = []
    encode = MambaGlue.encode
    monkeypatch.setattr(
        MambaGlue,
        "encode",
        lambda self, image, name: encoded.append(name) or encode(self, image, name),
    )
    one = match_features(
        conf, pairs, features, matches=tmp_path / "one.h5", workers=1, threads_per_worker=1
    )
    two = match_features(
        conf, pairs, features, matches=tmp_path / "two.h5", workers=2, threads_per_worker=1
    )
    assert_same_files(one, two)
    assert sum(len(io.read_matches(one, *pair)[0]) for pair in pairs) > 100  # every pair there
    if conf == "mambaglue":  # each image once per run (the cache holds them all)
        images = {name for pair in pairs for name in pair}
        assert sorted(encoded) == sorted(2 * list(images))


def test_chunks_keep_an_image_0_together():
    queries = [(f"query{i}", f"db{j}") for i in range(3) for j in range(20)]
    assert [len(c) for c in chunk_pairs(queries, 16, images=21)] == [20, 20, 20]
    assert [len(c) for c in chunk_pairs(queries, 16)] == [11, 9] * 3  # 12 images at most
    assert all(len({a for a, _ in c}) == 1 for c in chunk_pairs(queries, 16))
    small = [(f"query{i}", f"db{j}") for i in range(6) for j in range(5)]
    assert [len(c) for c in chunk_pairs(small, 16)] == [10, 10, 10]  # merged past half a chunk
    one = [("query", f"db{j}") for j in range(70)]
    assert [len(c) for c in chunk_pairs(one, 16, images=100)] == [32, 32, 6]  # never over two
    assert [p for c in chunk_pairs(small, 4) for p in c] == small


def test_chunks_of_a_dense_list_hold_few_images():
    """All pairs of 20 images: every chunk holds at most CHUNK_IMAGES images' features."""
    dense = [(f"im{i}", f"im{j}") for i in range(20) for j in range(i + 1, 20)]
    chunks = chunk_pairs(dense)
    assert [p for c in chunks for p in c] == dense
    assert max(len({name for pair in c for name in pair}) for c in chunks) == CHUNK_IMAGES
