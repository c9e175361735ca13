"""Routing: configured message streams in, bank steps out (the :class:`Estimator`).

It owns the filter bank, one :class:`~mm_estimator.io.messages.MeasurementReader` per measurement,
the latest orientations of each orientation source (:mod:`~mm_estimator.estimator.orientation`), the
history for late measurements (:mod:`~mm_estimator.estimator.history`), and the counters of what was
received, processed and rejected (by reason).  It never raises on a message: a bad one is rejected,
counted and described in :attr:`Estimator.last_error`.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np

from mm_estimator.config.params import Config, ConfigError, is_general
from mm_estimator.core.bank import FilterBank, StepResult
from mm_estimator.core.member_bank import make_bank
from mm_estimator.core.monitor import WhitenessMonitor
from mm_estimator.core.noise import AdaptiveNoise
from mm_estimator.estimator.checks import check_noise_magnitudes, start_up_warnings
from mm_estimator.estimator.history import History, bank_restore, bank_snapshot
from mm_estimator.estimator.merged import MergedPath, merged_path
from mm_estimator.estimator.orientation import OrientationBuffer
from mm_estimator.estimator.streams import (
    Bank,
    Measurement,
    Processed,
    StepBatch,
    Stream,
    StreamCounts,
    frame_of,
)
from mm_estimator.io.cdr import OK, REASONS, Decoded, decode
from mm_estimator.io.messages import (
    BadMessage,
    MeasurementReader,
    make_reader,
    orientation_reader,
    values_getter,
)
from mm_estimator.io.outputs import CdrOutputs
from mm_estimator.io.raw_step import RawPath
from mm_estimator.io.robot_localization import (
    TwoDReader,
    filter_gravity_rows,
    remove_filter_gravity,
    rl_reader,
)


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
        self.history = History(history_length, backward_jump_reset)
        """The measurements applied in the last history_length seconds (late ones roll back)."""
        self.streams: dict[str, list[Stream]] = {}
        self.topic_types: dict[str, str] = {}
        for m in cfg.measurements:
            self._add_topic(m.topic, m.type, f'measurement.{m.name}.topic')
            reader: Any = rl_reader(m) or make_reader(m)
            if cfg.two_d_mode:  # robot_localization's forceTwoD
                reader = TwoDReader(reader, m.states)
            stream = Stream(
                m,
                reader,
                self.bank.measurement_indices(getattr(reader, 'states', m.states)),
                reader.angle if reader.angle.any() else None,
                StreamCounts(),
                np.array(m.noise_scale) if m.noise_scale else None,
                AdaptiveNoise(len(cfg.models), len(m.states), m.adaptive_window, m.adaptive_bound)
                if m.adaptive
                else None,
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
        self._adaptive = [s for ss in self.streams.values() for s in ss if s.adaptive is not None]
        self.corrupt = (
            0  # raw messages that could not be decoded (also each stream's rejected 'corrupt')
        )
        self.last_error = ''
        self.resets = 0
        self.set_pose_counts: Counter[str] = Counter()
        """set_pose messages: 'applied', or the reason they were rejected."""
        self.set_pose_ns: int | None = None
        """The stamp of the last applied set_pose: measurements stamped before it are dropped."""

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
        for stream in self._adaptive:
            assert stream.adaptive is not None
            stream.adaptive.reset()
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
            self.reject_corrupt(topic, REASONS[status])
            return []
        return self.decode_values(
            topic,
            int(d.stamps[k]),
            lambda child: d.child_frame_id(k) if child else d.frame_id(k),
            d.values[k],
        )

    def reject_corrupt(self, topic: str, why: str) -> None:
        """A message of ``topic`` that cannot be decoded (its buffer is not CDR of the configured type):
        counted once in :attr:`corrupt` and, like every other bad message, received and rejected under
        the reason ``corrupt`` by each stream and orientation source of the topic."""
        self.corrupt += 1
        for stream in self.streams.get(topic, ()):
            stream.counts.received += 1
            stream.counts.rejected['corrupt'] += 1
        for name, _ in self.orientation_readers.get(topic, ()):
            counts = self.orientation_counts[name]
            counts.received += 1
            counts.rejected['corrupt'] += 1
        self.last_error = f'{topic}: corrupt message ({why}); not used'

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
                    stream.angle, cfg.gate, stream.scale,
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

    def merged_path(self) -> MergedPath | None:
        """The batched path of a bank of EKF members over several interleaved topics
        (:mod:`mm_estimator.estimator.merged`), or None when it does not apply."""
        return merged_path(self)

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
            or self.history.length_ns > 0
            or streams[0].adaptive is not None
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
        child_frame_id when called with True), and its doubles (the decoder's layout of its type,
        :attr:`~mm_estimator.io.message_types.MessageType.layout`)."""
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
        return Measurement(
            stream, t, z, R, gravity_axes=filter_gravity_rows(stream.reader, values)
        )

    # ------------------------------------------------------------------ set_pose

    def set_pose(
        self,
        t_ns: int,
        position: Sequence[float],
        orientation: Sequence[float],
        covariance: Sequence[float],
    ) -> str:
        """robot_localization's set_pose: every model's pose states (x, y, z, roll, pitch, yaw of the
        union state) from the pose (orientation a quaternion x, y, z, w) and their covariance from the
        row-major 6 x 6 ``covariance`` (geometry_msgs/PoseWithCovariance order), every other state 0 with
        variance 1e-6 (RL's); measurements stamped before t_ns are then dropped ('before_set_pose'),
        the history is cleared and the probabilities are back to their priors (a pose says nothing about
        which model is right).  Returns '' when applied, else why it was rejected (nothing changed);
        counted in :attr:`set_pose_counts` ('applied' or the reason)."""
        names = [s for s in POSE_NAMES if s in self.bank_state]
        reason = ''
        values = np.array([*position, *orientation], float)
        C = np.asarray(covariance, float).reshape(6, 6) if len(covariance) == 36 else None
        if C is None:
            reason = 'bad_covariance'
        elif not (np.isfinite(values).all() and np.isfinite(C).all()):
            reason = 'not_finite'
        q = values[3:7]
        qn = float(np.linalg.norm(q)) if not reason else 0.0
        if not reason and qn < 1e-9:
            reason = 'bad_orientation'
        if not reason:
            assert C is not None
            from scipy.spatial.transform import (  # noqa: PLC0415  0.3-1 s of start-up: only set_pose needs it
                Rotation,
            )

            rpy = Rotation.from_quat(q / qn).as_euler('ZYX')[::-1]  # roll, pitch, yaw
            full = np.concatenate((values[:3], rpy))
            rows = [POSE_NAMES.index(s) for s in names]
            z, Z = full[rows], C[np.ix_(rows, rows)]
            if rows and (
                not np.allclose(Z, Z.T, rtol=1e-9, atol=0.0) or not _positive_definite(Z)
            ):
                reason = 'bad_covariance'
        if reason:
            self.set_pose_counts[reason] += 1
            self.last_error = (
                f'set_pose rejected ({reason}): the pose must be finite, the orientation a nonzero '
                f'quaternion and the covariance of {", ".join(names)} symmetric positive definite'
            )
            return reason
        try:
            self.bank.set_pose(t_ns, names, z, 0.5 * (Z + Z.T))
        except ValueError as exc:
            self.set_pose_counts['unsupported'] += 1
            self.last_error = f'set_pose rejected: {exc}'
            return 'unsupported'
        self.history.clear()
        self.set_pose_ns = t_ns
        self.set_pose_counts['applied'] += 1
        return ''

    @property
    def bank_state(self) -> tuple[str, ...]:
        """The bank's union state names."""
        return tuple(getattr(self.bank, 'state_names', self.cfg.state))

    # ------------------------------------------------------------------ prediction to a time

    def predicted(self, t_ns: int) -> Processed | None:
        """The outputs predicted to t_ns from the latest estimate, the filters unchanged: every model
        predicted by its own motion (x̂ʲ = fʲ(x̂ʲ), Pʲ = Fʲ Pʲ Fʲᵀ + Qʲ over dt = t_ns − t_k), in mode imm
        the probabilities by the Markov chain, c̄ = μ M(dt) (static and floored: unchanged), then fused
        (x̂ = Σ c̄_j x̂ʲ, P = Σ c̄_j (Pʲ + dʲ dʲᵀ)).  None before the first processed measurement; at or
        before the latest estimate's stamp: the latest estimate itself (stamped t_ns).  Status
        'predicted'; ``measurement`` is ''."""
        bank = self.bank
        last = bank.t_ns
        if last is None:
            return None
        snap = bank_snapshot(bank)
        try:
            if t_ns > last:
                bank.predict_to(t_ns)
                if self.cfg.mode == 'imm':
                    M = bank.markov_matrix(t_ns - last)
                    p = np.asarray(bank.probabilities, float) @ M
                    bank.probabilities = p / p.sum()
            probabilities = np.array(bank.probabilities, float)
            mean, cov = bank.fused()
            mean, cov = np.array(mean), np.array(cov)
        finally:
            bank_restore(bank, snap)
        return Processed(t_ns, '', 'predicted', probabilities, mean, cov, StepResult('predicted'))

    # ------------------------------------------------------------------ the bank

    def apply(self, m: Measurement) -> list[Processed]:
        """One measurement through the bank; with a history (``history_length`` > 0), a measurement
        stamped before the last processed one but at most history_length before it rolls the bank back
        (:meth:`History.apply <mm_estimator.estimator.history.History.apply>`).  Older ones are
        out_of_order (or reset the bank, :meth:`_step`).  Measurements stamped before the last
        :meth:`set_pose` are dropped ('before_set_pose')."""
        if self.set_pose_ns is not None and m.t_ns < self.set_pose_ns:
            m.stream.counts.rejected['before_set_pose'] += 1
            self.last_error = (
                f'{m.stream.cfg.topic}: stamp {m.t_ns * 1e-9:.9f} is before the last set_pose '
                f'({self.set_pose_ns * 1e-9:.9f}); dropped'
            )
            return []
        if self.history.length_ns <= 0:
            p = self._step(m)
            return [] if p is None else [p]
        return self.history.apply(self.bank, m, self._step, self._snapshot, self._restore)

    def _snapshot(self) -> Any:
        """The bank's state and the adaptive noise windows (what a roll-back restores)."""
        return bank_snapshot(self.bank), [
            s.adaptive.snapshot() for s in self._adaptive if s.adaptive
        ]

    def _restore(self, snap: Any) -> None:
        bank_restore(self.bank, snap[0])
        for s, a in zip(self._adaptive, snap[1]):
            assert s.adaptive is not None
            s.adaptive.restore(a)

    def _without_gravity(self, z: np.ndarray, axes: np.ndarray) -> np.ndarray:
        """robot_localization's gravity removal with the filter's orientation (an Imu without one):
        z − g_b[axes], g_b from the fused roll and pitch before this step (a state the bank lacks: 0;
        :func:`~mm_estimator.io.robot_localization.remove_filter_gravity`)."""
        mean, _ = self.bank.fused()
        names = self.bank_state
        roll, pitch = (
            float(mean[names.index(s)]) if s in names else 0.0 for s in ('roll', 'pitch')
        )
        return remove_filter_gravity(z, axes, roll, pitch)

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
        R = m.R if stream.adaptive is None else stream.adaptive.noise(m.R)
        z = m.z if m.gravity_axes is None else self._without_gravity(m.z, m.gravity_axes)
        try:
            step = self.bank.step(t, stream.idx, z, R, stream.angle, cfg.gate, stream.scale)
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
        if stream.adaptive is not None and step.status == 'updated':
            used = R if stream.scale is None else stream.scale[:, None, None] * R
            y, S = step.innovation, step.innovation_covariance
            assert y is not None and S is not None
            stream.adaptive.record(y, S, used)
        counts.processed += 1
        counts.last_stamp_ns = t
        mean, cov = self.bank.fused()
        return Processed(t, cfg.name, step.status, self.bank.probabilities, mean, cov, step)


POSE_NAMES = ('x', 'y', 'z', 'roll', 'pitch', 'yaw')
"""The pose states set_pose sets, in geometry_msgs/PoseWithCovariance's covariance order."""


def _positive_definite(A: np.ndarray) -> bool:
    try:
        np.linalg.cholesky(A)
    except np.linalg.LinAlgError:
        return False
    return True


def whiteness_monitor(cfg: Config) -> WhitenessMonitor:
    """The online whiteness monitor of a configuration: its models, measurement states and ``validation.*``."""
    v = cfg.validation
    return WhitenessMonitor(
        cfg.model_names, v.window, v.level, v.lags, {m.name: m.states for m in cfg.measurements}
    )
