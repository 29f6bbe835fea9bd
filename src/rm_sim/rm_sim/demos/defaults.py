"""Where the default demonstrations are cached, and the lock that makes them once.

``rm_discriminator.experts.record.default_demos(env_id, colors)`` (it needs the shipped expert) returns ``$RM_CACHE_DIR/demos/<env_id>-c<colors>-e8-s0-r<render>``
(``RM_CACHE_DIR`` defaults to ``~/.cache/relational_mimic``; ``<render>`` is a fingerprint of the camera and the
default render settings, so demos cached before a rendering change are not reused), recording it first with the
shipped expert (8 episodes, seed 0) when it is missing. A file lock makes concurrent callers (several learners
starting together) record it once; the
atomic writer means an interrupted first use leaves no folder that looks complete. Delete the folder to remake
it (e.g. after the shipped expert changed).
"""

from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path

from rm_sim.demos.errors import DemoError
from rm_sim.demos.storage import read_info

DEFAULT_EPISODES = 8
DEFAULT_SEED = 0
CACHE_ENV = "RM_CACHE_DIR"


def cache_root() -> Path:
    """``$RM_CACHE_DIR`` or ``~/.cache/relational_mimic``."""
    root = os.environ.get(CACHE_ENV)
    return Path(root).expanduser() if root else Path.home() / ".cache" / "relational_mimic"


def render_fingerprint(env_id: str) -> str:
    """8 hex digits naming how ``env_id``'s frames are rendered by default (camera, markers, render settings)."""
    from rm_sim.render import RenderSettings
    from rm_sim.specs import get_spec

    spec = get_spec(env_id)
    what = {
        "camera": dataclasses.asdict(spec.camera),
        "floor_grid_spacing": spec.floor_grid_spacing,
        "marker_sizes": spec.marker_sizes,
        "settings": dataclasses.asdict(RenderSettings()),
    }
    return hashlib.sha1(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()[:8]


def default_demos_path(env_id: str, colors: int = 1) -> Path:
    """Where the default demos of ``env_id`` live (whether or not they exist yet)."""
    name = f"{env_id}-c{colors}-e{DEFAULT_EPISODES}-s{DEFAULT_SEED}-r{render_fingerprint(env_id)}"
    return cache_root() / "demos" / name


def cached_demos(path: Path, make: Callable[[], object]) -> Path:
    """``path`` if it holds a readable demo folder, else ``make()`` (which records it there) first; a file lock
    beside it makes concurrent callers record it once. A folder that exists but cannot be read is an error
    (delete it to remake it)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.parent / f".{path.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if path.exists():
            try:
                read_info(path)
                return path
            except DemoError as exc:
                raise DemoError(
                    f"{path}: the cached demos are unusable ({exc}); delete the folder to remake them"
                ) from None
        make()
    return path
