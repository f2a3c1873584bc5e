"""Network layers: split-input linear, MLP, CNN encoder/decoder, block-diagonal normalised GRU.

Speed notes (CPU): a layer that reads several inputs keeps one weight per input
(`SplitLinear`) instead of concatenating the inputs, so a recurrent loop can project the inputs
known in advance (embeddings, actions) for all steps at once and add only the recurrent parts
per step. LayerNorm runs in fp32 (inputs upcast), so under bf16 autocast only matmuls and convs
change precision.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from s2hwm.nets import deconv16, deconv_amx, fused, patch_grad
from s2hwm.nets.fused import layer_norm_act, onehot_weight_grad


def activation(name: str):
    """silu (DreamerV3) | elu (DreamerV2)."""
    return {"silu": F.silu, "elu": F.elu}[name]


def _init_(weight: Tensor, fan_in: int, fan_out: int, scale: float = 1.0) -> None:
    # Truncated normal, variance scale / fan_avg (DreamerV3 'trunc_normal' fan_avg init).
    std = math.sqrt(scale / ((fan_in + fan_out) / 2)) / 0.87962566103423978
    nn.init.trunc_normal_(weight, 0.0, std, -2 * std, 2 * std)


class SplitLinear(nn.Module):
    """y = sum_i W_i x_i + b: a linear layer on [x_1, ..., x_n] without concatenating.

    Initialised as one linear layer over the concatenation (fan_in = sum of input sizes).
    Parts of size 0 are allowed (and ignored), so optional inputs keep one code path.
    """

    def __init__(self, in_sizes: Sequence[int], out: int, bias: bool = True, zero: bool = False):
        super().__init__()
        self.in_sizes = list(in_sizes)
        self.out = out
        fan_in = max(1, sum(self.in_sizes))
        self.weights = nn.ParameterList()
        for size in self.in_sizes:
            w = nn.Parameter(torch.empty(out, size))
            if zero:
                nn.init.zeros_(w)
            elif size:
                _init_(w, fan_in, out)
            self.weights.append(w)
        self.bias = nn.Parameter(torch.zeros(out)) if bias else None

    def part(self, i: int, x: Tensor, bias: bool = False) -> Tensor:
        """W_i x_i (+ b). [..., in_i] -> [..., out]"""
        return F.linear(x, self.weights[i], self.bias if bias else None)

    def forward(self, *xs: Tensor) -> Tensor:
        """[..., in_1], ..., [..., in_n] -> [..., out]"""
        y = None
        for i, x in enumerate(xs):
            if self.in_sizes[i] == 0:
                continue
            y = self.part(i, x, bias=True) if y is None else self.accumulate(y, i, x)
        if y is None:
            raise ValueError("SplitLinear got no non-empty input")
        return y

    def prefix(self, x: Tensor, onehot: OneHotPrefix | None) -> Tensor:
        """forward(x) for one input x whose first columns are one-hot blocks (z), read by
        their indices (`onehot_prefix_linear`: gradients into x and every weight, as forward).
        onehot None, or several input parts: forward(x)."""
        if onehot is None or len(self.weights) != 1:
            return self(x)
        return onehot_prefix_linear(x, onehot, self.weights[0], self.bias)

    def accumulate(self, y: Tensor, i: int, x: Tensor) -> Tensor:
        """y + W_i x_i with the add fused into the GEMM (addmm) when shapes allow."""
        w = self.weights[i]
        if x.dim() == 2 and y.dim() == 2:
            return torch.addmm(y, x, w.t())
        return y + F.linear(x, w)


def onehot_linear(index: Tensor, weight: Tensor, z: Tensor | None = None) -> Tensor:
    """W z for z made of one-hot blocks, given by its flat indices: sum_s W[:, index_s].

    index: int64 [N, S] (positions of the ones in z [N, Z]); weight: [out, Z] -> [N, out].
    A gather-sum (embedding_bag) instead of a dense product with a mostly-zero z: ~10x less
    time in fp32 for z = 32 one-hots of 32. Without `z` no gradient reaches `weight`; with the
    dense z [N, Z] (a strided view is fine; it must be the one-hots at `index`, and it is not
    kept for the backward pass) the weight gets its exact gradient g^T z (no gradient reaches
    z or index: for inputs that are data, e.g. imagined states).
    """
    if z is not None and weight.requires_grad and torch.is_grad_enabled():
        return _OneHotLinear.apply(index, z, weight)
    return F.embedding_bag(index, fused.weight_table(weight), mode="sum")


class Rows(NamedTuple):
    """An input made of rows of a small table: x = table[index], [..., R].

    index: int64 [...] into table [K, R] (e.g. every imagined state's goal, one of the
    codebook's K goals). `MLP.forward_sparse` reads it as (table W^T)[index]: K rows through the
    weight instead of one per state, the same values, and the weight gradient through the
    table (index_add of the output gradient, then one [K, R] product).
    """

    index: Tensor
    table: Tensor

    @property
    def shape(self) -> tuple[int, ...]:
        return (*self.index.shape, self.table.shape[-1])

    def detach(self) -> Rows:
        return Rows(self.index, self.table.detach())

    def dense(self) -> Tensor:
        """table[index] [..., R]"""
        return self.table[self.index]


def table_rows(proj: Tensor, index: Tensor) -> Tensor:
    """proj[index] ([K, U] rows by int64 index [...] -> [..., U]); its gradient into proj is
    a row-wise scatter-add (`fused.onehot_weight_grad` on CPU: ATen's serial index_put with
    accumulation is ~10x slower for 15360 rows)."""
    if proj.requires_grad and torch.is_grad_enabled():
        return _TableRows.apply(proj, index)
    return proj[index]


class _TableRows(torch.autograd.Function):
    @staticmethod
    def forward(ctx, proj: Tensor, index: Tensor) -> Tensor:
        ctx.save_for_backward(index)
        ctx.rows, ctx.pdtype = proj.shape[0], proj.dtype
        return proj[index]

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: Tensor):
        (index,) = ctx.saved_tensors
        flat_g = grad.reshape(-1, grad.shape[-1])
        flat_i = index.reshape(-1, 1)
        out = onehot_weight_grad(flat_i, flat_g, ctx.rows)
        if out is None:
            out = flat_g.new_zeros(ctx.rows, flat_g.shape[-1]).index_add_(0, flat_i[:, 0], flat_g)
        return out.to(ctx.pdtype), None


class _OneHotLinear(torch.autograd.Function):
    """Forward: the gather-sum of `onehot_linear`; backward: dW = g^T z, as row additions at
    the one-hot positions on CPU (`fused.onehot_weight_grad`), else one GEMM with the dense z
    made again from the indices. z itself is not kept (it may be a view of a buffer that is
    written later, e.g. imagination's features)."""

    @staticmethod
    def forward(ctx, index: Tensor, z: Tensor, weight: Tensor) -> Tensor:
        ctx.save_for_backward(index)
        ctx.Z, ctx.zdtype, ctx.wdtype = z.shape[-1], z.dtype, weight.dtype
        return F.embedding_bag(index, fused.weight_table(weight), mode="sum")

    @staticmethod
    def backward(ctx, grad: Tensor):
        (index,) = ctx.saved_tensors
        grad_t = onehot_weight_grad(index, grad, ctx.Z)  # [Z, out] or None
        if grad_t is not None:
            return None, None, grad_t.t().to(ctx.wdtype)
        z = _dense_onehot(index, ctx.Z, ctx.zdtype)
        return None, None, (grad.t().to(ctx.zdtype) @ z).to(ctx.wdtype)


def _dense_onehot(index: Tensor, Z: int, dtype: torch.dtype) -> Tensor:
    """The one-hot blocks z [N, Z] with ones at index [N, S] (the dense fallbacks' input)."""
    z = torch.zeros(index.shape[0], Z, dtype=dtype, device=index.device)
    return z.scatter_(1, index, 1.0)


class Norm(nn.Module):
    """LayerNorm over the last axis (identity when norm='none').

    The statistics are always accumulated in fp32 by the kernel. The output keeps the input
    dtype, so under bf16 autocast hidden activations stay bf16 between matmuls (as in
    DreamerV3's bf16 compute dtype) instead of paying a cast to fp32 and back at every layer;
    `fp32=True` upcasts first (used for the GRU gates, which update the fp32 recurrent state).
    """

    def __init__(self, size: int, kind: str = "layer", eps: float = 1e-3, fp32: bool = False):
        super().__init__()
        self.kind = kind
        self.eps = eps  # DreamerV3 uses 1e-3
        self.fp32 = fp32
        if kind == "layer":
            self.weight = nn.Parameter(torch.ones(size))
            self.bias = nn.Parameter(torch.zeros(size))

    def forward(self, x: Tensor) -> Tensor:
        if self.fp32:
            x = x.float()
        if self.kind == "none":
            return x
        return F.layer_norm(x, (x.shape[-1],), self.weight, self.bias, self.eps)

    def act(self, x: Tensor, act: str) -> Tensor:
        """activation(act)(self(x)), same maths. [..., C] -> [..., C]

        bf16 LayerNorm + SiLU of at least `FUSE_MIN_ROWS` rows run as one fused kernel on CPU
        (`nets.fused.layer_norm_act`: one pass forward, one backward, instead of four). Fewer
        rows (the posterior loop's B = 16) stay on ATen, whose per-call overhead is lower, and
        so does fp32 by default: fp32 results stay bitwise those of ATen (bench/README.md,
        Session 6).
        Inside a `fused_fp32_norms()` region fp32 rows take the fused kernel too.
        """
        if (
            self.kind == "layer"
            and act == "silu"
            and not self.fp32
            and (x.dtype == torch.bfloat16 or (_FP32_REGIONS and x.dtype == torch.float32))
            and x.numel() >= FUSE_MIN_ROWS * x.shape[-1]
        ):
            return layer_norm_act(x.contiguous(), self.weight, self.bias, self.eps, True)
        return activation(act)(self(x))


# Rows from which `Norm.act` uses the fused kernel (bf16): measured per call, fwd + bwd, 256
# units, 2 threads (bench/README.md, Session 6): 16-256 rows (fp32) ATen 58-139 us vs fused
# 87-218 us; 1024 rows bf16 0.60 vs 0.35 ms; 15360 rows bf16 7.5 vs 3.7 ms.
FUSE_MIN_ROWS = 1024
_FP32_REGIONS = 0


@contextlib.contextmanager
def fused_fp32_norms():
    """A region in which fp32 LayerNorm + SiLU of >= FUSE_MIN_ROWS rows (Norm.act) run as the
    fused kernel too (forward 1024 rows x 256: 0.14-0.18 -> 0.07-0.11 ms; 15360 rows: 2.0-2.2
    -> 1.3 ms; bench/README.md, Session 9). Same maths, other float rounding than ATen's: the
    flat actor-critic's loss (its imagination included) opens it; the hierarchical agent
    (S2-HWM) does not (its KeyDoor learning test is one seed's draw, kept bit for bit)."""
    global _FP32_REGIONS
    _FP32_REGIONS += 1
    try:
        yield
    finally:
        _FP32_REGIONS -= 1


class MLP(nn.Module):
    """Hidden layers Linear -> Norm -> act; optional output layer (zero-init for twohot heads).

    forward(*xs): the first layer reads the inputs xs as separate parts (see SplitLinear).
    """

    def __init__(
        self,
        in_sizes: Sequence[int],
        units: int,
        layers: int,
        out: int | None = None,
        act: str = "silu",
        norm: str = "layer",
        zero_out: bool = False,
    ):
        super().__init__()
        self.act, self.act_name = activation(act), act
        use_bias = norm == "none"
        self.first = SplitLinear(in_sizes, units, bias=use_bias)
        self.hidden = nn.ModuleList(
            [SplitLinear([units], units, bias=use_bias) for _ in range(layers - 1)]
        )
        self.norms = nn.ModuleList([Norm(units, norm) for _ in range(layers)])
        self.out = SplitLinear([units], out, zero=zero_out) if out else None
        self.out_size = out or units

    def forward(self, *xs: Tensor) -> Tensor:
        return self._rest(self.first(*xs))

    def _rest(self, pre: Tensor) -> Tensor:
        x = self.norms[0].act(pre, self.act_name)
        for layer, norm in zip(self.hidden, self.norms[1:]):
            x = norm.act(layer(x), self.act_name)
        return self.out(x) if self.out is not None else x

    def forward_prefix(self, x: Tensor, onehot: OneHotPrefix | None) -> Tensor:
        """forward(x) with the first layer reading x's one-hot prefix (SplitLinear.prefix)."""
        return self._rest(self.first.prefix(x, onehot))

    @torch.no_grad()
    def forward_onehot(self, index: Tensor, *rest: Tensor) -> Tensor:
        """forward([z, *rest]) without autograd, for a first input whose leading Z entries z
        are one-hot blocks given by flat indices (see onehot_linear).

        index: int64 [..., S]; rest: [..., R_1], ... (the remaining columns of the first
        layer's single input, in order, so no concatenation is needed) -> [..., out]
        """
        return self.forward_sparse(index, None, *rest)

    def forward_sparse(self, index: Tensor, z: Tensor | None, *rest: Tensor) -> Tensor:
        """forward(...) on the inputs [z, *rest] laid end to end over the first layer's input
        parts, z read through its one-hot indices. With the dense z given (any strided view),
        gradients reach every weight, but no input (the inputs are data).

        index: int64 [..., S]; z: [..., Z] or None; rest: [..., R_i] tensors or `Rows`, each
        inside one input part of the first layer -> [..., out]
        """
        weights = list(self.first.weights)
        return self._rest(sparse_linear(index, z, rest, weights, self.first.bias))


def sparse_linear(
    index: Tensor,
    z: Tensor | None,
    rest: Sequence[Tensor | Rows],
    weights: Sequence[Tensor],
    bias: Tensor | None = None,
) -> Tensor:
    """sum_i W_i x_i (+ b) for the inputs [z, *rest] laid end to end over the weight parts W_i
    [out, in_i] (a SplitLinear's, or one nn.Linear's [weight]), z read through its one-hot
    indices (`onehot_linear`; with the dense z given, its weight gets the exact gradient).

    index: int64 [..., S]; z: [..., Z] or None; rest: [..., R_i] tensors or `Rows`, each
    inside one part -> [..., out]
    """
    sizes = [w.shape[1] for w in weights]
    Z = sum(sizes) - sum(r.shape[-1] for r in rest)
    if not 0 < Z <= sizes[0]:
        raise ValueError(f"one-hot part of size {Z} does not fit input sizes {sizes}")
    lead = rest[0].shape[:-1] if rest else index.shape[:-1]
    out_size = weights[0].shape[0]
    parts = _rest_weights(rest, sizes, Z, weights)
    flat_index = index.reshape(-1, index.shape[-1])
    # one weight over [z, rest] with one dense input: the first layers of the MLP heads
    single = (
        len(weights) == 1
        and len(rest) == 1
        and isinstance(rest[0], Tensor)
        and rest[0].shape[-1] == sizes[0] - Z
    )
    if bf16_autocast(index) and not any(isinstance(r, Rows) for r in rest):
        # bf16 autocast: gather-sum + bias + the rest's products in one fp32 pass, one rounding
        # to bf16 (what the dense layer gives under autocast; fp32 + bf16 adds are slow on CPU)
        if single:
            out = fused.onehot_rest_linear_bf16(
                flat_index, weights[0], bias, rest[0].reshape(-1, sizes[0] - Z), Z
            )
            if out is not None:
                return out.view(*lead, out_size)
        lin = None
        for r, w in zip(rest, parts):
            if w is not None:
                lin = F.linear(r, w) if lin is None else lin + F.linear(r, w)
        flat_lin = lin.reshape(-1, out_size) if lin is not None else None
        out = fused.onehot_linear_bf16(flat_index, weights[0][:, :Z], bias, flat_lin)
        if out is not None:
            return out.view(*lead, out_size)
    # (without autocast only: under autocast without the kernels above, e.g. bf16 on CUDA, the
    # general path below, whose ops autocast types; the node's backward would mix bf16 and fp32
    # operands)
    if (
        ONEHOT_REST_NODE
        and single
        and not torch.is_autocast_enabled(index.device.type)
        and (z is not None or not torch.is_grad_enabled())
    ):
        r = rest[0].reshape(-1, sizes[0] - Z)
        if z is not None and torch.is_grad_enabled():
            out = _OneHotRestLinear.apply(flat_index, weights[0], bias, r, Z)
        else:
            out = _onehot_rest_forward(flat_index, weights[0], bias, r, Z)
        return out.view(*lead, out_size)
    flat_z = z.reshape(-1, Z) if z is not None else None
    pre = onehot_linear(flat_index, weights[0][:, :Z], flat_z)
    pre = pre.view(*lead, out_size)
    if bias is not None:
        pre = pre + bias
    for r, w in zip(rest, parts):
        if w is None:
            continue
        if isinstance(r, Rows):
            pre = pre + table_rows(F.linear(r.table, w), r.index)
        else:
            pre = pre + F.linear(r, w)
    return pre


# fp32 one-hot first layers over [z, rest] with one weight as one autograd node (below);
# False runs the general path (the same values; for benchmarks and tests).
ONEHOT_REST_NODE = True


def _onehot_rest_forward(index: Tensor, weight: Tensor, bias, rest: Tensor, Z: int):
    """(W_z z + b) + W_r rest for one weight W = [W_z, W_r] over [z, rest], z by its one-hot
    indices: the ops and the order of `sparse_linear`'s general path (the same values), with
    the two adds in place. index [N, S], rest [N, R] -> [N, O]"""
    w = weight.detach()
    out = F.embedding_bag(index, fused.weight_table(w[:, :Z]), mode="sum")
    if bias is not None:
        out.add_(bias.detach())
    return out.add_(torch.mm(rest.detach(), w[:, Z:].t()))


class _OneHotRestLinear(torch.autograd.Function):
    """`_onehot_rest_forward` as one autograd node. Its gradients are those autograd gives the
    general path, computed by the same calls (the z part's by the one-hot row additions, the
    rest's by the product `mm`'s backward makes), written into one [O, Z + R] weight gradient
    instead of two zero-padded slice gradients and their sum. x: rest [N, R], or the whole
    input [N, Z + R] whose first Z columns are the one-hots at index (`onehot_prefix_linear`:
    then the input gradient is the dense layer's, g W, into all of x)."""

    @staticmethod
    def forward(ctx, index: Tensor, weight: Tensor, bias, x: Tensor, Z: int):
        full = x.shape[1] == weight.shape[1]
        rest = x[:, Z:] if full else x
        ctx.save_for_backward(index, weight, rest)
        ctx.Z, ctx.has_bias, ctx.full = Z, bias is not None, full
        return _onehot_rest_forward(index, weight, bias, rest, Z)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g: Tensor):
        index, weight, rest = ctx.saved_tensors
        Z = ctx.Z
        g = g.contiguous()
        d_w = d_b = d_x = None
        if ctx.needs_input_grad[1]:
            d_w = torch.empty_like(weight)
            if onehot_weight_grad(index, g, Z, d_w[:, :Z]) is None:  # written transposed
                d_w[:, :Z] = g.t().mm(_dense_onehot(index, Z, g.dtype))
            d_w[:, Z:] = rest.t().mm(g).t()  # mm's backward for its second input
        if ctx.has_bias and ctx.needs_input_grad[2]:
            d_b = g.sum(0)
        if ctx.needs_input_grad[3]:
            w = weight.detach()
            d_x = g.mm(w if ctx.full else w[:, Z:])
        return None, d_w, d_b, d_x, None


class OneHotPrefix(NamedTuple):
    """The first `size` columns of a layer's input are one-hot blocks with their ones at the
    flat positions `index` [..., S] (e.g. the sampled z_t at the front of f = [z, h, m])."""

    index: Tensor
    size: int


def onehot_prefix_applies(x: Tensor) -> bool:
    """Whether `onehot_prefix_linear` reads the one-hot prefix of x (fp32 on CPU, no autocast)
    rather than running the dense layer."""
    dev = x.device.type
    return dev == "cpu" and x.dtype == torch.float32 and not torch.is_autocast_enabled(dev)


def onehot_prefix_linear(
    x: Tensor, onehot: OneHotPrefix, weight: Tensor, bias: Tensor | None = None
) -> Tensor:
    """F.linear(x, weight, bias) for x [..., Z + R] whose first Z columns are the one-hots
    at onehot.index, with gradients into x (all of it: g W, as the dense layer), weight and
    bias: the z part's product as a gather-sum and its weight gradient as row additions at
    the one-hot positions (32 of Z = 1024 columns are ones), the rest's as dense products.
    Same maths as the dense layer, float rounding aside. fp32 on CPU only: under bf16
    autocast the dense AMX product is as fast (paired 1.02 with a bf16 gather-sum node,
    bench/README.md, Session 9) and runs as is, as on other devices. -> [..., O]"""
    Z = onehot.size
    if x.shape[-1] != weight.shape[1] or not 0 < Z < x.shape[-1]:
        raise ValueError(
            f"onehot_prefix_linear: input of size {x.shape[-1]} with a one-hot prefix of "
            f"{Z} does not fit a weight of {tuple(weight.shape)}"
        )
    if not onehot_prefix_applies(x):
        return F.linear(x, weight, bias)
    index = onehot.index.reshape(-1, onehot.index.shape[-1])
    out = _OneHotRestLinear.apply(index, weight, bias, x.reshape(-1, x.shape[-1]), Z)
    return out.view(*x.shape[:-1], -1)


def _rest_weights(rest, sizes: list[int], Z: int, weights) -> list[Tensor | None]:
    """The weight columns each input of `rest` multiplies (None for an empty input)."""
    out: list[Tensor | None] = []
    part, col = 0, Z
    for r in rest:
        width = r.shape[-1]
        if width == 0:
            out.append(None)
            continue
        while col >= sizes[part]:
            col, part = col - sizes[part], part + 1
        if col + width > sizes[part]:
            raise ValueError(f"input of size {width} crosses the parts {sizes}")
        out.append(weights[part][:, col : col + width])
        col += width
    return out


def bf16_autocast(x: Tensor) -> bool:
    """Whether bf16 autocast is on for x's device (CPU only: the fused kernels' condition)."""
    dev = x.device.type
    return (
        dev == "cpu"
        and torch.is_autocast_enabled(dev)
        and torch.get_autocast_dtype(dev) == torch.bfloat16
    )


class ChannelNorm(nn.Module):
    """LayerNorm over the channels of [N, C, H, W] (per pixel), keeping the input dtype."""

    def __init__(self, channels: int, kind: str = "layer"):
        super().__init__()
        self.norm = Norm(channels, kind)

    def forward(self, x: Tensor) -> Tensor:
        if self.norm.kind == "none":
            return x
        n = self.norm
        y = F.layer_norm(x.permute(0, 2, 3, 1), (x.shape[1],), n.weight, n.bias, n.eps)
        return y.permute(0, 3, 1, 2)

    def norm_act(self, x: Tensor, act: str) -> Tensor:
        """act(self(x)); LayerNorm + SiLU of a channels-last map as one fused kernel on CPU
        (`nets.fused`, same maths)."""
        if self.norm.kind == "none" or act != "silu":
            return activation(act)(self(x))
        n = self.norm
        return layer_norm_act(x.permute(0, 2, 3, 1), n.weight, n.bias, n.eps, True).permute(
            0, 3, 1, 2
        )


def autocast_input(x: Tensor) -> Tensor:
    """Cast x once to the autocast dtype (if autocast is on), so that several layers reading
    the same input (heads on one feature tensor) do not each cast it."""
    dev = x.device.type
    if torch.is_autocast_enabled(dev):
        return x.to(torch.get_autocast_dtype(dev))
    return x


class ConvEncoder(nn.Module):
    """uint8 [N, C, 64, 64] -> [N, 8 * depth * 4 * 4]: four k4 s2 convs, depth x (1, 2, 4, 8).

    Pixels are scaled to [0, 1] and shifted by -0.5 (DreamerV3). Channels-last layout (faster
    oneDNN convs on CPU, and the per-pixel LayerNorm reads contiguous channels).
    """

    def __init__(self, channels: int, depth: int, act: str = "silu", norm: str = "layer"):
        super().__init__()
        self.act, self.act_name = activation(act), act
        chans = [channels] + [depth * m for m in (1, 2, 4, 8)]
        self.convs = nn.ModuleList(
            [nn.Conv2d(chans[i], chans[i + 1], 4, 2, 1, bias=norm == "none") for i in range(4)]
        )
        self.norms = nn.ModuleList([ChannelNorm(c, norm) for c in chans[1:]])
        for conv in self.convs:
            _init_(conv.weight, conv.in_channels * 16, conv.out_channels * 16)
        self.out_size = chans[-1] * 4 * 4

    def forward(self, obs: Tensor) -> Tensor:
        """uint8 [N, C, 64, 64] -> [N, E]"""
        return self.encode_pixels(pixels(obs))

    def encode_pixels(self, x: Tensor | SpaceToDepth) -> Tensor:
        """Preprocessed pixels (`pixels(obs)`) [N, C, 64, 64] -> [N, E]; or their
        `space_to_depth` blocks [N, 4C, 33, 33] (the first conv then runs as the k2 s1 conv
        on them with its weights rearranged: the same sums, in another order)."""
        s2d = isinstance(x, SpaceToDepth)
        if s2d:
            x = x.blocks
            if x.shape[1:] != (4 * self.convs[0].in_channels, 33, 33):
                raise ValueError(
                    f"ConvEncoder expects [N, 4C, 33, 33] blocks, got {tuple(x.shape)}"
                )
        elif x.shape[-2:] != (64, 64):
            raise ValueError(f"ConvEncoder expects 64x64 images, got {tuple(x.shape)}")
        for i, (conv, norm) in enumerate(zip(self.convs, self.norms)):
            if i == 0 and s2d:
                y = F.conv2d(x, space_to_depth_weight(conv.weight), conv.bias)
            elif i == 3 and conv.bias is None and patch_grad.applies(x):  # 8x8 -> 4x4 (bf16)
                y = patch_grad.conv(x, conv.weight, transposed=False)
            elif conv.bias is None and deconv16.applies(x, conv.weight, conv.in_channels):
                y = deconv16.conv(x, conv.weight)  # fp32, 16 channels in: kernel input grad
            elif (
                i > 0
                and conv.bias is None
                and deconv_amx.applies(x, conv.out_channels, conv.in_channels)
            ):
                y = deconv_amx.conv(x, conv.weight)  # bf16: AMX kernel input grad
            else:
                y = conv(x)
            x = norm.norm_act(y, self.act_name)
        return x.permute(0, 2, 3, 1).reshape(x.shape[0], -1)  # NHWC flatten: no copy


class SpaceToDepth(NamedTuple):
    """A 1-padded image in 2 x 2 blocks: [N, 4C, H/2 + 1, W/2 + 1], channel (a, b, c) =
    a 2C + b C + c holding padded pixel (2i + a, 2j + b) of channel c (`space_to_depth`). A k4
    s2 p1 conv of the image is the k2 s1 conv of these blocks with `space_to_depth_weight`."""

    blocks: Tensor


def space_to_depth(x: Tensor) -> SpaceToDepth:
    """[N, C, H, W] (even H, W) -> its 1-padded 2 x 2 blocks, channels-last."""
    n, c, h, w = x.shape
    xp = F.pad(x, (1, 1, 1, 1))
    blocks = xp.reshape(n, c, h // 2 + 1, 2, w // 2 + 1, 2).permute(0, 3, 5, 1, 2, 4)
    blocks = blocks.reshape(n, 4 * c, h // 2 + 1, w // 2 + 1)
    return SpaceToDepth(blocks.contiguous(memory_format=torch.channels_last))


def space_to_depth_weight(weight: Tensor) -> Tensor:
    """A k4 s2 p1 conv's weight [O, C, 4, 4] as the k2 s1 conv's on `space_to_depth` blocks:
    [O, 4C, 2, 2], tap (p, q) of channel (a, b, c) = tap (2p + a, 2q + b) of channel c."""
    o, c = weight.shape[:2]
    return weight.view(o, c, 2, 2, 2, 2).permute(0, 3, 5, 1, 2, 4).reshape(o, 4 * c, 2, 2)


def pixels(obs: Tensor) -> Tensor:
    """uint8 [N, C, H, W] -> float in [-0.5, 0.5], channels-last (encoder input, decoder target).

    Channels-last on both sides keeps the conv stack and the pixel MSE on one memory layout
    (mixed layouts make elementwise ops several times slower on CPU).
    """
    x = obs.to(torch.float32, memory_format=torch.channels_last)  # one pass: cast + layout
    return x.mul_(1.0 / 255.0).sub_(0.5)


class ConvDecoder(nn.Module):
    """[N, F] -> [N, C, 64, 64] pixel means in [0, 1] - 0.5: linear to 4x4x8d, 4 k4 s2 deconvs."""

    def __init__(
        self, in_size: int, channels: int, depth: int, act: str = "silu", norm: str = "layer"
    ):
        super().__init__()
        self.act, self.act_name = activation(act), act
        self.depth = depth
        chans = [depth * m for m in (8, 4, 2, 1)] + [channels]
        self.linear = SplitLinear([in_size], 16 * chans[0])
        self.norm0 = Norm(chans[0], norm)
        self.deconvs = nn.ModuleList(
            [
                nn.ConvTranspose2d(chans[i], chans[i + 1], 4, 2, 1, bias=(i == 3 or norm == "none"))
                for i in range(4)
            ]
        )
        self.norms = nn.ModuleList([ChannelNorm(c, norm) for c in chans[1:4]])
        for dc in self.deconvs:
            _init_(dc.weight, dc.in_channels * 4, dc.out_channels * 4)
        self.channels = channels

    def forward(self, feat: Tensor, fp32: bool = True) -> Tensor:
        """[N, F] -> [N, C, 64, 64] (channels-last); fp32=False keeps the autocast dtype."""
        x = self.deconvs[3](self._hidden(feat))
        return x.float() if fp32 else x

    def phases(self, feat: Tensor, onehot: OneHotPrefix | None = None) -> Tensor:
        """The last layer as one k2 s1 conv (padding 1) that writes the four output phases as
        channels: [N, F] -> [N, 4C, 33, 33] channels-last, in the autocast dtype, holding
        pixel (2i+a, 2j+b, c) of `forward`'s image at [n, (2a+b)C + c, i+a, j+b]. onehot: the
        one-hot prefix of feat (z), for its first layer (`_hidden`).

        Same maths as the transposed conv (each output pixel sums the same four products, and
        the weights are the same parameters, rearranged), with ~6% more products (the [33, 33]
        border) but a faster kernel: 16 -> 3 channels at 64 x 64 is the slowest conv of the
        update as a transposed conv (bench/README.md, Session 6). Read by
        `fused.squared_error_phases` (the image loss needs no pixel shuffle).
        """
        return self._phase_conv(self._hidden(feat, onehot))

    def _phase_conv(self, x: Tensor) -> Tensor:
        """The last layer as the phase conv on its input x [N, depth, 32, 32]."""
        dc = self.deconvs[3]
        bias = dc.bias.repeat(4) if dc.bias is not None else None
        return F.conv2d(x, phase_weight(dc.weight), bias, 1, 1)

    def phase_nll(
        self,
        feat: Tensor,
        target: Tensor,
        onehot: OneHotPrefix | None = None,
        fuse: bool = True,
    ) -> Tensor:
        """The image loss: the sum over C, H, W of squared errors of the decoded image against
        target, averaged over N, with the last layer as the phase conv (`phases`) and the loss
        read in its layout (`fused.squared_error_phases`). With fuse (and where
        `fused.phase_sse_applies`: an AVX-512 CPU, a multiple of 16 channels in, <= 4 image
        channels) the last layer, the loss and their gradients run as one kernel
        (`fused.phase_conv_sse`: neither the phases nor their gradient is written to
        memory), with 16 channels in also the LayerNorm + SiLU before it (neither its output
        nor its gradient is written either). Same maths, float rounding aside. CPU only:
        callers check `fused.can_fuse_phases(target)`. feat [N, F], target [N, C, 64, 64] -> []
        """
        dc, n = self.deconvs[3], feat.shape[0]
        if not fuse or dc.bias is None:
            return fused.squared_error_phases(self.phases(feat, onehot), target) / n
        w, b = phase_weight(dc.weight), dc.bias.repeat(4)
        last = self.norms[2].norm
        if last.kind == "layer" and self.act_name == "silu":
            y = self._hidden(feat, onehot, last_norm=False)  # the norm runs in the kernel
            if fused.phase_sse_applies(y, target, norm=True):
                norm = (last.weight, last.bias, last.eps)
                return fused.phase_conv_sse(y, w, b, target, 1.0 / n, norm)
            x = self.norms[2].norm_act(y, self.act_name)
        else:
            x = self._hidden(feat, onehot)
        if fused.phase_sse_applies(x, target):
            return fused.phase_conv_sse(x, w, b, target, 1.0 / n)
        return fused.squared_error_phases(self._phase_conv(x), target) / n

    def _hidden(
        self, feat: Tensor, onehot: OneHotPrefix | None = None, last_norm: bool = True
    ) -> Tensor:
        """[N, F] -> the last deconv's input [N, depth, 32, 32] (channels-last). With onehot
        (feat's first columns one-hot blocks, z) the first layer reads them by their indices
        (`onehot_prefix_linear`: 32 of 1024 columns are ones). last_norm=False: the input of
        the last LayerNorm + activation instead (for a kernel that applies them itself)."""
        n = feat.shape[0]
        x = self.linear.prefix(feat, onehot).view(n, 4, 4, 8 * self.depth)  # NHWC
        n0 = self.norm0
        if n0.kind == "layer" and self.act_name == "silu":
            x = layer_norm_act(x, n0.weight, n0.bias, n0.eps, True)
        else:
            x = self.act(n0(x))
        x = x.permute(0, 3, 1, 2)  # channels-last NCHW view
        for i, (dc, norm) in enumerate(zip(self.deconvs[:3], self.norms)):
            if i == 0 and dc.bias is None and patch_grad.applies(x):  # 4x4 -> 8x8 (bf16)
                y = patch_grad.conv(x, dc.weight, transposed=True)
            elif dc.bias is None and deconv16.applies(x, dc.weight, dc.out_channels):
                y = deconv16.conv_transpose(x, dc.weight)  # fp32, to 16 channels: the kernel
            elif dc.bias is None and deconv_amx.applies(x, dc.in_channels, dc.out_channels):
                y = deconv_amx.conv_transpose(x, dc.weight)  # bf16: AMX kernel
            else:
                y = dc(x)
            if i == 2 and not last_norm:
                return y
            x = norm.norm_act(y, self.act_name)
        return x


# Kernel taps of a k4 s2 p1 transposed conv in the order (phase a, tap t) of its k2 phase conv:
# output row 2i+a reads input rows i+a-1+t (t = 0, 1) of the 1-padded input through kernel rows
# 3, 1 (a = 0) and 2, 0 (a = 1).
_PHASE_TAPS = (3, 1, 2, 0)


def phase_weight(weight: Tensor) -> Tensor:
    """A k4 s2 p1 transposed conv's weight [Cin, C, 4, 4] as the weight of the equivalent k2 s1
    p1 conv with the four output phases as channels: [4C, Cin, 2, 2], channel (2a+b)C + c.
    A permutation of the entries (each tap serves one phase), differentiable."""
    cin, c = weight.shape[:2]
    taps = torch.tensor(_PHASE_TAPS, device=weight.device)
    w = weight.index_select(2, taps).index_select(3, taps)  # [Cin, C, (a, ty), (b, tx)]
    w = w.view(cin, c, 2, 2, 2, 2).permute(2, 4, 1, 0, 3, 5)  # [a, b, C, Cin, ty, tx]
    return w.reshape(4 * c, cin, 2, 2)


class BlockGRU(nn.Module):
    """Normalised GRU with a block-diagonal recurrent matrix (DreamerV3 RSSM core).

    gates = LN(W_x [x_1, ...] + blockdiag(U_1..U_G) h); r, c, u = split(gates)
    c = tanh(sigmoid(r) * c); u = sigmoid(u - 1); h' = u * c + (1 - u) * h.
    The inputs are projected densely onto all gates (each block sees every input); block g's
    gates are entries [g * 3d, (g + 1) * 3d) in the order (reset, cand, update), d = deter / G.
    """

    def __init__(self, in_sizes: Sequence[int], deter: int, blocks: int, norm: str = "layer"):
        super().__init__()
        if deter % blocks:
            raise ValueError(f"deter {deter} not divisible by blocks {blocks}")
        self.deter, self.blocks, self.bsize = deter, blocks, deter // blocks
        self.inp = SplitLinear(in_sizes, 3 * deter, bias=norm == "none")
        d = self.bsize
        self.rec = nn.Parameter(torch.empty(blocks, d, 3 * d))
        _init_(self.rec, d + sum(in_sizes), 3 * d)
        self.norm = Norm(3 * deter, norm, fp32=True)

    def recurrent(self, h: Tensor) -> Tensor:
        """blockdiag(U) h: [N, D] -> [N, 3D] (block-major gate layout)."""
        n = h.shape[0]
        return self.recurrent_blocks(h).transpose(0, 1).reshape(n, 3 * self.deter)

    def recurrent_blocks(self, h: Tensor) -> Tensor:
        """blockdiag(U) h as the block product gives it: [N, D] -> [G, N, 3d]."""
        hb = h.reshape(h.shape[0], self.blocks, self.bsize).transpose(0, 1)  # [G, N, d]
        return torch.bmm(hb, self.rec)

    def dense_recurrent(self) -> Tensor:
        """blockdiag(U_1, ..., U_G) as one [D, 3D] matrix (exact zeros off the blocks).

        For small batches (the posterior loop over B = 16 rows) one fused GEMM `addmm` beats the
        batched block product and its layout copies; compute it once per sequence.
        """
        return torch.block_diag(*self.rec.unbind(0))

    def step(
        self,
        gx: Tensor,
        h: Tensor,
        rec_dense: Tensor | None = None,
        h_in: Tensor | None = None,
        fused_update: bool = False,
    ) -> Tensor:
        """One update from precomputed input gates gx = W_x x. gx: [N, 3D], h: [N, D] -> [N, D]

        rec_dense: optional `dense_recurrent()` (same result, different kernel); h_in: optional
        h in the dtype of the recurrent product (e.g. its bf16 cast under autocast);
        fused_update: without autograd on CPU, the gates and the update after the products in
        one pass (`fused.gru_update`; same maths, float rounding aside).
        """
        n = h.shape[0]
        hr = h if h_in is None else h_in
        if fused_update and rec_dense is None and self.norm.kind == "layer":
            out = fused.gru_update(
                gx,
                self.recurrent_blocks(hr),
                h,
                self.norm.weight,
                self.norm.bias,
                self.norm.eps,
                self.blocks,
            )
            if out is not None:
                return out
        pre = gx + self.recurrent(hr) if rec_dense is None else torch.addmm(gx, hr, rec_dense)
        gates = self.norm(pre).view(n, self.blocks, 3, self.bsize)
        reset = torch.sigmoid(gates[:, :, 0])
        cand = torch.tanh(reset * gates[:, :, 1])
        update = torch.sigmoid(gates[:, :, 2] - 1.0)
        return torch.lerp(h, cand.reshape(n, self.deter), update.reshape(n, self.deter))

    def forward(self, xs: Sequence[Tensor], h: Tensor) -> Tensor:
        return self.step(self.inp(*xs), h)
