"""Step: which images to match -> pairs file (`name0 name1` a line, formats.md).

Four ways, each a function returning the pairs path and a CLI subcommand:
- `pairs_exhaustive`: all pairs of a list, or every image of a list with every reference image;
- `pairs_from_poses`: for each image of a reference model, its `num_matched` nearest images by
  camera centre among those whose viewing directions differ by less than `rotation_threshold`;
- `pairs_from_covisibility`: for each image of a model with 3D points, the `num_matched`
  images sharing most 3D points with it;
- `pairs_from_retrieval`: for each query, the `num_matched` database images most similar by
  VLAD over the local descriptors, the vocabulary fitted on the database features (no weights
  to download; deterministic given `seed`).
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from . import cli, io
from .errors import InputError, MissingInputError

logger = logging.getLogger(__name__)

NameSource = Sequence[str] | str | Path | None


def _read_names(names: NameSource) -> list[str] | None:
    """A list of names, or a text file of them (first word of each line: image or query list)."""
    if names is None:
        return None
    if isinstance(names, (str, Path)):
        path = Path(names)
        if not path.exists():
            raise MissingInputError(f"Image list not found: {path}")
        return [line.split()[0] for line in path.read_text().splitlines() if line.strip()]
    return list(names)


def _names_of(
    names: NameSource = None,
    features: str | Path | None = None,
    prefix: str | Sequence[str] | None = None,
    model: str | Path | None = None,
) -> list[str]:
    """Image names from a list, else a model, else a features file, then filtered by prefix."""
    out = _read_names(names)
    if out is None and model is not None:
        out = sorted(image.name for image in io.read_model(model).images.values())
    if out is None and features is not None:
        out = io.list_images(features)
    if out is None:
        raise InputError("Give a list of image names, a model, or a features file")
    if prefix is not None:
        prefixes = (prefix,) if isinstance(prefix, str) else tuple(prefix)
        out = [n for n in out if n.startswith(prefixes)]
    return list(dict.fromkeys(out))


def top_k_pairs(
    scores: np.ndarray, invalid: np.ndarray, num_matched: int, min_score: float | None = None
) -> list[tuple[int, int]]:
    """For each row, the (row, column) index pairs of its `num_matched` best valid columns.

    Ties are broken by column index (stable), so the result is deterministic.
    """
    scores = np.where(invalid, -np.inf, scores.astype(np.float64))
    if min_score is not None:
        scores = np.where(scores < min_score, -np.inf, scores)
    pairs = []
    for i, row in enumerate(scores):
        order = np.argsort(-row, kind="stable")[:num_matched]
        pairs.extend((i, int(j)) for j in order if np.isfinite(row[j]))
    return pairs


def pairs_exhaustive(
    output: str | Path,
    names: NameSource = None,
    features: str | Path | None = None,
    *,
    ref_names: NameSource = None,
    ref_features: str | Path | None = None,
) -> Path:
    """All pairs `i < j` of the images, or, given references, every image with every reference."""
    names = _names_of(names, features)
    if ref_names is None and ref_features is None:
        pairs = list(itertools.combinations(names, 2))
    else:
        refs = _names_of(ref_names, ref_features)
        pairs = [(n, r) for n in names for r in refs if n != r]
    logger.info("Writing %d exhaustive pairs to %s.", len(pairs), output)
    return io.write_pairs(output, pairs)


def pairs_from_poses(
    model: str | Path, output: str | Path, num_matched: int, rotation_threshold: float = 30.0
) -> Path:
    """hloc's pairs_from_poses: nearest camera centres among similar viewing directions."""
    images = [im for im in io.read_model(model).images.values() if im.has_pose]
    images.sort(key=lambda im: im.name)
    if not images:
        raise InputError(f"The model {model} has no posed images")
    centres = np.stack([im.projection_center() for im in images])
    axes = np.stack([im.viewing_direction() for im in images])
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    angle = np.rad2deg(np.arccos(np.clip(axes @ axes.T, -1.0, 1.0)))
    invalid = angle >= rotation_threshold
    np.fill_diagonal(invalid, True)
    pairs = [(images[i].name, images[j].name) for i, j in top_k_pairs(-dist, invalid, num_matched)]
    logger.info("Writing %d pairs from poses to %s.", len(pairs), output)
    return io.write_pairs(output, pairs)


def pairs_from_covisibility(model: str | Path, output: str | Path, num_matched: int) -> Path:
    """For each image, the images that observe most of its 3D points (hloc's covisibility)."""
    rec = io.read_model(model)
    if rec.num_points3D() == 0:
        raise InputError(f"The model {model} has no 3D points, covisibility needs them")
    viewers = {
        pid: {el.image_id for el in point.track.elements} for pid, point in rec.points3D.items()
    }
    pairs = []
    for image in sorted(rec.images.values(), key=lambda im: im.name):
        covis: dict[int, int] = {}
        for p2d in image.points2D:
            if p2d.has_point3D():
                for other in viewers[p2d.point3D_id]:
                    if other != image.image_id:
                        covis[other] = covis.get(other, 0) + 1
        names = sorted(((-n, rec.images[i].name) for i, n in covis.items()))
        pairs.extend((image.name, name) for _, name in names[:num_matched])
    logger.info("Writing %d covisibility pairs to %s.", len(pairs), output)
    return io.write_pairs(output, pairs)


# --------------------------------------------------------------------------------------------
# Retrieval: VLAD over local descriptors


def kmeans(x: np.ndarray, k: int, seed: int = 0, iterations: int = 20) -> np.ndarray:
    """k-means++ seeded Lloyd iterations on the rows of `x` (OpenCV's `cv2.kmeans`, seeded, so
    deterministic); returns k x D float32 centres. Why OpenCV: on the default scene's 50,000
    sampled descriptors it took 10.7 s against 46.0 s for the numpy version it replaced (2 busy
    cores), with the same inertia (0.2102 vs 0.2105) and retrieval (docs/throughput.md)."""
    import cv2

    x = np.ascontiguousarray(x, np.float32)
    if len(x) < k:
        raise InputError(f"{len(x)} training descriptors are too few for {k} VLAD words")
    cv2.setRNGSeed(seed)
    criteria = (cv2.TERM_CRITERIA_MAX_ITER, iterations, 0.0)
    _, _, centres = cv2.kmeans(x, k, None, criteria, 1, cv2.KMEANS_PP_CENTERS)
    return centres.astype(np.float32)


def _assign(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Index of the nearest centre of each row (squared L2; the |x|² term does not matter)."""
    return np.argmin((c * c).sum(1)[None] - 2 * x @ c.T, axis=1)


def _one_hot(assign: np.ndarray, k: int) -> np.ndarray:
    one_hot = np.zeros((len(assign), k), np.float32)
    one_hot[np.arange(len(assign)), assign] = 1
    return one_hot


def vlad(descriptors: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """VLAD of N x D descriptors: residual sums per word, intra-normalised, signed square root,
    L2-normalised. An image without descriptors gets the zero vector."""
    k, dim = centres.shape
    v = np.zeros((k, dim), np.float32)
    if len(descriptors):
        one_hot = _one_hot(_assign(descriptors, centres), k)
        v = one_hot.T @ descriptors - one_hot.sum(0)[:, None] * centres
        v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
    v = v.ravel()
    v = np.sign(v) * np.sqrt(np.abs(v))
    return v / max(np.linalg.norm(v), 1e-12)


def _descriptors(features: str | Path, name: str, fd) -> np.ndarray:
    return io.read_features(features, name, fd=fd)["descriptors"].T  # N x D


def fit_vocabulary(
    features: str | Path,
    names: list[str],
    num_words: int = 64,
    max_descriptors: int = 50_000,
    seed: int = 0,
) -> np.ndarray:
    """k-means vocabulary on a seeded sample of at most `max_descriptors` database descriptors."""
    rng = np.random.default_rng(seed)
    per_image = max(1, -(-max_descriptors // max(len(names), 1)))
    sample = []
    with io.open_h5(features) as fd:
        for name in names:
            d = _descriptors(features, name, fd)
            if len(d) > per_image:
                d = d[np.sort(rng.choice(len(d), per_image, replace=False))]
            sample.append(d)
    return kmeans(np.concatenate(sample), num_words, seed=seed)


def global_descriptors(features: str | Path, names: list[str], centres: np.ndarray) -> np.ndarray:
    """VLAD of each image, len(names) x (K * D)."""
    with io.open_h5(features) as fd:
        return np.stack(
            [vlad(_descriptors(features, n, fd), centres) for n in tqdm(names, desc="vlad")]
        )


def pairs_from_retrieval(
    features: str | Path,
    output: str | Path,
    num_matched: int,
    *,
    query_prefix: str | Sequence[str] | None = None,
    query_list: NameSource = None,
    db_prefix: str | Sequence[str] | None = None,
    db_list: NameSource = None,
    db_model: str | Path | None = None,
    db_features: str | Path | None = None,
    num_words: int = 64,
    max_descriptors: int = 50_000,
    seed: int = 0,
) -> Path:
    """For each query, the `num_matched` most similar database images by VLAD.

    Queries come from `query_list` or `features` (filtered by `query_prefix`); the database
    from `db_list`, else `db_model` or `db_features` (default `features`) filtered by
    `db_prefix`, minus the queries. A query is never paired with itself, so `query_list` =
    `db_list` gives the retrieval pairs of a set of images among themselves (SfM). The
    vocabulary is fitted on the database descriptors.
    """
    db_features = Path(db_features) if db_features is not None else Path(features)
    queries = _names_of(query_list, features, query_prefix)
    db = _names_of(db_list, db_features, db_prefix, db_model)
    query_set = set(queries)
    if db_features == Path(features) and db_list is None:  # an explicit list is taken as given
        db = [n for n in db if n not in query_set]
    if not queries:
        raise InputError(f"No query images found in {features} (prefix {query_prefix!r})")
    if not db:
        raise InputError(f"No database images found in {db_features} (prefix {db_prefix!r})")
    centres = fit_vocabulary(db_features, db, num_words, max_descriptors, seed)
    sim = (
        global_descriptors(features, queries, centres)
        @ global_descriptors(db_features, db, centres).T
    )
    invalid = np.array(queries)[:, None] == np.array(db)[None]
    pairs = [(queries[i], db[j]) for i, j in top_k_pairs(sim, invalid, num_matched)]
    logger.info("Writing %d retrieval pairs to %s.", len(pairs), output)
    return io.write_pairs(output, pairs)


def main(argv: list[str] | None = None) -> Path:
    parser = cli.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="method", required=True)
    p = sub.add_parser("exhaustive", help="all pairs of a list, or list x references")
    p.add_argument("--output", type=Path, required=True)
    p.add_argument("--image_list", type=cli.file)
    p.add_argument("--features", type=cli.file)
    p.add_argument("--ref_list", type=cli.file)
    p.add_argument("--ref_features", type=cli.file)
    p = sub.add_parser("poses", help="nearest images of a reference model")
    p.add_argument("--model", type=cli.folder, required=True)
    p.add_argument("--output", type=Path, required=True)
    p.add_argument("--num_matched", type=int, required=True)
    p.add_argument("--rotation_threshold", type=float, default=30.0)
    p = sub.add_parser("covisibility", help="images sharing most 3D points in a model")
    p.add_argument("--model", type=cli.folder, required=True)
    p.add_argument("--output", type=Path, required=True)
    p.add_argument("--num_matched", type=int, required=True)
    p = sub.add_parser("retrieval", help="VLAD retrieval of database images for queries")
    p.add_argument("--features", type=cli.file, required=True)
    p.add_argument("--output", type=Path, required=True)
    p.add_argument("--num_matched", type=int, required=True)
    p.add_argument("--query_prefix", nargs="+")
    p.add_argument("--query_list", type=cli.file)
    p.add_argument("--db_prefix", nargs="+")
    p.add_argument("--db_list", type=cli.file)
    p.add_argument("--db_model", type=cli.folder)
    p.add_argument("--db_features", type=cli.file)
    p.add_argument("--num_words", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.method == "exhaustive":
        return pairs_exhaustive(
            args.output,
            args.image_list,
            args.features,
            ref_names=args.ref_list,
            ref_features=args.ref_features,
        )
    if args.method == "poses":
        return pairs_from_poses(args.model, args.output, args.num_matched, args.rotation_threshold)
    if args.method == "covisibility":
        return pairs_from_covisibility(args.model, args.output, args.num_matched)
    return pairs_from_retrieval(
        args.features,
        args.output,
        args.num_matched,
        query_prefix=args.query_prefix,
        query_list=args.query_list,
        db_prefix=args.db_prefix,
        db_list=args.db_list,
        db_model=args.db_model,
        db_features=args.db_features,
        num_words=args.num_words,
        seed=args.seed,
    )


if __name__ == "__main__":
    cli.run(main)
