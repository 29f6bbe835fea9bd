"""rm_msgs_py.runtime: run_node with a main loop (a real rclpy node in its own process); exit_process;
keep_freed_memory."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

MAIN_LOOP_NODE = """
import sys, threading, time
import rclpy.node
from rm_msgs_py.runtime import request_stop, run_node, stop_requested

mode = sys.argv[1]
seen = {}

class Ticker(rclpy.node.Node):
    def __init__(self):
        super().__init__("main_loop_probe")
        self.ticks = 0
        self.create_timer(0.05, self.tick)

    def tick(self):
        seen["callback_thread"] = threading.current_thread().name
        self.ticks += 1
        if mode == "callback-error" and self.ticks == 3:
            raise ValueError("a callback failed")

def main_loop(node):
    seen["main_loop_on_main_thread"] = threading.current_thread() is threading.main_thread()
    print("looping", flush=True)
    while not stop_requested():
        if mode == "done" and node.ticks >= 5:
            request_stop()  # the work is done: the shutdown path runs
        time.sleep(0.02)

def on_shutdown(node):
    print("shutdown", seen, node.ticks >= 1, flush=True)

raise SystemExit(run_node(Ticker, [], on_shutdown=on_shutdown, main_loop=main_loop))
"""


@pytest.mark.parametrize("mode", ["done", "sigint", "callback-error"])
def test_run_node_main_loop_runs_on_the_main_thread_and_stops_cleanly(spawn, mode: str) -> None:
    """run_node(main_loop=...): the work on the main thread, the executor on a thread of its own; the loop ends
    by itself, by SIGINT, or because a callback raised (which ends the process as a crash, status 1)."""
    proc = spawn(["-c", MAIN_LOOP_NODE, mode])
    assert proc.stdout.readline().strip() == "looping"
    if mode == "sigint":
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=60)
    expected = 1 if mode == "callback-error" else 0
    assert proc.returncode == expected, out
    assert "'main_loop_on_main_thread': True" in out and "'callback_thread': 'ros-executor'" in out, out
    assert "shutdown" in out, out
    if mode == "callback-error":
        assert "ValueError: a callback failed" in out, out


EXIT_PROBE = """
import atexit, logging, sys
from rm_msgs_py.runtime import exit_process

atexit.register(lambda: print("atexit ran", flush=True))
logging.basicConfig(stream=sys.stderr)
logging.getLogger("probe").warning("a logged line")
print("the last line, unflushed", end="")
exit_process(int(sys.argv[1]))
"""


def test_exit_process_keeps_the_status_and_what_was_printed_and_skips_the_teardown() -> None:
    """The status is kept, printed and logged text reaches the pipes (the print above sits in Python's buffer
    when exit_process is called), and the interpreter's teardown (here an atexit handler) does not run."""
    env = {
        k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"
    }  # print buffers: the flush must keep it
    res = subprocess.run(
        [sys.executable, "-c", EXIT_PROBE, "3"], env=env, capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 3, res.stderr
    assert res.stdout == "the last line, unflushed", res.stdout
    assert "a logged line" in res.stderr, res.stderr


FREED_MEMORY_PROBE = """
import resource, sys
import numpy as np
from rm_msgs_py.runtime import keep_freed_memory

if sys.argv[1] == "kept":
    assert keep_freed_memory() is True

def step():  # 160 MB alive at once, then freed: a training step's activations
    alive = [np.ones(2 * 2**20, np.float32) for _ in range(20)]
    del alive

for _ in range(3):
    step()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
step()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def test_keep_freed_memory_lets_a_repeated_step_reuse_its_pages() -> None:
    """A fresh process each (the setting is process-wide): with it a repeated step takes no new pages; without
    it glibc trims the freed heap and the step touches its 160 MB afresh (about 40,000 faults of 4 KB)."""
    faults = {}
    for mode in ("default", "kept"):
        out = subprocess.run(
            [sys.executable, "-c", FREED_MEMORY_PROBE, mode], capture_output=True, text=True, check=True
        )
        faults[mode] = int(out.stdout.strip())
    assert faults["kept"] < 100, faults
    assert faults["default"] > 5_000, faults  # the probe shows the difference on this C library
