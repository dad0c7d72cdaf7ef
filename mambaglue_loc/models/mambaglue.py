"""MambaGlue: sparse feature matching with a Mamba + attention mixer (the whole model, one file).

Read top to bottom: keypoint order for the scan, positional encoding, the three blocks of a
layer (MambaAttention mixer, cross-attention, confidence regressor), the match assignment, and
the model with its adaptive depth (exit test) and width (point pruning).

The LightGlue baseline is a preset of this same code: `mixer="attention"` drops the Mamba and
direct branches of the mixer, `confidence_head="linear"` uses LightGlue's one-layer classifier.

Input (as LightGlue): `{"image0": {"keypoints": B x M x 2, "descriptors": B x M x D,
"image_size": B x 2 (w, h), ["scales", "oris" (degrees)], ["mask": B x M bool]}, "image1": ...}`.
Output: `matches0`, `matching_scores0`, `matches1`, `matching_scores1` (indices into the input
order, -1 = unmatched), `matches` / `scores` (lists of S x 2 / S per pair), `stop` (layers
run), `prune0` / `prune1` (layers each keypoint took part in).
"""

from __future__ import annotations

import logging
import math
import re
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import MissingInputError
from ..io import load_torch_file
from . import native
from .attention import attention
from .scan import LOG2_E, selective_scan, softplus_inverse

logger = logging.getLogger(__name__)

# The untrained matchability: sigmoid(SLOPE x (partner channel - OFFSET)), measured on SIFT
# homography pairs so that points with a partner start above 1/2 and the others below.
PARTNER_SLOPE, PARTNER_OFFSET = 6.0, 3.2

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"

# Per-feature defaults: what a weight set was trained on. Learned features take LightGlue's
# released size (d 256, 9 layers), so that its released weights fit.
PAPER_SIZE = {"descriptor_dim": 256, "n_layers": 9, "num_heads": 4, "add_scale_ori": False}
FEATURES = {
    "sift": {"input_dim": 128, "add_scale_ori": True, "descriptor_layout": (4, 4, 8)},
    "aliked": {"input_dim": 128, **PAPER_SIZE},
    "disk": {"input_dim": 128, **PAPER_SIZE},
}

# LightGlue's released weights (`weights="released:aliked_lightglue"`), run by this code.
RELEASED_PREFIX = "released:"
RELEASED = {"aliked_lightglue": "aliked", "disk_lightglue": "disk"}

# Conf keys that change the parameters; a weights file must agree with the model on them.
ARCHITECTURE_KEYS = (
    "input_dim",
    "descriptor_dim",
    "n_layers",
    "num_heads",
    "add_scale_ori",
    "mixer",
    "confidence_head",
    "d_state",
    "conv_kernel",
)


def descriptor_pooling(dim: int, head_dim: int, layout) -> torch.Tensor:
    """dim x head_dim orthonormal columns that pool a descriptor into one attention head.

    A histogram descriptor of (rows, cols, bins) is pooled over 2 x 2 spatial cells, keeping
    the bins (SIFT: 32 of 128 values that still match well); without a layout, consecutive
    channels are summed.
    """
    index = torch.arange(dim)
    if layout is None:
        group = index * head_dim // dim
    else:
        rows, cols, bins = layout
        if rows * cols * bins != dim or (rows // 2) * (cols // 2) * bins != head_dim:
            raise ValueError(
                f"descriptor_layout {tuple(layout)} does not fit descriptor_dim={dim} "
                f"with {dim // head_dim} heads of {head_dim}"
            )
        row, col, b = index // (cols * bins), index // bins % cols, index % bins
        group = ((row // 2) * (cols // 2) + col // 2) * bins + b
    pooling = F.one_hot(group, head_dim).float()
    return pooling / pooling.sum(0).clamp(min=1).sqrt()


# ---------------------------------------------------------------------------------------------
# Keypoint order: the scan needs a sequence, keypoints are a set.
# ---------------------------------------------------------------------------------------------
def hilbert_index(x: torch.Tensor, y: torch.Tensor, order: int = 16) -> torch.Tensor:
    """Index along a Hilbert curve of integer grid coordinates in [0, 2**order).

    Neighbours on the curve are neighbours in the image, so the scan's recurrence and the
    convolution mix nearby keypoints, and the order depends only on positions.
    """
    x, y = x.long().clone(), y.long().clone()
    n = 1 << order
    d = torch.zeros_like(x)
    s = n >> 1
    while s > 0:
        rx = (x & s) > 0
        ry = (y & s) > 0
        d += s * s * ((3 * rx.long()) ^ ry.long())
        flip = (~ry) & rx
        x = torch.where(flip, n - 1 - x, x)
        y = torch.where(flip, n - 1 - y, y)
        swap = ~ry
        x, y = torch.where(swap, y, x), torch.where(swap, x, y)
        s >>= 1
    return d


def token_order(
    kpts: torch.Tensor, desc: torch.Tensor, mask: torch.Tensor, tie_break: torch.Tensor
) -> torch.Tensor:
    """Permutation (B x M) that sorts keypoints along the Hilbert curve, padding last.

    `kpts` are normalised to [-1, 1]. Keypoints in the same grid cell (SIFT repeats a location
    for each orientation) are ordered by a fixed projection of their descriptor, so the order
    is a function of the keypoints alone, never of how they were stored.
    """
    grid = ((kpts.float().clamp(-1, 1) + 1) / 2 * 65535).round().long()
    primary = hilbert_index(grid[..., 0], grid[..., 1])
    primary = torch.where(mask, primary, torch.full_like(primary, 1 << 40))
    secondary = desc.float() @ tie_break
    perm = torch.sort(secondary, dim=1, stable=True).indices
    perm = perm.gather(1, torch.sort(primary.gather(1, perm), dim=1, stable=True).indices)
    return perm


def normalize_keypoints(kpts: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    """Centre on the image and scale by half its longer side: coordinates in [-1, 1]."""
    size = size.to(kpts)
    shift = size / 2
    scale = size.max(-1).values / 2
    return (kpts - shift[:, None]) / scale[:, None, None]


# ---------------------------------------------------------------------------------------------
# Positional encoding (LightGlue's learnable Fourier features, used as a rotary encoding).
# ---------------------------------------------------------------------------------------------
def rotate_half(x: torch.Tensor) -> torch.Tensor:
    x = x.unflatten(-1, (-1, 2))
    x1, x2 = x.unbind(dim=-1)
    return torch.stack((-x2, x1), dim=-1).flatten(start_dim=-2)


def apply_rotary(freqs: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """R(p) t: with queries and keys both rotated, q_i^T R(p_j - p_i) k_j appears in q.k."""
    return (t * freqs[0]) + (rotate_half(t) * freqs[1])


class LearnableFourierPositionalEncoding(nn.Module):
    def __init__(self, input_dim: int, head_dim: int, gamma: float = 1.0):
        super().__init__()
        self.Wr = nn.Linear(input_dim, head_dim // 2, bias=False)
        nn.init.normal_(self.Wr.weight.data, mean=0, std=gamma**-2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """B x N x input_dim -> 2 x B x 1 x N x head_dim (cosines, sines)."""
        projected = self.Wr(x)
        emb = torch.stack([torch.cos(projected), torch.sin(projected)], 0).unsqueeze(-3)
        return emb.repeat_interleave(2, dim=-1)


def feed_forward(in_dim: int, dim: int) -> nn.Sequential:
    """The update MLP of both blocks: x <- x + MLP([x | m])."""
    return nn.Sequential(
        nn.Linear(in_dim, 2 * dim),
        nn.LayerNorm(2 * dim, elementwise_affine=True),
        nn.GELU(),
        nn.Linear(2 * dim, dim),
    )


def mask_fill_value(x: torch.Tensor) -> float:
    """A large negative for masked logits that stays finite (no NaN in fully masked rows)."""
    return -torch.finfo(x.dtype).max / 4


# ---------------------------------------------------------------------------------------------
# Layer, part 1: the MambaAttention mixer (self-attention | direct input | Mamba).
# ---------------------------------------------------------------------------------------------
class SelfAttention(nn.Module):
    """Branch (i): attention within one image, score q_i^T R(p_j - p_i) k_j."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.Wqkv = nn.Linear(dim, 3 * dim, bias=True)
        self.out_proj = nn.Linear(dim, dim, bias=True)

    def forward(self, x: torch.Tensor, encoding: torch.Tensor, mask: torch.Tensor | None):
        qkv = self.Wqkv(x).unflatten(-1, (self.num_heads, -1, 3)).transpose(1, 2)
        q, k, v = qkv[..., 0], qkv[..., 1], qkv[..., 2].contiguous()  # contiguous: fused kernel
        q, k = apply_rotary(encoding, q), apply_rotary(encoding, k)
        attn_mask = None if mask is None else mask[:, None, None, :]
        context = attention(q, k, v, attn_mask=attn_mask)
        return self.out_proj(context.transpose(1, 2).flatten(start_dim=-2))


class MambaBranch(nn.Module):
    """Branch (iii): f(x) = SiLU(Conv1d(Linear(d -> d/2)(x))) over the token sequence;
    y = Linear(d/2 -> d)(Scan(f(x))) with a selective scan, z = Linear(d/2 -> d)(f(x)).

    `forward` stops before the two output linears and returns [Scan(f(x)) | f(x)]: the update
    MLP's first linear reads y and z, so the mixer folds `out_y` and `out_z` into it. For CPU
    inference everything after the input projection is one C function (`mamba_kernel.c`,
    built by `native.py`; PyTorch's ops where there is none): at 1,024 keypoints the branch's
    thirty small ops cost more than their arithmetic (docs/latency.md).
    """

    def __init__(self, dim: int, d_state: int, conv_kernel: int):
        super().__init__()
        inner = dim // 2
        self.dt_rank = math.ceil(dim / 16)
        self.in_proj = nn.Linear(dim, inner)
        self.conv = nn.Conv1d(inner, inner, conv_kernel, padding=conv_kernel // 2, groups=inner)
        self.x_proj = nn.Linear(inner, self.dt_rank + 2 * d_state, bias=False)
        self.dt_proj = nn.Linear(self.dt_rank, inner)
        # Mamba's initialisation: A = -[1..N] per channel, steps log-uniform in [1e-3, 1e-1].
        self.A_log = nn.Parameter(torch.log(torch.arange(1, d_state + 1).float()).repeat(inner, 1))
        self.D = nn.Parameter(torch.ones(inner))
        dt = torch.exp(torch.rand(inner) * (math.log(0.1) - math.log(1e-3)) + math.log(1e-3))
        with torch.no_grad():
            self.dt_proj.bias.copy_(softplus_inverse(dt))
        self.out_y = nn.Linear(inner, dim)
        self.out_z = nn.Linear(inner, dim)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """B x L x dim -> B x L x dim ([Scan(f(x)) | f(x)]); a mask pads at the end only."""
        u = self.in_proj(x)
        kernel = native.mamba_branch() if self._native_applies(u) else None
        if kernel is not None:
            fused = self._native(kernel, u, mask)
            if fused is not None:
                return fused
        if mask is not None:  # zero the padding for the conv
            u = u * mask[..., None]
        u = F.silu(self.conv(u.transpose(1, 2))[..., : x.shape[1]].transpose(1, 2))
        dt, B, C = self.x_proj(u).split([self.dt_rank, *(2 * [self.A_log.shape[1]])], dim=-1)
        delta = F.softplus(self.dt_proj(dt))
        scanned = selective_scan(u, delta, -torch.exp(self.A_log), B, C, self.D).to(u.dtype)
        return torch.cat([scanned, u], -1)

    @staticmethod
    def _native_applies(u: torch.Tensor) -> bool:
        return u.device.type == "cpu" and u.dtype == torch.float32 and not torch.is_grad_enabled()

    def _native(self, kernel, u0: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor | None:
        """`forward` after the input projection in `mamba_kernel.c`; None for sizes it does not
        take. Padding rows (past each sequence's mask count) come out as zeros."""
        b, length, inner = u0.shape
        counts = torch.full((b,), length) if mask is None else mask.sum(1)
        out = u0.new_empty(b, length, 2 * inner)
        return out if self._run_kernel(kernel, u0.contiguous(), counts, out) else None

    def _run_kernel(self, kernel, u0: torch.Tensor, counts: torch.Tensor, out: torch.Tensor):
        """`mamba_kernel.c` on the sequences u0[i, :counts[i]] into out (B x L x 2 inner, rows
        of any stride); False for sizes it does not take."""
        b, length, inner = u0.shape
        n, K = self.A_log.shape[1], self.conv.kernel_size[0]
        work = u0.new_empty(b * length, inner + 2 * n)
        pointers = (u0, *self._native_weights(), torch.arange(b) * length, counts, out)
        sizes = (b * length, b, inner, n, self.dt_rank, K)
        threads = (*native.openmp(), torch.get_num_threads())  # the images on PyTorch's threads
        with torch.profiler.record_function("mambaglue::mamba_branch"):  # named in profiles
            status = kernel(
                *(t.data_ptr() for t in pointers), out.stride(1), work.data_ptr(), *sizes, *threads
            )
        return status == 0

    def update_inputs(self, xs: list[torch.Tensor], ss: list[torch.Tensor]):
        """The mixer's update-MLP inputs [x | s | Scan(f(x)) | f(x)] of images that are batches
        of one (x, s: 1 x L_i x dim), the kernel writing its columns in place: one call for all
        images, split over PyTorch's threads, and no concatenation after it. None where the
        kernel does not run (then `forward`, `pair`)."""
        kernel = native.mamba_branch() if self._native_applies(xs[0]) else None
        if kernel is None or any(x.shape[0] != 1 for x in xs):
            return None
        dim, inner = xs[0].shape[-1], self.in_proj.out_features
        lengths = [x.shape[1] for x in xs]
        inputs = xs[0].new_empty(len(xs), max(lengths), 2 * dim + 2 * inner)
        u0 = xs[0].new_empty(len(xs), max(lengths), inner)
        for i, (x, s, length) in enumerate(zip(xs, ss, lengths, strict=True)):
            torch.addmm(self.in_proj.bias, x[0], self.in_proj.weight.t(), out=u0[i, :length])
            inputs[i, :length, :dim], inputs[i, :length, dim : 2 * dim] = x[0], s[0]
        if not self._run_kernel(kernel, u0, torch.tensor(lengths), inputs[..., 2 * dim :]):
            return None
        return [inputs[i : i + 1, :length] for i, length in enumerate(lengths)]

    def _native_weights(self) -> list[torch.Tensor]:
        """The weights in the layouts `mamba_kernel.c` reads, contiguous float32."""

        def layouts():
            weights = [
                self.conv.weight[:, 0].t(),  # (K, inner): tap-major
                self.conv.bias,
                self.x_proj.weight.t(),
                self.dt_proj.weight.t(),
                self.dt_proj.bias,
                -torch.exp(self.A_log).t() * LOG2_E,  # A2: exp(delta A) = 2^(delta A2)
                self.D,
            ]
            return [t.float().contiguous() for t in weights]

        params = (*self.conv.parameters(), self.x_proj.weight, *self.dt_proj.parameters())
        params = (*params, self.A_log, self.D)
        return kept_while_unchanged(self, "_layouts", params, layouts)

    def pair(self, x0, x1, mask0, mask1) -> tuple[torch.Tensor, torch.Tensor]:
        """`forward` on both images as one batch: one call of the kernel (or of each small op).

        The shorter sequence is padded at its end, with its padding masked. Exact: the scan is
        causal, and the masked padding is zero where the convolution reads it, as its own
        zero padding would be.
        """
        b, m, n = x0.shape[0], x0.shape[1], x1.shape[1]
        mask = None
        if m != n or mask0 is not None or mask1 is not None:
            length = max(m, n)

            def padded(x, mask):
                valid = x.new_ones(x.shape[:2], dtype=torch.bool) if mask is None else mask
                pad = length - x.shape[1]
                return F.pad(x, (0, 0, 0, pad)), F.pad(valid, (0, pad))

            (x0, mask0), (x1, mask1) = padded(x0, mask0), padded(x1, mask1)
            mask = torch.cat([mask0, mask1])
        both = self(torch.cat([x0, x1]), mask)
        return both[:b, :m], both[b:, :n]


class Mixer(nn.Module):
    """Self-mixing of each image's states; `mamba=False` is LightGlue's self-attention block."""

    def __init__(self, dim: int, num_heads: int, mamba: bool, d_state: int, conv_kernel: int):
        super().__init__()
        self.attention = SelfAttention(dim, num_heads)
        self.mamba = MambaBranch(dim, d_state, conv_kernel) if mamba else None
        self.ffn = feed_forward((4 if mamba else 2) * dim, dim)

    def forward(self, x0, x1, encoding0, encoding1, mask0=None, mask1=None):
        """x <- x + MLP([x | m]) for both images, with m = [s | y | z] (`mamba`) or [s]."""
        s0, s1 = self.attention(x0, encoding0, mask0), self.attention(x1, encoding1, mask1)
        if self.mamba is None:
            return self._update(x0, s0), self._update(x1, s1)
        folded = self._first_linear_on_branch()
        if mask0 is None and mask1 is None:
            inputs = self.mamba.update_inputs([x0, x1], [s0, s1])
            if inputs is not None:
                return self._update_from(x0, inputs[0], folded), self._update_from(
                    x1, inputs[1], folded
                )
        branch0, branch1 = self.mamba.pair(x0, x1, mask0, mask1)
        return self._update(x0, s0, branch0, folded), self._update(x1, s1, branch1, folded)

    def single(self, x: torch.Tensor, encoding: torch.Tensor) -> torch.Tensor:
        """`forward` for one image without padding: it depends on that image alone, so the
        first layer's mixer can run once per image and serve all of its pairs."""
        s = self.attention(x, encoding, None)
        if self.mamba is None:
            return self._update(x, s)
        folded = self._first_linear_on_branch()
        inputs = self.mamba.update_inputs([x], [s])
        if inputs is not None:
            return self._update_from(x, inputs[0], folded)
        return self._update(x, s, self.mamba(x, None), folded)

    def _update(self, x, s, branch=None, folded=None) -> torch.Tensor:
        if branch is None:
            return x + self.ffn(torch.cat([x, s], -1))
        return self._update_from(x, torch.cat([x, s, branch], -1), folded)

    def _update_from(self, x, inputs, folded) -> torch.Tensor:
        """x + MLP(inputs), inputs = [x | s | Scan(f(x)) | f(x)], the first linear folded."""
        return x + self.ffn[1:](F.linear(inputs, *folded))

    def _first_linear_on_branch(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The MLP's first linear with `out_y` and `out_z` folded in: it reads [x | s | Scan(f(x))
        | f(x)] (3d wide) instead of [x | s | y | z] (4d), the same map with fewer operations."""
        first, dim = self.ffn[0], self.attention.out_proj.out_features
        out_y, out_z = self.mamba.out_y, self.mamba.out_z

        def fold():
            on_xs, on_y, on_z = first.weight.split([2 * dim, dim, dim], 1)
            weight = torch.cat([on_xs, on_y @ out_y.weight, on_z @ out_z.weight], 1)
            bias = torch.addmv(torch.addmv(first.bias, on_y, out_y.bias), on_z, out_z.bias)
            return weight, bias

        params = (first.weight, first.bias, out_y.weight, out_y.bias, out_z.weight, out_z.bias)
        return kept_while_unchanged(self, "_folded", params, fold)


def kept_while_unchanged(module: nn.Module, name: str, params, compute):
    """`compute()`, kept on `module` as `name` and reused while the parameters it reads are
    unchanged (their version counters: an optimiser step or a load bumps them). Only without
    autograd, and not for inference tensors (weights loaded under inference_mode), which have
    no version counter: those recompute every call."""
    reuse = not torch.is_grad_enabled() and not any(p.is_inference() for p in params)
    key = tuple((p.data_ptr(), p._version) for p in params) if reuse else None
    cached = getattr(module, name, None)
    if reuse and cached is not None and cached[0] == key:
        return cached[1]
    value = compute()
    if reuse:
        setattr(module, name, (key, value))
    return value


# ---------------------------------------------------------------------------------------------
# Layer, part 2: bidirectional cross-attention (one similarity matrix for both directions).
# ---------------------------------------------------------------------------------------------
class CrossAttention(nn.Module):
    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.heads = num_heads
        self.scale = (dim // num_heads) ** -0.5
        self.to_qk = nn.Linear(dim, dim)
        self.to_v = nn.Linear(dim, dim)
        self.to_out = nn.Linear(dim, dim)
        self.ffn = feed_forward(2 * dim, dim)

    def forward(self, x0, x1, mask0, mask1):
        def heads(t):
            return t.unflatten(-1, (self.heads, -1)).transpose(1, 2)

        qk0, qk1 = heads(self.to_qk(x0)) * self.scale**0.5, heads(self.to_qk(x1)) * self.scale**0.5
        v0, v1 = heads(self.to_v(x0)), heads(self.to_v(x1))
        if mask0 is None:
            # The fused attention kernel twice beats one shared similarity matrix with two
            # plain softmaxes (CPU and GPU alike); the result is the same.
            m0 = attention(qk0, qk1, v1, scale=1.0)
            m1 = attention(qk1, qk0, v0, scale=1.0)
        else:  # padded batches: one similarity matrix, masked, read in both directions
            sim = torch.einsum("bhid,bhjd->bhij", qk0, qk1)
            pair_mask = mask0[:, None, :, None] & mask1[:, None, None, :]
            sim = sim.masked_fill(~pair_mask, mask_fill_value(sim))
            m0 = torch.softmax(sim, dim=-1) @ v1
            m1 = torch.softmax(sim.transpose(-2, -1), dim=-1) @ v0
        m0, m1 = (self.to_out(m.transpose(1, 2).flatten(start_dim=-2)) for m in (m0, m1))
        return x0 + self.ffn(torch.cat([x0, m0], -1)), x1 + self.ffn(torch.cat([x1, m1], -1))


class Layer(nn.Module):
    def __init__(self, dim: int, num_heads: int, mamba: bool, d_state: int, conv_kernel: int):
        super().__init__()
        self.mixer = Mixer(dim, num_heads, mamba, d_state, conv_kernel)
        self.cross = CrossAttention(dim, num_heads)

    def forward(self, x0, x1, encoding0, encoding1, mask0=None, mask1=None):
        x0, x1 = self.mixer(x0, x1, encoding0, encoding1, mask0, mask1)  # shared weights
        return self.cross(x0, x1, mask0, mask1)


# ---------------------------------------------------------------------------------------------
# Layer, part 3: confidence of each point that its match is already final.
# ---------------------------------------------------------------------------------------------
class Confidence(nn.Module):
    """`deep`: Sigmoid(MLP(d -> d/2 -> d/4 -> 1)) (MambaGlue); `linear`: Sigmoid(Linear(d -> 1))
    (LightGlue). Reads detached states: training it never changes the matching layers.
    """

    def __init__(self, dim: int, kind: str):
        super().__init__()
        if kind == "deep":
            self.net = nn.Sequential(
                nn.Linear(dim, dim // 2),
                nn.GELU(),
                nn.Linear(dim // 2, dim // 4),
                nn.GELU(),
                nn.Linear(dim // 4, 1),
            )
        elif kind == "linear":
            self.net = nn.Linear(dim, 1)
        else:
            raise ValueError(f"confidence_head must be 'deep' or 'linear', got {kind!r}")

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x.detach()).squeeze(-1)

    @torch.no_grad()
    def start_as_linear(self, weight: torch.Tensor, bias: torch.Tensor, shift: float = 64.0):
        """Make the deep head compute the logit w.x + b of a linear head, and leave it free to
        learn more: one hidden unit per layer carries w.x + b + `shift` (GELU is the identity
        above 6 in float32, so the shift keeps it linear for logits above -58, far below any
        threshold), the last linear removes the shift; the other units keep their random
        start and enter the output through weights that start at zero."""
        first, second, last = self.net[0], self.net[2], self.net[4]
        first.weight[0], first.bias[0] = weight.reshape(-1), bias.reshape(()) + shift
        second.weight[:, 0] = 0.0
        second.weight[0], second.bias[0] = 0.0, 0.0
        second.weight[0, 0] = 1.0
        last.weight.zero_()
        last.weight[0, 0], last.bias[0] = 1.0, -shift

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.logits(x))


# ---------------------------------------------------------------------------------------------
# Match assignment: double softmax with matchability, then mutual nearest neighbours.
# ---------------------------------------------------------------------------------------------
class MatchAssignment(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.matchability = nn.Linear(dim, 1)
        self.final_proj = nn.Linear(dim, dim)

    def get_matchability(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.matchability(x)).squeeze(-1)

    def forward(self, x0, x1, mask0=None, mask1=None) -> torch.Tensor:
        """Log assignment B x (M+1) x (N+1); the last row/column is 'unmatched'."""
        sim, z0, z1 = self._similarity(x0, x1, mask0, mask1)
        b, m, n = sim.shape
        certainties = F.logsigmoid(z0) + F.logsigmoid(z1).transpose(1, 2)
        scores = sim.new_zeros((b, m + 1, n + 1))
        scores[:, :m, :n] = F.log_softmax(sim, 2) + F.log_softmax(sim, 1) + certainties
        scores[:, :-1, -1] = F.logsigmoid(-z0.squeeze(-1))
        scores[:, -1, :-1] = F.logsigmoid(-z1.squeeze(-1))
        return scores

    def match(self, x0, x1, threshold: float, mask0=None, mask1=None):
        """`filter_matches(self(x0, x1, mask0, mask1), threshold)` without building the
        (M+1) x (N+1) assignment: the matches need only the row and column maxima of its
        M x N part, so the two log-softmaxes are summed in place and the matchability terms
        added along the way. The same sums in another order (tests compare); at 2,048
        keypoints a third less time than the full assignment (docs/latency.md). On the CPU
        without autograd the native kernel takes the maxima from three sweeps of the
        similarity (`assignment_kernel.c`: 12.7 against 54 ms at 2,048 x 2,048).
        """
        sim, z0, z1 = self._similarity(x0, x1, mask0, mask1)
        certainty0, certainty1 = F.logsigmoid(z0), F.logsigmoid(z1).transpose(1, 2)
        maxima = _native_maxima(sim, certainty0, certainty1)
        if maxima is None:
            work = F.log_softmax(sim, 2).add_(F.log_softmax(sim, 1)).add_(certainty1)
            values0, indices0 = work.max(2)
            values1, indices1 = work.add_(certainty0).max(1)
        else:
            values0, indices0, values1, indices1 = maxima
        return mutual_matches(
            values0 + certainty0.squeeze(-1), indices0, values1, indices1, threshold
        )

    def _similarity(self, x0, x1, mask0, mask1):
        """The similarity B x M x N (masked pairs very negative) and both matchability logits."""
        d = x0.shape[-1]
        m0, m1 = self.final_proj(x0) / d**0.25, self.final_proj(x1) / d**0.25
        sim = torch.einsum("bmd,bnd->bmn", m0, m1).float()
        if mask0 is not None:
            sim = sim.masked_fill(~(mask0[:, :, None] & mask1[:, None, :]), mask_fill_value(sim))
        return sim, self.matchability(x0).float(), self.matchability(x1).float()


def _native_maxima(sim: torch.Tensor, certainty0: torch.Tensor, certainty1: torch.Tensor):
    """`MatchAssignment.match`'s row maxima (without the last certainty0 term) and column maxima
    with their indices, from the native kernel; None where it does not run."""
    kernel = native.assignment_maxima()
    if kernel is None or torch.is_grad_enabled() or sim.device.type != "cpu":
        return None
    if sim.dtype != torch.float32 or sim.shape[1] == 0 or sim.shape[2] == 0:
        return None
    b, m, n = sim.shape
    sim = sim.contiguous()
    c0, c1 = certainty0.reshape(b, m).contiguous(), certainty1.reshape(b, n).contiguous()
    values0, values1 = sim.new_empty(b, m), sim.new_empty(b, n)
    indices0 = torch.empty(b, m, dtype=torch.long)
    indices1 = torch.empty(b, n, dtype=torch.long)
    work = sim.new_empty(2 * m + 4 * n)
    tensors = (sim, c0, c1, values0, indices0, values1, indices1)
    with torch.profiler.record_function("mambaglue::assignment_maxima"):  # named in profiles
        kernel(*(t.data_ptr() for t in tensors), b, m, n, work.data_ptr())
    return values0, indices0, values1, indices1


def filter_matches(scores: torch.Tensor, threshold: float):
    """Mutual nearest neighbours of the assignment whose probability exceeds `threshold`."""
    core = scores[:, :-1, :-1]
    return mutual_matches(*core.max(2), *core.max(1), threshold)


def mutual_matches(values0, m0, values1, m1, threshold: float):
    """Matches from the row maxima (`values0`, indices `m0`) and column maxima (`values1`,
    `m1`) of a log assignment: mutual nearest neighbours with probability above `threshold`."""
    indices0 = torch.arange(m0.shape[1], device=m0.device)[None]
    indices1 = torch.arange(m1.shape[1], device=m1.device)[None]
    mutual0 = indices0 == m1.gather(1, m0)
    mutual1 = indices1 == m0.gather(1, m1)
    zero = values0.new_tensor(0)
    mscores0 = torch.where(mutual0, values0.exp(), zero)
    mscores1 = torch.where(mutual1, mscores0.gather(1, m1), zero)
    valid0 = mutual0 & (mscores0 > threshold)
    valid1 = mutual1 & valid0.gather(1, m1)
    m0 = torch.where(valid0, m0, -1)
    m1 = torch.where(valid1, m1, -1)
    return m0, m1, torch.where(valid0, mscores0, zero), torch.where(valid1, mscores1, zero)


# ---------------------------------------------------------------------------------------------
# The model.
# ---------------------------------------------------------------------------------------------
class MambaGlue(nn.Module):
    default_conf = {
        "name": "mambaglue",
        "input_dim": 128,  # descriptor size of the features
        "descriptor_dim": 128,  # size of the states
        "n_layers": 6,
        "num_heads": 4,
        "add_scale_ori": True,  # encode log-scale and orientation with the position
        "mixer": "mamba_attention",  # "mamba_attention" (MambaGlue) | "attention" (LightGlue)
        "confidence_head": "deep",  # "deep" (MambaGlue) | "linear" (LightGlue)
        "d_state": 8,  # state size N of the selective scan
        "conv_kernel": 3,  # width of the depthwise convolution before the scan
        "depth_confidence": 0.95,  # exit-test ratio alpha; -1 disables early stopping
        "width_confidence": 0.99,  # point pruning; -1 disables
        "filter_threshold": 0.1,  # match probability below which a match is dropped
        "descriptor_layout": None,  # (rows, cols, bins) of a histogram descriptor (SIFT: 4, 4, 8)
        "weights": None,  # a shipped weight name (e.g. "mambaglue_sift"), a path, or None
    }
    required_data_keys = ["image0", "image1"]

    def __init__(self, features: str | None = None, **conf):
        super().__init__()
        unknown = set(conf) - set(self.default_conf)
        if unknown:
            raise ValueError(f"Unknown MambaGlue conf keys: {sorted(unknown)}")
        if features is not None and features not in FEATURES:
            raise ValueError(f"Unknown features {features!r}; shipped: {sorted(FEATURES)}")
        user_conf = conf
        conf = {**self.default_conf, **FEATURES.get(features, {}), **user_conf}
        if conf["mixer"] not in ("mamba_attention", "attention"):
            raise ValueError(f"mixer must be 'mamba_attention' or 'attention': {conf['mixer']!r}")
        self.conf = conf
        if features is not None and conf["weights"] is None:
            conf["weights"] = f"{self.preset_name}_{features}"
        checkpoint = None
        if conf["weights"] is not None:
            # A weights file carries its architecture: keys the caller did not set follow it.
            checkpoint = self._read_weights(conf["weights"])
            saved = checkpoint.get("conf", {})
            for key in ARCHITECTURE_KEYS:
                if (
                    key in saved
                    and key not in user_conf
                    and key not in ("mixer", "confidence_head")
                ):
                    conf[key] = saved[key]
        dim, n_layers = conf["descriptor_dim"], conf["n_layers"]
        head_dim = dim // conf["num_heads"]
        self.input_proj = (
            nn.Linear(conf["input_dim"], dim) if conf["input_dim"] != dim else nn.Identity()
        )
        self.posenc = LearnableFourierPositionalEncoding(
            5 if conf["add_scale_ori"] else 2, head_dim
        )
        mamba = conf["mixer"] == "mamba_attention"
        self.layers = nn.ModuleList(
            Layer(dim, conf["num_heads"], mamba, conf["d_state"], conf["conv_kernel"])
            for _ in range(n_layers)
        )
        self.log_assignment = nn.ModuleList(MatchAssignment(dim) for _ in range(n_layers))
        self.confidence = nn.ModuleList(
            Confidence(dim, conf["confidence_head"]) for _ in range(n_layers - 1)
        )
        tie_break = torch.randn(conf["input_dim"], generator=torch.Generator().manual_seed(0))
        self.register_buffer("tie_break", tie_break, persistent=False)
        self._start_as_descriptor_matcher()
        thresholds = [self.confidence_threshold(i) for i in range(n_layers)]
        self.register_buffer("confidence_thresholds", torch.tensor(thresholds), persistent=False)
        if checkpoint is not None:
            self._load_checkpoint(checkpoint)

    @torch.no_grad()
    def _start_as_descriptor_matcher(self, similarity_scale: float = 50.0) -> None:
        """Initialise so that the untrained model is a dual-softmax nearest-neighbour matcher
        whose matchability already tells the points that have a partner in the other image.

        The last linear of every update MLP starts at zero (each layer is the identity, as in
        zero-init residual networks) and each assignment projection is a scaled identity, so
        the log assignment starts as `similarity_scale` x the descriptors' cosine similarity.
        Training then learns the context on top of a working matcher instead of first having
        to recover the descriptors from random updates. The first cross-attention writes the
        partner distance into the last state channel (`_start_partner_lookup`), which the
        matchability heads read and the similarity skips.
        """
        for layer in self.layers:
            for ffn in (layer.mixer.ffn, layer.cross.ffn):
                nn.init.zeros_(ffn[-1].weight)
                nn.init.zeros_(ffn[-1].bias)
        dim = self.conf["descriptor_dim"]
        partner = dim - 1
        gain = (similarity_scale * dim**0.5) ** 0.5  # undoes the 1/d**0.25 of each side
        for assignment in self.log_assignment:
            assignment.final_proj.weight.copy_(torch.eye(dim) * gain)
            assignment.final_proj.weight[partner, partner] = 0.0
            nn.init.zeros_(assignment.final_proj.bias)
            assignment.matchability.weight.zero_()
            assignment.matchability.weight[0, partner] = PARTNER_SLOPE
            assignment.matchability.bias.fill_(-PARTNER_SLOPE * PARTNER_OFFSET)
        self._start_partner_lookup(self.layers[0].cross, partner)

    @torch.no_grad()
    def _start_partner_lookup(
        self, cross: CrossAttention, partner: int, sharpness: float = 300.0, gain: float = 4.0
    ) -> None:
        """Start a cross-attention as a soft nearest-neighbour lookup that writes, into state
        channel `partner`, gain / sqrt(1 + (|x - m| / c)^2) with m what x attended to.

        Why: from the plain descriptor matcher, training never taught the states whether a
        point has a partner (the trained matchability ranked matchable points at AUC 0.555,
        `scripts/diagnose_checkpoint.py`), while this distance ranks them at 0.846. Every head
        attends by the same pooled descriptor (`descriptor_pooling`, `sharpness` x its dot
        product) and reads its own slice of the values, so the message is the attended
        descriptor. The MLP's hidden units are +-(x - m) over the other channels and a constant
        pair +-c; after its LayerNorm the +c unit reads c sqrt(d) / sqrt(|x - m|^2 + c^2).
        """
        dim, heads = self.conf["descriptor_dim"], self.conf["num_heads"]
        # The layout describes the states only when they are the descriptors themselves.
        layout = self.conf["descriptor_layout"] if self.conf["input_dim"] == dim else None
        pooling = descriptor_pooling(dim, dim // heads, layout)
        cross.to_qk.weight.copy_(torch.cat([pooling.T] * heads) * (sharpness / cross.scale) ** 0.5)
        for linear in (cross.to_v, cross.to_out):
            linear.weight.copy_(torch.eye(dim))
        for linear in (cross.to_qk, cross.to_v, cross.to_out):
            nn.init.zeros_(linear.bias)
        first, last, c = cross.ffn[0], cross.ffn[-1], 0.5
        others = torch.tensor([k for k in range(dim) if k != partner])
        plus, minus = torch.arange(dim - 1), torch.arange(dim - 1, 2 * dim - 2)  # hidden units
        first.weight.zero_()
        first.bias.zero_()
        first.weight[plus, others], first.weight[plus, dim + others] = 1.0, -1.0
        first.weight[minus, others], first.weight[minus, dim + others] = -1.0, 1.0
        first.bias[-2:] = torch.tensor([c, -c])
        last.weight[partner, -2] = gain / dim**0.5

    @torch.no_grad()
    def start_from_lightglue(self, state: dict) -> None:
        """Start this MambaGlue from the weights of a LightGlue of the same size (`state` in
        this file's names: the released ones are `read_released_lightglue(name)["model"]`).

        Every module the two share is copied: input projection, positional encoding, self- and
        cross-attention, update MLPs, match assignment. The Mamba branch enters the mixer's
        update MLP through columns that start at zero, and each deep confidence head starts as
        the linear one (`Confidence.start_as_linear`), so at step 0 the model matches as that
        LightGlue does; what MambaGlue adds keeps its random start, for training to move.
        """
        if self.conf["mixer"] != "mamba_attention" or self.conf["confidence_head"] != "deep":
            raise ValueError("start_from_lightglue starts a MambaGlue (Mamba mixer, deep heads)")
        own, dim = self.state_dict(), self.conf["descriptor_dim"]
        expected = {k for k in own if ".mamba." not in k and not k.startswith("confidence.")}
        given = {k for k in state if not k.startswith("confidence.")}
        if given != expected:
            raise ValueError(
                f"Not a LightGlue of this model's size: {len(given - expected)} unexpected and "
                f"{len(expected - given)} missing parameters, e.g. {sorted(given ^ expected)[:3]}"
            )
        for key in given:
            target, value = own[key], state[key]
            if key.endswith(".mixer.ffn.0.weight"):  # reads [x | s]; here [x | s | Scan | f(x)]
                target.zero_()
                target[:, : 2 * dim] = value
            else:
                target.copy_(value)
        for i, head in enumerate(self.confidence):
            linear = f"confidence.{i}.net."
            head.start_as_linear(state[linear + "weight"], state[linear + "bias"])

    @classmethod
    def untrained(cls, features: str | None = None, **conf) -> MambaGlue:
        """An untrained model shaped for `features`, initialised as a descriptor matcher
        (`_start_as_descriptor_matcher`): what training starts from, and what tests use."""
        return cls(**{**FEATURES.get(features, {}), **conf, "weights": None})

    @property
    def preset_name(self) -> str:
        return "mambaglue" if self.conf["mixer"] == "mamba_attention" else "lightglue"

    def confidence_threshold(self, layer_index: int) -> float:
        """lambda_n: strict in early layers, relaxing with depth (LightGlue's schedule)."""
        return min(max(0.8 + 0.1 * math.exp(-4.0 * layer_index / self.conf["n_layers"]), 0), 1)

    # -- weights --------------------------------------------------------------------------
    @staticmethod
    def _read_weights(weights: str | Path) -> dict:
        if isinstance(weights, str) and weights.startswith(RELEASED_PREFIX):
            return read_released_lightglue(weights[len(RELEASED_PREFIX) :])
        path = Path(weights)
        if not path.suffix:
            path = WEIGHTS_DIR / f"{weights}.pth"
        if not path.exists():
            raise MissingInputError(
                f"No weights at {path}. Shipped weights live in {WEIGHTS_DIR}; train new ones with "
                "`python -m mambaglue_loc.train`, or pass weights=None for an untrained model."
            )
        checkpoint = load_torch_file(path, "weights")
        checkpoint["path"] = path
        return checkpoint

    def load_weights(self, weights: str | Path) -> None:
        """Load a weights file (a shipped name or a path) that fits this model's conf."""
        self._load_checkpoint(self._read_weights(weights))

    def _load_checkpoint(self, checkpoint: dict) -> None:
        path = checkpoint["path"]
        saved_conf = checkpoint.get("conf", {})
        differ = {
            k: (saved_conf[k], self.conf[k])
            for k in ARCHITECTURE_KEYS
            if k in saved_conf and saved_conf[k] != self.conf[k]
        }
        if differ:
            details = ", ".join(f"{k}: file {a!r} vs model {b!r}" for k, (a, b) in differ.items())
            raise ValueError(f"Weights {path} do not fit the conf ({details})")
        state = checkpoint.get("model", checkpoint)
        try:
            self.load_state_dict(state)
        except RuntimeError as error:
            raise ValueError(f"Weights {path} do not fit the model: {error}") from None
        source = checkpoint.get("source", "trained here")
        logger.info("Loaded %s weights from %s (%s)", self.preset_name, path, source)

    # -- inputs ---------------------------------------------------------------------------
    def _prepare(self, image: dict, which: str) -> dict:
        """Validate one image's inputs and normalise positions; returns tensors B x M x ..."""
        kpts, desc = image["keypoints"], image["descriptors"]
        if kpts.ndim != 3 or kpts.shape[-1] != 2:
            raise ValueError(f"{which} keypoints must be B x M x 2, got {tuple(kpts.shape)}")
        if desc.ndim != 3 or desc.shape[:2] != kpts.shape[:2]:
            raise ValueError(
                f"{which}: {tuple(desc.shape)} descriptors for {tuple(kpts.shape)} keypoints "
                "(expected B x M x D with the keypoints' B and M)"
            )
        if desc.shape[-1] != self.conf["input_dim"]:
            raise ValueError(
                f"{which} descriptors have dimension {desc.shape[-1]}, the model expects "
                f"input_dim={self.conf['input_dim']}"
            )
        if not (torch.isfinite(kpts).all() and torch.isfinite(desc).all()):
            raise ValueError(f"{which} keypoints or descriptors contain NaN or inf")
        b, m = kpts.shape[:2]
        size = image.get("image_size")
        if size is None:
            size = kpts.amax(1) + 1 if m else kpts.new_ones(b, 2)
        size = torch.as_tensor(size, device=kpts.device).reshape(b, 2).float()
        mask = image.get("mask")
        mask = torch.ones(b, m, dtype=torch.bool, device=kpts.device) if mask is None else mask
        position = normalize_keypoints(kpts.float(), size)
        geometry = [position]
        if self.conf["add_scale_ori"]:
            for key in ("scales", "oris"):
                if key not in image:
                    raise ValueError(f"{which}: the model uses add_scale_ori and needs '{key}'")
            scales = image["scales"].float().clamp(min=1e-3) / (size.max(-1).values[:, None] / 2)
            oris = torch.deg2rad(image["oris"].float())
            geometry += [s[..., None] for s in (scales.log(), oris.cos(), oris.sin())]
        geometry = torch.cat(geometry, -1)
        order = token_order(position, desc, mask, self.tie_break.to(desc.device))

        def gather(t):  # the tokens in scan order
            return t.gather(1, order.view(b, m, *[1] * (t.ndim - 2)).expand_as(t))

        return {
            "desc": gather(desc),
            "geometry": gather(geometry),
            "mask": gather(mask),
            "order": order,
        }

    # -- the network ----------------------------------------------------------------------
    def forward(self, data: dict) -> dict:
        for key in self.required_data_keys:
            if key not in data:
                raise ValueError(f"MambaGlue input misses '{key}'")
        im0, im1 = self._prepare(data["image0"], "image0"), self._prepare(data["image1"], "image1")
        b, m, n = im0["desc"].shape[0], im0["desc"].shape[1], im1["desc"].shape[1]
        if m == 0 or n == 0:
            return self._empty_output(b, m, n, im0["desc"].device)
        if self.training:
            return self._forward_train(im0, im1)
        return self._forward_inference(im0, im1)

    def _embed(self, im0: dict, im1: dict):
        """States, positional encodings, and masks (None when neither image has padding)."""
        padded = not (bool(im0["mask"].all()) and bool(im1["mask"].all()))
        return [
            (
                self.input_proj(im["desc"]),
                self.posenc(im["geometry"]),
                im["mask"] if padded else None,
            )
            for im in (im0, im1)
        ]

    def _forward_train(self, im0: dict, im1: dict) -> dict:
        """Full depth, no pruning: the log assignment and confidence logits of every layer,
        rows and columns in the input order (for deep supervision)."""
        (x0, enc0, mask0), (x1, enc1, mask1) = self._embed(im0, im1)
        inv0, inv1 = im0["order"].argsort(1), im1["order"].argsort(1)
        log_assignments, confidences0, confidences1 = [], [], []
        for i, layer in enumerate(self.layers):
            x0, x1 = layer(x0, x1, enc0, enc1, mask0, mask1)
            scores = self.log_assignment[i](x0, x1, mask0, mask1)
            log_assignments.append(unsort_assignment(scores, inv0, inv1))
            if i < len(self.layers) - 1:
                confidences0.append(self.confidence[i].logits(x0).gather(1, inv0))
                confidences1.append(self.confidence[i].logits(x1).gather(1, inv1))
        return {
            "log_assignments": log_assignments,
            "confidence_logits0": confidences0,
            "confidence_logits1": confidences1,
        }

    def _forward_inference(self, im0: dict, im1: dict) -> dict:
        b, size0, size1 = im0["desc"].shape[0], im0["desc"].shape[1], im1["desc"].shape[1]
        if b == 1:  # drop padding: a single pair needs no masks, and can be pruned
            im0, im1 = (self._drop_padding(im) for im in (im0, im1))
        (x0, enc0, mask0), (x1, enc1, mask1) = self._embed(im0, im1)
        x0, x1 = self.layers[0].mixer(x0, x1, enc0, enc1, mask0, mask1)
        return self._decode(
            {"states": x0, "encoding": enc0, "mask": mask0, "order": im0["order"], "size": size0},
            {"states": x1, "encoding": enc1, "mask": mask1, "order": im1["order"], "size": size1},
        )

    # -- inference on many pairs: what depends on one image alone is computed once ---------
    def encode(self, image: dict, which: str = "image") -> dict:
        """What inference computes from one image alone (a batch of one): its tokens in scan
        order, their positional encoding and their states after the first layer's mixer.

        Why: in hloc's flows an image takes part in many pairs (a query in all of its
        retrieval pairs), and none of this depends on the other image; `match_encoded` takes
        it from there. Inputs as one image of `forward`.
        """
        im = self._prepare(image, which)
        if im["desc"].shape[0] != 1:
            raise ValueError(
                f"{which}: encode takes one image (batch of 1), got a batch of "
                f"{im['desc'].shape[0]}"
            )
        size = im["desc"].shape[1]
        im = self._drop_padding(im)
        x, encoding = self.input_proj(im["desc"]), self.posenc(im["geometry"])
        if x.shape[1]:
            x = self.layers[0].mixer.single(x, encoding)
        return {"states": x, "encoding": encoding, "mask": None, "order": im["order"], "size": size}

    def match_encoded(self, encoded0: dict, encoded1: dict) -> dict:
        """`forward`'s inference output for the pair of two `encode` results. The same as
        `forward` on the pair up to float rounding: there the first mixer runs the pair's two
        images as one batch, here each alone (tests/test_model.py checks the matches)."""
        if self.training:
            raise RuntimeError("match_encoded is for inference: call .eval() first")
        m, n = encoded0["states"].shape[1], encoded1["states"].shape[1]
        if m == 0 or n == 0:
            size0, size1 = encoded0["size"], encoded1["size"]
            return self._empty_output(1, size0, size1, encoded0["states"].device)
        return self._decode(encoded0, encoded1)

    @staticmethod
    def _drop_padding(im: dict) -> dict:
        """A batch of one without its padded keypoints (the order keeps them, last)."""
        return {k: v[:, im["mask"][0]] if k != "order" else v for k, v in im.items()}

    def _decode(self, im0: dict, im1: dict) -> dict:
        """From the states after the first layer's mixer: the layers (with the exit test and
        pruning), the assignment, and the matches in the caller's keypoint indices."""
        conf = self.conf
        x0, enc0, mask0, x1, enc1, mask1 = (
            im[k] for im in (im0, im1) for k in ("states", "encoding", "mask")
        )
        b, m, n = x0.shape[0], x0.shape[1], x1.shape[1]
        ind0 = torch.arange(m, device=x0.device)[None].expand(b, -1)
        ind1 = torch.arange(n, device=x0.device)[None].expand(b, -1)
        prune0, prune1 = torch.ones_like(ind0), torch.ones_like(ind1)
        early_stop = conf["depth_confidence"] > 0
        prune = conf["width_confidence"] > 0 and b == 1
        for i, layer in enumerate(self.layers):
            if i > 0:  # the first layer's mixer ran already, per pair or per image
                x0, x1 = layer.mixer(x0, x1, enc0, enc1, mask0, mask1)
            x0, x1 = layer.cross(x0, x1, mask0, mask1)
            if i == len(self.layers) - 1 or not (early_stop or prune):
                continue
            c0, c1 = self.confidence[i](x0), self.confidence[i](x1)
            if early_stop and self._should_stop(c0, c1, mask0, mask1, i):
                break
            if prune:
                keep0 = self._keep_mask(c0, self.log_assignment[i].get_matchability(x0), i)[0]
                keep1 = self._keep_mask(c1, self.log_assignment[i].get_matchability(x1), i)[0]
                if not (keep0.any() and keep1.any()):
                    break  # nothing matchable left on one side: assign now
                ind0, ind1 = ind0[:, keep0], ind1[:, keep1]
                x0, x1, enc0, enc1 = (
                    x0[:, keep0],
                    x1[:, keep1],
                    enc0[..., keep0, :],
                    enc1[..., keep1, :],
                )
                prune0[:, ind0[0]] += 1
                prune1[:, ind1[0]] += 1
        m0, m1, mscores0, mscores1 = self.log_assignment[i].match(
            x0, x1, conf["filter_threshold"], mask0, mask1
        )
        if mask0 is not None:
            m0, mscores0 = m0.masked_fill(~mask0, -1), mscores0.masked_fill(~mask0, 0)
            m1, mscores1 = m1.masked_fill(~mask1, -1), mscores1.masked_fill(~mask1, 0)
        # Back from pruned, sorted tokens to the caller's keypoint indices.
        order0, order1 = im0["order"][:, :m], im1["order"][:, :n]  # padding was last
        size0, size1 = im0["size"], im1["size"]
        out0 = self._scatter_back(m0, mscores0, ind0, ind1, order0, order1, prune0, size0)
        out1 = self._scatter_back(m1, mscores1, ind1, ind0, order1, order0, prune1, size1)
        return self._output(*out0, *out1, stop=i + 1)

    def _should_stop(self, c0, c1, mask0, mask1, layer_index: int) -> bool:
        """Exit test: every pair has more than alpha of its points confident (c >= lambda_n,
        LightGlue's test)."""
        threshold = self.confidence_thresholds[layer_index]
        confident = torch.cat([c0 >= threshold, c1 >= threshold], 1).float()
        if mask0 is None:
            ratio = confident.mean(1)
        else:
            valid = torch.cat([mask0, mask1], 1).float()
            ratio = (confident * valid).sum(1) / valid.sum(1).clamp(min=1)
        return bool((ratio > self.conf["depth_confidence"]).all())

    def _keep_mask(self, confidence, matchability, layer_index: int) -> torch.Tensor:
        """Prune points that are confidently unmatchable; uncertain points always stay."""
        keep = matchability > (1 - self.conf["width_confidence"])
        return keep | (confidence <= self.confidence_thresholds[layer_index])

    @staticmethod
    def _scatter_back(matches, scores, ind_self, ind_other, order_self, order_other, prune, size):
        """Map matches of surviving, sorted tokens to indices of the input keypoints."""
        b = matches.shape[0]
        # token index (in sorted order) of the match in the other image
        other_sorted = torch.where(matches >= 0, ind_other.gather(1, matches.clamp(min=0)), -1)
        other_input = torch.where(
            other_sorted >= 0, order_other.gather(1, other_sorted.clamp(min=0)), -1
        )
        rows = order_self.gather(1, ind_self)  # input index of each surviving token
        full_matches = matches.new_full((b, size), -1).scatter(1, rows, other_input)
        full_scores = scores.new_zeros((b, size)).scatter(1, rows, scores)
        full_prune = prune.new_zeros((b, size)).scatter(1, order_self, prune)
        return full_matches, full_scores, full_prune

    def _output(self, m0, s0, p0, m1, s1, p1, stop: int) -> dict:
        valid = m0 > -1
        idx = torch.arange(m0.shape[1], device=m0.device)
        matches = [torch.stack([idx[v], mm[v]], -1) for mm, v in zip(m0, valid, strict=True)]
        scores = [ss[v] for ss, v in zip(s0, valid, strict=True)]
        return {
            "matches0": m0,
            "matches1": m1,
            "matching_scores0": s0,
            "matching_scores1": s1,
            "matches": matches,
            "scores": scores,
            "stop": stop,
            "prune0": p0,
            "prune1": p1,
        }

    def _empty_output(self, b: int, m: int, n: int, device) -> dict:
        if self.training:
            raise ValueError("Training pairs need keypoints in both images")
        long = {"dtype": torch.long, "device": device}
        m0, m1 = torch.full((b, m), -1, **long), torch.full((b, n), -1, **long)
        s0, s1 = torch.zeros(b, m, device=device), torch.zeros(b, n, device=device)
        return self._output(m0, s0, torch.zeros_like(m0), m1, s1, torch.zeros_like(m1), stop=0)


def unsort_assignment(scores: torch.Tensor, inv0: torch.Tensor, inv1: torch.Tensor):
    """Reorder a B x (M+1) x (N+1) assignment from token order back to input order."""
    b, m1, n1 = scores.shape
    rows = torch.cat([inv0, inv0.new_full((b, 1), m1 - 1)], 1)
    cols = torch.cat([inv1, inv1.new_full((b, 1), n1 - 1)], 1)
    scores = scores.gather(1, rows[:, :, None].expand(-1, -1, n1))
    return scores.gather(2, cols[:, None, :].expand(-1, m1, -1))


def read_released_lightglue(name: str) -> dict:
    """LightGlue's released weights `name` (a key of RELEASED) as a checkpoint of this code:
    the same modules under this file's names, their architecture in `conf`."""
    from ..released import SOURCE, weights_path

    if name not in RELEASED:
        raise ValueError(f"Unknown released LightGlue weights {name!r}; known: {sorted(RELEASED)}")
    path = weights_path(name)
    state = load_torch_file(path, "released weights")
    conf = {**FEATURES[RELEASED[name]], "mixer": "attention", "confidence_head": "linear"}
    return {"model": released_lightglue_state(state), "conf": conf, "path": path, "source": SOURCE}


def released_lightglue_state(state: dict) -> dict:
    """cvg/LightGlue's parameter names -> this file's. Both of its layouts occur in the files
    (`self_attn.{i}` and `transformers.{i}.self_attn`); `log_assignment.{i}.r` is unused there."""
    renames = [
        (r"^(self_attn|cross_attn)\.(\d+)\.", r"transformers.\2.\1."),  # the older layout
        (r"^transformers\.(\d+)\.self_attn\.ffn\.", r"layers.\1.mixer.ffn."),
        (r"^transformers\.(\d+)\.self_attn\.", r"layers.\1.mixer.attention."),
        (r"^transformers\.(\d+)\.cross_attn\.", r"layers.\1.cross."),
        (r"^token_confidence\.(\d+)\.token\.0\.", r"confidence.\1.net."),
    ]
    out = {}
    for key, value in state.items():
        if re.fullmatch(r"log_assignment\.\d+\.r", key):
            continue
        key = re.sub(*renames[0], key)
        for pattern, replacement in renames[1:]:
            key, count = re.subn(pattern, replacement, key)
            if count:
                break
        out[key] = value
    return out


class LightGlue(MambaGlue):
    """The LightGlue architecture as a preset of the same code (attention mixer, linear head)."""

    default_conf = {
        **MambaGlue.default_conf,
        "name": "lightglue",
        "mixer": "attention",
        "confidence_head": "linear",
    }


PRESETS = {"mambaglue": MambaGlue, "lightglue": LightGlue}  # one code path, two presets
