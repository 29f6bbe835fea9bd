"""The sweep's runs as Ray tasks: ``python -m rm_discriminator.experiments.sweep ... --launcher ray [--ray-address ADDR]``.

Each run (a ``run_system.py`` command, a resume for a partial run) becomes one Ray task that asks for the run's
resources (``num_cpus`` = cores per learner x learners, ``num_gpus`` = 1 with ``--device cuda``); Ray queues the
tasks and starts each on a node with those resources free. On that node the task starts the run as a subprocess:
run_system.py takes a free ROS domain of that node and keeps its traffic there, and writes to the sweep folder
(a shared file system), with its output appended to ``sweep.log`` in the run folder. So every node needs the
checkout (and its ``.venv``) at the same path as the machine that submits.

Ctrl-C on the sweep stops the tasks through the shared folder: it writes ``sweep_stop`` into each run folder, and
a running task forwards SIGINT to its run (which writes its final checkpoint) while a queued one exits at once.
(Ray's own cancellation is not relied on: it does not reach a task blocked on its subprocess.) The same command again plans the sweep afresh: complete runs are kept, the others are
submitted again (partial ones with ``--resume``). Ray is an optional dependency (requirements-cluster.txt).
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

from rm_discriminator.system.orchestrator import _child_setup
from rm_msgs_py.errors import ConfigError

STOP_TIMEOUT_S = 900.0
"""Seconds a cancelled run may take to write its final checkpoint before it is killed."""


def _import_ray():
    try:
        import ray
    except ImportError:
        raise ConfigError(
            "invalid launcher 'ray': the ray package is not installed; expected it in this environment "
            "(pip install -r requirements-cluster.txt), or use --launcher local"
        ) from None
    return ray


def _task_child_setup() -> None:
    """In the run's process before exec: die with the task, and take SIGINT again (a Ray worker blocks or ignores
    it, and both survive exec: the run would never see the interruption)."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    _child_setup()


STOP_FILE = "sweep_stop"
"""Written into a run folder by an interrupted sweep: the run's task stops it (SIGINT) or does not start it."""


def run_task(cmd: list[str], log: str, cwd: str, env: dict[str, str]) -> int:
    """The body of one Ray task: run ``cmd`` with its output appended to ``log``; SIGINT to it when the sweep is
    interrupted (``sweep_stop`` beside ``log``) or the task cancelled. Returns the exit status (130: not started)."""
    Path(log).parent.mkdir(parents=True, exist_ok=True)
    stop = Path(log).parent / STOP_FILE
    if stop.exists():
        return 130
    full_env = {**os.environ, **env}  # Ray sets CUDA_VISIBLE_DEVICES to the GPU it gave the task
    full_env.pop("ROS_DOMAIN_ID", None)  # run_system.py picks a free domain of this node
    with open(log, "a") as fh:
        fh.write(f"\n$ {' '.join(cmd)}   # Ray task on {os.uname().nodename}\n")
        fh.flush()
        proc = subprocess.Popen(
            cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=cwd, env=full_env, start_new_session=True,
            preexec_fn=_task_child_setup,
        )  # fmt: skip
        try:
            while proc.poll() is None and not stop.exists():
                time.sleep(0.2)
            if proc.poll() is not None:
                return proc.returncode
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            fh.write("\n# sweep interrupted: SIGINT to the run (final checkpoint)\n")
            fh.flush()
            os.killpg(proc.pid, signal.SIGINT)
            try:
                proc.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
            return proc.returncode
    return proc.returncode


class RayPool:
    """The sweep's Pool interface (start / wait_slot / drain / interrupt) over Ray tasks."""

    def __init__(self, address: str, resources: dict[str, float], size: int) -> None:
        ray = _import_ray()
        self.ray = ray
        if not ray.is_initialized():
            try:
                ray.init(address=address or "auto", log_to_driver=False)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise ConfigError(
                    f"invalid ray_address {address!r}: no Ray cluster answered ({exc}); expected the address of a "
                    "running head (`ray start --head` prints it), or auto on a node of the cluster"
                ) from None
        self.remote = ray.remote(max_retries=0, **resources)(run_task)
        self.resources = resources
        self.size = max(1, size)
        self.running: list[tuple[Any, Any, Path]] = []
        self.env = {
            k: os.environ[k] for k in ("PYTHONPATH", "MUJOCO_GL", "OMP_NUM_THREADS") if k in os.environ
        }
        print(f"sweep: each run asks Ray for {resources}", flush=True)

    def start(self, cmd: list[str], log: Path, tag: Any) -> None:
        (Path(log).parent / STOP_FILE).unlink(missing_ok=True)  # left by an earlier interrupted sweep
        ref = self.remote.remote(list(cmd), str(Path(log).resolve()), os.getcwd(), self.env)
        self.running.append((ref, tag, Path(log).parent))

    def _collect(self, timeout: float) -> list[tuple[Any, int]]:
        if not self.running:
            return []
        refs = [ref for ref, _, _ in self.running]
        done, _ = self.ray.wait(refs, num_returns=len(refs), timeout=timeout)
        ended, still = [], []
        for ref, tag, folder in self.running:
            if ref in done:
                try:
                    rc = int(self.ray.get(ref))
                except Exception as exc:  # noqa: BLE001 - a task that died (node lost, ...) is a failed run
                    print(f"sweep: Ray task failed: {type(exc).__name__}: {exc}", flush=True)
                    rc = 1
                ended.append((tag, rc))
            else:
                still.append((ref, tag, folder))
        self.running = still
        return ended

    def wait_slot(self) -> list[tuple[Any, int]]:
        """The tasks that ended (Ray queues the rest: a slot is always free up to ``size``)."""
        ended = self._collect(0.0 if len(self.running) < self.size else 1.0)
        while len(self.running) >= self.size:
            ended += self._collect(1.0)
        return ended

    def drain(self) -> list[tuple[Any, int]]:
        ended = []
        while self.running:
            ended += self._collect(1.0)
        return ended

    def interrupt(self, timeout: float = STOP_TIMEOUT_S) -> None:
        """Stop every task: running runs get SIGINT (final checkpoint), queued ones never start."""
        for _, _, folder in self.running:
            (folder / STOP_FILE).write_text("interrupted\n")
        deadline = time.monotonic() + timeout
        for ref, _, _ in self.running:
            try:
                self.ray.get(ref, timeout=max(1.0, deadline - time.monotonic()))
            except Exception:  # noqa: BLE001 - cancelled tasks raise TaskCancelledError
                pass
        self.running = []
