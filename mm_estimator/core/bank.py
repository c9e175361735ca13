"""The filter bank: J Kalman filters, one per candidate model, run together in stacked numpy arrays.

Notation of the lecture (Knudsen, "Model uncertainty and validation"):

* innovation (output prediction error) of model j:  ỹ_k^j = y_k − H x̂^j_{k|k−1}
* its covariance:                                    P^{yj}_k = H P^j_{k|k−1} H^T + R_k
* innovation likelihood:   p(ỹ_k|m^j) = (2π)^{−n/2} |P^{yj}_k|^{−1/2} exp(−½ ỹ^T (P^{yj}_k)^{−1} ỹ)
* model probability:       p(m^j|Y_k) = p(ỹ_k|m^j) p(m^j|Y_{k−1}) / Σ_i p(ỹ_k|m^i) p(m^i|Y_{k−1})
* fused mean:              x̂_{k|k} = Σ_j p(m^j|Y_k) x̂^j_{k|k}
* fused covariance:        P_{k|k} = Σ_j p(m^j|Y_k) (P^j_{k|k} + (x̂^j_{k|k} − x̂_{k|k})(x̂^j_{k|k} − x̂_{k|k})^T)

Models of different state dimension share one *union* state space (the fused states first, then
the other states of any model).  Model j's mean and covariance are zero outside its own states,
its F and Q too, so each filter is exactly its own-space Kalman filter; a state a model lacks is,
for the fusion, that model's assertion "this quantity is 0" (a constant velocity model asserts
zero acceleration).  The measurement matrix H selects states by name and is shared.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from mm_estimator.core import kernel
from mm_estimator.core.models import CompiledForm, MonomialForm, MotionModel, TurnForm
from mm_estimator.core.switching import MarkovSwitching, transition_at

LOG_2PI = kernel.LOG_2PI
_MODES = {'static': kernel.STATIC, 'floored': kernel.FLOORED, 'imm': kernel.IMM}
# looked up once: module attribute look-ups show in a step of a few microseconds
_kernel_step, _UPDATED = kernel.step, kernel.UPDATED


SET_POSE_VARIANCE = 1e-6
"""The variance set_pose gives the states the message does not set (robot_localization's: its
setPoseCallback starts from 1e-6 I)."""


def apply_floor(p: Sequence[float], floor: float) -> np.ndarray:
    """The lecture's adaptive method: no probability below ``floor`` (:func:`kernel.apply_floor`)."""
    out = np.array(p, dtype=float)
    kernel.apply_floor(out, float(floor))
    return out


def posterior(prior: Sequence[float], log_likelihood: Sequence[float], floor: float) -> np.ndarray:
    """p(m^j|Y_k) = p(ỹ_k|m^j) p(m^j|Y_{k−1}) / Σ_i p(ỹ_k|m^i) p(m^i|Y_{k−1}) in the log domain, then the
    floor (:func:`kernel.bayes_floor`: a non-finite log-likelihood counts as zero likelihood; if no model
    has a finite one the prior is kept)."""
    prior_a = np.array(prior, dtype=float)
    out = np.empty_like(prior_a)
    kernel.bayes_floor(prior_a, np.array(log_likelihood, dtype=float), float(floor), out)
    return out


def bayes_update(prior: Sequence[float], log_likelihood: Sequence[float]) -> np.ndarray:
    """The Bayes update of the model probabilities alone (:func:`posterior` without a floor)."""
    return posterior(prior, log_likelihood, 0.0)


def inverse_cholesky(
    S: np.ndarray, out: np.ndarray | None = None
) -> tuple[np.ndarray, list[float]]:
    """L^{-1} and log|S| of a stack (J, m, m) of innovation covariances S = L L^T (L lower triangular),
    by the step's own :func:`kernel.cholesky_inverse`; written to ``out`` when given.  Raises ValueError
    when some S is not positive definite (or not finite)."""
    J, m = S.shape[0], S.shape[-1]
    Linv = np.zeros_like(S) if out is None else out
    work, L = np.empty((m, m)), np.empty((m, m))
    log_det = []
    for j in range(J):
        v = kernel.cholesky_inverse(np.ascontiguousarray(S[j], dtype=float), work, L)
        if math.isnan(v):
            raise ValueError('innovation covariance is not positive definite')
        Linv[j] = work
        log_det.append(v)
    return Linv, log_det


def union_state(fused_state: Sequence[str], models: Sequence[MotionModel]) -> tuple[str, ...]:
    """The bank's state space: the fused states first, then every other state of any model, in model order."""
    names = list(fused_state)
    for m in models:
        names += [s for s in m.states if s not in names]
    return tuple(names)


class StepResult:
    """What one measurement did to the bank: ``status`` ('updated', 'initialized', 'gated') and, per model,
    the innovation ỹ^j (J, m), its covariance P^{yj} (J, m, m), the NIS ỹᵀ (P^y)⁻¹ ỹ (J,), log p(ỹ|m^j)
    (J,) and the whitened innovation L_j⁻¹ ỹ^j (J, m) with P^{yj} = L_j L_jᵀ (lower Cholesky).

    The arrays of a FilterBank step are views of that step's own output block (made on first access);
    a later step never changes them."""

    __slots__ = ('status', '_values', '_block', '_shape')

    def __init__(
        self,
        status: str,
        innovation: np.ndarray | None = None,
        innovation_covariance: np.ndarray | None = None,
        nis: np.ndarray | None = None,
        log_likelihood: np.ndarray | None = None,
        whitened: np.ndarray | None = None,
    ):
        self.status = status
        self._values: tuple[Any, ...] | None = (
            innovation,
            innovation_covariance,
            nis,
            log_likelihood,
            whitened,
        )
        self._block: np.ndarray | None = None
        self._shape = (0, 0, 0)

    @classmethod
    def from_block(cls, status: str, block: np.ndarray, J: int, m: int, nf: int) -> StepResult:
        """The result of a kernel step whose outputs are in ``block`` (layout of :func:`kernel.step`)."""
        r = cls.__new__(cls)
        r.status, r._values, r._block, r._shape = status, None, block, (J, m, nf)
        return r

    @classmethod
    def not_updated(cls, status: int, block: np.ndarray, J: int, m: int, nf: int) -> StepResult:
        """A kernel step that changed nothing: the 'gated' result, or ValueError for a step that was
        not positive definite or not finite (:data:`kernel.GATED` and the other statuses)."""
        if status == kernel.GATED:
            return cls.from_block('gated', block, J, m, nf)
        if status == kernel.NOT_POSITIVE_DEFINITE:
            raise ValueError('innovation covariance is not positive definite')
        if status == kernel.UNKNOWN_KIND:
            raise ValueError(
                "a model's kind is not registered (unknown kind code); measurement not used"
            )
        if status == kernel.SIZE_MISMATCH:
            raise ValueError(
                f'z has {m} values: it must have one per measured state (idx), and out at least '
                'kernel.out_size(J, nf, len(idx)) doubles; measurement not used'
            )
        raise ValueError(
            'innovation, its covariance or the update is not finite; measurement not used'
        )

    def _get(self, k: int) -> Any:
        if self._values is None:
            J, m, nf = self._shape
            b = self._block
            assert b is not None
            o = J + nf + nf * nf
            y = b[o : o + J * m].reshape(J, m)
            o += J * m
            S = b[o : o + J * m * m].reshape(J, m, m)
            o += J * m * m
            nis = b[o : o + J]
            loglik = None if self.status == 'gated' else b[o + J : o + 2 * J]
            o += 2 * J
            self._values = (y, S, nis, loglik, b[o : o + J * m].reshape(J, m))
        return self._values[k]

    @property
    def innovation(self) -> np.ndarray | None:
        return self._get(0)  # type: ignore[no-any-return]

    @property
    def innovation_covariance(self) -> np.ndarray | None:
        return self._get(1)  # type: ignore[no-any-return]

    @property
    def nis(self) -> np.ndarray | None:
        return self._get(2)  # type: ignore[no-any-return]

    @property
    def log_likelihood(self) -> np.ndarray | None:
        return self._get(3)  # type: ignore[no-any-return]

    @property
    def whitened(self) -> np.ndarray | None:
        return self._get(4)  # type: ignore[no-any-return]


_INITIALIZED = StepResult('initialized')


class _StepBuffers:
    """A bank's buffers for steps with a measurement of size m: no wrapped angle, the kernel's scratch,
    and the output block of :meth:`FilterBank.update` (layout of :func:`kernel.step`) with its fused
    views."""

    __slots__ = ('angle', 'work', 'size', 'block', 'fused')

    def __init__(self, J: int, n: int, nf: int, dmax: int, m: int):
        self.angle = np.zeros(m, np.bool_)
        self.work = np.empty(kernel.work_shape(J, n, dmax, m))
        self.size = kernel.out_size(J, nf, m)
        self.block = b = np.empty(self.size)
        self.fused = (b[J : J + nf], b[J + nf : J + nf + nf * nf].reshape(nf, nf))


def _shaped(value: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    """value as a float array of the given shape (ValueError naming it otherwise)."""
    a = np.asarray(value, dtype=float)
    if a.shape != shape:
        raise ValueError(f'{name} must have shape {shape}, got {a.shape}')
    return a


class FilterBank:
    """J Kalman filters on a union state space, with static, floored or IMM model probabilities.

    One measurement is one call of the compiled :func:`kernel.step`.  ``x`` (J, n) and ``P`` (J, n, n)
    are views of the bank's own state buffer, updated in place (copy to keep them; assigning copies
    into them); after :meth:`step`, ``probabilities`` and the arrays of :meth:`fused` and of a
    :class:`StepResult` are new at every step; :meth:`update` is the same step in place.
    """

    def __init__(
        self,
        models: Sequence[MotionModel],
        priors: np.ndarray,
        fused_state: Sequence[str],
        mode: str = 'static',
        min_probability: float = 0.0,
        transition_matrix: np.ndarray | None = None,
        transition_rates: np.ndarray | None = None,
    ):
        if mode not in _MODES:
            raise ValueError(f'mode must be static, floored or imm, got {mode!r}')
        if mode == 'imm' and transition_matrix is None and transition_rates is None:
            raise ValueError('mode imm needs a transition matrix or transition rates')
        self.models = tuple(models)
        self.mode = mode
        self._mode = _MODES[mode]
        self._imm = self._mode == kernel.IMM
        self._floor = float(min_probability) if mode != 'static' else 0.0
        self.transition = (
            None if transition_matrix is None else np.asarray(transition_matrix, float)
        )
        self.switching = None if transition_rates is None else MarkovSwitching(transition_rates)
        self.fused_state = tuple(fused_state)
        self.state_names = union_state(self.fused_state, self.models)
        self.index = {s: i for i, s in enumerate(self.state_names)}
        J, n = len(self.models), len(self.state_names)
        self.J, self.n, self.nf = J, n, len(self.fused_state)
        self._ones = np.ones(J)  # the noise scales of a step without measurement-fault hypotheses
        self._M = (
            np.zeros((J, J)) if self.transition is None else np.ascontiguousarray(self.transition)
        )
        self._build_tables()
        self._ints = kernel.pack_ints(
            self.nf, self._mode, self._kind, self._dims, self._slots, self._local, self._power
        )
        reals = kernel.pack_reals(self._floor, self._table, self._par, self._M)
        # the kernel's state: x, P, p and the reals in one buffer (kernel.step); the attributes are views
        self._state = np.zeros(kernel.state_size(J, n, reals.size))
        o = J * n + J * n * n
        self._x = self._state[: J * n].reshape(J, n)
        self._P = self._state[J * n : o].reshape(J, n, n)
        # the prior of the next step (kernel.step writes the posterior into it)
        self._p = self._state[o : o + J]
        self._reals = self._state[o + J :]
        self._reals[:] = reals
        self._switched = reals.copy()  # with transition rates: the reals of the step's M(dt)
        self._table_at = 1  # where the F, Q table starts in _reals
        self._m_at = kernel.reals_m_offset(J, self._slots.shape[1])
        # no table to compute per dt: the kernel's reals are constant
        self._plain = not self._table_models and self.switching is None
        self.priors = np.asarray(priors, float) / np.sum(priors)
        self._per_m: dict[int, _StepBuffers] = {}
        self._tables: dict[int, np.ndarray] = {}
        self.record: Callable[[int], tuple[np.ndarray, np.ndarray]] | None = None
        """None, or a function of K giving two arrays of at least K rows, (K, J, n) and (K, J, n, n),
        into which :meth:`run` writes each step's filtered means and covariances (the smoothing
        replay's forward records, :func:`kernel.run_recorded`)."""
        self.reset()

    @property
    def floor(self) -> float:
        """The floor of the model probabilities (0 in mode static); may be changed between steps."""
        return self._floor

    @floor.setter
    def floor(self, value: float) -> None:
        self._floor = float(value)
        self._reals[0] = self._floor
        self._tables.clear()

    def _build_tables(self) -> None:
        """The kernel's description of the models: kind, dimension, union slots of the own states,
        union state -> own index (−1: not a state of the model), and per kind the monomials of F and Q
        (kinematic), ω and q (coordinated turn), a compiled form's descriptor and packed parameters
        (:data:`kernel.COMPILED_HEAD`), or nothing (linear: F, Q per dt in the table)."""
        J, n = self.J, self.n
        dmax = max(m.dim for m in self.models)
        for m in self.models:  # a compiled form's descriptor and parameters fit its blocks
            if isinstance(m.form, CompiledForm):
                need = max(kernel.COMPILED_HEAD + len(m.form.ints), len(m.form.reals))
                dmax = max(dmax, int(np.ceil(np.sqrt(need / 2))))
        self._kind = np.full(J, kernel.TABLE, np.int64)
        self._dims = np.array([m.dim for m in self.models], np.int64)
        self._slots = np.zeros((J, dmax), np.int64)
        self._local = np.full((J, n), -1, np.int64)
        self._power = np.zeros((J, 2, dmax, dmax), np.int64)
        self._table = np.zeros((J, 2, dmax, dmax))
        self._par = np.zeros((J, 2))
        self.own = np.zeros((J, n))
        self._table_models: list[int] = []
        for j, m in enumerate(self.models):
            slots = [self.index[s] for s in m.states]
            d = len(slots)
            self._slots[j, :d] = slots
            self._local[j, slots] = np.arange(d)
            self.own[j, slots] = 1.0
            form = m.form
            if isinstance(form, TurnForm):
                self._kind[j] = kernel.TURN
                self._par[j] = (form.turn_rate, form.q)
            elif isinstance(form, MonomialForm):
                self._kind[j] = kernel.KINEMATIC
                self._table[j, :, :d, :d] = form.coef
                self._power[j, :, :d, :d] = form.power
            elif isinstance(form, CompiledForm):
                self._kind[j] = kernel.COMPILED
                c, ni, nr = form.compiled, len(form.ints), len(form.reals)
                head = (c.code, c.address, ni, nr, *form.ints)
                self._power[j].reshape(-1)[: len(head)] = head
                self._table[j].reshape(-1)[:nr] = form.reals
            else:
                self._table_models.append(j)

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """Filters and probabilities back to their priors; time forgotten."""
        J, n = self.J, self.n
        x = np.zeros((J, n))
        P = np.zeros((J, n, n))
        pending = np.zeros((J, n), bool)
        for j, m in enumerate(self.models):
            s = self._slots[j, : m.dim]
            x[j, s] = m.initial_state
            P[j][np.ix_(s, s)] = m.initial_covariance
            if m.initialize_from_first_measurement:
                pending[j, s] = True
        self.x = x
        self.P = 0.5 * (P + P.transpose(0, 2, 1))  # bitwise symmetric from the start
        self.pending = pending
        self.probabilities = self.priors.copy()
        self.t_ns: int | None = None
        self.steps = 0

    @property
    def x(self) -> np.ndarray:
        """(J, n) the models' means (union space, 0 outside a model's states); updated in place, and
        assigning copies into it."""
        return self._x

    @x.setter
    def x(self, value: np.ndarray) -> None:
        self._x[...] = _shaped(value, self._x.shape, 'x')
        self._stale()

    @property
    def P(self) -> np.ndarray:
        """(J, n, n) the models' covariances; updated in place, and assigning copies into it."""
        return self._P

    @P.setter
    def P(self, value: np.ndarray) -> None:
        self._P[...] = _shaped(value, self._P.shape, 'P')
        self._stale()

    @property
    def probabilities(self) -> np.ndarray:
        """(J,) p(m^j|Y_k): a new array at every :meth:`step`; after :meth:`update` the bank's own."""
        return self._prob

    @probabilities.setter
    def probabilities(self, value: np.ndarray) -> None:
        self._prob = np.array(_shaped(value, self._p.shape, 'probabilities'), dtype=float)
        self._p[:] = self._prob
        self._stale()

    def _stale(self) -> None:
        """The state changed outside a kernel update: fused() computes again."""
        self._fused: tuple[np.ndarray, np.ndarray] | None = None
        self._fused_block: np.ndarray | None = None

    @property
    def pending(self) -> np.ndarray:
        """(J, n) bool: states still to be taken from the first measurement that measures them."""
        return self._pending

    @pending.setter
    def pending(self, value: np.ndarray) -> None:
        self._pending = value
        self._pending_states: np.ndarray = np.asarray(value.any(axis=0))  # per union state
        self._any_pending = bool(self._pending_states.any())
        self._pending_for: dict[int, tuple[np.ndarray, bool]] = {}

    def measurement_indices(self, states: Sequence[str]) -> np.ndarray:
        """H as indices into the union state: H = I[idx]."""
        return np.array([self.index[s] for s in states], np.int64)

    def _reals_for(self, dt_ns: int) -> np.ndarray:
        """The kernel's ``reals`` for a step of dt_ns: the linear models' F, Q computed here (once per
        new dt, cached) beside the monomial coefficients of the kinematic ones; with transition rates,
        M(dt) = e^{Λ dt}."""
        reals = self._reals
        if self._table_models and dt_ns > 0:
            hit = self._tables.get(dt_ns)
            if hit is None:
                hit = reals.copy()
                table = hit[1 : self._m_at - 2 * self.J].reshape(self._table.shape)
                dt = dt_ns * 1e-9
                for j in self._table_models:
                    d = self.models[j].dim
                    F, Q = self.models[j].discretise(dt)
                    table[j, 0, :d, :d] = F
                    table[j, 1, :d, :d] = Q
                if len(self._tables) >= 512:
                    self._tables.clear()
                self._tables[dt_ns] = hit
            reals = hit
        if self.switching is not None:  # M(dt) into a buffer of the bank's own (no allocation)
            buf = self._switched
            buf[:] = reals
            buf[self._m_at :] = self.switching.matrix(max(dt_ns, 0)).ravel()
            reals = buf
        return reals

    def markov_matrix(self, dt_ns: int) -> np.ndarray:
        """The IMM transition matrix of a step of dt_ns (:func:`~mm_estimator.core.switching.transition_at`)."""
        return transition_at(self.switching, self.transition, dt_ns)

    # ------------------------------------------------------------------ one measurement

    def step(
        self,
        t_ns: int,
        idx: np.ndarray,
        z: np.ndarray,
        R: np.ndarray,
        angle: np.ndarray | None = None,
        gate: float = 0.0,
        scale: np.ndarray | None = None,
    ) -> StepResult:
        """Predict every model to t_ns, update with z = H x + v, v ~ N(0, R), update the probabilities.

        ``idx`` selects the measured states (H = I[idx]); ``angle`` marks components whose innovation is
        wrapped to [−π, π).  ``R`` is (m, m), or (J, m, m) for one per model; ``scale`` (J,) multiplies
        model j's R by s_j (its measurement-fault hypothesis; None: all 1).  With ``gate`` > 0 the
        measurement is rejected, changing nothing, when its Mahalanobis distance exceeds ``gate`` for
        every model.  Raises ValueError for t_ns earlier than the last processed stamp, and (changing
        nothing) for an innovation covariance that is not positive definite or a non-finite update.

        The result, ``probabilities`` and :meth:`fused` are arrays of this step's own, which a later
        step never changes (:meth:`update` is the same step without them).
        """
        m = z.shape[0]
        block = np.empty((self._per_m.get(m) or self._scratch(m)).size)
        status = self.update(t_ns, idx, z, R, angle, gate, block, scale)
        if status == 'initialized':
            return _INITIALIZED
        if status == 'updated':
            self._prob = block[: self.J]
        return StepResult.from_block(status, block, self.J, m, self.nf)

    def update(
        self,
        t_ns: int,
        idx: np.ndarray,
        z: np.ndarray,
        R: np.ndarray,
        angle: np.ndarray | None = None,
        gate: float = 0.0,
        out: np.ndarray | None = None,
        scale: np.ndarray | None = None,
    ) -> str:
        """:meth:`step` in place, for a loop that reads the estimate and keeps nothing: one compiled call
        (:func:`kernel.step`), nothing allocated.  Returns the status ('updated', 'initialized',
        'gated'; the same errors as :meth:`step`).  The outputs go into ``out`` (size
        :func:`kernel.out_size`) or the bank's own buffer; after it ``probabilities`` and
        :meth:`fused` are views of the bank's own arrays, overwritten by the next update (copy them to
        keep them).
        """
        last = self.t_ns
        if last is not None and t_ns < last:
            raise ValueError(f'stamp {t_ns} ns is before the last processed stamp {last} ns')
        if self._any_pending and self._pending_in(idx):
            if last is not None and t_ns > last:
                self.predict_to(t_ns)
            self._initialize(idx, z, R if R.ndim == 2 else R[0], self._pending[:, idx])
            self.t_ns = t_ns
            return 'initialized'
        m = len(z)
        buffers = self._per_m.get(m) or self._scratch(m)
        if last is None:
            dt = -1.0  # the first step: no prediction, no IMM interaction
        else:
            dt = (t_ns - last) * 1e-9
            if not self._plain:
                reals = self._reals_for(t_ns - last)
                if reals is not self._reals:
                    self._reals[:] = reals
        status = _kernel_step(
            self._state,
            self._ints,
            idx,
            z,
            R,
            buffers.angle if angle is None else angle,
            dt,
            float(gate),
            buffers.block if out is None else out,
            buffers.work,
            self._ones if scale is None else scale,
        )
        if status == _UPDATED:
            self._prob = self._p
            if out is None:
                self._fused = buffers.fused
            else:
                self._fused, self._fused_block = None, out
            self.t_ns = t_ns
            self.steps += 1
            return 'updated'
        block = buffers.block if out is None else out
        return StepResult.not_updated(status, block, self.J, m, self.nf).status

    def _scratch(self, m: int) -> _StepBuffers:
        """The buffers of steps with a measurement of size m."""
        out = self._per_m[m] = _StepBuffers(self.J, self.n, self.nf, self.dmax, m)
        return out

    def can_run(self, idx: np.ndarray) -> bool:
        """Whether :meth:`run` may be used now for measurements of the states ``idx``: no F, Q computed
        per dt in Python, none of those states pending initialisation."""
        return self._plain and not (self._any_pending and self._pending_in(idx))

    def _pending_in(self, idx: np.ndarray) -> bool:
        """Whether some of the states idx are still pending (cached per idx array until pending changes:
        a stream's idx is the same array at every step, and the states past the first measurements of
        them stay pending for good when nothing measures them)."""
        hit = self._pending_for.get(id(idx))
        if hit is not None and hit[0] is idx:
            return hit[1]
        got = bool(self._pending_states[idx].any())
        self._pending_for[id(idx)] = (idx, got)
        return got

    def run(
        self,
        stamps: np.ndarray,
        idx: np.ndarray,
        Z: np.ndarray,
        R: np.ndarray,
        angle: np.ndarray | None = None,
        gate: float = 0.0,
        scale: np.ndarray | None = None,
    ) -> tuple[int, int, np.ndarray]:
        """:meth:`step` for a run of K measurements (stamps (K,) ns, Z (K, m), R (K, m, m) or (1, m, m)
        for all) in one compiled call (:func:`kernel.run`), while :meth:`can_run`.  Returns (steps
        updated, the kernel status that stopped the run (UPDATED: none did), the output blocks (K,
        :func:`kernel.out_size`), row k for step k).  The step that stopped the run changed nothing:
        give it to :meth:`step` to get its exception or result."""
        assert self.can_run(idx)
        J, m, K = self.J, Z.shape[1], Z.shape[0]
        buffers = self._per_m.get(m) or self._scratch(m)
        outs = np.empty((K, buffers.size))
        last = -1 if self.t_ns is None else self.t_ns
        args = (
            self._x,
            self._P,
            self._p,
            self._ints,
            self._reals,
            idx,
            Z,
            R,
            buffers.angle if angle is None else angle,
            stamps,
            last,
            float(gate),
            outs,
            buffers.work,
            self._ones if scale is None else scale,
        )
        if self.record is None:
            count, status = kernel.run(*args)
        else:
            count, status = kernel.run_recorded(*args, *self.record(K))
        if count:
            self.accept(int(stamps[count - 1]), outs[count - 1, :J], outs[count - 1], count)
        return count, status, outs

    @property
    def tables(self) -> tuple[np.ndarray, np.ndarray]:
        """The kernel's packed model description (ints, reals) while :meth:`can_run` (no F, Q per dt)."""
        return self._ints, self._reals

    @property
    def plain(self) -> bool:
        """No F, Q computed per dt in Python and no transition rates: the kernel's tables are constant."""
        return self._plain

    @property
    def pending_states(self) -> np.ndarray:
        """(n,) bool: union states some model still takes from the first measurement of them."""
        return self._pending_states

    @property
    def prior(self) -> np.ndarray:
        """(J,) the prior of the next step: the bank's own buffer, which every step and every assignment
        of ``probabilities`` keep equal to them (the kernel reads it and writes the posterior into it)."""
        return self._p

    @property
    def imm(self) -> bool:
        """Mode imm: the kernel mixes the filters before each step after the first."""
        return self._imm

    @property
    def dmax(self) -> int:
        """The largest model dimension (the kernel's scratch is sized by it)."""
        return int(self._slots.shape[1])

    def accept(
        self, t_ns: int, probabilities: np.ndarray, block: np.ndarray, steps: int = 1
    ) -> None:
        """Take a compiled step's result as the bank's: stamp t_ns, the posterior probabilities (kept
        as given, not copied; the :attr:`prior` takes their values unless they are in it already) and
        the step's output block (the fused estimate is read from it).  For callers that run the
        kernel themselves on this bank's arrays (the node's compiled per-message path,
        :mod:`mm_estimator.io.raw_step`, which writes the posterior into :attr:`prior`)."""
        self._prob = probabilities
        if probabilities is not self._p:
            self._p[:] = probabilities
        self._fused, self._fused_block = None, block
        self.t_ns = t_ns
        self.steps += steps

    def predict_to(self, t_ns: int) -> None:
        """Predict every model to t_ns without a measurement (x̂ = F x̂, P = F P Fᵀ + Q)."""
        if self.t_ns is not None and t_ns > self.t_ns:
            dt_ns = t_ns - self.t_ns
            status = kernel.predict(
                self._x, self._P, self._ints, self._reals_for(dt_ns), dt_ns * 1e-9
            )
            if status != kernel.UPDATED:
                raise ValueError("a model's linear form is unknown; nothing predicted")
            self._stale()
        self.t_ns = t_ns

    def set_pose(
        self,
        t_ns: int,
        names: Sequence[str],
        z: np.ndarray,
        Z: np.ndarray,
        small: float = SET_POSE_VARIANCE,
    ) -> None:
        """Every model's state set as robot_localization's set_pose does: x̂ʲ = 0 and Pʲ = small I on
        the model's own states, then x̂ʲ[names] = z and Pʲ[names, names] = Z on the states of ``names``
        it has; nothing pending; probabilities back to the priors; the bank's time t_ns."""
        J, n = self.J, self.n
        x, P = np.zeros((J, n)), np.zeros((J, n, n))
        at = [self.index[s] for s in names]
        for j, m in enumerate(self.models):
            s = self._slots[j, : m.dim]
            P[j][s, s] = small
            own = [(a, i) for a, i in enumerate(at) if self.own[j, i]]
            if own:
                rows, cols = [a for a, _ in own], [i for _, i in own]
                x[j, cols] = z[rows]
                P[j][np.ix_(cols, cols)] = Z[np.ix_(rows, rows)]
        self.x = x
        self.P = 0.5 * (P + P.transpose(0, 2, 1))
        self.pending = np.zeros((J, n), bool)
        self.probabilities = self.priors.copy()
        self.t_ns = t_ns

    def _initialize(
        self, idx: np.ndarray, z: np.ndarray, R: np.ndarray, pending: np.ndarray
    ) -> None:
        """States still pending are set from the measurement: x̂ = z, P = R on those states."""
        idx = np.arange(self.n)[idx]
        P, x, pend = self._P, self._x, self._pending.copy()
        for j in np.flatnonzero(pending.any(axis=1)):
            k = np.flatnonzero(pending[j])
            s = idx[k]
            P[j][s, :] = 0.0
            P[j][:, s] = 0.0
            x[j, s] = z[k]
            Rk = R[np.ix_(k, k)]
            P[j][np.ix_(s, s)] = 0.5 * (Rk + Rk.T)
            pend[j, s] = False
        self.pending = pend
        self._stale()

    # ------------------------------------------------------------------ outputs

    def parameter_estimates(self) -> dict[str, dict[str, tuple[float, float]]]:
        """No model of a linear bank estimates parameters online (see AugmentedBank)."""
        return {}

    def fused(self) -> tuple[np.ndarray, np.ndarray]:
        """Fused mean Σ p_j x̂_j and covariance Σ p_j (P_j + d_j d_j^T), d_j = x̂_j − x̂, on the fused states
        (:func:`kernel.fuse`; computed by the step itself after an update)."""
        hit = self._fused
        if hit is None:
            nf = self.nf
            b = self._fused_block
            if b is not None:
                J = self.J
                hit = (b[J : J + nf], b[J + nf : J + nf + nf * nf].reshape(nf, nf))
            else:
                mean, cov = np.empty(nf), np.empty((nf, nf))
                kernel.fuse(self._x, self._P, np.ascontiguousarray(self._prob), nf, mean, cov)
                hit = (mean, cov)
            self._fused = hit
        return hit

    def model_estimate(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Model j's own mean and covariance, in its own state order."""
        s = self._slots[j, : self.models[j].dim]
        return self._x[j, s].copy(), self._P[j][np.ix_(s, s)].copy()
