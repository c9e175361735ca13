"""The start-up checks of a configuration: refusals (:class:`ConfigError`) and warnings (one line each:
replay prints them, the node logs them)."""

from __future__ import annotations

import numpy as np

from mm_estimator.config.params import Config, ConfigError
from mm_estimator.core.models import MotionModel
from mm_estimator.core.nonlinear import NonlinearModel, member_rows, parse_combination
from mm_estimator.io.message_types import reader_of
from mm_estimator.io.messages import absurd_variances


def check_noise_magnitudes(cfg: Config) -> None:
    """ConfigError for a configured noise covariance or an initial covariance with an absurd variance
    (outside io.messages.VARIANCE_RANGE, where the filter's products over- or underflow)."""
    for m in cfg.measurements:
        R = np.diag(m.variances) if m.noise == 'variances' else m.matrix
        why = None if R is None else absurd_variances(np.asarray(R, float))
        if why is not None:
            raise ConfigError(f'parameter measurement.{m.name}.{m.noise}: {why}')
    for model in cfg.models:
        why = absurd_variances(np.asarray(model.initial_covariance, float))
        if why is not None:
            raise ConfigError(f'parameter model.{model.name}.initial_covariance: {why}')


def start_up_warnings(cfg: Config, dt: float = 0.1) -> list[str]:
    """What the configuration makes doubtful: :func:`lever_arm_warnings`, and in static or floored mode
    each model's fused states that no configured measurement ever reaches (:func:`unreached_states`)."""
    out = lever_arm_warnings(cfg)
    if cfg.mode == 'imm' or len(cfg.models) < 2:
        return out
    measured = sorted({s for m in cfg.measurements for s in m.states})
    for model in cfg.models:
        lost = [s for s in unreached_states(cfg, model, dt) if s in cfg.state]
        if lost:
            out.append(
                f'model {model.name} cannot observe {", ".join(lost)} from any configured measurement '
                f'(measured: {", ".join(measured)}): its estimate stays at its initial_state, '
                f'and in mode {cfg.mode} the fused {", ".join(lost)} collapse to it whenever '
                f'{model.name} is the most probable; consider mode imm, or measure {", ".join(lost)}'
            )
    return out


def measurement_matrix(cfg: Config, model: MotionModel) -> np.ndarray:
    """H of every configured measurement row, as ``model``'s filter uses it, in its own states,
    linearised at its initial state: a row is a state, a derived quantity (its gradient ∇q(x₀)) or a
    linear combination of them (Σ c_i of those); a quantity the model lacks contributes 0 (the model
    predicts it as 0)."""
    rows = [parse_combination(s) for m in cfg.measurements for s in m.states]
    n = len(model.states)
    H = np.zeros((len(rows), n))
    if isinstance(model, NonlinearModel):
        x0 = np.asarray(model.initial_state, float)
        mr = member_rows(model, rows)
        for r in range(len(rows)):
            for i, c in mr.states[r]:
                H[r, i] += c
            for d, c in mr.derived[r]:
                H[r] += c * d(x0)[1]
        return H
    own = {s: i for i, s in enumerate(model.states)}
    for r, terms in enumerate(rows):
        for q, c in terms:
            if q in own:
                H[r, own[q]] += c
    return H


def unreached_states(cfg: Config, model: MotionModel, dt: float = 0.1) -> list[str]:
    """The states of ``model`` that no configured measurement reaches.

    State s is reached when it is coupled, through the model's F(dt), Q(dt) or initial covariance, to a
    state with a non-zero entry in some row of H (:func:`measurement_matrix`): otherwise its covariance
    with every measured state stays zero, its gain is zero, and its estimate is its initial state
    propagated by the model alone (a constant-position model beside velocity-only measurements keeps
    its initial position).  When that model is the most probable, the fused state collapses to it; imm
    mode mixes the estimates instead.

    An EKF member's F, Q are its linearisation at its initial state, and at the initial state moved by
    one standard deviation (of its initial covariance) along each state in turn: a coupling that
    vanishes at the initial point only (y on v through sin yaw at yaw = 0, x on yaw through v at v = 0)
    is one the filter meets in its first steps.  A model whose F, Q cannot be computed is not judged."""
    try:
        coupled = np.abs(np.asarray(model.initial_covariance, float))
        for F, Q in _linearisations(model, dt):
            coupled = coupled + np.abs(F) + np.abs(F.T) + np.abs(Q)
    except (ValueError, ArithmeticError, np.linalg.LinAlgError):
        return []
    label = components(coupled > 0)
    H = measurement_matrix(cfg, model)
    reached = {label[i] for i in np.flatnonzero(np.abs(H).sum(axis=0) > 0)}
    return [s for i, s in enumerate(model.states) if label[i] not in reached]


def _linearisations(model: MotionModel, dt: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """F(dt), Q(dt) of a linear model; an EKF member's at its initial state x₀ and at x₀ + σ_i e_i."""
    if not isinstance(model, NonlinearModel):
        return [model.discretise(dt)]
    x0 = np.asarray(model.initial_state, float)
    sigma = np.sqrt(np.abs(np.diagonal(np.asarray(model.initial_covariance, float))))
    points = [x0] + [x0 + sigma[i] * np.eye(len(x0))[i] for i in range(len(x0)) if sigma[i] > 0]
    return [model.step(x, dt)[1:] for x in points]


def lever_arm_warnings(cfg: Config) -> list[str]:
    """A NavSatFix measurement with a horizontal lever arm and models without a heading state: those take
    the antenna at the body origin."""
    out = []
    for m in cfg.measurements:
        if reader_of(m.type).lever_arm and tuple(m.lever_arm[:2]) != (0.0, 0.0):
            lacking = [
                model.name
                for model in cfg.models
                if not (isinstance(model, NonlinearModel) and 'yaw' in model.states)
            ]
            if lacking:
                out.append(
                    f'measurement {m.name}: lever_arm {list(m.lever_arm)} needs a heading; models '
                    f'{", ".join(lacking)} have no yaw state and take the antenna at the body origin'
                )
    return out


def components(adjacency: np.ndarray) -> list[int]:
    """Connected components of an undirected graph (adjacency[i, j] true: an edge i - j): label[i] is the
    smallest vertex of i's component (scipy.sparse.csgraph.connected_components' partition, without its
    import at start-up)."""
    n = len(adjacency)
    label = [-1] * n
    for root in range(n):
        if label[root] >= 0:
            continue
        label[root], todo = root, [root]
        while todo:
            i = todo.pop()
            for j in np.flatnonzero(adjacency[i] | adjacency[:, i]):
                if label[j] < 0:
                    label[j] = root
                    todo.append(int(j))
    return label
