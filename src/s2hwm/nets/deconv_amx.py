"""The k4 s2 p1 transposed conv in bf16 by AMX tile products (CPU, bf16 autocast).

oneDNN runs the conv stacks' transposed convs (the image decoder's 128 -> 64 -> 32 -> 16
channel layers, and as the same op the input gradients of the encoder's 16 -> 32 -> 64 -> 128
convs) with its strided kernel, at about half the speed of its forward conv of the same FLOPs.
`csrc/deconv_amx.h` computes the four output phases as tile GEMMs straight from the padded
channels-last input: 1024 images, 2 threads, 3.1 / 2.7 / 3.3 ms against oneDNN's 5.9 / 5.9 /
8.7 ms (bench/README.md, Session 11). Same maths: bf16 products summed in fp32, one rounding
to bf16 (oneDNN's bf16 conv does the same, its sums in another order). The forward convs and
the weight gradients run as `conv_amx` and `wgrad_amx` where those apply.
"""

from __future__ import annotations

import torch
from torch import Tensor

from s2hwm.nets import conv_amx, fused, k4s2_nodes

# Switchable for benchmarks and tests (bench/fast_paths_ab.py: deconv_amx).
ENABLED = True


def applies(x: Tensor, in_channels: int, out_channels: int) -> bool:
    """CPU bf16 autocast (or bf16 x) with an AMX build, and sizes the kernel runs: the
    transposed side's in_channels a multiple of 16, out_channels 16 or a multiple of 32."""
    if not ENABLED or x.device.type != "cpu" or torch.compiler.is_compiling():
        return False
    if torch.is_autocast_enabled("cpu"):
        if torch.get_autocast_dtype("cpu") != torch.bfloat16:
            return False
    elif x.dtype != torch.bfloat16:
        return False
    return kernel_supports(in_channels, out_channels)


def kernel_supports(in_channels: int, out_channels: int) -> bool:
    """Whether the extension has the kernel (an AMX build, AMX granted) for these channels."""
    ext = fused.extension()
    if ext is None or not hasattr(ext, "deconv_amx"):
        return False
    return bool(ext.deconv_amx_supports(in_channels, out_channels))


def _kernel(t: Tensor, weight: Tensor) -> Tensor:
    return fused.extension().deconv_amx(t, weight)


def _bf16(x: Tensor, weight: Tensor) -> tuple[Tensor, Tensor]:
    return x.to(torch.bfloat16).contiguous(memory_format=torch.channels_last), weight.to(
        torch.bfloat16
    )


def conv_transpose(x: Tensor, weight: Tensor) -> Tensor:
    """conv_transpose2d(x, weight, None, 2, 1) for weight [C, O, 4, 4] in bf16 (callers check
    `applies(x, C, O)`). [N, C, H, W] -> [N, O, 2H, 2W] bf16 channels-last"""
    x, w = _bf16(x, weight)
    conv = conv_amx.kernel_for(w)
    with torch.autocast("cpu", enabled=False):
        return k4s2_nodes.conv_transpose(x, w, _kernel, conv)


def conv(x: Tensor, weight: Tensor) -> Tensor:
    """conv2d(x, weight, None, 2, 1) for weight [O, C, 4, 4] in bf16, its input gradient by
    the kernel (callers check `applies(x, O, C)`: the transposed op maps O channels to C).
    [N, C, H, W] -> [N, O, H/2, W/2] bf16 channels-last"""
    x, w = _bf16(x, weight)
    conv = conv_amx.kernel_for(w)
    with torch.autocast("cpu", enabled=False):
        return k4s2_nodes.conv(x, w, _kernel, conv)
