"""Matcher registry: name -> "module:Class", imported only when a matcher is built.

A matcher is a class with `default_conf: dict`, `required_inputs: list[str]`, optionally
`descriptor_dim: int | None` (None = any size, both images agreeing), `__init__(conf: dict)` and
`__call__(data) -> {"matches0": LongTensor N0 (-1 = none), "matching_scores0": FloatTensor N0}`
on the torch tensors of ONE pair with hloc's flat keys (`keypoints0` N0 x 2, `descriptors0`
D x N0, `scores0`, `image_size0` (w, h), optional `scales0`, `oris0`, and the same with `1`).

Optionally, a matcher that can reuse work across the pairs of an image also has
`match_pairs(pairs, features, features_ref=None) -> list[dict]`: `pairs` a list of
(name0, name1), `features` (and `features_ref` for image 1, default `features`) a mapping from
image name to that image's arrays without the 0/1 suffix (`keypoints` N x 2, `descriptors`
D x N, ...: what `io.read_features` returns); it returns, in order, what `__call__` returns for
each pair, up to float rounding. The learned matcher computes each image's first layer once
(its pairs share it) and keeps it for `cache_images` images (default 64), so the caller should
keep the pairs of an image close together; errors name the image.

Two optional flags tell `match_features` how to run a matcher on worker threads:
`thread_safe = True` (the threads may share one instance) and `side_by_side = False` (run one
pair at a time by default: its own kernels already use every core).
Lazy entries keep `import mambaglue_loc` free of torch-model code.
"""

from __future__ import annotations

import importlib

MATCHERS: dict[str, str] = {
    "nearest_neighbor": "mambaglue_loc.matchers.nearest_neighbor:NearestNeighbor",
    "learned": "mambaglue_loc.matchers.learned:LearnedMatcher",
}


def get_matcher(name: str) -> type:
    """The matcher class registered under `name`."""
    if name not in MATCHERS:
        raise ValueError(f"Unknown matcher {name!r}; known: {', '.join(MATCHERS)}")
    module_name, class_name = MATCHERS[name].split(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        raise ImportError(f"Matcher {name!r} is not available ({module_name}): {e}") from e
    return getattr(module, class_name)
