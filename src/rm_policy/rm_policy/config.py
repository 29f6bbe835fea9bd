"""The policy package's configuration, without torch or rclpy: the variants, the plain-RL architectures, the
precisions, the policy node's ``PolicyNodeConfig`` and the deploy node's ``DeployConfig`` (``run_system.py --help`` and validation import only this)."""

from __future__ import annotations

from dataclasses import dataclass

from rm_msgs_py.config import check_choice, check_range
from rm_msgs_py.errors import ConfigError
from rm_msgs_py.runtime import EXECUTORS
from rm_msgs_py.topics import DEPLOY_ACTION
from rm_policy.overlay import parse_query
from rm_sim.framestack import check_k
from rm_sim.specs import check_env_id

PRECISIONS = ("auto", "fp32", "bf16")
"""Arithmetic of the networks' passes: ``fp32``; ``bf16`` autocast (parameters, losses and optimiser steps stay
float32); ``auto`` = bf16 where the device computes it natively, else fp32."""


@dataclass(frozen=True)
class Variant:
    """Which modules of Relational Mimic use relational (self-attention) blocks."""

    name: str
    """The variant's name, as selected on the command line / ROS parameter / config file."""
    reward: bool
    """Relational blocks in the reward network (discriminator)."""
    policy: bool
    """Non-Local (relational) agent stack for the policy; Local otherwise."""
    value: bool
    """Non-Local (relational) agent stack for the value network; Local otherwise."""

    @property
    def policy_arch(self) -> str:
        """Architecture name of the policy's stack (``local`` / ``nonlocal``)."""
        return "nonlocal" if self.policy else "local"

    @property
    def value_arch(self) -> str:
        """Architecture name of the value network's stack (``local`` / ``nonlocal``)."""
        return "nonlocal" if self.value else "local"


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("baseline", reward=False, policy=False, value=False),
        Variant("rm-l-l", reward=True, policy=False, value=False),
        Variant("rm-l-nl", reward=True, policy=False, value=True),
        Variant("rm-nl-nl", reward=True, policy=True, value=True),
    )
}
"""The paper's four named configurations, by name."""

ARCHS: dict[str, str] = {
    "nature": "Nature CNN (Mnih et al. 2015): 3 convs, FC 512",
    "impala": "Large IMPALA CNN (Espeholt et al. 2018): 15 convs, FC 256",
    "local": "Local agent (paper): 13 convs with feature pooling, FC 256",
    "nonlocal": "Non-Local agent (paper): Local agent + a relational block, FC 256",
}
"""Perception stacks for the plain-RL comparison, by name (value: one-line description)."""


def get_variant(name: str) -> Variant:
    """The variant called ``name``; ``ConfigError`` listing the valid names otherwise."""
    if name not in VARIANTS:
        raise ConfigError(
            f"unknown variant {name!r}: expected one of {', '.join(VARIANTS)} "
            f"(paper table: which of reward / policy / value use relational blocks)"
        )
    return VARIANTS[name]


DEVICES = ("auto", "cpu", "cuda")


@dataclass
class PolicyNodeConfig:
    """Policy node: k-frame stacks per environment, batched inference, versioned actions."""

    worker: int = 0
    """Worker index: the node uses the topics under /rm/w{worker}/."""
    env_id: str = "Hopper-v5"
    """Environment id (fixes the action size and the actuator names of the action messages)."""
    variant: str = "rm-nl-nl"
    """Network variant (rm_policy.variants): baseline, rm-l-l, rm-l-nl or rm-nl-nl."""
    k: int = 4
    """Number of stacked frames in a state."""
    colors: int = 1
    """Colour channels per frame: 1 (grayscale, mono8) or 3 (RGB, rgb8)."""
    size: int = 84
    """Frame height and width in pixels."""
    num_envs: int = 1
    """Number of environments of the simulator this policy serves."""
    seed: int = 0
    """Seed of the action-sampling noise."""
    device: str = "auto"
    """Torch device for inference: auto (CUDA when present), cpu or cuda."""
    deterministic: bool = False
    """Evaluation mode: publish the mean action instead of a sample."""
    noise_correlation: float = 0.0
    """Lag-1 autocorrelation of each environment's action noise in [0, 0.999] (rm_policy.noise; a push lasts about
    1 / (1 - value) steps, restarted per episode); 0 = independent noise per step, as in the paper."""
    steps_per_version: int = 0
    """Transitions to produce per policy version over all envs (the learner's c_max), then wait for new weights; 0 = no limit."""
    wait_for_weights: bool = True
    """Act only after the first weights arrived from the learner; False acts at once with fresh weights (version 0)."""
    batch_wait_ms: float = 2.0
    """How long a batch waits for the frames of the other environments once one arrived (milliseconds)."""
    torch_threads: int = 1
    """CPU threads for inference (torch.set_num_threads); 0 leaves torch's default."""
    executor: str = "events"
    """rclpy executor of the node: events (rclpy.experimental's EventsExecutor, the fastest), single or multi."""
    attention_hz: float = 0.0
    """Publish the policy's attention maps on /rm/w{worker}/attention/policy/<block> at this rate (Hz); 0 = off."""
    attention_query: str = "centre"
    """Query position of the attention maps: centre, max (the most attended position) or x,y (frame pixels)."""
    attention_scale: int = 3
    """Upscaling factor of the attention images (84 px -> 252 px by default)."""

    def __post_init__(self) -> None:
        check_range("worker", self.worker, 0)
        check_env_id(self.env_id)
        get_variant(self.variant)
        check_k(self.k)
        check_choice("colors", self.colors, (1, 3))
        check_range("size", self.size, 8, 1024)
        check_range("num_envs", self.num_envs, 1, 256)
        check_range("seed", self.seed, 0)
        check_choice("device", self.device, DEVICES)
        check_range("noise_correlation", self.noise_correlation, 0.0, 0.999)
        check_range("steps_per_version", self.steps_per_version, 0)
        check_range("batch_wait_ms", self.batch_wait_ms, 0.0, 1000.0)
        check_range("torch_threads", self.torch_threads, 0, 256)
        check_choice("executor", self.executor, EXECUTORS)
        check_range("attention_hz", self.attention_hz, 0.0, 1000.0)
        check_range("attention_scale", self.attention_scale, 1, 16)
        parse_query(self.attention_query, self.size)
        if self.steps_per_version % self.num_envs:
            raise ConfigError(
                f"invalid steps_per_version {self.steps_per_version}: expected a multiple of num_envs="
                f"{self.num_envs} (each environment contributes the same number of steps per version)"
            )

    @property
    def in_channels(self) -> int:
        """Channels of a stacked state, C * k."""
        return self.colors * self.k

    @property
    def steps_per_env(self) -> int:
        """Actions per environment per policy version (0 = no limit)."""
        return self.steps_per_version // self.num_envs


TRANSPORTS = ("auto", "raw", "compressed")


@dataclass
class DeployConfig:
    """Deployed policy: any camera topic in, one action per frame out (JointState), not lockstep."""

    mode: str = "deploy"
    """Run mode of python -m rm_policy: deploy (this node); the training node is the default without it."""
    checkpoint: str = ""
    """Learner checkpoint (checkpoints/iter_*.safetensors) or run folder (its latest checkpoint)."""
    image_topic: str = "/camera/image_raw"
    """Camera topic: sensor_msgs/Image, or sensor_msgs/CompressedImage (a topic ending in /compressed)."""
    image_transport: str = "auto"
    """Message type of image_topic: auto (compressed when the topic ends in /compressed), raw or compressed."""
    camera_reliable: bool = False
    """Subscribe with reliable QoS (a reliable camera publisher); False = best effort (matches every camera)."""
    action_topic: str = DEPLOY_ACTION
    """Topic of the actions (sensor_msgs/JointState, effort = action)."""
    env_id: str = ""
    """Environment the policy acts for (actuator names, action space); empty = the checkpoint's."""
    crop: tuple[int, ...] = ()
    """Crop 'x y w h' in camera pixels before resizing to 84x84 (as python -m rm_sim.demos import --crop)."""
    deterministic: bool = True
    """Publish the mean action; False samples from the Gaussian policy."""
    reset_gap_s: float = 0.5
    """A gap longer than this between two frames (seconds) starts a new frame stack."""
    clip: bool = True
    """Clip each action to the environment's action space (the actuators' control range)."""
    max_delta: float = 0.0
    """Largest change of each action component from one action to the next; 0 = unlimited."""
    device: str = "auto"
    """Torch device for inference: auto (CUDA when present), cpu or cuda."""
    torch_threads: int = 1
    """CPU threads for inference (torch.set_num_threads); 0 leaves torch's default."""
    executor: str = "events"
    """rclpy executor of the node: events (rclpy.experimental's EventsExecutor, the fastest), single or multi."""
    seed: int = 0
    """Seed of the action noise (deterministic False)."""

    def __post_init__(self) -> None:
        check_choice("mode", self.mode, ("deploy",))
        if not self.checkpoint:
            raise ConfigError(
                "invalid checkpoint '': expected a learner checkpoint file or a run folder, e.g. "
                "-p checkpoint:=runs/<name>"
            )
        if not self.image_topic.startswith("/"):
            raise ConfigError(f"invalid image_topic {self.image_topic!r}: expected an absolute topic name")
        if not self.action_topic.startswith("/"):
            raise ConfigError(f"invalid action_topic {self.action_topic!r}: expected an absolute topic name")
        check_choice("image_transport", self.image_transport, TRANSPORTS)
        if self.crop and (len(self.crop) != 4 or min(self.crop[:2]) < 0 or min(self.crop[2:]) < 1):
            raise ConfigError(
                f"invalid crop {self.crop!r}: expected 4 integers 'x y w h' with x, y >= 0 and w, h >= 1"
            )
        check_range("reset_gap_s", self.reset_gap_s, 0.0)
        check_range("max_delta", self.max_delta, 0.0)
        check_choice("device", self.device, ("auto", "cpu", "cuda"))
        check_range("torch_threads", self.torch_threads, 0, 256)
        check_choice("executor", self.executor, EXECUTORS)
        check_range("seed", self.seed, 0)

    @property
    def compressed(self) -> bool:
        """Whether image_topic carries sensor_msgs/CompressedImage."""
        if self.image_transport == "auto":
            return self.image_topic.rstrip("/").endswith("/compressed")
        return self.image_transport == "compressed"
