"""The estimator: configured message streams in, bank steps out.  Shared by the node and offline replay.

It owns the filter bank, one :class:`~mm_estimator.io.messages.MeasurementReader` per measurement,
the latest orientation of each orientation source, and the counters of what was received,
processed and rejected (by reason).  It never raises on a message: a bad one is rejected,
counted and described in :attr:`Estimator.last_error`.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.sparse.csgraph import connected_components

from mm_estimator.config.params import Config, ConfigError, MeasurementConfig
from mm_estimator.core.augmented import make_bank
from mm_estimator.core.bank import StepResult
from mm_estimator.core.monitor import WhitenessMonitor
from mm_estimator.io.messages import (
    BadMessage,
    MeasurementReader,
    absurd_variances,
    orientation_reader,
)


@dataclass
class StreamCounts:
    received: int = 0
    processed: int = 0
    rejected: Counter = field(default_factory=Counter)
    last_stamp_ns: int | None = None


@dataclass
class Stream:
    cfg: MeasurementConfig
    reader: MeasurementReader
    idx: np.ndarray
    angle: np.ndarray | None
    counts: StreamCounts


@dataclass
class Processed:
    """One processed measurement: what the output contract publishes for it."""

    stamp_ns: int
    measurement: str
    status: str
    probabilities: np.ndarray
    mean: np.ndarray
    covariance: np.ndarray
    step: StepResult


class Estimator:
    """Routes messages by topic to the bank; counts and rejects bad input."""

    def __init__(self, cfg: Config, backward_jump_reset: float = math.inf):
        check_noise_magnitudes(cfg)
        self.cfg = cfg
        self.warnings = start_up_warnings(cfg)
        """What the configuration makes doubtful, one line each (replay prints them, the node logs them)."""
        self.bank = make_bank(
            cfg.models, cfg.priors, cfg.state, cfg.mode, cfg.min_probability, cfg.transition_matrix
        )
        self.backward_jump_reset_ns = backward_jump_reset * 1e9
        self.streams: dict[str, list[Stream]] = {}
        self.topic_types: dict[str, str] = {}
        for m in cfg.measurements:
            self._add_topic(m.topic, m.type, f'measurement.{m.name}.topic')
            reader = MeasurementReader(m)
            stream = Stream(
                m,
                reader,
                self.bank.measurement_indices(m.states),
                reader.angle if reader.angle.any() else None,
                StreamCounts(),
            )
            self.streams.setdefault(m.topic, []).append(stream)
        self.orientation_readers: dict[str, list[tuple[str, Any]]] = {}
        self.orientation_counts: dict[str, StreamCounts] = {}
        for s in cfg.orientation_sources:
            self._add_topic(s.topic, s.type, f'orientation_source.{s.name}.topic')
            self.orientation_readers.setdefault(s.topic, []).append(
                (s.name, orientation_reader(s.type, s.mounting_rpy))
            )
            self.orientation_counts[s.name] = StreamCounts()
        self.rotation: dict[str, np.ndarray] = {}
        self.last_error = ''
        self.resets = 0

    def _add_topic(self, topic: str, type_: str, param: str) -> None:
        if self.topic_types.setdefault(topic, type_) != type_:
            raise ConfigError(
                f'parameter {param}: topic {topic} is configured as {type_} and as '
                f'{self.topic_types[topic]}; one topic has one type'
            )

    @property
    def counts(self) -> dict[str, StreamCounts]:
        return {s.cfg.name: s.counts for streams in self.streams.values() for s in streams}

    def reset(self) -> None:
        """Bank back to its priors (counters kept)."""
        self.bank.reset()
        self.rotation.clear()
        self.resets += 1

    def handle(self, topic: str, msg: Any) -> list[Processed]:
        """Process one message of a configured topic; returns one entry per processed measurement."""
        for name, read in self.orientation_readers.get(topic, ()):
            counts = self.orientation_counts[name]
            counts.received += 1
            try:
                self.rotation[name] = read(msg)
                counts.processed += 1
            except BadMessage as exc:
                counts.rejected[exc.reason] += 1
                self.last_error = f'orientation source {name}: {exc}'
        out = []
        for stream in self.streams.get(topic, ()):
            result = self._measure(stream, msg)
            if result is not None:
                out.append(result)
        return out

    def _measure(self, stream: Stream, msg: Any) -> Processed | None:
        counts = stream.counts
        counts.received += 1
        cfg = stream.cfg
        try:
            stamp = msg.header.stamp
            t = stamp.sec * 1_000_000_000 + stamp.nanosec
            if t <= 0:
                raise BadMessage(
                    'zero_stamp',
                    f'{cfg.topic}: header.stamp is zero or negative; '
                    'the filters are driven by header stamps',
                )
            if cfg.frame_id and msg.header.frame_id != cfg.frame_id:
                raise BadMessage(
                    'wrong_frame',
                    f'{cfg.topic}: header.frame_id is {msg.header.frame_id!r}, '
                    f'measurement.{cfg.name}.frame_id expects {cfg.frame_id!r}',
                )
            last = self.bank.t_ns
            if last is not None and t < last:
                if last - t > self.backward_jump_reset_ns:
                    self.reset()
                    self.last_error = (
                        f'{cfg.topic}: time jumped back by {(last - t) * 1e-9:.3f} s; '
                        'bank reset to its priors'
                    )
                else:
                    raise BadMessage(
                        'out_of_order',
                        f'{cfg.topic}: stamp {t * 1e-9:.9f} is older than the last '
                        f'processed stamp {last * 1e-9:.9f}',
                    )
            z, R = stream.reader.read(
                msg, self.rotation.get(cfg.rotate_by) if cfg.rotate_by else None
            )
            step = self.bank.step(t, stream.idx, z, R, stream.angle, cfg.gate)
        except BadMessage as exc:
            counts.rejected[exc.reason] += 1
            self.last_error = str(exc)
            return None
        except (AttributeError, TypeError) as exc:
            counts.rejected['wrong_type'] += 1
            self.last_error = f'{cfg.topic}: message does not have the fields of {cfg.type}: {exc}'
            return None
        except (ValueError, np.linalg.LinAlgError) as exc:
            counts.rejected['numerical'] += 1
            self.last_error = f'{cfg.topic}: {exc}'
            return None
        if step.status == 'gated':
            counts.rejected['gated'] += 1
            self.last_error = f'{cfg.topic}: gated out (Mahalanobis distance {math.sqrt(step.nis.min()):.2f} > {cfg.gate})'
            return None
        counts.processed += 1
        counts.last_stamp_ns = t
        mean, cov = self.bank.fused()
        return Processed(t, cfg.name, step.status, self.bank.probabilities, mean, cov, step)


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
    """In static or floored mode, each model's fused states that no configured measurement ever reaches.

    State s of a model is reached when it is coupled, through the model's F(dt), Q(dt) or initial
    covariance, to some state that a measurement measures: otherwise its covariance with every measured
    state stays zero, its gain is zero, and its estimate is its initial state propagated by the model alone
    (a constant-position model beside velocity-only measurements keeps its initial position).  When that
    model is the most probable, the fused state collapses to it; imm mode mixes the estimates instead."""
    if cfg.mode == 'imm' or len(cfg.models) < 2:
        return []
    measured = {s for m in cfg.measurements for s in m.states}
    out = []
    for model in cfg.models:
        try:
            F, Q = model.discretise(dt)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError):
            continue
        coupled = (np.abs(F) + np.abs(F.T) + np.abs(Q) + np.abs(model.initial_covariance)) > 0
        _, label = connected_components(coupled, directed=False)
        reached = {label[i] for i, s in enumerate(model.states) if s in measured}
        lost = [
            s for i, s in enumerate(model.states) if s in cfg.state and label[i] not in reached
        ]
        if lost:
            out.append(
                f'model {model.name} cannot observe {", ".join(lost)} from any configured measurement '
                f'(measured: {", ".join(sorted(measured))}): its estimate stays at its initial_state, '
                f'and in mode {cfg.mode} the fused {", ".join(lost)} collapse to it whenever '
                f'{model.name} is the most probable; consider mode imm, or measure {", ".join(lost)}'
            )
    return out


def whiteness_monitor(cfg: Config) -> WhitenessMonitor:
    """The online whiteness monitor of a configuration: its models, measurement states and ``validation.*``."""
    v = cfg.validation
    return WhitenessMonitor(
        cfg.model_names, v.window, v.level, v.lags, {m.name: m.states for m in cfg.measurements}
    )
