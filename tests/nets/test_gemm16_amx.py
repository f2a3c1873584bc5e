"""The posterior loop's per-step products by AMX tiles (csrc/gemm16_amx.h) against fp64."""

import pytest
import torch

from s2hwm.nets import fused

ext = fused.extension()
pytestmark = pytest.mark.skipif(
    ext is None or not hasattr(ext, "gemm16_amx"), reason="AMX kernel not built"
)
EMPTY = torch.empty(0)


@pytest.mark.parametrize(
    "b, k, n",
    [(16, 256, 768), (16, 256, 256), (16, 1024, 256), (16, 256, 1024), (5, 768, 256), (37, 64, 96)],
)
@pytest.mark.parametrize("extra", ["bias", "add", "none"])
def test_product_is_the_bf16_rounded_product_in_fp32(b, k, n, extra):
    g = torch.Generator().manual_seed(k + n)
    x, m = torch.randn(b, k, generator=g), torch.randn(n, k, generator=g).t()  # a strided m
    bias = torch.randn(n, generator=g) if extra == "bias" else EMPTY
    add = torch.randn(b, n, generator=g) if extra == "add" else EMPTY
    out = ext.gemm16_amx(x, m, bias, add)
    assert out.shape == (b, n) and out.dtype == torch.float32
    xb, mb = x.bfloat16().double(), m.bfloat16().double()  # the rounded operands
    ref = xb @ mb + (bias.double() if bias.numel() else 0) + (add.double() if add.numel() else 0)
    # fp32 sums of k products of bf16 values, then the fp32 additions
    bound = (xb.abs() @ mb.abs()) * k * 2.0**-24 * 2 + ref.abs() * 2.0**-23
    assert ((out.double() - ref).abs() <= bound).all()


def test_errors_name_the_bad_input():
    with pytest.raises(RuntimeError, match="multiples of 32, got 256 x 24"):
        ext.gemm16_amx(torch.randn(4, 256), torch.randn(256, 24), EMPTY, EMPTY)
    with pytest.raises(RuntimeError, match=r"x \[B, K\] contiguous and m \[K, N\], fp32"):
        ext.gemm16_amx(torch.randn(4, 128), torch.randn(256, 32), EMPTY, EMPTY)
