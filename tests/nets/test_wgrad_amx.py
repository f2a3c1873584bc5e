"""The bf16 k4 s2 p1 weight gradient by AMX tiles (nets/wgrad_amx.py) against fp64 ATen."""

import pytest
import torch

from s2hwm.nets import deconv_amx, fused, patch_grad, wgrad_amx

pytestmark = pytest.mark.skipif(
    not wgrad_amx.applies(
        torch.zeros(1, 32, 1, 1, dtype=torch.bfloat16), torch.zeros(1, 16, 2, 2).bfloat16()
    ),
    reason="AMX kernel not built or AMX not granted",
)


def _cl(*shape, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(*shape, generator=g).bfloat16().contiguous(memory_format=torch.channels_last)


def _wgrad(g: torch.Tensor, x: torch.Tensor, transposed: bool = False, fp64: bool = True):
    """ATen's weight gradient of conv2d (transposed: conv_transpose2d) for output gradient g
    and input x, in fp64 (exact sums of the bf16 products) or in x's dtype (oneDNN)."""
    cs, cl = (x.shape[1], g.shape[1]) if transposed else (g.shape[1], x.shape[1])
    if fp64:
        g, x = g.double(), x.double()
    w = torch.zeros(cs, cl, 4, 4, dtype=x.dtype)
    return torch.ops.aten.convolution_backward(
        g, x, w, None, [2, 2], [1, 1], [1, 1], transposed, [0, 0], 1, [False, True, False]
    )[1]


@pytest.mark.parametrize(
    "n, cs, cl, h, w",
    [
        (64, 64, 32, 8, 8),  # the encoder's 32 -> 64 conv, two groups of 32 images
        (33, 32, 16, 16, 16),  # 16 -> 32, a group and a tail of one image
        (70, 128, 64, 4, 4),  # the 4 x 4 side (patch_grad's layers)
        (37, 32, 16, 4, 3),  # odd sizes
        (300, 64, 16, 5, 7),  # two chunks of 256 images (partial sums) and odd sizes
        (5, 96, 48, 1, 1),  # 3 column blocks per tap, 3 x 2 cs blocks, fewer than 16 images
    ],
)
def test_kernel_is_the_weight_gradient_up_to_one_bf16_rounding(n, cs, cl, h, w):
    small, large = _cl(n, cs, h, w, seed=1), _cl(n, cl, 2 * h, 2 * w, seed=2)
    dw = fused.extension().wgrad_amx(small, large)
    assert dw.dtype == torch.bfloat16 and dw.shape == (cs, cl, 4, 4) and dw.is_contiguous()
    ref = _wgrad(small, large)  # exact sums of the bf16 products
    # fp32 sums of n h w products (their rounding ~K 2^-24 of the sum of magnitudes), then one
    # bf16 rounding: within half a bf16 step of the exact value plus the sums' rounding
    mag = _wgrad(small.abs(), large.abs())
    err = (dw.double() - ref).abs()
    bound = ref.abs() * 2.0**-8 * 1.0001 + mag * n * h * w * 2.0**-24
    assert (err <= bound).all(), (err - bound).max()
    # oneDNN's bf16 weight gradient is within the same bound
    assert ((_wgrad(small, large, fp64=False).double() - ref).abs() <= bound).all()


def test_transposed_conv_weight_gradient():
    """conv_transpose2d(x, W [I, O, 4, 4]): small = x, large = the output gradient."""
    x, g = _cl(40, 64, 8, 8, seed=3), _cl(40, 32, 16, 16, seed=4)
    ref = _wgrad(g, x, transposed=True)
    dw = wgrad_amx.weight_grad(x, g).double()
    assert ((dw - ref).abs() <= ref.abs() * 2.0**-8 * 1.0001 + 1e-6 * ref.abs().max()).all()


def test_kernel_same_bits_for_any_thread_count(with_threads):
    small, large = _cl(600, 64, 8, 8, seed=5), _cl(600, 32, 16, 16, seed=6)
    one = with_threads(1, lambda: fused.extension().wgrad_amx(small, large))
    assert torch.equal(one, with_threads(2, lambda: fused.extension().wgrad_amx(small, large)))


def test_kernel_errors_name_the_bad_input():
    ext = fused.extension()
    small, large = _cl(2, 32, 4, 4), _cl(2, 16, 8, 8)
    with pytest.raises(RuntimeError, match="bf16 .* channels-last"):
        ext.wgrad_amx(small.float(), large)
    with pytest.raises(RuntimeError, match="bf16 .* channels-last"):
        ext.wgrad_amx(small, large.contiguous())
    with pytest.raises(RuntimeError, match=r"large must be \[2, Cl, 8, 8\], got \[2, 16, 8, 6\]"):
        ext.wgrad_amx(small, _cl(2, 16, 8, 6))
    with pytest.raises(RuntimeError, match="unsupported channels Cs 16, Cl 16"):
        ext.wgrad_amx(_cl(2, 16, 4, 4), large)
    with pytest.raises(RuntimeError, match="unsupported channels Cs 32, Cl 24"):
        ext.wgrad_amx(small, _cl(2, 24, 8, 8))


def test_applies_only_to_bf16_and_supported_channels(monkeypatch):
    small, large = torch.zeros(1, 32, 2, 2), torch.zeros(1, 16, 4, 4)
    assert not wgrad_amx.applies(small, large)
    assert wgrad_amx.applies(small.bfloat16(), large.bfloat16())
    assert not wgrad_amx.applies(small[:, :16].bfloat16(), large.bfloat16())
    monkeypatch.setattr(wgrad_amx, "ENABLED", False)
    assert not wgrad_amx.applies(small.bfloat16(), large.bfloat16())


def test_conv_stacks_use_it_and_match_the_other_paths(monkeypatch, spy_extension, conv_stack_grads):
    """bf16 autocast, depth 16: the weight gradients of the encoder's 16 -> 32, 32 -> 64,
    64 -> 128 convs and the decoder's 128 -> 64, 64 -> 32, 32 -> 16 transposed convs run the
    kernel; the parameter gradients as with oneDNN and the patch GEMM, to bf16 precision."""
    calls = spy_extension("wgrad_amx", lambda s, l: (s.shape[1], l.shape[1]))
    assert patch_grad.applies(torch.zeros(1, dtype=torch.bfloat16, requires_grad=True))
    assert deconv_amx.ENABLED
    fast = conv_stack_grads(40)
    # (small channels, large channels): encoder (output grad, input), decoder (input, output grad)
    assert sorted(calls) == sorted([(32, 16), (64, 32), (128, 64), (128, 64), (64, 32), (32, 16)])
    calls.clear()
    monkeypatch.setattr(wgrad_amx, "ENABLED", False)
    slow = conv_stack_grads(40)
    assert calls == []
    for a, e in zip(fast[1], slow[1]):
        assert ((a - e).norm() / e.norm()).item() < 2e-2
