"""The ``validate`` command: is each candidate model's innovation sequence white?

"If the model structure is correct and observable then the output prediction error is white
noise."  A bag is replayed through the same core as ``replay`` (:func:`~mm_estimator.offline.replay.process_bag`);
for every model j and measurement stream the innovations ỹ^j_k (m components) and their covariances
P^{yj}_k are collected, whitened

    w_k = L_k^{-1} ỹ^j_k,   P^{yj}_k = L_k L_k^T  (lower Cholesky),   cov(w_k) = I under the model,

and every component of w is one *channel*, named ``<measurement>.<state>`` (component i of L^{-1} ỹ
is the innovation of state i decorrelated from the components before it).  Each channel gets the
run test, Box-Pierce and Ljung-Box portmanteau tests, the ACF with its ±z/√N limits and a normality
test (:func:`~mm_estimator.core.whiteness.whiteness_report`); each (model, stream) gets the chi-square
test of its mean NIS.  A model is *rejected* when any of its channels is not white at ``level``.

The samples can be restricted to where the ground truth says a given model governs the motion
(``when``, from a ``std_msgs/msg/String`` topic, by log time since String has no header), skipping
``settle`` seconds after each switch of the true model (a filter carries the previous leg's error
into the next leg), and to a time window ``[start, end)`` in seconds since the first measurement.
Concatenating white, zero-mean, unit-variance segments gives a white series, so the tests apply to
the concatenation unchanged.

In ``imm`` mode each filter starts every step from the mixed estimate, so its innovations are those
of the mixture rather than of its own model: validate the candidate models in ``static`` or
``floored`` mode.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mm_estimator.config.params import Config
from mm_estimator.core.whiteness import (
    NisTestResult,
    WhitenessReport,
    nis_test,
    whiteness_report,
)
from mm_estimator.io.bagio import open_reader
from mm_estimator.offline.replay import process_bag

TRUTH_TOPIC = '/ground_truth/model'
TRUTH_TYPE = 'std_msgs/msg/String'
MIN_SAMPLES = 20
"""Channels with fewer selected samples are not tested (verdict None)."""


class ValidationError(ValueError):
    """A request the bag or the parameters cannot answer (unknown model, no ground truth, ...)."""


# ----------------------------------------------------------------------------- results


@dataclass(frozen=True)
class Selection:
    """Which samples enter the tests: truth model in ``when``, ``settle`` s after a switch, [start, end) s."""

    when: tuple[str, ...] = ()
    settle: float = 0.0
    start: float | None = None
    end: float | None = None
    truth_topic: str = TRUTH_TOPIC

    def to_dict(self) -> dict[str, Any]:
        return {
            'when': list(self.when),
            'settle': self.settle,
            'start': self.start,
            'end': self.end,
            'truth_topic': self.truth_topic,
        }


@dataclass
class ChannelResult:
    """One whitened innovation component of one model: its series and its whiteness tests."""

    model: str
    measurement: str
    state: str
    t: np.ndarray  # seconds since the first measurement
    residual: np.ndarray  # whitened innovation component
    level: float  # level the verdict used (level / (3 channels) with Bonferroni)
    report: WhitenessReport | None
    reason: str = ''  # why not tested, when report is None

    @property
    def name(self) -> str:
        return f'{self.measurement}.{self.state}'

    @property
    def white(self) -> bool | None:
        return None if self.report is None else self.report.white

    def row(self) -> dict[str, Any]:
        """The table's fields: N, sign changes, run p, Q(m), m, Box-Pierce p, Ljung-Box p, lags outside,
        normality p, white."""
        r = self.report
        if r is None:
            return {
                'channel': self.name,
                'n': int(self.residual.size),
                'white': None,
                'reason': self.reason,
            }
        return {
            'channel': self.name,
            'n': r.n,
            'sign_changes': r.run.sign_changes,
            'expected_sign_changes': r.run.expected,
            'run_p': r.run.p_value_exact,
            'portmanteau_q': r.box_pierce.statistic,
            'lags': r.m,
            'portmanteau_p': r.box_pierce.p_value,
            'ljung_box_q': r.ljung_box.statistic,
            'ljung_box_p': r.ljung_box.p_value,
            'lags_outside': r.acf.outside.tolist(),
            'acf_limit': r.acf.limit,
            'normality_p': r.normality.p_value,
            'outliers': r.normality.n_outliers,
            'level': self.level,
            'white': r.white,
        }

    def to_dict(self) -> dict[str, Any]:
        return {
            'model': self.model,
            'measurement': self.measurement,
            'state': self.state,
            **self.row(),
            'reason': self.reason,
            'report': None if self.report is None else self.report.to_dict(),
            't': self.t.tolist(),
            'residual': self.residual.tolist(),
        }


@dataclass
class NisResult:
    """Chi-square test of the mean NIS of one model on one measurement stream."""

    model: str
    measurement: str
    m: int
    test: NisTestResult | None
    reason: str = ''

    def to_dict(self) -> dict[str, Any]:
        return {
            'model': self.model,
            'measurement': self.measurement,
            'm': self.m,
            'reason': self.reason,
            **({} if self.test is None else self.test.to_dict()),
        }


@dataclass
class ValidationResult:
    """Whiteness of every (model, channel), NIS per (model, stream), and the model probabilities."""

    bag: str
    mode: str
    level: float
    lags: int | None
    bonferroni: bool
    selection: Selection
    all_models: tuple[str, ...]
    models: tuple[str, ...]
    channels: list[ChannelResult]
    nis: list[NisResult]
    t0_ns: int
    prob_t: np.ndarray  # seconds since the first measurement
    probabilities: np.ndarray  # (N, J) over all processed measurements
    truth: tuple[np.ndarray, list[str]] | None = None  # (seconds, model names) when in the bag
    counts: dict[str, Any] = field(default_factory=dict)

    def model_channels(self, model: str) -> list[ChannelResult]:
        return [c for c in self.channels if c.model == model]

    def verdict(self, model: str) -> bool | None:
        """True: white on every tested channel; False: not white on some channel; None: nothing tested."""
        tested = [c.white for c in self.model_channels(model) if c.white is not None]
        return None if not tested else all(tested)

    def rejected(self, model: str) -> bool:
        return self.verdict(model) is False

    def to_dict(self) -> dict[str, Any]:
        """Every field, JSON-ready (no NaN: missing values are null)."""
        return _finite(
            {
                'bag': self.bag,
                'mode': self.mode,
                'level': self.level,
                'lags': self.lags,
                'bonferroni': self.bonferroni,
                'selection': self.selection.to_dict(),
                'all_models': list(self.all_models),
                'models': list(self.models),
                'verdicts': {
                    m: {
                        'white': self.verdict(m),
                        'rejected': self.rejected(m),
                        'channels': [c.name for c in self.model_channels(m)],
                    }
                    for m in self.models
                },
                'channels': [c.to_dict() for c in self.channels],
                'nis': [n.to_dict() for n in self.nis],
                't0_ns': self.t0_ns,
                'probabilities': {'t': self.prob_t.tolist(), 'p': self.probabilities.tolist()},
                'truth': None
                if self.truth is None
                else {'t': self.truth[0].tolist(), 'model': self.truth[1]},
                'counts': self.counts,
            }
        )

    def table(self) -> str:
        """The per-model text table (see :func:`format_table`)."""
        return format_table(self)


def _finite(v: Any) -> Any:
    """NaN and ±Inf to None, recursively (json.dumps would write invalid JSON)."""
    if isinstance(v, float):
        return v if np.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite(x) for x in v]
    return v


# ----------------------------------------------------------------------------- collection


@dataclass
class _Stream:
    """Innovations of all J models on one measurement stream, in stamp order."""

    states: tuple[str, ...]
    t_ns: list[int] = field(default_factory=list)
    w: list[np.ndarray] = field(default_factory=list)  # (J, m) each: the bank's whitened ỹ


def read_truth(bag: str | Path, topic: str = TRUTH_TOPIC) -> tuple[np.ndarray, list[str]] | None:
    """The true model's name against log time (ns) from a std_msgs/msg/String topic; None if absent."""
    reader = open_reader(bag, warn=None)  # a damaged bag: replay's reading of it warns
    try:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            return None
        if conns[0].msgtype != TRUTH_TYPE:
            raise ValidationError(
                f'truth topic {topic} has type {conns[0].msgtype}, expected {TRUTH_TYPE}'
            )
        rows = [
            (t, reader.deserialize(raw, c.msgtype).data)
            for c, t, raw in reader.messages(connections=conns)
        ]
    finally:
        reader.close()
    rows.sort(key=lambda r: r[0])
    return np.array([r[0] for r in rows], dtype=np.int64), [r[1] for r in rows]


def truth_labels(
    t_ns: np.ndarray, truth: tuple[np.ndarray, list[str]]
) -> tuple[np.ndarray, np.ndarray]:
    """For each stamp: the true model (latest truth sample at or before it; '' before the first) and the
    seconds since that model's leg began (the first truth sample of the run of equal names)."""
    tt, names = truth
    if tt.size == 0:
        return np.full(t_ns.shape, '', dtype=object), np.full(t_ns.shape, -np.inf)
    leg_start = np.empty(tt.size, dtype=np.int64)
    for i in range(tt.size):
        leg_start[i] = tt[i] if i == 0 or names[i] != names[i - 1] else leg_start[i - 1]
    k = np.searchsorted(tt, t_ns, side='right') - 1
    ok = k >= 0
    kk = np.where(ok, k, 0)
    labels = np.where(ok, np.array(names, dtype=object)[kk], '')
    since = np.where(ok, (t_ns - leg_start[kk]) * 1e-9, -np.inf)
    return labels, since


def _collect(
    bag: str | Path, cfg: Config
) -> tuple[dict[str, _Stream], list[int], list[np.ndarray], dict[str, Any]]:
    """Replay the bag; innovations per measurement stream, and the probabilities of every measurement."""
    est, steps = process_bag(bag, cfg)
    streams = {m.name: _Stream(m.states) for m in cfg.measurements}
    prob_t: list[int] = []
    probs: list[np.ndarray] = []
    for p in steps:
        prob_t.append(p.stamp_ns)
        probs.append(np.array(p.probabilities, dtype=float))
        if p.status != 'updated' or p.step.whitened is None:
            continue
        s = streams[p.measurement]
        s.t_ns.append(p.stamp_ns)
        s.w.append(np.array(p.step.whitened, dtype=float))
    counts: dict[str, Any] = {
        name: {'received': c.received, 'processed': c.processed, 'rejected': dict(c.rejected)}
        for name, c in est.counts.items()
    }
    counts['corrupt_messages'] = est.corrupt
    return streams, prob_t, probs, counts


def _mask(
    t_ns: np.ndarray, t0_ns: int, sel: Selection, truth: tuple[np.ndarray, list[str]] | None
) -> np.ndarray:
    """Samples kept by the selection."""
    rel = (t_ns - t0_ns) * 1e-9
    keep = np.ones(t_ns.size, bool)
    if sel.start is not None:
        keep &= rel >= sel.start
    if sel.end is not None:
        keep &= rel < sel.end
    if sel.when and truth is not None:  # validate_bag refuses a selection by truth without one
        labels, since = truth_labels(t_ns, truth)
        keep &= np.isin(labels, list(sel.when)) & (since >= sel.settle)
    return keep


# ----------------------------------------------------------------------------- the tests


def _channel(
    model: str,
    measurement: str,
    state: str,
    t: np.ndarray,
    w: np.ndarray,
    lags: int | None,
    level: float,
) -> ChannelResult:
    """Whiteness tests of one whitened channel, or the reason it cannot be tested."""
    n = w.size
    if n < MIN_SAMPLES:
        return ChannelResult(
            model,
            measurement,
            state,
            t,
            w,
            level,
            None,
            f'{n} selected samples, at least {MIN_SAMPLES} needed',
        )
    if lags is not None and lags >= n:
        return ChannelResult(
            model, measurement, state, t, w, level, None, f'lags {lags} >= N = {n}'
        )
    try:
        report = whiteness_report(w, m=lags, level=level)
    except ValueError as exc:  # constant or all-zero residual
        return ChannelResult(model, measurement, state, t, w, level, None, str(exc))
    return ChannelResult(model, measurement, state, t, w, level, report)


def _nis(model: str, measurement: str, w: np.ndarray, level: float) -> NisResult:
    """ε_k = ‖w_k‖² ~ χ²(m); chi-square test of the mean at confidence 1 − level."""
    m = w.shape[1]
    if w.shape[0] == 0:
        return NisResult(model, measurement, m, None, 'no selected samples')
    return NisResult(model, measurement, m, nis_test(np.sum(w**2, axis=1), m, level=1.0 - level))


def _resolve_models(cfg: Config, models: Iterable[str] | None) -> tuple[str, ...]:
    if models is None:
        return cfg.model_names
    models = tuple(models)
    unknown = [m for m in models if m not in cfg.model_names]
    if unknown:
        raise ValidationError(
            f'unknown model(s) {", ".join(unknown)}; the parameters define '
            f'{", ".join(cfg.model_names)}'
        )
    return models


def validate_bag(
    bag: str | Path,
    cfg: Config,
    models: Iterable[str] | None = None,
    level: float = 0.05,
    lags: int | None = None,
    selection: Selection | None = None,
    bonferroni: bool = False,
) -> ValidationResult:
    """Replay ``bag`` with ``cfg`` and test each model's whitened innovations per channel.

    ``lags`` is the portmanteau m (default: :func:`~mm_estimator.core.whiteness.default_lags` of each
    channel's N).  A channel is white when its run-test, Box-Pierce and Ljung-Box p-values are all
    >= the level; with ``bonferroni`` that level is level / (3 C) for a model with C channels, so the
    model's family-wise false rejection rate is at most ``level`` (without it, a correct model with
    two channels is rejected about 20 % of the time at level 0.05).
    """
    if not 0.0 < level < 1.0:
        raise ValidationError(f'level must be in (0, 1), got {level}')
    if lags is not None and lags < 1:
        raise ValidationError(f'lags must be >= 1, got {lags}')
    chosen = _resolve_models(cfg, models)
    sel = selection or Selection()
    truth = read_truth(bag, sel.truth_topic)
    if sel.when and truth is None:
        raise ValidationError(
            f'selection by true model needs the topic {sel.truth_topic} ({TRUTH_TYPE}) '
            f'in bag {bag}; it is not there'
        )
    streams, prob_t, probs, counts = _collect(bag, cfg)
    t0 = prob_t[0] if prob_t else 0
    channels: list[ChannelResult] = []
    nis_results: list[NisResult] = []
    n_channels = sum(len(s.states) for s in streams.values())
    level_c = level / (3 * n_channels) if bonferroni and n_channels else level
    J = len(cfg.model_names)
    for model in chosen:
        j = cfg.model_names.index(model)
        for name, s in streams.items():
            t_ns = np.array(s.t_ns, dtype=np.int64)
            m = len(s.states)
            keep = _mask(t_ns, t0, sel, truth)
            w = np.array(s.w).reshape(-1, J, m)[keep, j]
            t = (t_ns[keep] - t0) * 1e-9
            for c, state in enumerate(s.states):
                channels.append(_channel(model, name, state, t, w[:, c], lags, level_c))
            nis_results.append(_nis(model, name, w, level))
    J = len(cfg.model_names)
    truth_rel = None if truth is None else ((truth[0] - t0) * 1e-9, truth[1])
    return ValidationResult(
        str(bag),
        cfg.mode,
        level,
        lags,
        bonferroni,
        sel,
        cfg.model_names,
        chosen,
        channels,
        nis_results,
        t0,
        (np.array(prob_t, dtype=np.int64) - t0) * 1e-9,
        np.array(probs).reshape(-1, J),
        truth_rel,
        counts,
    )


# ----------------------------------------------------------------------------- text table


def _p(v: float) -> str:
    return f'{v:.3g}' if v >= 1e-3 else f'{v:.1e}'


def format_table(result: ValidationResult) -> str:
    """Per model: N, sign changes (expected), run-test p, Q(m), Box-Pierce p, Ljung-Box p, lags outside
    the ACF limits, normality p and the verdict per channel; then the NIS test per stream."""
    lines = []
    head = (
        f'{"channel":<18} {"N":>6} {"signs":>6} {"exp.":>7} {"run p":>8} {"Q(m)":>9} {"m":>3} '
        f'{"BP p":>8} {"LB p":>8} {"outside":>7} {"norm p":>8}  verdict'
    )
    for model in result.models:
        v = result.verdict(model)
        word = {True: 'white', False: 'NOT WHITE (rejected)', None: 'not tested'}[v]
        lines += [
            f'model {model}: {word} at level {result.level:g}'
            + (
                f' (Bonferroni: each test at {result.channels[0].level:.3g})'
                if result.bonferroni and result.channels
                else ''
            ),
            head,
            '-' * len(head),
        ]
        for c in result.model_channels(model):
            r = c.report
            if r is None:
                lines.append(f'{c.name:<18} {c.residual.size:>6}  not tested: {c.reason}')
                continue
            lines.append(
                f'{c.name:<18} {r.n:>6} {r.run.sign_changes:>6} {r.run.expected:>7.1f} '
                f'{_p(r.run.p_value_exact):>8} {r.box_pierce.statistic:>9.2f} {r.m:>3} '
                f'{_p(r.box_pierce.p_value):>8} {_p(r.ljung_box.p_value):>8} {r.acf.outside.size:>7} '
                f'{_p(r.normality.p_value):>8}  {"white" if r.white else "not white"}'
            )
        for n in (x for x in result.nis if x.model == model):
            if n.test is None:
                lines.append(f'NIS {n.measurement}: {n.reason}')
                continue
            t = n.test
            lines.append(
                f'NIS {n.measurement}: N {t.n}, m {t.m}, mean {t.mean:.3f}, '
                f'{100 * t.level:.0f}% interval [{t.lower:.3f}, {t.upper:.3f}] '
                f'{"inside" if t.inside else "OUTSIDE"}, p {_p(t.p_value)}'
            )
        lines.append('')
    sel = result.selection
    if sel.when or sel.start is not None or sel.end is not None:
        lines.append(f'selection: {json.dumps(sel.to_dict())}')
    return '\n'.join(lines).rstrip() + '\n'
