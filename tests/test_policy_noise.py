"""Correlated exploration noise (rm_policy.noise) and the Agent's use of it: statistics, restarts, defaults."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rm_msgs_py.errors import ConfigError
from rm_policy.agent import Agent
from rm_policy.config import PolicyNodeConfig
from rm_policy.noise import CorrelatedNoise


def _series(rho: float, steps: int = 20_000, envs: int = 4) -> np.ndarray:
    noise = CorrelatedNoise(envs, 1, rho, torch.Generator().manual_seed(0))
    return torch.stack([noise.draw(range(envs)) for _ in range(steps)]).squeeze(-1).numpy()  # (T, envs)


@pytest.mark.parametrize("rho", [0.0, 0.5, 0.95])
def test_each_step_is_standard_normal_and_the_lag_one_autocorrelation_is_rho(rho):
    x = _series(rho)
    assert abs(x.mean()) < 0.1 and abs(x.std() - 1.0) < 0.05
    lag1 = np.mean([np.corrcoef(x[:-1, e], x[1:, e])[0, 1] for e in range(x.shape[1])])
    assert lag1 == pytest.approx(rho, abs=0.03)


def test_a_restart_draws_afresh_and_other_envs_carry_on():
    noise = CorrelatedNoise(2, 3, 0.9, torch.Generator().manual_seed(1))
    first = noise.draw([0, 1])
    reference = torch.Generator().manual_seed(1)
    assert torch.equal(first, torch.randn(2, 3, generator=reference))  # a fresh process is the draw itself
    noise.restart(1)
    second = noise.draw([0, 1])
    w = torch.randn(2, 3, generator=reference)
    assert torch.allclose(second[0], 0.9 * first[0] + (1 - 0.9**2) ** 0.5 * w[0])
    assert torch.equal(second[1], w[1])
    only_one = noise.draw([1])  # env 0 is not advanced
    assert only_one.shape == (1, 3) and torch.equal(noise.state[0], second[0])


def test_rho_outside_zero_one_is_refused_with_the_valid_range():
    with pytest.raises(ValueError, match=r"rho=1.0 must be in \[0, 1\)"):
        CorrelatedNoise(1, 1, 1.0, torch.Generator())
    with pytest.raises(
        ConfigError, match=r"invalid noise_correlation 1.0: expected a value in \[0.0, 0.999\]"
    ):
        PolicyNodeConfig(env_id="InvertedPendulum-v5", noise_correlation=1.0)
    with pytest.raises(ConfigError, match=r"invalid noise_correlation -0.1"):
        PolicyNodeConfig(env_id="InvertedPendulum-v5", noise_correlation=-0.1)


def _stacks(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, 4, 84, 84), dtype=np.uint8)


def test_off_by_default_and_then_the_same_actions_as_independent_sampling():
    assert PolicyNodeConfig().noise_correlation == 0.0
    torch.manual_seed(0)
    agent = Agent("baseline", 4, 2, torch.device("cpu"), seed=3)
    assert agent.noise is None
    stacks = _stacks(3)
    actions, logps = agent.act(stacks, envs=[2, 0, 1])
    obs = torch.from_numpy(stacks).contiguous(memory_format=torch.channels_last)
    expected, expected_logp = agent.actor.act(obs, generator=torch.Generator().manual_seed(3))
    np.testing.assert_array_equal(actions, expected.double().numpy())
    np.testing.assert_array_equal(logps, expected_logp.double().numpy())


def test_correlated_actions_keep_the_policys_per_step_density_and_follow_each_env():
    torch.manual_seed(0)
    agent = Agent("baseline", 4, 1, torch.device("cpu"), seed=5, num_envs=2, noise_correlation=0.9)
    stacks = _stacks(2)
    obs = torch.from_numpy(stacks).contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        mean, log_std = agent.actor(obs)
        std = log_std.exp()
    eps = []
    for _ in range(3):
        actions, logps = agent.act(stacks, envs=[0, 1])
        e = (torch.from_numpy(actions).float() - mean) / std
        eps.append(e)
        expected = torch.distributions.Normal(mean, std).log_prob(torch.from_numpy(actions).float()).sum(-1)
        np.testing.assert_allclose(logps, expected.double().numpy(), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(eps[-1], agent.noise.state, rtol=1e-4, atol=1e-4)
    # the mean action does not advance the noise
    before = agent.noise.state.clone()
    agent.act(stacks, deterministic=True, envs=[0, 1])
    assert torch.equal(agent.noise.state, before)
    agent.start_episode(1)
    assert agent.noise.fresh.tolist() == [False, True]
