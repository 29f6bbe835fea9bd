"""The gymnasium face (rm_sim.gym): the registered pixel environments pass gymnasium's checker and equal PixelEnv +
FrameStack bit for bit; RosPixelEnv drives a real simulator node (its own process, the test's ROS domain) and
gives the same observations for the same seed and actions; bad options fail with the valid choices."""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from rm_msgs_py.errors import ConfigError
from rm_sim.framestack import FrameStack
from rm_sim.gym import GYM_IDS, NAMESPACE, ROS_ID, RosPixelEnv, SimulatorTimeoutError, gym_id
from rm_sim.pixel_env import EpisodeOverError, Occlusion, PixelEnv
from rm_sim.specs import ENV_IDS

SAFETY_S = 60.0  # only a guard against a hung simulator on a loaded CI machine; nothing here measures time
NORMALIZE_HINT = (
    "we recommend using a symmetric and normalized space"  # InvertedPendulum's [-3, 3], gymnasium's own
)


def checked(env: gymnasium.Env) -> None:
    """gymnasium's env checker on ``env``; any warning but the action-range recommendation fails the test."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    complaints = [str(w.message) for w in caught if NORMALIZE_HINT not in str(w.message)]
    assert not complaints, complaints


def test_the_registered_ids_are_the_tasks_of_rm_sim_envs():
    ours = sorted(k for k in gymnasium.registry if k.startswith(NAMESPACE + "/"))
    assert ours == sorted([*(gym_id(e) for e in ENV_IDS), ROS_ID])
    assert GYM_IDS["RelationalMimic/Walker2d-pixels-v5"] == "Walker2d-v5"
    assert gymnasium.spec("RelationalMimic/Reacher-pixels-v5").max_episode_steps == 50
    assert gymnasium.spec(ROS_ID).nondeterministic is True
    # gymnasium's "module:id" form registers them in a process that never imported rm_sim.gym
    code = (
        "import gymnasium; e = gymnasium.make('rm_sim.gym:RelationalMimic/Reacher-pixels-v5', k=2); "
        "print(e.observation_space.shape, e.action_space.shape)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "(2, 84, 84) (2,)", out.stdout + out.stderr


@pytest.mark.parametrize("env_id", list(GYM_IDS))
def test_check_env_passes_for_every_registered_id(env_id):
    env = gymnasium.make(env_id)
    assert env.observation_space == gymnasium.spaces.Box(0, 255, (4, 84, 84), np.uint8)
    task = env.unwrapped.task_spec
    assert env.action_space.shape == (task.action_dim,)
    assert np.array_equal(env.action_space.low, task.action_low.astype(np.float32))
    checked(env.unwrapped)
    env.close()


def test_check_env_passes_with_rgb_frames_and_an_occlusion():
    env = gymnasium.make(
        "RelationalMimic/Reacher-pixels-v5", k=2, colors=3, occlusion={"period": 3, "duration": 1, "size": 20}
    )
    assert env.observation_space.shape == (6, 84, 84)
    checked(env.unwrapped)
    env.close()


def run_faces(faces, steps: int, seed: int, action_seed: int = 0, reset_at: int | None = None):
    """Step several faces with the same actions; on an episode end (or at step ``reset_at``) reset them all
    (no seed: each continues its stream). Returns the number of episodes that ended."""
    rng = np.random.default_rng(action_seed)
    space = faces[0].action_space
    firsts = [f.reset(seed=seed)[0] for f in faces]
    for f in firsts[1:]:
        assert np.array_equal(firsts[0], f)
    ended = 0
    for step in range(steps):
        action = rng.uniform(space.low, space.high).astype(np.float32)
        outs = [f.step(action) for f in faces]
        obs, reward, terminated, truncated, _ = outs[0]
        assert obs.shape == space.shape[:0] + faces[0].observation_space.shape and obs.dtype == np.uint8
        for other in outs[1:]:
            assert np.array_equal(obs, other[0]), f"step {step}: observations differ"
            assert (reward, terminated, truncated) == other[1:4], (
                f"step {step}: {outs[0][1:4]} vs {other[1:4]}"
            )
        if terminated or truncated or step == reset_at:
            ended += terminated or truncated
            firsts = [f.reset()[0] for f in faces]
            for f in firsts[1:]:
                assert np.array_equal(firsts[0], f), f"step {step}: the reset observations differ"
    return ended


class StackedPixelEnv:
    """PixelEnv + FrameStack by hand: the reference both gymnasium faces must equal."""

    def __init__(self, env_id: str, k: int, colors: int = 1, occlusion: Occlusion | None = None) -> None:
        self.env = PixelEnv(env_id, colors=colors, occlusion=occlusion)
        self.stack = FrameStack(1, k, self.env.frame_shape)
        spec = self.env.spec
        self.action_space = gymnasium.spaces.Box(
            spec.action_low.astype(np.float32), spec.action_high.astype(np.float32)
        )
        self.observation_space = gymnasium.spaces.Box(0, 255, self.stack.stack_shape, np.uint8)

    def reset(self, seed=None):
        frame, info = self.env.reset(seed=seed)
        return self.stack.reset(0, frame).copy(), info

    def step(self, action):
        frame, reward, terminated, truncated, info = self.env.step(action)
        return self.stack.push(0, frame).copy(), reward, terminated, truncated, info


@pytest.mark.parametrize(
    ("env_id", "k", "colors", "occlusion"),
    [("InvertedPendulum-v5", 4, 1, None), ("Reacher-v5", 3, 3, Occlusion(period=4, duration=2, size=16))],
)
def test_the_gym_face_equals_pixelenv_with_the_frame_stack(env_id, k, colors, occlusion):
    face = gymnasium.make(gym_id(env_id), k=k, colors=colors, occlusion=occlusion, render_mode="rgb_array")
    ref = StackedPixelEnv(env_id, k, colors, occlusion)
    ended = run_faces([face, ref], steps=120, seed=7)
    assert ended >= 2  # InvertedPendulum terminates under random actions, Reacher truncates after 50 steps
    newest = ref.env.render_frame()  # the current state again: the frame render() shows
    image = face.render()
    assert image.shape == (84, 84, 3) and image.dtype == np.uint8
    assert np.array_equal(image[:, :, :colors], np.transpose(newest, (1, 2, 0)))
    face.close()
    ref.env.close()


def test_bad_options_fail_with_the_valid_choices():
    pixels = "RelationalMimic/Hopper-pixels-v5"
    with pytest.raises(ConfigError, match=r"invalid colors 2: expected one of 1, 3"):
        gymnasium.make(pixels, colors=2)
    with pytest.raises(ConfigError, match=r"invalid k 0: expected a value in \[1, 64\]"):
        gymnasium.make(pixels, k=0)
    with pytest.raises(
        ConfigError,
        match=r"unknown option\(s\) frames for RelationalMimic/Hopper-pixels-v5: expected some of k, colors, "
        r"occlusion, size, render_mode, backend",
    ):
        gymnasium.make(pixels, frames=4)
    with pytest.raises(ConfigError, match=r"invalid occlusion period 0: expected an integer >= 1"):
        gymnasium.make(pixels, occlusion={"period": 0, "duration": 1, "size": 8})
    with pytest.raises(
        ConfigError, match=r"invalid occlusion keys \['width'\]: expected some of period, duration"
    ):
        gymnasium.make(pixels, occlusion={"period": 2, "duration": 1, "width": 8})
    with pytest.raises(
        ConfigError, match=r"unknown environment 'Ant-v5': expected one of Hopper-v5, Walker2d-v5"
    ):
        gymnasium.make(ROS_ID, env="Ant-v5")
    with pytest.raises(ConfigError, match=r"invalid env_index -1: expected a value in \[0, inf\]"):
        RosPixelEnv(env_index=-1)


def test_ros_pixel_env_without_a_simulator_times_out_with_the_fix(ros_env):
    env = RosPixelEnv(env="Reacher-v5", timeout_s=1.0)
    with pytest.raises(EpisodeOverError, match="call reset"):
        env.step(np.zeros(2))
    with pytest.raises(
        SimulatorTimeoutError, match=r"no simulator publishes /rm/w0/frame.*python -m rm_sim --env Reacher-v5"
    ):
        env.reset()
    env.close()
    env.close()  # idempotent


@pytest.mark.ros
def test_ros_face_equals_the_gym_face_and_pixelenv_and_fails_clearly_once_the_simulator_is_gone(spawn):
    """Env 1 of a two-env simulator seeded 10 starts from seed 11: the same observations, rewards and episode
    ends as the registered env reset with seed 11 and as PixelEnv + FrameStack, over several episodes (the
    simulator's own resets after terminal frames) and a reset request in mid-episode."""
    env_id = "InvertedPendulum-v5"
    sim = spawn(
        ["-m", "rm_sim", "--env", env_id, "--num-envs", "2", "--seed", "10", "--action-timeout-s", "1"]
    )
    ros = RosPixelEnv(env_index=1, env=env_id, k=4, timeout_s=SAFETY_S)
    try:
        face = gymnasium.make(gym_id(env_id), k=4)
        ref = StackedPixelEnv(env_id, 4)
        ended = run_faces([ros, face, ref], steps=80, seed=11, reset_at=45)
        assert ended >= 2
        # the simulator stops: the next step names what is missing and how to start it
        sim.terminate()
        sim.communicate(timeout=30)
        ros.config.timeout_s = 3.0
    except Exception:
        if sim.poll() is None:
            sim.terminate()
        print(sim.communicate(timeout=30)[0])
        raise
    with pytest.raises(SimulatorTimeoutError) as err:
        ros.step(np.zeros(1))
    text = str(err.value)
    assert (
        "no frame and reward env=1" in text and "within 3.0 s: no simulator publishes /rm/w0/frame" in text
    ), text
    assert "python -m rm_sim --env InvertedPendulum-v5 --worker 0 --num-envs 2" in text, text
    ros.close()


@pytest.mark.ros
def test_check_env_passes_for_ros_pixel_env_against_a_real_simulator(spawn):
    sim = spawn(["-m", "rm_sim", "--env", "Reacher-v5", "--num-envs", "1", "--seed", "3"])
    wrong = RosPixelEnv(env="Hopper-v5", colors=3, env_index=1, timeout_s=SAFETY_S)
    try:
        with pytest.raises(ConfigError) as err:
            wrong.reset()
        assert str(err.value) == (
            "the simulator on /rm/w0 does not match this RosPixelEnv: env='Reacher-v5' (ours: env='Hopper-v5'); "
            "colors=1 (ours: colors=3); num_envs=1 (ours: env_index=1, expected below num_envs). Pass the "
            "simulator's env, colors and size (and an env_index below its num_envs), or restart it with ours "
            "(--publish-state for the reward)"
        )
        wrong.close()
        env = gymnasium.make(ROS_ID, env="Reacher-v5", k=2, timeout_s=SAFETY_S, render_mode="rgb_array")
        assert env.observation_space.shape == (2, 84, 84) and env.action_space.shape == (2,)
        checked(env.unwrapped)
        obs, _ = env.reset()
        assert np.array_equal(env.render()[:, :, 0], obs[-1])
        env.close()
    finally:
        if sim.poll() is None:
            sim.terminate()
        out = sim.communicate(timeout=30)[0]
    assert "actions_rejected=0" in out, out
