"""What an outputs folder holds, in a form two runs can be compared by: every HDF5 dataset and
attribute, every text file, and the triangulated model's images and points."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pycolmap

LEFTOVERS = (".lock", ".tmp", ".partial", ".old")  # what a kill may leave; never compared


def h5_content(path: Path) -> dict:
    out = {}

    def visit(name: str, obj) -> None:
        if isinstance(obj, h5py.Dataset):
            value = obj[()]
            out[name] = (value.dtype.str, value.shape, np.asarray(value).tobytes())
            out[name + "@attrs"] = sorted((k, repr(v)) for k, v in obj.attrs.items())

    with h5py.File(path, "r") as fd:
        fd.visititems(visit)
    return out


def model_content(path: Path) -> dict:
    model = pycolmap.Reconstruction(path)
    images = {
        im.name: (
            np.round(im.cam_from_world().matrix(), 9).tolist(),
            [p.point3D_id if p.has_point3D() else -1 for p in im.points2D],
        )
        for im in model.images.values()
    }
    points = {
        pid: (
            np.round(p.xyz, 9).tolist(),
            sorted((e.image_id, e.point2D_idx) for e in p.track.elements),
        )
        for pid, p in model.points3D.items()
    }
    return {"images": images, "points": points, "cameras": len(model.cameras)}


def outputs_content(folder: Path) -> dict:
    """Path (relative) -> content, for every output a completed run leaves."""
    out = {}
    for path in sorted(folder.rglob("*")):
        rel = path.relative_to(folder).as_posix()
        if any(part.endswith(LEFTOVERS) or part.startswith(".") for part in rel.split("/")):
            continue
        if path.is_dir():
            if any(path.glob("points3D.*")):
                out[rel] = model_content(path)
        elif path.suffix == ".h5":
            out[rel] = h5_content(path)
        elif path.name == "timings.json":  # a log of finished runs: the last one's steps
            last = json.loads(path.read_text())["runs"][-1]
            out[rel] = (last["pipeline"], last["run"], sorted(last["steps"]))
        elif path.suffix in (".txt", ".json"):
            out[rel] = path.read_text()
    return out
