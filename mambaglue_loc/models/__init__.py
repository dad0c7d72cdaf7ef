"""The matching networks: MambaGlue and, as a preset of the same code, LightGlue."""

from . import attention, native
from .mambaglue import LightGlue, MambaGlue

__all__ = ["LightGlue", "MambaGlue", "attention", "native"]
