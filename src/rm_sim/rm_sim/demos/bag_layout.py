"""The rosbag2 side of a demo: message definitions, type hashes, QoS text and ``metadata.yaml``.

A rosbag2 bag is a folder with ``metadata.yaml`` and one or more storage files (here one ``<name>_0.mcap``).
``ros2 bag info/play`` read ``metadata.yaml``; Foxglove and the ``mcap`` tools read the ``.mcap`` alone, which
therefore carries everything as rosbag2's MCAP plugin writes it: profile ``ros2``, ``ros2msg`` schemas with the
full concatenated message definition, ``cdr`` messages, and channel metadata ``offered_qos_profiles`` and
``topic_type_hash``. The file is written with the maintained ``mcap`` library; this module only produces the
texts that go into it (ROS 2 Jazzy, metadata version 9).
"""

from __future__ import annotations

import json
import os
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import yaml

METADATA_FILE = "metadata.yaml"
METADATA_VERSION = 9
ROS_DISTRO = "jazzy"
STORAGE_ID = "mcap"
SERIALIZATION = "cdr"
SEPARATOR = "=" * 80

_PRIMITIVES = frozenset(
    "bool byte char float32 float64 int8 uint8 int16 uint16 int32 uint32 int64 uint64 string wstring".split()
)
# rmw's default durations ("unspecified") as rosbag2 writes them
_UNSPECIFIED = {"sec": 0, "nsec": 0}


def normalize_type(name: str) -> str:
    """``pkg/Type`` or ``pkg/msg/Type`` -> ``pkg/msg/Type`` (the rosbag2 spelling)."""
    parts = name.strip().split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return "/".join(parts)


def _share_dirs() -> list[Path]:
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    prefixes.append(sys.prefix)
    return [Path(p) / "share" for p in prefixes]


def _interface_file(type_name: str, suffix: str) -> Path:
    pkg, _, name = normalize_type(type_name).split("/")
    for share in _share_dirs():
        path = share / pkg / "msg" / f"{name}{suffix}"
        if path.is_file():
            return path
    raise FileNotFoundError(
        f"message definition {pkg}/msg/{name}{suffix} not found under "
        f"{', '.join(str(s) for s in _share_dirs())}: install the ROS 2 interface package {pkg}"
    )


def _field_types(text: str, pkg: str) -> list[str]:
    """The complex (non-primitive) field types of a ``.msg`` text, in order, as ``pkg/msg/Type``."""
    out = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue  # empty or comment (constants have primitive types, so they drop out below)
        base = re.sub(r"\[.*\]$", "", line.split()[0])
        base = re.sub(r"<=\d+$", "", base)
        if base in _PRIMITIVES:
            continue
        out.append(normalize_type(base if "/" in base else f"{pkg}/{base}"))
    return out


@cache
def message_definition(type_name: str) -> str:
    """The full ``ros2msg`` definition of ``type_name``: its ``.msg`` text then every dependency.

    Dependencies follow, depth-first in order of first use, each after an 80-``=`` separator line and a
    ``MSG: pkg/Type`` line: the layout rosbag2 writes into MCAP schemas and Foxglove and ``mcap_ros2`` parse.
    """
    root = normalize_type(type_name)
    parts = [_interface_file(root, ".msg").read_text().rstrip("\n")]
    seen = {root}
    stack = list(reversed(_field_types(parts[0], root.split("/")[0])))
    while stack:
        dep = stack.pop()
        if dep in seen:
            continue
        seen.add(dep)
        text = _interface_file(dep, ".msg").read_text().rstrip("\n")
        pkg, _, name = dep.split("/")
        parts.append(f"{SEPARATOR}\nMSG: {pkg}/{name}\n{text}")
        stack.extend(reversed(_field_types(text, pkg)))
    return "\n".join(parts) + "\n"


@cache
def type_hash(type_name: str) -> str:
    """The REP-2011 type hash (``RIHS01_...``) of ``type_name`` from its installed ``.json``, or '' if absent."""
    try:
        path = _interface_file(type_name, ".json")
    except FileNotFoundError:
        return ""
    root = normalize_type(type_name)
    for entry in json.loads(path.read_text()).get("type_hashes", []):
        if entry.get("type_name") == root:
            return str(entry.get("hash_string", ""))
    return ""


def qos_profiles(*, reliable: bool = True, transient_local: bool = False, depth: int = 10) -> list[dict]:
    """One publisher's offered QoS in rosbag2's version-9 YAML form (policies as strings)."""
    return [
        {
            "history": "keep_last",
            "depth": depth,
            "reliability": "reliable" if reliable else "best_effort",
            "durability": "transient_local" if transient_local else "volatile",
            "deadline": dict(_UNSPECIFIED),
            "lifespan": dict(_UNSPECIFIED),
            "liveliness": "automatic",
            "liveliness_lease_duration": dict(_UNSPECIFIED),
            "avoid_ros_namespace_conventions": False,
        }
    ]


def qos_text(profiles: list[dict]) -> str:
    """The ``offered_qos_profiles`` channel-metadata string of the MCAP file (the same YAML as a string)."""
    return yaml.safe_dump(profiles, sort_keys=False).rstrip("\n")


@dataclass(frozen=True)
class TopicRecord:
    """What ``metadata.yaml`` says about one topic."""

    name: str
    """topic name, e.g. /rm/w0/frame"""
    type: str
    """message type, pkg/msg/Type"""
    message_count: int
    """messages of this topic in the bag"""
    qos: tuple = ()
    """offered QoS profiles (version-9 YAML form)"""


def bag_information(
    *,
    files: Sequence[tuple[str, int, int, int]],
    topics: Sequence[TopicRecord],
    custom_data: dict[str, str] | None = None,
) -> dict:
    """The ``rosbag2_bagfile_information`` mapping that ``ros2 bag record`` (Jazzy) writes.

    ``files``: (relative path, start ns, duration ns, message count) per storage file.
    """
    start = min((f[1] for f in files), default=0)
    end = max((f[1] + f[2] for f in files), default=0)
    count = sum(f[3] for f in files)
    return {
        "version": METADATA_VERSION,
        "storage_identifier": STORAGE_ID,
        "duration": {"nanoseconds": end - start},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": count,
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": t.name,
                    "type": t.type,
                    "serialization_format": SERIALIZATION,
                    "offered_qos_profiles": list(t.qos),
                    "type_description_hash": type_hash(t.type),
                },
                "message_count": t.message_count,
            }
            for t in topics
        ],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [f[0] for f in files],
        "files": [
            {
                "path": f[0],
                "starting_time": {"nanoseconds_since_epoch": f[1]},
                "duration": {"nanoseconds": f[2]},
                "message_count": f[3],
            }
            for f in files
        ],
        "custom_data": dict(custom_data or {}),
        "ros_distro": ROS_DISTRO,
    }


def mcap_metadata_record(information: dict) -> tuple[str, dict[str, str]]:
    """The ``rosbag2`` metadata record rosbag2's MCAP plugin writes into the file itself (name, key/values):
    the bag information as YAML, so that ``ros2 bag info FILE.mcap`` works without ``metadata.yaml``."""
    text = yaml.safe_dump(information, sort_keys=False).rstrip("\n")
    return "rosbag2", {"serialized_metadata": text, "ROS_DISTRO": ROS_DISTRO}


def write_metadata(folder: Path, information: dict) -> Path:
    """Write ``folder/metadata.yaml`` (fsynced) from :func:`bag_information`'s mapping."""
    path = folder / METADATA_FILE
    text = yaml.safe_dump({"rosbag2_bagfile_information": information}, sort_keys=False)
    with open(path, "w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    return path


def read_metadata(folder: Path) -> dict:
    """The ``rosbag2_bagfile_information`` mapping of ``folder/metadata.yaml`` (raises OSError/YAMLError)."""
    data = yaml.safe_load((folder / METADATA_FILE).read_text())
    if not isinstance(data, dict) or not isinstance(data.get("rosbag2_bagfile_information"), dict):
        raise ValueError("no 'rosbag2_bagfile_information' mapping")
    return data["rosbag2_bagfile_information"]
