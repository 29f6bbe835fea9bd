"""rm_discriminator.core.learner: Algorithm 1 on tiny rollouts, every variant and reward mode, determinism, the
discriminator separating expert from agent stacks, and the in-process collector on real PixelEnvs."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from rm_discriminator.core.config import LearnerConfig, PPOConfig
from rm_discriminator.core.learner import Collector, Learner, Rollout, StackSampler, collect_rollout
from rm_msgs_py.errors import ConfigError
from rm_policy.variants import VARIANTS

K = 2
ACTION_DIM = 3
T, N = 8, 2


def tiny_config(**overrides) -> LearnerConfig:
    values = dict(
        variant="baseline",
        k=K,
        c_max=T * N,
        t_max=1,
        d_max=1,
        g_max=2,
        disc_batch_size=8,
        device="cpu",
        seed=0,
    )
    values.update(overrides)
    return LearnerConfig(**values)


def tiny_ppo() -> PPOConfig:
    return PPOConfig(minibatch_size=8)


def random_rollout(seed: int, k: int = K, t: int = T, n: int = N) -> Rollout:
    rng = np.random.default_rng(seed)
    shape = (t, n, k, 84, 84)
    terminated = np.zeros((t, n), bool)
    truncated = np.zeros((t, n), bool)
    terminated[2, 0] = True
    truncated[5, 1] = True
    return Rollout(
        obs=rng.integers(0, 256, shape, dtype=np.uint8),
        next_obs=rng.integers(0, 256, shape, dtype=np.uint8),
        actions=rng.standard_normal((t, n, ACTION_DIM)).astype(np.float32),
        log_probs=(rng.standard_normal((t, n)) - 3.0).astype(np.float32),
        terminated=terminated,
        truncated=truncated,
        env_rewards=rng.standard_normal((t, n)).astype(np.float32),
    )


def random_sampler(seed: int, k: int = K) -> StackSampler:
    return StackSampler(np.random.default_rng(seed).integers(0, 256, (20, k, 84, 84), dtype=np.uint8))


def flat_params(learner: Learner) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for m in learner.modules for p in m.parameters()])


def flat_params_of(module: torch.nn.Module) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in module.parameters()])


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_update_runs_for_every_variant_and_changes_every_network(variant):
    learner = Learner(tiny_config(variant=variant), ACTION_DIM, tiny_ppo())
    before = [torch.cat([p.detach().flatten().clone() for p in m.parameters()]) for m in learner.modules]
    metrics = learner.update(random_rollout(1), random_sampler(2))
    for key in (
        "losses/disc_bce",
        "disc/accuracy_expert",
        "disc/accuracy_agent",
        "disc/grad_norm",
        "reward/mean",
        "ppo/policy_loss",
        "ppo/approx_kl",
        "charts/learner_steps_per_s",
    ):
        assert key in metrics and np.isfinite(metrics[key]), key
    assert metrics["disc/num_updates"] == 1.0 and metrics["ppo/num_updates"] == 2.0
    assert metrics["reward/min"] >= 0.0  # -log(1 - D) >= 0
    after = [torch.cat([p.detach().flatten() for p in m.parameters()]) for m in learner.modules]
    assert len(after) == 3  # actor, critic, discriminator
    for b, a in zip(before, after):
        assert not torch.equal(b, a)
    assert learner.iteration == 1 and learner.env_steps == T * N
    actions, logp = learner.act(random_rollout(3).obs[0])
    assert actions.shape == (N, ACTION_DIM) and logp.shape == (N,)


def test_num_updates_counts_the_updates_taken_when_target_kl_stops_ppo_early():
    cfg = tiny_config(g_max=40, t_max=2)
    full = Learner(cfg, ACTION_DIM, tiny_ppo()).update(random_rollout(1), random_sampler(2))
    assert full["ppo/num_updates"] == 80.0 and full["ppo/early_stopped"] == 0.0
    ppo = PPOConfig(minibatch_size=8, learning_rate=3e-2, target_kl=1e-4)
    learner = Learner(cfg, ACTION_DIM, ppo)
    rollout = random_rollout(1)
    for t in range(T):  # on-policy actions and log-probs: the first minibatch's KL is 0, later ones grow
        rollout.actions[t], rollout.log_probs[t] = learner.act(rollout.obs[t])
    stopped = learner.update(rollout, random_sampler(2))
    assert stopped["ppo/early_stopped"] > 0.0
    assert 1.0 <= stopped["ppo/num_updates"] < 80.0


@pytest.mark.parametrize("mode", ["env", "constant"])
def test_plain_rl_and_constant_reward_modes_train_no_discriminator(mode):
    learner = Learner(
        tiny_config(reward_mode=mode, arch="nature" if mode == "env" else ""), ACTION_DIM, tiny_ppo()
    )
    assert learner.disc is None and "disc" not in learner.optimizers
    rollout = random_rollout(1)
    metrics = learner.update(rollout)  # no expert sampler needed
    assert "disc/accuracy" not in metrics
    if mode == "constant":
        assert metrics["reward/mean"] == pytest.approx(1.0) and metrics["reward/std"] == 0.0
    else:
        assert metrics["reward/mean"] == pytest.approx(float(rollout.env_rewards.mean()), rel=1e-5)


def test_same_seed_same_result_different_seed_different_result():
    rollout, sampler = random_rollout(1), random_sampler(2)
    a = Learner(tiny_config(seed=3), ACTION_DIM, tiny_ppo())
    b = Learner(tiny_config(seed=3), ACTION_DIM, tiny_ppo())
    c = Learner(tiny_config(seed=4), ACTION_DIM, tiny_ppo())
    assert torch.equal(flat_params(a), flat_params(b))
    assert not torch.equal(flat_params(a), flat_params(c))
    ma = a.update(rollout, sampler)
    mb = b.update(rollout, sampler)
    assert torch.equal(flat_params(a), flat_params(b))
    timing = ("charts/learner", "time/")
    assert {k: v for k, v in ma.items() if not k.startswith(timing)} == {
        k: v for k, v in mb.items() if not k.startswith(timing)
    }
    np.testing.assert_array_equal(a.act(rollout.obs[0])[0], b.act(rollout.obs[0])[0])
    assert {"time/values_s", "time/disc_s", "time/rewards_s", "time/gae_s", "time/ppo_s"} <= set(ma)


def test_a_deferred_critic_update_gives_the_same_parameters_and_metrics():
    """update(defer_critic=True) returns with the policy updated and the critic not; finish_update takes the
    critic's steps: after two iterations both learners hold the same parameters, and report the same metrics."""
    rollouts, sampler = [random_rollout(1), random_rollout(5)], random_sampler(2)
    a = Learner(tiny_config(seed=3, t_max=2), ACTION_DIM, tiny_ppo())
    b = Learner(tiny_config(seed=3, t_max=2), ACTION_DIM, tiny_ppo())
    assert b.finish_update() == {}  # nothing left
    critic_before = [p.detach().clone() for p in b.critic.parameters()]
    ma = a.update(rollouts[0], sampler)
    mb = b.update(rollouts[0], sampler, defer_critic=True)
    assert torch.equal(flat_params_of(a.actor), flat_params_of(b.actor))  # the policy is done
    assert all(torch.equal(p, q) for p, q in zip(critic_before, b.critic.parameters()))  # the critic is not
    assert "ppo/value_loss" not in mb and "ppo/value_loss" in ma
    mb.update(b.finish_update())
    assert b.finish_update() == {}
    assert torch.equal(flat_params(a), flat_params(b))
    timing = ("charts/learner", "time/")
    assert {k: v for k, v in ma.items() if not k.startswith(timing)} == {
        k: v for k, v in mb.items() if not k.startswith(timing)
    }
    assert mb["time/ppo_critic_s"] > 0 and mb["charts/learner_seconds"] > mb["time/ppo_s"]
    # a second update takes the critic's steps left by the first before it starts
    a.update(rollouts[1], sampler)
    b.update(rollouts[1], sampler, defer_critic=True)
    b.update(rollouts[0], sampler, defer_critic=True)
    a.update(rollouts[0], sampler)
    b.finish_update()
    assert torch.equal(flat_params(a), flat_params(b))


def test_critic_steps_on_their_thread_beside_the_next_update_give_the_same_numbers():
    """start_critic takes the deferred critic steps on a thread of their own while the next update's discriminator
    steps run; that update waits for them (wait_for_values) before its values: the same parameters and metrics as
    finishing them first on the training thread with one torch thread."""
    rollouts, sampler = [random_rollout(1), random_rollout(5)], random_sampler(2)
    a = Learner(tiny_config(seed=3), ACTION_DIM, tiny_ppo())
    b = Learner(tiny_config(seed=3), ACTION_DIM, tiny_ppo())
    with pytest.raises(RuntimeError, match=r"no critic steps left; call update\(\.\.\., defer_critic=True\)"):
        b.start_critic()
    threads = torch.get_num_threads()

    def flat_values(learner: Learner, rollout: Rollout) -> np.ndarray:
        t_len, n = rollout.obs.shape[:2]
        obs = learner.to_device(rollout.obs.reshape(t_len * n, *rollout.obs.shape[2:]))
        return learner.values(obs).view(t_len, n).numpy()

    ma = a.update(rollouts[0], sampler, defer_critic=True)
    ma.update(a.finish_update(threads=1))
    mb = b.update(rollouts[0], sampler, defer_critic=True)
    future = b.start_critic()
    assert torch.get_num_threads() == threads  # the training thread keeps its own

    def wait_for_values() -> np.ndarray:
        mb.update(b.finish_update())
        assert future.done() and not b.critic_running
        return flat_values(b, rollouts[1])

    ma2 = a.update(
        dataclasses.replace(rollouts[1], values=flat_values(a, rollouts[1])), sampler, defer_critic=True
    )
    ma2.update(a.finish_update(threads=1))
    mb2 = b.update(rollouts[1], sampler, defer_critic=True, wait_for_values=wait_for_values)
    b.start_critic()
    mb2.update(b.finish_update())
    assert b.finish_update() == {}
    assert torch.equal(flat_params(a), flat_params(b))
    timing = ("charts/learner", "time/")
    for got, want in ((mb, ma), (mb2, ma2)):
        assert {k: v for k, v in got.items() if not k.startswith(timing)} == {
            k: v for k, v in want.items() if not k.startswith(timing)
        }
    assert "time/critic_wait_s" in mb2 and "time/critic_wait_s" not in ma2


def test_values_given_by_the_collector_give_the_same_update():
    rollout, sampler = random_rollout(1), random_sampler(2)
    a = Learner(tiny_config(seed=3), ACTION_DIM, tiny_ppo())
    b = Learner(tiny_config(seed=3), ACTION_DIM, tiny_ppo())
    t_len, n = rollout.obs.shape[:2]
    values = a.values(a.to_device(rollout.obs.reshape(t_len * n, *rollout.obs.shape[2:])))
    # as the rollout buffer builds them: (N, T) transposed, not C-contiguous
    given = dataclasses.replace(rollout, values=values.view(t_len, n).numpy().T.copy().T)
    assert n == 1 or not given.values.flags.c_contiguous
    a.update(given, sampler)
    b.update(rollout, sampler)
    torch.testing.assert_close(flat_params(a), flat_params(b), rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match=r"Rollout.values: .* expected shape \(\d+, \d+\)"):
        dataclasses.replace(rollout, values=np.zeros((t_len + 1, n), np.float32))


def test_discriminator_separates_expert_from_agent_on_a_toy_dataset():
    """Expert stacks: a bright square on the left; agent stacks: on the right. A few updates learn it."""
    rng = np.random.default_rng(0)

    def stacks(left: bool, n: int) -> np.ndarray:
        x = rng.integers(0, 40, (n, K, 84, 84), dtype=np.uint8)
        cols = slice(10, 30) if left else slice(54, 74)
        x[:, :, 30:50, cols] = 220
        return x

    learner = Learner(tiny_config(), ACTION_DIM, tiny_ppo())
    first = learner.discriminator_update(
        torch.from_numpy(stacks(False, 8)), torch.from_numpy(stacks(True, 8))
    )
    for _ in range(8):
        last = learner.discriminator_update(
            torch.from_numpy(stacks(False, 8)), torch.from_numpy(stacks(True, 8))
        )
    assert last["losses/disc_bce"] < 0.7 * first["losses/disc_bce"]
    assert last["disc/accuracy"] > first["disc/accuracy"]
    assert last["disc/accuracy_expert"] >= 0.9 and last["disc/accuracy_agent"] >= 0.9
    # the surrogate reward now prefers expert-like states
    r_exp = learner.rewards(torch.from_numpy(stacks(True, 8))).mean()
    r_agent = learner.rewards(torch.from_numpy(stacks(False, 8))).mean()
    assert float(r_exp) > float(r_agent)


def test_terminal_is_absorbing_and_truncation_bootstraps():
    """With a constant reward 1 and gamma 0.5, lambda 1: the return at a terminal step is exactly 1, and at a
    truncation step 1 + 0.5 V(s_{t+1}) (the true final stack's value)."""
    ppo = PPOConfig(minibatch_size=8, gamma=0.5, gae_lambda=1.0, learning_rate=1e-12)
    learner = Learner(tiny_config(reward_mode="constant", t_max=1, g_max=1), ACTION_DIM, ppo)
    rollout = random_rollout(1)
    captured = {}
    original = learner.ppo.update_actor

    def spy(batch, **kwargs):
        captured.update({k: v.clone() for k, v in batch.items()})
        return original(batch, **kwargs)

    learner.ppo.update_actor = spy
    learner.update(rollout)
    returns = captured["returns"].view(T, N)
    assert float(returns[2, 0]) == pytest.approx(1.0)  # terminated: no bootstrap
    v_final = learner.values(torch.from_numpy(rollout.next_obs[5, 1][None]))[0]
    assert float(returns[5, 1]) == pytest.approx(1.0 + 0.5 * float(v_final), rel=1e-4, abs=1e-5)
    # inside an episode: R_t = 1 + 0.5 R_{t+1}
    assert float(returns[3, 1]) == pytest.approx(1.0 + 0.5 * float(returns[4, 1]), rel=1e-5)


def test_standardize_rewards_makes_the_update_invariant_to_the_reward_level_and_scale():
    """standardize_rewards: rewards r and 3 r + 5 give the same update (the level drift of the discriminator's
    logits no longer reaches the critic); without it they differ."""
    rollout = random_rollout(1)
    shifted = Rollout(**{**rollout.__dict__, "env_rewards": 3.0 * rollout.env_rewards + 5.0})

    def params_after(r: Rollout, standardize: bool) -> torch.Tensor:
        learner = Learner(
            tiny_config(reward_mode="env", standardize_rewards=standardize), ACTION_DIM, tiny_ppo()
        )
        learner.update(r)
        return flat_params(learner)

    same = (params_after(rollout, True) - params_after(shifted, True)).abs().max()
    differ = (params_after(rollout, False) - params_after(shifted, False)).abs().max()
    print(f"max parameter difference: standardised {same:.2e}, raw {differ:.2e}")
    assert same < 1e-6 and differ > 1e-4


def test_bad_configuration_and_inputs_give_clear_errors():
    with pytest.raises(ConfigError, match=r"invalid variant 'rm-x'.*expected one of baseline, rm-l-l"):
        LearnerConfig(variant="rm-x")
    with pytest.raises(ConfigError, match=r"invalid reward_mode 'airl'.*gail, env, constant"):
        LearnerConfig(reward_mode="airl")
    with pytest.raises(ConfigError, match=r"invalid arch 'impala' with reward_mode gail"):
        LearnerConfig(arch="impala")
    with pytest.raises(ConfigError, match=r"invalid c_max 0: expected an integer >= 1"):
        LearnerConfig(c_max=0)
    with pytest.raises(ConfigError, match=r"invalid log_std_init nan: expected a finite value in \[-10, 2\]"):
        LearnerConfig(log_std_init=float("nan"))
    learner = Learner(tiny_config(), ACTION_DIM, tiny_ppo())
    assert torch.allclose(learner.actor.log_std, torch.full((ACTION_DIM,), math.log(0.6)))
    low = Learner(tiny_config(log_std_init=-1.9), ACTION_DIM, tiny_ppo())
    assert torch.allclose(low.actor.log_std, torch.full((ACTION_DIM,), -1.9))  # the policy's initial std
    with pytest.raises(ValueError, match=r"needs an expert_sampler"):
        learner.update(random_rollout(1))
    with pytest.raises(ValueError, match=r"rollout stacks have 4 channels .* colors x k = 1 x 2 = 2"):
        learner.update(random_rollout(1, k=4), random_sampler(2))
    with pytest.raises(ValueError, match=r"expert sampler returned uint8 array of shape \(8, 4, 84, 84\)"):
        learner.update(random_rollout(1), random_sampler(2, k=4))
    with pytest.raises(ValueError, match=r"Rollout.log_probs: .*expected shape \(8, 2\)"):
        r = random_rollout(1)
        Rollout(r.obs, r.next_obs, r.actions, r.log_probs[:4], r.terminated, r.truncated, r.env_rewards)


def test_collector_on_real_pixel_envs_feeds_the_learner():
    from rm_sim.pixel_env import PixelEnv

    envs = [PixelEnv("InvertedPendulum-v5", seed=i) for i in range(3)]
    try:
        expert_frames = Collector(envs[2:], k=K, seed=9)
        learner = Learner(tiny_config(), envs[0].spec.action_dim, tiny_ppo())
        expert = StackSampler(collect_rollout(expert_frames, learner, 12).next_obs.reshape(-1, K, 84, 84))
        collector = Collector(envs[:2], k=K, seed=0)
        rollout = collect_rollout(collector, learner)
        assert rollout.obs.shape == (T, N, K, 84, 84) and rollout.obs.dtype == np.uint8
        done = rollout.terminated | rollout.truncated
        for t in range(T - 1):
            for e in range(N):
                if not done[t, e]:  # within an episode the next stack is the following state
                    np.testing.assert_array_equal(rollout.next_obs[t, e], rollout.obs[t + 1, e])
                else:  # a new episode starts padded with its first frame
                    first = rollout.obs[t + 1, e]
                    np.testing.assert_array_equal(first[0], first[1])
        # the newest frame of s^k_{t+1} is what the environment rendered after the action; oldest drops out
        np.testing.assert_array_equal(rollout.next_obs[0, :, :-1], rollout.obs[0, :, 1:])
        metrics = learner.update(rollout, expert)
        assert np.isfinite(metrics["losses/disc_bce"])
        # InvertedPendulum-v5: reward 1 per step, 0 on the terminating step
        np.testing.assert_array_equal(rollout.env_rewards, (~rollout.terminated).astype(np.float32))
    finally:
        for env in envs:
            env.close()
