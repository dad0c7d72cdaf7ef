"""The report's verdicts on a real toy run with one query posed 120 m from its truth, seen in a
real headless Chromium: failures first and in the summary, a framed 3D view, "not verified"."""

import json
import re

import numpy as np
import pycolmap
import pytest
import toy_scene as ts
from browser import colour_fraction, open_offline

from mambaglue_loc import evaluation, localization
from mambaglue_loc.report import scene_data, write_report
from mambaglue_loc.report.page import card_id

WRONG = "query/night/night_0001.jpg"
SHIFT = np.array([120.0, 0.0, 0.0])  # metres, in the world frame
RED, BLUE = (214, 39, 40), (77, 163, 255)


def _move(results, name, shift):
    """Move the camera centre of one localized query by `shift`, in the results file and in its
    log (the two the report reads), its PnP left a success: a confident, wrong pose."""
    logs_path = results.with_name(results.name + "_logs.json")
    logs = json.loads(logs_path.read_text())
    log = logs["queries"][name]
    assert log["success"], "the toy query should localize before it is moved"
    qw, qx, qy, qz, *t = log["pose"]
    R = evaluation.quaternion_to_matrix(np.array([qw, qx, qy, qz]))
    log["pose"] = [qw, qx, qy, qz, *(np.array(t) - R @ shift).tolist()]
    logs_path.write_text(json.dumps(logs))
    lines = [
        " ".join([line.split()[0], *map(str, log["pose"])])
        if line.split()[0] == name.split("/")[-1]
        else line
        for line in results.read_text().splitlines()
    ]
    results.write_text("\n".join(lines) + "\n")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    files = ts.write_localized(tmp_path_factory.mktemp("report"))
    _move(files["results"], WRONG, SHIFT)
    errors = evaluation.query_errors(files["results"], files["ground_truth"])
    files["errors"] = {n: {"position": p, "rotation": r} for n, (p, r) in errors.items()}
    return files


def _report(files, output, errors):
    return write_report(
        output, title="toy", tables=[], model=files["sfm"], image_dir=files["images"],
        features=files["features"], pairs=files["db_pairs"], matches=files["matches"],
        results=files["results"], errors=errors,
    )  # fmt: skip


DOM = {
    "cards": "Array.from(document.querySelectorAll('figure.card'))"
    ".map(f => [f.id, f.className, f.querySelector('figcaption').textContent])",
    "summary": "Array.from(document.querySelectorAll('.summary')).map(p => p.textContent)",
    "links": "Array.from(document.querySelectorAll('.summary a'))"
    ".map(a => [a.getAttribute('href'), !!document.getElementById(a.hash.slice(1))])",
}


def test_wrong_query_first_failed_and_summarized(run, tmp_path):
    errors = run["errors"]
    good = [q for q in ts.QUERIES if q != WRONG]
    assert all(errors[q]["position"] < 0.5 for q in good)  # the others are right
    page = _report(run, tmp_path / "report.html", errors)
    seen = open_offline(page, tmp_path / "report.png", DOM)
    assert seen["errors"] == []
    cards = seen["cards"]
    assert [c[0] for c in cards][0] == card_id(WRONG) and len(cards) == len(ts.QUERIES)
    first_id, first_class, first_text = cards[0]
    assert "failed" in first_class.split()
    position = errors[WRONG]["position"]
    assert f"failed: {position:.3f} m" in first_text and "from the truth" in first_text
    assert 119 < position < 121
    for _, css, text in cards[1:]:
        assert "failed" not in css.split() and "failed" not in text, text
        assert "ok" in css.split() and "localized" in text
    summary = " ".join(seen["summary"])
    assert re.search(rf"1 of {len(ts.QUERIES)} queries failed.*{re.escape(WRONG)}", summary)
    assert seen["links"] == [[f"#{card_id(WRONG)}", True]]
    # The 3D view: the wrong camera in red; the view framed on the cameras, not on the 120 m
    # that the wrong one spans: the database cameras spread over the canvas.
    canvas = seen["canvas"]
    blue = np.abs(canvas.astype(int) - BLUE).max(-1) <= 60
    assert colour_fraction(canvas, BLUE) > 1e-4
    assert colour_fraction(canvas, RED, 40) > 1e-5  # the arrow to the wrong camera
    columns = np.where(blue.any(0))[0]
    assert columns.max() - columns.min() > 0.25 * canvas.shape[1]


def test_frame_ignores_far_points_and_a_wrong_pose(run):
    model = pycolmap.Reconstruction(run["sfm"])
    model.add_point3D(np.array([5000.0, 0.0, 0.0]), pycolmap.Track(), np.array([255, 0, 0]))
    logs = localization.read_logs(run["results"])["queries"]
    poses = {n: log["pose"] for n, log in logs.items() if log["success"]}
    scene = scene_data(model, poses, failed={WRONG})
    db = np.array(scene["db"]).reshape(-1, 5, 3)[:, 0]  # camera centres, in units of the frame
    assert 0.3 < np.abs(db).max() <= 1.0  # framed on the cameras (the arc spans 6 m)
    assert len(scene["failed"]) == 1 and len(scene["queries"]) == len(poses) - 1
    assert scene["outside"] == 1
    wrong = np.array(scene["failed"][0][:3])
    assert np.linalg.norm(wrong) > 10  # drawn where it is, outside the opening view


def test_without_ground_truth_not_verified_fewest_inliers_first(run, tmp_path):
    page = _report(run, tmp_path / "report.html", None).read_text()
    logs = localization.read_logs(run["results"])["queries"]
    cards = re.findall(r'<figure class="card (\w+)" id="([^"]+)">', page)
    assert {status for status, _ in cards} == {"unverified"}
    by_id = {card_id(n): log["num_inliers"] for n, log in logs.items()}
    inliers = [by_id[i] for _, i in cards]
    day, night = inliers[:2], inliers[2:]  # grouped by condition (day first, by name)
    assert day == sorted(day) and len(night) == 1
    assert "not verified (no ground truth)" in page and "queries failed" not in page


def test_database_images_not_registered_or_off_the_truth_are_named(run, tmp_path):
    # The SfM report's rules: a photo left out of the model, or registered beyond 5 m, 10°.
    errors = {**run["errors"], "db/db_0002.jpg": {"position": 40.0, "rotation": 3.0}}
    page = write_report(
        tmp_path / "report.html", title="toy", tables=[], model=run["sfm"],
        image_dir=run["images"], features=run["features"], pairs=run["db_pairs"],
        matches=run["matches"], results=run["results"], errors=errors,
        unregistered=["db/db_0099.jpg"],
    ).read_text()  # fmt: skip
    summary = " ".join(re.findall(r'<p class="summary">(.*?)</p>', page))
    assert "1 image not registered</span>: db/db_0099.jpg" in summary
    assert (
        "1 registered image beyond 5 m, 10° of the truth</span>: db/db_0002.jpg (40.0 m" in summary
    )
    scene = json.loads(re.search(r'<script id="scene" type="application/json">(.*?)</script>',
                                 page).group(1))  # fmt: skip
    assert len(scene["failed"]) == 2  # the wrong query and the wrong database camera, in red
