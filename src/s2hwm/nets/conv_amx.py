"""The k4 s2 p1 conv in bf16 by AMX tile products (CPU, bf16 autocast).

The encoder's 16 -> 32, 32 -> 64 and 64 -> 128 convs and, as the same op, the input gradients
of the decoder's transposed convs ran as oneDNN's forward conv, 8-10 ms per layer for 1024
images at 2 threads in the update. `csrc/conv_amx.h` computes each image's GEMM [positions,
16 Cin] x [16 Cin, Cout] with its A tiles read straight from the padded channels-last image
(bench/README.md, Session 12). Same maths: bf16 products summed in fp32, one rounding to bf16
(oneDNN's bf16 conv computes the same, its sums in another order).
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor

from s2hwm.nets import fused

# Switchable for benchmarks and tests (bench/fast_paths_ab.py: conv_amx).
ENABLED = True


def kernel_supports(in_channels: int, out_channels: int) -> bool:
    """Whether the extension has the kernel (an AMX build, AMX granted) for these channels:
    in_channels a multiple of 16, out_channels 16 or a multiple of 32."""
    if not ENABLED:
        return False
    ext = fused.extension()
    if ext is None or not hasattr(ext, "conv_amx"):
        return False
    return bool(ext.conv_amx_supports(in_channels, out_channels))


def kernel_for(weight: Tensor):
    """`conv` where the kernel runs conv2d(., weight, None, 2, 1) for weight [O, C, 4, 4], else
    None (the caller keeps oneDNN)."""
    return conv if kernel_supports(weight.shape[1], weight.shape[0]) else None


def conv(x: Tensor, weight: Tensor) -> Tensor:
    """conv2d(x, weight, None, 2, 1) for bf16 channels-last x [N, C, H, W] and weight
    [O, C, 4, 4] (callers check `kernel_supports(C, O)`) -> [N, O, H/2, W/2] bf16
    channels-last; odd H or W run oneDNN. No autograd: the nodes of `k4s2_nodes` and
    `patch_grad` call it."""
    if x.shape[2] % 2 or x.shape[3] % 2:
        return F.conv2d(x, weight, None, 2, 1)
    return fused.extension().conv_amx(x, weight)
