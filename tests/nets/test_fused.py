"""The fused LayerNorm + SiLU kernel (nets/fused.py) against the ATen ops it replaces."""

import pytest
import torch
import torch.nn.functional as F

from s2hwm.nets import fused
from s2hwm.nets.layers import ConvDecoder, ConvEncoder

pytestmark = pytest.mark.skipif(fused.extension() is None, reason="extension not built")


def _grads(fn, x, w, b, g):
    x, w, b = (t.detach().clone().requires_grad_() for t in (x, w, b))
    y = fn(x, w, b)
    y.backward(g.to(y.dtype))
    return y.detach().float(), x.grad.float(), w.grad, b.grad


@pytest.mark.parametrize("channels", [16, 24, 128])
@pytest.mark.parametrize("silu", [True, False])
def test_layer_norm_act_matches_aten_fp32(channels, silu):
    torch.manual_seed(0)
    x = torch.randn(3000, channels) * 2 + 0.5
    w, b = torch.rand(channels) + 0.5, torch.randn(channels)
    g = torch.randn(3000, channels)

    def ref(x, w, b):
        y = F.layer_norm(x, (channels,), w, b, 1e-3)
        return F.silu(y) if silu else y

    got = _grads(lambda x, w, b: fused.layer_norm_act(x, w, b, 1e-3, silu), x, w, b, g)
    want = _grads(ref, x, w, b, g)
    for a, e in zip(got[:2], want[:2]):  # y, dx
        torch.testing.assert_close(a, e, rtol=1e-5, atol=2e-5)
    for a, e in zip(got[2:], want[2:]):  # dw, db: sums over 3000 rows (fp64 vs fp32 sums)
        torch.testing.assert_close(a, e, rtol=1e-4, atol=1e-4)


def test_layer_norm_act_bf16_rounds_once():
    torch.manual_seed(1)
    x = (torch.randn(2000, 32) * 3).bfloat16()
    w, b = torch.rand(32) + 0.5, torch.randn(32)
    g = torch.randn(2000, 32).bfloat16()
    got = _grads(lambda x, w, b: fused.layer_norm_act(x, w, b, 1e-3, True), x, w, b, g)
    # reference in fp32 from the same bf16 input and output gradient
    want = _grads(
        lambda x, w, b: F.silu(F.layer_norm(x.float(), (32,), w, b, 1e-3)), x, w, b, g.float()
    )
    assert got[0].dtype == torch.float32
    for a, e in zip(got, want):
        torch.testing.assert_close(a, e, rtol=1e-2, atol=1e-2)


@pytest.fixture
def scalar_loops():
    """Runs fn with the extension's AVX-512 row blocks off, then turns them back on."""
    ext = fused.extension()

    def run(fn):
        ext.set_simd(False)
        try:
            return fn()
        finally:
            ext.set_simd(True)

    return run


@pytest.mark.skipif(
    fused.extension() is None or not fused.extension().has_simd, reason="no AVX-512 build"
)
@pytest.mark.parametrize("channels", [16, 32, 64, 128, 256])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("silu", [True, False])
def test_layer_norm_act_simd_blocks_equal_the_scalar_loops(channels, dtype, silu, scalar_loops):
    """The 16-row AVX-512 blocks (ln_act_avx512.h) compute what the scalar loops compute: same
    statistics, outputs and gradients up to the order of the additions within a row (one bf16
    rounding step at most); 1000 rows leave an 8-row tail for the scalar loop; a NaN row stays
    NaN in its own row only."""
    torch.manual_seed(channels)
    M = 1000
    x = (torch.randn(M, channels) * 2 + 0.5).to(dtype)
    x[37, 3] = float("nan")
    w, b = torch.rand(channels) + 0.5, torch.randn(channels)
    gy = torch.randn(M, channels).to(dtype)
    ext = fused.extension()

    def run():
        y, mean, rstd = ext.forward(x, w, b, 1e-3, silu)
        gx, gw, gb = ext.backward(gy, x, w, b, mean, rstd, silu)
        return y, mean, rstd, gx, gw, gb

    got = run()
    want = scalar_loops(run)
    for t in got[:4]:  # the NaN row is NaN in y, mean, rstd, gx, and no other row is
        assert torch.isnan(t[37]).all()
        assert not torch.isnan(torch.cat([t[:37], t[38:]])).any()
    ok = torch.ones(M, dtype=torch.bool)
    ok[37] = False
    tol = {"rtol": 1e-5, "atol": 1e-5} if dtype == torch.float32 else {"rtol": 8e-3, "atol": 8e-3}
    torch.testing.assert_close(got[1][ok], want[1][ok], rtol=1e-6, atol=1e-6)  # mean
    torch.testing.assert_close(got[2][ok], want[2][ok], rtol=1e-5, atol=1e-6)  # rstd
    for a, e in ((got[0], want[0]), (got[3], want[3])):  # y, gx
        torch.testing.assert_close(a[ok].float(), e[ok].float(), **tol)
    if dtype == torch.bfloat16:  # the same bf16 rounding: nearly all outputs bitwise equal
        assert (got[0][ok] == want[0][ok]).float().mean() > 0.99
    x_ok, gy_ok = x[ok], gy[ok]  # weight / bias gradients without the NaN row
    y, mean, rstd = ext.forward(x_ok, w, b, 1e-3, silu)
    gw, gb = ext.backward(gy_ok, x_ok, w, b, mean, rstd, silu)[1:]
    y2, mean2, rstd2 = scalar_loops(lambda: ext.forward(x_ok, w, b, 1e-3, silu))
    gw2, gb2 = scalar_loops(lambda: ext.backward(gy_ok, x_ok, w, b, mean2, rstd2, silu))[1:]
    torch.testing.assert_close(gw, gw2, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(gb, gb2, rtol=1e-4, atol=1e-4)


@pytest.mark.skipif(
    fused.extension() is None or not fused.extension().has_simd, reason="no AVX-512 build"
)
@pytest.mark.parametrize("channels", [16, 256])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_layer_norm_act_simd_sigmoid_at_extreme_inputs(channels, dtype, scalar_loops):
    """LayerNorm + SiLU with pre-activations far beyond +-87 (a large weight): finite outputs
    and gradients, equal to the scalar loops' within one rounding step (the SIMD sigmoids'
    exp saturation: e^-z must stay finite where the reciprocal's Newton step would give NaN)."""
    torch.manual_seed(5)
    x = torch.randn(512, channels).to(dtype)
    w, b = torch.full((channels,), 60.0), torch.zeros(channels)
    gy = torch.randn(512, channels).to(dtype)
    ext = fused.extension()

    def run():
        y, mean, rstd = ext.forward(x, w, b, 1e-3, True)
        return (y, *ext.backward(gy, x, w, b, mean, rstd, True))

    got, want = run(), scalar_loops(run)
    for a, e in zip(got, want):
        assert torch.isfinite(a.float()).all()
        torch.testing.assert_close(a.float(), e.float(), rtol=1e-2, atol=1e-2)


def test_conv_stacks_same_loss_and_gradients(monkeypatch):
    torch.manual_seed(0)
    enc, dec = ConvEncoder(3, 8), ConvDecoder(64, 3, 8)
    obs = torch.randint(0, 256, (6, 3, 64, 64), dtype=torch.uint8)
    feat = torch.randn(6, 64)
    from s2hwm.nets.layers import pixels

    def run():
        enc.zero_grad(set_to_none=True)
        dec.zero_grad(set_to_none=True)
        t = pixels(obs)
        loss = enc.encode_pixels(t).square().mean() + F.mse_loss(dec(feat), t, reduction="sum")
        loss.backward()
        params = list(enc.parameters()) + list(dec.parameters())
        return loss.detach(), [p.grad.clone() for p in params]

    loss_f, grads_f = run()
    monkeypatch.setattr(fused, "_EXT", None)  # ATen path
    loss_a, grads_a = run()
    torch.testing.assert_close(loss_f, loss_a, rtol=1e-5, atol=1e-5)
    for a, e in zip(grads_f, grads_a):  # float rounding only: tiny relative to the gradient
        assert ((a - e).norm() / e.norm()).item() < 1e-5


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_squared_error_sum_matches_mse_loss(dtype):
    torch.manual_seed(2)
    from s2hwm.nets.layers import pixels

    target = pixels(torch.randint(0, 256, (8, 3, 64, 64), dtype=torch.uint8))
    pred0 = (torch.randn(8, 3, 64, 64) * 0.3).contiguous(memory_format=torch.channels_last)
    pred0 = pred0.to(dtype)
    out = []
    for fn in (fused.squared_error_sum, lambda p, t: F.mse_loss(p.float(), t, reduction="sum")):
        pred = pred0.clone().requires_grad_()
        loss = fn(pred, target) / 8
        loss.backward()
        out.append((loss.detach(), pred.grad))
    (loss_f, grad_f), (loss_a, grad_a) = out
    torch.testing.assert_close(loss_f, loss_a, rtol=1e-5, atol=0)
    assert grad_f.dtype == dtype and grad_f.stride() == grad_a.stride()
    torch.testing.assert_close(grad_f.float(), grad_a.float(), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("rows", [16, 2048])
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32])
def test_mlp_norm_act_fused_for_bf16_above_threshold(rows, dtype, monkeypatch):
    """MLP hidden layers (Norm.act): the fused kernel for bf16 from FUSE_MIN_ROWS rows, ATen
    below and for fp32. Under bf16 its outputs and gradients are as close to the fp32 values
    as ATen's (closer for the norm parameters: fp64 sums instead of bf16 ones)."""
    from s2hwm.nets import layers
    from s2hwm.nets.layers import MLP

    torch.manual_seed(0)
    mlp = MLP([40], 256, 2, out=5)
    x = torch.randn(rows, 40)
    calls = []
    real = layers.layer_norm_act
    monkeypatch.setattr(layers, "layer_norm_act", lambda *a: calls.append(1) or real(*a))

    def run(bf16):
        mlp.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            y = mlp(x)
        y.float().square().sum().backward()
        return [y.detach().float()] + [p.grad.clone() for p in mlp.parameters()]

    got = run(dtype == torch.bfloat16)
    fused_on = rows >= layers.FUSE_MIN_ROWS and dtype == torch.bfloat16
    assert len(calls) == (2 if fused_on else 0)
    monkeypatch.setattr(layers, "FUSE_MIN_ROWS", 10**9)  # ATen path
    aten = run(dtype == torch.bfloat16)
    exact = run(False)
    for g, a, e in zip(got, aten, exact):
        err_g, err_a = ((g - e).norm() / e.norm()).item(), ((a - e).norm() / e.norm()).item()
        if dtype == torch.float32:
            assert err_g == err_a == 0.0  # fp32: the same ATen ops
        else:
            assert err_g < 0.01 and err_g <= err_a * 1.2 + 1e-3


@pytest.mark.parametrize("channels", [3, 4, 2])
def test_decoder_phases_loss_equals_transposed_conv_loss(channels):
    """ConvDecoder.phases + squared_error_phases = decoder image + MSE sum: same loss and the
    same gradients for every decoder parameter (float rounding only)."""
    from s2hwm.nets.layers import pixels

    torch.manual_seed(channels)
    dec = ConvDecoder(64, channels, 8)
    with torch.no_grad():
        dec.deconvs[3].bias.normal_()  # a non-zero bias, so its 4-fold use is checked
    feat = torch.randn(5, 64)
    target = pixels(torch.randint(0, 256, (5, channels, 64, 64), dtype=torch.uint8))

    def run(loss_fn):
        dec.zero_grad(set_to_none=True)
        loss = loss_fn()
        loss.backward()
        return loss.detach(), [p.grad.clone() for p in dec.parameters()]

    loss_p, grads_p = run(lambda: fused.squared_error_phases(dec.phases(feat), target))
    loss_d, grads_d = run(lambda: F.mse_loss(dec(feat), target, reduction="sum"))
    torch.testing.assert_close(loss_p, loss_d, rtol=1e-5, atol=0)
    for a, e in zip(grads_p, grads_d):
        assert ((a - e).norm() / e.norm()).item() < 1e-5


def test_decoder_phases_hold_the_image_pixels():
    """The layout contract: pixel (2i+a, 2j+b, c) at phases[n, (2a+b)C + c, i+a, j+b]."""
    torch.manual_seed(3)
    dec = ConvDecoder(32, 3, 4)
    feat = torch.randn(2, 32)
    with torch.no_grad():
        image, ph = dec(feat), dec.phases(feat)
    assert ph.shape == (2, 12, 33, 33) and ph.is_contiguous(memory_format=torch.channels_last)
    for a in (0, 1):
        for b in (0, 1):
            got = ph[:, (2 * a + b) * 3 : (2 * a + b + 1) * 3, a : a + 32, b : b + 32]
            torch.testing.assert_close(got, image[:, :, a::2, b::2], rtol=1e-5, atol=1e-6)


def test_squared_error_phases_bf16_gradient_layout_and_zeros():
    from s2hwm.nets.layers import pixels

    torch.manual_seed(4)
    target = pixels(torch.randint(0, 256, (3, 3, 64, 64), dtype=torch.uint8))
    ph = torch.randn(3, 12, 33, 33).contiguous(memory_format=torch.channels_last)
    ph = ph.bfloat16().requires_grad_()
    loss = fused.squared_error_phases(ph, target)
    loss.backward()
    g = ph.grad
    assert g.dtype == torch.bfloat16 and g.is_contiguous(memory_format=torch.channels_last)
    # reference: the pixels these phases hold, in fp32 from the same bf16 values
    ref = torch.zeros(3, 3, 64, 64)
    for a in (0, 1):
        for b in (0, 1):
            ref[:, :, a::2, b::2] = ph.detach().float()[
                :, (2 * a + b) * 3 : (2 * a + b + 1) * 3, a : a + 32, b : b + 32
            ]
    torch.testing.assert_close(loss, F.mse_loss(ref, target, reduction="sum"), rtol=1e-5, atol=0)
    used = torch.zeros(3, 12, 33, 33, dtype=torch.bool)
    for a in (0, 1):
        for b in (0, 1):
            used[:, (2 * a + b) * 3 : (2 * a + b + 1) * 3, a : a + 32, b : b + 32] = True
    assert (g[~used] == 0).all()
    want = 2 * (ph.detach().float() - _phase_target(target))
    torch.testing.assert_close(g.float()[used], want[used], rtol=1e-2, atol=1e-2)


def _phase_target(target):
    n, c = target.shape[:2]
    out = torch.zeros(n, 4 * c, 33, 33)
    for a in (0, 1):
        for b in (0, 1):
            out[:, (2 * a + b) * c : (2 * a + b + 1) * c, a : a + 32, b : b + 32] = target[
                :, :, a::2, b::2
            ]
    return out


def test_squared_error_phases_rejects_mismatched_shapes():
    from s2hwm.nets.layers import pixels

    target = pixels(torch.zeros(2, 3, 64, 64, dtype=torch.uint8))
    with pytest.raises(ValueError, match=r"expected float32 or bf16 \(2, 12, 33, 33\)"):
        fused.squared_error_phases(torch.zeros(2, 12, 32, 32), target)
    with pytest.raises(ValueError, match="not a float32 channels-last CPU image"):
        fused.squared_error_phases(torch.zeros(2, 12, 33, 33), target.contiguous())


def test_image_head_uses_phases_on_cpu_and_matches_the_fallback(monkeypatch):
    from s2hwm.config import WorldModelConfig
    from s2hwm.world_model import heads

    torch.manual_seed(5)
    head = heads.ImageHead(48, 3, WorldModelConfig(cnn_depth=4))
    feat = torch.randn(4, 48)
    target = heads.image_target(torch.randint(0, 256, (4, 3, 64, 64), dtype=torch.uint8))
    calls = []
    real = head.net._phase_conv  # cnn_depth 4: not the fused kernel's 16k input channels
    monkeypatch.setattr(head.net, "_phase_conv", lambda x: calls.append(1) or real(x))
    fast = head.nll(feat, target)
    assert calls == [1]
    monkeypatch.setattr(heads, "can_fuse_phases", lambda t: False)
    slow = head.nll(feat, target)
    assert calls == [1]
    torch.testing.assert_close(fast, slow, rtol=1e-5, atol=0)


_needs_simd = pytest.mark.skipif(
    not getattr(fused.extension(), "has_simd", False), reason="AVX-512 kernel not built"
)


def _phase_case(n, cin, h, c, dtype, seed=0):
    """x [n, cin, h, h] channels-last, a transposed conv's weight [cin, c, 4, 4] and bias,
    and a target image [n, c, 2h, 2h] channels-last."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, cin, h, h, generator=g).contiguous(memory_format=torch.channels_last)
    w = torch.randn(cin, c, 4, 4, generator=g) * 0.2
    b = torch.randn(c, generator=g) * 0.1
    t = torch.rand(n, c, 2 * h, 2 * h, generator=g) - 0.5
    return x.to(dtype), w, b, t.contiguous(memory_format=torch.channels_last)


def _phase_sse_grads(x, w, b, t, upstream=1.0):
    from s2hwm.nets.layers import phase_weight

    x, w, b = (v.detach().clone().requires_grad_() for v in (x, w, b))
    loss = fused.phase_conv_sse(x, phase_weight(w), b.repeat(4), t, 1.0 / x.shape[0])
    (loss * upstream).backward()
    return loss.detach(), x.grad, w.grad, b.grad


@pytest.fixture(params=[True, False], ids=["amx", "fma"])
def amx(request):
    """bf16 phase_sse through the AMX tiles (where built; Cin = 16) or the fp32 FMAs."""
    ext = fused.extension()
    ext.set_amx(request.param)
    yield request.param and ext.has_amx
    ext.set_amx(True)


def _bf16_round(t, on):
    """t rounded to bf16 (what the AMX path multiplies by), as fp64; straight-through grads."""
    t = t.double()
    return t + (t.bfloat16().double() - t).detach() if on else t


@_needs_simd
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize(
    "n, cin, h, c", [(5, 16, 32, 3), (3, 32, 8, 4), (2, 16, 5, 1), (9, 16, 13, 2)]
)
def test_phase_conv_sse_is_the_transposed_conv_and_its_loss(dtype, n, cin, h, c, amx):
    """The fused last layer + loss against the decoder's transposed conv and MSE in fp64:
    the loss and the gradients of x, the weight and the bias (an upstream factor 0.7). The
    bf16 AMX path multiplies by bf16 weights: so does its reference."""
    tiles = amx and dtype == torch.bfloat16 and cin == 16
    x, w, b, t = _phase_case(n, cin, h, c, dtype)
    xr, wr, br = (v.detach().double().requires_grad_() for v in (x, w, b))
    img = F.conv_transpose2d(xr, _bf16_round(wr, tiles), br, 2, 1)
    want = ((img - t.double()) ** 2).sum() / n
    (0.7 * want).backward()
    loss, dx, dw, db = _phase_sse_grads(x, w, b, t, upstream=0.7)
    assert loss.dtype == torch.float32 and dx.dtype == dtype
    assert dx.is_contiguous(memory_format=torch.channels_last)

    def rel(a, e):
        return ((a.double() - e).abs().max() / e.abs().max()).item()

    assert rel(loss, want.detach()) < 1e-6
    assert rel(dw, wr.grad) < 1e-5 and rel(db, br.grad) < 1e-5
    assert rel(dx, xr.grad) < (1e-5 if dtype == torch.float32 else 8e-3)  # dx stored in bf16


@_needs_simd
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("n, h, c", [(5, 32, 3), (3, 8, 4), (2, 5, 1)])
def test_phase_conv_sse_with_the_norm_is_layer_norm_silu_and_the_conv(dtype, n, h, c, amx):
    """norm=(weight, bias, eps): the kernel reads silu(LayerNorm(y)) over y's 16 channels;
    against the ATen ops in fp64: the loss and the gradients of y, the conv's weight and bias
    and the norm's weight and bias. The bf16 AMX path rounds the norm's output and the
    weights to bf16 (as the unfused bf16 path does): so does its reference."""
    from s2hwm.nets.layers import phase_weight

    tiles = amx and dtype == torch.bfloat16
    y0, w0, b0, t = _phase_case(n, 16, h, c, dtype, seed=2)
    y0 = (y0.float() * 2 + 0.3).to(dtype)
    g0, be0, eps = torch.rand(16) + 0.5, torch.randn(16) * 0.2, 1e-3
    ref = [v.detach().double().requires_grad_() for v in (y0, w0, b0, g0, be0)]
    yr, wr, br, gr, ber = ref
    x = F.silu(F.layer_norm(yr.permute(0, 2, 3, 1), (16,), gr, ber, eps)).permute(0, 3, 1, 2)
    img = F.conv_transpose2d(_bf16_round(x, tiles), _bf16_round(wr, tiles), br, 2, 1)
    want = ((img - t.double()) ** 2).sum() / n
    want.backward()
    got = [v.detach().clone().requires_grad_() for v in (y0, w0, b0, g0, be0)]
    y, w, b, g, be = got
    loss = fused.phase_conv_sse(y, phase_weight(w), b.repeat(4), t, 1.0 / n, (g, be, eps))
    (0.5 * loss).backward()
    assert y.grad.dtype == dtype and y.grad.is_contiguous(memory_format=torch.channels_last)

    def rel(a, e):
        return ((a.double() - e).abs().max() / e.abs().max()).item()

    assert rel(loss.detach(), want.detach()) < 1e-6
    for a, e in zip(got[1:3], ref[1:3]):  # the conv's weight and bias
        assert rel(a.grad, 0.5 * e.grad) < 1e-5
    for a, e in zip(got[3:], ref[3:]):  # the norm's: through dx (from the bf16 G with tiles)
        assert rel(a.grad, 0.5 * e.grad) < (2e-3 if tiles else 1e-5)
    assert rel(y.grad, 0.5 * yr.grad) < (1e-5 if dtype == torch.float32 else 8e-3)


@_needs_simd
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_phase_conv_sse_same_bits_for_any_thread_count_and_without_grad(dtype):
    x, w, b, t = _phase_case(37, 16, 32, 3, dtype, seed=1)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = _phase_sse_grads(x, w, b, t)
        torch.set_num_threads(2)
        two = _phase_sse_grads(x, w, b, t)
    finally:
        torch.set_num_threads(threads)
    for a, e in zip(one, two):
        assert torch.equal(a, e)
    from s2hwm.nets.layers import phase_weight

    with torch.no_grad():
        loss = fused.phase_conv_sse(x, phase_weight(w), b.repeat(4), t, 1.0 / 37)
    assert torch.equal(loss, one[0])


@_needs_simd
def test_phase_conv_sse_rejects_what_it_cannot_compute():
    from s2hwm.nets.layers import phase_weight

    x, w, b, t = _phase_case(2, 16, 8, 3, torch.float32)
    assert fused.phase_sse_applies(x, t)
    assert not fused.phase_sse_applies(x[:, :8].contiguous(memory_format=torch.channels_last), t)
    assert not fused.phase_sse_applies(x.contiguous(), t)  # NCHW
    assert not fused.phase_sse_applies(x, t[:, :, :8])  # not 2H x 2W
    five = torch.zeros(2, 5, 16, 16).contiguous(memory_format=torch.channels_last)
    assert not fused.phase_sse_applies(x, five)  # 4C = 20 phases > 16 lanes
    with pytest.raises(
        ValueError, match=r"x \(2, 16, 8, 8\) torch.float32 / target \(2, 3, 8, 8\)"
    ):
        fused.phase_conv_sse(x, phase_weight(w), b.repeat(4), t[:, :, :8, :8])
    with pytest.raises(ValueError, match=r"expected \[12, 16, 2, 2\] and \[12\]"):
        fused.phase_conv_sse(x, phase_weight(w)[:, :8], b.repeat(4), t)


@_needs_simd
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_image_head_runs_the_fused_kernel_and_matches_the_unfused_path(dtype, monkeypatch):
    """cnn_depth 16 (the cpu preset's): ImageHead.nll runs phase_conv_sse; its loss and every
    decoder gradient match the phase conv + loss kernel path (PHASE_SSE off)."""
    from s2hwm.config import WorldModelConfig
    from s2hwm.world_model import heads

    torch.manual_seed(6)
    head = heads.ImageHead(48, 3, WorldModelConfig(cnn_depth=16))
    with torch.no_grad():
        head.net.deconvs[3].bias.normal_()
    feat = torch.randn(6, 48)
    target = heads.image_target(torch.randint(0, 256, (6, 3, 64, 64), dtype=torch.uint8))
    calls = []
    real = fused.phase_conv_sse
    monkeypatch.setattr(fused, "phase_conv_sse", lambda *a: calls.append(1) or real(*a))

    def run(on):
        monkeypatch.setattr(heads, "PHASE_SSE", on)
        head.zero_grad(set_to_none=True)
        with torch.autocast("cpu", torch.bfloat16, enabled=dtype == torch.bfloat16):
            loss = head.nll(feat, target)
        loss.backward()
        return loss.detach(), [p.grad.clone() for p in head.parameters()]

    fast, slow = run(True), run(False)
    assert calls == [1]
    tol = 1e-5 if dtype == torch.float32 else 2e-2  # bf16: the oneDNN conv rounds to bf16
    torch.testing.assert_close(fast[0], slow[0], rtol=tol, atol=0)
    for a, e in zip(fast[1], slow[1]):
        assert ((a - e).norm() / e.norm()).item() < tol


@pytest.mark.parametrize("channels", [3, 4])
def test_pixels_time_major_equals_pixels_and_its_bf16_cast(channels):
    from s2hwm.nets.layers import pixels

    obs = torch.randint(0, 256, (5, 7, channels, 64, 64), dtype=torch.uint8)  # [B, T, ...]
    tm = obs.transpose(0, 1)  # time-major view, as the world model reads a batch
    want = pixels(tm.reshape(35, channels, 64, 64))
    got, got16 = fused.pixels_time_major(tm, bf16=True)
    assert torch.equal(got, want) and got.stride() == want.stride()
    assert torch.equal(got16, want.bfloat16()) and got16.stride() == want.stride()
    only, same = fused.pixels_time_major(tm, bf16=False)
    assert torch.equal(only, want) and same is only
    assert fused.pixels_time_major(tm.float(), bf16=False) is None  # not uint8: ATen path
    from s2hwm.nets.layers import space_to_depth

    got, blocks = fused.pixels_time_major(tm, bf16=True, s2d=True)  # the encoder's bf16 blocks
    ref = space_to_depth(want.bfloat16()).blocks
    assert torch.equal(got, want) and blocks.shape == (35, 4 * channels, 33, 33)
    assert torch.equal(blocks, ref) and blocks.stride() == ref.stride()
    assert fused.pixels_time_major(tm, bf16=False, s2d=True) is None  # s2d is for bf16


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("shape", [(1024, 32, 32), (37, 5, 7)])
def test_unimix_cdf_onehot_is_the_atens_sample(dtype, shape):
    """The fused prior sample equals cdf_index(unimix_probs(logits)) (nets.distributions),
    except where the uniform lies within float rounding of a CDF step; it writes exactly the
    one-hot z part of each buffer row and the flat indices, and nothing else."""
    from s2hwm.nets.distributions import cdf_index, unimix_probs

    torch.manual_seed(3)
    N, S, K = shape
    logits = (torch.randn(N, S, K) * 3).to(dtype)
    logits[0, 0] = -1e4  # all but class 2 underflow: p = unimix / K + (1 - unimix) onehot(2)
    logits[0, 0, 2] = 0.0
    noise = torch.rand(N, S)
    noise[1, 0] = 0.9999999  # the last class through the clamp
    buf = torch.full((N, S * K + 9), 7.0)
    index = torch.empty(N, S, dtype=torch.long)
    assert fused.unimix_cdf_onehot(logits, noise, 0.01, buf[:, : S * K], index)
    probs = unimix_probs(logits, 0.01)
    want = cdf_index(probs, noise)
    got = index - torch.arange(S) * K
    assert got.min() >= 0 and got.max() < K
    differ = got != want
    cdf = probs.cumsum(-1)
    near = (cdf - noise.unsqueeze(-1)).abs().min(-1).values < 1e-6
    assert (differ <= near).all(), "a sample differs away from a CDF step"
    assert differ.float().mean() < 1e-4
    assert (buf[:, S * K :] == 7.0).all()
    onehot = torch.zeros(N, S * K).scatter_(1, index, 1.0)
    assert torch.equal(buf[:, : S * K], onehot)
    assert got[1, 0] == K - 1 or near[1, 0]


@pytest.mark.skipif(
    fused.extension() is None or not fused.extension().has_simd, reason="no AVX-512 build"
)
@pytest.mark.parametrize("shape", [(300, 32, 32), (40, 16, 48), (9, 48, 16)])
def test_unimix_cdf_onehot_simd_transpose_gives_the_same_bits(shape, scalar_loops):
    """S, K multiples of 16 (unimix_cdf_rows_simd: block transposes, register CDF): the samples
    and buffers are the generic function's, bit for bit, in these shapes. The exp and sum
    loops are the same source in both; should a compiler vectorise them differently, this
    test is where it shows (the KeyDoor test's debug shapes run the generic function)."""
    torch.manual_seed(8)
    N, S, K = shape
    logits, noise = torch.randn(N, S, K) * 2, torch.rand(N, S)

    def run():
        buf, index = torch.zeros(N, S * K), torch.empty(N, S, dtype=torch.long)
        assert fused.unimix_cdf_onehot(logits, noise, 0.01, buf, index)
        return buf, index

    fast, slow = run(), scalar_loops(run)
    assert torch.equal(fast[0], slow[0]) and torch.equal(fast[1], slow[1])


def test_unimix_cdf_onehot_declines_what_it_cannot_write():
    logits, noise = torch.randn(4, 2, 3), torch.rand(4, 2)
    index = torch.empty(4, 2, dtype=torch.long)
    strided = torch.zeros(4, 12)[:, ::2]  # no unit stride along the row
    assert not fused.unimix_cdf_onehot(logits, noise, 0.01, strided, index)
    assert not fused.unimix_cdf_onehot(logits.double(), noise, 0.01, torch.zeros(4, 6), index)
    with pytest.raises(RuntimeError, match="onehot"):
        fused.extension().unimix_cdf_onehot(logits, noise, 0.01, torch.zeros(4, 5), index)


@pytest.mark.parametrize("with_bias", [True, False])
@pytest.mark.parametrize("lin_dtype", [torch.bfloat16, torch.float32, None])
def test_onehot_linear_bf16_is_the_autocast_layer(with_bias, lin_dtype):
    """The one-hot first layer under bf16 (fused.onehot_linear_bf16): the dense layer's value
    with bf16 weights, fp32 sums and one rounding; gradients into the z weights, bias and the
    other inputs' product those of the dense fp32 layer on the same (bf16-rounded) weights."""
    torch.manual_seed(4)
    N, S, K, O = 300, 8, 16, 48
    index = torch.randint(0, K, (N, S)) + torch.arange(S) * K
    z = torch.zeros(N, S * K).scatter_(1, index, 1.0)
    w = torch.randn(O, S * K, requires_grad=True)
    b = torch.randn(O, requires_grad=True) if with_bias else None
    lin = torch.randn(N, O).to(lin_dtype).requires_grad_() if lin_dtype else None
    out = fused.onehot_linear_bf16(index, w, b, lin)
    assert out.dtype == torch.bfloat16 and out.shape == (N, O)
    w16 = w.detach().bfloat16().float().requires_grad_()  # the reference's own leaves
    b2 = b.detach().clone().requires_grad_() if b is not None else None
    lin2 = lin.detach().float().requires_grad_() if lin is not None else None
    ref = z @ w16.t()
    if b2 is not None:
        ref = ref + b2
    if lin2 is not None:
        ref = ref + lin2
    torch.testing.assert_close(out.float(), ref.detach().bfloat16().float(), rtol=8e-3, atol=1e-2)
    g = torch.randn(N, O).bfloat16()
    out.backward(g)
    ref.backward(g.float())
    torch.testing.assert_close(w.grad, w16.grad, rtol=1e-5, atol=1e-4)
    if b is not None:
        torch.testing.assert_close(b.grad, b2.grad, rtol=1e-5, atol=1e-4)
    if lin is not None:
        assert lin.grad.dtype == lin_dtype
        assert torch.equal(lin.grad, g.to(lin_dtype))
    with pytest.raises(RuntimeError, match="index"):
        fused.onehot_linear_bf16(index + S * K, w, b, lin)


def test_weight_tables_are_reused_only_inside_a_region_and_follow_the_weights():
    """fused.bf16_table / weight_table (the tables of one-hot first layers) are reused inside
    a table_cache() region only: after an optimiser step (fused Adam too, which changes the
    weights without bumping their version counters), an EMA lerp or load_state_dict the next
    region gets the new weights' tables, never the old ones."""
    torch.manual_seed(7)
    N, S, K, O = 64, 4, 8, 16
    index = torch.randint(0, K, (N, S)) + torch.arange(S) * K
    lin = torch.nn.Linear(S * K + 3, O)
    w = lin.weight[:, : S * K]  # a view, as sparse_linear passes it

    def fresh():
        return w.detach().t().to(torch.bfloat16).contiguous()

    def check():
        with fused.table_cache():
            assert torch.equal(fused.bf16_table(w), fresh())
            assert fused.bf16_table(w) is fused.bf16_table(w)  # reused inside the region
            assert torch.equal(fused.weight_table(w), w.detach().t())  # the fp32 table
            assert fused.weight_table(w).dtype == torch.float32
            return fused.onehot_linear_bf16(index, w, None, None)

    assert fused.bf16_table(w) is not fused.bf16_table(w)  # outside a region: fresh copies
    out0 = check()
    for kw in ({"fused": True}, {"foreach": True}):
        opt = torch.optim.Adam(lin.parameters(), lr=0.1, **kw)
        with fused.table_cache():
            loss = fused.onehot_linear_bf16(index, w, None, None).float().sum()
        loss.backward()
        opt.step()
        check()
    other = torch.nn.Linear(S * K + 3, O)
    with torch.no_grad():
        torch._foreach_lerp_([lin.weight], [other.weight], 0.5)
    check()
    lin.load_state_dict(other.state_dict())
    out1 = check()
    z = torch.zeros(N, S * K).scatter_(1, index, 1.0)
    ref = (z @ other.weight[:, : S * K].detach().bfloat16().float().t()).bfloat16()
    torch.testing.assert_close(out1.float(), ref.float(), rtol=8e-3, atol=1e-2)
    assert not torch.equal(out0, out1)


def test_sparse_linear_uses_the_bf16_kernel_only_under_bf16_autocast(monkeypatch):
    from s2hwm.nets.layers import MLP

    torch.manual_seed(5)
    net = MLP([64 + 8], 32, 1, out=5)
    index = torch.randint(0, 8, (1024, 8)) + torch.arange(8) * 8
    z = torch.zeros(1024, 64).scatter_(1, index, 1.0)
    rest = torch.randn(1024, 8)
    calls = []
    real, real_rest = fused.onehot_linear_bf16, fused.onehot_rest_linear_bf16
    monkeypatch.setattr(fused, "onehot_linear_bf16", lambda *a: calls.append(1) or real(*a))
    monkeypatch.setattr(
        fused, "onehot_rest_linear_bf16", lambda *a: calls.append(2) or real_rest(*a)
    )
    fp32 = net.forward_onehot(index, rest)
    assert not calls  # fp32: the gather-sum path as before
    torch.testing.assert_close(fp32, net(torch.cat([z, rest], -1)), rtol=1e-5, atol=1e-5)
    with torch.autocast("cpu", torch.bfloat16):
        fast = net.forward_onehot(index, rest)
        dense = net(torch.cat([z, rest], -1))
    assert calls == [2]  # one weight over [z, rest]: the kernel with the rest's product inside
    torch.testing.assert_close(fast.float(), dense.float(), rtol=0.05, atol=0.05)


@pytest.mark.skipif(
    fused.extension() is None or not fused.extension().has_simd, reason="no AVX-512 build"
)
@pytest.mark.parametrize("lin_dtype", [torch.float32, torch.bfloat16, None])
def test_onehot_gather_sum_of_256_outputs_in_registers_is_the_scalar_loop(lin_dtype, scalar_loops):
    """The 256-output kernel (16 accumulator vectors in registers): the same bits as the
    scalar loop (same additions in the same order, one rounding), and out-of-range indices
    refused."""
    torch.manual_seed(9)
    ext = fused.extension()
    N, S, Z = 700, 32, 1024
    index = torch.randint(0, 32, (N, S)) + torch.arange(S) * 32
    table = torch.randn(Z, 256).bfloat16()
    bias = torch.randn(256)
    lin = torch.randn(N, 256).to(lin_dtype) if lin_dtype else torch.empty(0)
    fast = ext.onehot_linear_bf16(index, table, bias, lin)
    slow = scalar_loops(lambda: ext.onehot_linear_bf16(index, table, bias, lin))
    assert torch.equal(fast, slow)
    bad = index.clone()
    bad[5, 3] = Z
    with pytest.raises(RuntimeError, match="outside"):
        ext.onehot_linear_bf16(bad, table, bias, lin)


@pytest.mark.parametrize("N", [300, 1500])  # 1500 rows: the z gradient summed over 2 chunks
@pytest.mark.parametrize("rest_dtype", [torch.float32, torch.bfloat16])
def test_onehot_rest_linear_bf16_is_the_autocast_layer(rest_dtype, N):
    """fused.onehot_rest_linear_bf16: W [O, Z + R] over [z, rest] under bf16, against the
    dense fp32 layer on the bf16-rounded weights and inputs: the output, and the gradients of
    the weight (one [O, Z + R] tensor), the bias and the rest."""
    torch.manual_seed(8)
    S, K, R, O = 8, 16, 24, 48
    Z = S * K
    index = torch.randint(0, K, (N, S)) + torch.arange(S) * K
    z = torch.zeros(N, Z).scatter_(1, index, 1.0)
    w = torch.randn(O, Z + R, requires_grad=True)
    b = torch.randn(O, requires_grad=True)
    rest = torch.randn(N, R).to(rest_dtype).requires_grad_()
    out = fused.onehot_rest_linear_bf16(index, w, b, rest, Z)
    assert out.dtype == torch.bfloat16 and out.shape == (N, O)
    w16 = w.detach().bfloat16().float().requires_grad_()
    b2 = b.detach().clone().requires_grad_()
    r2 = rest.detach().bfloat16().float().requires_grad_()
    ref = torch.cat([z, r2], -1) @ w16.t() + b2
    torch.testing.assert_close(out.float(), ref.detach(), rtol=2e-2, atol=5e-2)
    g = torch.randn(N, O).bfloat16()
    out.backward(g)
    ref.backward(g.float())
    assert w.grad.shape == w.shape and w.grad.dtype == torch.float32
    torch.testing.assert_close(w.grad[:, :Z], w16.grad[:, :Z], rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(w.grad[:, Z:], w16.grad[:, Z:], rtol=1e-2, atol=0.1)
    torch.testing.assert_close(b.grad, b2.grad, rtol=1e-5, atol=1e-4)
    assert rest.grad.dtype == rest_dtype
    torch.testing.assert_close(rest.grad.float(), r2.grad, rtol=1e-2, atol=0.1)
    assert fused.onehot_rest_linear_bf16(index, w, b, rest[:, 1:], Z) is None  # R mismatch


def test_gru_update_at_extreme_gates():
    """fused.gru_update with gates far beyond +-87 (a large LayerNorm weight): finite, and the
    ATen ops' values (the kernel keeps e^-g finite; under -ffast-math an infinite one gave
    NaN)."""
    torch.manual_seed(0)
    N, D, G = 64, 256, 8
    gx, rec, h = torch.randn(N, 3 * D), torch.randn(N, 3 * D), torch.randn(N, D)
    w, b = torch.full((3 * D,), 80.0), torch.zeros(3 * D)
    with torch.no_grad():
        out = fused.gru_update(gx, rec, h, w, b, 1e-3, G)
    g = F.layer_norm(gx + rec, (3 * D,), w, b, 1e-3).view(N, G, 3, D // G)
    r = torch.sigmoid(g[:, :, 0])
    c = torch.tanh(r * g[:, :, 1])
    u = torch.sigmoid(g[:, :, 2] - 1.0)
    ref = torch.lerp(h, c.reshape(N, D), u.reshape(N, D))
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_gru_update_is_the_block_gru_step(dtype):
    """fused.gru_update (imagination's GRU update, no autograd) against BlockGRU.step's ATen
    ops, fp32 and with bf16 products (their sum rounded as ATen's)."""
    from s2hwm.nets.layers import BlockGRU

    torch.manual_seed(6)
    gru = BlockGRU([24], 64, 8)
    with torch.no_grad():
        gru.norm.weight.uniform_(0.5, 1.5)
        gru.norm.bias.normal_()
    x, h = torch.randn(300, 24), torch.randn(300, 64)
    with torch.no_grad(), torch.autocast("cpu", torch.bfloat16, enabled=dtype == torch.bfloat16):
        gx = gru.inp(x)
        assert gx.dtype == dtype
        want = gru.step(gx, h)
        got = gru.step(gx, h, fused_update=True)
        direct = fused.gru_update(
            gx, gru.recurrent(h), h, gru.norm.weight, gru.norm.bias, gru.norm.eps, 8
        )
    # the step passes the block product's [G, N, 3d] layout; [N, 3D] gives the same bits
    assert got.dtype == torch.float32 and torch.equal(got, direct)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    with torch.no_grad(), torch.autocast("cpu", torch.bfloat16, enabled=dtype == torch.bfloat16):
        blocks = gru.recurrent_blocks(h)
    with torch.no_grad(), pytest.raises(RuntimeError, match="rec"):
        fused.gru_update(gx, blocks[:, 1:], h, gru.norm.weight, gru.norm.bias, 1e-3, 8)
    with torch.enable_grad():  # autograd on: the ATen ops
        assert (
            fused.gru_update(gx, gru.recurrent(h), h, gru.norm.weight, gru.norm.bias, 1e-3, 8)
            is None
        )


def test_twohot_mean_bf16_is_the_softmax_expectation():
    from s2hwm.nets.distributions import TwoHot, twohot_bins, twohot_expectation

    torch.manual_seed(8)
    logits = (torch.randn(3, 50, 255) * 4).bfloat16()
    logits[0, 0] = -1e4  # one bin left
    logits[0, 0, 7] = 0.0
    bins = twohot_bins(255)
    got = fused.twohot_mean_bf16(logits, bins)
    want = twohot_expectation(logits.float())
    assert got.shape == (3, 50) and got.dtype == torch.float32
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    assert got[0, 0] == bins[7]
    torch.testing.assert_close(
        TwoHot(logits).mean, TwoHot(logits.float()).mean, rtol=1e-5, atol=1e-4
    )
    lg = logits.float().requires_grad_()
    assert fused.twohot_mean_bf16(lg, bins) is None  # float32: the ATen ops
    lb = logits.clone().requires_grad_()
    assert fused.twohot_mean_bf16(lb, bins) is None  # autograd wanted: the ATen ops
    TwoHot(lb).mean.sum().backward()
    assert lb.grad is not None


@pytest.mark.skipif(
    fused.extension() is None or not fused.extension().has_simd, reason="no AVX-512 build"
)
def test_simd_silu_holds_over_the_whole_range():
    """The AVX-512 blocks' SiLU (inline exp, refined reciprocal) against F.silu for
    pre-activations out to +-200 (exp clamped), fp32, forward and backward."""
    torch.manual_seed(9)
    x = torch.randn(4096, 16)
    w, b = torch.full((16,), 60.0), torch.linspace(-40, 40, 16)
    g = torch.randn(4096, 16)
    got = _grads(lambda x, w, b: fused.layer_norm_act(x, w, b, 1e-3, True), x, w, b, g)
    want = _grads(lambda x, w, b: F.silu(F.layer_norm(x, (16,), w, b, 1e-3)), x, w, b, g)
    z = F.layer_norm(x, (16,), w, b, 1e-3)
    assert z.abs().max() > 150
    torch.testing.assert_close(got[0], want[0], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(got[1], want[1], rtol=1e-4, atol=1e-4)
    assert torch.isfinite(got[1]).all()
