"""The weight gradient of a k4 s2 p1 conv / transposed conv in bf16 by AMX tile products.

oneDNN's bf16 weight gradients of the conv stacks' 16 -> 32 and 32 -> 64 channel layers (the
encoder's convs and the decoder's transposed convs) took 9-25 ms each in the update, bimodal
(~180-450 GFLOP/s), and the 4 x 4 side's patch GEMM (`patch_grad`) ~11 ms. `csrc/wgrad_amx.h`
computes the sum over positions as tile GEMMs with K running over 32 images at one position:
1024 images, 2 threads, 2.5-4.7 ms per layer (bench/README.md, Session 12). Same maths: bf16
products summed in fp32, one rounding to bf16 (oneDNN's bf16 weight gradient computes the same
sums in another order); the sums' order is fixed, so any thread count gives the same bits.
"""

from __future__ import annotations

import torch
from torch import Tensor

from s2hwm.nets import fused

# Switchable for benchmarks and tests (bench/fast_paths_ab.py: wgrad_amx).
ENABLED = True


def applies(small: Tensor, large: Tensor) -> bool:
    """Whether the kernel runs for these maps: bf16 CPU tensors, an AMX build, the small map's
    channels a multiple of 32 and the large map's a multiple of 16."""
    if not ENABLED or small.device.type != "cpu" or torch.compiler.is_compiling():
        return False
    if small.dtype != torch.bfloat16 or large.dtype != torch.bfloat16:
        return False
    ext = fused.extension()
    if ext is None or not hasattr(ext, "wgrad_amx"):
        return False
    return bool(ext.wgrad_amx_supports(small.shape[1], large.shape[1]))


def conv_weight_grad(g: Tensor, x: Tensor, transposed: bool) -> Tensor | None:
    """The weight gradient of conv2d(x, W, None, 2, 1) (transposed: conv_transpose2d) for
    output gradient g, by the kernel; None where it does not apply (the caller's fallback runs).
    The stride side is the small map: g for a conv, x for a transposed conv."""
    small, large = (x, g) if transposed else (g, x)
    return weight_grad(small, large) if applies(small, large) else None


def weight_grad(small: Tensor, large: Tensor) -> Tensor:
    """dW[cs, cl, ky, kx] = sum over (n, y, x) of small[n, cs, y, x] large[n, cl, 2y + ky - 1,
    2x + kx - 1] (zero outside the map), in bf16 (callers check `applies`).

    small [N, Cs, h, w], large [N, Cl, 2h, 2w] -> [Cs, Cl, 4, 4]. For conv2d(x, W [O, I, 4, 4],
    stride 2, padding 1) pass (output gradient, x); for conv_transpose2d(x, W [I, O, 4, 4]) pass
    (x, output gradient).
    """
    cl = torch.channels_last
    return fused.extension().wgrad_amx(
        small.contiguous(memory_format=cl), large.contiguous(memory_format=cl)
    )
