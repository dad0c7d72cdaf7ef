"""Nearest-neighbour matching of descriptors, with mutual check, ratio test, distance threshold.

The ratio test is Lowe's, on L2 distances (not squared): a match is kept when
`d1 <= ratio_threshold * d2`, i.e. `d1² <= ratio_threshold² * d2²` — exactly hloc's `nn-ratio`
(0.8, mutual check). Scores are `1 - d1² / 4`, which is hloc's `(cos + 1) / 2` for unit
descriptors. With a single candidate in the other image the ratio test cannot be judged and
passes; `distance_threshold` (an L2 distance) still applies.
"""

from __future__ import annotations

import torch


def find_nn(
    dist2: torch.Tensor, ratio_threshold: float | None, distance_threshold: float | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """For each row of a squared-distance matrix: index of its nearest column (or -1), score."""
    n0, n1 = dist2.shape
    if n0 == 0 or n1 == 0:
        return dist2.new_full((n0,), -1, dtype=torch.long), dist2.new_zeros((n0,))
    k = 2 if ratio_threshold and n1 > 1 else 1
    dist_nn, ind_nn = dist2.topk(k, dim=1, largest=False)
    dist_nn = dist_nn.clamp(min=0)
    best = dist_nn[:, 0]
    mask = torch.ones_like(best, dtype=torch.bool)
    if k == 2:
        mask &= best <= ratio_threshold**2 * dist_nn[:, 1]
    if distance_threshold:
        mask &= best <= distance_threshold**2
    matches = torch.where(mask, ind_nn[:, 0], torch.full_like(ind_nn[:, 0], -1))
    scores = torch.where(mask, (1 - best / 4).clamp(0, 1), torch.zeros_like(best))
    return matches, scores


def mutual_check(m0: torch.Tensor, m1: torch.Tensor) -> torch.Tensor:
    """Keep `m0[i] = j` only if `m1[j] = i`."""
    valid = m0 > -1
    back = m1.gather(0, m0.clamp(min=0))
    return valid & (back == torch.arange(len(m0), device=m0.device))


class NearestNeighbor:
    """Matcher of the registry: descriptors of any size, the same in both images."""

    default_conf = {"mutual_check": True, "ratio_threshold": None, "distance_threshold": None}
    required_inputs = ["descriptors0", "descriptors1"]
    descriptor_dim = None  # any, both images must agree
    thread_safe = True  # no state: threads may share it
    # One pair at a time by default, as its distance product already runs on every core: two
    # pairs side by side were 1.2-1.5x faster (600 query pairs) but held a third more memory
    # (throughput.md); `workers=2` chooses them.
    side_by_side = False

    def __init__(self, conf: dict | None = None):
        unknown = set(conf or {}) - set(self.default_conf)
        if unknown:
            raise ValueError(f"Unknown options {sorted(unknown)} for the nearest_neighbor matcher")
        self.conf = {**self.default_conf, **(conf or {})}

    @torch.no_grad()
    def __call__(self, data: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        d0, d1 = data["descriptors0"].float(), data["descriptors1"].float()  # D x N
        if d0.shape[0] != d1.shape[0]:
            raise ValueError(f"Descriptor sizes differ: {d0.shape[0]} vs {d1.shape[0]}")
        n0, n1 = d0.shape[1], d1.shape[1]
        if n0 == 0 or n1 == 0:
            return {
                "matches0": d0.new_full((n0,), -1, dtype=torch.long),
                "matching_scores0": d0.new_zeros((n0,)),
            }
        # Squared distances, built in place: big temporaries cost more than the matmul on CPU.
        dist2 = d0.T.contiguous() @ d1.contiguous()
        dist2.mul_(-2).add_((d0 * d0).sum(0)[:, None]).add_((d1 * d1).sum(0)[None])
        ratio, dist = self.conf["ratio_threshold"], self.conf["distance_threshold"]
        matches0, scores0 = find_nn(dist2, ratio, dist)
        if self.conf["mutual_check"]:
            matches1, _ = find_nn(dist2.T.contiguous(), ratio, dist)
            keep = mutual_check(matches0, matches1)
            matches0 = torch.where(keep, matches0, torch.full_like(matches0, -1))
            scores0 = torch.where(keep, scores0, torch.zeros_like(scores0))
        return {"matches0": matches0, "matching_scores0": scores0}
