"""Encoders and prediction heads of the world model (DreamerV3; DreamerV2 when twohot is off).

Heads map features [..., F] to distributions with `.mean`, `.mode` and `.log_prob(target)`.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from s2hwm.config import WorldModelConfig
from s2hwm.nets.distributions import MSE, Bernoulli, TwoHot, symlog
from s2hwm.nets.fused import (
    can_fuse_phases,
    pixels_time_major,
    squared_error_sum,
)
from s2hwm.nets.layers import (
    MLP,
    ConvDecoder,
    ConvEncoder,
    OneHotPrefix,
    SpaceToDepth,
    pixels,
)


class VectorEncoder(nn.Module):
    """float [N, n] -> [N, units]: MLP on symlog(x) (DreamerV3; raw x with symlog_inputs off)."""

    def __init__(self, size: int, cfg: WorldModelConfig):
        super().__init__()
        self.symlog = cfg.symlog_inputs
        self.mlp = MLP([size], cfg.units, cfg.mlp_layers, act=cfg.act, norm=cfg.norm)
        self.out_size = cfg.units

    def forward(self, obs: Tensor) -> Tensor:
        x = obs.float()
        return self.mlp(symlog(x) if self.symlog else x)


def make_encoder(obs_shape: tuple[int, ...], image: bool, cfg: WorldModelConfig) -> nn.Module:
    if image:
        return ConvEncoder(obs_shape[0], cfg.cnn_depth, cfg.act, cfg.norm)
    return VectorEncoder(obs_shape[0], cfg)


class ImageHead(nn.Module):
    """feat -> MSE over pixels in [0, 1] - 0.5 (sum over C, H, W). Target: `image_target(obs)`."""

    def __init__(self, in_size: int, channels: int, cfg: WorldModelConfig):
        super().__init__()
        self.net = ConvDecoder(in_size, channels, cfg.cnn_depth, cfg.act, cfg.norm)

    def forward(self, feat: Tensor) -> MSE:
        lead = feat.shape[:-1]
        pred = self.net(feat.reshape(-1, feat.shape[-1]))
        return MSE(pred.reshape(*lead, *pred.shape[1:]), dims=3)

    def nll(self, feat: Tensor, target: Tensor, onehot: OneHotPrefix | None = None) -> Tensor:
        """Mean over samples of -log_prob: sum over C, H, W of squared errors, averaged over N.

        One fused pass forward and one backward over the 12.6 M pixels of an update, reading
        the bf16 prediction directly under autocast (no fp32 copy, no zero-filled gradient
        buffer). On CPU the decoder's last layer runs as a phase conv
        (`ConvDecoder.phase_nll`: with its loss and gradients as one kernel where
        `PHASE_SSE`), else as the transposed conv
        (`fused.squared_error_sum`). onehot: feat's one-hot prefix (z), read by its indices in
        the first layer on CPU. feat: [N, F]; target: [N, C, H, W] -> []
        """
        if can_fuse_phases(target):  # CPU: the last layer as a phase conv, no pixel shuffle
            return self.net.phase_nll(feat, target, onehot, PHASE_SSE)
        pred = self.net(feat, fp32=False)
        return squared_error_sum(pred, target) / pred.shape[0]


def image_target(obs: Tensor) -> Tensor:
    """uint8 pixels -> float targets in [-0.5, 0.5], channels-last. [N, C, H, W] -> same"""
    return pixels(obs)


# Under CPU bf16 autocast the encoder reads its input as 2 x 2 blocks (ConvEncoder's first
# conv as a k2 s1 conv: ~1.5x faster than oneDNN's k4 s2 conv on 3 channels, bench/README.md).
ENCODER_S2D = True

# The world-model loss's first layers read z (the one-hot prefix of f = [z, h, m]) by its
# indices in fp32 on CPU (`layers.onehot_prefix_linear`: a gather-sum forward and row-addition
# weight gradient instead of two [N, F] x [F, O] products over a 97% zero input; same maths,
# float rounding aside): the image decoder's, and without context the reward and continue
# heads' (S2-HWM's fp32 numerics are kept as they are: its KeyDoor learning test is one
# seed's draw).
DECODER_ONEHOT = True
HEADS_ONEHOT = True

# The image decoder's last layer, the image loss and their gradients as one kernel on AVX-512
# CPUs (`ConvDecoder.phase_nll`, `fused.phase_conv_sse`; same maths, float rounding aside),
# with the LayerNorm + SiLU before it at depth 16: fp32 world-model loss + backward paired
# 0.932; bf16 (AMX tiles) ~7 ms less per update (bench/README.md, Session 10).
PHASE_SSE = True


def image_inputs(obs: Tensor) -> tuple[Tensor, Tensor | SpaceToDepth]:
    """Decoder target and encoder input of a time-major uint8 batch [T, B, C, H, W].

    -> target float32 [T * B, C, H, W] channels-last (`image_target`), and the encoder input:
    the same pixels, in bf16 under CPU bf16 autocast (the cast the first conv would make),
    there as `SpaceToDepth` blocks of 64 x 64 images (`ENCODER_S2D`). One fused pass on CPU
    (`fused.pixels_time_major`), else the ATen ops.
    """
    dev = obs.device.type
    bf16 = torch.is_autocast_enabled(dev) and torch.get_autocast_dtype(dev) == torch.bfloat16
    s2d = bf16 and ENCODER_S2D and obs.shape[-2:] == (64, 64)
    out = pixels_time_major(obs, bf16, s2d)
    if out is not None:
        return (out[0], SpaceToDepth(out[1])) if s2d else out
    target = image_target(obs.reshape(-1, *obs.shape[2:]))
    return target, target


class VectorHead(nn.Module):
    """feat -> vector observation, symlog MSE summed over dims (plain MSE without symlog)."""

    def __init__(self, in_size: int, size: int, cfg: WorldModelConfig):
        super().__init__()
        self.net = MLP([in_size], cfg.units, cfg.mlp_layers, out=size, act=cfg.act, norm=cfg.norm)
        self.symlog = cfg.symlog_inputs

    def forward(self, feat: Tensor) -> MSE:
        return MSE(self.net(feat), dims=1, transform=self.symlog)

    def nll(self, feat: Tensor, target: Tensor) -> Tensor:
        """-log_prob per sample. feat: [N, F]; target: [N, n] -> [N]"""
        return -self(feat).log_prob(target)


class ScalarHead(nn.Module):
    """feat -> twohot over symlog bins (zero-init output, DreamerV3) or unit-variance MSE (V2).

    Used for rewards and critics.
    """

    def __init__(self, in_size: int, cfg: WorldModelConfig, twohot: bool | None = None):
        super().__init__()
        self.twohot = cfg.twohot if twohot is None else twohot
        out = cfg.bins if self.twohot else 1
        self.net = MLP(
            [in_size],
            cfg.units,
            cfg.mlp_layers,
            out=out,
            act=cfg.act,
            norm=cfg.norm,
            zero_out=self.twohot,
        )

    def forward(self, feat: Tensor, onehot: OneHotPrefix | None = None) -> TwoHot | MSE:
        """onehot: feat's one-hot prefix (z), read by its indices (MLP.forward_prefix)."""
        return self.dist(self.net.forward_prefix(feat, onehot))

    def forward_onehot(self, index: Tensor, *rest: Tensor) -> TwoHot | MSE:
        """forward(feat) without autograd, feat = [z given by flat one-hot indices, *rest]."""
        return self.dist(self.net.forward_onehot(index, *rest))

    def forward_sparse(self, index: Tensor, z: Tensor, *rest: Tensor) -> TwoHot | MSE:
        """forward([z, *rest]) with gradients into the weights only (MLP.forward_sparse)."""
        return self.dist(self.net.forward_sparse(index, z, *rest))

    def dist(self, out: Tensor) -> TwoHot | MSE:
        return TwoHot(out) if self.twohot else MSE(out.squeeze(-1))


class ContHead(nn.Module):
    """feat -> Bernoulli continue flag (target 1 - is_terminal)."""

    def __init__(self, in_size: int, cfg: WorldModelConfig):
        super().__init__()
        self.net = MLP([in_size], cfg.units, cfg.mlp_layers, out=1, act=cfg.act, norm=cfg.norm)

    def forward(self, feat: Tensor, onehot: OneHotPrefix | None = None) -> Bernoulli:
        """onehot: feat's one-hot prefix (z), read by its indices (MLP.forward_prefix)."""
        return Bernoulli(self.net.forward_prefix(feat, onehot).squeeze(-1))

    def forward_onehot(self, index: Tensor, rest: Tensor) -> Bernoulli:
        """forward(feat) without autograd, feat = [z given by flat one-hot indices, rest]."""
        return Bernoulli(self.net.forward_onehot(index, rest).squeeze(-1))
