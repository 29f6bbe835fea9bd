"""The run folder on disk: its layout, atomic writes, the readers of metrics and status, and checkpoint files.

The on-disk contract beside the wire contract (``rm_msgs_py.topics``): every module that writes or reads a run
folder (the orchestrator, the learner node, evaluation, sweeps, reports, plain RL, the policy's deploy mode) names
its files through this module, so the layout lives in one place::

    <run>/run_config.yaml             the run's configuration (``--resume`` reads it)
    <run>/status.json                 progress of worker 0; ``done: true`` when the budget is spent
    <run>/metrics.jsonl, metrics.csv  one row per learner iteration (JSON lines; CSV rewritten from them)
    <run>/checkpoints/iter_<7 digits>.safetensors   the learner's state, the last KEEP_CHECKPOINTS kept
    <run>/params/<node>_w<w>.yaml     ROS parameter files of the nodes
    <run>/logs/, tensorboard/, plots/, evaluations/, pids.json, workers/w<w>/ (worker w > 0), node<r>/ (host r > 0)

A checkpoint is ONE safetensors file: the tensors, and JSON in the header metadata under ``rm_checkpoint``
(written to a temporary file, fsync-ed, renamed over the target: a reader sees the old file or the new one).
Nothing is ever unpickled. This module imports neither torch nor rclpy at import time.
"""

from __future__ import annotations

import json
import os
import struct
import tempfile
from pathlib import Path
from typing import Any

RUN_CONFIG = "run_config.yaml"
STATUS = "status.json"
METRICS_JSONL = "metrics.jsonl"
METRICS_CSV = "metrics.csv"
CHECKPOINTS = "checkpoints"
PARAMS = "params"
LOGS = "logs"
TENSORBOARD = "tensorboard"
PLOTS = "plots"
EVALUATIONS = "evaluations"
PIDS = "pids.json"
LEARNING_CURVE = "learning_curve.png"

CHECKPOINT_GLOB = "iter_*.safetensors"
"""Checkpoint files of the learner in ``checkpoints/``."""
KEEP_CHECKPOINTS = 3
"""Checkpoints kept in ``checkpoints/`` (the oldest are deleted after each new one)."""
CHECKPOINT_FORMAT = "relational-mimic-learner/1"
"""Format tag stored in every checkpoint; a file with another tag is refused."""
CHECKPOINT_META_KEY = "rm_checkpoint"
"""The safetensors header metadata key holding a checkpoint's JSON part."""


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or does not fit the learner it is loaded into."""


# ------------------------------------------------------------------------------------------------ paths
def worker_dir(run_dir: str | Path, worker: int) -> Path:
    """Folder of worker ``worker``'s learner files: the run folder for worker 0, ``workers/w<w>/`` else."""
    return Path(run_dir) if worker == 0 else Path(run_dir) / "workers" / f"w{worker}"


def host_dir(run_dir: str | Path, node_rank: int) -> Path:
    """Where host ``node_rank`` keeps its files: the run folder on host 0, ``node<r>/`` on host r > 0."""
    return Path(run_dir) if node_rank == 0 else Path(run_dir) / f"node{node_rank}"


def params_path(run_dir: str | Path, name: str) -> Path:
    """``params/<name>.yaml``: a ROS parameter file of the run."""
    return Path(run_dir) / PARAMS / f"{name}.yaml"


def log_path(run_dir: str | Path, name: str) -> Path:
    """``logs/<name>.log``: the output of one process of the run."""
    return Path(run_dir) / LOGS / f"{name}.log"


# ------------------------------------------------------------------------------------------------ writes
def atomic_write(path: str | Path, text: str) -> None:
    """Replace ``path`` by ``text`` atomically (a temporary file beside it, then ``os.replace``)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _fsync_dir(folder: Path) -> None:
    try:
        dir_fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


# ------------------------------------------------------------------------------------------------ readers
def read_jsonl(path: str | Path) -> list[dict[str, Any]]:
    """Rows of a JSON-lines file such as ``metrics.jsonl``; lines that are not JSON (a torn last line of a killed
    process) are skipped; a missing file has no rows."""
    path = Path(path)
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except ValueError:
            continue
    return rows


def read_status(path: str | Path) -> dict[str, Any] | None:
    """The JSON object of a ``status.json`` file, or None when it is missing, torn or not an object."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def status_step(path: str | Path) -> int:
    """``global_step`` of a ``status.json`` file (0 when there is none yet)."""
    try:
        return int((read_status(path) or {}).get("global_step", 0))
    except (TypeError, ValueError):
        return 0


# ------------------------------------------------------------------------------------------------ checkpoints
def checkpoint_path(folder: str | Path, iteration: int) -> Path:
    """The checkpoint file of ``iteration`` in ``folder``."""
    return Path(folder) / f"iter_{int(iteration):07d}.safetensors"


def checkpoint_iterations(folder: str | Path) -> list[int]:
    """Iterations of the checkpoints in ``folder``, ascending."""
    if not Path(folder).is_dir():
        return []
    return sorted(int(p.stem.split("_")[1]) for p in Path(folder).glob(CHECKPOINT_GLOB))


def latest_checkpoint(folder: str | Path) -> Path | None:
    """The checkpoint of the highest iteration in ``folder``, or None."""
    files = sorted(Path(folder).glob(CHECKPOINT_GLOB)) if Path(folder).is_dir() else []
    return files[-1] if files else None


def prune_checkpoints(folder: str | Path, keep: int = KEEP_CHECKPOINTS) -> None:
    """Delete all but the ``keep`` newest checkpoints in ``folder``."""
    for old in sorted(Path(folder).glob(CHECKPOINT_GLOB))[:-keep]:
        old.unlink(missing_ok=True)


def _safetensors_torch() -> tuple[Any, type[Exception]]:
    """``(safetensors.torch, SafetensorError)``, imported on first use: torch only for the one who reads or
    writes tensors."""
    from safetensors import SafetensorError
    from safetensors import torch as st

    return st, SafetensorError


def save_checkpoint(path: str | Path, tensors: dict[str, Any], meta: dict[str, Any]) -> Path:
    """Write torch ``tensors`` + JSON-serialisable ``meta`` to ``path`` atomically; returns the path."""
    save_file = _safetensors_torch()[0].save_file
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    flat = {k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}
    header = {CHECKPOINT_META_KEY: json.dumps({"format": CHECKPOINT_FORMAT, **meta}, sort_keys=True)}
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        save_file(flat, tmp, metadata=header)
        with open(tmp, "rb+") as f:
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    return path


def read_meta(path: str | Path) -> dict[str, Any]:
    """The JSON part of the checkpoint at ``path`` (reads only the header)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist: expected a file written by save_learner")
    size = path.stat().st_size
    try:
        with open(path, "rb") as f:
            raw = f.read(8)
            if len(raw) < 8:
                raise ValueError(f"only {size} bytes, shorter than the 8-byte safetensors header length")
            (n,) = struct.unpack("<Q", raw)
            if n > size - 8:
                raise ValueError(f"header of {n} bytes announced but the file has {size} bytes")
            header = json.loads(f.read(n))
        meta = json.loads(header["__metadata__"][CHECKPOINT_META_KEY])
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as exc:
        raise CheckpointError(
            f"checkpoint {path} is corrupt or truncated ({exc}); expected a safetensors file written by "
            "save_learner: use an older checkpoint or start a new run"
        ) from None
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"checkpoint {path} has format {meta.get('format')!r}; expected {CHECKPOINT_FORMAT!r} (written by this "
            "version of rm_discriminator.core.checkpoint)"
        )
    return meta


def load_checkpoint(path: str | Path, device: Any = "cpu") -> tuple[dict[str, Any], dict]:
    """``(torch tensors, meta)`` of the checkpoint at ``path``; :class:`CheckpointError` if it is unreadable."""
    st, SafetensorError = _safetensors_torch()  # noqa: N806 - an exception class
    path = Path(path)
    meta = read_meta(path)
    try:
        tensors = st.load_file(str(path), device=str(device))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise CheckpointError(
            f"checkpoint {path} is corrupt or truncated ({exc}); expected a safetensors file written by "
            "save_learner: use an older checkpoint or start a new run"
        ) from None
    return tensors, meta
