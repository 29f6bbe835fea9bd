"""The learning algorithm's configuration, without torch: ``LearnerConfig`` (Algorithm 1) and ``PPOConfig``.

The orchestrator, the learner node's configuration and ``--help`` import only this module; ``core.learner`` and
``core.ppo`` read these dataclasses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rm_msgs_py.config import check_choice
from rm_msgs_py.errors import ConfigError
from rm_policy.config import ARCHS, PRECISIONS, VARIANTS

AUGMENT_CHOICES = ("none", "reward", "all")
"""What ``LearnerConfig.augment`` may say: none, the reward network's inputs, or those and PPO's minibatches."""

REWARD_MODES = ("gail", "env", "constant")
"""``gail``: Algorithm 1's learned reward; ``env``: the environment's reward (plain RL); ``constant``: a constant
reward (survival-bias control)."""


@dataclass
class LearnerConfig:
    """Algorithm 1's hyperparameters and the learner's networks. PPO's own hyperparameters are a separate
    :class:`~rm_discriminator.core.ppo.PPOConfig` (its ``update_epochs`` / ``num_minibatch_updates`` are replaced here
    by ``t_max`` rounds of ``g_max`` minibatch updates)."""

    variant: str = "rm-nl-nl"
    """Which networks use relational blocks (paper's table): baseline, rm-l-l, rm-l-nl, rm-nl-nl."""
    arch: str = ""
    """Plain RL only (reward_mode=env): the policy and value stack, one of nature, impala, local, nonlocal (the
    paper's RL comparison); empty: the variant's policy/value stacks."""
    reward_mode: str = "gail"
    """gail (Algorithm 1, learned reward), env (plain RL on the environment's reward), constant (the reward is
    replaced by constant_reward: the survival-bias control)."""
    constant_reward: float = 1.0
    """The reward of every transition when reward_mode=constant (any positive constant rewards survival)."""
    k: int = 4
    """Frames per stacked state (paper: k=4 in most experiments)."""
    colors: int = 1
    """Channels per frame: 1 grayscale (paper), 3 RGB."""
    c_max: int = 1024
    """Transitions per rollout, all environments together (ppo-gail-pytorch rollout_len: 1024)."""
    t_max: int = 1
    """Rounds of (d_max discriminator updates, then g_max PPO updates) per rollout (Algorithm 1's t loop; the
    paper gives no value). 1: every PPO update of the iteration uses the rewards of the freshly updated
    discriminator, and the rewards are computed once per rollout (each round costs a discriminator pass over
    the whole rollout: README.md (Learning))."""
    d_max: int = 4
    """Discriminator minibatch updates per round (the paper gives no value). 4 x 128 agent stacks = half the
    rollout seen once per iteration while PPO sees it 4 times: 8 agent samples for PPO per discriminator sample,
    about ppo-gail-pytorch's ratio (g_steps 3 rollouts x 4 epochs per discriminator pass, d_steps 1). The
    discriminator with its gradient penalty is the most expensive network of an iteration (README.md (Learning))."""
    g_max: int = 0
    """PPO minibatch updates per round; 0: PPOConfig.update_epochs passes over the rollout spread over the t_max
    rounds, i.e. ceil(update_epochs x (c_max // minibatch_size) / t_max) (= 4 x 1024 / 128 = 32 with the
    defaults: ppo-gail-pytorch's 4 epochs of minibatches of 128)."""
    disc_lr: float = 5e-4
    """Adam learning rate of the reward network, constant (ppo-gail-pytorch d_lr: 5e-4)."""
    disc_batch_size: int = 128
    """Agent stacked states per discriminator minibatch, and as many expert ones (ppo-gail-pytorch uses its
    batch_size 128 for both sides)."""
    nu: float = 10.0
    """Weight of the gradient penalty (Gulrajani et al. 2017: 10; ppo-gail-pytorch: 10)."""
    disc_entropy_coef: float = 0.001
    """Weight of the Bernoulli-entropy bonus of the discriminator (ppo-gail-pytorch d_ent_reg_scale: 0.001)."""
    disc_spectral_norm: bool = True
    """Spectral normalisation on every layer of the reward network (paper; Miyato et al. 2018)."""
    total_steps: int = 1_000_000
    """Environment steps of the whole training run: PPO's learning rates decay linearly to 0 over it
    (ppo-gail-pytorch lr_schedule: linear); also the budget of the run_system default."""
    eval_batch_size: int = 256
    """Chunk size of the no-grad passes over a rollout (values, rewards): memory only, no effect on results."""
    precision: str = "auto"
    """Arithmetic of every network pass: auto (bf16 autocast where the device computes bf16 natively: CPUs with
    AMX or AVX512-BF16, CUDA GPUs; else fp32), fp32, or bf16. Parameters, losses and optimiser steps stay fp32."""
    channels_last: bool = True
    """channels_last (NHWC) memory format for the networks and their inputs: the same float32 arithmetic, laid out
    for oneDNN's fast CPU kernels. Measured by bench/learner.py (2 threads, c_max 256, quiet machine): baseline
    100 -> 174 env-steps/s, rm-nl-nl 55 -> 75. Off only to compare."""
    log_std_init: float = math.log(0.6)
    """Initial log standard deviation of the Gaussian policy (a learned state-independent vector): log(0.6) by
    default. Lower it where the expert's torques are small against 0.6: the agent's exploration noise then shows
    in every frame, and the discriminator separates the two by the jitter alone (Reacher: the shipped expert's
    mean |action| is 0.04; bench/learning_check.py uses log(0.15) there)."""
    standardize_rewards: bool = False
    """Standardise the rewards of each rollout, (r - mean) / std, before GAE (off by default, as in the paper).
    The discriminator's logits drift as a whole from one iteration to the next (measured on Reacher: the mean
    surrogate reward moved between 0.5 and 1.0 while its spread within a rollout was 0.04-0.16), and with
    bootstrapped time limits the value targets are about r / (1 - gamma) = 60: the critic spent the first 30k
    steps chasing that level (explained variance 0) instead of the differences between states. Removing the
    rollout's mean changes no policy on a task without early termination (Reacher-v5), but on a task that ends
    when the agent falls it turns below-average rewards into a reason to fall: keep it off there. Applies to
    every reward_mode (a constant reward becomes 0); the reward/ metrics are those before standardising."""
    device: str = "auto"
    """auto (CUDA when present), cpu or cuda."""
    seed: int = 0
    """Seed of the networks' initialisation and of the learner's minibatch / interpolation / action RNGs."""
    augment: str = "none"
    """Random-shift augmentation (beyond the paper; rm_discriminator.core.augment): none; reward = the reward
    network's inputs (agent and expert stacks, before the gradient penalty); all = also PPO's minibatches."""

    def __post_init__(self) -> None:
        check_choice("variant", self.variant, VARIANTS)
        check_choice("augment", self.augment, AUGMENT_CHOICES)
        if self.augment == "reward" and self.reward_mode != "gail":
            raise ConfigError(
                f"invalid augment 'reward' with reward_mode {self.reward_mode!r}: there is no reward network to "
                "augment; use augment all (the policy/value minibatches) or none"
            )
        check_choice("reward_mode", self.reward_mode, REWARD_MODES)
        if self.arch:
            check_choice("arch", self.arch, ARCHS)
            if self.reward_mode == "gail":
                raise ConfigError(
                    f"invalid arch {self.arch!r} with reward_mode gail: arch selects the plain-RL stacks "
                    "(reward_mode env or constant); for imitation choose the networks with variant"
                )
        check_choice("colors", self.colors, (1, 3))
        check_choice("device", self.device, ("auto", "cpu", "cuda"))
        check_choice("precision", self.precision, PRECISIONS)
        for name in ("k", "c_max", "t_max", "disc_batch_size", "total_steps", "eval_batch_size"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"invalid {name} {getattr(self, name)!r}: expected an integer >= 1")
        for name in ("d_max", "g_max", "seed"):
            if int(getattr(self, name)) < 0:
                raise ConfigError(f"invalid {name} {getattr(self, name)!r}: expected an integer >= 0")
        for name in ("disc_lr",):
            if not getattr(self, name) > 0:
                raise ConfigError(f"invalid {name} {getattr(self, name)!r}: expected a value > 0")
        for name in ("nu", "disc_entropy_coef"):
            if getattr(self, name) < 0:
                raise ConfigError(f"invalid {name} {getattr(self, name)!r}: expected a value >= 0")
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
    """Hyperparameters of PPO. Defaults: lionelblonde/ppo-gail-pytorch (tasks/train_mujoco_gail.yaml), the first
    author's public code, unless a field says otherwise."""

    learning_rate: float = 2.5e-4
    """Adam learning rate of the policy and of the value network (ppo-gail-pytorch: 2.5e-4 for both)."""
    anneal_lr: bool = True
    """Decay the learning rate linearly to 0 over training (ppo-gail-pytorch: linear decay); the caller passes
    the training progress in [0, 1] to :meth:`PPO.update`."""
    clip_coef: float = 0.2
    """PPO clipping epsilon of the probability ratio (ppo-gail-pytorch, Schulman 2017: 0.2)."""
    update_epochs: int = 4
    """Passes over the batch per update (ppo-gail-pytorch: 4)."""
    minibatch_size: int = 128
    """Transitions per minibatch (ppo-gail-pytorch: 128)."""
    gamma: float = 0.99
    """Discount factor (ppo-gail-pytorch: 0.99)."""
    gae_lambda: float = 0.95
    """GAE lambda (ppo-gail-pytorch, Schulman 2016: 0.95)."""
    max_grad_norm: float = 0.5
    """Gradient-norm clip, applied to the policy and the value network separately (ppo-gail-pytorch: 0.5)."""
    ent_coef: float = 0.0
    """Entropy bonus weight (ppo-gail-pytorch: 0; its Gaussian log-std is a fixed-init learned parameter)."""
    vf_coef: float = 1.0
    """Weight of the value loss in the summed loss. With separate networks and optimisers (the default here and
    in ppo-gail-pytorch) it only rescales the value gradient before clipping; 1.0 keeps it as is."""
    clip_value_loss: bool = False
    """Clip the value prediction around the old value like the ratio (Schulman's baselines). Off: Andrychowicz
    et al. 2021 ('What matters in on-policy RL') found it does not help and can hurt."""
    normalize_advantages: bool = True
    """Normalise the advantages to zero mean, unit std within each minibatch (baselines, ppo-gail-pytorch)."""
    target_kl: float | None = None
    """Stop the update early once a minibatch's approx-KL (k3 estimator) exceeds this, before its step
    (Stable-Baselines3's convention); None: never stop early (ppo-gail-pytorch)."""
    num_minibatch_updates: int = 0
    """If > 0: do exactly this many minibatch updates (Algorithm 1's g_max), drawing fresh permutations of the
    batch as needed, instead of ``update_epochs`` full passes; 0: ``update_epochs`` passes."""

    def __post_init__(self) -> None:
        positive = {
            "learning_rate": self.learning_rate,
            "clip_coef": self.clip_coef,
            "update_epochs": self.update_epochs,
            "minibatch_size": self.minibatch_size,
            "max_grad_norm": self.max_grad_norm,
        }
        for name, value in positive.items():
            if not value > 0:
                raise ConfigError(f"PPOConfig.{name}={value!r}: expected a value > 0")
        for name, value in {"gamma": self.gamma, "gae_lambda": self.gae_lambda}.items():
            if not 0.0 <= value <= 1.0:
                raise ConfigError(f"PPOConfig.{name}={value!r}: expected a value in [0, 1]")
        for name, value in {"ent_coef": self.ent_coef, "vf_coef": self.vf_coef}.items():
            if value < 0:
                raise ConfigError(f"PPOConfig.{name}={value!r}: expected a value >= 0")
        if self.target_kl is not None and not self.target_kl > 0:
            raise ConfigError(f"PPOConfig.target_kl={self.target_kl!r}: expected None (no early stop) or > 0")
        if self.num_minibatch_updates < 0:
            raise ConfigError(
                f"PPOConfig.num_minibatch_updates={self.num_minibatch_updates!r}: expected 0 "
                "(update_epochs full passes) or a positive number of minibatch updates"
            )
