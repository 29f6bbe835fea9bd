"""rm_discriminator.experts.offset, the offset probe task: the shipped x*-conditioned expert holds the cart within 0.1 m
of x* (the default and another x*) while the pole stands, zero actions do not, the training environment, the
probe metric from pixels (rm_discriminator.experiments.evaluate), the camera's view of the rail, and the demos of any x*
recorded by one command (and cached on first use) as an ordinary demo folder."""

from __future__ import annotations

import json
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from rm_discriminator.experiments.evaluate import EvaluateConfig, EvaluationError
from rm_discriminator.experiments.evaluation import evaluate_policy
from rm_discriminator.experts.offset import (
    BASE_ENV,
    DEFAULT_TARGET_X,
    OFFSET_EXPERT,
    PROBE_MAX_OFFSET,
    TRAIN_RANGE,
    OffsetPendulumEnv,
    OffsetRecordConfig,
    check_target_x,
    conditioned,
    evaluate_expert,
    load_offset_expert,
    offset_demos,
    offset_demos_path,
    offset_reward,
    zero_policy,
)
from rm_msgs_py.errors import ConfigError
from rm_sim.demos import DemoDataset
from rm_sim.demos.storage import read_info
from rm_sim.pixel_env import PixelEnv


@pytest.mark.parametrize("target_x", [DEFAULT_TARGET_X, -0.4])
def test_shipped_offset_expert_holds_the_cart_at_x_star(target_x):
    expert = load_offset_expert()
    assert expert.meta["env"] == OFFSET_EXPERT and expert.obs_dim == 5
    ev = evaluate_expert(conditioned(expert, target_x), target_x, episodes=4, seed=1_000_000)
    assert ev["mean_return"] == 1000.0, ev  # the pole stands for the whole episode: the task's own reward
    assert ev["mean_abs_offset"] < PROBE_MAX_OFFSET, ev
    assert max(ev["abs_offsets"]) < PROBE_MAX_OFFSET, ev


def test_zero_actions_fail_the_probe():
    ev = evaluate_expert(zero_policy, DEFAULT_TARGET_X, episodes=3, seed=1_000_000)
    assert ev["mean_return"] < 100 and ev["mean_abs_offset"] > 0.4, ev


def test_training_env_draws_x_star_per_episode_and_pays_balance_and_closeness():
    env = OffsetPendulumEnv()
    targets = []
    for seed in range(6):
        obs = env.reset(seed=seed)
        assert obs.shape == (5,) and obs.dtype == np.float32 and obs[4] == np.float32(env.target_x)
        targets.append(env.target_x)
    assert all(TRAIN_RANGE[0] <= x <= TRAIN_RANGE[1] for x in targets) and len(set(targets)) == 6
    again = OffsetPendulumEnv()
    assert [again.reset(seed=s) is not None and again.target_x for s in range(6)] == targets
    fixed = OffsetPendulumEnv(target_x=-0.4)
    obs = fixed.reset(seed=0)
    assert obs[4] == np.float32(-0.4)
    _, r, term, _ = fixed.step(np.zeros(1))
    assert not term and r == pytest.approx(offset_reward(float(fixed.env.data.qpos[0]), -0.4, 1.0))
    assert offset_reward(-0.4, -0.4, 1.0) == 2.0 and offset_reward(0.6, -0.4, 1.0) < 1.1
    assert offset_reward(-0.4, -0.4, 0.0) == 0.0  # a fallen pole earns nothing


def test_target_x_outside_the_range_is_refused_with_the_range():
    with pytest.raises(
        ConfigError, match=r"invalid target_x 0.9: expected a cart position x\* in \[-0.6, 0.6\]"
    ):
        check_target_x(0.9)
    with pytest.raises(ConfigError, match=r"invalid target_x -1.0"):
        OffsetRecordConfig(target_x=-1.0, out="x")
    with pytest.raises(ConfigError, match=r"invalid target_x 0.7"):
        EvaluateConfig(checkpoint="runs/x", target_x=0.7)


def test_probe_metric_from_pixels_in_the_evaluation():
    zero = lambda s: np.zeros((len(s), 1))  # noqa: E731
    res = evaluate_policy(zero, BASE_ENV, episodes=2, seed=1_000_000, k=1, target_x=-0.4)
    assert res["target_x"] == -0.4 and len(res["abs_offsets"]) == 2
    assert res["mean_abs_offset"] == pytest.approx(0.4, abs=0.05)
    plain = evaluate_policy(zero, BASE_ENV, episodes=2, seed=1_000_000, k=1)
    assert "mean_abs_offset" not in plain and plain["returns"] == res["returns"]
    with pytest.raises(
        EvaluationError, match=r"offset probe's metric of InvertedPendulum-v5, not of Reacher-v5"
    ):
        evaluate_policy(zero, "Reacher-v5", episodes=1, seed=0, k=1, target_x=0.5)


def test_the_fixed_camera_sees_cart_and_pole_anywhere_in_the_target_range():
    with PixelEnv(BASE_ENV, seed=0) as env:
        env.reset(seed=0)

        def frame_at(x: float) -> np.ndarray:
            # the pole tilted outwards, at the termination angle
            env.data.qpos[:] = [x, 0.2 if x > 0 else -0.2]
            env.data.qvel[:] = 0
            mujoco.mj_forward(env.model, env.data)
            return env.render_frame()[0].astype(int)  # (84, 84)

        centre = frame_at(0.0)
        for x in (-0.6, 0.6):
            moved = np.abs(frame_at(x) - centre) > 20  # the pixels where the cart and pole went or left
            cols = np.flatnonzero(moved.any(axis=0))
            assert cols.size, x
            # nothing changes within 8 px of the left and right borders: cart and pole are inside the view
            assert cols.min() >= 8 and cols.max() <= 84 - 8 - 1, (x, cols.min(), cols.max())


def test_record_cli_makes_an_ordinary_demo_folder_for_any_x_star(tmp_path):
    out = tmp_path / "offset-m04"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "rm_discriminator.experts.offset",
            "record",
            "--target-x",
            "-0.4",
            "--episodes",
            "1",
        ]
        + ["--out", str(out), "--no-progress"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    assert "x* = -0.40" in proc.stdout
    info = read_info(out)
    assert info.env_id == BASE_ENV and info.source["target_x"] == -0.4
    assert info.source["expert"] == OFFSET_EXPERT and info.episodes[0].true_return == 1000.0
    stacks = DemoDataset(out, k=4).sample(8, np.random.default_rng(0))
    assert stacks.shape == (8, 4, 84, 84) and stacks.dtype == np.uint8
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "rm_discriminator.experts.offset",
            "record",
            "--target-x",
            "0.8",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert bad.returncode == 2 and "invalid target_x 0.8" in bad.stderr


def test_offset_demos_are_recorded_on_first_use_then_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("RM_CACHE_DIR", str(tmp_path))
    path = offset_demos(0.3)
    assert path == offset_demos_path(0.3) and path.parent == tmp_path / "demos"
    info = read_info(path)
    assert len(info.episodes) == 8 and info.source["target_x"] == 0.3
    stamp = (path / "metadata.yaml").stat().st_mtime_ns
    assert offset_demos(0.3) == path and (path / "metadata.yaml").stat().st_mtime_ns == stamp
    assert offset_demos_path(-0.3) != path


def test_evaluate_cli_prints_expert_and_zero_numbers():
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "rm_discriminator.experts.offset",
            "evaluate",
            "--target-x",
            "0.5",
            "--episodes",
            "2",
        ]
        + ["--json"],
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    rows = [json.loads(line) for line in proc.stdout.splitlines()]
    assert [r["policy"] for r in rows] == ["expert", "zero"]
    assert rows[0]["mean_abs_offset"] < PROBE_MAX_OFFSET < rows[1]["mean_abs_offset"]
