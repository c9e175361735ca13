"""Raw CDR decoding against rosbags' deserialisation: every type, both byte orders, malformed buffers."""

from __future__ import annotations

from operator import attrgetter

import numpy as np
import pytest
from rosbags.interfaces import Nodetype

from mm_estimator.io.bagio import TYPESTORE
from mm_estimator.io.cdr import (
    BAD_ENCAPSULATION,
    BAD_STRING,
    OK,
    TRUNCATED,
    decode,
)
from mm_estimator.io.message_types import COVARIANCE, MESSAGE_TYPES, QUATERNION, VECTOR
from mm_estimator.io.messages import values_getter

INTEGER_RANGES = {
    f'{u}int{b}': ((0, 2**b) if u else (-(2 ** (b - 1)), 2 ** (b - 1)))
    for b in (8, 16, 32, 64)
    for u in ('', 'u')
}


def random_message(type_name, rng, frame='odom_frame'):
    """A message of any type rosbags knows, from its definition: random doubles and integers over their
    whole range, random stamps, ``frame`` as the header's frame_id and strings of random length
    elsewhere (an Odometry's child_frame_id)."""
    T = TYPESTORE.types
    if type_name == 'builtin_interfaces/msg/Time':
        sec = int(rng.integers(-(2**31), 2**31 - 1))
        return T[type_name](sec=sec, nanosec=int(rng.integers(0, 10**9)))
    fields = TYPESTORE.fielddefs[type_name][1]
    values = {name: _random_value(node, rng, frame) for name, node in fields}
    if type_name == 'std_msgs/msg/Header':
        values['frame_id'] = frame
    return T[type_name](**values)


def _random_value(node, rng, frame):
    kind, detail = node
    if kind == Nodetype.NAME:
        return random_message(detail, rng, frame)
    if kind == Nodetype.BASE:
        t = detail[0]
        if t in ('float64', 'float32'):
            return float(rng.normal())
        if t == 'string':
            return 'base' * int(rng.integers(0, 4))
        if t == 'bool':
            return bool(rng.integers(0, 2))
        lo, hi = INTEGER_RANGES[t]
        return int(rng.integers(lo, hi))
    if kind == Nodetype.ARRAY:
        (inner, count) = detail
        if inner == (Nodetype.BASE, ('float64', 0)):
            return rng.normal(size=count)
        return [_random_value(inner, rng, frame) for _ in range(count)]
    raise AssertionError(f'no random value for {node}')


def expected_values(type_name, msg):
    """The doubles the declaration says the decoder gives, read off a message object."""
    out = []
    for f in MESSAGE_TYPES[type_name].fields:
        v = attrgetter(f.path)(msg)
        if f.kind == COVARIANCE:
            out.extend(np.asarray(v).tolist())
        elif f.kind in (VECTOR, QUATERNION):
            out.extend(getattr(v, c) for c in 'xyzw'[: f.doubles])
        else:
            out.append(float(v))
    return np.array(out)


@pytest.mark.parametrize('type_name', sorted(MESSAGE_TYPES))
@pytest.mark.parametrize('little_endian', [True, False])
def test_decoding_equals_rosbags_bitwise(type_name, little_endian):
    rng = np.random.default_rng(len(type_name))
    frames = ['', 'a', 'map', 'odom_frame_long_name']
    msgs = [random_message(type_name, rng, frames[k % 4]) for k in range(40)]
    raws = [
        bytes(TYPESTORE.serialize_cdr(m, type_name, little_endian=little_endian)) for m in msgs
    ]
    d = decode(type_name, raws)
    assert (d.status == OK).all()
    for k, (m, raw) in enumerate(zip(msgs, raws)):
        back = TYPESTORE.deserialize_cdr(raw, type_name)
        assert d.stamps[k] == back.header.stamp.sec * 1_000_000_000 + back.header.stamp.nanosec
        assert d.frame_id(k) == back.header.frame_id == m.header.frame_id
        assert d.child_frame_id(k) == getattr(back, 'child_frame_id', '')
        assert d.values[k].tobytes() == expected_values(type_name, back).tobytes()
        assert d.values[k].tobytes() == values_getter(type_name)(back).tobytes()
    mt = MESSAGE_TYPES[type_name]
    assert mt.value_index()[mt.fields[0].path] == 0
    assert d.values.shape[1] == mt.value_count()


@pytest.mark.parametrize('type_name', sorted(MESSAGE_TYPES))
def test_malformed_buffers_are_rejected(type_name):
    rng = np.random.default_rng(1)
    raw = bytes(TYPESTORE.serialize_cdr(random_message(type_name, rng, 'map'), type_name))
    cases = {
        'truncated': (raw[: len(raw) - 1], TRUNCATED),
        'header only': (raw[:10], TRUNCATED),
        'empty': (b'', TRUNCATED),
        'encapsulation': (b'\x00\x07' + raw[2:], BAD_ENCAPSULATION),
        'encapsulation 2': (b'\x01\x01' + raw[2:], BAD_ENCAPSULATION),
        # the frame_id length says 4 GB
        'string length': (raw[:12] + b'\xff\xff\xff\x7f' + raw[16:], BAD_STRING),
        # a length that keeps the string in the buffer but its last byte is not NUL
        'no NUL': (raw[:12] + (3).to_bytes(4, 'little') + raw[16:], BAD_STRING),
        'zero length': (raw[:12] + bytes(4) + raw[16:], BAD_STRING),
    }
    d = decode(type_name, [c[0] for c in cases.values()] + [raw])
    for k, (name, (_, reason)) in enumerate(cases.items()):
        assert d.status[k] == reason, name
    assert d.status[-1] == OK


def test_an_unknown_type_is_an_error() -> None:
    with pytest.raises(
        ValueError, match=r"message type 'geometry_msgs/msg/Nope' is not supported"
    ):
        decode('geometry_msgs/msg/Nope', [bytes(48)])
