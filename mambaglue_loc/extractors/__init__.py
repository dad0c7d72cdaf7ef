"""Local feature extractors: each a small class with a `default_conf` and `__call__(image)`."""

from .sift import SIFT, SIFTColmap

EXTRACTORS = {"sift": SIFT, "sift-colmap": SIFTColmap}

__all__ = ["EXTRACTORS", "SIFT", "SIFTColmap"]
