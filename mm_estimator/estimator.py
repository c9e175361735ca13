"""The estimator: configured message streams in, bank steps out.  Shared by the node and offline replay.

It owns the filter bank, one :class:`~mm_estimator.io.messages.MeasurementReader` per measurement,
the latest orientation of each orientation source, and the counters of what was received,
processed and rejected (by reason).  It never raises on a message: a bad one is rejected,
counted and described in :attr:`Estimator.last_error`.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from scipy.sparse.csgraph import connected_components
from scipy.spatial.transform import Rotation, Slerp

from mm_estimator.config.params import Config, ConfigError, MeasurementConfig, is_general
from mm_estimator.core.augmented import AugmentedBank, make_bank
from mm_estimator.core.bank import FilterBank, StepResult
from mm_estimator.core.monitor import WhitenessMonitor
from mm_estimator.core.nonlinear import NonlinearModel
from mm_estimator.io.cdr import OK, REASONS, Decoded, decode
from mm_estimator.io.messages import (
    NAVSAT,
    BadMessage,
    MeasurementReader,
    NavSatReader,
    absurd_variances,
    make_reader,
    orientation_reader,
    values_getter,
)
from mm_estimator.io.outputs import CdrOutputs
from mm_estimator.io.raw_step import RawPath
from mm_estimator.io.robot_localization import ImuReader, PoseModeReader, TwoDReader


class Bank(Protocol):
    """What the Estimator drives: :class:`~mm_estimator.core.bank.FilterBank` and
    :class:`~mm_estimator.core.augmented.AugmentedBank` both are one."""

    t_ns: int | None
    probabilities: np.ndarray
    floor: float

    def measurement_indices(self, states: Sequence[str]) -> Any:
        """The bank's own description of H for these measured states (what ``step`` takes as idx)."""

    def step(
        self,
        t_ns: int,
        idx: Any,
        z: np.ndarray,
        R: np.ndarray,
        angle: np.ndarray | None = None,
        gate: float = 0.0,
    ) -> StepResult: ...

    def reset(self) -> None: ...

    def fused(self) -> tuple[np.ndarray, np.ndarray]: ...

    def parameter_estimates(self) -> dict[str, dict[str, tuple[float, float]]]: ...


@dataclass
class StreamCounts:
    received: int = 0
    processed: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    last_stamp_ns: int | None = None


@dataclass
class Stream:
    cfg: MeasurementConfig
    reader: MeasurementReader | NavSatReader
    idx: Any  # the bank's measurement_indices of the stream's states
    angle: np.ndarray | None
    counts: StreamCounts


@dataclass(frozen=True)
class Measurement:
    """One measurement read from a message: z = H x + v, v ~ N(0, R), H = I[stream.idx], at t_ns."""

    stream: Stream
    t_ns: int
    z: np.ndarray
    R: np.ndarray
    G: np.ndarray | None = None
    """rotate_by: the rows of R_world_body the vector was rotated by (R = G R_body Gᵀ)."""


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
    reapplied: bool = False
    """A measurement applied again after a late one rolled the bank back (:meth:`Estimator.apply`)."""


@dataclass(frozen=True)
class Applied:
    """One measurement in the history: the bank's state before it (bank_snapshot) and the measurement."""

    t_ns: int
    before: Any
    measurement: Measurement


def bank_snapshot(bank: Bank) -> Any:
    """A copy of the bank's state (filters, probabilities, time) that :func:`bank_restore` puts back."""
    if isinstance(bank, AugmentedBank):
        return bank.snapshot()
    b: Any = bank
    return (b.x.copy(), b.P.copy(), b.pending.copy(), b.probabilities.copy(), b.t_ns, b.steps)


def bank_restore(bank: Bank, snap: Any) -> None:
    if isinstance(bank, AugmentedBank):
        bank.restore(snap)
        return
    b: Any = bank
    b.x, b.P, b.pending, b.probabilities, b.t_ns, b.steps = (
        snap[0].copy(),
        snap[1].copy(),
        snap[2].copy(),
        snap[3].copy(),
        snap[4],
        snap[5],
    )


class OrientationBuffer:
    """An orientation source's recent orientations (R_world_body) by stamp.

    :meth:`at` gives the orientation at a measurement's stamp: the one of that stamp, the slerp
    (scipy.spatial.transform.Slerp) between the two that bracket it, or the nearest when it is outside
    them; the nearest farther than ``max_age`` seconds (0: no limit) is ``stale_orientation``."""

    KEEP = 256
    """Orientations kept (2.5 s of a 100 Hz IMU: late measurements find theirs)."""

    def __init__(self, max_age: float = 0.0):
        self.max_age_ns = max_age * 1e9 if max_age > 0 else math.inf
        self.clear()

    def clear(self) -> None:
        self.stamps: list[int] = []
        self.rotations: list[np.ndarray] = []

    def add(self, t: int, R: np.ndarray) -> None:
        if not self.stamps or t >= self.stamps[-1]:
            i = len(self.stamps)
        else:  # a late orientation message: in its place
            i = bisect.bisect_right(self.stamps, t)
        self.stamps.insert(i, t)
        self.rotations.insert(i, R)
        if len(self.stamps) > self.KEEP:
            del self.stamps[0], self.rotations[0]

    def at(self, t: int, cfg: MeasurementConfig) -> np.ndarray | None:
        """R_world_body at stamp t; None before any orientation; BadMessage 'stale_orientation'."""
        ts = self.stamps
        if not ts:
            return None
        i = bisect.bisect_right(ts, t)
        if i > 0 and ts[i - 1] == t:
            return self.rotations[i - 1]
        if 0 < i < len(ts):
            age = min(t - ts[i - 1], ts[i] - t)
        else:
            age = abs(t - ts[-1 if i else 0])
        if age > self.max_age_ns:
            raise BadMessage(
                'stale_orientation',
                f'{cfg.topic}: the nearest orientation of {cfg.rotate_by} is {age * 1e-9:.3f} s '
                f'from the stamp (max_age {self.max_age_ns * 1e-9:g} s)',
            )
        if i == len(ts):
            return self.rotations[-1]
        if i == 0:
            return self.rotations[0]
        t0, t1 = ts[i - 1], ts[i]
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix([self.rotations[i - 1], self.rotations[i]]))
        out: np.ndarray = slerp([(t - t0) / (t1 - t0)]).as_matrix()[0]
        return out


@dataclass
class StepBatch:
    """Consecutive processed measurements of one stream, stepped by one compiled call
    (:meth:`~mm_estimator.core.bank.FilterBank.run`): their stamps (K,) and the kernel's output blocks
    (K, :func:`~mm_estimator.core.kernel.out_size`), each what a :class:`Processed` of status
    'updated' holds."""

    measurement: str
    stamps_ns: np.ndarray
    blocks: np.ndarray
    J: int
    nf: int
    m: int

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @property
    def probabilities(self) -> np.ndarray:
        return self.blocks[:, : self.J]

    @property
    def means(self) -> np.ndarray:
        return self.blocks[:, self.J : self.J + self.nf]

    @property
    def covariances(self) -> np.ndarray:
        J, nf = self.J, self.nf
        return self.blocks[:, J + nf : J + nf + nf * nf].reshape(-1, nf, nf)

    @property
    def nis(self) -> np.ndarray:
        """(K, J) ỹᵀ (P^y)⁻¹ ỹ per step and model."""
        o = self.J + self.nf + self.nf * self.nf + self.J * (self.m + self.m * self.m)
        return self.blocks[:, o : o + self.J]


class Estimator:
    """Routes messages by topic to the bank; counts and rejects bad input."""

    def __init__(
        self,
        cfg: Config,
        bank: Bank | None = None,
        backward_jump_reset: float = math.inf,
        history_length: float = 0.0,
    ):
        """Drive ``bank`` (default: the bank of ``cfg``'s models, :func:`make_bank`); keep
        ``history_length`` seconds of history for late measurements (:meth:`apply`; 0 = none)."""
        check_noise_magnitudes(cfg)
        self.cfg = cfg
        self.warnings = start_up_warnings(cfg)
        """What the configuration makes doubtful, one line each (replay prints them, the node logs them)."""
        self.bank: Bank = bank or make_bank(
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
        self.history_ns = history_length * 1e9
        self.history: list[Applied] = []
        """The measurements applied in the last history_length seconds, in stamp order."""
        self.rollbacks = 0
        self.reapplied = 0
        self.streams: dict[str, list[Stream]] = {}
        self.topic_types: dict[str, str] = {}
        for m in cfg.measurements:
            self._add_topic(m.topic, m.type, f'measurement.{m.name}.topic')
            reader: Any = (
                ImuReader(m)
                if m.remove_gravity or any(m.mounting_rpy)
                else PoseModeReader(m)
                if m.differential or m.relative
                else make_reader(m)
            )
            if cfg.two_d_mode:  # robot_localization's forceTwoD
                reader = TwoDReader(reader, m.states)
            stream = Stream(
                m,
                reader,
                self.bank.measurement_indices(getattr(reader, 'states', m.states)),
                reader.angle if reader.angle.any() else None,
                StreamCounts(),
            )
            self.streams.setdefault(m.topic, []).append(stream)
        self.orientation_readers: dict[str, list[tuple[str, Any]]] = {}
        self.orientation_counts: dict[str, StreamCounts] = {}
        self.orientations: dict[str, OrientationBuffer] = {}
        """Per orientation source: its recent orientations by stamp (slerped to a measurement's stamp)."""
        for s in cfg.orientation_sources:
            self._add_topic(s.topic, s.type, f'orientation_source.{s.name}.topic')
            self.orientation_readers.setdefault(s.topic, []).append(
                (s.name, orientation_reader(s.type, s.mounting_rpy))
            )
            self.orientation_counts[s.name] = StreamCounts()
            self.orientations[s.name] = OrientationBuffer(s.max_age)
        self._values = {topic: values_getter(t) for topic, t in self.topic_types.items()}
        self.corrupt = 0  # raw messages that could not be decoded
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
        self.history.clear()
        for buffer in self.orientations.values():
            buffer.clear()
        self.resets += 1

    # ------------------------------------------------------------------ messages in

    def handle(self, topic: str, msg: Any) -> list[Processed]:
        """Process one message object (rclpy or rosbags) of a configured topic; one entry per processed
        measurement."""
        got = self._message_values(topic, msg)
        return [] if got is None else self.handle_values(topic, *got)

    def handle_raw(self, topic: str, raw: bytes) -> list[Processed]:
        """Process one serialised (CDR) message of a configured topic."""
        if topic not in self.topic_types:
            return []
        d = decode(self.topic_types[topic], (raw,))
        return self.handle_decoded(topic, d, 0)

    def handle_decoded(self, topic: str, d: Decoded, k: int) -> list[Processed]:
        """Process message k of a decoded batch (:func:`mm_estimator.io.cdr.decode`)."""
        return [p for m in self.decode_decoded(topic, d, k) for p in self.apply(m)]

    def decode_decoded(self, topic: str, d: Decoded, k: int) -> list[Measurement]:
        """:meth:`decode` of message k of a decoded batch; a message that could not be decoded is
        counted as corrupt (and rejected as 'corrupt' by each of its streams)."""
        status = int(d.status[k])
        if status != OK:
            self.corrupt += 1
            for stream in self.streams.get(topic, ()):
                stream.counts.received += 1
                stream.counts.rejected['corrupt'] += 1
            self.last_error = f'{topic}: corrupt message ({REASONS[status]}); not used'
            return []
        return self.decode_values(
            topic,
            int(d.stamps[k]),
            lambda child: d.child_frame_id(k) if child else d.frame_id(k),
            d.values[k],
        )

    def handle_run(
        self, topic: str, d: Decoded, k0: int, k1: int
    ) -> Iterator[Processed | StepBatch]:
        """Messages k0 .. k1 − 1 of a decoded batch of one topic, in order: what :meth:`handle_decoded`
        gives for each, except that a run of messages that pass every check (read at once,
        :meth:`MeasurementReader.read_many`) is stepped by one compiled call and given as one
        :class:`StepBatch` (when the bank, the topic and its stream allow it; else message by message)."""
        bank = self.bank
        stream = self._compiled_stream(topic)
        if stream is None or not isinstance(bank, FilterBank):
            for k in range(k0, k1):
                yield from self.handle_decoded(topic, d, k)
            return
        reader = stream.reader
        assert isinstance(reader, MeasurementReader)
        cfg, counts = stream.cfg, stream.counts
        stamps = d.stamps[k0:k1]
        Z, R, ok = reader.read_many(d.values[k0:k1])
        ok &= (d.status[k0:k1] == OK) & (stamps > 0)
        if cfg.frame_id:
            _, child = frame_of(cfg)
            want = np.frombuffer(cfg.frame_id.encode(), np.uint8)
            start, length = d.frame[k0:k1, 2 * child], d.frame[k0:k1, 2 * child + 1]
            ok &= length == len(want)
            if len(want):
                at = np.minimum(start[:, None] + np.arange(len(want)), len(d.buffer) - 1)
                ok &= (d.buffer[at] == want).all(axis=1)
        bad = np.flatnonzero(~ok).tolist() + [k1 - k0]
        k, J, nf, m = 0, bank.J, bank.nf, Z.shape[1]
        for b in bad:
            while k < b:
                if not bank.can_run(stream.idx):
                    yield from self.handle_decoded(topic, d, k0 + k)
                    k += 1
                    continue
                count, status, outs = bank.run(
                    stamps[k:b], stream.idx, Z[k:b], R if len(R) == 1 else R[k:b],
                    stream.angle, cfg.gate,
                )  # fmt: skip
                if count:
                    counts.received += count
                    counts.processed += count
                    counts.last_stamp_ns = int(stamps[k + count - 1])
                    yield StepBatch(cfg.name, stamps[k : k + count], outs[:count], J, nf, m)
                    k += count
                if k < b:  # the step that stopped the run: its rejection or reset as usual
                    yield from self.handle_decoded(topic, d, k0 + k)
                    k += 1
            if b < k1 - k0:
                yield from self.handle_decoded(topic, d, k0 + b)
                k = b + 1

    def _compiled_stream(self, topic: str) -> Stream | None:
        """The topic's one stream when compiled code may step its messages: a linear bank, a
        :attr:`~MeasurementReader.batchable` reader, no orientation source on the topic, measurement
        rows H = I[idx], no history (each measurement then goes into it, :meth:`apply`)."""
        streams = self.streams.get(topic, [])
        if (
            len(streams) != 1
            or not isinstance(self.bank, FilterBank)
            or not isinstance(streams[0].reader, MeasurementReader)
            or not streams[0].reader.batchable
            or topic in self.orientation_readers
            or isinstance(streams[0].idx, slice)
            or self.history_ns > 0
        ):
            return None
        return streams[0]

    def raw_path(
        self, topic: str, outputs: CdrOutputs, sink: Callable[[str, np.ndarray, np.ndarray], None]
    ) -> RawPath | None:
        """The compiled per-message path of a topic (:mod:`mm_estimator.io.raw_step`: decode, checks,
        step, fusion and the four outputs' CDR bytes in one call), or None where the topic needs the
        general path (:meth:`handle_raw`): a bank with Python members, several streams or an orientation
        source on the topic, a reader that is not :attr:`~MeasurementReader.batchable`, a general
        measurement, a history (late measurements), an Odometry output with orientation states."""
        bank = self.bank
        stream = self._compiled_stream(topic)
        if (
            stream is None
            or not isinstance(bank, FilterBank)
            or not isinstance(stream.reader, MeasurementReader)
            or not outputs.gathered
            or not bank.plain
        ):
            return None
        reader = stream.reader
        cfg = stream.cfg
        cols, R, from_message, block = reader.raw_layout()
        templates, gather, consts = outputs.templates()
        angle = np.zeros(len(cols), np.bool_) if stream.angle is None else stream.angle
        return RawPath(
            cfg.type, bank, stream, cols, R, from_message, block, cfg.frame_id,
            frame_of(cfg)[1], stream.idx, angle, templates, gather, consts, sink,
        )  # fmt: skip

    def handle_values(
        self, topic: str, t: int, frame_id: Callable[[bool], str], values: np.ndarray
    ) -> list[Processed]:
        """Process one message given as its stamp (ns), a callable returning its frame_id (its
        child_frame_id when called with True), and its doubles (the io.cdr layout of its type)."""
        return [p for m in self.decode_values(topic, t, frame_id, values) for p in self.apply(m)]

    def decode(self, topic: str, msg: Any) -> list[Measurement]:
        """The measurements of one message object of a configured topic, without stepping the bank (an
        orientation source's message updates its rotation and gives none); a bad one is counted and left
        out."""
        got = self._message_values(topic, msg)
        return [] if got is None else self.decode_values(topic, *got)

    def decode_values(
        self, topic: str, t: int, frame_id: Callable[[bool], str], values: np.ndarray
    ) -> list[Measurement]:
        """:meth:`decode` of a message given as its stamp, frame_id callable and doubles."""
        for name, read in self.orientation_readers.get(topic, ()):
            counts = self.orientation_counts[name]
            counts.received += 1
            try:
                self.orientations[name].add(t, read(values))
                counts.processed += 1
            except BadMessage as exc:
                counts.rejected[exc.reason] += 1
                self.last_error = f'orientation source {name}: {exc}'
        out = []
        for stream in self.streams.get(topic, ()):
            m = self._read(stream, t, frame_id, values)
            if m is not None:
                out.append(m)
        return out

    def _message_values(
        self, topic: str, msg: Any
    ) -> tuple[int, Callable[[bool], str], np.ndarray] | None:
        """(stamp ns, frame_id callable, doubles) of a message object; None (counted) when it lacks the
        fields of its configured type."""
        get = self._values.get(topic)
        if get is None:
            return None
        try:
            values = get(msg)
            stamp = msg.header.stamp
            t = stamp.sec * 1_000_000_000 + stamp.nanosec
            frame_id = msg.header.frame_id
            child_frame_id = getattr(msg, 'child_frame_id', '')
        except (AttributeError, TypeError) as exc:
            for stream in self.streams.get(topic, ()):
                stream.counts.received += 1
                stream.counts.rejected['wrong_type'] += 1
                cfg = stream.cfg
                self.last_error = (
                    f'{cfg.topic}: message does not have the fields of {cfg.type}: {exc}'
                )
            return None
        return t, lambda child: child_frame_id if child else frame_id, values

    def _read(
        self, stream: Stream, t: int, frame_id: Callable[[bool], str], values: np.ndarray
    ) -> Measurement | None:
        """One stream's measurement of a message: stamp and frame checked, z and R read (BadMessage
        counted under its reason)."""
        counts = stream.counts
        counts.received += 1
        cfg = stream.cfg
        try:
            if t <= 0:
                raise BadMessage(
                    'zero_stamp',
                    f'{cfg.topic}: header.stamp is zero or negative; '
                    'the filters are driven by header stamps',
                )
            if cfg.frame_id:
                where, child = frame_of(cfg)
                frame = frame_id(child)
                if frame != cfg.frame_id:
                    raise BadMessage(
                        'wrong_frame',
                        f'{cfg.topic}: {where} is {frame!r}, '
                        f'measurement.{cfg.name}.frame_id expects {cfg.frame_id!r}',
                    )
            rotation = self.orientations[cfg.rotate_by].at(t, cfg) if cfg.rotate_by else None
            if hasattr(stream.reader, 'set_stamp'):  # robot_localization's differential mode
                stream.reader.set_stamp(t)
            z, R = stream.reader.read(values, rotation)
        except BadMessage as exc:
            counts.rejected[exc.reason] += 1
            self.last_error = str(exc)
            return None
        if rotation is not None and isinstance(stream.reader, MeasurementReader):
            return Measurement(stream, t, z, R, stream.reader.noise_rows(rotation))
        return Measurement(stream, t, z, R)

    # ------------------------------------------------------------------ the bank

    def apply(self, m: Measurement) -> list[Processed]:
        """One measurement through the bank; with a history (``history_length`` > 0), a measurement
        stamped before the last processed one but at most history_length before it rolls the bank back:
        the state before the first later measurement is restored, this one applied, the later ones
        applied again (their Processed marked ``reapplied``), as robot_localization's smooth_lagged_data.
        The result is the bank's state as if the measurements had come in stamp order (ties: arrival).
        Older ones are out_of_order (or reset the bank, :meth:`_step`)."""
        if self.history_ns <= 0:
            p = self._step(m)
            return [] if p is None else [p]
        last, t = self.bank.t_ns, m.t_ns
        if last is not None and t < last:
            if last - t > self.history_ns or last - t > self.backward_jump_reset_ns:
                p = self._step(m)  # out_of_order or a reset
                if p is not None:
                    self._record(m, None)
                return [] if p is None else [p]
            return self._roll_back(m)
        before = bank_snapshot(self.bank)
        p = self._step(m)
        self._record(m, before)
        return [] if p is None else [p]

    def _record(self, m: Measurement, before: Any) -> None:
        """Append a stepped measurement to the history (None: the bank was reset, no history before)
        and drop what is older than history_length."""
        if before is None:
            self.history.clear()
            return
        self.history.append(Applied(m.t_ns, before, m))
        horizon = m.t_ns - self.history_ns
        k = 0
        while k < len(self.history) and self.history[k].t_ns < horizon:
            k += 1
        if k:
            del self.history[:k]

    def _roll_back(self, m: Measurement) -> list[Processed]:
        """Restore the state before the first measurement stamped after m, apply m, re-apply the rest."""
        i = bisect.bisect_right([a.t_ns for a in self.history], m.t_ns)
        later = self.history[i:]
        if not later:  # nothing after it in the history (cannot happen while last > t): as before
            p = self._step(m)
            return [] if p is None else [p]
        bank_restore(self.bank, later[0].before)
        del self.history[i:]
        self.rollbacks += 1
        self.reapplied += len(later)
        out = []
        for again, mm in [(False, m)] + [(True, a.measurement) for a in later]:
            before = bank_snapshot(self.bank)
            p = self._step(mm, count=not again)
            self.history.append(Applied(mm.t_ns, before, mm))
            if p is not None:
                out.append(dataclasses.replace(p, reapplied=True) if again else p)
        return out

    def _step(self, m: Measurement, count: bool = True) -> Processed | None:
        """One measurement through the bank (time order checked first); ``count``: False when it is
        applied again after a roll-back (its counters already have it)."""
        stream, t = m.stream, m.t_ns
        counts, cfg = stream.counts, stream.cfg
        if not count:
            counts = StreamCounts()
        last = self.bank.t_ns
        if last is not None and t < last:
            if last - t > self.backward_jump_reset_ns:
                self.reset()
                self.last_error = (
                    f'{cfg.topic}: time jumped back by {(last - t) * 1e-9:.3f} s; '
                    'bank reset to its priors'
                )
            else:
                counts.rejected['out_of_order'] += 1
                self.last_error = (
                    f'{cfg.topic}: stamp {t * 1e-9:.9f} is older than the last '
                    f'processed stamp {last * 1e-9:.9f}'
                )
                return None
        try:
            step = self.bank.step(t, stream.idx, m.z, m.R, stream.angle, cfg.gate)
        except (ValueError, np.linalg.LinAlgError) as exc:
            counts.rejected['numerical'] += 1
            self.last_error = f'{cfg.topic}: {exc}'
            return None
        if step.status == 'gated':
            counts.rejected['gated'] += 1
            distance = math.sqrt(step.nis.min()) if step.nis is not None else math.nan
            self.last_error = (
                f'{cfg.topic}: gated out (Mahalanobis distance {distance:.2f} > {cfg.gate})'
            )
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
    out = lever_arm_warnings(cfg)
    if cfg.mode == 'imm' or len(cfg.models) < 2:
        return out
    measured = {s for m in cfg.measurements for s in m.states}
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


def lever_arm_warnings(cfg: Config) -> list[str]:
    """A NavSatFix measurement with a horizontal lever arm and models without a heading state: those take
    the antenna at the body origin."""
    out = []
    for m in cfg.measurements:
        if m.type == NAVSAT and tuple(m.lever_arm[:2]) != (0.0, 0.0):
            lacking = [
                model.name
                for model in cfg.models
                if not (isinstance(model, NonlinearModel) and 'yaw' in model.states)
            ]
            if lacking:
                out.append(
                    f'measurement {m.name}: lever_arm {list(m.lever_arm)} needs a heading; models '
                    f'{", ".join(lacking)} have no yaw state and take the antenna at the body origin'
                )
    return out


def frame_of(cfg: MeasurementConfig) -> tuple[str, bool]:
    """(field, whether it is the child frame) that measurement.<name>.frame_id is checked against: an
    Odometry's twist is in its ``child_frame_id`` (REP 105), everything else in ``header.frame_id``."""
    if cfg.type == 'nav_msgs/msg/Odometry' and all(f.startswith('twist.') for f in cfg.fields):
        return 'child_frame_id', True
    return 'header.frame_id', False


def whiteness_monitor(cfg: Config) -> WhitenessMonitor:
    """The online whiteness monitor of a configuration: its models, measurement states and ``validation.*``."""
    v = cfg.validation
    return WhitenessMonitor(
        cfg.model_names, v.window, v.level, v.lags, {m.name: m.states for m in cfg.measurements}
    )
