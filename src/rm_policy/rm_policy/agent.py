"""The acting side of the policy: one Actor network, versioned weights, batched sampling. No ROS here.

The Actor is built by :func:`rm_policy.variants.build_actor` exactly as the learner builds it, so a state dict
published by the learner (``Learner.policy_state_dict()``) fits it key for key and shape for shape. Weights arrive as CPU
tensors decoded from safetensors bytes (rm_msgs_py.convert.msg_to_weights); nothing is ever unpickled.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch

from rm_msgs_py.errors import MessageValidationError
from rm_policy.loading import StateDictMismatch, load_state_dict_checked
from rm_policy.nets import configure_speed
from rm_policy.noise import CorrelatedNoise
from rm_policy.variants import build_actor

INITIAL_VERSION = 0
"""Version tagged on actions of freshly initialised weights (``wait_for_weights=False``): the contract's first
version; the learner's initial weights are version 0 too."""


class Agent:
    """A Gaussian policy over stacked frames that samples (or takes the mean) for a batch of environments.

    Args:
        variant: variant or architecture name (rm_policy.variants).
        in_channels: C * k of a stacked state.
        action_dim: number of actuators.
        device: torch device for inference.
        seed: seed of the sampling generator (reproducible action noise).
        num_envs: environments whose noise processes this agent keeps (only with ``noise_correlation > 0``).
        noise_correlation: lag-1 autocorrelation of each environment's action noise (rm_policy.noise); 0 draws
            independent noise per step, as the paper does.
    """

    def __init__(
        self,
        variant: str,
        in_channels: int,
        action_dim: int,
        device: torch.device,
        seed: int,
        num_envs: int = 1,
        noise_correlation: float = 0.0,
    ) -> None:
        self.device = torch.device(device)
        # channels_last float32: at batch 1 on CPU 1.4 ms per Non-Local action against 2.0 ms NCHW, while bf16
        # autocast was slower (1.9 ms) there (bench/nets.py)
        self.actor = configure_speed(build_actor(variant, in_channels, action_dim), channels_last=True)
        self.actor.to(self.device).eval()
        self.action_dim = int(action_dim)
        self.version = INITIAL_VERSION
        self.has_weights = False
        """True once weights from the learner were loaded."""
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(int(seed))
        self.noise = (
            CorrelatedNoise(num_envs, self.action_dim, noise_correlation, self.generator)
            if noise_correlation > 0
            else None
        )
        """Per-environment correlated noise, or None for independent draws."""

    def load(self, state_dict: Mapping[str, torch.Tensor], version: int) -> None:
        """Replace the weights and take their version, all or nothing: every key, shape, dtype and value is
        checked before one tensor is copied (rm_policy.loading). Raises MessageValidationError on a state dict
        that does not fit the network (wrong variant, k, colors or action size, NaN/inf); the network and its
        version are then exactly as they were."""
        try:
            load_state_dict_checked(self.actor, state_dict)
        except StateDictMismatch as exc:
            raise MessageValidationError(
                f"policy weights v={version} do not fit this policy network ({exc}); expected a finite state dict "
                "of the same variant, k, colors and action size: check that the policy and learner configurations "
                "match"
            ) from None
        self.version = int(version)
        self.has_weights = True

    def start_episode(self, env: int) -> None:
        """``env`` starts a new episode: its correlated noise (if any) restarts at the next action."""
        if self.noise is not None:
            self.noise.restart(env)

    @torch.no_grad()
    def act(
        self, stacks: np.ndarray, deterministic: bool = False, envs: Sequence[int] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``stacks (B, C*k, H, W) uint8 -> (actions (B, A) float64, log pi(a|s) (B,) float64)``.

        ``deterministic`` takes the mean action (evaluation mode); the log-probability is then that of the mean.
        ``envs`` names the environment of each stack (default ``0 .. B-1``): with correlated noise each one
        continues its own process.
        """
        obs = torch.from_numpy(np.ascontiguousarray(stacks)).to(self.device)  # (B, C*k, H, W) uint8
        obs = obs.contiguous(memory_format=torch.channels_last)
        noise = None
        if self.noise is not None and not deterministic:
            noise = self.noise.draw(range(len(stacks)) if envs is None else envs)
        action, logp = self.actor.act(obs, deterministic=deterministic, generator=self.generator, noise=noise)
        return action.double().cpu().numpy(), logp.double().cpu().numpy()
