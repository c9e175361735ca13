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
an augmented model sit in a bank beside fixed linear models
(:class:`~mm_estimator.core.member_bank.AugmentedBank`): its probability follows the lecture's
recursion from its own innovation likelihood.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg

from mm_estimator.core.bank import LOG_2PI
from mm_estimator.core.models import (
    MotionModel,
    compile_entries,
    compile_expression,
    expm_small,
    van_loan,
)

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
