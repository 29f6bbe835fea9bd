"""Process-level helpers shared by every entry point: seeding, device choice, ROS domains, the node ``main``."""

from __future__ import annotations

import ctypes
import logging
import os
import random
import signal
import sys
import textwrap
import threading
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from typing import Any, NoReturn

import numpy as np

from rm_msgs_py.config import _default, options
from rm_msgs_py.errors import ConfigError

DEVICES = ("auto", "cpu", "cuda")

EXIT_CONFIG = 2
"""Exit status of a process that stopped because of its configuration (or of data it was pointed at): restarting it
cannot help, so the supervisor of run_system.py stops the run instead of restarting the process. A crash (an
unexpected exception: status 1; a signal: negative) is restarted."""


def _torch(required: bool = True) -> Any:
    """torch, imported on first use (the simulator and the orchestrator run without it); None when it is not
    installed and not ``required``."""
    try:
        import torch
    except ImportError:  # torch is optional for rm_msgs_py users
        if required:
            raise
        return None
    return torch


def set_random_seed(seed: int) -> np.random.Generator:
    """Seed Python, NumPy and PyTorch (if imported) once per entry point; return the NumPy generator to pass on.

    Like SB3's ``set_random_seed``: call it once at the start of a process and hand the returned
    ``np.random.Generator`` (or ``torch.Generator(...).manual_seed(seed)``) to whatever needs randomness.
    """
    if not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"invalid seed {seed!r}: expected a non-negative integer")
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002  (legacy global state, for third-party code that uses it)
    torch = _torch(required=False)
    if torch is not None:
        torch.manual_seed(seed)
    return np.random.default_rng(seed)


def check_device(name: str) -> None:
    """A device name :func:`resolve_device` accepts here (``cuda`` without a GPU fails with the fix); torch is
    imported only to look for a GPU, for ``cuda``."""
    if name not in DEVICES:
        raise ConfigError(f"invalid device {name!r}: expected one of {', '.join(DEVICES)}")
    if name == "cuda" and not _torch().cuda.is_available():
        raise ConfigError("invalid device 'cuda': no CUDA device is available here; use --device auto or cpu")


def resolve_device(name: str) -> Any:
    """``auto`` -> CUDA when present, else CPU; ``cuda`` without a GPU fails with the fix."""
    check_device(name)
    torch = _torch()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


REUSED_ALLOCATION_BYTES = 32 * 2**20
"""Allocations up to this size come from (and go back to) the heap kept by :func:`keep_freed_memory`: glibc's
largest mmap threshold, above every intermediate tensor of an Algorithm-1 iteration at its default batch sizes
(the largest, 256 x 16 x 42 x 42 float32, is 29 MB)."""


def keep_freed_memory() -> bool:
    """Make this process's allocator reuse freed memory instead of handing it back to the kernel; True if set.

    glibc serves each allocation above its mmap threshold (128 KB to start with, raised as such blocks are freed)
    with fresh pages, and returns the pages on free; every new tensor of that size then costs a page fault per
    4 KB on first touch. A training step allocates and frees the same tensors every time: measured here, one
    reward-network update with its gradient penalty took 32,000-47,000 page faults (125-185 MB of first
    touches) and 7% longer than with freed memory kept (1 fault). With the mmap threshold at
    :data:`REUSED_ALLOCATION_BYTES` and no trimming, a step reuses the heap its predecessor freed; the process
    keeps its peak heap. A no-op (False) where the C library is not glibc.
    """
    try:
        mallopt = ctypes.CDLL(None).mallopt  # the C library this process runs on
    except (OSError, AttributeError):  # not glibc (macOS, musl without mallopt)
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    trimmed = mallopt(m_trim_threshold, 2**31 - 1)  # (an int) the heap's free top is trimmed only past 2 GB
    mapped = mallopt(m_mmap_threshold, REUSED_ALLOCATION_BYTES)
    return bool(trimmed and mapped)


# ----------------------------------------------------------------------------------------------------------
# ROS domains: each run (and each test) gets its own ROS_DOMAIN_ID, discovery kept on this host.
# ----------------------------------------------------------------------------------------------------------
def ros_environment(domain_id: int, base: dict[str, str] | None = None) -> dict[str, str]:
    """Environment variables for a process on ROS domain ``domain_id``, discovery on localhost only."""
    env = dict(os.environ if base is None else base)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    env.setdefault("MUJOCO_GL", "egl")
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


@contextmanager
def free_domain_id():
    """Reserve a ROS domain id no other process on this host holds (ros-jazzy-domain-coordinator); ConfigError
    when all of them are taken. An exception of the body is not thrown into domain_coordinator's generator (it
    would catch an OSError and try the next id)."""
    import domain_coordinator

    reservation = domain_coordinator.domain_id()
    try:
        domain_id = reservation.__enter__()
    except RuntimeError:
        first, last = domain_coordinator.impl.PORT_BASE + 1, domain_coordinator.impl.PORT_BASE + 100
        raise ConfigError(
            "no free ROS domain: ROS_DOMAIN_ID 1-100 are all held by other runs or tests on this host (their "
            f"reservations are the TCP ports {first}-{last}); expected a free one: stop another run, or wait for one "
            "to end"
        ) from None
    try:
        yield int(domain_id)
    finally:
        reservation.__exit__(None, None, None)


# ----------------------------------------------------------------------------------------------------------
# node main
# ----------------------------------------------------------------------------------------------------------
EXECUTORS = ("single", "multi", "events")
"""Executors of :func:`run_node`: rclpy's SingleThreadedExecutor, MultiThreadedExecutor, and the C++
EventsExecutor (``rclpy.experimental``), whose per-message cost is a fraction of the Python executors' (the
simulator's lockstep loop uses it: docs/simulator.md (The node))."""

SPIN_SLICE_S = 0.1
"""The node's spin loop returns to Python at least this often to see a stop request (SIGINT, SIGTERM,
:func:`request_stop`); a C++ ``spin()`` would never return to let a signal handler run."""

_STOP = threading.Event()


def take_back_ctrl_c() -> None:
    """Let Ctrl-C and ``kill -INT`` raise KeyboardInterrupt even in a process that started with SIGINT ignored,
    as every background job of a non-interactive shell does (``cmd &`` in a script or CI)."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def request_stop() -> None:
    """Ask :func:`run_node`'s spin loop to stop after the current callback (then the clean shutdown path runs).
    For a node that decides to end itself, e.g. after a fixed number of messages."""
    _STOP.set()


def stop_requested() -> bool:
    """Whether SIGINT, SIGTERM or :func:`request_stop` asked the node to stop (what a ``main_loop`` of
    :func:`run_node` polls)."""
    return _STOP.is_set()


def split_ros_args(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """(our ``--flags``, everything from ``--ros-args`` on) of a command line (without the program name)."""
    argv = list(argv)
    if "--ros-args" in argv:
        i = argv.index("--ros-args")
        return argv[:i], argv[i:]
    return argv, []


def ros_parameters_help(cls: type, prog: str) -> str:
    """The ``--help`` text of a node configured by ROS parameters only: usage, ``cls``'s docstring, and each option
    of ``cls`` as ``name (default): help``."""
    lines = [
        f"usage: {prog} [-h] [--ros-args [-p NAME:=VALUE ...] [--params-file FILE.yaml]]",
        "",
        (cls.__doc__ or "").strip(),
        "",
        "ROS parameters (a nested option by its dotted name):",
    ]
    for opt in options(cls):
        lines.append(f"  {opt.name} (default {_default(opt.field)!r})")
        lines += textwrap.wrap(opt.help, width=100, initial_indent=" " * 8, subsequent_indent=" " * 8)
    return "\n".join(lines)


def exit_on_help(cls: type, argv: Sequence[str] | None, prog: str) -> None:
    """Print :func:`ros_parameters_help` and exit 0 when ``-h``/``--help`` comes before ``--ros-args`` in ``argv``
    (``None``: ``sys.argv``), so that ``--help`` never starts the node."""
    flags, _ = split_ros_args(sys.argv[1:] if argv is None else argv)
    if "-h" in flags or "--help" in flags:
        print(ros_parameters_help(cls, prog))
        raise SystemExit(0)


def run_node(
    node_factory: Callable[[], Any],
    args: Sequence[str] | None = None,
    *,
    executor: str | Callable[[Any], str] = "single",
    num_threads: int | None = None,
    on_shutdown: Callable[[Any], None] | None = None,
    config_errors: tuple[type[BaseException], ...] = (ConfigError,),
    main_loop: Callable[[Any], None] | None = None,
) -> int:
    """The ``main()`` of every node: init, spin, and a clean exit on SIGINT/SIGTERM.

    SIGINT and SIGTERM take the same path: the spin loop stops after the running callback, then
    ``on_shutdown(node)`` (e.g. a final checkpoint), ``destroy_node``, ``rclpy.try_shutdown``; before spinning
    starts (while the node is built) they raise KeyboardInterrupt. Returns the process exit code: 0 on a clean stop,
    :data:`EXIT_CONFIG` on one of ``config_errors`` (ConfigError, and errors a restart cannot fix such as a bad
    data file: the node passes them), whose message is printed as the process's last line, without a traceback.
    An unexpected exception propagates (status 1: a crash, which the supervisor restarts). ``executor``: one of
    :data:`EXECUTORS` (``num_threads`` for ``multi``), or a function of the node that returns one (a node whose
    configuration, ROS parameters included, names its executor).

    ``main_loop(node)``: work that must run on the main thread (the learner's updates: PyTorch's OpenMP threads
    belong to the thread that first computed, and a second computing thread makes every parallel region slower).
    The executor then spins on a thread of its own; ``main_loop`` returns when its work is done or when
    :func:`stop_requested` says so, and the shutdown path runs as above.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
    from rclpy.experimental import EventsExecutor

    _STOP.clear()
    spinning = False

    def _on_signal(signum, frame):
        # While spinning, only a flag: the spin loop stops after the callback that is running (an exception raised
        # inside a callback would be swallowed by the EventsExecutor, and would cut a Python callback in half).
        _STOP.set()
        if not spinning:
            raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    rclpy.init(args=args, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    node = None
    code = 0
    failure = ""
    try:
        node = node_factory()
        kind = executor(node) if callable(executor) else executor
        if kind not in EXECUTORS:
            raise ConfigError(f"invalid executor {kind!r}: expected one of {', '.join(EXECUTORS)}")
        if kind == "events":
            spinner = EventsExecutor()
        elif kind == "multi":
            spinner = MultiThreadedExecutor(num_threads)
        else:
            spinner = SingleThreadedExecutor()
        spinner.add_node(node)
        spinning = True

        def spin_until_stop() -> None:
            while rclpy.ok() and not _STOP.is_set():
                spinner.spin_once(timeout_sec=SPIN_SLICE_S)

        if main_loop is None:
            spin_until_stop()
        else:
            failed: list[BaseException] = []

            def spin() -> None:
                try:
                    spin_until_stop()
                except ExternalShutdownException:
                    pass
                except BaseException as exc:  # a callback's exception ends the node, as on the main thread
                    failed.append(exc)
                finally:
                    _STOP.set()

            spin_thread = threading.Thread(target=spin, name="ros-executor", daemon=True)
            spin_thread.start()
            try:
                main_loop(node)
            finally:
                _STOP.set()
                spin_thread.join()
            if failed:
                raise failed[0]
    except config_errors as exc:
        code = EXIT_CONFIG
        failure = f"configuration error: {exc}" if isinstance(exc, ConfigError) else f"error: {exc}"
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            if on_shutdown is not None:
                on_shutdown(node)
            node.destroy_node()
        rclpy.try_shutdown()
    if code == EXIT_CONFIG:
        print(
            failure, flush=True
        )  # after the shutdown's own output: the last line, which run_system.py shows
    return code


def exit_process(code: int) -> NoReturn:
    """End this process with status ``code`` now, after :func:`run_node` has returned it: standard output, standard
    error and Python's logging flushed, the interpreter's own teardown skipped. run_system.py starts every node
    this way: by then the node has closed its files and written its last checkpoint, and the teardown (collecting
    every object, unregistering torch's operators) took 1-2 s of a learner's exit. ``atexit`` handlers do not
    run."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # closed, or a pipe nobody reads any more
            pass
    os._exit(code)
