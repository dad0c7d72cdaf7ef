"""The SfM pipeline on a dozen rendered photos of one place, its report in a real browser, and
degenerate input."""

import json
import logging

import cv2
import numpy as np
import pycolmap
import pytest
from browser import colour_fraction, open_offline

from mambaglue_loc import pairs, triangulation
from mambaglue_loc.io import parse_pairs
from mambaglue_loc.synthetic import build_scene, intrinsics, look, render_view
from mambaglue_loc.synthetic.photos import render_photos
from pipelines import sfm

MATCHER = "nn-ratio"  # the fastest matcher: the tests check the flow, not the matcher


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    root = render_photos(tmp_path_factory.mktemp("photos"), 12, seed=0, num_queries=2)
    (root / "images" / "README.txt").write_text("not an image")
    return root


@pytest.fixture(scope="module")
def run(photos, tmp_path_factory):
    outputs = tmp_path_factory.mktemp("sfm") / "outputs"
    out = sfm.run(
        photos / "images",
        outputs,
        extractor="sift",
        matcher=MATCHER,
        queries=photos / "queries" / "queries_with_intrinsics.txt",
        ground_truth=photos / "poses.txt",
        report=True,
    )
    return outputs, out


def test_every_photo_registered_at_its_rendered_pose(run):
    _, out = run
    summary = out["summary"]
    assert summary["images"] == 12 and summary["registered"] == 12 and not summary["unregistered"]
    assert summary["points"] > 500 and summary["mean_reprojection_error"] < 1.0
    assert summary["pairs"] == {"mode": "exhaustive", "file": str(out["pairs"]), "count": 66}
    # Up to the similarity that maps the model onto the rendering: the walk is 9 m long.
    errors = summary["errors"]
    photos = [n for n in errors if n.startswith("photo_")]
    assert len(photos) == 12
    assert max(errors[n]["rotation"] for n in photos) < 0.5  # degrees
    assert max(errors[n]["position"] for n in photos) < 0.1  # metres
    assert summary["localized"] == 2
    for name in ("query_0001.jpg", "query_0002.jpg"):
        assert summary["queries"][name]["num_inliers"] > 50
        assert errors[name]["rotation"] < 1.0 and errors[name]["position"] < 0.2
    saved = json.loads(out["summary_path"].read_text())
    assert saved["registered"] == 12 and len(saved["queries"]["query_0001.jpg"]["pose"]) == 7
    assert pycolmap.Reconstruction(out["sfm"]).num_reg_images() == 12


def test_day_photos_mixed_with_night_register(tmp_path):
    # 9 day + 3 night photos of the walk. A night photo may stay out (docs/pipeline.md: the
    # first of the walk, with one day neighbour, for some seeds); every day photo registers.
    root = render_photos(tmp_path / "photos", 12, seed=0, num_night=3)
    out = sfm.run(
        root / "images",
        tmp_path / "outputs",
        extractor="sift",
        matcher=MATCHER,
        ground_truth=root / "poses.txt",
    )
    summary = out["summary"]
    registered = set(summary["errors"])
    names = [p.name for p in (root / "images").iterdir()]
    night = {n for n in names if n.startswith("night_")}
    assert len(night) == 3 and summary["images"] == 12
    assert summary["registered"] >= 11
    assert {n for n in names if n.startswith("photo_")} <= registered
    assert len(registered & night) >= 2
    assert max(e["rotation"] for e in summary["errors"].values()) < 1.0  # degrees
    assert max(e["position"] for e in summary["errors"].values()) < 0.35  # metres


def test_retrieval_pairs_of_a_set_among_itself(run, tmp_path):
    # What --pairs retrieval (the default above 30 photos) hands the matcher.
    _, out = run
    names = out["summary_path"].parent.joinpath("images.txt").read_text().split()
    pairs_path = pairs.pairs_from_retrieval(
        out["features"], tmp_path / "pairs.txt", 4, query_list=names, db_list=names
    )
    found = parse_pairs(pairs_path)
    assert len(found) == 4 * len(names) and all(a != b for a, b in found)
    # The walk's neighbours look alike: most retrieved photos are within 3 steps.
    steps = [abs(int(a[6:10]) - int(b[6:10])) for a, b in found]
    assert np.mean(np.array(steps) <= 3) > 0.8


def test_non_image_file_is_skipped_by_name(photos, caplog):
    with caplog.at_level(logging.WARNING, logger="pipelines.sfm"):
        names = sfm.check_images(photos / "images")
    assert len(names) == 12 and "README.txt" in caplog.text


def test_query_folder_gets_colmaps_guess(photos, tmp_path):
    root, names, listed = sfm.resolve_queries(photos / "queries")
    assert listed is None and names == ["query_0001.jpg", "query_0002.jpg"]
    lines = sfm.guess_intrinsics(root, names, tmp_path / "q.txt").read_text().splitlines()
    # No EXIF in the rendered JPEGs: focal 1.2 x the longer side, principal point at the centre.
    assert lines[0].split() == ["query_0001.jpg", "SIMPLE_RADIAL", "320", "240", "384", "160",
                                "120", "0"]  # fmt: skip


def test_rerun_skips_every_step(run, photos, tmp_path):
    outputs, out = run
    steps = [p for p in outputs.rglob("*") if p.is_file() and p.suffix not in (".json", ".html")]
    before = {p: p.stat().st_mtime_ns for p in steps}
    again = sfm.run(
        photos / "images",
        outputs,
        extractor="sift",
        matcher=MATCHER,
        queries=photos / "queries" / "queries_with_intrinsics.txt",
    )
    assert {p: p.stat().st_mtime_ns for p in steps} == before
    for step in ("features", "pairs", "reconstruction", "query retrieval", "localization"):
        assert again["timings"][step] < 0.5, step
    assert again["summary"]["registered"] == 12
    fewer = tmp_path / "fewer"
    fewer.mkdir()
    for name in ("photo_0001.jpg", "photo_0002.jpg"):
        (fewer / name).write_bytes((photos / "images" / name).read_bytes())
    with pytest.raises(ValueError, match="differ from those of .*images.txt.*new --outputs"):
        sfm.run(fewer, outputs, extractor="sift", matcher=MATCHER)


def test_same_seed_same_model(run, photos, tmp_path):
    _, out = run
    again = triangulation.reconstruct(
        tmp_path / "sfm", photos / "images", out["pairs"], out["features"], out["matches"],
        mapper_options={"random_seed": 0, "num_threads": 1},
    )  # fmt: skip
    first, second = pycolmap.Reconstruction(out["sfm"]), pycolmap.Reconstruction(again)
    assert first.num_points3D() == second.num_points3D()
    poses = {im.name: im.cam_from_world().matrix() for im in first.images.values()}
    for image in second.images.values():
        np.testing.assert_allclose(image.cam_from_world().matrix(), poses[image.name], atol=1e-9)


def test_report_in_browser(run, tmp_path):
    outputs, out = run
    page = out["report"]
    assert page == outputs / "report.html" and page.stat().st_size < 1_500_000
    seen = open_offline(page, tmp_path / "report.png")
    assert seen["errors"] == []
    assert all(url.startswith("file:") for url in seen["requests"])
    # 2 queries and 3 database pairs, every image decoded by the browser.
    assert len(seen["images"]) == 5 and all(done and width > 0 for done, width in seen["images"])
    canvas = seen["canvas"]
    assert colour_fraction(canvas, (17, 17, 17), 8) < 0.995  # something drawn
    assert colour_fraction(canvas, (77, 163, 255)) > 1e-4  # database cameras
    assert colour_fraction(canvas, (255, 140, 0)) > 1e-5  # localized queries


def _no_leftovers(outputs):
    """No model, no summary, no temporary or partial file."""
    if not outputs.exists():
        return True
    names = [p.name for p in outputs.rglob("*")]
    return not any(n.startswith("sfm_") or n.startswith("summary") or ".tmp" in n
                   or n.endswith(".partial") for n in names)  # fmt: skip


def test_one_image(photos, tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    (images / "a.jpg").write_bytes((photos / "images" / "photo_0001.jpg").read_bytes())
    with pytest.raises(ValueError, match="at least 2 images.*has 1"):
        sfm.run(images, tmp_path / "outputs", extractor="sift", matcher=MATCHER)
    assert not (tmp_path / "outputs").exists()


def test_corrupt_jpeg(photos, tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    for k in (1, 2, 3):
        data = (photos / "images" / f"photo_000{k}.jpg").read_bytes()
        (images / f"{k}.jpg").write_bytes(data[: len(data) // 2] if k == 2 else data)
    with pytest.raises(ValueError, match="2.jpg.*(corrupt|truncated)"):
        sfm.run(images, tmp_path / "outputs", extractor="sift", matcher=MATCHER)
    assert not (tmp_path / "outputs").exists()


def test_two_images_that_do_not_overlap(tmp_path):
    scene = build_scene(0)
    images = tmp_path / "images"
    images.mkdir()
    for name, yaw in (("east.jpg", 0.0), ("west.jpg", np.pi)):
        image, _ = render_view(scene, intrinsics(320, 240, 275.0), look([0, 0, 1.6], yaw), 320, 240)
        cv2.imwrite(str(images / name), image[..., ::-1])
    with pytest.raises(RuntimeError, match="(verification|no model).*overlap"):
        sfm.run(images, tmp_path / "outputs", extractor="sift", matcher=MATCHER)
    assert _no_leftovers(tmp_path / "outputs")
