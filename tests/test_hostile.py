# ruff: noqa: E501  (the tables read best one mutation a line)
"""Hostile input, table by table: each mutation of an input file gets an error naming the file
and the item (or a documented handling), from the step that reads it, and no corrupted output;
`mambaglue_loc.check` finds every file mutation too."""

import argparse
import shutil
from pathlib import Path

import cv2
import h5py
import numpy as np
import pycolmap
import pytest
import torch
import toy_scene
from PIL import Image

from mambaglue_loc import check, io, triangulation
from mambaglue_loc.extraction import extract_features
from mambaglue_loc.matching import match_features
from mambaglue_loc.models.mambaglue import WEIGHTS_DIR, MambaGlue
from mambaglue_loc.train import trainer

N = 20  # keypoints per image


def base_features(path: Path, names=("a.jpg", "b.jpg", "c.jpg")) -> Path:
    rng = np.random.default_rng(0)
    with io.H5Writer(path) as writer:
        for name in names:
            io.write_features(writer, name, {
                "keypoints": rng.uniform(0, 99, (N, 2)).astype(np.float32),
                "descriptors": rng.random((128, N)).astype(np.float32),
                "scores": np.ones(N, np.float32),
                "image_size": np.array([100, 100]),
            })  # fmt: skip
    return path


def truncate(path: Path) -> None:
    with open(path, "r+b") as f:
        f.truncate(path.stat().st_size // 2)


def replace(key: str, value=None):
    def mutate(path: Path) -> None:
        with h5py.File(path, "a") as f:
            old = f[key][()]
            del f[key]
            if value is not None:
                f[key] = value(old)

    return mutate


FILE_MUTATIONS = {
    "truncated": (truncate, "corrupt or truncated"),
    "zero bytes": (lambda p: p.write_bytes(b""), "corrupt or truncated"),
    "not HDF5": (lambda p: p.write_text("name0 name1\n" * 100), "corrupt or truncated"),
}
FEATURE_MUTATIONS = {
    **FILE_MUTATIONS,
    "no keypoints": (replace("b.jpg/keypoints"), "'b.jpg'.*no 'keypoints'"),
    "descriptors N x D": (replace("b.jpg/descriptors", lambda d: d.T), "'b.jpg'.*N x D"),
    "descriptors int": (replace("b.jpg/descriptors", lambda d: (d * 9).astype(np.int32)), "'b.jpg'.*D x N float"),
    "descriptors 1-D": (replace("b.jpg/descriptors", lambda d: d[0]), "'b.jpg'.*D x N float"),
    "NaN keypoints": (replace("b.jpg/keypoints", lambda k: np.where(k > 90, np.nan, k)), "'b.jpg'.*NaN"),
    "infinite keypoints": (replace("b.jpg/keypoints", lambda k: k + np.inf), "'b.jpg'.*infinite"),
    "keypoints outside": (replace("b.jpg/keypoints", lambda k: k * 3), "'b.jpg'.*outside the 100 x 100"),
    "keypoints N x 3": (replace("b.jpg/keypoints", lambda k: np.c_[k, k[:, :1]]), "'b.jpg'.*N x 2"),
    "image_size missing": (replace("b.jpg/image_size"), "'b.jpg'.*no 'image_size'"),
    "scores of another length": (replace("b.jpg/scores", lambda s: s[:-1]), "'b.jpg'.*scores"),
}  # fmt: skip


@pytest.mark.parametrize("mutation", FEATURE_MUTATIONS)
def test_features_mutations(tmp_path, mutation):
    mutate, message = FEATURE_MUTATIONS[mutation]
    features = base_features(tmp_path / "feats.h5")
    pairs = io.write_pairs(tmp_path / "pairs.txt", [("a.jpg", "b.jpg")])
    mutate(features)
    matches = tmp_path / "matches.h5"
    with pytest.raises((ValueError, KeyError, OSError), match=f"{message}") as e:
        match_features("nn-ratio", pairs, features, matches=matches)
    assert "feats.h5" in str(e.value)
    assert not matches.exists() or not check.check(matches).problems  # nothing corrupt
    problems = check.check(features).problems
    assert problems and all("feats.h5" in p for p in problems), problems
    if "'b.jpg'" in message:
        assert any("b.jpg" in p for p in problems) and not any("'a.jpg'" in p for p in problems)


def test_descriptors_of_another_size(tmp_path):
    features = base_features(tmp_path / "feats.h5")
    replace("b.jpg/descriptors", lambda d: d[:64])(features)
    with pytest.raises(ValueError, match=r"'b.jpg' in .*feats.h5 are 64-D, the matcher expects"):
        io.read_features(features, "b.jpg", descriptor_dim=128)
    pairs = io.write_pairs(tmp_path / "pairs.txt", [("a.jpg", "b.jpg")])
    with pytest.raises(ValueError, match=r"pair \(a.jpg, b.jpg\) are 128 and 64"):
        match_features("nn-ratio", pairs, features, matches=tmp_path / "m.h5")
    assert any("several sizes" in p for p in check.check(features).problems)


def base_matches(tmp_path: Path) -> tuple[Path, Path, Path]:
    features = base_features(tmp_path / "feats.h5")
    pairs = io.write_pairs(tmp_path / "pairs.txt", [("a.jpg", "b.jpg"), ("a.jpg", "c.jpg")])
    return features, pairs, match_features("nn-ratio", pairs, features, matches=tmp_path / "m.h5")


MATCH_MUTATIONS = {
    **FILE_MUTATIONS,
    "index out of range": (replace("a.jpg/b.jpg/matches0", lambda m: np.full_like(m, N + 5)), "keypoint 25 of an image with 20"),
    "index below -1": (replace("a.jpg/b.jpg/matches0", lambda m: np.full_like(m, -3)), "below -1"),
    "matches0 of another length": (lambda p: [replace(f"a.jpg/b.jpg/{k}", lambda m: m[:-2])(p) for k in ("matches0", "matching_scores0")], "18 entries for 20 keypoints"),
    "scores of another length": (replace("a.jpg/b.jpg/matching_scores0", lambda s: s[:-1]), "matching_scores0 is"),
    "float matches0": (replace("a.jpg/b.jpg/matches0", lambda m: m.astype(np.float32)), "1-D integer"),
    "no scores": (replace("a.jpg/b.jpg/matching_scores0"), "no 'matching_scores0'"),
}  # fmt: skip


@pytest.mark.parametrize("mutation", MATCH_MUTATIONS)
def test_matches_mutations(tmp_path, mutation):
    mutate, message = MATCH_MUTATIONS[mutation]
    features, pairs, matches = base_matches(tmp_path)
    mutate(matches)
    with pytest.raises((ValueError, OSError), match=message) as e:
        io.read_matches(matches, "a.jpg", "b.jpg", num_keypoints=(N, N))
    assert "m.h5" in str(e.value)
    if mutation not in FILE_MUTATIONS:
        assert "'a.jpg/b.jpg'" in str(e.value)
    problems = check.check(matches, features, pairs).problems
    assert problems and all("m.h5" in p for p in problems), problems


def test_triangulation_refuses_matches_out_of_range_before_colmap(tmp_path):
    files = toy_scene.write_all(tmp_path)
    db = toy_scene.db_names(files["scene"])
    key = io.names_to_pair(db[0], db[1])
    replace(f"{key}/matches0", lambda m: np.where(m >= 0, m + 10_000, m).astype(np.int16))(
        files["matches"]
    )
    sfm = tmp_path / "sfm"
    with pytest.raises(ValueError, match=f"Pair '{key}' in .*matches.h5.*points to keypoint"):
        triangulation.main(sfm, files["reference"], files["images"], files["db_pairs"],
                           files["features"], files["matches"])  # fmt: skip
    assert not sfm.exists() and not (tmp_path / "sfm.tmp").exists()


PAIRS = "a.jpg b.jpg\n"
PAIR_MUTATIONS = {
    # text -> (pairs as read, or the error; what check says)
    "empty lines and comments": ("\n# retrieval\na.jpg b.jpg\n\n", [("a.jpg", "b.jpg")], "blank or comment"),
    "windows line endings": ("a.jpg b.jpg\r\n", [("a.jpg", "b.jpg")], "Windows line endings"),
    "self-pairs": ("a.jpg a.jpg\na.jpg b.jpg\n", [("a.jpg", "b.jpg")], "self-pairs"),
    "duplicates": ("a.jpg b.jpg\na.jpg b.jpg\nb.jpg a.jpg\n", [("a.jpg", "b.jpg")], "duplicate"),
    "unknown image": ("a.jpg x.jpg\n", r"not in the features file .*feats.h5: x\.jpg", "x.jpg"),
    "name with spaces": ("my a.jpg b.jpg\n", r"pairs.txt:1.*cannot hold spaces", "spaces"),
    "name escaping the folder": ("../a.jpg b.jpg\n", r"pairs.txt:1.*'../a.jpg' points outside", "outside"),
    "absolute name": ("/etc/a.jpg b.jpg\n", r"pairs.txt:1.*points outside", "outside"),
}  # fmt: skip


@pytest.mark.parametrize("mutation", PAIR_MUTATIONS)
def test_pairs_mutations(tmp_path, mutation):
    text, expected, finding = PAIR_MUTATIONS[mutation]
    features = base_features(tmp_path / "feats.h5")
    pairs = tmp_path / "pairs.txt"
    pairs.write_bytes(text.encode())
    matches = tmp_path / "m.h5"
    if isinstance(expected, list):  # handled: skipped or read as it should be
        match_features("nn-ratio", pairs, features, matches=matches)
        with h5py.File(matches) as f:
            assert io.item_names(f) == [io.names_to_pair(*p) for p in expected]
        assert io.parse_retrieval(pairs)["a.jpg"][-1] == "b.jpg"  # retrieval lists: same reader
        report = check.check(pairs, features)
        assert not report.problems and any(finding in w for w in report.warnings)
    else:
        with pytest.raises((ValueError, KeyError), match=expected):
            match_features("nn-ratio", pairs, features, matches=matches)
        assert not matches.exists()
        report = check.check(pairs, features)
        assert any(finding in p for p in report.problems), report.problems


QUERY_MUTATIONS = {
    "unknown camera model": ("q.jpg FISHEYE_NEW 640 480 500 320 240", "unknown camera model 'FISHEYE_NEW'"),
    "wrong parameter count": ("q.jpg PINHOLE 640 480 500 320 240", "PINHOLE takes 4 finite parameters, the line has 3"),
    "non-numeric parameter": ("q.jpg PINHOLE 640 480 500 abc 320 240", "could not convert string"),
    "non-numeric size": ("q.jpg PINHOLE 640x480 500 500 320 240", "invalid literal"),
    "NaN parameter": ("q.jpg PINHOLE 640 480 nan 500 320 240", "finite parameters"),
    "too short": ("q.jpg PINHOLE", "expected 'name MODEL WIDTH HEIGHT"),
    "name escaping": ("../q.jpg PINHOLE 640 480 500 500 320 240", "points outside"),
}  # fmt: skip


@pytest.mark.parametrize("mutation", QUERY_MUTATIONS)
def test_query_list_mutations(tmp_path, mutation):
    line, message = QUERY_MUTATIONS[mutation]
    path = tmp_path / "queries.txt"
    path.write_text("good.jpg SIMPLE_RADIAL 640 480 500 320 240 0.01\n" + line + "\n")
    with pytest.raises(ValueError, match=rf"queries.txt:2: malformed query line .*{message}"):
        io.parse_queries_with_intrinsics(path)


def textured(h: int, w: int, seed: int = 0) -> np.ndarray:
    small = np.random.default_rng(seed).integers(0, 255, (max(h // 8, 1), max(w // 8, 1)))
    return cv2.resize(small.astype(np.uint8), (w, h), interpolation=cv2.INTER_LINEAR)


def exif_rotated(path: Path) -> None:
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees when displayed
    Image.fromarray(textured(120, 160)).save(path, exif=exif)


IMAGE_MUTATIONS = {
    # name, writer -> expected image_size, or the error
    "zero bytes": ("bad.jpg", lambda p: p.write_bytes(b""), "Cannot read image .*bad.jpg"),
    "not an image": ("bad.png", lambda p: p.write_text("hello"), "Cannot read image .*bad.png"),
    "1x1 pixel": ("tiny.png", lambda p: cv2.imwrite(str(p), np.full((1, 1), 128, np.uint8)), (1, 1)),
    "16-bit PNG": ("deep.png", lambda p: cv2.imwrite(str(p), textured(120, 160).astype(np.uint16) * 257), (160, 120)),
    "RGBA": ("rgba.png", lambda p: cv2.imwrite(str(p), np.dstack([np.dstack([textured(120, 160)] * 3), np.full((120, 160), 7, np.uint8)])), (160, 120)),
    "CMYK JPEG": ("cmyk.jpg", lambda p: Image.fromarray(np.dstack([textured(120, 160)] * 4), "CMYK").save(p), (160, 120)),
    "EXIF-rotated": ("rotated.jpg", exif_rotated, (120, 160)),  # as displayed, as hloc (OpenCV)
    "far above resize_max": ("huge.jpg", lambda p: cv2.imwrite(str(p), textured(3000, 4000)), (4000, 3000)),
}  # fmt: skip


@pytest.mark.parametrize("mutation", IMAGE_MUTATIONS)
def test_image_mutations(tmp_path, mutation):
    name, write, expected = IMAGE_MUTATIONS[mutation]
    images = tmp_path / "images"
    images.mkdir()
    cv2.imwrite(str(images / "a_good.png"), textured(120, 160))
    write(images / name)
    conf = {"output": "feats", "model": {"name": "sift"}, "preprocessing": {"resize_max": 320}}
    features = tmp_path / "feats.h5"
    if isinstance(expected, str):
        with pytest.raises(ValueError, match=expected):
            extract_features(conf, images, feature_path=features)
        assert io.list_images(features) == ["a_good.png"]  # what was done is kept, and valid
    else:
        extract_features(conf, images, feature_path=features)
        feats = io.read_features(features, name)  # validated: keypoints inside the image
        assert tuple(feats["image_size"]) == expected
        assert name == "tiny.png" or len(feats["keypoints"]) > 10
    assert not check.check(features).problems


REFERENCE_MUTATIONS = {
    "missing": (lambda ref: shutil.rmtree(ref), FileNotFoundError, "Triangulation input not found: .*reference"),
    "empty": (lambda ref: [p.unlink() for p in ref.iterdir()], ValueError, "No COLMAP model .* in .*reference"),
    "NVM": (lambda ref: [p.unlink() for p in ref.iterdir()] and (ref / "model.nvm").write_text("NVM_V3\n"), ValueError, r"reference.*\['model.nvm'\].*NVM"),
}  # fmt: skip


@pytest.mark.parametrize("mutation", REFERENCE_MUTATIONS)
def test_reference_model_mutations(tmp_path, mutation):
    mutate, error, message = REFERENCE_MUTATIONS[mutation]
    files = toy_scene.write_all(tmp_path)
    mutate(files["reference"])
    with pytest.raises(error, match=message):
        triangulation.main(tmp_path / "sfm", files["reference"], files["images"],
                           files["db_pairs"], files["features"], files["matches"])  # fmt: skip
    assert not (tmp_path / "sfm").exists()


def test_reference_image_without_pose(tmp_path):
    files = toy_scene.write_all(tmp_path)
    text = tmp_path / "reference_txt"
    text.mkdir()
    io.read_model(files["reference"]).write_text(text)
    frames = (text / "frames.txt").read_text().splitlines()
    (text / "frames.txt").write_text("\n".join(frames[:-1]) + "\n")  # the last frame's pose gone
    with pytest.raises(ValueError, match="reference model in .*reference_txt.*frame"):
        triangulation.main(tmp_path / "sfm", text, files["images"], files["db_pairs"],
                           files["features"], files["matches"])  # fmt: skip


def test_reference_model_of_an_older_colmap(tmp_path):
    """COLMAP < 3.12 wrote no rigs / frames files: read with trivial rigs, triangulated."""
    files = toy_scene.write_all(tmp_path)
    for name in ("rigs.bin", "frames.bin"):
        (files["reference"] / name).unlink()
    sfm = triangulation.main(tmp_path / "sfm", files["reference"], files["images"],
                             files["db_pairs"], files["features"], files["matches"])  # fmt: skip
    assert io.read_model(sfm).num_points3D() > 0


def test_weights_of_another_architecture_truncated_or_a_pickle(tmp_path):
    with pytest.raises(ValueError, match="lightglue_sift.pth do not fit the conf"):
        MambaGlue(features="sift", weights=WEIGHTS_DIR / "lightglue_sift.pth")
    truncated = tmp_path / "truncated.pth"
    data = (WEIGHTS_DIR / "mambaglue_sift.pth").read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated.pth: truncated, or not a torch file"):
        MambaGlue(features="sift", weights=truncated)
    pickle = tmp_path / "pickle.pth"
    torch.save({"model": argparse.Namespace(code="would run")}, pickle)
    with pytest.raises(ValueError, match="Refused to load the weights .*pickle.pth"):
        MambaGlue(features="sift", weights=pickle)


def test_training_checkpoint_loads_weights_only_unless_trusted(tmp_path):
    conf = trainer.load_conf(trainer.CONFIG_DIR / "train" / "mambaglue_sift.yaml")
    torch.save({"model": {}, "step": argparse.Namespace()}, tmp_path / "checkpoint.pth")
    with pytest.raises(ValueError, match="Refused to load the training checkpoint"):
        trainer.train(conf, tmp_path, resume=True)
    assert io.load_torch_file(tmp_path / "checkpoint.pth", trusted=True)["model"] == {}


RESULTS_MUTATIONS = {
    "7 fields": ("q.jpg 1 0 0 0 1 2\n", "line 1: expected 8 fields"),
    "NaN": ("q.jpg 1 0 0 0 nan 2 3\n", "line 1: non-finite"),
    "not a number": ("q.jpg 1 0 0 zero 1 2 3\n", "line 1: could not convert"),
    "second pose": ("q.jpg 1 0 0 0 1 2 3\nq.jpg 1 0 0 0 1 2 3\n", "line 2: a second pose"),
}


@pytest.mark.parametrize("mutation", RESULTS_MUTATIONS)
def test_check_results_mutations(tmp_path, mutation, capsys):
    text, message = RESULTS_MUTATIONS[mutation]
    path = tmp_path / "results.txt"
    path.write_text("good.jpg 1 0 0 0 1 2 3\n" + text.replace("line 1", "line 2"))
    assert check.main([str(path)]) == 1
    assert (
        message.replace("line 1", "line 2").replace("line 2: a", "line 3: a")
        in capsys.readouterr().out
    )


def test_check_an_outputs_folder(tmp_path, capsys):
    """A toy outputs folder passes; the matches of one pair out of range is found, named."""
    files = toy_scene.write_all(tmp_path)
    assert check.main([str(tmp_path)]) == 0, capsys.readouterr().out
    db = toy_scene.db_names(files["scene"])
    key = io.names_to_pair(db[0], db[1])
    replace(f"{key}/matches0", lambda m: np.where(m >= 0, m + 10_000, m).astype(np.int16))(
        files["matches"]
    )
    assert check.main([str(tmp_path)]) == 1
    out = capsys.readouterr().out
    assert f"PROBLEM {files['matches']}: Pair '{key}'" in out and "points to keypoint" in out


def write_rig_reference(files: dict) -> pycolmap.Reconstruction:
    """The toy db images as 3 frames of a two-camera rig: odd images the reference camera, even
    ones the second. On the toy arc, each even camera sits in the same place relative to the odd
    one before it, so one sensor_from_rig reproduces every toy pose (asserted)."""
    scene, ref = files["scene"], files["reference"]
    db = toy_scene.db_names(scene)
    sensor_from_rig = scene.poses[db[1]] * scene.poses[db[0]].inverse()
    rec = pycolmap.Reconstruction()
    cameras = [toy_scene.camera(1), toy_scene.camera(2)]
    for camera in cameras:
        rec.add_camera(camera)
    rig = pycolmap.Rig(rig_id=1)
    rig.add_ref_sensor(cameras[0].sensor_id)
    rig.add_sensor(cameras[1].sensor_id, sensor_from_rig)
    rec.add_rig(rig)
    for k, (left, right) in enumerate(zip(db[0::2], db[1::2], strict=True), 1):
        frame = pycolmap.Frame(frame_id=k, rig_id=1)
        frame.rig_from_world = scene.poses[left]
        images = [
            pycolmap.Image(name=name, camera_id=cam, image_id=2 * k - 2 + cam, frame_id=k)
            for cam, name in ((1, left), (2, right))
        ]
        for image in images:
            frame.add_data_id(image.data_id)
        rec.add_frame(frame)
        for image in images:
            rec.add_image(image)
    shutil.rmtree(ref)
    ref.mkdir()
    rec.write(ref)
    rec = io.read_model(ref)
    for image in rec.images.values():
        np.testing.assert_allclose(
            image.cam_from_world().matrix(), scene.poses[image.name].matrix(), atol=1e-9
        )
    return rec


def test_reference_model_with_a_multi_camera_rig(tmp_path):
    """Triangulation keeps the rig (its frames, the second camera's sensor_from_rig) and finds
    the points the same images give as single cameras."""
    single = toy_scene.write_triangulated(tmp_path / "single")["sfm"]
    files = toy_scene.write_all(tmp_path / "rig")
    write_rig_reference(files)
    sfm = triangulation.main(tmp_path / "rig" / "sfm", files["reference"], files["images"],
                             files["db_pairs"], files["features"], files["matches"])  # fmt: skip
    model = io.read_model(sfm)
    assert len(model.rigs) == 1 and model.rigs[1].num_sensors() == 2 and len(model.frames) == 3
    assert model.num_points3D() >= 0.9 * io.read_model(single).num_points3D() > 0
