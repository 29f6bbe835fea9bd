"""PPO once (Schulman et al. 2017), for continuous actions: GAE, losses, statistics and the update loop.

Every caller (the proprioceptive experts, plain RL from pixels, Algorithm 1's reward learning) uses this module.
The losses and statistics are pure functions returning tensors or ``dict[str, float]``; :class:`PPO` runs the
epochs x minibatches loop on a flat batch of tensors and returns ``ppo/...`` metrics.

Episodic handling (the paper's absorbing terminal states, gymnasium's ``terminated`` / ``truncated``):

- ``terminated[t]``: ``s_{t+1}`` is terminal, hence absorbing with value 0: no bootstrap.
- ``truncated[t]``: the episode was cut by a time limit at ``s_{t+1}``; the return bootstraps from
  ``V(s_{t+1})``, computed by the caller on the true final observation (not the reset one) and passed in
  ``next_values[t]``.
- Either one ends the episode: the GAE recursion does not run across the boundary.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import nn

from rm_discriminator.core.config import PPOConfig
from rm_policy.nets import autocast_context

BATCH_KEYS = ("obs", "actions", "old_log_prob", "advantages", "returns", "values")
"""The keys of the flat batch :meth:`PPO.update` takes, each a tensor with the same leading dimension."""


# ----------------------------------------------------------------------------------------------- GAE


def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    next_values: torch.Tensor,
    terminated: torch.Tensor,
    truncated: torch.Tensor,
    gamma: float,
    lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation (Schulman 2016) over a rollout of shape (T,) or (T, N envs).

    Row t is the transition ``s_t --a_t--> s_{t+1}`` with reward ``rewards[t]``; ``values[t] = V(s_t)``;
    ``next_values[t] = V(s_{t+1})`` on the TRUE next observation (the final one of an episode cut by a time
    limit, not the first one of the next episode); ``terminated[t]`` / ``truncated[t]`` say whether the
    episode ended at ``s_{t+1}`` by termination (absorbing: no bootstrap) or by a time limit (bootstrap from
    ``next_values[t]``). Either one cuts the recursion. The last row bootstraps from ``next_values[-1]``.

    Returns ``(advantages, returns)`` with ``returns = advantages + values``, in float32.
    """
    rewards = torch.as_tensor(rewards, dtype=torch.float32)
    shape = rewards.shape
    names = {"values": values, "next_values": next_values, "terminated": terminated, "truncated": truncated}
    tensors = {}
    for name, x in names.items():
        t = torch.as_tensor(x, device=rewards.device)
        if t.shape != shape:
            raise ValueError(
                f"compute_gae: {name} has shape {tuple(t.shape)} but rewards has {tuple(shape)}; "
                "pass every input with the same (T,) or (T, N) shape"
            )
        tensors[name] = t
    if rewards.dim() not in (1, 2):
        raise ValueError(f"compute_gae: rewards has shape {tuple(shape)}; expected (T,) or (T, N)")
    values = tensors["values"].float()
    not_terminal = 1.0 - tensors["terminated"].float()
    not_done = 1.0 - torch.maximum(tensors["terminated"].float(), tensors["truncated"].float())
    deltas = rewards + gamma * not_terminal * tensors["next_values"].float() - values
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    for t in range(shape[0] - 1, -1, -1):
        last = deltas[t] + gamma * lam * not_done[t] * last
        advantages[t] = last
    return advantages, advantages + values


# ----------------------------------------------------------------------------------------------- losses


def approx_kl(new_log_prob: torch.Tensor, old_log_prob: torch.Tensor) -> torch.Tensor:
    """KL(old || new) by the low-variance unbiased k3 estimator (Schulman's note): E[(r - 1) - log r]."""
    log_ratio = new_log_prob - old_log_prob
    return ((log_ratio.exp() - 1.0) - log_ratio).mean()


def clip_fraction(new_log_prob: torch.Tensor, old_log_prob: torch.Tensor, clip_coef: float) -> torch.Tensor:
    """Fraction of samples whose probability ratio is outside [1 - clip, 1 + clip]."""
    ratio = (new_log_prob - old_log_prob).exp()
    return ((ratio - 1.0).abs() > clip_coef).float().mean()


def explained_variance(values: torch.Tensor, returns: torch.Tensor) -> torch.Tensor:
    """1 - Var[returns - values] / Var[returns]; nan when the returns have no variance."""
    var_returns = returns.var(unbiased=False)
    if var_returns == 0:
        return torch.tensor(float("nan"))
    return 1.0 - (returns - values).var(unbiased=False) / var_returns


def policy_loss(
    new_log_prob: torch.Tensor, old_log_prob: torch.Tensor, advantages: torch.Tensor, clip_coef: float
) -> tuple[torch.Tensor, dict[str, float]]:
    """The clipped surrogate to MINIMISE: mean(max(-A r, -A clip(r, 1 - eps, 1 + eps))), r = pi_new / pi_old.

    Returns ``(loss, {"approx_kl", "clip_fraction", "ratio_mean"})``.
    """
    log_ratio = new_log_prob - old_log_prob
    ratio = log_ratio.exp()
    loss = torch.max(-advantages * ratio, -advantages * ratio.clamp(1.0 - clip_coef, 1.0 + clip_coef)).mean()
    with torch.no_grad():
        stats = {
            "approx_kl": float(approx_kl(new_log_prob, old_log_prob)),
            "clip_fraction": float(clip_fraction(new_log_prob, old_log_prob, clip_coef)),
            "ratio_mean": float(ratio.mean()),
        }
    return loss, stats


def value_loss(
    new_values: torch.Tensor,
    returns: torch.Tensor,
    old_values: torch.Tensor | None = None,
    clip_coef: float | None = None,
) -> torch.Tensor:
    """0.5 * mean((V - R)^2); with ``old_values`` and ``clip_coef``, the clipped form of Schulman's baselines:
    0.5 * mean(max((V - R)^2, (V_old + clip(V - V_old, -eps, eps) - R)^2))."""
    unclipped = (new_values - returns).pow(2)
    if old_values is None or clip_coef is None:
        return 0.5 * unclipped.mean()
    clipped_values = old_values + (new_values - old_values).clamp(-clip_coef, clip_coef)
    return 0.5 * torch.max(unclipped, (clipped_values - returns).pow(2)).mean()


def normalize(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """(x - mean) / (std + eps), std the population std (a minibatch of 1 gives zeros)."""
    return (x - x.mean()) / (x.std(unbiased=False) + eps)


def linear_lr(initial: float, progress: float) -> float:
    """Linear learning-rate decay: ``initial * (1 - progress)``, progress in [0, 1] clamped."""
    return initial * (1.0 - min(max(progress, 0.0), 1.0))


def set_learning_rate(optimizers: Sequence[torch.optim.Optimizer], lr: float) -> None:
    """Set ``lr`` on every parameter group of every optimiser."""
    for opt in optimizers:
        for group in opt.param_groups:
            group["lr"] = lr


# ----------------------------------------------------------------------------------------------- update


def adam(params, lr: float, eps: float = 1e-8) -> torch.optim.Adam:
    """Adam with PyTorch's fused kernel: one pass over all the parameters, the same update as the per-tensor and
    multi-tensor forms (3x faster per step than the multi-tensor one for an agent's network on CPU)."""
    return torch.optim.Adam(params, lr=lr, eps=eps, fused=True)


GradHook = Callable[[Sequence[nn.Module]], None]
"""Called as ``grad_hook([actor])`` after the policy's ``backward()`` and ``grad_hook([critic])`` after the value
network's, each before its gradient clipping and optimiser step (gradient averaging across learners lives there,
in rm_discriminator.core.distributed)."""


def _log_prob_and_entropy(actor: nn.Module, obs: torch.Tensor, actions: torch.Tensor):
    """One forward pass of the actor giving (log_prob (B,), entropy (B,))."""
    dist = actor.dist(obs)
    return dist.log_prob(actions).sum(-1), dist.entropy().sum(-1)


class PPO:
    """The PPO update loop over a flat batch, for an actor (``dist(obs) -> Normal`` over actions) and a critic
    (``critic(obs) -> (B,)``), each with its optimiser (they may be one optimiser over both)."""

    def __init__(
        self,
        actor: nn.Module,
        critic: nn.Module,
        actor_optimizer: torch.optim.Optimizer,
        critic_optimizer: torch.optim.Optimizer | None,
        config: PPOConfig,
        autocast_bf16: bool = False,
    ) -> None:
        self.actor = actor
        self.autocast_bf16 = autocast_bf16
        """Run the forward passes under ``torch.autocast`` in bfloat16 (losses and optimiser steps stay float32)."""
        self.critic = critic
        self.config = config
        self.actor_optimizer = actor_optimizer
        self.critic_optimizer = critic_optimizer if critic_optimizer is not None else actor_optimizer
        """Steps the value network (the actor's optimiser when one optimiser holds both: Adam skips the
        parameters without a gradient, so each pass steps only its own network)."""
        self.optimizers: list[torch.optim.Optimizer] = [actor_optimizer]
        if self.critic_optimizer is not actor_optimizer:
            self.optimizers.append(self.critic_optimizer)
        self._actor_params = [p for p in actor.parameters() if p.requires_grad]
        self._critic_params = [p for p in critic.parameters() if p.requires_grad]

    @staticmethod
    def make_optimizers(
        actor: nn.Module, critic: nn.Module, config: PPOConfig, eps: float = 1e-5
    ) -> tuple[torch.optim.Optimizer, torch.optim.Optimizer]:
        """Separate Adam optimisers for the policy and the value network (eps 1e-5 as in baselines' PPO)."""
        return adam(actor.parameters(), config.learning_rate, eps), adam(
            critic.parameters(), config.learning_rate, eps
        )

    def update(
        self,
        batch: dict[str, torch.Tensor],
        generator: torch.Generator,
        progress: float | None = None,
        grad_hook: GradHook | None = None,
        num_minibatch_updates: int | None = None,
        augment: Callable[[torch.Tensor], torch.Tensor] | None = None,
    ) -> dict[str, float]:
        """Run the PPO epochs x minibatches on ``batch`` (keys :data:`BATCH_KEYS`); return ``ppo/...`` metrics.

        ``generator`` (a CPU ``torch.Generator``) draws the minibatch permutations. ``progress`` in [0, 1] sets
        the annealed learning rate when ``config.anneal_lr``. ``num_minibatch_updates`` overrides the config's.
        ``augment`` (e.g. a random shift of stacked states) is applied to each minibatch's observations.

        The policy's and the value network's parameters are disjoint and each has its own loss term, so the
        update is :meth:`update_actor` (every minibatch of the policy) then :meth:`update_critic` (the same
        minibatches, the same states, for the value network): the same steps as one loop over both.
        """
        metrics, minibatches = self.update_actor(
            batch, generator, progress, grad_hook, num_minibatch_updates, augment
        )
        metrics.update(self.update_critic(batch, minibatches, grad_hook))
        return metrics

    def update_actor(
        self,
        batch: dict[str, torch.Tensor],
        generator: torch.Generator,
        progress: float | None = None,
        grad_hook: GradHook | None = None,
        num_minibatch_updates: int | None = None,
        augment: Callable[[torch.Tensor], torch.Tensor] | None = None,
    ) -> tuple[dict[str, float], list[tuple[torch.Tensor, torch.Tensor]]]:
        """The policy's part of :meth:`update`: its metrics, and the ``(indices, states)`` of every minibatch
        it stepped on, for :meth:`update_critic`. An early stop on ``target_kl`` stops both networks there."""
        cfg = self.config
        missing = [k for k in BATCH_KEYS if k not in batch]
        if missing:
            raise ValueError(
                f"PPO.update: batch lacks {missing}; expected a dict with keys {list(BATCH_KEYS)}"
            )
        n = batch["obs"].shape[0]
        for key in BATCH_KEYS:
            if batch[key].shape[0] != n:
                raise ValueError(
                    f"PPO.update: batch[{key!r}] has {batch[key].shape[0]} rows but obs has {n}; "
                    "every batch tensor must have the same leading dimension"
                )
        if n < 2:
            raise ValueError(f"PPO.update: batch has {n} transitions; expected at least 2")
        if progress is not None and cfg.anneal_lr:
            set_learning_rate(self.optimizers, linear_lr(cfg.learning_rate, progress))
        device = batch["obs"].device
        mb = min(cfg.minibatch_size, n)
        per_epoch = n // mb
        limit = num_minibatch_updates if num_minibatch_updates is not None else cfg.num_minibatch_updates
        total = limit if limit > 0 else cfg.update_epochs * per_epoch

        sums: dict[str, float] = {}
        minibatches: list[tuple[torch.Tensor, torch.Tensor]] = []
        early_stopped = 0.0
        while len(minibatches) < total and not early_stopped:
            perm = torch.randperm(n, generator=generator).to(device)
            for i in range(per_epoch):
                if len(minibatches) >= total:
                    break
                idx = perm[i * mb : (i + 1) * mb]
                obs = batch["obs"][idx]
                if augment is not None:  # the same augmented states for the policy and the value loss
                    obs = augment(obs)
                adv = batch["advantages"][idx]
                if cfg.normalize_advantages:
                    adv = normalize(adv)
                with autocast_context(device, self.autocast_bf16):
                    new_log_prob, entropy = _log_prob_and_entropy(self.actor, obs, batch["actions"][idx])
                new_log_prob, entropy = new_log_prob.float(), entropy.float()
                pg_loss, stats = policy_loss(new_log_prob, batch["old_log_prob"][idx], adv, cfg.clip_coef)
                if cfg.target_kl is not None and stats["approx_kl"] > cfg.target_kl:
                    early_stopped = 1.0
                    break
                ent = entropy.mean()
                loss = pg_loss - cfg.ent_coef * ent
                self.actor_optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if grad_hook is not None:
                    grad_hook([self.actor])
                grad_actor = nn.utils.clip_grad_norm_(self._actor_params, cfg.max_grad_norm)
                self.actor_optimizer.step()
                stats.update(
                    policy_loss=float(pg_loss.detach()),
                    entropy=float(ent.detach()),
                    grad_norm_actor=float(grad_actor),
                )
                for k, v in stats.items():
                    sums[k] = sums.get(k, 0.0) + v
                minibatches.append((idx, obs))
        done = len(minibatches)
        metrics = {f"ppo/{k}": v / max(done, 1) for k, v in sums.items()}
        metrics["ppo/num_updates"] = float(done)
        metrics["ppo/early_stopped"] = early_stopped
        metrics["ppo/learning_rate"] = float(self.optimizers[0].param_groups[0]["lr"])
        return metrics, minibatches

    def update_critic(
        self,
        batch: dict[str, torch.Tensor],
        minibatches: Sequence[tuple[torch.Tensor, torch.Tensor]],
        grad_hook: GradHook | None = None,
    ) -> dict[str, float]:
        """The value network's part of :meth:`update`, on the minibatches :meth:`update_actor` stepped on."""
        cfg = self.config
        device = batch["obs"].device
        sums: dict[str, float] = {}
        for idx, obs in minibatches:
            with autocast_context(device, self.autocast_bf16):
                new_values = self.critic(obs)
            v_loss = value_loss(
                new_values.float(),
                batch["returns"][idx],
                batch["values"][idx] if cfg.clip_value_loss else None,
                cfg.clip_coef if cfg.clip_value_loss else None,
            )
            self.critic_optimizer.zero_grad(set_to_none=True)
            (cfg.vf_coef * v_loss).backward()
            if grad_hook is not None:
                grad_hook([self.critic])
            grad_critic = nn.utils.clip_grad_norm_(self._critic_params, cfg.max_grad_norm)
            self.critic_optimizer.step()
            sums["value_loss"] = sums.get("value_loss", 0.0) + float(v_loss.detach())
            sums["grad_norm_critic"] = sums.get("grad_norm_critic", 0.0) + float(grad_critic)
        metrics = {f"ppo/{k}": v / max(len(minibatches), 1) for k, v in sums.items()}
        with torch.no_grad():
            ev = explained_variance(batch["values"].float(), batch["returns"].float())
        metrics["ppo/explained_variance"] = float(ev)
        return metrics
