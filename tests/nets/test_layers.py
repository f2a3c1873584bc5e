import pytest
import torch

from s2hwm.nets.layers import (
    MLP,
    BlockGRU,
    ConvDecoder,
    ConvEncoder,
    Rows,
    SplitLinear,
    onehot_linear,
)


def test_split_linear_equals_linear_on_concatenation():
    torch.manual_seed(0)
    layer = SplitLinear([3, 0, 5], 4)
    a, b, c = torch.randn(2, 3), torch.randn(2, 0), torch.randn(2, 5)
    w = torch.cat([layer.weights[0], layer.weights[2]], 1)
    expected = torch.cat([a, c], -1) @ w.T + layer.bias
    assert torch.allclose(layer(a, b, c), expected, atol=1e-6)


def test_block_gru_is_block_diagonal_in_h():
    torch.manual_seed(0)
    gru = BlockGRU([6], 8, blocks=4, norm="none")
    x, h = torch.randn(3, 6), torch.randn(3, 8)
    rec = gru.recurrent(h)
    h2 = h.clone()
    h2[:, 0:2] += 1.0  # change block 0 only
    diff = (gru.recurrent(h2) - rec).abs().view(3, 4, 6).sum((0, 2))
    assert diff[0] > 0 and (diff[1:] == 0).all()
    out = gru([x], h)
    assert out.shape == (3, 8) and torch.isfinite(out).all()


def test_cnn_encoder_decoder_shapes_any_channels():
    for c in (1, 4):
        enc = ConvEncoder(c, 4)
        obs = torch.randint(0, 256, (2, c, 64, 64), dtype=torch.uint8)
        e = enc(obs)
        assert e.shape == (2, 8 * 4 * 16)
        dec = ConvDecoder(10, c, 4)
        assert dec(torch.randn(2, 10)).shape == (2, c, 64, 64)


def test_mlp_zero_output():
    mlp = MLP([5], 8, 2, out=3, zero_out=True)
    assert (mlp(torch.randn(4, 5)) == 0).all()


def test_onehot_paths_equal_dense_products():
    torch.manual_seed(0)
    S, K = 4, 3
    index = torch.randint(0, K, (5, S)) + torch.arange(S) * K
    z = torch.zeros(5, S * K).scatter_(1, index, 1.0)
    w = torch.randn(7, S * K)
    assert torch.allclose(onehot_linear(index, w), z @ w.T, atol=1e-5)
    mlp = MLP([S * K + 2], 8, 2, out=3)
    rest = torch.randn(5, 2)
    dense = mlp(torch.cat([z, rest], -1))
    assert torch.allclose(mlp.forward_onehot(index, rest), dense, atol=1e-5)


def test_table_rows_input_matches_the_dense_input_and_its_gradients():
    """Rows(code, table): the same outputs and weight gradients as table[code] given densely."""
    torch.manual_seed(0)
    S, K, N, C, D = 3, 4, 9, 5, 6
    mlp = MLP([S * K, 2 + D], 16, 2, out=5)
    index = torch.randint(0, K, (N, S)) + torch.arange(S) * K
    z = torch.zeros(N, S * K).scatter_(1, index, 1.0)
    h = torch.randn(N, 2)
    table = torch.randn(C, D)
    code = torch.randint(0, C, (N,))
    rows = Rows(code, table)
    assert rows.shape == (N, D) and torch.equal(rows.dense(), table[code])
    ref = mlp(z, torch.cat([h, table[code]], -1))
    g = torch.randn_like(ref)
    params = list(mlp.parameters())
    want = torch.autograd.grad((ref * g).sum(), params)
    out = mlp.forward_sparse(index, z, h, rows)
    got = torch.autograd.grad((out * g).sum(), params)
    assert torch.allclose(out, ref, atol=1e-5)
    for a, b in zip(want, got):
        assert torch.allclose(a, b, atol=1e-5)
    assert torch.allclose(mlp.forward_onehot(index, h, rows.detach()), ref, atol=1e-5)


@pytest.mark.parametrize("kernel", [True, False])
@pytest.mark.parametrize("sizes", [[52], [40, 12], [44, 8]])
def test_forward_sparse_matches_dense_outputs_and_weight_gradients(sizes, kernel, monkeypatch):
    """z (4 one-hots of 10) and the remaining inputs laid over the first layer's parts; the z
    weight gradient by the C++ row additions, and by the dense product where they do not apply
    (its z made again from the indices: the z given is not kept, so a later write to it, as
    imagination's feature buffer gets, must not change the gradient)."""
    import s2hwm.nets.layers as layers

    if not kernel:
        monkeypatch.setattr(layers, "onehot_weight_grad", lambda *a: None)
    torch.manual_seed(0)
    mlp = MLP(sizes, 16, 2, out=5)
    S, K, N = 4, 10, 6
    index = torch.randint(0, K, (N, S)) + torch.arange(S) * K
    z = torch.zeros(N, S * K).scatter_(1, index, 1.0)
    rest = torch.randn(N, sum(sizes) - S * K)
    if sizes == [52]:
        ref, parts = mlp(torch.cat([z, rest], -1)), [rest]
    elif sizes == [40, 12]:
        ref, parts = mlp(z, rest), [rest]
    else:  # rest spans both parts: 4 columns after z, then the second input
        ref, parts = mlp(torch.cat([z, rest[:, :4]], -1), rest[:, 4:]), [rest[:, :4], rest[:, 4:]]
    g = torch.randn_like(ref)
    params = list(mlp.parameters())
    want = torch.autograd.grad((ref * g).sum(), params)
    zbuf = z.clone()
    out = mlp.forward_sparse(index, zbuf[:, None, :].expand(N, 2, S * K)[:, 0], *parts)
    with torch.no_grad():
        zbuf.zero_()  # the buffer is written after the forward pass
    got = torch.autograd.grad((out * g).sum(), params)
    assert torch.allclose(out, ref, atol=1e-5)
    for a, b in zip(want, got):
        assert torch.allclose(a, b, atol=1e-5)
    assert torch.allclose(mlp.forward_onehot(index, *parts), ref, atol=1e-5)
    with pytest.raises(ValueError, match="crosses"):
        MLP([44, 8], 16, 1).forward_sparse(index, z, rest[:, :2], torch.randn(N, 10))


@pytest.mark.parametrize("kernel", [True, False])
def test_table_rows_gradient_is_a_scatter_add(kernel, monkeypatch):
    """table_rows: proj[index]; d proj = sum of the output gradients of the rows that read it
    (the C++ kernel, and the index_add fallback where it does not apply)."""
    import s2hwm.nets.layers as layers

    if not kernel:
        monkeypatch.setattr(layers, "onehot_weight_grad", lambda *a: None)
    torch.manual_seed(0)
    proj = torch.randn(5, 7, requires_grad=True)
    index = torch.randint(0, 5, (3, 4))
    g = torch.randn(3, 4, 7)
    (got,) = torch.autograd.grad((layers.table_rows(proj, index) * g).sum(), proj)
    (want,) = torch.autograd.grad((proj[index] * g).sum(), proj)
    assert torch.allclose(got, want, atol=1e-6)


def test_encoder_on_space_to_depth_blocks_is_the_k4_s2_conv():
    """ConvEncoder on `space_to_depth` blocks (its first conv as a k2 s1 conv with the weights
    rearranged): the same embedding and gradients as on the image, to float rounding."""
    from s2hwm.nets.layers import ConvEncoder, SpaceToDepth, pixels, space_to_depth

    torch.manual_seed(2)
    enc = ConvEncoder(3, 4)
    x = pixels(torch.randint(0, 256, (6, 3, 64, 64), dtype=torch.uint8))
    g = torch.randn(6, enc.out_size)
    outs = []
    for inp in (x, space_to_depth(x)):
        out = enc.encode_pixels(inp)
        outs.append((out, torch.autograd.grad((out * g).sum(), list(enc.parameters()))))
    torch.testing.assert_close(outs[1][0], outs[0][0], rtol=1e-4, atol=1e-5)
    for a, b in zip(outs[1][1], outs[0][1]):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="33, 33"):
        enc.encode_pixels(SpaceToDepth(torch.zeros(2, 12, 32, 32)))


@pytest.mark.parametrize("norm", ["layer", "none"])  # first layer without / with a bias
@pytest.mark.parametrize("N", [300, 1500])  # 1500 rows: the z gradient summed over 2 chunks
@pytest.mark.parametrize("lead3", [False, True])
def test_fp32_one_hot_rest_node_is_the_general_path_bit_for_bit(norm, N, lead3, monkeypatch):
    """layers.ONEHOT_REST_NODE (one weight over [z, rest] as one autograd node, fp32): the
    outputs (with and without autograd) and the gradients of every weight and of the rest
    input bit for bit those of sparse_linear's general path."""
    import s2hwm.nets.layers as layers

    S, K, R = 8, 16, 24
    torch.manual_seed(N)
    net = MLP([S * K + R], 32, 2, out=7, norm=norm)
    results = []
    for node in (True, False):
        monkeypatch.setattr(layers, "ONEHOT_REST_NODE", node)
        torch.manual_seed(1)
        index = torch.randint(0, K, (N, S)) + torch.arange(S) * K
        z = torch.zeros(N, S * K).scatter_(1, index, 1.0)
        rest = torch.randn(N, R, requires_grad=True)
        shape = (15, N // 15) if lead3 else (N,)
        i, zz, r = index.view(*shape, S), z.view(*shape, S * K), rest.view(*shape, R)
        out = net.forward_sparse(i, zz, r)
        g = torch.randn_like(out)
        grads = torch.autograd.grad((out * g).sum(), [*net.parameters(), rest])
        results.append((out, net.forward_onehot(i, r.detach()), grads))
    (a, a0, ga), (b, b0, gb) = results
    assert torch.equal(a, b) and torch.equal(a0, b0)
    assert all(torch.equal(x, y) for x, y in zip(ga, gb))


@pytest.mark.parametrize("bias", [False, True])
def test_onehot_prefix_linear_is_the_dense_layer(bias):
    """layers.onehot_prefix_linear (z at the front of x read by its one-hot indices): in fp32
    the dense layer's output and gradients (x, weight, bias) within float rounding; under CPU
    bf16 autocast the autocast layer itself; bad sizes raise."""
    from s2hwm.nets.layers import OneHotPrefix, onehot_prefix_linear

    torch.manual_seed(3)
    N, S, K, R, O = 500, 8, 16, 24, 40
    Z = S * K
    index = torch.randint(0, K, (N, S)) + torch.arange(S) * K
    x0 = torch.cat([torch.zeros(N, Z).scatter_(1, index, 1.0), torch.randn(N, R)], -1)
    w = torch.randn(O, Z + R, requires_grad=True)
    b = torch.randn(O, requires_grad=True) if bias else None
    params = [w] + ([b] if bias else [])
    g = torch.randn(N, O)
    for bf16 in (False, True):
        res = []
        for sparse in (True, False):
            x = x0.clone().requires_grad_()
            with torch.autocast("cpu", torch.bfloat16, enabled=bf16):
                if sparse:
                    out = onehot_prefix_linear(x, OneHotPrefix(index, Z), w, b)
                else:
                    out = torch.nn.functional.linear(x, w, b)
            grads = torch.autograd.grad((out.float() * g).sum(), [x, *params])
            res.append((out, grads))
        (a, ga), (c, gc) = res
        if bf16:
            assert a.dtype == torch.bfloat16 and torch.equal(a, c)
            assert all(torch.equal(u, v) for u, v in zip(ga, gc))
            continue
        torch.testing.assert_close(a, c, rtol=1e-5, atol=1e-4)
        for u, v in zip(ga, gc):
            torch.testing.assert_close(u, v, rtol=1e-5, atol=1e-4)
    with pytest.raises(ValueError, match="one-hot prefix of 200"):
        onehot_prefix_linear(x0, OneHotPrefix(index, 200), w, b)


@pytest.mark.parametrize(
    "method, image", [("gas_dreamerv3", True), ("gas_dreamerv3", False), ("s2hwm", False)]
)
def test_world_model_loss_reads_z_by_its_indices(method, image, monkeypatch):
    """world_model.heads.DECODER_ONEHOT / HEADS_ONEHOT: the fp32 world model's loss and every
    gradient with the first layers of the image decoder and (without context) the reward and
    continue heads on z's one-hot indices are the dense layers', within float rounding (each
    gradient to 1e-4 of its largest entry); with context (S2-HWM) bit for bit the same."""
    import gymnasium as gym

    from s2hwm.config import make_config
    from s2hwm.world_model import heads
    from s2hwm.world_model.world_model import WorldModel

    over = {"world_model": {"deter": 64, "hidden": 64, "units": 64, "stoch": 8, "classes": 8}}
    cfg = make_config(method, "debug", over).world_model
    obs_space = (
        gym.spaces.Box(0, 255, (3, 64, 64), "uint8") if image else gym.spaces.Box(-1, 1, (7,))
    )
    torch.manual_seed(0)
    wm = WorldModel(cfg, obs_space, gym.spaces.Discrete(5))
    B, T = 3, 6
    obs = (
        torch.randint(0, 256, (B, T, 3, 64, 64), dtype=torch.uint8)
        if image
        else torch.randn(B, T, 7)
    )
    batch = {
        "obs": obs,
        "action": torch.randint(0, 5, (B, T)),
        "reward": torch.randn(B, T),
        "is_first": torch.zeros(B, T, dtype=torch.bool),
        "is_terminal": torch.zeros(B, T, dtype=torch.bool),
    }
    res = []
    for on in (True, False):
        monkeypatch.setattr(heads, "DECODER_ONEHOT", on)
        monkeypatch.setattr(heads, "HEADS_ONEHOT", on)
        torch.manual_seed(1)
        _, _, metrics, loss = wm.loss(batch)
        grads = torch.autograd.grad(loss, list(wm.parameters()), allow_unused=True)
        res.append([metrics["wm/loss"].reshape(1)] + [g for g in grads if g is not None])
    sparse, dense = res
    assert len(sparse) == len(dense)
    if cfg.context:
        assert all(torch.equal(u, v) for u, v in zip(sparse, dense))
        return
    assert not all(torch.equal(u, v) for u, v in zip(sparse, dense))  # another path ran
    for u, v in zip(sparse, dense):
        assert (u - v).abs().max() <= 1e-4 * v.abs().max()


def test_fused_fp32_norms_region():
    """layers.fused_fp32_norms: inside the region fp32 LayerNorm + SiLU of >= FUSE_MIN_ROWS rows
    runs as the fused kernel (the ATen values and gradients within float rounding); outside,
    and after it, the ATen ops bit for bit; fewer rows stay on ATen inside too."""
    import torch.nn.functional as F

    from s2hwm.nets import fused, layers
    from s2hwm.nets.layers import Norm, fused_fp32_norms

    if fused.extension() is None:
        pytest.skip("extension not built")
    torch.manual_seed(4)
    norm = Norm(64)
    with torch.no_grad():
        norm.weight.normal_()
        norm.bias.normal_()
    x = torch.randn(layers.FUSE_MIN_ROWS, 64, requires_grad=True)
    g = torch.randn_like(x)

    def run(inp):
        y = norm.act(inp, "silu")
        return y, torch.autograd.grad((y * g[: len(inp)]).sum(), [inp, norm.weight, norm.bias])

    ref = F.silu(F.layer_norm(x, (64,), norm.weight, norm.bias, norm.eps))
    y0, g0 = run(x)
    assert torch.equal(y0, ref)
    with fused_fp32_norms():
        y1, g1 = run(x)
        small = x[:16].detach().requires_grad_()
        y_small, _ = run(small)
    y2, g2 = run(x)
    assert not torch.equal(y1, y0)  # the kernel ran
    torch.testing.assert_close(y1, y0, rtol=1e-5, atol=1e-5)
    for a, b in zip(g1, g0):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)
    assert torch.equal(y_small, ref[:16])
    assert torch.equal(y2, y0) and all(torch.equal(a, b) for a, b in zip(g2, g0))
