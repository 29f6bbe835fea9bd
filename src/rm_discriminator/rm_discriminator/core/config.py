"""The learner's algorithm configs, without torch: :class:`LearnerConfig` (Algorithm 1) and :class:`PPOConfig`.

They are sections of the run's configuration (``--algo.nu 5``, ``--ppo.learning-rate 3e-4``; YAML ``algo:`` /
``ppo:``) and of the learner node's ROS parameters (``algo.nu``, ``ppo.learning_rate``). Where the defaults come
from, and the measurements behind them: docs/benchmarks.md (Configuration defaults).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rm_msgs_py.config import check_choice, check_range
from rm_msgs_py.errors import ConfigError
from rm_msgs_py.runtime import DEVICES
from rm_policy.config import ARCHS, PRECISIONS, VARIANTS
from rm_sim.framestack import check_k

REWARD_MODES = ("gail", "env", "constant")
"""``gail``: Algorithm 1's learned reward; ``env``: the environment's reward (plain RL); ``constant``: a constant
reward (survival-bias control)."""
AUGMENT_CHOICES = ("none", "reward", "policy", "all")
"""Random-shift augmentation (rm_discriminator.core.augment): none, the reward network's inputs, PPO's
policy/value minibatches, or both."""
AUGMENTS_REWARD = ("reward", "all")
"""The augment choices that shift the reward network's inputs."""
AUGMENTS_POLICY = ("policy", "all")
"""The augment choices that shift the states of PPO's policy/value minibatches."""


@dataclass
class LearnerConfig:
    """Algorithm 1's hyperparameters and the learner's networks (PPO's own: PPOConfig)."""

    variant: str = "rm-nl-nl"
    """Which networks use relational blocks: baseline, rm-l-l, rm-l-nl or rm-nl-nl."""
    arch: str = ""
    """Plain RL only: policy and value stack, one of nature, impala, local, nonlocal; empty: the variant's."""
    reward_mode: str = "gail"
    """gail (learned reward), env (plain RL on the environment's reward) or constant (survival-bias control)."""
    constant_reward: float = 1.0
    """The reward of every transition when reward_mode is constant."""
    k: int = 4
    """Frames per stacked state."""
    colors: int = 1
    """Channels per frame: 1 grayscale, 3 RGB."""
    c_max: int = 1024
    """Transitions per rollout, all environments together."""
    t_max: int = 1
    """Rounds of (d_max discriminator updates, then g_max PPO updates) per rollout."""
    d_max: int = 4
    """Discriminator minibatch updates per round."""
    g_max: int = 0
    """PPO minibatch updates per round; 0: ppo.update_epochs passes over the rollout, spread over the t_max rounds."""
    disc_lr: float = 5e-4
    """Adam learning rate of the reward network (constant)."""
    disc_batch_size: int = 128
    """Agent stacked states per discriminator minibatch, and as many expert ones."""
    nu: float = 10.0
    """Weight of the gradient penalty."""
    disc_entropy_coef: float = 0.001
    """Weight of the Bernoulli-entropy bonus of the discriminator."""
    disc_spectral_norm: bool = True
    """Spectral normalisation on every layer of the reward network."""
    total_steps: int = 1_000_000
    """Environment steps of this learner's training: PPO's learning rates decay linearly to 0 over it."""
    eval_batch_size: int = 256
    """Chunk size of the no-grad passes over a rollout (memory only, no effect on results)."""
    precision: str = "auto"
    """Arithmetic of every network pass: auto (bf16 where the device computes it natively, else fp32), fp32 or bf16."""
    channels_last: bool = True
    """channels_last (NHWC) memory format for the networks and their inputs (same arithmetic, faster on CPUs)."""
    log_std_init: float = math.log(0.6)
    """Initial log standard deviation of the Gaussian policy."""
    standardize_rewards: bool = False
    """Standardise the rewards of each rollout, (r - mean) / std, before GAE (keep off where episodes end early)."""
    device: str = "auto"
    """auto (CUDA when present), cpu or cuda."""
    seed: int = 0
    """Seed of the networks' initialisation and of the learner's random draws."""
    augment: str = "none"
    """Random-shift augmentation: none, reward (the reward network's inputs), policy (PPO's minibatches) or all."""
    augment_pad: int = 4
    """Largest shift of the augmentation in pixels, each direction (DrQ / RAD: 4)."""

    def __post_init__(self) -> None:
        check_choice("variant", self.variant, VARIANTS)
        check_choice("augment", self.augment, AUGMENT_CHOICES)
        if self.augment == "reward" and self.reward_mode != "gail":
            raise ConfigError(
                f"invalid augment 'reward' with reward_mode {self.reward_mode!r}: there is no reward network to "
                "augment; use augment policy (the policy/value minibatches) or none"
            )
        if not (isinstance(self.augment_pad, int) and 0 <= self.augment_pad <= 42):
            raise ConfigError(
                f"invalid augment_pad {self.augment_pad!r}: expected an integer number of pixels in [0, 42] "
                "(half the 84-pixel frame)"
            )
        check_choice("reward_mode", self.reward_mode, REWARD_MODES)
        if self.arch:
            check_choice("arch", self.arch, ARCHS)
            if self.reward_mode == "gail":
                raise ConfigError(
                    f"invalid arch {self.arch!r} with reward_mode gail: arch selects the plain-RL stacks "
                    "(reward_mode env or constant); for imitation choose the networks with variant"
                )
        check_k(self.k)
        check_choice("colors", self.colors, (1, 3))
        check_choice("device", self.device, DEVICES)
        check_choice("precision", self.precision, PRECISIONS)
        for name in ("c_max", "t_max", "disc_batch_size", "total_steps", "eval_batch_size"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"invalid {name} {getattr(self, name)!r}: expected an integer >= 1")
        for name in ("d_max", "g_max", "seed"):
            if int(getattr(self, name)) < 0:
                raise ConfigError(f"invalid {name} {getattr(self, name)!r}: expected an integer >= 0")
        for name in ("nu", "disc_entropy_coef"):
            if getattr(self, name) < 0:
                raise ConfigError(f"invalid {name} {getattr(self, name)!r}: expected a value >= 0")
        if not self.disc_lr > 0:
            raise ConfigError(f"invalid disc_lr {self.disc_lr!r}: expected a value > 0")
        if not (math.isfinite(self.log_std_init) and -10.0 <= self.log_std_init <= 2.0):
            raise ConfigError(
                f"invalid log_std_init {self.log_std_init!r}: expected a finite value in [-10, 2] (log of the "
                "initial policy standard deviation, e.g. -0.51 = log(0.6))"
            )
        if not math.isfinite(self.constant_reward):
            raise ConfigError(f"invalid constant_reward {self.constant_reward!r}: expected a finite value")

    @property
    def in_channels(self) -> int:
        """Input channels of every network: colors x k."""
        return self.colors * self.k

    @property
    def policy_arch(self) -> str:
        """Name given to the policy/value builders: the plain-RL arch, or the variant."""
        return self.arch or self.variant

    @property
    def learns_reward(self) -> bool:
        """Whether a discriminator is trained (reward_mode gail)."""
        return self.reward_mode == "gail"


@dataclass
class PPOConfig:
    """Hyperparameters of PPO (defaults: lionelblonde/ppo-gail-pytorch, the first author's public code)."""

    learning_rate: float = 2.5e-4
    """Adam learning rate of the policy and of the value network."""
    anneal_lr: bool = True
    """Decay the learning rate linearly to 0 over training."""
    clip_coef: float = 0.2
    """PPO clipping epsilon of the probability ratio."""
    update_epochs: int = 4
    """Passes over the batch per update."""
    minibatch_size: int = 128
    """Transitions per minibatch."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    max_grad_norm: float = 0.5
    """Gradient-norm clip, applied to the policy and the value network separately."""
    ent_coef: float = 0.0
    """Entropy bonus weight."""
    vf_coef: float = 1.0
    """Weight of the value loss in the summed loss (with separate optimisers it only rescales before clipping)."""
    clip_value_loss: bool = False
    """Clip the value prediction around the old value like the ratio."""
    normalize_advantages: bool = True
    """Normalise the advantages to zero mean, unit std within each minibatch."""
    target_kl: float | None = None
    """Stop the update early once a minibatch's approx-KL exceeds this; None: never stop early."""
    num_minibatch_updates: int = 0
    """If > 0: exactly this many minibatch updates instead of update_epochs full passes."""

    def __post_init__(self) -> None:
        for name in ("learning_rate", "clip_coef", "update_epochs", "minibatch_size", "max_grad_norm"):
            value = getattr(self, name)
            if not value > 0:
                raise ConfigError(f"invalid {name} {value!r}: expected a value > 0")
        for name in ("gamma", "gae_lambda"):
            check_range(name, getattr(self, name), 0.0, 1.0)
        for name in ("ent_coef", "vf_coef", "num_minibatch_updates"):
            check_range(name, getattr(self, name), 0)
        if self.target_kl is not None and not self.target_kl > 0:
            raise ConfigError(
                f"invalid target_kl {self.target_kl!r}: expected None (no early stop) or a value > 0"
            )
