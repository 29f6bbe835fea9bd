"""The paper's figures and tables from run folders: ``python -m rm_discriminator.experiments.report RUNS... --out DIR``.

Reads every run folder found under the given paths (a folder holding ``metrics.jsonl`` or ``metrics.csv``,
e.g. a sweep's ``DIR/<env>/<variant>/k<k>/seed<s>`` or a single ``runs/<name>/``), groups the runs by
environment, k and method (the variant, plus the sweep's tag for studies such as time-misaligned demos), and
writes to ``--out``:

- ``curves_<env>_k<k>.png``: the learning curves, mean true return across seeds vs environment steps with a
  +/- one standard deviation envelope, one colour per method (the paper's figures);
- ``ccdf_<env>_k<k>.png``: the empirical CCDF of the pooled returns of each method (``rm_discriminator.experiments.ccdf``);
- ``evaluation_<env>_k<k>.png``: where runs have clean evaluation records (``evaluate --record``) of two or more
  checkpoints, their mean return against the environment step, one line per run;
- ``probe_<env>_k<k>.png``: the same for the offset probe's records (``evaluate --target-x``): mean |x - x*|;
- ``summary.md``: the "area under CCDF" table per method x environment in the paper's layout (one table per k),
  the details behind it (seeds, step budget, final return), and the robustness results when evaluation
  records (``evaluations/*.json`` written by ``rm_discriminator.experiments.evaluate --record``) exist;
- ``summary.json``: the same numbers, machine-readable.

The returns are the run's evaluation returns (``--metric``, default: the first of :data:`RETURN_KEYS` the run
logged), at the environment step of the same metrics row (the first of :data:`STEP_KEYS`). The pooled returns
and the step budget of a table are defined in ``rm_discriminator.experiments.ccdf`` and docs/evaluation.md (The CCDF and the area under it: definitions).
"""

from __future__ import annotations

import csv
import json
import math
import re
import sys
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from rm_discriminator.experiments.ccdf import area_under_ccdf, common_step_budget, pool_returns
from rm_msgs_py import run_folder
from rm_msgs_py.config import check_range, parse_args
from rm_msgs_py.errors import ConfigError

METRICS_FILES = (run_folder.METRICS_JSONL, run_folder.METRICS_CSV)
"""A folder holding one of these is a run folder (JSONL preferred when both exist)."""

RETURN_KEYS = (
    "charts/eval_return",
    "charts/eval_return_mean",
    "eval/return_mean",
    "charts/episode_return",
    "charts/true_return",
)
"""Metric keys of the true return, in order of preference: the evaluation return (mean action, fresh envs)
when the run logged one, else the mean true return of the recent
training episodes (``charts/episode_return``, what the learner node logs every iteration)."""

STEP_KEYS = ("charts/global_step", "charts/env_steps", "env_steps", "global_step", "step", "steps")
"""Keys of the environment step of a metrics row, in order of preference (``charts/global_step``: all learners
of the run together, as the learner node writes it)."""

CONFIG_FILES = ("sweep_run.json", "run_config.yaml", "config.yaml", "run.yaml", "config.json", "run.json")
"""Files of a run folder that may hold the run's identity (env, variant, k, seed, tag), first found wins:
``sweep_run.json`` (written by rm_discriminator.experiments.sweep, has the study tag), ``run_config.yaml`` (run_system.py), ``run.yaml``
(rm_discriminator.experiments.rl)."""

METHOD_ORDER = ("baseline", "rm-l-l", "rm-l-nl", "rm-nl-nl")
"""Row order of the tables (the paper's); other methods follow alphabetically."""

METHOD_NAMES = {
    "baseline": "Baseline",
    "rm-l-l": "RM-L-L (ours)",
    "rm-l-nl": "RM-L-NL (ours)",
    "rm-nl-nl": "RM-NL-NL (ours)",
}
"""Display names of the paper's methods."""

_SWEEP_LAYOUT = re.compile(r"(?P<env>[^/]+-v\d+)/(?P<method>[^/]+)/k(?P<k>\d+)/seed(?P<seed>\d+)$")
_RUN_NAME = re.compile(r"^(?P<env>.+?-v\d+)-(?P<method>.+)-k(?P<k>\d+)-s(?P<seed>\d+)(-.*)?$")


class ReportError(ValueError):
    """Run folders that cannot be read or reported (no metrics, no returns, unknown layout)."""


@dataclass
class RunRecord:
    """One run's learning curve and identity."""

    path: Path
    """The run folder."""
    env: str
    """Environment id."""
    method: str
    """Variant name, with ``+tag`` for a study (e.g. ``rm-nl-nl+offset2``)."""
    k: int
    """Stacked frames."""
    seed: int
    """The run's seed."""
    steps: np.ndarray
    """Environment step of every evaluation point (ascending)."""
    returns: np.ndarray
    """True return at every evaluation point."""
    metric: str
    """The metrics key the returns were read from."""
    evaluations: list[dict[str, Any]] = field(default_factory=list)
    """Evaluation records (``evaluations/*.json``) of this run, e.g. under occlusion."""


# ------------------------------------------------------------------------------------------------ reading
def find_run_dirs(paths: Iterable[str | Path]) -> list[Path]:
    """Every run folder at or under ``paths`` (sorted, unique)."""
    found: set[Path] = set()
    for p in map(Path, paths):
        if not p.exists():
            raise ReportError(f"no such run folder {str(p)!r}: expected a run folder or a folder of runs")
        for name in METRICS_FILES:
            if (p / name).is_file():
                found.add(p.resolve())
            found.update(f.parent.resolve() for f in p.rglob(name))
    return sorted(found)


def read_metrics(run_dir: Path) -> list[dict[str, Any]]:
    """The metrics rows of a run (``metrics.jsonl``: one JSON object per line; ``metrics.csv``: a header row).

    A truncated last line (a run killed mid-write) is ignored; any other bad line is an error.
    """
    jsonl, csv_path = run_dir / METRICS_FILES[0], run_dir / METRICS_FILES[1]
    if jsonl.is_file():
        rows = []
        lines = jsonl.read_text().splitlines()
        for i, line in enumerate(lines):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError as exc:
                if i == len(lines) - 1:
                    break  # partial last line of an interrupted run
                raise ReportError(
                    f"{jsonl}:{i + 1}: not a JSON object ({exc.msg}): expected one JSON object per line"
                ) from None
            if isinstance(row, dict):
                rows.append(row)
        return rows
    if csv_path.is_file():
        with csv_path.open(newline="") as fh:
            return [{k: _number(v) for k, v in row.items() if k is not None} for row in csv.DictReader(fh)]
    raise ReportError(f"{run_dir}: no {' or '.join(METRICS_FILES)}: expected a run folder of run_system.py")


def _number(v: Any) -> Any:
    if isinstance(v, str):
        try:
            return float(v)
        except ValueError:
            return v
    return v


def _finite(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(float(v))


def learning_curve(
    rows: Sequence[dict[str, Any]], metric: str | None = None
) -> tuple[np.ndarray, np.ndarray, str]:
    """``(steps, returns, key)`` of the rows that have both a step and the return ``metric``.

    ``metric`` None: the first of :data:`RETURN_KEYS` present in any row. Steps are sorted; a repeated step
    (a resumed run logging the same point again) keeps its last value.
    """
    keys = [metric] if metric else list(RETURN_KEYS)
    for key in keys:
        points: dict[float, float] = {}
        for row in rows:
            step = next((row[s] for s in STEP_KEYS if s in row and _finite(row[s])), None)
            if step is not None and key in row and _finite(row[key]):
                points[float(step)] = float(row[key])
        if points:
            steps = np.array(sorted(points))
            return steps, np.array([points[s] for s in steps]), key
    raise ReportError(
        f"no return metric {' / '.join(keys)} with a step ({' / '.join(STEP_KEYS)}) in the metrics: expected rows "
        'such as {"charts/global_step": 2048, "charts/eval_return": 512.3}; pass --metric KEY for another key'
    )


def read_run_identity(run_dir: Path) -> dict[str, Any]:
    """env, method, k, seed of a run: from its configuration file if any, else from the folder layout."""
    ident: dict[str, Any] = {}
    for name in CONFIG_FILES:
        f = run_dir / name
        if f.is_file():
            data = json.loads(f.read_text()) if f.suffix == ".json" else _yaml(f)
            if isinstance(data, dict):
                data = data.get("run", data) if isinstance(data.get("run"), dict) else data
                for key in ("env", "variant", "k", "seed", "tag"):
                    if key in data and data[key] not in (None, ""):
                        ident[key] = data[key]
            break
    rel = run_dir.as_posix()
    m = _SWEEP_LAYOUT.search(rel) or _RUN_NAME.match(run_dir.name)
    if m:
        ident.setdefault("env", m["env"])
        ident.setdefault("variant", m["method"])
        ident.setdefault("k", int(m["k"]))
        ident.setdefault("seed", int(m["seed"]))
    missing = [k for k in ("env", "variant", "k", "seed") if k not in ident]
    if missing:
        raise ReportError(
            f"{run_dir}: cannot tell the run's {', '.join(missing)}: expected a config file ({', '.join(CONFIG_FILES)}) "
            "or a folder laid out as <env>/<variant>/k<k>/seed<s> or named <env>-<variant>-k<k>-s<seed>-<time>"
        )
    method = str(ident["variant"])
    tag = str(ident.get("tag", "") or "")
    reward = _reward_mode(run_dir)
    if reward != "gail" and f"{reward}-reward" not in tag:
        tag = "-".join(t for t in (tag, f"{reward}-reward") if t)
    if tag and not method.endswith("+" + tag):
        method = f"{method}+{tag}"
    return {"env": str(ident["env"]), "method": method, "k": int(ident["k"]), "seed": int(ident["seed"])}


def _reward_mode(run_dir: Path) -> str:
    """The learner's reward mode of a run_system.py run (``algo: {reward_mode: ...}``; ``learner:`` in the files of
    earlier versions); gail by default.

    Runs with another reward (the constant-reward survival-bias control) are their own method in the report.
    """
    f = run_dir / run_folder.RUN_CONFIG
    if not f.is_file():
        return "gail"
    data = _yaml(f)
    for section in ("algo", "learner"):
        values = data.get(section) if isinstance(data, dict) else None
        mode = values.get("reward_mode") if isinstance(values, dict) else None
        if mode:
            return str(mode)
    return "gail"


def _yaml(path: Path) -> Any:
    return yaml.safe_load(path.read_text())


def read_evaluations(run_dir: Path) -> list[dict[str, Any]]:
    """The evaluation records of a run (``evaluations/*.json`` from ``rm_discriminator.experiments.evaluate --record``)."""
    out = []
    for f in sorted((run_dir / run_folder.EVALUATIONS).glob("*.json")):
        try:
            rec = json.loads(f.read_text())
        except json.JSONDecodeError as exc:
            raise ReportError(
                f"{f}: not JSON ({exc.msg}): expected a record of rm_discriminator.experiments.evaluate"
            ) from None
        if isinstance(rec, dict) and "mean_return" in rec:
            out.append(rec)
    return out


def load_run(run_dir: Path, metric: str | None = None) -> RunRecord:
    """Read one run folder."""
    ident = read_run_identity(run_dir)
    steps, returns, key = learning_curve(read_metrics(run_dir), metric)
    return RunRecord(
        run_dir, steps=steps, returns=returns, metric=key, evaluations=read_evaluations(run_dir), **ident
    )


# ------------------------------------------------------------------------------------------------ analysis
def group_runs(runs: Sequence[RunRecord]) -> dict[tuple[str, int], dict[str, list[RunRecord]]]:
    """``{(env, k): {method: [runs sorted by seed]}}``."""
    groups: dict[tuple[str, int], dict[str, list[RunRecord]]] = defaultdict(lambda: defaultdict(list))
    for r in runs:
        groups[(r.env, r.k)][r.method].append(r)
    return {
        key: {
            m: sorted(rs, key=lambda r: r.seed)
            for m, rs in sorted(methods.items(), key=lambda kv: method_key(kv[0]))
        }
        for key, methods in sorted(groups.items())
    }


def method_key(method: str) -> tuple[int, str]:
    """Sort key: the paper's order first, then the rest alphabetically (a tagged variant after its base)."""
    base = method.split("+", 1)[0]
    rank = METHOD_ORDER.index(base) if base in METHOD_ORDER else len(METHOD_ORDER)
    return (rank, method)


def method_name(method: str) -> str:
    """Display name: ``rm-nl-nl`` -> ``RM-NL-NL (ours)``; a tag is kept (``RM-NL-NL (ours) +offset2``)."""
    base, _, tag = method.partition("+")
    name = METHOD_NAMES.get(base, base)
    return f"{name} +{tag}" if tag else name


def mean_std_curve(runs: Sequence[RunRecord], budget: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(steps, mean, std)`` across seeds on the union of their evaluation steps up to ``budget``.

    Each seed's curve is linearly interpolated at steps it did not evaluate at (seeds normally share their
    evaluation steps, then nothing is interpolated); std is the population std across seeds (0 for one seed).
    """
    grid = np.unique(np.concatenate([r.steps[r.steps <= budget] for r in runs]))
    ys = np.stack([np.interp(grid, r.steps, r.returns) for r in runs])  # (seeds, points)
    return grid, ys.mean(axis=0), ys.std(axis=0)


def summarize(
    groups: dict[tuple[str, int], dict[str, list[RunRecord]]], step_budget: float = 0.0
) -> list[dict[str, Any]]:
    """One row per (env, k, method): seeds, budget, area under the CCDF, final return mean/std."""
    rows = []
    for (env, k), methods in groups.items():
        common = common_step_budget([r.steps for rs in methods.values() for r in rs])
        budget = min(common, step_budget) if step_budget > 0 else common
        for method, rs in methods.items():
            pooled = pool_returns([(r.steps, r.returns) for r in rs], step_budget=budget)
            area = area_under_ccdf(pooled)
            finals = np.array([np.interp(budget, r.steps, r.returns) for r in rs])
            rows.append(
                {
                    "env": env,
                    "k": k,
                    "method": method,
                    "seeds": [r.seed for r in rs],
                    "step_budget": budget,
                    "evaluation_points": int(pooled.size),
                    "area_under_ccdf": area["area"],
                    "area_normalized": area["area_normalized"],
                    "final_return_mean": float(finals.mean()),
                    "final_return_std": float(finals.std()),
                    "metric": sorted({r.metric for r in rs}),
                }
            )
    return rows


def robustness_rows(runs: Sequence[RunRecord]) -> list[dict[str, Any]]:
    """Each run's last evaluation per condition (the record of its latest checkpoint; of two at that step the one
    with more episodes), grouped by (env, k, method, condition) and averaged over the runs."""
    acc: dict[tuple[str, int, str, str], list[float]] = defaultdict(list)
    for r in runs:
        by_condition: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for ev in r.evaluations:
            by_condition[condition_label(ev)].append(ev)
        for cond, records in by_condition.items():
            per_step = one_record_per_step(records)
            acc[(r.env, r.k, r.method, cond)].append(float(per_step[max(per_step)]["mean_return"]))
    rows = []
    for (env, k, method, cond), vals in sorted(
        acc.items(), key=lambda kv: (kv[0][0], kv[0][1], method_key(kv[0][2]), kv[0][3])
    ):
        v = np.array(vals)
        rows.append(
            {
                "env": env,
                "k": k,
                "method": method,
                "condition": cond,
                "runs": int(v.size),
                "mean_return": float(v.mean()),
                "std_return": float(v.std()),
            }
        )
    return rows


@dataclass(frozen=True)
class EvaluationCurve:
    """How one key of the evaluation records is reported along a run."""

    prefix: str
    """File name prefix of its figure: ``<prefix>_<env>_k<k>.png``, and its key in summary.json."""
    column: str
    """Its column heading in summary.md."""
    section: str
    """Its section heading in summary.md."""
    ylabel: str
    """The figure's y-axis label."""
    title: str
    """The figure's title after ``<env>, k=<k>:``."""
    digits: int
    """Decimals of its values in summary.md."""
    y_from_zero: bool
    """Start the figure's y axis at 0 (a distance)."""


EVALUATION_CURVES = {
    "mean_return": EvaluationCurve(
        "evaluation",
        "mean return",
        "Evaluation return (clean evaluation records, mean action)",
        "mean return of the evaluation episodes (mean action)",
        "evaluation return",
        1,
        False,
    ),
    "mean_abs_offset": EvaluationCurve(
        "probe",
        "mean \\|x - x*\\| (m)",
        "Offset probe (evaluation records with --target-x)",
        "mean |x - x*| of the evaluation episodes (m)",
        "the offset probe",
        3,
        True,
    ),
}
"""The curves drawn from evaluation records, by record key."""


def evaluation_curve(run: RunRecord, key: str = "mean_return") -> tuple[np.ndarray, np.ndarray]:
    """``(steps, values)`` of ``key`` in a run's clean evaluation records (``rm_discriminator.experiments.evaluate
    --record``; ``mean_abs_offset`` for the offset probe's ``--target-x``), ascending in step; of two records of
    one step the one with more episodes. Empty arrays when the run has none."""
    clean = [
        ev
        for ev in run.evaluations
        if condition_label(ev) == "clean" and _finite(ev.get("global_step")) and _finite(ev.get(key))
    ]
    per_step = one_record_per_step(clean)
    steps = np.array(sorted(per_step), dtype=float)
    return steps, np.array([float(per_step[s][key]) for s in steps], dtype=float)


def one_record_per_step(records: Iterable[dict[str, Any]]) -> dict[float, dict[str, Any]]:
    """The evaluation records by their checkpoint's step (-inf where a record has none); of two at one step the
    one with more episodes."""
    out: dict[float, dict[str, Any]] = {}
    for ev in records:
        step = float(ev["global_step"]) if _finite(ev.get("global_step")) else -math.inf
        if step not in out or _episodes(ev) > _episodes(out[step]):
            out[step] = ev
    return out


def _episodes(record: dict[str, Any]) -> int:
    return int(record["episodes"]) if _finite(record.get("episodes")) else 0


def condition_label(record: dict[str, Any]) -> str:
    """``clean`` or ``occlusion period=P duration=D size=S`` (+ ``sampled`` for stochastic evaluation)."""
    occ = record.get("occlusion")
    label = "clean"
    if isinstance(occ, dict) and occ:
        label = "occlusion " + " ".join(f"{k}={occ[k]}" for k in ("period", "duration", "size") if k in occ)
    if record.get("sample"):
        label += " sampled"
    return label


# ------------------------------------------------------------------------------------------------ markdown
def area_table(rows: Sequence[dict[str, Any]], k: int) -> list[str]:
    """Markdown lines of the paper's table for one k: Method | area under CCDF for each environment."""
    sel = [r for r in rows if r["k"] == k]
    envs = sorted({r["env"] for r in sel})
    methods = sorted({r["method"] for r in sel}, key=method_key)
    cell = {(r["method"], r["env"]): r["area_under_ccdf"] for r in sel}
    best = {e: max(v for (m, e2), v in cell.items() if e2 == e) for e in envs}
    lines = [
        f"| Method | {' | '.join(f'area under CCDF, {e}' for e in envs)} |",
        "|" + " --- |" * (len(envs) + 1),
    ]
    for m in methods:
        cells = []
        for e in envs:
            v = cell.get((m, e))
            cells.append(
                "" if v is None else (f"**{v:,.0f}**" if v == best[e] and len(methods) > 1 else f"{v:,.0f}")
            )
        lines.append(f"| {method_name(m)} | {' | '.join(cells)} |")
    return lines


def write_summary(
    runs: Sequence[RunRecord], out: Path, step_budget: float = 0.0, attention: bool = True
) -> dict[str, Any]:
    """Plots + summary.md + summary.json into ``out``; returns the summary dict."""
    # matplotlib, torch, MuJoCo: the one place this command imports them
    from rm_discriminator.experiments import report_plots

    report_plots.use_file_backend()
    out.mkdir(parents=True, exist_ok=True)
    groups = group_runs(runs)
    rows = summarize(groups, step_budget)
    plots = []
    for (env, k), methods in groups.items():
        budget = next(r["step_budget"] for r in rows if r["env"] == env and r["k"] == k)
        for kind, fn in (("curves", report_plots.plot_curves), ("ccdf", report_plots.plot_ccdf)):
            path = out / f"{kind}_{env}_k{k}.png"
            fn(env, k, methods, budget, path)
            plots.append(path.name)
        for key, curve in EVALUATION_CURVES.items():
            if any(evaluation_curve(r, key)[0].size >= 2 for rs in methods.values() for r in rs):
                path = out / f"{curve.prefix}_{env}_k{k}.png"
                report_plots.plot_evaluation_curve(env, k, methods, key, path)
                plots.append(path.name)
    if attention:  # one figure per run that kept checkpoints of relational networks
        for i, r in enumerate(runs):
            path = out / f"attention_{i:03d}_{r.path.name}.png"
            if report_plots.plot_attention(r, path):
                plots.append(path.name)
    robust = robustness_rows(runs)
    md = ["# Relational Mimic: results", ""]
    md += [
        f"{len(runs)} runs. Returns: the true return at each evaluation point of each run (metrics key "
        f"{', '.join(sorted({r.metric for r in runs}))}). Area under the CCDF: the sum of the pooled returns of all "
        "seeds and evaluation points up to the table's step budget (the area under the unnormalised survival "
        "function from 0; see the repository's docs/evaluation.md, section 'The CCDF and the area under it: "
        "definitions'). Best per environment in bold.",
        "",
    ]
    for k in sorted({r["k"] for r in rows}):
        md += [f"## Area under CCDF, k={k}", ""] + area_table(rows, k) + [""]
    md += [
        "## Details",
        "",
        "| env | k | method | seeds | step budget | points | area | area / N | final return |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        md.append(
            f"| {r['env']} | {r['k']} | {method_name(r['method'])} | {len(r['seeds'])} | {r['step_budget']:,.0f} | "
            f"{r['evaluation_points']} | {r['area_under_ccdf']:,.0f} | {r['area_normalized']:,.1f} | "
            f"{r['final_return_mean']:,.1f} +/- {r['final_return_std']:,.1f} |"
        )
    md.append("")
    if robust:
        md += [
            "## Robustness (evaluation records, mean over runs)",
            "",
            "| env | k | method | condition | runs | mean return |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for r in robust:
            md.append(
                f"| {r['env']} | {r['k']} | {method_name(r['method'])} | {r['condition']} | {r['runs']} | "
                f"{r['mean_return']:,.1f} +/- {r['std_return']:,.1f} |"
            )
        md.append("")
    curves: dict[str, list[dict[str, Any]]] = {}
    for key, curve in EVALUATION_CURVES.items():
        found = [(r, *evaluation_curve(r, key)) for r in runs]
        found = [(r, steps, values) for r, steps, values in found if steps.size >= 2]
        if not found:
            continue
        md += [f"## {curve.section}", "", f"| env | k | method | run | points | {curve.column} |"]
        md += ["| --- | --- | --- | --- | --- | --- |"]
        for r, steps, values in found:
            points = ", ".join(
                f"{v:.{curve.digits}f} at {s:,.0f}" for s, v in zip(steps, values, strict=True)
            )
            md.append(
                f"| {r.env} | {r.k} | {method_name(r.method)} | {r.path.name} | {steps.size} | {points} |"
            )
        md.append("")
        curves[curve.prefix] = [
            {"run": str(r.path), "steps": st.tolist(), key: v.tolist()} for r, st, v in found
        ]
    md += ["## Plots", ""] + [f"![{p}]({p})" for p in plots] + [""]
    (out / "summary.md").write_text("\n".join(md))
    summary = {
        "runs": [str(r.path) for r in runs],
        "table": rows,
        "robustness": robust,
        **{c.prefix: curves.get(c.prefix, []) for c in EVALUATION_CURVES.values()},
        "plots": plots,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


# ------------------------------------------------------------------------------------------------ CLI
@dataclass
class ReportConfig:
    """Plots and tables (learning curves, CCDF, area under CCDF) from run folders."""

    runs: tuple[str, ...] = ("runs",)
    """Run folders, or folders of run folders (searched recursively for metrics.jsonl / metrics.csv)."""
    out: str = "report"
    """Output folder for the PNG plots, summary.md and summary.json."""
    metric: str = ""
    """Metrics key of the true return to report; empty = the first of RETURN_KEYS each run logged."""
    step_budget: int = 0
    """Step budget B of the tables and plots; 0 (or more than every run reached) = the largest step every run of
    the table reached."""
    min_points: int = 1
    """Ignore runs with fewer evaluation points than this (e.g. a run that just started)."""
    attention: bool = True
    """Draw each run's attention maps at a few of its checkpoints (attention_<run>.png); --no-attention skips it."""

    def __post_init__(self) -> None:
        if not self.runs:
            raise ConfigError("invalid runs (): expected at least one run folder or folder of runs")
        check_range("min_points", self.min_points, 1)
        check_range("step_budget", self.step_budget, 0)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m rm_discriminator.experiments.report RUNS... --out DIR``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    positional = []
    while argv and not argv[0].startswith("-"):
        positional.append(argv.pop(0))
    if positional:
        argv = ["--runs", *positional, *argv]
    cfg = parse_args(ReportConfig, argv, prog="python -m rm_discriminator.experiments.report")
    try:
        dirs = find_run_dirs(cfg.runs)
        if not dirs:
            raise ReportError(
                f"no run folder under {', '.join(cfg.runs)}: expected folders holding metrics.jsonl or metrics.csv"
            )
        runs = [load_run(d, cfg.metric or None) for d in dirs]
        runs = [r for r in runs if r.steps.size >= cfg.min_points]
        if not runs:
            raise ReportError(f"no run has at least --min-points {cfg.min_points} evaluation points yet")
        summary = write_summary(runs, Path(cfg.out), cfg.step_budget, cfg.attention)
    except (ReportError, ValueError) as exc:
        print(f"report: error: {exc}", file=sys.stderr)
        return 2
    print(f"report: {len(runs)} runs -> {cfg.out}/summary.md ({len(summary['plots'])} plots)")
    print((Path(cfg.out) / "summary.md").read_text().split("## Details")[0])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
