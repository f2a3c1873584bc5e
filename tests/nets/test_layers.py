import pytest
import torch

from s2hwm.nets.layers import MLP, BlockGRU, ConvDecoder, ConvEncoder, activation, norm, pixels


def test_block_gru_is_block_diagonal_in_h():
    """Changing block 0 of h changes only block 0's recurrent pre-activations: without a norm
    (which mixes the blocks) the new h differs in block 0 only."""
    torch.manual_seed(0)
    gru = BlockGRU(6, 8, blocks=4, norm_kind="none")
    x, h = torch.randn(3, 6), torch.randn(3, 8)
    h2 = h.clone()
    h2[:, 0:2] += 1.0
    diff = (gru(x, h2) - gru(x, h)).abs().view(3, 4, 2).sum((0, 2))
    assert diff[0] > 0 and (diff[1:] == 0).all()


def test_block_gru_matches_the_dense_block_diagonal_gru():
    """The GRU equations with the block-diagonal matrix written out densely."""
    torch.manual_seed(0)
    gru = BlockGRU(5, 6, blocks=3)
    x, h = torch.randn(4, 5), torch.randn(4, 6)
    rec = torch.block_diag(*gru.rec.unbind(0))  # [D, 3D], block-major gates
    pre = gru.norm(gru.inp(x) + h @ rec).view(4, 3, 3, 2)
    reset, cand, update = pre[:, :, 0], pre[:, :, 1], pre[:, :, 2]
    cand = torch.tanh(torch.sigmoid(reset) * cand).reshape(4, 6)
    update = torch.sigmoid(update - 1).reshape(4, 6)
    torch.testing.assert_close(gru(x, h), update * cand + (1 - update) * h)


@pytest.mark.parametrize("channels", [1, 4])
def test_cnn_encoder_decoder_shapes_any_channels(channels):
    enc = ConvEncoder(channels, 4)
    obs = torch.randint(0, 256, (2, channels, 64, 64), dtype=torch.uint8)
    assert enc(obs).shape == (2, 8 * 4 * 16)
    dec = ConvDecoder(10, channels, 4)
    assert dec(torch.randn(2, 10)).shape == (2, channels, 64, 64)


def test_encoder_rejects_other_image_sizes():
    with pytest.raises(ValueError, match="64x64"):
        ConvEncoder(3, 4)(torch.zeros(1, 3, 32, 32, dtype=torch.uint8))


def test_pixels_range_and_layout():
    obs = torch.tensor([0, 255], dtype=torch.uint8).view(1, 1, 1, 2).expand(2, 3, 64, 2)
    x = pixels(obs.contiguous())
    assert x.min() == -0.5 and x.max() == 0.5
    assert x.is_contiguous(memory_format=torch.channels_last)


def test_mlp_zero_output_and_sizes():
    mlp = MLP(5, 8, 2, out=3, zero_out=True)
    assert (mlp(torch.randn(4, 5)) == 0).all()
    assert MLP(5, 8, 2).out_size == 8 and MLP(5, 8, 0, out=2)(torch.randn(1, 5)).shape == (1, 2)


def test_mlp_hidden_layers_have_bias_only_without_norm():
    with_norm = MLP(5, 8, 1, norm_kind="layer")
    without = MLP(5, 8, 1, norm_kind="none")
    assert with_norm.net[0].bias is None and without.net[0].bias is not None


def test_unknown_names_are_errors_that_list_the_choices():
    with pytest.raises(ValueError, match="relu.*allowed: silu, elu"):
        activation("relu")
    with pytest.raises(ValueError, match="batch.*allowed: layer, none"):
        norm(4, "batch")


def test_bf16_autocast_keeps_the_recurrent_state_fp32():
    torch.manual_seed(0)
    gru = BlockGRU(5, 6, blocks=3)
    x, h = torch.randn(4, 5), torch.randn(4, 6)
    with torch.autocast("cpu", torch.bfloat16):
        out = gru(x, h)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, gru(x, h), atol=0.05, rtol=0.05)
