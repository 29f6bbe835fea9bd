"""The README's topic table matches the code: names, types and QoS of every stream."""

from __future__ import annotations

from pathlib import Path

from rm_msgs_py import qos
from rm_msgs_py.topics import TYPES, Topics

README = Path(__file__).resolve().parents[1] / "README.md"


def _table_rows() -> dict[str, list[str]]:
    rows = {}
    text = README.read_text()
    section = text[text.index("\n## Topics\n") :]
    section = section[: section.index("\n## ", 1)]
    for line in section.splitlines():
        if line.startswith("| `/"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            rows[cells[0].strip("`")] = cells
    return rows


def test_every_stream_is_in_the_readme_with_its_type_and_qos():
    rows = _table_rows()
    topics = Topics(0).all()
    assert set(rows) == set(topics.values()), "README topic table and rm_msgs_py.topics disagree"
    for stream, name in topics.items():
        cells = rows[name]
        assert cells[1] == f"`{TYPES[stream]}`", f"{name}: README type {cells[1]} != {TYPES[stream]}"
        assert cells[2] == qos.describe(qos.BY_STREAM[stream]), f"{name}: README QoS {cells[2]!r}"


def test_types_are_importable_standard_messages():
    import importlib

    for type_name in TYPES.values():
        pkg, _, cls = type_name.split("/")
        assert hasattr(importlib.import_module(f"{pkg}.msg"), cls)
