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

Row reading (:func:`read_row`, per stream, ``ints`` = the :data:`SPEC` fields):

* plain fields z_i = v[cols_i]; an orientation's roll, pitch, yaw the Z-Y-X Euler angles of the
  quaternion q = (x, y, z, w) (finite, |q|² within 1e-3 of 1);
* Imu (:class:`~mm_estimator.io.robot_localization.ImuReader`, mounting R_bs): orientation
  rpy(R(q̂) R_bsᵀ); a vector u_b = R_bs (u_s − g R(q̂)ᵀ e_z) (gravity removed: |q| finite and
  >= 1e-6, and the message has an orientation), else u_b = R_bs u_s;  the selected components;
* two_d_mode: the rows on the 3D states dropped (``keep``), then zeros for those states;
* every |z_i| <= MAX_ABS_VALUE (NaN fails).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numba import njit

from mm_estimator.core.kernel import UPDATED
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
    'frame', 'child', 'cov_lo', 'cov_hi',
)  # fmt: skip
"""The integer fields of a stream's spec row (:func:`row_spec`), in this order."""
KIND, M_IN, M_OUT, Q0, OCOV, V0, ORIENT, GRAV, NANG, NKEEP, FRAME, CHILD, COV_LO, COV_HI = range(
    len(SPEC)
)
WIDTH = 16
"""Rows a stream may have (an Odometry's 12, two_d_mode's added zeros)."""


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
def read_row(
    v: np.ndarray,
    ints: np.ndarray,
    cols: np.ndarray,
    ang: np.ndarray,
    comp: np.ndarray,
    keep: np.ndarray,
    R_bs: np.ndarray,
    z: np.ndarray,
) -> bool:
    """One stream's z (module docstring) of a message's values v into z[:m_out]; False when a check
    fails or the row needs the general path (then z is to be ignored)."""
    m = ints[M_IN]
    base = np.empty(m)
    for i in range(m):
        base[i] = v[max(cols[i], 0)]
    for a in range(ints[NANG]):
        i, q0, k = ang[a, 0], ang[a, 1], ang[a, 2]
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
    if ints[KIND] == IMU:
        q0 = ints[Q0]
        Rq = np.empty((3, 3))
        quaternion_matrix(v[q0], v[q0 + 1], v[q0 + 2], v[q0 + 3], Rq)
        full = np.empty(3)
        if ints[ORIENT]:
            Rw = Rq @ R_bs.T
            full[0] = np.arctan2(Rw[2, 1], Rw[2, 2])
            full[1] = -np.arcsin(max(-1.0, min(1.0, Rw[2, 0])))
            full[2] = np.arctan2(Rw[1, 0], Rw[0, 0])
        else:
            u = np.empty(3)
            v0 = ints[V0]
            for i in range(3):
                u[i] = v[v0 + i]
            if ints[GRAV]:
                if not abs(v[ints[OCOV]] + 1.0) >= 1e-9:  # no orientation: the filter's gravity
                    return False
                n = np.sqrt(v[q0] ** 2 + v[q0 + 1] ** 2 + v[q0 + 2] ** 2 + v[q0 + 3] ** 2)
                if not (np.isfinite(n) and n >= 1e-6):
                    return False
                for i in range(3):
                    u[i] -= GRAVITY * Rq[2, i]
            for i in range(3):
                full[i] = R_bs[i, 0] * u[0] + R_bs[i, 1] * u[1] + R_bs[i, 2] * u[2]
        inner = np.empty(m)
        for i in range(m):
            inner[i] = full[comp[i]]
            if not np.isfinite(inner[i]):
                return False
    nk = ints[NKEEP]
    if nk < 0:  # no two_d_mode
        for i in range(m):
            z[i] = inner[i]
    else:
        for i in range(nk):
            z[i] = inner[keep[i]]
        for i in range(nk, ints[M_OUT]):
            z[i] = 0.0
    return True


@njit(cache=True)
def read_rows(
    values: np.ndarray,
    ints: np.ndarray,
    cols: np.ndarray,
    ang: np.ndarray,
    comp: np.ndarray,
    keep: np.ndarray,
    R_bs: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`read_row` of every message's values (K, V): Z (K, m_out), ok (K,)."""
    K = values.shape[0]
    Z = np.zeros((K, ints[M_OUT]))
    ok = np.empty(K, np.bool_)
    for k in range(K):
        ok[k] = read_row(values[k], ints, cols, ang, comp, keep, R_bs, Z[k])
    return Z, ok


def row_spec(reader: Any) -> tuple[np.ndarray, ...] | None:
    """The spec of :func:`read_row` for a stream's reader: (ints (len(SPEC),), cols, ang (WIDTH, 3),
    comp, keep (WIDTH,) each, R_bs (3, 3)), or None for a reader it does not read (a rotated
    measurement, a pose in differential or relative mode, NavSatFix, a reader with state between
    messages).  The frame and covariance fields of ints are left 0 (:class:`MemberStep` sets them)."""
    ints = np.zeros(len(SPEC), np.int64)
    cols = np.zeros(WIDTH, np.int64)
    ang = np.zeros((WIDTH, 3), np.int64)
    comp = np.zeros(WIDTH, np.int64)
    keep = np.zeros(WIDTH, np.int64)
    R_bs = np.eye(3)
    ints[NKEEP] = -1
    inner = reader
    if type(reader) is TwoDReader:
        inner = reader.inner
        kept = [i for i, s in enumerate(reader._states) if s not in TWO_D_STATES]
        ints[NKEEP] = len(kept)
        keep[: len(kept)] = kept
        ints[M_OUT] = len(kept) + len(TWO_D_STATES)
    if hasattr(inner, 'set_stamp') or getattr(inner, 'differential', False):
        return None
    try:
        if type(inner) is ImuReader:
            ints[KIND] = IMU
            ints[Q0], ints[OCOV], ints[V0] = inner._q0, inner._ocov, inner._v0
            ints[ORIENT] = inner._vector == 'orientation'
            ints[GRAV] = inner._gravity
            comp[: len(inner._comp)] = inner._comp
            R_bs = np.ascontiguousarray(inner._R_bs, float)
        elif type(inner) is not MeasurementReader or inner.rotated:
            return None
        m = len(inner._cols)
        if m > WIDTH or ints[M_OUT] > WIDTH:
            return None
        ints[M_IN] = m
        if ints[NKEEP] < 0:
            ints[M_OUT] = m
        cols[:m] = inner._cols
        ints[NANG] = len(inner._angles)
        for a, (i, q0, k) in enumerate(inner._angles):
            ang[a] = (i, q0, k)
    except (
        AttributeError
    ):  # a reader whose attributes are not the ones read here: the general path
        return None
    return ints, cols, ang, comp, keep, R_bs


@njit(cache=True)
def member_message(
    buf: np.ndarray,
    strings: int,
    lead: np.ndarray,
    trail: np.ndarray,
    values: np.ndarray,
    iscr: np.ndarray,
    sints: np.ndarray,
    scols: np.ndarray,
    sang: np.ndarray,
    scomp: np.ndarray,
    skeep: np.ndarray,
    sRbs: np.ndarray,
    swant: np.ndarray,
    sblock: np.ndarray,
    sR: np.ndarray,
    cached: np.ndarray,
    gids: np.ndarray,
    sid: np.ndarray,
    stamps: np.ndarray,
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

    Decoding as :func:`~mm_estimator.io.cdr.decode_into` (``strings``, ``lead``, ``trail`` of the type;
    ``values`` (1, V) and ``iscr`` (int64, 8) its scratch).  Stream s (its spec rows ``sints[s]``,
    ``scols[s]``, ... of :func:`row_spec`; ``swant[s, :n]`` the frame_id's bytes when ints[FRAME] = n
    > 0, in the child_frame_id when ints[CHILD]): its row :func:`read_row`, its noise sR[s] (m_out²,
    row-major) valid when ``cached[s]`` and values[cov_lo:cov_hi] equals sblock[s] (the covariance its
    reader last checked; always for a configured noise).  Row s is then stream ``gids[s]`` of
    ``streams``; the rows (sid, stamps, Z, R) go through :func:`~mm_estimator.core.member_run.run_rows`
    with ``bank``, ``prob``, ``floor``, ``imm``, ``M``, ``last`` and ``outs`` (its docstring)."""
    starts = iscr[0:1]
    ends = iscr[1:2]
    st = iscr[2:3]
    status = iscr[3:4]
    frame = iscr[4:8].reshape((1, 4))
    starts[0] = 0
    ends[0] = buf.shape[0]
    decode_into(buf, starts, ends, strings, values, st, frame, status, lead, trail)
    t = st[0]
    if status[0] != OK or t <= 0 or (last >= 0 and t < last):
        return SLOW, 0, t
    v = values[0]
    S = gids.shape[0]
    for s in range(S):
        ints = sints[s]
        n = ints[FRAME]
        if n > 0:
            c = 2 * ints[CHILD]
            f0, fn = frame[0, c], frame[0, c + 1]
            if fn != n:
                return SLOW, 0, t
            for i in range(n):
                if buf[f0 + i] != swant[s, i]:
                    return SLOW, 0, t
        if not cached[s]:
            return SLOW, 0, t
        lo = ints[COV_LO]
        for i in range(ints[COV_HI] - lo):
            if v[lo + i] != sblock[s, i]:
                return SLOW, 0, t
        m = ints[M_OUT]
        if not read_row(v, ints, scols[s], sang[s], scomp[s], skeep[s], sRbs[s], Z[s]):
            return SLOW, 0, t
        for i in range(m * m):
            R[s, i] = sR[s, i]
        sid[s] = gids[s]
        stamps[s] = t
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
    indices in the run, ``specs`` their :func:`row_spec`.  :meth:`step` returns the rows' output
    blocks (a view of a fresh array per message) or None (SLOW)."""

    def __init__(self, type_name: str, run: Any, streams: Sequence[Any], gids: Sequence[int],
                 layouts: Sequence[Any], specs: Sequence[tuple[np.ndarray, ...]],
                 frames: Sequence[tuple[str, bool]]) -> None:  # fmt: skip
        strings, count, lead, trail = tables(type_name)
        self.strings, self.lead, self.trail = strings, lead, trail
        self.values = np.zeros((1, count))
        self.iscr = np.zeros(8, np.int64)
        self.run, self.bank = run, run.bank
        self.streams = list(streams)
        S = len(streams)
        self.gids = np.array(gids, np.int64)
        self.layouts = list(layouts)
        self.sints = np.stack([sp[0] for sp in specs])
        self.scols, self.sang, self.scomp, self.skeep, self.sRbs = (
            np.ascontiguousarray(np.stack([sp[i] for sp in specs])) for i in range(1, 6)
        )
        wants = [np.frombuffer(f.encode(), np.uint8) for f, _ in frames]
        self.swant = np.zeros((S, max([1] + [len(w) for w in wants])), np.uint8)
        self.blocks: list[tuple[int, int] | None] = []
        for s, ((_, child), want, stream) in enumerate(zip(frames, wants, streams)):
            self.swant[s, : len(want)] = want
            self.sints[s, FRAME], self.sints[s, CHILD] = len(want), child
            inner = stream.reader.inner if type(stream.reader) is TwoDReader else stream.reader
            block = None
            if isinstance(inner, MeasurementReader) and inner._cov_cols is not None:
                block = inner._cov_block
            self.blocks.append(block)
            if block is not None:
                self.sints[s, COV_LO], self.sints[s, COV_HI] = block
        width = max([1] + [int(b[1] - b[0]) for b in self.blocks if b is not None])
        self.sblock = np.full((S, width), np.nan)  # NaN: equal to nothing
        mmax = run.mmax
        self.ms = [int(self.sints[s, M_OUT]) for s in range(S)]
        self.sR = np.zeros((S, mmax * mmax))
        self.cached = np.zeros(S, np.bool_)
        self.sid = np.zeros(S, np.int64)
        self.stamps = np.zeros(S, np.int64)
        self.Z = np.zeros((S, mmax))
        self.R = np.zeros((S, mmax * mmax))
        self.code = SLOW

    def step(self, raw: bytes) -> tuple[np.ndarray, int, int] | None:
        """One message: (the output blocks (count, width), rows stepped, stamp), the bank committed as
        :meth:`MemberRun.run <mm_estimator.core.member_run.MemberRun.run>` does, or None (nothing
        changed: the general path).  After a PARTIAL one (``code``), rows count .. are in Z, R."""
        run, bank = self.run, self.bank
        if not bank._settled and any(bank._pending(layout) for layout in self.layouts):
            return None
        if bank.mode == 'imm':
            return None  # the Markov matrix per row: MemberRun.run's (the general path)
        packing = bank.packing
        packing.sync(bank.members)
        inner = bank.inner
        if inner is not None:
            LX, LP, lints, lreals = inner._x, inner._P, inner._ints, inner._reals
        else:
            LX, LP, lints, lreals = packing._no_linear
        gates = run._streams[4]
        for s, g in zip(self.streams, self.gids.tolist()):
            gates[g] = s.cfg.gate
        last = bank.t_ns
        p = packing
        outs = np.empty((len(self.streams), run.width))
        code, count, t = member_message(
            np.frombuffer(raw, np.uint8), self.strings, self.lead, self.trail, self.values,
            self.iscr, self.sints, self.scols, self.sang, self.scomp, self.skeep, self.sRbs,
            self.swant, self.sblock, self.sR, self.cached, self.gids, self.sid, self.stamps,
            self.Z, self.R,
            (LX, LP, lints, lreals, p._EX, p._EP, p._ekind, p._eints, p._epar, p._eang, p._which,
             p._dims, p._uslots, p._local_flat, p._fterms, p._fcoefs, p._fcount, p._unwrap,
             p._fangles),
            run._streams, np.ascontiguousarray(bank.probabilities, np.float64), float(bank.floor),
            False, packing._no_mixing.reshape(1, -1), -1 if last is None else int(last), outs,
        )  # fmt: skip
        self.code = code
        if code == SLOW:
            return None
        J, nf = bank.J, bank.nf
        block = outs[count - 1]
        bank.probabilities = block[:J].copy()
        bank.t_ns = t
        bank.steps += count
        if inner is not None:
            inner.t_ns = t
            inner.steps += count
            inner._stale()
        bank._fused_cache = (
            block[J : J + nf].copy(),
            block[J + nf : J + nf + nf * nf].reshape(nf, nf).copy(),
        )
        return outs, count, t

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
            elif self.cached[s]:
                continue
            try:
                _, R = reader.read(values)
            except BadMessage:
                continue
            m = self.ms[s]
            R = np.asarray(R, float)
            if R.shape != (m, m) or not np.isfinite(R).all():
                continue
            if block is not None:
                self.sblock[s, : block[1] - block[0]] = values[block[0] : block[1]]
            self.sR[s, : m * m] = R.ravel()
            self.cached[s] = True
