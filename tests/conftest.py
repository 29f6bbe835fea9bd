"""Shared fixtures: every test that touches ROS runs on a ROS domain of its own, discovery on localhost only."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

os.environ.setdefault("MUJOCO_GL", "egl")
# pytest -n 2 runs two workers on a 2-core machine: one intra-op thread per process (inherited by the node
# subprocesses the tests start). Two threads per process over-subscribe the cores, and oversubscribed OpenMP
# spin-waits made small torch ops ~50x slower here.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")


def pytest_configure(config):
    import torch

    torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))


@pytest.fixture
def ros_env() -> Iterator[dict[str, str]]:
    """Environment for subprocesses (and this process) on a free ROS_DOMAIN_ID, discovery on LOCALHOST.

    The domain id is reserved with ros-jazzy-domain-coordinator, so tests running in parallel (pytest -n 2)
    never see each other's traffic. os.environ is updated for in-process rclpy use and restored afterwards.
    """
    from rm_msgs_py.runtime import free_domain_id, ros_environment

    saved = dict(os.environ)
    with free_domain_id() as domain_id:
        env = ros_environment(domain_id)
        os.environ.update(env)
        try:
            yield env
        finally:
            os.environ.clear()
            os.environ.update(saved)


@pytest.fixture
def spawn(ros_env):
    """Start Python subprocesses on the test's ROS domain; every one still running at the end is killed."""
    procs: list[subprocess.Popen] = []

    def _spawn(args: list[str], **kwargs) -> subprocess.Popen:
        kwargs.setdefault("stdout", subprocess.PIPE)
        kwargs.setdefault("stderr", subprocess.STDOUT)
        kwargs.setdefault("text", True)
        proc = subprocess.Popen([sys.executable, *args], env=kwargs.pop("env", ros_env), cwd=REPO, **kwargs)
        procs.append(proc)
        return proc

    yield _spawn
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
        try:
            proc.communicate(timeout=10)
        except (subprocess.TimeoutExpired, ValueError):
            pass


@pytest.fixture
def signal_after_start():
    """``signal(proc, marker, sig) -> (returncode, output)`` for a node process started by ``spawn``: wait for its
    start-up line (the first one containing ``marker``: the node is built and about to spin), send ``sig`` half
    a second later, and return its exit status and its whole output."""

    def _signal(proc: subprocess.Popen, marker: str, sig: int, timeout: float = 90.0) -> tuple[int, str]:
        lines = []
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            if marker in line or not line:
                break
        time.sleep(0.5)
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=timeout)
        return proc.returncode, "".join(lines) + out

    return _signal


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    """Short InvertedPendulum-v5 demonstrations (a random policy, 4 episodes), so that a learner starts fast."""
    out = tmp_path_factory.mktemp("demos") / "pendulum"
    subprocess.run(
        [sys.executable, "-m", "rm_sim.demos", "record", "--env", "InvertedPendulum-v5", "--episodes", "4",
         "--expert", "random", "--out", str(out), "--no-progress"],
        check=True, cwd=REPO, capture_output=True, timeout=300,
    )  # fmt: skip
    return out
