"""Comparing two HDF5 files item by item (features or matches written by different paths)."""

from pathlib import Path

import h5py
import numpy as np


def assert_same_files(path_a: Path, path_b: Path) -> None:
    """Every group, dataset (dtype, shape, values) and attribute equal."""

    def contents(path):
        items = {}
        with h5py.File(path, "r") as f:
            f.visititems(
                lambda name, obj: items.__setitem__(
                    name,
                    (obj[()], obj.dtype, dict(obj.attrs))
                    if isinstance(obj, h5py.Dataset)
                    else None,
                )
            )
        return items

    a, b = contents(path_a), contents(path_b)
    assert sorted(a) == sorted(b)
    for name, value in a.items():
        if value is not None:
            assert value[1] == b[name][1], name
            np.testing.assert_array_equal(value[0], b[name][0], err_msg=name)
            assert value[2] == b[name][2], name
