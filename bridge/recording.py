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
payloads still queued (measured in ``tests/bridge/test_recording.py``). A
killed recorder leaves no ``metadata.yaml`` and no MCAP summary or footer;
``ros2 bag reindex`` rebuilds the metadata, and :func:`read_messages` reads
such a file as it is.

Reading
-------
:func:`read_messages` is a small non-seeking MCAP reader: it walks the
records in file order (header, schemas, channels, chunks with their
messages) and stops cleanly at a truncated record, so intact and truncated
recordings read the same way (rosbags' own reader needs the footer and the
summary). :func:`load_session` builds a :class:`~lfh_casadi.session.model.Session`
from the ``sample`` messages of a recording; ``lfh fit RECORDING`` uses it
through :data:`lfh_casadi.cli.inputs.READERS`.

:func:`load_frames` indexes the camera frames (``lfh/<robot>/image/<camera>``)
of a recording for ``lfh annotate``: one walk that skips the chunks whose
message index says where every message is (so a long flight's images are
not read), frame times put on the samples' loop time ``t`` through the
shared log time, and frames decoded only when shown (the last few cached).

Examples
--------
>>> with RecordingWriter("flight1") as rec:                          # doctest: +SKIP
...     rec.write("lfh/r1/force", "geometry_msgs/msg/WrenchStamped", t_ns, payload)
>>> session = load_session("flight1")                                # doctest: +SKIP
>>> frames = load_frames("flight1")          # RecordedFrames or None   # doctest: +SKIP
>>> frames(session.t[100]).shape                                     # doctest: +SKIP
(480, 640, 3)
"""

from __future__ import annotations

import bisect
import logging
import struct
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from bridge import decoding as D
from bridge import messages as M
from lfh_casadi.errors import ValidationError
from lfh_casadi.qp.status import Status
from lfh_casadi.session.model import DEFAULT_THETA_BOUNDS, Session

log = logging.getLogger(__name__)

#: Default chunk age [s] after which the open MCAP chunk is written out.
DEFAULT_FLUSH_S = 0.1
#: rosbag2 metadata version written (ROS 2 Jazzy reads 8).
ROSBAG2_VERSION = 8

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


class _TopRecords:
    """The top-level records of one open MCAP file: ``(op, start, length)``.

    Checks the magic, stops at DataEnd/Footer (``ended`` is then True), and
    raises :class:`_Truncated` at a cut.  After each record is handed out the
    file is positioned past it, whether or not the caller read its body (a
    caller may also read on past it, as the chunk indexer does).
    """

    def __init__(self, fh: BinaryIO, file: Path) -> None:
        if fh.read(8) != MCAP_MAGIC:
            raise ValidationError("path", "not an MCAP file (bad magic)", str(file))
        self.fh, self.size, self.ended = fh, file.stat().st_size, False

    def __iter__(self) -> Iterator[tuple[int, int, int]]:
        fh = self.fh
        while True:
            head = fh.read(9)
            if not head:
                return
            if len(head) != 9:
                raise _Truncated
            op, length = head[0], _U64.unpack_from(head, 1)[0]
            if op in (_OP_DATA_END, _OP_FOOTER):
                self.ended = True
                return
            start = fh.tell()
            if start + length > self.size:
                raise _Truncated
            yield op, start, length
            if fh.tell() < start + length:     # the caller skipped (part of) the body
                fh.seek(start + length)


def _inflate(compression: str, records: bytes, usize: int, report) -> bytes | None:
    """An MCAP chunk's records, decompressed; None (counted in ``report``) if it cannot be."""
    try:
        from rosbags.rosbag2.storage_mcap import DECOMPRESSORS

        return DECOMPRESSORS[compression](records, usize)
    except Exception as exc:  # noqa: BLE001 - unknown codec or corrupt chunk
        log.warning("skipping an MCAP chunk (%s): %s", compression, exc)
        report.bad_chunks += 1
        return None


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
            records = _inflate(compression, records, usize, self.report)
            if records is None:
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
            records = _TopRecords(fh, file)
            walk = _Records(report)
            try:
                for op, _start, length in records:
                    for msg in walk.handle(op, _take(fh, length)):
                        if wanted is None or msg.topic in wanted:
                            yield msg
            except _Truncated:
                pass
            except (ValueError, struct.error, IndexError) as exc:
                log.warning("%s: stopped at a corrupt record: %s", file, exc)
            if not records.ended:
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
        smp = D.safe_decode(M.Sample.ros_type, data)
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
        if s.status & (Status.BAD_INPUT | Status.WATCHDOG):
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


# ---------------------------------------------------------------- camera frames

#: encodings shown as they are (colour)
RGB_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8")
#: decoded frames a :class:`RecordedFrames` keeps (a few: stepping back and forth)
FRAME_CACHE = 8
_OP_MESSAGE_INDEX = 0x07
_F64 = struct.Struct("<d")
#: a message record's head: opcode, length, channel id, sequence, log time, publish time
_REC_HEAD = struct.Struct("<BQHIQQ")


@dataclass(frozen=True)
class _Chunk:
    """A compressed chunk: where its records are in the file and how to inflate them."""

    pos: int
    size: int
    compression: str
    usize: int


#: where a message record is: (file index, position, chunk); the position is
#: in the file when chunk is None, else in the chunk's decompressed records
_Loc = tuple[int, int, "_Chunk | None"]


def _sample_t(payload: bytes) -> float | None:
    """The loop time ``t`` [s] of a CDR ``lfh_msgs/Sample`` without decoding the rest.

    Layout after the 4-byte CDR header: ``header.stamp`` (8 bytes),
    ``header.frame_id`` (uint32 length + bytes), padding to 8, float64 ``t``.
    """
    try:
        (n,) = _U32.unpack_from(payload, 12)
        pos = 16 + n
        pos += -pos % 8
        pos += 4
        return float(_F64.unpack_from(payload, pos)[0])
    except struct.error:
        return None


class _FrameIndex:
    """One walk over a recording: where each camera frame is, and the sample clock.

    A chunk followed by its message index records (as rosbags writes them) is
    not read: the index says where each message is. A chunk without a
    complete index (the last one of a killed recording), a compressed chunk,
    or one that declares new channels is read and walked; with ``use_index``
    false every chunk is.
    """

    def __init__(self, report: ReadReport, use_index: bool = True) -> None:
        self.report = report
        self.use_index = use_index
        self.files: list[Path] = []
        #: image topic -> [(log time ns, location)] in file order
        self.images: dict[str, list[tuple[int, _Loc]]] = {}
        #: robot -> [(log time ns, loop time t)] of (some of) its samples
        self.clock: dict[str, list[tuple[int, float]]] = {}
        self.first_ns: int | None = None
        self._walk: _Records = _Records(report)
        self.payloads = _Payloads(self.files)
        self._fi = 0

    @staticmethod
    def kind(topic: str) -> tuple[str, str, str] | None:
        """``("image", robot, camera)`` or ``("sample", robot, "")`` of a topic, else None."""
        parts = topic.lstrip("/").split("/")
        if len(parts) == 4 and parts[0] == "lfh" and parts[2] == "image":
            return "image", parts[1], parts[3]
        if len(parts) == 3 and parts[0] == "lfh" and parts[2] == "sample":
            return "sample", parts[1], ""
        return None

    def _seen(self, log_ns: int) -> None:
        if self.first_ns is None or log_ns < self.first_ns:
            self.first_ns = int(log_ns)

    def add(self, cid: int, log_ns: int, loc: _Loc, payload: bytes) -> None:
        """One message on channel ``cid`` at ``loc`` with its ``payload``."""
        self._seen(log_ns)
        ch = self._walk.channels.get(cid)
        if ch is None:
            self.report.orphans += 1
            return
        self.report.messages += 1
        kind = self.kind(ch[0])
        if kind is None:
            return
        if kind[0] == "image" and ch[1] == M.Image.ros_type:
            self.images.setdefault(ch[0], []).append((int(log_ns), loc))
        elif kind[0] == "sample":
            self._clock_point(kind[1], log_ns, payload)

    def _clock_point(self, robot: str, log_ns: int, payload: bytes | None) -> None:
        t = _sample_t(payload) if payload is not None else None
        if t is not None and np.isfinite(t):
            self.clock.setdefault(robot, []).append((int(log_ns), t))

    def walk_file(self, fi: int, file: Path) -> None:
        """Index one MCAP file (stops cleanly at a truncated record)."""
        self.files.append(file)
        self.report.files.append(file)
        self._fi = fi
        self._walk = _Records(self.report)
        with open(file, "rb") as fh:
            records = _TopRecords(fh, file)
            try:
                for op, start, length in records:
                    if op == _OP_CHUNK:
                        self._chunk(fh, start, length)
                    elif op == _OP_MESSAGE:
                        body = _take(fh, length)
                        cid, _, log_ns, _ = _MSG_HEAD.unpack_from(body, 0)
                        self.add(cid, log_ns, (fi, start - 9, None), body[_MSG_HEAD.size:])
                    elif op in (_OP_SCHEMA, _OP_CHANNEL):
                        for _ in self._walk.handle(op, _take(fh, length)):
                            pass
            except _Truncated:
                pass
            except (ValueError, struct.error, IndexError) as exc:
                log.warning("%s: stopped at a corrupt record: %s", file, exc)
        if not records.ended:
            self.report.truncated = True

    def _chunk(self, fh: BinaryIO, start: int, length: int) -> None:
        fixed = _take(fh, 32)
        usize = _U64.unpack_from(fixed, 16)[0]
        (clen,) = _U32.unpack_from(fixed, 28)
        compression = _take(fh, clen).decode()
        (rlen,) = _U64.unpack_from(_take(fh, 8), 0)
        rpos = fh.tell()
        if rpos + rlen > start + length:
            raise ValueError("chunk records run past the chunk")
        fh.seek(start + length)
        index: dict[int, np.ndarray] = {}
        complete = False
        while True:   # the message index records that follow the chunk
            at = fh.tell()
            head = fh.read(9)
            if len(head) == 9 and head[0] == _OP_MESSAGE_INDEX:
                (n,) = _U64.unpack_from(head, 1)
                body = fh.read(n)
                if len(body) == n:
                    cid, nbytes = struct.unpack_from("<HI", body, 0)
                    index[cid] = np.frombuffer(body, "<u8", count=nbytes // 8,
                                               offset=6).reshape(-1, 2)
                    continue
            # a complete index is followed by a whole record head (the file goes on)
            complete = len(head) == 9
            fh.seek(at)
            break
        after = fh.tell()
        if (self.use_index and complete and index and not compression
                and all(cid in self._walk.channels for cid in index)):
            for cid, pairs in index.items():
                kind = self.kind(self._walk.channels[cid][0])
                self._seen(int(pairs[:, 0].min(initial=2**63 - 1)))
                self.report.messages += len(pairs)
                if kind is None:
                    continue
                topic, ros_type = self._walk.channels[cid]
                if kind[0] == "image" and ros_type == M.Image.ros_type:
                    self.images.setdefault(topic, []).extend(
                        (int(ts), (self._fi, rpos + int(off), None)) for ts, off in pairs)
                elif kind[0] == "sample" and len(pairs):   # the chunk's first sample
                    loc = (self._fi, rpos + int(pairs[0, 1]), None)
                    self._clock_point(kind[1], int(pairs[0, 0]), self.payloads.read(loc, fh))
            return
        fh.seek(rpos)
        records = _take(fh, rlen)
        chunk = None
        if compression:
            records = _inflate(compression, records, usize, self.report)
            if records is None:
                fh.seek(after)
                return
            chunk = _Chunk(rpos, rlen, compression, usize)
        i, n = 0, len(records)
        while i + 9 <= n:
            op = records[i]
            (rec_len,) = _U64.unpack_from(records, i + 1)
            if i + 9 + rec_len > n:
                break
            body = records[i + 9:i + 9 + rec_len]
            if op == _OP_MESSAGE:
                cid, _, log_ns, _ = _MSG_HEAD.unpack_from(body, 0)
                pos = i if chunk is not None else rpos + i
                self.add(cid, log_ns, (self._fi, pos, chunk), body[_MSG_HEAD.size:])
            elif op in (_OP_SCHEMA, _OP_CHANNEL):
                for _ in self._walk.handle(op, body):
                    pass
            i += 9 + rec_len
        fh.seek(after)


class _Payloads:
    """Reads message payloads by location; keeps the last inflated chunk."""

    def __init__(self, files: list[Path]) -> None:
        self.files = files
        self._inflated: tuple[tuple[int, int], bytes] | None = None

    def read(self, loc: _Loc, fh: BinaryIO | None = None) -> bytes | None:
        """The payload of the message record at ``loc`` (None if there is none)."""
        fi, pos, chunk = loc
        if chunk is None:
            if fh is None:
                with open(self.files[fi], "rb") as f:
                    return self.read(loc, f)
            back = fh.tell()
            try:
                fh.seek(pos)
                head = fh.read(_REC_HEAD.size)
                if len(head) != _REC_HEAD.size or head[0] != _OP_MESSAGE:
                    return None
                n = _REC_HEAD.unpack(head)[1] - _MSG_HEAD.size
                data = fh.read(n)
                return data if len(data) == n else None
            finally:
                fh.seek(back)
        key = (fi, chunk.pos)
        if self._inflated is None or self._inflated[0] != key:
            from rosbags.rosbag2.storage_mcap import DECOMPRESSORS

            with open(self.files[fi], "rb") as f:
                f.seek(chunk.pos)
                self._inflated = (key, DECOMPRESSORS[chunk.compression](f.read(chunk.size),
                                                                        chunk.usize))
        records = self._inflated[1]
        if pos + _REC_HEAD.size > len(records) or records[pos] != _OP_MESSAGE:
            return None
        n = _U64.unpack_from(records, pos + 1)[0] - _MSG_HEAD.size
        start = pos + _REC_HEAD.size
        return bytes(records[start:start + n])


def frame_pixels(image: M.Image, depth_max_m: float = 10.0, level_max: int = 255) -> np.ndarray:
    """An image as an RGB(A) uint8 array for display.

    Colour encodings are returned as RGB(A); a ``32FC1`` depth [m] is grey,
    white at 0 m and black at ``depth_max_m`` and beyond (and where there is
    no hit: non-finite or <= 0); other one-channel images are grey, black
    at 0 and white at ``level_max``.
    """
    arr = image.to_array()
    enc = image.encoding
    if enc in ("rgb8", "rgba8"):
        return arr
    if enc in ("bgr8", "bgra8"):
        return np.ascontiguousarray(arr[..., [2, 1, 0, 3][:arr.shape[2]]])
    if enc == "32FC1":
        d = np.asarray(arr, dtype=np.float64)
        ok = np.isfinite(d) & (d > 0)
        level = np.where(ok, 1.0 - np.clip(np.where(ok, d, 0.0) / depth_max_m, 0.0, 1.0), 0.0)
    else:
        level = np.clip(arr.astype(np.float64) / max(level_max, 1), 0.0, 1.0)
    grey = np.round(255.0 * level).astype(np.uint8)
    return np.repeat(grey[:, :, None], 3, axis=2)


class RecordedFrames:
    """The frames of one camera of a recording, looked up by time.

    A frame source for ``lfh annotate`` (:class:`~lfh_casadi.editor.view.AnnotateView`
    takes it as ``frames=``): calling it with a time ``t`` [s] returns the
    frame nearest in time as an RGB uint8 array (see :func:`frame_pixels`),
    or None if that frame cannot be decoded. Frames are decoded when asked
    for; the last :data:`FRAME_CACHE` are kept. Built by :func:`load_frames`.

    Attributes
    ----------
    robot, camera, encoding
        Whose camera, its name and its encoding (``rgb8``, ``32FC1``, ...).
    t
        (K,) frame times [s] in the time of the robot's samples (the session's
        ``t``), sorted.
    cameras
        Every camera of the robot in the recording: name -> encoding.
    truncated
        The recording was cut (killed recorder); ``t`` ends at the cut.
    depth_max_m, level_max
        Display scale of depth / one-channel images (from the first frame).
    decoded
        Frames decoded so far (cache misses).
    """

    def __init__(self, payloads: _Payloads, locs: list[_Loc], t: np.ndarray, robot: str,
                 camera: str, first: M.Image, cameras: dict[str, str],
                 truncated: bool = False, source: str | None = None) -> None:
        self._payloads = payloads
        self._locs = locs
        self.t = np.asarray(t, dtype=float)
        self._t_list = self.t.tolist()
        self.robot, self.camera, self.encoding = robot, camera, first.encoding
        self.cameras = dict(cameras)
        self.truncated = truncated
        self.source = source
        self.depth_max_m = 10.0
        self.level_max = 255
        if first.encoding == "32FC1":
            d = first.to_array()
            d = d[np.isfinite(d) & (d > 0)]
            self.depth_max_m = float(np.percentile(d, 99)) if d.size else 10.0
            self.depth_max_m = max(self.depth_max_m, 1e-3)
        elif first.encoding in ("mono16", "16UC1"):
            self.level_max = max(int(first.to_array().max(initial=0)), 1)
        self.decoded = 0
        self._cache: dict[int, np.ndarray | None] = {}

    def __len__(self) -> int:
        return len(self._t_list)

    def __repr__(self) -> str:
        return (f"RecordedFrames({self.source!r}, robot={self.robot!r}, camera={self.camera!r}, "
                f"{self.encoding}, {len(self)} frames)")

    def index(self, t: float) -> int:
        """Index of the frame nearest in time to ``t`` [s] (ties: the earlier one)."""
        ts = self._t_list
        k = bisect.bisect_left(ts, float(t))
        if k == 0:
            return 0
        if k == len(ts):
            return k - 1
        return k if ts[k] - t < t - ts[k - 1] else k - 1

    def image(self, k: int) -> np.ndarray | None:
        """Frame ``k`` as an RGB uint8 array (None if its payload does not decode)."""
        if k in self._cache:
            img = self._cache.pop(k)
            self._cache[k] = img     # most recent last
            return img
        self.decoded += 1
        data = self._payloads.read(self._locs[k])
        msg = D.safe_decode(M.Image.ros_type, data) if data is not None else None
        img = None
        if msg is not None:
            try:
                img = frame_pixels(msg, self.depth_max_m, self.level_max)
                img.flags.writeable = False
            except (ValidationError, ValueError) as exc:
                log.warning("%s: frame %d of camera %s: %s", self.source, k, self.camera, exc)
        else:
            log.warning("%s: frame %d of camera %s does not decode", self.source, k, self.camera)
        self._cache[k] = img
        while len(self._cache) > FRAME_CACHE:
            del self._cache[next(iter(self._cache))]
        return img

    def __call__(self, t: float) -> np.ndarray | None:
        """The frame nearest in time to ``t`` [s] (see :meth:`image`)."""
        return self.image(self.index(t))


def _session_times(log_ns: np.ndarray, clock: list[tuple[int, float]], first_ns: int) -> np.ndarray:
    """Log times [ns] -> the samples' loop time [s] (interpolated between samples).

    Outside the samples, the nearest sample's offset is kept; without samples
    the time is counted from the recording's first message.
    """
    if not clock:
        return (log_ns - first_ns) * 1e-9
    pts = sorted(clock)
    ref = pts[0][0]   # ns since the epoch do not fit a float64's 53 bits: subtract first
    x = (log_ns - ref).astype(np.float64)
    keep, last = [], -np.inf
    for ns, t in pts:            # increasing loop time only (as sessions keep)
        if t > last:
            keep.append((ns - ref, t))
            last = t
    ns = np.array([p[0] for p in keep], dtype=np.float64)
    tt = np.array([p[1] for p in keep])
    out = np.interp(x, ns, tt)
    lo, hi = x < ns[0], x > ns[-1]
    out[lo] = tt[0] + (x[lo] - ns[0]) * 1e-9
    out[hi] = tt[-1] + (x[hi] - ns[-1]) * 1e-9
    return out


def load_frames(path: str | Path, camera: str | None = None,
                robot: str | None = None) -> RecordedFrames | None:
    """The camera frames of a recording (``.mcap`` file or rosbag2 folder), truncated or not.

    Indexes the ``lfh/<robot>/image/<camera>`` messages (nothing is decoded
    but the first frame of each camera) and maps their log times onto the
    loop time ``t`` of the robot's samples, so the frames line up with
    :func:`load_session`'s session.

    Parameters
    ----------
    path
        The recording.
    camera
        Camera name (``rgb``, ``depth``, ...); default: the first camera with
        a colour encoding (:data:`RGB_ENCODINGS`), else the first ``32FC1``
        depth camera (shown grey), else the first camera.
    robot
        Robot id; default: the robot of the samples, else the only robot
        with images.

    Returns
    -------
    RecordedFrames or None
        None when the recording holds no camera images and no ``camera`` was
        named.

    Raises
    ------
    ValidationError
        ``camera`` is not in the recording (the message lists the cameras
        found), or ``robot`` is ambiguous.
    """
    files = mcap_files(path)
    for use_index in (True, False):
        report = ReadReport()
        idx = _FrameIndex(report, use_index)
        for fi, file in enumerate(files):
            idx.walk_file(fi, file)
        # a channel declared in a chunk that was skipped (not a rosbags writer): read it all
        if not report.orphans:
            break
    if report.truncated:
        log.warning("%s: the recording is truncated (killed recorder?); frames up to the cut",
                    path)
    by_robot: dict[str, dict[str, list[tuple[int, _Loc]]]] = {}
    for topic, items in idx.images.items():
        _, rob, cam = idx.kind(topic)
        by_robot.setdefault(rob, {})[cam] = items
    if robot is None:
        if len(idx.clock) == 1:
            robot = next(iter(idx.clock))
        elif len(by_robot) == 1:
            robot = next(iter(by_robot))
        elif len(by_robot) > 1:
            raise ValidationError("robot", f"the recording holds images of {sorted(by_robot)}; "
                                           "choose one", str(path))
    cams = by_robot.get(robot or "", {})
    firsts: dict[str, M.Image | None] = {}
    for name, items in cams.items():
        data = idx.payloads.read(items[0][1])
        firsts[name] = D.safe_decode(M.Image.ros_type, data) if data is not None else None
    found = {name: (img.encoding if img is not None else "?") for name, img in firsts.items()}
    listing = ", ".join(f"{n} ({e})" for n, e in found.items()) or "none"
    if camera is None:
        if not cams:
            return None
        for want in (lambda e: e in RGB_ENCODINGS, lambda e: e == "32FC1", lambda e: e != "?"):
            camera = next((n for n, e in found.items() if want(e)), None)
            if camera is not None:
                break
        if camera is None:
            raise ValidationError("image", f"no camera's first frame decodes (cameras: {listing})",
                                  str(path))
    elif camera not in cams:
        raise ValidationError("camera", f"no camera {camera!r} in the recording"
                                        f"{f' of robot {robot!r}' if robot else ''}; cameras "
                                        f"found: {listing}", str(path))
    first = firsts[camera]
    if first is None:
        raise ValidationError("camera", f"the first frame of camera {camera!r} does not decode",
                              str(path))
    items = cams[camera]
    log_ns = np.array([ns for ns, _ in items], dtype=np.int64)
    order = np.argsort(log_ns, kind="stable")
    t = _session_times(log_ns[order], idx.clock.get(robot or "", []), idx.first_ns or 0)
    locs = [items[k][1] for k in order]
    return RecordedFrames(idx.payloads, locs, t, robot or "", camera, first, found,
                          truncated=report.truncated, source=str(path))
