"""run_system.py on two hosts: two Linux network namespaces joined by a veth pair, real TCP between them.

Each namespace is one "host" with one address; run_system.py runs in each with --nnodes 2 --node-rank r, one
learner per host, on that host's own ROS domain (loopback only: the lockstep traffic stays inside the namespace,
only the learners' gradient all-reduce crosses the veth). The run must give parameters identical on both hosts and
identical to a one-host run with two learners and the same seeds. Then host 1 is killed during a resumed run: host
0 must stop with one line naming it (exit status 4), keep its checkpoints, and the run must resume on both hosts to
the end. The namespaces need root (CI runs as root); without it the tests fail and say so, they are not skipped.

Reproducibility needs runs without the system's recovery paths (which react to timing): the frame republishing
(sim action_timeout_s) and the step grants (learner regrant_s) are set beyond the run's length, and every learner
must see every transition from the first frame on (the simulator waits for the policy and the learner before it
publishes its first frame); a run whose learner still had to grant missing steps fails the test.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml
from safetensors.torch import load_file

REPO = Path(__file__).resolve().parents[1]
RUN_SYSTEM = REPO / "run_system.py"
ADDR = ("10.231.0.1", "10.231.0.2")
PORT = 29500

pytestmark = pytest.mark.ros


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


@pytest.fixture
def hosts():
    """Two network namespaces, a veth pair between them, one address each, loopback up; removed afterwards."""
    tag = f"rm{os.getpid() % 100000}"
    names = (f"{tag}a", f"{tag}b")
    veth = (f"{tag}va", f"{tag}vb")
    made: list[str] = []
    try:
        for ns in names:
            res = _ip("netns", "add", ns)
            if res.returncode != 0:
                pytest.fail(
                    f"cannot create the network namespace {ns} (`ip netns add` said: {res.stderr.strip()}); this "
                    "test needs root (CAP_SYS_ADMIN and CAP_NET_ADMIN) and iproute2, as in CI"
                )
            made.append(ns)
        steps = [
            ("link", "add", veth[0], "type", "veth", "peer", "name", veth[1]),
            ("link", "set", veth[0], "netns", names[0]),
            ("link", "set", veth[1], "netns", names[1]),
        ]
        for ns, dev, addr in zip(names, veth, ADDR):
            steps += [
                ("-n", ns, "addr", "add", f"{addr}/24", "dev", dev),
                ("-n", ns, "link", "set", dev, "up"),
                ("-n", ns, "link", "set", "lo", "up"),  # the host's own ROS traffic
            ]
        for step in steps:
            res = _ip(*step)
            if res.returncode != 0:
                pytest.fail(f"network set-up failed: ip {' '.join(step)}: {res.stderr.strip()}")
        yield names
    finally:
        for ns in made:
            pids = _ip("netns", "pids", ns).stdout.split()
            for pid in pids:  # only processes this test started live in its namespaces
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
            _ip("netns", "del", ns)


def config(path: Path, demos: Path) -> Path:
    cfg = {
        "env": "InvertedPendulum-v5",
        "variant": "baseline",
        "demos": str(demos),
        "num_demos": 4,
        "envs": 1,
        "seed": 3,
        "checkpoint_every": 1,
        "progress": False,
        "device": "cpu",
        "host_timeout_s": 20.0,
        "collective_timeout_s": 300.0,
        "rendezvous_timeout_s": 120.0,
        "sim": {"action_timeout_s": 30.0},
        "learner": {"c_max": 32, "regrant_s": 120.0, "torch_threads": 1},
        "algo": {"t_max": 1, "d_max": 1, "disc_batch_size": 16},
        "ppo": {"minibatch_size": 16},
    }
    path.write_text(yaml.safe_dump(cfg))
    return path


def start_host(ns: str, rank: int, args: list[str], env: dict[str, str], log: Path) -> subprocess.Popen:
    flags = ["--node-rank", str(rank), "--master-addr", ADDR[0], "--master-port", str(PORT)]
    return subprocess.Popen(
        ["ip", "netns", "exec", ns, sys.executable, str(RUN_SYSTEM), *args, *flags],
        cwd=REPO, env=env, stdout=log.open("w"), stderr=subprocess.STDOUT,
    )  # fmt: skip


def wait_all(procs: list[subprocess.Popen], logs: list[Path], timeout: float) -> list[int]:
    deadline = time.monotonic() + timeout
    codes = []
    for p, log in zip(procs, logs):
        try:
            codes.append(p.wait(timeout=max(1.0, deadline - time.monotonic())))
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            pytest.fail(f"a host did not finish within {timeout} s; its output:\n{log.read_text()[-3000:]}")
    return codes


def params(path: Path) -> dict[str, torch.Tensor]:
    """Every tensor of a learner checkpoint but the RNG states (those differ by seed, by design)."""
    return {k: v for k, v in load_file(path).items() if not k.startswith("rng.")}


def max_abs_difference(a: Path, b: Path) -> float:
    """The largest absolute difference between two checkpoints' tensors (RNG states left out)."""
    pa, pb = params(a), params(b)
    assert pa.keys() == pb.keys(), sorted(set(pa) ^ set(pb))
    return max((pa[k].double() - pb[k].double()).abs().max().item() for k in pa)


def assert_same(a: Path, b: Path) -> None:
    pa, pb = params(a), params(b)
    assert pa.keys() == pb.keys()
    differ = [k for k in pa if not torch.equal(pa[k], pb[k])]
    assert not differ, (
        f"{len(differ)} of {len(pa)} tensors differ between {a} and {b} (max abs difference "
        f"{max_abs_difference(a, b):.3g}), e.g. {differ[:3]}"
    )


def assert_no_lost_transitions(run_dir: Path) -> None:
    """Every learner of the run got every transition: none had to grant missing steps, none saw frames of an
    episode whose start it missed (the data would then depend on timing)."""
    logs = run_dir.rglob("learner_w*.log")
    granted = [log.name for log in logs if "granting the policy" in log.read_text()]
    unsynced = {
        str(path.relative_to(run_dir)): rows[-1]["charts/unsynced_frames"]
        for path in run_dir.rglob("metrics.jsonl")
        if (rows := [json.loads(line) for line in path.read_text().splitlines() if line.strip()])
        and rows[-1].get("charts/unsynced_frames")
    }
    assert not granted and not unsynced, (
        f"learners lost transitions in {run_dir}: granted missing steps {granted}, frames before their first "
        f"episode start {unsynced}; the simulator must publish its first frame only once the policy and the "
        "learner subscribe (sim frame_subscribers, set by run_system.py)"
    )


def ckpt(folder: Path, iteration: int) -> Path:
    return folder / "checkpoints" / f"iter_{iteration:07d}.safetensors"


def test_two_hosts_match_one_host_then_survive_a_lost_host(tmp_path, ros_env, hosts, demos):
    cfg = config(tmp_path / "run.yaml", demos)
    env = {**ros_env, "OMP_NUM_THREADS": "1"}
    # one host, two learners (the reference)
    one = tmp_path / "one"
    res = subprocess.run(
        [sys.executable, str(RUN_SYSTEM), "--config", str(cfg), "--learners", "2", "--steps", "128",
         "--out", str(one)],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=400,
    )  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    assert_no_lost_transitions(one)

    # two hosts, one learner each, the same --out (a shared file system): host 1 keeps its files in node1/
    logs = [tmp_path / f"host{r}.log" for r in (0, 1)]
    out = tmp_path / "two"
    common = ["--config", str(cfg), "--nnodes", "2", "--steps", "128", "--out", str(out)]
    procs = [start_host(hosts[r], r, common, env, logs[r]) for r in (0, 1)]
    assert wait_all(procs, logs, 400) == [0, 0], [log.read_text()[-3000:] for log in logs]
    assert_no_lost_transitions(out)
    host0, host1 = out, out / "node1" / "workers" / "w1"
    assert "node 1 of 2 (" in logs[0].read_text() and ADDR[1] in logs[0].read_text()
    assert json.loads((host0 / "status.json").read_text())["done"] is True
    assert (host0 / "metrics.jsonl").is_file() and not (out / "node1" / "metrics.jsonl").exists()
    pairs = {"host 0 vs host 1": (host0, host1), "host 0 vs one-host worker 0": (host0, one),
             "host 1 vs one-host worker 1": (host1, one / "workers" / "w1")}  # fmt: skip
    diffs = {f"iteration {i}: {name}": max_abs_difference(ckpt(a, i), ckpt(b, i))
             for i in (1, 2) for name, (a, b) in pairs.items()}  # fmt: skip
    # the max abs differences, for the record
    (tmp_path / "parity.json").write_text(json.dumps(diffs, indent=1))
    for iteration in (1, 2):
        # identical on both hosts, and identical to one host with two learners
        assert_same(ckpt(host0, iteration), ckpt(host1, iteration))
        assert_same(ckpt(host0, iteration), ckpt(one, iteration))
        assert_same(ckpt(host1, iteration), ckpt(one / "workers" / "w1", iteration))

    # resume both hosts with a larger budget; kill host 1 (its orchestrator, -9) once iteration 3 is saved (its
    # nodes then get SIGTERM: its learner may still finish iteration 4, never iteration 5, so host 0 cannot finish)
    resume = ["--resume", str(out), "--steps", "320"]
    logs = [tmp_path / f"host{r}_lost.log" for r in (0, 1)]  # each phase keeps its own logs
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
    assert waited < 20.0 + 20.0 + 60.0, f"host 0 took {waited:.0f} s to stop"
    assert ckpt(host0, 3).is_file()  # nothing checkpointed is lost
    procs[1].wait(timeout=30)

    # both hosts resume the whole run to its end; they agree on the newest iteration both hold
    logs = [tmp_path / f"host{r}_end.log" for r in (0, 1)]
    procs = [start_host(hosts[r], r, resume, env, logs[r]) for r in (0, 1)]
    assert wait_all(procs, logs, 400) == [0, 0], [log.read_text()[-3000:] for log in logs]
    status = json.loads((host0 / "status.json").read_text())
    assert status["done"] is True and status["global_step"] >= 320
    assert_same(ckpt(host0, status["iteration"]), ckpt(host1, status["iteration"]))


def test_rendezvous_timeout_names_the_missing_host(tmp_path, ros_env, hosts, demos):
    cfg = config(tmp_path / "run.yaml", demos)
    env = {**ros_env, "OMP_NUM_THREADS": "1"}
    args = ["--config", str(cfg), "--nnodes", "2", "--steps", "64", "--rendezvous-timeout-s", "3"]
    for rank, missing in ((0, "node 1 of 2 did not join"), (1, "the master host 10.231.0.1:29500 (node 0)")):
        log = tmp_path / f"alone{rank}.log"
        p = start_host(hosts[rank], rank, [*args, "--out", str(tmp_path / f"alone{rank}")], env, log)
        assert wait_all([p], [log], 120) == [4]
        lines = [line for line in log.read_text().splitlines() if "rendezvous failed" in line]
        assert len(lines) == 1 and missing in lines[0], log.read_text()


def test_multihost_flags_are_checked_before_anything_starts(tmp_path, ros_env):
    cases = [
        (["--nnodes", "2"], "invalid master_addr '': with nnodes=2 expected the address of host 0"),
        (["--nnodes", "2", "--master-addr", "127.0.0.1"], "not a loopback address"),
        (["--nnodes", "2", "--node-rank", "2", "--master-addr", "10.0.0.1"], "node_rank"),
        (["--ros-discovery", "world"], "ros_discovery"),
    ]
    for flags, text in cases:
        res = subprocess.run(
            [sys.executable, str(RUN_SYSTEM), *flags, "--out", str(tmp_path / "x")],
            cwd=REPO, env=ros_env, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert res.returncode == 2 and text in res.stderr, (flags, res.stderr)
        assert not (tmp_path / "x").exists()


def test_torchrun_environment_stands_in_for_the_flags():
    from rm_discriminator.system.multihost import torchrun_values
    from rm_msgs_py.errors import ConfigError

    env = {"TORCHELASTIC_RUN_ID": "x", "GROUP_RANK": "1", "WORLD_SIZE": "3", "LOCAL_WORLD_SIZE": "1",
           "MASTER_ADDR": "10.0.0.1", "MASTER_PORT": "29400"}  # fmt: skip
    assert torchrun_values(env) == {
        "nnodes": 3,
        "node_rank": 1,
        "master_addr": "10.0.0.1",
        "master_port": 29400,
    }
    assert torchrun_values({"MASTER_ADDR": "10.0.0.1"}) == {}
    with pytest.raises(ConfigError, match="expected 1"):
        torchrun_values({**env, "LOCAL_WORLD_SIZE": "2"})
