"""The reward network D_omega of Relational Mimic and its builder (the variants' ``reward`` column).

Built from the shared blocks of ``rm_policy.nets`` (``RelationalBlock``, the initialisation and pixel helpers), so
that the agent's and the reward's networks use one copy of each block.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from rm_discriminator.core.twice_differentiable import TwiceDifferentiableConv2d
from rm_msgs_py.errors import ConfigError
from rm_policy.nets import (
    LEAKY_SLOPE,
    VALUE_GAIN,
    PixelInput,
    RelationalBlock,
    check_pixels,
    dry_out_shape,
    maybe_sn,
    ortho_init,
)
from rm_policy.variants import get_variant


class PixelTwiceDifferentiableConv2d(PixelInput, TwiceDifferentiableConv2d):
    """The reward network's first convolution: a ``TwiceDifferentiableConv2d`` of ``x / 255`` for pixels ``x`` in
    [0, 255] (``PixelInput``: the 1/255 is folded into the weight)."""


class Discriminator(nn.Module):
    """The reward network D_omega (paper, reward table): stacked state ``s^k_{t+1}`` -> one logit.

    x/255 -> 5 x [Conv 4x4 s2 p1 + leaky ReLU 0.1] (84 -> 42 -> 21 -> 10 -> 5 -> 2) with a RelationalBlock after
    the 3rd and after the 4th conv (``relational=True``; none for the Baseline) -> FC ``features`` + LayerNorm
    (no affine: every parameterised layer is spectrally normalised) + leaky ReLU -> Linear -> 1 logit.
    Spectral normalisation on every conv, every relational-block conv and both dense layers. The five convs are
    ``TwiceDifferentiableConv2d``: the gradient penalty's gradient of their input gradient takes the ordinary
    convolution kernels. ``forward``
    returns ``logits_expert_is_high`` ``(B,)``: D = sigmoid(logit) is the probability the input is expert.
    The paper gives no widths; ``channels`` defaults to (16, 32, 64, 128, 128) (docs/networks.md: the reward network).
    """

    def __init__(
        self,
        in_channels: int,
        relational: bool = True,
        channels: Sequence[int] = (16, 32, 64, 128, 128),
        features: int = 256,
        spectral_norm: bool = True,
    ):
        super().__init__()
        channels = tuple(int(c) for c in channels)
        if in_channels < 1:
            raise ConfigError(f"Discriminator: in_channels={in_channels} must be >= 1 (#colors x k)")
        if len(channels) != 5 or min(channels) < 2:
            raise ConfigError(f"Discriminator: channels={channels} must be 5 widths >= 2 (one per 4x4 conv)")
        self.in_channels, self.relational = in_channels, relational
        gain = math.sqrt(2.0 / (1.0 + LEAKY_SLOPE**2))
        layers: list[nn.Module] = []
        width = in_channels
        for i, c in enumerate(channels):
            conv = PixelTwiceDifferentiableConv2d if i == 0 else TwiceDifferentiableConv2d
            layers += [
                maybe_sn(
                    ortho_init(conv(width, c, 4, stride=2, padding=1), gain),
                    spectral_norm,
                ),
                nn.LeakyReLU(LEAKY_SLOPE),
            ]
            if relational and i in (2, 3):
                # the gradient penalty differentiates the reward network's input gradient: explicit softmax
                layers.append(RelationalBlock(c, spectral_norm=spectral_norm, fused=False))
            width = c
        layers.append(nn.Flatten())
        self.convs = nn.Sequential(*layers)
        flat = dry_out_shape(self.convs, in_channels).numel()
        self.fc = nn.Sequential(
            maybe_sn(ortho_init(nn.Linear(flat, features), gain), spectral_norm),
            nn.LayerNorm(features, elementwise_affine=False),
            nn.LeakyReLU(LEAKY_SLOPE),
        )
        self.logit = maybe_sn(ortho_init(nn.Linear(features, 1), VALUE_GAIN), spectral_norm)
        self.flat_dim, self.out_dim = flat, 1

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, C*k, 84, 84)`` in [0, 255] -> ``logits_expert_is_high (B,)`` float32."""
        check_pixels(x, self.in_channels, type(self).__name__)
        return self.logit(self.fc(self.convs(x))).float().squeeze(-1)  # convs[0] divides by 255


def build_discriminator(variant: str, in_channels: int, spectral_norm: bool = True) -> Discriminator:
    """Reward network of ``variant``: relational blocks after the 3rd and 4th conv iff ``reward``."""
    return Discriminator(in_channels, relational=get_variant(variant).reward, spectral_norm=spectral_norm)
