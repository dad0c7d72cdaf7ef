"""Step: images -> local features file (`feats-<name>.h5`, the layout of formats.md).

Presets (`confs`) come from `configs/extractors/*.yaml`:
`{"output": "feats-sift", "model": {"name": "sift", ...}, "preprocessing": {...}}`.
Keypoints are detected on the image resized to `resize_max` and stored in ORIGINAL pixels.
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path

import cv2
import numpy as np

from . import cli, distributed, io
from .errors import InputError, MissingInputError
from .extractors import EXTRACTORS
from .presets import load_presets, merge, resolve

logger = logging.getLogger(__name__)

confs = load_presets("extractors")

default_preprocessing = {"grayscale": True, "resize_max": None, "resize_force": False}

CHUNK_SIZE = 8  # images per chunk: a few seconds of SIFT

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".ppm", ".pgm", ".bmp", ".tif", ".tiff", ".webp")


def list_image_names(image_dir: Path) -> list[str]:
    """Image names (paths relative to `image_dir`, '/'-separated) of all images below it."""
    if not image_dir.is_dir():
        raise MissingInputError(f"Image folder not found: {image_dir}")
    names = sorted(
        p.relative_to(image_dir).as_posix()
        for p in image_dir.rglob("*")
        if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file()
    )
    if not names:
        raise InputError(f"No images ({', '.join(IMAGE_EXTENSIONS)}) found in {image_dir}")
    return names


def _names_from(image_list: list[str] | str | Path) -> list[str]:
    if isinstance(image_list, (str, Path)):
        path = Path(image_list)
        if not path.exists():
            raise MissingInputError(f"Image list not found: {path}")
        # A plain list or a query list with intrinsics: the name is the first word.
        names = [line.split()[0] for line in path.read_text().splitlines() if line.strip()]
    else:
        names = list(image_list)
    if not names:
        raise InputError(f"The image list {image_list} is empty")
    return list(dict.fromkeys(names))


def decode_image(data: bytes, name: str | Path, grayscale: bool = True) -> np.ndarray:
    """An image file's bytes as uint8, as `cv2.imread` reads it (EXIF orientation included),
    grayscale H x W or RGB H x W x 3: the bytes travel to a Ray worker, the file need not be
    there."""
    flag = cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flag) if data else None
    if image is None:
        raise InputError(f"Cannot read image {name} (corrupt or unsupported format)")
    return image if grayscale else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def resize_image(image: np.ndarray, resize_max: int | None, force: bool = False) -> np.ndarray:
    """Scale so that the longer side is `resize_max` (only down unless `force`); area filter."""
    h, w = image.shape[:2]
    if not resize_max or (max(h, w) <= resize_max and not force):
        return image
    scale = resize_max / max(h, w)
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    return cv2.resize(image, size, interpolation=interp)


def build_extractor(conf: dict, preprocessing: dict | None = None):
    """Instantiate the extractor of `conf["model"]`; unknown options are an error, not ignored,
    and so are images of the wrong kind (`preprocessing["grayscale"]`) for it."""
    model_conf = dict(conf["model"])
    name = model_conf.pop("name")
    if name not in EXTRACTORS:
        raise InputError(f"Unknown extractor {name!r}; known: {', '.join(EXTRACTORS)}")
    cls = EXTRACTORS[name]
    unknown = set(model_conf) - set(cls.default_conf)
    if unknown:
        raise InputError(f"Unknown options {sorted(unknown)} for extractor {name!r}")
    if preprocessing is not None and preprocessing["grayscale"] != cls.grayscale:
        kind = "grayscale" if cls.grayscale else "RGB"
        raise InputError(
            f"The {name} extractor takes {kind} images: set preprocessing grayscale: "
            f"{str(cls.grayscale).lower()}"
        )
    return cls(model_conf)


def extract_image(extractor, image: np.ndarray, preprocessing: dict) -> dict[str, np.ndarray]:
    """Features of one uint8 image (grayscale or RGB) in the file layout, in original pixels."""
    h, w = image.shape[:2]
    resized = resize_image(image, preprocessing["resize_max"], preprocessing["resize_force"])
    pred = extractor(resized)
    scale = np.array([w / resized.shape[1], h / resized.shape[0]], np.float32)
    keypoints = (pred["keypoints"] + 0.5) * scale - 0.5
    out = {
        "keypoints": keypoints.astype(np.float32),
        "descriptors": np.ascontiguousarray(pred["descriptors"].T, dtype=np.float32),
        "scores": pred["scores"].astype(np.float32),
        "image_size": np.array([w, h], np.int64),
        "uncertainty": float(getattr(extractor, "detection_noise", 1.0) * scale.mean()),
    }
    if "scales" in pred:
        out["scales"] = (pred["scales"] * scale.mean()).astype(np.float32)
    if "oris" in pred:
        out["oris"] = pred["oris"].astype(np.float32)
    return out


def extract_features(
    conf: str | dict,
    image_dir: str | Path,
    export_dir: str | Path | None = None,
    *,
    image_list: list[str] | str | Path | None = None,
    feature_path: str | Path | None = None,
    as_half: bool = True,
    overwrite: bool = False,
    ray_address: str | None = None,
    workers: int | None = None,
    threads_per_worker: int | None = None,
) -> Path:
    """Extract local features of the images below `image_dir` (or of `image_list`).

    Writes `feature_path`, by default `export_dir/<conf output>.h5`, one group per image,
    skipping images already in the file unless `overwrite`. Returns the features path.
    Chunks of images run on `workers` threads of this process (default: one per core), or
    with `ray_address` on Ray actors (their bytes travel through the object store;
    mambaglue_loc.distributed); the file is that of one worker.
    """
    conf = resolve("extractors", conf)
    if "model" not in conf:
        raise InputError(f"Extractor conf needs a 'model' entry: {conf}")
    preprocessing = merge(default_preprocessing, conf.get("preprocessing"))
    image_dir = Path(image_dir)
    if feature_path is None:
        if export_dir is None:
            raise InputError("Give export_dir or feature_path to extract_features")
        feature_path = Path(export_dir) / f"{conf.get('output', 'feats')}.h5"
    feature_path = Path(feature_path)

    names = list_image_names(image_dir) if image_list is None else _names_from(image_list)
    missing = [n for n in names if not (image_dir / n).is_file()]
    if missing:
        raise MissingInputError(
            f"{len(missing)} image(s) of the list are not in {image_dir}, e.g. {missing[0]!r}"
        )
    build_extractor(conf, preprocessing)  # a bad conf or missing weights fail here, not later

    with (
        distributed.connect(
            ray_address, workers=workers, threads_per_worker=threads_per_worker
        ) as cluster,
        io.H5Writer(feature_path) as writer,
    ):
        todo = names if overwrite else [n for n in names if n not in writer]
        if not todo:
            logger.info("All %d images already in %s.", len(names), feature_path)
            return feature_path
        logger.info(
            "Extracting %s features of %d images into %s.",
            conf["model"]["name"],
            len(todo),
            feature_path,
        )
        chunks = [todo[i : i + CHUNK_SIZE] for i in range(0, len(todo), CHUNK_SIZE)]
        results = cluster.map(
            functools.partial(_ChunkExtractor, conf, preprocessing, image_dir),
            [distributed.Task(chunk, tuple(chunk), len(chunk)) for chunk in chunks],
            lambda name: (image_dir / name).read_bytes(),
            workers=workers,
            threads_per_worker=threads_per_worker,
            desc="extract",
            unit="img",
        )
        for chunk, chunk_features in zip(chunks, results, strict=True):
            for name, features in zip(chunk, chunk_features, strict=True):
                if isinstance(features, ValueError):  # a bad image: the ones before it are kept
                    raise features
                io.write_features(writer, name, features, as_half=as_half)
    return feature_path


class _ChunkExtractor:
    """The extractor built once (per process or Ray actor), applied to chunks of image names
    whose files' bytes come as `{name: bytes}` (`image_dir` only names them in errors)."""

    def __init__(self, conf: dict, preprocessing: dict, image_dir: Path):
        self.extractor = build_extractor(conf, preprocessing)
        self.preprocessing = preprocessing
        self.image_dir = image_dir

    def __call__(self, names: list[str], images: dict[str, bytes]) -> list[dict | ValueError]:
        """The features of each image, or the error of an image that does not decode, in its
        place: the driver writes the images before it, then raises it."""
        out: list[dict | ValueError] = []
        for name in names:
            try:
                image = decode_image(
                    images[name], self.image_dir / name, self.preprocessing["grayscale"]
                )
            except ValueError as error:
                out.append(error)
                break
            out.append(extract_image(self.extractor, image, self.preprocessing))
        return out


def main(argv: list[str] | None = None) -> Path:
    parser = cli.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--image_dir", type=cli.folder, required=True)
    parser.add_argument("--export_dir", type=Path)
    parser.add_argument("--feature_path", type=Path)
    parser.add_argument("--conf", default="sift", choices=sorted(confs))
    parser.add_argument("--image_list", type=cli.file, help="text file, one image name a line")
    parser.add_argument("--as_float", action="store_true", help="store float32, not float16")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    return extract_features(
        args.conf,
        args.image_dir,
        args.export_dir,
        image_list=args.image_list,
        feature_path=args.feature_path,
        as_half=not args.as_float,
        overwrite=args.overwrite,
    )


if __name__ == "__main__":
    cli.run(main)
