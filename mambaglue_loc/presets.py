"""Named configurations: the YAML files under `mambaglue_loc/configs/` are the single source.

Each step's `confs` dict is built from its folder here (`extraction.confs` from
`configs/extractors/`, `matching.confs` from `configs/matchers/`), so adding a YAML file adds
a preset everywhere, and a user dict is deep-merged over a preset with `merge`.
"""

from __future__ import annotations

import copy
from pathlib import Path

import yaml

from .errors import InputError

CONFIG_DIR = Path(__file__).resolve().parent / "configs"


def list_presets(kind: str) -> list[str]:
    """Names of the presets of a kind (a folder of configs/), sorted."""
    folder = CONFIG_DIR / kind
    if not folder.is_dir():
        raise InputError(f"No preset kind {kind!r}: {folder} does not exist")
    return sorted(p.stem for p in folder.glob("*.yaml"))


def load_preset(kind: str, name: str) -> dict:
    """The preset `name` of `kind` (e.g. `load_preset("matchers", "nn-ratio")`) as a dict."""
    path = CONFIG_DIR / kind / f"{name}.yaml"
    if not path.exists():
        raise InputError(
            f"Unknown {kind} preset {name!r}; known: {', '.join(list_presets(kind)) or 'none'}"
        )
    with open(path) as f:
        conf = yaml.safe_load(f) or {}
    if not isinstance(conf, dict):
        raise InputError(f"Preset file {path} does not hold a mapping")
    return conf


def load_presets(kind: str) -> dict[str, dict]:
    """All presets of a kind, `{name: conf}`."""
    return {name: load_preset(kind, name) for name in list_presets(kind)}


def merge(default: dict, user: dict | None) -> dict:
    """Deep merge: `user` values override `default`, nested dicts are merged key by key."""
    out = copy.deepcopy(default)
    for key, value in (user or {}).items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def resolve(kind: str, conf: str | dict) -> dict:
    """A preset name or a conf dict -> a fresh conf dict (a copy, safe to modify)."""
    if isinstance(conf, str):
        return load_preset(kind, conf)
    if not isinstance(conf, dict):
        raise TypeError(f"A {kind} conf must be a preset name or a dict, got {type(conf)}")
    return copy.deepcopy(conf)
