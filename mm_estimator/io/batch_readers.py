"""Vectorised readers: the (z, R) of many messages of one stream at once, with numpy, equal to what the
stream's reader gives message by message (:meth:`~mm_estimator.io.messages.MeasurementReader.read`,
:meth:`~mm_estimator.io.robot_localization.ImuReader.read`), for the batched replay of robot
configurations (:mod:`mm_estimator.estimator.merged`).

:func:`batch_reader` gives the vectorised read of a reader it knows, or None (that stream keeps the
general path).  ``read(values (K, V))`` -> (Z (K, m), R (K, m, m) or (1, m, m) for all, ok (K,)): ok
marks the messages that pass every check of the reader with these Z and R; the others are given to
the reader itself (which rejects them, counted and named, or reads them: e.g. an Imu without
orientation, whatever the reader does with it).

* plain fields: z = v[cols];  an orientation's roll, pitch, yaw: Z-Y-X Euler angles of the unit
  quaternion (|q|² within 1e-3 of 1, else the reader's bad_orientation);
* Imu (:class:`~mm_estimator.io.robot_localization.ImuReader`): R_wb = R_ws R_bsᵀ (mounting R_bs) and
  its roll, pitch, yaw;  u_b = R_bs u_s;  gravity removed: a − R_wsᵀ (0, 0, g), R_ws the normalised
  quaternion's rotation;  a message covariance R_bs C R_bsᵀ when mounted;
* every value finite and |z_i| <= MAX_ABS_VALUE; a message covariance finite, of sane variances,
  symmetric and positive definite (:func:`~mm_estimator.io.messages.check_covariance`, once per
  distinct covariance).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from mm_estimator.core.omnidirectional import TWO_D_STATES, TWO_D_VARIANCE
from mm_estimator.io.messages import (
    MAX_ABS_VALUE,
    BadMessage,
    MeasurementReader,
    check_covariance,
)
from mm_estimator.io.robot_localization import GRAVITY, ImuReader, TwoDReader

BatchRead = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


def quaternion_matrices(q: np.ndarray) -> np.ndarray:
    """(K, 3, 3) rotation matrices of the quaternions q (K, 4) = (x, y, z, w), normalised first
    (:func:`~mm_estimator.io.messages.quaternion_to_matrix`, row by row)."""
    n = np.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2] + q[:, 3] * q[:, 3])
    with np.errstate(invalid='ignore', divide='ignore'):
        x, y, z, w = (q[:, i] / n for i in range(4))
    out = np.empty((len(q), 3, 3))
    out[:, 0, 0] = 1 - 2 * (y * y + z * z)
    out[:, 0, 1] = 2 * (x * y - z * w)
    out[:, 0, 2] = 2 * (x * z + y * w)
    out[:, 1, 0] = 2 * (x * y + z * w)
    out[:, 1, 1] = 1 - 2 * (x * x + z * z)
    out[:, 1, 2] = 2 * (y * z - x * w)
    out[:, 2, 0] = 2 * (x * z - y * w)
    out[:, 2, 1] = 2 * (y * z + x * w)
    out[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def matrices_rpy(Rm: np.ndarray) -> np.ndarray:
    """(K, 3) roll, pitch, yaw (Z-Y-X, :func:`~mm_estimator.io.robot_localization.matrix_to_rpy`)."""
    return np.stack(
        (
            np.arctan2(Rm[:, 2, 1], Rm[:, 2, 2]),
            -np.arcsin(np.clip(Rm[:, 2, 0], -1.0, 1.0)),
            np.arctan2(Rm[:, 1, 0], Rm[:, 0, 0]),
        ),
        axis=1,
    )


def quaternions_rpy(q: np.ndarray) -> np.ndarray:
    """(K, 3) roll, pitch, yaw of unit quaternions (:func:`~mm_estimator.io.messages.quaternion_to_rpy`)."""
    x, y, z, w = (q[:, i] for i in range(4))
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    sp = np.clip(2.0 * (w * y - z * x), -1.0, 1.0)
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack((roll, np.arcsin(sp), yaw), axis=1)


def unit_quaternions(q: np.ndarray) -> np.ndarray:
    """(K,) whether each quaternion is finite with |q|² within 1e-3 of 1 (the readers' check)."""
    with np.errstate(invalid='ignore'):
        return np.isfinite(q).all(axis=1) & (np.abs((q * q).sum(axis=1) - 1.0) <= 1e-3)


def _covariances(reader: MeasurementReader, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The message covariances R (K, m, m) or (1, m, m) of a reader with noise: message, and which
    pass :func:`check_covariance` (each distinct one checked once); the configured R (1, m, m) else."""
    K = values.shape[0]
    if reader._cov_cols is None:
        return np.ascontiguousarray(reader._R, float)[None], np.ones(K, np.bool_)
    m = reader._cov_m
    Rs = np.ascontiguousarray(values[:, reader._cov_cols].reshape(K, m, m))
    if reader._cov_zero.any():
        Rs[:, reader._cov_zero.reshape(m, m)] = 0.0
    flat = Rs.reshape(K, m * m)
    if K and (flat == flat[0]).all():
        distinct, inverse = flat[:1], np.zeros(K, np.int64)
    else:
        distinct, inverse = np.unique(flat, axis=0, return_inverse=True)
        inverse = inverse.ravel()
    good = np.empty(len(distinct), np.bool_)
    for i, R in enumerate(distinct):
        try:
            check_covariance(R.reshape(m, m), reader.cfg.topic, reader.cfg.fields)
            good[i] = True
        except BadMessage:
            good[i] = False
    if len(distinct) == 1 and K:
        return Rs[:1], np.full(K, bool(good[0]))
    return Rs, good[inverse]


def _fields_reader(reader: MeasurementReader) -> BatchRead:
    """A plain (not rotated) reader of fields, and roll, pitch, yaw of a quaternion."""
    cols = np.maximum(reader._cols, 0)
    angles = list(reader._angles)

    def read(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        Z = np.ascontiguousarray(values[:, cols])
        R, ok = _covariances(reader, values)
        for q0 in sorted({q0 for _, q0, _ in angles}):
            q = values[:, q0 : q0 + 4]
            ok &= unit_quaternions(q)
            rpy = quaternions_rpy(q)
            for i, q1, k in angles:
                if q1 == q0:
                    Z[:, i] = rpy[:, k]
        with np.errstate(invalid='ignore'):
            ok &= (np.abs(Z) <= MAX_ABS_VALUE).all(axis=1)
        return Z, R, ok

    return read


def _imu_reader(reader: ImuReader) -> BatchRead:
    """:meth:`ImuReader.read`: the base reader's checks, then its vector in the body frame."""
    base = _fields_reader(reader)
    q0, ocov, v0, c0 = reader._q0, reader._ocov, reader._v0, reader._c0
    R_bs, comp = reader._R_bs, reader._comp
    orientation = reader._vector == 'orientation'
    gravity, mounted_cov = reader._gravity, reader._mounted and reader._message_cov

    def read(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        _, R, ok = base(values)
        q = values[:, q0 : q0 + 4]
        if orientation:
            full = matrices_rpy(quaternion_matrices(q) @ R_bs.T)
        else:
            full = np.array(values[:, v0 : v0 + 3], float)
            if gravity:
                with np.errstate(invalid='ignore'):
                    norm = np.sqrt((q * q).sum(axis=1))
                    ok &= np.abs(values[:, ocov] + 1.0) >= 1e-9  # no orientation: the reader's
                    ok &= np.isfinite(norm) & (norm >= 1e-6)
                full -= GRAVITY * quaternion_matrices(q)[:, 2, :]
            full = full @ R_bs.T
        if mounted_cov:
            C = values[:, c0 : c0 + 9].reshape(-1, 3, 3)
            R = np.ascontiguousarray((R_bs @ C @ R_bs.T)[:, comp][:, :, comp])
        Z = np.ascontiguousarray(full[:, comp])
        with np.errstate(invalid='ignore'):
            ok &= np.isfinite(Z).all(axis=1)
        return Z, R, ok

    return read


def _two_d_reader(reader: TwoDReader, inner: BatchRead) -> BatchRead:
    """RL's two_d_mode (:func:`~mm_estimator.core.omnidirectional.force_two_d`): the inner rows on the
    3D states dropped, those states measured as 0 with variance TWO_D_VARIANCE, uncorrelated."""
    keep = np.array([i for i, s in enumerate(reader._states) if s not in TWO_D_STATES], np.int64)
    k, m = len(keep), len(keep) + len(TWO_D_STATES)

    def read(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        Z, R, ok = inner(values)
        Z2 = np.zeros((len(Z), m))
        Z2[:, :k] = Z[:, keep]
        R2 = np.zeros((len(R), m, m))
        R2[:, :k, :k] = R[:, keep][:, :, keep]
        for i in range(k, m):
            R2[:, i, i] = TWO_D_VARIANCE
        return Z2, R2, ok

    return read


def batch_reader(reader: Any) -> BatchRead | None:
    """The vectorised read of ``reader`` (module docstring), or None for a reader it does not know (a
    rotated measurement, a pose in differential or relative mode, NavSatFix, a reader with state
    between messages: those keep the general path); two_d_mode wraps the inner reader's."""
    if type(reader) is TwoDReader:
        inner = batch_reader(reader.inner)
        return None if inner is None else _two_d_reader(reader, inner)
    if hasattr(reader, 'set_stamp') or getattr(reader, 'differential', False):
        return None
    try:  # a reader whose attributes are not the ones read here (a newer reader): the general path
        if type(reader) is ImuReader:
            return _imu_reader(reader)
        if type(reader) is MeasurementReader and not reader.rotated:
            return _fields_reader(reader)
    except AttributeError:
        return None
    return None
