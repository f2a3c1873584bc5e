"""The posterior loop of `RSSM.observe` (no context) as one autograd node (C++ extension).

The Python loop runs ~40 small ops per step on B = 16 rows; on CPU their Python and autograd
overhead (~1 ms per step forward, more backward) is most of the loop's time, and the loop does
not get faster with more threads. `posterior_loop` runs each step in C++
(nets/csrc/posterior_loop.h): the dense GEMMs as ATen calls, the LayerNorms, gates and sample
as row loops, z_{t-1} as the gather-sum of its one-hot rows and the recurrent product on the
GRU's blocks, forward and backward by hand; the weight gradients after the loop over all
T * B rows. Same maths as the Python loop, float rounding aside (tests/world_model/test_rssm.py).
Where it does not apply (context, other norms or activations,
argmax instead of sampling, other devices, no extension) `RSSM.observe` runs the Python loop.
"""

from __future__ import annotations

import torch
from torch import Tensor

from s2hwm.nets import fused

# Under CPU bf16 autocast the loop's per-step products (three forward, four backward) run as
# AMX tiles on bf16-rounded weights and rows with fp32 sums and outputs (`csrc/gemm16_amx.h`),
# where the build has AMX: MKL's fp32 GEMM on 16 rows streams ~2 MB of fp32 weights per step
# (bench/README.md, Session 12). fp32 runs ATen's products as before. Switchable for
# benchmarks and tests (bench/fast_paths_ab.py: loop_amx).
AMX_STEPS = True


def applies(rssm, embed: Tensor, sample: bool) -> bool:
    """Whether `posterior_loop` can run this `observe` call."""
    ext = fused.extension()
    return (
        embed.device.type == "cpu"
        and sample
        and not rssm.context
        and rssm.act_name == "silu"
        and rssm.img_in_norm.kind == "layer"
        and rssm.gru.norm.kind == "layer"
        and rssm.post_norm.kind == "layer"
        and not torch.compiler.is_compiling()
        and ext is not None
        and hasattr(ext, "posterior_forward")
    )


def weights(rssm) -> list[Tensor]:
    """The loop's parameters in the extension's order (the GRU's recurrent blocks [G, d, 3d]
    as they are: the loop multiplies by the blocks, not by the dense block-diagonal matrix)."""
    gru_bias = rssm.gru.inp.bias
    return [
        rssm.img_in.weights[0],
        rssm.img_in_norm.weight,
        rssm.img_in_norm.bias,
        rssm.gru.inp.weights[0],
        gru_bias if gru_bias is not None else torch.empty(0, device=rssm.gru.rec.device),
        rssm.gru.rec,
        rssm.gru.norm.weight,
        rssm.gru.norm.bias,
        rssm.post_hid.weights[0],
        rssm.post_norm.weight,
        rssm.post_norm.bias,
        rssm.post_out.weights[0],
        rssm.post_out.bias,
    ]


class _PosteriorLoop(torch.autograd.Function):
    @staticmethod
    def forward(ctx, meta, e_proj, a_proj, keep, noise, h0, z0, *W):
        resets, S, K, blocks, unimix, eps, amx = meta
        out = fused.extension().posterior_forward(
            e_proj, a_proj, keep, resets, noise, h0, z0, list(W), S, K, blocks, unimix, eps, amx
        )
        hs, zs, raws, idx, saved = out[0], out[1], out[2], out[3], out[4:]
        ctx.meta = meta
        ctx.n_saved = len(saved)
        ctx.save_for_backward(keep, hs, idx, z0, *saved, *W)
        return hs, zs, raws

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, dhs, dzs, draws):
        resets, S, K, blocks, unimix, _, amx = ctx.meta
        keep, hs, idx, z0, *rest = ctx.saved_tensors
        saved, W = rest[: ctx.n_saved], rest[ctx.n_saved :]
        T, B = keep.shape[:2]
        dev = keep.device
        if dhs is None:
            dhs = torch.zeros(T, B, W[5].shape[0], device=dev)
        if dzs is None:
            dzs = torch.zeros(T, B, S * K, device=dev)
        if draws is None:
            draws = torch.zeros(T, B, S * K, device=dev)
        grads = fused.extension().posterior_backward(
            dhs.contiguous(),
            dzs.contiguous(),
            draws.contiguous(),
            hs,
            idx,
            z0,
            list(saved),
            keep,
            resets,
            list(W),
            S,
            K,
            blocks,
            unimix,
            amx,
        )
        d_e, d_a, d_h0, d_z0, *d_w = grads
        d_w[4] = d_w[4] if W[4].numel() else None  # no GRU input bias (layer norm)
        return (None, d_e, d_a, None, None, d_h0, d_z0, *d_w)


def posterior_loop(
    rssm,
    e_proj: Tensor,
    a_proj: Tensor,
    keep: Tensor,
    resets: list[bool],
    noise: Tensor,
    h0: Tensor,
    z0: Tensor,
    bf16: bool = False,
) -> tuple[Tensor, Tensor, Tensor]:
    """The posterior loop: h_t, z_t (straight-through samples) and raw logits for all steps.

    e_proj [T, B, H] (W_e e_t + bias), a_proj [T, B, H] (W_a a_{t-1} + bias), keep [T, B, 1]
    (0 where is_first), resets: T flags (any is_first at t), noise [T, B, S] uniforms, h0 [B, D],
    z0 [B, Z], all float32 -> hs [T, B, D], zs [T, B, Z], raws [T, B, Z]. bf16: the caller runs
    under bf16 autocast (the per-step products then run as AMX tiles, `AMX_STEPS`). Call only
    where `applies`.
    """
    meta = (
        list(resets),
        rssm.stoch,
        rssm.classes,
        rssm.gru.blocks,
        float(rssm.unimix),
        float(rssm.img_in_norm.eps),
        AMX_STEPS and bf16,
    )
    if not (rssm.gru.norm.eps == rssm.post_norm.eps == rssm.img_in_norm.eps):
        raise ValueError("posterior_loop: the three LayerNorms must share eps")
    return _PosteriorLoop.apply(
        meta,
        e_proj.contiguous(),
        a_proj.contiguous(),
        keep.float().contiguous(),
        noise.contiguous(),
        h0,
        z0,
        *weights(rssm),
    )
