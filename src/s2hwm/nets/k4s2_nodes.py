"""Autograd nodes for a k4 s2 p1 conv / transposed conv whose transposed side runs a kernel.

The transposed conv (conv_transpose2d(x, w, None, 2, 1)) and the input gradient of the conv
(conv2d(x, w, None, 2, 1)) are the same op; `deconv16` (fp32, 16 channels) and `deconv_amx`
(bf16 AMX tiles) each have a kernel for it. These nodes run that kernel where the op occurs.
`kernel(t, w)` takes a channels-last t and the weight as the transposed conv reads it
([C, O, 4, 4]: a ConvTranspose2d's weight, or a Conv2d's [O, C, 4, 4] for its input
gradient). The other side (a forward conv, conv2d(t, w, None, 2, 1) with w [O, C, 4, 4]) runs
as the optional `conv_kernel(t, w)` (`conv_amx`), else oneDNN; the weight gradients as
`wgrad_amx` where it applies (bf16), else oneDNN.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor

from s2hwm.nets import wgrad_amx

Kernel = Callable[[Tensor, Tensor], Tensor]


def _weight_grad(g: Tensor, x: Tensor, weight: Tensor, transposed: bool) -> Tensor:
    gw = wgrad_amx.conv_weight_grad(g, x, transposed)
    if gw is not None:
        return gw
    return torch.ops.aten.convolution_backward(
        g, x, weight, None, [2, 2], [1, 1], [1, 1], transposed, [0, 0], 1, [False, True, False]
    )[1]


def _upstream(g: Tensor, x: Tensor) -> Tensor:
    return g.to(x.dtype).contiguous(memory_format=torch.channels_last)


class _Deconv(torch.autograd.Function):
    """conv_transpose2d(x, weight, None, 2, 1): forward by the kernel."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, kernel: Kernel, conv_kernel: Kernel | None):
        ctx.save_for_backward(x, weight)
        ctx.conv_kernel = conv_kernel
        return kernel(x, weight)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g: Tensor):
        x, weight = ctx.saved_tensors
        g = _upstream(g, x)
        gx = None
        if ctx.needs_input_grad[0]:
            conv = ctx.conv_kernel or (lambda t, w: F.conv2d(t, w, None, 2, 1))
            gx = conv(g, weight)
        gw = _weight_grad(g, x, weight, True) if ctx.needs_input_grad[1] else None
        return gx, gw, None, None


class _Conv(torch.autograd.Function):
    """conv2d(x, weight, None, 2, 1): the input gradient by the kernel."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, kernel: Kernel, conv_kernel: Kernel | None):
        ctx.save_for_backward(x, weight)
        ctx.kernel = kernel
        return conv_kernel(x, weight) if conv_kernel else F.conv2d(x, weight, None, 2, 1)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g: Tensor):
        x, weight = ctx.saved_tensors
        g = _upstream(g, x)
        gx = ctx.kernel(g, weight) if ctx.needs_input_grad[0] else None
        gw = _weight_grad(g, x, weight, False) if ctx.needs_input_grad[1] else None
        return gx, gw, None, None


def conv_transpose(
    x: Tensor, weight: Tensor, kernel: Kernel, conv_kernel: Kernel | None = None
) -> Tensor:
    """conv_transpose2d(x, weight, None, 2, 1) with the forward by kernel and the input
    gradient (a conv) by conv_kernel if given, else oneDNN."""
    return _Deconv.apply(x, weight, kernel, conv_kernel)


def conv(x: Tensor, weight: Tensor, kernel: Kernel, conv_kernel: Kernel | None = None) -> Tensor:
    """conv2d(x, weight, None, 2, 1) with the input gradient by kernel and the forward by
    conv_kernel if given, else oneDNN."""
    return _Conv.apply(x, weight, kernel, conv_kernel)
