"""The bf16 k4 s2 p1 conv by AMX tiles (nets/conv_amx.py) against fp64 ATen."""

import pytest
import torch
import torch.nn.functional as F

from s2hwm.nets import conv_amx, fused, patch_grad

pytestmark = pytest.mark.skipif(
    not conv_amx.kernel_supports(16, 32), reason="AMX kernel not built or AMX not granted"
)


def _cl(*shape, seed=0, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(*shape, generator=g) * scale
    return x.bfloat16().contiguous(memory_format=torch.channels_last)


@pytest.mark.parametrize(
    "n, cin, cout, h, w",
    [
        (3, 16, 32, 32, 32),  # the encoder's 16 -> 32 conv: rows of 16 output positions
        (37, 32, 64, 16, 16),  # 32 -> 64: one position in 16 images, groups and a tail of 5
        (5, 64, 128, 8, 8),  # 64 -> 128
        (3, 16, 16, 10, 6),  # 16 outputs (one column tile), odd output sizes
        (2, 32, 32, 64, 32),  # output rows of 16 positions, several blocks per row
        (17, 48, 32, 6, 8),  # 3 chunks per window row
        (1, 16, 32, 2, 2),
    ],
)
def test_kernel_is_the_conv_up_to_one_bf16_rounding(n, cin, cout, h, w):
    x = _cl(n, cin, h, w)
    wt = (torch.randn(cout, cin, 4, 4, generator=torch.Generator().manual_seed(1)) * 0.1).bfloat16()
    y = fused.extension().conv_amx(x, wt)
    assert y.dtype == torch.bfloat16 and y.shape == (n, cout, h // 2, w // 2)
    assert y.is_contiguous(memory_format=torch.channels_last)
    ref = F.conv2d(x.double(), wt.double(), None, 2, 1)  # exact sums of bf16 products
    mag = F.conv2d(x.double().abs(), wt.double().abs(), None, 2, 1)
    err = (y.double() - ref).abs()
    bound = ref.abs() * 2.0**-8 * 1.0001 + mag * 16 * cin * 2.0**-24
    assert (err <= bound).all(), (err - bound).max()
    one = F.conv2d(x, wt, None, 2, 1)  # oneDNN's bf16 conv: within the same bound
    assert ((one.double() - ref).abs() <= bound).all()


def test_kernel_same_bits_for_any_thread_count(with_threads):
    x, wt = _cl(37, 32, 16, 16), torch.randn(64, 32, 4, 4).bfloat16()
    one = with_threads(1, lambda: fused.extension().conv_amx(x, wt))
    assert torch.equal(one, with_threads(2, lambda: fused.extension().conv_amx(x, wt)))


def test_kernel_errors_name_the_bad_input():
    ext = fused.extension()
    x = _cl(2, 32, 8, 8)
    with pytest.raises(RuntimeError, match="bf16 .* channels-last"):
        ext.conv_amx(x.float(), torch.randn(64, 32, 4, 4).bfloat16())
    with pytest.raises(RuntimeError, match=r"weight must be \[Cout, Cin, 4, 4\] with Cin = 32"):
        ext.conv_amx(x, torch.randn(64, 16, 4, 4).bfloat16())
    with pytest.raises(RuntimeError, match="even sizes >= 2, got 7 x 8"):
        ext.conv_amx(_cl(2, 32, 7, 8), torch.randn(64, 32, 4, 4).bfloat16())
    with pytest.raises(RuntimeError, match="unsupported channels Cin 32, Cout 24"):
        ext.conv_amx(x, torch.randn(24, 32, 4, 4).bfloat16())
    assert not ext.conv_amx_supports(24, 32) and not ext.conv_amx_supports(32, 48)


def test_odd_maps_fall_back_to_onednn():
    x, wt = _cl(2, 32, 7, 9), torch.randn(64, 32, 4, 4).bfloat16()
    assert torch.equal(conv_amx.conv(x, wt), F.conv2d(x, wt, None, 2, 1))


def test_conv_stacks_use_it_and_match_the_onednn_path(monkeypatch, spy_extension, conv_stack_grads):
    """bf16 autocast, depth 16: the encoder's 16 -> 32, 32 -> 64 and 64 -> 128 convs and the
    input gradients of the decoder's 128 -> 64, 64 -> 32 and 32 -> 16 transposed convs (each
    a conv from the output's channels to the input's) run the kernel; the loss and every
    parameter gradient as with oneDNN's convs, to bf16 precision."""
    calls = spy_extension("conv_amx", lambda x, w: (w.shape[1], w.shape[0]))
    assert patch_grad.applies(torch.zeros(1, dtype=torch.bfloat16, requires_grad=True))
    fast = conv_stack_grads(20)
    # (Cin, Cout) of each conv: the encoder's three, then the decoder's input gradients
    assert sorted(calls) == sorted([(16, 32), (32, 64), (64, 128), (64, 128), (32, 64), (16, 32)])
    calls.clear()
    monkeypatch.setattr(conv_amx, "ENABLED", False)
    slow = conv_stack_grads(20)
    assert calls == []
    torch.testing.assert_close(fast[0], slow[0], rtol=1e-2, atol=0)
    for a, e in zip(fast[1], slow[1]):
        assert ((a - e).norm() / e.norm()).item() < 2e-2
