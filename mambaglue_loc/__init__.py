"""mambaglue-loc: MambaGlue sparse matching in an hloc-style visual localization pipeline.

Each step takes paths and returns the path it wrote; steps talk through hloc's and COLMAP's
files (docs/formats.md), so any step can be swapped for hloc's or COLMAP's.
"""

import importlib
import logging
from typing import Any

__version__ = "0.1.0"
__all__ = ["extract_features", "match_features"]

logging.getLogger(__name__).addHandler(logging.NullHandler())


def __getattr__(name: str) -> Any:
    """The two steps, imported on first use: importing them here would make `python -m
    mambaglue_loc.extraction` warn that the module was imported before it ran."""
    modules = {"extract_features": ".extraction", "match_features": ".matching"}
    if name not in modules:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(modules[name], __name__), name)
