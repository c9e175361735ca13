"""Rigid transforms for TF (/tf): the fused pose as a transform, composition, interpolation, CDR bytes.

A transform T(a, b) takes coordinates in frame b to frame a: p_a = R p_b + t (tf2's ``a -> b``, header
``frame_id`` a, ``child_frame_id`` b).  Rotations are unit quaternions (x, y, z, w) as in
geometry_msgs.  Nothing here imports rclpy: the node (:mod:`mm_estimator.ros.tf`) and tests share it.
"""

from __future__ import annotations

import bisect
import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mm_estimator.io.bagio import open_reader
from mm_estimator.io.messages import rpy_to_quaternion
from mm_estimator.io.robot_localization import matrix_to_rpy

TF_TYPE = 'tf2_msgs/msg/TFMessage'
_STAMP = struct.Struct('<iI')
_SEVEN = struct.Struct('<7d')

PLANAR_EXCLUDED = ('z', 'roll', 'pitch')
"""What a planar bank publishes as 0 in its odometry and TF (REP 105's 2D navigation)."""


@dataclass(frozen=True)
class Transform:
    """T(frame_id, child_frame_id) at stamp_ns: translation t (3,), rotation q (x, y, z, w)."""

    stamp_ns: int
    t: tuple[float, float, float]
    q: tuple[float, float, float, float]

    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous matrix [[R, t], [0, 1]]."""
        M = np.eye(4)
        M[:3, :3] = rotation_matrix(self.q)
        M[:3, 3] = self.t
        return M


def rotation_matrix(q: Sequence[float]) -> np.ndarray:
    """R of the unit quaternion (x, y, z, w) (normalised first)."""
    x, y, z, w = np.asarray(q, float) / math.sqrt(float(np.dot(q, q)))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def quaternion_multiply(a: Sequence[float], b: Sequence[float]) -> tuple[float, ...]:
    """a ⊗ b (x, y, z, w): the rotation R(a) R(b)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def inverse(T: Transform) -> Transform:
    """T⁻¹: R' = Rᵀ, t' = −Rᵀ t."""
    R = rotation_matrix(T.q)
    t = -(R.T @ np.asarray(T.t))
    x, y, z, w = T.q
    return Transform(T.stamp_ns, (float(t[0]), float(t[1]), float(t[2])), (-x, -y, -z, w))


def compose(a: Transform, b: Transform, stamp_ns: int | None = None) -> Transform:
    """a * b: T(p, c) from T(p, m) and T(m, c): R = R_a R_b, t = t_a + R_a t_b."""
    Ra = rotation_matrix(a.q)
    t = np.asarray(a.t) + Ra @ np.asarray(b.t)
    q = _unit(quaternion_multiply(a.q, b.q))
    return Transform(
        a.stamp_ns if stamp_ns is None else stamp_ns, (float(t[0]), float(t[1]), float(t[2])), q
    )


def _unit(q: Sequence[float]) -> tuple[float, float, float, float]:
    n = math.sqrt(sum(v * v for v in q))
    if q[3] < 0:  # one hemisphere (w >= 0) for the same rotation
        n = -n
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def slerp(a: Sequence[float], b: Sequence[float], f: float) -> tuple[float, float, float, float]:
    """The spherical interpolation of unit quaternions a (f = 0) and b (f = 1), the short way."""
    qa, qb = np.asarray(a, float), np.asarray(b, float)
    d = float(qa @ qb)
    if d < 0.0:
        qb, d = -qb, -d
    if d > 0.9995:  # nearly equal: the normalised linear interpolation
        q = qa + f * (qb - qa)
    else:
        theta = math.acos(min(d, 1.0))
        s = math.sin(theta)
        q = (math.sin((1 - f) * theta) / s) * qa + (math.sin(f * theta) / s) * qb
    q = q / np.linalg.norm(q)
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def interpolate(a: Transform, b: Transform, stamp_ns: int) -> Transform:
    """The transform at stamp_ns between a and b (a.stamp_ns <= stamp_ns <= b.stamp_ns): t linear,
    q by :func:`slerp` (tf2's interpolation)."""
    span = b.stamp_ns - a.stamp_ns
    f = 0.0 if span <= 0 else (stamp_ns - a.stamp_ns) / span
    t = tuple(float(x + f * (y - x)) for x, y in zip(a.t, b.t))
    return Transform(stamp_ns, (t[0], t[1], t[2]), slerp(a.q, b.q, f))


class TransformBuffer:
    """Recent transforms of one frame pair by stamp (what tf2's buffer keeps of it).

    :meth:`at` is the transform at a stamp, interpolated between the two around it, each at most
    ``max_age_ns`` from it; None when there are not two such (never extrapolated)."""

    def __init__(self, keep_ns: int):
        self.keep_ns = keep_ns
        self.stamps: list[int] = []
        self.items: list[Transform] = []

    def add(self, T: Transform) -> None:
        i = bisect.bisect_left(self.stamps, T.stamp_ns)
        if i < len(self.stamps) and self.stamps[i] == T.stamp_ns:
            self.items[i] = T  # the same stamp again: the newer wins
        else:
            self.stamps.insert(i, T.stamp_ns)
            self.items.insert(i, T)
        horizon = self.stamps[-1] - self.keep_ns
        k = bisect.bisect_left(self.stamps, horizon)
        if k:
            del self.stamps[:k], self.items[:k]

    @property
    def latest_ns(self) -> int | None:
        return self.stamps[-1] if self.stamps else None

    def at(self, stamp_ns: int, max_age_ns: int) -> Transform | None:
        ts = self.stamps
        i = bisect.bisect_left(ts, stamp_ns)
        if i < len(ts) and ts[i] == stamp_ns:
            return self.items[i]
        if i == 0 or i == len(ts):
            return None
        a, b = self.items[i - 1], self.items[i]
        if stamp_ns - a.stamp_ns > max_age_ns or b.stamp_ns - stamp_ns > max_age_ns:
            return None
        return interpolate(a, b, stamp_ns)


def pose_indices(state: Sequence[str], planar: bool) -> tuple[list[int], list[int]]:
    """Indices of (x, y, z) and (roll, pitch, yaw) in ``state`` (−1: absent, or 0 in a planar output)."""
    index = {s: i for i, s in enumerate(state)}
    drop = PLANAR_EXCLUDED if planar else ()
    pos = [index.get(s, -1) if s not in drop else -1 for s in ('x', 'y', 'z')]
    rpy = [index.get(s, -1) if s not in drop else -1 for s in ('roll', 'pitch', 'yaw')]
    return pos, rpy


def is_planar(state: Sequence[str]) -> bool:
    """A bank whose fused state has no z, roll or pitch: its outputs are in the plane."""
    return not any(s in state for s in PLANAR_EXCLUDED)


class PoseTransform:
    """The fused pose (x, y, z, roll, pitch, yaw of the fused mean; absent: 0) as a :class:`Transform`.

    ``planar``: z, roll and pitch are 0 whatever the state holds (REP 105 2D)."""

    def __init__(self, state: Sequence[str], planar: bool = False):
        self.pos, self.rpy = pose_indices(state, planar)
        self._pos = [(k, i) for k, i in enumerate(self.pos) if i >= 0]
        self._angles = any(i >= 0 for i in self.rpy)

    def __call__(self, stamp_ns: int, mean: np.ndarray) -> Transform:
        p = [0.0, 0.0, 0.0]
        for k, i in self._pos:
            p[k] = float(mean[i])
        if not self._angles:
            return Transform(stamp_ns, (p[0], p[1], p[2]), (0.0, 0.0, 0.0, 1.0))
        a = [0.0 if i < 0 else float(mean[i]) for i in self.rpy]
        return Transform(stamp_ns, (p[0], p[1], p[2]), _unit(rpy_to_quaternion(*a)))

    def batch(self, means: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(translations (K, 3), quaternions (K, 4)) of K fused means at once (as :meth:`__call__`)."""
        K = means.shape[0]
        t = np.zeros((K, 3))
        for k, i in self._pos:
            t[:, k] = means[:, i]
        q = np.zeros((K, 4))
        q[:, 3] = 1.0
        if self._angles:
            half = [np.zeros(K) if i < 0 else 0.5 * means[:, i] for i in self.rpy]
            (cr, cp, cy), (sr, sp, sy) = map(np.cos, half), map(np.sin, half)
            q[:, 0] = sr * cp * cy - cr * sp * sy
            q[:, 1] = cr * sp * cy + sr * cp * sy
            q[:, 2] = cr * cp * sy - sr * sp * cy
            q[:, 3] = cr * cp * cy + sr * sp * sy
            n = np.sqrt((q * q).sum(axis=1))
            q /= np.where(q[:, 3] < 0, -n, n)[:, None]  # one hemisphere (w >= 0), as _unit
        return t, q


def yaw_of(q: Sequence[float]) -> float:
    """The yaw (about z) of R(q) = Rz(yaw) Ry(pitch) Rx(roll)."""
    x, y, z, w = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


class TfEncoder:
    """CDR bytes of a tf2_msgs/msg/TFMessage holding one transform frame_id -> child_frame_id.

    The bytes are a fixed prefix (stamp at bytes 8..16) and the seven doubles of the transform; the
    split is checked against a second template serialised by ``serialize`` (rosbags' serialize_cdr), so
    that the result is byte-identical to serialising the message."""

    def __init__(
        self,
        types: Callable[[str], Any],
        serialize: Callable[[Any, str], bytes | memoryview],
        frame_id: str,
        child_frame_id: str,
    ):
        self.T, self.frame_id, self.child_frame_id = types, frame_id, child_frame_id
        a = bytes(serialize(self.message(Transform(1, (0.0,) * 3, (0.0,) * 4)), TF_TYPE))
        vals = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0)
        b = bytes(serialize(self.message(Transform(1, vals[:3], vals[3:])), TF_TYPE))
        head = len(a) - 56
        if (
            a[:head] != b[:head]
            or b[head:] != np.array(vals, '<f8').tobytes()
            or a[8:16] != np.array([0, 1], '<i4').tobytes()
        ):
            raise RuntimeError(f'unexpected CDR layout of {TF_TYPE}')
        self._buf = bytearray(a)
        self._at = head

    def message(self, tr: Transform) -> Any:
        """The TFMessage object (of ``types``)."""
        T = self.T
        stamp = T('builtin_interfaces/msg/Time')(
            sec=tr.stamp_ns // 1_000_000_000, nanosec=tr.stamp_ns % 1_000_000_000
        )
        Vec, Quat = T('geometry_msgs/msg/Vector3'), T('geometry_msgs/msg/Quaternion')
        ts = T('geometry_msgs/msg/TransformStamped')(
            header=T('std_msgs/msg/Header')(stamp=stamp, frame_id=self.frame_id),
            child_frame_id=self.child_frame_id,
            transform=T('geometry_msgs/msg/Transform')(
                translation=Vec(x=tr.t[0], y=tr.t[1], z=tr.t[2]),
                rotation=Quat(x=tr.q[0], y=tr.q[1], z=tr.q[2], w=tr.q[3]),
            ),
        )
        return T(TF_TYPE)(transforms=[ts])

    def encode_batch(self, stamps_ns: np.ndarray, t: np.ndarray, q: np.ndarray) -> list[bytes]:
        """:meth:`encode` of K transforms (stamps (K,), translations (K, 3), quaternions (K, 4))."""
        K = len(stamps_ns)
        block = np.empty((K, len(self._buf)), np.uint8)
        block[:] = np.frombuffer(bytes(self._buf), np.uint8)
        sec, nsec = np.divmod(np.asarray(stamps_ns, np.int64), 1_000_000_000)
        block[:, 8:12] = sec.astype('<i4').view(np.uint8).reshape(K, 4)
        block[:, 12:16] = nsec.astype('<u4').view(np.uint8).reshape(K, 4)
        seven = np.ascontiguousarray(np.concatenate((t, q), axis=1), '<f8')
        block[:, self._at : self._at + 56] = seven.view(np.uint8).reshape(K, 56)
        return [row.tobytes() for row in block]

    def encode(self, tr: Transform) -> bytes:
        buf = self._buf
        sec, nsec = divmod(tr.stamp_ns, 1_000_000_000)
        _STAMP.pack_into(buf, 8, sec, nsec)
        _SEVEN.pack_into(buf, self._at, *tr.t, *tr.q)
        return bytes(buf)


def decode_transforms(msg: Any) -> list[tuple[str, str, Transform]]:
    """(frame_id, child_frame_id, Transform) of every transform of a TFMessage object (rclpy or
    rosbags); frame names without a leading '/' (tf2's)."""
    out = []
    for ts in msg.transforms:
        s = ts.header.stamp
        tr, rot = ts.transform.translation, ts.transform.rotation
        out.append(
            (
                ts.header.frame_id.lstrip('/'),
                ts.child_frame_id.lstrip('/'),
                Transform(
                    s.sec * 1_000_000_000 + s.nanosec,
                    (float(tr.x), float(tr.y), float(tr.z)),
                    (float(rot.x), float(rot.y), float(rot.z), float(rot.w)),
                ),
            )
        )
    return out


class StaticTransforms:
    """The static transforms (/tf_static) as tf2 keeps them: a tree, each child frame with one parent.

    :meth:`lookup` composes T(target, source) along the tree (through their common root): with T(r, f)
    the chain from the root r down to f, T(target, source) = T(r, target)⁻¹ T(r, source)."""

    MAX_DEPTH = 64
    """Chains longer than this are taken as a loop (a frame its own ancestor): no transform."""

    def __init__(self) -> None:
        self.parent: dict[str, tuple[str, Transform]] = {}
        """child frame -> (parent frame, T(parent, child))."""

    def add(self, parent: str, child: str, T: Transform) -> None:
        """One static transform parent -> child (a later one of the same child replaces it, as tf2)."""
        self.parent[child] = (parent, T)

    def update(self, transforms: Sequence[tuple[str, str, Transform]]) -> None:
        for parent, child, T in transforms:
            self.add(parent, child, T)

    def _from_root(self, frame: str) -> tuple[str, Transform] | None:
        """(root, T(root, frame)), or None for a loop."""
        T = Transform(0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
        for _ in range(self.MAX_DEPTH):
            up = self.parent.get(frame)
            if up is None:
                return frame, T
            frame, T = up[0], compose(up[1], T)
        return None

    def lookup(self, target: str, source: str) -> Transform | None:
        """T(target, source) (tf2's lookupTransform(target, source)); None when the two frames are not
        connected by the static transforms."""
        if target == source:
            return Transform(0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
        a, b = self._from_root(target), self._from_root(source)
        if a is None or b is None or a[0] != b[0]:
            return None
        return compose(inverse(a[1]), b[1], 0)


def transform_rpy(T: Transform) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of T's rotation, R = Rz(yaw) Ry(pitch) Rx(roll) (the mounting_rpy convention)."""
    return matrix_to_rpy(rotation_matrix(T.q))


def bag_transforms(bag: str | Path, topic: str) -> list[tuple[str, str, Transform]]:
    """Every transform of a bag's TFMessage topic (``/tf`` or ``/tf_static``), in log order: (frame_id,
    child_frame_id, Transform) as :func:`decode_transforms`; [] when the bag has no such topic."""
    out: list[tuple[str, str, Transform]] = []
    reader = open_reader(bag)
    try:
        conns = [c for c in reader.connections if c.topic == topic and c.msgtype == TF_TYPE]
        if conns:  # (rosbags reads every connection when given none)
            for conn, _, raw in reader.messages(connections=conns):
                out += decode_transforms(reader.deserialize(raw, conn.msgtype))
    finally:
        reader.close()
    return out
