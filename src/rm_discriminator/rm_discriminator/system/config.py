"""Configuration of a whole run (``python run_system.py``): one tree, and its composition into one config per node.

:class:`RunConfig` holds what the user chooses for the run as a whole (environment, variant, k, demonstrations,
budget, seed, ...), the orchestrator's own settings (supervision, output folder, hosts), and one section per part:
``sim`` (rm_sim.config.SimConfig), ``policy`` (rm_policy.node.PolicyNodeConfig), ``learner``
(rm_discriminator.node.learner_node.LearnerNodeConfig), ``algo`` (LearnerConfig) and ``ppo`` (PPOConfig). Every option of the
tree is a flag (``--ppo.learning-rate 3e-4``), a YAML key (``ppo: {learning_rate: 3e-4}``) and, in the node that
uses it, a ROS parameter (``ppo.learning_rate``); ``run_system.py --show-config`` prints the tree.

The fields of a section that the run sets for every node alike (the environment, k, the seed of each worker, ...)
are *linked*: they are no options of the section, and :func:`compose` fills them in, per worker, from the run's
own fields, in one explicit function per node. The composed configs are written to the run folder as ROS
parameter files (``params/<node>_w<worker>.yaml``; the learner's holds its ``algo.*`` and ``ppo.*``), which the
node processes read with ``--ros-args --params-file``.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from rm_discriminator.core.config import LearnerConfig, PPOConfig
from rm_discriminator.node.config import ALGO_LINKED, LearnerNodeConfig
from rm_discriminator.system.multihost import is_loopback
from rm_msgs_py.config import check_choice, check_range, section, to_ros_parameters
from rm_msgs_py.errors import ConfigError
from rm_msgs_py.runtime import DEVICES
from rm_policy.config import VARIANTS, PolicyNodeConfig
from rm_sim.config import SimConfig
from rm_sim.framestack import check_k
from rm_sim.specs import ENV_IDS

NODES = ("sim", "policy", "learner")
"""The node sections of the tree, one node process each per worker."""
RUN_NOTE = (
    "the run's own options (run_system.py --help: --env, --variant, --k, --colors, --envs, --seed, ...)"
)


@dataclass
class RunConfig:
    """Train Relational Mimic as a ROS 2 system: simulator, policy and learner nodes in separate processes."""

    env: str = "Hopper-v5"
    """Environment id (Hopper-v5, Walker2d-v5, InvertedPendulum-v5, Reacher-v5)."""
    variant: str = "rm-nl-nl"
    """Named network configuration: baseline, rm-l-l, rm-l-nl or rm-nl-nl (Non-Local policy, value and reward)."""
    k: int = 4
    """Number of stacked frames in a state s^k (the paper uses 4 and 8)."""
    colors: int = 1
    """Colour channels per frame: 1 (grayscale) or 3 (RGB)."""
    demos: str = "default"
    """Demonstration folder (rm_sim.demos format), or 'default' for the shipped expert's demos (made on first use)."""
    num_demos: int = 8
    """Number of demonstration episodes to learn from (the first N of the folder; the paper uses 8)."""
    steps: int = 20_480
    """Budget in environment steps used for training, all workers together (default: 20 iterations of c_max=1024)."""
    seed: int = 0
    """Random seed of the run (worker w uses seed + 1000 * w)."""
    envs: int = 1
    """Environments per simulator process (the policy batches its inference over them)."""
    learners: int = 1
    """Number of simulator+policy+learner groups (on each host); their learners average gradients with
    torch.distributed."""
    device: str = "auto"
    """Torch device of the policy and learner: auto (CUDA when present), cpu or cuda."""
    out: str = ""
    """Run folder (metrics, checkpoints, logs, plots); empty = runs/<env>-<variant>-k<k>-s<seed>-<time>."""
    resume: str = ""
    """Run folder of a stopped run to continue at the same step with the same state; only --steps (a larger budget),
    --device, the supervision flags and the sections' torch_threads and executor may change (any flag, while the
    run has no checkpoint yet), everything else comes from the run's run_config.yaml."""
    checkpoint_every: int = 5
    """Write a checkpoint every N learner iterations (and always at the end and on Ctrl-C)."""
    max_restarts: int = 3
    """Crash-loop limit: a process that dies more than this many times within restart_window_s stops the run."""
    restart_window_s: float = 120.0
    """Window (seconds) in which restarts of the same process are counted for the crash-loop limit."""
    stop_timeout_s: float = 900.0
    """Seconds the learner may take to stop after Ctrl-C (it finishes the update in progress, then writes its final
    checkpoint) before it is killed; a second Ctrl-C stops everything at once (the last checkpoint stays)."""
    progress: bool = True
    """Show a progress bar (steps, steps/s, recent true return, discriminator accuracy)."""
    attention_hz: float = 0.0
    """Publish the policy, value and reward networks' attention maps on /rm/w{w}/attention/<net>/<block> at this
    rate (Hz; 1 is plenty to watch them); 0 = off."""
    nnodes: int = 1
    """Hosts taking part in the run (torchrun's --nnodes); each host runs --learners groups, and all their learners
    average gradients. The same command runs on every host, only --node-rank differs."""
    node_rank: int = 0
    """This host's index, 0 .. nnodes - 1 (torchrun's --node-rank); host 0 serves the rendezvous and writes the
    run's metrics, status and checkpoints, host r > 0 keeps its files in <out>/node<r>/."""
    master_addr: str = ""
    """Address of host 0 that every host reaches (torchrun's --master-addr); required with nnodes > 1."""
    master_port: int = 29500
    """TCP port of the rendezvous on host 0 (torchrun's --master-port); the learners' gradient exchange then uses
    ports the hosts pick at start-up."""
    rendezvous_timeout_s: float = 600.0
    """Seconds the hosts wait for each other at start-up before stopping with the names of the missing ones."""
    host_timeout_s: float = 30.0
    """Seconds without a heartbeat from a host before every other host stops naming it, and the longest a host
    then waits for its learners to stop (multi-host runs)."""
    collective_timeout_s: float = 300.0
    """Longest wait of a learner in the gradient exchange (or for the others at start-up) before it fails (the
    torch.distributed timeout; several learners, on one host or several)."""
    ros_discovery: str = "localhost"
    """ROS discovery range of the run's nodes: localhost, or subnet to watch the run from another machine of the
    subnet (ros2 topic echo with the printed ROS_DOMAIN_ID)."""
    sim: SimConfig = section(SimConfig, linked=("env", "num_envs", "seed", "colors", "worker"), note=RUN_NOTE)
    """The simulator node (rm_sim.config.SimConfig)."""
    policy: PolicyNodeConfig = section(
        PolicyNodeConfig,
        linked=("worker", "env_id", "variant", "k", "colors", "num_envs", "seed", "device", "steps_per_version",
                "attention_hz"),
        note=RUN_NOTE + "; steps_per_version is learner.c_max",
    )  # fmt: skip
    """The policy node (rm_policy.node.PolicyNodeConfig)."""
    learner: LearnerNodeConfig = section(
        LearnerNodeConfig,
        linked=("worker", "world_size", "env_id", "variant", "k", "colors", "num_envs", "demos", "num_demos", "steps",
                "seed", "device", "run_dir", "checkpoint_every", "attention_hz", "collective_timeout_s",
                "reward_mode", "algo", "ppo"),
        note=RUN_NOTE + "; reward_mode is algo.reward_mode; algo and ppo are sections of their own",
    )  # fmt: skip
    """The learner node (rm_discriminator.node.learner_node.LearnerNodeConfig)."""
    algo: LearnerConfig = section(
        LearnerConfig,
        linked=tuple(n for n in ALGO_LINKED if n != "reward_mode"),
        note=RUN_NOTE + " and learner.c_max",
    )
    """Algorithm 1's hyperparameters (LearnerConfig); the learner node's ROS parameters algo.*."""
    ppo: PPOConfig = section(PPOConfig)
    """PPO's hyperparameters (PPOConfig); the learner node's ROS parameters ppo.*."""

    def __post_init__(self) -> None:
        check_choice("env", self.env, ENV_IDS)
        check_choice("variant", self.variant, VARIANTS)
        check_k(self.k)
        check_choice("device", self.device, DEVICES)
        check_choice("colors", self.colors, (1, 3))
        check_range("num_demos", self.num_demos, 1)
        check_range("steps", self.steps, 1)
        check_range("seed", self.seed, 0)
        check_range("envs", self.envs, 1, 256)
        check_range("learners", self.learners, 1, 64)
        check_range("checkpoint_every", self.checkpoint_every, 1)
        check_range("max_restarts", self.max_restarts, 0)
        check_range("restart_window_s", self.restart_window_s, 0.0)
        check_range("stop_timeout_s", self.stop_timeout_s, 1.0)
        check_range("attention_hz", self.attention_hz, 0.0, 1000.0)
        check_range("nnodes", self.nnodes, 1, 1024)
        check_range("node_rank", self.node_rank, 0, self.nnodes - 1)
        check_range("master_port", self.master_port, 1, 65535)
        check_range("rendezvous_timeout_s", self.rendezvous_timeout_s, 1.0)
        check_range("host_timeout_s", self.host_timeout_s, 1.0)
        check_range("collective_timeout_s", self.collective_timeout_s, 1.0)
        check_choice("ros_discovery", self.ros_discovery, ("localhost", "subnet"))
        if self.nnodes > 1:
            if not self.master_addr or is_loopback(self.master_addr):
                raise ConfigError(
                    f"invalid master_addr {self.master_addr!r}: with nnodes={self.nnodes} expected the address of "
                    "host 0 that every host reaches, e.g. --master-addr 10.0.0.1 (not a loopback address)"
                )
        if self.demos != "default" and not Path(self.demos).expanduser().exists():
            raise ConfigError(
                f"invalid demos {self.demos!r}: no such folder; expected a demonstration folder written by "
                "`python -m rm_sim.demos record/import`, or 'default' for the shipped expert's demos"
            )

    @property
    def default_name(self) -> str:
        """Run name used when ``out`` is empty."""
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        return f"{self.env}-{self.variant}-k{self.k}-s{self.seed}-{stamp}"

    @property
    def world_size(self) -> int:
        """Learners of the whole run, all hosts together."""
        return self.nnodes * self.learners

    @property
    def first_worker(self) -> int:
        """Index of this host's first worker (host r runs workers r * learners .. (r + 1) * learners - 1)."""
        return self.node_rank * self.learners

    def worker_seed(self, worker: int) -> int:
        """Seed of worker ``worker``: learners differ only by seed (the paper's gradient-averaging setup)."""
        return self.seed + 1000 * worker


def sim_config(run: RunConfig, worker: int) -> SimConfig:
    """The simulator config of ``worker``: the sim: section with the run's values filled in; its first frames wait
    for both the policy and the learner to subscribe."""
    return dataclasses.replace(
        run.sim, env=run.env, num_envs=run.envs, seed=run.worker_seed(worker), colors=run.colors, worker=worker,
        frame_subscribers=max(run.sim.frame_subscribers, 2),
    )  # fmt: skip


def policy_config(run: RunConfig, worker: int) -> PolicyNodeConfig:
    """The policy config of ``worker``: the policy: section with the run's values; it acts c_max steps per
    learner version."""
    return dataclasses.replace(
        run.policy, worker=worker, env_id=run.env, variant=run.variant, k=run.k, colors=run.colors,
        num_envs=run.envs, seed=run.worker_seed(worker), device=run.device, steps_per_version=run.learner.c_max,
        attention_hz=run.attention_hz,
    )  # fmt: skip


def learner_config(run: RunConfig, worker: int, run_dir: Path | str) -> LearnerNodeConfig:
    """The learner config of ``worker``: the learner: section with the run's values and the algo:/ppo: sections."""
    return dataclasses.replace(
        run.learner, worker=worker, world_size=run.world_size, env_id=run.env, variant=run.variant, k=run.k,
        colors=run.colors, num_envs=run.envs, demos=run.demos, num_demos=run.num_demos, steps=run.steps,
        reward_mode=run.algo.reward_mode,
        seed=run.worker_seed(worker), device=run.device, run_dir=str(run_dir), checkpoint_every=run.checkpoint_every,
        attention_hz=run.attention_hz, collective_timeout_s=run.collective_timeout_s, algo=run.algo, ppo=run.ppo,
    )  # fmt: skip


def compose(run: RunConfig, run_dir: Path) -> list[dict[str, Any]]:
    """One ``{"sim": cfg, "policy": cfg, "learner": cfg}`` per worker of this host, every config built (=
    validated) before any process starts."""
    return [
        {
            "sim": sim_config(run, w),
            "policy": policy_config(run, w),
            "learner": learner_config(run, w, run_dir),
        }
        for w in range(run.first_worker, run.first_worker + run.learners)
    ]


def ros_params_yaml(config: Any) -> str:
    """A ROS 2 parameter file (``/**: ros__parameters: ...``) holding every option of ``config`` (sections nested:
    ROS reads ``algo: {nu: 5}`` as the parameter ``algo.nu``)."""
    return yaml.safe_dump(
        {"/**": {"ros__parameters": to_ros_parameters(config, linked=False)}}, sort_keys=False
    )
