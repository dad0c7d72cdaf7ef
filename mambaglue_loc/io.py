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
import logging
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

import h5py
import numpy as np

logger = logging.getLogger(__name__)

TMP_GROUP = ".incomplete"
"""Root-level scratch group that holds the item being written; never a valid image name."""


class CorruptFileError(OSError):
    """An HDF5 file that exists but cannot be opened (corrupt, truncated, not HDF5)."""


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
            raise ValueError(
                f"{path}:{lineno}: malformed pairs line {line!r}, expected 'name0 name1'"
            )
        pairs.append((parts[0], parts[1]))
    return pairs


def data_lines(path: str | Path, what: str) -> Iterable[tuple[int, str]]:
    """(line number, stripped line) of a text list, skipping blank lines and `#` comments."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{what} not found: {path}")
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
            raise ValueError(f"Image names with whitespace cannot go in a pairs file: {name0!r}")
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
            name, model, width, height = parts[0], parts[1], int(parts[2]), int(parts[3])
            params = np.array(parts[4:], dtype=float)
            camera = pycolmap.Camera(model=model, width=width, height=height, params=params)
        except Exception as e:
            raise ValueError(f"{path}:{lineno}: malformed query line {line!r}: {e}") from e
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
    finally:
        tmp.unlink(missing_ok=True)


# --------------------------------------------------------------------------------------------
# HDF5 files


def open_h5(path: str | Path, mode: str = "r") -> h5py.File:
    """Open an HDF5 file; a corrupt or truncated one raises `CorruptFileError` naming it."""
    path = Path(path)
    if mode == "r" and not path.exists():
        raise FileNotFoundError(f"HDF5 file not found: {path}")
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
        if not overwrite_file and self._resumable_partial():
            self._open_partial("a")
            return
        self.partial.unlink(missing_ok=True)
        if overwrite_file or not self.path.exists():
            self._open_partial("w")
        else:  # read the output in place until the first change: a no-op rerun never copies it
            self.fd = open_h5(self.path)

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
        self._start_writing()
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
        self._start_writing()
        del self.fd[name]
        self.fd.flush()

    def _start_writing(self) -> None:
        """On the first change of an append, move from reading the output to its copy."""
        if not self._writing:
            self.fd.close()
            shutil.copyfile(self.path, self.partial)
            self._open_partial("a")

    def close(self) -> None:
        """Close the file and publish what was written as the output."""
        writing = self._writing
        self.fd.close()
        if writing:
            os.replace(self.partial, self.path)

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

    Raises KeyError naming the image and the file when the image is missing, and ValueError when
    `descriptor_dim` is given and differs from the stored one. Pass an open `fd` to avoid
    reopening the file for every image.
    """
    with contextlib.ExitStack() as stack:
        if fd is None:
            fd = stack.enter_context(open_h5(path))
        if name not in fd or not isinstance(fd[name], h5py.Group) or "keypoints" not in fd[name]:
            raise KeyError(f"Image {name!r} is not in the features file {path}")
        group = fd[name]
        out: dict[str, np.ndarray] = {}
        try:
            for key, dset in group.items():
                value = dset[()]
                out[key] = value.astype(np.float32) if value.dtype.kind == "f" else value
            out["uncertainty"] = float(group["keypoints"].attrs.get("uncertainty", 1.0))
        except OSError as e:
            raise CorruptFileError(f"Cannot read image {name!r} from {path} (corrupt?): {e}") from e
    if "descriptors" in out and out["descriptors"].ndim != 2:
        raise ValueError(f"Descriptors of {name!r} in {path} are not D x N: {out['descriptors']}")
    if descriptor_dim is not None:
        check_descriptor_dim(out, descriptor_dim, name, path)
    return out


def read_keypoints(path: str | Path, name: str) -> np.ndarray:
    """Only the N x 2 keypoints of an image (hloc's get_keypoints), float32."""
    with open_h5(path) as fd:
        if name not in fd or "keypoints" not in fd[name]:
            raise KeyError(f"Image {name!r} is not in the features file {path}")
        return fd[name]["keypoints"][()].astype(np.float32)


def check_descriptor_dim(features: dict, expected: int, name: str, path: str | Path) -> None:
    """Raise ValueError naming the image and file if its descriptors are not `expected`-D."""
    dim = features["descriptors"].shape[0]
    if dim != expected:
        raise ValueError(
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
    raise KeyError(f"Pair ({name0!r}, {name1!r}) is not in the matches file {fd.filename}")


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
    path: str | Path, name0: str, name1: str, *, fd: h5py.File | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Matches of a pair as (M x 2 int64 index pairs into image 0 and 1, M float32 scores).

    Accepts '/' or '_' keys and a pair stored reversed (the columns are then swapped).
    """
    with contextlib.ExitStack() as stack:
        if fd is None:
            fd = stack.enter_context(open_h5(path))
        key, reverse = find_pair(fd, name0, name1)
        matches0 = fd[key]["matches0"][()].astype(np.int64)
        scores0 = fd[key]["matching_scores0"][()].astype(np.float32)
    idx = np.where(matches0 != -1)[0]
    matches = np.stack([idx, matches0[idx]], -1)
    scores = scores0[idx]
    if reverse:
        matches = np.flip(matches, -1).copy()
    return matches, scores
