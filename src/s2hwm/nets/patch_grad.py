"""k4 s2 p1 convs whose weight gradient is one GEMM over strided patches (bf16, CPU).

The conv stacks' 4 x 4 side (the encoder's last conv, 64 -> 128 channels from 8 x 8, and the
decoder's first transposed conv, 128 -> 64 channels to 8 x 8) is where oneDNN's bf16 backward
is slowest: per layer, 1024 images, 2 threads (bench/README.md, Session 6), oneDNN's input +
weight gradients 27-93 ms (encoder) and 62-65 ms (decoder) vs its input gradient alone 6-29 ms
and 10-12 ms plus the weight gradient as patches^T x gradient rows 8-16 ms and 14-16 ms. The
larger maps (16 x 16 and up) are faster in oneDNN, and fp32 gains nothing, so only these two
layers use it, only under CPU bf16 autocast. Same maths: the same sums, fp32 accumulation in
the GEMM (oneDNN accumulates in fp32 as well), one rounding to bf16. The transposed conv (the
decoder's forward, the encoder's input gradient) runs as `deconv_amx`'s kernel where it applies,
the conv (the encoder's forward, the decoder's input gradient) as `conv_amx`'s, and the weight
gradient as `wgrad_amx`'s (the patch GEMM is its fallback).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from s2hwm.nets import conv_amx, deconv_amx, fused, wgrad_amx


def patches(x: Tensor) -> Tensor:
    """The 4 x 4 stride-2 windows of a 1-padded channels-last map as rows.

    x: [N, C, H, W] -> [N * H/2 * W/2, 16 * C], columns ordered (ky, kx, c). On CPU one
    pass of row copies (`fused.extension().conv_patches`), else the padded map's strided view.
    """
    ext = fused.extension()
    if (
        ext is not None
        and x.device.type == "cpu"
        and x.is_contiguous(memory_format=torch.channels_last)
        and not torch.compiler.is_compiling()
    ):
        return ext.conv_patches(x)
    n, c, h, w = x.shape
    xp = F.pad(x, (1, 1, 1, 1)).contiguous(memory_format=torch.channels_last)
    hp, wp = h + 2, w + 2
    ho, wo = h // 2, w // 2
    view = xp.as_strided((n, ho, wo, 4, 4, c), (hp * wp * c, 2 * wp * c, 2 * c, wp * c, c, 1))
    return view.reshape(n * ho * wo, 16 * c)


def _rows(t: Tensor) -> Tensor:
    """[N, C, H, W] -> [N * H * W, C] (a view for channels-last)."""
    return t.permute(0, 2, 3, 1).reshape(-1, t.shape[1])


class _PatchGradConv(torch.autograd.Function):
    """conv2d / conv_transpose2d (k4 s2 p1, no bias); input gradient by oneDNN, weight
    gradient by one GEMM over `patches`."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, transposed: bool) -> Tensor:
        ctx.save_for_backward(x, weight)
        ctx.transposed = transposed
        if transposed:
            if deconv_amx.applies(x, weight.shape[0], weight.shape[1]):
                return fused.extension().deconv_amx(x, weight)  # AMX tiles (nets/deconv_amx)
            return F.conv_transpose2d(x, weight, None, 2, 1)
        conv = conv_amx.kernel_for(weight)  # AMX tiles (nets/conv_amx) where they apply
        return conv(x, weight) if conv else F.conv2d(x, weight, None, 2, 1)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g: Tensor):
        x, weight = ctx.saved_tensors
        g = g.to(x.dtype).contiguous(memory_format=torch.channels_last)
        gx = None
        if (
            ctx.needs_input_grad[0]
            and not ctx.transposed
            and deconv_amx.applies(g, weight.shape[0], weight.shape[1])
        ):  # the conv's input gradient is a transposed conv: AMX tiles (nets/deconv_amx)
            gx = fused.extension().deconv_amx(g, weight)
        elif ctx.needs_input_grad[0] and ctx.transposed and conv_amx.kernel_for(weight):
            gx = conv_amx.conv(g, weight)  # the transposed conv's input gradient is a conv
        elif ctx.needs_input_grad[0]:
            gx = torch.ops.aten.convolution_backward(
                g,
                x,
                weight,
                None,
                [2, 2],
                [1, 1],
                [1, 1],
                ctx.transposed,
                [0, 0],
                1,
                [True, False, False],
            )[0]
        gw = wgrad_amx.conv_weight_grad(g, x, ctx.transposed)  # AMX tiles (nets/wgrad_amx)
        if gw is not None:
            return gx, gw, None
        if ctx.transposed:  # weight [I, O, 4, 4]: the windows are over the output gradient
            gw = _rows(x).t().mm(patches(g))  # [I, 16 O]
            gw = gw.view(x.shape[1], 4, 4, g.shape[1]).permute(0, 3, 1, 2)
        else:  # weight [O, I, 4, 4]: the windows are over the input
            gw = _rows(g).t().mm(patches(x))  # [O, 16 I]
            gw = gw.view(g.shape[1], 4, 4, x.shape[1]).permute(0, 3, 1, 2)
        return gx, gw.contiguous(), None


def applies(x: Tensor) -> bool:
    """CPU bf16 autocast (or a bf16 input) with gradients on: the case this path is for."""
    if x.device.type != "cpu" or not torch.is_grad_enabled() or torch.compiler.is_compiling():
        return False
    if torch.is_autocast_enabled("cpu"):
        return torch.get_autocast_dtype("cpu") == torch.bfloat16
    return x.dtype == torch.bfloat16


def conv(x: Tensor, weight: Tensor, transposed: bool) -> Tensor:
    """k4 s2 p1 conv (or transposed conv) without bias in bf16 with the patch-GEMM weight
    gradient. x: [N, C, H, W] channels-last -> channels-last bf16 output."""
    x = x.to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
    with torch.autocast("cpu", enabled=False):
        return _PatchGradConv.apply(x, weight.to(torch.bfloat16), transposed)
