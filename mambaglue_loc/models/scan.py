"""The selective scan of Mamba (S6), as a work-efficient parallel scan in pure PyTorch.

The recurrence, per channel d and state n, over the token sequence t:

    h_t = exp(dt_t * A) * h_{t-1} + dt_t * B_t * u_t,        y_t = <C_t, h_t> + D * u_t

is a first-order linear recurrence `h_t = a_t h_{t-1} + b_t`. Its pairs (a, b) compose
associatively, so it is solved by an odd/even (Blelloch-style) reduction: combine neighbouring
pairs, solve the half-length problem recursively, then fill in the even positions. That is
O(L) work in O(log L) sequential steps, with no Python loop over tokens and no exponentials
that can overflow (every decay `a` is in (0, 1]). `selective_scan_reference` is the plain
sequential loop the tests compare against. On CUDA, `mamba_ssm`'s fused kernel is used when it
is importable (an optional extra).
"""

from __future__ import annotations

import torch

try:  # optional CUDA kernel, never required
    from mamba_ssm.ops.selective_scan_interface import selective_scan_fn
except ImportError:  # pragma: no cover - depends on the environment
    selective_scan_fn = None


def linear_recurrence(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Solve h_t = a_t * h_{t-1} + b_t along dim 1 (h_{-1} = 0), for tensors of shape B x L x ...

    Odd/even reduction: positions 2k+1 see their left neighbour folded in, the half-length
    system over odd positions is solved recursively, and even positions follow from it.
    """
    length = a.shape[1]
    if length == 1:
        return b
    if length % 2:  # pad with an identity element (a=1, b=0) at the end
        a = torch.cat([a, torch.ones_like(a[:, :1])], 1)
        b = torch.cat([b, torch.zeros_like(b[:, :1])], 1)
    a_even, a_odd = a[:, 0::2], a[:, 1::2]
    b_even, b_odd = b[:, 0::2], b[:, 1::2]
    h_odd = linear_recurrence(a_odd * a_even, torch.addcmul(b_odd, a_odd, b_even))
    h = torch.empty_like(b)
    h[:, 1::2] = h_odd
    h[:, 0] = b_even[:, 0]
    h[:, 2::2] = torch.addcmul(b_even[:, 1:], a_even[:, 1:], h_odd[:, :-1])
    return h[:, :length]


def selective_scan(
    u: torch.Tensor,
    delta: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    D: torch.Tensor,
) -> torch.Tensor:
    """Selective scan with input-dependent step `delta`, input matrix B and output matrix C.

    Shapes: u, delta: (batch, L, d); A: (d, n) (negative real, diagonal); B, C: (batch, L, n);
    D: (d,). Returns y: (batch, L, d). Computed in float32 whatever the autocast state.
    """
    if selective_scan_fn is not None and u.is_cuda:
        y = selective_scan_fn(
            u.transpose(1, 2).contiguous(),
            delta.transpose(1, 2).contiguous(),
            A.float().contiguous(),
            B.transpose(1, 2).contiguous(),
            C.transpose(1, 2).contiguous(),
            D.float(),
        )
        return y.transpose(1, 2).to(u.dtype)
    with torch.autocast(u.device.type, enabled=False):
        u, delta, B, C = u.float(), delta.float(), B.float(), C.float()
        decay = torch.exp(delta.unsqueeze(-1) * A.float())  # (b, L, d, n)
        drive = (delta * u).unsqueeze(-1) * B.unsqueeze(2)  # (b, L, d, n)
        h = linear_recurrence(decay, drive)
        return (h @ C.unsqueeze(-1)).squeeze(-1) + u * D.float()


def selective_scan_reference(u, delta, A, B, C, D) -> torch.Tensor:
    """The sequential definition, one token at a time: the ground truth for tests."""
    h = torch.zeros(u.shape[0], u.shape[2], A.shape[1], dtype=torch.float64)
    ys = []
    for t in range(u.shape[1]):
        decay = torch.exp(delta[:, t, :, None].double() * A.double())
        h = decay * h + (delta[:, t] * u[:, t]).double()[..., None] * B[:, t, None].double()
        ys.append(torch.einsum("bdn,bn->bd", h, C[:, t].double()) + u[:, t].double() * D.double())
    return torch.stack(ys, 1)


def softplus_inverse(x: torch.Tensor) -> torch.Tensor:
    """Inverse of softplus, for initialising the bias of the step projection."""
    return x + torch.log(-torch.expm1(-x))


__all__ = ["linear_recurrence", "selective_scan", "selective_scan_reference", "softplus_inverse"]
