"""robot_localization's ways with measurements: gravity removed from an Imu's acceleration, and its
``two_d_mode`` (every measurement carries z, roll, pitch, vz, vroll, vpitch, az = 0).

* :class:`GravityFreeReader` (``measurement.<m>.remove_gravitational_acceleration``, RL's
  ``imuN_remove_gravitational_acceleration``): z = a − R_wsᵀ (0, 0, g), g = 9.80665 m/s², R_ws the
  message's own orientation (as RL, which normalises the quaternion); the covariance is the message's
  (RL adds nothing for the orientation's uncertainty).  RL uses its filter's orientation when the
  message has none (``orientation_covariance[0] = −1``); here such a message is rejected as
  ``no_orientation``.
* :class:`TwoDReader` wraps any reader: its (z, R) through
  :func:`~mm_estimator.core.omnidirectional.force_two_d`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mm_estimator.core.omnidirectional import force_two_d
from mm_estimator.io.cdr import value_index
from mm_estimator.io.messages import BadMessage, MeasurementReader, quaternion_to_matrix

GRAVITY = 9.80665
"""RL's default ``gravitational_acceleration`` (m/s²)."""


def gravity_in_sensor(q: np.ndarray) -> np.ndarray:
    """R_wsᵀ (0, 0, g): gravity's reaction as the accelerometer at rest with orientation q = (x, y, z, w)
    reads it (R_ws the normalised quaternion's rotation)."""
    return GRAVITY * quaternion_to_matrix(*(float(c) for c in q))[2]


class GravityFreeReader(MeasurementReader):
    """An Imu's ``linear_acceleration`` fields with gravity removed (module docstring)."""

    def __init__(self, cfg: Any):
        super().__init__(cfg)
        col = value_index(cfg.type)
        self._q0 = col['orientation']
        self._ocov = col['orientation_covariance']
        self._acc = np.array([col[f] for f in cfg.fields], np.int64)
        self._axis = np.array(['xyz'.index(f.rsplit('.', 1)[1]) for f in cfg.fields], np.int64)

    @property
    def batchable(self) -> bool:
        return False

    def read(
        self, v: np.ndarray, rotation: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        z, R = super().read(v, rotation)
        if abs(float(v[self._ocov]) + 1.0) < 1e-9:
            raise BadMessage(
                'no_orientation',
                f'{self.cfg.topic}: orientation_covariance[0] is -1 (no orientation) to remove '
                'gravity with',
            )
        q = v[self._q0 : self._q0 + 4]
        n = float(np.sqrt(q @ q))
        if not math.isfinite(n) or n < 1e-6:
            raise BadMessage(
                'bad_orientation',
                f'{self.cfg.topic}: orientation {q.tolist()} is not a quaternion',
            )
        return z - gravity_in_sensor(q)[self._axis], R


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

    def read(
        self, v: np.ndarray, rotation: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        z, R = self.inner.read(v, rotation)
        _, z2, R2 = force_two_d(self._states, z, R)
        return z2, R2
