"""The k4 s2 p1 transposed conv to 16 channels by an AVX-512 kernel (fp32, CPU).

oneDNN's fp32 transposed conv is slowest on the small-channel side of the conv stacks: the
image decoder's 32 -> 16 channel layer (16 x 16 -> 32 x 32) and, as the same op, the input
gradient of the encoder's 16 -> 32 channel conv (1024 images, 2 threads, heap reuse on:
oneDNN ~25 ms, `csrc/deconv.h` ~17 ms; bench/README.md, Session 10). The kernel computes the
four output phases of each input window as vectors of the 16 output channels and stores them
straight into the channels-last output. Same sums in another order (fp32). Only these two uses,
only in fp32 without autocast (bf16 keeps oneDNN's AMX kernels, which are faster).
"""

from __future__ import annotations

import torch
from torch import Tensor

from s2hwm.nets import fused, k4s2_nodes

# The two uses, switchable for benchmarks (bench/fast_paths_ab.py: deconv16).
ENABLED = True


def applies(x: Tensor, weight: Tensor, out_channels: int) -> bool:
    """fp32 CPU without autocast, an AVX-512 build, channels-last x, no bias, and 16 output
    channels on the transposed side."""
    ext = fused.extension()
    return (
        ENABLED
        and x.device.type == "cpu"
        and x.dtype == torch.float32
        and weight.dtype == torch.float32
        and not torch.is_autocast_enabled("cpu")
        and not torch.compiler.is_compiling()
        and out_channels == 16
        and x.is_contiguous(memory_format=torch.channels_last)
        and getattr(ext, "has_simd", False)
        and hasattr(ext, "deconv16")
    )


def _transposed(g: Tensor, weight: Tensor) -> Tensor:
    """conv_transpose2d(g, weight, stride 2, padding 1) for weight [C, 16, 4, 4]."""
    return fused.extension().deconv16(g.contiguous(memory_format=torch.channels_last), weight)


def conv_transpose(x: Tensor, weight: Tensor) -> Tensor:
    """conv_transpose2d(x, weight, None, 2, 1) for weight [C, 16, 4, 4] (callers check
    `applies(x, weight, 16)`). [N, C, H, W] -> [N, 16, 2H, 2W] channels-last"""
    return k4s2_nodes.conv_transpose(x, weight, _transposed)


def conv(x: Tensor, weight: Tensor) -> Tensor:
    """conv2d(x, weight, None, 2, 1) for weight [O, 16, 4, 4], its input gradient by the
    kernel (callers check `applies(x, weight, 16)`). [N, 16, H, W] -> [N, O, H/2, W/2]"""
    return k4s2_nodes.conv(x, weight, _transposed)
