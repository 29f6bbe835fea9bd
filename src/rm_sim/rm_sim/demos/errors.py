"""The one error type of the demonstrations package."""

from __future__ import annotations


class DemoError(ValueError):
    """A demonstration file (bag, MCAP or video) that cannot be read, written or used as asked.

    The text always names the file, says what was wrong, what was expected and how to fix it, e.g.
    ``/data/demo.mp4: the video has 0 frames: expected at least one decodable frame; re-encode it``.
    Whatever raised it left nothing partial behind.
    """
