"""nets/patch_grad.py: k4 s2 p1 convs with the weight gradient as one GEMM over patches."""

import pytest
import torch
import torch.nn.functional as F

from s2hwm.nets import deconv_amx, patch_grad
from s2hwm.nets.layers import ConvDecoder, ConvEncoder


def test_patches_are_the_conv_windows():
    torch.manual_seed(0)
    x = torch.randn(2, 5, 8, 8).contiguous(memory_format=torch.channels_last)
    w = torch.randn(7, 5, 4, 4)
    # conv = patches x weight as (ky, kx, c) rows
    rows = patch_grad.patches(x) @ w.permute(0, 2, 3, 1).reshape(7, -1).t()  # [2*16, 7]
    want = F.conv2d(x, w, None, 2, 1).permute(0, 2, 3, 1).reshape(-1, 7)
    torch.testing.assert_close(rows, want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("shape", [(3, 64, 8, 8), (2, 5, 6, 10)])
def test_patches_kernel_is_the_strided_view(dtype, shape, monkeypatch):
    """The C++ row copies (conv_patches) give the padded map's strided windows exactly."""
    from s2hwm.nets import fused

    x = torch.randn(*shape).to(dtype).contiguous(memory_format=torch.channels_last)
    got = patch_grad.patches(x)
    monkeypatch.setattr(fused, "extension", lambda: None)
    want = patch_grad.patches(x)
    assert got.shape == want.shape == (shape[0] * shape[2] * shape[3] // 4, 16 * shape[1])
    assert torch.equal(got, want)


@pytest.mark.parametrize("amx", [False, True])
@pytest.mark.parametrize("transposed", [False, True])
def test_same_output_and_gradients_as_onednn_under_bf16(transposed, amx, monkeypatch):
    """amx False: the forward and input gradient are oneDNN's own; amx True (where the AMX
    kernel runs): its transposed side (the decoder's forward, the encoder's input gradient) is
    nets/deconv_amx's kernel, the same bf16 roundings of sums in another order."""
    if amx and not deconv_amx.kernel_supports(16, 16):
        pytest.skip("AMX kernel not built or AMX not granted")
    monkeypatch.setattr(deconv_amx, "ENABLED", amx)
    torch.manual_seed(1)
    i, o, h = (128, 64, 4) if transposed else (64, 128, 8)
    x0 = torch.randn(6, i, h, h).contiguous(memory_format=torch.channels_last)
    w0 = torch.randn(i, o, 4, 4) if transposed else torch.randn(o, i, 4, 4)
    w0 = w0 * 0.1
    out = []
    for fn in (
        lambda x, w: patch_grad.conv(x, w, transposed),
        lambda x, w: (F.conv_transpose2d if transposed else F.conv2d)(x, w, None, 2, 1),
    ):
        x, w = x0.clone().requires_grad_(), w0.clone().requires_grad_()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            y = fn(x, w)
        y.float().square().sum().backward()
        out.append((y.detach().float(), x.grad, w.grad))
    (y_p, gx_p, gw_p), (y_r, gx_r, gw_r) = out
    assert y_p.shape == y_r.shape
    if amx:  # bf16 outputs one rounding step apart at most, in a few elements
        kernel_side, other = (y_p, y_r) if transposed else (gx_p, gx_r)
        assert ((kernel_side - other).abs() <= other.abs() * 2.0**-7 + 1e-6).all()
        assert ((kernel_side != other).float().mean() < 0.01).item()
        if transposed:  # oneDNN's input gradient, of an upstream 2 y a few roundings apart
            assert ((gx_p - gx_r).norm() / gx_r.norm()).item() < 1e-3
        else:
            torch.testing.assert_close(y_p, y_r, rtol=0, atol=0)  # oneDNN's forward
    else:
        torch.testing.assert_close(y_p, y_r, rtol=0, atol=0)  # the same oneDNN forward
        torch.testing.assert_close(gx_p, gx_r, rtol=0, atol=0)  # the same oneDNN input gradient
    assert gw_p.dtype == torch.float32
    assert ((gw_p - gw_r).norm() / gw_r.norm()).item() < 1e-4  # fp32 sums, one bf16 rounding


def test_applies_only_to_cpu_bf16_with_gradients():
    x = torch.randn(2, 3, 8, 8)
    assert not patch_grad.applies(x)  # fp32
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert patch_grad.applies(x)
        with torch.no_grad():
            assert not patch_grad.applies(x)
    assert patch_grad.applies(x.bfloat16())


def test_conv_stacks_use_it_at_their_4x4_side_under_bf16(monkeypatch):
    calls = []
    real = patch_grad.conv

    def spy(x, w, transposed):
        calls.append((x.shape[-1], transposed))
        return real(x, w, transposed)

    monkeypatch.setattr(patch_grad, "conv", spy)
    enc, dec = ConvEncoder(3, 4), ConvDecoder(16, 3, 4)
    obs = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8)
    enc(obs)
    dec(torch.randn(2, 16))
    assert calls == []  # fp32: oneDNN throughout
    with torch.autocast("cpu", dtype=torch.bfloat16):
        enc(obs)
        dec(torch.randn(2, 16))
    assert calls == [(8, False), (4, True)]
