"""Messages to measurement vectors: the readers of the declared message types
(:mod:`mm_estimator.io.message_types`).

The same code reads rclpy messages (the node) and rosbags messages (offline replay): both have
the ROS field names as attributes.  A field is an attribute path such as
``pose.pose.position.x``; an orientation quaternion also offers ``.roll``, ``.pitch`` and
``.yaw`` (intrinsic Z-Y-X Euler angles, as tf2's getRPY).  Covariances come from the message
(row-major, as the ROS message definitions say) or from the configuration.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from operator import attrgetter
from typing import Any, Protocol

import numpy as np
import pymap3d

from mm_estimator.io.message_types import (
    ANGLES,
    COVARIANCE,
    QUATERNION,
    VECTOR,
    MessageType,
    message_type,
)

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


COVARIANCE_TYPE_UNKNOWN, COVARIANCE_TYPE_APPROXIMATED, COVARIANCE_TYPE_DIAGONAL_KNOWN = 0, 1, 2
COVARIANCE_TYPE_KNOWN = 3
"""NavSatFix's position_covariance_type."""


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


def values_getter(type_name: str) -> Callable[[Any], np.ndarray]:
    """msg (rclpy or rosbags object) -> its doubles in the layout of the raw decoder (the type's
    :attr:`~mm_estimator.io.message_types.MessageType.layout`)."""
    mt = message_type(type_name)
    parts = [(attrgetter(f.path), f.kind, 'xyzw'[: f.doubles]) for f in mt.fields]
    V = mt.value_count()

    def values(msg: Any) -> np.ndarray:
        out = np.empty(V)
        col = 0
        for get, kind, comps in parts:
            v = get(msg)
            if kind == COVARIANCE:
                a = np.asarray(v, dtype=float)
                out[col : col + a.size] = a
                col += a.size
            elif kind in (VECTOR, QUATERNION):
                for c in comps:
                    out[col] = getattr(v, c)
                    col += 1
            else:  # a number (NavSatFix's latitude, status.status)
                out[col] = v
                col += 1
        return out

    return values


def orientation_reader(
    type_name: str, mounting_rpy: tuple[float, float, float]
) -> Callable[[np.ndarray], np.ndarray]:
    """values (io.cdr layout) -> R_world_body = R_world_sensor R_body_sensor^T.

    The sensor reports its own orientation (world <- sensor); ``mounting_rpy`` is the rotation of the
    static transform body -> sensor (tf2's static_transform_publisher --frame-id base_link
    --child-frame-id imu_link --roll r --pitch p --yaw y), i.e. R_body_sensor.
    """
    mt = message_type(type_name)
    if mt.orientation is None:
        raise ValueError(f'message type {type_name} has no orientation to read')
    q0 = mt.value_index()[mt.orientation]
    R_body_sensor_T = rpy_to_matrix(*mounting_rpy).T

    def read(v: np.ndarray) -> np.ndarray:
        vals = tuple(float(c) for c in v[q0 : q0 + 4])
        if not all(math.isfinite(c) for c in vals) or abs(sum(c * c for c in vals) - 1.0) > 1e-3:
            raise BadMessage(
                'bad_orientation', f'orientation quaternion {vals} is not a finite unit quaternion'
            )
        return quaternion_to_matrix(*vals) @ R_body_sensor_T

    return read


class MeasurementSpec(Protocol):
    """What a reader needs of a measurement's configuration (config.params.MeasurementConfig is one)."""

    @property
    def topic(self) -> str: ...
    @property
    def type(self) -> str: ...
    @property
    def fields(self) -> tuple[str, ...]: ...
    @property
    def noise(self) -> str: ...
    @property
    def variances(self) -> tuple[float, ...]: ...
    @property
    def matrix(self) -> np.ndarray | None: ...
    @property
    def rotate_by(self) -> str: ...


class MeasurementReader:
    """Converts one configured message stream's values (io.cdr layout) to (z, R), checking every number."""

    def __init__(self, cfg: MeasurementSpec):
        self.cfg = cfg
        mt = message_type(cfg.type)
        col = mt.value_index()
        self.angle = np.array([f.rsplit('.', 1)[1] in ANGLES for f in cfg.fields])
        self.rotated = bool(cfg.rotate_by)
        if self.rotated:
            vector = cfg.fields[0].rsplit('.', 1)[0]
            self._vector_cols = np.array([col[f'{vector}.{c}'] for c in 'xyz'])
            self._select = np.array(['xyz'.index(f.rsplit('.', 1)[1]) for f in cfg.fields])
            cov_fields = [f'{vector}.{c}' for c in 'xyz']
            self._vector_fields = cov_fields
        else:
            # per field: its column, or (quaternion's first column, angle index) for roll/pitch/yaw
            self._cols = np.array([col.get(f, -1) for f in cfg.fields], np.int64)  # -1: an angle
            self._angles = [
                (i, col[f.rsplit('.', 1)[0] + '.x'], ANGLES.index(f.rsplit('.', 1)[1]))
                for i, f in enumerate(cfg.fields)
                if f.rsplit('.', 1)[1] in ANGLES
            ]
            self._plain = not self._angles
            cov_fields = list(cfg.fields)
        self._cov_cols: np.ndarray | None = None
        self._last_key: bytes | None = None
        self._last_R = np.zeros((0, 0))
        if cfg.noise == 'message':
            self._message_covariance(mt, col, cov_fields)
        elif cfg.noise == 'variances':
            self._R = np.diag(np.asarray(cfg.variances, float))
        else:
            self._R = np.asarray(cfg.matrix, float)

    def _message_covariance(
        self, mt: MessageType, col: Mapping[str, int], fields: Sequence[str]
    ) -> None:
        """Where each field's variance is in the values: its own covariance block (Odometry's
        pose.covariance or twist.covariance, an Imu's three 3x3 covariances).  R gathers the blocks' rows
        and columns, with zero between fields of different blocks (their cross-covariance is not in the
        message)."""
        found = [mt.covariance_for(f) for f in fields]
        infos = [info for info in found if info is not None]
        if len(infos) != len(found):
            raise ValueError(f'{mt.name} has no covariance for some of {list(fields)}')
        cols = [
            col[pa] + ra * da + rb if pa == pb else -1  # -1: a zero (another block)
            for pa, ra, da in infos
            for pb, rb, _ in infos
        ]
        blocks = [(col[pa], col[pa] + da * da) for pa, _, da in infos]
        self._cov_block = (min(lo for lo, _ in blocks), max(hi for _, hi in blocks))
        self._cov_cols = np.array(cols, np.int64)
        self._cov_zero = self._cov_cols < 0
        self._cov_m = len(infos)

    def covariance(self, v: np.ndarray) -> np.ndarray:
        """R from the message (checked: finite, symmetric, positive definite) or from the configuration.

        A message covariance equal to the previous one is neither converted nor checked again (sensors
        usually send a constant covariance)."""
        if self._cov_cols is None:
            return self._R
        lo, hi = self._cov_block
        key = v[lo:hi].tobytes()
        if key == self._last_key:
            return self._last_R
        R = v[self._cov_cols].reshape(self._cov_m, self._cov_m)
        if self._cov_zero.any():
            R[self._cov_zero.reshape(self._cov_m, self._cov_m)] = 0.0
        check_covariance(R, self.cfg.topic, self.cfg.fields)
        self._last_key, self._last_R = key, R
        return R

    def read(
        self, v: np.ndarray, rotation: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """values -> (z, R) in the world frame; raises BadMessage ('not_finite', 'absurd_value', ...)."""
        R = self.covariance(v)
        if self.rotated:
            if rotation is None:
                raise BadMessage(
                    'no_orientation',
                    f'{self.cfg.topic}: no orientation from '
                    f'{self.cfg.rotate_by} yet to rotate it into the world frame',
                )
            vals = v[self._vector_cols]
            self._check(vals, self._vector_fields)
            sel = self._select
            z = (rotation @ vals)[sel]
            R = (rotation @ R @ rotation.T)[np.ix_(sel, sel)]
            return z, R
        if self._plain:
            z = v[self._cols]
        else:
            z = v[np.maximum(self._cols, 0)]
            for i, q0, k in self._angles:
                z[i] = quaternion_to_rpy(*_quat(v[q0 : q0 + 4]))[k]
        self._check(z, self.cfg.fields)
        return z, R

    def raw_layout(self) -> tuple[np.ndarray, np.ndarray, bool, tuple[int, int]]:
        """For a :attr:`batchable` stream read by compiled code: (the fields' columns in the values,
        the configured R (zeros with noise: message), whether R comes from the message, the values'
        columns lo .. hi of its covariance block(s))."""
        if self._cov_cols is None:
            return self._cols, np.ascontiguousarray(self._R, float), False, (0, 0)
        m = self._cov_m
        return self._cols, np.zeros((m, m)), True, self._cov_block

    def last_covariance(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The message covariance last read and checked: (its block of the values, R), or None."""
        if self._last_key is None:
            return None
        return np.frombuffer(self._last_key, np.float64), self._last_R

    @property
    def batchable(self) -> bool:
        """Whether :meth:`read_many` reads this stream (not rotated, no angle from a quaternion)."""
        return not self.rotated and self._plain

    def read_many(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`read` of K messages' values (K, V) at once, for a :attr:`batchable` stream: Z (K, m),
        R (1, m, m) when one R serves all of them, else (K, m, m), and ok (K,): the messages that pass
        :meth:`read`'s checks with these Z and R (give the others to :meth:`read`)."""
        K = values.shape[0]
        Z = np.ascontiguousarray(values[:, self._cols])  # the kernel's layout (C)
        ok = (np.abs(Z) <= MAX_ABS_VALUE).all(axis=1)
        if self._cov_cols is None:
            return Z, np.ascontiguousarray(self._R)[None], ok
        m = self._cov_m
        Rs = np.ascontiguousarray(values[:, self._cov_cols].reshape(K, m, m))
        if self._cov_zero.any():
            Rs[:, self._cov_zero.reshape(m, m)] = 0.0
        if K and (Rs == Rs[0]).all():
            try:
                self.covariance(values[0])
            except BadMessage:
                return Z, Rs, np.zeros(K, np.bool_)
            return Z, np.ascontiguousarray(Rs[:1]), ok
        good = np.ones(K, np.bool_)
        for k in range(K):
            try:
                self.covariance(values[k])
            except BadMessage:
                good[k] = False
        return Z, Rs, ok & good

    def noise_rows(self, rotation: np.ndarray) -> np.ndarray:
        """rotate_by: the rows G of the rotation that give the fields, so that R = G R_body Gᵀ."""
        rows: np.ndarray = rotation[self._select]
        return rows

    def _check(self, vals: np.ndarray, fields: Sequence[str]) -> None:
        """Every value finite and at most MAX_ABS_VALUE in magnitude (NaN fails the comparison)."""
        if (np.abs(vals) <= MAX_ABS_VALUE).all():
            return
        bad = [f for f, v in zip(fields, vals.tolist()) if not math.isfinite(v)]
        if bad:
            raise BadMessage('not_finite', f'{self.cfg.topic}: fields {bad} are NaN or Inf')
        big = float(np.abs(vals).max())
        raise BadMessage(
            'absurd_value', f'{self.cfg.topic}: |value| {big:.3g} exceeds {MAX_ABS_VALUE:g}'
        )


def _quat(q: np.ndarray) -> tuple[float, float, float, float]:
    x, y, z, w = (float(c) for c in q)
    vals = (x, y, z, w)
    if not all(math.isfinite(c) for c in vals) or abs(sum(c * c for c in vals) - 1.0) > 1e-3:
        raise BadMessage(
            'bad_orientation', f'orientation quaternion {vals} is not a finite unit quaternion'
        )
    return vals


def check_covariance(R: np.ndarray, topic: str, fields: Sequence[str]) -> None:
    """BadMessage unless a message's covariance R is finite, of sane variances, symmetric and positive
    definite."""
    if not np.isfinite(R).all():
        raise BadMessage('bad_covariance', f'{topic}: covariance has NaN or Inf')
    absurd = absurd_variances(R)
    if absurd is not None:
        raise BadMessage('absurd_covariance', f'{topic}: covariance of {list(fields)}: {absurd}')
    if np.abs(R - R.T).max() > 1e-9 * np.abs(R).max():
        raise BadMessage('bad_covariance', f'{topic}: covariance is not symmetric')
    try:
        np.linalg.cholesky(R)
    except np.linalg.LinAlgError:
        raise BadMessage(
            'bad_covariance',
            f'{topic}: covariance of {list(fields)} is '
            f'not positive definite (diagonal {np.diag(R).tolist()})',
        ) from None


class NavSatReader:
    """A sensor_msgs/msg/NavSatFix stream -> (z, R) of ``position.x/y/z`` in the local world frame.

    The fix (WGS-84 latitude, longitude in degrees, altitude in metres) goes to east-north-up about the
    datum (``measurement.<name>.datum``, or the first good fix) with pymap3d.geodetic2enu, then into the
    world frame: p = Rz(−yaw_offset) p_enu, the world frame's x axis being where the IMU's heading is zero
    (``yaw_offset``: the IMU's yaw when facing east is −yaw_offset; robot_localization's navsat_transform
    has the same parameter).  The antenna's vertical lever arm is subtracted from z (the vehicle is
    taken as level); the horizontal one is a term of the measurement rows (params: ``x + antenna_x_<name>``).

    The covariance (noise: message) by ``position_covariance_type``: KNOWN and APPROXIMATED the full 3×3
    (ENU), DIAGONAL_KNOWN its diagonal, UNKNOWN rejected as ``no_covariance``; rotated like p.
    A fix with ``status.status`` < 0 (STATUS_NO_FIX) is rejected as ``no_fix``."""

    def __init__(self, cfg: Any):
        self.cfg = cfg
        self.angle = np.zeros(len(cfg.fields), bool)
        self.rotated = False
        self._select = np.array(['xyz'.index(f.rsplit('.', 1)[1]) for f in cfg.fields])
        col = message_type(cfg.type).value_index()  # the columns its declaration gives
        self._status, self._cov_type = col['status.status'], col['position_covariance_type']
        self._fix = np.array([col['latitude'], col['longitude'], col['altitude']])
        self._cov = col['position_covariance']
        self.datum: tuple[float, float, float] | None = (
            (float(cfg.datum[0]), float(cfg.datum[1]), float(cfg.datum[2])) if cfg.datum else None
        )
        c, s = math.cos(-cfg.yaw_offset), math.sin(-cfg.yaw_offset)
        self._rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        self._lever_z = float(cfg.lever_arm[2]) if cfg.lever_arm else 0.0
        self._R: np.ndarray | None = None
        if cfg.noise == 'variances':
            self._R = np.diag(np.asarray(cfg.variances, float))
        elif cfg.noise == 'matrix':
            self._R = np.asarray(cfg.matrix, float)

    def read(
        self, v: np.ndarray, rotation: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """values (io.cdr layout of NavSatFix) -> (z, R); raises BadMessage ('no_fix', ...)."""
        topic = self.cfg.topic
        status = v[self._status]
        if not status >= 0:
            raise BadMessage('no_fix', f'{topic}: status {int(status)} < 0 (no fix)')
        lat, lon, alt = (float(c) for c in v[self._fix])
        if not (math.isfinite(lat) and math.isfinite(lon) and math.isfinite(alt)):
            raise BadMessage(
                'not_finite', f'{topic}: latitude, longitude or altitude is NaN or Inf'
            )
        if abs(lat) > 90.0 or abs(lon) > 180.0 or abs(alt) > 1e8:
            raise BadMessage(
                'absurd_value',
                f'{topic}: fix ({lat}, {lon}, {alt}) is not a WGS-84 latitude, longitude, altitude',
            )
        C = self._R if self._R is not None else self._message_covariance(v)
        if self.datum is None:
            self.datum = (lat, lon, alt)
        e, n, u = pymap3d.geodetic2enu(lat, lon, alt, *self.datum)
        p = self._rotation @ np.array([float(e), float(n), float(u) - self._lever_z])
        sel = self._select
        if self._R is not None:
            return p[sel], C  # configured per field, in the world frame
        C = self._rotation @ C @ self._rotation.T
        return p[sel], C[np.ix_(sel, sel)]

    def _message_covariance(self, v: np.ndarray) -> np.ndarray:
        kind = int(v[self._cov_type])
        C = np.array(v[self._cov : self._cov + 9], float).reshape(3, 3)
        if kind == COVARIANCE_TYPE_UNKNOWN:
            raise BadMessage(
                'no_covariance',
                f'{self.cfg.topic}: position_covariance_type is UNKNOWN; set '
                f'measurement.{self.cfg.name}.noise to variances',
            )
        if kind == COVARIANCE_TYPE_DIAGONAL_KNOWN:
            C = np.diag(np.diag(C))
        elif kind not in (COVARIANCE_TYPE_APPROXIMATED, COVARIANCE_TYPE_KNOWN):
            raise BadMessage(
                'bad_covariance', f'{self.cfg.topic}: position_covariance_type {kind} is unknown'
            )
        check_covariance(C, self.cfg.topic, ('position.x', 'position.y', 'position.z'))
        return C


READER_CLASSES: dict[str, Callable[[Any], MeasurementReader | NavSatReader]] = {
    'fields': MeasurementReader,
    'navsat': NavSatReader,
}
"""A declared type's ``reader`` -> its class (:data:`mm_estimator.io.message_types.READERS`)."""


def make_reader(cfg: Any) -> MeasurementReader | NavSatReader:
    """The reader of one configured measurement stream (by its type's declared ``reader``)."""
    return READER_CLASSES[message_type(cfg.type).reader](cfg)
