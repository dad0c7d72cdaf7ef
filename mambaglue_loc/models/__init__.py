"""The matching networks: MambaGlue and, as a preset of the same code, LightGlue."""

from .mambaglue import LightGlue, MambaGlue

__all__ = ["LightGlue", "MambaGlue"]
