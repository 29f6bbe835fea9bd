"""Video demonstrations: record them, store them as ROS 2 bags (MCAP), import, load.

- ``python -m rm_sim.demos record|import|info`` (see ``rm_sim.demos.__main__``);
- :class:`DemoDataset`: stacked expert states ``s^k`` for the discriminator, never across episodes;
- :func:`default_demos_path` / :func:`cached_demos`: where the shipped expert's default demos are cached
  (``rm_discriminator.experts.record.default_demos`` makes them on first use);
- :func:`read_demo` / :func:`read_info` / :class:`DemoWriter`: the storage format (``rm_sim.demos.storage``);
- :class:`DemoError`: every bad demo file, with the file, the problem and the fix in its text.
"""

from __future__ import annotations

from rm_sim.demos.dataset import DemoDataset
from rm_sim.demos.defaults import cached_demos, default_demos_path
from rm_sim.demos.errors import DemoError
from rm_sim.demos.storage import Demo, DemoInfo, DemoWriter, EpisodeInfo, read_demo, read_info

__all__ = [
    "Demo",
    "DemoDataset",
    "DemoError",
    "DemoInfo",
    "DemoWriter",
    "EpisodeInfo",
    "cached_demos",
    "default_demos_path",
    "read_demo",
    "read_info",
]
