"""The compiled bank's packing: a bank of linear models and EKF members as the arrays of one call of
:func:`mm_estimator.core.ekf_kernel.bank_step` (:class:`PackedBank`).

Every table carries its lengths: a member's packed ints, reals and angle slots are rows of 2-d arrays
as wide as the longest, and its row of ``ekind`` = (code, address, ni, nr, na) says how much of each
row is its own (the kernel reads nothing past it); a row of measurement terms has ``count`` terms.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, cast

import numpy as np

from mm_estimator.core import ekf_kernel, kernel
from mm_estimator.core.bank import StepResult


def _rows_of(parts: Sequence[np.ndarray], dtype: type) -> np.ndarray:
    """The 1-d arrays ``parts`` as the rows of one 2-d array (at least one column), each row's length
    given beside it by the caller; the rest of a row is never read."""
    out: np.ndarray = np.zeros(
        (len(parts), max(1, max((len(p) for p in parts), default=0))), dtype
    )
    for k, p in enumerate(parts):
        out[k, : len(p)] = p
    return out


class PackedBank:
    """The arrays of :func:`~mm_estimator.core.ekf_kernel.bank_step` for one bank (the EKF members' x and P
    are views of its EX, EP rows: :meth:`sync`)."""

    def __init__(self, bank: Any) -> None:
        """The compiled step's description of the bank: the EKF members' means and covariances in
        EX (K, dmax) and EP (K, dmax²) (each member's x and P are views of its rows), their kinds and
        parameters, every model's union slots, union -> own index, the fused rows of each member (``bank``: an
        :class:`~mm_estimator.core.member_bank.AugmentedBank` of linear models and EKF members)."""
        J, n, nf = bank.J, bank.n, bank.nf
        self.J, self.n = J, n
        ekf = list(bank.members)
        K = len(ekf)
        edmax = max(m.model.dim for m in ekf)
        self._EX = np.zeros((K, edmax))
        self._EP = np.zeros((K, edmax * edmax))
        self._views = [
            (self._EX[k, : m.model.dim], self._EP[k, : m.model.dim**2].reshape(m.model.dim, -1))
            for k, m in enumerate(ekf)
        ]
        # member k: (code, address, ni, nr, na) and its packed ints, reals, angle slots, each of its
        # own length (ekind[k, 2:5]): the rows are as wide as the longest, nothing is read past a length
        ints = [np.array(m.filter.model.ekf_ints, np.int64) for m in ekf]
        reals = [np.array(m.filter.model.ekf_reals, np.float64) for m in ekf]
        angles = [m.filter.angle_slots for m in ekf]
        self._ekind = np.array(
            [
                (*m.filter.kind, len(i), len(r), len(a))
                for m, i, r, a in zip(ekf, ints, reals, angles)
            ],
            np.int64,
        )
        self._eints = _rows_of(ints, np.int64)
        self._epar = _rows_of(reals, np.float64)
        self._eang = _rows_of(angles, np.int64)
        self._which = np.array([int(j in bank.augmented) for j in range(J)], np.int64)
        dims = [m.dim for m in bank.models]
        self._dims = np.array(dims, np.int64)
        self._uslots = np.zeros((J, max(dims)), np.int64)
        self._local = np.full((J, n), -1, np.int64)
        for j, model in enumerate(bank.models):
            slots = [bank.index[s] for s in model.states]
            self._uslots[j, : len(slots)] = slots
            self._local[j, slots] = np.arange(len(slots))
        self._local_flat = self._local.ravel()
        fused = [m.rows([((q, 1.0),) for q in bank.fused_state]) for m in ekf]
        self._fterms = np.zeros((K, nf, ekf_kernel.TERM_WIDTH), np.int64)
        self._fcoefs = np.zeros((K, nf, 3))
        self._fcount = np.array([len(r.terms) for r in fused], np.int64)
        for k, r in enumerate(fused):
            self._fterms[k, : len(r.terms)] = r.terms
            self._fcoefs[k, : len(r.terms)] = r.coefs
        self._unwrap = np.array(bank.angle_states, np.int64)
        self._fangles = np.array(bank.fused_angles, np.int64)
        if bank.inner is None:
            empty = np.zeros((0, n + 1), np.int64)
            self._no_linear = (
                np.zeros((0, n + 1)),
                np.zeros((0, n + 1, n + 1)),
                kernel.pack_ints(nf, 0, empty[:, 0], empty[:, 0], empty[:, :1], empty, empty),
                kernel.pack_reals(0.0, np.zeros(0), np.zeros(0), np.zeros(0)),
            )
        self._no_mixing = np.zeros(J * J)
        self._ones = np.ones(J)  # the noise scales of a step without measurement-fault hypotheses

    def rows(self, layout: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The rows of every model for the compiled step: terms (J, t, 3), coefs (J, t, 3), count (J,); a
        linear model's row measures its own state inner[r] (coefficient 1), or nothing."""
        hit = layout.packed.get('rows')
        if hit is None:
            J, n = self.J, self.n
            per: list[tuple[np.ndarray, np.ndarray]] = []
            members = iter(layout.member)
            for j in range(J):
                if self._which[j]:
                    r = next(members)
                    per.append((r.terms, r.coefs))
                else:
                    own = [
                        (r, ekf_kernel.STATE, int(self._local[j, u]), 0)
                        for r, u in enumerate(layout.inner.tolist())
                        if u < n and self._local[j, u] >= 0
                    ]
                    per.append(
                        (
                            np.array(own, np.int64).reshape(-1, ekf_kernel.TERM_WIDTH),
                            np.tile([1.0, 0.0, 0.0], (len(own), 1)).reshape(-1, 3),
                        )
                    )
            tmax = max(1, max(len(t) for t, _ in per))
            terms = np.zeros((J, tmax, ekf_kernel.TERM_WIDTH), np.int64)
            coefs = np.zeros((J, tmax, 3))
            for j, (t, c) in enumerate(per):
                terms[j, : len(t)] = t
                coefs[j, : len(t)] = c
            hit = layout.packed['rows'] = (
                terms,
                coefs,
                np.array([len(t) for t, _ in per], np.int64),
            )
        return cast(tuple[np.ndarray, np.ndarray, np.ndarray], hit)

    def sync(self, members: Any) -> None:
        """Each EKF member's x and P as views of its rows of EX, EP (copied in when it was given new arrays)."""
        for m, (xv, Pv) in zip(members, self._views):
            f = m.filter
            if f.x is not xv:
                xv[:] = f.x
                f.x = xv
            if f.P is not Pv:
                Pv[:] = f.P
                f.P = Pv

    def step(
        self,
        bank: Any,
        t_ns: int,
        layout: Any,
        z: np.ndarray,
        R: np.ndarray,
        angle: np.ndarray | None,
        gate: float,
        scale: np.ndarray | None = None,
    ) -> StepResult:
        """The step of ``bank`` in one call of :func:`~mm_estimator.core.ekf_kernel.bank_step` (nothing
        changed unless it is UPDATED: then the bank's probabilities, stamp, step count and fused estimate)."""
        last = bank.t_ns
        dt_ns = 0 if last is None else t_ns - last
        self.sync(bank.members)
        inner = bank.inner
        if inner is not None:
            LX, LP, lints = inner._x, inner._P, inner._ints
            lreals = inner._reals if inner._plain else inner._reals_for(dt_ns)
        else:
            LX, LP, lints, lreals = self._no_linear
        mix = bank.mode == 'imm' and last is not None
        M = (
            np.ascontiguousarray(bank.markov_matrix(dt_ns), np.float64).ravel()
            if mix
            else self._no_mixing
        )
        terms, coefs, count = self.rows(layout)
        z = np.ascontiguousarray(z, np.float64)
        J, m, nf = bank.J, len(z), bank.nf
        mask = np.zeros(m, np.bool_) if angle is None else np.ascontiguousarray(angle, np.bool_)
        out = np.empty(kernel.out_size(J, nf, m))
        status = ekf_kernel.bank_step(
            LX, LP, lints, lreals, self._EX, self._EP, self._ekind, self._eints, self._epar,
            self._eang, self._which, self._dims, self._uslots, self._local_flat, terms, coefs,
            count, self._fterms, self._fcoefs, self._fcount, self._unwrap, self._fangles,
            np.ascontiguousarray(bank.probabilities, np.float64), M, float(bank.floor), mix, z,
            np.ascontiguousarray(R, np.float64), mask, dt_ns * 1e-9, float(gate), out,
            self._ones if scale is None else np.ascontiguousarray(scale, np.float64),
        )  # fmt: skip
        if status == kernel.UPDATED:
            bank.probabilities = out[:J]
            bank.t_ns = t_ns
            bank.steps += 1
            if inner is not None:
                inner.t_ns = t_ns
                inner.steps += 1
                inner._stale()
            bank._fused_cache = (out[J : J + nf], out[J + nf : J + nf + nf * nf].reshape(nf, nf))
            return StepResult.from_block('updated', out, J, m, nf)
        return StepResult.not_updated(status, out, J, m, nf)
