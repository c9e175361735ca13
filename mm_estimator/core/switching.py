"""Markov switching in time: a generator matrix Λ and the transition matrix of a step, M(dt) = e^{Λ dt}.

A continuous-time Markov chain with generator Λ (Λ_ij ≥ 0 for i ≠ j, rows summing to 0) switches
from model i to model j at rate Λ_ij per second; the probability of being in model j after dt
seconds, having been in model i, is M(dt)_ij = (e^{Λ dt})_ij.  So M(dt) has rows summing to 1, and
M(dt1) M(dt2) = M(dt1 + dt2): measurements at any rates (10 Hz, 50 Hz, several streams at once)
give the same switching behaviour per second, which a per-measurement matrix does not.

Mean sojourn times τ_i (the expected time spent in model i before leaving it) give Λ_ii = −1/τ_i,
and a departure goes to each of the other J − 1 models equally: Λ_ij = 1/(τ_i (J − 1)).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mm_estimator.core.models import expm_small

CACHE_SIZE = 512


def generator_problem(rates: np.ndarray, tol: float = 1e-9) -> str:
    """'' when ``rates`` is a generator (square, off-diagonal ≥ 0, rows summing to 0), else what is wrong."""
    if rates.ndim != 2 or rates.shape[0] != rates.shape[1]:
        return f'must be a square matrix, got shape {rates.shape}'
    off = rates - np.diag(np.diag(rates))
    if (off < 0).any():
        return 'off-diagonal entries are switching rates per second and must be >= 0'
    scale = max(1.0, float(np.abs(rates).max(initial=0.0)))
    sums = rates.sum(axis=1)
    if not np.allclose(sums, 0.0, atol=tol * scale):
        return f'rows must sum to 0 (Λ_ii = −Σ_j≠i Λ_ij); row sums are {sums.tolist()}'
    return ''


def generator_from_sojourn_times(times: Sequence[float]) -> np.ndarray:
    """Λ_ii = −1/τ_i, Λ_ij = 1/(τ_i (J − 1)) for j ≠ i (a departure goes to each other model equally)."""
    tau = np.asarray(times, float)
    J = len(tau)
    if J < 2:
        raise ValueError('mean sojourn times need at least two models')
    if not (np.isfinite(tau).all() and (tau > 0).all()):
        raise ValueError(f'mean sojourn times must be positive and finite, got {tau.tolist()}')
    leave = 1.0 / tau
    L = np.repeat((leave / (J - 1))[:, None], J, axis=1)
    np.fill_diagonal(L, -leave)
    return L


class MarkovSwitching:
    """M(dt) = e^{Λ dt} (scipy.linalg.expm), cached per dt in integer nanoseconds."""

    def __init__(self, rates: np.ndarray):
        rates = np.asarray(rates, float)
        problem = generator_problem(rates)
        if problem:
            raise ValueError(f'transition rates {problem}')
        self.rates = rates
        self._cache: dict[int, np.ndarray] = {}

    def matrix(self, dt_ns: int) -> np.ndarray:
        """M(dt) = e^{Λ dt}, dt = dt_ns · 1e-9 s: row i holds P(model i at t → model j at t + dt)."""
        hit = self._cache.get(dt_ns)
        if hit is None:
            if len(self._cache) >= CACHE_SIZE:
                self._cache.clear()
            M = expm_small(self.rates * (dt_ns * 1e-9))
            M = np.clip(M, 0.0, None)  # e^{Λ dt} ≥ 0 in exact arithmetic; rounding may give −1e-17
            hit = self._cache[dt_ns] = M / M.sum(axis=1, keepdims=True)
        return hit


def transition_at(
    switching: MarkovSwitching | None, transition: np.ndarray | None, dt_ns: int
) -> np.ndarray:
    """The IMM transition matrix of a step of dt_ns: M(dt) = e^{Λ dt} with transition rates, else the
    per-step transition matrix."""
    if switching is not None:
        return switching.matrix(dt_ns)
    if transition is None:
        raise ValueError('mode imm needs a transition matrix or transition rates')
    return transition
