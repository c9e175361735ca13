"""The compiled kernel against the same code run as plain Python (NUMBA_DISABLE_JIT=1)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from mm_estimator.config.params import load_config
from mm_estimator.core import kernel
from mm_estimator.offline.replay import replay

ROOT = Path(__file__).resolve().parents[1]

PLAIN = """
import sys
import numpy as np
from mm_estimator.config.params import load_config
from mm_estimator.offline.replay import replay
r = replay(sys.argv[1], load_config(sys.argv[2]))
np.savez(sys.argv[3], p=r.probabilities, x=r.means, P=r.covariances, t=r.stamps_ns)
"""


def test_plain_python_kernel_equals_the_compiled_one(tmp_path):
    """A short bag (the maneuver bag, J = 3, floored, 1200 fixes) replayed with the kernel interpreted by
    Python gives what the compiled kernel gives."""
    bag, params = ROOT / 'bags' / 'maneuver', ROOT / 'config' / 'maneuver.yaml'
    out = tmp_path / 'plain.npz'
    env = dict(os.environ, NUMBA_DISABLE_JIT='1')
    subprocess.run(
        [sys.executable, '-c', PLAIN, str(bag), str(params), str(out)],
        check=True,
        env=env,
        timeout=600,
    )
    plain = np.load(out)
    compiled = replay(bag, load_config(params))
    assert compiled.processed == len(plain['t']) > 1000
    np.testing.assert_array_equal(compiled.stamps_ns, plain['t'])
    for key, ours in (
        ('p', compiled.probabilities),
        ('x', compiled.means),
        ('P', compiled.covariances),
    ):
        np.testing.assert_allclose(ours, plain[key], rtol=1e-12, atol=1e-12)


def _floor_by_argsort(p: np.ndarray, floor: float) -> None:
    """The floor as it was written before: the sorted order from a stable argsort."""
    if floor <= 0.0 or p.min() >= floor:
        return
    order = np.argsort(p, kind='mergesort')
    tail = 0.0
    for v in p:
        tail += v
    k = 0
    for j in order:
        if p[j] * (1.0 - floor * k) >= floor * tail:
            break
        tail -= p[j]
        k += 1
    p *= (1.0 - floor * k) / tail
    p[order[:k]] = floor


def test_apply_floor_equals_the_argsort_version_bitwise():
    """apply_floor finds the sorted order without allocating; ties (rounded probabilities) included."""
    rng = np.random.default_rng(5)
    for _ in range(3000):
        J = int(rng.integers(1, 12))
        p = rng.dirichlet(np.full(J, rng.choice([0.05, 0.3, 1.0])))
        if rng.random() < 0.3:
            p = np.round(p, 2)
            p = p / p.sum() if p.sum() > 0 else np.full(J, 1.0 / J)
        floor = float(rng.choice([0.001, 0.01, 0.05, 0.9 / J]))
        want, got = p.copy(), p.copy()
        _floor_by_argsort(want, floor)
        kernel.apply_floor(got, floor)
        assert np.array_equal(want, got), (p, floor)
