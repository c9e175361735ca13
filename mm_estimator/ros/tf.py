"""TF for the node: the fused pose broadcast on /tf, and map -> odom from odom -> base_link on /tf.

No tf2_ros here (it is not installable without a ROS install): the publisher and subscription use
tf2_ros's QoS, the transforms are encoded as CDR bytes (:class:`~mm_estimator.io.transforms.TfEncoder`)
and interpolated as tf2 does (:class:`~mm_estimator.io.transforms.TransformBuffer`).  The type
tf2_msgs/msg/TFMessage must be installed (every ROS 2 install has it; here ``make tf2-msgs``): without
it :func:`tf_message_type` is None and the node warns once and publishes no TF.

* world frame == odom frame (a local instance): T(odom, base) = the fused pose, published at each
  estimate (stamp + ``output.transform_time_offset``), once per stamp, in stamp order: the last
  estimate at a stamp (a measurement's estimate goes out when one of a later stamp comes, or at the
  next diagnostics period when none does; a rate tick's at once).
* world frame != odom frame (a global instance, ``world_frame: map``):
  T(map, odom) = T(map, base) T(odom, base)⁻¹, with T(odom, base) from /tf at the estimate's stamp,
  interpolated between the two transforms around it (each within ``output.transform_max_age``).  An
  estimate whose bracketing odom -> base transform has not arrived yet waits (never blocking: it is
  taken up when /tf brings it) for at most transform_max_age on the node's clock; then, or when no
  such pair exists, it is not published and counted as ``no_transform``.

A transform is computed and published only while /tf has a matched subscription (rmw's count, read
per transform); without one it is counted (``unheard``, 'tf not published (no subscriber)').
"""

from __future__ import annotations

import importlib
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.subscription import Subscription
from rclpy.timer import Timer

from mm_estimator.config.params import OutputConfig
from mm_estimator.estimator.extrinsics import Extrinsics
from mm_estimator.io.bagio import TYPESTORE, typestore_types
from mm_estimator.io.transforms import (
    PoseTransform,
    TfEncoder,
    Transform,
    TransformBuffer,
    compose,
    decode_transforms,
    inverse,
)

TF_TOPIC = '/tf'
TF_STATIC_TOPIC = '/tf_static'

TF_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=100,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
"""tf2_ros's DynamicBroadcasterQoS and DynamicListenerQoS (depth 100, reliable, volatile)."""

TF_LISTENER_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1000,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
"""The /tf subscription of map -> odom: DynamicListenerQoS but depth 1000 (the reader's own queue: with
tf2_ros's 100 a busy node lost odom -> base transforms here while its own map -> odom came back on /tf)."""

TF_STATIC_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=100,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
"""tf2_ros's StaticListenerQoS (transient local: a late subscriber gets the static transforms)."""

MAX_PENDING = 10_000
"""Estimates waiting for their odom -> base transform (beyond: the oldest is dropped, counted)."""


def tf_message_type() -> Any | None:
    """tf2_msgs.msg.TFMessage, or None when tf2_msgs is not installed."""
    try:
        return importlib.import_module('tf2_msgs.msg').TFMessage
    except ImportError:
        return None


class TfOutput:
    """What the node publishes on /tf (see the module docstring); ``clock_ns()`` is the node's clock."""

    def __init__(
        self,
        node: Node,
        out: OutputConfig,
        state: tuple[str, ...],
        tf_type: Any,
        clock_ns: Callable[[], int],
        planar: bool = False,
    ):
        self.node = node
        self.parent, self.child = out.tf_frames
        self.odom, self.base = out.odom_frame, out.child_frame_id
        self.relay = self.child == self.odom  # map -> odom from odom -> base
        self.offset_ns = round(out.transform_time_offset * 1e9)
        self.max_age_ns = round(out.transform_max_age * 1e9)
        self.pose = PoseTransform(state, planar)
        self.encoder = TfEncoder(typestore_types, TYPESTORE.serialize_cdr, self.parent, self.child)
        self.clock_ns = clock_ns
        self.publisher: Publisher | None = node.create_publisher(tf_type, TF_TOPIC, TF_QOS)
        self.subscription: Subscription | None = None
        self.buffer = TransformBuffer(keep_ns=max(10 * self.max_age_ns, 2_000_000_000))
        self.pending: deque[tuple[int, Transform, int]] = deque()
        self.last_stamp_ns: int | None = None
        """The stamp of the last estimate given out (published or queued)."""
        self.held: tuple[int, np.ndarray] | None = None
        self._idle_seen: tuple[int, np.ndarray] | None = None
        self.published = 0
        self.unheard = 0
        """Transforms not published because /tf had no subscriber then (no one to hear them)."""
        self.no_transform = 0
        self.received = 0
        if self.relay:
            self.subscription = node.create_subscription(
                tf_type, TF_TOPIC, self.on_tf, TF_LISTENER_QOS
            )

    def describe(self) -> str:
        """The start-up log line: which TF, from what."""
        if self.relay:
            return (
                f'TF: publishing {self.parent} -> {self.odom} on {TF_TOPIC} = T({self.parent}, '
                f'{self.base}) from the fused pose * T({self.odom}, {self.base})^-1 from {TF_TOPIC} '
                f'(interpolated, within {self.max_age_ns * 1e-9:g} s)'
            )
        return (
            f'TF: publishing {self.parent} -> {self.child} on {TF_TOPIC} from the fused pose '
            f'(stamp + {self.offset_ns * 1e-9:g} s)'
        )

    def destroy(self) -> None:
        if self.publisher is not None:
            self.node.destroy_publisher(self.publisher)
            self.publisher = None
        if self.subscription is not None:
            self.node.destroy_subscription(self.subscription)
            self.subscription = None

    # ------------------------------------------------------------------ estimates in

    def on_estimate(self, stamp_ns: int, mean: np.ndarray, final: bool = False) -> None:
        """An estimate of the fused state at stamp_ns.  One TF per stamp, the last estimate at it: a
        measurement's estimate (``final`` False) is held until one of a later stamp comes (several
        messages may share a stamp), a tick's (``final``) goes out at once.  One stamped before the last
        given is ignored."""
        held = self.held
        if held is not None:
            if stamp_ns == held[0]:
                self.held = (stamp_ns, mean.copy())
                if final:
                    self.flush()
                return
            if stamp_ns < held[0]:
                return
            self.flush()
        if self.last_stamp_ns is not None and stamp_ns <= self.last_stamp_ns:
            return
        self.held = (stamp_ns, mean.copy())
        if final:
            self.flush()

    def idle(self) -> None:
        """The timer's call: an estimate held since the previous call goes out (nothing came after it)."""
        if self.held is not None and self.held is self._idle_seen:
            self.flush()
        self._idle_seen = self.held
        self.process()

    def flush(self) -> None:
        """The held estimate out: published (odom -> base), or queued for its odom transform (map -> odom)."""
        held, self.held = self.held, None
        if held is None:
            return
        stamp_ns, mean = held
        self.last_stamp_ns = stamp_ns
        if not self.relay:
            if self._listened():
                self._publish(self.pose(stamp_ns, mean))
            return
        T = self.pose(stamp_ns, mean)
        self.pending.append((stamp_ns, T, self.clock_ns() + self.max_age_ns))
        if len(self.pending) > MAX_PENDING:
            self.pending.popleft()
            self.no_transform += 1
        self.process()

    def reset(self) -> None:
        """After a set_pose: TF may go back in time once (a stamp before the last published is taken)."""
        self.pending.clear()
        self.held = self._idle_seen = None
        self.last_stamp_ns = None

    def on_tf(self, msg: Any) -> None:
        """A /tf message: its odom -> base transforms into the buffer; pending estimates taken up."""
        got = False
        for parent, child, T in decode_transforms(msg):
            if parent == self.odom and child == self.base:
                self.buffer.add(T)
                self.received += 1
                got = True
        if got:
            self.process()

    def process(self) -> None:
        """Publish the pending estimates whose odom -> base transform is known; drop (count) the ones
        that cannot get one: a later transform is there but none brackets the stamp within max_age, or
        the node's clock passed their deadline."""
        now = None
        buffer, pending = self.buffer, self.pending
        while pending:
            t, T_mb, deadline = pending[0]
            T_ob = buffer.at(t, self.max_age_ns)
            if T_ob is not None:
                pending.popleft()
                if self._listened():
                    self._publish(compose(T_mb, inverse(T_ob), t))
                continue
            latest = buffer.latest_ns
            if latest is not None and latest > t:
                pending.popleft()
                self.no_transform += 1
                continue
            if now is None:
                now = self.clock_ns()
            if now > deadline:
                pending.popleft()
                self.no_transform += 1
                continue
            break

    def _listened(self) -> bool:
        """Whether /tf has a matched subscription now; without one a transform is counted
        (``unheard``), not computed nor published."""
        pub = self.publisher
        if pub is not None and pub.get_subscription_count():
            return True
        self.unheard += 1
        return False

    def _publish(self, T: Transform) -> None:
        pub = self.publisher
        if pub is None:
            return
        stamped = Transform(T.stamp_ns + self.offset_ns, T.t, T.q)
        pub.publish(self.encoder.encode(stamped))
        self.published += 1

    def diagnostics(self) -> list[tuple[str, Any]]:
        out: list[tuple[str, Any]] = [
            ('tf', f'{self.parent} -> {self.child}'),
            ('tf published', self.published),
            ('tf not published (no subscriber)', self.unheard),
        ]
        if self.relay:
            out += [
                ('tf no_transform', self.no_transform),
                ('tf pending', len(self.pending)),
                (f'tf {self.odom} -> {self.base} received', self.received),
            ]
        return out


class StaticTfInput:
    """/tf_static into :class:`~mm_estimator.estimator.extrinsics.Extrinsics` (tf2_ros's
    StaticListenerQoS: transient local, so the static transforms published before the node started come
    too); ``max_age`` s after start-up (steady clock: sim time may not run yet) one warning per sensor
    frame still missing.  ``info`` and ``warn`` log a line."""

    def __init__(
        self,
        node: Node,
        ext: Extrinsics,
        tf_type: Any,
        max_age: float,
        info: Callable[[str], None],
        warn: Callable[[str], None],
    ):
        self.node, self.ext, self.info, self.warn = node, ext, info, warn
        self.received = 0
        self.subscription: Subscription | None = node.create_subscription(
            tf_type, TF_STATIC_TOPIC, self.on_static, TF_STATIC_QOS
        )
        self.timer: Timer | None = node.create_timer(
            max_age, self.on_timeout, clock=Clock(clock_type=ClockType.STEADY_TIME)
        )

    def on_static(self, msg: Any) -> None:
        """A /tf_static message: its transforms to the extrinsics (never raises)."""
        try:
            transforms = decode_transforms(msg)
            self.received += len(transforms)
            for line in self.ext.update(transforms):
                self.info(line)
        except Exception as exc:  # a bad message must not stop the node
            self.warn(f'/tf_static: message not used ({type(exc).__name__}: {exc})')

    def on_timeout(self) -> None:
        if self.timer is not None:
            self.node.destroy_timer(self.timer)
            self.timer = None
        for line in self.ext.expire():
            self.warn(line)

    def destroy(self) -> None:
        if self.timer is not None:
            self.node.destroy_timer(self.timer)
            self.timer = None
        if self.subscription is not None:
            self.node.destroy_subscription(self.subscription)
            self.subscription = None
