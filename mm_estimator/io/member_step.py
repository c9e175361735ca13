"""One serialised message of a topic through a bank of EKF members in one compiled call
(:func:`member_message`): the node's per-message path of robot configurations.

The raw CDR bytes are decoded (:func:`~mm_estimator.io.cdr.decode_into`), every stream of the topic
reads its row z (:func:`read_row`, the formulas of the streams' readers, which the vectorised readers
of :mod:`mm_estimator.io.batch_readers` use too), the checks of the readers and of the estimator are
made (stamp, frame, finite and in range, unit quaternion, the noise), and the rows are stepped by
:func:`~mm_estimator.core.member_run.run_rows` (:func:`~mm_estimator.core.ekf_kernel.bank_step` per
row, the numbers of the general path), all inside one numba function.  Python keeps the counters and
the results (:class:`MemberStep`).

It handles the usual case only: whenever anything is unusual — a message that does not decode, a zero
stamp, a wrong frame, a value out of range or not finite, a quaternion that is not a unit one, a
message covariance other than the last one the stream's reader checked, an Imu without orientation
whose gravity is removed with the filter's, a stamp before the last processed one, a first row that
is not UPDATED — it returns :data:`SLOW` having changed nothing, and the caller gives the message to
the general path, which counts and reports it as it always does.  A row after the first that is not
UPDATED stops the run there (:data:`PARTIAL`): the rows before it are committed, the others are given
to the general path as the measurements the readers would give.

Row reading (:func:`read_row`, per stream, by its spec row, :data:`O_WANT`):

* plain fields z_i = v[cols_i]; an orientation's roll, pitch, yaw the Z-Y-X Euler angles of the
  quaternion q = (x, y, z, w) (finite, |q|² within 1e-3 of 1);
* Imu (:class:`~mm_estimator.io.robot_localization.ImuReader`, mounting R_bs): orientation
  rpy(R(q̂) R_bsᵀ); a vector u_b = R_bs (u_s − g R(q̂)ᵀ e_z) (gravity removed: |q| finite and
  >= 1e-6, and the message has an orientation), else u_b = R_bs u_s;  the selected components;
* two_d_mode: the rows on the 3D states dropped (``keep``), then zeros for those states;
* every |z_i| <= MAX_ABS_VALUE (NaN fails).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from typing import Any

import numpy as np
from numba import njit

from mm_estimator.core.ekf_kernel import view2
from mm_estimator.core.kernel import UPDATED, out_size
from mm_estimator.core.member_run import run_rows
from mm_estimator.core.omnidirectional import TWO_D_STATES
from mm_estimator.io.cdr import OK, decode_into, tables
from mm_estimator.io.messages import MAX_ABS_VALUE, BadMessage, MeasurementReader
from mm_estimator.io.robot_localization import GRAVITY, ImuReader, TwoDReader

FAST, PARTIAL, SLOW = 0, 1, 2
"""member_message's result: every row stepped; the first ``count`` rows stepped, the next one not
UPDATED; nothing changed (give the message to the general path)."""

FIELDS, IMU = 0, 1
"""Reader kinds of :func:`read_row`."""

SPEC = (
    'kind', 'm_in', 'm_out', 'q0', 'ocov', 'v0', 'orientation', 'gravity', 'angles', 'keep',
    'frame', 'child', 'cov_lo', 'cov_hi', 'gid', 'cached', 'block_at',
)  # fmt: skip
"""The integer fields that open a stream's spec row (:func:`row_spec`), in this order."""
(KIND, M_IN, M_OUT, Q0, OCOV, V0, ORIENT, GRAV, NANG, NKEEP, FRAME, CHILD, COV_LO, COV_HI, GID,
 CACHED, BLOCK_AT) = range(len(SPEC))  # fmt: skip
WIDTH = 16
"""Rows a stream may have (an Odometry's 12, two_d_mode's added zeros)."""
O_COLS = len(SPEC)
O_ANG = O_COLS + WIDTH
O_COMP = O_ANG + 3 * WIDTH
O_KEEP = O_COMP + WIDTH
O_WANT = O_KEEP + WIDTH
"""A spec row (int64): the fields of SPEC, then the fields' columns (WIDTH), the angles (WIDTH
triples: row, quaternion's column, 0/1/2 for roll/pitch/yaw), the Imu's components (WIDTH), two_d_mode's
kept rows (WIDTH), then the frame_id's bytes.  Its float row: R_bs (9, row-major), then the noise R
(m_out², row-major) and, from ``block_at``, the covariance block it serves."""
F_R = 9


@njit(cache=True)
def quaternion_matrix(x: float, y: float, z: float, w: float, out: np.ndarray) -> None:
    """out (3, 3) = R(q̂), the rotation of the normalised quaternion q̂ = q / |q|
    (:func:`~mm_estimator.io.messages.quaternion_to_matrix`)."""
    n = np.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    out[0, 0] = 1 - 2 * (y * y + z * z)
    out[0, 1] = 2 * (x * y - z * w)
    out[0, 2] = 2 * (x * z + y * w)
    out[1, 0] = 2 * (x * y + z * w)
    out[1, 1] = 1 - 2 * (x * x + z * z)
    out[1, 2] = 2 * (y * z - x * w)
    out[2, 0] = 2 * (x * z - y * w)
    out[2, 1] = 2 * (y * z + x * w)
    out[2, 2] = 1 - 2 * (x * x + y * y)


@njit(cache=True)
def quaternion_angle(x: float, y: float, z: float, w: float, k: int) -> float:
    """Roll (k = 0), pitch (1) or yaw (2), Z-Y-X, of a unit quaternion
    (:func:`~mm_estimator.io.messages.quaternion_to_rpy`)."""
    if k == 0:
        return np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    if k == 1:
        return np.arcsin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


@njit(cache=True)
def read_row(v: np.ndarray, spec: np.ndarray, fspec: np.ndarray, z: np.ndarray) -> bool:
    """One stream's z (module docstring) of a message's values v into z[:m_out], by its spec row and
    float row (:data:`O_WANT`); False when a check fails or the row needs the general path (then z is
    to be ignored)."""
    m = spec[M_IN]
    # one allocation: base (m), R(q̂) (9), the Imu's vector (3), u (3), inner (m)
    ws = np.empty(2 * m + 15)
    base = ws[:m]
    for i in range(m):
        base[i] = v[max(spec[O_COLS + i], 0)]
    for a in range(spec[NANG]):
        i, q0, k = spec[O_ANG + 3 * a], spec[O_ANG + 3 * a + 1], spec[O_ANG + 3 * a + 2]
        x, y, qz, w = v[q0], v[q0 + 1], v[q0 + 2], v[q0 + 3]
        n2 = x * x + y * y + qz * qz + w * w
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(qz) and np.isfinite(w)):
            return False
        if not abs(n2 - 1.0) <= 1e-3:
            return False
        base[i] = quaternion_angle(x, y, qz, w, k)
    for i in range(m):
        if not abs(base[i]) <= MAX_ABS_VALUE:  # NaN fails too
            return False
    inner = base
    if spec[KIND] == IMU:
        q0 = spec[Q0]
        Rq = view2(ws, m, 3, 3)
        quaternion_matrix(v[q0], v[q0 + 1], v[q0 + 2], v[q0 + 3], Rq)
        R_bs = view2(fspec, 0, 3, 3)
        full = ws[m + 9 : m + 12]
        if spec[
            ORIENT
        ]:  # R_w = R(q̂) R_bsᵀ, its entries the angles read: R_w[i, k] = Σ_j R(q̂)[i, j] R_bs[k, j]
            r20 = Rq[2, 0] * R_bs[0, 0] + Rq[2, 1] * R_bs[0, 1] + Rq[2, 2] * R_bs[0, 2]
            r21 = Rq[2, 0] * R_bs[1, 0] + Rq[2, 1] * R_bs[1, 1] + Rq[2, 2] * R_bs[1, 2]
            r22 = Rq[2, 0] * R_bs[2, 0] + Rq[2, 1] * R_bs[2, 1] + Rq[2, 2] * R_bs[2, 2]
            r10 = Rq[1, 0] * R_bs[0, 0] + Rq[1, 1] * R_bs[0, 1] + Rq[1, 2] * R_bs[0, 2]
            r00 = Rq[0, 0] * R_bs[0, 0] + Rq[0, 1] * R_bs[0, 1] + Rq[0, 2] * R_bs[0, 2]
            full[0] = np.arctan2(r21, r22)
            full[1] = -np.arcsin(max(-1.0, min(1.0, r20)))
            full[2] = np.arctan2(r10, r00)
        else:
            u = ws[m + 12 : m + 15]
            v0 = spec[V0]
            for i in range(3):
                u[i] = v[v0 + i]
            if spec[GRAV]:
                if not abs(v[spec[OCOV]] + 1.0) >= 1e-9:  # no orientation: the filter's gravity
                    return False
                n = np.sqrt(v[q0] ** 2 + v[q0 + 1] ** 2 + v[q0 + 2] ** 2 + v[q0 + 3] ** 2)
                if not (np.isfinite(n) and n >= 1e-6):
                    return False
                for i in range(3):
                    u[i] -= GRAVITY * Rq[2, i]
            for i in range(3):
                full[i] = R_bs[i, 0] * u[0] + R_bs[i, 1] * u[1] + R_bs[i, 2] * u[2]
        inner = ws[m + 15 : 2 * m + 15]
        for i in range(m):
            inner[i] = full[spec[O_COMP + i]]
            if not np.isfinite(inner[i]):
                return False
    nk = spec[NKEEP]
    if nk < 0:  # no two_d_mode
        for i in range(m):
            z[i] = inner[i]
    else:
        for i in range(nk):
            z[i] = inner[spec[O_KEEP + i]]
        for i in range(nk, spec[M_OUT]):
            z[i] = 0.0
    return True


@njit(cache=True)
def read_rows(
    values: np.ndarray, spec: np.ndarray, fspec: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`read_row` of every message's values (K, V): Z (K, m_out), ok (K,)."""
    K = values.shape[0]
    Z = np.zeros((K, spec[M_OUT]))
    ok = np.empty(K, np.bool_)
    for k in range(K):
        ok[k] = read_row(values[k], spec, fspec, Z[k])
    return Z, ok


def row_spec(reader: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """The spec row and float row of :func:`read_row` for a stream's reader (:data:`O_WANT`, without
    the frame_id's bytes and the noise), or None for a reader it does not read (a rotated measurement,
    a pose in differential or relative mode, NavSatFix, a reader with state between messages).  The
    frame, covariance and run fields are left 0 (:class:`MemberStep` sets them)."""
    spec = np.zeros(O_WANT, np.int64)
    R_bs = np.eye(3)
    spec[NKEEP] = -1
    inner = reader
    if type(reader) is TwoDReader:
        inner = reader.inner
        kept = [i for i, s in enumerate(reader._states) if s not in TWO_D_STATES]
        if len(kept) + len(TWO_D_STATES) > WIDTH:
            return None
        spec[NKEEP] = len(kept)
        spec[O_KEEP : O_KEEP + len(kept)] = kept
        spec[M_OUT] = len(kept) + len(TWO_D_STATES)
    if hasattr(inner, 'set_stamp') or getattr(inner, 'differential', False):
        return None
    try:
        if type(inner) is ImuReader:
            spec[KIND] = IMU
            spec[Q0], spec[OCOV], spec[V0] = inner._q0, inner._ocov, inner._v0
            spec[ORIENT] = inner._vector == 'orientation'
            spec[GRAV] = inner._gravity
            spec[O_COMP : O_COMP + len(inner._comp)] = inner._comp
            R_bs = np.asarray(inner._R_bs, float)
        elif type(inner) is not MeasurementReader or inner.rotated:
            return None
        m = len(inner._cols)
        if m > WIDTH:
            return None
        spec[M_IN] = m
        if spec[NKEEP] < 0:
            spec[M_OUT] = m
        spec[O_COLS : O_COLS + m] = inner._cols
        spec[NANG] = len(inner._angles)
        for a, (i, q0, k) in enumerate(inner._angles):
            spec[O_ANG + 3 * a : O_ANG + 3 * a + 3] = (i, q0, k)
    except (
        AttributeError
    ):  # a reader whose attributes are not the ones read here: the general path
        return None
    return spec, np.ascontiguousarray(R_bs.ravel())


@njit(cache=True)
def member_message(
    buf: np.ndarray,
    strings: int,
    lead: np.ndarray,
    trail: np.ndarray,
    values: np.ndarray,
    spec: np.ndarray,
    fspec: np.ndarray,
    Z: np.ndarray,
    R: np.ndarray,
    bank: tuple,
    streams: tuple,
    prob: np.ndarray,
    floor: float,
    imm: bool,
    M: np.ndarray,
    last: int,
    outs: np.ndarray,
) -> tuple[int, int, int]:
    """One message buf (its CDR bytes) of a topic with S streams -> (FAST, PARTIAL or SLOW, rows
    stepped, header stamp ns).

    Decoding as :func:`~mm_estimator.io.cdr.decode_into` (``strings``, ``lead``, ``trail`` of the
    type, into ``values`` (1, V)).  Stream s (its rows spec[s], fspec[s], :data:`O_WANT`): the
    frame_id (child_frame_id with ``child``) equal to its bytes when ``frame`` > 0 (their count), its
    row :func:`read_row`, its noise R (fspec[s, F_R:], m_out², row-major) valid when ``cached`` and
    values[cov_lo:cov_hi] equals the block from ``block_at`` (the covariance its reader last checked;
    always for a configured noise).  Row s of Z, R is then stream ``gid`` of ``streams``; the rows go
    through :func:`~mm_estimator.core.member_run.run_rows` with ``bank``, ``prob``, ``floor``,
    ``imm``, ``M``, ``last`` and ``outs`` (its docstring)."""
    iscr = np.zeros(8, np.int64)
    starts = iscr[0:1]
    ends = iscr[1:2]
    st = iscr[2:3]
    status = iscr[3:4]
    frame = view2(iscr, 4, 1, 4)
    ends[0] = buf.shape[0]
    decode_into(buf, starts, ends, strings, values, st, frame, status, lead, trail)
    t = st[0]
    if status[0] != OK or t <= 0 or (last >= 0 and t < last):
        return SLOW, 0, t
    v = values[0]
    S = spec.shape[0]
    sid = np.empty(S, np.int64)
    stamps = np.full(S, t, np.int64)
    for s in range(S):
        row, frow = spec[s], fspec[s]
        n = row[FRAME]
        if n > 0:
            c = 2 * row[CHILD]
            f0, fn = frame[0, c], frame[0, c + 1]
            if fn != n:
                return SLOW, 0, t
            for i in range(n):
                if buf[f0 + i] != row[O_WANT + i]:
                    return SLOW, 0, t
        if not row[CACHED]:
            return SLOW, 0, t
        lo, at = row[COV_LO], row[BLOCK_AT]
        for i in range(row[COV_HI] - lo):
            if v[lo + i] != frow[at + i]:
                return SLOW, 0, t
        if not read_row(v, row, frow, Z[s]):
            return SLOW, 0, t
        m = row[M_OUT]
        for i in range(m * m):
            R[s, i] = frow[F_R + i]
        sid[s] = row[GID]
    count, code = run_rows(bank, streams, prob, floor, imm, sid, stamps, Z, R, M, last, outs)
    if count == S:
        return FAST, count, t
    if count == 0:
        return SLOW, 0, t
    assert code != UPDATED
    return PARTIAL, count, t


class MemberStep:
    """:func:`member_message` for one topic of a :class:`~mm_estimator.core.member_run.MemberRun`:
    ``streams`` the topic's streams (the estimator's, in the configuration's order), ``gids`` their
    indices in the run, ``layouts`` their layouts in the bank, ``specs`` their :func:`row_spec`,
    ``frames`` their (frame_id, in the child_frame_id).  :meth:`step` returns the rows' output blocks
    (a fresh array per message) or None (SLOW)."""

    def __init__(self, type_name: str, run: Any, streams: Sequence[Any], gids: Sequence[int],
                 layouts: Sequence[Any], specs: Sequence[tuple[np.ndarray, np.ndarray]],
                 frames: Sequence[tuple[str, bool]]) -> None:  # fmt: skip
        strings, count, lead, trail = tables(type_name)
        self.strings, self.lead, self.trail = strings, lead, trail
        self.values = np.zeros((1, count))
        self.run, self.bank = run, run.bank
        self.streams = list(streams)
        self.layouts = list(layouts)
        self.gids = list(gids)
        S, mmax = len(streams), run.mmax
        wants = [np.frombuffer(f.encode(), np.uint8) for f, _ in frames]
        self.spec = np.zeros((S, O_WANT + max([0] + [len(w) for w in wants])), np.int64)
        self.blocks: list[tuple[int, int] | None] = []
        for s, ((_, child), want, stream, g) in enumerate(zip(frames, wants, streams, gids)):
            row = self.spec[s]
            row[:O_WANT] = specs[s][0]
            row[O_WANT : O_WANT + len(want)] = want
            row[FRAME], row[CHILD], row[GID], row[BLOCK_AT] = (
                len(want),
                child,
                g,
                F_R + mmax * mmax,
            )
            inner = stream.reader.inner if type(stream.reader) is TwoDReader else stream.reader
            block = None
            if isinstance(inner, MeasurementReader) and inner._cov_cols is not None:
                block = inner._cov_block
                row[COV_LO], row[COV_HI] = block
            self.blocks.append(block)
        width = max([0] + [int(b[1] - b[0]) for b in self.blocks if b is not None])
        self.fspec = np.full((S, F_R + mmax * mmax + width), np.nan)  # NaN: equal to nothing
        for s, sp in enumerate(specs):
            self.fspec[s, :F_R] = sp[1]
        self.ms = [int(self.spec[s, M_OUT]) for s in range(S)]
        self.Z = np.zeros((S, mmax))
        self.R = np.zeros((S, mmax * mmax))
        self.code = SLOW
        self.no_mixing = run.packing._no_mixing.reshape(1, -1)
        self.outs_shape = (S, run.width)
        J, nf = run.bank.J, run.bank.nf
        self.rows = [
            (stream, stream.cfg.name, m, out_size(J, nf, m))
            for stream, m in zip(self.streams, self.ms)
        ]
        """Per stream: (the stream, its name, its length m, the size of its output block)."""

    def step(self, raw: bytes) -> tuple[np.ndarray, int, int] | None:
        """One message: (the output blocks (count, width), rows stepped, stamp), the bank committed as
        :meth:`MemberRun.run <mm_estimator.core.member_run.MemberRun.run>` does, or None (nothing
        changed: the general path).  After a PARTIAL one (``code``), rows count .. are in Z, R."""
        run, bank = self.run, self.bank
        if not bank._settled and any(bank._pending(layout) for layout in self.layouts):
            return None
        last = bank.t_ns
        imm = bank.mode == 'imm'
        if imm:  # M of each row (MemberRun.run's): the first over the message's dt, then dt = 0
            if len(raw) < 12 or last is None:
                return None
            sec, nsec = struct.unpack_from('>iI' if raw[1] == 0 else '<iI', raw, 4)
            dt_ns = sec * 1_000_000_000 + nsec - last
            if dt_ns < 0:  # out of order, or a reset: the general path
                return None
            M = self._markov(dt_ns)
        else:
            M = self.no_mixing
        gates = run._streams[4]
        for s, g in zip(self.streams, self.gids):
            gates[g] = s.cfg.gate
        outs = np.empty(self.outs_shape)
        code, count, t = member_message(
            np.frombuffer(raw, np.uint8), self.strings, self.lead, self.trail, self.values,
            self.spec, self.fspec, self.Z, self.R,
            run.bank_arrays(),
            run._streams, np.ascontiguousarray(bank.probabilities, np.float64), float(bank.floor),
            imm, M, -1 if last is None else int(last), outs,
        )  # fmt: skip
        self.code = code
        if code == SLOW:
            return None
        run.commit(outs[count - 1], count, t)
        return outs, count, t

    def _markov(self, dt_ns: int) -> np.ndarray:
        """(S, J²): the IMM transition matrix over dt_ns, then over 0 for the message's next rows."""
        bank, S = self.bank, len(self.streams)
        M = np.empty((S, bank.J * bank.J))
        M[0] = np.asarray(bank.markov_matrix(dt_ns), float).ravel()
        if S > 1:
            M[1:] = np.asarray(bank.markov_matrix(0), float).ravel()
        return M

    def remember(self, values: np.ndarray) -> None:
        """After the general path read a message (its values): each stream's noise, as its reader gives
        it for this message's covariance block (the one the reader last checked), serves the next
        messages while their block equals this one's; a configured noise always."""
        for s, stream in enumerate(self.streams):
            block = self.blocks[s]
            reader = stream.reader
            if block is not None:
                inner = reader.inner if type(reader) is TwoDReader else reader
                last = inner.last_covariance()
                lo, hi = block
                if last is None or not np.array_equal(last[0], values[lo:hi]):
                    continue
            elif self.spec[s, CACHED]:
                continue
            try:
                _, R = reader.read(values)
            except BadMessage:
                continue
            m = self.ms[s]
            R = np.asarray(R, float)
            if R.shape != (m, m) or not np.isfinite(R).all():
                continue
            at = int(self.spec[s, BLOCK_AT])
            if block is not None:
                self.fspec[s, at : at + block[1] - block[0]] = values[block[0] : block[1]]
            self.fspec[s, F_R : F_R + m * m] = R.ravel()
            self.spec[s, CACHED] = 1
