"""rm_discriminator.experts.trainer: a real PPO learning test on InvertedPendulum-v5, the shipped experts' returns, the CLI,
the safe storage format and the error texts."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from safetensors.torch import load_file

from rm_discriminator.core.config import PPOConfig
from rm_discriminator.experts.offset import OFFSET_EXPERT
from rm_discriminator.experts.trainer import (
    EXPERTS_DIR,
    PPO_EXPERT_DEFAULTS,
    TARGETS,
    RunningMeanStd,
    TrainConfig,
    VecEnv,
    evaluate_policy,
    load_expert,
    main,
    train,
)
from rm_msgs_py.errors import ConfigError

SHIPPED = sorted(p.stem for p in EXPERTS_DIR.glob("*.safetensors") if p.stem != OFFSET_EXPERT)
"""The experts of the paper's environments (the offset probe's expert is tested in test_expert_offset.py)."""


TEST_EPISODES = 5
"""Episodes the shipped-expert test runs: the first ones of the recorded independent evaluation (same seeds)."""


def shipped_min_return(meta: dict) -> float:
    """What a shipped expert must reach on the test's episodes: its issue-5 target (TARGETS) if its recorded
    independent evaluation meets it, else (an expert shipped below target, said so in its JSON and the docs)
    90% of what it recorded on the same episodes, so that the test still catches a broken or swapped file."""
    target = TARGETS[meta["env"]]
    indep = meta["independent_evaluation"]
    if indep["mean_return"] >= target:
        return target
    recorded = float(np.mean(indep["returns"][:TEST_EPISODES]))
    return recorded - 0.1 * abs(recorded)


def test_ppo_learns_inverted_pendulum_from_proprioception(tmp_path):
    """A real learning test: PPO from scratch reaches >= 900 mean return (10 deterministic episodes)."""
    cfg = TrainConfig(
        env="InvertedPendulum-v5",
        steps=80_000,
        seed=3,
        out=str(tmp_path),
        eval_every=10_240,
        stop_return=900.0,
        progress=False,
    )
    result = train(cfg, PPOConfig(**PPO_EXPERT_DEFAULTS), command="test", log=lambda s: None)
    assert result.best_eval is not None and result.best_eval["mean_return"] >= 900.0, result.history
    # what was saved is what was evaluated: reload it and evaluate on other seeds
    expert = load_expert("InvertedPendulum-v5", tmp_path)
    ev = evaluate_policy(expert, "InvertedPendulum-v5", episodes=5, seed=77)
    assert ev["mean_return"] >= 900.0
    meta = json.loads((tmp_path / "InvertedPendulum-v5.json").read_text())
    assert meta["command"] == "test" and meta["seed"] == 3 and meta["steps"] == result.best_eval["step"]
    assert meta["evaluation"]["mean_return"] == result.best_eval["mean_return"]


def test_training_is_deterministic_given_the_seed(tmp_path):
    cfg = dict(
        env="InvertedPendulum-v5", steps=1024, num_envs=4, eval_every=0, eval_episodes=2, progress=False
    )
    a = train(
        TrainConfig(seed=5, out=str(tmp_path / "a"), **cfg), PPOConfig(minibatch_size=64), log=lambda s: None
    )
    b = train(
        TrainConfig(seed=5, out=str(tmp_path / "b"), **cfg), PPOConfig(minibatch_size=64), log=lambda s: None
    )
    wa = load_file(str(tmp_path / "a" / "InvertedPendulum-v5.safetensors"))
    wb = load_file(str(tmp_path / "b" / "InvertedPendulum-v5.safetensors"))
    assert wa.keys() == wb.keys() and all(bool((wa[k] == wb[k]).all()) for k in wa)
    assert a.best_eval["returns"] == b.best_eval["returns"]


def test_every_target_env_has_a_shipped_expert():
    assert set(SHIPPED) == set(TARGETS), SHIPPED


@pytest.mark.parametrize("env_id", SHIPPED)
def test_shipped_expert_return(env_id):
    expert = load_expert(env_id)
    meta = expert.meta
    assert meta["env"] == env_id and meta["command"].startswith(
        ("python -m rm_discriminator.expert train", "python -m rm_discriminator.experts.trainer train")
    )  # made before or after the move (the old command still runs)
    assert {"seed", "steps", "wall_clock_s", "evaluation", "independent_evaluation"} <= set(meta)
    assert meta["independent_evaluation"]["episodes"] == 10
    ev = evaluate_policy(expert, env_id, episodes=TEST_EPISODES, seed=meta["independent_evaluation"]["seed"])
    assert ev["mean_return"] >= shipped_min_return(meta), ev
    # the recorded evaluation (the JSON the docs quote) is what the shipped weights do on the same seeds, up to
    # the last bits of float arithmetic, which differ between CPUs (MKL's kernels on Intel and AMD) and grow
    # over a 1000-step Walker2d episode: 0.14% on an AMD EPYC against the Intel machine that recorded them
    np.testing.assert_allclose(
        ev["returns"], meta["independent_evaluation"]["returns"][:TEST_EPISODES], rtol=1e-2
    )


def test_expert_policy_single_and_batch_observations_and_bounds():
    expert = load_expert("InvertedPendulum-v5")
    obs = np.zeros((3, expert.obs_dim), np.float32)
    obs[1, 1] = 0.5
    batch = expert(obs)
    assert batch.shape == (3, 1) and np.all(np.abs(batch) <= 3.0)
    np.testing.assert_array_equal(expert(obs[1]), batch[1])
    with pytest.raises(ValueError, match=r"observation of shape \(5,\); expected \(4,\) or \(B, 4\)"):
        expert(np.zeros(5))


def test_missing_expert_error_names_the_fix(tmp_path):
    with pytest.raises(
        FileNotFoundError, match=r"no expert for 'Ant-v5'.*python -m rm_discriminator.experts.trainer train"
    ):
        load_expert("Ant-v5", tmp_path)


def test_shipped_files_are_safetensors_and_json_only():
    for path in EXPERTS_DIR.iterdir():
        assert path.suffix in (".safetensors", ".json"), path
    for env_id in [*SHIPPED, OFFSET_EXPERT]:
        tensors = load_file(str(EXPERTS_DIR / f"{env_id}.safetensors"))
        assert {"obs_rms.mean", "obs_rms.var"} <= set(tensors)


def test_evaluate_cli_prints_json(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "rm_discriminator.experts.trainer", "evaluate", "--env", "InvertedPendulum-v5"]
        + ["--episodes", "2", "--json"],
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    result = json.loads(out.stdout)
    assert result == {"env": "InvertedPendulum-v5", "mean_return": 1000.0, "std_return": 0.0, "episodes": 2}


def test_cli_errors_are_clear(capsys, tmp_path):
    assert main(["evaluate", "--env", "Ant-v5", "--dir", str(tmp_path)]) == 2
    assert "no expert for 'Ant-v5'" in capsys.readouterr().err
    assert (
        main(["train", "--env", "NoSuchEnv-v9", "--steps", "10", "--out", str(tmp_path), "--no-progress"])
        == 2
    )
    assert "unknown environment 'NoSuchEnv-v9': expected one of" in capsys.readouterr().err


def test_correlated_noise_changes_the_rollouts_and_stays_reproducible(tmp_path):
    cfg = dict(
        env="InvertedPendulum-v5",
        steps=1024,
        num_envs=4,
        eval_every=0,
        eval_episodes=2,
        progress=False,
        seed=5,
    )
    weights = {}
    for name, rho in (("white", 0.0), ("red", 0.9), ("red_again", 0.9)):
        out = tmp_path / name
        train(
            TrainConfig(out=str(out), noise_correlation=rho, **cfg),
            PPOConfig(minibatch_size=64),
            log=lambda s: None,
        )
        weights[name] = load_file(str(out / "InvertedPendulum-v5.safetensors"))
    same = lambda a, b: all(bool((weights[a][k] == weights[b][k]).all()) for k in weights[a])  # noqa: E731
    assert same("red", "red_again") and not same("white", "red")


def test_config_validation():
    with pytest.raises(
        ConfigError, match=r"invalid noise_correlation 1.0: expected a value in \[0.0, 0.999\]"
    ):
        TrainConfig(noise_correlation=1.0)
    with pytest.raises(ConfigError, match=r"invalid device 'tpu': expected one of auto, cpu, cuda"):
        TrainConfig(device="tpu")
    with pytest.raises(ConfigError, match=r"invalid num_envs 0: expected an integer >= 1"):
        TrainConfig(num_envs=0)
    assert TrainConfig(num_envs=8, num_steps=256).batch_size == 2048
    assert TrainConfig(steps=5000, num_envs=8, num_steps=256).num_iterations == 3


def test_running_mean_std_matches_numpy():
    rng = np.random.default_rng(0)
    chunks = [rng.normal(3.0, 2.0, size=(n, 4)) for n in (1, 7, 50)]
    rms = RunningMeanStd((4,), epsilon=0.0)
    rms.count = 0.0
    for c in chunks:
        rms.update(c)
    allx = np.concatenate(chunks)
    np.testing.assert_allclose(rms.mean, allx.mean(0), rtol=1e-10)
    np.testing.assert_allclose(rms.var, allx.var(0), rtol=1e-10)


def test_vecenv_returns_the_true_final_observation_on_truncation():
    envs = VecEnv("Reacher-v5", num_envs=2, seed=0)  # 50-step time limit, never terminates
    obs = envs.reset()
    for t in range(50):
        nxt, rew, term, trunc, true_next, finished = envs.step(np.zeros((2, 2), np.float32))
        if t < 49:
            np.testing.assert_array_equal(nxt, true_next)
            assert not trunc.any() and not finished
        obs = nxt
    assert trunc.all() and not term.any() and len(finished) == 2
    assert not np.allclose(obs, true_next)  # obs is the reset one, true_next the final one
