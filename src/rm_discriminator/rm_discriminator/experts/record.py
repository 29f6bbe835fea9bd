"""Demonstrations recorded with an expert: ``python -m rm_discriminator.experts.record --env Hopper-v5 --out DIR``.

The flags are those of ``python -m rm_sim.demos record`` (:class:`rm_sim.demos.record.RecordConfig`); ``--expert``
is ``shipped`` (default: the expert shipped in this package), a folder holding ``ENV.safetensors`` + ``ENV.json``
of a trained expert, or ``random``. :func:`default_demos` is the shipped expert's default demonstrations of an
environment, recorded on first use into the cache folder of :mod:`rm_sim.demos.defaults`.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from rm_msgs_py.config import parse_args
from rm_sim.demos.cli import run_command, wrote
from rm_sim.demos.defaults import DEFAULT_EPISODES, DEFAULT_SEED, cached_demos, default_demos_path
from rm_sim.demos.errors import DemoError
from rm_sim.demos.record import RecordConfig, record
from rm_sim.demos.storage import DemoInfo

PROG = "python -m rm_discriminator.experts.record"


def record_demos(cfg: RecordConfig) -> DemoInfo:
    """Record ``cfg`` with its expert: the shipped one, a trained folder, or random actions."""
    if cfg.expert == "random":
        return record(cfg)
    from rm_discriminator.experts.trainer import load_expert  # torch: only when recording with an expert

    directory = None if cfg.expert == "shipped" else cfg.expert
    try:
        policy = load_expert(cfg.env, directory)
    except FileNotFoundError as exc:
        raise DemoError(str(exc)) from None
    meta = {k: v for k, v in policy.meta.items() if isinstance(v, str | int | float | bool)}
    return record(cfg, policy=policy, who={"expert": cfg.expert, "expert_meta": meta})


def default_demos(env_id: str, colors: int = 1, *, progress: bool = False) -> Path:
    """The default demo folder of ``env_id``; records it from the shipped expert if it is missing."""
    path = default_demos_path(env_id, colors)
    cfg = RecordConfig(
        env=env_id,
        out=str(path),
        episodes=DEFAULT_EPISODES,
        seed=DEFAULT_SEED,
        colors=colors,
        expert="shipped",
        progress=progress,
    )  # validates env_id/colors before anything is made
    return cached_demos(path, lambda: record_demos(cfg))


def main(argv: Sequence[str] | None = None) -> int:
    def body() -> None:
        cfg = parse_args(RecordConfig, argv, prog=PROG)
        print(wrote(cfg.out, record_demos(cfg)))

    return run_command(PROG, body)


if __name__ == "__main__":
    sys.exit(main())
