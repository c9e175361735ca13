"""Cost per step (predict + update + fusion) of the EKF members beside the linear kinds, J = 3, m = 2."""

from __future__ import annotations

import time

import numpy as np

from mm_estimator.core.augmented import make_bank
from mm_estimator.core.models import build_model
from mm_estimator.core.nonlinear import constant_turn_model, unicycle_model


def run(models, fused, mode, steps=1000):
    J = len(models)
    M = np.full((J, J), 0.02) + np.eye(J) * (1 - 0.02 * J)
    bank = make_bank(models, np.full(J, 1 / J), fused, mode, 0.001, M if mode == 'imm' else None)
    idx = bank.measurement_indices(['x', 'y'])
    rng = np.random.default_rng(0)
    R = 0.25 * np.eye(2)
    t = 1_000_000_000
    t0 = time.perf_counter()
    for _ in range(steps):
        t += 10_000_000 + int(rng.integers(-500_000, 500_000))
        bank.step(t, idx, rng.normal(size=2), R)
        bank.fused()
    return (time.perf_counter() - t0) / steps * 1e6


def main():
    cv = [
        build_model(f'cv{k}', 'constant_velocity', {'axes': ('x', 'y'), 'q': 0.1 * (k + 1)})
        for k in range(3)
    ]
    ct = [
        build_model(
            f'ct{k}',
            'coordinated_turn',
            {'axes': ('x', 'y'), 'q': 0.1, 'turn_rate': 0.2 * (k - 1)},
        )
        for k in range(3)
    ]
    uni = [unicycle_model(f'u{k}', [0.1 * (k + 1), 0.1]) for k in range(3)]
    turn = [constant_turn_model(f't{k}', ('x', 'y'), 0.1 * (k + 1), 0.01) for k in range(3)]
    fused = ('x', 'y')
    for name, models in (
        ('constant_velocity (linear bank)', cv),
        ('coordinated_turn (linear bank)', ct),
        ('unicycle (EKF)', uni),
        ('constant_turn (EKF)', turn),
        ('2 constant_velocity + 1 unicycle', cv[:2] + uni[:1]),
    ):
        for mode in ('floored', 'imm'):
            print(f'{name:36s} {mode:8s} {run(models, fused, mode):7.1f} us/step')


if __name__ == '__main__':
    main()
