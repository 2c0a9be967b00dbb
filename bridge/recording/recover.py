"""Recovering a cut recording: the MCAP summary, footer and ``metadata.yaml`` rebuilt.

A recorder killed by SIGKILL or a power loss leaves its MCAP file without
the summary and footer, and its folder without ``metadata.yaml``: rosbags
cannot open it and the default readers of ``mcap`` fail (the project's own
:func:`~bridge.recording.reader.read_messages` reads it as it is).
:func:`recover` (``lfh record --recover DIR``) rebuilds such a folder so
that any reader opens it:

1. every message up to the cut is read by the tolerant reader (the chunks
   written before the kill; the open chunk, at most ``flush_s`` old, was
   never written);
2. they are written, in file order with their log times, to a new MCAP file
   by :class:`~bridge.recording.writer.RecordingWriter` (in a hidden folder
   inside the recording), which writes the chunk indexes, statistics,
   summary, footer and ``metadata.yaml`` as a clean recording has them;
   payloads that do not decode as their type are left out and counted;
3. the cut file is kept as ``<name>.mcap.cut`` (a hard link: no copy), the
   new file replaces it in one rename, and ``metadata.yaml`` is written
   (temporary file, then rename).

Each step leaves the folder readable: interrupted, a second run starts
again. On a clean recording (footer and ``metadata.yaml`` present) it does
nothing and says so. Run it once the recorder has ended.
"""

from __future__ import annotations

import logging
import os
import shutil
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from bridge.errors import RecordingError
from bridge.recording.reader import (
    MCAP_MAGIC,
    OP_CHUNK,
    OP_FOOTER,
    ChannelTable,
    ReadReport,
    RecordedMessage,
    mcap_files,
    str_at,
    take,
    walk_file,
)
from bridge.recording.writer import COMPRESSIONS, DEFAULT_FLUSH_S, RecordingWriter, lock_file

log = logging.getLogger(__name__)

#: a footer record: opcode, length 20, summary start, summary offset start, summary crc
_FOOTER = struct.Struct("<BQQQI")


@dataclass
class RecoveryReport:
    """What :func:`recover` did.

    Attributes
    ----------
    path
        The rosbag2 folder.
    needed
        ``False`` for a clean recording (nothing was changed).
    messages
        Messages in the recovered file.
    undecodable
        Payloads left out because they do not decode as their type, by topic.
    cut_bytes
        Bytes of the cut file after its last whole record (an unfinished
        write, nothing readable in it).
    backup
        The cut file as it was (``<name>.mcap.cut``), ``None`` if nothing was done.
    compression
        Chunk compression of the recovered file.
    """

    path: Path
    needed: bool = False
    messages: int = 0
    undecodable: dict[str, int] = field(default_factory=dict)
    cut_bytes: int = 0
    backup: Path | None = None
    compression: str = ""

    def summary(self) -> str:
        """One line for the terminal."""
        if not self.needed:
            return f"{self.path}: a clean recording (footer, summary and metadata.yaml); " \
                   "nothing to do"
        dropped = sum(self.undecodable.values())
        text = (f"{self.path}: recovered {self.messages} messages (summary, footer and "
                f"metadata.yaml written, chunks {self.compression or 'uncompressed'})")
        if self.cut_bytes:
            text += f"; {self.cut_bytes} bytes of an unfinished write after the last record"
        if dropped:
            text += f"; {dropped} payloads that do not decode as their type left out"
        return text + f"; the cut file is kept as {self.backup}"


def is_complete(file: Path) -> bool:
    """Whether an MCAP file ends with its footer and closing magic (a writer that closed it)."""
    size = file.stat().st_size
    if size < 8 + _FOOTER.size + 8:
        return False
    with open(file, "rb") as fh:
        fh.seek(size - _FOOTER.size - 8)
        tail = fh.read()
    op, length, summary_start, _, _ = _FOOTER.unpack_from(tail, 0)
    return (tail[-8:] == MCAP_MAGIC and op == OP_FOOTER and length == 20
            and 0 < summary_start < size)


def needs_recovery(path: str | Path) -> bool:
    """Whether a rosbag2 folder lacks ``metadata.yaml`` or has an MCAP file without a footer."""
    path = Path(path)
    return not (path / "metadata.yaml").exists() or not all(map(is_complete, mcap_files(path)))


def _chunk_compression(file: Path) -> str:
    """Compression of the first chunk of a file (``""``: none, or no chunk)."""
    def visit(fh: BinaryIO, op: int, _start: int, length: int):
        if op != OP_CHUNK:
            return None
        head = take(fh, min(length, 32 + 64))
        return [str_at(head, 28)[0]]

    for name in walk_file(file, ReadReport(), visit):
        return name
    return ""


def _read_cut(file: Path, report: RecoveryReport) -> Iterator[RecordedMessage]:
    """Every message of one file up to its cut, streamed; fills ``cut_bytes`` at the end."""
    read = ReadReport()
    table = ChannelTable(read)
    end = [8]

    def visit(fh: BinaryIO, op: int, start: int, length: int):
        body = take(fh, length)
        end[0] = start + length
        return table.handle(op, body)

    yield from walk_file(file, read, visit)
    report.cut_bytes = max(0, file.stat().st_size - end[0]) if read.truncated else 0
    if read.bad_chunks:
        log.warning("%s: %d chunks could not be decompressed (left out)", file, read.bad_chunks)


def _backup_name(file: Path) -> Path:
    backup = file.with_name(file.name + ".cut")
    n = 1
    while backup.exists():
        n += 1
        backup = file.with_name(f"{file.name}.cut{n}")
    return backup


def recover(path: str | Path, compression: str | None = None) -> RecoveryReport:
    """Rebuild the MCAP summary, footer and ``metadata.yaml`` of a cut recording.

    Parameters
    ----------
    path
        The rosbag2 folder ``lfh record`` wrote.
    compression
        Chunk compression of the rebuilt file (one of
        :data:`~bridge.recording.writer.COMPRESSIONS`); default: that of the
        cut file's chunks.

    Returns
    -------
    RecoveryReport
        ``needed`` is ``False`` (and nothing changed) for a clean recording.

    Raises
    ------
    RecordingError
        ``path`` is not a rosbag2 folder with one MCAP file, the file is
        not MCAP, or its recorder still writes it.
    """
    path = Path(path)
    if not path.is_dir():
        raise RecordingError("path", "expected the rosbag2 folder lfh record wrote (the one "
                                     "holding the .mcap file)", str(path))
    if compression is not None and compression not in COMPRESSIONS:
        raise RecordingError("compression", f"expected one of {', '.join(COMPRESSIONS)}, "
                                            f"got {compression!r}")
    files = mcap_files(path)
    if len(files) != 1:
        raise RecordingError("path", f"{len(files)} .mcap files in the folder; recovery "
                                     "rebuilds a folder of one (as lfh record writes)", str(path))
    (src,) = files
    report = RecoveryReport(path)
    if not needs_recovery(path):
        return report
    report.needed = True
    with open(src, "rb") as held:   # the writer's lock: no recorder writes it, no other recovery
        if not lock_file(held):
            raise RecordingError("path", "is being written (its recorder still runs, or another "
                                         "recovery): stop it, then recover", str(src))
        _rebuild(src, report, compression)
    return report


def _rebuild(src: Path, report: RecoveryReport, compression: str | None) -> None:
    """Rebuild the one MCAP file ``src`` (steps 2 and 3 of the module docstring)."""
    path = report.path
    if compression is None:
        report.compression = _chunk_compression(src)
    else:
        report.compression = "" if compression == "none" else compression
    work = path / ".recover"
    if work.exists():
        shutil.rmtree(work)       # what an interrupted run left; the recording is untouched
    work.mkdir()
    try:
        out = RecordingWriter(work / path.name, DEFAULT_FLUSH_S,
                              compression=report.compression or "none")
        with out:
            for m in _read_cut(src, report):
                out.write(m.key, m.ros_type, m.log_time_ns, m.data)
        report.messages = out.messages
        report.undecodable = {"/" + k: n for k, n in out.undecodable.items()}
        with open(out.mcap_path, "rb") as fh:
            os.fsync(fh.fileno())
        report.backup = _backup_name(src)
        try:
            os.link(src, report.backup)
        except OSError:           # no hard links here: a copy
            shutil.copy2(src, report.backup)
        os.replace(out.mcap_path, src)
        meta = (out.path / "metadata.yaml").read_text()
        if src.name != out.mcap_path.name:
            meta = meta.replace(out.mcap_path.name, src.name)
        tmp = path / "metadata.yaml.tmp"
        tmp.write_text(meta)
        os.replace(tmp, path / "metadata.yaml")
    finally:
        shutil.rmtree(work, ignore_errors=True)
