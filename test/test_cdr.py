"""Raw CDR decoding against rosbags' deserialisation: every type, both byte orders, malformed buffers."""

from __future__ import annotations

from operator import attrgetter

import numpy as np
import pytest

from mm_estimator.io.bagio import TYPESTORE
from mm_estimator.io.cdr import (
    BAD_ENCAPSULATION,
    BAD_STRING,
    OK,
    TRUNCATED,
    VALUES,
    decode,
    value_index,
)


def random_message(type_name, rng, frame='odom_frame'):
    """A message of the type with random doubles (rosbags' defaults for the rest)."""
    T = TYPESTORE.types
    Time = T['builtin_interfaces/msg/Time']
    Header = T['std_msgs/msg/Header']
    sec = int(rng.integers(-(2**31), 2**31 - 1))
    header = Header(stamp=Time(sec=sec, nanosec=int(rng.integers(0, 10**9))), frame_id=frame)
    Vec = T['geometry_msgs/msg/Vector3']
    Point = T['geometry_msgs/msg/Point']
    Quat = T['geometry_msgs/msg/Quaternion']
    r = rng.normal
    pose = T['geometry_msgs/msg/Pose'](
        position=Point(x=r(), y=r(), z=r()), orientation=Quat(x=r(), y=r(), z=r(), w=r())
    )
    twist = T['geometry_msgs/msg/Twist'](
        linear=Vec(x=r(), y=r(), z=r()), angular=Vec(x=r(), y=r(), z=r())
    )
    pwc = T['geometry_msgs/msg/PoseWithCovariance'](pose=pose, covariance=rng.normal(size=36))
    twc = T['geometry_msgs/msg/TwistWithCovariance'](twist=twist, covariance=rng.normal(size=36))
    msg = {
        'geometry_msgs/msg/PointStamped': lambda: T[type_name](
            header=header, point=Point(x=r(), y=r(), z=r())
        ),
        'geometry_msgs/msg/PoseStamped': lambda: T[type_name](header=header, pose=pose),
        'geometry_msgs/msg/PoseWithCovarianceStamped': lambda: T[type_name](
            header=header, pose=pwc
        ),
        'geometry_msgs/msg/TwistWithCovarianceStamped': lambda: T[type_name](
            header=header, twist=twc
        ),
        'nav_msgs/msg/Odometry': lambda: T[type_name](
            header=header, child_frame_id='base' * int(rng.integers(0, 4)), pose=pwc, twist=twc
        ),
        'sensor_msgs/msg/Imu': lambda: T[type_name](
            header=header,
            orientation=Quat(x=r(), y=r(), z=r(), w=r()),
            orientation_covariance=rng.normal(size=9),
            angular_velocity=Vec(x=r(), y=r(), z=r()),
            angular_velocity_covariance=rng.normal(size=9),
            linear_acceleration=Vec(x=r(), y=r(), z=r()),
            linear_acceleration_covariance=rng.normal(size=9),
        ),
        'sensor_msgs/msg/NavSatFix': lambda: T[type_name](
            header=header,
            status=T['sensor_msgs/msg/NavSatStatus'](
                status=int(rng.integers(-128, 128)), service=int(rng.integers(0, 2**16))
            ),
            latitude=r(),
            longitude=r(),
            altitude=r(),
            position_covariance=rng.normal(size=9),
            position_covariance_type=int(rng.integers(0, 256)),
        ),
    }[type_name]()
    return msg


def expected_values(type_name, msg):
    out = []
    for path, count in VALUES[type_name][1]:
        v = attrgetter(path)(msg)
        if 'covariance' in path and count > 1:
            out.extend(np.asarray(v).tolist())
        elif count == 1:
            out.append(float(v))
        else:
            out.extend(getattr(v, c) for c in 'xyzw'[:count])
    return np.array(out)


@pytest.mark.parametrize('type_name', sorted(VALUES))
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
    idx = value_index(type_name)
    first = VALUES[type_name][1][0][0]
    assert idx[first] == 0


@pytest.mark.parametrize('type_name', sorted(VALUES))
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
