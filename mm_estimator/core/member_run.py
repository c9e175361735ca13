"""A run of measurements of several streams through a bank of linear models and EKF members, in one
compiled call (:func:`run_rows`): the batched replay of robot configurations.

Row r is measurement r of the run, as the bag gives them (the streams interleaved in stamp order):
stream ``sid[r]``, stamp ``stamps[r]`` (ns), z = Z[r, :m] and R = R[r, :m²] (row-major, m the
stream's length), and the IMM transition matrix M[r] of its step.  Each row is exactly one
:func:`~mm_estimator.core.ekf_kernel.bank_step` (its docstring gives the equations: IMM mixing, every
model's predict and EKF update, whitening, the gate, Bayes and the floor, the fusion), with the
stream's measurement rows, angle mask, gate and noise scales; its output block goes to outs[r] (the
layout of :func:`~mm_estimator.core.kernel.out_size` for the row's m, from the start of the row).  The
run stops before a stamp earlier than the one before it (BACKWARD) and at the first row that is not
UPDATED (that row changed nothing): the caller hands that row to the general path, which counts and
reports it as it always does.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numba import njit

from mm_estimator.core import kernel
from mm_estimator.core.ekf_kernel import bank_step, view2
from mm_estimator.core.kernel import BACKWARD, UPDATED


@njit(cache=True)
def run_rows(
    bank: tuple,  # type: ignore[type-arg]
    streams: tuple,  # type: ignore[type-arg]
    prob: np.ndarray,
    floor: float,
    imm: bool,
    sid: np.ndarray,
    stamps: np.ndarray,
    Z: np.ndarray,
    R: np.ndarray,
    M: np.ndarray,
    last: int,
    outs: np.ndarray,
) -> tuple[int, int]:
    """Rows 0 .. N − 1 (module docstring) from the bank's state at stamp ``last`` (−1: none yet) with
    probabilities ``prob``.  ``bank`` = (LX, LP, lints, lreals, EX, EP, ekind, eints, epar, eang, which,
    dims, uslots, local, fterms, fcoefs, fcount, unwrap, fangles): the arrays of
    :func:`~mm_estimator.core.ekf_kernel.bank_step` that do not depend on the measurement
    (:class:`~mm_estimator.core.bank_packing.PackedBank`); ``streams`` = (terms (S, J, t, 4),
    coefs (S, J, t, 3), count (S, J), angle (S, mmax), gate (S,), scale (S, J), m (S,)) per stream.
    M (N, J²) or (1, J²) for every row (used when ``imm`` and there was a step before).  Returns (rows
    UPDATED, UPDATED or the status of the row that stopped the run)."""
    (LX, LP, lints, lreals, EX, EP, ekind, eints, epar, eang, which, dims, uslots, local, fterms,
     fcoefs, fcount, unwrap, fangles) = bank  # fmt: skip
    terms, coefs, count, angle, gate, scale, ms = streams
    J = which.shape[0]
    p = prob
    t = last
    for r in range(sid.shape[0]):
        tk = stamps[r]
        if t >= 0 and tk < t:
            return r, BACKWARD
        s = sid[r]
        m = ms[s]
        dt = 0.0 if t < 0 else (tk - t) * 1e-9
        Mr = M[r] if M.shape[0] > 1 else M[0]
        mix = imm and t >= 0
        z = Z[r, :m]
        Rr = view2(R[r], 0, m, m)
        ang = angle[s, :m]
        status = bank_step(
            LX, LP, lints, lreals, EX, EP, ekind, eints, epar, eang, which, dims, uslots, local,
            terms[s], coefs[s], count[s], fterms, fcoefs, fcount, unwrap, fangles, p, Mr, floor,
            mix, z, Rr, ang, dt, gate[s], outs[r], scale[s],
        )  # fmt: skip
        if status != UPDATED:
            return r, status
        p = outs[r, :J]
        t = tk
    return sid.shape[0], UPDATED


class MemberRun:
    """:func:`run_rows` for one :class:`~mm_estimator.core.member_bank.AugmentedBank` (compiled, no
    augmented models; its linear models, if any, with F, Q in closed form) and its streams' layouts
    (``layouts[s]``: stream s's :class:`~mm_estimator.core.member_bank.Layout`), packed once."""

    def __init__(self, bank: Any, layouts: Sequence[Any], angles: Sequence[np.ndarray | None],
                 gates: Sequence[float], scales: Sequence[np.ndarray | None]) -> None:  # fmt: skip
        packing = bank.packing
        assert packing is not None
        self.bank, self.packing = bank, packing
        J = bank.J
        rows = [packing.rows(layout) for layout in layouts]
        ms = [len(layout.rows) for layout in layouts]
        S, tmax, mmax = len(rows), max(r[0].shape[1] for r in rows), max(ms)
        terms = np.zeros((S, J, tmax, rows[0][0].shape[2]), np.int64)
        coefs = np.zeros((S, J, tmax, 3))
        for s, (t, c, _) in enumerate(rows):
            terms[s, :, : t.shape[1]] = t
            coefs[s, :, : c.shape[1]] = c
        angle = np.zeros((S, mmax), np.bool_)
        for s, a in enumerate(angles):
            if a is not None:
                angle[s, : ms[s]] = a
        self.ms = np.array(ms, np.int64)
        self.mmax = mmax
        self.width = kernel.out_size(J, bank.nf, mmax)
        self._streams = (
            terms,
            coefs,
            np.array([r[2] for r in rows], np.int64),
            angle,
            np.array([float(g) for g in gates]),
            np.array([np.ones(J) if sc is None else np.asarray(sc, float) for sc in scales]),
            self.ms,
        )
        self.o_nis = np.array([J + bank.nf + bank.nf**2 + J * (m + m * m) for m in ms], np.int64)
        self._arrays: tuple[np.ndarray, ...] | None = None

    def set_gate(self, s: int, gate: float) -> None:
        """Stream s's gate (it may change at run time)."""
        self._streams[4][s] = gate

    def run(self, sid: np.ndarray, stamps: np.ndarray, Z: np.ndarray, R: np.ndarray,
            outs: np.ndarray) -> tuple[int, int]:  # fmt: skip
        """Rows sid, stamps (N,), Z (N, mmax), R (N, mmax²) from the bank's state (module docstring);
        the updated rows' blocks in outs (N, :attr:`width`).  The bank takes the last updated row's
        probabilities, stamp, fused estimate and step count.  Returns (rows updated, the status of the
        row that stopped the run, UPDATED if none)."""
        bank, packing = self.bank, self.packing
        J = bank.J
        last = bank.t_ns
        arrays = self.bank_arrays()
        imm = bank.mode == 'imm'
        if imm and len(sid) <= 4 and len(sid):  # a message's rows (the node): no np.unique
            prev_t = int(stamps[0]) if last is None else int(last)
            M = np.empty((len(sid), J * J))
            for r, tk in enumerate(stamps.tolist()):
                M[r] = np.asarray(bank.markov_matrix(tk - prev_t), float).ravel()
                prev_t = tk
        elif imm and len(sid):
            prev = np.empty(len(sid), np.int64)
            prev[0] = stamps[0] if last is None else last
            prev[1:] = stamps[:-1]
            dts, inverse = np.unique(np.asarray(stamps, np.int64) - prev, return_inverse=True)
            Ms = np.array(
                [np.asarray(bank.markov_matrix(int(d)), float).ravel() for d in dts.tolist()]
            )
            M = np.ascontiguousarray(Ms[inverse.ravel()])
        else:
            M = packing._no_mixing.reshape(1, -1)
        count, status = run_rows(
            arrays, self._streams, np.ascontiguousarray(bank.probabilities, np.float64),
            float(bank.floor), imm, sid, stamps, Z, R, M, -1 if last is None else int(last), outs,
        )  # fmt: skip
        if count:
            self.commit(outs[count - 1], count, int(stamps[count - 1]))
        return count, status

    def bank_arrays(self) -> tuple[np.ndarray, ...]:
        """:func:`run_rows`' ``bank`` tuple of the bank's current state (the members' x, P synced into
        the packed arrays first).  The arrays are the bank's own, made once (the step writes into
        them): the tuple is built once, again only if the inner bank's state is another array."""
        bank, p = self.bank, self.packing
        p.sync(bank.members)
        inner = bank.inner
        arrays = self._arrays
        if arrays is not None and (inner is None or arrays[0] is inner._x):
            return arrays
        if inner is not None:
            LX, LP, lints, lreals = inner._x, inner._P, inner._ints, inner._reals
        else:
            LX, LP, lints, lreals = p._no_linear
        self._arrays = (LX, LP, lints, lreals, p._EX, p._EP, p._ekind, p._eints, p._epar, p._eang,
                        p._which, p._dims, p._uslots, p._local_flat, p._fterms, p._fcoefs,
                        p._fcount, p._unwrap, p._fangles)  # fmt: skip
        return self._arrays

    def commit(self, block: np.ndarray, count: int, t_ns: int) -> None:
        """After ``count`` rows stepped up to stamp t_ns (its output block ``block``): the bank's
        probabilities, stamp, step count and fused estimate, views of the block (as the general
        path's step keeps them: the callers' output blocks are not written again)."""
        bank = self.bank
        J, nf = bank.J, bank.nf
        bank.probabilities = block[:J]
        bank.t_ns = t_ns
        bank.steps += count
        inner = bank.inner
        if inner is not None:
            inner.t_ns = t_ns
            inner.steps += count
            inner._stale()
        o = J + nf
        bank._fused_cache = (block[J:o], block[o : o + nf * nf].reshape(nf, nf))
