"""The sweep on a real Ray cluster: a local head started here (ray.init), the sweep submitting to it.

Two InvertedPendulum runs, each asking Ray for 2 cores of a 2-core head, so they run one after the other. The sweep
is interrupted (SIGINT) once the first run is complete and the second has a checkpoint; the same command then
keeps the complete run and resubmits the other with --resume, which continues it to the end.
Ray comes from requirements-cluster.txt (CI installs it).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.ros
STEPS = 320
"""Budget of each run: 10 iterations of 32 steps, so that the interruption lands in the middle of the second."""


def _ray():
    try:
        import ray
    except ImportError:
        pytest.fail("ray is not installed: pip install -r requirements-cluster.txt (CI installs it)")
    return ray


@pytest.fixture
def ray_head():
    ray = _ray()
    ray.init(
        num_cpus=2, num_gpus=0, include_dashboard=False, log_to_driver=False, object_store_memory=80 * 2**20
    )
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()


def test_resources_follow_the_run_flags(tmp_path):
    from rm_discriminator.experiments.sweep import SweepConfig, run_resources

    cfg = SweepConfig(launcher="ray", cores_per_learner=3)
    assert run_resources(cfg, ["--learners", "4", "--device", "cuda"]) == {"num_cpus": 12.0, "num_gpus": 1.0}
    run_yaml = tmp_path / "run.yaml"
    run_yaml.write_text(yaml.safe_dump({"learners": 2, "device": "cpu"}))
    cfg = SweepConfig(launcher="ray", run_config=str(run_yaml))
    assert run_resources(cfg, []) == {"num_cpus": 4.0, "num_gpus": 0.0}


def test_ray_sweep_resubmits_the_unfinished_run_after_an_interruption(tmp_path, ray_head, demos):
    run_yaml = tmp_path / "run.yaml"
    run_yaml.write_text(
        yaml.safe_dump({
            "demos": str(demos), "envs": 1, "checkpoint_every": 1, "device": "cpu",
            "learner": {"c_max": 32, "regrant_s": 3.0, "torch_threads": 1},
            "algo": {"t_max": 1, "d_max": 1, "disc_batch_size": 16}, "ppo": {"minibatch_size": 16},
        })
    )  # fmt: skip
    out = tmp_path / "sweep"
    cmd = [
        sys.executable, "-m", "rm_discriminator.experiments.sweep", "--launcher", "ray", "--ray-address", ray_head,
        "--variants", "baseline", "--envs", "InvertedPendulum-v5", "--seeds", "0..1", "--k", "4", "--demos", "4",
        "--steps", str(STEPS), "--run-config", str(run_yaml), "--out", str(out),
    ]  # fmt: skip
    first, second = (out / "InvertedPendulum-v5" / "baseline" / "k4" / f"seed{s}" for s in (0, 1))
    log1 = tmp_path / "sweep1.log"
    proc = subprocess.Popen(  # started with SIGINT ignored, as a background job of a script: Ctrl-C must still work
        cmd, cwd=tmp_path, stdout=log1.open("w"), stderr=subprocess.STDOUT,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )  # fmt: skip
    deadline = time.monotonic() + 400
    try:
        while not (_done(first) and list((second / "checkpoints").glob("*.safetensors"))):
            assert proc.poll() is None, log1.read_text()
            assert time.monotonic() < deadline, log1.read_text()
            time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=300) == 130, log1.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
    text = log1.read_text()
    assert "each run asks Ray for {'num_cpus': 2.0, 'num_gpus': 0.0}" in text
    assert "interrupted" in text
    interrupted_at = json.loads((second / "status.json").read_text())
    assert not interrupted_at["done"] and interrupted_at["global_step"] < STEPS

    again = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=400)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "2 runs in" in again.stdout and "1 complete, 1 to resume, 0 to start" in again.stdout
    assert "2/2 runs complete" in again.stdout
    log = (second / "sweep.log").read_text()
    assert "--resume" in log and "Ray task on" in log
    assert (first / "sweep.log").read_text().count("$ ") == 1  # the complete run was not submitted again
    assert _done(second)
    iterations = [
        json.loads(line)["charts/iteration"] for line in (second / "metrics.jsonl").read_text().splitlines()
    ]
    assert iterations == list(range(1, len(iterations) + 1))  # continued where it stopped, not started over


def _done(folder: Path) -> bool:
    try:
        status = json.loads((folder / "status.json").read_text())
    except (OSError, ValueError):
        return False
    return bool(status.get("done")) and status.get("global_step", 0) >= STEPS
