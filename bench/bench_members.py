"""Cost per step (predict + update + fusion) of the EKF members beside the linear kinds, m = 2.

J = 3 and J = 8 members of one kind (different q), modes floored and imm, one bank step plus
``bank.fused()`` per measurement; a mixed bank (2 constant_velocity + 1 unicycle); one EKF member's
predict and update alone.  A bank with EKF members (an AugmentedBank) steps in one call of the compiled
ekf_kernel.bank_step; the linear kinds alone in the compiled linear kernel (FilterBank, kernel.step).
README.md ("What an EKF member costs") has the figures before and after the EKF kernel."""

from __future__ import annotations

import sys
import time

import numpy as np

from mm_estimator.core.kinds import build_model
from mm_estimator.core.member_bank import make_bank
from mm_estimator.core.model_kinds import constant_turn_model, unicycle_model
from mm_estimator.core.nonlinear import EKFMember, member_rows, parse_combination


def run(models, fused, mode, steps=1000):
    """Mean µs per (step + fused) over ``steps`` measurements of x, y at ~100 Hz (after 50 warm-up steps)."""
    J = len(models)
    M = np.full((J, J), 0.02) + np.eye(J) * (1 - 0.02 * J)
    bank = make_bank(models, np.full(J, 1 / J), fused, mode, 0.001, M if mode == 'imm' else None)
    idx = bank.measurement_indices(['x', 'y'])
    rng = np.random.default_rng(0)
    R = 0.25 * np.eye(2)
    t = 1_000_000_000
    t0 = 0.0
    for k in range(steps + 50):
        if k == 50:
            t0 = time.perf_counter()
        t += 10_000_000 + int(rng.integers(-500_000, 500_000))
        bank.step(t, idx, rng.normal(size=2), R)
        bank.fused()
    return (time.perf_counter() - t0) / steps * 1e6


def member(model, steps=20000):
    """Mean µs of one EKF member's predict (T = 10 ms) and its update with x, y, through EKFMember."""
    f = EKFMember(model)
    rows = member_rows(model, [parse_combination(r) for r in ('x', 'y')])
    R = 0.25 * np.eye(2)
    Z = np.random.default_rng(0).normal(size=(steps + 100, 2))
    for k in range(100):
        f.predict(0.01)
        f.update(rows, Z[k], R, None)
    t0 = time.perf_counter()
    for _ in range(steps):
        f.predict(0.01)
    t1 = time.perf_counter()
    for k in range(steps):
        f.update(rows, Z[100 + k], R, None)
    t2 = time.perf_counter()
    return (t1 - t0) / steps * 1e6, (t2 - t1) / steps * 1e6


def kinds(J):
    """{label: J models of one kind}."""
    return {
        'constant_velocity (linear)': [
            build_model(f'cv{k}', 'constant_velocity', {'axes': ('x', 'y'), 'q': 0.1 * (k + 1)})
            for k in range(J)
        ],
        'coordinated_turn (linear)': [
            build_model(
                f'ct{k}',
                'coordinated_turn',
                {'axes': ('x', 'y'), 'q': 0.1, 'turn_rate': 0.2 * (k - 1)},
            )
            for k in range(J)
        ],
        'unicycle (EKF)': [unicycle_model(f'u{k}', [0.1 * (k + 1), 0.1]) for k in range(J)],
        'constant_turn (EKF)': [
            constant_turn_model(f't{k}', ('x', 'y'), 0.1 * (k + 1), 0.01) for k in range(J)
        ],
    }


def main(sizes=(3, 8)):
    fused = ('x', 'y')
    print(f'{"models":34s} {"J":>2s} {"floored":>9s} {"imm":>9s}   (µs per step + fused)')
    for J in sizes:
        for name, models in kinds(J).items():
            cost = [
                run(models, fused, mode, 1000 if J <= 3 else 400) for mode in ('floored', 'imm')
            ]
            print(f'{name:34s} {J:2d} {cost[0]:9.1f} {cost[1]:9.1f}')
    k3 = kinds(3)
    mixed = k3['constant_velocity (linear)'][:2] + k3['unicycle (EKF)'][:1]
    cost = [run(mixed, fused, mode) for mode in ('floored', 'imm')]
    print(f'{"2 constant_velocity + 1 unicycle":34s} {3:2d} {cost[0]:9.1f} {cost[1]:9.1f}')
    for name in ('unicycle (EKF)', 'constant_turn (EKF)'):
        p, u = member(k3[name][0])
        print(f'one member alone, {name:20s} predict {p:5.1f} µs, update {u:5.1f} µs')


if __name__ == '__main__':
    main(tuple(int(a) for a in sys.argv[1:]) or (3, 8))
