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

from mm_estimator.config.params import Config, ConfigError, MeasurementConfig, is_general
from mm_estimator.core.augmented import make_bank
from mm_estimator.core.bank import StepResult
from mm_estimator.core.monitor import WhitenessMonitor
from mm_estimator.io.messages import BadMessage, MeasurementReader, orientation_reader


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
        self.cfg = cfg
        self.bank = make_bank(
            cfg.models,
            cfg.priors,
            cfg.state,
            cfg.mode,
            cfg.min_probability,
            cfg.transition_matrix,
            cfg.transition_rates,
            general=is_general(cfg),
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
            if cfg.frame_id:
                where, frame = frame_of(cfg, msg)
                if frame != cfg.frame_id:
                    raise BadMessage(
                        'wrong_frame',
                        f'{cfg.topic}: {where} is {frame!r}, '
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


def frame_of(cfg: MeasurementConfig, msg: Any) -> tuple[str, str]:
    """(field, frame) that measurement.<name>.frame_id is checked against: an Odometry's twist is in its
    ``child_frame_id`` (REP 105), everything else in ``header.frame_id``."""
    if cfg.type == 'nav_msgs/msg/Odometry' and all(f.startswith('twist.') for f in cfg.fields):
        return 'child_frame_id', msg.child_frame_id
    return 'header.frame_id', msg.header.frame_id


def whiteness_monitor(cfg: Config) -> WhitenessMonitor:
    """The online whiteness monitor of a configuration: its models, measurement states and ``validation.*``."""
    v = cfg.validation
    return WhitenessMonitor(
        cfg.model_names, v.window, v.level, v.lags, {m.name: m.states for m in cfg.measurements}
    )
