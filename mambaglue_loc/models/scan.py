"""The selective scan of Mamba (S6) in PyTorch: a chunked scan for inference, a work-efficient
parallel scan for training. (CPU inference of the model runs the whole Mamba branch, scan
included, in `mamba_kernel.c` where it is built; these are its fallback and its training path.)

The recurrence, per channel d and state n, over the token sequence t:

    h_t = exp(dt_t * A) * h_{t-1} + dt_t * B_t * u_t,        y_t = <C_t, h_t> + D * u_t

is a first-order linear recurrence `h_t = a_t h_{t-1} + b_t`, with every decay `a` in (0, 1].

Training (autograd on): `linear_recurrence`, an odd/even (Blelloch-style) reduction. Neighbouring
pairs (a, b) are combined, the half-length problem is solved recursively, then the even
positions are filled in: O(L) work in O(log L) sequential steps.

`_chunked_scan`: the sequence is cut into chunks of T = 16 tokens, laid out as
(batch, L/T, T, n*d) with d innermost so every element-wise op is contiguous and vectorised.
(1) One sweep over the T in-chunk positions, each step an op on all L/T chunks at once,
accumulates every chunk's zero-start end state in a small cache-resident buffer; a chunk's total
decay is exp(A * sum(dt)) without a product.
(2) The L/T chunk-end states are carried across chunks with `linear_recurrence`.
(3) A second sweep solves each chunk in place from its true starting state, and (4) the
contraction with C is one batched matmul. It is exact (same recurrence, only re-associated),
stable for the same reason as the recursion (only products and sums of decays in (0, 1] and of
the drives; no exp of a cumulative sum, so nothing can overflow), and linear in L: O(L*d*n)
work, about 2T + O(log(L/T)) PyTorch ops whatever L is (the Python loops run over the T
positions of a chunk and the log levels of the carry, never over the tokens). Compared with the
recursion it makes far fewer passes over the (L, n, d) state and no strided copies: on one CPU
thread, batch 1, d=64, n=8, about 2x faster at L = 256...4096. It works in place, so it is used
only when no gradient is needed; on autograd the recursion is still faster (a loop-based
autograd version measured 1.3-3x slower than it at batch 4, L = 512).

`selective_scan_reference` is the plain sequential loop the tests compare against. On CUDA,
`mamba_ssm`'s fused kernel is used when it is importable (an optional extra).
"""

from __future__ import annotations

import math

import torch

try:  # optional CUDA kernel, never required
    from mamba_ssm.ops.selective_scan_interface import selective_scan_fn
except ImportError:  # pragma: no cover - depends on the environment
    selective_scan_fn = None


# The decays exp(dt * A) are computed as 2^(dt * A log2 e): the same to about one ulp, and
# PyTorch's CPU exp2 ran about 3x faster than its exp (1M floats, 2 threads: 0.24 against 0.69 ms).
LOG2_E = math.log2(math.e)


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


def _chunked_scan(u, delta, A, B, C, chunk: int = 16) -> torch.Tensor:
    """sum_n C_t[n] h_t[d, n] of the selective scan, for inference (in place, no autograd).

    Inputs as in `selective_scan`, already float32. See the module docstring for the method.
    """
    b, length, d = u.shape
    n = A.shape[1]
    T = min(chunk, length)
    pad = (-length) % T  # padding tokens have dt = 0: a = 1, b = 0, outputs dropped
    nc = (length + pad) // T

    def padded(x):
        return torch.nn.functional.pad(x, (0, 0, 0, pad)) if pad else x

    A_t = A.t().contiguous() * LOG2_E  # (n, d): d innermost; exp(x) = 2^(x log2 e)
    dt = padded(delta)
    a = (dt.unsqueeze(2) * A_t).exp2_().view(b, nc, T, n * d)  # decays, (b, L/T, T, n*d)
    h = (padded(B).unsqueeze(3) * (dt * padded(u)).unsqueeze(2)).view(b, nc, T, n * d)
    if nc > 1:
        # (1) zero-start end state of every chunk but the last, in a small buffer
        end = h[:, :-1, 0].clone()
        for t in range(1, T):
            torch.addcmul(h[:, :-1, t], end, a[:, :-1, t], out=end)
        # (2) carry across chunks: the decay over a whole chunk is exp(A * sum of its dt)
        chunk_decay = (dt.view(b, nc, T, d)[:, :-1].sum(2).unsqueeze(2) * A_t).exp2_()
        carry = linear_recurrence(chunk_decay.view(b, nc - 1, n * d), end)
        h[:, 1:, 0].addcmul_(a[:, 1:, 0], carry)
    # (3) every chunk from its true starting state, in place
    for t in range(1, T):
        h[:, :, t].addcmul_(a[:, :, t], h[:, :, t - 1])
    # (4) y_t = C_t . h_t, one batched (1 x n) @ (n x d) matmul
    y = torch.matmul(padded(C).unsqueeze(2), h.view(b, nc * T, n, d)).squeeze(2)
    return y[:, :length]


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
        needs_grad = torch.is_grad_enabled() and any(
            t.requires_grad for t in (u, delta, A, B, C, D)
        )
        if not needs_grad and u.shape[1] > 0:  # inference: the chunked scan, in place
            return torch.addcmul(_chunked_scan(u, delta, A.float(), B, C), u, D.float())
        decay = torch.exp2(delta.unsqueeze(-1) * (A.float() * LOG2_E))  # (b, L, d, n)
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
