"""Validate features, matches, pairs and results files, or a whole outputs folder.

    python -m mambaglue_loc.check OUTPUTS_OR_FILE [--features FEATS.h5] [--pairs PAIRS.txt]

Each file is read as the steps read it (the checks of `mambaglue_loc.io`), so a file that passes
here is one the pipeline accepts, whichever hloc installation wrote it. In a folder, matches are
also checked against their features file (one entry per keypoint, indices in range) and their
pairs file (every pair present), and a model's images against the features. Problems make the
exit status 1; warnings (self-pairs, duplicates, files an interrupted run left) do not.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from . import cli, io
from .evaluation import parse_pose_line
from .lock import lock_path

MAX_LISTED = 5  # names listed in one message
LEFTOVERS = (".tmp", ".old")  # what atomic_output / atomic_dir leave when killed


@dataclass
class Report:
    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def problem(self, path: Path, message: str) -> None:
        self.problems.append(f"{path}: {message}")

    def warn(self, path: Path, message: str) -> None:
        self.warnings.append(f"{path}: {message}")


def _listed(names: list) -> str:
    more = f" and {len(names) - MAX_LISTED} more" if len(names) > MAX_LISTED else ""
    return ", ".join(map(str, names[:MAX_LISTED])) + more


def kind_of(path: Path) -> str:
    """features | matches | pairs | results | queries | model | folder | unknown, from the
    content."""
    if path.is_dir():
        return "model" if any(path.glob("images.*")) else "folder"
    if path.suffix in (".h5", ".hdf5", ".partial") or path.name.endswith(".h5.partial"):
        try:
            with h5py.File(path, "r") as fd:
                keys = {k for g in io.item_names(fd)[:1] for k in fd[g]}
        except Exception:
            return "features" if "feats" in path.name else "matches"
        return "matches" if "matches0" in keys else "features"
    if path.suffix == ".txt":
        try:
            first = next((line for _, line in io.data_lines(path, "File")), "")
        except (OSError, UnicodeDecodeError):
            return "unknown"
        fields = first.split()
        if len(fields) > 4 and fields[1].isidentifier():  # `name MODEL W H params...`
            return "queries"
        return "results" if len(fields) == 8 else "pairs"
    return "unknown"


def check_features(path: Path, report: Report, *, partial: bool = False) -> dict[str, int]:
    """Every image of a features file; returns its keypoint counts (empty if unreadable)."""
    counts: dict[str, int] = {}
    try:
        fd = io.open_h5(path)
    except OSError as e:
        if partial:  # what H5Writer does with it
            report.warn(path, f"unreadable, the next run discards it ({e.__class__.__name__})")
        else:
            report.problem(path, str(e))
        return counts
    with fd:
        try:
            names = io.item_names(fd)
        except (OSError, RuntimeError, KeyError, ValueError) as e:
            report.problem(path, f"cannot list the images (corrupt?): {e}")
            return counts
        if not names:
            report.warn(path, "holds no images")
        dims = {}
        for name in names:
            try:
                features = io.read_features(path, name, fd=fd)
            except (KeyError, ValueError, OSError) as e:
                report.problem(path, str(e).replace(f" in {path}", "").replace(f" {path}", ""))
                continue
            counts[name] = len(features["keypoints"])
            dims.setdefault(features["descriptors"].shape[0], name)
        if len(dims) > 1:
            report.problem(path, f"descriptors of several sizes: {dims} (size: first image)")
    return counts


def _pair_names(key: str, by_key: dict[str, str]) -> tuple[str, str] | None:
    """The image names of a pair key `a-b.jpg/c.jpg`, given the names of the features."""
    parts = key.split("/")
    if len(parts) == 2 and parts[0] in by_key and parts[1] in by_key:
        return by_key[parts[0]], by_key[parts[1]]
    return None


def check_matches(
    path: Path,
    report: Report,
    counts: dict[str, int] | None = None,
    pairs: list[tuple[str, str]] | None = None,
    *,
    partial: bool = False,
) -> None:
    """Every pair of a matches file; against the keypoint counts and the pairs when given."""
    try:
        fd = io.open_h5(path)
    except OSError as e:
        (report.warn if partial else report.problem)(path, str(e))
        return
    by_key = {name.replace("/", "-"): name for name in counts or {}}
    with fd:
        try:
            keys = io.item_names(fd)
        except (OSError, RuntimeError, KeyError, ValueError) as e:
            report.problem(path, f"cannot list the pairs (corrupt?): {e}")
            return
        for key in keys:
            group = fd[key]
            if "matches0" not in group:
                report.problem(path, f"Pair {key!r} has no 'matches0' dataset")
                continue
            names = _pair_names(key, by_key)
            if counts and names is None and key.count("/") == 1:
                report.problem(path, f"Pair {key!r} names images absent from the features file")
            sizes = None if names is None else (counts[names[0]], counts[names[1]])
            try:
                scores0 = group.get("matching_scores0")
                io.validate_matches(
                    group["matches0"][()],
                    None if scores0 is None else scores0[()],
                    f"Pair {key!r}",
                    sizes,
                )
            except (ValueError, OSError) as e:
                report.problem(path, str(e))
        if pairs is not None and not partial:  # a .partial holds what was done so far
            missing = [p for p in pairs if p[0] != p[1] and not io.has_pair(fd, *p)]
            if missing:
                report.problem(
                    path,
                    f"{len(missing)} pairs of the pairs file are missing, e.g. {_listed(missing)}",
                )


def check_pairs(
    path: Path, report: Report, names: set[str] | None = None
) -> list[tuple[str, str]] | None:
    """A pairs (or retrieval) file: parsed as the steps parse it; unknown names against the
    features when given; self-pairs and duplicates (skipped by the steps) as warnings."""
    try:
        pairs = io.parse_pairs(path)
        raw = path.read_bytes()
    except (OSError, ValueError, UnicodeDecodeError) as e:
        report.problem(path, str(e).replace(f"{path}:", "line "))
        return None
    if b"\r\n" in raw:
        report.warn(path, "Windows line endings (read fine)")
    skipped = sum(1 for line in raw.decode().splitlines() if not line.strip() or line[0] == "#")
    if skipped:
        report.warn(path, f"{skipped} blank or comment lines (skipped)")
    selfs = [p for p in pairs if p[0] == p[1]]
    if selfs:
        report.warn(path, f"{len(selfs)} self-pairs (skipped), e.g. {_listed(selfs)}")
    if len(set(pairs)) != len(pairs):
        report.warn(path, f"{len(pairs) - len(set(pairs))} duplicate lines (matched once)")
    if names is not None:
        unknown = sorted({n for p in pairs for n in p} - names)
        if unknown:
            report.problem(path, f"{len(unknown)} images not in the features: {_listed(unknown)}")
    if not pairs:
        report.warn(path, "holds no pairs")
    return pairs


def check_results(path: Path, report: Report) -> None:
    """A results (poses) file: `name qw qx qy qz tx ty tz` lines, finite, unit quaternions."""
    seen: set[str] = set()
    try:
        lines = list(io.data_lines(path, "Results file"))
    except (OSError, UnicodeDecodeError) as e:
        report.problem(path, str(e))
        return
    for lineno, line in lines:
        try:
            name, q, _ = parse_pose_line(line)
        except ValueError as e:
            report.problem(path, f"line {lineno}: {e}: {line!r}")
            continue
        if name in seen:
            report.problem(path, f"line {lineno}: a second pose for {name!r}")
        seen.add(name)
        if abs(np.linalg.norm(q) - 1) > 1e-3:
            report.warn(path, f"line {lineno}: quaternion of norm {np.linalg.norm(q):.4f}")
    if not lines:
        report.warn(path, "holds no poses")


def check_queries(path: Path, report: Report) -> None:
    """A query list with intrinsics, read as localization reads it."""
    try:
        io.parse_queries_with_intrinsics(path)
    except (OSError, ValueError, UnicodeDecodeError) as e:
        report.problem(path, str(e).replace(f"{path}:", "line "))


def check_model(path: Path, report: Report, counts: dict[str, int] | None = None) -> None:
    """A COLMAP model: readable, and its images' keypoints those of the features file."""
    try:
        model = io.read_model(path)
    except (OSError, ValueError) as e:
        report.problem(path, str(e))
        return
    for file in ("cameras", "images", "points3D"):
        if not any((path / f"{file}{ext}").exists() for ext in (".bin", ".txt")):
            report.problem(path, f"no {file}.bin or {file}.txt")
    if not counts:
        return
    wrong = [
        f"{im.name} ({im.num_points2D()} vs {counts[im.name]})"
        for im in model.images.values()
        if im.name in counts and im.num_points2D() not in (0, counts[im.name])  # 0: no points yet
    ]
    if wrong:
        report.problem(path, f"images whose keypoints differ from the features: {_listed(wrong)}")


def _held(lock: Path) -> bool:
    """Whether a live process holds this lock file (a dead one's lock is released)."""
    try:
        fd = os.open(lock, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        return False
    except OSError as e:
        return e.errno in (errno.EAGAIN, errno.EACCES)
    finally:
        os.close(fd)


def check_folder(folder: Path, report: Report) -> None:
    """Every file of an outputs folder, and the features / matches / pairs / model links."""
    kinds = {}
    for path in sorted(folder.iterdir()):
        if path.suffix == ".lock":
            state = "a run is writing" if _held(path) else "left by a killed run, released"
            report.warn(path, f"lock file: {state}")
        elif path.suffix in LEFTOVERS:
            report.warn(path, "left by an interrupted write; ignored by the steps")
        elif not path.name.startswith("."):
            kinds[path] = kind_of(path)
    features = {
        p: check_features(p, report)
        for p, k in kinds.items()
        if k == "features" and p.suffix != ".partial"
    }
    for path in (p for p, k in kinds.items() if k == "features" and p.suffix == ".partial"):
        check_features(path, report, partial=True)
    all_names = {n for counts in features.values() for n in counts}
    pairs = {p: check_pairs(p, report, all_names or None) for p, k in kinds.items() if k == "pairs"}
    for path, kind in kinds.items():
        if kind == "matches":
            counts = _features_for(path, features)
            check_matches(
                path, report, counts, _pairs_for(path, pairs), partial=path.suffix == ".partial"
            )
        elif kind == "results":
            check_results(path, report)
        elif kind == "queries":
            check_queries(path, report)
        elif kind == "model":
            check_model(path, report, _features_for(path, features))
        elif kind == "folder":
            check_folder(path, report)
        elif path.suffix == ".json":
            try:
                json.loads(path.read_text())
            except (OSError, ValueError) as e:
                report.problem(path, f"not valid JSON: {e}")


def _features_for(path: Path, features: dict[Path, dict[str, int]]) -> dict[str, int] | None:
    """The features file of a matches file or model: hloc's `<features>_...` name, or the only
    one, or none (then the checks that need keypoint counts are skipped)."""
    named = [f for f in features if path.name.startswith(f.stem + "_")]
    if named:
        return features[named[0]]
    return next(iter(features.values())) if len(features) == 1 else None


def _pairs_for(
    path: Path, pairs: dict[Path, list[tuple[str, str]] | None]
) -> list[tuple[str, str]] | None:
    """The pairs file of a matches file: hloc's `..._<pairs>.h5` name, or the one most of whose
    pairs are in it (then all must be)."""
    stem = path.name.removesuffix(".partial").removesuffix(".h5")
    named = [p for p in pairs if stem.endswith("_" + p.stem)]
    if named:
        return pairs[named[0]]
    best, best_share = None, 0.5
    try:
        with h5py.File(path, "r") as fd:
            for pair_list in pairs.values():
                if pair_list:
                    share = np.mean([io.has_pair(fd, *p) for p in pair_list])
                    if share > best_share:
                        best, best_share = pair_list, share
    except Exception:
        return None
    return best


def check(path: str | Path, features: Path | None = None, pairs: Path | None = None) -> Report:
    """Check a file or an outputs folder; `features` / `pairs` link a single file to others."""
    path, report = Path(path), Report()
    if not path.exists():
        report.problem(path, "not found")
        return report
    counts = check_features(features, report) if features is not None else None
    pair_list = check_pairs(pairs, report, set(counts) if counts else None) if pairs else None
    kind = kind_of(path)
    if kind == "folder":
        check_folder(path, report)
    elif kind == "features":
        check_features(path, report, partial=path.suffix == ".partial")
    elif kind == "matches":
        check_matches(path, report, counts, pair_list, partial=path.suffix == ".partial")
    elif kind == "pairs":
        check_pairs(path, report, set(counts) if counts else None)
    elif kind == "results":
        check_results(path, report)
    elif kind == "queries":
        check_queries(path, report)
    elif kind == "model":
        check_model(path, report, counts)
    else:
        report.problem(path, "not a features, matches, pairs or results file, nor a folder")
    if lock_path(path).exists() and _held(lock_path(path)):
        report.warn(path, "a run is writing it now (its lock is held)")
    return report


def main(argv: list[str] | None = None) -> int:
    parser = cli.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("path", type=cli.file_or_folder, help="an outputs folder, or one file")
    parser.add_argument("--features", type=cli.file, help="features file the matches refer to")
    parser.add_argument("--pairs", type=cli.file, help="pairs file the matches should cover")
    args = parser.parse_args(argv)
    report = check(args.path, args.features, args.pairs)
    for line in report.problems:
        print(f"PROBLEM {line}")
    for line in report.warnings:
        print(f"warning {line}")
    print(f"{len(report.problems)} problems, {len(report.warnings)} warnings in {args.path}")
    return 1 if report.problems else 0


if __name__ == "__main__":
    cli.run(main)
