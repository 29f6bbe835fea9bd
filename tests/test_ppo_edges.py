"""PPO edge cases on closed forms: config bounds and texts, GAE input kinds, loss boundaries, and the update
loop's minibatches, averaging, optimisers and loss signs on a tiny actor and critic (rm_discriminator.core.ppo)."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from rm_discriminator.core.ppo import (
    PPO,
    PPOConfig,
    clip_fraction,
    compute_gae,
    normalize,
    policy_loss,
    value_loss,
)
from rm_msgs_py.errors import ConfigError

# --------------------------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    "field, value, text",
    [
        ("learning_rate", 0.0, r"^invalid learning_rate 0\.0: expected a value > 0$"),
        ("clip_coef", -0.1, r"^invalid clip_coef -0\.1: expected a value > 0$"),
        ("update_epochs", 0, r"^invalid update_epochs 0: expected a value > 0$"),
        ("minibatch_size", 0, r"^invalid minibatch_size 0: expected a value > 0$"),
        ("max_grad_norm", 0.0, r"^invalid max_grad_norm 0\.0: expected a value > 0$"),
        ("gamma", 1.5, r"^invalid gamma 1\.5: expected a value in \[0\.0, 1\.0\]$"),
        ("gae_lambda", -0.5, r"^invalid gae_lambda -0\.5: expected a value in \[0\.0, 1\.0\]$"),
        ("ent_coef", -0.1, r"^invalid ent_coef -0\.1: expected a value in \[0, inf\]$"),
        ("vf_coef", -1.0, r"^invalid vf_coef -1\.0: expected a value in \[0, inf\]$"),
        ("target_kl", 0.0, r"^invalid target_kl 0\.0: expected None \(no early stop\) or a value > 0$"),
        ("num_minibatch_updates", -1, r"^invalid num_minibatch_updates -1: expected a value in \[0, inf\]$"),
    ],
)
def test_config_errors_name_the_field_the_value_and_the_range(field, value, text):
    with pytest.raises(ConfigError, match=text):
        PPOConfig(**{field: value})


def test_config_range_ends_are_valid():
    for ends in ({"gamma": 0.0, "gae_lambda": 0.0}, {"gamma": 1.0, "gae_lambda": 1.0}):
        PPOConfig(**ends)  # [0, 1] is closed at both ends
    PPOConfig(ent_coef=0.0, vf_coef=0.0, num_minibatch_updates=0)


# ------------------------------------------------------------------------------------------------ GAE


def test_gae_of_integer_rewards_is_float32():
    # one step, no end: A = r + gamma * V' - V = 1 + 0.5 * 1 - 0 = 1.5 (integer inputs, fractional result)
    adv, ret = compute_gae([1], [0], [1], [False], [False], 0.5, 0.9)
    assert adv.dtype == torch.float32 and adv.tolist() == [1.5] and ret.tolist() == [1.5]
    # two steps: A1 = 1 + 0.5 * 1 = 1.5, A0 = 2 + 0.5 * 0 - 1 + 0.5 * 0.9 * A1 = 1.675
    adv, _ = compute_gae([2, 1], [1, 0], [0, 1], [False, False], [False, False], 0.5, 0.9)
    torch.testing.assert_close(adv, torch.tensor([1.675, 1.5]))


def test_gae_error_texts_name_the_input_and_the_shapes():
    with pytest.raises(
        ValueError,
        match=r"^compute_gae: truncated has shape \(2,\) but rewards has \(3,\); pass every input with the same "
        r"\(T,\) or \(T, N\) shape$",
    ):
        compute_gae(torch.zeros(3), torch.zeros(3), torch.zeros(3), torch.zeros(3), torch.zeros(2), 0.9, 0.9)
    z = torch.zeros(2, 2, 2)
    with pytest.raises(
        ValueError, match=r"^compute_gae: rewards has shape \(2, 2, 2\); expected \(T,\) or \(T, N\)$"
    ):
        compute_gae(z, z, z, z, z, 0.9, 0.9)


# --------------------------------------------------------------------------------------------- losses


def test_a_ratio_exactly_on_the_clip_edge_is_not_clipped():
    # ratio 1, clip 0: |r - 1| = 0 is not > 0
    lp = torch.tensor([-1.0, -2.0])
    assert float(clip_fraction(lp, lp, 0.0)) == 0.0
    _, stats = policy_loss(lp, lp, torch.tensor([1.0, -1.0]), 0.0)
    assert stats["clip_fraction"] == 0.0


def test_value_loss_needs_both_old_values_and_clip_to_clip():
    new, ret, old = torch.tensor([3.0, 0.0]), torch.tensor([1.0, 1.0]), torch.tensor([0.0, 2.0])
    # unclipped: 0.5 * mean((3-1)^2, (0-1)^2) = 0.5 * 2.5 = 1.25
    assert float(value_loss(new, ret, old_values=old, clip_coef=None)) == 1.25
    assert float(value_loss(new, ret, old_values=None, clip_coef=0.5)) == 1.25
    # clipped: V_clip = old + clip(new - old, -0.5, 0.5) = (0.5, 1.5); max((2)^2, (-0.5)^2) = 4, max(1, 0.25) = 1
    assert float(value_loss(new, ret, old_values=old, clip_coef=0.5)) == 0.5 * (4.0 + 1.0) / 2
    # the lower clip: new far below old. new=0, old=2, clip 0.5 -> V_clip = 1.5; R = 3: max(9, 2.25) = 9
    # and new=2.5, old=4 -> V_clip = 3.5; R = 0: max(6.25, 12.25) = 12.25 (the clipped one is larger)
    loss = value_loss(torch.tensor([0.0, 2.5]), torch.tensor([3.0, 0.0]), torch.tensor([2.0, 4.0]), 0.5)
    assert float(loss) == 0.5 * (9.0 + 12.25) / 2


def test_normalize_is_zero_mean_unit_population_std():
    # mean 2, population std sqrt(2/3)
    s = math.sqrt(2.0 / 3.0)
    torch.testing.assert_close(normalize(torch.tensor([1.0, 2.0, 3.0])), torch.tensor([-1 / s, 0.0, 1 / s]))
    assert normalize(torch.tensor([5.0])).tolist() == [0.0]  # a minibatch of one gives zeros
    # a spread close to eps: mean 1e-8, std 1e-8 -> (x - mean) / (std + 1e-8) = -/+ 0.5
    torch.testing.assert_close(
        normalize(torch.tensor([0.0, 2e-8])), torch.tensor([-0.5, 0.5]), rtol=1e-3, atol=0.0
    )


# -------------------------------------------------------------------------------------------- update

A = 2  # actuators


class TinyActor(nn.Module):
    """Normal(mu, exp(log_std)) for every state, independent of the observation."""

    def __init__(self) -> None:
        super().__init__()
        self.mu = nn.Parameter(torch.zeros(A))
        self.log_std = nn.Parameter(torch.zeros(A))

    def dist(self, obs: torch.Tensor) -> torch.distributions.Normal:
        b = obs.shape[0]
        return torch.distributions.Normal(self.mu.expand(b, A), self.log_std.exp().expand(b, A))


class TinyCritic(nn.Module):
    """V(s) = v for every state."""

    def __init__(self, v: float = 0.0) -> None:
        super().__init__()
        self.v = nn.Parameter(torch.tensor(v))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.v.expand(obs.shape[0])


def _batch(n: int, old_log_prob: torch.Tensor | None = None, advantages=None, returns=None, values=None):
    actions = torch.zeros(n, A)  # log N(0 | 0, 1) = -0.5 log(2 pi) per actuator
    lp = torch.full((n,), -A * 0.5 * math.log(2 * math.pi))
    return {
        "obs": torch.arange(n, dtype=torch.float32).reshape(n, 1),
        "actions": actions,
        "old_log_prob": lp if old_log_prob is None else old_log_prob,
        "advantages": torch.zeros(n) if advantages is None else advantages,
        "returns": torch.zeros(n) if returns is None else returns,
        "values": torch.zeros(n) if values is None else values,
    }


def _ppo(cfg: PPOConfig, v: float = 0.0, optimizers: str = "separate", autocast=None) -> PPO:
    actor, critic = TinyActor(), TinyCritic(v)
    if optimizers == "separate":
        a_opt, c_opt = PPO.make_optimizers(actor, critic, cfg)
    else:
        a_opt = torch.optim.SGD([*actor.parameters(), *critic.parameters()], lr=cfg.learning_rate)
        c_opt = None if optimizers == "none" else a_opt
    if autocast is None:
        return PPO(actor, critic, a_opt, c_opt, cfg)
    return PPO(actor, critic, a_opt, c_opt, cfg, autocast_bf16=autocast)


def _gen() -> torch.Generator:
    return torch.Generator().manual_seed(0)


def test_minibatches_are_disjoint_slices_of_one_permutation_and_augment_sees_each():
    seen = []

    def augment(obs):
        seen.append(obs[:, 0].tolist())
        return obs

    cfg = PPOConfig(minibatch_size=2, update_epochs=1, anneal_lr=False)
    m = _ppo(cfg).update(_batch(8), _gen(), augment=augment)
    assert m["ppo/num_updates"] == 4.0
    assert [len(rows) for rows in seen] == [2, 2, 2, 2]
    assert sorted(r for rows in seen for r in rows) == [float(i) for i in range(8)]  # every row once


def test_metrics_are_averages_over_the_minibatches():
    # old log-probs differ per row: ratio_i = exp(lp - old_i). A tiny learning rate keeps the policy still, so
    # the average over one epoch of equal minibatches is the mean of exp(lp - old_i) over all rows.
    lp = -A * 0.5 * math.log(2 * math.pi)
    shifts = torch.tensor([0.0, 0.1, 0.2, 0.3])
    cfg = PPOConfig(minibatch_size=2, update_epochs=1, anneal_lr=False, learning_rate=1e-12)
    m = _ppo(cfg).update(_batch(4, old_log_prob=lp + shifts), _gen())
    assert m["ppo/ratio_mean"] == pytest.approx(float(torch.exp(-shifts).mean()), rel=1e-5)
    assert m["ppo/num_updates"] == 2.0


def test_one_minibatch_update_reports_that_minibatch_value_loss_with_value_clipping():
    # one minibatch of the whole batch; V = 3 everywhere, old values 0, returns 5, clip 0.2:
    # unclipped (3 - 5)^2 = 4, clipped (0 + 0.2 - 5)^2 = 23.04 -> 0.5 * max = 11.52 with clipping, 2.0 without
    batch = _batch(4, returns=torch.full((4,), 5.0), values=torch.zeros(4))
    for clip, want in ((True, 11.52), (False, 2.0)):
        cfg = PPOConfig(minibatch_size=4, clip_value_loss=clip, clip_coef=0.2, anneal_lr=False)
        m = _ppo(cfg, v=3.0).update(batch, _gen(), num_minibatch_updates=1)
        assert m["ppo/num_updates"] == 1.0
        assert m["ppo/value_loss"] == pytest.approx(want, rel=1e-5)


def test_num_minibatch_updates_of_one_is_one_update():
    cfg = PPOConfig(minibatch_size=2, update_epochs=3, anneal_lr=False, num_minibatch_updates=1)
    assert _ppo(cfg).update(_batch(4), _gen())["ppo/num_updates"] == 1.0


def test_entropy_metric_is_the_sum_over_actuators_of_the_gaussian_entropy():
    cfg = PPOConfig(minibatch_size=4, anneal_lr=False, learning_rate=1e-12)
    m = _ppo(cfg).update(_batch(4), _gen(), num_minibatch_updates=1)
    assert m["ppo/entropy"] == pytest.approx(A * 0.5 * math.log(2 * math.pi * math.e), rel=1e-6)


def test_loss_signs_value_descends_entropy_ascends():
    # advantages all zero -> the policy loss has no gradient; returns 5 > V = 0 -> V must go up;
    # ent_coef > 0 -> the entropy bonus raises log_std. Adam's first step moves each parameter by ~lr.
    cfg = PPOConfig(minibatch_size=4, anneal_lr=False, learning_rate=0.01, ent_coef=0.5)
    ppo = _ppo(cfg)
    ppo.update(_batch(4, returns=torch.full((4,), 5.0)), _gen(), num_minibatch_updates=1)
    assert float(ppo.critic.v.detach()) == pytest.approx(0.01, rel=1e-3)
    torch.testing.assert_close(ppo.actor.log_std.detach(), torch.full((A,), 0.01), rtol=1e-3, atol=0.0)
    torch.testing.assert_close(ppo.actor.mu.detach(), torch.zeros(A))  # no advantage: the mean stays


def test_optimisers_each_step_once_per_minibatch():
    # one SGD optimiser over both networks, lr 0.1, passed as both or as the actor's only: the value gradient
    # dL/dv = (v - R) = -5 -> v = 0.5 after one step, whichever way (stepping it twice would give 1.0)
    batch = _batch(4, returns=torch.full((4,), 5.0))
    for how in ("same", "none"):
        cfg = PPOConfig(minibatch_size=4, anneal_lr=False, learning_rate=0.1, max_grad_norm=100.0)
        ppo = _ppo(cfg, optimizers=how)
        m = ppo.update(batch, _gen(), num_minibatch_updates=1)
        assert float(ppo.critic.v.detach()) == pytest.approx(0.5), how
        assert m["ppo/learning_rate"] == 0.1
    # separate optimisers: both networks learn
    cfg = PPOConfig(minibatch_size=4, anneal_lr=False, learning_rate=0.01, ent_coef=0.5)
    ppo = _ppo(cfg)
    ppo.update(batch, _gen(), num_minibatch_updates=1)
    assert float(ppo.critic.v.detach()) > 0.0 and float(ppo.actor.log_std[0].detach()) > 0.0


def test_make_optimizers_are_separate_adams_at_the_config_rate_with_eps_1e_5():
    actor, critic = TinyActor(), TinyCritic()
    a_opt, c_opt = PPO.make_optimizers(actor, critic, PPOConfig(learning_rate=0.003))
    for opt, params in ((a_opt, list(actor.parameters())), (c_opt, list(critic.parameters()))):
        assert isinstance(opt, torch.optim.Adam)
        (group,) = opt.param_groups
        assert group["lr"] == 0.003 and group["eps"] == 1e-5 and group["fused"]
        assert [id(p) for p in group["params"]] == [id(p) for p in params]


class LinearCritic(nn.Module):
    """V(s) = w s + b: a matmul, which bf16 autocast would round."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.lin = nn.Linear(1, 1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.lin(obs / 3.0).squeeze(-1)


def test_default_precision_is_float32():
    batch = _batch(4, returns=torch.tensor([0.1, 0.7, 1.3, 2.9]), values=torch.tensor([0.0, 1.0, 1.0, 2.0]))
    cfg = PPOConfig(minibatch_size=4, anneal_lr=False)
    losses = {}
    for name, kw in (("default", {}), ("fp32", {"autocast_bf16": False}), ("bf16", {"autocast_bf16": True})):
        actor, critic = TinyActor(), LinearCritic()
        ppo = PPO(actor, critic, *PPO.make_optimizers(actor, critic, cfg), cfg, **kw)
        losses[name] = ppo.update(batch, _gen(), num_minibatch_updates=1)["ppo/value_loss"]
    assert losses["default"] == losses["fp32"]
    assert losses["bf16"] != losses["fp32"]  # the check can tell the two precisions apart


def test_early_stop_is_strictly_above_target_kl():
    # every row has the same log-ratio -0.2, so every minibatch's approx-KL is the same number: a target equal
    # to it does not stop the update
    lp = -A * 0.5 * math.log(2 * math.pi)
    old = torch.full((4,), lp + 0.2)
    _, first = policy_loss(torch.full((2,), lp), old[:2], torch.zeros(2), 0.2)
    cfg = PPOConfig(
        minibatch_size=2, update_epochs=1, anneal_lr=False, learning_rate=1e-12, target_kl=first["approx_kl"]
    )
    m = _ppo(cfg).update(_batch(4, old_log_prob=old), _gen())
    assert m["ppo/early_stopped"] == 0.0 and m["ppo/num_updates"] == 2.0
    cfg = PPOConfig(
        minibatch_size=2,
        update_epochs=1,
        anneal_lr=False,
        learning_rate=1e-12,
        target_kl=first["approx_kl"] * 0.99,
    )
    m = _ppo(cfg).update(_batch(4, old_log_prob=old), _gen())
    assert m["ppo/early_stopped"] == 1.0 and m["ppo/num_updates"] == 0.0


def test_update_errors_name_the_tensor_and_the_fix():
    ppo = _ppo(PPOConfig())
    batch = _batch(4)
    batch["returns"] = torch.zeros(3)
    with pytest.raises(
        ValueError,
        match=r"^PPO\.update: batch\['returns'\] has 3 rows but obs has 4; every batch tensor must have the same "
        r"leading dimension$",
    ):
        ppo.update(batch, _gen())
    with pytest.raises(ValueError, match=r"^PPO\.update: batch has 1 transitions; expected at least 2$"):
        ppo.update(_batch(1), _gen())
    assert ppo.update(_batch(2), _gen())["ppo/num_updates"] > 0  # two is enough
