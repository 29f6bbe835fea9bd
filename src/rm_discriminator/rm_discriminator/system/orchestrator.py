"""The orchestrator behind ``python run_system.py``: configuration, processes, supervision, progress.

One *worker* ``w`` is a simulator + policy + learner group on the topics ``/rm/w{w}/...``; ``--learners N``
starts N workers whose learners average gradients through ``torch.distributed`` (env:// rendezvous on
localhost: ``MASTER_ADDR``, ``MASTER_PORT``, ``RANK``, ``WORLD_SIZE``).

Life of a run:

1. The configuration is read (flags > ``--config`` YAML > dataclass defaults) and composed into one config per
   node (rm_discriminator.system.config). Every config is built before any process starts, so a bad value
   exits with status 2 and the valid choices, leaving nothing running. A resume (``--resume DIR``) reads the
   run's ``run_config.yaml`` back; a flag that would change the learned state is refused (until the run's first
   checkpoint, when there is none yet, every flag may change).
2. Everything else that can be checked here is checked before a process or the run folder is made
   (:func:`preflight`): the run folder can be written, the torch device exists, the renderer's GL backend loads,
   the demonstrations fit the environment and the frame format; then a free ROS_DOMAIN_ID is reserved
   (domain_coordinator). Each failure is one line and exit status 2.
3. The run folder gets ``run_config.yaml`` (what ``--resume`` reads back), ``params/*.yaml`` (the ROS parameter
   file of each node) and ``logs/`` (one log per node process); the domain id is printed with the topic names.
4. The nodes start as separate processes. The supervisor polls them: a node that exits with status 2 (its
   configuration, or a data file it was pointed at, is unusable: rm_msgs_py.runtime.EXIT_CONFIG) stops the run at
   once, since a restart would fail the same way; a dead (crashed) simulator or policy is restarted;
   a dead learner is restarted and resumes from its last checkpoint (with several learners, all of them are
   restarted together, since the survivors would wait forever in the gradient all-reduce); a process that dies
   more than ``max_restarts`` times within ``restart_window_s`` stops the run with a crash-loop message that
   names its log.
5. The learner exits by itself (status 0, ``status.json`` ``done: true``) when the step budget is spent, after
   its final checkpoint. Ctrl-C (SIGINT) or SIGTERM stops the learner first (it finishes the update in progress
   and writes a checkpoint), then the policy and the simulator.
6. At the end the orchestrator writes a learning-curve plot and prints how the run ended (:class:`Ending`: the
   budget spent, Ctrl-C, a crash loop, a failed start; exit status 0, 130, 3, 2) and where metrics, checkpoint
   and plots are.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import ctypes
import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from rm_discriminator.system.config import NODES, RunConfig, compose, ros_params_yaml
from rm_discriminator.system.multihost import RESUME_OVERRIDES as MULTIHOST_OVERRIDES
from rm_discriminator.system.multihost import (
    HostGroup,
    HostLost,
    discovery_range,
    host_run_dir,
    learner_env,
    node_folder_note,
    torchrun_values,
)
from rm_msgs_py import run_folder
from rm_msgs_py.config import (
    add_arguments,
    add_config_arguments,
    deep_update,
    dump_yaml,
    from_dict,
    given_values,
    read_yaml,
    to_dict,
)
from rm_msgs_py.errors import ConfigError
from rm_msgs_py.run_folder import CHECKPOINT_GLOB
from rm_msgs_py.runtime import EXIT_CONFIG, check_device, free_domain_id, ros_environment
from rm_msgs_py.topics import Topics

NODE_MODULES = {
    "sim": "rm_sim.node",
    "policy": "rm_policy.node",
    "learner": "rm_discriminator.node.learner_node",
}
"""Role -> module whose ``main()`` runs that node."""
START_ORDER = ("learner", "sim", "policy")
"""The learner first (it publishes the latched initial weights), then the simulator, then the policy."""
STOP_ORDER = (("learner",), ("policy", "sim"))
"""Stages of a stop: the learners first (their final checkpoint while the others still run), then the policies and
simulators together (neither keeps anything)."""

RESUME_OVERRIDES = (
    "steps",
    "device",
    "max_restarts",
    "restart_window_s",
    "stop_timeout_s",
    "progress",
    "attention_hz",
    *MULTIHOST_OVERRIDES,
    "policy.torch_threads",
    "learner.torch_threads",
    "sim.executor",
    "policy.executor",
    "learner.executor",
    "learner.critic_thread",
)
"""Options a resumed run may change: none of them changes the learned state (a checkpoint loads on any device;
attention maps are only drawn for a viewer; a multi-host run may get new addresses; threads and executors only
schedule the same work). Any other option given with ``--resume`` must equal the run's value, until the run's
first checkpoint."""

EXIT_OK, EXIT_CRASH_LOOP, EXIT_INTERRUPTED = 0, 3, 130
"""Exit statuses of run_system.py besides EXIT_CONFIG (2: failed at start; docs/system.md, Exit status)."""
EXIT_HOST_LOST = 4
"""A multi-host run stopped because a host did not join, stopped answering or stopped (the line names it)."""


# ----------------------------------------------------------------------------------------------------------
# configuration
# ----------------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    """The command line: every option of the RunConfig tree as a flag (help = field docstrings; the sections'
    options as --sim.*, --policy.*, --learner.*, --algo.*, --ppo.*), plus --config/--show-config."""
    parser = argparse.ArgumentParser(
        prog="run_system.py",
        description=(RunConfig.__doc__ or "").strip()
        + " Every option is also a key of the --config YAML file (sections nested: ppo: {learning_rate: 3e-4});"
        " --show-config prints the whole tree.",
    )
    add_config_arguments(parser)
    add_arguments(parser, RunConfig)
    return parser


@dataclass
class Plan:
    """Everything decided before a process starts."""

    run: RunConfig
    run_dir: Path
    workers: list[dict[str, Any]]
    """Per worker: role -> composed node config (a dataclass instance)."""
    changes: list[tuple[str, Any, Any]] = field(default_factory=list)
    """A resume's changed values: (option, value in the run, new value); run_config.yaml is rewritten with them."""
    restart: bool = False
    """A resume of a run without a checkpoint: it starts from nothing again, in the same folder."""

    @property
    def resuming(self) -> bool:
        return bool(self.run.resume)


def make_plan(argv: list[str] | None = None) -> tuple[Plan, argparse.Namespace]:
    """Parse, compose and validate; raises ConfigError (the caller prints it and exits 2)."""
    parser = build_parser()
    ns = parser.parse_args(argv)
    apply_torchrun_env(ns)
    changes: list[tuple[str, Any, Any]] = []
    restart = False
    if ns.resume:
        run_dir = host_run_dir(Path(ns.resume).expanduser(), int(ns.node_rank or 0))
        values, changes, restart = resume_values(run_dir, ns)
        run = from_dict(RunConfig, values, source=str(run_dir / run_folder.RUN_CONFIG))
    else:
        file_values = read_yaml(ns.config) if ns.config is not None else {}
        run = from_dict(
            RunConfig,
            deep_update(file_values, given_values(RunConfig, ns)),
            source=str(ns.config or "the flags"),
        )
        run_dir = host_run_dir(
            Path(run.out).expanduser() if run.out else Path("runs") / run.default_name, run.node_rank
        )
        if (run_dir / run_folder.RUN_CONFIG).exists():
            again = (
                f"continue that run with --resume {run_dir}"
                if has_learned_state(run_dir)
                else f"it has no checkpoint yet, so start it again there, with any flag changed: python "
                f"run_system.py --resume {run_dir} --FLAG VALUE"
            )
            raise ConfigError(
                f"invalid out {str(run_dir)!r}: this folder already holds a run; expected a new folder, or {again}"
            )
    workers = compose(run, run_dir.resolve())
    plan = Plan(run=run, run_dir=run_dir.resolve(), workers=workers)
    plan.changes, plan.restart = changes, restart
    return plan, ns


def has_learned_state(run_dir: Path) -> bool:
    """True when the run folder holds a learner checkpoint (of any worker)."""

    folders = [
        run_dir / run_folder.CHECKPOINTS,
        *sorted(run_dir.glob(f"workers/w*/{run_folder.CHECKPOINTS}")),
    ]
    return any(any(f.glob(CHECKPOINT_GLOB)) for f in folders if f.is_dir())


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _flat(tree: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"ppo": {"gamma": 0.9}}`` -> ``{"ppo.gamma": 0.9}``."""
    out: dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


def resume_values(
    run_dir: Path, ns: argparse.Namespace
) -> tuple[dict[str, Any], list[tuple[str, Any, Any]], bool]:
    """The configuration of ``--resume run_dir``: the run's run_config.yaml, with what the command line (flags
    and ``--config``) may change. Returns (the tree as a nested mapping, changes, restart).

    With a checkpoint, only :data:`RESUME_OVERRIDES` may change: another option given with a different value
    raises ConfigError naming it and the run's value. Without one (the run failed before its first checkpoint:
    nothing is learned) everything may change (``restart`` is True). A run_config.yaml of an earlier version
    (top-level keys and only the sections it set) reads the same way: what it leaves out has its default.
    """
    saved = run_dir / run_folder.RUN_CONFIG
    if not saved.is_file():
        raise ConfigError(
            f"invalid resume {str(run_dir)!r}: {saved} does not exist; expected the folder of a run started by "
            "run_system.py (it holds run_config.yaml, checkpoints/ and metrics.jsonl)"
        )
    keys = read_yaml(saved)
    old = to_dict(from_dict(RunConfig, keys, source=str(saved)), linked=False)
    from_flags = given_values(RunConfig, ns)
    from_file = read_yaml(ns.config) if ns.config is not None else {}
    typed = to_dict(from_dict(RunConfig, deep_update(deep_update(keys, from_file), from_flags)), linked=False)
    flagged, filed = set(_flat(from_flags)), set(_flat(from_file))
    given = {name: value for name, value in _flat(typed).items() if name in flagged | filed}
    given.pop("resume", None)
    out = given.pop("out", None)
    if out and Path(out).expanduser().resolve() != run_dir.resolve():
        raise ConfigError(
            f"invalid out {out!r} with --resume: a resumed run stays in its folder {run_dir}; leave out --out, or "
            "start a new run with --out (without --resume)"
        )
    restart = not has_learned_state(run_dir)
    changes: list[tuple[str, Any, Any]] = []
    allowed = ", ".join(_flag(n) for n in RESUME_OVERRIDES)
    old_flat = _flat(old)
    for name, value in given.items():
        before = old_flat.get(name)
        if value == before:
            continue
        if not restart and name not in RESUME_OVERRIDES:
            where = _flag(name) if name in flagged else f"{name} {value!r} in {ns.config}"
            what = f"{_flag(name)} {value!r}" if name in flagged else where
            raise ConfigError(
                f"invalid {what} with --resume: the run {run_dir} has {name}={before!r}, and it cannot change once "
                f"the run has a checkpoint (only {allowed} may); start a new run with {_flag(name)} {value} --out "
                "NEW_FOLDER instead"
            )
        changes.append((name, before, value))
    tree = deep_update(keys, deep_update(from_file, from_flags))
    tree["resume"] = str(run_dir)
    tree["out"] = str(run_dir)
    return tree, changes, restart


def apply_torchrun_env(ns: argparse.Namespace) -> None:
    """Under torchrun, its variables stand in for --nnodes/--node-rank/--master-addr/--master-port not given."""

    for key, value in torchrun_values(os.environ).items():
        if getattr(ns, key, None) is None:
            setattr(ns, key, value)


def resolve_demos(plan: Plan) -> None:
    """Make the default demonstrations now (with a progress bar), not inside the learner, and check the folder.

    ``demos: default`` becomes the cached folder of the shipped expert's demos (recorded on first use by
    rm_discriminator.experts.record.default_demos); every learner config then names that folder. A folder that is not a valid demo,
    or whose environment, colours or frame size do not fit the learners, fails here, before any process starts.
    """

    from rm_discriminator.experts.record import default_demos
    from rm_sim.demos import read_info

    run = plan.run
    if run.demos == "default":
        print(
            f"run_system: default demonstrations of {run.env} (recorded from the shipped expert on first use)"
        )
        path = default_demos(run.env, run.colors, progress=run.progress)
    else:
        path = Path(run.demos).expanduser().resolve()
    info = read_info(path)
    if len(info.episodes) < run.num_demos:
        raise ConfigError(
            f"invalid num_demos {run.num_demos}: {path} holds {len(info.episodes)} episode(s); expected at most that"
        )
    learner = plan.workers[0]["learner"]
    record = f"record demos of it with `python -m rm_sim.demos record --env {run.env} --out DIR`, or use --demos default"
    if info.env_id != learner.env_id:
        raise ConfigError(
            f"invalid demos {str(path)!r}: they show {info.env_id} but the run trains on --env {learner.env_id}; "
            f"expected demonstrations of {learner.env_id}: {record}"
        )
    if info.colors == 1 and learner.colors == 3:
        raise ConfigError(
            f"invalid demos {str(path)!r}: their frames are grayscale (colors=1) but the run uses --colors 3; "
            "expected RGB demonstrations (they can also train a grayscale run): record or import them with "
            "--colors 3, or train with --colors 1"
        )
    if info.size != learner.size:
        raise ConfigError(
            f"invalid demos {str(path)!r}: their frames are {info.size}x{info.size} pixels but the learner uses "
            f"size={learner.size}; expected {learner.size}x{learner.size} frames: {record}"
        )
    for group in plan.workers:
        group["learner"] = dataclasses.replace(group["learner"], demos=str(path))


def check_out(run_dir: Path) -> None:
    """The run folder can be made and written (checked without making anything)."""
    target = run_dir
    while not target.exists() and target != target.parent:
        target = target.parent
    if not target.is_dir():
        raise ConfigError(
            f"invalid out {str(run_dir)!r}: {target} is a file, not a folder; expected a folder to write the run "
            "into: choose another --out"
        )
    try:  # os.access says yes to root on a read-only file system: make (and remove) a folder to know
        if not os.access(target, os.W_OK | os.X_OK):
            raise PermissionError("permission denied")
        os.rmdir(tempfile.mkdtemp(prefix=".rm_write_check_", dir=target))
    except OSError as exc:
        what = "the run folder" if target == run_dir else f"its nearest existing parent {target}"
        reason = exc.strerror or str(exc)
        raise ConfigError(
            f"invalid out {str(run_dir)!r}: {what} is not writable here ({reason}); expected a folder you can write "
            "to: choose another --out, or change the folder's permissions"
        ) from None


def check_devices(plan: Plan) -> None:
    """Every torch device the nodes will use exists here (``cuda`` without a GPU fails now, not in each node)."""

    for group in plan.workers:
        for role in ("policy", "learner"):
            device = getattr(group[role], "device", "auto")
            try:
                check_device(device)
            except ConfigError as exc:
                hint = ""
                if plan.resuming:
                    hint = (
                        f" (the run was started with device {device!r}: a checkpoint loads on any device; resume "
                        f"here with: python run_system.py --resume {plan.run_dir} --device cpu)"
                    )
                raise ConfigError(f"{exc}{hint}") from None


def check_renderers(plan: Plan) -> None:
    """The GL backend of every simulator loads (rm_sim.render.check_backend, in a process of its own as each
    simulator has: a process has one GL backend, fixed at its first GL import)."""
    backends = {group["sim"].render_backend for group in plan.workers}
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "egl")  # what the node processes get (rm_msgs_py.runtime.ros_environment)
    for backend in sorted(backends, key=str):
        res = subprocess.run(
            [sys.executable, "-m", "rm_sim.render", *([backend] if backend else [])],
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        if res.returncode != 0:
            lines = [ln for ln in res.stderr.splitlines() if ln.startswith("configuration error: ")]
            reason = lines[-1].removeprefix("configuration error: ") if lines else res.stderr.strip()[-500:]
            raise ConfigError(f"the simulator cannot render here: {reason}")


def preflight(plan: Plan) -> None:
    """Every check that needs no node process, before anything is made (ConfigError / DemoError, one line)."""
    check_out(plan.run_dir)
    check_devices(plan)
    check_renderers(plan)
    resolve_demos(plan)


def write_run_files(plan: Plan) -> dict[tuple[str, int], Path]:
    """run_config.yaml, params/<role>_w<w>.yaml, logs/; returns the parameter file of each (role, worker)."""
    plan.run_dir.mkdir(parents=True, exist_ok=True)
    (plan.run_dir / run_folder.LOGS).mkdir(exist_ok=True)
    (plan.run_dir / run_folder.PARAMS).mkdir(exist_ok=True)
    if not plan.resuming or plan.changes:
        saved = dataclasses.replace(plan.run, out=str(plan.run_dir), resume="")
        run_folder.atomic_write(plan.run_dir / run_folder.RUN_CONFIG, dump_yaml(saved))
    params = {}
    for w, group in enumerate(plan.workers, plan.run.first_worker):
        for role in NODES:
            path = run_folder.params_path(plan.run_dir, f"{role}_w{w}")
            run_folder.atomic_write(path, ros_params_yaml(group[role]))
            params[(role, w)] = path
    return params


def show_config(plan: Plan) -> str:
    """The composed configuration tree as YAML: what ``--config`` reads back into the same run."""
    return dump_yaml(plan.run)


# ----------------------------------------------------------------------------------------------------------
# processes
# ----------------------------------------------------------------------------------------------------------
_PR_SET_PDEATHSIG = 1
try:
    _prctl = ctypes.CDLL("libc.so.6", use_errno=True).prctl
except OSError:  # not glibc/Linux: children are still stopped by the supervisor on a normal exit
    _prctl = None


def _child_setup() -> None:
    """In the child before exec: die with the orchestrator (SIGTERM) even if it is killed with -9."""
    if _prctl is not None:
        _prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


@dataclass
class NodeProcess:
    """One supervised node process."""

    role: str
    worker: int
    cmd: list[str]
    env: dict[str, str]
    log_path: Path
    popen: subprocess.Popen | None = None
    deaths: collections.deque = field(default_factory=collections.deque)
    starts: int = 0

    @property
    def label(self) -> str:
        return f"{self.role}[w{self.worker}]"

    def start(self) -> None:
        self.starts += 1
        with open(self.log_path, "ab") as log:
            log.write(
                f"\n===== run_system: start #{self.starts} of {self.label} at {time.ctime()} =====\n".encode()
            )
            log.flush()
            self.popen = subprocess.Popen(
                self.cmd,
                env=self.env,
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,  # Ctrl-C reaches the orchestrator only; it stops the nodes in order
                preexec_fn=_child_setup,
            )

    def poll(self) -> int | None:
        return None if self.popen is None else self.popen.poll()

    @property
    def alive(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive:
            try:
                self.popen.send_signal(sig)
            except ProcessLookupError:
                pass

    def stop(self, timeout_s: float) -> int | None:
        """SIGINT, wait up to ``timeout_s``, then SIGKILL. Returns the exit code."""
        if self.popen is None:
            return None
        self.signal(signal.SIGINT)
        try:
            return self.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            return self.popen.wait(timeout=10)

    def last_line(self) -> str:
        """The last non-empty line of this node's log (a node that exits with a configuration error prints it
        last)."""
        lines = [ln for ln in self.log_tail(10).splitlines() if ln.strip()]
        return lines[-1].strip() if lines else "(its log is empty)"

    def log_tail(self, lines: int = 25) -> str:
        try:
            text = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])


def local_workers(plan: Plan) -> range:
    """The indices of this host's workers."""
    return range(plan.run.first_worker, plan.run.first_worker + len(plan.workers))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def make_processes(
    plan: Plan, params: dict[tuple[str, int], Path], base_env: dict[str, str], ifname: str | None = None
) -> list[NodeProcess]:
    """One NodeProcess per (worker, role), with its command line, environment and log file."""

    procs = []
    port = _free_port()
    for w in local_workers(plan):
        for role in START_ORDER:
            env = dict(base_env)
            if role == "learner":
                env.update(learner_env(plan.run, w, port, ifname))
            cmd = [
                sys.executable,
                "-c",
                f"from {NODE_MODULES[role]} import main; from rm_msgs_py.runtime import exit_process; "
                "exit_process(main())",
                "--ros-args",
                "--params-file",
                str(params[(role, w)]),
            ]
            procs.append(NodeProcess(role, w, cmd, env, run_folder.log_path(plan.run_dir, f"{role}_w{w}")))
    return procs


class CrashLoop(RuntimeError):
    """A node died too often: the text says which, how often, and where its log is."""


class NodeConfigFailure(RuntimeError):
    """A node exited with :data:`rm_msgs_py.runtime.EXIT_CONFIG`: a restart would fail the same way."""

    def __init__(self, proc: NodeProcess) -> None:
        self.label, self.line, self.log_path = proc.label, proc.last_line(), proc.log_path
        super().__init__(f"{self.label}: {self.line}")


class Supervisor:
    """Starts the node processes, restarts dead ones, detects crash loops and stops everything in order."""

    def __init__(self, plan: Plan, procs: list[NodeProcess]) -> None:
        self.plan = plan
        self.procs = procs
        self.restarts = collections.Counter()

    def start_all(self) -> None:
        for role in START_ORDER:
            for p in self.procs:
                if p.role == role:
                    p.start()
        self.write_pids()

    def write_pids(self) -> None:
        """``pids.json``: the process id of every node (``kill -9`` one to see the supervision at work)."""
        pids = {p.label: p.popen.pid for p in self.procs if p.popen is not None}
        run_folder.atomic_write(self.plan.run_dir / run_folder.PIDS, json.dumps(pids, indent=1))

    def learner_finished(self, p: NodeProcess) -> bool:
        """Whether learner ``p`` exited with status 0 after spending the budget: its own worker's status.json says
        done (the learners of one run finish the same iteration, but one may exit before another has written its
        status)."""
        return p.poll() == 0 and _status_done(worker_status_path(self.plan, p.worker))

    def check(self) -> bool:
        """One supervision pass. True when the run has finished (every learner here spent the budget and exited)."""
        now = time.monotonic()
        learners = [p for p in self.procs if p.role == "learner"]
        if all(self.learner_finished(p) for p in learners):
            return True
        dead = [p for p in self.procs if p.popen is not None and p.poll() is not None]
        for p in dead:
            if p.poll() == EXIT_CONFIG:  # its configuration or data: restarting cannot help
                raise NodeConfigFailure(p)
        for p in dead:
            if p.role == "learner" and self.learner_finished(p):
                continue  # finished its budget; waiting for the other learners
            self._record_death(p, now)
        restart_learners = any(p.role == "learner" for p in dead if not self.learner_finished(p))
        for p in dead:
            if p.role != "learner":
                print(f"\nrun_system: {p.label} exited with code {p.poll()}; restarting it", flush=True)
                self.restarts[p.role] += 1
                p.start()
        if restart_learners:
            if (
                len(learners) > 1
            ):  # the survivors block in all-reduce: restart the whole group from checkpoint
                for p in learners:
                    if p.alive:
                        p.stop(self.plan.run.stop_timeout_s)
            for p in learners:
                if p.popen is not None and p.poll() is not None:
                    print(
                        f"\nrun_system: {p.label} exited with code {p.poll()}; restarting it from its last checkpoint",
                        flush=True,
                    )
                    self.restarts["learner"] += 1
                    p.start()
        if dead:
            self.write_pids()
        return False

    def _record_death(self, p: NodeProcess, now: float) -> None:
        window = self.plan.run.restart_window_s
        p.deaths.append(now)
        while p.deaths and now - p.deaths[0] > window:
            p.deaths.popleft()
        if len(p.deaths) > self.plan.run.max_restarts:
            raise CrashLoop(
                f"crash loop: {p.label} died {len(p.deaths)} times within {window:g} s (last exit code "
                f"{p.poll()}), more than max_restarts={self.plan.run.max_restarts}; the run is stopped. "
                f"Its log is {p.log_path}; last lines:\n{p.log_tail()}"
            )

    def stop_all(self, force: threading.Event | None = None) -> None:
        """SIGINT to the learners, then to the policies and simulators, each stage waited for; ``force`` (a second
        Ctrl-C) kills whatever is still running at once."""
        for roles in STOP_ORDER:
            group = [p for p in self.procs if p.role in roles and p.alive]
            for p in group:
                p.signal(signal.SIGINT)
            timeout = self.plan.run.stop_timeout_s if "learner" in roles else 15.0
            deadline = time.monotonic() + timeout
            while any(p.alive for p in group) and time.monotonic() < deadline:
                if force is not None and force.is_set():
                    break
                time.sleep(0.1)
            for p in group:
                if p.alive:
                    p.popen.kill()
                    p.popen.wait(timeout=10)
        if force is not None and force.is_set():
            for p in self.procs:
                if p.alive:
                    p.popen.kill()
                    p.popen.wait(timeout=10)


# ----------------------------------------------------------------------------------------------------------
# progress: a small rclpy node that listens to worker 0's metrics
# ----------------------------------------------------------------------------------------------------------
class Monitor:
    """Subscribes to ``/rm/w{worker}/metrics`` (this host's first worker) and keeps the latest values (for the
    progress bar)."""

    def __init__(self, worker: int = 0) -> None:
        # ROS (rclpy, message packages): imported only when a run starts, never for --help
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor

        from rm_msgs_py import qos
        from rm_msgs_py.convert import diagnostic_to_stats

        self._to_stats = diagnostic_to_stats
        self.latest: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._context = rclpy.Context()
        rclpy.init(context=self._context, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        self._node = rclpy.create_node("rm_run_system", context=self._context)
        self._node.create_subscription(DiagnosticArray, Topics(worker).metrics, self._on_metrics, qos.MONITOR)
        self._executor = SingleThreadedExecutor(context=self._context)
        self._executor.add_node(self._node)
        self._thread = threading.Thread(target=self._spin, name="monitor", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            self._executor.spin()
        except Exception:  # noqa: BLE001 - shutdown races end the monitor quietly
            pass

    def _on_metrics(self, msg) -> None:
        try:
            _name, values = self._to_stats(msg)
        except ValueError:
            return
        with self._lock:
            self.latest.update(values)

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            return dict(self.latest)

    def close(self) -> None:
        """Stop spinning, wait for the spin thread, then destroy the node and the context: a node destroyed under
        a spinning executor, or a process that exits while the thread is still in rclpy, aborts in C++
        ("terminate called without an active exception") instead of exiting with run_system's status."""
        try:
            self._executor.shutdown(timeout_sec=1.0)
            self._thread.join(timeout=5.0)
            self._node.destroy_node()
            self._context.try_shutdown()
        except Exception:  # noqa: BLE001 - the run has ended; a failing teardown must not change its status
            pass


class Progress:
    """tqdm bar over environment steps; postfix: steps/s, recent true return, discriminator accuracy."""

    def __init__(self, total: int, enabled: bool, initial: int = 0) -> None:
        self.enabled = enabled
        self.bar = None
        self._last_refresh = 0.0
        if enabled:
            self.bar = tqdm(
                total=total, initial=initial, unit="step", dynamic_ncols=True, smoothing=0.1, mininterval=1.0
            )

    def update(self, values: dict[str, Any]) -> None:
        if self.bar is None or "charts/global_step" not in values:
            return
        step = int(values["charts/global_step"])
        if step > self.bar.n:
            self.bar.update(step - self.bar.n)
        post = {}
        for key, short, fmt in (
            ("charts/steps_per_s", "sps", "{:.0f}"),
            ("charts/episode_return", "return", "{:.1f}"),
            ("disc/accuracy", "disc_acc", "{:.2f}"),
        ):
            if key in values:
                post[short] = fmt.format(float(values[key]))
        if post:
            self.bar.set_postfix(post, refresh=False)
        now = time.monotonic()
        if now - self._last_refresh >= 1.0:  # at most once a second (logs stay readable when not a terminal)
            self._last_refresh = now
            self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# ----------------------------------------------------------------------------------------------------------
# plots and the closing summary
# ----------------------------------------------------------------------------------------------------------
def plot_run(run_dir: Path) -> Path | None:
    """``plots/learning_curve.png``: true return and discriminator accuracy against environment steps."""
    rows = run_folder.read_jsonl(run_dir / run_folder.METRICS_JSONL)
    if not rows:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = run_dir / run_folder.PLOTS
    out.mkdir(exist_ok=True)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    for ax, key, label in (
        (axes[0], "charts/episode_return", "true return (monitoring only)"),
        (axes[1], "disc/accuracy", "discriminator accuracy"),
    ):
        pts = [(r["charts/global_step"], r[key]) for r in rows if key in r and "charts/global_step" in r]
        if pts:
            xs, ys = zip(*pts)
            ax.plot(xs, ys)
        ax.set_xlabel("environment steps")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path = out / run_folder.LEARNING_CURVE
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


@dataclass
class Ending:
    """How a run ended: what the closing summary says, and the exit status."""

    kind: str
    """'finished' (the budget is spent), 'interrupted' (Ctrl-C / SIGTERM), 'crash_loop', 'failed_at_start'
    (a node stopped with a configuration error) or 'host_lost' (another host of a multi-host run is missing)."""
    code: int
    """Exit status: 0, 130, 3, 2, 4 (docs/system.md, Exit status)."""
    node: str = ""
    """The node that failed ('failed_at_start')."""
    last_line: str = ""
    """Printed after the summary, as the very last line (the failed node's error line)."""


def summary(plan: Plan, plot: Path | None, ending: Ending) -> str:
    """The closing lines: how the run ended, where its files are, and how to go on."""
    d = plan.run_dir
    ckpt = d / run_folder.CHECKPOINTS
    step, budget = run_folder.status_step(d / run_folder.STATUS), plan.run.steps
    headline = {
        "finished": f"run_system: done: the budget of {budget} steps is spent.",
        "interrupted": f"run_system: stopped by Ctrl-C (or SIGTERM) at step {step} of {budget}.",
        "crash_loop": f"run_system: stopped by a crash loop at step {step} of {budget} (see the message above).",
        "failed_at_start": f"run_system: failed at start: {ending.node} refused its configuration (its error is "
        "the last line below); nothing was restarted.",
        "host_lost": f"run_system: stopped at step {step} of {budget}: a host of the run is missing (the line "
        "above names it).",
    }[ending.kind]
    if ending.kind == "finished":
        go_on = f"  continue   : python run_system.py --resume {d} --steps N   (N > {budget})"
    elif has_learned_state(d):
        go_on = f"  continue   : python run_system.py --resume {d}" + (
            "" if ending.kind == "interrupted" else "   (after fixing the cause)"
        )
    else:
        go_on = (
            f"  start again: python run_system.py --resume {d} --FLAG VALUE ...   (no checkpoint was written, so "
            "nothing is learned yet: every flag may change)"
        )
    lines = [
        headline,
        f"  run folder : {d}",
        f"  metrics    : {d / 'metrics.jsonl'} and {d / 'metrics.csv'}",
        f"  tensorboard: tensorboard --logdir {d / 'tensorboard'}",
        f"  checkpoint : {ckpt}",
        f"  plots      : {plot if plot else '(no metrics yet, no plot)'}",
        f"  logs       : {d / 'logs'}",
        go_on,
    ]
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------------------
# main
# ----------------------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    try:
        plan, ns = make_plan(argv)  # --help ends here, before anything heavy is imported
    except ConfigError as exc:
        print(f"run_system.py: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    if ns.show_config:
        print(show_config(plan), end="")
        return EXIT_OK
    from rm_sim.demos.errors import DemoError

    try:
        with contextlib.ExitStack() as stack:
            preflight(plan)
            domain_id = stack.enter_context(free_domain_id())
            params = write_run_files(plan)
            hosts = None
            if plan.run.nnodes > 1:
                hosts = join_hosts(plan)
                if hosts is None:
                    return EXIT_HOST_LOST
            ending = supervise(plan, params, domain_id, hosts)
    except (ConfigError, DemoError) as exc:  # a DemoError is a ValueError, not a ConfigError
        print(f"run_system.py: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    plot = plot_run(plan.run_dir)
    print(summary(plan, plot, ending), flush=True)
    if ending.last_line:
        print(ending.last_line, file=sys.stderr, flush=True)
    return ending.code


def supervise(plan: Plan, params: dict[tuple[str, int], Path], domain_id: int, hosts=None) -> Ending:
    """Start the nodes on ``domain_id``, supervise them until the run ends, stop them; how it ended. ``hosts``: this
    host's multihost.HostGroup in a multi-host run (checked every pass; a missing host ends the run)."""
    stop_requested = threading.Event()
    force_stop = threading.Event()

    def _on_signal(signum, frame):
        if stop_requested.is_set():
            force_stop.set()
        stop_requested.set()

    old_int = signal.signal(signal.SIGINT, _on_signal)
    old_term = signal.signal(signal.SIGTERM, _on_signal)
    ending = Ending("finished", EXIT_OK)
    try:
        env = ros_environment(domain_id)
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = discovery_range(plan.run.ros_discovery)
        os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
        print(f"run_system: run folder {plan.run_dir}", flush=True)
        if plan.changes:
            print(
                "run_system: resuming with "
                + ", ".join(f"{key} {old!r} -> {new!r}" for key, old, new in plan.changes)
                + (" (no checkpoint yet: a fresh start)" if plan.restart else ""),
                flush=True,
            )
        print(
            f"run_system: ROS_DOMAIN_ID={domain_id} (inspect with: ROS_DOMAIN_ID={domain_id} "
            f"ROS_AUTOMATIC_DISCOVERY_RANGE={env['ROS_AUTOMATIC_DISCOVERY_RANGE']} ros2 topic list / echo / hz)",
            flush=True,
        )
        for w in local_workers(plan):
            topics = Topics(w).all()
            print(f"run_system: worker {w} topics: " + ", ".join(topics.values()), flush=True)
        procs = make_processes(plan, params, env, hosts.ifname if hosts else None)
        status_path = first_status_path(plan)
        sup = Supervisor(plan, procs)
        initial = run_folder.status_step(status_path)
        monitor = Monitor(plan.run.first_worker)
        progress = Progress(plan.run.steps, plan.run.progress, initial=min(initial, plan.run.steps))
        sup.start_all()
        try:
            while not stop_requested.is_set():
                if hosts is not None:
                    check_hosts(hosts, sup)
                if sup.check():
                    break
                progress.update(monitor.snapshot())
                stop_requested.wait(0.25)
            else:
                print(
                    "\nrun_system: stopping: the learner finishes the update in progress and writes its final "
                    "checkpoint (Ctrl-C again to stop at once; the last checkpoint stays) ...",
                    flush=True,
                )
                ending = Ending("interrupted", EXIT_INTERRUPTED)
        except CrashLoop as exc:
            print(f"\nrun_system: {exc}", file=sys.stderr, flush=True)
            ending = Ending("crash_loop", EXIT_CRASH_LOOP)
        except NodeConfigFailure as exc:
            print(
                f"\nrun_system: {exc.label} exited with a configuration error; stopping the run", flush=True
            )
            ending = Ending("failed_at_start", EXIT_CONFIG, node=exc.label, last_line=f"run_system: {exc}")
        except HostLost as exc:
            print(f"\nrun_system: {exc}", file=sys.stderr, flush=True)
            ending = Ending("host_lost", EXIT_HOST_LOST)
            # learners blocked in a gradient exchange with the lost host cannot finish: bounded stop
            plan.run = dataclasses.replace(
                plan.run, stop_timeout_s=min(plan.run.stop_timeout_s, plan.run.host_timeout_s)
            )
        finally:
            if hosts is not None and ending.kind not in ("finished", "host_lost"):
                hosts.note_stop(ending.kind.replace("_", " "))
            progress.update(monitor.snapshot())
            progress.close()
            sup.stop_all(force_stop)
            monitor.close()
            if hosts is not None:
                hosts.finish(done=ending.kind == "finished")
    finally:
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
    return ending


# ----------------------------------------------------------------------------------------------------------
# several hosts (rm_discriminator.system.multihost)
# ----------------------------------------------------------------------------------------------------------
def join_hosts(plan: Plan):
    """Rendezvous with the other hosts; None (after printing the one line naming the missing host) on failure."""

    run = plan.run
    print(
        f"run_system: host node {run.node_rank} of {run.nnodes}: workers {local_workers(plan).start}.."
        f"{local_workers(plan).stop - 1} of {run.world_size}; rendezvous {run.master_addr}:{run.master_port} "
        f"(waiting up to {run.rendezvous_timeout_s:g} s for every host)",
        flush=True,
    )
    try:
        hosts = HostGroup(run)
        hosts.join()
    except HostLost as exc:
        print(f"run_system: {exc}", file=sys.stderr, flush=True)
        return None
    print(node_folder_note(plan.run_dir, run.node_rank), flush=True)
    print("run_system: hosts: " + "; ".join(hosts.describe(r) for r in range(run.nnodes)), flush=True)
    return hosts


def check_hosts(hosts, sup: Supervisor) -> None:
    """Raise HostLost when another host is missing, or when a local learner died (no restart across hosts: the
    others would wait for it in the gradient exchange), naming the host that caused it."""
    dead = [
        f"{p.label} (exit code {p.poll()})"
        for p in sup.procs
        if p.role == "learner" and p.popen is not None and p.poll() is not None
        and not sup.learner_finished(p)
    ]  # fmt: skip
    hosts.check(dead[0] if dead else None)


def worker_status_path(plan: Plan, worker: int) -> Path:
    """status.json of this host's learner of worker ``worker``."""
    learner = next(group["learner"] for group in plan.workers if group["learner"].worker == worker)
    return (Path(learner.out_dir) if learner.out_dir else plan.run_dir) / run_folder.STATUS


def first_status_path(plan: Plan) -> Path:
    """status.json of this host's first worker (the run's own one on host 0)."""
    return worker_status_path(plan, plan.workers[0]["learner"].worker)


def _status_done(path: Path) -> bool:
    return bool((run_folder.read_status(path) or {}).get("done"))
