"""Training pairs, generated here and cached: homographies of real photos, and rendered scenes.

Every pair is a pure function of (dataset conf, seed, index), so a cache can be rebuilt, two
models can be trained on exactly the same pairs, and an interrupted build resumes where it
stopped. Features come from the pipeline's extractor preset named by the data conf's
`extractor` (configs/extractors; `sift` when absent), with the pipeline's conf, so the weights
fit what users extract.

- `homography`: photos from Debian's wallpaper packages (see `docs/model_card.md`), split into
  train/val by file name so that the two splits share no photo; two random homographies of a
  photo plus photometric changes (brightness, contrast, gamma, noise, blur, night-like
  darkening and colour casts).
- `scenes`: two nearby views of a synthetic scene (`mambaglue_loc.synthetic`), day or night,
  with ground truth from depth and relative pose.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import signal
import sys
from pathlib import Path

import cv2
import h5py
import numpy as np
import torch
from tqdm import tqdm

from ..extraction import build_extractor
from ..extraction import confs as extraction_confs
from ..extractors import EXTRACTORS
from ..io import open_h5
from .ground_truth import matches_from_depth, matches_from_homography

logger = logging.getLogger(__name__)

PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png")
FEATURE_KEYS = ("keypoints", "descriptors", "scales", "oris")  # scales, oris: SIFT only
DEFAULT_EXTRACTOR = "sift"
TEXTURE_EXTRACTOR = "sift"  # judges the photos' texture whatever the pairs' extractor


def discover_photos(dirs: tuple[str, ...] | list[str], split: str, val_percent: int) -> list[Path]:
    """Photos under `dirs`, deduplicated by content path, assigned to train/val by a hash of
    their file name (the same photo always lands in the same split)."""
    missing = [str(root) for root in dirs if not Path(root).is_dir()]
    if missing:  # a missing folder would silently change which photo each pair uses
        raise FileNotFoundError(
            f"Photo directories {missing} do not exist; install the training photos with "
            "`bash scripts/install_training_photos.sh`"
        )
    found = {}
    for root in dirs:
        for path in sorted(Path(root).rglob("*")):
            if path.suffix.lower() in PHOTO_SUFFIXES and path.is_file():
                found.setdefault(os.path.realpath(path), path)
    photos = []
    for real in sorted(found):
        bucket = int(hashlib.md5(Path(real).name.encode()).hexdigest(), 16) % 100
        if (bucket < val_percent) == (split == "val"):
            photos.append(Path(real))
    if not photos:
        raise FileNotFoundError(
            f"No photos for the {split} split under {list(dirs)}; install the training photos "
            "with `bash scripts/install_training_photos.sh`"
        )
    return photos


class DataExtractor:
    """The extractor preset `name` (configs/extractors) at any keypoint budget, fed grayscale or
    RGB as its class takes. One instance per budget: a learned network fixes its budget when
    built (kornia's ALIKED), and the texture check and the pairs ask for different ones."""

    def __init__(self, name: str = DEFAULT_EXTRACTOR):
        self.name, self.model_conf = name, extractor_model(name)
        cls = EXTRACTORS[self.model_conf["name"]]
        self.grayscale, self.features = cls.grayscale, cls.features
        self._by_budget: dict = {}

    def __call__(self, image_rgb: np.ndarray, max_keypoints: int) -> dict[str, np.ndarray]:
        """Features of an RGB uint8 image with at most `max_keypoints` keypoints, in its pixels
        (no resizing: the pairs are smaller than every preset's `resize_max`)."""
        if max_keypoints not in self._by_budget:
            model = {**self.model_conf, "max_keypoints": max_keypoints}
            self._by_budget[max_keypoints] = build_extractor({"model": model})
        image = cv2.cvtColor(image_rgb, cv2.COLOR_RGB2GRAY) if self.grayscale else image_rgb
        return self._by_budget[max_keypoints](image)


def extractor_of(conf: dict) -> str:
    """The extractor preset of a data conf (`sift` when it names none)."""
    return conf.get("extractor", DEFAULT_EXTRACTOR)


def without_extractor(conf: dict) -> tuple[dict, dict]:
    """A data conf without its `extractor` key, and that extractor's preset model conf: the
    two halves a cache name is made of, so a cache is named by the extractor's conf."""
    return {k: v for k, v in conf.items() if k != "extractor"}, extractor_model(extractor_of(conf))


def extractor_model(name: str) -> dict:
    """A copy of the model conf of the extractor preset `name`; an unknown name is a ValueError
    listing the presets."""
    if name not in extraction_confs:
        raise ValueError(f"Unknown extractor preset {name!r}; known: {sorted(extraction_confs)}")
    return dict(extraction_confs[name]["model"])


def extractor_tag(conf: dict) -> str:
    """`<extractor>-` in a cache's file name for a learned extractor, nothing for SIFT (its
    caches were named before the key existed and keep their names)."""
    name = extractor_of(conf)
    return "" if name == DEFAULT_EXTRACTOR else f"{name}-"


def extract(
    extractor: DataExtractor, image_rgb: np.ndarray, max_keypoints: int
) -> dict[str, np.ndarray]:
    """`extractor`'s features of an RGB image, at most `max_keypoints`."""
    return extractor(image_rgb, max_keypoints)


# ---------------------------------------------------------------------------------------------
# Photometric changes (day and night-like)
# ---------------------------------------------------------------------------------------------
def photometric(image: np.ndarray, rng: np.random.Generator, night_probability: float):
    """Random brightness, contrast, gamma, colour, blur and noise; sometimes a night look."""
    x = image.astype(np.float32) / 255.0
    if rng.random() < night_probability:
        x = x ** rng.uniform(1.5, 2.5) * rng.uniform(0.15, 0.45)  # dark, crushed shadows
        cast = np.array([1.0, rng.uniform(0.6, 0.85), rng.uniform(0.3, 0.6)], np.float32)
        x = x * cast  # sodium street-lamp orange
        h, w = x.shape[:2]
        for _ in range(rng.integers(1, 4)):  # light pools
            cx, cy, r = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0.15, 0.5) * w
            yy, xx = np.mgrid[:h, :w]
            x = x * (1 + 2.0 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / r**2))[..., None]
        noise = rng.uniform(0.02, 0.05)
    else:
        x = x * rng.uniform(0.6, 1.4) + rng.uniform(-0.1, 0.1)
        mean = x.mean()
        x = (x - mean) * rng.uniform(0.7, 1.3) + mean
        x = np.clip(x, 0, 1) ** rng.uniform(0.7, 1.4)
        x = x * rng.uniform(0.85, 1.15, size=3).astype(np.float32)
        noise = rng.uniform(0.0, 0.02)
    if rng.random() < 0.4:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.5, 1.5))
    x = x + rng.normal(0, noise, x.shape).astype(np.float32)
    return (np.clip(x, 0, 1) * 255).round().astype(np.uint8)


# ---------------------------------------------------------------------------------------------
# Homography pairs
# ---------------------------------------------------------------------------------------------
def sample_homography(
    photo_size: tuple[int, int], out_size: tuple[int, int], rng: np.random.Generator, conf: dict
) -> np.ndarray:
    """A homography from output pixels to photo pixels: a random crop of the photo, scaled,
    rotated and seen in perspective, that stays inside the photo."""
    pw, ph = photo_size
    w, h = out_size
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64)
    base = min(pw / w, ph / h)  # largest scale at which the crop fits
    for _ in range(50):
        scale = base * np.exp(rng.uniform(np.log(conf["min_scale"]), 0))
        angle = np.deg2rad(rng.uniform(-conf["max_angle"], conf["max_angle"]))
        rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        quad = (corners - [w / 2, h / 2]) * scale
        quad = quad + rng.uniform(-1, 1, (4, 2)) * conf["perspective"] * scale * [w, h]
        quad = quad @ rot.T
        lo, hi = -quad.min(0), np.array([pw, ph]) - quad.max(0)
        if np.all(lo < hi):
            quad = quad + rng.uniform(lo, hi)
            return cv2.getPerspectiveTransform(corners.astype(np.float32), quad.astype(np.float32))
    return cv2.getPerspectiveTransform(
        corners.astype(np.float32), (corners * base).astype(np.float32)
    )


class PhotoCache:
    """Photos decoded once and downscaled to at most `max_side` pixels."""

    def __init__(self, paths: list[Path], max_side: int):
        self.paths, self.max_side, self._images = paths, max_side, {}
        self.usable = list(range(len(paths)))

    def __getitem__(self, i: int) -> np.ndarray:
        if i not in self._images:
            image = cv2.imread(str(self.paths[i]), cv2.IMREAD_COLOR)
            if image is None:
                raise OSError(f"Cannot read training photo {self.paths[i]}")
            scale = self.max_side / max(image.shape[:2])
            if scale < 1:
                image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            self._images[i] = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        return self._images[i]


def textured_photos(photos: PhotoCache, min_keypoints: int) -> list[int]:
    """Indices of photos with enough texture for SIFT (many wallpapers are smooth art), judged
    by SIFT whatever the pairs' extractor, so that every extractor draws from the same photos."""
    extractor = DataExtractor(TEXTURE_EXTRACTOR)
    keep = []
    for i in tqdm(range(len(photos.paths)), desc="photo texture check"):
        small = cv2.resize(photos[i], (640, 480), interpolation=cv2.INTER_AREA)
        if len(extract(extractor, small, 4 * min_keypoints)["keypoints"]) >= min_keypoints:
            keep.append(i)
    return keep


def homography_pair(
    photos: PhotoCache, index: int, seed: int, conf: dict, extractor: DataExtractor
):
    """Resamples (with the same generator) until both images have enough matches."""
    rng = np.random.default_rng([seed, index])
    return _with_enough_matches(lambda: _homography_pair(photos, rng, conf, extractor), conf, 20)


def _with_enough_matches(draw, conf: dict, tries: int):
    """The first of up to `tries` draws with `min_matches` ground-truth matches (else the last):
    a pair without matches teaches nothing."""
    for _ in range(tries):
        pair = draw()
        if (pair[1] >= 0).sum() >= conf["min_matches"]:
            break
    return pair


def _homography_pair(
    photos: PhotoCache, rng: np.random.Generator, conf: dict, extractor: DataExtractor
):
    photo = photos[photos.usable[int(rng.integers(len(photos.usable)))]]
    size = tuple(conf["image_size"])
    H0 = sample_homography(photo.shape[1::-1], size, rng, conf)
    H1 = sample_homography(photo.shape[1::-1], size, rng, conf)
    images = [
        cv2.warpPerspective(photo, H, size, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        for H in (H0, H1)
    ]
    # Optional per-image `night_probabilities` (the evaluation forces night on image 1 only).
    night = conf.get("night_probabilities", (conf["night_probability"],) * 2)
    images = [photometric(im, rng, p) for im, p in zip(images, night, strict=True)]
    feats = [extract(extractor, im, conf["max_keypoints"]) for im in images]
    H_1from0 = np.linalg.inv(H1) @ H0
    gt0, gt1 = homography_labels(feats[0], feats[1], H_1from0, size, conf)
    return feats, gt0, gt1, {"H_1from0": H_1from0, "image_size": np.array(size)}


def homography_labels(
    feats0: dict, feats1: dict, H_1from0: np.ndarray, size: tuple[int, int], conf: dict
) -> tuple[np.ndarray, np.ndarray]:
    """The training labels of two same-size images related by `H_1from0`, with the thresholds
    of the data conf `conf`."""
    return matches_from_homography(
        feats0["keypoints"],
        feats1["keypoints"],
        H_1from0,
        size,
        size,
        conf["positive_threshold"],
        conf["negative_threshold"],
        feats0.get("oris"),  # None without orientations (learned features)
        feats1.get("oris"),
        conf.get("max_orientation_error"),
    )


# ---------------------------------------------------------------------------------------------
# Rendered scene pairs
# ---------------------------------------------------------------------------------------------
def scene_pair(scenes: dict, index: int, seed: int, conf: dict, extractor: DataExtractor):
    """Two nearby views of scene number index // pairs_per_scene (cycling through the seeds);
    resampled (same generator) until they share enough matches."""
    from .. import synthetic

    rng = np.random.default_rng([seed, index])
    seeds = conf["scene_seeds"]
    scene_seed = int(seeds[(index // conf["pairs_per_scene"]) % len(seeds)])
    if scene_seed not in scenes:
        scenes.clear()  # one scene in memory at a time; consecutive indices share it
        scenes[scene_seed] = synthetic.build_scene(scene_seed, conf.get("scene_conf"))
    return _with_enough_matches(
        lambda: _scene_pair(scenes[scene_seed], rng, conf, extractor), conf, 10
    )


def _scene_pair(scene, rng: np.random.Generator, conf: dict, extractor: DataExtractor):
    from .. import synthetic

    w, h = conf["image_size"]
    K = synthetic.intrinsics(w, h, conf["focal"])
    pose0 = synthetic.sample_camera_poses(scene, 1, rng)[0]
    pose1 = synthetic.sample_camera_poses(scene, 1, rng, near=[pose0])[0]
    views = []
    for pose in (pose0, pose1):
        night = bool(rng.random() < conf["night_probability"])
        views.append(synthetic.render_view(scene, K, pose, w, h, night=night, rng=rng))
    feats = [extract(extractor, image, conf["max_keypoints"]) for image, _ in views]
    T = [np.eye(4) for _ in range(2)]
    for Ti, (R, t) in zip(T, (pose0, pose1), strict=True):
        Ti[:3, :3], Ti[:3, 3] = R, t
    T_1from0 = T[1] @ np.linalg.inv(T[0])
    gt0, gt1 = matches_from_depth(
        feats[0]["keypoints"],
        feats[1]["keypoints"],
        views[0][1],
        views[1][1],
        K,
        K,
        T_1from0,
        conf["positive_threshold"],
        conf["negative_threshold"],
        feats[0].get("oris"),
        feats[1].get("oris"),
        conf.get("max_orientation_error"),
    )
    return feats, gt0, gt1, {"T_1from0": T_1from0, "K": K, "image_size": np.array((w, h))}


# ---------------------------------------------------------------------------------------------
# The cache: one HDF5 group per pair index, written whole or not at all.
# ---------------------------------------------------------------------------------------------
def shard_path(path: Path, shard: int, num_shards: int) -> Path:
    return path.with_name(f"{path.stem}-{shard}of{num_shards}{path.suffix}")


def build_cache(
    path: Path,
    kind: str,
    conf: dict,
    split: str,
    num_pairs: int,
    seed: int,
    shard: int = 0,
    num_shards: int = 1,
) -> Path:
    """Generate the pairs i in [0, num_pairs) with i % num_shards == shard into the shard's
    file, skipping those already there (so a killed build resumes)."""
    path = shard_path(path, shard, num_shards)
    path.parent.mkdir(parents=True, exist_ok=True)
    done = set()
    if path.exists():  # read-only first: concurrent trainers may share a finished cache
        with h5py.File(path, "r") as f:
            done = {int(k) for k in f.keys() if f[k].attrs.get("complete", False)}
    todo = [i for i in range(shard, num_pairs, num_shards) if i not in done]
    if not todo:
        return path
    extractor = DataExtractor(extractor_of(conf))
    if kind == "homography":
        photos = PhotoCache(
            discover_photos(conf["photo_dirs"], split, conf["val_percent"]), conf["max_side"]
        )
        photos.usable = textured_photos(photos, conf["min_photo_keypoints"])
        logger.info("%d of %d %s photos have texture", len(photos.usable), len(photos.paths), split)

        def make(i):
            return homography_pair(photos, i, seed, conf, extractor)
    elif kind == "scenes":
        scenes: dict = {}

        def make(i):
            return scene_pair(scenes, i, seed, conf, extractor)
    else:
        raise ValueError(f"Unknown training data kind {kind!r} (homography | scenes)")
    logger.info("Generating %d %s %s pairs into %s", len(todo), kind, split, path)
    with h5py.File(path, "a") as f:
        for i in tqdm(todo, desc=f"{kind}-{split} pairs", smoothing=0.05):
            feats, gt0, gt1, extra = make(i)
            key = str(i)
            if key in f:
                del f[key]
            group = f.create_group(key)
            for j, feat in enumerate(feats):
                for name in (k for k in FEATURE_KEYS if k in feat):  # no scales/oris: learned
                    dtype = np.float16 if name == "descriptors" else np.float32
                    group.create_dataset(f"{name}{j}", data=feat[name].astype(dtype))
            group.create_dataset("gt_matches0", data=gt0.astype(np.int16))
            group.create_dataset("gt_matches1", data=gt1.astype(np.int16))
            for name, value in extra.items():
                group.create_dataset(name, data=value)
            group.attrs["complete"] = True
            f.flush()
    return path


class CachedPairs(torch.utils.data.Dataset):
    """Pairs from a cache (its shard files), padded to `max_keypoints` with a validity mask
    (for batching); indexed in pair order whatever shard holds a pair."""

    def __init__(self, paths: list[Path], max_keypoints: int, limit: int | None = None):
        self.paths, self.max_keypoints = [Path(p) for p in paths], max_keypoints
        keys = []
        for j, path in enumerate(self.paths):
            with open_h5(path) as f:  # a missing or corrupt shard is named
                keys += [(int(k), j) for k in f if f[k].attrs.get("complete", False)]
        self.keys = sorted(keys)[:limit]
        if not self.keys:
            raise ValueError(f"Training cache {self.paths} holds no complete pair")
        self._files = {}

    def __len__(self) -> int:
        return len(self.keys)

    def __getitem__(self, index: int) -> dict:
        key, shard = self.keys[index]
        if shard not in self._files:
            self._files[shard] = open_h5(self.paths[shard])
        group = self._files[shard][str(key)]
        size = torch.from_numpy(group["image_size"][()].astype(np.float32))
        item = {}
        for j in (0, 1):
            n = group[f"keypoints{j}"].shape[0]
            pad = self.max_keypoints - n
            if pad < 0:
                raise ValueError(f"{self.paths[shard]}:{key} has {n} > max_keypoints")
            image = {}
            for name in (k for k in FEATURE_KEYS if f"{k}{j}" in group):
                value = torch.from_numpy(group[f"{name}{j}"][()].astype(np.float32))
                image[name] = torch.cat([value, value.new_zeros((pad, *value.shape[1:]))])
            image["mask"] = torch.arange(self.max_keypoints) < n
            image["image_size"] = size
            item[f"image{j}"] = image
            gt = torch.from_numpy(group[f"gt_matches{j}"][()].astype(np.int64))
            item[f"gt_matches{j}"] = torch.cat([gt, gt.new_full((pad,), -2)])
        if "H_1from0" in group:
            item["H_1from0"] = torch.from_numpy(group["H_1from0"][()])
        return item


def cache_base(conf: dict, kind: str, split: str) -> Path:
    """A cache's name before sharding: named by its data conf, so changing the conf never
    reuses stale pairs (the pair counts are left out: pair i does not depend on them), and by
    its extractor's conf unless that is SIFT (whose caches were named before the key existed,
    and keep their names)."""
    data = conf["data"][kind]
    identity, extractor = without_extractor(
        {k: v for k, v in data.items() if not k.endswith("_pairs")}
    )
    key: tuple = (sorted(identity.items()), conf["seed"])
    if extractor_tag(data):
        key = (*key, sorted(extractor.items()))
    digest = hashlib.md5(repr(key).encode()).hexdigest()[:8]
    return Path(conf["cache_dir"]) / f"{kind}-{extractor_tag(data)}{split}-{digest}.h5"


def cache_paths(conf: dict, kind: str, split: str) -> list[Path]:
    """The shard files of a cache."""
    base = cache_base(conf, kind, split)
    return [shard_path(base, k, conf["cache_shards"]) for k in range(conf["cache_shards"])]


def _build_shard(args: tuple) -> None:
    conf, kind, split, shard = args
    torch.set_num_threads(1)
    data_conf = dict(conf["data"][kind])
    if split == "val" and kind == "scenes":
        data_conf["scene_seeds"] = data_conf["val_scene_seeds"]
    seed = conf["seed"] + (0 if split == "train" else 10_000)
    build_cache(
        cache_base(conf, kind, split),
        kind,
        data_conf,
        split,
        data_conf[f"{split}_pairs"],
        seed,
        shard,
        conf["cache_shards"],
    )


def build_caches(conf: dict, kinds: list[str], workers: int) -> None:
    """Build the train and val caches of `kinds`, one process per shard."""
    jobs = [
        (conf, kind, split, k)
        for kind in kinds
        for split in ("val", "train")
        for k in range(conf["cache_shards"])
    ]
    if workers <= 1:
        for job in jobs:
            _build_shard(job)
        return
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(workers, die_with_parent) as pool:
        list(pool.imap(_build_shard, jobs))


def die_with_parent() -> None:
    """A pool worker's initializer: on Linux the worker gets SIGTERM when the process that
    started it dies. Without it a killed trainer left its cache workers running, holding the
    shards' file locks, and the next `--resume` failed to open them."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # 1: PR_SET_PDEATHSIG
