"""Adaptive measurement noise by covariance matching (``measurement.<name>.noise: adaptive``).

Per model j (each filter its own estimate: a model whose predictions are worse sees larger innovations),
over the last N pre-fit innovations ỹ_i^j of the measurement with their prior covariances
H P_i^{j−} Hᵀ = S_i^j − R_i^j (S the innovation covariance, R_i^j the noise that step used):

    R̂^j = (1/N) Σ_i (ỹ_i^j ỹ_i^{jᵀ} − H P_i^{j−} Hᵀ)

and, with the noise the message reports R_msg = L Lᵀ (Cholesky),

    A = L⁻¹ R̂^j L⁻ᵀ = V Λ Vᵀ,   R^j = L V clip(Λ, 1/b, b) Vᵀ Lᵀ

(the eigenvalues of R_msg^{−1/2} R̂ R_msg^{−1/2} clipped to [1/b, b]: R^j stays within a factor b of the
reported noise either way, and positive definite).  Until N innovations are in, R^j = R_msg.  Only
updated steps enter the window, in the order they are applied, so the estimate is a function of the
measurements alone: the node and replay give the same.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def matched_noise(R_msg: np.ndarray, R_hat: np.ndarray, bound: float) -> np.ndarray:
    """R = L V clip(Λ, 1/b, b) Vᵀ Lᵀ, R_msg = L Lᵀ, L⁻¹ R̂ L⁻ᵀ = V Λ Vᵀ (module docstring)."""
    L = np.linalg.cholesky(R_msg)
    Linv = np.linalg.inv(L)
    A = Linv @ R_hat @ Linv.T
    lam, V = np.linalg.eigh(0.5 * (A + A.T))
    C = (V * np.clip(lam, 1.0 / bound, bound)) @ V.T
    R: np.ndarray = L @ C @ L.T
    out: np.ndarray = 0.5 * (R + R.T)
    return out


class AdaptiveNoise:
    """One measurement's window of the last N terms ỹ ỹᵀ − H P⁻ Hᵀ per model, and the matched R."""

    def __init__(self, J: int, m: int, window: int, bound: float):
        self.J, self.m, self.window, self.bound = J, m, int(window), float(bound)
        self.terms = np.zeros((self.window, J, m, m))
        self.reset()

    def reset(self) -> None:
        self.count = 0  # innovations recorded (the ring's next slot is count % window)
        self.terms[...] = 0.0

    def noise(self, R_msg: np.ndarray) -> np.ndarray:
        """(J, m, m): R^j for the next step of each model (R_msg each until the window is full)."""
        R_msg = np.asarray(R_msg, float)
        if self.count < self.window:
            return np.broadcast_to(R_msg, (self.J, self.m, self.m)).copy()
        R_hat = self.terms.mean(axis=0)
        return np.stack([matched_noise(R_msg, R_hat[j], self.bound) for j in range(self.J)])

    def record(self, y: np.ndarray, S: np.ndarray, R_used: np.ndarray) -> None:
        """Add an updated step's innovations y (J, m), their covariances S (J, m, m) and the noise each
        model used R_used (J, m, m): the term ỹ ỹᵀ − (S − R) per model."""
        self.terms[self.count % self.window] = y[:, :, None] * y[:, None, :] - (S - R_used)
        self.count += 1

    def snapshot(self) -> tuple[int, np.ndarray]:
        return self.count, self.terms.copy()

    def restore(self, snap: tuple[int, np.ndarray]) -> None:
        self.count, self.terms[...] = snap[0], snap[1]


def scale_probabilities(
    measurement: str, scales: Sequence[float], probabilities: np.ndarray
) -> list[tuple[str, str]]:
    """Per noise scale s of a measurement, the probability that its noise is s R: the sum of the
    probabilities of the models with that scale, most probable first, as one (key, text) pair, e.g.
    ('noise scale probabilities', 'gnss x25: 0.93, x1: 0.07'); [] when every model takes scale 1."""
    if not len(scales):
        return []
    p = np.asarray(probabilities, float)
    total: dict[float, float] = {}
    for s, pj in zip(scales, p):
        total[float(s)] = total.get(float(s), 0.0) + float(pj)
    parts = [f'x{s:g}: {v:.2f}' for s, v in sorted(total.items(), key=lambda kv: -kv[1])]
    return [('noise scale probabilities', f'{measurement} ' + ', '.join(parts))]
