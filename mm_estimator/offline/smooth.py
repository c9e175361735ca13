"""Offline fixed-interval smoothing of a replay (``mm-estimator replay BAG --params FILE --smooth``).

1. The forward pass is replay's (:func:`~mm_estimator.offline.replay.replay`; a bank of linear models
   with constant tables steps runs of one stream in one compiled call that records every step,
   :func:`~mm_estimator.core.kernel.run_recorded`, other banks one measurement at a time); each
   processed measurement's stamp, filtered probabilities, fused estimate and every model's filtered
   mean and covariance (union space) are appended to a temporary file, written a chunk at a time (RAM
   stays flat in bag length).
2. The backward pass (:mod:`mm_estimator.core.smoother`) reads that file memory mapped, a window at a
   time from the end (each window unmapped after use), and writes the smoothed quantities to a second
   temporary file:

   * ``static``: each model's RTS (extended RTS for an EKF member); the models never switch, so the
     smoothed probabilities p(m | Z_1:N) are the final posterior at every step;
   * ``floored``: each member's own RTS (the members never interact in the forward pass); the mode
     probabilities by the backward mode recursion (:data:`PROBABILITIES`) with the transition the floor implies
     (:func:`~mm_estimator.core.smoother.floor_transition`: M = (1 − J f) I + f 1 1ᵀ);
   * ``imm``: the IMM fixed-interval smoother (the IMM forward filter and a backward pass of Kim's form
     whose mode recursion is :data:`PROBABILITIES`, see :mod:`mm_estimator.core.smoother`) with the
     forward pass's M(dt).

   A step whose next record initialised states from a measurement (``initialize_from_first_measurement``)
   is not a transition of the models: the backward pass starts again there (smoothed = filtered).
3. The output bag gets the filtered contract and the smoothed one (``<ns>/smoothed/...``), stamped alike,
   in time order.

``augmented_linear`` models are refused (:class:`SmoothError`).
"""

from __future__ import annotations

import copy
import math
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from mm_estimator import warmup
from mm_estimator.config.params import Config, ConfigError
from mm_estimator.core import kernel
from mm_estimator.core.bank import FilterBank
from mm_estimator.core.member_bank import _EKF, AugmentedBank
from mm_estimator.core.smoother import (
    Transitions,
    backward_linear,
    backward_step,
    floor_transition,
    probabilities_code,
)
from mm_estimator.estimator.streams import Processed, StepBatch
from mm_estimator.io.bagio import BagWriter, open_reader
from mm_estimator.io.outputs import TOPICS, topic_names
from mm_estimator.io.safety import GUARD, Interrupted, check_output_bag
from mm_estimator.offline.replay import ReplayResult, contract_encoder, replay

WINDOW = 4096
"""Records per window of the temporary files (written, mapped and encoded a window at a time)."""

TRUTH_TOPIC = '/ground_truth'

MIXED = True
"""The pairs' prediction is the forward pass's own prior of the target model (see
:mod:`mm_estimator.core.smoother`); False: Kim's original F_j x̂ᵢ."""

PROBABILITIES = 'backward_likelihood'
"""The backward mode recursion (:data:`mm_estimator.core.smoother.PROBABILITIES`): ``backward_likelihood``
(Kim's with what the later data say of m_k beyond m_{k+1}, p(Z_{k+1:N} | m_k, m_{k+1}, Z_1:k)), ``kim``
(Kim 1994) or ``mean_correction`` (Barber's expectation correction, mean approximation)."""


class SmoothError(ConfigError):
    """A bank that cannot be smoothed (augmented_linear models): exit 2, one line."""


def smoothed_topics(namespace: str) -> dict[str, str]:
    """``<ns>/smoothed/<key>`` of the four contract topics."""
    ns = namespace.rstrip('/')
    return {key: f'{ns}/smoothed/{key}' for key in TOPICS}


def output_topics(cfg: Config) -> list[str]:
    """Every topic a smoothing replay writes: the filtered contract and the smoothed one."""
    plain = topic_names(cfg.output.namespace, cfg.output.odometry_topic)
    return [plain[k] for k in TOPICS] + list(smoothed_topics(cfg.output.namespace).values())


def check_smoothable(cfg: Config) -> None:
    """SmoothError naming the first augmented_linear model (no unscented RTS here)."""
    for m in cfg.models:
        if getattr(m, 'kind', None) == 'augmented_linear' or getattr(m, 'estimate', ()):
            raise SmoothError(
                f'--smooth: model {m.name!r} is augmented_linear, which cannot be smoothed '
                '(no unscented RTS); drop --smooth or the model'
            )


def _dtypes(J: int, n: int, nf: int) -> tuple[np.dtype, np.dtype]:
    forward = np.dtype(
        [
            ('t', '<i8'),
            ('restart', '<i8'),
            ('mu', '<f8', (J,)),
            ('mean', '<f8', (nf,)),
            ('cov', '<f8', (nf, nf)),
            ('X', '<f8', (J, n)),
            ('P', '<f8', (J, n, n)),
        ]
    )
    backward = np.dtype(
        [
            ('p', '<f8', (J,)),
            ('mean', '<f8', (nf,)),
            ('cov', '<f8', (nf, nf)),
            ('X', '<f8', (J, n)),
            ('P', '<f8', (J, n, n)),
        ]
    )
    return forward, backward


class Store:
    """Records of one dtype appended to a file a window at a time, read back memory mapped by window."""

    def __init__(self, path: Path, dtype: np.dtype, count: int = 0):
        self.path, self.dtype, self.count = path, dtype, count
        self._buf = np.zeros(WINDOW, dtype)
        self._used = 0
        self._file: Any = None

    def extend(self, K: int, values: dict[str, Any]) -> None:
        """K records at once, field name -> (K, ...) values (windows written out as they fill)."""
        done = 0
        while done < K:
            if self._used == WINDOW:
                self.flush()
            take = min(K - done, WINDOW - self._used)
            rows = self._buf[self._used : self._used + take]
            for key, v in values.items():
                rows[key] = v if np.ndim(v) == 0 else v[done : done + take]
            self._used += take
            self.count += take
            done += take

    def append(self) -> np.void:
        """The next record (filled by the caller), written out when the window is full."""
        if self._used == WINDOW:
            self.flush()
        rec = self._buf[self._used]
        self._used += 1
        self.count += 1
        return rec

    def flush(self) -> None:
        if self._file is None:
            self._file = open(self.path, 'ab')
        if self._used:
            self._file.write(self._buf[: self._used].tobytes())
            self._used = 0

    def close(self) -> None:
        self.flush()
        if self._file is not None:
            self._file.close()
            self._file = None

    def create(self) -> None:
        """Size the file for ``count`` records (for :meth:`window` writes)."""
        with open(self.path, 'wb') as f:
            f.truncate(self.count * self.dtype.itemsize)

    def window(self, a: int, b: int, mode: Literal['r', 'r+'] = 'r') -> np.memmap:
        """Records a..b−1 memory mapped (delete it to unmap)."""
        return np.memmap(
            self.path,
            self.dtype,
            mode,
            offset=a * self.dtype.itemsize,
            shape=(b - a,),
        )


class Fuser:
    """The bank's fusion of given model estimates: Σ p_j x̂_j and its covariance on the fused states
    (derived quantities and angles as the bank's own :meth:`fused`)."""

    def __init__(self, bank: Any):
        self.nf = int(bank.nf)
        self.linear = isinstance(bank, FilterBank)
        if not self.linear:
            self.bank: AugmentedBank = copy.deepcopy(bank)

    def __call__(
        self, X: np.ndarray, P: np.ndarray, p: np.ndarray, mean: np.ndarray, cov: np.ndarray
    ) -> None:
        if self.linear:
            kernel.fuse(X, P, np.ascontiguousarray(p), self.nf, mean, cov)
            return
        bank = self.bank
        if bank.inner is not None:
            n = bank.n
            Xi = np.zeros((len(bank.linear), n + 1))
            Pi = np.zeros((len(bank.linear), n + 1, n + 1))
            Xi[:, :n], Pi[:, :n, :n] = X[bank.linear], P[bank.linear]
            bank.inner.x, bank.inner.P = Xi, Pi
        for j, m in zip(bank.augmented, bank.members):
            assert isinstance(m, _EKF)
            m.set_state(X[j, m.slots].copy(), P[j][m.block].copy())
        bank.probabilities = np.array(p, float)
        bank._fused_cache = None
        mean[:], cov[:] = bank.fused()


class Recorder:
    """The arrays a linear bank's :meth:`~FilterBank.run` records each step's filtered means and
    covariances into (:attr:`FilterBank.record`), grown to the longest run."""

    def __init__(self) -> None:
        self.X = np.zeros((0, 0, 0))
        self.P = np.zeros((0, 0, 0, 0))

    def rows(self, J: int, n: int) -> Any:
        def rows(K: int) -> tuple[np.ndarray, np.ndarray]:
            if len(self.X) < K:
                size = max(K, 2 * len(self.X))
                self.X, self.P = np.zeros((size, J, n)), np.zeros((size, J, n, n))
            return self.X, self.P

        return rows


def union_estimates(bank: Any) -> tuple[np.ndarray, np.ndarray]:
    """Every model's filtered mean (J, n) and covariance (J, n, n) in the union space."""
    if isinstance(bank, FilterBank):
        return bank.x, bank.P
    return bank.union_estimates()


@dataclass
class SmoothResult:
    """The forward replay's result, the smoothing summary and (``keep``) the per-step arrays."""

    replay: ReplayResult
    smoothed: dict[str, Any]
    arrays: dict[str, np.ndarray] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        return {**self.replay.summary(), **self.smoothed}


def read_truth(bag: str | Path) -> tuple[np.ndarray, np.ndarray] | None:
    """(stamps (K,), positions (K, 3)) of ``/ground_truth`` (nav_msgs/msg/Odometry), or None."""
    reader = open_reader(bag)
    try:
        conns = [c for c in reader.connections if c.topic == TRUTH_TOPIC]
        if not conns or conns[0].msgtype != 'nav_msgs/msg/Odometry':
            return None
        ts, ps = [], []
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            p = msg.pose.pose.position
            s = msg.header.stamp
            ts.append(s.sec * 1_000_000_000 + s.nanosec)
            ps.append((p.x, p.y, p.z))
    finally:
        reader.close()
    if not ts:
        return None
    order = np.argsort(ts, kind='stable')
    return np.asarray(ts, np.int64)[order], np.asarray(ps, float)[order]


class _Errors:
    """Running squared position errors of the filtered and smoothed fused means against the truth."""

    def __init__(self, cfg: Config, truth: tuple[np.ndarray, np.ndarray] | None):
        self.axes = [(cfg.state.index(a), k) for k, a in enumerate('xyz') if a in cfg.state]
        self.truth = truth if self.axes else None
        self.sum = np.zeros(2)
        self.count = 0

    def add(self, t: np.ndarray, filtered: np.ndarray, smoothed: np.ndarray) -> None:
        if self.truth is None:
            return
        tt, pp = self.truth
        inside = (t >= tt[0]) & (t <= tt[-1])
        if not inside.any():
            return
        tf = t[inside].astype(float)
        for r, k in self.axes:
            true = np.interp(tf, tt.astype(float), pp[:, k])
            self.sum[0] += float(np.sum((filtered[inside, r] - true) ** 2))
            self.sum[1] += float(np.sum((smoothed[inside, r] - true) ** 2))
        self.count += int(inside.sum())

    def rmse(self) -> tuple[float | None, float | None]:
        if not self.count:
            return None, None
        f, s = np.sqrt(self.sum / self.count)
        return float(f), float(s)


def smooth_replay(
    bag: str | Path,
    cfg: Config,
    output: str | Path | None = None,
    overwrite: bool = False,
    progress: bool = False,
    keep: bool = False,
    tmpdir: str | Path | None = None,
    compiled_forward: bool = True,
) -> SmoothResult:
    """Replay ``bag``, smooth it, and write the filtered and smoothed contracts to ``output``.

    ``keep``: also return the per-step arrays (stamps, filtered and smoothed probabilities, fused means
    and covariances, per-model means and covariances): for tests and small bags; otherwise nothing per
    step stays in RAM.  The temporary files go to ``tmpdir`` (default: the system's) and are removed.
    ``compiled_forward`` (a linear bank): the forward pass steps runs of one stream in one compiled
    call that records every step (:func:`kernel.run_recorded`), as plain replay steps them; False: one
    measurement at a time (the records are the same)."""
    check_smoothable(cfg)
    if output is not None:
        check_output_bag(output, overwrite, [bag], output_topics(cfg))
    with tempfile.TemporaryDirectory(prefix='mm_smooth_', dir=tmpdir) as tmp:
        return _smooth(bag, cfg, Path(tmp), output, overwrite, progress, keep, compiled_forward)


def _smooth(
    bag: str | Path,
    cfg: Config,
    tmp: Path,
    output: str | Path | None,
    overwrite: bool,
    progress: bool,
    keep: bool,
    compiled_forward: bool,
) -> SmoothResult:
    holder: dict[str, Any] = {}
    fwd: Store | None = None
    recorder = Recorder()

    def on_step(p: Processed | StepBatch) -> None:
        nonlocal fwd
        if fwd is None:  # the estimator's bank is known at the first step
            bank = holder['bank'] = _current_bank()
            fdt, bdt = _dtypes(bank.J, bank.n, bank.nf)
            holder['bdt'] = bdt
            fwd = Store(tmp / 'forward.bin', fdt)
        if isinstance(p, StepBatch):
            # a run stepped by kernel.run_recorded: the recorder holds its rows of X, P
            K = len(p)
            fwd.extend(
                K,
                {
                    't': p.stamps_ns,
                    'restart': 0,
                    'mu': p.probabilities,
                    'mean': p.means,
                    'cov': p.covariances,
                    'X': recorder.X[:K],
                    'P': recorder.P[:K],
                },
            )
            return
        rec = fwd.append()
        rec['t'] = p.stamp_ns
        rec['restart'] = p.status != 'updated'
        rec['mu'] = p.probabilities
        rec['mean'] = p.mean
        rec['cov'] = p.covariance
        X, P = union_estimates(holder['bank'])
        rec['X'] = X
        rec['P'] = P

    def on_start(est: Any) -> None:
        made.append(est)
        if compiled_forward and isinstance(est.bank, FilterBank):
            est.bank.record = recorder.rows(est.bank.J, est.bank.n)

    made: list[Any] = []

    def _current_bank() -> Any:
        return made[-1].bank

    result = replay(
        bag,
        cfg,
        None,
        progress=progress,
        on_step=on_step,
        keep=False,
        on_start=on_start,
        step_batches=compiled_forward,
    )
    if fwd is None or fwd.count == 0:
        if output is not None:  # an empty bag, as plain replay writes
            writer = BagWriter(output, _types(cfg), overwrite=overwrite, inputs=[bag])
            writer.close(complete=True, input=str(bag), processed=0)
        return SmoothResult(result, _empty_summary())
    fwd.close()
    bank = holder['bank']
    bwd = Store(tmp / 'backward.bin', holder['bdt'], fwd.count)
    linear = isinstance(bank, FilterBank) and bank.plain
    if not warmup.is_cached(backward_linear if linear else backward_step):
        print(COMPILING, file=sys.stderr, flush=True)  # the first smoothing run: say it, once
    backward(bank, cfg, fwd, bwd)
    truth = read_truth(bag)
    smoothed, arrays = _write(bag, cfg, fwd, bwd, output, overwrite, truth, keep)
    return SmoothResult(result, smoothed, arrays)


COMPILING = "compiling the smoother's kernels once, about a minute (cached for every later run)"
"""Said (stderr) before the backward pass when the smoother's compiled code is not cached yet (its
kernels are not in ``make venv``'s warm-up: about 40-75 s here, once)."""


def _types(cfg: Config) -> dict[str, str]:
    """Topic -> type of the output bag: the filtered contract and the smoothed one."""
    plain = topic_names(cfg.output.namespace, cfg.output.odometry_topic)
    smooth = smoothed_topics(cfg.output.namespace)
    types = {plain[k]: t for k, t in TOPICS.items()}
    types.update({smooth[k]: t for k, t in TOPICS.items()})
    return types


def _empty_summary() -> dict[str, Any]:
    return {
        'smoothed_initial_state': None,
        'smoothed_most_probable_share': None,
        'smoothed_probabilities': None,
        'filtered_position_rmse': None,
        'smoothed_position_rmse': None,
    }


def backward(bank: Any, cfg: Config, fwd: Store, bwd: Store) -> None:
    """The backward pass over the forward store into the backward store (module docstring).  A bank of
    linear models with constant tables takes one compiled call per window (:func:`backward_linear`)."""
    N = fwd.count
    J = bank.J
    mode = bank.mode
    tr = Transitions(bank)
    fuse = Fuser(bank)
    floor = float(getattr(bank, 'floor', 0.0))
    Mfloor = floor_transition(J, floor) if mode == 'floored' else np.eye(J)
    bwd.create()
    last = fwd.window(N - 1, N)[0]
    final = np.array(last['mu'])
    if isinstance(bank, FilterBank) and bank.plain:
        M = tr.markov(0)
        ints, reals = bank.tables
        carry = np.array([0, 1], np.int64)  # the last record: smoothed = filtered
        ps1, Xs1, Ps1 = np.zeros(J), np.zeros((J, bank.n)), np.zeros((J, bank.n, bank.n))
        for a in range(((N - 1) // WINDOW) * WINDOW, -1, -WINDOW):
            b = min(N, a + WINDOW)
            fw, bw = fwd.window(a, b), bwd.window(a, b, 'r+')
            backward_linear(
                fw['t'],
                fw['restart'],
                fw['mu'],
                fw['X'],
                fw['P'],
                ints,
                reals,
                tr.rows,
                M,
                M if mode == 'imm' else Mfloor,
                tr.own,
                tr.angle,
                tr.local,
                tr.angles,
                tr.imm,
                MIXED,
                probabilities_code(PROBABILITIES),
                final,
                mode == 'static',
                bank.nf,
                carry,
                ps1,
                Xs1,
                Ps1,
                bw['p'],
                bw['X'],
                bw['P'],
                bw['mean'],
                bw['cov'],
            )
            bw.flush()
            del fw, bw
        return
    ps1, Xs1, Ps1 = final.copy(), np.array(last['X']), np.array(last['P'])
    t1, restart1 = int(last['t']), bool(last['restart'])
    del last
    ps, Xs, Ps = np.zeros_like(ps1), np.zeros_like(Xs1), np.zeros_like(Ps1)
    mean, cov = np.zeros(bank.nf), np.zeros((bank.nf, bank.nf))
    b = N
    while b > 0:
        a = max(0, b - WINDOW)
        fw = fwd.window(a, b)
        bw = bwd.window(a, b, 'r+')
        for r in range(b - a - 1, -1, -1):
            k = a + r
            rec = fw[r]
            mu = np.ascontiguousarray(rec['mu'])
            X = np.ascontiguousarray(rec['X'])
            P = np.ascontiguousarray(rec['P'])
            if k == N - 1 or restart1:
                ps[:], Xs[:], Ps[:] = mu, X, P
            else:
                dt_ns = t1 - int(rec['t'])
                M = tr.markov(dt_ns)
                F, Q, bb = tr.at(mu, X, P, dt_ns, M)
                Mp = M if mode == 'imm' else Mfloor
                backward_step(
                    mu,
                    X,
                    P,
                    F,
                    Q,
                    bb,
                    tr.own,
                    tr.angle,
                    Mp,
                    tr.imm,
                    ps1,
                    Xs1,
                    Ps1,
                    ps,
                    Xs,
                    Ps,
                    tr.X0,
                    tr.P0,
                    MIXED,
                    probabilities_code(PROBABILITIES),
                )
            if mode == 'static':
                ps[:] = (
                    final  # static: the models never switch, p(m | Z_1:N) is the final posterior
                )
            fuse(Xs, Ps, ps, mean, cov)
            out = bw[r]
            out['p'], out['mean'], out['cov'], out['X'], out['P'] = ps, mean, cov, Xs, Ps
            ps1, Xs1, Ps1 = ps.copy(), Xs.copy(), Ps.copy()
            t1, restart1 = int(rec['t']), bool(rec['restart'])
        bw.flush()
        del fw, bw
        b = a


def _write(
    bag: str | Path,
    cfg: Config,
    fwd: Store,
    bwd: Store,
    output: str | Path | None,
    overwrite: bool,
    truth: tuple[np.ndarray, np.ndarray] | None,
    keep: bool,
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The output bag (filtered and smoothed contracts, in time order), the smoothing summary and the
    kept arrays, in one pass over both stores."""
    N = fwd.count
    J = len(cfg.models)
    plain = topic_names(cfg.output.namespace, cfg.output.odometry_topic)
    smooth = smoothed_topics(cfg.output.namespace)
    writer = cdr = None
    if output is not None:
        writer = BagWriter(output, _types(cfg), overwrite=overwrite, inputs=[bag])
        cdr = contract_encoder(cfg)
    best = np.zeros(J, np.int64)
    errors = _Errors(cfg, truth)
    kept: dict[str, list[np.ndarray]] = {}
    first: tuple[np.ndarray, np.ndarray] | None = None
    written = 0
    try:
        for a in range(0, N, WINDOW):
            b = min(N, a + WINDOW)
            fw, bw = fwd.window(a, b), bwd.window(a, b)
            t = np.array(fw['t'])
            if first is None:
                first = np.array(bw['mean'][0]), np.array(bw['cov'][0])
            best += np.bincount(np.argmax(bw['p'], axis=1), minlength=J)
            errors.add(t, fw['mean'], bw['mean'])
            if keep:
                for key, v in (
                    ('stamps', t),
                    ('probabilities', fw['mu']),
                    ('mean', fw['mean']),
                    ('cov', fw['cov']),
                    ('X', fw['X']),
                    ('P', fw['P']),
                    ('smoothed_probabilities', bw['p']),
                    ('smoothed_mean', bw['mean']),
                    ('smoothed_cov', bw['cov']),
                    ('smoothed_X', bw['X']),
                    ('smoothed_P', bw['P']),
                ):
                    kept.setdefault(key, []).append(np.array(v))
            if writer is not None and cdr is not None:
                f = cdr.serialize_batch(t, fw['mu'], fw['mean'], fw['cov'])
                s = cdr.serialize_batch(t, bw['p'], bw['mean'], bw['cov'])
                columns = [(plain[k], f[k]) for k in TOPICS] + [(smooth[k], s[k]) for k in TOPICS]
                write = writer.write_raw
                with GUARD:
                    for i, ti in enumerate(t.tolist()):
                        for topic, rows in columns:
                            write(topic, ti, rows[i])
                    written += len(t)
            del fw, bw
    except BaseException as exc:
        if writer is not None:
            writer.close(complete=False, input=str(bag), processed=written)
            if isinstance(exc, Interrupted):
                exc.note = (
                    f'after smoothing {N} measurements; the output of {written} is in '
                    f'{writer.partial} (a finalised bag); {output} is left as it was'
                )
        raise
    if writer is not None:
        writer.close(complete=True, input=str(bag), processed=written)
    assert first is not None
    rmse_f, rmse_s = errors.rmse()
    summary = {
        'smoothed_initial_state': dict(zip(cfg.state, map(float, first[0]))),
        'smoothed_initial_covariance_diagonal': dict(
            zip(cfg.state, map(float, np.diagonal(first[1])))
        ),
        'smoothed_most_probable_share': [float(v) for v in best / N],
        'smoothed_probabilities': {
            'static': 'the final posterior (static models never switch)',
            'floored': f"backward recursion '{PROBABILITIES}' with the floor's transition"
            ' (1 - J f) I + f',
            'imm': f"IMM fixed-interval smoother (backward recursion '{PROBABILITIES}',"
            ' M(dt) of the forward pass)',
        }[cfg.mode],
        'filtered_position_rmse': rmse_f,
        'smoothed_position_rmse': rmse_s,
    }
    arrays = {k: np.concatenate(v) for k, v in kept.items()}
    return summary, arrays


def format_smoothed(summary: dict[str, Any]) -> str:
    """The smoothing lines of the replay table."""
    lines = []
    share = summary.get('smoothed_most_probable_share')
    if share is not None:
        models = summary['models']
        lines.append(
            'smoothed most probable: '
            + ', '.join(f'{m} {100 * s:.1f}%' for m, s in zip(models, share))
            + f'  ({summary["smoothed_probabilities"]})'
        )
        init = summary['smoothed_initial_state']
        lines.append(
            'smoothed initial state: ' + ', '.join(f'{k} {v:.6g}' for k, v in init.items())
        )
    f, s = summary.get('filtered_position_rmse'), summary.get('smoothed_position_rmse')
    if f is not None and s is not None:
        ratio = s / f if f > 0 else math.nan
        lines.append(f'position RMSE: filtered {f:.4g}, smoothed {s:.4g} ({100 * ratio:.1f}%)')
    return '\n'.join(lines)
