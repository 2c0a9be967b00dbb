"""The tolerant MCAP reader: every message of a recording, truncated or not.

:func:`read_messages` is a small non-seeking MCAP reader: it walks the
records in file order (header, schemas, channels, chunks with their
messages) and stops cleanly at a truncated record, so intact and truncated
recordings read the same way (rosbags' own reader needs the footer and the
summary). A corrupt record stops the file there with a warning.

The walk is shared with the frame index (:mod:`bridge.recording.frames`):
:func:`walk_file` hands out the top-level records of one file and handles
the cut, :func:`chunk_records` the records inside a chunk, and
:class:`ChannelTable` the schemas and channels declared so far.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, TypeVar

from bridge.errors import RecordingError

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 1, 2, 3, 4, 5, 6
OP_MESSAGE_INDEX = 0x07
OP_DATA_END = 0x0F
U16 = struct.Struct("<H")
U32 = struct.Struct("<I")
U64 = struct.Struct("<Q")
#: a message record's body head: channel id, sequence, log time, publish time
MSG_HEAD = struct.Struct("<HIQQ")
#: a record's head: opcode, length
RECORD_HEAD = 9

_T = TypeVar("_T")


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
    """Return the MCAP files of a recording: a ``.mcap`` file, or those of a rosbag2 folder.

    Raises
    ------
    RecordingError
        ``path`` is neither a file nor a folder, or a folder without ``.mcap`` files.
    """
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise RecordingError("path", "no such recording (expected a .mcap file or a rosbag2 "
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
        raise RecordingError("path", "a folder without .mcap files (rosbag2 recordings "
                                     "with MCAP storage only)", str(path))
    return files


class Truncated(Exception):
    """The file ends inside a record (internal: caught by :func:`walk_file`)."""


def take(buf: BinaryIO, n: int) -> bytes:
    """Read exactly ``n`` bytes; :class:`Truncated` if the file ends first."""
    data = buf.read(n)
    if len(data) != n:
        raise Truncated
    return data


class _TopRecords:
    """The top-level records of one open MCAP file: ``(op, start, length)``.

    Checks the magic, stops at DataEnd/Footer (``ended`` is then True), and
    raises :class:`Truncated` at a cut.  After each record is handed out the
    file is positioned past it, whether or not the caller read its body (a
    caller may also read on past it, as the chunk indexer does).
    """

    def __init__(self, fh: BinaryIO, file: Path) -> None:
        if fh.read(8) != MCAP_MAGIC:
            raise RecordingError("path", "not an MCAP file (bad magic); pass the .mcap file "
                                         "or the rosbag2 folder of a recording", str(file))
        self.fh, self.size, self.ended = fh, file.stat().st_size, False

    def __iter__(self) -> Iterator[tuple[int, int, int]]:
        fh = self.fh
        while True:
            head = fh.read(RECORD_HEAD)
            if not head:
                return
            if len(head) != RECORD_HEAD:
                raise Truncated
            op, length = head[0], U64.unpack_from(head, 1)[0]
            if op in (OP_DATA_END, OP_FOOTER):
                self.ended = True
                return
            start = fh.tell()
            if start + length > self.size:
                raise Truncated
            yield op, start, length
            if fh.tell() < start + length:     # the caller skipped (part of) the body
                fh.seek(start + length)


#: what :func:`walk_file` calls per top-level record: ``(file, op, start, length)``
#: -> the items it yields for that record (or None)
Visitor = Callable[[BinaryIO, int, int, int], "Iterable[_T] | None"]


def walk_file(file: Path, report: ReadReport, visit: Visitor) -> Iterator[_T]:
    """Call ``visit`` on every top-level record of one MCAP file, yielding what it returns.

    The file is positioned at the record's body (``start``, ``length`` bytes)
    when ``visit`` is called. A cut (:class:`Truncated`) ends the file
    silently, a corrupt record with a warning; either way ``report.truncated``
    says whether the file ended without its footer.

    Raises
    ------
    RecordingError
        The file is not an MCAP file.
    """
    report.files.append(file)
    with open(file, "rb") as fh:
        records = _TopRecords(fh, file)
        try:
            for op, start, length in records:
                items = visit(fh, op, start, length)
                if items is not None:
                    yield from items
        except Truncated:
            pass
        except (ValueError, struct.error, IndexError) as exc:   # RecordingError included
            log.warning("%s: stopped at a corrupt record: %s", file, exc)
        if not records.ended:
            report.truncated = True


def inflate(compression: str, records: bytes, usize: int,
            report: ReadReport | None = None) -> bytes | None:
    """Return a chunk's records decompressed; None (counted in ``report``) if they cannot be."""
    try:
        from rosbags.rosbag2.storage_mcap import DECOMPRESSORS

        return DECOMPRESSORS[compression](records, usize)
    except Exception as exc:  # noqa: BLE001 - unknown codec or corrupt chunk
        log.warning("skipping an MCAP chunk (%s): %s", compression, exc)
        if report is not None:
            report.bad_chunks += 1
        return None


def chunk_records(records: bytes) -> Iterator[tuple[int, int, bytes]]:
    """``(op, offset, body)`` of the records in a chunk's (decompressed) records.

    ``offset`` is where the record's head starts in ``records``; a record
    running past the end ends the walk.
    """
    i, n = 0, len(records)
    while i + RECORD_HEAD <= n:
        op = records[i]
        (length,) = U64.unpack_from(records, i + 1)
        end = i + RECORD_HEAD + length
        if end > n:
            return
        yield op, i, records[i + RECORD_HEAD:end]
        i = end


def str_at(data: bytes, pos: int) -> tuple[str, int]:
    """Return the MCAP string (uint32 length, bytes) at ``pos`` and the position after it."""
    (n,) = U32.unpack_from(data, pos)
    end = pos + 4 + n
    if end > len(data):
        raise RecordingError("record", f"a string of {n} bytes at byte {pos} runs past its "
                                       f"record of {len(data)} bytes (a corrupt file: the rest "
                                       "of it is skipped)")
    return data[pos + 4:end].decode(), end


class ChannelTable:
    """The schemas and channels declared so far in one file, and its messages.

    Parameters
    ----------
    report
        Counts the messages and the orphans (messages on undeclared channels).
    """

    def __init__(self, report: ReadReport) -> None:
        self.schemas: dict[int, str] = {}
        #: channel id -> (topic, ROS type)
        self.channels: dict[int, tuple[str, str]] = {}
        self.report = report

    def declare(self, op: int, body: bytes) -> None:
        """Take in a schema or channel record."""
        if op == OP_SCHEMA:
            (sid,) = U16.unpack_from(body, 0)
            name, _ = str_at(body, 2)
            self.schemas[sid] = name
        elif op == OP_CHANNEL:
            cid, sid = struct.unpack_from("<HH", body, 0)
            topic, _ = str_at(body, 4)
            self.channels[cid] = (topic, self.schemas.get(sid, ""))

    def handle(self, op: int, body: bytes) -> Iterator[RecordedMessage]:
        """Yield the messages of one record (a message, a chunk); declare schemas, channels."""
        if op == OP_MESSAGE:
            cid, _, log_time, _ = MSG_HEAD.unpack_from(body, 0)
            ch = self.channels.get(cid)
            if ch is None:
                self.report.orphans += 1
                return
            self.report.messages += 1
            yield RecordedMessage(ch[0], ch[1], log_time, body[MSG_HEAD.size:])
        elif op in (OP_SCHEMA, OP_CHANNEL):
            self.declare(op, body)
        elif op == OP_CHUNK:
            yield from self._chunk(body)

    def _chunk(self, body: bytes) -> Iterator[RecordedMessage]:
        usize = U64.unpack_from(body, 16)[0]
        compression, pos = str_at(body, 28)
        (rlen,) = U64.unpack_from(body, pos)
        records = body[pos + 8:pos + 8 + rlen]
        if compression:
            records = inflate(compression, records, usize, self.report)
            if records is None:
                return
        for op, _, rec in chunk_records(records):
            yield from self.handle(op, rec)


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

    Raises
    ------
    RecordingError
        No such recording, or a file that is not MCAP.
    """
    report = ReadReport() if report is None else report
    wanted = None if topics is None else set(topics)
    for file in mcap_files(path):
        table = ChannelTable(report)

        def visit(fh: BinaryIO, op: int, _start: int, length: int,
                  table: ChannelTable = table) -> Iterator[RecordedMessage]:
            return table.handle(op, take(fh, length))

        for msg in walk_file(file, report, visit):
            if wanted is None or msg.topic in wanted:
                yield msg
