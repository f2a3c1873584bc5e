"""The fp32 k4 s2 p1 transposed conv to 16 channels (nets/deconv16.py) against ATen."""

import pytest
import torch
import torch.nn.functional as F

from s2hwm.nets import deconv16, fused
from s2hwm.nets.layers import ConvDecoder, ConvEncoder

pytestmark = pytest.mark.skipif(
    not getattr(fused.extension(), "has_simd", False), reason="AVX-512 kernel not built"
)


def _cl(*shape, seed=0, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(*shape, generator=g) * scale).contiguous(memory_format=torch.channels_last)


def _rel(a, e):
    return ((a.double() - e).abs().max() / e.abs().max()).item()


def _against_aten(op, ref, x, w):
    """op(x, w) and its gradients of x and w against ref in fp64 (a random upstream)."""
    x, w = x.requires_grad_(), w.requires_grad_()
    y = op(x, w)
    assert y.is_contiguous(memory_format=torch.channels_last)
    g = torch.randn_like(y)
    y.backward(g)
    xr, wr = x.detach().double().requires_grad_(), w.detach().double().requires_grad_()
    yr = ref(xr, wr, None, 2, 1)
    yr.backward(g.double())
    assert y.shape == yr.shape and _rel(y.detach(), yr.detach()) < 1e-6
    assert _rel(x.grad, xr.grad) < 1e-5 and _rel(w.grad, wr.grad) < 1e-5


@pytest.mark.parametrize("n, cin, h", [(3, 32, 16), (2, 32, 5), (4, 64, 8), (2, 16, 1)])
def test_conv_transpose_and_its_gradients_are_atens(n, cin, h):
    x, w = _cl(n, cin, h, h), torch.randn(cin, 16, 4, 4) * 0.1
    assert deconv16.applies(x, w, 16)
    _against_aten(deconv16.conv_transpose, F.conv_transpose2d, x, w)


@pytest.mark.parametrize("n, cout, h", [(3, 32, 32), (2, 24, 10)])
def test_conv_input_gradient_by_the_kernel_is_atens(n, cout, h):
    x, w = _cl(n, 16, h, h, seed=1), torch.randn(cout, 16, 4, 4) * 0.1
    _against_aten(deconv16.conv, F.conv2d, x, w)


def test_applies_only_to_fp32_without_autocast_and_16_channels():
    x, w = _cl(2, 32, 4, 4), torch.randn(32, 16, 4, 4)
    assert deconv16.applies(x, w, 16)
    assert not deconv16.applies(x, w, 8)
    assert not deconv16.applies(x.contiguous(), w, 16)  # NCHW
    assert not deconv16.applies(x.bfloat16(), w, 16)
    with torch.autocast("cpu", torch.bfloat16):
        assert not deconv16.applies(x, w, 16)


def test_conv_stacks_use_it_and_match_the_oneDNN_path(monkeypatch):
    """depth 16: the encoder's 16 -> 32 conv and the decoder's 32 -> 16 transposed conv run
    through the kernel; loss and every parameter gradient as with oneDNN's ops."""
    torch.manual_seed(3)
    enc, dec = ConvEncoder(3, 16), ConvDecoder(64, 3, 16)
    obs = torch.randint(0, 256, (4, 3, 64, 64), dtype=torch.uint8)
    feat = torch.randn(4, 64)
    calls = []
    for name in ("conv", "conv_transpose"):
        real = getattr(deconv16, name)
        monkeypatch.setattr(deconv16, name, lambda *a, r=real, n=name: calls.append(n) or r(*a))

    def run(on):
        monkeypatch.setattr(deconv16, "ENABLED", on)
        enc.zero_grad(set_to_none=True)
        dec.zero_grad(set_to_none=True)
        loss = enc(obs).square().mean() + dec(feat).square().mean()
        loss.backward()
        grads = [p.grad.clone() for p in (*enc.parameters(), *dec.parameters())]
        return loss.detach(), grads

    fast, slow = run(True), run(False)
    assert sorted(calls) == ["conv", "conv_transpose"]
    torch.testing.assert_close(fast[0], slow[0], rtol=1e-5, atol=0)
    for a, e in zip(fast[1], slow[1]):
        assert ((a - e).norm() / e.norm()).item() < 1e-5
