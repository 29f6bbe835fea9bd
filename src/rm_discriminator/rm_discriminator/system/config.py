"""Configuration of a whole run (``python run_system.py``) and its composition into one config per node.

The source of truth for every default and help text is the node's own dataclass:

- ``rm_sim.config.SimConfig`` (simulator), ``rm_policy.node.PolicyNodeConfig`` (policy),
  ``rm_discriminator.node.learner_node.LearnerNodeConfig`` (learner/discriminator node);
- :class:`RunConfig` (below) holds only what the user chooses for the run as a whole (environment, variant,
  k, demonstrations, budget, seed, ...) and the orchestrator's own settings (supervision, output folder).

:func:`compose` maps the run's choices onto every node config that has a field of that meaning (e.g. ``env``
-> ``env_id``, ``envs`` -> ``num_envs``), then applies the per-node sections of the YAML file (``sim:``,
``policy:``, ``learner:``; ``algo:`` and ``ppo:`` for the learner's hyperparameters), and builds each dataclass, so that its ``__post_init__`` validates the values
before any process starts. The composed configs are written to the run folder as ROS parameter files
(``params/<node>_w<worker>.yaml``), which the node processes read with ``--ros-args --params-file``.

This module imports nothing heavy at import time: ``python run_system.py --help`` must always work.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import importlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from rm_discriminator.system.multihost import is_loopback
from rm_msgs_py import run_folder
from rm_msgs_py.config import check_choice, check_range, from_dict, to_dict
from rm_msgs_py.errors import ConfigError

VARIANTS = ("baseline", "rm-l-l", "rm-l-nl", "rm-nl-nl")
"""The paper's named configurations (the authoritative list is rm_policy.variants; compose checks both)."""

DEVICES = ("auto", "cpu", "cuda")

NODE_SECTIONS = ("sim", "policy", "learner")
"""The per-node sections a ``--config`` YAML file may contain, besides RunConfig's own keys."""
ALGO_SECTIONS = ("algo", "ppo")
"""Sections for the learner's algorithm: ``algo:`` = rm_discriminator.core.learner.LearnerConfig keys, ``ppo:`` =
rm_discriminator.core.ppo.PPOConfig keys (written to ``params/algo.yaml``, the learner node's ``algo_file``)."""
SECTIONS = NODE_SECTIONS + ALGO_SECTIONS

NODE_CONFIGS = {
    "sim": ("rm_sim.config", "SimConfig"),
    "policy": ("rm_policy.config", "PolicyNodeConfig"),
    "learner": ("rm_discriminator.node.config", "LearnerNodeConfig"),
}
"""Node -> (module, dataclass) of its configuration (the node's source of truth), imported when a run is composed:
they validate against the simulator's and the networks' registries (MuJoCo, OpenCV), which ``--help`` needs not."""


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
    """Budget in environment steps used for training, all workers together (default: 20 iterations of c_max=1024,
    meant to take about 15 minutes on 2 free cores; see README.md (The running system) for the speed measured here)."""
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
    --device, the supervision flags and the sections' torch_threads may change (any flag, while the run has no
    checkpoint yet), everything else comes from the run's run_config.yaml."""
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

    def __post_init__(self) -> None:
        check_choice("variant", self.variant, VARIANTS)
        check_choice("device", self.device, DEVICES)
        check_choice("colors", self.colors, (1, 3))
        check_range("k", self.k, 1, 64)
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
        if not self.env:
            raise ConfigError("invalid env '': expected an environment id such as Hopper-v5")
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


# Run-level meanings -> the field names node configs may use for them (first match wins).
SHARED_ALIASES: dict[str, tuple[str, ...]] = {
    "env": ("env_id", "env"),
    "variant": ("variant",),
    "k": ("k", "stack"),
    "colors": ("colors", "num_colors"),
    "demos": ("demos", "demos_path"),
    "num_demos": ("num_demos",),
    "steps": ("steps", "total_steps"),
    "seed": ("seed",),
    "envs": ("num_envs", "envs"),
    "learners": ("world_size", "learners"),
    "device": ("device",),
    "checkpoint_every": ("checkpoint_every",),
    "attention_hz": ("attention_hz",),
    "worker": ("worker",),
    "run_dir": ("run_dir",),
    "collective_timeout_s": ("collective_timeout_s",),
}


def load_node_class(node: str) -> type:
    """The config dataclass of ``node``."""
    check_choice("node", node, NODE_CONFIGS)
    module, name = NODE_CONFIGS[node]
    return getattr(importlib.import_module(module), name)


def shared_values(run: RunConfig, worker: int, run_dir: Path) -> dict[str, Any]:
    """The run-level values every node may take, for one worker."""
    values = {k: getattr(run, k) for k in SHARED_ALIASES if hasattr(run, k)}
    values["learners"] = run.world_size
    values["seed"] = run.worker_seed(worker)
    values["worker"] = worker
    values["run_dir"] = str(run_dir)
    return values


def node_values(cls: type, shared: Mapping[str, Any], section: Mapping[str, Any] | None) -> dict[str, Any]:
    """Values for dataclass ``cls``: the shared ones it has a field for, then its YAML section on top."""
    names = {f.name for f in dataclasses.fields(cls)}
    values: dict[str, Any] = {}
    for meaning, aliases in SHARED_ALIASES.items():
        if meaning not in shared:
            continue
        for alias in aliases:
            if alias in names:
                values[alias] = shared[meaning]
                break
    values.update(section or {})
    return values


def compose(
    run: RunConfig, run_dir: Path, sections: Mapping[str, Mapping[str, Any]] | None = None
) -> list[dict[str, Any]]:
    """One ``{"sim": cfg, "policy": cfg, "learner": cfg}`` per worker, every config built (= validated).

    The ``algo:`` / ``ppo:`` sections are validated here too (against each learner's config) and are passed to
    the learner as ``algo_file = <run_dir>/params/algo.yaml`` (written by run_system before the nodes start).
    """
    sections = dict(sections or {})
    unknown = sorted(set(sections) - set(SECTIONS))
    if unknown:
        raise ConfigError(
            f"unknown section(s) {', '.join(unknown)} in the configuration: expected {', '.join(SECTIONS)}"
        )
    _check_env_and_variant(run)
    classes = {node: load_node_class(node) for node in NODE_SECTIONS}
    has_algo = any(sections.get(s) for s in ALGO_SECTIONS)
    workers = []
    for w in range(run.first_worker, run.first_worker + run.learners):
        shared = shared_values(run, w, run_dir)
        group = {}
        for node, cls in classes.items():
            values = node_values(cls, shared, sections.get(node))
            if node == "learner" and has_algo:
                values.setdefault("algo_file", str(algo_file_path(run_dir)))
            group[node] = from_dict(cls, values, source=f"the {node} configuration")
        if has_algo:
            # with the node configs (see NODE_CONFIGS): only when a run is composed, never for --help
            from rm_discriminator.node.config import algo_configs_from

            algo_configs_from(group["learner"], sections.get("algo") or {}, sections.get("ppo") or {})
        workers.append(group)
    return workers


def algo_file_path(run_dir: Path) -> Path:
    """Where the learner's algorithm sections are written for the learner node."""
    return run_folder.params_path(run_dir, "algo")


def algo_yaml(sections: Mapping[str, Mapping[str, Any]]) -> str:
    """The learner's ``algo_file``: sections ``learner:`` (from ``algo:``) and ``ppo:``."""

    return yaml.safe_dump(
        {"learner": dict(sections.get("algo") or {}), "ppo": dict(sections.get("ppo") or {})}, sort_keys=False
    )


def _check_env_and_variant(run: RunConfig) -> None:
    """Check env and variant against the simulator's and the networks' own registries."""
    try:
        envs_mod = importlib.import_module("rm_sim.specs")
    except ImportError:
        envs_mod = None
    if envs_mod is not None:
        ids = _registry_names(envs_mod, ("ENV_IDS", "ENVS", "SPECS", "ENV_SPECS"))
        if ids:
            check_choice("env", run.env, ids)
    try:
        variants_mod = importlib.import_module("rm_policy.config")
    except ImportError:
        variants_mod = None
    if variants_mod is not None:
        names = _registry_names(variants_mod, ("VARIANTS", "VARIANT_NAMES", "NAMES"))
        if names:
            check_choice("variant", run.variant, names)


def _registry_names(module: Any, candidates: tuple[str, ...]) -> tuple[str, ...]:
    for name in candidates:
        reg = getattr(module, name, None)
        if isinstance(reg, Mapping):
            return tuple(reg)
        if isinstance(reg, list | tuple | frozenset | set):
            return tuple(reg)
    return ()


def read_config_file(path: str | Path) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """Split a ``--config`` YAML file into RunConfig keys and per-node sections."""

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {p} does not exist: expected a YAML file of key: value pairs")
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {p} is not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(
            f"config file {p}: expected a mapping of key: value pairs, got {type(data).__name__}"
        )
    sections = {}
    for node in SECTIONS:
        sec = data.pop(node, None) or {}
        if not isinstance(sec, dict):
            raise ConfigError(f"config file {p}: section {node!r} must be a mapping of key: value pairs")
        sections[node] = sec
    return data, sections


def ros_params_yaml(config: Any) -> str:
    """A ROS 2 parameter file (``/**: ros__parameters: ...``) holding every field of ``config``."""

    params = {}
    for key, value in to_dict(config).items():
        if value is None or value == []:
            value = ""  # ROS has no null / empty untyped array (rm_msgs_py.config declares them as "")
        params[key] = value
    return yaml.safe_dump({"/**": {"ros__parameters": params}}, sort_keys=False)


def run_config_yaml(run: RunConfig, sections: Mapping[str, Mapping[str, Any]]) -> str:
    """The run's full configuration as one YAML file (RunConfig keys + node sections), for --resume."""

    data: dict[str, Any] = to_dict(run)
    for node, sec in sections.items():
        if sec:
            data[node] = dict(sec)
    return yaml.safe_dump(data, sort_keys=False)
