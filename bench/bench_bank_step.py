"""A bank step (step + fused) at J = 1, 3, 8, 32 of this tree against another checkout, side by side.

    python bench/bench_bank_step.py [OTHER_TREE] [--runs 7] [--repeats 7] [--scale 2]

OTHER_TREE (e.g. a checkout of an earlier commit: ``git archive 0798dc7 | tar -x -C /tmp/before``) is
run alternately with this tree, each run a fresh process (its numba cache warmed first).  In a run every
bank is timed ``repeats`` times, each the mean CPU µs per step over ``scale`` × (4000 / 1600 / 500)
steps at J < 8 / 8 / 32 (CPU time, as the machine may be shared); the run's figure is the least of its
repeats (contention only ever adds time).  Per bank it prints the median over the runs of each tree's
figure and their ratio this / other (the issue's "median of 5 alternating runs"), the ratio of the
least figures over all runs, and the spread of the per-run ratios (run k of this tree against run k of
the other, the two adjacent in time: min .. max): a ratio is only a difference when its spread
excludes 1.  Two checkouts of the same commit show the machine's noise.  Banks: J constant velocity
models (the linear kernel, FilterBank), J unicycles (the EKF kernel's bank_step) in floored mode, and J
alternating constant velocity models and unicycles in imm mode.  Without OTHER_TREE: this tree only.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
SIZES = (1, 3, 8, 32)

CHILD = r"""
import json, sys, time
import numpy as np
try:
    from mm_estimator.core.member_bank import make_bank
    from mm_estimator.core.kinds import build_model
    from mm_estimator.core.model_kinds import unicycle_model
except ImportError:  # an earlier tree
    from mm_estimator.core.augmented import make_bank
    from mm_estimator.core.models import build_model
    from mm_estimator.core.nonlinear import unicycle_model


def cv(k):
    return build_model(f'cv{k}', 'constant_velocity', {'axes': ('x', 'y'), 'q': 0.1 * (k + 1)})


def uni(k):
    return unicycle_model(f'u{k}', [0.1 * (k + 1), 0.1])


def timed(models, mode, steps):
    # the least over the repeats of the mean CPU µs (this process's) per step + fused
    return min(_timed(models, mode, steps) for _ in range(REPEATS))


def _timed(models, mode, steps):
    J = len(models)
    M = np.full((J, J), 0.02 / max(J - 1, 1)) + np.eye(J) * (1 - 0.02 - 0.02 / max(J - 1, 1))
    if J == 1:
        M = np.eye(1)
    bank = make_bank(models, np.full(J, 1 / J), ('x', 'y'), mode, 0.001 / J, M if mode == 'imm' else None)
    idx = bank.measurement_indices(['x', 'y'])
    rng = np.random.default_rng(0)
    R = 0.25 * np.eye(2)
    Z = rng.normal(size=(steps + 50, 2))
    dts = 10_000_000 + rng.integers(-500_000, 500_000, steps + 50)
    t = 1_000_000_000
    t0 = 0.0
    for k in range(steps + 50):
        if k == 50:
            t0 = time.process_time()
        t += int(dts[k])
        bank.step(t, idx, Z[k], R)
        bank.fused()
    return (time.process_time() - t0) / steps * 1e6


out = {}
for J in SIZES:
    steps = int(SCALE * (4000 if J < 8 else (1600 if J == 8 else 500)))
    out[f'linear floored J={J}'] = timed([cv(k) for k in range(J)], 'floored', steps)
    out[f'unicycle floored J={J}'] = timed([uni(k) for k in range(J)], 'floored', steps)
    out[f'cv+unicycle imm J={J}'] = timed([cv(k) if k % 2 else uni(k) for k in range(J)], 'imm', steps)
print(json.dumps(out))
"""


def run(tree: Path, repeats: int = 1, scale: float = 0.05) -> dict[str, float]:
    env = dict(os.environ, PYTHONPATH=str(tree), OPENBLAS_NUM_THREADS='1')
    code = f'SIZES = {SIZES!r}\nREPEATS = {repeats}\nSCALE = {scale}\n' + CHILD
    res = subprocess.run(
        [sys.executable, '-c', code],
        env=env,
        cwd=str(tree),
        check=True,
        capture_output=True,
        text=True,
        timeout=3600,
    )
    out: dict[str, float] = json.loads(res.stdout.strip().splitlines()[-1])
    return out


def _option(argv: list[str], name: str, default: float) -> float:
    if name not in argv:
        return default
    i = argv.index(name)
    value = float(argv[i + 1])
    del argv[i : i + 2]
    return value


def main(argv: list[str]) -> int:
    runs = int(_option(argv, '--runs', 7))
    repeats = int(_option(argv, '--repeats', 7))
    scale = _option(argv, '--scale', 2.0)
    other = Path(argv[0]).resolve() if argv else None
    trees = [HERE] + ([other] if other is not None else [])
    for tree in trees:  # warm the numba caches (compile once)
        run(tree)
    results: dict[Path, list[dict[str, float]]] = {t: [] for t in trees}
    for k in range(runs):
        for tree in trees if k % 2 == 0 else trees[::-1]:  # ABBA: neither goes first every time
            results[tree].append(run(tree, repeats, scale))
    keys = list(results[HERE][0])
    med = {t: {k: statistics.median(r[k] for r in results[t]) for k in keys} for t in trees}
    low = {t: {k: min(r[k] for r in results[t]) for k in keys} for t in trees}
    print(
        f'{runs} alternating runs, each bank the least of {repeats} repeats of the mean over '
        f'{scale:g} x (4000/1600/500) steps (µs per step + fused, m = 2)'
    )
    head = f'{"bank":26s} {"this µs":>9s}'
    if other is not None:
        head += f' {"other µs":>9s} {"median":>7s} {"least":>7s} {"per-run ratios":>15s}'
    print(head)
    for k in keys:
        line = f'{k:26s} {med[HERE][k]:9.2f}'
        if other is not None:
            pairs = [a[k] / b[k] for a, b in zip(results[HERE], results[other])]
            line += (
                f' {med[other][k]:9.2f} {med[HERE][k] / med[other][k]:7.3f}'
                f' {low[HERE][k] / low[other][k]:7.3f} {min(pairs):7.3f}..{max(pairs):.3f}'
            )
        print(line)
    if other is not None:
        ratios = [med[HERE][k] / med[other][k] for k in keys]
        print(f'median ratio over the banks {statistics.median(ratios):.3f}')
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
