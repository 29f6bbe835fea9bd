"""Algorithm 1 of the paper (Relational Mimic) on a rollout, without ROS: reward learning + PPO.

One iteration (:meth:`Learner.update`), given a rollout ``C`` of ``c_max`` transitions collected with the current
policy and an expert sampler over the video demonstrations:

    for t in 1..t_max:
        for d in 1..d_max:   # reward learning
            B^c  <- uniform minibatch of the agent's stacked states s^k_{t+1} from C
            B^c_e <- equal-sized uniform minibatch of expert stacked states (same k, same frame rate)
            omega <- Adam step on  BCE(B^c, agent=0) + BCE(B^c_e, expert=1) - ent * H + nu * GP
        r_t <- softplus(logit_omega(s^k_{t+1})) = -log(1 - D_omega(s^k_{t+1}))  for every transition of C
        advantages, returns <- GAE(r, V(s_t), V(s_{t+1}), terminated, truncated)
        for g in 1..g_max:   # policy and value
            PPO minibatch update of theta, phi (rm_discriminator.core.ppo)

The paper's Algorithm 1 writes the reward into ``C`` at collection time; here it is recomputed from the current
discriminator after each round of D updates (the same ``r_omega(s^k_{t+1})`` with a fresher omega, and the
collection side then needs no discriminator). The expert demonstrations carry no actions and no reward: only
their stacked states are used. ``reward_mode="env"`` is plain RL on the environment's reward (the paper's RL
comparison) and ``reward_mode="constant"`` replaces the reward by a constant (the survival-bias control of
Kostrikov et al. 2019); neither trains a discriminator.

Episode ends follow gymnasium and the paper: ``terminated`` is absorbing (no bootstrap), ``truncated`` (time
limit) bootstraps from ``V(s^k_{t+1})`` of the true final stacked state (``Rollout.next_obs``).
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import torch
from torch.nn.utils import parametrize

from rm_discriminator.core import distributed
from rm_discriminator.core.augment import random_shift
from rm_discriminator.core.config import AUGMENTS_POLICY, AUGMENTS_REWARD, LearnerConfig, PPOConfig
from rm_discriminator.core.gail import discriminator_loss, gradient_penalty, reward_stats, surrogate_reward
from rm_discriminator.core.ppo import PPO, GradHook, adam, compute_gae, normalize
from rm_discriminator.core.reward_net import build_discriminator
from rm_msgs_py.errors import ConfigError
from rm_msgs_py.runtime import keep_freed_memory, resolve_device
from rm_policy.framestack import FrameStack
from rm_policy.nets import autocast_context, configure_speed, resolve_precision
from rm_policy.variants import build_actor, build_critic

__all__ = [
    "Collector",
    "ExpertSampler",
    "Learner",
    "Rollout",
    "StackSampler",
    "collect_rollout",
]


class ExpertSampler(Protocol):
    """Anything that samples expert stacked states (``rm_sim.demos.DemoDataset``, :class:`StackSampler`)."""

    def sample(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """``(batch_size, C*k, 84, 84)`` uint8 expert stacked states, drawn uniformly."""
        ...


class StackSampler:
    """An expert sampler over stacked states already in memory, ``(M, C*k, H, W)`` uint8 (tests, benchmarks)."""

    def __init__(self, stacks: np.ndarray) -> None:
        stacks = np.asarray(stacks)
        if stacks.dtype != np.uint8 or stacks.ndim != 4 or len(stacks) == 0:
            raise ValueError(
                f"StackSampler: got {stacks.dtype} array of shape {stacks.shape}; expected a non-empty uint8 "
                "array of stacked states (M, C*k, H, W)"
            )
        self.stacks = np.ascontiguousarray(stacks)

    def __len__(self) -> int:
        return len(self.stacks)

    def sample(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """Uniform draw (without replacement when possible) of ``batch_size`` stacked states."""
        idx = rng.choice(len(self.stacks), size=batch_size, replace=batch_size > len(self.stacks))
        return self.stacks[idx]


@dataclass
class Rollout:
    """On-policy transitions of N environments over T steps (T x N transitions), all numpy.

    Row ``(t, n)`` is ``s^k_t --a_t--> s^k_{t+1}`` of environment n. ``next_obs`` is the TRUE next stacked state,
    also when the episode ended there (the final frame, not the first one of the next episode); within an
    episode ``next_obs[t] == obs[t + 1]``.
    """

    obs: np.ndarray
    """``(T, N, C*k, 84, 84)`` uint8 stacked states ``s^k_t``."""
    next_obs: np.ndarray
    """``(T, N, C*k, 84, 84)`` uint8 stacked states ``s^k_{t+1}`` (the discriminator's input)."""
    actions: np.ndarray
    """``(T, N, A)`` float32 actions as sampled (before the simulator's clipping)."""
    log_probs: np.ndarray
    """``(T, N)`` float32 log-probabilities of the actions under the policy that acted."""
    terminated: np.ndarray
    """``(T, N)`` bool: ``s_{t+1}`` is terminal (absorbing, no bootstrap)."""
    truncated: np.ndarray
    """``(T, N)`` bool: the episode was cut by the time limit at ``s_{t+1}`` (bootstrap from its value)."""
    env_rewards: np.ndarray
    """``(T, N)`` float32 true rewards: monitoring only, except in reward_mode env."""
    values: np.ndarray | None = None
    """``(T, N)`` float32 ``V(s^k_t)`` under the critic that the update starts from, computed during collection
    (the critic does not change then); None: :meth:`Learner.update` computes them."""

    def __post_init__(self) -> None:
        if self.obs.ndim != 5 or self.obs.dtype != np.uint8:
            raise ValueError(
                f"Rollout.obs: got {self.obs.dtype} array of shape {self.obs.shape}; expected uint8 "
                "(T, N, C*k, 84, 84) stacked states"
            )
        t, n = self.obs.shape[:2]
        expected = {
            "next_obs": (self.obs.shape, np.uint8),
            "actions": ((t, n, self.actions.shape[-1] if self.actions.ndim == 3 else -1), None),
            "log_probs": ((t, n), None),
            "terminated": ((t, n), None),
            "truncated": ((t, n), None),
            "env_rewards": ((t, n), None),
        }
        if self.values is not None:
            expected["values"] = ((t, n), None)
        for name, (shape, dtype) in expected.items():
            arr = getattr(self, name)
            if tuple(arr.shape) != tuple(shape) or (dtype is not None and arr.dtype != dtype):
                raise ValueError(
                    f"Rollout.{name}: got {arr.dtype} array of shape {arr.shape}; expected shape {shape} "
                    f"(T={t} steps x N={n} envs{', ' + np.dtype(dtype).name if dtype else ''}) matching obs"
                )

    @property
    def num_steps(self) -> int:
        """Steps per environment, T."""
        return int(self.obs.shape[0])

    @property
    def num_envs(self) -> int:
        """Environments, N."""
        return int(self.obs.shape[1])

    @property
    def num_transitions(self) -> int:
        """T x N."""
        return self.num_steps * self.num_envs


# ------------------------------------------------------------------------------------------------- learner


def _seeded_generator(seed: int, device: torch.device) -> torch.Generator:
    g = torch.Generator(device=device)
    g.manual_seed(int(seed))
    return g


class Learner:
    """The actor, critic and discriminator, their optimisers and Algorithm 1's update.

    Args:
        config: Algorithm 1's configuration.
        action_dim: number of actuators.
        ppo: PPO's hyperparameters (defaults: :class:`PPOConfig`'s).
        group: the learner group for gradient averaging (None: a single learner).
    """

    def __init__(
        self,
        config: LearnerConfig,
        action_dim: int,
        ppo: PPOConfig | None = None,
        group: distributed.LearnerGroup | None = None,
    ) -> None:
        if int(action_dim) < 1:
            raise ConfigError(f"invalid action_dim {action_dim!r}: expected the number of actuators (>= 1)")
        self.config = config
        self.ppo_config = ppo if ppo is not None else PPOConfig()
        self.action_dim = int(action_dim)
        self.group = group if group is not None else distributed.LearnerGroup(0, 1, None)
        if self.group.world_size > 1 and self.ppo_config.target_kl is not None:
            raise ConfigError(
                f"invalid target_kl {self.ppo_config.target_kl!r} with {self.group.world_size} learners: an early "
                "stop on one learner would leave the others waiting in the gradient all_reduce; use target_kl None"
            )
        self.device = resolve_device(config.device)
        keep_freed_memory()  # each step reuses its predecessor's tensors' pages (no page fault per new tensor)
        cin = config.in_channels
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            self.actor = build_actor(
                config.policy_arch, cin, self.action_dim, log_std_init=config.log_std_init
            )
            self.critic = build_critic(config.policy_arch, cin)
            self.disc = (
                build_discriminator(config.variant, cin, spectral_norm=config.disc_spectral_norm)
                if config.learns_reward
                else None
            )
        for m in self.modules:
            m.to(self.device)
            configure_speed(m, channels_last=config.channels_last)
        distributed.broadcast_parameters(self.modules)  # identical start on every learner (no-op for one)
        self.actor_optimizer, self.critic_optimizer = PPO.make_optimizers(
            self.actor, self.critic, self.ppo_config
        )
        self.disc_optimizer = adam(self.disc.parameters(), config.disc_lr) if self.disc else None
        self.bf16 = resolve_precision(config.precision, self.device)
        """Whether the network passes autocast to bfloat16 (``config.precision`` resolved on this device)."""
        self.ppo = PPO(
            self.actor, self.critic, self.actor_optimizer, self.critic_optimizer, self.ppo_config, self.bf16
        )
        # explicit RNGs: numpy for minibatch / expert sampling, torch (CPU) for PPO permutations, torch (device)
        # for the interpolation coefficients of the gradient penalty and for action sampling
        self.rng = np.random.default_rng(config.seed)
        self.torch_generator = _seeded_generator(config.seed, torch.device("cpu"))
        self.device_generator = _seeded_generator(config.seed + 1, self.device)
        # augmentation: its own stream (seed + 2), so that augment none leaves every other stream as it was
        self.augment_generator = (
            _seeded_generator(config.seed + 2, self.device) if config.augment != "none" else None
        )
        self._deferred_critic: tuple[list, int, float] | None = None
        """The critic's PPO steps left by ``update(..., defer_critic=True)``, for :meth:`finish_update`."""
        self._critic_thread: ThreadPoolExecutor | None = None
        """The thread :meth:`start_critic` runs those steps on (made at its first call, one torch thread)."""
        self._critic_future: Future | None = None
        """The steps running there, until :meth:`finish_update` collects their metrics."""
        self.iteration = 0
        """Algorithm-1 iterations done."""
        self.env_steps = 0
        """Environment transitions learned from (all rollouts together, this learner only)."""

    # ---------------------------------------------------------------------------------------- properties
    @property
    def modules(self) -> list[torch.nn.Module]:
        """The networks: actor, critic and (reward_mode gail) discriminator."""
        return [m for m in (self.actor, self.critic, self.disc) if m is not None]

    @property
    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        """The optimisers by name."""
        opts = {"actor": self.actor_optimizer, "critic": self.critic_optimizer}
        if self.disc_optimizer is not None:
            opts["disc"] = self.disc_optimizer
        return opts

    def g_max_for(self, num_transitions: int) -> int:
        """PPO minibatch updates per round for a rollout of ``num_transitions``."""
        if self.config.g_max > 0:
            return self.config.g_max
        per_epoch = max(1, num_transitions // min(self.ppo_config.minibatch_size, num_transitions))
        return max(1, math.ceil(self.ppo_config.update_epochs * per_epoch / self.config.t_max))

    # ---------------------------------------------------------------------------------------- acting
    def _autocast(self):
        return autocast_context(self.device, self.bf16)

    def to_device(self, stacks: np.ndarray) -> torch.Tensor:
        """``(N, C*k, 84, 84)`` uint8 stacked states as a uint8 tensor on the learner's device, in the networks'
        memory format (channels_last when configured); the networks scale pixels themselves."""
        x = torch.from_numpy(np.ascontiguousarray(stacks)).to(self.device, non_blocking=True)
        if self.config.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return x

    @torch.no_grad()
    def act(self, stacks: np.ndarray, deterministic: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Actions for ``(N, C*k, 84, 84)`` uint8 stacked states: ``(actions (N, A) float32, log_probs (N,))``."""
        obs = self.to_device(stacks)
        self.actor.eval()
        with self._autocast():
            action, logp = self.actor.act(obs, deterministic=deterministic, generator=self.device_generator)
        self.actor.train()
        return action.float().cpu().numpy(), logp.float().cpu().numpy()

    def policy_state_dict(self) -> dict[str, torch.Tensor]:
        """The actor's parameters and buffers as contiguous CPU tensors (for publishing weights)."""
        return {k: v.detach().to("cpu").contiguous().clone() for k, v in self.actor.state_dict().items()}

    def augment(self, stacks: torch.Tensor) -> torch.Tensor:
        """``rm_discriminator.core.augment.random_shift`` of ``(B, C*k, 84, 84)`` stacks, from the augment stream."""
        return random_shift(stacks, self.augment_generator, pad=self.config.augment_pad)

    # ---------------------------------------------------------------------------------------- no-grad passes
    @torch.no_grad()
    def _chunked(self, module: torch.nn.Module, x: torch.Tensor) -> torch.Tensor:
        was_training = module.training
        module.eval()  # spectral norm: no power iteration outside the discriminator's own updates
        out = []
        for i in range(0, x.shape[0], self.config.eval_batch_size):
            with self._autocast():
                out.append(module(x[i : i + self.config.eval_batch_size]).float())
        module.train(was_training)
        return torch.cat(out)

    def values(self, obs: torch.Tensor) -> torch.Tensor:
        """``V(obs)`` for a flat ``(M, C*k, 84, 84)`` tensor, no grad: ``(M,)``."""
        return self._chunked(self.critic, obs)

    def rewards(self, next_obs: torch.Tensor) -> torch.Tensor:
        """The surrogate reward ``softplus(logit(s^k_{t+1}))`` for a flat tensor of stacked states, no grad."""
        if self.disc is None:
            raise ConfigError(f"rewards(): reward_mode {self.config.reward_mode!r} has no discriminator")
        return surrogate_reward(self._chunked(self.disc, next_obs))

    # ---------------------------------------------------------------------------------------- updates
    def discriminator_update(self, agent: torch.Tensor, expert: torch.Tensor) -> dict[str, float]:
        """One Adam step of the reward network on an equal mixture of agent and expert stacked states."""
        assert self.disc is not None and self.disc_optimizer is not None
        cfg = self.config
        b = agent.shape[0]
        self.disc.train()
        # the spectrally normalised weights are computed once (one power iteration) for both passes
        with parametrize.cached(), self._autocast():
            logits = self.disc(torch.cat([agent, expert]))  # (2B,) agent then expert
            loss, stats = discriminator_loss(logits[:b], logits[b:], entropy_coef=cfg.disc_entropy_coef)
            if cfg.nu > 0:
                gp, gp_stats = gradient_penalty(self.disc, expert, agent, generator=self.device_generator)
                loss = loss + cfg.nu * gp
                stats.update(gp_stats)
        self.disc_optimizer.zero_grad(set_to_none=True)
        # the parameters' gradients only: the penalty's interpolates are a leaf of the graph too, and their
        # gradient (through the first convolution's slow 4-channel input-gradient kernel) would be thrown away
        loss.backward(inputs=[p for group in self.disc_optimizer.param_groups for p in group["params"]])
        distributed.average_gradients([self.disc])
        self.disc_optimizer.step()
        stats["losses/disc_total"] = float(loss.detach())
        return stats

    def update(
        self,
        rollout: Rollout,
        expert_sampler: ExpertSampler | None = None,
        defer_critic: bool = False,
        wait_for_values: Callable[[], np.ndarray] | None = None,
    ) -> dict[str, float]:
        """One Algorithm-1 iteration on ``rollout``; returns namespaced metrics (``disc/``, ``losses/``,
        ``reward/``, ``ppo/``, ``charts/``).

        ``defer_critic``: return once the policy is updated and leave the value network's PPO steps to
        :meth:`finish_update` or :meth:`start_critic` (their metrics come from there). The next rollout needs
        only the new policy, so a caller can publish it first and update the critic while that rollout is
        collected: the same steps as without deferring, in the same order.

        ``wait_for_values``: called once the first round's rewards are computed, it returns ``V(s_t)`` of the
        rollout, ``(T, N)`` (in place of ``rollout.values``): the discriminator's updates need no value network,
        so the previous iteration's critic steps (:meth:`start_critic`) may still be running until then, and
        the caller finishes them and the values inside this call. The same numbers as values given up front.
        """
        if wait_for_values is None:
            self.finish_update()  # a deferred critic update always comes before the next iteration
        cfg = self.config
        if rollout.obs.shape[2] != cfg.in_channels:
            raise ValueError(
                f"Learner.update: rollout stacks have {rollout.obs.shape[2]} channels but the learner was built "
                f"for colors x k = {cfg.colors} x {cfg.k} = {cfg.in_channels}; collect with the same k and colors"
            )
        if rollout.actions.shape[-1] != self.action_dim:
            raise ValueError(
                f"Learner.update: rollout actions have {rollout.actions.shape[-1]} dims but the learner was built "
                f"for action_dim {self.action_dim}"
            )
        if cfg.learns_reward and expert_sampler is None:
            raise ValueError(
                "Learner.update: reward_mode gail needs an expert_sampler (e.g. rm_sim.demos.DemoDataset) "
                "giving expert stacked states; pass one, or use reward_mode env / constant"
            )
        start = time.perf_counter()
        t_len, n_envs = rollout.num_steps, rollout.num_envs
        m = rollout.num_transitions
        stack_shape = rollout.obs.shape[2:]
        obs = self.to_device(rollout.obs.reshape(m, *stack_shape))  # (M, C*k, 84, 84) uint8
        next_obs = self.to_device(rollout.next_obs.reshape(m, *stack_shape))  # (M, C*k, 84, 84) uint8
        actions = torch.as_tensor(rollout.actions.reshape(m, -1), dtype=torch.float32, device=self.device)
        old_log_prob = torch.as_tensor(rollout.log_probs.reshape(m), dtype=torch.float32, device=self.device)
        terminated = torch.as_tensor(rollout.terminated, dtype=torch.bool, device=self.device)  # (T, N)
        truncated = torch.as_tensor(rollout.truncated, dtype=torch.bool, device=self.device)  # (T, N)

        clock = PhaseClock()

        def rollout_values(given: np.ndarray | None) -> tuple[torch.Tensor, torch.Tensor]:
            # V(s_t) (given by the collector, or computed here), and V(s_{t+1}): equal to V(s_{t+1} = obs[t+1])
            # inside an episode, so the critic only runs on next_obs where the episode was truncated or at the
            # last step of the rollout (terminal: no bootstrap)
            if given is not None:
                values = torch.as_tensor(given, dtype=torch.float32, device=self.device)
                values = values.contiguous()  # (T, N): views of it below
            else:
                values = self.values(obs).view(t_len, n_envs)
            next_values = torch.zeros_like(values)
            next_values[:-1] = values[1:]
            need = truncated.clone()
            need[-1] |= ~terminated[-1]
            flat_need = need.view(-1).nonzero().squeeze(-1)
            if flat_need.numel():
                next_values.view(-1)[flat_need] = self.values(next_obs[flat_need])
            return values, torch.where(terminated, torch.zeros_like(next_values), next_values)

        values = next_values = None
        if wait_for_values is None:
            with clock("values"):
                values, next_values = rollout_values(rollout.values)

        g_max = self.g_max_for(m)
        progress = min(1.0, (self.env_steps + m) / cfg.total_steps)
        grad_hook = distributed.average_gradients if distributed.is_distributed() else None
        sums: dict[str, float] = {}
        n_disc = 0
        metrics: dict[str, float] = {}
        critic_work: list[tuple[dict[str, torch.Tensor], list, GradHook | None]] = []
        for _ in range(cfg.t_max):
            if cfg.learns_reward:
                with clock("disc"):
                    for _ in range(cfg.d_max):
                        b = min(cfg.disc_batch_size, m)
                        idx = torch.from_numpy(self.rng.choice(m, size=b, replace=False)).to(self.device)
                        expert = self.to_device(
                            _check_expert(expert_sampler.sample(b, self.rng), b, stack_shape)
                        )
                        agent = next_obs[idx]
                        # the reward network's inputs, before the gradient penalty
                        if cfg.augment in AUGMENTS_REWARD:
                            agent, expert = self.augment(agent), self.augment(expert)
                        for k_, v_ in self.discriminator_update(agent, expert).items():
                            sums[k_] = sums.get(k_, 0.0) + v_
                        n_disc += 1
                with clock("rewards"):
                    rewards = self.rewards(next_obs).view(t_len, n_envs)
            elif cfg.reward_mode == "env":
                rewards = torch.as_tensor(rollout.env_rewards, dtype=torch.float32, device=self.device)
            else:
                rewards = torch.full((t_len, n_envs), cfg.constant_reward, device=self.device)
            if values is None:  # the caller's critic steps and values, after the first round's rewards
                with clock("critic_wait"):
                    given = wait_for_values()
                with clock("values"):
                    values, next_values = rollout_values(given)
            with clock("gae"):
                advantages, returns = compute_gae(
                    normalize(rewards) if cfg.standardize_rewards else rewards,
                    values,
                    next_values,
                    terminated,
                    truncated,
                    self.ppo_config.gamma,
                    self.ppo_config.gae_lambda,
                )
            batch = {
                "obs": obs,
                "actions": actions,
                "old_log_prob": old_log_prob,
                "advantages": advantages.reshape(m),
                "returns": returns.reshape(m),
                "values": values.reshape(m),
            }
            with clock("ppo"):
                ppo_metrics, minibatches = self.ppo.update_actor(
                    batch,
                    generator=self.torch_generator,
                    progress=progress,
                    grad_hook=grad_hook,
                    num_minibatch_updates=g_max,
                    augment=self.augment if cfg.augment in AUGMENTS_POLICY else None,
                )
                if defer_critic:
                    critic_work.append((batch, minibatches, grad_hook))
                else:
                    ppo_metrics.update(self.ppo.update_critic(batch, minibatches, grad_hook))
            for k_, v_ in ppo_metrics.items():
                sums[k_] = sums.get(k_, 0.0) + v_
        for k_, v_ in sums.items():
            denom = cfg.t_max if k_.startswith("ppo/") else max(n_disc, 1)
            metrics[k_] = v_ / denom
        # the minibatch updates actually taken over the t_max rounds (fewer than t_max * g_max after an early stop
        # on target_kl); ppo/early_stopped is the fraction of rounds that stopped early
        metrics["ppo/num_updates"] = sums.get("ppo/num_updates", 0.0)
        metrics.update(reward_stats(rewards))
        env_r = torch.as_tensor(rollout.env_rewards, dtype=torch.float32)
        metrics["charts/env_reward_mean"] = float(env_r.mean())
        self.iteration += 1
        self.env_steps += m
        # the learner's own work: waiting for the caller's critic steps (wait_for_values) is theirs
        elapsed = time.perf_counter() - start - clock.seconds.get("critic_wait", 0.0)
        metrics["charts/iteration"] = float(self.iteration)
        metrics["charts/env_steps"] = float(self.env_steps)
        metrics["charts/learner_seconds"] = elapsed
        metrics["charts/learner_steps_per_s"] = m / elapsed if elapsed > 0 else float("inf")
        metrics.update(clock.metrics())
        if cfg.learns_reward:
            metrics["disc/num_updates"] = float(n_disc)
        if defer_critic:
            self._deferred_critic = (critic_work, m, elapsed)
        return metrics

    def finish_update(self, threads: int | None = None) -> dict[str, float]:
        """The value network's PPO steps that ``update(..., defer_critic=True)`` left, and their metrics
        (``ppo/value_loss``, ``ppo/grad_norm_critic``, ``ppo/explained_variance``, ``time/ppo_critic_s``, and
        ``charts/learner_seconds`` / ``charts/learner_steps_per_s`` of the whole iteration); ``{}`` when
        nothing is left. ``threads``: torch's intra-op threads for these steps (restored after), e.g. 1 while
        the other cores collect the next rollout. Steps handed to :meth:`start_critic` are waited for."""
        if self._critic_future is not None:
            future, self._critic_future = self._critic_future, None
            return future.result()
        if self._deferred_critic is None:
            return {}
        before = torch.get_num_threads()
        if threads is not None and self.device.type == "cpu":
            torch.set_num_threads(threads)
        try:
            return self._critic_steps(*self._take_deferred())
        finally:
            torch.set_num_threads(before)

    def start_critic(self) -> Future:
        """Start the value network's PPO steps that ``update(..., defer_critic=True)`` left on a thread of their
        own, with one torch thread, and return at once: the caller's thread is free for what needs no value
        network (collecting the next rollout, the next discriminator updates). :meth:`finish_update` waits for
        them and gives their metrics; the returned future is done when they are (``add_done_callback`` to be
        woken). The same steps as :meth:`finish_update` with ``threads=1``. Only for a single learner: the
        steps of several learners average their gradients, and that collective must not run beside another."""
        if self._deferred_critic is None:
            raise RuntimeError(
                "Learner.start_critic: no critic steps left; call update(..., defer_critic=True)"
            )
        if self.group.world_size > 1:
            raise RuntimeError(
                f"Learner.start_critic: {self.group.world_size} learners average the critic's gradients with a "
                "collective; take its steps with finish_update() on the training thread instead"
            )
        if self._critic_thread is None:
            self._critic_thread = ThreadPoolExecutor(
                1, thread_name_prefix="critic", initializer=torch.set_num_threads, initargs=(1,)
            )
        self._critic_future = self._critic_thread.submit(self._critic_steps, *self._take_deferred())
        return self._critic_future

    @property
    def critic_running(self) -> bool:
        """Whether steps handed to :meth:`start_critic` are still running."""
        return self._critic_future is not None and not self._critic_future.done()

    def _take_deferred(self) -> tuple[list, int, float]:
        work, self._deferred_critic = self._deferred_critic, None
        assert work is not None
        return work

    def _critic_steps(self, critic_work: list, m: int, elapsed: float) -> dict[str, float]:
        start = time.perf_counter()
        sums: dict[str, float] = {}
        for batch, minibatches, grad_hook in critic_work:
            for k_, v_ in self.ppo.update_critic(batch, minibatches, grad_hook).items():
                sums[k_] = sums.get(k_, 0.0) + v_
        seconds = time.perf_counter() - start
        metrics = {k_: v_ / len(critic_work) for k_, v_ in sums.items()}
        metrics["time/ppo_critic_s"] = seconds
        metrics["charts/learner_seconds"] = elapsed + seconds
        metrics["charts/learner_steps_per_s"] = m / (elapsed + seconds)
        return metrics

    # ---------------------------------------------------------------------------------------- state
    def counters(self) -> dict[str, int]:
        """The learner's counters (checkpointed)."""
        return {"iteration": self.iteration, "env_steps": self.env_steps}

    def set_counters(self, counters: dict[str, int]) -> None:
        """Restore :meth:`counters`."""
        self.iteration = int(counters["iteration"])
        self.env_steps = int(counters["env_steps"])


class PhaseClock:
    """Wall-clock seconds per named phase of an iteration: ``with clock("ppo"): ...``; ``metrics()`` gives
    ``time/<phase>_s``."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, phase: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[phase] = self.seconds.get(phase, 0.0) + time.perf_counter() - start

    def metrics(self) -> dict[str, float]:
        """``{"time/<phase>_s": seconds}`` for every phase timed so far."""
        return {f"time/{k}_s": v for k, v in self.seconds.items()}


def _check_expert(stacks: np.ndarray, batch: int, stack_shape: Sequence[int]) -> np.ndarray:
    arr = np.asarray(stacks)
    if arr.dtype != np.uint8 or tuple(arr.shape) != (batch, *stack_shape):
        raise ValueError(
            f"expert sampler returned {arr.dtype} array of shape {arr.shape}; expected uint8 "
            f"{(batch, *tuple(stack_shape))}: demonstrations with the learner's k and colors"
        )
    return arr


# ------------------------------------------------------------------------------------------------- collector


@dataclass
class EpisodeRecord:
    """One finished episode seen by the collector."""

    env: int
    """Environment index."""
    ret: float
    """True (environment) return."""
    length: int
    """Steps."""
    terminated: bool
    """Ended by termination (else by the time limit)."""


@dataclass
class Collector:
    """Drives N :class:`rm_sim.pixel_env.PixelEnv` in-process (no ROS) with reset-aware frame stacks
    (:class:`rm_policy.framestack.FrameStack`) and gathers :class:`Rollout` s; episodes continue across calls."""

    envs: Sequence
    """The environments (``rm_sim.pixel_env.PixelEnv`` with render=True), all of the same env id and colours."""
    k: int
    """Frames per stacked state."""
    seed: int = 0
    """Environment e's first reset uses seed + e."""
    episodes: list[EpisodeRecord] = field(default_factory=list)
    """Every finished episode so far."""

    def __post_init__(self) -> None:

        if len(self.envs) == 0:
            raise ValueError("Collector: no environments; pass a list of rm_sim.pixel_env.PixelEnv")
        first = [env.reset(seed=self.seed + e)[0] for e, env in enumerate(self.envs)]
        if first[0] is None:
            raise ValueError("Collector: the environments were made with render=False; pixels are needed")
        self.frame_stack = FrameStack(len(self.envs), self.k, first[0].shape)
        for e, frame in enumerate(first):
            self.frame_stack.reset(e, frame)
        spec = self.envs[0].spec
        self.action_low = np.asarray(spec.action_low, dtype=np.float32)
        self.action_high = np.asarray(spec.action_high, dtype=np.float32)

    @property
    def num_envs(self) -> int:
        """N."""
        return len(self.envs)

    def collect(self, learner: Learner, num_transitions: int) -> Rollout:
        """``ceil(num_transitions / N)`` lockstep steps of every environment with the learner's policy."""
        n = self.num_envs
        t_len = max(1, math.ceil(num_transitions / n))
        shape = self.frame_stack.stack_shape
        obs = np.empty((t_len, n, *shape), np.uint8)
        next_obs = np.empty((t_len, n, *shape), np.uint8)
        actions = np.empty((t_len, n, learner.action_dim), np.float32)
        log_probs = np.empty((t_len, n), np.float32)
        terminated = np.zeros((t_len, n), bool)
        truncated = np.zeros((t_len, n), bool)
        env_rewards = np.empty((t_len, n), np.float32)
        for t in range(t_len):
            obs[t] = self.frame_stack.stacks()
            a, logp = learner.act(obs[t])
            actions[t], log_probs[t] = a, logp
            for e, env in enumerate(self.envs):
                frame, reward, term, trunc, _ = env.step(np.clip(a[e], self.action_low, self.action_high))
                next_obs[t, e] = self.frame_stack.push(e, frame)
                env_rewards[t, e], terminated[t, e], truncated[t, e] = reward, term, trunc
                if term or trunc:
                    self.episodes.append(EpisodeRecord(e, float(env.episode_return), env.elapsed_steps, term))
                    self.frame_stack.reset(e, env.reset()[0])
        return Rollout(obs, next_obs, actions, log_probs, terminated, truncated, env_rewards)


def collect_rollout(collector: Collector, learner: Learner, num_transitions: int | None = None) -> Rollout:
    """One rollout of ``num_transitions`` (default: the learner's c_max) from an in-process collector."""
    return collector.collect(learner, learner.config.c_max if num_transitions is None else num_transitions)
