"""Evaluation from pixels (rm_discriminator.experiments.evaluate): an expert-like pixel policy reaches the expert's return,
occlusion reaches the agent's input, a real learner checkpoint is evaluated by the CLI (JSON, mp4, record)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rm_discriminator.experiments.evaluate import EvaluationError
from rm_discriminator.experiments.evaluation import evaluate_policy, make_occlusion

ENV = "InvertedPendulum-v5"
COLS = np.arange(84.0)


def _cart_pole(img: np.ndarray) -> tuple[float, float]:
    """(cart position, pole angle) read from one 84x84 grayscale frame of InvertedPendulum-v5's fixed camera.

    The pole's upper part (rows 27-37) and the cart (rows 48-50) are bright on black; their intensity-weighted
    column centroids map linearly to qpos (coefficients fitted by least squares against the proprioceptive
    state along the shipped expert's trajectories: mean errors 0.001 m and 0.006 rad).
    """
    img = img.astype(np.float64)
    top = np.clip(img[27:38] - 20, 0, None).sum(0)
    cart = np.clip(img[48:51] - 20, 0, None).sum(0)
    c_top = (top * COLS).sum() / max(top.sum(), 1e-6)
    c_cart = (cart * COLS).sum() / max(cart.sum(), 1e-6)
    return 0.02567 * c_cart - 1.0658, 0.05228 * (c_top - c_cart) - 0.01304


def pixel_expert(stacks: np.ndarray) -> np.ndarray:
    """An expert-like policy from 2 stacked pixels: the shipped expert's linear fit (a = 0.68 x + 12.2 theta
    + 1.0 x' + 1.6 theta' - 0.15) on positions and velocities read from the frames (finite differences, dt 0.04)."""
    actions = []
    for s in stacks:  # (2, 84, 84): [s_{t-1}, s_t]
        x0, th0 = _cart_pole(s[0])
        x1, th1 = _cart_pole(s[1])
        actions.append([0.68 * x1 + 12.2 * th1 + 1.0 * (x1 - x0) / 0.04 + 1.6 * (th1 - th0) / 0.04 - 0.15])
    return np.asarray(actions)


def test_expert_like_pixel_policy_reaches_expert_return():
    res = evaluate_policy(pixel_expert, ENV, episodes=3, seed=1_000_000, k=2)
    assert res["mean_return"] >= 950.0  # the expert's 1000 (time limit); zero actions fall in ~20 steps
    assert res["returns"] == [float(n) for n in res["lengths"]]  # reward 1 per step in InvertedPendulum
    assert res["max_length"] <= 1000 and res["min_return"] <= res["mean_return"] <= res["max_return"]
    assert set(res) >= {"std_return", "mean_length", "std_length", "min_length", "max_length", "seed", "k"}


def test_occlusion_reaches_the_policy_input():
    occ = make_occlusion(period=10, size=40, duration=5)
    res = evaluate_policy(pixel_expert, ENV, episodes=2, seed=1_000_000, k=2, occlusion=occ)
    assert (
        res["mean_return"] < 100.0
    )  # a 40-pixel patch over the pole half of the time defeats the controller
    assert res["occlusion"] == {"period": 10, "duration": 5, "size": 40, "value": 0}
    zero = evaluate_policy(
        lambda s: np.zeros((len(s), 1)), ENV, episodes=1, seed=0, k=2, occlusion=occ, record_episodes=1
    )
    frames = zero["frames"][0]  # (T+1, 1, 84, 84), T ~ 20 steps before the pole falls
    assert frames.shape[0] == zero["lengths"][0] + 1 >= 11
    rows, cols = occ.window(84)
    covered = [bool((f[:, rows, cols] == 0).all()) for f in frames[:11]]
    assert covered == [t % 10 < 5 for t in range(11)]


def test_actor_with_wrong_action_shape_is_refused():
    with pytest.raises(
        EvaluationError, match=r"expected \(1, 1\), one InvertedPendulum-v5 action per stacked"
    ):
        evaluate_policy(lambda s: np.zeros((len(s), 3)), ENV, episodes=1, seed=0, k=1)


def _zero_action_returns(seed: int, episodes: int) -> list[float]:
    from rm_sim.pixel_env import PixelEnv

    out = []
    for i in range(episodes):
        with PixelEnv(ENV, seed=seed + i, render=False) as env:
            env.reset(seed=seed + i)
            done = False
            while not done:
                _, _, term, trunc, _ = env.step(np.zeros(1))
                done = term or trunc
            out.append(env.episode_return)
    return out


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run folder with a real learner checkpoint whose policy's mean action is 0 (its head zeroed)."""
    import torch

    from rm_discriminator.core.checkpoint import save_learner
    from rm_discriminator.core.config import LearnerConfig
    from rm_discriminator.core.learner import Learner

    learner = Learner(
        LearnerConfig(variant="baseline", k=2, device="cpu", c_max=64, total_steps=64), action_dim=1
    )
    with torch.no_grad():
        learner.actor.mean.weight.zero_()
        learner.actor.mean.bias.zero_()
    run = tmp_path_factory.mktemp("runs") / "InvertedPendulum-v5-baseline-k2-s0-test"
    save_learner(
        run / "checkpoints" / "iter_0000001.safetensors", learner, extra={"env_id": ENV, "global_step": 64}
    )
    return run


def test_cli_evaluates_a_checkpoint_with_json_video_and_record(run_dir: Path, tmp_path: Path):
    import cv2

    video = tmp_path / "gait.mp4"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "rm_discriminator.experiments.evaluate",
            str(run_dir),
            "--episodes",
            "3",
            "--seed",
            "500",
            "--json",
            "--device",
            "cpu",
            "--video",
            str(video),
            "--video-episodes",
            "2",
            "--record",
            "auto",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res["returns"] == _zero_action_returns(500, 3)  # same seeds, same physics, mean action 0
    assert res["env"] == ENV and res["k"] == 2 and res["global_step"] == 64 and res["sample"] is False
    cap = cv2.VideoCapture(str(video))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, frame = cap.read()
    cap.release()
    assert ok and frame.shape == (336, 336, 3)
    assert n == sum(res["lengths"][:2]) + 2 + 2  # T+1 frames per episode + one black frame after each
    record = run_dir / "evaluations" / "iter_0000001_clean.json"
    assert json.loads(record.read_text())["mean_return"] == res["mean_return"]


def test_cli_errors_are_clear(run_dir: Path, tmp_path: Path):
    proc = subprocess.run(
        [sys.executable, "-m", "rm_discriminator.experiments.evaluate", str(tmp_path / "missing")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "no such checkpoint" in proc.stderr and "or a run folder" in proc.stderr
    loose = tmp_path / "loose.safetensors"
    loose.write_bytes((run_dir / "checkpoints" / "iter_0000001.safetensors").read_bytes())
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "rm_discriminator.experiments.evaluate",
            str(loose),
            "--episodes",
            "1",
            "--record",
            "auto",
            "--device",
            "cpu",
            "--max-steps",
            "3",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert (
        proc.returncode == 2
        and "is not inside a run folder" in proc.stderr
        and "--record FILE.json" in proc.stderr
    )
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "rm_discriminator.experiments.evaluate",
            str(run_dir),
            "--occlusion-period",
            "4",
            "--occlusion-duration",
            "9",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "invalid occlusion_duration 9" in proc.stderr


@pytest.fixture(scope="module")
def relational_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run folder with a rm-nl-nl learner checkpoint (relational policy, value and reward networks)."""
    from rm_discriminator.core.checkpoint import save_learner
    from rm_discriminator.core.config import LearnerConfig
    from rm_discriminator.core.learner import Learner

    learner = Learner(
        LearnerConfig(variant="rm-nl-nl", k=2, device="cpu", c_max=64, total_steps=64), action_dim=1
    )
    run = tmp_path_factory.mktemp("runs") / "InvertedPendulum-v5-rm-nl-nl-k2-s0-test"
    save_learner(
        run / "checkpoints" / "iter_0000002.safetensors", learner, extra={"env_id": ENV, "global_step": 128}
    )
    return run


def test_attention_video_is_frame_policy_and_reward_side_by_side(relational_run: Path, tmp_path: Path):
    import cv2

    from rm_discriminator.experiments.evaluation import attention_video, load_network, load_policy
    from rm_policy.attention import attention_maps
    from rm_policy.overlay import attention_panels, parse_query

    policy = load_policy(relational_run)
    disc = load_network(relational_run, "reward")
    assert load_network(relational_run, "value") is not None
    assert disc is not None and not disc.training
    frames = evaluate_policy(
        lambda s: np.zeros((len(s), 1)), ENV, episodes=1, seed=3, k=2, max_steps=6, record_episodes=1
    )["frames"]
    (video,) = attention_video(
        frames, 2, 1, {"policy": policy.actor, "reward": disc}, "max", scale=2, batch=4
    )
    assert video.shape == (7, 168, 168 * 5, 3)  # T+1 steps; frame | policy [query | received] | reward [...]
    t = 5
    state = np.concatenate([frames[0][t - 1], frames[0][t]])  # the stacked state the agent saw at step t
    big = cv2.resize(frames[0][t][0], (168, 168), interpolation=cv2.INTER_NEAREST)
    np.testing.assert_array_equal(video[t][:, :168], np.repeat(big[:, :, None], 3, axis=2))
    import torch

    for col, net in ((1, policy.actor), (3, disc)):
        attn, grid = attention_maps(net, torch.from_numpy(state[None]))["block0"]
        expected = attention_panels(state, 1, attn, grid, parse_query("max"), scale=2)
        np.testing.assert_array_equal(video[t][:, 168 * col : 168 * (col + 2)], expected)

    out = tmp_path / "attention.mp4"
    proc = subprocess.run(
        [sys.executable, "-m", "rm_discriminator.experiments.evaluate", str(relational_run), "--episodes", "1", "--device",
         "cpu", "--max-steps", "4", "--video", str(out), "--attention", "--video-scale", "2"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    cap = cv2.VideoCapture(str(out))
    ok, first = cap.read()
    cap.release()
    assert ok and first.shape == (168, 168 * 5, 3)


def test_attention_video_errors_are_clear(run_dir: Path, tmp_path: Path):
    proc = subprocess.run(
        [sys.executable, "-m", "rm_discriminator.experiments.evaluate", str(run_dir), "--attention"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2 and "--attention draws into the evaluation video" in proc.stderr
    proc = subprocess.run(
        [sys.executable, "-m", "rm_discriminator.experiments.evaluate", str(run_dir), "--episodes", "1", "--max-steps", "2",
         "--device", "cpu", "--video", str(tmp_path / "v.mp4"), "--attention"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2 and "has a relational block" in proc.stderr and "rm-* variant" in proc.stderr
