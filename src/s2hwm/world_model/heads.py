"""Encoders and prediction heads of the world model (DreamerV3; DreamerV2 when twohot is off).

Heads map features [..., F] to distributions with `.mean`, `.mode` and `.log_prob(target)`.
"""

from __future__ import annotations

from torch import Tensor, nn

from s2hwm.config import WorldModelConfig
from s2hwm.nets.distributions import MSE, Bernoulli, TwoHot, symlog
from s2hwm.nets.layers import MLP, ConvDecoder, ConvEncoder


class VectorEncoder(nn.Module):
    """float [N, n] -> [N, units]: MLP on symlog(x) (DreamerV3; raw x with symlog_inputs off)."""

    def __init__(self, size: int, cfg: WorldModelConfig):
        super().__init__()
        self.symlog = cfg.symlog_inputs
        self.mlp = MLP(size, cfg.units, cfg.mlp_layers, act=cfg.act, norm_kind=cfg.norm)
        self.out_size = cfg.units

    def forward(self, obs: Tensor) -> Tensor:
        x = obs.float()
        return self.mlp(symlog(x) if self.symlog else x)


def make_encoder(obs_shape: tuple[int, ...], image: bool, cfg: WorldModelConfig) -> nn.Module:
    if image:
        return ConvEncoder(obs_shape[0], cfg.cnn_depth, cfg.act, cfg.norm)
    return VectorEncoder(obs_shape[0], cfg)


class ImageHead(nn.Module):
    """feat -> MSE over pixels in [0, 1] - 0.5, summed over C, H, W (target: `layers.pixels`)."""

    def __init__(self, in_size: int, channels: int, cfg: WorldModelConfig):
        super().__init__()
        self.net = ConvDecoder(in_size, channels, cfg.cnn_depth, cfg.act, cfg.norm)

    def forward(self, feat: Tensor) -> MSE:
        """[..., F] -> MSE with mean [..., C, 64, 64]"""
        lead = feat.shape[:-1]
        pred = self.net(feat.reshape(-1, feat.shape[-1]))
        return MSE(pred.reshape(*lead, *pred.shape[1:]), dims=3)

    def nll(self, feat: Tensor, target: Tensor) -> Tensor:
        """-log_prob per sample. feat [N, F]; target [N, C, H, W] -> [N]"""
        return -self(feat).log_prob(target)


class VectorHead(nn.Module):
    """feat -> vector observation, symlog MSE summed over dims (plain MSE without symlog)."""

    def __init__(self, in_size: int, size: int, cfg: WorldModelConfig):
        super().__init__()
        self.net = MLP(
            in_size, cfg.units, cfg.mlp_layers, out=size, act=cfg.act, norm_kind=cfg.norm
        )
        self.symlog = cfg.symlog_inputs

    def forward(self, feat: Tensor) -> MSE:
        return MSE(self.net(feat), dims=1, transform=self.symlog)

    def nll(self, feat: Tensor, target: Tensor) -> Tensor:
        """-log_prob per sample. feat [N, F]; target [N, n] -> [N]"""
        return -self(feat).log_prob(target)


class ScalarHead(nn.Module):
    """feat -> twohot over symlog bins (zero-init output, DreamerV3) or unit-variance MSE (V2).

    Used for rewards and critics. [..., F] -> distribution over [...]
    """

    def __init__(self, in_size: int, cfg: WorldModelConfig, twohot: bool | None = None):
        super().__init__()
        self.twohot = cfg.twohot if twohot is None else twohot
        out = cfg.bins if self.twohot else 1
        self.net = MLP(
            in_size,
            cfg.units,
            cfg.mlp_layers,
            out=out,
            act=cfg.act,
            norm_kind=cfg.norm,
            zero_out=self.twohot,
        )

    def forward(self, feat: Tensor) -> TwoHot | MSE:
        out = self.net(feat)
        return TwoHot(out) if self.twohot else MSE(out.squeeze(-1))


class ContHead(nn.Module):
    """feat -> Bernoulli continue flag (target 1 - is_terminal). [..., F] -> over [...]"""

    def __init__(self, in_size: int, cfg: WorldModelConfig):
        super().__init__()
        self.net = MLP(in_size, cfg.units, cfg.mlp_layers, out=1, act=cfg.act, norm_kind=cfg.norm)

    def forward(self, feat: Tensor) -> Bernoulli:
        return Bernoulli(self.net(feat).squeeze(-1))
