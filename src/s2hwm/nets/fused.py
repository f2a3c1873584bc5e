"""Fused CPU kernels (a small C++ extension, csrc/): LayerNorm + SiLU (conv stacks; bf16 MLP
layers from 1024 rows; AVX-512 blocks of 16 rows where compiled), the image loss (also on the
decoder's phase layout), image preprocessing, the weight gradient of one-hot inputs, bf16
first layers on one-hot inputs, imagination's prior sample, GRU update and twohot mean, and
the posterior loop of world_model/observe_loop.py.

`layer_norm_act(x, weight, bias, eps, silu)` = silu(F.layer_norm(x, (C,), weight, bias, eps))
(or the LayerNorm alone with silu=False) over the last axis of a contiguous [..., C] tensor.
The conv encoder/decoder normalise 16-128 channels per pixel of ~1M pixels; ATen's row-wise
LayerNorm kernel, a separate SiLU and their two backward kernels pass over these maps four
times and are slow for short rows. One forward pass writes the output and the per-row
mean / rstd; one backward pass recomputes the normalised value and the activation from the
input and writes dx (and the weight / bias gradients, accumulated in fp64). Same maths, fp32
arithmetic, input dtype kept (float32 or bfloat16; one rounding to bf16 instead of two).

The extension is compiled on first use (torch.utils.cpp_extension, cached under
~/.cache/torch_extensions). Where it cannot be built, on other devices, for other dtypes, or
with S2HWM_FUSED=0 the plain ATen ops run instead.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor

_EXT = None
_TRIED = False


def extension():
    """The compiled module, or None where it is disabled or cannot be built."""
    global _EXT, _TRIED
    if _TRIED:
        return _EXT
    _TRIED = True
    if os.environ.get("S2HWM_FUSED", "1") == "0":
        return None
    try:
        from torch.utils.cpp_extension import load

        csrc = Path(__file__).with_name("csrc")
        src = csrc / "ln_act.cpp"
        # the sources' hash in the name: checkouts with different sources do not rebuild each other
        files = sorted(csrc.glob("*.cpp")) + sorted(csrc.glob("*.h"))
        tag = hashlib.sha1(b"".join(f.read_bytes() for f in files)).hexdigest()[:10]
        # -ffast-math at compile time only (vectorised expf); never at link time, where GCC < 13
        # would add crtfastmath.o and switch the whole process to flush-to-zero.
        _EXT = load(
            name=f"s2hwm_ln_act_{tag}",
            sources=[str(src)],
            extra_cflags=["-O3", "-march=native", "-ffast-math", "-fopenmp"],
            extra_ldflags=["-fopenmp"],
            verbose=False,
        )
    except Exception as e:  # no compiler, no headers, ...: fall back to ATen
        import warnings

        warnings.warn(f"s2hwm fused LayerNorm+SiLU unavailable, using ATen ops: {e}", stacklevel=2)
        _EXT = None
    return _EXT


class _LayerNormAct(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, bias: Tensor, eps: float, silu: bool):
        ext = extension()
        y, mean, rstd = ext.forward(x, weight, bias, eps, silu)
        ctx.save_for_backward(x, weight, bias, mean, rstd)
        ctx.silu = silu
        return y

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gy: Tensor):
        x, weight, bias, mean, rstd = ctx.saved_tensors
        gy = gy.to(x.dtype).contiguous()
        gx, gw, gb = extension().backward(gy, x, weight, bias, mean, rstd, ctx.silu)
        return gx, gw, gb, None, None


def can_fuse(x: Tensor, weight: Tensor) -> bool:
    return (
        x.device.type == "cpu"
        and x.dtype in (torch.float32, torch.bfloat16)
        and weight.dtype == torch.float32
        and x.shape[-1] == weight.numel()
        and x.is_contiguous()
        and not torch.jit.is_scripting()
        and not torch.compiler.is_compiling()
        and extension() is not None
    )


def layer_norm_act(x: Tensor, weight: Tensor, bias: Tensor, eps: float, silu: bool) -> Tensor:
    """act(LayerNorm over the last axis); act = SiLU or identity. [..., C] -> same, x.dtype.

    Fused kernel on CPU for contiguous float32 / bf16 inputs, else ATen (F.layer_norm keeps the
    input dtype there as well).
    """
    if can_fuse(x, weight):
        shape = x.shape
        y = _LayerNormAct.apply(x.reshape(-1, shape[-1]), weight, bias, float(eps), silu)
        return y.view(shape)
    y = F.layer_norm(x, (x.shape[-1],), weight, bias, eps)
    return F.silu(y) if silu else y


class _SquaredError(torch.autograd.Function):
    """Sum of squared errors by the extension; `phases`: pred in the decoder's phase layout
    (`squared_error_phases`), else in the target's layout (`squared_error_sum`)."""

    @staticmethod
    def forward(ctx, pred: Tensor, target: Tensor, phases: bool):
        ctx.save_for_backward(pred, target)
        ctx.phases = phases
        ext = extension()
        return ext.sse_phases(pred, target) if phases else ext.sse(pred, target)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g: Tensor):
        pred, target = ctx.saved_tensors
        ext = extension()
        grad = ext.sse_phases_grad if ctx.phases else ext.sse_grad
        return grad(pred, target, 2.0 * float(g)), None, None


def squared_error_sum(pred: Tensor, target: Tensor) -> Tensor:
    """F.mse_loss(pred.float(), target, reduction="sum") as one pass forward and one backward.

    pred: float32 or bf16 (the decoder's output under autocast, no fp32 copy needed); target:
    float32 with the same strides (both channels-last). -> fp32 scalar (fp64 partial sums).
    The gradient 2 g (pred - target) is written in pred's dtype and layout, so no zero-filled
    buffer and no cast back to bf16. Falls back to ATen where the kernel does not apply.
    """
    if (
        pred.device.type == "cpu"
        and pred.dtype in (torch.float32, torch.bfloat16)
        and target.dtype == torch.float32
        and pred.shape == target.shape
        and pred.stride() == target.stride()
        and not target.requires_grad
        and not torch.compiler.is_compiling()
        and extension() is not None
    ):
        return _SquaredError.apply(pred, target, False)
    return F.mse_loss(pred.float(), target, reduction="sum")


def can_fuse_phases(target: Tensor) -> bool:
    """Whether `squared_error_phases` can run for this image target: float32 channels-last on
    CPU, with the extension built (callers then compute the decoder's phases, not its image)."""
    return (
        target.device.type == "cpu"
        and target.dtype == torch.float32
        and target.dim() == 4
        and not target.requires_grad
        and target.is_contiguous(memory_format=torch.channels_last)
        and not torch.compiler.is_compiling()
        and extension() is not None
    )


def squared_error_phases(phases: Tensor, target: Tensor) -> Tensor:
    """Sum of squared errors of a decoder output given in phase layout against the image.

    phases: [N, 4C, H+1, W+1] channels-last, float32 or bf16, holding output pixel
    (2i+a, 2j+b, c) at [n, (2a+b)C + c, i+a, j+b] (`ConvDecoder.phases`); target: float32
    [N, C, 2H, 2W] channels-last. -> fp32 scalar, = F.mse_loss(image, target, reduction="sum")
    for the image those phases hold. One pass forward, one backward (the gradient in the
    phases' layout, zero where no pixel reads). CPU only: callers check `can_fuse_phases`.
    """
    n, c, h, w = target.shape
    want = (n, 4 * c, h // 2 + 1, w // 2 + 1)
    if not can_fuse_phases(target):
        raise ValueError(
            f"squared_error_phases: target {tuple(target.shape)} {target.dtype} on "
            f"{target.device} is not a float32 channels-last CPU image, or the extension is off"
        )
    if tuple(phases.shape) != want or phases.dtype not in (torch.float32, torch.bfloat16):
        raise ValueError(
            f"squared_error_phases: phases {tuple(phases.shape)} {phases.dtype} do not fit "
            f"target {tuple(target.shape)}: expected float32 or bf16 {want}"
        )
    phases = phases.contiguous(memory_format=torch.channels_last)  # no copy when it already is
    return _SquaredError.apply(phases, target, True)


def phase_sse_applies(x: Tensor, target: Tensor, norm: bool = False) -> bool:
    """Whether `phase_conv_sse` runs for the last decoder layer's input x [N, Cin, H, W] and
    the image target: `can_fuse_phases(target)`, an AVX-512 build, x float32 or bf16
    channels-last with Cin a multiple of 16 (exactly 16 with the norm in front), and at most
    4 image channels (the 4C phases fill one 16-lane vector)."""
    ext = extension()
    return (
        can_fuse_phases(target)
        and (not norm or x.shape[1] == 16)
        and getattr(ext, "has_simd", False)
        and hasattr(ext, "phase_sse")
        and x.device.type == "cpu"
        and x.dtype in (torch.float32, torch.bfloat16)
        and x.dim() == 4
        and x.shape[1] % 16 == 0
        and x.is_contiguous(memory_format=torch.channels_last)
        and 4 * target.shape[1] <= 16
        and tuple(target.shape) == (x.shape[0], target.shape[1], 2 * x.shape[2], 2 * x.shape[3])
    )


class _PhaseConvSSE(torch.autograd.Function):
    """scale * the sum of squared errors of the phase conv of x (or of silu(LN(x)) with a
    norm) against the image; every gradient is computed by the forward's pass (the backward
    only scales them)."""

    @staticmethod
    def forward(ctx, x, wk, b16, nw, nb, target: Tensor, scale: float, eps: float):
        grad = any(ctx.needs_input_grad[:5])
        empty = x.new_empty(0, dtype=torch.float32)
        norm = (nw, nb) if nw is not None else (empty, empty)
        out = extension().phase_sse(x, wk, b16, target, scale, grad, *norm, eps)
        ctx.grads = tuple(out[1:]) if grad else None
        ctx.norm = nw is not None
        return out[0]

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g: Tensor):
        grads, ctx.grads = ctx.grads, None
        if grads is None:
            raise RuntimeError("phase_conv_sse: backward without gradients (grad mode was off)")
        s = float(g)
        if s != 1.0:  # the image loss enters the world-model loss with weight 1: no pass then
            grads = tuple(t.mul_(s) for t in grads)
        if not ctx.norm:
            grads = (*grads, None, None)
        return (*grads, None, None, None)


def phase_conv_sse(
    x: Tensor,
    weight: Tensor,
    bias: Tensor,
    target: Tensor,
    scale: float = 1.0,
    norm: tuple[Tensor, Tensor, float] | None = None,
) -> Tensor:
    """scale * squared_error_phases(F.conv2d(x, weight, bias, 1, 1), target) as one kernel
    (csrc/phase_sse.h): the phase conv, the loss and all their gradients in one pass over each
    image, without writing the conv's output or its gradient. Same maths, float rounding aside
    (fp32 products and sums; a bf16 x with 16 channels: AMX tile products of bf16 values and
    bf16-rounded weights, as the bf16 conv; other bf16 x: read as fp32). norm = (weight,
    bias, eps) of a LayerNorm + SiLU before the conv (16 channels): the conv then reads
    silu(layer_norm(x)) computed in the kernel (x is the norm's input; neither the norm's
    output nor its gradient is written).

    x: [N, Cin, H, W] channels-last (float32 or bf16; Cin % 16 == 0, = 16 with norm); weight:
    the phase conv's [4C, Cin, 2, 2] (`layers.phase_weight`), bias [4C]; target: float32
    [N, C, 2H, 2W] channels-last. Callers check `phase_sse_applies`. -> fp32 scalar
    """
    if not phase_sse_applies(x, target, norm is not None):
        raise ValueError(
            f"phase_conv_sse: x {tuple(x.shape)} {x.dtype} / target {tuple(target.shape)} "
            f"{target.dtype} do not fit the kernel (see phase_sse_applies)"
        )
    c4, cin = weight.shape[:2]
    if tuple(weight.shape) != (4 * target.shape[1], x.shape[1], 2, 2) or bias.shape != (c4,):
        raise ValueError(
            f"phase_conv_sse: weight {tuple(weight.shape)} / bias {tuple(bias.shape)} do not "
            f"fit x {tuple(x.shape)} and a {target.shape[1]}-channel target: expected "
            f"[{4 * target.shape[1]}, {x.shape[1]}, 2, 2] and [{4 * target.shape[1]}]"
        )
    nw = nb = None
    eps = 0.0
    if norm is not None:
        nw, nb, eps = norm
        if nw.shape != (cin,) or nb.shape != (cin,):
            raise ValueError(
                f"phase_conv_sse: norm weight {tuple(nw.shape)} / bias {tuple(nb.shape)} do not "
                f"fit {cin} channels"
            )
        nw, nb = nw.float().contiguous(), nb.float().contiguous()
    wk = F.pad(weight.float().permute(2, 3, 1, 0).reshape(4, cin, c4), (0, 16 - c4))
    b16 = F.pad(bias.float(), (0, 16 - c4))
    return _PhaseConvSSE.apply(x, wk.contiguous(), b16, nw, nb, target, float(scale), float(eps))


_PIXEL_TABLES: dict[str, Tensor] = {}


def _pixel_table(dtype: torch.dtype) -> Tensor:
    """The 256 values of `nets.layers.pixels` for each byte, computed by pixels() itself."""
    key = str(dtype)
    if key not in _PIXEL_TABLES:
        from s2hwm.nets.layers import pixels  # layers imports this module

        lut = pixels(torch.arange(256, dtype=torch.uint8).view(1, 1, 16, 16)).reshape(256)
        _PIXEL_TABLES[key] = lut.to(dtype)
    return _PIXEL_TABLES[key]


def pixels_time_major(obs: Tensor, bf16: bool, s2d: bool = False) -> tuple[Tensor, Tensor] | None:
    """`nets.layers.pixels` of a replayed batch in one pass, plus its bf16 copy if asked.

    obs: uint8 [T, B, C, H, W] (e.g. a transposed [B, T, ...] batch; each image contiguous)
    -> (float32 [T * B, C, H, W] channels-last, the same in bf16 if `bf16` else the float32
    tensor again), values identical to `pixels(obs.reshape(T * B, C, H, W))` and its bf16 cast.
    s2d (with bf16, even H and W): the bf16 copy as `layers.space_to_depth` of it instead,
    [T * B, 4C, H/2 + 1, W/2 + 1] channels-last (the encoder's first conv as a k2 s1 conv).
    None where the kernel does not apply (the caller then runs the ATen ops).
    """
    if (
        obs.device.type != "cpu"
        or obs.dtype != torch.uint8
        or obs.dim() != 5
        or obs[0, 0].stride() != (obs.shape[3] * obs.shape[4], obs.shape[4], 1)
        or (s2d and (not bf16 or obs.shape[3] % 2 or obs.shape[4] % 2))
        or torch.compiler.is_compiling()
        or extension() is None
    ):
        return None
    empty = torch.empty(0, dtype=torch.bfloat16)
    lut16 = _pixel_table(torch.bfloat16) if bf16 else empty
    out, out16 = extension().pixels_cl(obs, _pixel_table(torch.float32), lut16, s2d)
    return out, out16


def onehot_weight_grad(
    index: Tensor, grad: Tensor, size: int, out_t: Tensor | None = None
) -> Tensor | None:
    """z^T grad for z [N, size] made of one-hot blocks at `index` [N, S]: [size, O] float32.

    out[index[n, s]] += grad[n] for every (n, s): N * S row additions instead of the dense
    [size, N] x [N, O] product (~8 GFLOP for the critic's 15360 imagined states and z = 32
    one-hots of 32). With out_t, a float32 [O, size] view with unit column stride (e.g. the z
    columns of a whole weight's gradient), the result is written there transposed instead
    and out_t returned. None where the kernel does not apply (the caller then runs the GEMM).
    """
    if (
        index.device.type != "cpu"
        or grad.dtype not in (torch.float32, torch.bfloat16)
        or (out_t is not None and (out_t.dtype != torch.float32 or out_t.stride(-1) != 1))
        or torch.compiler.is_compiling()
        or extension() is None
    ):
        return None
    out = extension().onehot_weight_grad(
        index.reshape(-1, index.shape[-1]).contiguous(),
        grad.reshape(-1, grad.shape[-1]).contiguous(),
        int(size),
        out_t if out_t is not None else torch.empty(0),
    )
    return out_t if out_t is not None else out


def unimix_cdf_onehot(
    logits: Tensor, noise: Tensor, unimix: float, onehot: Tensor, index: Tensor
) -> bool:
    """The imagination prior's sample written into a feature buffer, in one pass.

    logits [N, S, K] (float32 or bf16), noise [N, S] uniforms: k = cdf_index(unimix_probs(
    logits, unimix), noise) per latent (nets.distributions), and then onehot [N, S * K] (a
    float32 view with unit row stride, e.g. the z part of a feature row) := the one-hots of k,
    index [N, S] := k + s K (the flat positions of the ones). Replaces softmax, unimix, cumsum,
    compare, count, zero-fill and scatter (eight passes over [N, S, K]) by one. Returns False,
    writing nothing, where the kernel does not apply (the caller then runs the ATen ops).
    """
    if (
        logits.device.type != "cpu"
        or logits.dtype not in (torch.float32, torch.bfloat16)
        or noise.dtype != torch.float32
        or onehot.dtype != torch.float32
        or onehot.stride(-1) != 1
        or not index.is_contiguous()
        or torch.compiler.is_compiling()
        or extension() is None
    ):
        return False
    extension().unimix_cdf_onehot(logits.contiguous(), noise.contiguous(), unimix, onehot, index)
    return True


# [Z, O] tables (transposes, in fp32 or bf16) of one-hot first-layer weights, reused within a
# `table_cache()` region, as autocast reuses its weight casts within one autocast region: the
# agent opens one around each loss computation, where the weights do not change, and closes
# it before the optimiser steps (fused Adam changes the weights in place without bumping their
# version counters, so versions alone cannot tell a stale table). Outside a region every call
# makes a fresh copy. Entries are also keyed by the version counter, as a second guard, and
# hold the weight, so its memory is not reused while they exist.
CACHE_TABLES = True
_TABLES: dict[tuple, tuple[Tensor, Tensor]] = {}
_TABLES_MAX = 64
_REGIONS = 0


@contextlib.contextmanager
def table_cache():
    """A region in which the weights of one-hot first layers do not change: their tables are
    made once per weight and reused; all are dropped when the outermost region ends."""
    global _REGIONS
    _REGIONS += 1
    try:
        yield
    finally:
        _REGIONS -= 1
        if _REGIONS == 0:
            _TABLES.clear()


def bf16_table(weight_z: Tensor) -> Tensor:
    """weight_z [O, Z] float32 -> its transpose in bf16 [Z, O], contiguous (cached)."""
    return _cached_copy(weight_z, transpose=True)


def weight_table(weight_z: Tensor) -> Tensor:
    """weight_z [O, Z] -> its transpose [Z, O] in its dtype, contiguous (cached): the table
    of embedding_bag for one-hot first layers (nets.layers.onehot_linear)."""
    return _cached_copy(weight_z, transpose=True, dtype=weight_z.dtype)


def _cached_copy(weight: Tensor, transpose: bool, dtype=torch.bfloat16) -> Tensor:
    """A copy of a weight (or of its transpose) in `dtype`, contiguous, cached as above."""
    if not (CACHE_TABLES and _REGIONS):
        w = weight.detach().t() if transpose else weight.detach()
        return w.to(dtype).contiguous()
    key = (
        weight.data_ptr(),
        tuple(weight.shape),
        weight.stride(),
        transpose,
        dtype,
        weight._version,
    )
    hit = _TABLES.get(key)
    if hit is not None:
        return hit[1]
    w16 = weight.detach().to(dtype)
    w16 = (w16.t() if transpose else w16).contiguous()
    stale = [k for k in _TABLES if k[:5] == key[:5]]  # older versions of this weight
    for k in stale:
        del _TABLES[k]
    if len(_TABLES) >= _TABLES_MAX:
        _TABLES.pop(next(iter(_TABLES)))
    _TABLES[key] = (weight, w16)
    return w16


class _OneHotLinearBF16(torch.autograd.Function):
    @staticmethod
    def forward(ctx, index: Tensor, weight_z: Tensor, bias, lin):
        ctx.save_for_backward(index)
        ctx.Z, ctx.has_bias, ctx.has_lin = weight_z.shape[1], bias is not None, lin is not None
        ctx.lin_dtype = lin.dtype if lin is not None else None
        table = bf16_table(weight_z)  # [Z, O], the weights autocast would use

        empty = torch.empty(0)
        return extension().onehot_linear_bf16(
            index,
            table,
            bias.detach().contiguous() if bias is not None else empty,
            lin.contiguous() if lin is not None else empty,
        )

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g: Tensor):
        (index,) = ctx.saved_tensors
        g = g.contiguous()
        d_w = d_b = d_lin = None
        if ctx.needs_input_grad[1]:  # dW_z^T = z^T g as row additions at the one-hot positions
            d_w = extension().onehot_weight_grad(index, g, ctx.Z, torch.empty(0)).t()
        if ctx.has_bias and ctx.needs_input_grad[2]:
            d_b = g.float().sum(0)
        if ctx.has_lin and ctx.needs_input_grad[3]:
            d_lin = g.to(ctx.lin_dtype)
        return None, d_w, d_b, d_lin


class _OneHotRestLinearBF16(torch.autograd.Function):
    @staticmethod
    def forward(ctx, index: Tensor, weight: Tensor, bias, rest: Tensor, Z: int):
        w_rest = _cached_copy(weight[:, Z:], transpose=False)  # [O, R], as autocast casts it
        r16 = rest.to(torch.bfloat16)
        lin = F.linear(r16, w_rest)  # bf16 [N, O], the product autocast gives
        ctx.save_for_backward(index, r16, w_rest)
        ctx.Z, ctx.has_bias, ctx.rest_dtype = Z, bias is not None, rest.dtype
        empty = torch.empty(0)
        return extension().onehot_linear_bf16(
            index,
            bf16_table(weight[:, :Z]),
            bias.detach().contiguous() if bias is not None else empty,
            lin,
        )

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g: Tensor):
        index, r16, w_rest = ctx.saved_tensors
        g = g.contiguous()
        Z = ctx.Z
        d_w = d_b = d_r = None
        if ctx.needs_input_grad[1]:  # one [O, Z + R] gradient, no zero-padded slices to add
            d_w = torch.empty(g.shape[1], Z + r16.shape[1], dtype=torch.float32)
            extension().onehot_weight_grad(index, g, Z, d_w[:, :Z])  # written transposed
            d_w[:, Z:] = g.t().mm(r16)  # bf16 product, as autocast's backward, then fp32
        if ctx.has_bias and ctx.needs_input_grad[2]:
            d_b = g.float().sum(0)
        if ctx.needs_input_grad[3]:
            d_r = g.mm(w_rest).to(ctx.rest_dtype)
        return None, d_w, d_b, d_r, None


def onehot_rest_linear_bf16(
    index: Tensor, weight: Tensor, bias: Tensor | None, rest: Tensor, Z: int
) -> Tensor | None:
    """bf16(W[:, :Z] z + b + bf16(W[:, Z:] rest)) for one weight W [O, Z + R] over [z, rest],
    z given by its one-hot positions: `onehot_linear_bf16` with the rest's product inside, so
    the weight gradient is one [O, Z + R] tensor (autograd would zero-pad the gradient of each
    slice to the full weight and add them) and the rest's bf16 weights are cached.

    index: int64 [N, S]; weight: float32 [O, Z + R]; bias: [O] float32 or None; rest: [N, R]
    -> bf16 [N, O], with gradients into weight, bias and rest (the same values as the dense
    layer under bf16 autocast, float rounding of the bf16 products aside). None where the
    kernel does not apply.
    """
    if (
        index.device.type != "cpu"
        or index.dim() != 2
        or rest.dim() != 2
        or weight.dtype != torch.float32
        or weight.shape[1] != Z + rest.shape[1]
        or (bias is not None and bias.dtype != torch.float32)
        or rest.dtype not in (torch.float32, torch.bfloat16)
        or torch.compiler.is_compiling()
        or extension() is None
    ):
        return None
    return _OneHotRestLinearBF16.apply(index.contiguous(), weight, bias, rest, int(Z))


def onehot_linear_bf16(
    index: Tensor, weight_z: Tensor, bias: Tensor | None, lin: Tensor | None
) -> Tensor | None:
    """bf16(W_z z + b + lin) for z given by its one-hot positions, as one pass (CPU).

    index: int64 [N, S] (flat positions of the ones in z [N, Z]); weight_z: [O, Z] float32;
    bias: [O] float32 or None; lin: [N, O] (the product of the layer's other inputs) or None
    -> bf16 [N, O]: what the layer gives under bf16 autocast (bf16 weights, fp32 sums, one
    rounding), with
    gradients into weight_z (row additions at the one-hot positions), bias and lin. None where
    the kernel does not apply (the caller then runs the ATen ops).
    """
    if (
        index.device.type != "cpu"
        or index.dim() != 2
        or weight_z.dtype != torch.float32
        or (bias is not None and bias.dtype != torch.float32)
        or (lin is not None and lin.dtype not in (torch.float32, torch.bfloat16))
        or torch.compiler.is_compiling()
        or extension() is None
    ):
        return None
    return _OneHotLinearBF16.apply(index.contiguous(), weight_z, bias, lin)


def gru_update(
    gx: Tensor, rec: Tensor, h: Tensor, weight: Tensor, bias: Tensor, eps: float, blocks: int
) -> Tensor | None:
    """BlockGRU.step's update without autograd, in one pass after the products (CPU).

    gx = W_x x [N, 3D] and rec = blockdiag(U) h, [N, 3D] or the block product's [G, N, 3D / G]
    (float32, or both bf16 under autocast; their sum rounded as ATen's); h: float32 [N, D];
    weight, bias: the gates' LayerNorm [3D] -> h' [N, D] float32: LayerNorm (fp32) of
    gx + rec, r = sigmoid(g_0), c = tanh(r g_1), u = sigmoid(g_2 - 1), h' = lerp(h, c, u).
    None where the kernel does not apply.
    """
    if (
        h.device.type != "cpu"
        or h.dtype != torch.float32
        or gx.dtype not in (torch.float32, torch.bfloat16)
        or rec.dtype != gx.dtype
        or torch.is_grad_enabled()
        or torch.compiler.is_compiling()
        or extension() is None
    ):
        return None
    return extension().gru_update(
        gx.contiguous(), rec, h.contiguous(), weight, bias, float(eps), int(blocks)
    )


def twohot_mean_bf16(logits: Tensor, bins: Tensor) -> Tensor | None:
    """sum_k softmax(logits)_k bins_k for bf16 logits [..., K] without autograd, fp32 [...],
    in one pass per row (no fp32 copy of the logits, no softmax tensor). None where the
    kernel does not apply (the caller then runs the ATen ops)."""
    if (
        logits.device.type != "cpu"
        or logits.dtype != torch.bfloat16
        or (logits.requires_grad and torch.is_grad_enabled())
        or torch.compiler.is_compiling()
        or extension() is None
    ):
        return None
    return extension().twohot_mean_bf16(logits.contiguous(), bins.float().contiguous())
