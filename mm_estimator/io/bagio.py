"""Bag input and output with rosbags: rosbag2 (sqlite3, MCAP) and ROS 1 bags in, MCAP rosbag2 out."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from mm_estimator.io.safety import GUARD, check_output_bag, commit_partial, mark, prepare_partial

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


def open_reader(path: str | Path) -> Any:
    """An open reader (``connections``, ``messages(connections=...)``, ``deserialize(raw, type)``, ``close``).

    rosbag2 bags whose types are all in the Jazzy typestore use :class:`_Rosbag2Reader`; ROS 1 bags and
    bags with other types use rosbags' AnyReader (types from the bag's own definitions)."""
    path = Path(path)
    if not path.exists():
        raise BagError(f'bag {path} does not exist')
    try:
        if path.suffix != '.bag':
            reader = Reader(path)
            reader.open()
            if all(c.msgtype in TYPESTORE.fielddefs for c in reader.connections):
                return _Rosbag2Reader(reader)
            reader.close()
        reader = AnyReader([path], default_typestore=TYPESTORE)
        reader.open()
    except Exception as exc:  # rosbags raises several reader-specific errors
        raise BagError(
            f'bag {path} cannot be read ({type(exc).__name__}: {exc}); is it a rosbag2 '
            f'directory, an .mcap/.db3 file or a ROS 1 .bag?'
        ) from exc
    return reader


def read_sorted(
    path: str | Path, topics: Mapping[str, str], warn=None
) -> tuple[list[tuple[int, int, str, Any]], int]:
    """Messages of the configured topics (topic -> type), deserialised and sorted by header stamp.

    Returns ([(stamp_ns, order, topic, msg)], corrupt) where corrupt counts messages that could not
    be deserialised.  A configured topic absent from the bag is a warning; a topic of another type
    is an error.  Ties in stamp keep the bag's order.
    """
    warn = warn or (lambda text: print(f'warning: {text}', file=sys.stderr))
    reader = open_reader(path)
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
        conns = [c for c in reader.connections if c.topic in topics]
        items: list[tuple[int, int, str, Any]] = []
        corrupt = 0
        try:
            for order, (conn, _log_ns, raw) in enumerate(reader.messages(connections=conns)):
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                    st = msg.header.stamp
                    items.append((st.sec * 1_000_000_000 + st.nanosec, order, conn.topic, msg))
                except Exception:  # a corrupt message: counted, never fatal
                    corrupt += 1
        except Exception as exc:
            raise BagError(
                f'bag {path} is corrupt: reading stopped after {len(items)} messages '
                f'({type(exc).__name__}: {exc})'
            ) from exc
    finally:
        reader.close()
    items.sort(key=lambda it: (it[0], it[1]))
    return items, corrupt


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
        self.writer.open()
        self.conns = {
            topic: self.writer.add_connection(topic, type_, typestore=TYPESTORE)
            for topic, type_ in topics.items()
        }
        self._types = dict(topics)
        self.closed = False

    def write(self, topic: str, t_ns: int, msg: Any) -> None:
        self.writer.write(
            self.conns[topic], t_ns, TYPESTORE.serialize_cdr(msg, self._types[topic])
        )

    def write_raw(self, topic: str, t_ns: int, data: bytes) -> None:
        """Write an already serialised (CDR) message."""
        self.writer.write(self.conns[topic], t_ns, data)

    def close(self, complete: bool = True, **info: Any) -> None:
        """Finalise the bag (metadata, MCAP summary and footer) and write the marker; when ``complete``,
        move it into place.  SIGINT / SIGTERM wait until this is done."""
        with GUARD:
            if self.closed:
                return
            self.closed = True
            self.writer.close()
            mark(self.partial, complete, **info)
            if complete:
                commit_partial(self.path, self._types)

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
