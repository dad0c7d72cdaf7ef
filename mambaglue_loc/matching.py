"""Step: pairs + features -> matches file (the layout of formats.md), with any matcher.

Presets (`confs`) come from `configs/matchers/*.yaml`:
`{"output": "matches-nn-ratio", "model": {"name": "nearest_neighbor", ...}}`; the model name is
looked up in the registry of `mambaglue_loc.matchers` and imported only then.
"""

from __future__ import annotations

import collections
import functools
import hashlib
import logging
import queue
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from . import cli, distributed, io, memory
from .errors import InputError, UnknownNameError
from .matchers import get_matcher
from .presets import load_presets, resolve

logger = logging.getLogger(__name__)

confs = load_presets("matchers")

PREFETCH = 4  # chunks of pairs loaded ahead of the matcher
CACHE_SIZE = 32  # images kept in memory: pairs of a retrieval list share their query
CHUNK_SIZE = 16  # pairs per chunk: seconds of MambaGlue, a lost chunk costs little
CHUNK_IMAGES = 12  # images per chunk: their features, ~1 MB each at 2,048 keypoints, are in flight


# The matcher a pipeline takes for an extractor's features when none is named.
DEFAULT_MATCHERS = {"sift": "mambaglue", "aliked": "aliked+lightglue", "disk": "disk+lightglue"}


def default_matcher(extractor: str | dict) -> str:
    """The matcher preset for the features of `extractor` (a preset name or conf)."""
    return DEFAULT_MATCHERS[features_of(extractor)]


def check_features(matcher: str | dict, extractor: str | dict) -> None:
    """Refuse a learned matcher on features its weights were not trained for: the descriptors
    have the same size (SIFT, ALIKED and DISK: 128), so it would run, and match badly."""
    model = resolve("matchers", matcher)["model"]
    trained_for, features = model.get("features"), features_of(extractor)
    if model.get("name") == "learned" and trained_for != features:
        name = matcher if isinstance(matcher, str) else model.get("preset")
        raise InputError(
            f"The matcher {name} has weights for {trained_for} features, not {features}: "
            f"with these features use --matcher {DEFAULT_MATCHERS[features]}"
        )


def matcher_for(matcher: str | dict, extractor: str | dict) -> dict:
    """The matcher conf for the features of `extractor`. Our learned presets (`mambaglue`,
    `lightglue`: weights trained here, none pinned) take the weights trained for those features,
    e.g. `mambaglue` on ALIKED: weights/mambaglue_aliked.pth; a matcher pinned to weights of
    other features (LightGlue's released ones) is refused, as `check_features` does."""
    from .matchers.learned import require_weights

    conf = resolve("matchers", matcher)
    model, features = conf["model"], features_of(extractor)
    if model.get("name") == "learned" and model.get("weights") is None:
        model["features"] = features
        if not model.get("allow_random_weights"):
            require_weights(model["preset"], features)  # before any work, not at matching
    check_features(conf, extractor)
    return conf


def features_of(extractor: str | dict) -> str:
    """The features family ("sift", "aliked", "disk") of an extractor preset name or conf: what
    a learned matcher's weights must have been trained for."""
    from .extractors import EXTRACTORS

    name = resolve("extractors", extractor)["model"]["name"]
    if name not in EXTRACTORS:
        raise InputError(f"Unknown extractor {name!r}; known: {', '.join(EXTRACTORS)}")
    return EXTRACTORS[name].features


def dedupe_pairs(pairs: Sequence[tuple[str, str]]) -> list[tuple[str, str]]:
    """Pairs in input order without repeats, a pair and its reverse counted once, no self-pairs."""
    seen: set[tuple[str, str]] = set()
    out = []
    for name0, name1 in pairs:
        key = (min(name0, name1), max(name0, name1))
        if name0 == name1 or key in seen:
            continue
        seen.add(key)
        out.append((name0, name1))
    return out


def chunk_pairs(
    pairs: list[tuple[str, str]], size: int | None = None, images: int | None = None
) -> list[list]:
    """Consecutive pairs in chunks of `size` (default CHUNK_SIZE) to 2 x `size` pairs and at
    most `images` (default CHUNK_IMAGES) distinct images, cut where image 0 changes once half
    a chunk is full: the pairs of one image (a query's retrieval list) stay together, up to the
    image bound. The bound keeps what a chunk's features hold the same whatever the density of
    the list: in a dense one nearly every pair brings a new image (docs/throughput.md)."""
    size, images = size or CHUNK_SIZE, images or CHUNK_IMAGES
    chunks: list[list] = []
    names: set[str] = set()
    for pair in pairs:
        current = chunks[-1] if chunks else None
        if (
            current is None
            or len(current) >= 2 * size
            or (len(current) >= max(1, size // 2) and pair[0] != current[-1][0])
            or len(names | set(pair)) > images
        ):
            chunks.append([pair])
            names = set(pair)
        else:
            current.append(pair)
            names.update(pair)
    return chunks


def _default_matches_path(
    export_dir: Path, features: Path, conf: dict, pairs: str | Path | Sequence[tuple[str, str]]
) -> Path:
    """hloc's naming `<features>_<matcher>_<pairs>.h5`; a list of pairs is named by its hash."""
    if isinstance(pairs, (str, Path)):
        tag = Path(pairs).stem
    else:
        tag = "pairs-" + hashlib.sha1(repr(list(pairs)).encode()).hexdigest()[:10]
    return export_dir / f"{features.stem}_{conf.get('output', 'matches')}_{tag}.h5"


class _FeatureSource:
    """Reads features of single images from one or two open files, with a small LRU cache."""

    def __init__(self, path: Path):
        self.path = path
        self.fd = io.open_h5(path)
        self.names = set(io.item_names(self.fd))
        self.cache: collections.OrderedDict[str, dict] = collections.OrderedDict()

    def get(self, name: str) -> dict[str, np.ndarray]:
        if name in self.cache:
            self.cache.move_to_end(name)
            return self.cache[name]
        feats = io.read_features(self.path, name, fd=self.fd)
        self.cache[name] = feats
        if len(self.cache) > CACHE_SIZE:
            self.cache.popitem(last=False)
        return feats

    def close(self) -> None:
        self.fd.close()


def _prefetch(load, items: list, size: int = PREFETCH) -> Iterator:
    """Yield `(item, load(item))` with up to `size` items loaded ahead in a background thread."""
    q: queue.Queue = queue.Queue(maxsize=size)
    stop = threading.Event()
    done = object()

    def work() -> None:
        try:
            for item in items:
                if stop.is_set():
                    return
                q.put((item, load(item)))
        except BaseException as e:  # handed to the consumer, raised there
            q.put(e)
        q.put(done)

    thread = threading.Thread(target=work, daemon=True)
    thread.start()
    try:
        while (got := q.get()) is not done:
            if isinstance(got, BaseException):
                raise got
            yield got
    finally:
        stop.set()
        while thread.is_alive():  # unblock a producer waiting on a full queue
            try:
                q.get(timeout=0.1)
            except queue.Empty:
                pass
        thread.join()


def _writable(feats: dict) -> dict:
    """An image's arrays, copied where they are read-only (from Ray's object store): torch
    takes only writable arrays."""
    return {
        k: v.copy() if isinstance(v, np.ndarray) and not v.flags.writeable else v
        for k, v in feats.items()
    }


def _to_data(feats0: dict, feats1: dict, device) -> dict:
    """hloc's flat per-pair dict of torch tensors: keypoints0, descriptors0, ..., image_size1."""
    import torch

    data = {}
    for suffix, feats in (("0", feats0), ("1", feats1)):
        for key, value in feats.items():
            if isinstance(value, np.ndarray):
                data[key + suffix] = torch.from_numpy(value).to(device)
    return data


def match_features(
    conf: str | dict,
    pairs: str | Path | Sequence[tuple[str, str]],
    features: str | Path,
    export_dir: str | Path | None = None,
    *,
    matches: str | Path | None = None,
    features_ref: str | Path | None = None,
    overwrite: bool = False,
    ray_address: str | None = None,
    workers: int | None = None,
    threads_per_worker: int | None = None,
) -> Path:
    """Match the features of each pair (image 0 from `features`, image 1 from `features_ref`
    or the same file) and write `matches`, by default
    `export_dir/<features stem>_<conf output>_<pairs stem>.h5`. Returns the matches path.

    A pair and its reverse are matched once; pairs already in the file are skipped unless
    `overwrite`. Every image is checked to be in its features file before anything is matched.
    Chunks of pairs run side by side on `workers` (mambaglue_loc.distributed): threads of
    this process (default: one per core, each on one torch thread; one with a GPU), or with
    `ray_address` ("local", "auto", "host:6379", "ray://host:10001") Ray actors. The file is
    the same as from one worker.
    """
    conf = resolve("matchers", conf)
    if "model" not in conf or "name" not in conf["model"]:
        raise InputError(f"Matcher conf needs a 'model' with a 'name': {conf}")
    features = Path(features)
    features_ref = Path(features_ref) if features_ref is not None else features
    if matches is None:
        if export_dir is None:
            raise InputError("Give export_dir or matches to match_features")
        matches = _default_matches_path(Path(export_dir), features, conf, pairs)
    matches = Path(matches)

    pair_list = io.parse_pairs(pairs) if isinstance(pairs, (str, Path)) else list(pairs)
    pair_list = dedupe_pairs([(str(a), str(b)) for a, b in pair_list])

    get_matcher(conf["model"]["name"])  # an unknown matcher fails here, not in an actor
    source0 = _FeatureSource(features)
    source1 = source0 if features_ref == features else _FeatureSource(features_ref)
    sources = (source0, source1)
    try:
        for index, source in enumerate(sources):
            missing = sorted({pair[index] for pair in pair_list} - source.names)
            if missing:
                raise UnknownNameError(
                    f"{len(missing)} image(s) of the pairs are not in the features file "
                    f"{source.path}: {', '.join(missing[:5])}"
                    + (" ..." if len(missing) > 5 else "")
                )
        with (
            distributed.connect(
                ray_address, workers=workers, threads_per_worker=threads_per_worker
            ) as cluster,
            io.H5Writer(matches) as writer,
        ):
            todo = _pairs_to_do(writer, pair_list, overwrite)
            if not todo:
                logger.info("All %d pairs already in %s.", len(pair_list), matches)
                return matches
            logger.info("Matching %d pairs into %s.", len(todo), matches)
            side1 = 0 if source1 is source0 else 1
            num_keypoints: dict[tuple[int, str], int] = {}

            def load(key: tuple[int, str]) -> dict:
                feats = sources[key[0]].get(key[1])
                num_keypoints[key] = len(feats["keypoints"])
                return feats

            chunks = chunk_pairs(todo)
            tasks = [
                distributed.Task(
                    chunk,
                    tuple(dict.fromkeys(k for a, b in chunk for k in ((0, a), (side1, b)))),
                    len(chunk),
                )
                for chunk in chunks
            ]
            results = cluster.map(
                functools.partial(_ChunkMatcher, conf["model"], side1),
                tasks,
                load,
                workers=workers,
                threads_per_worker=threads_per_worker,
                prefetch=_prefetch,
                desc="match",
                unit="pair",
            )
            for chunk, chunk_results in zip(chunks, results, strict=True):
                for (name0, name1), (matches0, scores0) in zip(chunk, chunk_results, strict=True):
                    n1 = num_keypoints[(side1, name1)]
                    io.write_matches(writer, name0, name1, matches0, scores0, n1)
    finally:
        source0.close()
        if source1 is not source0:
            source1.close()
    return matches


def _device() -> str:
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


class _ChunkMatcher:
    """The matcher built once (per process or Ray actor), applied to chunks of pairs whose
    features come as `{(side, name): arrays}` (side 1 is 0 when both come from one file)."""

    def __init__(self, model_conf: dict, side1: int):
        memory.bound_heap()  # heap blocks reused between pairs, in whichever process
        model_conf = dict(model_conf)
        matcher = get_matcher(model_conf.pop("name"))(model_conf)
        self.matcher = matcher.to(_device()).eval() if hasattr(matcher, "to") else matcher
        self.side1 = side1
        self.thread_safe = getattr(matcher, "thread_safe", False)  # then threads share it
        self.side_by_side = getattr(matcher, "side_by_side", True)  # else one pair at a time

    def __call__(self, chunk: list[tuple[str, str]], shared: dict) -> list:
        features0 = {a: _writable(shared[(0, a)]) for a, _ in chunk}
        if self.side1 == 0:  # one file: one dict, so an image's work is shared by both sides
            features0.update({b: _writable(shared[(0, b)]) for _, b in chunk if b not in features0})
            features1 = features0
        else:
            features1 = {b: _writable(shared[(1, b)]) for _, b in chunk}
        return _match_chunk(self.matcher, chunk, (features0, features1))


def _match_chunk(
    matcher, chunk: list[tuple[str, str]], features: tuple[dict, dict]
) -> list[tuple[np.ndarray, np.ndarray]]:
    """(matches0, scores0) of each pair of `chunk`, given the feature arrays of its images as
    two dicts, image name -> arrays, of the images 0 and the images 1. The one place that
    calls the matcher: the same in this process and in a Ray actor. A matcher with
    `match_pairs` gets each pair through it (it keeps an image's own work across calls)."""
    dim = getattr(matcher, "descriptor_dim", None)
    features0, features1 = features
    device, per_pair = _device(), not hasattr(matcher, "match_pairs")
    results = []
    for a, b in chunk:
        if per_pair:
            results.append(_match_pair(matcher, features0[a], features1[b], a, b, dim, device))
        elif (n0 := _check_pair(features0[a], features1[b], a, b, dim)) is not None:
            results.append(_no_matches(n0))  # an image without keypoints: nothing to match
        else:  # match_pairs keeps an image's own work across calls
            ref = None if features1 is features0 else features1
            (pred,) = matcher.match_pairs([(a, b)], features0, ref)
            results.append(_checked_result(pred, a, b, features0[a], features1[b]))
        memory.bound()  # a flat peak over any number of pairs (see memory.py)
    return results


def _pairs_to_do(
    writer: io.H5Writer, pairs: list[tuple[str, str]], overwrite: bool
) -> list[tuple[str, str]]:
    """Pairs not in the file yet; with `overwrite`, all pairs, their old groups removed."""
    if not overwrite:
        return [p for p in pairs if not io.has_pair(writer.fd, *p)]
    for pair in pairs:
        while io.has_pair(writer.fd, *pair):
            writer.delete(io.find_pair(writer.fd, *pair)[0])
    return pairs


def _check_pair(feats0: dict, feats1: dict, name0: str, name1: str, dim: int | None):
    """Refuse descriptors the matcher cannot take; the number of keypoints of image 0 when
    either image has none (nothing to match), else None."""
    d0, d1 = feats0["descriptors"].shape[0], feats1["descriptors"].shape[0]
    if d0 != d1 or (dim is not None and d0 != dim):
        raise InputError(
            f"Descriptor sizes of pair ({name0}, {name1}) are {d0} and {d1}"
            + (f", the matcher expects {dim}" if dim is not None else ", they must agree")
        )
    n0, n1 = len(feats0["keypoints"]), len(feats1["keypoints"])
    return n0 if n0 == 0 or n1 == 0 else None


def _match_pair(matcher, feats0, feats1, name0, name1, dim, device):
    """One pair as `match_features` matches it, one call of the matcher (the benchmarks')."""
    n0 = _check_pair(feats0, feats1, name0, name1, dim)
    if n0 is not None:
        return _no_matches(n0)
    pred = _call_matcher(matcher, feats0, feats1, name0, name1, device)
    return _checked_result(pred, name0, name1, feats0, feats1)


def _no_matches(n0: int) -> tuple[np.ndarray, np.ndarray]:
    return np.full(n0, -1, np.int64), np.zeros(n0, np.float32)


def _call_matcher(matcher, feats0: dict, feats1: dict, name0: str, name1: str, device) -> dict:
    """The matcher's one-pair call on hloc's flat per-pair layout."""
    data = _to_data(feats0, feats1, device)
    absent = [k for k in getattr(matcher, "required_inputs", []) if k not in data]
    if absent:
        raise KeyError(f"Matcher needs {absent}, absent from the features of ({name0}, {name1})")
    return matcher(data)


def _checked_result(pred: dict, name0: str, name1: str, feats0: dict, feats1: dict):
    """matches0 and scores0 of one pair as numpy arrays, refused where they cannot be right."""
    n0, n1 = len(feats0["keypoints"]), len(feats1["keypoints"])
    matches0 = pred["matches0"].reshape(-1).cpu().numpy()
    scores0 = pred["matching_scores0"].reshape(-1).float().cpu().numpy()
    if len(matches0) != n0 or matches0.max(initial=-1) >= n1 or matches0.min(initial=-1) < -1:
        raise RuntimeError(f"Matcher returned invalid matches0 for ({name0}, {name1})")
    return matches0, np.where(matches0 > -1, scores0, 0)


def main(argv: list[str] | None = None) -> Path:
    parser = cli.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=cli.file, required=True)
    parser.add_argument("--features", type=cli.file, required=True)
    parser.add_argument("--export_dir", type=Path)
    parser.add_argument("--matches", type=Path)
    parser.add_argument("--features_ref", type=cli.file)
    parser.add_argument("--conf", default="nn-ratio", choices=sorted(confs))
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    return match_features(
        args.conf,
        args.pairs,
        args.features,
        args.export_dir,
        matches=args.matches,
        features_ref=args.features_ref,
        overwrite=args.overwrite,
    )


if __name__ == "__main__":
    cli.run(main)
