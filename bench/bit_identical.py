"""Is a fixed-seed run unchanged by a code change? ``python bench/bit_identical.py --baseline-rev REV``.

Runs the same small, fixed-seed InvertedPendulum-v5 run (2 learner iterations, through ``run_system.py``) for the
current checkout and for revision ``REV`` (a ``git worktree`` of it in a temporary folder, its own ``src/*`` on
PYTHONPATH), both on demonstrations recorded once by ``REV`` (so both learn from the same files), and compares:

- ``metrics.jsonl`` row by row, field by field (exact float equality), except the wall-clock fields listed in
  :data:`NON_DETERMINISTIC` (times, rates, and what is computed from them);
- the final checkpoint's tensors, bit for bit (same names, dtypes, shapes and bytes), and its JSON metadata except
  wall-clock entries.

Prints ``IDENTICAL`` (exit 0) or the first differing fields (exit 1). About 2 to 4 minutes on 2 shared cores.
``--baseline-rev HEAD`` (the default) compares the checkout with its own last commit, which on a clean checkout is a
check of the run's determinism.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml
from safetensors import safe_open
from safetensors.numpy import load_file
from worktree import REPO, pythonpath, worktree

PROTOCOL_COUNTERS = (
    "charts/duplicate_actions",
    "charts/stale_transitions",
    "charts/quota_grants",
    "charts/unsynced_frames",
)
"""Counters of the lockstep protocol's repairs (printed when the runs differ: a repaired run may learn from other
transitions)."""

NON_DETERMINISTIC = (
    "time/*",  # wall-clock durations of the iteration's phases (time/ppo_s, ...)
    "*_per_s",  # throughputs (charts/steps_per_s, charts/learner_steps_per_s)
    "*_seconds",  # charts/learner_seconds
    "*_s",  # charts/wall_time_s and any other wall-clock time in seconds
    # monitoring only, from the simulator's /rm/w{w}/episode topic, which reaches the learner asynchronously to
    # its iterations: an episode that ends near the end of a rollout is counted in that iteration's row or in the
    # next one's, depending on delivery timing (the learned state never reads them)
    "charts/episodes",
    "charts/episode_return",
    "charts/episode_length",
    # counters of the lockstep protocol's repairs, which depend on timing: a frame the simulator republishes after
    # action_timeout_s gets a second, identical action (duplicate_actions); stalls, grants and unsynced frames
    # likewise. When one changes what is learned, the losses and the checkpoint's tensors show it.
    *PROTOCOL_COUNTERS,
)
"""Metric (and checkpoint metadata) keys that do not follow from the seed: not compared. Everything else is: the
losses, statistics, rewards, counters and every tensor of the learned state."""

SETTINGS = {
    "env": "InvertedPendulum-v5",
    "variant": "rm-nl-nl",
    "k": 4,
    "num_demos": 2,
    "steps": 128,  # 2 iterations of c_max = 64
    "seed": 3,
    "envs": 1,
    "checkpoint_every": 1,
    "progress": False,
    "device": "cpu",
    "learner": {"c_max": 64, "torch_threads": 1},
    "policy": {"torch_threads": 1},
    "algo": {"t_max": 1, "d_max": 1, "disc_batch_size": 16},
    "ppo": {"minibatch_size": 32},
}
"""The run both revisions make (a run_system.py --config file)."""


def skipped(key: str) -> bool:
    return any(fnmatch.fnmatch(key, pattern) for pattern in NON_DETERMINISTIC)


def env_for(checkout: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = pythonpath(checkout)
    env["PYTHONHASHSEED"] = "0"
    return env


def run(cmd: list[str], checkout: Path, log: Path, timeout: float) -> None:
    with open(log, "w") as out:
        res = subprocess.run(cmd, cwd=checkout, env=env_for(checkout), stdout=out, stderr=subprocess.STDOUT,
                             timeout=timeout)  # fmt: skip
    if res.returncode != 0:
        tail = log.read_text()[-3000:]
        raise SystemExit(f"bit_identical: `{' '.join(cmd)}` in {checkout} failed ({res.returncode}):\n{tail}")


def make_run(checkout: Path, config: Path, out: Path) -> None:
    run([sys.executable, str(checkout / "run_system.py"), "--config", str(config), "--out", str(out)],
        checkout, out.parent / f"{out.name}.log", timeout=900)  # fmt: skip


def rows(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]


def same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b


def compare_metrics(base: list[dict], new: list[dict]) -> list[str]:
    diffs = []
    if len(base) != len(new):
        diffs.append(f"metrics.jsonl: {len(base)} rows in the baseline, {len(new)} now")
    for i, (rb, rn) in enumerate(zip(base, new)):
        keys_b = {k for k in rb if not skipped(k)}
        keys_n = {k for k in rn if not skipped(k)}
        if keys_b != keys_n:
            diffs.append(f"metrics row {i + 1}: fields only in the baseline {sorted(keys_b - keys_n)}, "
                         f"only now {sorted(keys_n - keys_b)}")  # fmt: skip
        for k in sorted(keys_b & keys_n):
            if not same(rb[k], rn[k]):
                diffs.append(f"metrics row {i + 1} {k}: baseline {rb[k]!r}, now {rn[k]!r}")
    return diffs


def final_checkpoint(run_dir: Path) -> Path:
    found = sorted((run_dir / "checkpoints").glob("iter_*.safetensors"))
    if not found:
        raise SystemExit(f"bit_identical: no checkpoints/iter_*.safetensors in {run_dir}")
    return found[-1]


def _meta_leaves(obj, prefix: str = ""):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _meta_leaves(v, f"{prefix}{k}/" if isinstance(v, dict) else f"{prefix}{k}")
    else:
        yield prefix, obj


def _metadata(path: Path) -> dict:
    """The checkpoint's JSON metadata (safetensors header entries, each JSON-decoded where it is JSON)."""
    with safe_open(str(path), "np") as f:
        raw = f.metadata() or {}
    out = {}
    for k, v in raw.items():
        try:
            out[k] = json.loads(v)
        except ValueError:
            out[k] = v
    return out


def compare_checkpoints(base: Path, new: Path) -> list[str]:
    diffs = []
    if base.name != new.name:
        diffs.append(f"final checkpoint: baseline {base.name}, now {new.name}")
    tb, tn = load_file(str(base)), load_file(str(new))
    if set(tb) != set(tn):
        diffs.append(f"checkpoint tensors only in the baseline {sorted(set(tb) - set(tn))[:10]}, "
                     f"only now {sorted(set(tn) - set(tb))[:10]}")  # fmt: skip
    for name in sorted(set(tb) & set(tn)):
        a, b = tb[name], tn[name]
        if a.dtype != b.dtype or a.shape != b.shape:
            diffs.append(
                f"checkpoint tensor {name}: baseline {a.dtype}{list(a.shape)}, now {b.dtype}{list(b.shape)}"
            )
        elif a.tobytes() != b.tobytes():
            diffs.append(f"checkpoint tensor {name}: {int((a != b).sum())} of {a.size} values differ")
    mb = dict(_meta_leaves(_metadata(base)))
    mn = dict(_meta_leaves(_metadata(new)))
    for k in sorted(set(mb) | set(mn)):
        if skipped(k) or "run_dir" in k or "path" in k:
            continue
        if not same(mb.get(k), mn.get(k)):
            diffs.append(f"checkpoint metadata {k}: baseline {mb.get(k)!r}, now {mn.get(k)!r}")
    return diffs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline-rev", default="HEAD", help="git revision to compare with (default: HEAD)")
    parser.add_argument(
        "--keep", action="store_true", help="keep the temporary folder (runs, logs) and print it"
    )
    args = parser.parse_args(argv)

    if not (REPO / ".venv").exists():
        raise SystemExit("bit_identical: no .venv in the checkout; run ./setup.sh first")
    tmp = Path(tempfile.mkdtemp(prefix="bit_identical-"))
    try:
        # the baseline runs in this checkout's environment as it is (a link): run_system.py never sets one up there
        with worktree(args.baseline_rev) as base:
            demos = tmp / "demos"
            run([sys.executable, "-m", "rm_sim.demos", "record", "--env", SETTINGS["env"], "--episodes", "2",
                 "--expert", "random", "--seed", "0", "--out", str(demos), "--no-progress"],
                base, tmp / "demos.log", timeout=300)  # fmt: skip
            config = tmp / "run.yaml"
            config.write_text(yaml.safe_dump({**SETTINGS, "demos": str(demos)}))
            print(f"bit_identical: baseline {args.baseline_rev} vs the checkout {REPO}", flush=True)
            make_run(base, config, tmp / "run_baseline")
            make_run(REPO, config, tmp / "run_now")
            got = rows(tmp / "run_now")
            diffs = compare_metrics(rows(tmp / "run_baseline"), got)
            n_rows, n_fields = len(got), sum(1 for r in got for k in r if not skipped(k))
            n_tensors = len(load_file(str(final_checkpoint(tmp / "run_now"))))
            repairs = {
                name: [{k: r.get(k) for k in PROTOCOL_COUNTERS} for r in rows(tmp / f"run_{name}")]
                for name in ("baseline", "now")
            }
            diffs += compare_checkpoints(
                final_checkpoint(tmp / "run_baseline"), final_checkpoint(tmp / "run_now")
            )
    finally:
        if args.keep:
            print(f"bit_identical: kept {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    if diffs:
        print(f"DIFFERENT ({len(diffs)} differences; the first ones):")
        for line in diffs[:20]:
            print(f"  {line}")
        # a run whose start or steps the lockstep protocol had to repair (timing) differs from one that did not
        print(f"the protocol's repairs per row (timing-dependent, not compared): {repairs}")
        return 1
    print(f"IDENTICAL ({n_fields} metric values in {n_rows} rows, {n_tensors} checkpoint tensors)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
