"""rm_discriminator.core.gail: discriminator loss, gradient penalty (closed forms), surrogate reward at extreme logits."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from rm_discriminator.core.gail import (
    bernoulli_entropy,
    discriminator_loss,
    gradient_penalty,
    reward_stats,
    surrogate_reward,
)


class LinearDisc(nn.Module):
    """logit = <w, x / 255> + b: a discriminator whose input gradient is w everywhere (closed form)."""

    def __init__(self, shape: tuple[int, ...], seed: int = 0) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.w = nn.Parameter(torch.randn(shape, generator=g) * 0.05)
        self.b = nn.Parameter(torch.tensor(0.3))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x.float() / 255.0 * self.w).flatten(1).sum(1) + self.b


class QuadraticDisc(nn.Module):
    """logit = 0.5 * ||x / 255||^2: its input gradient is x / 255, so the GP depends on WHERE it is evaluated."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return 0.5 * (x.float() / 255.0).flatten(1).pow(2).sum(1)


def test_discriminator_loss_matches_bce_sum_and_stats():
    la = torch.tensor([-2.0, 0.5, -1.0, -3.0])
    le = torch.tensor([1.0, 2.0, -0.5, 4.0])
    loss, stats = discriminator_loss(la, le)
    expected = -F.logsigmoid(le).mean() - F.logsigmoid(-la).mean()
    assert torch.allclose(loss, expected)
    assert stats["losses/disc_bce"] == pytest.approx(float(expected))
    assert stats["disc/accuracy_expert"] == pytest.approx(0.75)  # 3 of 4 expert logits > 0
    assert stats["disc/accuracy_agent"] == pytest.approx(0.75)  # 3 of 4 agent logits < 0
    p = torch.sigmoid(torch.cat([la, le]))
    h = -(p * p.log() + (1 - p) * (1 - p).log()).mean()
    assert stats["disc/entropy"] == pytest.approx(float(h), rel=1e-5)
    # the entropy bonus lowers the loss by coef * H
    loss_ent, _ = discriminator_loss(la, le, entropy_coef=0.1)
    assert float(loss_ent) == pytest.approx(float(expected) - 0.1 * float(h), rel=1e-6)


def test_discriminator_loss_rejects_2d_logits():
    with pytest.raises(ValueError, match=r"expected 1-D logits \(B,\).*squeeze"):
        discriminator_loss(torch.zeros(4, 1), torch.zeros(4))


def test_bernoulli_entropy_is_finite_and_correct():
    logits = torch.tensor([-1e4, -50.0, 0.0, 50.0, 1e4])
    h = bernoulli_entropy(logits)
    assert torch.isfinite(h).all()
    assert float(h[2]) == pytest.approx(math.log(2.0))
    assert float(h[0]) == pytest.approx(0.0, abs=1e-6) and float(h[-1]) == pytest.approx(0.0, abs=1e-6)


def test_gradient_penalty_linear_closed_form_value_and_parameter_gradient():
    shape = (2, 6, 6)
    disc = LinearDisc(shape)
    g = torch.Generator().manual_seed(1)
    expert = torch.randint(0, 256, (5, *shape), generator=g, dtype=torch.uint8)
    agent = torch.randint(0, 256, (5, *shape), generator=g, dtype=torch.uint8)
    gp, stats = gradient_penalty(disc, expert, agent, generator=torch.Generator().manual_seed(2))
    w = disc.w.detach()
    # gradient of the logit w.r.t. the scaled input x/255 is w at every interpolate
    norm = w.norm()
    assert stats["disc/grad_norm"] == pytest.approx(float(norm), rel=1e-5)
    assert float(gp.detach()) == pytest.approx(float((norm - 1.0) ** 2), rel=1e-5)
    # d GP / d w = 2 (||w|| - 1) w / ||w||  (create_graph: the penalty back-propagates to the parameters)
    gp.backward()
    expected_grad = 2.0 * (norm - 1.0) * w / norm
    assert torch.allclose(disc.w.grad, expected_grad, rtol=1e-4, atol=1e-6)
    # one-sided: ||w|| < 1 here, so nothing is penalised
    assert float(norm) < 1.0
    gp1, _ = gradient_penalty(disc, expert, agent, one_sided=True)
    assert float(gp1.detach()) == 0.0


def test_gradient_penalty_is_evaluated_on_interpolates_in_the_scaled_domain():
    shape = (1, 4, 4)
    g = torch.Generator().manual_seed(3)
    expert = torch.randint(0, 256, (6, *shape), generator=g, dtype=torch.uint8)
    agent = torch.randint(0, 256, (6, *shape), generator=g, dtype=torch.uint8)
    gp, stats = gradient_penalty(QuadraticDisc(), expert, agent, generator=torch.Generator().manual_seed(7))
    eps = torch.rand((6, 1, 1, 1), generator=torch.Generator().manual_seed(7))  # the same draw
    x_hat = eps * expert.float() / 255 + (1 - eps) * agent.float() / 255
    norms = x_hat.flatten(1).norm(dim=1)  # grad of 0.5||x||^2 is x
    assert float(gp.detach()) == pytest.approx(float(((norms - 1) ** 2).mean()), rel=1e-5)
    assert stats["disc/grad_norm"] == pytest.approx(float(norms.mean()), rel=1e-5)
    # eps are per sample in [0, 1]: each interpolate lies between its expert and agent endpoints
    lo = torch.minimum(expert, agent).float() / 255
    hi = torch.maximum(expert, agent).float() / 255
    assert bool(((x_hat >= lo - 1e-6) & (x_hat <= hi + 1e-6)).all())


def test_gradient_penalty_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match=r"expert \(2, 4, 8, 8\) and agent \(3, 4, 8, 8\).*equal-sized"):
        gradient_penalty(QuadraticDisc(), torch.zeros(2, 4, 8, 8), torch.zeros(3, 4, 8, 8))


def test_surrogate_reward_equals_minus_log_one_minus_d_and_is_finite_at_extremes():
    moderate = torch.linspace(-10, 10, 41, dtype=torch.float64)
    exact = -torch.log(1 - torch.sigmoid(moderate))
    assert torch.allclose(surrogate_reward(moderate), exact, rtol=1e-10, atol=1e-12)
    # the reference code's form, -log(1 - sigmoid + 1e-8), agrees where sigmoid is not close to 1 ...
    small = torch.linspace(-10, 4, 29)
    ref = -torch.log(1 - torch.sigmoid(small) + 1e-8)
    assert torch.allclose(surrogate_reward(small), ref, atol=2e-6)
    # ... and our form stays finite, non-negative and monotone where the naive one overflows
    extreme = torch.tensor([-1e30, -1e4, -100.0, -20.0, 0.0, 20.0, 100.0, 1e4, 1e30])
    r = surrogate_reward(extreme)
    assert torch.isfinite(r).all() and (r >= 0).all()
    assert bool((r[1:] >= r[:-1]).all())
    assert float(r[4]) == pytest.approx(math.log(2.0))
    assert float(r[-2]) == pytest.approx(1e4)  # ~ logit for large logits
    naive = -torch.log(1 - torch.sigmoid(extreme))
    assert not torch.isfinite(naive).all()  # why softplus: the naive formula gives inf here
    grad_in = extreme.clone().requires_grad_(True)
    surrogate_reward(grad_in).sum().backward()
    assert torch.isfinite(grad_in.grad).all()
    assert torch.allclose(grad_in.grad, torch.sigmoid(extreme))


def test_reward_stats_keys_and_values():
    stats = reward_stats(torch.tensor([0.0, 1.0, 2.0, 3.0]))
    assert stats == pytest.approx(
        {"reward/mean": 1.5, "reward/std": math.sqrt(1.25), "reward/min": 0.0, "reward/max": 3.0}
    )
