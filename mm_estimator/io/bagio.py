"""Bag input and output with rosbags: rosbag2 (sqlite3, MCAP) and ROS 1 bags in, MCAP rosbag2 out."""

from __future__ import annotations

import contextlib
import shutil
import sys
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Reader as Reader1
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

from mm_estimator.io.cdr import ros1_check, ros1_size
from mm_estimator.io.message_types import MESSAGE_TYPES
from mm_estimator.io.ros1bag import chunk_runs
from mm_estimator.io.safety import (
    GUARD,
    WriteFailed,
    cause,
    check_output_bag,
    commit_partial,
    mark,
    no_room,
    prepare_partial,
)
from mm_estimator.io.salvage import (
    SalvagedMcap,
    SalvageError,
    merged_copy,
    storage_files,
    temporary_directory,
    wal_of,
)

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


class BagError(RuntimeError):
    """A bag that cannot be used, with the reason."""


def typestore_types(name: str) -> Any:
    """Type name -> rosbags message class (the ``types`` callable of OutputBuilder)."""
    return TYPESTORE.types[name]


class _Rosbag2Reader:
    """A rosbag2 bag (sqlite3 or MCAP) through rosbags.rosbag2.Reader, deserialised with the shared Jazzy
    typestore, whose generated deserialisers are made once per process (AnyReader builds a typestore,
    and its code, from the bag's embedded definitions at every open).  Same interface as AnyReader."""

    is2 = True

    def __init__(self, reader: Reader):
        self.reader = reader
        self.connections = reader.connections
        self.deserialize = TYPESTORE.deserialize_cdr

    def messages(self, connections: Any = ()) -> Iterator[tuple[Any, int, bytes]]:
        return self.reader.messages(connections=connections)

    def close(self) -> None:
        self.reader.close()

    def __enter__(self) -> _Rosbag2Reader:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class _Rosbag1Reader:
    """A ROS 1 bag's structure only, through rosbags.rosbag1.Reader (connections, index, chunks; its
    ``messages``), for readers that convert or decode the messages themselves: no typestore is built
    from the bag's definitions (AnyReader's, about 15 ms at each open of test2.bag), so there is no
    ``deserialize``.  ``readers`` as AnyReader's."""

    is2 = False

    def __init__(self, reader: Reader1):
        self.readers = [reader]
        self.connections = reader.connections

    def messages(self, connections: Any = ()) -> Iterator[tuple[Any, int, bytes]]:
        return self.readers[0].messages(connections=connections)

    def close(self) -> None:
        self.readers[0].close()

    def __enter__(self) -> _Rosbag1Reader:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _warn(text: str) -> None:
    print(f'warning: {text}', file=sys.stderr)


def open_reader(
    path: str | Path, warn: Callable[[str], None] | None = _warn, ros1_structure: bool = False
) -> Any:
    """An open reader (``connections``, ``messages(connections=...)``, ``deserialize(raw, type)``, ``close``).

    rosbag2 bags whose types are all in the Jazzy typestore use :class:`_Rosbag2Reader`; ROS 1 bags and
    bags with other types use rosbags' AnyReader (types from the bag's own definitions).  A damaged
    rosbag2 bag (no metadata.yaml, an MCAP file without summary, a sqlite3 file with an unmerged
    write-ahead log) is read as far as it goes (:func:`_recover`), with one line to ``warn`` saying
    what was lost; one with nothing readable is a BagError.  With ``ros1_structure`` a ROS 1 bag is
    opened by rosbags' rosbag1.Reader alone (:class:`_Rosbag1Reader`, no ``deserialize``)."""
    path = Path(path)
    if not path.exists():
        raise BagError(f'bag {path} does not exist')
    if path.suffix != '.bag':
        damage = _damage(path)
        if damage is not None:
            return _recover(path, damage, warn, damage=True)
    try:
        if path.suffix != '.bag':
            rosbag2 = Reader(path)
            rosbag2.open()
            if all(c.msgtype in TYPESTORE.fielddefs for c in rosbag2.connections):
                return _Rosbag2Reader(rosbag2)
            rosbag2.close()
        elif ros1_structure:
            bag1 = Reader1(path)
            bag1.open()
            return _Rosbag1Reader(bag1)
        reader = AnyReader([path], default_typestore=TYPESTORE)
        reader.open()
    except Exception as exc:  # rosbags raises several reader-specific errors
        if path.suffix in ('.mcap', '') and (path.suffix or path.is_dir()):
            return _recover(path, f'{type(exc).__name__}: {exc}', warn)
        raise BagError(
            f'bag {path} cannot be read ({type(exc).__name__}: {exc}); is it a rosbag2 '
            f'directory, an .mcap/.db3 file or a ROS 1 .bag?'
        ) from exc
    return reader


def _damage(path: Path) -> str | None:
    """Why rosbags cannot read ``path`` as it is without losing messages (None: it can try)."""
    if path.is_dir():
        if not (path / 'metadata.yaml').exists() and storage_files(path):
            return 'it has no metadata.yaml (its recorder did not finish)'
        files = storage_files(path)
    else:
        files = [path]
    for f in files:
        wal = wal_of(f) if f.suffix == '.db3' else None
        if wal is not None:
            return f'{f.name} has a write-ahead log its writer never merged ({wal.name})'
    return None


class _Chain:
    """Several storage files read one after the other (a split bag without its metadata), as one reader."""

    is2 = True

    def __init__(self, readers: list[Any], tmp: Any):
        self.readers, self.tmp = readers, tmp
        self.connections = [c for r in readers for c in r.connections]
        types = {c.msgtype: c.msgdef for c in self.connections}
        self.deserialize = TYPESTORE.deserialize_cdr
        unknown = {t: d for t, d in types.items() if t not in TYPESTORE.fielddefs}
        if unknown:
            store = get_typestore(Stores.ROS2_JAZZY)
            for msgtype, msgdef in unknown.items():
                try:
                    if msgdef.format.name == 'MSG':
                        store.register(get_types_from_msg(msgdef.data, msgtype))
                    else:
                        store.register(get_types_from_idl(msgdef.data))
                except Exception as exc:
                    raise BagError(
                        f'type {msgtype} is not a ROS 2 Jazzy type and its definition in the bag '
                        f'cannot be read ({type(exc).__name__}: {exc})'
                    ) from exc
            self.deserialize = store.deserialize_cdr

    def messages(self, connections: Any = ()) -> Iterator[tuple[Any, int, bytes]]:
        wanted = {id(c) for c in connections}
        for r in self.readers:
            mine = [c for c in r.connections if not wanted or id(c) in wanted]
            if mine:
                yield from r.messages(connections=mine)

    def close(self) -> None:
        for r in self.readers:
            r.close()
        if self.tmp is not None:
            self.tmp.cleanup()

    def __enter__(self) -> _Chain:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _recover(
    path: Path, why: str, warn: Callable[[str], None] | None, damage: bool = False
) -> _Chain:
    """Read a damaged bag from its storage files (what ``ros2 bag reindex`` would recover): each MCAP
    file through rosbags, or without its summary (:class:`~mm_estimator.io.salvage.SalvagedMcap`); each
    sqlite3 file through rosbags, from a merged copy when it has a write-ahead log.  One warning line;
    BagError when not one message can be read."""
    files = storage_files(path) if path.is_dir() else [path]
    if not files:
        raise BagError(
            f'bag {path} cannot be read ({why}) and holds no .mcap or .db3 storage file'
        )
    tmp = None
    readers: list[Any] = []
    notes: list[str] = []
    try:
        for f in files:
            try:
                wal = wal_of(f) if f.suffix == '.db3' else None
                if wal is not None:
                    tmp = tmp or temporary_directory()
                    r = Reader(merged_copy(f, tmp.name))
                    r.open()
                    notes.append(
                        f'{f.name}: its write-ahead log {wal.name} ({wal.stat().st_size} bytes, '
                        'never merged by its writer) was merged in a temporary copy'
                    )
                else:
                    r = Reader(f)
                    r.open()
                readers.append(r)
            except Exception as exc:
                if f.suffix != '.mcap':
                    notes.append(f'{f.name} unreadable ({type(exc).__name__}: {exc})')
                    continue
                try:
                    s = SalvagedMcap(f)
                except (SalvageError, OSError) as err:
                    notes.append(f'{f.name} unreadable ({err})')
                    continue
                readers.append(s)
                notes.append(s.note)
        count = sum(c.msgcount for r in readers for c in r.connections)
        if not count:
            raise BagError(
                f'bag {path} cannot be read: it is damaged and not one message of it is readable '
                f'({why}; {"; ".join(notes)})'
            )
        chain = _Chain(readers, tmp)
    except BaseException:
        for r in readers:
            r.close()
        if tmp is not None:
            tmp.cleanup()
        raise
    if warn is not None:
        parts = [why] if damage else []
        if path.is_dir() and not (path / 'metadata.yaml').exists():
            parts.append(
                f'read from its storage files {", ".join(f.name for f in files)} as ros2 bag reindex '
                'would'
            )
        total = f'; {count} messages in all' if len(files) > 1 or not notes else ''
        warn(f'bag {path} is damaged: ' + '; '.join(parts + notes) + total)
    return chain


def raw_stamp(raw: bytes) -> int | None:
    """header.stamp (ns) of a serialised stamped message (the body's first 8 bytes), None when the buffer
    is too short or is not CDR."""
    if len(raw) < 12 or raw[0] != 0 or raw[1] > 1:
        return None
    if raw[1] == 1:
        sec = int.from_bytes(raw[4:8], 'little', signed=True)
        return sec * 1_000_000_000 + int.from_bytes(raw[8:12], 'little')
    sec = int.from_bytes(raw[4:8], 'big', signed=True)
    return sec * 1_000_000_000 + int.from_bytes(raw[8:12], 'big')


_HEAD = 12  # encapsulation header (4 bytes) + header.stamp (sec int32, nanosec uint32)


def raw_stamps(raws: Sequence[bytes]) -> tuple[np.ndarray, np.ndarray]:
    """:func:`raw_stamp` of many messages at once, vectorised: (stamps int64 ns, ok bool), ``ok`` false
    where the buffer is too short or is not CDR (its stamp is then meaningless)."""
    K = len(raws)
    heads = b''.join([r[:_HEAD] for r in raws])
    if len(heads) == K * _HEAD:
        h = np.frombuffer(heads, np.uint8).reshape(K, _HEAD)
    else:  # some buffer shorter than the header: marked not CDR
        h = np.zeros((K, _HEAD), np.uint8)
        for i, r in enumerate(raws):
            if len(r) >= _HEAD:
                h[i] = np.frombuffer(r[:_HEAD], np.uint8)
            else:
                h[i, 0] = 0xFF
    little = h[:, 1] == 1
    ok = (h[:, 0] == 0) & (h[:, 1] <= 1)
    body = np.ascontiguousarray(h[:, 4:12])
    le = body.view('<i4').astype(np.int64)
    be = body.view('>i4').astype(np.int64)
    sec = np.where(little, le[:, 0], be[:, 0])
    nsec = np.where(little, le[:, 1], be[:, 1]) & 0xFFFFFFFF  # nanosec is unsigned
    return sec * 1_000_000_000 + nsec, ok


class SortedChunk(NamedTuple):
    """Messages released by :func:`stream_batches`, in (stamp, bag order) order: ``stamps`` (K,) ns,
    ``order`` (K,) their places in the bag, ``topic`` (K,) indices into ``topics``, ``raws`` (CDR, or
    with ``ros1`` the ROS 1 serialisation: :func:`mm_estimator.io.cdr.decode` with ``ros1``)."""

    stamps: np.ndarray
    order: np.ndarray
    topic: np.ndarray
    raws: list[bytes]
    topics: tuple[str, ...]
    ros1: bool = False


def stream_batches(
    path: str | Path,
    topics: Mapping[str, str],
    warn: Callable[[str], None] | None = None,
    on_corrupt: Callable[[str], None] | None = None,
    chunk: int = 2048,
    max_buffer: int = 1 << 16,
    native_ros1: bool = False,
) -> Iterator[SortedChunk]:
    """The configured topics' serialised (CDR) messages merged by header stamp, streamed as
    :class:`SortedChunk` arrays; ties in stamp in the bag's order.

    Messages are read in the bag's (log time) order, ``chunk`` at a time; their stamps are read at once
    (:func:`raw_stamps`) and merged with those held by one stable sort.  Held messages are released
    once every topic with messages has delivered one and their stamp is at most each topic's latest
    stamp (each topic's own stamps are taken to be non-decreasing, as a sensor's are; with them the
    order is exactly that of sorting the whole bag).  At most ``max_buffer`` messages are held after
    each read chunk (a topic that stops holds the others back only that far).  A message whose stamp
    cannot be read is passed to ``on_corrupt``.  ROS 1 messages are converted to CDR by rosbags; with
    ``native_ros1`` they are given in their own serialisation (``SortedChunk.ros1``), read a bag chunk
    at a time (:mod:`mm_estimator.io.ros1bag`), and a message of another size than its type's is
    passed to ``on_corrupt``, as one that rosbags' conversion refuses (the configured topics' types
    must then be registered ones, :data:`~mm_estimator.io.message_types.MESSAGE_TYPES`).  A
    configured topic absent from the bag is a warning (``warn``); a topic of another type is a
    BagError.  The bag is opened, and its topics checked, when this is called (before the first chunk
    is asked for); a damaged bag's warning goes to ``warn`` then.
    """
    warn = warn or _warn
    reader = open_reader(path, warn, ros1_structure=native_ros1)
    try:
        present = {c.topic: c.msgtype for c in reader.connections}
        for topic, type_ in topics.items():
            if topic not in present:
                warn(
                    f'topic {topic} ({type_}) is configured but not in bag {path}; bag topics: {sorted(present)}'
                )
            elif present[topic] != type_:
                raise BagError(
                    f'topic {topic} in bag {path} has type {present[topic]}, but the parameters '
                    f'configure {type_}'
                )
    except BaseException:
        reader.close()
        raise
    return _stream(reader, path, topics, on_corrupt, chunk, max_buffer, native_ros1)


def _stream(
    reader: Any,
    path: str | Path,
    topics: Mapping[str, str],
    on_corrupt: Callable[[str], None] | None,
    chunk: int,
    max_buffer: int,
    native_ros1: bool = False,
) -> Iterator[SortedChunk]:
    """:func:`stream_batches` once the bag is open and its topics checked."""
    try:
        conns = [c for c in reader.connections if c.topic in topics]
        if not conns:  # rosbags reads every connection when given none
            return
        names = tuple(sorted({c.topic for c in conns}))
        index = {name: i for i, name in enumerate(names)}
        ros1 = not getattr(reader, 'is2', True)
        native = (
            ros1
            and native_ros1
            and len(getattr(reader, 'readers', ())) == 1
            and all(topics[c.topic] in MESSAGE_TYPES for c in conns)
        )
        # the topics that will deliver messages: none is released before each has delivered one
        expected = len({c.topic for c in conns if getattr(c, 'msgcount', 1) > 0})
        latest = np.full(len(names), np.iinfo(np.int64).min, np.int64)
        seen = np.zeros(len(names), np.bool_)
        held_t = np.empty(0, np.int64)
        held_o = np.empty(0, np.int64)
        held_k = np.empty(0, np.int64)
        held_raw: list[bytes] = []
        order = 0
        tids: list[int] = []
        raws: list[bytes] = []
        stamps: list[np.ndarray] = []  # native ROS 1: the read messages' stamps, read with them

        def merge(last: bool) -> SortedChunk | None:
            """Merge the read messages (tids, raws) into the held ones; release what may be."""
            nonlocal held_t, held_o, held_k, held_raw, order, tids, raws, stamps
            new_k = np.array(tids, np.int64)
            new_raw = raws
            if native:
                t = np.concatenate(stamps) if stamps else np.zeros(0, np.int64)
                ok = np.ones(len(t), np.bool_)
            else:
                t, ok = raw_stamps(new_raw)
            tids, raws, stamps = [], [], []
            if not ok.all():
                bad = np.flatnonzero(~ok)
                if on_corrupt is not None:
                    for i in bad.tolist():
                        on_corrupt(names[new_k[i]])
                keep = np.flatnonzero(ok)
                t, new_k = t[keep], new_k[keep]
                new_raw = [new_raw[i] for i in keep.tolist()]
            o = np.arange(order, order + len(t), dtype=np.int64)
            order += len(t)
            if len(t):
                np.maximum.at(latest, new_k, t)
                seen[new_k] = True
            all_t = np.concatenate((held_t, t))
            # held ones are sorted and precede the new ones in the bag: a stable sort by stamp keeps
            # (stamp, bag order)
            perm = np.argsort(all_t, kind='stable')
            all_t = all_t[perm]
            all_o = np.concatenate((held_o, o))[perm]
            all_k = np.concatenate((held_k, new_k))[perm]
            both = held_raw + new_raw
            all_raw = [both[i] for i in perm.tolist()]
            if last:
                release = len(all_t)
            else:
                release = 0
                if int(seen.sum()) >= expected:
                    release = int(np.searchsorted(all_t, latest[seen].min(), side='right'))
                release = max(release, len(all_t) - max_buffer)
            held_t, held_o, held_k = all_t[release:], all_o[release:], all_k[release:]
            held_raw = all_raw[release:]
            if not release:
                return None
            return SortedChunk(
                all_t[:release], all_o[:release], all_k[:release], all_raw[:release], names, native
            )

        try:
            if native:  # ROS 1 in its own serialisation, a bag chunk at a time
                pieces = _native_ros1(reader.readers[0], conns, index, topics, on_corrupt, chunk)
                for ks, piece, piece_t in pieces:
                    tids.extend(ks)
                    raws.extend(piece)
                    stamps.append(piece_t)
                    if len(raws) >= chunk:
                        out = merge(False)
                        if out is not None:
                            yield out
            else:
                for conn, _log_ns, raw in reader.messages(connections=conns):
                    if ros1:
                        try:
                            raw = TYPESTORE.ros1_to_cdr(raw, conn.msgtype)
                        except Exception:  # a corrupt ROS 1 message: counted, never fatal
                            if on_corrupt is not None:
                                on_corrupt(conn.topic)
                            continue
                    tids.append(index[conn.topic])
                    raws.append(raw)
                    if len(raws) >= chunk:
                        out = merge(False)
                        if out is not None:
                            yield out
        except BagError:
            raise
        except Exception as exc:  # rosbags' ReaderError, ros1bag's ReaderError
            raise BagError(
                f'bag {path} is corrupt: reading stopped after {order + len(raws)} messages '
                f'({type(exc).__name__}: {exc})'
            ) from exc
        out = merge(True)
        if out is not None:
            yield out
    finally:
        reader.close()


def _native_ros1(
    reader: Any,
    conns: Sequence[Any],
    index: Mapping[str, int],
    topics: Mapping[str, str],
    on_corrupt: Callable[[str], None] | None,
    chunk: int,
) -> Iterator[tuple[list[int], list[bytes], np.ndarray]]:
    """The messages of ``conns`` (of the rosbags ROS 1 ``reader``) in the bag's order, as pieces
    (topic indices, raws, stamps) of at most ``chunk`` messages, cut where :func:`_stream` merges
    (it merges after each piece that brings it to ``chunk`` messages, as when it reads one message at
    a time).  A message of another size than its type's (:func:`~mm_estimator.io.cdr.ros1_check`)
    goes to ``on_corrupt`` and is left out."""
    topic_of = np.array([index[c.topic] for c in conns], np.int64)
    sizes = [ros1_size(topics[c.topic]) for c in conns]
    strings_of = np.array([s for s, _ in sizes], np.int64)
    fixed_of = np.array([f for _, f in sizes], np.int64)
    names = sorted(index, key=index.__getitem__)
    held = 0  # messages given since the last merge
    for run in chunk_runs(reader, conns):
        K = len(run.conn)
        t = np.empty(K, np.int64)
        ok = np.empty(K, np.bool_)
        ros1_check(run.buf, run.starts, run.ends, strings_of[run.conn], fixed_of[run.conn], t, ok)
        tk = topic_of[run.conn]
        if not ok.all():
            if on_corrupt is not None:
                for i in np.flatnonzero(~ok).tolist():
                    on_corrupt(names[tk[i]])
            keep = np.flatnonzero(ok)
            t, tk = t[keep], tk[keep]
            starts, ends = run.starts[keep], run.ends[keep]
        else:
            starts, ends = run.starts, run.ends
        data = run.data
        raws = [data[a:b] for a, b in zip(starts.tolist(), ends.tolist())]
        ks = tk.tolist()
        i = 0
        while i < len(raws):
            j = min(len(raws), i + chunk - held)
            yield ks[i:j], raws[i:j], t[i:j]
            held = (held + j - i) % chunk
            i = j


def stream_sorted(
    path: str | Path,
    topics: Mapping[str, str],
    warn: Callable[[str], None] | None = None,
    on_corrupt: Callable[[str], None] | None = None,
    chunk: int = 2048,
    max_buffer: int = 1 << 16,
) -> Iterator[list[tuple[int, int, str, bytes]]]:
    """:func:`stream_batches` as lists [(stamp_ns, order, topic, raw)]."""
    for c in stream_batches(path, topics, warn, on_corrupt, chunk, max_buffer):
        names = [c.topics[k] for k in c.topic.tolist()]
        yield list(zip(c.stamps.tolist(), c.order.tolist(), names, c.raws))


class BagWriter:
    """An MCAP rosbag2 writer for messages built from rosbags types (log time = given stamp).

    The bag is written as ``<name>.partial/<name>`` beside ``path`` and moved to ``path`` by
    ``close(complete=True)``; ``close(complete=False)`` finalises it where it is (readable, marked
    incomplete) and leaves ``path`` as it was.  ``overwrite`` replaces only a bag this tool wrote, and an
    output equal to, inside or holding one of ``inputs`` is refused (see :mod:`mm_estimator.io.safety`)."""

    def __init__(
        self,
        path: str | Path,
        topics: Mapping[str, str],
        overwrite: bool = False,
        inputs: Iterable[str | Path] = (),
    ):
        check_output_bag(path, overwrite, inputs, topics)
        self.path = Path(path)
        self.partial = prepare_partial(path)
        self.writer = Writer(self.partial, version=9, storage_plugin=StoragePlugin.MCAP)
        self._types = dict(topics)
        self.closed = False
        try:
            self.writer.open()
            self.conns = {
                topic: self.writer.add_connection(topic, type_, typestore=TYPESTORE)
                for topic, type_ in topics.items()
            }
        except OSError as exc:
            if no_room(exc):
                self.fail(exc)
            raise

    def write(self, topic: str, t_ns: int, msg: Any) -> None:
        self.write_raw(topic, t_ns, TYPESTORE.serialize_cdr(msg, self._types[topic]))

    def write_raw(self, topic: str, t_ns: int, data: bytes | memoryview) -> None:
        """Write an already serialised (CDR) message."""
        try:
            self.writer.write(self.conns[topic], t_ns, data)
        except OSError as exc:
            if no_room(exc):
                self.fail(exc)
            raise

    def fail(self, exc: OSError) -> None:
        """A write did not fit (disk full, file-size limit): the partial bag cannot be finalised (its
        summary would not fit either), so it is removed, which frees its room; ``path`` is left as it
        was.  Raises :class:`~mm_estimator.io.safety.WriteFailed`."""
        with GUARD:
            self.closed = True
            with contextlib.suppress(Exception):
                self.writer.abort()
            shutil.rmtree(self.partial.parent, ignore_errors=True)
        raise WriteFailed(
            f'--output {self.path}: {cause(exc)} while writing the output bag; the partial output '
            f'was removed and {self.path} is left as it was'
        ) from exc

    def close(self, complete: bool = True, **info: Any) -> None:
        """Finalise the bag (metadata, MCAP summary and footer) and write the marker; when ``complete``,
        move it into place.  SIGINT / SIGTERM wait until this is done.  A write that does not fit
        removes the partial bag (:meth:`fail`)."""
        with GUARD:
            if self.closed:
                return
            self.closed = True
            try:
                self.writer.close()
                mark(self.partial, complete, **info)
                if complete:
                    commit_partial(self.path, self._types)
            except OSError as exc:
                if no_room(exc):
                    self.fail(exc)
                raise

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        self.close(complete=exc_type is None)


def iter_bag(
    path: str | Path, topics: Mapping[str, str] | None = None
) -> Iterator[tuple[str, int, Any]]:
    """(topic, log time ns, message) of a bag, in log order (for tests and tools)."""
    reader = open_reader(path)
    try:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        for conn, t, raw in reader.messages(connections=conns):
            yield conn.topic, t, reader.deserialize(raw, conn.msgtype)
    finally:
        reader.close()
