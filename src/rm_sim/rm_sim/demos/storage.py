"""The demo format: a rosbag2 folder (``metadata.yaml`` + one MCAP file) of ``sensor_msgs/Image`` frames.

Layout of a demo folder ``DIR`` (what ``ros2 bag record -s mcap`` would write):

- ``DIR/metadata.yaml``: rosbag2 metadata, version 9 (ROS 2 Jazzy), readable by ``ros2 bag info``;
- ``DIR/DIR_0.mcap``: profile ``ros2``, ``ros2msg`` schemas, ``cdr`` messages, zstd chunks with CRCs:
  - ``/rm/w0/frame`` (``sensor_msgs/msg/Image``): every frame, in order, ``mono8`` (colors=1) or ``rgb8``
    (colors=3), 84x84; ``header.frame_id`` is the step tag ``env=0 ep=E t=T status=S`` of
    ``rm_msgs_py.convert``; ``header.stamp`` (= the MCAP log and publish time) is simulation time: frame n of
    the bag is at ``(n - e) * dt`` seconds, e being its episode's index: the environment steps taken before it,
    as the simulator node stamps its frames (a reset takes no simulation time), so ``ros2 bag play --clock``
    replays the expert at the control rate;
  - ``/rm/w0/episode`` (``diagnostic_msgs/msg/DiagnosticArray``): one message per episode, stamped with its
    last frame: episode index, first frame, frames, steps, true return, status, reset seed;
  - an MCAP metadata record ``relational_mimic/demo`` whose ``demo`` key holds the JSON description
    (:class:`DemoInfo`: format, environment, frame rate, frame format, renderer settings, source, episodes).
    Loading uses it; the episode topic shows the same facts to ROS tools.

Writing is atomic: :class:`DemoWriter` writes into a hidden sibling folder ``.DIR.partial-<pid>-<random>``
and renames it to ``DIR`` only once the MCAP file is finished and ``metadata.yaml`` written, both fsynced. An
error or an interruption removes the partial folder; a killed process leaves only that hidden folder (never a
``DIR`` that looks complete), which the next writer of the same ``DIR`` removes.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import Image

from rm_msgs_py import convert, qos
from rm_msgs_py.errors import MessageValidationError
from rm_msgs_py.topics import Topics
from rm_sim.demos import bag_layout
from rm_sim.demos.errors import DemoError

FORMAT = "relational_mimic.demo/1"
"""Format name and version in the metadata record (bumped on an incompatible change)."""
METADATA_RECORD = "relational_mimic/demo"
"""Name of the MCAP metadata record that holds the JSON description."""
IMAGE_TYPE = "sensor_msgs/msg/Image"
EPISODE_TYPE = "diagnostic_msgs/msg/DiagnosticArray"
EPISODE_STATUS_NAME = "rm_sim/episode"
"""``DiagnosticStatus.name`` of the per-episode messages (the simulator node's, so monitors read both)."""
END_STATUSES = ("terminated", "truncated")
DEMO_TOPICS = Topics(worker=0)


@dataclasses.dataclass(frozen=True)
class EpisodeInfo:
    """One episode of a demo: a contiguous run of frames ``[start, start + length)``."""

    index: int
    """Episode index in the demo (0, 1, ...)."""
    start: int
    """Index of the episode's first frame among all frames of the demo."""
    length: int
    """Frames in the episode (an episode of T environment steps has T + 1 frames: the reset frame and one per
    step)."""
    true_return: float | None
    """The expert's undiscounted return (sum of the true rewards) or None when unknown (imported video)."""
    status: str
    """How the episode ended: 'terminated' (failure/absorbing) or 'truncated' (time limit or end of video)."""
    seed: int | None = None
    """Reset seed of the episode (recorded demos), or None."""

    @property
    def stop(self) -> int:
        """One past the index of the episode's last frame."""
        return self.start + self.length

    @property
    def steps(self) -> int:
        """Environment steps of the episode (frames - 1)."""
        return self.length - 1

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class DemoInfo:
    """The description of a demo (the JSON of the metadata record)."""

    env_id: str
    """Environment the demo is for, e.g. 'Hopper-v5'."""
    colors: int
    """Channels per frame: 1 (grayscale, mono8) or 3 (RGB, rgb8)."""
    size: int
    """Frame height = width in pixels (84)."""
    dt: float
    """Seconds between consecutive frames: the environment's control period."""
    episodes: tuple[EpisodeInfo, ...]
    """The episodes, in order."""
    render: dict[str, Any]
    """How frames were made: renderer settings and camera (recorded) or the conversion (imported)."""
    source: dict[str, Any]
    """Where the frames come from: {'kind': 'record', 'expert': ..., 'seed': ...} or {'kind': 'import', ...}."""
    frame_topic: str = DEMO_TOPICS.frame
    """Topic of the frames in the bag."""
    episode_topic: str = DEMO_TOPICS.episode
    """Topic of the per-episode statistics in the bag."""
    format: str = FORMAT
    """Format name and version."""

    @property
    def frame_rate_hz(self) -> float:
        """Frames per second of simulation time: 1 / dt."""
        return 1.0 / self.dt

    @property
    def num_frames(self) -> int:
        """Frames in the demo, all episodes together."""
        return sum(e.length for e in self.episodes)

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        """(C, H, W) of one frame."""
        return (self.colors, self.size, self.size)

    @property
    def encoding(self) -> str:
        """sensor_msgs/Image encoding of the frames."""
        return convert.ENCODING_BY_COLORS[self.colors]

    def to_json(self) -> dict[str, Any]:
        """The JSON-ready description (what the metadata record holds, plus derived fields for readers)."""
        out = dataclasses.asdict(self)
        out["episodes"] = [e.to_json() for e in self.episodes]
        out["frame_rate_hz"] = self.frame_rate_hz
        out["num_frames"] = self.num_frames
        out["encoding"] = self.encoding
        return out

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> DemoInfo:
        """Inverse of :meth:`to_json` (derived fields ignored); raises KeyError/TypeError/ValueError."""
        names = {f.name for f in dataclasses.fields(cls)}
        kwargs = {k: v for k, v in data.items() if k in names}
        kwargs["episodes"] = tuple(EpisodeInfo(**e) for e in data["episodes"])
        return cls(**kwargs)


@dataclasses.dataclass(frozen=True)
class Demo:
    """A loaded demo: its description and every frame, ``(N, C, H, W)`` uint8, episodes back to back."""

    path: Path
    """The demo folder (or MCAP file) it was read from."""
    info: DemoInfo
    """The description."""
    frames: np.ndarray
    """All frames, (num_frames, C, H, W) uint8."""

    def episode_frames(self, index: int) -> np.ndarray:
        """The frames of episode ``index`` (a view)."""
        ep = self.info.episodes[index]
        return self.frames[ep.start : ep.stop]


# ----------------------------------------------------------------------------------------------------------
# writing
# ----------------------------------------------------------------------------------------------------------
def _qos_dict(profile: QoSProfile) -> list[dict]:
    return bag_layout.qos_profiles(
        reliable=profile.reliability == ReliabilityPolicy.RELIABLE,
        transient_local=profile.durability == DurabilityPolicy.TRANSIENT_LOCAL,
        depth=profile.depth if profile.history == HistoryPolicy.KEEP_LAST else 0,
    )


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_partials(out: Path) -> list[Path]:
    """Remove ``.OUT.partial-<pid>-*`` folders beside ``out`` whose writing process is gone; returns them."""
    removed = []
    for path in out.parent.glob(f".{out.name}.partial-*"):
        try:
            pid = int(path.name.rsplit(".partial-", 1)[1].split("-", 1)[0])
        except (ValueError, IndexError):
            continue
        if not _pid_alive(pid):
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
    return removed


class DemoWriter:
    """Writes one demo folder atomically, frame by frame (see the module docstring for the layout).

    Use as a context manager: an exception inside the ``with`` block (Ctrl-C included) removes everything;
    leaving it normally calls :meth:`close`, which publishes the folder. Per episode call
    :meth:`begin_episode`, then :meth:`add_frame` for every frame (the last one with its end status), then
    :meth:`end_episode`.
    """

    def __init__(
        self,
        out: str | Path,
        *,
        env_id: str,
        colors: int,
        size: int,
        dt: float,
        render: dict[str, Any],
        source: dict[str, Any],
        overwrite: bool = False,
    ) -> None:
        self.out = Path(out).absolute()
        if colors not in convert.ENCODING_BY_COLORS:
            raise DemoError(f"{self.out}: colors={colors!r}: expected 1 (grayscale) or 3 (RGB)")
        if not (dt > 0 and math.isfinite(dt)):
            raise DemoError(f"{self.out}: frame period dt={dt!r}: expected a positive number of seconds")
        if self.out.exists() and not overwrite:
            raise DemoError(
                f"{self.out} already exists: expected a new output folder; choose another output or pass "
                "--overwrite to replace it"
            )
        if self.out.exists() and not self.out.is_dir():
            raise DemoError(f"{self.out} exists and is not a folder: expected a demo folder (or a new path)")
        self.out.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_partials(self.out)
        self.info_fields = dict(
            env_id=env_id, colors=colors, size=size, dt=float(dt), render=render, source=source
        )
        self.tmp = self.out.parent / f".{self.out.name}.partial-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.tmp.mkdir()
        self.file_name = f"{self.out.name}_0.mcap"
        self._fh = open(self.tmp / self.file_name, "wb")
        from mcap.writer import CompressionType, Writer

        self._mcap = Writer(
            self._fh, compression=CompressionType.ZSTD, enable_crcs=True, enable_data_crcs=True
        )
        self._mcap.start(profile="ros2", library=f"rm_sim.demos ({FORMAT})")
        self._channels = {}
        for topic, type_name, profile in (
            (DEMO_TOPICS.frame, IMAGE_TYPE, qos.BY_STREAM["frame"]),
            (DEMO_TOPICS.episode, EPISODE_TYPE, qos.BY_STREAM["episode"]),
        ):
            schema_id = self._mcap.register_schema(
                name=type_name, encoding="ros2msg", data=bag_layout.message_definition(type_name).encode()
            )
            self._channels[topic] = self._mcap.register_channel(
                topic=topic,
                message_encoding=bag_layout.SERIALIZATION,
                schema_id=schema_id,
                metadata={
                    "offered_qos_profiles": bag_layout.qos_text(_qos_dict(profile)),
                    "topic_type_hash": bag_layout.type_hash(type_name),
                },
            )
        self._qos = {
            DEMO_TOPICS.frame: _qos_dict(qos.BY_STREAM["frame"]),
            DEMO_TOPICS.episode: _qos_dict(qos.BY_STREAM["episode"]),
        }
        self._counts = {DEMO_TOPICS.frame: 0, DEMO_TOPICS.episode: 0}
        self._episodes: list[EpisodeInfo] = []
        self._open: dict[str, Any] | None = None
        self._last_status = "running"
        self._finished = False

    # -- frames and episodes ------------------------------------------------------------------------------
    @property
    def num_frames(self) -> int:
        """Frames written so far."""
        return self._counts[DEMO_TOPICS.frame]

    @property
    def episodes(self) -> tuple[EpisodeInfo, ...]:
        """Episodes completed so far."""
        return tuple(self._episodes)

    def stamp_ns(self, frame_index: int, episode_index: int) -> int:
        """Simulation time of frame ``frame_index`` (of episode ``episode_index``): environment steps taken
        before it in the whole recording times dt, the simulator node's clock (a reset takes no time)."""
        return round((frame_index - episode_index) * self.info_fields["dt"] * 1e9)

    def begin_episode(self, seed: int | None = None) -> None:
        if self._open is not None:
            raise RuntimeError("begin_episode: the previous episode is still open; call end_episode first")
        self._open = {"start": self.num_frames, "seed": seed, "t": 0}
        self._last_status = "running"

    def add_frame(self, frame: np.ndarray, status: str = "running") -> None:
        """Append one frame ``(C, size, size)`` uint8 to the open episode; ``status`` of its step tag."""
        if self._open is None:
            raise RuntimeError("add_frame outside an episode: call begin_episode first")
        expected = (self.info_fields["colors"], self.info_fields["size"], self.info_fields["size"])
        if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.shape != expected:
            raise DemoError(
                f"{self.out}: frame {self.num_frames} is {getattr(frame, 'dtype', type(frame).__name__)} "
                f"{getattr(frame, 'shape', '')}: expected uint8 {expected} like every frame of this demo"
            )
        tag = convert.FrameTag(env=0, ep=len(self._episodes), t=self._open["t"], status=status)
        stamp = self.stamp_ns(self.num_frames, len(self._episodes))
        msg = convert.frame_to_image(frame, stamp, tag.encode())
        self._write(DEMO_TOPICS.frame, serialize_message(msg), stamp)
        self._open["t"] += 1
        self._last_status = status

    def end_episode(self, true_return: float | None) -> EpisodeInfo:
        """Close the open episode (its last frame's status is its end status); writes its statistics."""
        if self._open is None or self._open["t"] == 0:
            raise RuntimeError("end_episode without frames: call begin_episode and add_frame first")
        status = self._last_status if self._last_status in END_STATUSES else "truncated"
        ret = None if true_return is None or not math.isfinite(true_return) else float(true_return)
        ep = EpisodeInfo(
            index=len(self._episodes),
            start=self._open["start"],
            length=self._open["t"],
            true_return=ret,
            status=status,
            seed=self._open["seed"],
        )
        stats = {  # the simulator node's episode statistics, plus where the episode lies in the demo
            "env": 0,
            "ep": ep.index,
            "return": "nan" if ret is None else ret,
            "length": ep.steps,
            "terminated": ep.status == "terminated",
            "truncated": ep.status == "truncated",
            "env_id": self.info_fields["env_id"],
            "start_frame": ep.start,
            "frames": ep.length,
            "seed": "" if ep.seed is None else ep.seed,
        }
        stamp = self.stamp_ns(ep.stop - 1, ep.index)
        msg = convert.stats_to_diagnostic(
            EPISODE_STATUS_NAME, stats, stamp, hardware_id=self.info_fields["env_id"]
        )
        self._write(DEMO_TOPICS.episode, serialize_message(msg), stamp)
        self._episodes.append(ep)
        self._open = None
        return ep

    def _write(self, topic: str, data: bytes, stamp: int) -> None:
        seq = self._counts[topic]
        self._mcap.add_message(
            self._channels[topic], log_time=stamp, data=data, publish_time=stamp, sequence=seq
        )
        self._counts[topic] = seq + 1

    # -- finishing ----------------------------------------------------------------------------------------
    @property
    def info(self) -> DemoInfo:
        """The description of what is written so far."""
        return DemoInfo(episodes=tuple(self._episodes), **self.info_fields)

    def close(self) -> DemoInfo:
        """Finish the MCAP file, write ``metadata.yaml`` and rename the folder into place; returns the info."""
        if self._finished:
            return self.info
        try:
            if self._open is not None:
                raise DemoError(
                    f"{self.out}: episode {len(self._episodes)} is still open: call end_episode first"
                )
            if not self._episodes:
                raise DemoError(
                    f"{self.out}: no episode was written: expected at least one episode with frames"
                )
            info = self.info
            information = self._bag_information(info)
            self._mcap.add_metadata(METADATA_RECORD, {"format": FORMAT, "demo": json.dumps(info.to_json())})
            self._mcap.add_metadata(*bag_layout.mcap_metadata_record(information))
            self._mcap.finish()
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._fh.close()
            bag_layout.write_metadata(self.tmp, information)
            _fsync_dir(self.tmp)
            self._publish()
        except BaseException:
            self.abort()
            raise
        self._finished = True
        return info

    def _bag_information(self, info: DemoInfo) -> dict:
        n = self.num_frames
        end = self.stamp_ns(n - 1, len(info.episodes) - 1) if n else 0
        topics = [
            bag_layout.TopicRecord(t, ty, self._counts[t], tuple(self._qos[t]))
            for t, ty in ((DEMO_TOPICS.frame, IMAGE_TYPE), (DEMO_TOPICS.episode, EPISODE_TYPE))
        ]
        total = sum(self._counts.values())
        custom = {
            "relational_mimic.format": FORMAT,
            "relational_mimic.env_id": info.env_id,
            "relational_mimic.episodes": str(len(info.episodes)),
            "relational_mimic.frame_rate_hz": repr(info.frame_rate_hz),
            "relational_mimic.frame_format": f"{info.encoding} {info.size}x{info.size}",
        }
        return bag_layout.bag_information(
            files=[(self.file_name, 0, end, total)], topics=topics, custom_data=custom
        )

    def _publish(self) -> None:
        if self.out.exists():  # overwrite: move the old folder aside, put the new one in place, drop the old
            old = self.out.parent / f".{self.out.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}"
            os.rename(self.out, old)
            os.rename(self.tmp, self.out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            try:
                os.rename(self.tmp, self.out)
            except OSError as exc:
                raise DemoError(
                    f"{self.out} appeared while writing (another process?): {exc.strerror}; nothing was replaced"
                ) from None
        _fsync_dir(self.out.parent)

    def abort(self) -> None:
        """Drop everything written (idempotent)."""
        self._finished = True
        with contextlib.suppress(Exception):
            self._fh.close()
        shutil.rmtree(self.tmp, ignore_errors=True)

    def __enter__(self) -> DemoWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()
        else:
            self.close()


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# ----------------------------------------------------------------------------------------------------------
# reading
# ----------------------------------------------------------------------------------------------------------
def resolve_mcap(path: str | Path) -> Path:
    """The MCAP file of a bag folder (via its ``metadata.yaml``) or ``path`` itself if it is a file.

    Raises DemoError for a missing path, a folder without ``metadata.yaml`` or storage file, a non-MCAP
    storage (sqlite3) and an unreadable ``metadata.yaml``.
    """
    path = Path(path)
    if not path.exists():
        raise DemoError(
            f"{path} does not exist: expected a demo folder (rosbag2: metadata.yaml + .mcap) or an .mcap file; "
            "record one with `python -m rm_sim.demos record --out DIR` or check the path"
        )
    if path.is_file():
        return path
    meta_path = path / bag_layout.METADATA_FILE
    if not meta_path.is_file():
        partial = (
            " (an unfinished write? its name starts with '.' and has '.partial-')"
            if ".partial-" in path.name
            else ""
        )
        raise DemoError(
            f"{path} is not a rosbag2 folder: it has no {bag_layout.METADATA_FILE}{partial}; expected a folder "
            "written by `python -m rm_sim.demos record|import` or `ros2 bag record -s mcap` (a bag whose "
            "metadata.yaml was lost can be repaired with `ros2 bag reindex`)"
        )
    try:
        meta = bag_layout.read_metadata(path)
    except Exception as exc:  # noqa: BLE001  (yaml/OS/shape errors all mean the same to the user)
        raise DemoError(
            f"{meta_path} is not a valid rosbag2 metadata file ({exc}): re-record or re-import the demo"
        ) from None
    storage = meta.get("storage_identifier", "")
    files = meta.get("relative_file_paths") or []
    if storage != bag_layout.STORAGE_ID:
        raise DemoError(
            f"{path}: storage {storage!r} is not supported: expected 'mcap'; convert the bag with "
            f"`ros2 bag convert` (output storage_id: mcap)"
        )
    if len(files) != 1:
        raise DemoError(f"{path}: the bag has {len(files)} storage files: expected exactly 1 .mcap file")
    mcap_path = path / files[0]
    if not mcap_path.is_file():
        raise DemoError(f"{path}: storage file {files[0]} listed in {bag_layout.METADATA_FILE} is missing")
    return mcap_path


@contextlib.contextmanager
def open_mcap(path: Path) -> Iterator[Any]:
    """A seeking ``mcap`` reader (CRCs checked) on ``path``; empty, truncated and non-MCAP files raise DemoError."""
    from mcap.reader import make_reader

    size = path.stat().st_size
    if size == 0:
        raise DemoError(f"{path} is empty (0 bytes): expected an MCAP file; re-record or re-import it")
    with open(path, "rb") as fh:
        if fh.read(8) != b"\x89MCAP0\r\n":
            raise DemoError(
                f"{path} is not an MCAP file (bad magic bytes): expected a .mcap written by rosbag2 or mcap"
            )
        fh.seek(0)
        reader = make_reader(fh, validate_crcs=True)
        try:
            summary = reader.get_summary()
        except Exception as exc:  # noqa: BLE001
            raise DemoError(
                f"{path} is truncated or corrupted ({type(exc).__name__}: {exc}): its summary cannot be read; "
                "an interrupted write? re-record it (or `mcap recover` it)"
            ) from None
        if summary is None:
            raise DemoError(
                f"{path} is truncated: it has no MCAP summary/footer (an interrupted write?); re-record it "
                "(or `mcap recover` it)"
            )
        yield reader


def _read_info(path: Path, reader: Any) -> DemoInfo:
    try:
        records = [m for m in reader.iter_metadata() if m.name == METADATA_RECORD]
    except Exception as exc:  # noqa: BLE001
        raise DemoError(
            f"{path} is corrupted: its metadata records cannot be read ({exc}); re-record it"
        ) from None
    if not records:
        raise DemoError(
            f"{path} is not a demo of rm_sim.demos: it has no '{METADATA_RECORD}' metadata record; convert a "
            "foreign bag or video with `python -m rm_sim.demos import SRC OUT --env ENV_ID`"
        )
    data = records[-1].metadata
    if data.get("format") != FORMAT:
        raise DemoError(f"{path}: demo format {data.get('format')!r} is not supported: expected {FORMAT!r}")
    try:
        info = DemoInfo.from_json(json.loads(data["demo"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise DemoError(
            f"{path} is corrupted: its demo description is invalid ({exc}); re-record it"
        ) from None
    starts = [e.start for e in info.episodes]
    if not info.episodes or starts != [sum(e.length for e in info.episodes[:i]) for i in range(len(starts))]:
        raise DemoError(f"{path} is corrupted: its episodes are empty or not back to back; re-record it")
    return info


def read_info(path: str | Path) -> DemoInfo:
    """The description of a demo without reading its frames (fast)."""
    mcap_path = resolve_mcap(path)
    with open_mcap(mcap_path) as reader:
        return _read_info(mcap_path, reader)


def read_demo(path: str | Path) -> Demo:
    """Load a demo: its description and all frames, checked against it (count, format, episode tags).

    Raises DemoError naming the file for a missing/empty/truncated/corrupted file, a bag that is not a demo,
    or frames that disagree with the description.
    """
    mcap_path = resolve_mcap(path)
    with open_mcap(mcap_path) as reader:
        info = _read_info(mcap_path, reader)
        frames = np.empty((info.num_frames, *info.frame_shape), dtype=np.uint8)
        bounds = {e.start: e for e in info.episodes}
        n = 0
        try:
            for _schema, _channel, message in reader.iter_messages(topics=[info.frame_topic]):
                if n >= len(frames):
                    raise DemoError(
                        f"{mcap_path} is corrupted: it has more than the {len(frames)} frames its description lists"
                    )
                msg = deserialize_message(message.data, Image)
                frames[n] = convert.image_to_frame(msg, colors=info.colors, size=info.size)
                tag = convert.parse_frame_tag(msg.header.frame_id)
                if (tag.t == 0) != (n in bounds):
                    raise DemoError(
                        f"{mcap_path} is corrupted: frame {n} has tag {msg.header.frame_id!r}, which disagrees with "
                        "the episode boundaries of its description; re-record it"
                    )
                n += 1
        except DemoError:
            raise
        except MessageValidationError as exc:
            raise DemoError(f"{mcap_path}: frame {n} does not match the demo's format: {exc}") from None
        except Exception as exc:  # noqa: BLE001  (zstd, CRC, CDR: all mean the bytes are damaged)
            raise DemoError(
                f"{mcap_path} is corrupted at frame {n} ({type(exc).__name__}: {exc}); re-record or re-import it"
            ) from None
    if n != len(frames):
        raise DemoError(
            f"{mcap_path} is truncated or corrupted: {n} frames found, its description lists {len(frames)}"
        )
    return Demo(path=Path(path), info=info, frames=frames)
