"""extraction.py: rendered images -> features file, read back with plain h5py."""

import cv2
import h5py
import numpy as np
import pytest
from feature_images import texture

from mambaglue_loc import io
from mambaglue_loc.extraction import confs, extract_features, main


@pytest.fixture
def image_dir(tmp_path):
    root = tmp_path / "images"
    (root / "db").mkdir(parents=True)
    cv2.imwrite(str(root / "db" / "a.png"), texture(0))
    cv2.imwrite(str(root / "db" / "b.jpg"), texture(1))
    cv2.imwrite(str(root / "flat.png"), np.full((60, 80), 128, np.uint8))
    return root


def test_presets_mirror_yaml():
    assert {"sift", "sift-colmap"} <= set(confs)
    assert confs["sift"]["model"] == {
        "name": "sift",
        "max_keypoints": 2048,
        "rootsift": True,
        "contrast_threshold": 0.01,
        "edge_threshold": 10,
        "n_octave_layers": 3,
    }
    assert confs["sift"]["preprocessing"] == {"grayscale": True, "resize_max": 1600}


def test_sift_layout_and_zero_keypoints(image_dir, tmp_path):
    path = extract_features("sift", image_dir, tmp_path / "out")
    assert path == tmp_path / "out" / "feats-sift.h5"
    assert io.list_images(path) == ["db/a.png", "db/b.jpg", "flat.png"]
    with h5py.File(path, "r") as f:
        group = f["db/a.png"]
        assert set(group) == {"keypoints", "descriptors", "scores", "scales", "oris", "image_size"}
        n = group["keypoints"].shape[0]
        assert 100 < n <= 2048 and group["keypoints"].shape == (n, 2)
        assert group["descriptors"].shape == (128, n)
        for key in group:
            if key != "image_size":
                assert group[key].dtype == np.float16, key
        assert list(group["image_size"][()]) == [320, 240]
        assert group["keypoints"].attrs["uncertainty"] == 1.0
        kp = group["keypoints"][()].astype(np.float32)
        assert kp.min() >= -0.5 and kp[:, 0].max() < 320 and kp[:, 1].max() < 240
        desc = group["descriptors"][()].astype(np.float32)
        np.testing.assert_allclose(np.linalg.norm(desc, axis=0), 1, atol=1e-2)  # RootSIFT
        flat = f["flat.png"]
        assert flat["keypoints"].shape == (0, 2) and flat["descriptors"].shape == (128, 0)


def test_resize_keeps_original_pixels(tmp_path):
    root = tmp_path / "images"
    root.mkdir()
    big = cv2.resize(texture(3), (640, 480), interpolation=cv2.INTER_CUBIC)
    cv2.imwrite(str(root / "big.png"), big)
    full = extract_features(
        {"model": {"name": "sift"}, "preprocessing": {"grayscale": True}},
        root,
        feature_path=tmp_path / "full.h5",
        as_half=False,
    )
    small = extract_features(
        {"model": {"name": "sift"}, "preprocessing": {"grayscale": True, "resize_max": 320}},
        root,
        feature_path=tmp_path / "small.h5",
        as_half=False,
    )
    f_full, f_small = io.read_features(full, "big.png"), io.read_features(small, "big.png")
    assert f_small["uncertainty"] == pytest.approx(2.0)
    assert list(f_small["image_size"]) == [640, 480]
    assert f_small["keypoints"][:, 0].max() > 400  # original pixels, not the 320-wide image
    # Keypoints found at half resolution lie on keypoints of the full image.
    d = np.linalg.norm(f_small["keypoints"][:, None] - f_full["keypoints"][None], axis=-1)
    assert np.median(d.min(1)) < 1.5
    assert f_full["keypoints"].dtype == np.float32


def test_skips_done_images_resumes_and_overwrites(image_dir, tmp_path):
    path = tmp_path / "feats.h5"
    extract_features("sift", image_dir, image_list=["db/a.png"], feature_path=path)
    with h5py.File(path, "a") as f:  # a sentinel, and what a kill mid-image leaves behind
        f["db/a.png/scores"][0] = 123
        f.create_group(io.TMP_GROUP).create_dataset("keypoints", data=np.zeros((2, 2)))
    extract_features("sift", image_dir, feature_path=path)
    with h5py.File(path, "r") as f:
        assert f["db/a.png/scores"][0] == 123  # skipped, not re-extracted
        assert io.TMP_GROUP not in f
    assert io.list_images(path) == ["db/a.png", "db/b.jpg", "flat.png"]
    extract_features("sift", image_dir, feature_path=path, overwrite=True)
    with h5py.File(path, "r") as f:
        assert f["db/a.png/scores"][0] != 123


def test_image_list_file_with_intrinsics(image_dir, tmp_path):
    listing = tmp_path / "queries.txt"
    listing.write_text("db/b.jpg PINHOLE 320 240 300 300 160 120\n")
    path = extract_features("sift", image_dir, tmp_path, image_list=listing)
    assert io.list_images(path) == ["db/b.jpg"]


def test_bad_inputs(image_dir, tmp_path):
    with pytest.raises(FileNotFoundError, match=r"db/missing\.png"):
        extract_features("sift", image_dir, tmp_path, image_list=["db/a.png", "db/missing.png"])
    (image_dir / "db" / "broken.jpg").write_bytes(b"\xff\xd8 truncated jpeg")
    with pytest.raises(ValueError, match=r"broken\.jpg"):
        extract_features("sift", image_dir, tmp_path, image_list=["db/broken.jpg"])
    assert "db/broken.jpg" not in io.list_images(tmp_path / "feats-sift.h5")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="No images"):
        extract_features("sift", tmp_path / "empty", tmp_path)
    with pytest.raises(FileNotFoundError, match="nowhere"):
        extract_features("sift", tmp_path / "nowhere", tmp_path)
    with pytest.raises(ValueError, match="Unknown extractors preset 'surf'"):
        extract_features("surf", image_dir, tmp_path)
    with pytest.raises(ValueError, match="max_keypoint"):
        extract_features({"model": {"name": "sift", "max_keypoint": 5}}, image_dir, tmp_path)
    with pytest.raises(ValueError, match="export_dir or feature_path"):
        extract_features("sift", image_dir)


def test_sift_colmap_and_max_keypoints(image_dir, tmp_path):
    conf = {**confs["sift-colmap"], "model": {"name": "sift-colmap", "max_keypoints": 100}}
    path = extract_features(conf, image_dir, tmp_path, image_list=["db/a.png", "flat.png"])
    feats = io.read_features(path, "db/a.png")
    assert 50 < len(feats["keypoints"]) <= 100 and feats["descriptors"].shape[0] == 128
    assert set(feats) >= {"scales", "oris", "scores", "image_size"}
    kp = feats["keypoints"]
    assert kp.min() >= -0.5 and kp[:, 0].max() < 320 and kp[:, 1].max() < 240
    assert len(io.read_features(path, "flat.png")["keypoints"]) == 0


def test_cli(image_dir, tmp_path):
    path = main(["--image_dir", str(image_dir), "--export_dir", str(tmp_path), "--as_float"])
    with h5py.File(path, "r") as f:
        assert f["db/a.png/keypoints"].dtype == np.float32
