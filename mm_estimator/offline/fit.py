"""Offline maximum-likelihood estimation of a linear model's parameters from a bag.

The lecture's grey-box ML method: for a parameter vector θ the Kalman filter of the model gives the
output prediction errors (innovations) ỹ_k and their covariances P^y_k = H P_{k|k−1} H^T + R_k, and

    L(θ) = Σ_k log p(ỹ_k|θ),   log p(ỹ_k|θ) = −½ (m_k log 2π + log|P^y_k| + ỹ_k^T (P^y_k)^{−1} ỹ_k),

    θ̂_ML = argmax_θ L(θ).

The bag's measurements are read ONCE, through the same :class:`~mm_estimator.estimator.routing.Estimator`
as replay and the node (same readers, rotations and rejections), and replayed for every θ through a
:class:`~mm_estimator.core.bank.FilterBank` whose J "models" are the one model at J different parameter
vectors: one pass over the data gives L at the centre and at all finite-difference points of a
gradient or a Hessian (StepResult.log_likelihood is (J,)).  The bank predicts over each actual
stamp difference, so irregular sampling and missing samples are handled exactly (F, Q cached per
distinct dt).  Measurements that initialise states (initialize_from_first_measurement) do not
contribute.  Measurement gates are NOT applied: L(θ) must be a smooth function of θ.

Estimable names: a linear model's ``parameter_names``, or the ``q`` of a kinematic kind
(``q[<axis>]`` when q is given per axis), and ``r:<measurement>`` (``r:<measurement>[i]``
when it has several) for the variances of a measurement with ``noise: variances``; for a ``rotate_by``
measurement those are the body-frame vector's three variances, rotated at each step as replay rotates
them (R_k = G_k diag(r) G_kᵀ, G_k the rows of that step's rotation).

Parametrisation: a parameter is optimised as log θ when it is positive (``positive`` list, default:
every parameter whose start value is > 0; variances always), else as θ; default bounds for a
positive parameter are [θ₀/1000, 1000 θ₀].  Standard errors are from the observed information: the
central-difference Hessian of −L at θ̂ in the natural parameters (step h_i = 10⁻³·|θ̂_i|, or 10⁻³ when
θ̂_i = 0), Cov(θ̂) ≈ H⁻¹; the fit counts as converged when H is positive definite and the remaining
Newton step |H⁻¹ g| is below 0.05 standard errors for every parameter.  AIC = 2p − 2L, BIC = p ln N − 2L with N the number of contributing
measurement vectors.  A nested model (a subset left free, the others fixed at their configured
values) is compared by LR = 2 (L_full − L_nested) ~ χ²(p_full − p_nested).
"""

from __future__ import annotations

import math
import re
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy import optimize, stats

from mm_estimator.config.params import (
    Config,
    MeasurementConfig,
    parse_config,
    write_params_file,
)
from mm_estimator.core.bank import FilterBank
from mm_estimator.core.kinds import build_model
from mm_estimator.core.models import (
    MotionModel,
    linear_discretiser,
    uses_parameter,
)
from mm_estimator.estimator.routing import Estimator
from mm_estimator.offline.replay import decoded_runs

HESSIAN_STEP = 1e-3
"""Relative step of the central-difference Hessian (natural parameters)."""
GRADIENT_STEP = 1e-5
"""Absolute step of the central-difference gradient in the optimised (log or natural) coordinates."""
CONVERGED_SE = 0.05
"""An estimate is converged when the remaining Newton step is below this many standard errors."""
DEFAULT_RANGE = 1e3
"""Default bounds of a positive parameter: [θ₀ / DEFAULT_RANGE, θ₀ · DEFAULT_RANGE]."""

METHODS = ('L-BFGS-B', 'trust-exact', 'Nelder-Mead', 'Powell')
Progress = Callable[[str], None]


class FitError(ValueError):
    """A fit that cannot be done as asked: the message names the parameter, model or topic."""


# ----------------------------------------------------------------------------- the data, read once


@dataclass(frozen=True)
class Step:
    """One measurement as the bank used it: z = H x + v, v ~ N(0, R), H = I[idx] (model's own states)."""

    t_ns: int
    measurement: int
    idx: np.ndarray
    z: np.ndarray
    R: np.ndarray
    angle: np.ndarray | None
    G: np.ndarray | None = None
    """rotate_by: the rows of the rotation that R came through, R = G diag(variances) Gᵀ."""


@dataclass
class FitProblem:
    """A linear model, its configured parameters, and a bag's measurements ready to be re-filtered."""

    bag: str
    model: MotionModel
    parameter_names: tuple[str, ...]
    parameter_values: np.ndarray
    measurements: tuple[MeasurementConfig, ...]
    steps: list[Step]
    noise_names: dict[str, tuple[int, int]]
    """'r:<measurement>[i]' -> (measurement index, variance component)."""
    rejected: dict[str, dict[str, int]] = field(default_factory=dict)

    @property
    def known_names(self) -> tuple[str, ...]:
        return self.parameter_names + tuple(self.noise_names)

    def start_value(self, name: str) -> float:
        """The configured value of a parameter or measurement variance."""
        if name in self.noise_names:
            mi, comp = self.noise_names[name]
            return float(self.measurements[mi].variances[comp])
        return float(self.parameter_values[self.parameter_names.index(name)])

    def check_names(self, names: Sequence[str]) -> None:
        """FitError for an unknown name, a duplicate, or a parameter that does not enter the model."""
        if not names:
            raise FitError(
                'nothing to estimate: name at least one parameter '
                f'(known for model {self.model.name}: {list(self.known_names)})'
            )
        canonical = [self.noise_names.get(n, n) for n in names]
        if len(set(canonical)) != len(canonical):
            raise FitError(f'parameters to estimate name one quantity twice: {list(names)}')
        spec = self.model.spec or {}
        keys = ('A', 'Q_c') if spec.get('time') == 'continuous' else ('F', 'Q')
        for name in names:
            if name not in self.known_names:
                raise FitError(
                    f'unknown parameter {name!r} for model {self.model.name}; known: '
                    f'{list(self.known_names)} (model.{self.model.name}.parameter_names, and '
                    f'r:<measurement> for measurements with noise: variances)'
                )
            if (
                self.model.kind == 'linear'
                and name in self.parameter_names
                and not any(uses_parameter(spec[k], name) for k in keys)
            ):
                raise FitError(
                    f'parameter {name!r} does not enter model {self.model.name}: no entry of '
                    f'model.{self.model.name}.{" or .".join(keys)} uses it, so the likelihood '
                    f'does not depend on it'
                )

    def log_likelihoods(self, names: Sequence[str], thetas: np.ndarray) -> tuple[np.ndarray, int]:
        """L(θ_k) for each row θ_k (values of ``names``, natural units) in one pass; −inf where θ_k fails.

        Returns (L (K,), N) with N the number of measurements that contributed.
        """
        thetas = np.atleast_2d(np.asarray(thetas, float))
        K = thetas.shape[0]
        models, ok = [], np.ones(K, bool)
        for k in range(K):
            try:
                models.append(self._model_at(names, thetas[k]))
            except (ValueError, np.linalg.LinAlgError, ZeroDivisionError, OverflowError):
                ok[k] = False
        if not ok.any():
            return np.full(K, -np.inf), 0
        if not ok.all():
            fill = models[0]
            models = [models.pop(0) if good else fill for good in ok]
        R_by_meas = self._variances(names, thetas)
        try:
            L, n = self._run(models, R_by_meas)
        except (ValueError, np.linalg.LinAlgError, FloatingPointError):
            if K == 1:
                return np.full(1, -np.inf), 0
            out, n = np.full(K, -np.inf), 0
            for k in np.flatnonzero(ok).tolist():
                Lk, nk = self.log_likelihoods(names, thetas[k : k + 1])
                out[k], n = Lk[0], int(max(n, nk))
            return out, n
        L = np.where(ok & np.isfinite(L), L, -np.inf)
        return L, int(n)

    def _model_at(self, names: Sequence[str], theta: np.ndarray) -> MotionModel:
        """The model with its parameter_values replaced by θ where named (F(dt), Q(dt) exact for θ);
        a kinematic kind rebuilt with its q (one, or one per axis) from θ."""
        values = self.parameter_values.copy()
        for name, v in zip(names, theta):
            if name in self.parameter_names:
                values[self.parameter_names.index(name)] = v
        m = self.model
        if m.kind in KINEMATIC_KINDS:
            q: float | tuple[float, ...] = (
                float(values[0]) if self.parameter_names == ('q',) else tuple(map(float, values))
            )
            rebuilt = build_model(m.name, m.kind, dict(m.spec, q=q))
            return rebuilt.with_initial(
                m.initial_state, m.initial_covariance, m.initialize_from_first_measurement
            )
        spec = dict(m.spec, parameter_values=tuple(float(v) for v in values))
        return replace(m, discretise=linear_discretiser(spec, values), spec=spec)

    def _variances(self, names: Sequence[str], thetas: np.ndarray) -> dict[int, np.ndarray]:
        """Per measurement with estimated variances: R (K, m, m) = diag(variances of θ_k); for a
        rotate_by measurement the variances (K, 3) of the body-frame vector (each step rotates them)."""
        out: dict[int, np.ndarray] = {}
        for col, name in enumerate(names):
            if name not in self.noise_names:
                continue
            mi, comp = self.noise_names[name]
            if mi not in out:
                base = np.asarray(self.measurements[mi].variances, float)
                if self.measurements[mi].rotate_by:
                    out[mi] = np.repeat(base[None], thetas.shape[0], axis=0)
                else:
                    out[mi] = np.repeat(np.diag(base)[None], thetas.shape[0], axis=0)
            if self.measurements[mi].rotate_by:
                out[mi][:, comp] = thetas[:, col]
            else:
                out[mi][:, comp, comp] = thetas[:, col]
        return out

    def _run(
        self, models: list[MotionModel], R_by_meas: dict[int, np.ndarray]
    ) -> tuple[np.ndarray, int]:
        """Σ_k log p(ỹ_k|θ_j) over the updated steps, for the J models at once."""
        J = len(models)
        bank = FilterBank(models, np.ones(J), self.model.states, 'static')
        total = np.zeros(J)
        n = 0
        scales = [
            np.full(J, mc.noise_scale[0]) if mc.noise_scale else None for mc in self.measurements
        ]
        with np.errstate(over='raise', invalid='raise', divide='ignore'):
            for s in self.steps:
                R = R_by_meas.get(s.measurement, s.R)
                if s.G is not None and R is not s.R:  # rotate_by: R_k = G diag(v_k) Gᵀ
                    R = np.einsum('ia,ka,ja->kij', s.G, R, s.G)
                if R.ndim == 3 and bank.pending[:, s.idx].any():
                    self._initialize_per_model(bank, s, R)
                    continue
                res = bank.step(s.t_ns, s.idx, s.z, R, s.angle, 0.0, scales[s.measurement])
                if res.status == 'updated' and res.log_likelihood is not None:
                    total += res.log_likelihood
                    n += 1
        return total, n

    @staticmethod
    def _initialize_per_model(bank: FilterBank, s: Step, R: np.ndarray) -> None:
        """An initialising step with a per-model R: x̂ = z, P = R_j on the pending states of model j."""
        pending = bank.pending[:, s.idx].copy()
        bank.step(s.t_ns, s.idx, s.z, R[0], s.angle, 0.0)
        idx = np.arange(bank.n)[s.idx]
        P = bank.P.copy()  # assigned whole: the bank's memo keys on P
        for j in range(1, bank.J):
            k = np.flatnonzero(pending[j])
            slots = idx[k]
            P[j][np.ix_(slots, slots)] = R[j][np.ix_(k, k)]
        bank.P = P


KINEMATIC_KINDS = (
    'constant_position',
    'constant_velocity',
    'constant_acceleration',
    'coordinated_turn',
)
"""Kinds whose ``q`` the fit estimates (``q``, or ``q[<axis>]`` per axis when q is given per axis)."""
FITTABLE = ('linear',) + KINEMATIC_KINDS


def linear_model(cfg: Config, model: str | None = None) -> MotionModel:
    """The named model of the config (default: the first of kind linear, else the first kinematic one);
    FitError if it is of another kind."""
    if model is None:
        linear = [m for m in cfg.models if m.kind == 'linear'] or [
            m for m in cfg.models if m.kind in KINEMATIC_KINDS
        ]
        if not linear:
            raise FitError(
                f'no model of kind linear or {", ".join(KINEMATIC_KINDS)} in the parameters '
                f'(models: {[(m.name, m.kind) for m in cfg.models]}); the fit estimates '
                'parameter_names of a linear model or the q of a kinematic one'
            )
        return linear[0]
    for m in cfg.models:
        if m.name == model:
            if m.kind not in FITTABLE:
                raise FitError(
                    f'model {model} is of kind {m.kind}; the fit needs a model of kind linear '
                    f'(with parameter_names) or {", ".join(KINEMATIC_KINDS)} (its q)'
                )
            return m
    raise FitError(f'unknown model {model!r}; models: {list(cfg.model_names)}')


def model_parameters(m: MotionModel) -> tuple[tuple[str, ...], np.ndarray]:
    """(names, configured values) of a model's estimable parameters: a linear model's
    parameter_names; a kinematic kind's ``q`` or, per axis, ``q[<axis>]``."""
    spec = m.spec or {}
    if m.kind in KINEMATIC_KINDS:
        q = spec['q']
        if np.isscalar(q):
            return ('q',), np.array([q], float)
        return tuple(f'q[{a}]' for a in spec['axes']), np.asarray(q, float)
    return tuple(spec['parameter_names']), np.asarray(spec['parameter_values'], float)


def _noise_names(measurements: Sequence[MeasurementConfig]) -> dict[str, tuple[int, int]]:
    """'r:<name>' (one variance) or 'r:<name>[i]' per variance of a noise: variances measurement
    (a rotate_by one: its three body-frame variances)."""
    out: dict[str, tuple[int, int]] = {}
    for mi, m in enumerate(measurements):
        if m.noise != 'variances':
            continue
        if len(m.variances) == 1:
            out[f'r:{m.name}'] = (mi, 0)
        for i in range(len(m.variances)):
            out[f'r:{m.name}[{i}]'] = (mi, i)
    return out


def prepare(
    bag: str | Path, cfg: Config, model: str | None = None, warn: Progress | None = None
) -> FitProblem:
    """Read the bag once through an Estimator of the one model; FitError if no measurement can be used.

    Measurements of states the model does not have are left out (with a warning); a measured topic
    with no messages in the bag is an error.
    """
    warn = warn or (lambda text: print(f'warning: {text}', file=sys.stderr))
    m = linear_model(cfg, model)
    used = tuple(mc for mc in cfg.measurements if set(mc.states) <= set(m.states))
    for mc in cfg.measurements:
        if mc not in used:
            warn(
                f'measurement {mc.name} measures {list(mc.states)}, not all states of model {m.name} '
                f'{list(m.states)}; it is left out of the fit'
            )
    if not used:
        raise FitError(
            f'no measurement measures states of model {m.name} {list(m.states)}; '
            f'measurements: {[(mc.name, list(mc.states)) for mc in cfg.measurements]}'
        )
    # the fitted model's own noise scales (model.<m>.measurement_noise_scale.<name>), one per measurement
    j = cfg.model_names.index(m.name)
    used = tuple(
        replace(mc, noise_scale=(mc.noise_scale[j],)) if mc.noise_scale else mc for mc in used
    )
    single = replace(
        cfg,
        state=m.states,
        mode='static',
        min_probability=0.0,
        transition_matrix=None,
        models=(m,),
        priors=np.ones(1),
        measurements=used,
    )
    est = Estimator(single)
    warnings: list[str] = []
    present: set[str] = set()
    steps = []
    for topic, decoded, k0, k1 in decoded_runs(bag, est, warn=warnings.append):
        present.add(topic)
        for k in range(k0, k1):
            for d in est.decode_decoded(topic, decoded, k):
                steps.append(
                    Step(
                        d.t_ns,
                        used.index(d.stream.cfg),
                        d.stream.idx,
                        d.z,
                        d.R,
                        d.stream.angle,
                        d.G,
                    )
                )
    absent = sorted({mc.topic for mc in used} - present)
    if absent:
        detail = '; '.join(warnings) if warnings else 'the topic is there but has no messages'
        raise FitError(
            f'bag {bag} has no messages on the measured topic(s) {absent} '
            f'(measurements {[mc.name for mc in used if mc.topic in absent]}): {detail}'
        )
    for text in warnings:
        warn(text)
    rejected = {k: dict(c.rejected) for k, c in est.counts.items() if c.rejected}
    if not steps:
        raise FitError(
            f'bag {bag}: none of the measurements {[mc.name for mc in used]} could be used '
            f'(rejected: {rejected or "none"}; {est.last_error})'
        )
    names, values = model_parameters(m)
    return FitProblem(
        str(bag),
        m,
        names,
        values,
        used,
        steps,
        _noise_names(used),
        rejected,
    )


def log_likelihood(problem: FitProblem, values: Mapping[str, float] | None = None) -> float:
    """L(θ) = Σ_k log p(ỹ_k|θ) at the configured parameters, with ``values`` replacing some of them."""
    values = dict(values or {})
    if values:
        problem.check_names(list(values))
    names = list(values)
    L, _ = problem.log_likelihoods(names, np.array([[values[n] for n in names]]))
    return float(L[0])


# ----------------------------------------------------------------------------- the estimate


@dataclass
class LikelihoodRatioTest:
    """LR = 2 (L_full − L_nested) ~ χ²(df) under the nested model; small p-value: the full model is better."""

    free: tuple[str, ...]
    fixed: dict[str, float]
    log_likelihood_nested: float
    lr: float
    df: int
    p_value: float
    nested: FitResult | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            'free_in_nested': list(self.free),
            'fixed_in_nested': dict(self.fixed),
            'log_likelihood_nested': self.log_likelihood_nested,
            'lr': self.lr,
            'df': self.df,
            'p_value': self.p_value,
            'nested': None if self.nested is None else self.nested.to_dict(),
        }


@dataclass
class FitResult:
    """θ̂ with standard errors and correlations from the observed information, L(θ̂), AIC and BIC."""

    model: str
    names: tuple[str, ...]
    values: np.ndarray
    std_errors: np.ndarray
    correlation: np.ndarray
    covariance: np.ndarray
    start: np.ndarray
    log_likelihood: float
    log_likelihood_start: float
    aic: float
    bic: float
    n: int
    iterations: int
    evaluations: int
    converged: bool
    message: str
    comparison: LikelihoodRatioTest | None = None

    @property
    def estimates(self) -> dict[str, float]:
        return {n: float(v) for n, v in zip(self.names, self.values)}

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: every array as a list, NaN as None."""

        def num(v: float) -> float | None:
            return float(v) if math.isfinite(v) else None

        return {
            'model': self.model,
            'names': list(self.names),
            'values': [num(v) for v in self.values],
            'std_errors': [num(v) for v in self.std_errors],
            'correlation': [[num(v) for v in row] for row in self.correlation],
            'start': [num(v) for v in self.start],
            'log_likelihood': num(self.log_likelihood),
            'log_likelihood_start': num(self.log_likelihood_start),
            'aic': num(self.aic),
            'bic': num(self.bic),
            'n': self.n,
            'iterations': self.iterations,
            'evaluations': self.evaluations,
            'converged': self.converged,
            'message': self.message,
            'comparison': None if self.comparison is None else self.comparison.to_dict(),
        }

    def format(self) -> str:
        """The fit table: estimate, standard error, 95% interval; correlations; L, AIC, BIC; the LR test."""
        w = max(9, *(len(n) for n in self.names))
        lines = [
            f'model {self.model}: {len(self.names)} parameter(s) from N = {self.n} measurements'
            f' ({"converged" if self.converged else "NOT converged: " + self.message},'
            f' {self.iterations} iterations, {self.evaluations} passes)',
            f'{"parameter":<{w}}  {"start":>11}  {"estimate":>11}  {"std err":>10}  95% interval',
            '-' * (w + 64),
        ]
        for n, s, v, e in zip(self.names, self.start, self.values, self.std_errors):
            lines.append(
                f'{n:<{w}}  {s:11.6g}  {v:11.6g}  {e:10.4g}  [{v - 1.96 * e:.6g}, {v + 1.96 * e:.6g}]'
            )
        if len(self.names) > 1:
            lines.append('correlation:')
            for n, row in zip(self.names, self.correlation):
                lines.append(f'  {n:<{w}} ' + ' '.join(f'{c:7.3f}' for c in row))
        lines.append(
            f'log-likelihood {self.log_likelihood:.4f} (start {self.log_likelihood_start:.4f}), '
            f'AIC {self.aic:.4f}, BIC {self.bic:.4f}'
        )
        c = self.comparison
        if c is not None:
            fixed = ', '.join(f'{k}={v:.6g}' for k, v in c.fixed.items())
            lines.append(
                f'likelihood ratio vs nested model (free: {list(c.free) or "none"}; fixed: {fixed}): '
                f'LR = {c.lr:.4f}, df = {c.df}, p = {c.p_value:.4g} -> '
                + (
                    'the nested model is rejected at 5%'
                    if c.p_value < 0.05
                    else 'no significant improvement over the nested model at 5%'
                )
            )
        return '\n'.join(lines)


@dataclass
class _Transform:
    """θ = exp(u) for positive parameters, θ = u otherwise."""

    positive: np.ndarray

    def to_theta(self, u: np.ndarray) -> np.ndarray:
        return np.where(self.positive, np.exp(np.where(self.positive, u, 0.0)), u)

    def to_u(self, theta: np.ndarray) -> np.ndarray:
        return np.where(self.positive, np.log(np.where(self.positive, theta, 1.0)), theta)


def _positivity(
    problem: FitProblem, names: Sequence[str], start: np.ndarray, positive: Sequence[str] | None
) -> np.ndarray:
    """Which parameters are optimised in log: the ``positive`` list (default: start > 0), variances always."""
    if positive is not None:
        unknown = [p for p in positive if p not in names]
        if unknown:
            raise FitError(
                f'positive names {unknown} are not among the estimated parameters {list(names)}'
            )
    flags = []
    for name, s in zip(names, start):
        pos = (s > 0) if positive is None else (name in positive)
        pos = pos or name in problem.noise_names
        if pos and not s > 0:
            raise FitError(
                f'parameter {name} is to be estimated as positive but starts at {s}; '
                'give a positive start value in parameter_values'
            )
        flags.append(bool(pos))
    return np.array(flags)


def _bounds_u(
    names: Sequence[str],
    start: np.ndarray,
    tr: _Transform,
    bounds: Mapping[str, tuple[float | None, float | None]] | None,
) -> list[tuple[float | None, float | None]]:
    """Bounds in the optimised coordinates (log for positive parameters)."""
    bounds = dict(bounds or {})
    unknown = [b for b in bounds if b not in names]
    if unknown:
        raise FitError(f'bounds given for {unknown}, which are not estimated ({list(names)})')
    out = []
    for name, s, pos in zip(names, start, tr.positive):
        lo, hi = bounds.get(name, (s / DEFAULT_RANGE, s * DEFAULT_RANGE) if pos else (None, None))
        if lo is not None and hi is not None and not lo < hi:
            raise FitError(f'bounds of {name} must have low < high, got [{lo}, {hi}]')
        if not ((lo is None or lo <= s) and (hi is None or s <= hi)):
            raise FitError(f'start value {name} = {s} is outside its bounds [{lo}, {hi}]')
        if pos:
            if lo is not None and lo <= 0:
                lo = None if hi is None else min(s, hi) / DEFAULT_RANGE**2
            out.append(
                (None if lo is None else math.log(lo), None if hi is None else math.log(hi))
            )
        else:
            out.append((lo, hi))
    return out


class _Objective:
    """−L(u) and its central-difference gradient from one batched pass; remembers every evaluation."""

    def __init__(
        self,
        problem: FitProblem,
        names: Sequence[str],
        tr: _Transform,
        bounds: list[tuple[float | None, float | None]],
    ):
        self.problem, self.names, self.tr, self.bounds = problem, list(names), tr, bounds
        self.passes = 0
        self.n = 0
        self.last: tuple[np.ndarray, float] | None = None
        self.penalty: float | None = None
        self._cached: tuple[bytes, tuple[float, np.ndarray, np.ndarray]] | None = None

    def _eval(self, U: np.ndarray) -> np.ndarray:
        self.passes += 1
        L, n = self.problem.log_likelihoods(self.names, self.tr.to_theta(U))
        self.n = max(self.n, n)
        return -L

    def value(self, u: np.ndarray) -> float:
        f = float(self._eval(u[None])[0])
        return self._finite(u, f)

    def value_and_gradient(self, u: np.ndarray) -> tuple[float, np.ndarray]:
        p = len(u)
        h = GRADIENT_STEP * np.maximum(1.0, np.abs(u))
        U = np.repeat(u[None], 2 * p + 1, axis=0)
        for i in range(p):
            U[1 + 2 * i, i] += h[i]
            U[2 + 2 * i, i] -= h[i]
        f = self._eval(U)
        g = np.zeros(p)
        for i in range(p):
            fp, fm = f[1 + 2 * i], f[2 + 2 * i]
            if np.isfinite(fp) and np.isfinite(fm):
                g[i] = (fp - fm) / (2 * h[i])
            elif np.isfinite(fp) and np.isfinite(f[0]):
                g[i] = (fp - f[0]) / h[i]
            elif np.isfinite(fm) and np.isfinite(f[0]):
                g[i] = (f[0] - fm) / h[i]
        return self._finite(u, float(f[0])), g

    def derivatives(self, u: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """(−L, gradient, Hessian) at u by central differences in u, from one batched pass (cached on u)."""
        key = u.tobytes()
        if self._cached is not None and self._cached[0] == key:
            return self._cached[1]
        p = len(u)
        h = 1e-4 * np.maximum(1.0, np.abs(u))
        f = -self.problem.log_likelihoods(self.names, self.tr.to_theta(_stencil(u, h)))[0]
        self.passes += 1
        f0 = f[0]
        g = np.array([(f[1 + 2 * i] - f[2 + 2 * i]) / (2 * h[i]) for i in range(p)])
        H = _stencil_hessian(f, h)
        if not (np.isfinite(f).all()):
            f0 = self._finite(u, float(f0))
            g = np.zeros(p)
            H = np.eye(p) * 1e6
        else:
            self._finite(u, float(f0))
        out = (float(f0), g, H)
        self._cached = (key, out)
        return out

    def _finite(self, u: np.ndarray, f: float) -> float:
        """Keep the last finite value; an invalid θ gets a large finite penalty (the line search backs off)."""
        if math.isfinite(f):
            if self.penalty is None:
                self.penalty = abs(f) * 10.0 + 1e10
            self.last = (u.copy(), f)
            return f
        return self.penalty if self.penalty is not None else 1e300


def _stencil(theta: np.ndarray, h: np.ndarray) -> np.ndarray:
    """The central-difference points: θ, θ ± h_i e_i, θ ± h_i e_i ± h_j e_j (i < j)."""
    theta = np.asarray(theta, float)
    p = len(theta)
    points = [theta.copy()]
    for i in range(p):
        for sgn in (1, -1):
            t = theta.copy()
            t[i] += sgn * h[i]
            points.append(t)
    for i in range(p):
        for j in range(i + 1, p):
            for si, sj in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                t = theta.copy()
                t[i] += si * h[i]
                t[j] += sj * h[j]
                points.append(t)
    return np.array(points)


def _stencil_hessian(f: np.ndarray, h: np.ndarray) -> np.ndarray:
    """H_ii = (f(θ+h_i) − 2 f(θ) + f(θ−h_i)) / h_i²,
    H_ij = (f(θ+h_i+h_j) − f(θ+h_i−h_j) − f(θ−h_i+h_j) + f(θ−h_i−h_j)) / (4 h_i h_j), from :func:`_stencil` values."""
    p = len(h)
    H = np.zeros((p, p))
    for i in range(p):
        H[i, i] = (f[1 + 2 * i] - 2 * f[0] + f[2 + 2 * i]) / h[i] ** 2
    k = 1 + 2 * p
    for i in range(p):
        for j in range(i + 1, p):
            fpp, fpm, fmp, fmm = f[k : k + 4]
            H[i, j] = H[j, i] = (fpp - fpm - fmp + fmm) / (4 * h[i] * h[j])
            k += 4
    return H


def hessian(
    problem: FitProblem, names: Sequence[str], theta: np.ndarray, step: float = HESSIAN_STEP
) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference Hessian and gradient of −L at θ in the natural parameters, in one batched pass.

    h_i = step·|θ_i| (step when θ_i = 0); g_i = (f(θ+h_i) − f(θ−h_i)) / (2 h_i); H of :func:`_stencil_hessian`.
    """
    theta = np.asarray(theta, float)
    h = step * np.where(theta != 0.0, np.abs(theta), 1.0)
    f = -problem.log_likelihoods(names, _stencil(theta, h))[0]
    g = np.array([(f[1 + 2 * i] - f[2 + 2 * i]) / (2 * h[i]) for i in range(len(theta))])
    return _stencil_hessian(f, h), g


def _covariance(H: np.ndarray) -> np.ndarray:
    """Cov(θ̂) ≈ H⁻¹ when H is finite and positive definite, else NaN."""
    if not np.isfinite(H).all():
        return np.full(H.shape, np.nan)
    try:
        np.linalg.cholesky(H)
    except np.linalg.LinAlgError:
        return np.full(H.shape, np.nan)
    C = np.linalg.inv(H)
    return 0.5 * (C + C.T)


def fit_problem(
    problem: FitProblem,
    estimate: Sequence[str],
    *,
    positive: Sequence[str] | None = None,
    bounds: Mapping[str, tuple[float | None, float | None]] | None = None,
    compare: Sequence[str] | None = None,
    method: str = 'L-BFGS-B',
    maxiter: int = 200,
    progress: Progress | None = None,
) -> FitResult:
    """θ̂ = argmax L(θ) over the named parameters (the others at their configured values)."""
    names = list(estimate)
    problem.check_names(names)
    if compare is not None:
        _check_nested(names, list(compare))
    start = np.array([problem.start_value(n) for n in names])
    tr = _Transform(_positivity(problem, names, start, positive))
    ubounds = _bounds_u(names, start, tr, bounds)
    obj = _Objective(problem, names, tr, ubounds)
    u0 = tr.to_u(start)
    f0 = obj.value(u0)
    if obj.last is None:
        raise FitError(
            f'the likelihood cannot be computed at the configured values {dict(zip(names, start))} '
            f'of model {problem.model.name}'
        )
    iteration = [0]

    def callback(*args: Any) -> None:
        iteration[0] += 1
        if progress is not None and obj.last is not None:
            u, f = obj.last
            vals = ', '.join(f'{n}={v:.6g}' for n, v in zip(names, tr.to_theta(u)))
            progress(f'fit {problem.model.name}: iteration {iteration[0]}  -L = {f:.6f}  {vals}')

    if method == 'L-BFGS-B':
        res = optimize.minimize(
            obj.value_and_gradient,
            u0,
            jac=True,
            method='L-BFGS-B',
            bounds=ubounds,
            callback=callback,
            options={'maxiter': maxiter},
        )
    elif method == 'trust-exact':
        res = optimize.minimize(
            lambda u: obj.derivatives(u)[0],
            u0,
            method='trust-exact',
            jac=lambda u: obj.derivatives(u)[1],
            hess=lambda u: obj.derivatives(u)[2],
            callback=callback,
            options={'maxiter': maxiter, 'gtol': 1e-6},
        )
    elif method in ('Nelder-Mead', 'Powell'):
        res = optimize.minimize(
            obj.value,
            u0,
            method=method,
            bounds=ubounds,
            callback=callback,
            options={'maxiter': maxiter * len(names), 'xatol': 1e-6, 'fatol': 1e-8}
            if method == 'Nelder-Mead'
            else {'maxiter': maxiter, 'xtol': 1e-6},
        )
    else:
        raise FitError(f'unknown method {method!r}; allowed: {", ".join(METHODS)}')
    u_hat = np.asarray(res.x, float)
    theta = tr.to_theta(u_hat)
    L_all, n = problem.log_likelihoods(names, theta[None])
    L_hat = float(L_all[0])
    if L_hat < -f0:  # never report worse than the start
        theta, L_hat = start, float(-f0)
    H, g = hessian(problem, names, theta)
    cov = _covariance(H)
    se = np.sqrt(np.diag(cov))
    with np.errstate(invalid='ignore', divide='ignore'):
        corr = cov / np.outer(se, se)
        newton = np.abs(cov @ g) / se  # distance to the optimum of the local quadratic, in SEs
    converged, message = _verdict(res, se, newton)
    p = len(names)
    n = n or obj.n
    result = FitResult(
        problem.model.name,
        tuple(names),
        theta,
        se,
        corr,
        cov,
        start,
        L_hat,
        -f0,
        2 * p - 2 * L_hat,
        p * math.log(max(n, 1)) - 2 * L_hat,
        n,
        int(res.get('nit', iteration[0])),
        obj.passes + 2,
        converged,
        message,
    )
    if compare is not None:
        result.comparison = _compare(
            problem, result, list(compare), positive, bounds, method, maxiter, progress
        )
    return result


def _verdict(res: Any, se: np.ndarray, newton: np.ndarray) -> tuple[bool, str]:
    """Converged when the Hessian is positive definite and θ̂ is within CONVERGED_SE standard errors of the
    optimum of the local quadratic model (|H⁻¹ g|_i < CONVERGED_SE·SE_i), whatever the optimiser's own message."""
    if not np.isfinite(se).all():
        return (
            False,
            f'{res.message}; the Hessian of -L is not positive definite (no standard errors)',
        )
    if not (newton < CONVERGED_SE).all():
        return False, (
            f'{res.message}; the gradient at the estimate is not zero (Newton step '
            f'{np.round(newton, 3).tolist()} standard errors: at a bound, or more iterations needed)'
        )
    return True, str(res.message)


def _check_nested(names: list[str], free: list[str]) -> None:
    """The nested model's free parameters must be a strict subset of the estimated ones."""
    extra = [n for n in free if n not in names]
    if extra or len(set(free)) != len(free) or len(free) >= len(names):
        raise FitError(
            f'--compare names the parameters left free in the nested model: a strict subset of '
            f'the estimated {names}; got {free}' + (f' ({extra} not estimated)' if extra else '')
        )


def _compare(
    problem: FitProblem,
    full: FitResult,
    free: list[str],
    positive: Sequence[str] | None,
    bounds: Mapping[str, tuple[float | None, float | None]] | None,
    method: str,
    maxiter: int,
    progress: Progress | None,
) -> LikelihoodRatioTest:
    """Fit the nested model (``free`` estimated, the other parameters of the full fit at their configured values)."""
    _check_nested(list(full.names), free)
    fixed = {n: problem.start_value(n) for n in full.names if n not in free}
    nested = None
    if free:
        sub_pos = None if positive is None else [p for p in positive if p in free]
        sub_bounds = {k: v for k, v in (bounds or {}).items() if k in free}
        nested = fit_problem(
            problem,
            free,
            positive=sub_pos,
            bounds=sub_bounds,
            method=method,
            maxiter=maxiter,
            progress=None if progress is None else (lambda text: progress('nested ' + text)),
        )
        L0 = nested.log_likelihood
    else:
        L0 = full.log_likelihood_start
    df = len(full.names) - len(free)
    lr = 2.0 * (full.log_likelihood - L0)
    return LikelihoodRatioTest(
        tuple(free), fixed, L0, lr, df, float(stats.chi2.sf(max(lr, 0.0), df)), nested
    )


def fit_bag(
    bag: str | Path,
    cfg: Config,
    estimate: Sequence[str],
    model: str | None = None,
    *,
    positive: Sequence[str] | None = None,
    bounds: Mapping[str, tuple[float | None, float | None]] | None = None,
    compare: Sequence[str] | None = None,
    method: str = 'L-BFGS-B',
    maxiter: int = 200,
    progress: Progress | None = None,
    warn: Progress | None = None,
) -> FitResult:
    """Maximum-likelihood fit of ``estimate`` (names of the model's parameters / r:<measurement>) on a bag."""
    problem = prepare(bag, cfg, model, warn)
    return fit_problem(
        problem,
        estimate,
        positive=positive,
        bounds=bounds,
        compare=compare,
        method=method,
        maxiter=maxiter,
        progress=progress,
    )


# ----------------------------------------------------------------------------- the fitted params file


def fitted_parameters(cfg: Config, result: FitResult) -> dict[str, Any]:
    """The flat parameters with model.<model>.parameter_values (and fitted variances) replaced; validated."""
    flat = dict(cfg.raw)
    model = next(m for m in cfg.models if m.name == result.model)
    if model.kind in KINEMATIC_KINDS:
        key = f'model.{result.model}.q'
        names_, values_ = model_parameters(model)
        names, values = list(names_), [float(v) for v in values_]
    else:
        key = f'model.{result.model}.parameter_values'
        names = list(flat[f'model.{result.model}.parameter_names'])
        values = [float(v) for v in flat[key]]
    for name, v in result.estimates.items():
        if name in names:
            values[names.index(name)] = v
        else:
            meas, comp = _parse_noise_name(name)
            vkey = f'measurement.{meas}.variances'
            var = [float(x) for x in flat[vkey]]
            var[comp] = v
            flat[vkey] = var
    flat[key] = values[0] if names == ['q'] else values
    parse_config(flat)
    return flat


def _parse_noise_name(name: str) -> tuple[str, int]:
    m = re.fullmatch(r'r:([^\[\]]+)(?:\[(\d+)\])?', name)
    if m is None:
        raise FitError(
            f'{name!r} is not a measurement variance name (r:<measurement> or r:<measurement>[i])'
        )
    return m.group(1), int(m.group(2) or 0)


def write_fitted(path: str | Path, cfg: Config, result: FitResult) -> None:
    """Write the fitted parameters file (replay and the node accept it unchanged)."""
    write_params_file(path, fitted_parameters(cfg, result))
