"""Message types the bank measures with, and their conversion to measurement vectors.

The same code reads rclpy messages (the node) and rosbags messages (offline replay): both have
the ROS field names as attributes.  A field is an attribute path such as
``pose.pose.position.x``; an orientation quaternion also offers ``.roll``, ``.pitch`` and
``.yaw`` (intrinsic Z-Y-X Euler angles, as tf2's getRPY).  Covariances come from the message
(row-major, as the ROS message definitions say) or from the configuration.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from operator import attrgetter
from typing import Any

import numpy as np

ANGLES = ('roll', 'pitch', 'yaw')

MAX_ABS_VALUE = 1e9
"""Measured values beyond this magnitude are rejected as absurd ('absurd_value')."""
VARIANCE_RANGE = (1e-20, 1e18)
"""Variances (a noise covariance's diagonal) outside this range are absurd ('absurd_covariance'): standard
deviations of 1e-10 to 1e9 (MAX_ABS_VALUE).  Beyond them the filter's products over- or underflow
(|S| of 1e300 variances is 1e600)."""


def absurd_variances(R: np.ndarray) -> str | None:
    """Why the positive variances on R's diagonal are absurd (outside VARIANCE_RANGE), or None.

    Zero and negative variances are left to the positive-definiteness check."""
    d = np.diagonal(R)
    lo, hi = VARIANCE_RANGE
    bad = [float(v) for v in d if v > 0.0 and not lo <= v <= hi]
    if not bad:
        return None
    return f'variances {bad} are outside [{lo:g}, {hi:g}] (standard deviations 1e-10 to 1e9)'


@dataclass(frozen=True)
class MessageType:
    """The fields of one message type that can be measured, and where their covariance is."""

    name: str
    vectors: dict[str, tuple[str | None, int]]
    """vector attribute path -> (covariance attribute path or None, first row in that covariance)."""
    cov_dim: dict[str, int]

    def covariance_for(self, field: str) -> tuple[str, int, int] | None:
        """(covariance path, row index, covariance dimension) for a field, or None."""
        vector, comp = field.rsplit('.', 1)
        cov, base = self.vectors[vector]
        if cov is None:
            return None
        offset = ANGLES.index(comp) if comp in ANGLES else 'xyz'.index(comp)
        return cov, base + offset, self.cov_dim[cov]


def _pose(prefix: str, cov: str | None) -> dict[str, tuple[str | None, int]]:
    return {f'{prefix}position': (cov, 0), f'{prefix}orientation': (cov, 3)}


def _twist(prefix: str, cov: str | None) -> dict[str, tuple[str | None, int]]:
    return {f'{prefix}linear': (cov, 0), f'{prefix}angular': (cov, 3)}


MESSAGE_TYPES: dict[str, MessageType] = {
    t.name: t
    for t in (
        MessageType(
            'geometry_msgs/msg/PoseWithCovarianceStamped',
            _pose('pose.pose.', 'pose.covariance'),
            {'pose.covariance': 6},
        ),
        MessageType('geometry_msgs/msg/PoseStamped', _pose('pose.', None), {}),
        MessageType('geometry_msgs/msg/PointStamped', {'point': (None, 0)}, {}),
        MessageType(
            'geometry_msgs/msg/TwistWithCovarianceStamped',
            _twist('twist.twist.', 'twist.covariance'),
            {'twist.covariance': 6},
        ),
        MessageType(
            'nav_msgs/msg/Odometry',
            {
                **_pose('pose.pose.', 'pose.covariance'),
                **_twist('twist.twist.', 'twist.covariance'),
            },
            {'pose.covariance': 6, 'twist.covariance': 6},
        ),
        MessageType(
            'sensor_msgs/msg/Imu',
            {
                'orientation': ('orientation_covariance', 0),
                'angular_velocity': ('angular_velocity_covariance', 0),
                'linear_acceleration': ('linear_acceleration_covariance', 0),
            },
            {
                'orientation_covariance': 3,
                'angular_velocity_covariance': 3,
                'linear_acceleration_covariance': 3,
            },
        ),
    )
}

ORIENTATION_TYPES = ('sensor_msgs/msg/Imu', 'nav_msgs/msg/Odometry')
ORIENTATION_PATH = {
    'sensor_msgs/msg/Imu': 'orientation',
    'nav_msgs/msg/Odometry': 'pose.pose.orientation',
}


def check_field(type_name: str, field: str) -> None:
    """Raise ValueError unless ``field`` is a measurable field of ``type_name``."""
    mt = MESSAGE_TYPES[type_name]
    vector, _, comp = field.rpartition('.')
    if vector not in mt.vectors:
        allowed = [f'{v}.{c}' for v in mt.vectors for c in ('x', 'y', 'z')]
        raise ValueError(
            f'{field!r} is not a field of {type_name}; allowed: {allowed} '
            f'(orientations: .roll/.pitch/.yaw)'
        )
    comps = ANGLES if vector.endswith('orientation') else ('x', 'y', 'z')
    if comp not in comps:
        raise ValueError(f'{field!r}: {vector} of {type_name} has components {list(comps)}')


def stamp_ns(msg: Any) -> int:
    """header.stamp as integer nanoseconds."""
    s = msg.header.stamp
    return s.sec * 1_000_000_000 + s.nanosec


def quaternion_to_rpy(x: float, y: float, z: float, w: float) -> tuple[float, float, float]:
    """Roll, pitch, yaw (Z-Y-X intrinsic) of a unit quaternion."""
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    sp = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, math.asin(sp), yaw


def quaternion_to_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    """Rotation matrix of a quaternion (normalised first)."""
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), the rotation of a static transform given as rpy."""
    cr, sr, cp, sp, cy, sy = (
        math.cos(roll),
        math.sin(roll),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(yaw),
        math.sin(yaw),
    )
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def rpy_to_quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    )


class BadMessage(ValueError):
    """A message that cannot be used; ``reason`` is a short key for counting."""

    def __init__(self, reason: str, detail: str):
        super().__init__(detail)
        self.reason = reason


@dataclass
class Measurement:
    """One measurement vector z with noise covariance R, at a header stamp."""

    stamp_ns: int
    z: np.ndarray
    R: np.ndarray


def orientation_reader(
    type_name: str, mounting_rpy: tuple[float, float, float]
) -> Callable[[Any], np.ndarray]:
    """msg -> R_world_body = R_world_sensor R_body_sensor^T.

    The sensor reports its own orientation (world <- sensor); ``mounting_rpy`` is the rotation of the
    static transform body -> sensor (tf2's static_transform_publisher --frame-id base_link
    --child-frame-id imu_link --roll r --pitch p --yaw y), i.e. R_body_sensor.
    """
    get = attrgetter(ORIENTATION_PATH[type_name])
    R_body_sensor_T = rpy_to_matrix(*mounting_rpy).T

    def read(msg: Any) -> np.ndarray:
        q = get(msg)
        vals = (q.x, q.y, q.z, q.w)
        if not all(math.isfinite(v) for v in vals) or abs(sum(v * v for v in vals) - 1.0) > 1e-3:
            raise BadMessage(
                'bad_orientation', f'orientation quaternion {vals} is not a finite unit quaternion'
            )
        return quaternion_to_matrix(*vals) @ R_body_sensor_T

    return read


class MeasurementReader:
    """Converts one configured message stream to (z, R), checking every number."""

    def __init__(self, cfg: Any):
        self.cfg = cfg
        mt = MESSAGE_TYPES[cfg.type]
        self.angle = np.array([f.rsplit('.', 1)[1] in ANGLES for f in cfg.fields])
        self.rotated = bool(cfg.rotate_by)
        m = len(cfg.fields)
        if self.rotated:
            vector = cfg.fields[0].rsplit('.', 1)[0]
            self._vector = attrgetter(vector)
            self._select = np.array(['xyz'.index(f.rsplit('.', 1)[1]) for f in cfg.fields])
            cov_fields = [f'{vector}.{c}' for c in 'xyz']
            self._vector_fields = cov_fields
        else:
            self._getters = []
            for f in cfg.fields:
                vector, comp = f.rsplit('.', 1)
                if comp in ANGLES:
                    g = attrgetter(vector)
                    k = ANGLES.index(comp)
                    self._getters.append(
                        lambda msg, g=g, k=k: quaternion_to_rpy(*_quat(g(msg)))[k]
                    )
                else:
                    self._getters.append(attrgetter(f))
            cov_fields = list(cfg.fields)
        self._cov_path: Callable[[Any], Any] | None = None
        self._cov_paths: list[Callable[[Any], Any]] = []
        self._last_key: bytes | None = None
        self._last_R = np.zeros((0, 0))
        if cfg.noise == 'message':
            self._message_covariance(mt, cov_fields)
        elif cfg.noise == 'variances':
            self._R = np.diag(np.asarray(cfg.variances, float))
        else:
            self._R = np.asarray(cfg.matrix, float)
        self._m = m

    def _message_covariance(self, mt: MessageType, fields: Sequence[str]) -> None:
        """Where each field's variance is: its own covariance block (Odometry's pose.covariance or
        twist.covariance, an Imu's three 3x3 covariances).  R gathers the blocks' rows and columns from the
        blocks concatenated, with zero between fields of different blocks (their cross-covariance is not in
        the message)."""
        found = [mt.covariance_for(f) for f in fields]
        infos = [info for info in found if info is not None]
        if len(infos) != len(found):
            raise ValueError(f'{mt.name} has no covariance for some of {list(fields)}')
        paths = list(dict.fromkeys(info[0] for info in infos))
        offset, size = {}, 0
        for path in paths:
            offset[path] = size
            size += mt.cov_dim[path] ** 2
        flat = [
            offset[pa] + ra * da + rb if pa == pb else size  # index ``size``: the appended zero
            for pa, ra, da in infos
            for pb, rb, _ in infos
        ]
        self._cov_path = attrgetter(paths[0])
        self._cov_paths = [attrgetter(p) for p in paths]
        self._cov_flat = np.array(flat)
        self._cov_m = len(infos)

    def covariance(self, msg: Any) -> np.ndarray:
        """R from the message (checked: finite, symmetric, positive definite) or from the configuration.

        A message covariance equal to the previous one is neither converted nor checked again (sensors
        usually send a constant covariance)."""
        if self._cov_path is None:
            return self._R
        if len(self._cov_paths) == 1:
            raw = self._cov_path(msg)
            key = _bytes(raw)
            if key == self._last_key:
                return self._last_R
            full = np.append(np.asarray(raw, dtype=float), 0.0)
        else:
            raws = [get(msg) for get in self._cov_paths]
            key = b''.join(_bytes(r) for r in raws)
            if key == self._last_key:
                return self._last_R
            full = np.concatenate([np.asarray(r, dtype=float).ravel() for r in raws] + [[0.0]])
        R = full[self._cov_flat].reshape(self._cov_m, self._cov_m)
        if not np.isfinite(R).all():
            raise BadMessage('bad_covariance', f'{self.cfg.topic}: covariance has NaN or Inf')
        absurd = absurd_variances(R)
        if absurd is not None:
            raise BadMessage(
                'absurd_covariance',
                f'{self.cfg.topic}: covariance of {list(self.cfg.fields)}: {absurd}',
            )
        if np.abs(R - R.T).max() > 1e-9 * np.abs(R).max():
            raise BadMessage('bad_covariance', f'{self.cfg.topic}: covariance is not symmetric')
        try:
            np.linalg.cholesky(R)
        except np.linalg.LinAlgError:
            raise BadMessage(
                'bad_covariance',
                f'{self.cfg.topic}: covariance of {list(self.cfg.fields)} is '
                f'not positive definite (diagonal {np.diag(R).tolist()})',
            ) from None
        self._last_key, self._last_R = key, R
        return R

    def read(self, msg: Any, rotation: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """msg -> (z, R) in the world frame; raises BadMessage ('not_finite', 'absurd_value', ...)."""
        R = self.covariance(msg)
        if self.rotated:
            if rotation is None:
                raise BadMessage(
                    'no_orientation',
                    f'{self.cfg.topic}: no orientation from '
                    f'{self.cfg.rotate_by} yet to rotate it into the world frame',
                )
            v = self._vector(msg)
            vals = [v.x, v.y, v.z]
            self._check(vals, self._vector_fields)
            sel = self._select
            z = (rotation @ np.array(vals, dtype=float))[sel]
            R = (rotation @ R @ rotation.T)[np.ix_(sel, sel)]
            return z, R
        vals = [g(msg) for g in self._getters]
        self._check(vals, self.cfg.fields)
        return np.array(vals, dtype=float), R

    def _check(self, vals: list[float], fields: Sequence[str]) -> None:
        """Every value finite and at most MAX_ABS_VALUE in magnitude (one comparison each; NaN fails it)."""
        for v in vals:
            if not -MAX_ABS_VALUE <= v <= MAX_ABS_VALUE:
                break
        else:
            return
        bad = [f for f, v in zip(fields, vals) if not math.isfinite(v)]
        if bad:
            raise BadMessage('not_finite', f'{self.cfg.topic}: fields {bad} are NaN or Inf')
        big = max(abs(v) for v in vals)
        raise BadMessage(
            'absurd_value', f'{self.cfg.topic}: |value| {big:.3g} exceeds {MAX_ABS_VALUE:g}'
        )


def _bytes(raw: Any) -> bytes:
    """The bytes of a covariance array: numpy (rosbags), array.array (rclpy) or a sequence."""
    try:
        return bytes(raw.tobytes())
    except AttributeError:
        return np.asarray(raw, dtype=float).tobytes()


def _quat(q: Any) -> tuple[float, float, float, float]:
    vals = (q.x, q.y, q.z, q.w)
    if not all(math.isfinite(v) for v in vals) or abs(sum(v * v for v in vals) - 1.0) > 1e-3:
        raise BadMessage(
            'bad_orientation', f'orientation quaternion {vals} is not a finite unit quaternion'
        )
    return vals
