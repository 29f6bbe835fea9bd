"""The learner node's configuration, without torch or rclpy: ``LearnerNodeConfig``, with its ``algo`` and ``ppo``
sections (ROS parameters ``algo.*`` and ``ppo.*``)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from rm_discriminator.core.config import LearnerConfig, PPOConfig
from rm_msgs_py import run_folder
from rm_msgs_py.config import check_choice, check_range, qualify, section
from rm_msgs_py.errors import ConfigError
from rm_msgs_py.runtime import DEVICES, EXECUTORS
from rm_policy.overlay import parse_query
from rm_sim.specs import check_env_id

ALGO_LINKED = ("variant", "k", "colors", "c_max", "reward_mode", "total_steps", "device", "seed")
"""LearnerConfig fields the learner node fills in from its own parameters (total_steps = steps / world_size)."""


@dataclass
class LearnerNodeConfig:
    """Learner/discriminator node: rollouts from the topics, Algorithm 1, versioned weights and metrics."""

    worker: int = 0
    """Worker index: the node uses the topics under /rm/w{worker}/ and is learner rank {worker}."""
    world_size: int = 1
    """Number of learners averaging gradients (torch.distributed, env:// rendezvous: MASTER_ADDR/MASTER_PORT)."""
    env_id: str = "Hopper-v5"
    """Environment id (action size; the default demonstrations)."""
    variant: str = "rm-nl-nl"
    """Network variant: baseline, rm-l-l, rm-l-nl or rm-nl-nl."""
    k: int = 4
    """Frames per stacked state."""
    colors: int = 1
    """Colour channels per frame: 1 grayscale or 3 RGB."""
    size: int = 84
    """Frame height and width in pixels."""
    num_envs: int = 1
    """Environments of this worker's simulator."""
    demos: str = "default"
    """Demonstration folder, or 'default' for the shipped expert's demos of env_id (generated on first use)."""
    num_demos: int = 8
    """Demonstration episodes used (the first N)."""
    demo_frame_offset: int = 0
    """robustness study (time misalignment): the demos start this many control steps late (> 0 drops each
    episode's first frames, < 0 repeats the first frame); 0 = aligned"""
    demo_rate_mismatch: float = 0.0
    """robustness study (frame-rate mismatch): play the demos this many times faster than the agent's control
    rate (frames floor(j * r)); 0 or 1 = matched"""
    steps: int = 20_480
    """Training budget in environment steps, all learners together; the node exits when it is spent."""
    c_max: int = 1024
    """Transitions per rollout (Algorithm 1's c_max), all environments of this worker together."""
    reward_mode: str = "gail"
    """gail (learned reward, Algorithm 1), env (plain RL: needs true rewards, not sent over ROS) or constant."""
    seed: int = 0
    """Seed of the networks and the learner's random draws."""
    device: str = "auto"
    """Torch device: auto (CUDA when present), cpu or cuda."""
    run_dir: str = ""
    """Run folder for metrics, TensorBoard, checkpoints and status; empty = write nothing (tests, monitoring)."""
    checkpoint_every: int = 5
    """Checkpoint every N iterations (and on shutdown)."""
    regrant_s: float = 5.0
    """Seconds without a new transition (not training, rollout incomplete) before the policy is granted the missing steps
    (three times as long while no action of the current version has arrived: the policy may still be starting)."""
    torch_threads: int = 0
    """CPU threads of the learner (torch.set_num_threads); 0 = torch's default."""
    executor: str = "events"
    """rclpy executor of the node (it spins beside the updates, receiving every frame and action): events
    (rclpy.experimental's EventsExecutor, the fastest), single or multi."""
    values_during_collection: bool = True
    """Evaluate the critic's V(s_t) on completed transitions while the rollout is still being collected (the
    critic does not change then), so that the update starts without that pass; off: the update computes them."""
    critic_during_collection: bool = True
    """Publish the new policy as soon as its PPO steps are done and take the critic's PPO steps, on one torch
    thread, while the next rollout is collected (the same steps in the same order: the rollout needs only the
    policy); off: both before publishing."""
    critic_thread: bool = True
    """Take those critic steps on a thread of their own (a single learner), so that a rollout complete before
    them does not wait: the next discriminator updates start beside them, and the update takes the critic's
    values once they are done (the same numbers); off: the training thread takes them, and the rollout waits."""
    attention_hz: float = 0.0
    """Publish the value and reward networks' attention maps on /rm/w{worker}/attention/<net>/<block> at this rate
    (Hz), on env 0's latest stacked state; 0 = off."""
    attention_query: str = "centre"
    """Query position of the attention maps: centre, max (the most attended position) or x,y (frame pixels)."""
    attention_scale: int = 3
    """Upscaling factor of the attention images (84 px -> 252 px by default)."""
    collective_timeout_s: float = 300.0
    """Seconds a learner waits in a gradient exchange (or for the others at start-up) before it fails."""
    algo: LearnerConfig = section(LearnerConfig, linked=ALGO_LINKED, note="the learner node's own parameters")
    """Algorithm 1's hyperparameters (ROS parameters algo.*); variant, k, colors, c_max, ... come from the node's."""
    ppo: PPOConfig = section(PPOConfig)
    """PPO's hyperparameters (ROS parameters ppo.*)."""

    def __post_init__(self) -> None:

        check_range("worker", self.worker, 0)
        check_range("world_size", self.world_size, 1)
        if self.worker >= self.world_size:
            raise ConfigError(
                f"invalid worker {self.worker}: expected 0 <= worker < world_size={self.world_size}"
            )
        check_env_id(self.env_id)
        check_range("size", self.size, 8, 1024)
        check_range("num_envs", self.num_envs, 1, 256)
        check_range("num_demos", self.num_demos, 1)
        check_range("demo_rate_mismatch", self.demo_rate_mismatch, 0.0)
        check_range("steps", self.steps, 1)
        check_range("c_max", self.c_max, 1)
        check_choice("reward_mode", self.reward_mode, ("gail", "env", "constant"))
        if self.reward_mode == "env":
            raise ConfigError(
                "invalid reward_mode 'env' for the learner node: the true reward is not sent to the learner over "
                "ROS (imitation never sees it); expected gail or constant"
            )
        check_range("seed", self.seed, 0)
        check_choice("device", self.device, DEVICES)
        check_range("checkpoint_every", self.checkpoint_every, 1)
        check_range("regrant_s", self.regrant_s, 0.1)
        check_range("torch_threads", self.torch_threads, 0, 256)
        check_choice("executor", self.executor, EXECUTORS)
        check_range("attention_hz", self.attention_hz, 0.0, 1000.0)
        check_range("attention_scale", self.attention_scale, 1, 16)

        parse_query(self.attention_query, self.size)
        check_range("collective_timeout_s", self.collective_timeout_s, 1.0)
        if self.c_max % self.num_envs:
            raise ConfigError(
                f"invalid c_max {self.c_max}: expected a multiple of num_envs={self.num_envs} (a rollout holds "
                "the same number of steps of every environment)"
            )
        if self.demos != "default" and not Path(self.demos).expanduser().exists():
            raise ConfigError(
                f"invalid demos {self.demos!r}: no such folder; expected a demo folder or 'default'"
            )
        values = {
            "variant": self.variant, "k": self.k, "colors": self.colors, "c_max": self.c_max,
            "reward_mode": self.reward_mode, "total_steps": max(1, self.steps // self.world_size),
            "device": self.device, "seed": self.seed,
        }  # fmt: skip
        try:  # validates variant, k, colors, ... (LearnerConfig's rules) and the algo.* parameters together
            self.algo = dataclasses.replace(self.algo, **values)
        except ConfigError as exc:
            if any(str(exc).startswith(f"invalid {name} ") for name in values):
                raise
            raise qualify(exc, LearnerConfig, "algo.") from None

    @property
    def steps_per_env(self) -> int:
        """Steps of each environment in one rollout, T = c_max / num_envs."""
        return self.c_max // self.num_envs

    @property
    def rollout_steps(self) -> int:
        """Transitions per policy version: the policy node's steps_per_version."""
        return self.c_max

    @property
    def out_dir(self) -> Path | None:
        """This worker's folder inside run_dir (worker 0: run_dir itself), or None."""
        if not self.run_dir:
            return None
        root = Path(self.run_dir)
        return run_folder.worker_dir(root, self.worker)
