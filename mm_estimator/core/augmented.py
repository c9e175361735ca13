"""Online parameter estimation: unknown parameters appended to the state, filtered by a UKF or an EKF.

The lecture's state model of a parameter vector θ, appended to the model's state x:

    θ_{k+1} = A_θ θ_k + ν_k,   ν_k ~ N(0, Σ),   Cov(θ_0) = Π,

per parameter (A_θ, Σ, Π diagonal), with three presets for a step of dt seconds:

* ``constant``     A_θ = 1, Σ = 0                         (unknown but constant)
* ``random_walk``  A_θ = 1, Var ν = σ² dt                 (varying, can end up anywhere)
* ``bounded``      θ − θ̄ decays: A_θ = e^{−dt/τ} < 1 towards θ̄ (the configured value),
                   Var ν = σ² τ/2 (1 − e^{−2dt/τ})        (varying within ≈ θ̄ ± σ √(τ/2))

σ² (``parameter_noise``) is a power spectral density (units of θ² per second), so irregular
sampling is exact; Π is ``parameter_variance``.  The augmented transition over dt is

    x' = F(θ, dt) x,   θ' = θ̄ + A_θ (θ − θ̄),   F(θ, dt) = e^{A(θ) dt} (time: continuous) or F(θ),

with process noise blockdiag(Q(θ̂, dt), Var ν): Q from Van Loan's method at the current mean θ̂.
The UKF (filterpy UnscentedKalmanFilter, MerweScaledSigmaPoints α = 1, β = 2, κ = 0) propagates
every sigma point through F(θ_i, dt); the EKF (filterpy ExtendedKalmanFilter) uses the Jacobian
[[F(θ̂), ∂(F(θ)x̂)/∂θ], [0, A_θ]] with ∂/∂θ by central differences of the discretised transition
(the x columns are exactly F(θ̂): the transition is linear in x).  Measurements are linear,
z = H x + v, and each gives the innovation ỹ, its covariance P^y and log p(ỹ) — which is what lets
an augmented model sit in a bank beside fixed linear models (:class:`AugmentedBank`): its
probability follows the lecture's recursion from its own innovation likelihood.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
import scipy.linalg

from mm_estimator.core import ekf_kernel, kernel
from mm_estimator.core.bank import LOG_2PI, FilterBank, StepResult, posterior, union_state
from mm_estimator.core.ekf_kernel import whiten_stack
from mm_estimator.core.models import (
    MotionModel,
    compile_entries,
    compile_expression,
    expm_small,
    van_loan,
)
from mm_estimator.core.nonlinear import (
    EKFMember,
    MemberRows,
    NonlinearModel,
    is_plain,
    member_rows,
    parse_combination,
)
from mm_estimator.core.switching import MarkovSwitching, transition_at

KIND = 'augmented_linear'
PRESETS = ('constant', 'random_walk', 'bounded')
FILTERS = ('ukf', 'ekf')
JACOBIAN_STEP = 1e-6
"""Relative step of the EKF's central-difference Jacobian in θ."""


# ----------------------------------------------------------------------------- parameter state models


@dataclass(frozen=True)
class ParameterModel:
    """θ_{k+1} − θ̄ = a(dt) (θ_k − θ̄) + ν_k, Var ν_k = s(dt), Var θ_0 = Π (see the module docstring)."""

    name: str
    preset: str
    mean: float
    variance: float
    noise: float = 0.0
    time_constant: float = math.inf

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(
                f'parameter model of {self.name} is {self.preset!r}; allowed: {", ".join(PRESETS)}'
            )
        if not (self.variance > 0 and math.isfinite(self.variance)):
            raise ValueError(
                f'initial variance Π of {self.name} must be positive, got {self.variance}'
            )
        if self.preset == 'constant' and self.noise != 0.0:
            raise ValueError(
                f'{self.name} is constant (Σ = 0); a noise {self.noise} needs random_walk or bounded'
            )
        if self.preset != 'constant' and not (self.noise > 0 and math.isfinite(self.noise)):
            raise ValueError(
                f'{self.name} is {self.preset}: its noise PSD σ² must be positive, got {self.noise}'
            )
        if self.preset == 'bounded' and not (0 < self.time_constant < math.inf):
            raise ValueError(
                f'{self.name} is bounded: its time constant τ must be positive and finite, '
                f'got {self.time_constant}'
            )

    def transition(self, dt: float) -> tuple[float, float]:
        """(a, s): a = 1 (constant, random_walk) or e^{−dt/τ} (bounded); s = 0, σ² dt, σ² τ/2 (1 − a²)."""
        if self.preset == 'constant':
            return 1.0, 0.0
        if self.preset == 'random_walk':
            return 1.0, self.noise * dt
        a = math.exp(-dt / self.time_constant)
        return a, self.noise * self.time_constant / 2.0 * (1.0 - a * a)


def parameter_model(
    name: str,
    preset: str,
    mean: float,
    variance: float | None = None,
    noise: float = 0.0,
    time_constant: float = math.inf,
) -> ParameterModel:
    """A parameter model; the default Π is θ̄² (θ̄ ≠ 0) or 1."""
    if variance is None:
        variance = mean * mean if mean != 0.0 else 1.0
    return ParameterModel(
        name, preset, float(mean), float(variance), float(noise), float(time_constant)
    )


# ----------------------------------------------------------------------------- the filter

_NUMPY_MATH = {
    'sqrt': np.sqrt,
    'exp': np.exp,
    'log': np.log,
    'sin': np.sin,
    'cos': np.cos,
    'tan': np.tan,
    'pi': math.pi,
    'e': math.e,
}


def compile_stacked(
    entries: Sequence[Any], n: int, names: tuple[str, ...], what: str
) -> Callable[[np.ndarray], np.ndarray]:
    """models.compile_entries (same checks), evaluated for a stack of parameter vectors (K, q) -> (K, n, n)."""
    compile_entries(list(entries), n, names, what)  # validates, raises ValueError naming the entry
    codes = [
        float(e) if not isinstance(e, str) else compile_expression(e, names, f'{what}[{i}]')
        for i, e in enumerate(entries)
    ]

    def evaluate(thetas: np.ndarray) -> np.ndarray:
        thetas = np.atleast_2d(np.asarray(thetas, float))
        env = dict(_NUMPY_MATH, **{name: thetas[:, i] for i, name in enumerate(names)})
        out = np.empty((thetas.shape[0], n * n))
        for i, c in enumerate(codes):
            out[:, i] = c if isinstance(c, float) else eval(c, {'__builtins__': {}}, env)  # noqa: S307
        return out.reshape(-1, n, n)

    return evaluate


class _Transition:
    """F(θ, dt), Q(θ, dt) of a linear model spec, with its matrix expressions compiled once."""

    def __init__(self, spec: Mapping[str, Any]):
        self.n = len(spec['states'])
        names = tuple(spec['parameter_names'])
        self.continuous = spec['time'] == 'continuous'
        keys = ('A', 'Q_c') if self.continuous else ('F', 'Q')
        self._M = compile_stacked(list(spec[keys[0]]), self.n, names, keys[0])
        self._N = compile_stacked(list(spec[keys[1]]), self.n, names, keys[1])

    def M(self, theta: np.ndarray) -> np.ndarray:
        M: np.ndarray = self._M(theta)[0]
        return M

    def N(self, theta: np.ndarray) -> np.ndarray:
        N: np.ndarray = self._N(theta)[0]
        return N

    def F(self, thetas: np.ndarray, dt: float) -> np.ndarray:
        """e^{A(θ) dt} (continuous) or F(θ) (discrete) for a stack of parameter vectors (K, q) -> (K, n, n)."""
        M: np.ndarray = self._M(thetas)
        if not self.continuous:
            return M
        if dt == 0.0:
            return np.broadcast_to(np.eye(self.n), M.shape).copy()
        return expm_small(M * dt)

    def FQ(self, theta: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(F, Q) by Van Loan (continuous) or (F(θ), Q(θ)) (discrete)."""
        if not self.continuous:
            return self.M(theta), self.N(theta)
        if dt == 0.0:
            return np.eye(self.n), np.zeros((self.n, self.n))
        return van_loan(self.M(theta), self.N(theta), dt, expm_small)


@functools.cache
def _filterpy_classes() -> tuple[type, type, type]:
    """(UKF, EKF, MerweScaledSigmaPoints), imported on first use: only banks with augmented models need filterpy."""
    from filterpy.kalman import (  # noqa: PLC0415  start-up cost (0.4 s): only augmented models need it
        ExtendedKalmanFilter,
        MerweScaledSigmaPoints,
        UnscentedKalmanFilter,
    )

    class _UKF(UnscentedKalmanFilter):
        """filterpy's UKF with all sigma points propagated in one batched call of ``fx_batch``."""

        fx_batch: Any = None

        def compute_process_sigmas(self, dt: float, fx: Any = None, **fx_args: Any) -> None:
            sigmas = self.points_fn.sigma_points(self.x, self.P)
            self.sigmas_f = self.fx_batch(sigmas, dt)

    class _EKF(ExtendedKalmanFilter):
        """filterpy's EKF with a nonlinear mean prediction x ← f(x) (P ← F P F^T + Q as filterpy does)."""

        fx: Any = None

        def predict_x(self, u: Any = 0) -> None:
            self.x: np.ndarray = self.fx(self.x)

    return _UKF, _EKF, MerweScaledSigmaPoints


def _cholesky_upper(M: np.ndarray) -> np.ndarray:
    """U with U^T U = M (what filterpy's sigma points expect), by numpy's Cholesky."""
    return np.linalg.cholesky(M).T


class AugmentedFilter:
    """A UKF or EKF on [x; θ_est] for a linear model whose parameters ``estimate`` are unknown."""

    def __init__(
        self,
        spec: Mapping[str, Any],
        estimate: Sequence[str],
        presets: Mapping[str, ParameterModel] | Sequence[ParameterModel],
        method: str = 'ukf',
        x0: np.ndarray | None = None,
        P0: np.ndarray | None = None,
        alpha: float = 1.0,
        beta: float = 2.0,
        kappa: float = 0.0,
    ):
        if method not in FILTERS:
            raise ValueError(f'filter must be one of {", ".join(FILTERS)}, got {method!r}')
        self.spec = dict(spec)
        self.names = tuple(spec['parameter_names'])
        self.estimate = tuple(estimate)
        if not self.estimate:
            raise ValueError('estimate must name at least one parameter')
        unknown = [e for e in self.estimate if e not in self.names]
        if unknown:
            raise ValueError(
                f'estimate names {unknown}, not in parameter_names {list(self.names)}'
            )
        if not isinstance(presets, Mapping):
            presets = {pm.name: pm for pm in presets}
        missing = [e for e in self.estimate if e not in presets]
        if missing:
            raise ValueError(f'no parameter model for {missing}')
        self.parameter_models = tuple(presets[e] for e in self.estimate)
        self.method = method
        self.transition = _Transition(self.spec)
        self.base = np.asarray(spec['parameter_values'], float)
        self.slots = np.array([self.names.index(e) for e in self.estimate])
        self.mean_theta = np.array([pm.mean for pm in self.parameter_models])
        self.n = self.transition.n
        self.p = len(self.estimate)
        self.dim = self.n + self.p
        self.x0 = np.zeros(self.n) if x0 is None else np.asarray(x0, float)
        self.P0 = 100.0 * np.eye(self.n) if P0 is None else np.asarray(P0, float)
        self._sigma = (alpha, beta, kappa)
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """x = x0, θ = θ̄, P = blockdiag(P0, Π)."""
        x = np.concatenate([self.x0, self.mean_theta])
        P = scipy.linalg.block_diag(
            self.P0, np.diag([pm.variance for pm in self.parameter_models])
        )
        ukf, ekf, sigma_points = _filterpy_classes()
        if self.method == 'ukf':
            points = sigma_points(self.dim, *self._sigma, sqrt_method=_cholesky_upper)
            self.kf = ukf(self.dim, 1, 0.0, None, self._fx, points)
            self.kf.fx_batch = self._fx_batch
        else:
            self.kf = ekf(self.dim, 1)
        self.kf.x = x
        self.kf.P = P

    @property
    def x(self) -> np.ndarray:
        """The augmented mean [x̂; θ̂]."""
        x: np.ndarray = self.kf.x
        return x

    @x.setter
    def x(self, value: np.ndarray) -> None:
        self.kf.x = np.asarray(value, float)

    @property
    def P(self) -> np.ndarray:
        P: np.ndarray = self.kf.P
        return P

    @P.setter
    def P(self, value: np.ndarray) -> None:
        self.kf.P = np.asarray(value, float)

    @property
    def theta(self) -> np.ndarray:
        """θ̂ of the estimated parameters (order of ``estimate``)."""
        theta: np.ndarray = self.kf.x[self.n :].copy()
        return theta

    @property
    def theta_std(self) -> np.ndarray:
        return np.sqrt(np.diag(self.kf.P)[self.n :])

    def parameters(self, xa: np.ndarray | None = None) -> np.ndarray:
        """The full parameter vector (parameter_names order) with the estimated ones from [x; θ]."""
        theta = self.base.copy()
        theta[self.slots] = (self.kf.x if xa is None else xa)[self.n :]
        return theta

    # ------------------------------------------------------------------ predict

    def _fx(self, xa: np.ndarray, dt: float) -> np.ndarray:
        """f([x; θ], dt) = [F(θ, dt) x; θ̄ + A_θ(dt) (θ − θ̄)]."""
        fx: np.ndarray = self._fx_batch(np.asarray(xa, float)[None], dt)[0]
        return fx

    def _fx_batch(self, XA: np.ndarray, dt: float) -> np.ndarray:
        """f for a stack of augmented states (K, n + p), one batched e^{A(θ_k) dt}."""
        XA = np.asarray(XA, float)
        if dt == 0.0:
            return XA.copy()
        thetas = np.repeat(self.base[None], len(XA), axis=0)
        thetas[:, self.slots] = XA[:, self.n :]
        out = np.empty_like(XA)
        out[:, : self.n] = (self.transition.F(thetas, dt) @ XA[:, : self.n, None])[:, :, 0]
        a = np.array([pm.transition(dt)[0] for pm in self.parameter_models])
        out[:, self.n :] = self.mean_theta + a * (XA[:, self.n :] - self.mean_theta)
        return out

    def process_noise(self, dt: float) -> np.ndarray:
        """blockdiag(Q(θ̂, dt), diag Var ν(dt))."""
        Q = np.zeros((self.dim, self.dim))
        Q[: self.n, : self.n] = self.transition.FQ(self.parameters(), dt)[1]
        Q[self.n :, self.n :] = np.diag([pm.transition(dt)[1] for pm in self.parameter_models])
        return Q

    def jacobian(self, dt: float) -> np.ndarray:
        """∂f/∂[x; θ] at the mean: x columns F(θ̂, dt) (exact), θ columns by central differences."""
        xa = self.kf.x
        J = np.zeros((self.dim, self.dim))
        J[: self.n, : self.n] = self.transition.F(self.parameters(), dt)[0]
        h = JACOBIAN_STEP * np.maximum(1.0, np.abs(xa[self.n :]))
        points = np.repeat(xa[None], 2 * self.p, axis=0)
        for i in range(self.p):
            points[2 * i, self.n + i] += h[i]
            points[2 * i + 1, self.n + i] -= h[i]
        f = self._fx_batch(points, dt)
        for i in range(self.p):
            J[:, self.n + i] = (f[2 * i] - f[2 * i + 1]) / (2.0 * h[i])
        if dt == 0.0:
            J[self.n :, self.n :] = np.eye(self.p)
        return J

    def predict(self, dt: float) -> None:
        """Time update over dt seconds (dt = 0: nothing moves; the UKF redraws its sigma points)."""
        if dt < 0:
            raise ValueError(f'dt must be >= 0, got {dt}')
        kf = self.kf
        if self.method == 'ukf':
            kf.Q = self.process_noise(dt)
            kf.predict(dt=dt)
        else:
            if dt == 0.0:
                return
            kf.F = self.jacobian(dt)
            kf.Q = self.process_noise(dt)
            kf.fx = lambda xa: self._fx(xa, dt)
            kf.predict()
        kf.P = 0.5 * (kf.P + kf.P.T)

    # ------------------------------------------------------------------ update

    def measurement_matrix(self, idx: np.ndarray) -> np.ndarray:
        """H (m, n + p): H[r, idx[r]] = 1; idx[r] = −1 means a quantity this model lacks (predicted 0)."""
        idx = np.asarray(idx)
        H = np.zeros((len(idx), self.dim))
        rows = np.flatnonzero(idx >= 0)
        H[rows, idx[rows]] = 1.0
        return H

    def update(
        self, z: np.ndarray, R: np.ndarray, idx: np.ndarray, angle: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """Measurement update with z = H x + v; returns (ỹ, P^y, log p(ỹ)) of the lecture's formula.

        log p(ỹ) = −½ (m log 2π + log|P^y| + ỹ^T (P^y)^{−1} ỹ), P^y = H P_{k|k−1} H^T + R.
        """
        z = np.asarray(z, float)
        R = np.asarray(R, float)
        H = self.measurement_matrix(idx)
        residual = _residual(angle)
        kf = self.kf
        if self.method == 'ukf':
            # sigma points of the current (x, P): what predict() leaves, and right after reset/initialize/restore
            kf.sigmas_f = kf.points_fn.sigma_points(kf.x, kf.P)
            kf.residual_z = residual
            kf.update(z, R=R, hx=lambda s: H @ s)
        else:
            kf.update(z, lambda s: H, lambda s: H @ s, R=R, residual=residual)
        kf.P = 0.5 * (kf.P + kf.P.T)
        y = np.array(kf.y, float).reshape(-1)
        S = np.array(kf.S, float).reshape(len(z), len(z))
        sign, log_det = np.linalg.slogdet(S)
        if sign <= 0 or not (np.isfinite(kf.x).all() and np.isfinite(kf.P).all()):
            raise ValueError(
                'augmented filter: the innovation covariance is not positive definite or the '
                'state is not finite'
            )
        nis = float(y @ np.linalg.solve(S, y))
        return y, S, -0.5 * (nis + log_det + len(z) * LOG_2PI)

    def initialize(self, idx: np.ndarray, z: np.ndarray, R: np.ndarray) -> None:
        """States measured by z (idx ≥ 0) set from it: x̂ = z, P = R on them, cross-covariances 0."""
        idx = np.asarray(idx)
        k = np.flatnonzero(idx >= 0)
        s = idx[k]
        x, P = self.kf.x.copy(), self.kf.P.copy()
        P[s, :] = 0.0
        P[:, s] = 0.0
        x[s] = np.asarray(z, float)[k]
        P[np.ix_(s, s)] = np.asarray(R, float)[np.ix_(k, k)]
        self.kf.x, self.kf.P = x, P


def _residual(angle: np.ndarray | None) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """z − ẑ, with the marked components wrapped to [−π, π)."""
    if angle is None or not np.any(angle):
        return np.subtract
    mask = np.asarray(angle, bool)

    def residual(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        d: np.ndarray = np.subtract(a, b)
        d[..., mask] = (d[..., mask] + math.pi) % (2.0 * math.pi) - math.pi
        return d

    return residual


# ----------------------------------------------------------------------------- a model of the bank


@dataclass(frozen=True)
class AugmentedModel(MotionModel):
    """A linear model whose parameters ``estimate`` are states (kind augmented_linear).

    ``discretise`` is the linear model at the configured parameter values, so it is a MotionModel too.
    """

    estimate: tuple[str, ...] = ()
    parameter_models: tuple[ParameterModel, ...] = ()
    filter: str = 'ukf'

    def new_filter(self) -> AugmentedFilter:
        return AugmentedFilter(
            self.spec,
            self.estimate,
            self.parameter_models,
            self.filter,
            self.initial_state,
            self.initial_covariance,
        )


def augmented_model(
    model: MotionModel,
    estimate: Sequence[str],
    parameter_models: Sequence[ParameterModel],
    method: str = 'ukf',
) -> AugmentedModel:
    """A linear MotionModel turned into an augmented one (same name, states, initial state)."""
    if model.kind not in ('linear', KIND):
        raise ValueError(
            f'model {model.name} is of kind {model.kind}; parameters can be estimated only in a '
            'linear model'
        )
    return AugmentedModel(
        model.name,
        KIND,
        model.states,
        model.discretise,
        model.initial_state,
        model.initial_covariance,
        model.initialize_from_first_measurement,
        dict(model.spec),
        estimate=tuple(estimate),
        parameter_models=tuple(parameter_models),
        filter=method,
    )


# ----------------------------------------------------------------------------- IMM across members


def imm_mixing(
    mu: np.ndarray, M: np.ndarray, X: np.ndarray, P: np.ndarray, own: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IMM interaction: c̄_j = Σ_i M_ij μ_i, μ_{i|j} = M_ij μ_i / c̄_j, x̂^{0j} = Σ_i μ_{i|j} x̂^{i→j},
    P^{0j} = Σ_i μ_{i|j} (P^{i→j} + (x̂^{i→j} − x̂^{0j})(x̂^{i→j} − x̂^{0j})^T), by the compiled
    :func:`kernel.imm_mix` (the linear bank's).

    ``M[i, j]`` is P(model i → model j), rows summing to 1.  With unequal state spaces the
    source estimate x̂^{i→j} is model i's estimate of the states both models have, with the states
    only model j has filled in from model j's own estimate and covariance (cross-covariance zero);
    states model j lacks are zero.  For equal state spaces this is the standard IMM.
    Returns (c̄, x̂^0, P^0).
    """
    J, n = X.shape
    cbar, X0, P0 = np.empty(J), np.empty((J, n)), np.empty((J, n, n))
    local = np.where(np.asarray(own, bool), 0, -1).astype(np.int64).ravel()
    kernel.imm_mix(
        np.ascontiguousarray(mu, np.float64),
        np.ascontiguousarray(M, np.float64).ravel(),
        np.ascontiguousarray(X, np.float64),
        np.ascontiguousarray(P, np.float64),
        local,
        cbar,
        X0,
        P0,
        np.empty(n),
    )
    return cbar, X0, P0


# ----------------------------------------------------------------------------- the bank


def make_bank(
    models: Sequence[MotionModel],
    priors: np.ndarray,
    fused_state: Sequence[str],
    mode: str = 'static',
    min_probability: float = 0.0,
    transition_matrix: np.ndarray | None = None,
    transition_rates: np.ndarray | None = None,
    general: bool = False,
) -> FilterBank | AugmentedBank:
    """A FilterBank, or an AugmentedBank (same interface) when some model is an AugmentedModel or a
    NonlinearModel, or when ``general`` (some measurement is a linear combination of quantities)."""
    if general or any(isinstance(m, (AugmentedModel, NonlinearModel)) for m in models):
        return AugmentedBank(
            models, priors, fused_state, mode, min_probability, transition_matrix, transition_rates
        )
    return FilterBank(
        models, priors, fused_state, mode, min_probability, transition_matrix, transition_rates
    )


ZERO_STATE = ''
"""A state of the inner linear bank that no model has (0, variance 0): what a linear model predicts for a
measured quantity it lacks."""


@dataclass(frozen=True)
class Layout:
    """One measurement's rows (each a linear combination of quantities) as every part of the bank sees it:
    ``inner`` the inner linear bank's H = I[inner], ``member`` per member its rows (local indices of an
    augmented member, :class:`MemberRows` of an EKF member)."""

    rows: tuple[tuple[tuple[str, float], ...], ...]
    inner: np.ndarray
    member: tuple[Any, ...]
    packed: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)
    """The rows packed for :func:`~mm_estimator.core.ekf_kernel.bank_step` (made on first use)."""


class _Member:
    """An AugmentedFilter placed in the bank's union state space."""

    def __init__(self, model: AugmentedModel, union: dict[str, int], n: int):
        self.model = model
        self.filter = model.new_filter()
        self.local = np.full(n, -1)  # union index -> own state index, −1 if not a state of it
        for i, s in enumerate(model.states):
            self.local[union[s]] = i
        self.slots = np.array([union[s] for s in model.states])
        self.block = np.ix_(self.slots, self.slots)
        self.reset()

    def reset(self) -> None:
        self.filter.reset()
        self.pending = np.zeros(len(self.model.states), bool)
        if self.model.initialize_from_first_measurement:
            self.pending[:] = True

    def rows(self, rows: Sequence[Sequence[tuple[str, float]]]) -> np.ndarray:
        """Local index per row (−1: a quantity the model lacks); ValueError for a combination of its states."""
        own = {s: i for i, s in enumerate(self.model.states)}
        local = []
        for terms in rows:
            mine = [(q, c) for q, c in terms if q in own]
            if not mine:
                local.append(-1)
            elif len(mine) == 1 and mine[0][1] == 1.0:
                local.append(own[mine[0][0]])
            else:
                raise ValueError(
                    f'model {self.model.name} ({KIND}) measures single states; '
                    f'{" + ".join(f"{c:g}*{q}" for q, c in terms)} combines its states'
                )
        return np.array(local, int)

    def predict(self, dt: float) -> None:
        self.filter.predict(dt)

    def pending_in(self, local: np.ndarray) -> bool:
        return bool(self.pending[local[local >= 0]].any())

    def initialize(self, local: np.ndarray, z: np.ndarray, R: np.ndarray) -> None:
        keep = np.where(local >= 0, self.pending[np.maximum(local, 0)], False)
        self.filter.initialize(np.where(keep, local, -1), z, R)
        self.pending[local[keep]] = False

    def update(
        self, local: np.ndarray, z: np.ndarray, R: np.ndarray, angle: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, float]:
        return self.filter.update(z, R, local, angle)

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        k = len(self.slots)
        return self.filter.x[:k], self.filter.P[:k, :k]

    def snapshot(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.filter.x.copy(), self.filter.P.copy(), self.pending.copy()

    def restore(self, snap: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
        self.filter.x, self.filter.P, self.pending = snap[0].copy(), snap[1].copy(), snap[2].copy()


class _EKF:
    """An EKFMember placed in the bank's union state space."""

    def __init__(self, model: NonlinearModel, union: dict[str, int]):
        self.model = model
        self.filter = EKFMember(model)
        self.slots = np.array([union[s] for s in model.states])
        self.block = np.ix_(self.slots, self.slots)

    def reset(self) -> None:
        self.filter.reset()

    def rows(self, rows: Sequence[Sequence[tuple[str, float]]]) -> MemberRows:
        return member_rows(self.model, rows)

    def predict(self, dt: float) -> None:
        self.filter.predict(dt)

    @property
    def pending(self) -> np.ndarray:
        """Own states still to be taken from the first measurement of them."""
        return self.filter.pending

    def pending_in(self, rows: MemberRows) -> bool:
        return self.filter.pending_in(rows)

    def initialize(self, rows: MemberRows, z: np.ndarray, R: np.ndarray) -> None:
        self.filter.initialize(rows, z, R)

    def update(
        self, rows: MemberRows, z: np.ndarray, R: np.ndarray, angle: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, float]:
        return self.filter.update(rows, z, R, angle)

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        return self.filter.x, self.filter.P

    def set_state(self, x: np.ndarray, P: np.ndarray) -> None:
        self.filter.x, self.filter.P = np.array(x, float), 0.5 * (P + P.T)

    def snapshot(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.filter.snapshot()

    def restore(self, snap: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
        self.filter.restore(snap)


def _rows_of(parts: Sequence[np.ndarray], dtype: type) -> np.ndarray:
    """The 1-d arrays ``parts`` as the rows of one 2-d array (at least one column), each row's length
    given beside it by the caller; the rest of a row is never read."""
    out: np.ndarray = np.zeros(
        (len(parts), max(1, max((len(p) for p in parts), default=0))), dtype
    )
    for k, p in enumerate(parts):
        out[k, : len(p)] = p
    return out


class AugmentedBank:
    """Fixed linear models (one batched FilterBank) beside augmented models (UKF/EKF on [x; θ]) and
    nonlinear models (EKF members), with the lecture's probabilities.

    p(m^j|Y_k) ∝ p(ỹ_k|m^j) p(m^j|Y_{k−1}) (bayes_update), floored in mode floored (apply_floor); each
    model's p(ỹ|m^j) from its own filter: N(ỹ; 0, H P Hᵀ + R), H the Jacobian for an EKF member.  Mode
    imm (not with augmented models): before each update, the IMM interaction over the union state space
    with unbiased mixing across unequal state spaces (:func:`imm_mixing`; an angle state of the target is
    mixed with the sources' angles unwrapped about it), c̄ = μ M(dt), posterior ∝ p(ỹ|m^j) c̄_j.
    Same interface as FilterBank (step, fused, probabilities, measurement_indices, model_estimate, reset,
    t_ns).  Fusion on the fused states: a state or a derived quantity of each model (the mean of a derived
    quantity q(x̂), its covariance ∇q P ∇qᵀ), 0 for one it lacks; an angle is averaged unwrapped about the
    most probable model's value.

    Without augmented models a step (but one that initialises a state from the measurement) is one
    compiled call, :func:`~mm_estimator.core.ekf_kernel.bank_step`, on the inner bank's arrays and the
    EKF members' (whose x, P are views of the bank's EX, EP rows); the Python step below is the one of
    banks with augmented models and of initialising steps.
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
        if mode not in ('static', 'floored', 'imm'):
            raise ValueError(f'mode must be static, floored or imm, got {mode!r}')
        if mode == 'imm' and any(isinstance(m, AugmentedModel) for m in models):
            raise ValueError(
                f'mode {mode!r} is not supported with augmented models; use static or floored'
            )
        if mode == 'imm' and transition_matrix is None and transition_rates is None:
            raise ValueError('mode imm needs a transition matrix or transition rates')
        self.models = tuple(models)
        self.mode = mode
        self.floor = min_probability if mode != 'static' else 0.0
        self.transition = (
            None if transition_matrix is None else np.asarray(transition_matrix, float)
        )
        self.switching = None if transition_rates is None else MarkovSwitching(transition_rates)
        self.fused_state = tuple(fused_state)
        self.state_names = union_state(self.fused_state, self.models)
        self.index = {s: i for i, s in enumerate(self.state_names)}
        self.J, self.n, self.nf = len(self.models), len(self.state_names), len(self.fused_state)
        self.priors = np.asarray(priors, float) / np.sum(priors)
        special = (AugmentedModel, NonlinearModel)
        self.linear = [j for j, m in enumerate(self.models) if not isinstance(m, special)]
        self.augmented = [j for j, m in enumerate(self.models) if isinstance(m, special)]
        self.inner = (
            FilterBank(
                [self.models[j] for j in self.linear],
                np.ones(len(self.linear)),
                self.state_names + (ZERO_STATE,),
                'static',
            )
            if self.linear
            else None
        )
        self.members: list[_Member | _EKF] = [
            _EKF(m, self.index)
            if isinstance(m, NonlinearModel)
            else _Member(cast(AugmentedModel, m), self.index, self.n)
            for m in (self.models[j] for j in self.augmented)
        ]
        self.own = np.zeros((self.J, self.n), bool)
        for j, m in enumerate(self.models):
            self.own[j, [self.index[s] for s in m.states]] = True
        self.angle_states = sorted(
            {
                self.index[s]
                for m in self.models
                if isinstance(m, NonlinearModel)
                for s in m.angles
                if s in m.states
            }
        )
        self.fused_angles = [
            r
            for r, s in enumerate(self.fused_state)
            if any(isinstance(m, NonlinearModel) and s in m.angles for m in self.models)
        ]
        self._layouts: dict[bytes, Layout] = {}
        self._fused_cache: tuple[np.ndarray, np.ndarray] | None = None
        # linear models and EKF members only: a step is one compiled call (ekf_kernel.bank_step)
        self._compiled = bool(self.members) and all(isinstance(m, _EKF) for m in self.members)
        if self._compiled:
            self._describe()
        self.reset()

    def _describe(self) -> None:
        """The compiled step's description of the bank: the EKF members' means and covariances in
        EX (K, dmax) and EP (K, dmax²) (each member's x and P are views of its rows), their kinds and
        parameters, every model's union slots, union -> own index, the fused rows of each member."""
        J, n, nf = self.J, self.n, self.nf
        ekf = [cast(_EKF, m) for m in self.members]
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
        self._which = np.array([int(j in self.augmented) for j in range(J)], np.int64)
        dims = [m.dim for m in self.models]
        self._dims = np.array(dims, np.int64)
        self._uslots = np.zeros((J, max(dims)), np.int64)
        self._local = np.full((J, n), -1, np.int64)
        for j, model in enumerate(self.models):
            slots = [self.index[s] for s in model.states]
            self._uslots[j, : len(slots)] = slots
            self._local[j, slots] = np.arange(len(slots))
        self._local_flat = self._local.ravel()
        fused = [m.rows([((q, 1.0),) for q in self.fused_state]) for m in ekf]
        self._fterms = np.zeros((K, nf, ekf_kernel.TERM_WIDTH), np.int64)
        self._fcoefs = np.zeros((K, nf, 3))
        self._fcount = np.array([len(r.terms) for r in fused], np.int64)
        for k, r in enumerate(fused):
            self._fterms[k, : len(r.terms)] = r.terms
            self._fcoefs[k, : len(r.terms)] = r.coefs
        self._unwrap = np.array(self.angle_states, np.int64)
        self._fangles = np.array(self.fused_angles, np.int64)
        if self.inner is None:
            empty = np.zeros((0, n + 1), np.int64)
            self._no_linear = (
                np.zeros((0, n + 1)),
                np.zeros((0, n + 1, n + 1)),
                kernel.pack_ints(nf, 0, empty[:, 0], empty[:, 0], empty[:, :1], empty, empty),
                kernel.pack_reals(0.0, np.zeros(0), np.zeros(0), np.zeros(0)),
            )
        self._no_mixing = np.zeros(J * J)

    def _packed(self, layout: Layout) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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

    def _sync_members(self) -> None:
        """Each EKF member's x and P as views of its rows of EX, EP (copied in when it was given new arrays)."""
        for m, (xv, Pv) in zip(self.members, self._views):
            f = m.filter
            if f.x is not xv:
                xv[:] = f.x
                f.x = xv
            if f.P is not Pv:
                Pv[:] = f.P
                f.P = Pv

    def reset(self) -> None:
        """Filters and probabilities back to their priors; time forgotten."""
        self._fused_cache = None
        self._settled = False  # some state may be pending initialisation
        if self.inner is not None:
            self.inner.reset()
        for m in self.members:
            m.reset()
        self.probabilities = self.priors.copy()
        self.t_ns: int | None = None
        self.steps = 0

    def quantities(self) -> set[str]:
        """Every name a measurement row may use: the union states and the models' derived quantities."""
        names = set(self.state_names)
        for m in self.models:
            if isinstance(m, NonlinearModel):
                names.update(m.derived)
        return names

    def measurement_indices(self, states: Sequence[str]) -> np.ndarray | Layout:
        """H as indices into the union state (H = I[idx]) when every row is one state, else the rows'
        :class:`Layout` (rows: a state, a derived quantity or a linear combination such as 'wz + gyro_bias_z')."""
        rows = tuple(parse_combination(s) for s in states)
        if all(is_plain(r) and r[0][0] in self.index for r in rows):
            return np.array([self.index[r[0][0]] for r in rows])
        return self.layout(rows)

    def layout(self, rows: tuple[tuple[tuple[str, float], ...], ...]) -> Layout:
        """The rows as the inner bank and every member evaluates them; ValueError naming a quantity no model
        has, or a combination the linear models cannot measure (their H selects one state per row)."""
        known = self.quantities()
        for terms in rows:
            unknown = [q for q, _ in terms if q not in known]
            if unknown:
                raise ValueError(
                    f'measured quantities {unknown} are neither states nor derived quantities of any '
                    f'model; known: {sorted(known)}'
                )
        inner = []
        linear_states = {s for j in self.linear for s in self.models[j].states}
        for terms in rows:
            mine = [(q, c) for q, c in terms if q in linear_states]
            if not mine:
                inner.append(self.n)  # ZERO_STATE
            elif len(mine) == 1 and mine[0][1] == 1.0:
                inner.append(self.index[mine[0][0]])
            else:
                raise ValueError(
                    f'the linear models measure one state per row; '
                    f'{" + ".join(f"{c:g}*{q}" for q, c in terms)} combines their states '
                    f'{[q for q, _ in mine]}'
                )
        return Layout(rows, np.array(inner), tuple(m.rows(rows) for m in self.members))

    def _as_layout(self, idx: np.ndarray | slice | Layout) -> Layout:
        if isinstance(idx, Layout):
            return idx
        idx = np.arange(self.n)[idx]
        key = idx.tobytes()
        hit = self._layouts.get(key)
        if hit is None:
            hit = self._layouts[key] = self.layout(
                tuple(((self.state_names[i], 1.0),) for i in idx.tolist())
            )
        return hit

    def markov_matrix(self, dt_ns: int) -> np.ndarray:
        """The IMM transition matrix of a step of dt_ns (:func:`~mm_estimator.core.switching.transition_at`)."""
        return transition_at(self.switching, self.transition, dt_ns)

    # ------------------------------------------------------------------ one measurement

    def step(
        self,
        t_ns: int,
        idx: np.ndarray | slice | Layout,
        z: np.ndarray,
        R: np.ndarray,
        angle: np.ndarray | None = None,
        gate: float = 0.0,
    ) -> StepResult:
        """Predict every model to t_ns, update with z = h(x) + v, update the probabilities (FilterBank.step)."""
        if self.t_ns is not None and t_ns < self.t_ns:
            raise ValueError(f'stamp {t_ns} ns is before the last processed stamp {self.t_ns} ns')
        layout = self._as_layout(idx)
        self._fused_cache = None
        if self._compiled and np.ndim(R) == 2 and not self._pending(layout):
            return self._compiled_step(t_ns, layout, z, R, angle, gate)
        snap = self._snapshot()
        try:
            result = self._step(
                t_ns, layout, np.asarray(z, float), np.asarray(R, float), angle, gate
            )
        except (ValueError, np.linalg.LinAlgError):
            self._restore(snap)
            raise
        if result.status == 'gated':
            self._restore(snap)
        return result

    def _pending(self, layout: Layout) -> bool:
        """Whether some state this measurement measures is still to be initialised from it (once no state of
        any model is, until reset or restore: no)."""
        if self._settled:
            return False
        inner = self.inner
        if not (
            (inner is not None and bool(inner.pending.any()))
            or any(bool(m.pending.any()) for m in self.members)
        ):
            self._settled = True
            return False
        if inner is not None and bool(inner.pending[:, layout.inner].any()):
            return True
        return any(m.pending_in(r) for m, r in zip(self.members, layout.member))

    def _compiled_step(
        self,
        t_ns: int,
        layout: Layout,
        z: np.ndarray,
        R: np.ndarray,
        angle: np.ndarray | None,
        gate: float,
    ) -> StepResult:
        """The step of a bank of linear models and EKF members in one call of
        :func:`~mm_estimator.core.ekf_kernel.bank_step` (nothing changed unless it is UPDATED)."""
        last = self.t_ns
        dt_ns = 0 if last is None else t_ns - last
        self._sync_members()
        inner = self.inner
        if inner is not None:
            LX, LP, lints = inner._x, inner._P, inner._ints
            lreals = inner._reals if inner._plain else inner._reals_for(dt_ns)
        else:
            LX, LP, lints, lreals = self._no_linear
        mix = self.mode == 'imm' and last is not None
        M = (
            np.ascontiguousarray(self.markov_matrix(dt_ns), np.float64).ravel()
            if mix
            else self._no_mixing
        )
        terms, coefs, count = self._packed(layout)
        z = np.ascontiguousarray(z, np.float64)
        J, m, nf = self.J, len(z), self.nf
        mask = np.zeros(m, np.bool_) if angle is None else np.ascontiguousarray(angle, np.bool_)
        out = np.empty(kernel.out_size(J, nf, m))
        status = ekf_kernel.bank_step(
            LX, LP, lints, lreals, self._EX, self._EP, self._ekind, self._eints, self._epar,
            self._eang, self._which, self._dims, self._uslots, self._local_flat, terms, coefs,
            count, self._fterms, self._fcoefs, self._fcount, self._unwrap, self._fangles,
            np.ascontiguousarray(self.probabilities, np.float64), M, float(self.floor), mix, z,
            np.ascontiguousarray(R, np.float64), mask, dt_ns * 1e-9, float(gate), out,
        )  # fmt: skip
        if status == kernel.UPDATED:
            self.probabilities = out[:J]
            self.t_ns = t_ns
            self.steps += 1
            if inner is not None:
                inner.t_ns = t_ns
                inner.steps += 1
                inner._stale()
            self._fused_cache = (out[J : J + nf], out[J + nf : J + nf + nf * nf].reshape(nf, nf))
            return StepResult.from_block('updated', out, J, m, nf)
        return StepResult.not_updated(status, out, J, m, nf)

    def _step(
        self,
        t_ns: int,
        layout: Layout,
        z: np.ndarray,
        R: np.ndarray,
        angle: np.ndarray | None,
        gate: float,
    ) -> StepResult:
        dt = 0.0 if self.t_ns is None else (t_ns - self.t_ns) * 1e-9
        inner_idx = layout.inner
        pending_lin = self.inner is not None and bool(self.inner.pending[:, inner_idx].any())
        pending_aug = [m.pending_in(r) for m, r in zip(self.members, layout.member)]
        if pending_lin or any(pending_aug):
            if self.inner is not None:
                if pending_lin:
                    self.inner.step(t_ns, inner_idx, z, R, angle, 0.0)
                else:
                    self._inner_predict(t_ns)
            for m, r, pend in zip(self.members, layout.member, pending_aug):
                m.predict(dt)
                if pend:
                    m.initialize(r, z, R)
            self.t_ns = t_ns
            return StepResult('initialized', None, None, None, None)

        prior = self.probabilities
        if self.mode == 'imm' and self.t_ns is not None:
            prior = self._mix(t_ns - self.t_ns)
        J, mdim = self.J, len(z)
        y = np.zeros((J, mdim))
        S = np.zeros((J, mdim, mdim))
        loglik = np.zeros(J)
        if self.inner is not None:
            res = self.inner.step(t_ns, inner_idx, z, R, angle, 0.0)
            y[self.linear], S[self.linear], loglik[self.linear] = (
                res.innovation,
                res.innovation_covariance,
                res.log_likelihood,
            )
        for j, m, r in zip(self.augmented, self.members, layout.member):
            m.predict(dt)
            y[j], S[j], loglik[j] = m.update(r, z, R, angle)
        w, nis = np.empty((J, mdim)), np.empty(J)
        if not whiten_stack(y, S, w, nis):  # w^j = L_j^{-1} ỹ^j, P^{yj} = L_j L_j^T, nis = |w^j|²
            raise ValueError('innovation or its covariance is not finite; measurement not used')
        if gate > 0.0 and nis.min() > gate * gate:
            return StepResult('gated', y, S, nis, None, w)
        self.probabilities = posterior(list(map(float, prior)), loglik.tolist(), self.floor)
        self.t_ns = t_ns
        self.steps += 1
        return StepResult('updated', y, S, nis, loglik, w)

    def _mix(self, dt_ns: int) -> np.ndarray:
        """The IMM interaction (:func:`imm_mixing`) on the union states; sets every filter to its mixed
        estimate and returns c̄ = μ M(dt).  For a target j that has an angle state, the sources' angles are
        first unwrapped about x̂^j's (so that −π + ε and π − ε mix to ±π, not to 0)."""
        X, P = self.union_estimates()
        mu = np.asarray(self.probabilities, float)
        M = self.markov_matrix(dt_ns)
        if not self.angle_states or self._angles_close(X):
            cbar, X0, P0 = imm_mixing(mu, M, X, P, self.own)
        else:
            X0, P0 = np.zeros_like(X), np.zeros_like(P)
            cbar = mu @ M
            for j in range(self.J):
                Xa = X.copy()
                for a in self.angle_states:
                    if self.own[j, a]:
                        Xa[:, a] = (
                            X[j, a] + (X[:, a] - X[j, a] + math.pi) % (2 * math.pi) - math.pi
                        )
                _, Xm, Pm = imm_mixing(mu, M, Xa, P, self.own)
                X0[j], P0[j] = Xm[j], Pm[j]
        if self.inner is not None:
            n = self.n
            Xi = np.zeros((len(self.linear), n + 1))
            Pi = np.zeros((len(self.linear), n + 1, n + 1))
            Xi[:, :n], Pi[:, :n, :n] = X0[self.linear], P0[self.linear]
            self.inner.x = Xi
            self.inner.P = 0.5 * (Pi + Pi.transpose(0, 2, 1))
        for j, m in zip(self.augmented, self.members):
            assert isinstance(m, _EKF)
            m.set_state(X0[j, m.slots], P0[j][m.block])
        return cbar

    def _angles_close(self, X: np.ndarray) -> bool:
        """Whether the models owning each angle state agree on it to within π (unwrapping changes nothing)."""
        for a in self.angle_states:
            v = X[self.own[:, a], a]
            if v.size > 1 and float(v.max() - v.min()) >= math.pi:
                return False
        return True

    def _inner_predict(self, t_ns: int) -> None:
        """Predict the linear models to t_ns without an update (another model initialises from this measurement)."""
        if self.inner is not None:
            self.inner.predict_to(t_ns)

    def snapshot(self) -> tuple[Any, ...]:
        """A copy of the bank's state (filters, probabilities, time) for :meth:`restore`."""
        return self._snapshot()

    def restore(self, snap: tuple[Any, ...]) -> None:
        self._restore(snap)

    def _snapshot(self) -> tuple[Any, ...]:
        inner = (
            None
            if self.inner is None
            else (
                self.inner.x.copy(),
                self.inner.P.copy(),
                self.inner.pending.copy(),
                self.inner.t_ns,
                self.inner.steps,
                self.inner.probabilities.copy(),
            )
        )
        return (
            inner,
            [m.snapshot() for m in self.members],
            self.probabilities.copy(),
            self.t_ns,
            self.steps,
        )

    def _restore(self, snap: tuple[Any, ...]) -> None:
        self._fused_cache = None
        self._settled = False
        inner, members, self.probabilities, self.t_ns, self.steps = snap
        if inner is not None and self.inner is not None:
            (
                self.inner.x,
                self.inner.P,
                self.inner.pending,
                self.inner.t_ns,
                self.inner.steps,
                self.inner.probabilities,
            ) = inner
        for m, s in zip(self.members, members):
            m.restore(s)

    # ------------------------------------------------------------------ outputs

    def union_estimates(self) -> tuple[np.ndarray, np.ndarray]:
        """Every model's mean (J, n) and covariance (J, n, n) in the union state space (0 outside its states)."""
        X = np.zeros((self.J, self.n))
        P = np.zeros((self.J, self.n, self.n))
        if self.inner is not None:
            n = self.n
            X[self.linear], P[self.linear] = self.inner.x[:, :n], self.inner.P[:, :n, :n]
        for j, m in zip(self.augmented, self.members):
            x, Pm = m.state()
            X[j, m.slots] = x
            P[j][m.block] = Pm
        return X, P

    def fused(self) -> tuple[np.ndarray, np.ndarray]:
        """Fused mean Σ p_j x̂_j and covariance Σ p_j (P_j + d_j d_j^T), d_j = x̂_j − x̂, on the fused states
        (derived quantities of the EKF members; angles unwrapped about the most probable model's)."""
        if self._fused_cache is not None:  # the compiled step's
            return self._fused_cache[0].copy(), self._fused_cache[1].copy()
        nf, p = self.nf, self.probabilities
        Xf = np.zeros((self.J, nf))
        Pf = np.zeros((self.J, nf, nf))
        if self.inner is not None:
            Xf[self.linear], Pf[self.linear] = self.inner.x[:, :nf], self.inner.P[:, :nf, :nf]
        for j, m in zip(self.augmented, self.members):
            if isinstance(m, _EKF):
                Xf[j], Pf[j] = m.filter.moments(self.fused_state)
            else:
                x, Pm = m.state()
                sel = m.slots < nf
                rows = m.slots[sel]
                Xf[j, rows] = x[sel]
                Pf[j][np.ix_(rows, rows)] = Pm[np.ix_(sel, sel)]
        ref = int(np.argmax(p))
        for r in self.fused_angles:
            Xf[:, r] = Xf[ref, r] + (Xf[:, r] - Xf[ref, r] + math.pi) % (2 * math.pi) - math.pi
        mean, cov = np.empty(nf), np.empty((nf, nf))
        kernel.fuse(Xf, Pf, np.ascontiguousarray(p, np.float64), nf, mean, cov)
        for r in self.fused_angles:
            mean[r] = (mean[r] + math.pi) % (2 * math.pi) - math.pi
        return mean, 0.5 * (cov + cov.T)

    def model_estimate(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Model j's own mean and covariance, in its own state order (without its parameter states)."""
        if j in self.augmented:
            x, P = self.members[self.augmented.index(j)].state()
            return x.copy(), P.copy()
        assert self.inner is not None
        return self.inner.model_estimate(self.linear.index(j))

    def parameter_estimates(self) -> dict[str, dict[str, tuple[float, float]]]:
        """{model: {parameter: (θ̂, std)}} of the augmented models."""
        return {
            m.model.name: {
                n: (float(v), float(s))
                for n, v, s in zip(m.filter.estimate, m.filter.theta, m.filter.theta_std)
            }
            for m in self.members
            if isinstance(m, _Member)
        }
