"""Raw CDR decoding of the measured message types, compiled (numba), many messages per call.

Every supported type is a header (``builtin_interfaces/Time stamp``, ``string frame_id``), for
nav_msgs/msg/Odometry one more string (``child_frame_id``), then float64 fields: the decoder
reads the stamp, where the frame_id is, and the doubles, in the order of the type's declaration
(:attr:`mm_estimator.io.message_types.MessageType.layout`).  A type may also have integers before the
doubles (sensor_msgs/msg/NavSatFix: ``status.status`` int8, ``status.service`` uint16) and after them
(``position_covariance_type`` uint8); the decoder stores them as doubles in their places of the values.

The serialised form (XCDR1 as ROS 2 writes it): a 4-byte encapsulation header (0x00 0x00: big
endian, 0x00 0x01: little endian; two option bytes), then the body, every primitive aligned to its
size counted from the body's start; a string is a uint32 length that includes the terminating NUL,
then the bytes.  A buffer that is too short, has another encapsulation, a string whose length
runs past the end or is not NUL-terminated, is rejected with a reason (never read past its end).

The same declaration is read in the ROS 1 serialisation (ROS 1 bags, :func:`decode_ros1_into`,
without rosbags' conversion of every message to CDR): packed little endian, no alignment, no
encapsulation header, the header ``uint32 seq``, ``time stamp`` (uint32 secs, uint32 nsecs),
``string frame_id`` (uint32 length, the bytes, no NUL); fixed arrays (the covariances) without a
length, as in CDR.  The fields are the same, in the same order (rosbags maps the ROS 1 types onto
the ROS 2 ones field by field); only the header, the strings and the alignment differ.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit

from mm_estimator.io.message_types import MessageType, message_type

OK, TRUNCATED, BAD_ENCAPSULATION, BAD_STRING = 0, 1, 2, 3
REASONS = {
    TRUNCATED: 'buffer too short for the message',
    BAD_ENCAPSULATION: 'not a CDR buffer (encapsulation header is neither 00 00 nor 00 01)',
    BAD_STRING: 'a string length runs past the end of the buffer or is not NUL-terminated',
}


@njit(cache=True)
def u32(buf: np.ndarray, o: int, big: bool) -> int:
    """The uint32 at buf[o:o + 4], big or little endian."""
    if big:
        return int(
            (np.int64(buf[o]) << 24)
            | (np.int64(buf[o + 1]) << 16)
            | (np.int64(buf[o + 2]) << 8)
            | np.int64(buf[o + 3])
        )
    return int(
        (np.int64(buf[o + 3]) << 24)
        | (np.int64(buf[o + 2]) << 16)
        | (np.int64(buf[o + 1]) << 8)
        | np.int64(buf[o])
    )


@njit(cache=True)
def decode_into(
    buf: np.ndarray,
    starts: np.ndarray,
    ends: np.ndarray,
    strings: int,
    values: np.ndarray,
    stamps: np.ndarray,
    frame: np.ndarray,
    status: np.ndarray,
    lead: np.ndarray,
    trail: np.ndarray,
) -> None:
    """Decode CDR messages k = buf[starts[k]:ends[k]] into values[k] (doubles), stamps[k] (ns), frame[k] =
    (start, length) of the frame_id's bytes in buf (without the NUL), then the child_frame_id's, status[k] (OK or a reason).

    ``lead`` and ``trail``: the sizes of the integers before and after the doubles (bytes, negative for
    a signed one; :attr:`~mm_estimator.io.message_types.Layout.lead`)."""
    _decode(buf, starts, ends, strings, values, stamps, frame, status, lead, trail, False)


@njit(cache=True)
def decode_ros1_into(
    buf: np.ndarray,
    starts: np.ndarray,
    ends: np.ndarray,
    strings: int,
    values: np.ndarray,
    stamps: np.ndarray,
    frame: np.ndarray,
    status: np.ndarray,
    lead: np.ndarray,
    trail: np.ndarray,
) -> None:
    """:func:`decode_into` of messages in the ROS 1 serialisation (the same declaration, the same values):
    packed little endian without alignment and without encapsulation header; the header is
    ``uint32 seq``, the stamp ``uint32 secs, uint32 nsecs`` (secs read as int32, as the CDR route
    gives it), ``frame_id`` a uint32 length and the bytes without NUL (a ROS 1 string).  Status as
    :func:`decode_into`: TRUNCATED, BAD_STRING (a string length running past the end)."""
    _decode(buf, starts, ends, strings, values, stamps, frame, status, lead, trail, True)


@njit(cache=True)
def _decode(
    buf: np.ndarray,
    starts: np.ndarray,
    ends: np.ndarray,
    strings: int,
    values: np.ndarray,
    stamps: np.ndarray,
    frame: np.ndarray,
    status: np.ndarray,
    lead: np.ndarray,
    trail: np.ndarray,
    ros1: bool,
) -> None:
    """:func:`decode_into` (``ros1`` False) and :func:`decode_ros1_into` (True), one loop: the two
    serialisations differ in the header (encapsulation; seq), the strings' NUL and the alignment."""
    V = values.shape[1] - lead.shape[0] - trail.shape[0]
    L = lead.shape[0]
    scratch = np.empty(8, np.uint8)
    nul = 0 if ros1 else 1  # a CDR string's length counts its NUL
    for k in range(starts.shape[0]):
        s, e = starts[k], ends[k]
        status[k] = OK
        if e - s < 8 + 4:
            status[k] = TRUNCATED
            continue
        if ros1:
            big = False
            body = s  # no encapsulation header; the stamp follows uint32 seq
            at = 4
        else:
            if buf[s] != 0 or buf[s + 1] > 1:
                status[k] = BAD_ENCAPSULATION
                continue
            big = buf[s + 1] == 0
            body = s + 4
            at = 0
        sec = u32(buf, body + at, big)
        if sec >= 2**31:
            sec -= 2**32  # int32
        nsec = u32(buf, body + at + 4, big)
        stamps[k] = sec * 1_000_000_000 + nsec
        o = at + 8  # offset in the body
        bad = False
        for i in range(strings):
            if not ros1:
                o = (o + 3) & ~3
            if body + o + 4 > e:
                bad = True
                status[k] = TRUNCATED
                break
            n = u32(buf, body + o, big)
            o += 4
            if n < nul or body + o + n > e or (not ros1 and buf[body + o + n - 1] != 0):
                bad = True
                status[k] = BAD_STRING
                break
            if i < 2:  # frame_id, child_frame_id (Odometry)
                frame[k, 2 * i] = body + o
                frame[k, 2 * i + 1] = n - nul
            o += n
        if bad:
            continue
        for i in range(L):
            o = _integer(buf, body, e, o, lead[i], big, values, k, i, not ros1)
            if o < 0:
                break
        if o < 0:
            status[k] = TRUNCATED
            continue
        if not ros1:
            o = (o + 7) & ~7
        if body + o + 8 * V > e:
            status[k] = TRUNCATED
            continue
        for v in range(V):
            p = body + o + 8 * v
            if big:
                for b in range(8):
                    scratch[b] = buf[p + 7 - b]
            else:
                for b in range(8):
                    scratch[b] = buf[p + b]
            values[k, L + v] = scratch.view(np.float64)[0]
        o += 8 * V
        for i in range(trail.shape[0]):
            o = _integer(buf, body, e, o, trail[i], big, values, k, L + V + i, not ros1)
            if o < 0:
                status[k] = TRUNCATED
                break


@njit(cache=True)
def _integer(
    buf: np.ndarray,
    body: int,
    e: int,
    o: int,
    size: int,
    big: bool,
    values: np.ndarray,
    k: int,
    col: int,
    align: bool,
) -> int:
    """Read the integer of ``size`` bytes (negative: signed) at body offset o (aligned first when
    ``align``: CDR) into values[k, col]; the offset after it, or -1 when it runs past the end."""
    n = abs(size)
    if align:
        o = (o + n - 1) & ~(n - 1)
    if body + o + n > e:
        return -1
    u = np.int64(0)
    for b in range(n):
        byte = np.int64(buf[body + o + (n - 1 - b if big else b)])
        u |= byte << (8 * b)
    if size < 0 and u >= np.int64(1) << (8 * n - 1):
        u -= np.int64(1) << (8 * n)
    values[k, col] = float(u)
    return o + n


@dataclass
class Decoded:
    """Messages of one type: values (K, V), stamps (K,) ns, frame (K, 4) start and length of each
    frame_id, then of each child_frame_id (Odometry), in ``buffer``, status (K,) (OK or a reason, see :data:`REASONS`)."""

    buffer: np.ndarray
    values: np.ndarray
    stamps: np.ndarray
    frame: np.ndarray
    status: np.ndarray

    def frame_id(self, k: int) -> str:
        s, n = self.frame[k, 0], self.frame[k, 1]
        return bytes(self.buffer[s : s + n]).decode('utf-8', 'replace')

    def child_frame_id(self, k: int) -> str:
        """An Odometry's child_frame_id ('' for the other types)."""
        s, n = self.frame[k, 2], self.frame[k, 3]
        return bytes(self.buffer[s : s + n]).decode('utf-8', 'replace')


_TABLES: dict[MessageType, tuple[int, int, np.ndarray, np.ndarray]] = {}


def tables(type_name: str) -> tuple[int, int, np.ndarray, np.ndarray]:
    """(strings, value count, leading and trailing integer sizes) of a registered type, built once per
    declaration; ValueError for a type that is not registered."""
    mt = message_type(type_name)
    got = _TABLES.get(mt)
    if got is None:
        layout = mt.layout
        lead, trail = (np.array(t, np.int64) for t in (layout.lead, layout.trail))
        got = _TABLES[mt] = (layout.strings, mt.value_count(), lead, trail)
    return got


_ZERO = np.zeros(1, np.int64)


def decode(type_name: str, raws: Sequence[bytes], ros1: bool = False) -> Decoded:
    """Decode serialised messages of ``type_name`` (a registered type,
    :data:`~mm_estimator.io.message_types.MESSAGE_TYPES`): CDR, or with ``ros1`` the ROS 1
    serialisation (:func:`decode_ros1_into`)."""
    strings, count, lead, trail = tables(type_name)
    K = len(raws)
    if K == 1:  # the live node's case: one message a callback, no join and no cumsum
        raw = raws[0]
        buf = np.frombuffer(raw if isinstance(raw, bytes) else bytes(raw), np.uint8)
        starts, ends = _ZERO, np.array([len(buf)], np.int64)
    else:
        lengths = np.fromiter((len(r) for r in raws), np.int64, K)
        ends = np.cumsum(lengths)
        starts = ends - lengths
        buf = np.frombuffer(b''.join(raws), np.uint8)
    values = np.zeros((K, count))
    stamps = np.zeros(K, np.int64)
    frame = np.zeros((K, 4), np.int64)
    status = np.zeros(K, np.int64)
    run = decode_ros1_into if ros1 else decode_into
    run(buf, starts, ends, strings, values, stamps, frame, status, lead, trail)
    return Decoded(buf, values, stamps, frame, status)


def ros1_size(type_name: str) -> tuple[int, int]:
    """(strings, bytes after them) of a registered type in the ROS 1 serialisation: the message is
    12 bytes (seq, stamp), each string's 4 + its length, then that many bytes (no alignment)."""
    strings, count, lead, trail = tables(type_name)
    fixed = 8 * (count - len(lead) - len(trail)) + int(np.abs(lead).sum() + np.abs(trail).sum())
    return strings, fixed


@njit(cache=True)
def ros1_check(
    buf: np.ndarray,
    starts: np.ndarray,
    ends: np.ndarray,
    strings: np.ndarray,
    fixed: np.ndarray,
    stamps: np.ndarray,
    ok: np.ndarray,
) -> None:
    """ROS 1 messages k = buf[starts[k]:ends[k]] of a type of ``strings[k]`` strings and ``fixed[k]``
    bytes after them (:func:`ros1_size`): stamps[k] (ns, secs as int32) and ok[k], whether the message
    has exactly its type's size (what rosbags' conversion to CDR requires: a message of another
    size is not one of this type)."""
    for k in range(starts.shape[0]):
        s, e = starts[k], ends[k]
        ok[k] = False
        stamps[k] = 0
        if e - s < 12:
            continue
        sec = u32(buf, s + 4, False)
        if sec >= 2**31:
            sec -= 2**32
        stamps[k] = sec * 1_000_000_000 + u32(buf, s + 8, False)
        o = s + 12
        good = True
        for _ in range(strings[k]):
            if o + 4 > e:
                good = False
                break
            o += 4 + u32(buf, o, False)
        ok[k] = good and o + fixed[k] == e
