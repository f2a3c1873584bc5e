"""The bf16 k4 s2 p1 transposed conv by AMX tiles (nets/deconv_amx.py) against fp64 ATen."""

import pytest
import torch
import torch.nn.functional as F

from s2hwm.nets import deconv_amx, fused, patch_grad

pytestmark = pytest.mark.skipif(
    not deconv_amx.kernel_supports(16, 16), reason="AMX kernel not built or AMX not granted"
)


def _cl(*shape, seed=0, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(*shape, generator=g) * scale
    return x.bfloat16().contiguous(memory_format=torch.channels_last)


def _bf16_step(e: torch.Tensor) -> torch.Tensor:
    """Half a bf16 step at each value of e (the rounding bound of a bf16 output)."""
    return e.abs().clamp_min(1e-30) * 2.0**-8


@pytest.mark.parametrize(
    "n, cin, cout, h, w",
    [
        (3, 128, 64, 4, 4),  # the decoder's first transposed conv
        (5, 64, 32, 8, 8),
        (2, 32, 16, 16, 16),  # rows of 16 positions
        (2, 16, 16, 32, 32),
        (3, 48, 32, 4, 4),  # chunks per window row: 3
        (2, 32, 64, 5, 7),  # odd sizes: the last block runs past the image
        (1, 16, 32, 1, 1),
        (2, 32, 16, 16, 48),  # W a multiple of 16 > 16
        (37, 64, 32, 8, 8),  # groups of 16 images and a tail of 5
    ],
)
def test_kernel_is_the_transposed_conv_up_to_one_bf16_rounding(n, cin, cout, h, w):
    x = _cl(n, cin, h, w)
    wt = torch.randn(cin, cout, 4, 4, generator=torch.Generator().manual_seed(1)) * 0.1
    wt = wt.bfloat16()
    y = fused.extension().deconv_amx(x, wt)
    assert y.dtype == torch.bfloat16 and y.shape == (n, cout, 2 * h, 2 * w)
    assert y.is_contiguous(memory_format=torch.channels_last)
    ref = F.conv_transpose2d(x.double(), wt.double(), None, 2, 1)  # exact sums of bf16 products
    # fp32 sums of K products (their rounding ~K 2^-24 of the sum of magnitudes), then one bf16
    # rounding: within half a bf16 step of the exact value, plus the fp32 sums' rounding
    mag = F.conv_transpose2d(x.double().abs(), wt.double().abs(), None, 2, 1)
    err = (y.double() - ref).abs()
    bound = _bf16_step(ref) * 1.0001 + mag * 4 * cin * 2.0**-24
    assert (err <= bound).all(), (err - bound).max()
    # and oneDNN's bf16 transposed conv is within the same bound of the exact values
    one = F.conv_transpose2d(x, wt, None, 2, 1)
    assert ((one.double() - ref).abs() <= bound).all()


def test_cached_stores_give_the_same_bits():
    """set_deconv_amx_stream(False) (a benchmark switch: cached instead of streaming stores)."""
    ext = fused.extension()
    x, wt = _cl(3, 32, 16, 16), torch.randn(32, 16, 4, 4).bfloat16()
    streamed = ext.deconv_amx(x, wt)
    try:
        ext.set_deconv_amx_stream(False)
        cached = ext.deconv_amx(x, wt)
    finally:
        ext.set_deconv_amx_stream(True)
    assert torch.equal(streamed, cached)


def test_kernel_same_bits_for_any_thread_count(with_threads):
    x, wt = _cl(37, 64, 8, 8), torch.randn(64, 32, 4, 4).bfloat16()
    one = with_threads(1, lambda: fused.extension().deconv_amx(x, wt))
    assert torch.equal(one, with_threads(2, lambda: fused.extension().deconv_amx(x, wt)))


def test_kernel_errors_name_the_bad_input():
    ext = fused.extension()
    x = _cl(2, 32, 4, 4)
    with pytest.raises(RuntimeError, match="bf16 .* channels-last"):
        ext.deconv_amx(x.float(), torch.randn(32, 16, 4, 4).bfloat16())
    with pytest.raises(RuntimeError, match="weight must be \\[Cin, Cout, 4, 4\\] with Cin = 32"):
        ext.deconv_amx(x, torch.randn(16, 16, 4, 4).bfloat16())
    with pytest.raises(RuntimeError, match="unsupported channels Cin 32, Cout 24"):
        ext.deconv_amx(x, torch.randn(32, 24, 4, 4).bfloat16())
    assert not ext.deconv_amx_supports(24, 16) and not ext.deconv_amx_supports(32, 48)


def test_applies_only_under_bf16():
    x = torch.randn(2, 32, 4, 4).contiguous(memory_format=torch.channels_last)
    assert not deconv_amx.applies(x, 32, 16)
    assert deconv_amx.applies(x.bfloat16(), 32, 16)
    with torch.autocast("cpu", torch.bfloat16):
        assert deconv_amx.applies(x, 32, 16)
        assert not deconv_amx.applies(x, 32, 8)


def test_autograd_nodes_match_onednn_ops():
    """conv_transpose / conv: values and the gradients of input and weight as oneDNN's bf16
    ops under autocast give them (the same bf16 roundings; sums in another order)."""
    torch.manual_seed(0)
    for op, ref, x_shape, w_shape in (
        (deconv_amx.conv_transpose, F.conv_transpose2d, (4, 64, 8, 8), (64, 32, 4, 4)),
        (deconv_amx.conv, F.conv2d, (4, 32, 16, 16), (64, 32, 4, 4)),
    ):
        x0 = torch.randn(*x_shape).contiguous(memory_format=torch.channels_last)
        w0 = torch.randn(*w_shape) * 0.1
        outs = []
        for fast in (True, False):
            x, w = x0.clone().requires_grad_(), w0.clone().requires_grad_()
            with torch.autocast("cpu", torch.bfloat16):
                y = op(x, w) if fast else ref(x, w, None, 2, 1)
            g = torch.randn(y.shape, generator=torch.Generator().manual_seed(5))
            y.float().backward(g)
            outs.append((y.float(), x.grad, w.grad))
        for a, e in zip(*outs):
            assert ((a - e).norm() / e.norm()).item() < 1e-2  # bf16 steps apart, not more


def test_conv_stacks_use_it_and_match_the_onednn_path(monkeypatch, spy_extension, conv_stack_grads):
    """bf16 autocast, depth 16: the decoder's three transposed convs and the encoder's input
    gradients (16 -> 32, 32 -> 64 and, through patch_grad, 64 -> 128) run the kernel; the loss
    and every parameter gradient as with oneDNN's ops, to bf16 precision."""
    calls = spy_extension("deconv_amx", lambda x, w: tuple(w.shape))
    assert patch_grad.applies(torch.zeros(1, dtype=torch.bfloat16, requires_grad=True))
    fast = conv_stack_grads(4)
    # decoder 128 -> 64 (patch_grad), 64 -> 32, 32 -> 16; encoder input grads (weights [O, I])
    assert sorted(calls) == sorted(
        [
            (128, 64, 4, 4),
            (64, 32, 4, 4),
            (32, 16, 4, 4),
            (128, 64, 4, 4),
            (64, 32, 4, 4),
            (32, 16, 4, 4),
        ]
    )
    calls.clear()
    monkeypatch.setattr(deconv_amx, "ENABLED", False)
    slow = conv_stack_grads(4)
    assert calls == []
    torch.testing.assert_close(fast[0], slow[0], rtol=1e-2, atol=0)
    for a, e in zip(fast[1], slow[1]):
        assert ((a - e).norm() / e.norm()).item() < 2e-2
