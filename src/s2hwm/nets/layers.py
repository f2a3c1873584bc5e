"""Network layers in standard PyTorch: MLP, CNN encoder/decoder, block-diagonal normalised GRU.

Every layer takes and returns dense tensors; callers concatenate their inputs. Images are kept
in channels-last layout from the pixels to the last conv (the faster conv layout on CPU, and
the per-pixel LayerNorm then reads contiguous channels). LayerNorm keeps its input dtype, so
under bf16 autocast activations stay bf16 between matmuls (DreamerV3's bf16 compute dtype).
"""

from __future__ import annotations

import contextlib
import math

import torch
from torch import Tensor, nn

NORM_EPS = 1e-3  # DreamerV3's LayerNorm epsilon


@contextlib.contextmanager
def eval_mode(*modules: nn.Module):
    """Modules in eval mode (no gate noise) inside the block, their own modes restored after."""
    modes = [m.training for m in modules]
    for m in modules:
        m.eval()
    try:
        yield
    finally:
        for m, mode in zip(modules, modes):
            m.train(mode)


def activation(name: str) -> nn.Module:
    """silu (DreamerV3) | elu (DreamerV2)."""
    acts = {"silu": nn.SiLU, "elu": nn.ELU}
    if name not in acts:
        raise ValueError(f"unknown activation {name!r} (allowed: {', '.join(acts)})")
    return acts[name]()


def init_(weight: Tensor, fan_in: int, fan_out: int, scale: float = 1.0) -> None:
    """Truncated normal with variance scale / fan_avg (DreamerV3's 'trunc_normal' fan_avg)."""
    std = math.sqrt(scale / ((fan_in + fan_out) / 2)) / 0.87962566103423978
    nn.init.trunc_normal_(weight, 0.0, std, -2 * std, 2 * std)


def linear(inp: int, out: int, bias: bool = True, zero: bool = False) -> nn.Linear:
    """nn.Linear with DreamerV3's initialisation (zero: all-zero weight, for twohot outputs)."""
    layer = nn.Linear(inp, out, bias=bias)
    if zero:
        nn.init.zeros_(layer.weight)
    else:
        init_(layer.weight, inp, out)
    if bias:
        nn.init.zeros_(layer.bias)
    return layer


def norm(size: int, kind: str = "layer") -> nn.Module:
    """LayerNorm over the last axis (eps 1e-3), or identity for kind 'none'."""
    if kind == "layer":
        return nn.LayerNorm(size, eps=NORM_EPS)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"unknown norm {kind!r} (allowed: layer, none)")


class MLP(nn.Module):
    """Hidden layers Linear -> Norm -> act, then an optional output layer. [..., I] -> [..., O]

    Hidden linears have a bias only without a norm (the norm's bias replaces it). zero_out
    initialises the output layer to zero (DreamerV3's twohot reward and value heads).
    """

    def __init__(
        self,
        inp: int,
        units: int,
        layers: int,
        out: int | None = None,
        act: str = "silu",
        norm_kind: str = "layer",
        zero_out: bool = False,
    ):
        super().__init__()
        mods: list[nn.Module] = []
        for i in range(layers):
            mods += [
                linear(inp if i == 0 else units, units, bias=norm_kind == "none"),
                norm(units, norm_kind),
                activation(act),
            ]
        if out is not None:
            mods.append(linear(units if layers else inp, out, zero=zero_out))
        self.net = nn.Sequential(*mods)
        self.out_size = out if out is not None else units

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class ChannelNorm(nn.Module):
    """LayerNorm over the channels of [N, C, H, W] at each pixel (identity for 'none')."""

    def __init__(self, channels: int, kind: str = "layer"):
        super().__init__()
        self.norm = norm(channels, kind)

    def forward(self, x: Tensor) -> Tensor:
        return self.norm(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


def pixels(obs: Tensor) -> Tensor:
    """uint8 [N, C, H, W] -> float in [-0.5, 0.5], channels-last (encoder input, decoder target)."""
    x = obs.to(torch.float32, memory_format=torch.channels_last)
    return x / 255.0 - 0.5


class ConvEncoder(nn.Module):
    """uint8 [N, C, 64, 64] -> [N, 8 * depth * 4 * 4]: four k4 s2 convs, depth x (1, 2, 4, 8)."""

    def __init__(self, channels: int, depth: int, act: str = "silu", norm_kind: str = "layer"):
        super().__init__()
        chans = [channels] + [depth * m for m in (1, 2, 4, 8)]
        layers: list[nn.Module] = []
        for i in range(4):
            conv = nn.Conv2d(chans[i], chans[i + 1], 4, 2, 1, bias=norm_kind == "none")
            init_(conv.weight, chans[i] * 16, chans[i + 1] * 16)
            layers += [conv, ChannelNorm(chans[i + 1], norm_kind), activation(act)]
        self.net = nn.Sequential(*layers).to(memory_format=torch.channels_last)
        self.out_size = chans[-1] * 4 * 4

    def forward(self, obs: Tensor) -> Tensor:
        """uint8 [N, C, 64, 64] -> [N, E]"""
        return self.encode_pixels(pixels(obs))

    def encode_pixels(self, x: Tensor) -> Tensor:
        """Preprocessed pixels (`pixels(obs)`) [N, C, 64, 64] -> [N, E]"""
        if x.shape[-2:] != (64, 64):
            raise ValueError(f"ConvEncoder expects 64x64 images, got {tuple(x.shape)}")
        y = self.net(x)
        return y.permute(0, 2, 3, 1).reshape(y.shape[0], -1)


class ConvDecoder(nn.Module):
    """[N, F] -> [N, C, 64, 64] pixel means (in [0, 1] - 0.5): a linear layer to 4 x 4 x 8d,
    then four k4 s2 transposed convs, depth x (8, 4, 2, 1) -> C."""

    def __init__(
        self, inp: int, channels: int, depth: int, act: str = "silu", norm_kind: str = "layer"
    ):
        super().__init__()
        chans = [depth * m for m in (8, 4, 2, 1)] + [channels]
        self.first = chans[0]
        self.linear = linear(inp, 16 * chans[0])
        self.norm0 = nn.Sequential(norm(chans[0], norm_kind), activation(act))
        layers: list[nn.Module] = []
        for i in range(4):
            last = i == 3
            dc = nn.ConvTranspose2d(
                chans[i], chans[i + 1], 4, 2, 1, bias=last or norm_kind == "none"
            )
            init_(dc.weight, chans[i] * 4, chans[i + 1] * 4)
            layers.append(dc)
            if not last:
                layers += [ChannelNorm(chans[i + 1], norm_kind), activation(act)]
        self.net = nn.Sequential(*layers).to(memory_format=torch.channels_last)

    def forward(self, feat: Tensor) -> Tensor:
        """[N, F] -> [N, C, 64, 64] (channels-last, the autocast dtype)"""
        x = self.norm0(self.linear(feat).view(feat.shape[0], 4, 4, self.first))  # NHWC
        return self.net(x.permute(0, 3, 1, 2))


class BlockGRU(nn.Module):
    """Normalised GRU with a block-diagonal recurrent matrix (DreamerV3's RSSM core).

    gates = LN(W x + blockdiag(U_1..U_G) h);  r, c, u = split(gates)
    c = tanh(sigmoid(r) * c);  u = sigmoid(u - 1);  h' = u * c + (1 - u) * h
    Block g's gates are entries [g * 3d, (g + 1) * 3d) in the order (reset, cand, update),
    d = deter / G. The gates' norm and the update run in fp32: h is the recurrent state.
    """

    def __init__(self, inp: int, deter: int, blocks: int, norm_kind: str = "layer"):
        super().__init__()
        if deter % blocks:
            raise ValueError(f"deter {deter} not divisible by blocks {blocks}")
        self.deter, self.blocks, self.bsize = deter, blocks, deter // blocks
        self.inp = linear(inp, 3 * deter, bias=norm_kind == "none")
        d = self.bsize
        self.rec = nn.Parameter(torch.empty(blocks, d, 3 * d))
        init_(self.rec, d + inp, 3 * d)
        self.norm = norm(3 * deter, norm_kind)

    def forward(self, x: Tensor, h: Tensor) -> Tensor:
        """x [N, I], h [N, D] -> h' [N, D]"""
        n, G, d = h.shape[0], self.blocks, self.bsize
        rec = torch.einsum("ngi,gio->ngo", h.view(n, G, d).to(self.rec.dtype), self.rec)
        pre = self.inp(x).float().view(n, G, 3 * d) + rec.float()
        gates = self.norm(pre.view(n, 3 * self.deter)).view(n, G, 3, d)
        reset = torch.sigmoid(gates[:, :, 0])
        cand = torch.tanh(reset * gates[:, :, 1])
        update = torch.sigmoid(gates[:, :, 2] - 1.0)
        return torch.lerp(h.float(), cand.reshape(n, -1), update.reshape(n, -1))
