"""robot_localization's ways with measurements: gravity removed from an Imu's acceleration, and its
``two_d_mode`` (every measurement carries z, roll, pitch, vz, vroll, vpitch, az = 0).

* :class:`ImuReader`: an Imu's vectors with the sensor's mounting rotation; gravity
  (``measurement.<m>.remove_gravitational_acceleration``, RL's
  ``imuN_remove_gravitational_acceleration``): z = a − R_wsᵀ (0, 0, g), g = 9.80665 m/s², R_ws the
  message's own orientation (as RL, which normalises the quaternion); the covariance is the message's
  (RL adds nothing for the orientation's uncertainty).  A message without orientation
  (``orientation_covariance[0] = −1``) takes the filter's, as RL: :func:`filter_gravity_rows` marks its
  rows and the estimator subtracts, when it applies the measurement, g_b = R_wbᵀ (0, 0, g) =
  g (−sin p, sin r cos p, cos r cos p) in the body frame, r and p the fused roll and pitch just before
  the step (:func:`gravity_in_body`; R_ws = R_wb R_bs, so that R_bs (a_s − R_wsᵀ g e_z) = R_bs a_s − g_b).
* :class:`TwoDReader` wraps any reader: its (z, R) through
  :func:`~mm_estimator.core.omnidirectional.force_two_d`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mm_estimator.core.omnidirectional import force_two_d
from mm_estimator.io.message_types import message_type
from mm_estimator.io.messages import (
    ANGLES,
    BadMessage,
    MeasurementReader,
    quaternion_to_matrix,
    rpy_to_matrix,
)

GRAVITY = 9.80665
"""RL's default ``gravitational_acceleration`` (m/s²)."""


def gravity_in_sensor(q: np.ndarray) -> np.ndarray:
    """R_wsᵀ (0, 0, g): gravity's reaction as the accelerometer at rest with orientation q = (x, y, z, w)
    reads it (R_ws the normalised quaternion's rotation)."""
    return GRAVITY * quaternion_to_matrix(*(float(c) for c in q))[2]


class ImuReader(MeasurementReader):
    """An Imu measurement of one of its vectors (``orientation.roll/pitch/yaw``, ``angular_velocity``,
    ``linear_acceleration``) in the body frame: with the sensor's mounting R_bs
    (``measurement.<m>.mounting_rpy``, the static rotation body -> sensor) the orientation is
    R_wb = R_ws R_bsᵀ, a vector u_b = R_bs u_s, a message covariance R_bs C R_bsᵀ; for
    ``linear_acceleration`` with ``remove_gravitational_acceleration``, gravity is removed in the sensor
    frame first (module docstring)."""

    def __init__(self, cfg: Any):
        super().__init__(cfg)
        col = message_type(cfg.type).value_index()
        self._vector = cfg.fields[0].rsplit('.', 1)[0]
        self._comp = np.array(
            [
                (ANGLES if self._vector == 'orientation' else 'xyz').index(f.rsplit('.', 1)[1])
                for f in cfg.fields
            ],
            np.int64,
        )
        self._q0 = col['orientation']
        self._ocov = col['orientation_covariance']
        self._v0 = col[self._vector]
        self._c0 = col[self._vector + '_covariance']
        self._R_bs = rpy_to_matrix(*cfg.mounting_rpy)
        self._mounted = bool(np.any(np.asarray(cfg.mounting_rpy) != 0.0))
        self._gravity = bool(cfg.remove_gravity)
        self._message_cov = cfg.noise == 'message'

    @property
    def batchable(self) -> bool:
        return False

    def _orientation(self, v: np.ndarray) -> np.ndarray:
        q = v[self._q0 : self._q0 + 4]
        n = float(np.sqrt(q @ q))
        if not math.isfinite(n) or n < 1e-6:
            raise BadMessage(
                'bad_orientation',
                f'{self.cfg.topic}: orientation {q.tolist()} is not a quaternion',
            )
        return quaternion_to_matrix(*(float(c) for c in q))  # normalised, as RL

    def read(
        self, v: np.ndarray, rotation: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        z, R = super().read(v, rotation)  # the checks of every reader
        if self._vector == 'orientation':
            full = np.array(matrix_to_rpy(self._orientation(v) @ self._R_bs.T))
        else:
            full = np.array(v[self._v0 : self._v0 + 3], float)
            if self._gravity and not self.without_orientation(v):  # else: the filter's, later
                full -= GRAVITY * self._orientation(v)[2]
            full = self._R_bs @ full
        if self._mounted and self._message_cov:
            C = np.array(v[self._c0 : self._c0 + 9], float).reshape(3, 3)
            R = (self._R_bs @ C @ self._R_bs.T)[np.ix_(self._comp, self._comp)]
        return full[self._comp], R

    def without_orientation(self, v: np.ndarray) -> bool:
        """The message has no orientation (``orientation_covariance[0] = −1``, sensor_msgs/Imu)."""
        return abs(float(v[self._ocov]) + 1.0) < 1e-9

    def filter_gravity_axes(self, v: np.ndarray) -> np.ndarray | None:
        """Per row of z, the body axis (0, 1, 2) whose gravity the estimator removes with the
        filter's orientation (:func:`gravity_in_body`), for an acceleration with
        ``remove_gravitational_acceleration`` in a message without orientation; else None."""
        if self._vector != 'linear_acceleration' or not self._gravity:
            return None
        return self._comp if self.without_orientation(v) else None


GravityFreeReader = ImuReader


def gravity_in_body(roll: float, pitch: float) -> np.ndarray:
    """g_b = R_wbᵀ (0, 0, g) = g (−sin p, sin r cos p, cos r cos p): gravity's reaction in the body
    frame of roll r, pitch p (R_wb = Rz(yaw) Ry(p) Rx(r); yaw does not enter)."""
    cp = math.cos(pitch)
    return GRAVITY * np.array([-math.sin(pitch), math.sin(roll) * cp, math.cos(roll) * cp])


def filter_gravity_rows(reader: Any, v: np.ndarray) -> np.ndarray | None:
    """For a message that needs the filter's orientation to remove gravity (RL: an Imu without
    orientation, ``remove_gravitational_acceleration``): per row of the reader's z, the body axis of
    :func:`gravity_in_body` to subtract (−1: none, as a row of :class:`TwoDReader` forced to 0); else
    None."""
    inner = reader.inner if isinstance(reader, TwoDReader) else reader
    if not isinstance(inner, ImuReader):
        return None
    axes = inner.filter_gravity_axes(v)
    if axes is None or not isinstance(reader, TwoDReader):
        return axes
    return reader.rows(axes)


def remove_filter_gravity(
    z: np.ndarray, axes: np.ndarray, roll: float, pitch: float
) -> np.ndarray:
    """z − g_b[axes] on the rows with an axis (:func:`filter_gravity_rows`, :func:`gravity_in_body`)."""
    g = gravity_in_body(roll, pitch)
    out = np.array(z, float)
    rows = axes >= 0
    out[rows] -= g[axes[rows]]
    return out


def rl_reader(cfg: Any) -> Any:
    """The reader of a measurement with one of robot_localization's ways (a pose mode, an Imu's
    mounting or gravity removal), or None for the ordinary readers: a pose mode first (an Imu's
    orientation in differential or relative mode, with its mounting, is a :class:`PoseModeReader`)."""
    if cfg.differential or cfg.relative:
        return PoseModeReader(cfg)
    if cfg.remove_gravity or any(cfg.mounting_rpy):
        return ImuReader(cfg)
    return None


class TwoDReader:
    """Any reader's measurement in RL's two_d_mode: its rows on the 3D states replaced by zeros
    (:func:`~mm_estimator.core.omnidirectional.force_two_d`); ``states`` the rows' states."""

    rotated = False
    batchable = False

    def __init__(self, inner: Any, states: tuple[str, ...]):
        self.inner = inner
        self.cfg = inner.cfg
        self._states = states
        self.states, _, _ = force_two_d(states, np.zeros(len(states)), np.eye(len(states)))
        self.angle = np.array([s in ('roll', 'pitch', 'yaw') for s in self.states])

    def set_stamp(self, t_ns: int) -> None:
        if hasattr(self.inner, 'set_stamp'):
            self.inner.set_stamp(t_ns)

    def read(
        self, v: np.ndarray, rotation: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        z, R = self.inner.read(v, rotation)
        _, z2, R2 = force_two_d(self._states, z, R)
        return z2, R2

    def rows(self, per_row: np.ndarray) -> np.ndarray:
        """A per-row integer tag of the inner reader's z carried to this reader's rows (−1 on the
        rows forced to 0)."""
        _, tagged, _ = force_two_d(
            self._states, np.asarray(per_row, float) + 1.0, np.eye(len(per_row))
        )
        return np.rint(tagged).astype(np.int64) - 1


def matrix_to_rpy(R: np.ndarray) -> tuple[float, float, float]:
    """Roll, pitch, yaw (Z-Y-X, as tf2's getRPY) of a rotation matrix."""
    pitch = -math.asin(max(-1.0, min(1.0, float(R[2, 0]))))
    return (
        math.atan2(float(R[2, 1]), float(R[2, 2])),
        pitch,
        math.atan2(float(R[1, 0]), float(R[0, 0])),
    )


_POSE_INDEX = {'position.x': 0, 'position.y': 1, 'position.z': 2, 'orientation.roll': 3,
               'orientation.pitch': 4, 'orientation.yaw': 5}  # fmt: skip


class PoseModeReader(MeasurementReader):
    """A pose source in RL's ``differential`` or ``relative`` mode (``measurement.<m>.differential`` /
    ``.relative``); the pose is T = (p, R_wb) of the message.

    * relative: T' = T₀⁻¹ T, T₀ the first message's pose: p' = R₀ᵀ (p − p₀), R' = R₀ᵀ R; the covariance
      the message's (RL rotates it by the target frame's rotation only: the identity here).
    * differential: consecutive poses T_{k−1}, T_k turned into the body velocity of the delta
      Δ = T_{k−1}⁻¹ T_k over dt = t_k − t_{k−1}: v = R_{k−1}ᵀ (p_k − p_{k−1}) / dt, ω = rpy(R_{k−1}ᵀ R_k) / dt,
      measuring ``vx .. vyaw`` where the pose fields are ``x .. yaw``, with RL's covariance
      (C_k + C_{k−1}) dt.  The first message gives none (rejected as ``differential_first``), a
      non-increasing stamp neither (``differential_dt``).
    * an Imu's orientation (RL's ``imuN_differential`` / ``imuN_relative``): the pose is (0, R_wb),
      R_wb = R_ws R_bsᵀ with the mounting (``mounting_rpy``), its covariance R_bs C R_bsᵀ; differential
      gives the body rates ω = rpy(R_{k−1}ᵀ R_k)/dt (``vroll .. vyaw``) with (C_k + C_{k−1}) dt.  A
      message without orientation (``orientation_covariance[0] = −1``) is ``no_orientation`` (RL ignores
      its orientation) and leaves the previous pose as it was.
    """

    def __init__(self, cfg: Any):
        super().__init__(cfg)
        col = message_type(cfg.type).value_index()
        vector = cfg.fields[0].rsplit('.', 1)[0]
        prefix = (
            vector[: -len('orientation')]
            if vector.endswith('orientation')
            else vector[: -len('position')]
        )
        self._p0 = col.get(prefix + 'position', -1)
        self._q0 = col[prefix + 'orientation']
        self._sel = np.array([_POSE_INDEX[f[len(prefix) :]] for f in cfg.fields], np.int64)
        self.differential = bool(cfg.differential)
        if self.differential:
            self.angle = np.zeros(len(cfg.fields), bool)
        self._imu = cfg.type == 'sensor_msgs/msg/Imu'
        if self._imu:
            self._ocov = col['orientation_covariance']
            self._R_bs = rpy_to_matrix(*cfg.mounting_rpy)
            self._mounted = bool(np.any(np.asarray(cfg.mounting_rpy) != 0.0))
        self._first: tuple[np.ndarray, np.ndarray] | None = None
        self._prev: tuple[np.ndarray, np.ndarray, np.ndarray, int] | None = None
        self.t_ns = 0

    @property
    def batchable(self) -> bool:
        return False

    def set_stamp(self, t_ns: int) -> None:
        """The stamp of the message read next (differential mode's dt)."""
        self.t_ns = int(t_ns)

    def _pose(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = v[self._q0 : self._q0 + 4]
        if not np.isfinite(q).all() or abs(float(q @ q) - 1.0) > 1e-3:
            raise BadMessage(
                'bad_orientation',
                f'{self.cfg.topic}: orientation {q.tolist()} is not a unit quaternion',
            )
        p = np.array(v[self._p0 : self._p0 + 3], float) if self._p0 >= 0 else np.zeros(3)
        self._check(p, ('position.x', 'position.y', 'position.z'))
        Rm = quaternion_to_matrix(*(float(c) for c in q))
        return p, Rm @ self._R_bs.T if self._imu and self._mounted else Rm

    def _imu_covariance(self, v: np.ndarray) -> np.ndarray:
        """An Imu orientation's covariance: the message's (checked), with the mounting R_bs C R_bsᵀ."""
        if abs(float(v[self._ocov]) + 1.0) < 1e-9:
            raise BadMessage(
                'no_orientation',
                f'{self.cfg.topic}: orientation_covariance[0] is -1 (the message has no orientation)',
            )
        C = self.covariance(v).copy()
        if self._mounted and self.cfg.noise == 'message':
            full = np.array(v[self._ocov : self._ocov + 9], float).reshape(3, 3)
            rows = self._sel - 3
            C = (self._R_bs @ full @ self._R_bs.T)[np.ix_(rows, rows)]
        return C

    def read(
        self, v: np.ndarray, rotation: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        C = self._imu_covariance(v) if self._imu else self.covariance(v).copy()
        p, Rm = self._pose(v)
        if not self.differential:  # relative
            if self._first is None:
                self._first = (p, Rm)
            p0, R0 = self._first
            full = np.concatenate((R0.T @ (p - p0), matrix_to_rpy(R0.T @ Rm)))
            return full[self._sel], C
        prev, t = self._prev, self.t_ns
        self._prev = (p, Rm, C, t)
        if prev is None:
            raise BadMessage(
                'differential_first',
                f'{self.cfg.topic}: the first pose of a differential source gives no velocity',
            )
        pp, Rp, Cp, tp = prev
        dt = (t - tp) * 1e-9
        if not dt > 0:
            raise BadMessage(
                'differential_dt',
                f'{self.cfg.topic}: stamp not after the previous pose (dt = {dt} s)',
            )
        full = np.concatenate((Rp.T @ (p - pp), matrix_to_rpy(Rp.T @ Rm))) / dt
        return full[self._sel], (C + Cp) * dt
