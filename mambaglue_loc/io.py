"""Reading and writing the files of formats.md: features and matches HDF5 files, text lists.

Interrupt safety of the HDF5 files: a writer works on `NAME.partial` next to the output (a copy
of the output, made at its first change) and moves it onto the output with `os.replace` when it
closes, so the output is always a file some writer closed cleanly: HDF5 itself is not
crash-safe, and a kill during a flush can leave its metadata unreadable. Every item (an image's
features, a pair's matches) is written into a scratch group `TMP_GROUP`, moved to its final path
with one link operation, and flushed; the next writer resumes from a readable `.partial`
(deleting the scratch group) and discards one a kill left unreadable. The final layout is
exactly that of formats.md, readable by plain h5py and by hloc. Text outputs are written to a
temporary file and moved with `os.replace`.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import resource
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

import h5py
import numpy as np

from .errors import InputError, MissingInputError, UnknownNameError
from .lock import locked

logger = logging.getLogger(__name__)

ROOM_MARGIN = 256 * 1024
"""Bytes of free space (and file size limit) kept beyond an item's arrays, for HDF5's metadata."""

TMP_GROUP = ".incomplete"
"""Root-level scratch group that holds the item being written; never a valid image name."""


class CorruptFileError(InputError, OSError):
    """An HDF5 file that exists but cannot be opened (corrupt, truncated, not HDF5)."""


class NoRoomError(OSError):
    """A write refused before it starts: the disk or the file size limit cannot hold it."""


# --------------------------------------------------------------------------------------------
# Names and text lists


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """hloc's pair key: the names with '/' replaced by '-', joined by `separator`."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def names_to_pair_old(name0: str, name1: str) -> str:
    """The pair key of older hloc files, with '_' as separator."""
    return names_to_pair(name0, name1, separator="_")


def parse_pairs(path: str | Path) -> list[tuple[str, str]]:
    """Read a pairs file: one `name0 name1` a line; blank lines and `#` comments are skipped."""
    pairs = []
    for lineno, line in data_lines(path, "Pairs file"):
        parts = line.split()
        if len(parts) != 2:
            raise InputError(
                f"{path}:{lineno}: malformed pairs line {line!r}, expected 'name0 name1' "
                "(image names cannot hold spaces)"
            )
        for name in parts:
            check_image_name(name, f"{path}:{lineno}")
        pairs.append((parts[0], parts[1]))
    return pairs


def check_image_name(name: str, where: str | Path) -> str:
    """An image name is a relative path inside the image folder: no `..`, not absolute."""
    if name.startswith(("/", "\\")) or ".." in name.replace("\\", "/").split("/"):
        raise InputError(f"{where}: image name {name!r} points outside the image folder")
    return name


def data_lines(path: str | Path, what: str) -> Iterable[tuple[int, str]]:
    """(line number, stripped line) of a text list, skipping blank lines and `#` comments."""
    path = Path(path)
    if not path.exists():
        raise MissingInputError(f"{what} not found: {path}")
    with open(path) as f:
        for lineno, line in enumerate(f, 1):
            line = line.strip()
            if line and not line.startswith("#"):
                yield lineno, line


def write_pairs(path: str | Path, pairs: Iterable[tuple[str, str]]) -> Path:
    """Write a pairs file atomically, one `name0 name1` a line."""
    lines = []
    for name0, name1 in pairs:
        if any(c.isspace() for c in name0 + name1):
            raise InputError(f"Image names with whitespace cannot go in a pairs file: {name0!r}")
        lines.append(f"{name0} {name1}\n")
    return write_text_atomic(path, "".join(lines))


def parse_retrieval(path: str | Path) -> dict[str, list[str]]:
    """A pairs file as `{query: [db names in file order]}` (hloc's parse_retrieval)."""
    retrieval: dict[str, list[str]] = {}
    for q, r in parse_pairs(path):
        retrieval.setdefault(q, []).append(r)
    return retrieval


def parse_queries_with_intrinsics(path: str | Path) -> list[tuple[str, object]]:
    """Read `name MODEL W H params...` lines into `(name, pycolmap.Camera)` tuples."""
    import pycolmap

    queries = []
    for lineno, line in data_lines(path, "Query list"):
        parts = line.split()
        try:
            if len(parts) < 5:
                raise ValueError("expected 'name MODEL WIDTH HEIGHT PARAMS...'")
            name, model, width, height = parts[0], parts[1], int(parts[2]), int(parts[3])
            check_image_name(name, "the query list")
            if width <= 0 or height <= 0:
                raise ValueError(f"image size {width} x {height}")
            models = {m.name: m for m in pycolmap.CameraModelId.__members__.values()}
            if model not in models or model == "INVALID":
                raise ValueError(f"unknown camera model {model!r}")
            params = np.array(parts[4:], dtype=float)
            expected = len(pycolmap.Camera.create_from_model_id(0, models[model], 1, 1, 1).params)
            if len(params) != expected or not np.isfinite(params).all():
                raise ValueError(
                    f"{model} takes {expected} finite parameters, the line has {len(params)}"
                )
            camera = pycolmap.Camera(model=model, width=width, height=height, params=params)
        except ValueError as e:
            raise InputError(f"{path}:{lineno}: malformed query line {line!r}: {e}") from e
        queries.append((name, camera))
    return queries


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write a text file so that it either appears complete or not at all."""
    with atomic_output(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_block(path: str | Path, begin: str, end: str, body: str, title: str) -> Path:
    """Put `body` between the marker lines `begin` and `end` of a markdown page (replacing what
    was there; appended with its markers if absent; a new page starts with `title`), so a
    generated report can rerun without touching the prose around it. Written atomically."""
    path = Path(path)
    text = path.read_text() if path.exists() else f"{title}\n"
    block = f"{begin}\n{body.strip()}\n{end}"
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        text = head + block + rest.split(end, 1)[1]
    else:
        text = text.rstrip("\n") + "\n\n" + block + "\n"
    return write_text_atomic(path, text)


@contextlib.contextmanager
def atomic_output(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to `path`; moved onto `path` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as e:
        if e.filename is not None and Path(e.filename) != tmp:
            raise
        raise OSError(
            e.errno,
            f"Writing {path} failed ({e.strerror}): the disk may be full; "
            f"{path.name} is kept as it was",
        ) from e
    finally:
        tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Yield a fresh folder `NAME.tmp` next to `path`, moved onto `path` if the block succeeds.

    Holds the lock of `path` meanwhile (two runs would share the temporary folder). An old
    `path` is first moved aside to `NAME.old`, so that a kill never leaves a half-deleted folder
    where a complete one stood: at any moment `path` is complete or absent.
    """
    path = Path(path)
    tmp, old = path.with_name(path.name + ".tmp"), path.with_name(path.name + ".old")
    with locked(path):
        for leftover in (tmp, old):
            shutil.rmtree(leftover, ignore_errors=True)
        tmp.mkdir(parents=True)
        try:
            yield tmp
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        if path.exists():
            os.replace(path, old)
        os.replace(tmp, path)
        shutil.rmtree(old, ignore_errors=True)


def read_model(path: str | Path, what: str = "COLMAP model"):
    """A `pycolmap.Reconstruction` from a folder, or an error naming it (missing, empty, not a
    COLMAP model: an NVM file must first be converted with COLMAP's model_converter)."""
    import pycolmap

    path = Path(path)
    if not path.is_dir():
        raise MissingInputError(f"{what} folder not found: {path}")
    files = [f"{k}{ext}" for ext in (".bin", ".txt") for k in ("cameras", "images", "points3D")]
    if not any((path / f).exists() for f in files):
        others = sorted(p.name for p in path.iterdir())[:5]
        raise InputError(
            f"No COLMAP model (cameras, images, points3D .bin or .txt) in {path}; it holds "
            f"{others or 'nothing'}. An NVM or other model must first be converted, e.g. with "
            "`colmap model_converter`."
        )
    try:
        return pycolmap.Reconstruction(str(path))
    except Exception as e:  # pycolmap raises bare RuntimeErrors and ValueErrors of its own
        raise InputError(
            f"Cannot read the {what} in {path} (pycolmap said: {e}); a truncated file, or an "
            "image whose camera, frame (its pose) or rig is missing, cause this"
        ) from e


def load_torch_file(
    path: str | Path, what: str = "weights", *, map_location="cpu", trusted: bool = False
) -> dict:
    """A torch file (weights, a training checkpoint) as a dict, loaded with `weights_only=True`:
    tensors, numbers, strings and containers only, so that no code in the file runs. A pickle
    holding other objects is refused unless `trusted`; a truncated or foreign file raises
    ValueError naming it."""
    import pickle

    import torch

    try:
        obj = torch.load(path, map_location=map_location, weights_only=not trusted)
    except pickle.UnpicklingError as e:
        raise InputError(
            f"Refused to load the {what} {path}: it holds Python objects besides tensors, and "
            f"unpickling them could run code (torch said: {str(e).splitlines()[0]}). "
            "Load only files you trust, through the option that says so."
        ) from None
    except (RuntimeError, EOFError, OSError, ValueError) as e:
        raise InputError(
            f"Cannot read the {what} {path}: truncated, or not a torch file ({e})"
        ) from None
    if not isinstance(obj, dict):
        raise InputError(f"The {what} {path} holds a {type(obj).__name__}, not a dict")
    return obj


# --------------------------------------------------------------------------------------------
# HDF5 files


def open_h5(path: str | Path, mode: str = "r") -> h5py.File:
    """Open an HDF5 file; a corrupt or truncated one raises `CorruptFileError` naming it."""
    path = Path(path)
    if mode == "r" and not path.exists():
        raise MissingInputError(f"HDF5 file not found: {path}")
    try:
        return h5py.File(str(path), mode)
    except OSError as e:
        raise CorruptFileError(
            f"Cannot open {path} as HDF5 (corrupt or truncated, e.g. by a crash?); "
            f"delete it or rerun with overwrite=True. h5py said: {e}"
        ) from e


def list_images(path: str | Path) -> list[str]:
    """Names of the items of a features file (hloc's list_h5_names), in file order."""
    with open_h5(path) as fd:
        return item_names(fd)


def item_names(fd: h5py.File) -> list[str]:
    """Names of the groups holding datasets in an open file, minus the scratch group."""
    names: list[str] = []

    def visit(name: str, obj: h5py.HLObject) -> None:
        if isinstance(obj, h5py.Dataset):
            parent = obj.parent.name.strip("/")
            if parent.split("/")[0] != TMP_GROUP and (not names or names[-1] != parent):
                names.append(parent)

    fd.visititems(visit)
    return list(dict.fromkeys(names))


class H5Writer:
    """Appends complete items to an HDF5 file, one group per item (see the module docstring).

    Use as a context manager: `with H5Writer(path) as w: w.write(name, datasets, attrs)`.
    """

    def __init__(self, path: str | Path, overwrite_file: bool = False):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.partial = self.path.with_name(self.path.name + ".partial")
        self._lock = contextlib.ExitStack()
        self._lock.enter_context(locked(self.path))  # one writer per file, see lock.py
        try:
            if not overwrite_file and self._resumable_partial():
                self._open_partial("a")
                return
            self.partial.unlink(missing_ok=True)
            if overwrite_file or not self.path.exists():
                self._open_partial("w")
            else:  # read the output in place until the first change: a no-op rerun never copies
                self.fd = open_h5(self.path)
        except BaseException:
            self._lock.close()
            raise

    def _resumable_partial(self) -> bool:
        """Whether an interrupted run left a `.partial` that reads (one a kill made unreadable
        is discarded with a warning)."""
        if not self.partial.exists():
            return False
        try:
            with h5py.File(self.partial, "r") as fd:
                count = len(item_names(fd))
        except (OSError, RuntimeError, KeyError, ValueError) as e:
            logger.warning("Discarding %s, left unreadable by a kill (%s)", self.partial, e)
            return False
        logger.info("Resuming %d items from the interrupted %s", count, self.partial)
        return True

    def _open_partial(self, mode: str) -> None:
        self.fd = open_h5(self.partial, mode)
        if TMP_GROUP in self.fd:
            logger.info("Removing an item left incomplete by an interrupted run in %s", self.path)
            del self.fd[TMP_GROUP]
            self.fd.flush()

    @property
    def _writing(self) -> bool:
        return Path(self.fd.filename) == self.partial

    def __contains__(self, name: str) -> bool:
        return name in self.fd

    def write(
        self,
        name: str,
        datasets: dict[str, np.ndarray],
        attrs: dict[str, dict[str, object]] | None = None,
    ) -> None:
        """Write the group `name` with these datasets (and dataset attributes), replacing it."""
        with self._failing_write(repr(name)):
            self._start_writing()
            self._ensure_room(sum(np.asarray(v).nbytes for v in datasets.values()))
            group = self.fd.create_group(TMP_GROUP)
            for key, value in datasets.items():
                dset = group.create_dataset(key, data=value)
                for attr, attr_value in (attrs or {}).get(key, {}).items():
                    dset.attrs[attr] = attr_value
            if name in self.fd:
                del self.fd[name]
            self.fd.move(TMP_GROUP, name)
            self.fd.flush()

    def delete(self, name: str) -> None:
        """Remove the item (or group) `name`."""
        with self._failing_write(repr(name)):
            self._start_writing()
            del self.fd[name]
            self.fd.flush()

    def _start_writing(self) -> None:
        """On the first change of an append, move from reading the output to its copy."""
        if not self._writing:
            self.fd.close()
            self._ensure_room(self.path.stat().st_size)
            shutil.copyfile(self.path, self.partial)
            self._open_partial("a")

    def _ensure_room(self, nbytes: int) -> None:
        """Refuse a write that the disk or the file size limit (RLIMIT_FSIZE) cannot hold,
        before HDF5 starts it: HDF5 does not survive a failed write (h5py then crashes the
        process when it exits), so the check comes first, with a margin for its metadata."""
        need = nbytes + ROOM_MARGIN + nbytes // 8
        disk = os.statvfs(self.partial.parent)
        if disk.f_bavail * disk.f_frsize < need:
            raise NoRoomError(errno.ENOSPC, f"{need} bytes needed, the disk has less")
        limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
        size = self.partial.stat().st_size if self.partial.exists() else 0
        if limit != resource.RLIM_INFINITY and size + need > limit:
            raise NoRoomError(
                errno.EFBIG, f"{size + need} bytes exceed the file size limit {limit}"
            )

    @contextlib.contextmanager
    def _failing_write(self, what: str) -> Iterator[None]:
        """Stop on a write the disk cannot take without touching the output. Refused before
        HDF5 wrote anything, the copy is intact: it is closed and kept for the next run to
        resume. Failed inside HDF5 (an I/O error, a disk filled by another process), the copy
        is in an unknown state and is deleted."""
        try:
            yield
        except (OSError, RuntimeError) as e:  # h5py raises RuntimeError for some failed writes
            kept = isinstance(e, NoRoomError) and self.fd.id.valid and self._writing
            self._abort(keep_partial=kept)
            reason = getattr(e, "strerror", None) or e
            raise OSError(
                getattr(e, "errno", None) or errno.EIO,
                f"Writing {what} to {self.path} failed ({reason}); the disk may be full or the "
                f"file too large. The last complete {self.path.name} is kept as it was; "
                + (
                    f"the items written so far are in {self.partial.name}, which a rerun "
                    "resumes from once there is room"
                    if kept
                    else "this run's new items are lost"
                ),
            ) from e

    def _abort(self, keep_partial: bool = False) -> None:
        """Close without publishing: the output is left as it was, the copy kept or deleted."""
        try:
            self.fd.close()
        except Exception:
            keep_partial = False
        if not keep_partial:
            self.partial.unlink(missing_ok=True)
        self._lock.close()

    def close(self) -> None:
        """Close the file and publish what was written as the output."""
        if not self.fd.id.valid:  # aborted
            return
        writing = self._writing
        with self._failing_write("the file's metadata"):
            self.fd.close()
        if writing:
            os.replace(self.partial, self.path)
        self._lock.close()

    def __enter__(self) -> H5Writer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_features(
    writer: H5Writer, name: str, features: dict[str, np.ndarray], as_half: bool = True
) -> None:
    """Write one image's features in the file layout (descriptors already D x N).

    `features` holds keypoints, descriptors, scores, image_size, optional scales/oris and an
    optional float `uncertainty` that becomes the attribute of `keypoints`.
    """
    datasets = {}
    for key, value in features.items():
        if key == "uncertainty":
            continue
        value = np.asarray(value)
        if as_half and value.dtype == np.float32:
            value = value.astype(np.float16)
        datasets[key] = value
    attrs = {"keypoints": {"uncertainty": float(features.get("uncertainty", 1.0))}}
    writer.write(name, datasets, attrs)


def read_features(
    path: str | Path, name: str, *, fd: h5py.File | None = None, descriptor_dim: int | None = None
) -> dict[str, np.ndarray]:
    """One image's features as float32/int arrays: keypoints N x 2, descriptors D x N, scores,
    image_size, [scales, oris], and `uncertainty` (float, from the keypoints' attribute).

    Raises KeyError naming the image and the file when the image is missing, and ValueError
    naming them when the arrays break the layout of formats.md (`validate_features`) or when
    `descriptor_dim` is given and differs from the stored one. Pass an open `fd` to avoid
    reopening the file for every image.
    """
    with contextlib.ExitStack() as stack:
        if fd is None:
            fd = stack.enter_context(open_h5(path))
        group = _feature_group(fd, path, name)
        out: dict[str, np.ndarray] = {}
        try:
            for key, dset in group.items():
                if not isinstance(dset, h5py.Dataset):
                    raise ValueError(f"{key!r} is a group, not an array")
                value = dset[()]
                out[key] = value.astype(np.float32) if value.dtype.kind == "f" else value
            out["uncertainty"] = float(group["keypoints"].attrs.get("uncertainty", 1.0))
        except (OSError, ValueError, TypeError) as e:
            raise CorruptFileError(f"Cannot read image {name!r} from {path} (corrupt?): {e}") from e
    validate_features(out, name, path)
    if descriptor_dim is not None:
        check_descriptor_dim(out, descriptor_dim, name, path)
    return out


def _feature_group(fd: h5py.File, path: str | Path, name: str) -> h5py.Group:
    if name not in fd or not isinstance(fd[name], h5py.Group):
        raise UnknownNameError(f"Image {name!r} is not in the features file {path}")
    if not isinstance(fd[name].get("keypoints"), h5py.Dataset):
        raise InputError(f"Image {name!r} in {path} has no 'keypoints' dataset")
    return fd[name]


def validate_features(features: dict, name: str, path: str | Path) -> None:
    """Raise ValueError naming the image and the file when its arrays break formats.md:
    keypoints N x 2 finite floats inside `image_size`, descriptors D x N finite floats, one
    score / scale / orientation per keypoint."""

    def fail(what: str) -> None:
        raise InputError(f"Image {name!r} in {path}: {what}")

    kpts = features["keypoints"]
    if kpts.dtype.kind != "f" or kpts.ndim != 2 or kpts.shape[1] != 2:
        fail(f"keypoints must be N x 2 floats, got {kpts.shape} {kpts.dtype}")
    if not np.isfinite(kpts).all():
        fail(f"{np.count_nonzero(~np.isfinite(kpts).all(1))} keypoints are NaN or infinite")
    n = len(kpts)
    desc = features.get("descriptors")
    if desc is not None:
        if desc.dtype.kind != "f" or desc.ndim != 2:
            fail(f"descriptors must be a D x N float array, got {desc.shape} {desc.dtype}")
        if desc.shape[1] != n:
            flipped = " (stored N x D? hloc stores D x N)" if desc.shape[0] == n else ""
            fail(f"descriptors are {desc.shape} for {n} keypoints{flipped}")
        if not np.isfinite(desc).all():
            fail("descriptors hold NaN or infinite values")
    for key in ("scores", "scales", "oris"):
        if key in features and np.shape(features[key]) != (n,):
            fail(f"{key} has shape {np.shape(features[key])}, expected ({n},)")
    size = features.get("image_size")
    if size is None:
        fail("no 'image_size' (width, height) dataset")
    size = np.asarray(size)
    if size.shape != (2,) or size.dtype.kind not in "iuf" or not (size > 0).all():
        fail(f"image_size must be (width, height) > 0, got {size}")
    # Keypoint centres lie in [-0.5, size - 0.5]; float16 storage rounds by up to size / 2048.
    tol = 1.0 + float(size.max()) / 1024
    if n and ((kpts < -0.5 - tol).any() or (kpts > size - 0.5 + tol).any()):
        outside = np.count_nonzero(((kpts < -0.5 - tol) | (kpts > size - 0.5 + tol)).any(1))
        fail(f"{outside} keypoints lie outside the {size[0]} x {size[1]} image")


def read_keypoints(path: str | Path, name: str) -> np.ndarray:
    """Only the N x 2 keypoints of an image (hloc's get_keypoints), float32, checked as in
    `validate_features` (without the descriptors)."""
    with open_h5(path) as fd:
        group = _feature_group(fd, path, name)
        try:
            features = {k: group[k][()] for k in ("keypoints", "image_size") if k in group}
        except (OSError, ValueError, TypeError) as e:
            raise CorruptFileError(f"Cannot read image {name!r} from {path} (corrupt?): {e}") from e
    validate_features(features, name, path)
    return features["keypoints"].astype(np.float32)


def check_descriptor_dim(features: dict, expected: int, name: str, path: str | Path) -> None:
    """Raise ValueError naming the image and file if its descriptors are not `expected`-D."""
    dim = features["descriptors"].shape[0]
    if dim != expected:
        raise InputError(
            f"Descriptors of {name!r} in {path} are {dim}-D, the matcher expects {expected}-D"
        )


def find_pair(fd: h5py.File, name0: str, name1: str) -> tuple[str, bool]:
    """The key of a pair in a matches file and whether it is stored reversed.

    Tries `name0/name1`, `name1/name0`, and the old `_`-separated keys; raises KeyError.
    """
    for separator in ("/", "_"):
        for key, reverse in (
            (names_to_pair(name0, name1, separator), False),
            (names_to_pair(name1, name0, separator), True),
        ):
            if key in fd and isinstance(fd[key], h5py.Group) and "matches0" in fd[key]:
                return key, reverse
    raise UnknownNameError(f"Pair ({name0!r}, {name1!r}) is not in the matches file {fd.filename}")


def has_pair(fd: h5py.File, name0: str, name1: str) -> bool:
    """Whether a pair (in either order, any separator) is in an open matches file."""
    try:
        find_pair(fd, name0, name1)
    except KeyError:
        return False
    return True


def write_matches(
    writer: H5Writer, name0: str, name1: str, matches0: np.ndarray, scores0: np.ndarray, n1: int
) -> None:
    """Write one pair: matches0 as int16 (int32 when image 1 has > 32767 keypoints)."""
    dtype = np.int16 if n1 <= np.iinfo(np.int16).max else np.int32
    writer.write(
        names_to_pair(name0, name1),
        {
            "matches0": np.asarray(matches0).astype(dtype),
            "matching_scores0": np.asarray(scores0).astype(np.float16),
        },
    )


def read_matches(
    path: str | Path,
    name0: str,
    name1: str,
    *,
    fd: h5py.File | None = None,
    num_keypoints: tuple[int, int] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Matches of a pair as (M x 2 int64 index pairs into image 0 and 1, M float32 scores).

    Accepts '/' or '_' keys and a pair stored reversed (the columns are then swapped). Raises
    ValueError naming the pair and the file when the arrays break formats.md, or, given the
    keypoint counts of the two images, when they do not fit them.
    """
    with contextlib.ExitStack() as stack:
        if fd is None:
            fd = stack.enter_context(open_h5(path))
        key, reverse = find_pair(fd, name0, name1)
        try:
            matches0 = fd[key]["matches0"][()]
            scores0 = fd[key].get("matching_scores0")
            scores0 = None if scores0 is None else scores0[()]
        except (OSError, ValueError, TypeError) as e:
            raise CorruptFileError(f"Cannot read pair {key!r} from {path} (corrupt?): {e}") from e
    sizes = None if num_keypoints is None else num_keypoints[::-1] if reverse else num_keypoints
    validate_matches(matches0, scores0, f"Pair {key!r} in {path}", sizes)
    matches0 = matches0.astype(np.int64)
    idx = np.where(matches0 != -1)[0]
    matches = np.stack([idx, matches0[idx]], -1)
    scores = scores0.astype(np.float32)[idx]
    if reverse:
        matches = np.flip(matches, -1).copy()
    return matches, scores


def validate_matches(
    matches0: np.ndarray,
    scores0: np.ndarray | None,
    where: str,
    num_keypoints: tuple[int, int] | None = None,
) -> None:
    """Raise ValueError (`where`: the pair and file) unless matches0 is N0 integers in
    [-1, N1) and matching_scores0 N0 finite numbers."""
    if matches0.ndim != 1 or matches0.dtype.kind not in "iu":
        raise InputError(
            f"{where}: matches0 must be a 1-D integer array, got {matches0.shape} {matches0.dtype}"
        )
    if scores0 is None:
        raise InputError(f"{where}: no 'matching_scores0' dataset")
    if scores0.shape != matches0.shape or scores0.dtype.kind not in "iuf":
        raise InputError(
            f"{where}: matching_scores0 is {scores0.shape} {scores0.dtype} "
            f"for {matches0.shape} matches0"
        )
    if not np.isfinite(scores0).all():
        raise InputError(f"{where}: matching_scores0 holds NaN or infinite values")
    if len(matches0) and matches0.min() < -1:
        raise InputError(f"{where}: matches0 holds {matches0.min()}, below -1 (unmatched)")
    if num_keypoints is not None:
        n0, n1 = num_keypoints
        if len(matches0) != n0:
            raise InputError(f"{where}: matches0 has {len(matches0)} entries for {n0} keypoints")
        if len(matches0) and matches0.max() >= n1:
            raise InputError(
                f"{where}: matches0 points to keypoint {matches0.max()} of an image with {n1}"
            )
