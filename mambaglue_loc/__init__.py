"""mambaglue-loc: MambaGlue sparse matching in an hloc-style visual localization pipeline.

Each step takes paths and returns the path it wrote; steps talk through hloc's and COLMAP's
files (docs/formats.md), so any step can be swapped for hloc's or COLMAP's.
"""

import logging

from .extraction import extract_features
from .matching import match_features

__version__ = "0.1.0"
__all__ = ["extract_features", "match_features"]

logging.getLogger(__name__).addHandler(logging.NullHandler())
