"""Local feature extractors: each a small class with a `default_conf`, `grayscale` (which images
it takes), `features` (which matcher weights fit them) and `__call__(image)`. SIFT is OpenCV's
or COLMAP's; ALIKED and DISK are kornia's networks with the released weights
(mambaglue_loc.released)."""

from .aliked import ALIKED
from .disk import DISK
from .sift import SIFT, SIFTColmap

EXTRACTORS = {"sift": SIFT, "sift-colmap": SIFTColmap, "aliked": ALIKED, "disk": DISK}

__all__ = ["ALIKED", "DISK", "EXTRACTORS", "SIFT", "SIFTColmap"]
