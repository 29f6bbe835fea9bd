"""rm_sim without ROS: gymnasium equivalence, rendering, determinism, the tracking camera, bad input."""

from __future__ import annotations

import cv2
import gymnasium as gym
import mujoco
import numpy as np
import pytest

from rm_msgs_py.errors import ConfigError
from rm_sim.pixel_env import ActionError, EpisodeOverError, Occlusion, PixelEnv
from rm_sim.render import RenderSettings, prepare_model, resolve_backend
from rm_sim.specs import ENV_IDS, CameraSpec, get_spec, load_model


def random_actions(env_id: str, n: int, seed: int) -> np.ndarray:
    spec = get_spec(env_id)
    return np.random.default_rng(seed).uniform(spec.action_low, spec.action_high, size=(n, spec.action_dim))


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_dynamics_equal_gymnasium_bit_for_bit(env_id):
    """Same seed + actions -> the same observation, reward and termination as gymnasium's own environment."""
    ref = gym.make(env_id).unwrapped
    env = PixelEnv(env_id, render=False)
    rendering = PixelEnv(env_id)  # the renderer's model edits (floor grid, ...) must not touch the physics
    assert env.spec.obs_dim == ref.observation_space.shape[0]
    assert env.spec.dt == ref.dt
    assert np.array_equal(env.spec.action_low, ref.action_space.low)
    assert np.array_equal(env.spec.action_high, ref.action_space.high)
    assert env.spec.max_episode_steps == gym.spec(env_id).max_episode_steps
    steps = 0
    for episode, seed in enumerate((7, 8)):
        obs_ref, _ = ref.reset(seed=seed)
        frame, _ = env.reset(seed=seed)
        assert frame is None  # render=False
        rendering.reset(seed=seed)
        assert np.array_equal(env.proprio_obs(), obs_ref)
        for action in random_actions(env_id, 60, seed=episode):
            obs_ref, r_ref, term_ref, _, _ = ref.step(action)
            _, reward, terminated, truncated, _ = env.step(action)
            assert np.array_equal(env.proprio_obs(), obs_ref), (
                f"{env_id} obs differs at step {env.elapsed_steps}"
            )
            assert reward == r_ref and terminated == term_ref
            assert rendering.step(action)[1] == reward and np.array_equal(rendering.proprio_obs(), obs_ref)
            steps += 1
            if terminated or truncated:
                break
    assert steps >= 8


def test_truncation_at_the_time_limit_and_episode_info():
    env = PixelEnv("Reacher-v5", seed=0, render=False)  # no early termination, time limit 50
    env.reset()
    total = 0.0
    for i in range(50):
        _, reward, terminated, truncated, info = env.step(np.zeros(2))
        total += reward
        assert not terminated
        assert truncated == (i == 49)
    assert info["episode"] == {"return": total, "length": 50}
    assert env.episode_return == total
    with pytest.raises(EpisodeOverError, match=r"the episode ended\): call reset\(\) first"):
        env.step(np.zeros(2))


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_frames_deterministic_shape_dtype(env_id):
    actions = random_actions(env_id, 25, seed=1)

    def run(seed):
        env = PixelEnv(env_id, seed=seed)
        frames = [env.reset()[0]]
        for a in actions:
            frame, _, terminated, truncated, _ = env.step(a)
            frames.append(frame)
            if terminated or truncated:
                break
        env.close()
        return frames

    first, second, other = run(3), run(3), run(4)
    for f in first:
        assert f.shape == (1, 84, 84) and f.dtype == np.uint8 and f.flags.c_contiguous
        assert f.std() > 5, "a frame shows more than a flat colour"
    assert len(first) == len(second)
    assert all(np.array_equal(a, b) for a, b in zip(first, second)), "same seed and actions, different frames"
    assert not all(np.array_equal(a, b) for a, b in zip(first, other)), "another seed gave the same frames"


def test_rgb_and_grayscale_frames_agree_and_grayscale_is_bt601():
    gray_env = PixelEnv("Walker2d-v5", seed=5, colors=1, size=64)
    rgb_env = PixelEnv("Walker2d-v5", seed=5, colors=3, size=64)
    g, _ = gray_env.reset()
    c, _ = rgb_env.reset()
    assert g.shape == (1, 64, 64) and c.shape == (3, 64, 64) and c.flags.c_contiguous
    hwc = np.ascontiguousarray(c.transpose(1, 2, 0))
    assert np.array_equal(g[0], cv2.cvtColor(hwc, cv2.COLOR_RGB2GRAY))
    r, gg, b = (hwc[..., i].astype(np.float64) for i in range(3))
    assert np.abs(0.299 * r + 0.587 * gg + 0.114 * b - g[0]).max() <= 1.0
    # the sky is the haze colour, not flipped under the floor: top row brighter-than-floor is not required,
    # but the image must not be upside down: the floor (checkerboard, high variance) is in the lower half
    assert g[0, 42:].std() > g[0, :20].std()


def _body_pixels(frame: np.ndarray) -> int:
    """Hopper's body is brown (0.8, 0.6, 0.4): red well above blue; the floor and the sky are grey."""
    r, _, b = frame.astype(np.int32)
    return int(((r - b) > 50).sum())


def test_tracking_camera_keeps_the_hopper_in_frame_over_a_long_run():
    """Walk the torso 40 m forward over 1000 frames: gymnasium 1.4's free camera loses it after ~3 m, ours not."""
    env = PixelEnv("Hopper-v5", seed=0, colors=3)
    env.reset()
    counts = []
    for t in range(0, 1000, 10):
        env.data.qpos[:] = env._init_qpos
        env.data.qpos[0] = 0.04 * t
        env.data.qvel[:] = 0
        mujoco.mj_forward(env.model, env.data)
        counts.append(_body_pixels(env.render_frame()))
    assert min(counts) >= 30, counts
    # the same check fails with gymnasium 1.4's default FREE camera (the bug this camera fixes)
    env._renderer.camera = CameraSpec(mode="free", distance=3.0, elevation=-20.0, lookat=(0.0, 0.0, 1.15))
    env._renderer.reset_camera()
    env.data.qpos[0] = 5.0
    mujoco.mj_forward(env.model, env.data)
    assert _body_pixels(env.render_frame()) == 0


def test_tracking_during_a_real_episode():
    """Stepping the real dynamics, the body stays visible on every frame until the episode ends."""
    env = PixelEnv("Hopper-v5", seed=2, colors=3)
    frame, _ = env.reset()
    counts = [_body_pixels(frame)]
    for a in random_actions("Hopper-v5", 200, seed=2) * 0.3:
        frame, _, terminated, truncated, _ = env.step(a)
        counts.append(_body_pixels(frame))
        if terminated or truncated:
            break
    assert min(counts) >= 20, counts


def test_reacher_top_down_camera_shows_arm_and_target_in_every_pose():
    env = PixelEnv("Reacher-v5", seed=0, colors=3)
    rng = np.random.default_rng(0)
    for seed in range(6):
        frame, _ = env.reset(seed=seed)
        for _ in range(rng.integers(0, 50)):  # random poses, some at full stretch
            frame, *_ = env.step(rng.uniform(-1, 1, size=2))
        r, g, b = frame.astype(np.int32)
        target = (r > g + 40) & (r > b + 40)  # the red target (0.9, 0.2, 0.2), drawn with radius 2 cm
        arm = (b > r + 40) & (g > r)  # the blue-green links (0.0, 0.4, 0.6)
        assert target.sum() >= 20, (seed, target.sum())  # 9 mm (the XML's) would be 2-4 pixels
        assert arm.sum() >= 40, (seed, arm.sum())
        border = np.ones((84, 84), bool)
        border[2:-2, 2:-2] = False
        assert not (arm | target)[border].any(), "the reachable square must fit inside the frame"


def test_reacher_marker_size_changes_no_physics():
    drawn, bare = PixelEnv("Reacher-v5", seed=3), PixelEnv("Reacher-v5", seed=3, render=False)
    g = mujoco.mj_name2id(drawn.model, mujoco.mjtObj.mjOBJ_GEOM, "target")
    assert drawn.model.geom_size[g, 0] == 0.02 and bare.model.geom_size[g, 0] == 0.009
    drawn.reset(), bare.reset()
    for a in np.random.default_rng(1).uniform(-1, 1, size=(50, 2)):
        _, r1, *_ = drawn.step(a)
        _, r2, *_ = bare.step(a)
        assert r1 == r2
    assert np.array_equal(drawn.data.qpos, bare.data.qpos) and np.array_equal(drawn.data.qvel, bare.data.qvel)


def test_marker_that_collides_is_refused():
    model = load_model("Reacher-v5")
    with pytest.raises(
        ConfigError, match=r"invalid marker geom 'link0': expected the name of a geom with contype"
    ):
        prepare_model(model, 84, RenderSettings(), None, (("link0", 0.05),))


def test_bad_actions_are_refused_without_a_step_and_in_range_clipping():
    env = PixelEnv("Hopper-v5", seed=0, render=False)
    env.reset()
    qpos = env.data.qpos.copy()
    with pytest.raises(ActionError, match=r"has shape \(2,\): expected \(3,\), one value per actuator"):
        env.step(np.zeros(2))
    with pytest.raises(ActionError, match=r"contains NaN/inf .*expected finite values"):
        env.step([0.0, float("nan"), 0.0])
    with pytest.raises(ActionError, match=r"contains NaN/inf"):
        env.step([0.0, float("inf"), 0.0])
    with pytest.raises(ActionError, match=r"is not numeric .*expected 3 floats"):
        env.step(["a", "b", "c"])
    assert env.elapsed_steps == 0 and np.array_equal(env.data.qpos, qpos)
    clipped = PixelEnv("Hopper-v5", seed=0, render=False)
    clipped.reset()
    env.step([5.0, -7.0, 0.5])
    clipped.step([1.0, -1.0, 0.5])
    assert np.array_equal(env.action, [1.0, -1.0, 0.5])
    assert np.array_equal(env.proprio_obs(), clipped.proprio_obs())


def test_step_before_reset_and_config_errors():
    env = PixelEnv("InvertedPendulum-v5", render=False)
    with pytest.raises(EpisodeOverError, match=r"no reset yet\): call reset\(\) first"):
        env.step([0.0])
    with pytest.raises(
        ConfigError, match=r"unknown environment 'Hopper-v3': expected one of Hopper-v5, Walker2d-v5"
    ):
        get_spec("Hopper-v3")
    with pytest.raises(ConfigError, match=r"invalid colors 2: expected one of 1 \(grayscale\), 3 \(RGB\)"):
        PixelEnv("Hopper-v5", colors=2)
    with pytest.raises(ConfigError, match=r"invalid backend 'glfw': expected one of egl, osmesa"):
        resolve_backend("glfw")
    with pytest.raises(ConfigError, match=r"invalid seed -1"):
        PixelEnv("Hopper-v5", seed=-1, render=False)
    with pytest.raises(ConfigError, match=r"render=False"):
        env.render_frame()
    other = (
        "osmesa" if resolve_backend(None) == "egl" else "egl"
    )  # `import mujoco` fixed $MUJOCO_GL's backend
    with pytest.raises(ConfigError, match=rf"invalid backend '{other}': .* start it with MUJOCO_GL={other}"):
        PixelEnv("Hopper-v5", backend=other)


def test_occlusion_comes_and_goes_at_its_period():
    occ = Occlusion(period=4, duration=2, size=10, value=255, top=0, left=0)
    env = PixelEnv("InvertedPendulum-v5", seed=0, occlusion=occ)
    plain = PixelEnv("InvertedPendulum-v5", seed=0)
    frames = [env.reset()[0]]
    ref = [plain.reset()[0]]
    for _ in range(7):
        frames.append(env.step([0.0])[0])
        ref.append(plain.step([0.0])[0])
    for t, (f, r) in enumerate(zip(frames, ref)):
        covered = (f[:, :10, :10] == 255).all()
        assert covered == (t % 4 < 2), t
        assert np.array_equal(f[:, 10:, :], r[:, 10:, :])  # nothing outside the patch changes
    with pytest.raises(
        ConfigError, match=r"invalid occlusion duration 5: expected an integer in \[1, period=4\]"
    ):
        Occlusion(period=4, duration=5, size=3)
    with pytest.raises(ConfigError, match=r"must fit inside the 84x84 frame"):
        PixelEnv("InvertedPendulum-v5", occlusion=Occlusion(period=2, duration=1, size=10, top=80))


def test_environments_share_one_renderer():
    a = PixelEnv("Hopper-v5", seed=0)
    b = PixelEnv("Hopper-v5", seed=1, share_renderer_with=a)
    alone = PixelEnv("Hopper-v5", seed=1)
    fa, fb, fc = a.reset()[0], b.reset()[0], alone.reset()[0]
    assert np.array_equal(fb, fc) and not np.array_equal(fa, fb)
    with pytest.raises(ConfigError, match=r"expected the same env id, colors and size"):
        PixelEnv("Hopper-v5", colors=3, share_renderer_with=a)
