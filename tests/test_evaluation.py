"""Recall at the Aachen thresholds, per condition, from results and ground-truth files."""

import json

import numpy as np
import pytest

from mambaglue_loc import evaluation

GT = {
    "query/day/day_0001.jpg": (np.eye(3), np.zeros(3)),
    "query/day/day_0002.jpg": (np.eye(3), np.array([1.0, 0.0, 0.0])),
    "query/night/night_0001.jpg": (np.eye(3), np.array([0.0, 2.0, 0.0])),
    "query/night/night_0002.jpg": (np.eye(3), np.array([0.0, 0.0, 3.0])),
}


def _rot_z(degrees):
    a = np.deg2rad(degrees)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def _matrix_to_quaternion(R):
    w = np.sqrt(max(1 + np.trace(R), 0)) / 2
    return np.array([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w),
                     (R[1, 0] - R[0, 1]) / (4 * w)])  # fmt: skip


def _write(path, poses, basenames=False):
    lines = []
    for name, (R, t) in poses.items():
        name = name.split("/")[-1] if basenames else name
        lines.append(" ".join(map(str, [name, *_matrix_to_quaternion(R), *t])))
    path.parent.mkdir(exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def test_quaternion_roundtrip():
    R = _rot_z(30) @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])
    assert np.allclose(evaluation.quaternion_to_matrix(_matrix_to_quaternion(R)), R)


def test_recall_per_condition(tmp_path):
    gt = _write(tmp_path / "gt.txt", GT)
    estimates = dict(GT)
    # day_0002: 0.3 m off -> fails (0.25 m, 2 deg), passes the others.
    estimates["query/day/day_0002.jpg"] = (np.eye(3), np.array([1.3, 0.0, 0.0]))
    # night_0001: rotated by 3 deg about its centre -> only the 5 and 10 deg thresholds.
    R = _rot_z(3)
    center = np.array([0.0, -2.0, 0.0])
    estimates["query/night/night_0001.jpg"] = (R, -R @ center)
    # night_0002: missing from the results.
    del estimates["query/night/night_0002.jpg"]
    results = _write(tmp_path / "out" / "results.txt", estimates, basenames=True)
    recall = evaluation.evaluate(results, gt)
    assert recall == {"day": [50.0, 100.0, 100.0], "night": [0.0, 50.0, 50.0]}
    assert json.loads((tmp_path / "out" / "recall.json").read_text()) == recall


def test_pose_errors():
    R = _rot_z(10)
    dt, dr = evaluation.pose_errors((R, np.array([0, 0, 1.0])), (np.eye(3), np.zeros(3)))
    assert dt == pytest.approx(1.0) and dr == pytest.approx(10.0)


@pytest.mark.parametrize(
    "line", ["day_0001.jpg 1 0 0 0 0 0", "day_0001.jpg 1 0 0 0 0 0 x", "day_0001.jpg 0 0 0 0 1 2 3"]
)
def test_malformed_line_names_file_and_line(tmp_path, line):
    path = tmp_path / "results.txt"
    path.write_text("day_0002.jpg 1 0 0 0 0 0 0\n" + line + "\n")
    with pytest.raises(ValueError, match=r"results.txt:2"):
        evaluation.read_poses(path)


def test_missing_results_file(tmp_path):
    gt = _write(tmp_path / "gt.txt", GT)
    with pytest.raises(FileNotFoundError, match="nope.txt"):
        evaluation.evaluate(tmp_path / "nope.txt", gt)
