"""bench/reward_probe.py: a tiny probe on InvertedPendulum runs, prints one row per report, and its JSON holds
every alpha group; bad --alphas fail with what was expected."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from rm_discriminator.experts.record import record_demos
from rm_sim.demos.record import RecordConfig

REPO = Path(__file__).resolve().parents[1]
ENV = "InvertedPendulum-v5"


def probe(*args: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(REPO / "bench" / "reward_probe.py"), *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=REPO)


def test_tiny_probe_reports_every_alpha_group(tmp_path):
    demos = tmp_path / "demos"
    record_demos(RecordConfig(env=ENV, out=str(demos), episodes=2, expert="shipped", seed=3, progress=False))
    common = ["--env", ENV, "--demos", str(demos), "--variant", "baseline", "--k", "2", "--threads", "1"]
    proc = probe(
        *common,
        "--alphas",
        "0,1",
        "--episodes",
        "2",
        "--max-steps",
        "20",
        "--updates",
        "4",
        "--every",
        "2",
        "--json",
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert sum(line.startswith("update ") for line in lines) == 2
    out = json.loads(lines[-1])
    assert [h["update"] for h in out["history"]] == [2, 4]
    assert set(out["history"][-1]["reward_by_alpha"]) == {"0.0", "1.0"}
    assert all(r > 0 for r in out["history"][-1]["reward_by_alpha"].values())  # -log(1 - D) > 0
    assert out["true_return_by_alpha"]["1.0"] >= 20  # the expert balances all 20 steps


def test_bad_alphas_fail_with_what_was_expected(tmp_path):
    proc = probe("--demos", str(tmp_path), "--alphas", "0.5,1")
    assert proc.returncode == 2 and "the first group must be 0" in proc.stderr
    proc = probe("--demos", str(tmp_path), "--alphas", "a,b")
    assert proc.returncode == 2 and "expected comma-separated numbers" in proc.stderr
