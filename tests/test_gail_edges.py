"""Every statistic of the discriminator loss against closed forms, the D = 0.5 boundary, the error texts
(rm_discriminator.core.gail)."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from rm_discriminator.core.gail import discriminator_loss, gradient_penalty


def _softplus(x: float) -> float:
    return math.log1p(math.exp(x))


def _sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


def test_every_discriminator_statistic_against_the_closed_form():
    expert = [2.0, 0.0, 3.0, 1.0]  # D > 0.5 for 3 of 4 (a logit of 0 is D = 0.5: not counted as expert)
    agent = [-1.0, 0.0, -2.0, 0.0]  # D < 0.5 for 2 of 4 (the two zeros are not counted as agent either)
    coef = 0.1
    _, stats = discriminator_loss(torch.tensor(agent), torch.tensor(expert), entropy_coef=coef)
    # BCE(l, 1) = softplus(-l), BCE(l, 0) = softplus(l); H(l) = softplus(l) - l * sigmoid(l)
    bce_expert = sum(_softplus(-x) for x in expert) / 4
    bce_agent = sum(_softplus(x) for x in agent) / 4
    entropy = sum(_softplus(x) - x * _sigmoid(x) for x in agent + expert) / 8
    want = {
        "losses/disc_bce": bce_expert + bce_agent,
        "losses/disc_bce_expert": bce_expert,
        "losses/disc_bce_agent": bce_agent,
        "losses/disc_entropy_bonus": coef * entropy,
        "disc/accuracy_expert": 0.75,
        "disc/accuracy_agent": 0.5,
        "disc/accuracy": 0.625,
        "disc/entropy": entropy,
        "disc/prob_expert": sum(_sigmoid(x) for x in expert) / 4,
        "disc/prob_agent": sum(_sigmoid(x) for x in agent) / 4,
        "disc/logit_expert": 1.5,
        "disc/logit_agent": -0.75,
    }
    assert set(stats) == set(want)
    for key, value in want.items():
        assert stats[key] == pytest.approx(value, rel=1e-6, abs=1e-7), key


def test_discriminator_loss_error_names_the_shapes_and_the_fix():
    with pytest.raises(
        ValueError,
        match=r"^discriminator_loss: expected 1-D logits \(B,\), got agent \(2, 1\) and expert \(2,\); "
        r"squeeze the logit dimension\.$",
    ):
        discriminator_loss(torch.zeros(2, 1), torch.zeros(2))


class _Linear(nn.Module):
    """logit = <w, x / 255>: the input gradient (w.r.t. x / 255) is w everywhere."""

    def __init__(self, w: torch.Tensor) -> None:
        super().__init__()
        self.w = w

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x.float() / 255.0 * self.w).flatten(1).sum(1)


def test_gradient_penalty_statistics_are_the_penalty_and_the_mean_norm():
    # ||w|| = 5 (a 3-4-0 vector) at every interpolate: GP = (5 - 1)^2 = 16
    w = torch.tensor([3.0, 4.0, 0.0, 0.0]).reshape(1, 1, 2, 2)
    x = torch.zeros(3, 1, 2, 2)
    gp, stats = gradient_penalty(_Linear(w), x, x + 255.0, generator=torch.Generator().manual_seed(0))
    assert float(gp) == pytest.approx(16.0)
    assert stats == {"disc/grad_norm": pytest.approx(5.0), "losses/disc_grad_penalty": pytest.approx(16.0)}


def test_gradient_penalty_error_names_both_shapes_and_the_fix():
    with pytest.raises(
        ValueError,
        match=r"^gradient_penalty: expert \(2, 1, 2, 2\) and agent \(3, 1, 2, 2\) stacks differ in shape; "
        r"sample equal-sized minibatches of the same k and colours\.$",
    ):
        gradient_penalty(_Linear(torch.ones(1, 1, 2, 2)), torch.zeros(2, 1, 2, 2), torch.zeros(3, 1, 2, 2))
