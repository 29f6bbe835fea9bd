"""Every network of Relational Mimic, in one module.

Pieces (see ``docs/networks.md`` for the architecture table and the choices made where the paper is silent):

* ``MLPEncoder``: the dense torso of the proprioceptive experts.
* ``Actor`` / ``Critic``: the Gaussian policy head and the value head, shared by every encoder.
* ``RelationalBlock``: the paper's self-attention block (eq. 3).
* ``ResidualBlock``: pre-activation bottleneck 1x1 -> 3x3 -> 1x1 plus skip.
* ``AgentStack``: the Local (``relational=False``) and Non-Local (``relational=True``) perception stacks.
* ``NatureCNN`` and ``LargeImpala``: the two baselines.
* ``Discriminator``: the (self-attentive) reward network, spectrally normalised everywhere.

Initialisation (documented, used everywhere): orthogonal weights, zero biases; gain ``sqrt(2)`` for hidden
layers (ReLU / tanh torsos), ``0.01`` for the policy-mean head (the initial policy is near-zero mean, so the
exploration is driven by the log-std), ``1.0`` for the value head and the discriminator logit.

Every pixel network takes ``uint8`` stacked states of shape ``(B, C*k, 84, 84)`` and divides by 255 inside
``forward``. Every encoder exposes ``out_dim`` (its feature width).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from rm_msgs_py.errors import ConfigError

HIDDEN_GAIN = math.sqrt(2.0)
"""Orthogonal-init gain of hidden layers."""
POLICY_GAIN = 0.01
"""Orthogonal-init gain of the policy-mean head."""
VALUE_GAIN = 1.0
"""Orthogonal-init gain of the value head (and of the discriminator logit)."""
LOG_STD_INIT = math.log(0.6)
"""Initial (state-independent) log standard deviation of the Gaussian policy: std 0.6 per action dim."""

ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU}
"""Activations accepted by ``MLPEncoder``."""


def ortho_init(module: nn.Module, gain: float = HIDDEN_GAIN) -> nn.Module:
    """Orthogonal weights with ``gain`` and zero biases for every Linear/Conv in ``module``; returns it."""
    for m in module.modules():
        if isinstance(m, nn.Linear | nn.Conv2d):
            nn.init.orthogonal_(m.weight, gain=gain)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
    return module


class MLPEncoder(nn.Module):
    """Dense torso: ``obs (B, obs_dim) float -> features (B, out_dim)``.

    Each hidden layer is Linear [-> LayerNorm] -> activation, orthogonally initialised with gain sqrt(2).
    """

    def __init__(
        self,
        obs_dim: int,
        hidden: Sequence[int] = (64, 64),
        activation: str = "tanh",
        layer_norm: bool = False,
    ):
        super().__init__()
        if obs_dim < 1:
            raise ConfigError(f"MLPEncoder: obs_dim={obs_dim!r} must be >= 1 (the observation vector length)")
        if activation not in ACTIVATIONS:
            raise ConfigError(
                f"MLPEncoder: activation={activation!r} is not supported; valid choices: {sorted(ACTIVATIONS)}"
            )
        hidden = tuple(int(h) for h in hidden)
        if not hidden or min(hidden) < 1:
            raise ConfigError(
                f"MLPEncoder: hidden={hidden!r} must be a non-empty sequence of positive widths"
            )
        layers: list[nn.Module] = []
        width = obs_dim
        for h in hidden:
            layers.append(nn.Linear(width, h))
            if layer_norm:
                layers.append(nn.LayerNorm(h))
            layers.append(ACTIVATIONS[activation]())
            width = h
        self.net = ortho_init(nn.Sequential(*layers), HIDDEN_GAIN)
        self.obs_dim = obs_dim
        self.out_dim = width

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs.float())


class Actor(nn.Module):
    """Gaussian policy over continuous actions on top of any encoder with an ``out_dim``.

    The mean is a linear head on the encoder's features (orthogonal init, gain 0.01). The log-std is, by
    default, a learned state-independent parameter vector initialised at ``log(0.6)`` (std 0.6 per dim), the
    usual PPO choice for MuJoCo control: exploration noise is decoupled from the features and cannot collapse
    per state. With ``state_dependent_std=True`` a second linear head (gain 0.01, bias ``log_std_init``)
    predicts it instead, clamped to [-5, 2]. Actions are unbounded samples (the simulator clips).
    """

    LOG_STD_MIN = -5.0
    LOG_STD_MAX = 2.0

    def __init__(
        self,
        encoder: nn.Module,
        action_dim: int,
        log_std_init: float = LOG_STD_INIT,
        state_dependent_std: bool = False,
    ):
        super().__init__()
        if action_dim < 1:
            raise ConfigError(f"Actor: action_dim={action_dim!r} must be >= 1 (the number of actuators)")
        if not hasattr(encoder, "out_dim"):
            raise ConfigError(
                f"Actor: encoder {type(encoder).__name__} has no `out_dim` attribute (feature width)"
            )
        self.encoder = encoder
        self.action_dim = action_dim
        self.state_dependent_std = state_dependent_std
        self.mean = ortho_init(nn.Linear(encoder.out_dim, action_dim), POLICY_GAIN)
        if state_dependent_std:
            self.log_std_head = ortho_init(nn.Linear(encoder.out_dim, action_dim), POLICY_GAIN)
            nn.init.constant_(self.log_std_head.bias, log_std_init)
        else:
            self.log_std = nn.Parameter(torch.full((action_dim,), float(log_std_init)))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``obs -> (mean (B, A), log_std (B, A))`` in float32."""
        feats = self.encoder(obs)
        mean = self.mean(feats).float()
        if self.state_dependent_std:
            log_std = self.log_std_head(feats).float().clamp(self.LOG_STD_MIN, self.LOG_STD_MAX)
        else:
            log_std = self.log_std.expand_as(mean)
        return mean, log_std

    def dist(self, obs: torch.Tensor) -> torch.distributions.Normal:
        mean, log_std = self(obs)
        return torch.distributions.Normal(mean, log_std.exp())

    def log_prob(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Log-density of ``action (B, A)`` summed over action dims: ``(B,)``."""
        return self.dist(obs).log_prob(action.float()).sum(-1)

    def entropy(self, obs: torch.Tensor) -> torch.Tensor:
        """Entropy summed over action dims: ``(B,)``."""
        return self.dist(obs).entropy().sum(-1)

    @torch.no_grad()
    def act(
        self, obs: torch.Tensor, deterministic: bool = False, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Sample (or take the mean of) the policy: ``(action (B, A), log_prob (B,))``.

        ``generator`` makes the sampling reproducible; it must live on the same device as ``obs``.
        """
        mean, log_std = self(obs)
        std = log_std.exp()
        if deterministic:
            action = mean
        else:
            noise = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
            action = mean + std * noise
        logp = torch.distributions.Normal(mean, std).log_prob(action).sum(-1)
        return action, logp


class Critic(nn.Module):
    """State-value head: ``obs -> V(obs) (B,)``; a linear layer (orthogonal init, gain 1) on the encoder."""

    def __init__(self, encoder: nn.Module):
        super().__init__()
        if not hasattr(encoder, "out_dim"):
            raise ConfigError(
                f"Critic: encoder {type(encoder).__name__} has no `out_dim` attribute (feature width)"
            )
        self.encoder = encoder
        self.value = ortho_init(nn.Linear(encoder.out_dim, 1), VALUE_GAIN)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.value(self.encoder(obs)).float().squeeze(-1)
