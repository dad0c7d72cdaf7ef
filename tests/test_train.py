"""Training: ground truth labels, a tiny run that lowers the loss, checkpoints and resume."""

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml

from mambaglue_loc.models import MambaGlue
from mambaglue_loc.models.mambaglue import PRESETS
from mambaglue_loc.presets import CONFIG_DIR
from mambaglue_loc.train.data import (
    CachedPairs,
    build_cache,
    cache_base,
    cache_paths,
    discover_photos,
)
from mambaglue_loc.train.ground_truth import IGNORE, UNMATCHABLE, matches_from_homography
from mambaglue_loc.train.losses import assignment_nll, confidence_loss, ranking_auc
from mambaglue_loc.train.trainer import (
    build_model,
    export_weights,
    load_conf,
    stage_data_conf,
    train,
)
from mambaglue_loc.train.trainer import main as train_cli


def write_photos(folder: Path, count: int = 6) -> Path:
    """Textured pictures SIFT can hold on to: random rectangles, circles and text."""
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(count):
        rng = np.random.default_rng(i)
        image = np.full((600, 800, 3), 128, np.uint8)
        for _ in range(120):
            x, y = rng.integers(0, 800), rng.integers(0, 600)
            colour = tuple(int(c) for c in rng.integers(0, 255, 3))
            if rng.random() < 0.5:
                w, h = rng.integers(10, 80, 2)
                cv2.rectangle(image, (int(x), int(y)), (int(x + w), int(y + h)), colour, -1)
            else:
                cv2.circle(image, (int(x), int(y)), int(rng.integers(5, 40)), colour, -1)
        cv2.putText(image, f"PHOTO {i}", (50, 300), cv2.FONT_HERSHEY_SIMPLEX, 3, (0, 0, 0), 5)
        cv2.imwrite(str(folder / f"photo_{i:02d}.jpg"), image)
    return folder


# Four homography pairs of 64 keypoints, and a model of 2 layers of width 32.
TINY_DATA_AND_MODEL = [
    "data.homography.val_percent=34",
    "data.homography.min_photo_keypoints=50",
    "data.homography.max_keypoints=64",
    "data.homography.min_matches=4",
    "data.homography.train_pairs=4",
    "data.homography.val_pairs=2",
    "model.descriptor_dim=32",
    "model.num_heads=2",
    "model.n_layers=2",
]


def tiny_conf(tmp_path: Path, steps: int = 12) -> dict:
    photos = write_photos(tmp_path / "photos")
    overrides = [
        f"cache_dir={tmp_path / 'cache'}",
        "cache_shards=1",
        f"data.homography.photo_dirs=[{photos}]",
        *TINY_DATA_AND_MODEL,
        f"stages.0.steps={steps}",
        "stages.0.train_pairs=4",
        "stages.0.warmup=0",
        "stages.0.lr=0.003",
        "stages.1.data=homography",
        "stages.1.steps=2",
        "stages.5.steps=3",
        "stages.5.train_pairs=4",
        "validate_every=100",
        "checkpoint_every=4",
        "log_every=1",
        "precision=fp32",
    ]
    conf = load_conf(CONFIG_DIR / "train" / "mambaglue_sift.yaml", overrides)
    # matching, scenes (here homography), and the weighted confidence stage
    return conf | {"stages": [*conf["stages"][:2], conf["stages"][5]]}


def test_homography_ground_truth_labels():
    H = np.array([[1, 0, 10], [0, 1, 5], [0, 0, 1]], float)
    kpts0 = np.array([[100, 100], [200, 200], [630, 100], [300, 300]], float)
    kpts1 = np.array([[110, 105], [211.5, 205], [500, 400]], float)  # 1.5 px off for point 1
    gt0, gt1 = matches_from_homography(kpts0, kpts1, H, (640, 480), (640, 480), 1.0, 5.0)
    assert gt0.tolist() == [0, IGNORE, UNMATCHABLE, UNMATCHABLE]
    assert gt1.tolist() == [0, IGNORE, UNMATCHABLE]  # point 2 of image 0 leaves the image


def test_orientation_picks_the_consistent_duplicate_and_vetoes_the_rest():
    H = np.array([[0, -1, 400], [1, 0, 0], [0, 0, 1]], float)  # a 90 degree rotation
    kpts0 = np.array([[100, 100], [100, 100], [200, 150]], float)  # one spot, two orientations
    kpts1 = np.array([[300, 100], [300, 100], [250, 200]], float)
    oris0 = np.array([0.0, 45.0, 10.0])
    oris1 = np.array([135.0, 90.0, 10.0])  # listed in the other order; the last one is off
    geometric, _ = matches_from_homography(kpts0, kpts1, H, (640, 480), (640, 480), 3.0, 5.0)
    assert geometric.tolist() == [0, IGNORE, 2]  # ties go to the first index
    gt0, gt1 = matches_from_homography(
        kpts0, kpts1, H, (640, 480), (640, 480), 3.0, 5.0, oris0, oris1, 30.0
    )
    assert gt0.tolist() == [1, 0, IGNORE] and gt1.tolist() == [1, 0, IGNORE]
    with pytest.raises(ValueError, match="oris0 and oris1"):
        matches_from_homography(kpts0, kpts1, H, (640, 480), (640, 480), 3.0, 5.0, None, None, 30.0)


TWIN_RECIPES = sorted(
    path.stem.removeprefix("lightglue_") for path in (CONFIG_DIR / "train").glob("lightglue_*.yaml")
)


@pytest.mark.parametrize("recipe", TWIN_RECIPES)
def test_each_lightglue_recipe_trains_on_its_twins_data_steps_and_seed(recipe: str):
    """The model card's fair comparison: each LightGlue recipe is its MambaGlue twin's, but for
    the preset and the weights it starts from: its own, or the same (released) ones."""
    confs = {
        preset: load_conf(CONFIG_DIR / "train" / f"{preset}_{recipe}.yaml")
        for preset in ("mambaglue", "lightglue")
    }
    starts = {preset: str(conf.pop("init_weights", preset)) for preset, conf in confs.items()}
    for preset, conf in confs.items():
        assert conf["model"].pop("preset") == preset
        assert preset in starts[preset] or starts["mambaglue"] == starts["lightglue"]
    assert confs["mambaglue"] == confs["lightglue"]


def test_photo_split_shares_no_photo(tmp_path: Path):
    folder = write_photos(tmp_path / "photos", count=12)
    train_set = discover_photos([folder], "train", 34)
    val_set = discover_photos([folder], "val", 34)
    assert train_set and val_set and not set(train_set) & set(val_set)
    assert len(train_set) + len(val_set) == 12
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="No photos"):
        discover_photos([tmp_path / "empty"], "train", 34)
    with pytest.raises(FileNotFoundError, match="missing"):
        discover_photos([folder, tmp_path / "missing"], "train", 34)


def test_confidence_metrics_tell_a_constant_head_from_a_ranking_one():
    assert ranking_auc(torch.tensor([0.1, 0.4, 0.8, 0.9]), torch.tensor([0, 0, 1, 1])) == 1.0
    assert ranking_auc(torch.tensor([0.2, 0.1, 0.5]), torch.tensor([0, 1, 1])) == 0.5
    assert ranking_auc(torch.full((5,), 0.7), torch.tensor([0, 1, 1, 0, 1])) == 0.5
    assert torch.isnan(ranking_auc(torch.tensor([0.3, 0.7]), torch.tensor([1, 1])))
    # 1 pair, 4 x 3 points, 2 layers; at layer 1 points 0 and 1 of image 0 match differently
    final = torch.full((1, 5, 4), -10.0)
    final[0, [0, 1, 2, 3], [0, 1, 2, 3]] = 0.0  # 0-0, 1-1, 2-2, 3 unmatched (dustbin)
    early = final.clone()
    early[0, 0, [0, 3]] = early[0, 0, [3, 0]]  # 0 unmatched at layer 1
    early[0, 1, [1, 2]] = early[0, 1, [2, 1]]  # 1 matched to 2 at layer 1
    batch = {f"image{i}": {"mask": torch.ones(1, n, dtype=torch.bool)} for i, n in ((0, 4), (1, 3))}
    for logits, auc in (([0.0, 0.0, 0.0, 0.0], 0.5), ([-3.0, -2.0, 2.0, 3.0], 1.0)):
        outputs = {
            "log_assignments": [early, final],
            "confidence_logits0": [torch.tensor([logits])],
            "confidence_logits1": [torch.zeros(1, 3)],
        }
        _, metrics = confidence_loss(outputs, batch)
        assert metrics["confidence_final_share"] == pytest.approx(0.5)
        assert metrics["confidence_auc"] == pytest.approx(auc)
    # logits 0: every term is log 2. Image 0 has 2 of 4 points changing, image 1 2 of 3 (its
    # columns 1 and 2 lose their rows); weighting changing points 3x: (2 + 7/3) / 2 * log 2
    outputs["confidence_logits0"] = [torch.zeros(1, 4)]
    assert confidence_loss(outputs, batch)[0] == pytest.approx(math.log(2))
    weighted = confidence_loss(outputs, batch, change_weight=3.0)[0]
    assert weighted == pytest.approx(13 / 6 * math.log(2))


def test_tiny_training_lowers_the_loss_and_resumes(tmp_path: Path):
    torch.set_num_threads(1)
    conf = tiny_conf(tmp_path, steps=12)
    output = tmp_path / "run"
    weights = train(conf, output)
    rows = (output / "metrics.csv").read_text().splitlines()[1:]
    losses = [float(r.split(",")[4]) for r in rows
              if ",matching,train,loss," in r]  # fmt: skip
    # 4 training pairs in one batch: the same batch every step, the loss must drop
    assert len(losses) == 12 and np.mean(losses[-3:]) < 0.95 * np.mean(losses[:3])
    assert conf["stages"][2]["loss_options"]["change_weight"] > 1
    assert sum(",confidence_2,train,confidence_auc," in r for r in rows) == 3
    loaded = MambaGlue(input_dim=128, descriptor_dim=32, num_heads=2, n_layers=2,
                       weights=str(weights))  # fmt: skip
    pair = CachedPairs(cache_paths(conf, "homography", "val"), 64)[0]
    batch = {k: {n: t[None] for n, t in v.items()} for k, v in pair.items() if k.startswith("im")}
    with torch.inference_mode():
        assert loaded.eval()(batch)["matches0"].shape == (1, 64)
    checkpoint = torch.load(output / "checkpoint.pth", weights_only=False)
    assert checkpoint["step"] == 12 + 2 + 3

    # Resume: a run interrupted at step 5 and resumed ends where an uninterrupted one does.
    one_stage = conf | {"stages": conf["stages"][:1]}
    uninterrupted, resumed = tmp_path / "uninterrupted", tmp_path / "resumed"
    train(one_stage, uninterrupted)
    (tmp_path / "one_stage.yaml").write_text(yaml.safe_dump(one_stage))
    cli = ["--conf", str(tmp_path / "one_stage.yaml"), "--output", str(resumed)]
    assert train_cli([*cli, "--stop_at", "5"]) is None
    assert torch.load(resumed / "checkpoint.pth", weights_only=False)["step"] == 5
    with pytest.raises(ValueError, match="Cannot stop at step 5: the run in .* is at step 5"):
        train_cli([*cli, "--resume", "--stop_at", "5"])  # passed: it would train to the end
    assert torch.load(resumed / "checkpoint.pth", weights_only=False)["step"] == 5
    never_reached = tmp_path / "never_reached"
    with pytest.raises(ValueError, match="Cannot stop at step 13: .* stages end at step 12"):
        train_cli(["--conf", str(tmp_path / "one_stage.yaml"), "--output", str(never_reached),
                   "--stop_at", "13"])  # fmt: skip
    assert not never_reached.exists()  # refused before anything was written
    train(one_stage, resumed, resume=True)
    rows = (resumed / "metrics.csv").read_text().splitlines()[1:]
    steps = [int(r.split(",")[0]) for r in rows if ",train,loss," in r]
    assert steps == list(range(1, 13))  # no step repeated or skipped
    a = torch.load(uninterrupted / "checkpoint.pth", weights_only=False)["model"]
    b = torch.load(resumed / "checkpoint.pth", weights_only=False)["model"]
    assert all(torch.allclose(a[k], b[k], atol=1e-5) for k in a)  # same as uninterrupted

    too_many = conf | {"stages": [conf["stages"][0] | {"train_pairs": 5}]}
    with pytest.raises(ValueError, match="asks for 5 training pairs; the homography cache holds 4"):
        train(too_many, tmp_path / "too_many")

    # Fine-tuning: init_weights starts from trained weights; at lr 0 they come out unchanged,
    # where the same stage without them starts from the initialisation.
    still = [conf["stages"][0] | {"steps": 1, "lr": 0.0}]
    tuned = train(conf | {"stages": still, "init_weights": str(weights)}, tmp_path / "tuned")
    fresh = train(conf | {"stages": still}, tmp_path / "fresh")
    trained = torch.load(weights, weights_only=True)["model"]
    for path, same in ((tuned, True), (fresh, False)):
        state = torch.load(path, weights_only=True)["model"]
        assert all(torch.equal(trained[k], state[k]) for k in trained) == same


def test_a_stage_data_options_label_its_own_cache(tmp_path: Path):
    """`data_options` relabel one stage's pairs: near misses (ignored) become unmatchable in a
    cache of that stage's own, and the other stages' cache is left as it was."""
    torch.set_num_threads(1)
    conf = tiny_conf(tmp_path, steps=1)
    strict = conf["stages"][0] | {"name": "strict", "data_options": {"negative_threshold": 3.0}}
    train(conf | {"stages": [conf["stages"][0], strict]}, tmp_path / "run")
    strict_conf = stage_data_conf(conf, strict)
    assert cache_paths(strict_conf, "homography", "train") != cache_paths(
        conf, "homography", "train"
    )

    def labels(c: dict) -> np.ndarray:
        pairs = CachedPairs(cache_paths(c, "homography", "train"), 64)
        return np.concatenate([pairs[i][f"gt_matches{j}"].numpy()
                               for i in range(len(pairs)) for j in (0, 1)])  # fmt: skip

    default, relabelled = labels(conf), labels(strict_conf)
    assert np.array_equal(default >= 0, relabelled >= 0)  # the same matches
    near_miss = (default == IGNORE) & (relabelled == UNMATCHABLE)
    assert near_miss.any() and np.all(relabelled[default == UNMATCHABLE] == UNMATCHABLE)


def test_aliked_pairs_are_cached_without_orientations_in_a_cache_of_their_own(tmp_path: Path):
    """The data conf's `extractor` picks the features (RGB for ALIKED, no scales/oris) and names
    the cache; `extractor: sift` spelled out keeps the SIFT cache's name."""
    torch.set_num_threads(1)
    conf = tiny_conf(tmp_path, steps=1)
    sift = conf["data"]["homography"]
    spelled_out = conf | {"data": {**conf["data"], "homography": sift | {"extractor": "sift"}}}
    assert cache_paths(spelled_out, "homography", "val") == cache_paths(conf, "homography", "val")
    data = {k: v for k, v in sift.items() if k != "max_orientation_error"} | {"extractor": "aliked"}
    aliked = conf | {"data": {**conf["data"], "homography": data}}
    base = cache_base(aliked, "homography", "val")
    assert base.name.startswith("homography-aliked-val-")
    assert base != cache_base(conf, "homography", "val")
    pairs = CachedPairs([build_cache(base, "homography", data, "val", 2, seed=0)], 64)
    assert len(pairs) == 2
    image = pairs[0]["image0"]
    assert set(image) == {"keypoints", "descriptors", "mask", "image_size"}
    assert image["descriptors"].shape == (64, 128) and 0 < image["mask"].sum() <= 64
    assert (pairs[0]["gt_matches0"] >= 0).sum() >= 4  # labels from the homography alone
    with pytest.raises(ValueError, match="needs the orientations"):  # ALIKED has none
        bad = data | {"max_orientation_error": 30.0}
        build_cache(tmp_path / "bad.h5", "homography", bad, "val", 1, seed=0)


def test_a_missing_cache_shard_is_named(tmp_path: Path):
    shard = tmp_path / "homography-val-0123abcd-1of2.h5"
    with pytest.raises(FileNotFoundError, match="homography-val-0123abcd-1of2.h5"):
        CachedPairs([shard], 64)


def test_unmatchable_weight_scales_only_the_unmatchable_terms():
    torch.manual_seed(0)
    log_assignment = torch.log_softmax(torch.randn(1, 4, 5).flatten(1), 1).view(1, 4, 5)
    gt0, gt1 = torch.tensor([[0, -1, -2]]), torch.tensor([[0, -1, -1, -2]])
    half, half_parts = assignment_nll(log_assignment, gt0, gt1)
    double, double_parts = assignment_nll(log_assignment, gt0, gt1, unmatchable_weight=2.0)
    assert torch.allclose(double_parts["nll_pos"], half_parts["nll_pos"])
    assert torch.allclose(double_parts["nll_neg"], 4 * half_parts["nll_neg"])
    assert torch.allclose(double - half, 3 * half_parts["nll_neg"])


def test_gpu_script_packs_photos_and_trains_both_presets_the_same_steps(tmp_path: Path):
    """scripts/train_on_gpu.py on the CPU, as the GPU machine runs it: without pycolmap, from
    a bundle of photos that keeps their splits, both presets for the same steps."""
    photos = write_photos(tmp_path / "photos", count=12)
    tiny = [
        f"cache_dir={tmp_path / 'cache'}",
        *TINY_DATA_AND_MODEL,
        "init_weights=",  # the shipped weights do not fit this tiny model
        "stages.0.batch_size=2",
        "stages.1.data=homography",  # rendering scenes takes longer than this test should
        "stages.1.batch_size=2",
        "stages.1.steps=1",
        "stages.2.batch_size=2",
        "stages.2.steps=2",
        "precision=fp32",
    ]
    script = Path(__file__).parents[1] / "scripts" / "train_on_gpu.py"
    blocker = tmp_path / "blocker"  # the GPU machine has no pycolmap: make sure none is needed
    (blocker / "pycolmap").mkdir(parents=True)
    (blocker / "pycolmap" / "__init__.py").write_text("raise ImportError('no pycolmap here')")
    env = os.environ | {"PYTHONPATH": os.pathsep.join([str(blocker), str(script.parents[1])])}
    bundle = tmp_path / "bundle"
    subprocess.run(
        [sys.executable, str(script), "pack", "--output", str(bundle), "--set",
         f"data.homography.photo_dirs=[{photos}]", *tiny],
        check=True, env=env,
    )  # fmt: skip
    for split in ("train", "val"):  # same photos, same splits
        names = [p.name for p in discover_photos([photos], split, 34)]
        assert [p.name for p in discover_photos([bundle / "photos"], split, 34)] == names
    output = tmp_path / "out"
    subprocess.run(
        [sys.executable, str(script), "run", "--bundle", str(bundle), "--minutes", "0.75",
         "--margin_seconds", "5", "--output", str(output), "--set", *tiny],
        check=True, env=env, timeout=300,
    )  # fmt: skip
    report = json.loads((output / "run.json").read_text())
    assert report["steps"]["mambaglue"] == report["steps"]["lightglue"] >= 1 + 1 + 2
    for preset in ("mambaglue", "lightglue"):
        # loads into its own preset (a file of the other one does not fit: its mixer differs)
        PRESETS[preset](input_dim=128, descriptor_dim=32, num_heads=2, n_layers=2,
                        weights=str(output / f"{preset}_sift.pth"))  # fmt: skip
        assert (output / f"{preset}_curves.png").stat().st_size > 0
        rows = (output / f"{preset}_metrics.csv").read_text().splitlines()
        assert any(",gpu_confidence,val," in r for r in rows)


def test_hard_pair_mining_keeps_the_highest_scoring_pairs_whole(tmp_path: Path):
    """scripts/mine_hard_pairs.py: the conf's train cache holds the pool's pairs of highest
    NLL, highest first, copied whole; its validation cache is the pool's."""
    photos = write_photos(tmp_path / "photos")
    tiny = [
        f"cache_dir={tmp_path / 'hard'}",
        "cache_shards=1",
        f"data.homography.photo_dirs=[{photos}]",
        *TINY_DATA_AND_MODEL,
        "data.homography.train_pairs=2",  # kept of the pool
        "precision=fp32",
    ]
    long_recipe = CONFIG_DIR / "train" / "mambaglue_sift_long.yaml"
    conf = load_conf(long_recipe, tiny)
    weights = export_weights(build_model(conf["model"]), tmp_path / "weights.pth")
    script = Path(__file__).parents[1] / "scripts" / "mine_hard_pairs.py"
    same_folder = subprocess.run(
        [sys.executable, str(script), "--conf", str(long_recipe), "--weights", str(weights),
         "--pool", "4", "--pool_cache_dir", str(tmp_path / "hard"), "--set", *tiny],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert same_folder.returncode != 0 and "is the conf's own cache_dir" in same_folder.stderr
    assert not (tmp_path / "hard").exists()
    subprocess.run(
        [sys.executable, str(script), "--conf", str(long_recipe),
         "--weights", str(weights), "--pool", "4", "--pool_cache_dir", str(tmp_path / "pool"),
         "--threads", "1", "--set", *tiny],
        check=True, timeout=300,
    )  # fmt: skip
    mined = json.loads((tmp_path / "hard" / "mined.json").read_text())
    nll = np.array(mined["pool_scores"]["nll"])
    assert len(nll) == 4 and mined["kept_pool_indices"] == list(np.argsort(-nll)[:2])
    pool_conf = load_conf(long_recipe, [*tiny, f"cache_dir={tmp_path / 'pool'}"])
    pool = CachedPairs(cache_paths(pool_conf, "homography", "train"), 64)
    hard = CachedPairs(cache_paths(conf, "homography", "train"), 64)
    assert len(hard) == 2
    for new, old in enumerate(mined["kept_pool_indices"]):
        a, b = hard[new], pool[old]
        assert torch.equal(a["gt_matches0"], b["gt_matches0"])
        assert torch.equal(a["image1"]["descriptors"], b["image1"]["descriptors"])
    for source, copy in zip(cache_paths(pool_conf, "homography", "val"),
                            cache_paths(conf, "homography", "val"), strict=True):  # fmt: skip
        assert copy.read_bytes() == source.read_bytes()
    assert not list((tmp_path / "hard").glob("*.partial"))
    assert not list((tmp_path / "hard").glob(".*.tmp"))  # atomic_output's temporary files


def test_mambaglue_aliked_fine_tunes_from_the_released_lightglue(tmp_path: Path):
    """Issue 49's recipe on a few cached ALIKED pairs: the paper-size MambaGlue starts from the
    released LightGlue (no network), the distillation term is logged, the loss goes down, and
    the weights load; pairs of another extractor are refused before anything is written."""
    torch.set_num_threads(1)
    photos = write_photos(tmp_path / "photos")
    overrides = [
        f"cache_dir={tmp_path / 'cache'}",
        "cache_shards=1",
        f"data.homography.photo_dirs=[{photos}]",
        "data.homography.min_photo_keypoints=50",
        "data.homography.max_keypoints=48",
        "data.homography.min_matches=4",
        "data.homography.train_pairs=2",
        "data.homography.val_pairs=2",
        "stages.0.steps=6",
        "stages.0.warmup=0",
        "stages.0.lr=0.0003",
        "validate_every=100",
        "checkpoint_every=100",
        "log_every=1",
        "precision=fp32",
    ]
    conf = load_conf(CONFIG_DIR / "train" / "mambaglue_aliked_ft.yaml", overrides)
    conf = conf | {"stages": conf["stages"][:1]}
    weights = train(conf, tmp_path / "run")
    rows = (tmp_path / "run" / "metrics.csv").read_text().splitlines()[1:]

    def values(name: str) -> list[float]:
        return [float(r.split(",")[4]) for r in rows if f",matching,train,{name}," in r]

    losses = values("loss")
    assert len(losses) == 6 and losses[-1] < losses[0]  # the same 2 pairs every step
    assert len(values("distill_nll")) == 6
    model = MambaGlue(features="aliked", weights=str(weights))
    assert model.conf["n_layers"] == 9 and model.conf["descriptor_dim"] == 256
    sift_pairs = conf | {"data": {**conf["data"], "homography": {
        **conf["data"]["homography"], "extractor": "sift"}}}  # fmt: skip
    with pytest.raises(ValueError, match="trains on sift pairs .* the model is for aliked"):
        train(sift_pairs, tmp_path / "refused")
    assert not (tmp_path / "refused").exists()


def test_cache_workers_end_with_the_trainer(tmp_path: Path):
    """A worker that ran `die_with_parent` ends when the process that started it is killed, so
    no orphan keeps a cache shard locked for the next `--resume`."""
    if not sys.platform.startswith("linux"):
        pytest.skip("PR_SET_PDEATHSIG is Linux's")
    pid_file, script = tmp_path / "worker.pid", tmp_path / "trainer.py"
    script.write_text(
        "import multiprocessing, os, pathlib, sys, time\n"
        "from mambaglue_loc.train.data import die_with_parent\n"
        "def work(path):\n"
        "    pathlib.Path(path).write_text(str(os.getpid()))\n"
        "    time.sleep(60)\n"
        "if __name__ == '__main__':\n"
        "    with multiprocessing.get_context('spawn').Pool(1, die_with_parent) as pool:\n"
        "        pool.apply(work, (sys.argv[1],))\n"
    )
    parent = subprocess.Popen([sys.executable, str(script), str(pid_file)])
    deadline = time.monotonic() + 60
    while not (pid_file.exists() and pid_file.read_text()):
        assert time.monotonic() < deadline and parent.poll() is None
        time.sleep(0.1)
    worker = int(pid_file.read_text())
    parent.kill()
    parent.wait()
    while time.monotonic() < deadline:
        try:
            state = Path(f"/proc/{worker}/stat").read_text().split()[2]
        except FileNotFoundError:
            return
        if state == "Z":
            return  # ended, not yet reaped
        time.sleep(0.1)
    os.kill(worker, signal.SIGKILL)
    raise AssertionError("the cache worker outlived its trainer")
