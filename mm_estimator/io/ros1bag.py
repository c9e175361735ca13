"""The messages of a ROS 1 bag, a bag chunk at a time, in their own serialisation (no conversion to CDR).

The bag's structure comes from rosbags' own reader (:class:`rosbags.rosbag1.Reader`, opened by
:func:`~mm_estimator.io.bagio.open_reader`): its connections, its per-connection index (each
message's log time, chunk position and offset in the decompressed chunk) and its chunk records
(where the compressed data is, and the decompressor of its compression).  rosbags gives no access
to a chunk's decompressed bytes, nor to several messages at once: its ``messages()`` yields one
message at a time, parsing each record header in Python.  So this module decompresses the chunks
itself (with rosbags' decompressor of the chunk) and reads the message data records at the
index's offsets in one compiled call per chunk (:func:`records`): a record is ``uint32
header_len``, the header's fields (``uint32 len``, ``name=value``), ``uint32 data_len``, the data;
``op=2`` is a message, ``op=7`` a connection record, skipped as rosbags does.

The messages come in rosbags' order (the index entries of the chosen connections merged by log
time, ties in the connections' order, as ``Reader.messages`` does).  The next chunk is decompressed
in a thread while the current one is processed (Python's bz2 releases the GIL while it
decompresses), so at most two chunks are held decompressed (and the current one's messages, copied
out of it).
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from itertools import chain
from typing import Any, NamedTuple

import numpy as np
from numba import njit

from mm_estimator.io.cdr import u32

MSGDATA, CONNECTION = 2, 7
"""The record ops this reader meets in a chunk (rosbags.rosbag1's RecordType)."""


class ChunkRun(NamedTuple):
    """Consecutive messages (in the bag's order) of one chunk: ``conn`` (K,) indices into the
    connections asked for, ``data`` the decompressed chunk and ``buf`` the same as uint8, message k
    ``data[starts[k]:ends[k]]`` (ROS 1 serialisation)."""

    conn: np.ndarray
    data: bytes
    buf: np.ndarray
    starts: np.ndarray
    ends: np.ndarray


@njit(cache=True)
def records(buf: np.ndarray, offsets: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> int:
    """The message data of the records at ``offsets`` of a decompressed chunk: starts[k], ends[k]
    (connection records before a message are skipped).  Returns the index of the first offset that is
    not a message record inside the chunk, or -1 when all are."""
    n = buf.shape[0]
    for k in range(offsets.shape[0]):
        p = offsets[k]
        found = False
        while p + 4 <= n:
            hl = u32(buf, p, False)
            q, he = p + 4, p + 4 + hl
            if he + 4 > n:
                break
            op = -1
            while q + 4 <= he:
                fl = u32(buf, q, False)
                f = q + 4
                if f + fl > he:
                    break
                if fl >= 4 and buf[f] == 111 and buf[f + 1] == 112 and buf[f + 2] == 61:  # op=
                    op = int(buf[f + 3])
                q = f + fl
            dl = u32(buf, he, False)
            if he + 4 + dl > n:
                break
            if op == CONNECTION:
                p = he + 4 + dl
                continue
            if op == MSGDATA:
                starts[k], ends[k] = he + 4, he + 4 + dl
                found = True
            break
        if not found:
            return k
    return -1


class ReaderError(RuntimeError):
    """A chunk or a record that cannot be read (what rosbags' reader raises as its ReaderError)."""


def _order(reader: Any, conns: Sequence[Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(connection index, chunk position, offset) of every message of ``conns``, in rosbags' order:
    ``Reader.messages`` merges the connections' indexes (each sorted by log time, stably) with
    ``heapq.merge`` comparing log times only, so ties go to the earlier connection of ``conns``,
    then keep each index's order: a stable sort by (log time, connection)."""
    parts = []
    for i, c in enumerate(conns):
        idx = reader.indexes[c.id]
        # IndexData(time, chunk_pos, offset)
        a = np.fromiter(chain.from_iterable(idx), np.int64, 3 * len(idx)).reshape(len(idx), 3)
        parts.append(np.column_stack((a, np.full(len(idx), i, np.int64))))
    a = np.concatenate(parts) if parts else np.zeros((0, 4), np.int64)
    perm = np.lexsort((a[:, 3], a[:, 0]))  # stable: each index's own order within a tie
    a = a[perm]
    return a[:, 3], a[:, 1], a[:, 2]


def chunk_runs(reader: Any, conns: Sequence[Any], prefetch: bool = True) -> Iterator[ChunkRun]:
    """The messages of ``conns`` (connections of the rosbags ROS 1 ``reader``, open), a run of one
    chunk at a time, the next chunk decompressed in a thread meanwhile (``prefetch`` False: each
    chunk when its run is asked for, in the caller's thread).  ReaderError when a chunk cannot be
    decompressed or an offset of the index is not a message record."""
    conn, pos, off = _order(reader, conns)
    if not len(conn):
        return
    cut = np.flatnonzero(pos[1:] != pos[:-1]) + 1
    bounds = [0, *cut.tolist(), len(pos)]
    fd = os.open(reader.path, os.O_RDONLY)
    pool = ThreadPoolExecutor(1, thread_name_prefix='ros1-chunk') if prefetch else None

    def load(chunk_pos: int) -> bytes:
        ch = reader.chunks[chunk_pos]
        raw = os.pread(fd, ch.datasize, ch.datapos)
        if len(raw) != ch.datasize:
            raise ReaderError(
                f'chunk at {chunk_pos} is cut short ({len(raw)} of {ch.datasize} bytes)'
            )
        return bytes(ch.decompressor(raw))

    def submit(chunk_pos: int) -> Future[bytes]:
        if pool is not None:
            return pool.submit(load, chunk_pos)
        done: Future[bytes] = Future()
        try:
            done.set_result(load(chunk_pos))
        except Exception as exc:
            done.set_exception(exc)
        return done

    try:
        ahead = submit(int(pos[0]))
        for r in range(len(bounds) - 1):
            i, j = bounds[r], bounds[r + 1]
            try:
                data = ahead.result()
            except ReaderError:
                raise
            except Exception as exc:  # the decompressor's errors (OSError, ValueError, ...)
                raise ReaderError(
                    f'chunk at {int(pos[i])} cannot be decompressed ({type(exc).__name__}: {exc})'
                ) from exc
            if r + 2 < len(bounds) and pool is not None:
                ahead = submit(int(pos[j]))
            buf = np.frombuffer(data, np.uint8)
            starts = np.empty(j - i, np.int64)
            ends = np.empty(j - i, np.int64)
            bad = records(buf, np.ascontiguousarray(off[i:j]), starts, ends)
            if bad >= 0:
                raise ReaderError(
                    f'expected to find message data at offset {int(off[i + bad])} of the chunk at '
                    f'{int(pos[i])}'
                )
            yield ChunkRun(conn[i:j], data, buf, starts, ends)
            if r + 2 < len(bounds) and pool is None:
                ahead = submit(int(pos[j]))
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        os.close(fd)
