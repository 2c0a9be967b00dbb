"""Recordings: rosbag2 folders with MCAP storage, written and read back.

Writing
-------
:class:`RecordingWriter` wraps ``rosbags.rosbag2.Writer`` (metadata version 8,
storage plugin ``mcap``) and stores each payload **as received** (raw CDR
bytes, no decode / re-encode) on the ROS 2 topic of its key
(``lfh/r1/force`` -> ``/lfh/r1/force``). The result opens in Foxglove (the
``.mcap`` file) and in ``ros2 bag info/play`` (the folder, Jazzy or later).

rosbags' MCAP writer keeps the open chunk in memory and closes it at 1 MiB,
which at 1 kHz is about 0.5 s of data: a killed recorder (SIGKILL, power
loss) loses the open chunk. :class:`RecordingWriter` therefore also closes
the chunk when it is older than ``flush_s`` (0.1 s by default) and flushes
the file to the OS, so a killed recorder loses at most ``flush_s`` plus the
payloads still queued (measured in ``tests/test_bus_recording.py``). A
killed recorder leaves no ``metadata.yaml`` and no MCAP summary or footer;
``ros2 bag reindex`` rebuilds the metadata, and :func:`read_messages` reads
such a file as it is.

Reading
-------
:func:`read_messages` is a small non-seeking MCAP reader: it walks the
records in file order (header, schemas, channels, chunks with their
messages) and stops cleanly at a truncated record, so intact and truncated
recordings read the same way (rosbags' own reader needs the footer and the
summary). :func:`load_session` builds a :class:`~lfh_casadi.session.Session`
from the ``sample`` messages of a recording; ``lfh fit RECORDING`` uses it
through :data:`lfh_casadi.session_io.READERS`.

Examples
--------
>>> with RecordingWriter("flight1") as rec:                          # doctest: +SKIP
...     rec.write("lfh/r1/force", "geometry_msgs/msg/WrenchStamped", t_ns, payload)
>>> session = load_session("flight1")                                # doctest: +SKIP
"""

from __future__ import annotations

import logging
import struct
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from lfh_casadi.errors import ValidationError
from lfh_casadi.session import DEFAULT_THETA_BOUNDS, Session

from . import messages as M

log = logging.getLogger(__name__)

#: Default chunk age [s] after which the open MCAP chunk is written out.
DEFAULT_FLUSH_S = 0.1
#: rosbag2 metadata version written (ROS 2 Jazzy reads 8).
ROSBAG2_VERSION = 8
#: Sample status bit set by the haptic loop when a watchdog scaled the force
#: (``bridge.nodes.haptic.STATUS_WATCHDOG``); such samples are left out of sessions.
STATUS_WATCHDOG = 64
#: Sample status bit of a non-finite QP input (``Sample.msg`` STATUS_BAD_INPUT).
STATUS_BAD_INPUT = 4

MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 1, 2, 3, 4, 5, 6
_OP_DATA_END = 0x0F
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_MSG_HEAD = struct.Struct("<HIQQ")


def ros_topic(key: str) -> str:
    """The rosbag2 / ROS 2 topic of a bus key (``"/" + key``)."""
    return "/" + str(key).lstrip("/")


# ---------------------------------------------------------------- writing


def _flushing_writer_classes() -> tuple[type, Any]:
    """Rosbags' Writer with an MCAP storage that closes chunks by age (built once)."""
    global _CLASSES
    if _CLASSES is not None:
        return _CLASSES
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.storage_mcap import McapWriter

    class FlushingMcapWriter(McapWriter):
        """MCAP storage that can write out its open chunk on demand."""

        def flush(self) -> bool:
            """Close the open chunk (if it holds messages) and flush the file.

            Returns
            -------
            bool
                Whether a chunk was written.
            """
            if not self.chunk.msgs:
                return False
            self.close_chunk()
            self.bio.flush()
            return True

        def chunk_start_ns(self) -> int:
            """Log time of the first message in the open chunk (max int if empty)."""
            return int(self.chunk.message_start_time)

    class Rosbag2Writer(Writer):
        """rosbags' rosbag2 Writer using :class:`FlushingMcapWriter` for MCAP."""

        STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: FlushingMcapWriter}

    _CLASSES = (Rosbag2Writer, StoragePlugin.MCAP)
    return _CLASSES


_CLASSES: tuple[type, Any] | None = None


class RecordingWriter:
    """A rosbag2 folder with MCAP storage, written payload by payload.

    Not thread-safe: one thread writes (the recorder's writer thread).

    Parameters
    ----------
    path
        The rosbag2 folder to create (must not exist); the MCAP file is
        ``path/<name>.mcap``.
    flush_s
        Write out the open chunk once it is this old [s] (also checked by
        :meth:`flush_due` between payloads). A killed writer loses at most
        about this much.
    """

    def __init__(self, path: str | Path, flush_s: float = DEFAULT_FLUSH_S) -> None:
        if not (isinstance(flush_s, (int, float)) and 0 < flush_s <= 60):
            raise ValidationError("flush_s", f"expected a chunk age in (0, 60] s, got {flush_s!r}")
        self.path = Path(path)
        if self.path.exists():
            raise ValidationError("path", "exists already; a recording is never overwritten "
                                          "(choose a new folder)", str(self.path))
        writer_cls, mcap = _flushing_writer_classes()
        self.flush_s = float(flush_s)
        self._writer = writer_cls(self.path, version=ROSBAG2_VERSION, storage_plugin=mcap)
        self._connections: dict[str, Any] = {}
        self._chunk_opened: float | None = None
        self.messages = 0
        self.bytes = 0
        self.chunks_flushed = 0
        self._open = False

    @property
    def mcap_path(self) -> Path:
        """The MCAP file inside the folder."""
        return self.path / f"{self.path.name}.mcap"

    def open(self) -> RecordingWriter:
        """Create the folder and the MCAP file."""
        self._writer.open()
        self._open = True
        return self

    def __enter__(self) -> RecordingWriter:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def write(self, key: str, ros_type: str, log_time_ns: int, data: bytes | memoryview) -> None:
        """Store one raw CDR payload of ``ros_type`` received on ``key`` at ``log_time_ns``."""
        conn = self._connections.get(key)
        if conn is None:
            conn = self._writer.add_connection(ros_topic(key), ros_type,
                                               typestore=M.typestore())
            self._connections[key] = conn
        self._writer.write(conn, int(log_time_ns), data)
        self.messages += 1
        self.bytes += len(data)
        if self._chunk_opened is None:
            self._chunk_opened = time.monotonic()

    def flush_due(self, now: float | None = None) -> bool:
        """Write out the open chunk if it is older than ``flush_s``; whether it did."""
        if self._chunk_opened is None:
            return False
        now = time.monotonic() if now is None else now
        if now - self._chunk_opened < self.flush_s:
            return False
        return self.flush()

    def flush(self) -> bool:
        """Write out the open chunk now and flush the file to the OS."""
        storage = self._writer.storage
        self._chunk_opened = None
        if storage is None:
            return False
        done = storage.flush()
        self.chunks_flushed += int(done)
        return done

    def close(self) -> None:
        """Write the MCAP summary and footer and ``metadata.yaml``."""
        if self._open:
            self._open = False
            self._writer.close()


# ---------------------------------------------------------------- reading


@dataclass(frozen=True)
class RecordedMessage:
    """One message of a recording, in file order.

    Attributes
    ----------
    topic
        ROS 2 topic (``/lfh/r1/force``); the bus key is ``topic[1:]``.
    ros_type
        Message type (``geometry_msgs/msg/WrenchStamped``).
    log_time_ns
        Time the recorder received it [ns since the epoch].
    data
        The raw CDR payload.
    """

    topic: str
    ros_type: str
    log_time_ns: int
    data: bytes

    @property
    def key(self) -> str:
        """The bus key (``lfh/r1/force``)."""
        return self.topic.lstrip("/")


@dataclass
class ReadReport:
    """What :func:`read_messages` found besides the messages."""

    #: files read
    files: list[Path] = field(default_factory=list)
    #: a file ended inside a record, or without the MCAP footer (killed writer)
    truncated: bool = False
    #: messages read
    messages: int = 0
    #: messages on channels that were never declared (skipped)
    orphans: int = 0
    #: chunks that could not be decompressed (skipped)
    bad_chunks: int = 0


def mcap_files(path: str | Path) -> list[Path]:
    """The MCAP files of a recording: a ``.mcap`` file, or those of a rosbag2 folder."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise ValidationError("path", "no such recording (expected a .mcap file or a rosbag2 "
                                      "folder)", str(path))
    files: list[Path] = []
    meta = path / "metadata.yaml"
    if meta.exists():
        try:
            from ruamel.yaml import YAML

            info = YAML(typ="safe").load(meta.read_text())["rosbag2_bagfile_information"]
            files = [path / p for p in info.get("relative_file_paths", [])]
        except Exception as exc:  # noqa: BLE001 - a broken metadata.yaml: fall back to a glob
            log.warning("%s: unreadable metadata.yaml (%s); reading every .mcap file", meta, exc)
            files = []
        files = [f for f in files if f.suffix == ".mcap" and f.exists()]
    if not files:
        files = sorted(path.glob("*.mcap"))
    if not files:
        raise ValidationError("path", "a folder without .mcap files (rosbag2 recordings "
                                      "with MCAP storage only)", str(path))
    return files


class _Truncated(Exception):
    pass


def _take(buf: BinaryIO, n: int) -> bytes:
    data = buf.read(n)
    if len(data) != n:
        raise _Truncated
    return data


def _str_at(data: bytes, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(data, pos)
    end = pos + 4 + n
    if end > len(data):
        raise ValueError("string runs past its record")
    return data[pos + 4:end].decode(), end


class _Records:
    """State of one file walk: channels, schemas."""

    def __init__(self, report: ReadReport) -> None:
        self.schemas: dict[int, str] = {}
        self.channels: dict[int, tuple[str, str]] = {}
        self.report = report

    def handle(self, op: int, body: bytes) -> Iterator[RecordedMessage]:
        if op == _OP_MESSAGE:
            cid, _, log_time, _ = _MSG_HEAD.unpack_from(body, 0)
            ch = self.channels.get(cid)
            if ch is None:
                self.report.orphans += 1
                return
            self.report.messages += 1
            yield RecordedMessage(ch[0], ch[1], log_time, body[_MSG_HEAD.size:])
        elif op == _OP_SCHEMA:
            (sid,) = _U16.unpack_from(body, 0)
            name, _ = _str_at(body, 2)
            self.schemas[sid] = name
        elif op == _OP_CHANNEL:
            cid, sid = struct.unpack_from("<HH", body, 0)
            topic, _ = _str_at(body, 4)
            self.channels[cid] = (topic, self.schemas.get(sid, ""))
        elif op == _OP_CHUNK:
            yield from self._chunk(body)

    def _chunk(self, body: bytes) -> Iterator[RecordedMessage]:
        usize = _U64.unpack_from(body, 16)[0]
        compression, pos = _str_at(body, 28)
        (rlen,) = _U64.unpack_from(body, pos)
        records = body[pos + 8:pos + 8 + rlen]
        if compression:
            try:
                from rosbags.rosbag2.storage_mcap import DECOMPRESSORS

                records = DECOMPRESSORS[compression](records, usize)
            except Exception as exc:  # noqa: BLE001 - unknown codec or corrupt chunk
                log.warning("skipping an MCAP chunk (%s): %s", compression, exc)
                self.report.bad_chunks += 1
                return
        i, n = 0, len(records)
        while i + 9 <= n:
            op = records[i]
            (length,) = _U64.unpack_from(records, i + 1)
            if i + 9 + length > n:
                break
            yield from self.handle(op, records[i + 9:i + 9 + length])
            i += 9 + length


def read_messages(path: str | Path, report: ReadReport | None = None,
                  topics: Iterable[str] | None = None) -> Iterator[RecordedMessage]:
    """Every message of a recording in file order; a truncated file reads up to its cut.

    Parameters
    ----------
    path
        A ``.mcap`` file or a rosbag2 folder with MCAP storage.
    report
        Filled with what was read (files, truncation, skipped records).
    topics
        Only these ROS 2 topics (``/lfh/r1/sample``); default: all.
    """
    report = ReadReport() if report is None else report
    wanted = None if topics is None else set(topics)
    for file in mcap_files(path):
        report.files.append(file)
        with open(file, "rb") as fh:
            if fh.read(8) != MCAP_MAGIC:
                raise ValidationError("path", "not an MCAP file (bad magic)", str(file))
            walk = _Records(report)
            ended = False
            try:
                while True:
                    head = fh.read(9)
                    if not head:
                        break
                    if len(head) != 9:
                        raise _Truncated
                    op, length = head[0], _U64.unpack_from(head, 1)[0]
                    if op in (_OP_DATA_END, _OP_FOOTER):
                        ended = True
                        break
                    body = _take(fh, length)
                    for msg in walk.handle(op, body):
                        if wanted is None or msg.topic in wanted:
                            yield msg
            except _Truncated:
                pass
            except (ValueError, struct.error, IndexError) as exc:
                log.warning("%s: stopped at a corrupt record: %s", file, exc)
            if not ended:
                report.truncated = True


# ---------------------------------------------------------------- sessions


def samples(path: str | Path, robot: str | None = None,
            report: ReadReport | None = None) -> tuple[list[M.Sample], int]:
    """The decoded ``sample`` messages of one robot, and how many were malformed.

    Parameters
    ----------
    robot
        Robot id; default: the only robot with samples in the recording.
    """
    report = ReadReport() if report is None else report
    by_robot: dict[str, list[bytes]] = {}
    for msg in read_messages(path, report):
        parts = msg.key.split("/")
        if len(parts) == 3 and parts[0] == "lfh" and parts[2] == "sample":
            by_robot.setdefault(parts[1], []).append(msg.data)
    if robot is None:
        if len(by_robot) > 1:
            raise ValidationError("robot", f"the recording holds samples of {sorted(by_robot)}; "
                                           "choose one", str(path))
        robot = next(iter(by_robot), None)
    raw = by_robot.get(robot or "", [])
    out, bad = [], 0
    for data in raw:
        smp = M.safe_decode(M.Sample.ros_type, data)
        if smp is None:
            bad += 1
        else:
            out.append(smp)
    return out, bad


def session_from_samples(items: Iterable[M.Sample], source: str | None = None,
                         theta_bounds: tuple[float, float] = DEFAULT_THETA_BOUNDS) -> Session:
    """A session from haptic-loop samples (the documented rule of docs/rig.md).

    Left out: samples with ``BAD_INPUT`` or the watchdog bit (their force was
    not the QP's), with non-finite inputs, and with a loop time ``t`` that does
    not increase. Group names are the longest gains list seen (groups are only
    ever appended); ``theta0`` holds the gains of each group's first sample
    (a warning says when gains changed during the flight); ``k_f`` and
    ``dt_ref`` are those of the first sample. Rows are padded to the largest
    row count (``group = -1`` in unused slots).
    """
    kept: list[M.Sample] = []
    last_t = -np.inf
    for s in items:
        if s.status & (STATUS_BAD_INPUT | STATUS_WATCHDOG):
            continue
        if not (np.isfinite(s.x_p).all() and np.isfinite(s.x_v).all()
                and np.isfinite(s.x_vd).all() and np.isfinite(s.u_ref).all()):
            continue
        if not s.t > last_t:
            continue
        last_t = s.t
        kept.append(s)
    if not kept:
        raise ValidationError("sample", "no usable haptic-loop samples (lfh/<robot>/sample) "
                                        "in the recording", source)
    first = kept[0]
    d = first.dim
    kept = [s for s in kept if s.dim == d]
    names: tuple[str, ...] = ()
    theta: dict[str, tuple[float, float]] = {}
    changed = False
    for s in kept:
        g = s.gains.group_names
        if len(g) > len(names):
            if g[:len(names)] != names:
                raise ValidationError("gains", f"group names changed during the flight "
                                               f"({names} -> {g})", source)
            names = g
        for name, k in s.gains.as_dict().items():
            if name not in theta:
                theta[name] = k
            elif theta[name] != k:
                changed = True
    if changed:
        log.warning("%s: gains changed during the flight; theta0 = each group's first gains",
                    source)
    n = len(kept)
    m = max(max(s.constraints.constraints.m for s in kept), 1)
    arr = {k: np.zeros((n, d)) for k in ("x_p", "x_v", "x_vd", "u_ref")}
    h = np.zeros((n, m))
    grad = np.zeros((n, m, d))
    hess = np.zeros((n, m, d, d))
    group = -np.ones((n, m), dtype=np.int64)
    t = np.zeros(n)
    for j, s in enumerate(kept):
        t[j] = s.t
        for name in ("x_p", "x_v", "x_vd", "u_ref"):
            arr[name][j] = getattr(s, name)
        rows = s.constraints.constraints
        r = rows.m
        h[j, :r], grad[j, :r], hess[j, :r], group[j, :r] = rows.h, rows.grad, rows.hess, rows.group
    theta0 = np.array([theta[g] for g in names], dtype=float).reshape(len(names), 2)
    return Session(t=t, h=h, grad_h=grad, hess_h=hess, group=group, group_names=names,
                   theta0=theta0, k_f=first.k_f, theta_bounds=theta_bounds,
                   dt_ref=first.dt_ref, source=source, **arr)


def load_session(path: str | Path, robot: str | None = None) -> Session:
    """The session of a recording (``.mcap`` file or rosbag2 folder), truncated or not."""
    report = ReadReport()
    items, bad = samples(path, robot, report)
    if report.truncated:
        log.warning("%s: the recording is truncated (killed recorder?); read %d messages up "
                    "to the cut", path, report.messages)
    if bad:
        log.warning("%s: %d malformed sample payloads skipped", path, bad)
    return session_from_samples(items, source=str(path))
