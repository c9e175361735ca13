"""Candidate motion models: x_{k+1} = F(dt) x_k + w_k, w_k ~ N(0, Q(dt)).

Every model has ordered state names; the bank maps it to the fused state by name.
Continuous-time models dx = A x dt + dw, E[dw dw^T] = Q_c dt are discretised exactly for each
step's dt (matrix exponential, Van Loan's method for Q); the kinematic kinds and the coordinated
turn have closed forms (equal to Van Loan's, tested).
"""

from __future__ import annotations

import ast
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from types import CodeType
from typing import Any

import numpy as np
import scipy.linalg

from mm_estimator.core.kernel import turn_fq


def van_loan(
    A: np.ndarray,
    Qc: np.ndarray,
    dt: float,
    expm: Callable[[np.ndarray], np.ndarray] = scipy.linalg.expm,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation: F = e^{A dt}, Q = int_0^dt e^{A s} Q_c e^{A^T s} ds (Van Loan, 1978).

    expm([[-A, Q_c], [0, A^T]] dt) = [[., F^{-1} Q], [0, F^T]], so Q = F (F^{-1} Q).  ``expm`` is
    scipy's (default) or :func:`expm_small` for the augmented filters' small matrices.
    """
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A
    M[:n, n:] = Qc
    M[n:, n:] = A.T
    E = expm(M * dt)
    F = E[n:, n:].T
    Q = F @ E[:n, n:]
    return F, 0.5 * (Q + Q.T)


_TAYLOR = np.array([1.0 / math.factorial(k) for k in range(13)])


def expm_small(A: np.ndarray) -> np.ndarray:
    """e^A for a stack (..., n, n) of small matrices: scaling and squaring with a degree-12 Taylor series.

    e^A = (T_12(A / 2^s))^(2^s), ‖A / 2^s‖₁ ≤ 1/2, so the truncation error is below 0.5^13/13! ≈ 2e-14
    (relative).  Matrix products only: on stacks of the small matrices of an augmented filter's sigma
    points it costs a fraction of scipy.linalg.expm's per-call overhead.
    """
    A = np.asarray(A, float)
    norm = np.abs(A).sum(axis=-2).max(initial=0.0)
    s = max(0, int(math.ceil(math.log2(norm / 0.5)))) if norm > 0.5 else 0
    B = A / (2.0**s)
    n = A.shape[-1]
    eye = np.broadcast_to(np.eye(n), A.shape)
    E: np.ndarray = eye * _TAYLOR[12]
    for k in range(11, -1, -1):  # Horner: E = I/k! + B E
        E = B @ E + eye * _TAYLOR[k]
    for _ in range(s):
        E = E @ E
    return E


def kinematic_fq(order: int, q: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """One axis of an integrated white-noise model of the given order (1: position, 2: +velocity, 3: +acceleration).

    F_ij = dt^(j-i) / (j-i)!, Q_ij = q dt^(2r-i-j+1) / ((2r-i-j+1) (r-i)! (r-j)!), r = order - 1
    (the exact discretisation of a chain of integrators driven by white noise of PSD q).
    """
    r = order - 1
    F = np.zeros((order, order))
    Q = np.zeros((order, order))
    for i in range(order):
        for j in range(order):
            if j >= i:
                F[i, j] = dt ** (j - i) / math.factorial(j - i)
            p = 2 * r - i - j + 1
            Q[i, j] = q * dt**p / (p * math.factorial(r - i) * math.factorial(r - j))
    return F, Q


@dataclass(frozen=True)
class MonomialForm:
    """The linear kernel's form of F(dt), Q(dt) = c dt^p elementwise (``coef``, ``power`` (2, n, n): F then
    Q), :func:`kinematic_tables`."""

    coef: np.ndarray
    power: np.ndarray


@dataclass(frozen=True)
class TurnForm:
    """The linear kernel's closed form of the coordinated turn (:func:`coordinated_turn_fq`)."""

    turn_rate: float
    q: float


@dataclass(frozen=True)
class CompiledForm:
    """A registered linear kind's compiled (F, Q)(dt) (``compiled``, :func:`mm_estimator.core.dispatch.add_linear`)
    with its packed parameters, each of its explicit length: the linear kernel calls it by address."""

    compiled: Any
    ints: tuple[int, ...]
    reals: tuple[float, ...]


@dataclass(frozen=True)
class MotionModel:
    """A linear Gaussian model with named states and a discretisation F(dt), Q(dt); ``form`` the linear
    kernel's closed form of it when the kind has one (None: F, Q from ``discretise`` per new dt)."""

    name: str
    kind: str
    states: tuple[str, ...]
    discretise: Callable[[float], tuple[np.ndarray, np.ndarray]]
    initial_state: np.ndarray
    initial_covariance: np.ndarray
    initialize_from_first_measurement: bool = False
    spec: Mapping[str, Any] = field(default_factory=dict)
    form: MonomialForm | TurnForm | CompiledForm | None = None

    @property
    def dim(self) -> int:
        return len(self.states)

    def with_initial(self, x0: np.ndarray, P0: np.ndarray, from_first: bool) -> MotionModel:
        return replace(
            self,
            initial_state=np.asarray(x0, float),
            initial_covariance=np.asarray(P0, float),
            initialize_from_first_measurement=from_first,
        )


def per_axis_q(q: float | Sequence[float], axes: Sequence[str]) -> np.ndarray:
    """The PSD of each axis: one q for all axes, or one per axis (in the order of ``axes``)."""
    qs = np.full(len(axes), float(q)) if np.isscalar(q) else np.asarray(q, float)  # type: ignore[arg-type]
    if qs.shape != (len(axes),):
        raise ValueError(
            f'q has {qs.size} entries; give one for all axes or one per axis {list(axes)}'
        )
    if not (qs >= 0).all():
        raise ValueError(f'q is a noise PSD and must be >= 0, got {qs.tolist()}')
    return qs


def kinematic_tables(kind: str, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Coefficients c and integer powers p (both (2, n, n), F then Q) with F(dt) = c_F dt^p_F and
    Q(dt) = c_Q dt^p_Q elementwise, for a kinematic model of len(qs) axes with PSD qs[a] on axis a
    (states [positions, velocities, accelerations]; axis a, derivative i at i * na + a;
    Q = blockdiag_a(q_a Q_1), Q_1 the unit-PSD covariance of one axis).

    Every entry of F and Q is one monomial c dt^p: kinematic_fq at dt = 1 gives the coefficients c, and the
    powers are j - i (F) and 2r - i - j + 1 (Q)."""
    na = len(qs)
    order = {'constant_position': 1, 'constant_velocity': 2, 'constant_acceleration': 3}[kind]
    perm = np.array([i * na + a for a in range(na) for i in range(order)])
    F1, Q1 = kinematic_fq(order, 1.0, 1.0)
    i, j = np.indices((order, order))
    n = order * na
    coef = np.zeros((2, n, n))
    power = np.zeros((2, n, n), dtype=np.int64)
    block = np.ix_(perm, perm)
    coef[0][block], coef[1][block] = np.kron(np.eye(na), F1), np.kron(np.diag(qs), Q1)
    power[0][block] = np.kron(np.ones((na, na), np.int64), np.maximum(j - i, 0))
    power[1][block] = np.kron(np.ones((na, na), np.int64), 2 * (order - 1) - i - j + 1)
    return coef, power


def kinematic_model(
    name: str, kind: str, axes: Sequence[str], q: float | Sequence[float]
) -> MotionModel:
    """constant_position / constant_velocity / constant_acceleration along ``axes``: the white-noise
    derivative of order 1 / 2 / 3 with PSD q_a on axis a, F and Q exact (:func:`kinematic_tables`)."""
    axes = tuple(axes)
    order = {'constant_position': 1, 'constant_velocity': 2, 'constant_acceleration': 3}[kind]
    if not 1 <= len(axes) <= 3:
        raise ValueError(f'axes must name 1 to 3 position states, got {list(axes)}')
    qs = per_axis_q(q, axes)
    prefixes = ('', 'v', 'a')[:order]
    states = tuple(f'{pre}{ax}' for pre in prefixes for ax in axes)
    coef, power = kinematic_tables(kind, qs)

    def discretise(dt: float) -> tuple[np.ndarray, np.ndarray]:
        FQ = coef * dt**power
        return FQ[0], FQ[1]

    n = len(states)
    return MotionModel(
        name,
        kind,
        states,
        discretise,
        np.zeros(n),
        100.0 * np.eye(n),
        spec={'axes': axes, 'q': q if np.isscalar(q) else tuple(qs.tolist())},
        form=MonomialForm(coef, power),
    )


def coordinated_turn_matrices(turn_rate: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    """Coordinated turn with known rate w, states [x, y, vx, vy]: dx = v, dv = w J v + a, J = [[0,-1],[1,0]]."""
    A = np.zeros((4, 4))
    A[0, 2] = A[1, 3] = 1.0
    A[2, 3] = -turn_rate
    A[3, 2] = turn_rate
    return A, np.diag([0.0, 0.0, q, q])


def coordinated_turn_fq(turn_rate: float, q: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of :func:`coordinated_turn_matrices` in closed form (equal to Van Loan's).

    With x = ωT, h = x/2, R(T) = [[cos x, −sin x], [sin x, cos x]]:
      F = [[I, Φ], [0, R]],  Φ = ∫_0^T R = [[T sin x/x, −(1 − cos x)/ω], [(1 − cos x)/ω, T sin x/x]];
      Q = q [[α I, β I − γ J], [β I + γ J, T I]],  J = [[0, −1], [1, 0]],
      α = 2(x − sin x)/ω³,  β = (1 − cos x)/ω²,  γ = (x − sin x)/ω²,
    written without cancellation: 1 − cos x = 2 sin²h, and (x − sin x)/x³ by its series for |x| < 1 (ω = 0 is
    the constant velocity model).
    """
    F, Q = np.empty((4, 4)), np.empty((4, 4))
    turn_fq(float(turn_rate), float(q), float(dt), F, Q)
    return F, Q


def coordinated_turn_model(
    name: str, axes: Sequence[str], turn_rate: float, q: float
) -> MotionModel:
    """The coordinated turn with known rate ω: dv = ω J v dt + dw (:func:`coordinated_turn_fq`)."""
    axes = tuple(axes)
    if len(axes) != 2:
        raise ValueError(
            f'a coordinated turn is 2-D: axes must name two positions, got {list(axes)}'
        )
    if q < 0:
        raise ValueError(f'q is a noise PSD and must be >= 0, got {q}')
    states = (axes[0], axes[1], 'v' + axes[0], 'v' + axes[1])
    return MotionModel(
        name,
        'coordinated_turn',
        states,
        lambda dt: coordinated_turn_fq(turn_rate, q, dt),
        np.zeros(4),
        100.0 * np.eye(4),
        spec={'axes': axes, 'q': q, 'turn_rate': turn_rate},
        form=TurnForm(float(turn_rate), float(q)),
    )


# ----------------------------------------------------------------------------- linear (grey-box)

_MATH_NAMES = {k: getattr(math, k) for k in ('sqrt', 'exp', 'log', 'sin', 'cos', 'tan', 'pi', 'e')}
_ALLOWED_NODES = (
    ast.Expression,
    ast.BinOp,
    ast.UnaryOp,
    ast.Constant,
    ast.Name,
    ast.Load,
    ast.Call,
    ast.Add,
    ast.Sub,
    ast.Mult,
    ast.Div,
    ast.Pow,
    ast.USub,
    ast.UAdd,
)


MAX_EXPRESSION_LENGTH = 500
"""Characters of one matrix entry expression (bounds the number of operations)."""
MAX_LITERAL = 1e300
"""Largest magnitude of a number in an expression."""


class ExpressionError(ValueError):
    """A matrix entry that cannot be compiled or evaluated; the message names the entry."""


class _Floats(ast.NodeTransformer):
    """Every number of an expression becomes a float: each operation is then one float operation (constant
    work: ``9**9**9`` overflows at once instead of computing an integer of 10^8 digits)."""

    def __init__(self, label: str):
        self.label = label

    def visit_Constant(self, node: ast.Constant) -> ast.Constant:
        v = node.value
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ExpressionError(
                f'{self.label} has the constant {v!r}; only real numbers are allowed'
            )
        try:
            f = float(v)
        except OverflowError:
            f = math.inf
        if not abs(f) <= MAX_LITERAL:
            raise ExpressionError(f'{self.label} has a number beyond {MAX_LITERAL:g} in magnitude')
        return ast.copy_location(ast.Constant(f), node)


def compile_expression(entry: str, parameter_names: Sequence[str], label: str) -> CodeType:
    """One matrix entry (an arithmetic expression) to code whose every number is a float.

    ``label`` names the entry in errors (``model.m.A[2] = '-k/m'``).  Raises ExpressionError for syntax, a
    node outside the whitelist, an unknown name, a non-real or huge literal, or an entry longer than
    MAX_EXPRESSION_LENGTH."""
    allowed = set(parameter_names) | set(_MATH_NAMES)
    if len(entry) > MAX_EXPRESSION_LENGTH:
        raise ExpressionError(
            f'{label} is longer than {MAX_EXPRESSION_LENGTH} characters ({len(entry)})'
        )
    try:
        tree = ast.parse(entry, mode='eval')
    except SyntaxError as exc:
        raise ExpressionError(f'{label} is not an expression: {exc.msg}') from exc
    except (ValueError, RecursionError, MemoryError) as exc:
        raise ExpressionError(f'{label} cannot be parsed: {exc}') from exc
    for node in ast.walk(tree):
        if not isinstance(node, _ALLOWED_NODES):
            raise ExpressionError(
                f'{label} uses {type(node).__name__}; only arithmetic, '
                f'numbers, parameters and {sorted(_MATH_NAMES)} are allowed'
            )
        if isinstance(node, ast.Name) and node.id not in allowed:
            raise ExpressionError(
                f'{label} uses {node.id!r}, which is not in parameter_names '
                f'{list(parameter_names)}'
            )
        if isinstance(node, ast.Call) and (
            not isinstance(node.func, ast.Name)
            or not callable(_MATH_NAMES.get(node.func.id))
            or len(node.args) != 1
            or node.keywords
        ):
            raise ExpressionError(
                f'{label} calls something other than one of '
                f'{sorted(k for k, v in _MATH_NAMES.items() if callable(v))} with one argument'
            )
    tree = ast.fix_missing_locations(_Floats(label).visit(tree))
    try:
        return compile(tree, label, 'eval')
    except (ValueError, RecursionError, MemoryError) as exc:
        raise ExpressionError(f'{label} cannot be compiled: {exc}') from exc


def compile_entries(
    entries: list[Any], n: int, parameter_names: tuple[str, ...], what: str
) -> Callable[[np.ndarray], np.ndarray]:
    """Matrix entries (numbers, or arithmetic expressions of the named parameters) to theta -> n x n matrix.

    ``what`` names the matrix in errors (``model.m.A``).  The evaluation raises ExpressionError naming the
    entry and the parameter values when an entry fails (division by zero, overflow, a math domain error) or
    is not a finite real number."""
    if len(entries) != n * n:
        raise ExpressionError(
            f'{what} has {len(entries)} entries; expected {n * n} ({n}x{n} row-major)'
        )
    codes: list[float | CodeType] = []
    for idx, entry in enumerate(entries):
        if isinstance(entry, str):
            codes.append(
                compile_expression(entry, parameter_names, f'{what}[{idx}] = {_short(entry)}')
            )
        elif isinstance(entry, bool) or not math.isfinite(float(entry)):
            raise ExpressionError(f'{what}[{idx}] = {entry!r} is not a finite number')
        else:
            codes.append(float(entry))

    def evaluate(theta: np.ndarray) -> np.ndarray:
        values = dict(zip(parameter_names, map(float, theta)))
        env = dict(_MATH_NAMES, **values)
        out = np.empty(n * n)
        for i, c in enumerate(codes):
            if isinstance(c, float):
                out[i] = c
                continue
            try:
                v = eval(c, {'__builtins__': {}}, env)  # noqa: S307  (whitelisted, floats only)
            except (ArithmeticError, ValueError, TypeError) as exc:
                raise ExpressionError(
                    f'{what}[{i}] = {_short(entries[i])} cannot be evaluated with {_named(values)}: '
                    f'{type(exc).__name__}: {exc}'
                ) from None
            if not isinstance(v, float) or not math.isfinite(v):
                raise ExpressionError(
                    f'{what}[{i}] = {_short(entries[i])} is {v!r} with {_named(values)}; '
                    'entries must be finite real numbers'
                )
            out[i] = v
        return out.reshape(n, n)

    return evaluate


def _short(entry: str) -> str:
    return repr(entry) if len(entry) <= 60 else repr(entry[:57] + '...')


def _named(values: dict[str, float]) -> str:
    return ', '.join(f'{k} = {v!r}' for k, v in values.items()) or 'no parameters'


def uses_parameter(entries: list[Any], name: str) -> bool:
    """Whether any expression entry names the parameter."""
    return any(
        isinstance(e, str)
        and any(
            isinstance(nd, ast.Name) and nd.id == name
            for nd in ast.walk(ast.parse(e, mode='eval'))
        )
        for e in entries
    )


def linear_discretiser(
    spec: Mapping[str, Any], theta: np.ndarray, prefix: str = ''
) -> Callable[[float], tuple[np.ndarray, np.ndarray]]:
    """F(dt), Q(dt) of a linear model for the parameter vector theta (``prefix`` names the matrices in
    errors: ``model.<name>.``)."""
    n = len(spec['states'])
    names = tuple(spec['parameter_names'])
    keys = ('A', 'Q_c') if spec['time'] == 'continuous' else ('F', 'Q')
    M, N = (compile_entries(spec[k], n, names, prefix + k)(theta) for k in keys)
    _check_psd(N, prefix + keys[1])
    if spec['time'] == 'continuous':
        return lambda dt: van_loan(M, N, dt)
    return lambda dt: (M, N)


def _check_psd(M: np.ndarray, what: str) -> None:
    if not np.allclose(M, M.T, atol=1e-12) or np.linalg.eigvalsh(0.5 * (M + M.T)).min() < -1e-12:
        raise ExpressionError(f'{what} must be symmetric positive semidefinite, got {M.tolist()}')


def linear_model(name: str, spec: Mapping[str, Any]) -> MotionModel:
    """A grey-box linear model: its states, and A, Q_c (continuous) or F, Q (discrete) entries."""
    states = tuple(spec['states'])
    if not states:
        raise ValueError("states must name the model's states")
    if len(spec['parameter_names']) != len(spec['parameter_values']):
        raise ValueError(
            f'parameter_names {list(spec["parameter_names"])} and parameter_values '
            f'{list(spec["parameter_values"])} must have equal length'
        )
    theta = np.asarray(spec['parameter_values'], float)
    n = len(states)
    return MotionModel(
        name,
        'linear',
        states,
        linear_discretiser(spec, theta, f'model.{name}.'),
        np.zeros(n),
        100.0 * np.eye(n),
        spec=dict(spec),
    )
