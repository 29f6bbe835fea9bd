"""Temporally correlated exploration noise for the Gaussian policy (beyond the paper; off by default).

With white noise a balancing policy keeps the cart within a centimetre of where it starts: each step's push is
undone by the next. A first-order autoregressive process per environment,

    eps_0 ~ N(0, 1),    eps_t = rho * eps_{t-1} + sqrt(1 - rho^2) * w_t,    w_t ~ N(0, 1),

keeps every step's marginal N(0, 1) (so the action ``mean + std * eps_t`` has the policy's own per-step density,
and PPO's ratio is computed as with white noise) while a push lasts about 1 / (1 - rho) steps. This is the
"correlated action sampling" of Hollenstein et al. (2024, colored noise in PPO) in its simplest form: an
Ornstein-Uhlenbeck process sampled at the control rate. ``rho = 0`` is white noise.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch


class CorrelatedNoise:
    """Standard-normal noise ``(num_envs, action_dim)`` with lag-1 autocorrelation ``rho`` in each environment.

    Args:
        num_envs: environments served (one process each).
        action_dim: actuators per environment.
        rho: lag-1 autocorrelation in [0, 1); 0 gives independent draws.
        generator: the torch generator the draws come from (the caller's seeded sampling stream).
    """

    def __init__(self, num_envs: int, action_dim: int, rho: float, generator: torch.Generator) -> None:
        if not 0.0 <= rho < 1.0:
            raise ValueError(f"CorrelatedNoise: rho={rho!r} must be in [0, 1) (0 = white noise)")
        self.rho = float(rho)
        self.generator = generator
        self.state = torch.zeros(num_envs, action_dim, device=generator.device)
        self.fresh = torch.ones(num_envs, dtype=torch.bool, device=generator.device)
        """Per env: the next draw starts a new process (an episode start)."""

    def restart(self, env: int) -> None:
        """Start ``env``'s process afresh at its next draw (call at each episode start)."""
        self.fresh[env] = True

    def draw(self, envs: Sequence[int]) -> torch.Tensor:
        """The next noise of ``envs`` ``(len(envs), action_dim)``, advancing their processes by one step."""
        idx = torch.as_tensor(list(envs), dtype=torch.long, device=self.state.device)
        w = torch.randn(len(idx), self.state.shape[1], generator=self.generator, device=self.state.device)
        carried = self.rho * self.state[idx] + math.sqrt(1.0 - self.rho**2) * w
        eps = torch.where(self.fresh[idx, None], w, carried)
        self.state[idx] = eps
        self.fresh[idx] = False
        return eps
