"""Online whiteness monitor: sliding windows of each model's whitened innovations, for diagnostics.

The node calls :meth:`WhitenessMonitor.add_whitened` once per processed measurement with the bank's
whitened innovations w^j = L_j^{-1} ỹ^j, P^{yj} = L_j L_j^T (:meth:`WhitenessMonitor.add` whitens
them itself; either writes into a ring buffer) and
:meth:`WhitenessMonitor.status` at the diagnostics rate (the run test and Box-Pierce / Ljung-Box
portmanteau tests of :mod:`mm_estimator.core.whiteness` over the window of every channel).

Parameters (``validation.*`` of the schema, :class:`~mm_estimator.config.params.ValidationConfig`):

* ``validation.window`` (int, default 200): samples kept per channel;
* ``validation.level`` (float, default 0.05): family-wise significance level of a model's verdict
  (Bonferroni over its channels and the three tests);
* ``validation.lags`` (int, default 0 = min(25, largest integer below N/10)): portmanteau lags m.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from mm_estimator.core.whiteness import (
    column_tests,
    default_lags,
    portmanteau_tests,
    run_test,
    whiten,
)

MIN_SAMPLES = 20
"""No verdict (white None) before a channel holds this many samples."""


class _Ring:
    """Fixed-size ring buffer of the last ``window`` whitened innovations of all J models, shape (J, m)."""

    def __init__(self, J: int, m: int, window: int):
        self.buf = np.zeros((window, J, m))
        self.count = 0  # samples ever written
        self.window = window

    def push(self, w: np.ndarray) -> None:
        self.buf[self.count % self.window] = w
        self.count += 1

    def push_many(self, W: np.ndarray) -> None:
        """:meth:`push` of each W[k] (K, J, m), in order."""
        K = W.shape[0]
        if K > self.window:
            self.count += K - self.window
            W = W[K - self.window :]
            K = self.window
        self.buf[(self.count + np.arange(K)) % self.window] = W
        self.count += K

    @property
    def size(self) -> int:
        return min(self.count, self.window)

    def ordered(self) -> np.ndarray:
        """The window of all models in time order, shape (size, J, m)."""
        n = self.size
        if self.count <= self.window:
            return self.buf[:n]
        k = self.count % self.window
        return np.concatenate([self.buf[k:], self.buf[:k]])

    def series(self, j: int) -> np.ndarray:
        """Model j's window in time order, shape (size, m)."""
        n = self.size
        if self.count <= self.window:
            return self.buf[:n, j]
        k = self.count % self.window
        return np.concatenate([self.buf[k:, j], self.buf[:k, j]])


class WhitenessMonitor:
    """Sliding-window whiteness of every model's innovations, per channel ``<measurement>.<component>``."""

    def __init__(
        self,
        model_names: Sequence[str],
        window: int = 200,
        level: float = 0.05,
        lags: int | None = None,
        states: Mapping[str, Sequence[str]] | None = None,
    ):
        if isinstance(window, bool) or int(window) != window or window < MIN_SAMPLES:
            raise ValueError(
                f'validation.window must be an integer >= {MIN_SAMPLES}, got {window!r}'
            )
        if not 0.0 < level < 1.0:
            raise ValueError(f'validation.level must be in (0, 1), got {level!r}')
        if lags is not None and not 1 <= lags < window:
            raise ValueError(f'validation.lags must be in [1, window), got {lags!r}')
        self.model_names = tuple(model_names)
        self.J = len(self.model_names)
        self.window = int(window)
        self.level = float(level)
        self.lags = lags
        self.states = {k: tuple(v) for k, v in (states or {}).items()}
        self.rings: dict[str, _Ring] = {}
        self.rejected = (
            0  # innovations that could not be whitened (covariance not PD / not finite)
        )

    def reset(self) -> None:
        """Forget every window (after a bank reset)."""
        self.rings.clear()

    def add(self, measurement: str, innovation: np.ndarray, covariance: np.ndarray) -> bool:
        """Whiten w^j = L_j^{-1} ỹ^j (P^{yj} = L_j L_j^T) for all J models and append to the window.

        innovation (J, m), covariance (J, m, m).  Returns False (and counts it) when a covariance is
        not positive definite or a value is not finite; nothing is appended then.
        """
        y = np.asarray(innovation, dtype=float)
        S = np.asarray(covariance, dtype=float)
        if y.ndim != 2 or y.shape[0] != self.J or S.shape != y.shape + y.shape[1:]:
            raise ValueError(
                f'innovation must be (J={self.J}, m) and covariance (J, m, m); '
                f'got {y.shape} and {S.shape}'
            )
        try:
            w = whiten(y, S)
        except ValueError:  # not positive definite, or not finite
            self.rejected += 1
            return False
        return self.add_whitened(measurement, w)

    def add_whitened(self, measurement: str, whitened: np.ndarray) -> bool:
        """Append already whitened innovations w^j = L_j^{-1} ỹ^j, (J, m) (the bank's StepResult.whitened).

        Returns False (and counts it) when a value is not finite; nothing is appended then."""
        w = whitened
        if not math.isfinite(w.sum()):
            self.rejected += 1
            return False
        ring = self.rings.get(measurement)
        if ring is None or ring.buf.shape[2] != w.shape[1]:
            if w.ndim != 2 or w.shape[0] != self.J:
                raise ValueError(f'whitened innovations must be (J={self.J}, m); got {w.shape}')
            ring = self.rings[measurement] = _Ring(self.J, w.shape[1], self.window)
        ring.push(w)
        return True

    def add_whitened_many(self, measurement: str, whitened: np.ndarray) -> None:
        """:meth:`add_whitened` of each whitened[k] (K, J, m), in order (one array operation)."""
        W = whitened
        finite = np.isfinite(W).all(axis=(1, 2))
        if not finite.all():
            self.rejected += int(W.shape[0] - finite.sum())
            W = W[finite]
        if W.shape[0] == 0:
            return
        ring = self.rings.get(measurement)
        if ring is None or ring.buf.shape[2] != W.shape[2]:
            if W.shape[1] != self.J:
                raise ValueError(f'whitened innovations must be (K, J={self.J}, m); got {W.shape}')
            ring = self.rings[measurement] = _Ring(self.J, W.shape[2], self.window)
        ring.push_many(W)

    def channel_name(self, measurement: str, c: int) -> str:
        """``<measurement>.<state>`` when the states are known, else ``<measurement>.<component index>``."""
        states = self.states.get(measurement, ())
        return f'{measurement}.{states[c] if c < len(states) else c}'

    def channel_series(self, j: int) -> dict[str, np.ndarray]:
        """Model j's window per channel, in time order."""
        out = {}
        for name, ring in self.rings.items():
            s = ring.series(j)
            for c in range(s.shape[1]):
                out[self.channel_name(name, c)] = s[:, c]
        return out

    def status(self, j: int) -> dict[str, Any]:
        """Whiteness of model j over the window (:meth:`statuses`, which computes every model at once).

        Returns n (smallest window among the tested channels), channels (tested C), run_p,
        portmanteau_p (Box-Pierce) and ljung_box_p (each the minimum over the channels), lags, worst
        (channel of the smallest p), nis_per_dof (mean of w² over the window, 1 under the model),
        test_level and white.  ``level`` is the family-wise level of the verdict (Bonferroni):
        white = every one of the 3·C p-values >= test_level = level / (3·C); without the correction a
        white 2-channel model is flagged about 20 % of the time at level 0.05, with it about 5 %.
        white is None until a channel has MIN_SAMPLES samples.
        """
        if not 0 <= j < self.J:
            raise IndexError(f'model index {j} out of range for {self.J} models')
        return self.statuses()[j]

    def statuses(self) -> list[dict[str, Any]]:
        """:meth:`status` of every model: the tests of all models' channels of a measurement in one
        pass (:func:`~mm_estimator.core.whiteness.column_tests`); a channel with an exact zero goes
        through the single-channel tests, one with a constant window is not tested."""
        J = self.J
        out: list[dict[str, Any]] = [
            {
                'model': self.model_names[j],
                'window': self.window,
                'level': self.level,
                'n': 0,
                'channels': 0,
                'run_p': None,
                'portmanteau_p': None,
                'ljung_box_p': None,
                'lags': None,
                'worst': None,
                'nis_per_dof': None,
                'test_level': None,
                'white': None,
            }
            for j in range(J)
        ]
        worst_p = [math.inf] * J
        total, count = [0.0] * J, [0] * J
        ns: list[list[int]] = [[] for _ in range(J)]
        lags_used: list[list[int]] = [[] for _ in range(J)]
        for name, ring in self.rings.items():
            N = ring.size
            if N < MIN_SAMPLES:
                continue
            W = ring.ordered()  # (N, J, m)
            C = W.shape[2]
            E = W.reshape(N, J * C)
            m = self.lags if self.lags is not None else default_lags(N)
            energy = np.einsum('tc,tc->c', E, E)
            try:
                p_all = np.stack(column_tests(E, m), axis=1)  # (J C, 3)
            except ValueError:  # m >= N: no channel of this measurement can be tested yet
                p_all = None
            for j in range(J):
                for c in range(C):
                    col = j * C + c
                    total[j] += float(energy[col])
                    count[j] += N
                    if p_all is None:
                        continue
                    p = tuple(float(v) for v in p_all[col])
                    if p[0] != p[0]:  # NaN: an exact zero or a constant window
                        e = E[:, col]
                        try:
                            bp, lb = portmanteau_tests(e, m)
                            p = (run_test(e).p_value_exact, bp.p_value, lb.p_value)
                        except ValueError:  # constant window: no sign changes, undefined ACF
                            continue
                    ns[j].append(N)
                    lags_used[j].append(m)
                    o = out[j]
                    for key, v in zip(('run_p', 'portmanteau_p', 'ljung_box_p'), p):
                        o[key] = v if o[key] is None else min(o[key], v)
                    if min(p) < worst_p[j]:
                        worst_p[j], o['worst'] = min(p), self.channel_name(name, c)
        for j in range(J):
            if not ns[j]:
                continue
            o = out[j]
            test_level = self.level / (3 * len(ns[j]))
            o.update(
                n=min(ns[j]),
                channels=len(ns[j]),
                lags=max(lags_used[j]),
                nis_per_dof=total[j] / count[j],
                test_level=test_level,
                white=bool(min(o['run_p'], o['portmanteau_p'], o['ljung_box_p']) >= test_level),
            )
        return out


def diagnostic_values(status: Mapping[str, Any]) -> list[tuple[str, str]]:
    """(key, value) pairs of a :meth:`WhitenessMonitor.status` for diagnostic_msgs/KeyValue."""
    white = status.get('white')
    verdict = 'insufficient data' if white is None else ('white' if white else 'not white')

    def num(v: Any) -> str:
        return '' if v is None else f'{v:.4g}'

    return [
        ('whiteness', verdict),
        ('whiteness samples', str(status.get('n', 0))),
        ('whiteness window', str(status.get('window', ''))),
        ('whiteness level', num(status.get('level'))),
        ('whiteness level per test', num(status.get('test_level'))),
        ('run test p', num(status.get('run_p'))),
        ('portmanteau p', num(status.get('portmanteau_p'))),
        ('ljung-box p', num(status.get('ljung_box_p'))),
        ('portmanteau lags', '' if status.get('lags') is None else str(status['lags'])),
        ('worst channel', status.get('worst') or ''),
        ('NIS per dof (window)', num(status.get('nis_per_dof'))),
    ]
