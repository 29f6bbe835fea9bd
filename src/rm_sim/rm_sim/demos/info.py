"""``python -m rm_sim.demos info DIR [--json]``: what a demo holds, without loading its frames."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

from rm_msgs_py.errors import ConfigError
from rm_sim.demos.storage import DemoInfo, read_info, resolve_mcap


@dataclass
class InfoConfig:
    """Print the episodes, lengths, returns, frame rate and frame format of a demo folder."""

    path: str = ""
    """Demo folder (or its .mcap file). Positional on the command line: info DIR."""
    json: bool = False
    """Print the full description as JSON instead of a table."""

    def __post_init__(self) -> None:
        if not self.path:
            raise ConfigError("invalid path '': expected a demo folder: info DIR")


def info_json(path: str) -> dict:
    """The description of the demo at ``path`` plus its storage file and size."""
    mcap_path = resolve_mcap(path)
    info = read_info(path)
    return {
        "path": str(path),
        "file": str(mcap_path),
        "file_bytes": mcap_path.stat().st_size,
        **info.to_json(),
    }


def _ret(value: float | None) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.2f}"


def format_info(path: str, info: DemoInfo) -> str:
    """A human-readable summary: one header block and one row per episode."""
    returns = [e.true_return for e in info.episodes if e.true_return is not None]
    src = info.source
    if src.get("kind") == "record":
        origin = f"recorded, expert {src.get('expert')}, seed {src.get('seed')}"
    else:
        origin = "imported from " + ", ".join(s.get("path", "?") for s in src.get("sources", []))
    lines = [
        f"demo         {path}  ({info.format})",
        f"environment  {info.env_id}",
        f"source       {origin}",
        f"frames       {info.num_frames}, {info.encoding} {info.size}x{info.size} (C, H, W = {info.frame_shape}, uint8)",
        f"frame rate   {info.frame_rate_hz:g} Hz of simulation time (dt = {info.dt:g} s)",
        f"topics       {info.frame_topic} (sensor_msgs/msg/Image), {info.episode_topic} (diagnostic_msgs/msg/DiagnosticArray)",
        f"episodes     {len(info.episodes)}"
        + (
            f", return mean {sum(returns) / len(returns):.2f} min {min(returns):.2f} max {max(returns):.2f}"
            if returns
            else ""
        ),
        "",
        f"{'episode':>7}  {'first':>7}  {'frames':>6}  {'steps':>6}  {'return':>10}  {'end':<10}  seed",
    ]
    for e in info.episodes:
        seed = "-" if e.seed is None else str(e.seed)
        lines.append(
            f"{e.index:>7}  {e.start:>7}  {e.length:>6}  {e.steps:>6}  {_ret(e.true_return):>10}  {e.status:<10}  {seed}"
        )
    return "\n".join(lines)


def run_info(cfg: InfoConfig) -> str:
    """The text ``info`` prints."""
    if cfg.json:
        return json.dumps(info_json(cfg.path), indent=2)
    return format_info(cfg.path, read_info(cfg.path))
