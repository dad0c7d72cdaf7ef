"""The command lines on a user's mistakes: one line naming the file or option, exit status 2;
--verbose adds the traceback; an error of ours keeps its traceback."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from mambaglue_loc import cli
from mambaglue_loc.errors import InputError, MissingInputError
from pipelines import aachen

ROOT = Path(__file__).resolve().parents[1]


def _run(*args: str) -> subprocess.CompletedProcess:
    """`python -m ARGS` from the repository root, this checkout's code first on the path."""
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
    }
    return subprocess.run(
        [sys.executable, "-m", *args], cwd=ROOT, env=env, capture_output=True, text=True,
        timeout=120,
    )  # fmt: skip


def _one_line(done: subprocess.CompletedProcess) -> str:
    assert done.returncode == 2, done.stderr
    assert done.stderr.count("\n") == 1 and "Traceback" not in done.stderr, done.stderr
    assert done.stderr.startswith("error: ")
    return done.stderr.strip()


def test_missing_dataset_folder(tmp_path):
    done = _run("pipelines.aachen", "--dataset", str(tmp_path / "nope"), "--outputs",
                str(tmp_path / "outputs"))  # fmt: skip
    assert _one_line(done) == f"error: --dataset {tmp_path / 'nope'}: no such folder"
    assert not (tmp_path / "outputs").exists()  # nothing written
    with pytest.raises(MissingInputError, match="Aachen dataset folder not found: .*nope"):
        aachen.run("nn-ratio", tmp_path / "nope", tmp_path / "outputs")
    assert not (tmp_path / "outputs").exists()


def test_missing_images_folder_and_check_path(tmp_path):
    done = _run("pipelines.sfm", "--images", str(tmp_path / "photos"))
    assert _one_line(done) == f"error: --images {tmp_path / 'photos'}: no such folder"
    done = _run("mambaglue_loc.check", str(tmp_path / "outputs"))
    assert _one_line(done) == f"error: path {tmp_path / 'outputs'}: no such file or folder"


@pytest.fixture
def unreadable_features(tmp_path):
    (tmp_path / "pairs.txt").write_text("a.jpg b.jpg\n")
    (tmp_path / "feats.h5").write_bytes(b"not an HDF5 file, e.g. cut by a crash" * 50)
    args = ["--pairs", str(tmp_path / "pairs.txt"), "--features", str(tmp_path / "feats.h5")]
    return [*args, "--matches", str(tmp_path / "matches.h5")]


def test_unreadable_features_file(unreadable_features, tmp_path):
    done = _run("mambaglue_loc.matching", *unreadable_features)
    line = _one_line(done)
    assert f"Cannot open {tmp_path / 'feats.h5'} as HDF5 (corrupt or truncated" in line
    assert not (tmp_path / "matches.h5").exists()
    verbose = _run("mambaglue_loc.matching", *unreadable_features, "--verbose")
    assert verbose.returncode == 2 and "Traceback" in verbose.stderr
    assert verbose.stderr.strip().splitlines()[-1] == line


def test_unknown_preset(unreadable_features):
    done = _run("mambaglue_loc.matching", *unreadable_features, "--conf", "nope")
    line = _one_line(done)
    assert line.startswith("error: --conf invalid choice: 'nope'") and "'mambaglue'" in line
    done = _run("pipelines.aachen", "--matcher", "nope")
    assert _one_line(done).startswith("error: --matcher invalid choice: 'nope'")


def test_user_error_exits_2_and_a_bug_keeps_its_traceback(capsys):
    def mistake(argv):
        raise InputError("--thing x:\nnot a thing")

    with pytest.raises(SystemExit) as exit_:
        cli.run(mistake, [])
    assert exit_.value.code == 2
    assert capsys.readouterr().err == "error: --thing x: not a thing\n"

    def bug(argv):
        return {}["missing"]

    with pytest.raises(KeyError):  # not turned into a message: a traceback shows it
        cli.run(bug, [])
    with pytest.raises(SystemExit) as exit_:
        cli.run(lambda argv: 1, [])  # check's "problems found"
    assert exit_.value.code == 1


def test_matcher_without_weights_for_the_features(tmp_path):
    """`--extractor aliked --matcher mambaglue` before MambaGlue's ALIKED weights are shipped: one
    line that names the recipe, before anything is written."""
    from mambaglue_loc.models.mambaglue import WEIGHTS_DIR

    if (WEIGHTS_DIR / "mambaglue_aliked.pth").exists():
        pytest.skip("MambaGlue's ALIKED weights are shipped")
    done = _run("pipelines.aachen", "--extractor", "aliked", "--matcher", "mambaglue",
                "--outputs", str(tmp_path / "outputs"))  # fmt: skip
    line = _one_line(done)
    assert "no trained weights for aliked features" in line and "mambaglue_aliked_ft.yaml" in line
    assert not (tmp_path / "outputs").exists()
