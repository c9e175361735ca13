"""Vectorised readers: the (z, R) of many messages of one stream at once, with numpy, equal to what the
stream's reader gives message by message (:meth:`~mm_estimator.io.messages.MeasurementReader.read`,
:meth:`~mm_estimator.io.robot_localization.ImuReader.read`), for the batched replay of robot
configurations (:mod:`mm_estimator.estimator.merged`).

:func:`batch_reader` gives the vectorised read of a reader it knows, or None (that stream keeps the
general path).  ``read(values (K, V))`` -> (Z (K, m), R (K, m, m) or (1, m, m) for all, ok (K,)): ok
marks the messages that pass every check of the reader with these Z and R; the others are given to
the reader itself (which rejects them, counted and named, or reads them: e.g. an Imu without
orientation, whatever the reader does with it).

* z and its checks: the compiled rows of :func:`mm_estimator.io.member_step.read_rows` (one
  implementation with the node's compiled per-message path; its docstring gives the formulas: plain
  fields, an orientation's roll, pitch, yaw, an Imu's mounting and gravity, two_d_mode's rows);
* R: the configured one, or the message's; an Imu's R_bs C R_bsᵀ when mounted (ImuReader);
  two_d_mode's rows on the 3D states dropped, those states of variance TWO_D_VARIANCE;
* a message covariance finite, of sane variances,
  symmetric and positive definite (:func:`~mm_estimator.io.messages.check_covariance`, once per
  distinct covariance).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from mm_estimator.core.omnidirectional import TWO_D_STATES, TWO_D_VARIANCE
from mm_estimator.io.member_step import read_rows, row_spec
from mm_estimator.io.messages import BadMessage, MeasurementReader, check_covariance
from mm_estimator.io.robot_localization import ImuReader, TwoDReader

BatchRead = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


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


def _noise(reader: Any) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """The stream's R of many messages, and which pass the reader's covariance checks: the configured
    or message covariance (:func:`_covariances`), an Imu's mounted R_bs C R_bsᵀ, two_d_mode's rows."""
    inner = reader.inner if type(reader) is TwoDReader else reader

    def base(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return _covariances(inner, values)

    read = base
    if type(inner) is ImuReader and inner._mounted and inner._message_cov:
        c0, R_bs, comp = inner._c0, inner._R_bs, inner._comp

        def read(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            _, ok = base(values)
            C = values[:, c0 : c0 + 9].reshape(-1, 3, 3)
            return np.ascontiguousarray((R_bs @ C @ R_bs.T)[:, comp][:, :, comp]), ok

    if type(reader) is not TwoDReader:
        return read
    keep = np.array([i for i, s in enumerate(reader._states) if s not in TWO_D_STATES], np.int64)
    k, m = len(keep), len(keep) + len(TWO_D_STATES)

    def two_d(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        R, ok = read(values)
        R2 = np.zeros((len(R), m, m))
        R2[:, :k, :k] = R[:, keep][:, :, keep]
        for i in range(k, m):
            R2[:, i, i] = TWO_D_VARIANCE
        return R2, ok

    return two_d


def batch_reader(reader: Any) -> BatchRead | None:
    """The vectorised read of ``reader`` (module docstring), or None for a reader it does not know (a
    rotated measurement, a pose in differential or relative mode, NavSatFix, a reader with state
    between messages: those keep the general path; :func:`~mm_estimator.io.member_step.row_spec`);
    two_d_mode wraps the inner reader's."""
    spec = row_spec(reader)
    if spec is None:
        return None
    try:  # a reader whose attributes are not the ones read here (a newer reader): the general path
        noise = _noise(reader)
    except AttributeError:
        return None

    def read(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        Z, ok = read_rows(np.ascontiguousarray(values, np.float64), *spec)
        R, good = noise(values)
        return Z, R, ok & good

    return read
