"""Damaged recordings read as far as they go: what ``ros2 bag reindex`` and ``mcap recover`` get back.

* An MCAP file without summary or footer (its recorder was killed, the disk filled up, the file was cut):
  :class:`SalvagedMcap` reads it record by record with mcap's record classes (``mcap.records``) and
  ``mcap.stream_reader.breakup_chunk``: every complete chunk, then what streaming decompression of the
  cut chunk yields (zstd's decompressobj returns the bytes its input determines), every complete record
  of those.  :attr:`SalvagedMcap.note` says what was lost.
* A sqlite3 storage file with a write-ahead log its writer never merged (``-wal``, ``-shm`` beside it):
  rosbags opens sqlite3 files ``immutable``, which ignores the log.  :func:`merged_copy` copies the
  file and its log to a temporary directory and checkpoints the copy there (the input is never written).
"""

from __future__ import annotations

import shutil
import sqlite3
import struct
import tempfile
from collections import Counter
from collections.abc import Collection, Iterator
from io import BytesIO
from pathlib import Path

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import MAGIC_SIZE, breakup_chunk
from rosbags.interfaces import (
    Connection,
    ConnectionExtRosbag2,
    MessageDefinition,
    MessageDefinitionFormat,
)
from rosbags.rosbag2.metadata import parse_qos

MAGIC = b'\x89MCAP0\r\n'
FORMATS = {
    'ros2msg': MessageDefinitionFormat.MSG,
    'ros2idl': MessageDefinitionFormat.IDL,
    'omgidl': MessageDefinitionFormat.IDL,
}


class SalvageError(RuntimeError):
    """Nothing of the file can be read (the reason)."""


def _decompress_partial(compression: str, data: bytes) -> bytes:
    """What streaming decompression of the first bytes of a chunk's records yields."""
    if compression == '':
        return data
    if compression == 'zstd':
        try:
            return bytes(zstandard.ZstdDecompressor().decompressobj().decompress(data))
        except zstandard.ZstdError:
            return b''
    if compression == 'lz4':
        try:
            return bytes(lz4.frame.LZ4FrameDecompressor().decompress(data))
        except RuntimeError:  # the frame's start unreadable: nothing of the chunk
            return b''
    return b''


def _parse(opcode: int, body: bytes) -> Schema | Channel | Message | None:
    stream = ReadDataStream(BytesIO(body))
    if opcode == Opcode.SCHEMA:
        return Schema.read(stream)
    if opcode == Opcode.CHANNEL:
        return Channel.read(stream)
    if opcode == Opcode.MESSAGE:
        return Message.read(stream, len(body))
    return None


def _complete_records(data: bytes) -> tuple[list[Schema | Channel | Message], int]:
    """The complete records at the start of ``data`` (a cut chunk's decompressed bytes) and the bytes
    they take."""
    out: list[Schema | Channel | Message] = []
    pos = 0
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from('<BQ', data, pos)
        end = pos + 9 + length
        if end > len(data):
            break
        try:
            record = _parse(opcode, data[pos + 9 : end])
        except (McapError, struct.error, UnicodeDecodeError, ValueError):
            break
        if record is not None:
            out.append(record)
        pos = end
    return out, pos


class SalvagedMcap:
    """An MCAP file read without its summary: ``connections`` (rosbags Connections, counted) and
    ``messages(connections)`` as rosbags' storage readers give them, in file order.

    The file is read twice: once to find the channels and count their messages (and what was lost),
    once to give the messages."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.size = self.path.stat().st_size
        self.complete_chunks = 0
        self.bad_chunks = 0
        self.cut_chunk_messages = 0
        self.cut_chunk_lost: int | None = None  # uncompressed bytes of the cut chunk not recovered
        self.cut_at: int | None = None  # the offset of the record the file ends inside
        self.cut_opcode = 0
        self.ended = False  # a DataEnd or Footer record was met: nothing is missing at the end
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        counts: Counter[int] = Counter()
        sizes = 0
        for record in self._records(count=True):
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels.setdefault(record.id, record)
            else:
                counts[record.channel_id] += 1
                sizes += 9 + 22 + len(record.data)
        self.messages_read = sum(counts.values())
        self.mean_record = sizes / self.messages_read if self.messages_read else 0.0
        if not channels:
            raise SalvageError(
                f'{self.path.name}: no channel or message could be read from its {self.size} bytes'
            )
        self.connections = [
            self._connection(c, schemas.get(c.schema_id), counts[c.id]) for c in channels.values()
        ]

    def _connection(self, channel: Channel, schema: Schema | None, count: int) -> Connection:
        try:
            qos = parse_qos(channel.metadata.get('offered_qos_profiles', '') or [])
        except Exception:  # a QoS the recorder wrote oddly: not needed to read the messages
            qos = []
        if schema is None:
            msgtype, msgdef = '__schemaless__', MessageDefinition(MessageDefinitionFormat.NONE, '')
        else:
            fmt = FORMATS.get(schema.encoding, MessageDefinitionFormat.NONE)
            msgtype, msgdef = (
                schema.name,
                MessageDefinition(fmt, schema.data.decode(errors='replace')),
            )
        return Connection(
            channel.id,
            channel.topic,
            msgtype,
            msgdef,
            '',
            count,
            ConnectionExtRosbag2(channel.message_encoding, qos),
            self,
        )

    def _records(self, count: bool = False) -> Iterator[Schema | Channel | Message]:
        """Schemas, channels and messages in file order, as far as the file goes."""
        with open(self.path, 'rb') as f:
            if f.read(MAGIC_SIZE) != MAGIC:
                raise SalvageError(f'{self.path.name} is not an MCAP file (its magic is wrong)')
            pos = MAGIC_SIZE
            while True:
                head = f.read(9)
                if len(head) < 9:
                    if head and count:
                        self.cut_at = pos
                    return
                opcode, length = struct.unpack('<BQ', head)
                body = f.read(min(length, max(0, self.size - pos - 9)))
                if len(body) < length:  # the file ends inside this record
                    if count:
                        self.cut_at, self.cut_opcode = pos, opcode
                    if opcode == Opcode.CHUNK:
                        yield from self._cut_chunk(body, count)
                    return
                pos += 9 + length
                if opcode == Opcode.CHUNK:
                    try:
                        records = breakup_chunk(Chunk.read(ReadDataStream(BytesIO(body))), True)
                    except (
                        Exception
                    ):  # a damaged chunk (checksum, decompression): skipped, counted
                        if count:
                            self.bad_chunks += 1
                        continue
                    if count:
                        self.complete_chunks += 1
                    for r in records:
                        if isinstance(r, (Schema, Channel, Message)):
                            yield r
                elif opcode in (Opcode.DATA_END, Opcode.FOOTER):
                    self.ended = True
                    return
                else:
                    try:
                        record = _parse(opcode, body)
                    except (McapError, struct.error, UnicodeDecodeError, ValueError):
                        record = None
                    if record is not None:
                        yield record

    def _cut_chunk(self, body: bytes, count: bool) -> Iterator[Schema | Channel | Message]:
        """The complete records of a chunk the file ends inside."""
        try:
            _, _, uncompressed, _, clen = struct.unpack_from('<QQQII', body, 0)
            compression = body[32 : 32 + clen].decode()
            start = 32 + clen + 8
            if len(body) < start:
                raise ValueError('cut inside the chunk header')
        except (struct.error, UnicodeDecodeError, ValueError):
            if count:
                self.cut_chunk_lost = None
            return
        records, used = _complete_records(_decompress_partial(compression, body[start:]))
        if count:
            self.cut_chunk_messages = sum(isinstance(r, Message) for r in records)
            self.cut_chunk_lost = max(0, uncompressed - used)
        yield from records

    @property
    def note(self) -> str:
        """What was read and what was lost, for the one warning line."""
        text = (
            f'{self.path.name} has no summary or footer ({self.size} bytes on disk; its writer did '
            f'not close it): {self.messages_read} messages read, '
            f'{self.messages_read - self.cut_chunk_messages} from {self.complete_chunks} complete chunks'
        )
        if self.bad_chunks:
            text += f' ({self.bad_chunks} damaged chunks skipped)'
        if self.cut_at is None:
            return text + ('' if self.ended else '; whatever was recorded after them is lost')
        if self.cut_opcode == Opcode.CHUNK and self.cut_chunk_lost is not None:
            lost = self.cut_chunk_lost
            about = round(lost / self.mean_record) if self.mean_record else 0
            return text + (
                f" and {self.cut_chunk_messages} from the chunk the file ends in; that chunk's other "
                f'{lost} bytes (about {about} messages) are lost, and whatever was recorded after it'
            )
        if self.cut_opcode == Opcode.CHUNK:
            return (
                text + '; the chunk the file ends in is lost, and whatever was recorded after it'
            )
        if self.cut_opcode == Opcode.MESSAGE:
            return (
                text + '; the message the file ends in is lost, and whatever was recorded after it'
            )
        try:
            kind = Opcode(self.cut_opcode).name.lower()
        except ValueError:
            kind = f'unknown (opcode {self.cut_opcode:#x})'
        return text + (
            f'; the file ends inside a {kind} record (no message in it): whatever was recorded after '
            'it is lost'
        )

    def messages(
        self, connections: Collection[Connection] = ()
    ) -> Iterator[tuple[Connection, int, bytes]]:
        by_id = {c.id: c for c in self.connections}
        wanted = {c.id for c in connections} if connections else set(by_id)
        for record in self._records():
            if isinstance(record, Message) and record.channel_id in wanted:
                yield by_id[record.channel_id], record.log_time, record.data

    def close(self) -> None:
        pass


def wal_of(db3: Path) -> Path | None:
    """The non-empty write-ahead log beside a sqlite3 storage file, if there is one."""
    wal = db3.with_name(db3.name + '-wal')
    return wal if wal.is_file() and wal.stat().st_size > 0 else None


def merged_copy(db3: Path, tmp: str) -> Path:
    """A copy of ``db3`` in directory ``tmp`` with its write-ahead log merged in (checkpointed)."""
    copy = Path(tmp) / db3.name
    shutil.copyfile(db3, copy)
    wal = wal_of(db3)
    if wal is not None:
        shutil.copyfile(wal, Path(tmp) / wal.name)
    conn = sqlite3.connect(copy)
    try:
        conn.execute('PRAGMA wal_checkpoint(TRUNCATE)')
        conn.execute('PRAGMA journal_mode=DELETE')
    finally:
        conn.close()
    return copy


def temporary_directory() -> tempfile.TemporaryDirectory[str]:
    return tempfile.TemporaryDirectory(prefix='mm_estimator_salvage_')


def storage_files(directory: Path) -> list[Path]:
    """A bag directory's storage files in recording order (``name_0.mcap``, ``name_1.mcap``, ...)."""

    def key(p: Path) -> tuple[str, int, str]:
        stem, _, number = p.stem.rpartition('_')
        return (stem, int(number), p.name) if number.isdigit() else (p.stem, -1, p.name)

    files = [p for p in directory.iterdir() if p.suffix in ('.mcap', '.db3') and p.is_file()]
    return sorted(files, key=key)
