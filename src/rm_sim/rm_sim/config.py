"""``SimConfig``: every setting of the simulator node (ROS parameters, ``--flags``, YAML)."""

from __future__ import annotations

from dataclasses import dataclass

from rm_msgs_py.config import check_choice, check_range
from rm_msgs_py.runtime import EXECUTORS
from rm_sim.pixel_env import Occlusion
from rm_sim.render import BACKENDS, COLORS
from rm_sim.specs import check_env_id

BACKEND_CHOICES = ("auto", *BACKENDS)


@dataclass
class SimConfig:
    """The MuJoCo simulator node: N environments stepped in lockstep on action topics, frames published."""

    env: str = "Hopper-v5"
    """Environment id: Hopper-v5, Walker2d-v5, InvertedPendulum-v5 or Reacher-v5 (gymnasium's -v5 tasks)."""
    num_envs: int = 1
    """Number of environments this node simulates (each identified by its index, env=i in the step tags)."""
    seed: int = 0
    """Seed of environment 0; environment i is seeded with seed + i at its first reset (as gymnasium's vector envs)."""
    colors: int = 1
    """Channels per frame: 1 = grayscale (mono8, ITU-R 601 luma), 3 = RGB (rgb8)."""
    size: int = 84
    """Frame height and width in pixels."""
    worker: int = 0
    """Worker index: topics live under /rm/w{worker}/."""
    action_timeout_s: float = 1.0
    """If no valid action arrives for an environment's current frame within this many wall-clock seconds, the
    frame is published again (counted as frames_republished); 0 disables."""
    frame_subscribers: int = 1
    """Publish the first frames only once /rm/w{worker}/frame has this many subscribers (run_system.py: 2, the
    policy and the learner of the group), so that none of them misses an episode start."""
    backend: str = "auto"
    """Headless GL backend: auto ($MUJOCO_GL, else egl), egl or osmesa."""
    publish_state: bool = True
    """Publish the proprioceptive state (and true reward) on /rm/w{worker}/state after every step."""
    publish_clock: bool = True
    """Publish simulation time on /clock (only worker 0 ever does, so that several workers do not fight)."""
    executor: str = "events"
    """rclpy executor of the node: events (rclpy.experimental's EventsExecutor, the fastest), single or multi."""
    step_thread: bool = False
    """Step, render and publish in a thread of their own instead of inline in the action callback."""
    occlusion_period: int = 0
    """Robustness study: steps between two occlusions of the frames; 0 = no occlusion."""
    occlusion_duration: int = 1
    """Steps each occlusion lasts (1 <= duration <= period)."""
    occlusion_size: int = 24
    """Side of the square occluding patch in pixels (centred in the frame)."""
    occlusion_value: int = 0
    """Pixel value of the occluding patch (0 = black ... 255 = white)."""

    def __post_init__(self) -> None:
        check_env_id(self.env)
        check_range("num_envs", self.num_envs, 1, 256)
        check_range("seed", self.seed, 0)
        check_choice("colors", self.colors, COLORS)
        check_range("size", self.size, 8, 4096)
        check_range("worker", self.worker, 0)
        check_range("action_timeout_s", self.action_timeout_s, 0.0)
        check_range("frame_subscribers", self.frame_subscribers, 1, 64)
        check_choice("backend", self.backend, BACKEND_CHOICES)
        check_choice("executor", self.executor, EXECUTORS)
        check_range("occlusion_period", self.occlusion_period, 0)
        _ = self.occlusion  # validates the occlusion fields

    @property
    def render_backend(self) -> str | None:
        """The ``backend`` argument of PixelEnv (None = $MUJOCO_GL or egl)."""
        return None if self.backend == "auto" else self.backend

    @property
    def occlusion(self) -> Occlusion | None:
        """The occlusion applied to the frames, or None when occlusion_period == 0."""
        if self.occlusion_period == 0:
            return None
        occ = Occlusion(
            period=self.occlusion_period,
            duration=self.occlusion_duration,
            size=self.occlusion_size,
            value=self.occlusion_value,
        )
        occ.window(self.size)
        return occ

    @property
    def clock_enabled(self) -> bool:
        """Whether this node publishes /clock (publish_clock and worker 0)."""
        return self.publish_clock and self.worker == 0

    def env_seed(self, index: int) -> int:
        """Seed of environment ``index``."""
        return self.seed + index
