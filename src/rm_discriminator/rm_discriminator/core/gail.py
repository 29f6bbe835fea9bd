"""Adversarial reward learning from state-only video: the discriminator's loss, its gradient penalty, and the
surrogate reward (pure functions; the Algorithm-1 loop that calls them is :mod:`rm_discriminator.core.learner`).

Sign conventions (DEVELOPERS.md): the discriminator outputs a logit with ``logits_expert_is_high``; its
probability ``D = sigmoid(logit)`` is the probability that a stacked state comes from the expert, and the
binary cross-entropy is taken with ``labels_expert_is_one`` (expert = 1, agent = 0). The surrogate reward is
``r(s^k_{t+1}) = -log(1 - D(s^k_{t+1}))`` (paper, "Relational Mimic" section), which is exactly
``softplus(logit)``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from rm_policy.nets import PIXEL_SCALE

__all__ = [
    "PIXEL_SCALE",
    "bernoulli_entropy",
    "discriminator_loss",
    "gradient_penalty",
    "reward_stats",
    "surrogate_reward",
]


def bernoulli_entropy(logits: torch.Tensor) -> torch.Tensor:
    """Entropy (nats) of ``Bernoulli(sigmoid(logits))``, elementwise, stable for any logit.

    ``H = softplus(l) - l * sigmoid(l)`` (= ``-p log p - (1-p) log(1-p)`` with ``p = sigmoid(l)``).
    """
    return F.softplus(logits) - logits * torch.sigmoid(logits)


def discriminator_loss(
    logits_agent: torch.Tensor,
    logits_expert: torch.Tensor,
    entropy_coef: float = 0.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Binary cross-entropy of the discriminator on an equal mixture of agent and expert stacked states.

    Algorithm 1 ascends ``E_agent[log(1 - D)] + E_expert[log D]``; with ``labels_expert_is_one`` this is
    descending ``loss = BCE(logits_expert, 1).mean() + BCE(logits_agent, 0).mean()`` (the sum of the two means,
    as lionelblonde/ppo-gail-pytorch ``agents/gail_agent.py`` does), minus ``entropy_coef`` times the mean
    Bernoulli entropy of the mixture (the reference's ``d_ent_reg_scale`` entropy bonus).

    Args:
        logits_agent: ``(B,)`` logits of the agent's stacked states.
        logits_expert: ``(B,)`` logits of the expert's stacked states (``logits_expert_is_high``).
        entropy_coef: weight of the entropy bonus (0 disables it).

    Returns:
        ``(loss, stats)``: the scalar loss (with graph) and float statistics ``losses/disc_bce``,
        ``losses/disc_bce_expert``, ``losses/disc_bce_agent``, ``losses/disc_entropy_bonus``,
        ``disc/accuracy_expert`` (fraction of expert states with ``D > 0.5``), ``disc/accuracy_agent``
        (fraction of agent states with ``D < 0.5``), ``disc/accuracy``, ``disc/entropy``,
        ``disc/prob_expert``, ``disc/prob_agent``, ``disc/logit_expert``, ``disc/logit_agent`` (means).
    """
    if logits_agent.dim() != 1 or logits_expert.dim() != 1:
        raise ValueError(
            "discriminator_loss: expected 1-D logits (B,), got agent "
            f"{tuple(logits_agent.shape)} and expert {tuple(logits_expert.shape)}; squeeze the logit dimension."
        )
    labels_expert_is_one = torch.ones_like(logits_expert)
    labels_agent_is_zero = torch.zeros_like(logits_agent)
    bce_expert = F.binary_cross_entropy_with_logits(logits_expert, labels_expert_is_one)
    bce_agent = F.binary_cross_entropy_with_logits(logits_agent, labels_agent_is_zero)
    bce = bce_expert + bce_agent
    entropy = bernoulli_entropy(torch.cat([logits_agent, logits_expert])).mean()
    loss = bce - entropy_coef * entropy
    with torch.no_grad():
        acc_expert = (logits_expert > 0).float().mean()
        acc_agent = (logits_agent < 0).float().mean()
        stats = {
            "losses/disc_bce": float(bce),
            "losses/disc_bce_expert": float(bce_expert),
            "losses/disc_bce_agent": float(bce_agent),
            "losses/disc_entropy_bonus": float(entropy_coef * entropy),
            "disc/accuracy_expert": float(acc_expert),
            "disc/accuracy_agent": float(acc_agent),
            "disc/accuracy": float(0.5 * (acc_expert + acc_agent)),
            "disc/entropy": float(entropy),
            "disc/prob_expert": float(torch.sigmoid(logits_expert).mean()),
            "disc/prob_agent": float(torch.sigmoid(logits_agent).mean()),
            "disc/logit_expert": float(logits_expert.mean()),
            "disc/logit_agent": float(logits_agent.mean()),
        }
    return loss, stats


def gradient_penalty(
    disc: nn.Module,
    expert: torch.Tensor,
    agent: torch.Tensor,
    generator: torch.Generator | None = None,
    target_norm: float = 1.0,
    one_sided: bool = False,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The gradient penalty of Gulrajani et al. 2017 on random interpolates of expert and agent stacked states.

    ``x_hat = eps * x_expert + (1 - eps) * x_agent`` with ``eps ~ U[0, 1]`` per sample, and
    ``GP = mean((||grad_x D_logit(x_hat)||_2 - target_norm)^2)`` (``one_sided``: only norms above the
    target are penalised). The gradient is taken in the domain the network computes in, pixels scaled to
    ``[0, 1]``: the norm is ``||d logit / d (x / 255)||``, not 255 times smaller. ``disc`` divides by 255 inside
    ``forward``, so the interpolates are fed to it in pixel units and the norm of ``d logit / d x`` is multiplied
    by 255 (the same value as interpolating scaled pixels, without scaling 5 tensors of stacks and their
    gradients back and forth).

    The result carries a graph (``create_graph=True``) so that ``nu * GP`` can be added to the loss and
    back-propagated to the discriminator's parameters.

    Args:
        disc: the discriminator, ``(B, C*k, H, W)`` (uint8 or float in ``[0, 255]``) -> ``(B,)`` logits.
        expert: ``(B, C*k, H, W)`` expert stacked states.
        agent: ``(B, C*k, H, W)`` agent stacked states (same shape).
        generator: RNG for ``eps`` (on the inputs' device); None uses torch's global RNG.
        target_norm: the gradient norm the penalty pulls towards (1 in WGAN-GP).
        one_sided: penalise only ``norm > target_norm``.

    Returns:
        ``(gp, stats)``: the scalar penalty and ``disc/grad_norm`` (mean norm at the interpolates),
        ``losses/disc_grad_penalty``.
    """
    if expert.shape != agent.shape:
        raise ValueError(
            f"gradient_penalty: expert {tuple(expert.shape)} and agent {tuple(agent.shape)} stacks differ in "
            "shape; sample equal-sized minibatches of the same k and colours."
        )
    b = expert.shape[0]
    eps = torch.rand((b,) + (1,) * (expert.dim() - 1), generator=generator, device=expert.device)  # (B,1,1,1)
    x_hat = torch.lerp(agent.float(), expert.float(), eps).requires_grad_(True)  # (B, C*k, H, W) in [0, 255]
    # fed as a view (no copy): module hooks that follow gradients (FlopCounterMode's) fail on a leaf input
    # inside torch.autograd.grad
    logits = disc(x_hat.view_as(x_hat))  # (B,)
    (grad,) = torch.autograd.grad(logits.sum(), x_hat, create_graph=True)  # (B, C*k, H, W): d logit / d x
    # the norm over every axis but the batch, in place: a flatten would copy a channels_last gradient into the
    # standard layout, and the second backward would then run every kernel on mixed layouts (10x slower here)
    norm = PIXEL_SCALE * torch.linalg.vector_norm(grad, dim=tuple(range(1, grad.dim())))  # (B,) per x / 255
    excess = norm - target_norm
    if one_sided:
        excess = excess.clamp(min=0.0)
    gp = excess.pow(2).mean()
    stats = {"disc/grad_norm": float(norm.detach().mean()), "losses/disc_grad_penalty": float(gp.detach())}
    return gp, stats


def surrogate_reward(logits: torch.Tensor) -> torch.Tensor:
    """The paper's surrogate reward ``r = -log(1 - D) = -log(1 - sigmoid(logit)) = softplus(logit)``.

    ``1 - sigmoid(l) = sigmoid(-l)``, so ``-log(1 - sigmoid(l)) = -logsigmoid(-l) = log(1 + e^l) = softplus(l)``:
    computed this way it is finite for every finite logit (``~ e^l`` for very negative logits, ``~ l`` for very
    positive ones), always >= 0, and its gradient is ``sigmoid(l)``.

    The reference code (lionelblonde/ppo-gail-pytorch, ``get_syn_rew``) computes
    ``-log(1 - sigmoid(l) + 1e-8)`` instead: the same value up to ~1e-8 while ``sigmoid(l)`` is not close to 1,
    but it saturates at ``-log(1e-8) ~= 18.42`` once ``l > ~18`` (where float32 ``sigmoid`` rounds to 1), while
    ``softplus`` keeps growing like ``l``. The two differ by about ``1e-8 * (1 + e^l)``: below 1e-6 for
    ``l < 4.5``.
    """
    return F.softplus(logits)


def reward_stats(rewards: torch.Tensor) -> dict[str, float]:
    """Statistics of a batch of surrogate rewards: ``reward/mean``, ``reward/std``, ``reward/min``, ``reward/max``."""
    r = rewards.detach().float()
    return {
        "reward/mean": float(r.mean()),
        "reward/std": float(r.std(unbiased=False)),
        "reward/min": float(r.min()),
        "reward/max": float(r.max()),
    }
