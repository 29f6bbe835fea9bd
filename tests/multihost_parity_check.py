"""The two-host parity check: not part of the suite (pytest collects only test_*.py files); run it with

    python -m pytest -p no:xdist tests/multihost_parity_check.py     # as root: it creates network namespaces

A 2-host x 1-learner run of InvertedPendulum (two network namespaces, see tests/test_multihost.py) must give
parameters identical on both hosts and identical to a 1-host x 2-learner run with the same seeds; then host 1 is
killed during a resumed run, host 0 must stop with one line naming it, and both hosts resume the run to its end.

Not yet reliable: in some runs a learner misses some of the first transitions while the subscriptions are still
connecting (the grant recovers them, but then the data depend on timing), and at a load average above about 10
every one of ATTEMPTS runs can hit it. It passed twice in full, both times with every tensor identical. The fix
belongs in the start-up handshake: the simulator should publish its first frame only once the policy and every
learner listen.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest
from test_multihost import (  # noqa: F401 - hosts is a fixture (demos comes from conftest.py)
    ADDR,
    ATTEMPTS,
    REPO,
    RUN_SYSTEM,
    assert_same,
    ckpt,
    config,
    hosts,
    lost_transitions,
    start_host,
    wait_all,
)

pytestmark = pytest.mark.ros


def test_two_hosts_match_one_host_then_survive_a_lost_host(tmp_path, ros_env, hosts, demos):  # noqa: F811 (hosts)
    cfg = config(tmp_path / "run.yaml", demos)
    env = {**ros_env, "OMP_NUM_THREADS": "1"}
    # one host, two learners (reference)
    for attempt in range(ATTEMPTS):
        one = tmp_path / f"one{attempt}"
        res = subprocess.run(
            [sys.executable, str(RUN_SYSTEM), "--config", str(cfg), "--learners", "2", "--steps", "128",
             "--out", str(one)],
            cwd=REPO, env=env, capture_output=True, text=True, timeout=400,
        )  # fmt: skip
        assert res.returncode == 0, res.stdout + res.stderr
        if not lost_transitions(one):
            break
    else:
        pytest.fail(f"every one of {ATTEMPTS} one-host runs lost transitions at start-up (see {one}/logs)")

    # two hosts, one learner each, the same --out (a shared file system): host 1 keeps its files in node1/
    logs = [tmp_path / f"host{r}.log" for r in (0, 1)]
    for attempt in range(ATTEMPTS):
        out = tmp_path / f"two{attempt}"
        common = ["--config", str(cfg), "--nnodes", "2", "--steps", "128", "--out", str(out)]
        procs = [start_host(hosts[r], r, common, env, logs[r]) for r in (0, 1)]
        assert wait_all(procs, logs, 400) == [0, 0], [log.read_text()[-3000:] for log in logs]
        if not lost_transitions(out):
            break
    else:
        pytest.fail(f"every one of {ATTEMPTS} two-host runs lost transitions at start-up (see {out}/logs)")
    host0, host1 = out, out / "node1" / "workers" / "w1"
    assert "node 1 of 2 (" in logs[0].read_text() and ADDR[1] in logs[0].read_text()
    assert json.loads((host0 / "status.json").read_text())["done"] is True
    assert (host0 / "metrics.jsonl").is_file() and not (out / "node1" / "metrics.jsonl").exists()
    assert_same(ckpt(host0, 2), ckpt(host1, 2))  # identical on both hosts
    assert_same(ckpt(host0, 2), ckpt(one, 2))  # and identical to one host with two learners
    assert_same(ckpt(host1, 2), ckpt(one / "workers" / "w1", 2))

    # resume both hosts with a larger budget; kill host 1 (its orchestrator, -9) once iteration 3 is saved
    resume = ["--resume", str(out), "--steps", "320"]
    procs = [start_host(hosts[r], r, resume, env, logs[r]) for r in (0, 1)]
    deadline = time.monotonic() + 300
    while not ckpt(host0, 3).is_file():
        assert time.monotonic() < deadline, logs[0].read_text()[-3000:]
        assert procs[0].poll() is None, logs[0].read_text()[-3000:]
        time.sleep(0.2)
    procs[1].send_signal(signal.SIGKILL)
    t_kill = time.monotonic()
    code0 = wait_all(procs[:1], logs[:1], 200)[0]
    waited = time.monotonic() - t_kill
    text = logs[0].read_text()
    lost = [line for line in text.splitlines() if "host lost:" in line]
    assert code0 == 4, text[-3000:]
    assert len(lost) == 1 and "node 1 of 2" in lost[0] and ADDR[1] in lost[0], text[-3000:]
    assert "--resume" in lost[0]
    assert waited < 20.0 + 20.0 + 60.0, f"host 0 took {waited:.0f} s to stop (host_timeout_s=20, twice, plus the stop)"
    kept = ckpt(host0, 3)
    assert kept.is_file()  # nothing checkpointed is lost
    procs[1].wait(timeout=30)

    # both hosts resume the whole run to its end; they agree on the newest iteration both hold
    procs = [start_host(hosts[r], r, resume, env, logs[r]) for r in (0, 1)]
    assert wait_all(procs, logs, 400) == [0, 0], [log.read_text()[-3000:] for log in logs]
    status = json.loads((host0 / "status.json").read_text())
    assert status["done"] is True and status["global_step"] >= 320
    assert_same(ckpt(host0, status["iteration"]), ckpt(host1, status["iteration"]))
