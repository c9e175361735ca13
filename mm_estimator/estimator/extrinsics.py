"""Sensor extrinsics from /tf_static: the mounting rotation of a sensor whose parameters do not give it.

robot_localization's users describe where a sensor sits with the static transforms base_link -> sensor
frame.  Here a stream takes its mounting from them when

* it is a ``sensor_msgs/msg/Imu`` measurement of one vector (``orientation``, ``angular_velocity`` or
  ``linear_acceleration``; not ``relative``) whose ``measurement.<m>.frame_id`` names a sensor frame
  (not ``''``, not ``output.child_frame_id``, not a world frame) and whose ``mounting_rpy`` is not set
  in the parameters, or
* it is an orientation source whose ``orientation_source.<s>.frame_id`` names a sensor frame and whose
  ``mounting_rpy`` is not set.

The mounting is the rotation R_bs of T(base, sensor) = tf2's lookup base -> sensor (chains of static
transforms composed), used exactly as ``mounting_rpy`` would be (:class:`~mm_estimator.io.
robot_localization.ImuReader`, :func:`~mm_estimator.io.messages.orientation_reader`); the translation
is not used (no measurement kind here has a lever arm in its model but NavSatFix, whose ``lever_arm``
enters the models' measurement rows when the configuration is parsed: it stays a parameter).  A
parameter set explicitly wins, even [0, 0, 0].  Until the frame's transform has come, the stream's
messages are rejected as ``no_transform``; :meth:`Extrinsics.expire` (the node: ``output.
transform_max_age`` after start-up; replay: at once, the bag's /tf_static read first) gives one warning
per frame still missing (a transform coming later is still taken, logged).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from mm_estimator.estimator.routing import Estimator
from mm_estimator.io.messages import BadMessage, orientation_reader
from mm_estimator.io.robot_localization import ImuReader, TwoDReader
from mm_estimator.io.transforms import StaticTransforms, Transform, transform_rpy

IMU = 'sensor_msgs/msg/Imu'
NO_TRANSFORM = 'no_transform'


@dataclass
class _Target:
    """One stream (``measurement``) or orientation source (``orientation_source``) awaiting a frame."""

    kind: str
    name: str
    frame: str
    rpy: tuple[float, float, float] | None = None


class _Awaiting:
    """A measurement reader stand-in until the mounting comes: every message is ``no_transform``."""

    batchable = False

    def __init__(self, inner: Any, text: str):
        self.inner, self.text = inner, text

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def read(self, v: np.ndarray, rotation: np.ndarray | None = None) -> Any:
        raise BadMessage(NO_TRANSFORM, self.text)


def _awaiting_orientation(text: str) -> Any:
    def read(values: np.ndarray) -> Any:
        raise BadMessage(NO_TRANSFORM, text)

    return read


class Extrinsics:
    """The streams of an :class:`Estimator` that take their mounting from /tf_static (module docstring).

    Built once per estimator, before its first message: the awaiting streams' readers reject until
    :meth:`update` brings their frame's transform (base -> frame), which then gives them the mounting.
    ``base`` is ``output.child_frame_id``."""

    def __init__(self, est: Estimator, base: str):
        self.est, self.base = est, base
        cfg = est.cfg
        out = cfg.output
        worlds = {out.frame_id, out.odom_frame, out.tf_world}
        self.static = StaticTransforms()
        self.targets: list[_Target] = []
        self.notes: list[str] = []
        """Start-up lines: what is awaited, and the sensor frames not looked up (and why)."""
        self.warned: set[str] = set()

        def sensor(frame: str) -> bool:
            return bool(frame) and frame != base and frame not in worlds

        for m in cfg.measurements:
            if not sensor(m.frame_id):
                continue
            vectors = {f.rsplit('.', 1)[0] for f in m.fields}
            if m.type == IMU and f'measurement.{m.name}.mounting_rpy' not in cfg.raw:
                if len(vectors) != 1 or m.relative:
                    self.notes.append(
                        f'measurement {m.name}: frame {m.frame_id}: no mounting from /tf_static '
                        '(it needs the fields of one vector, not relative); set mounting_rpy or '
                        'split the measurement'
                    )
                    continue
                self.targets.append(_Target('measurement', m.name, m.frame_id))
            elif m.type == 'sensor_msgs/msg/NavSatFix' and (
                f'measurement.{m.name}.lever_arm' not in cfg.raw
            ):
                self.notes.append(
                    f'measurement {m.name}: frame {m.frame_id}: its lever arm is not taken from '
                    f'/tf_static (set measurement.{m.name}.lever_arm)'
                )
            elif m.type not in (IMU, 'sensor_msgs/msg/NavSatFix'):
                self.notes.append(
                    f'measurement {m.name}: frame {m.frame_id}: no mounting from /tf_static for '
                    f'{m.type} (Imu measurements and orientation sources only); its values are used '
                    'as they come'
                )
        for s in cfg.orientation_sources:
            if sensor(s.frame_id) and f'orientation_source.{s.name}.mounting_rpy' not in cfg.raw:
                self.targets.append(_Target('orientation_source', s.name, s.frame_id))
        for t in self.targets:
            self._await(t)

    @property
    def frames(self) -> list[str]:
        """The sensor frames awaited or taken (sorted)."""
        return sorted({t.frame for t in self.targets})

    @property
    def pending(self) -> list[str]:
        """The sensor frames whose transform has not come."""
        return sorted({t.frame for t in self.targets if t.rpy is None})

    def describe(self) -> list[str]:
        """Start-up log lines (none when nothing takes its mounting from /tf_static)."""
        lines = list(self.notes)
        if self.targets:
            lines.append(
                'extrinsics: the mountings of '
                + ', '.join(f'{t.kind} {t.name} ({t.frame})' for t in self.targets)
                + f' from /tf_static ({self.base} -> frame); their messages are rejected as '
                f'{NO_TRANSFORM} until it comes'
            )
        return lines

    def _text(self, t: _Target) -> str:
        return (
            f'{t.kind} {t.name}: no transform {self.base} -> {t.frame} on /tf_static yet (the '
            f'mounting of frame {t.frame}; or set {t.kind}.{t.name}.mounting_rpy)'
        )

    def _await(self, t: _Target) -> None:
        est = self.est
        if t.kind == 'measurement':
            for stream in (s for ss in est.streams.values() for s in ss):
                if stream.cfg.name == t.name:
                    stream.reader = _Awaiting(stream.reader, self._text(t))  # type: ignore[assignment]
            return
        self._set_orientation_reader(t.name, _awaiting_orientation(self._text(t)))

    def _set_orientation_reader(self, name: str, read: Any) -> None:
        readers = self.est.orientation_readers
        for topic, entries in readers.items():
            readers[topic] = [(n, read if n == name else r) for n, r in entries]

    def update(self, transforms: Sequence[tuple[str, str, Transform]]) -> list[str]:
        """Static transforms in (a /tf_static message, or a bag's): the awaiting streams whose frame is
        now reachable from the base take their mounting; one log line each."""
        if not transforms or not self.pending:
            self.static.update(transforms)
            return []
        self.static.update(transforms)
        lines = []
        for t in self.targets:
            if t.rpy is not None:
                continue
            T = self.static.lookup(self.base, t.frame)
            if T is None:
                continue
            t.rpy = transform_rpy(T)
            self._mount(t)
            late = ' (after the warning)' if t.frame in self.warned else ''
            lines.append(
                f'extrinsics: {t.kind} {t.name}: mounting_rpy '
                f'[{t.rpy[0]:.6g}, {t.rpy[1]:.6g}, {t.rpy[2]:.6g}] from /tf_static '
                f'{self.base} -> {t.frame}{late}'
            )
        return lines

    def _mount(self, t: _Target) -> None:
        est = self.est
        assert t.rpy is not None
        if t.kind == 'orientation_source':
            s = next(s for s in est.cfg.orientation_sources if s.name == t.name)
            self._set_orientation_reader(t.name, orientation_reader(s.type, t.rpy))
            return
        for stream in (s for ss in est.streams.values() for s in ss):
            if stream.cfg.name == t.name:
                reader: Any = ImuReader(dataclasses.replace(stream.cfg, mounting_rpy=t.rpy))
                if est.cfg.two_d_mode:
                    reader = TwoDReader(reader, stream.cfg.states)
                stream.reader = reader

    def expire(self) -> list[str]:
        """One warning per sensor frame still missing (once each): its streams stay ``no_transform``."""
        lines = []
        for frame in self.pending:
            if frame in self.warned:
                continue
            self.warned.add(frame)
            who = ', '.join(f'{t.kind} {t.name}' for t in self.targets if t.frame == frame)
            lines.append(
                f'extrinsics: no transform {self.base} -> {frame} on /tf_static: {who} rejected '
                f'as {NO_TRANSFORM} (publish the static transform, or set mounting_rpy)'
            )
        return lines
