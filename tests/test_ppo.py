"""rm_discriminator.core.ppo: GAE, losses and statistics on hand-computed numbers; the update loop's contract."""

from __future__ import annotations

import math

import pytest
import torch

from rm_discriminator.core.config import PPOConfig
from rm_discriminator.core.ppo import (
    PPO,
    approx_kl,
    clip_fraction,
    compute_gae,
    explained_variance,
    linear_lr,
    policy_loss,
    value_loss,
)
from rm_msgs_py.errors import ConfigError
from rm_policy.nets import Actor, Critic, MLPEncoder

# ----------------------------------------------------------------------------------------------- GAE


def test_gae_hand_computed_with_termination_and_truncation():
    # gamma 0.9, lambda 0.5. Rows: t0 running, t1 TERMINATED (absorbing), t2 running, t3 TRUNCATED
    # (time limit: bootstrap from V(final obs) = next_values[3]), t4 running (end of rollout: bootstrap).
    g, lam = 0.9, 0.5
    rewards = torch.tensor([1.0, 2.0, 0.5, 1.0, -1.0])
    values = torch.tensor([0.5, 1.0, 2.0, 1.5, 0.2])
    next_values = torch.tensor([1.0, 7.0, 1.5, 3.0, 0.4])  # next_values[1] must be ignored (terminal)
    terminated = torch.tensor([False, True, False, False, False])
    truncated = torch.tensor([False, False, False, True, False])
    adv, ret = compute_gae(rewards, values, next_values, terminated, truncated, g, lam)
    d4 = -1.0 + g * 0.4 - 0.2  # -0.84
    d3 = 1.0 + g * 3.0 - 1.5  # 2.2 (bootstrap from the final obs; recursion cut: A3 = d3)
    d2 = 0.5 + g * 1.5 - 2.0  # -0.15
    d1 = 2.0 - 1.0  # 1.0 (absorbing: no bootstrap)
    d0 = 1.0 + g * 1.0 - 0.5  # 1.4
    a4 = d4
    a3 = d3
    a2 = d2 + g * lam * a3
    a1 = d1
    a0 = d0 + g * lam * a1
    expected = torch.tensor([a0, a1, a2, a3, a4])
    torch.testing.assert_close(adv, expected)
    torch.testing.assert_close(ret, expected + values)


def test_gae_vectorised_over_envs_equals_per_env():
    gen = torch.Generator().manual_seed(0)
    t_len, n = 7, 3
    rewards = torch.randn(t_len, n, generator=gen)
    values = torch.randn(t_len, n, generator=gen)
    next_values = torch.randn(t_len, n, generator=gen)
    terminated = torch.rand(t_len, n, generator=gen) < 0.2
    truncated = (torch.rand(t_len, n, generator=gen) < 0.2) & ~terminated
    adv, ret = compute_gae(rewards, values, next_values, terminated, truncated, 0.99, 0.95)
    for e in range(n):
        a, r = compute_gae(
            rewards[:, e], values[:, e], next_values[:, e], terminated[:, e], truncated[:, e], 0.99, 0.95
        )
        torch.testing.assert_close(adv[:, e], a)
        torch.testing.assert_close(ret[:, e], r)


def test_gae_lambda_one_no_dones_is_discounted_return_minus_value():
    rewards = torch.tensor([1.0, 2.0, 3.0])
    values = torch.tensor([0.3, 0.2, 0.1])
    next_values = torch.tensor([0.2, 0.1, 10.0])
    zeros = torch.zeros(3, dtype=torch.bool)
    adv, ret = compute_gae(rewards, values, next_values, zeros, zeros, 0.5, 1.0)
    expected_ret = torch.tensor([1 + 0.5 * 2 + 0.25 * 3 + 0.125 * 10, 2 + 0.5 * 3 + 0.25 * 10, 3 + 0.5 * 10])
    torch.testing.assert_close(ret, expected_ret)


def test_gae_shape_mismatch_is_a_clear_error():
    with pytest.raises(ValueError, match=r"next_values has shape \(4,\) but rewards has \(5,\)"):
        compute_gae(torch.zeros(5), torch.zeros(5), torch.zeros(4), torch.zeros(5), torch.zeros(5), 0.9, 0.9)


# ----------------------------------------------------------------------------------------------- losses


def test_policy_loss_hand_computed():
    # ratios 1.5, 1.5, 0.5, 0.5, 1.0 with advantages +1, -1, +1, -1, +2; clip 0.2
    ratios = torch.tensor([1.5, 1.5, 0.5, 0.5, 1.0])
    old = torch.tensor([-1.0, -2.0, -0.5, -3.0, -1.2])
    new = old + ratios.log()
    adv = torch.tensor([1.0, -1.0, 1.0, -1.0, 2.0])
    loss, stats = policy_loss(new, old, adv, 0.2)
    # per sample max(-A r, -A clip(r)): -1.2, 1.5, -0.5, 0.8, -2.0
    assert loss.item() == pytest.approx((-1.2 + 1.5 - 0.5 + 0.8 - 2.0) / 5, abs=1e-6)
    assert stats["clip_fraction"] == pytest.approx(0.8)
    k3 = [(r - 1) - math.log(r) for r in (1.5, 1.5, 0.5, 0.5, 1.0)]
    assert stats["approx_kl"] == pytest.approx(sum(k3) / 5, abs=1e-6)
    assert stats["ratio_mean"] == pytest.approx(1.0, abs=1e-6)


def test_policy_loss_gradient_is_zero_where_clipped():
    old = torch.zeros(2)
    new = torch.tensor([math.log(1.5), math.log(1.1)], requires_grad=True)
    loss, _ = policy_loss(new, old, torch.tensor([1.0, 1.0]), 0.2)
    loss.backward()
    assert new.grad[0].item() == 0.0  # ratio 1.5 > 1.2 with A > 0: clipped, no gradient
    assert new.grad[1].item() == pytest.approx(-1.1 / 2)  # d(-r/2)/dlogp = -r/2


def test_value_loss_hand_computed_plain_and_clipped():
    new = torch.tensor([1.0, 3.0])
    ret = torch.tensor([2.0, 0.0])
    old = torch.tensor([0.0, 2.9])
    assert value_loss(new, ret).item() == pytest.approx(0.5 * (1.0 + 9.0) / 2)
    # clipped predictions: 0 + clip(1, -.2, .2) = 0.2 -> (0.2-2)^2 = 3.24 > 1; 2.9 + 0.1 = 3.0 -> 9
    assert value_loss(new, ret, old, 0.2).item() == pytest.approx(0.5 * (3.24 + 9.0) / 2)


def test_approx_kl_clip_fraction_explained_variance_and_the_loss_statistics():
    old = torch.log(torch.tensor([0.2, 0.5, 0.3]))
    new = torch.log(torch.tensor([0.3, 0.4, 0.3]))
    r = torch.tensor([1.5, 0.8, 1.0])
    assert approx_kl(new, old).item() == pytest.approx(((r - 1) - r.log()).mean().item(), abs=1e-6)
    assert approx_kl(old, old).item() == 0.0
    assert clip_fraction(new, old, 0.3).item() == pytest.approx(1 / 3)
    values, returns = torch.tensor([1.0, 2.0, 3.0]), torch.tensor([1.0, 2.0, 4.0])
    # Var[returns] = 14/9, Var[returns - values] = Var([0, 0, 1]) = 2/9
    assert explained_variance(values, returns).item() == pytest.approx(1 - (2 / 9) / (14 / 9))
    assert math.isnan(explained_variance(values, torch.ones(3)).item())
    _loss, stats = policy_loss(new, old, torch.ones(3), 0.3)  # the loss reports the same statistics
    assert stats["approx_kl"] == approx_kl(new, old).item()
    assert stats["clip_fraction"] == clip_fraction(new, old, 0.3).item()


def test_linear_lr():
    assert linear_lr(2.5e-4, 0.0) == 2.5e-4
    assert linear_lr(2.5e-4, 0.5) == pytest.approx(1.25e-4)
    assert linear_lr(2.5e-4, 1.0) == 0.0
    assert linear_lr(2.5e-4, 2.0) == 0.0


def test_config_errors_name_field_value_and_expectation():
    with pytest.raises(ConfigError, match=r"invalid clip_coef -0.1: expected a value > 0"):
        PPOConfig(clip_coef=-0.1)
    with pytest.raises(ConfigError, match=r"invalid gamma 1.5: expected a value in \[0.0, 1.0\]"):
        PPOConfig(gamma=1.5)
    with pytest.raises(
        ConfigError, match=r"invalid target_kl 0.0: expected None \(no early stop\) or a value > 0"
    ):
        PPOConfig(target_kl=0.0)


# ----------------------------------------------------------------------------------------------- update loop


def _setup(seed: int, cfg: PPOConfig, n: int = 96, obs_dim: int = 5, act_dim: int = 2, bf16: bool = False):
    torch.manual_seed(seed)
    actor = Actor(MLPEncoder(obs_dim), act_dim)
    critic = Critic(MLPEncoder(obs_dim))
    ppo = PPO(actor, critic, *PPO.make_optimizers(actor, critic, cfg), cfg, autocast_bf16=bf16)
    data = torch.Generator().manual_seed(1234)
    obs = torch.randn(n, obs_dim, generator=data)
    actions = torch.randn(n, act_dim, generator=data)
    with torch.no_grad():
        old_log_prob = actor.log_prob(obs, actions)
        values = critic(obs)
    batch = {
        "obs": obs,
        "actions": actions,
        "old_log_prob": old_log_prob,
        "advantages": torch.randn(n, generator=data),
        "returns": torch.randn(n, generator=data),
        "values": values,
    }
    return ppo, batch


def _params(ppo: PPO) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for m in (ppo.actor, ppo.critic) for p in m.parameters()])


def test_update_is_deterministic_given_seeds_and_depends_on_the_generator():
    cfg = PPOConfig(minibatch_size=32, update_epochs=3)
    runs = []
    for gen_seed in (7, 7, 8):
        ppo, batch = _setup(0, cfg)
        metrics = ppo.update(batch, torch.Generator().manual_seed(gen_seed), progress=0.25)
        runs.append((_params(ppo), metrics))
    torch.testing.assert_close(runs[0][0], runs[1][0], rtol=0, atol=0)
    assert runs[0][1] == runs[1][1]
    assert not torch.equal(runs[0][0], runs[2][0])


def test_update_metrics_lr_annealing_and_update_count():
    cfg = PPOConfig(minibatch_size=32, update_epochs=3, learning_rate=1e-3)
    ppo, batch = _setup(0, cfg)
    before = _params(ppo)
    m = ppo.update(batch, torch.Generator().manual_seed(0), progress=0.75)
    assert m["ppo/num_updates"] == 9.0  # 3 epochs x 96 / 32
    assert m["ppo/learning_rate"] == pytest.approx(2.5e-4)
    assert m["ppo/early_stopped"] == 0.0
    expected = {
        "ppo/policy_loss", "ppo/value_loss", "ppo/entropy", "ppo/approx_kl", "ppo/clip_fraction",
        "ppo/explained_variance", "ppo/grad_norm_actor", "ppo/grad_norm_critic", "ppo/ratio_mean",
    }  # fmt: skip
    assert expected <= set(m)
    assert all(k.startswith("ppo/") and isinstance(v, float) for k, v in m.items())
    assert not torch.equal(before, _params(ppo))


def test_num_minibatch_updates_overrides_epochs():
    cfg = PPOConfig(minibatch_size=32, update_epochs=1, num_minibatch_updates=7)
    ppo, batch = _setup(0, cfg)
    assert ppo.update(batch, torch.Generator().manual_seed(0))["ppo/num_updates"] == 7.0
    assert (
        ppo.update(batch, torch.Generator().manual_seed(0), num_minibatch_updates=2)["ppo/num_updates"] == 2.0
    )


def test_target_kl_stops_early():
    cfg = PPOConfig(minibatch_size=16, update_epochs=50, learning_rate=3e-2, target_kl=1e-3)
    ppo, batch = _setup(0, cfg)
    m = ppo.update(batch, torch.Generator().manual_seed(0))
    assert m["ppo/early_stopped"] == 1.0
    assert 1 <= m["ppo/num_updates"] < 50 * 6


def test_grad_hook_runs_after_backward_before_the_step():
    cfg = PPOConfig(minibatch_size=32, update_epochs=1)
    ppo, batch = _setup(0, cfg)
    before = _params(ppo)
    seen = []

    def zero_grads(modules):
        assert all(p.grad is not None for p in modules[0].parameters())  # backward ran
        seen.append(len(modules))
        for m in modules:
            for p in m.parameters():
                p.grad.zero_()  # the step must see these grads: Adam on zero grads leaves params unchanged

    m = ppo.update(batch, torch.Generator().manual_seed(0), grad_hook=zero_grads)
    # once per network and minibatch: the policy's three steps, then the value network's
    assert seen == [1] * 6 and m["ppo/num_updates"] == 3.0
    torch.testing.assert_close(_params(ppo), before, rtol=0, atol=0)


def test_advantage_sign_moves_log_prob_the_right_way():
    cfg = PPOConfig(minibatch_size=96, update_epochs=5, learning_rate=1e-2, normalize_advantages=False)
    ppo, batch = _setup(0, cfg)
    batch["advantages"] = torch.where(torch.arange(96) < 48, 1.0, -1.0)
    ppo.update(batch, torch.Generator().manual_seed(0))
    with torch.no_grad():
        delta = ppo.actor.log_prob(batch["obs"], batch["actions"]) - batch["old_log_prob"]
    assert delta[:48].mean() > 0 > delta[48:].mean()


def test_autocast_bf16_update_is_close_to_the_fp32_one():
    runs = {}
    for bf16 in (False, True):
        ppo, batch = _setup(0, PPOConfig(minibatch_size=32, update_epochs=1), bf16=bf16)
        before = _params(ppo).clone()
        m = ppo.update(batch, torch.Generator().manual_seed(0))
        runs[bf16] = (m, _params(ppo) - before)
    (m32, step32), (m16, step16) = runs[False], runs[True]
    assert all(math.isfinite(v) for k, v in m16.items() if k != "ppo/explained_variance")
    assert not torch.equal(step16, step32), (
        "autocast_bf16 changed nothing: the forward passes did not run in bf16"
    )
    for key in ("ppo/value_loss", "ppo/grad_norm_actor", "ppo/grad_norm_critic", "ppo/ratio_mean"):
        assert m16[key] == pytest.approx(m32[key], rel=2e-2), key  # bf16 keeps ~3 significant digits
    assert m16["ppo/approx_kl"] == pytest.approx(m32["ppo/approx_kl"], rel=0.1)
    assert float((step16 - step32).norm() / step32.norm()) < 0.1  # the same update, up to bf16 rounding


def test_bad_batch_is_a_clear_error():
    cfg = PPOConfig(minibatch_size=32)
    ppo, batch = _setup(0, cfg)
    del batch["values"]
    with pytest.raises(ValueError, match=r"batch lacks \['values'\]"):
        ppo.update(batch, torch.Generator())
    ppo, batch = _setup(0, cfg)
    batch["returns"] = batch["returns"][:10]
    with pytest.raises(ValueError, match=r"batch\['returns'\] has 10 rows but obs has 96"):
        ppo.update(batch, torch.Generator())
