"""The live ROS 2 node ``mm_estimator``: configured topics in, the output contract and /diagnostics out.

Run it as ``ros2 run mm_estimator mm_estimator_node --ros-args --params-file FILE`` (or the console
script ``mm_estimator_node``, or ``python -m mm_estimator.ros.node``).  It reads the same parameters file as
``mm-estimator replay`` and runs the same :class:`~mm_estimator.estimator.routing.Estimator`, so a bag played
into the node gives what replay gives.

* One raw subscription per configured topic (measurements and orientation sources), QoS from
  ``node.qos.reliability`` / ``node.qos.depth``; each message's CDR bytes go to the topic's compiled
  per-message path where it applies (``Estimator.raw_path``, :mod:`mm_estimator.io.raw_step`), for a
  bank of EKF members to its one compiled call or its rows' compiled run (``MergedPath.handle_raw``,
  :mod:`mm_estimator.io.member_step`, :mod:`mm_estimator.estimator.merged`; in mode imm the compiled
  call's topics only), else to ``Estimator.handle_raw``, and every processed measurement publishes
  ``<output.namespace>/model_probabilities|state|covariance|odometry`` (reliable, depth
  ``node.qos.output_depth``), each only while it has a matched subscription (:meth:`EstimatorRuntime.
  live_outputs`).  A non-finite output is counted and never published.  Throttled log lines are
  decided before rclpy is called (:class:`Throttle`).
* ``/diagnostics`` every ``node.diagnostics_period`` seconds: one status per model, per measurement,
  per orientation source and one for the bank (see :func:`model_status`, :func:`stream_status`).
* ``~/reset`` (std_srvs/srv/Trigger): filters and probabilities back to their priors.
* ``min_probability`` and ``measurement.<name>.gate`` (and ``node.sensor_timeout``) can be set at run
  time; everything else is read-only.
* ``node.lifecycle: true`` makes it a managed (lifecycle) node: configure parses the parameters and
  builds the estimator, activate creates the subscriptions and publishers, deactivate removes them.
"""

from __future__ import annotations

import functools
import gc
import math
import signal
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any, Protocol

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, KeyValue
from geometry_msgs.msg import PoseWithCovarianceStamped
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.context import Context
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import (
    ExternalShutdownException,
    MultiThreadedExecutor,
    SingleThreadedExecutor,
)
from rclpy.experimental.events_executor import EventsExecutor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from rclpy.qos import (
    QoSCompatibility,
    QoSProfile,
    ReliabilityPolicy,
    qos_check_compatible,
    qos_profile_sensor_data,
)
from rclpy.service import Service
from rclpy.signals import SignalHandlerOptions
from rclpy.subscription import Subscription
from rclpy.timer import Timer
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from mm_estimator import warmup
from mm_estimator.config.node_options import NODE_DEFAULTS, NodeOptions, node_options
from mm_estimator.config.params import NODE_NAME, Config, ConfigError, floor_problem, parse_config
from mm_estimator.config.rcl_yaml import quote_params_files, rcl_hint
from mm_estimator.config.schema import declaration, describe, is_dynamic
from mm_estimator.core.monitor import WhitenessMonitor, diagnostic_values
from mm_estimator.core.noise import scale_probabilities
from mm_estimator.estimator.extrinsics import Extrinsics
from mm_estimator.estimator.merged import MergedPath
from mm_estimator.estimator.routing import Estimator, whiteness_monitor
from mm_estimator.estimator.streams import Processed
from mm_estimator.io.bagio import TYPESTORE, typestore_types
from mm_estimator.io.outputs import (
    PARAMETERS_TOPIC,
    TOPICS,
    CdrOutputs,
    OutputBuilder,
    parameter_labels,
    parameter_vector,
    topic_names,
)
from mm_estimator.io.raw_step import KEYS, NOT_FINITE, PUBLISH, RawPath
from mm_estimator.ros.diagnostics import (
    NisWindow,
    StreamWindow,
    WindowFeed,
    bank_status,
    key_values,
    model_status,
    stream_status,
)
from mm_estimator.ros.echo import message_types
from mm_estimator.ros.tf import StaticTfInput, TfOutput, tf_message_type

WARN_THROTTLE_S = 5.0


class Throttle:
    """At most one log line per ``period_s`` per key (a call site), decided before rclpy is called.

    rclpy's own ``throttle_duration_sec`` filter runs after its logger has identified the caller
    (``inspect.getframeinfo``, which reads the source file: about 1-5 ms a call measured here), so a
    throttled warning per rejected message still cost that much, on the executor's thread; here a
    suppressed line costs a clock read and a dict look-up.  ``suppressed`` counts the lines not logged.
    """

    def __init__(self, period_s: float):
        self.period_ns = round(period_s * 1e9)
        self.last_ns: dict[str, int] = {}
        self.suppressed = 0

    def __call__(self, key: str) -> bool:
        """Whether the line of ``key`` is logged now."""
        now = time.monotonic_ns()
        last = self.last_ns.get(key)
        if last is not None and now - last < self.period_ns:
            self.suppressed += 1
            return False
        self.last_ns[key] = now
        return True


class Spinner(Protocol):
    """What the node needs of an executor (rclpy's, or rclpy.experimental's EventsExecutor)."""

    def add_node(self, node: Node) -> Any: ...

    def spin_once(self, timeout_sec: float | None = None) -> None: ...


def qos_text(qos: QoSProfile) -> str:
    """The policies a QoS match depends on here: reliability and durability (e.g. 'best_effort, volatile')."""
    return f'{qos.reliability.name.lower()}, {qos.durability.name.lower()}'


def subscription_qos(opts: NodeOptions) -> QoSProfile:
    """best_effort: SensorDataQoS (depth 5 unless node.qos.depth is set); reliable: reliable, depth (10)."""
    if opts.reliability == 'best_effort':
        qos = QoSProfile(
            **{
                k: getattr(qos_profile_sensor_data, k)
                for k in ('history', 'depth', 'reliability', 'durability')
            }
        )
        if opts.depth is not None:
            qos.depth = opts.depth
        return qos
    return QoSProfile(
        depth=opts.depth or NODE_DEFAULTS['node.qos.depth'], reliability=ReliabilityPolicy.RELIABLE
    )


# ----------------------------------------------------------------------------- the runtime


class EstimatorRuntime:
    """Everything the node does, on a given rclpy Node (plain or lifecycle).

    Life cycle: :meth:`declare` (constructor), :meth:`configure` (parse parameters, build the estimator;
    ConfigError), :meth:`activate` (subscriptions, publishers, timer), :meth:`deactivate`, :meth:`cleanup`.
    ``model_status_extra(j)`` may return further KeyValues for model j's diagnostic status.
    """

    def __init__(
        self,
        node: Node,
        lifecycle: bool = False,
        model_status_extra: Callable[[int], list[KeyValue]] | None = None,
    ):
        self.node = node
        self.lifecycle = lifecycle
        self.model_status_extra = model_status_extra
        self.declared: list[str] = []
        self.cfg: Config | None = None
        self.opts: NodeOptions | None = None
        self.est: Estimator | None = None
        self.cdr: CdrOutputs | None = None
        self.labels: list[str] = []
        self.monitor: WhitenessMonitor | None = None
        self.subscriptions: list[Subscription] = []
        self.publishers: dict[str, Publisher] = {}
        self.diagnostics_pub: Publisher | None = None
        self.timer: Timer | None = None
        self.reset_service: Service | None = None
        self.skipped_outputs = 0
        self.bank_resets = 0
        self.last_receipt_ns: dict[str, int] = {}
        """Per topic: time.monotonic_ns() of the last message received."""
        self.raw_paths: dict[str, RawPath] = {}
        """Per topic where it applies: the compiled per-message path (Estimator.raw_path)."""
        self.member_path: MergedPath | None = None
        """A bank of EKF members: the per-message path of its topics MergedPath.node_topics
        (Estimator.merged_path, MergedPath.handle_raw), else None."""
        self.contract_publishers: list[Publisher] = []
        """The four contract publishers in raw_step.KEYS order."""
        self.windows: dict[tuple[str, str], StreamWindow] = {}
        self.nis: NisWindow | None = None
        self.feed: WindowFeed | None = None
        """The member path's NIS and whitened innovations, into the windows in batches."""
        self.wrong_types: dict[str, list[str]] = {}
        self._reported_wrong: set[tuple[str, str, str]] = set()
        self.subscription_qos: QoSProfile | None = None
        self.incompatible_qos: dict[str, str] = {}
        """Per topic: the last policy an incompatible publisher disagreed on (rclpy's incompatible-QoS event)."""
        self.active_since_ns = 0
        self.tf: TfOutput | None = None
        """/tf output (output.publish_tf, tf2_msgs installed), built on activate."""
        self.extrinsics: Extrinsics | None = None
        """The streams taking their mounting from /tf_static (built with the estimator)."""
        self.static_tf: StaticTfInput | None = None
        self.rate_timer: Timer | None = None
        self.rate_outputs = 0
        self.rate_skipped = 0
        """Ticks of output.rate whose time was not after the latest estimate's (nothing published)."""
        self._next_tick_ns: int | None = None
        """The next tick of output.rate (node clock, ns)."""
        self._period_ns = 0
        self.set_pose_sub: Subscription | None = None
        self._declaring = False
        self._log = node.get_logger()
        self._throttle = Throttle(WARN_THROTTLE_S)

    # ------------------------------------------------------------------ parameters

    def declare(self) -> None:
        """Declare every parameter of the overrides (params file, -p) and the node.* defaults.

        All are dynamically typed (a file's ``q: 1`` is an integer, ``q: 1.0`` a double: both are
        numbers for parse_config); all but :func:`is_dynamic` ones are read-only.
        """
        overrides = {
            name: p.value for name, p in getattr(self.node, '_parameter_overrides', {}).items()
        }
        values = {**NODE_DEFAULTS, **overrides}
        for name, value in values.items():
            if self.node.has_parameter(name):
                continue
            if value is None:  # an empty list in a params file comes without a type
                value = []
            self.node.declare_parameter(
                name,
                value,
                ParameterDescriptor(
                    description=describe(name), read_only=not is_dynamic(name), dynamic_typing=True
                ),
            )
            self.declared.append(name)
        self.node.add_on_set_parameters_callback(self._validate_parameters)
        self.node.add_post_set_parameters_callback(self._apply_parameters)

    def flat_parameters(self) -> dict[str, Any]:
        """The declared parameters as the flat dict parse_config reads (empty lists stay lists)."""
        flat = {}
        for p in self.node.get_parameters(self.declared):
            value = p.value
            if value is None:
                value = []
            elif not isinstance(value, (str, bytes)) and hasattr(value, '__len__'):
                value = list(value)
            flat[p.name] = value
        return flat

    def _declare_runtime(self, cfg: Config) -> None:
        """Declare min_probability and measurement.<name>.gate with their parsed values when not set."""
        wanted = {'min_probability': float(cfg.min_probability)}
        wanted.update({f'measurement.{m.name}.gate': float(m.gate) for m in cfg.measurements})
        for name, value in wanted.items():
            if not self.node.has_parameter(name):
                self._declaring = True
                try:
                    self.node.declare_parameter(
                        name,
                        value,
                        ParameterDescriptor(
                            description=describe(name), read_only=False, dynamic_typing=True
                        ),
                    )
                finally:
                    self._declaring = False
                self.declared.append(name)

    def _validate_parameters(self, params: list[Parameter]) -> SetParametersResult:
        """Reject a run-time change with a reason: min_probability 0 < p < 1/J (0 in static), gate >= 0."""
        for p in params:
            reason = self._check(p.name, p.value)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def _check(self, name: str, value: Any) -> str:
        """'' when a run-time change is valid: the declaration's type and check, and for
        min_probability the mode's bounds (:func:`~mm_estimator.config.params.floor_problem`)."""
        decl = declaration(name)
        if self.cfg is None or decl is None or not decl.dynamic:
            return ''
        try:
            value = decl.coerce(name, value)
        except ConfigError as exc:
            return str(exc)
        if name == 'min_probability':
            return floor_problem(self.cfg.mode, len(self.cfg.models), value)
        return ''

    def _apply_parameters(self, params: list[Parameter]) -> None:
        """Apply accepted run-time changes to the bank, the streams and the options."""
        if self.est is None or self.cfg is None or self._declaring:
            return
        for p in params:
            if p.name == 'min_probability':
                self.est.bank.floor = float(p.value) if self.cfg.mode != 'static' else 0.0
                self.cfg = replace(self.cfg, min_probability=float(p.value))
                self._log.info(f'min_probability set to {p.value}')
            elif p.name == 'node.sensor_timeout' and self.opts is not None:
                self.opts = replace(self.opts, sensor_timeout=float(p.value))
            elif p.name.startswith('measurement.') and p.name.endswith('.gate'):
                name = p.name[len('measurement.') : -len('.gate')]
                for streams in self.est.streams.values():
                    for s in streams:
                        if s.cfg.name == name:
                            s.cfg = replace(s.cfg, gate=float(p.value))
                self._log.info(f'{p.name} set to {p.value}')

    # ------------------------------------------------------------------ life cycle

    def configure(self) -> None:
        """Parse the parameters (ConfigError) and build the estimator, the CDR output path, the whiteness
        monitor and ~/reset."""

        flat = self.flat_parameters()
        opts = node_options(flat)
        cfg = parse_config(flat)
        est = Estimator(
            cfg,
            backward_jump_reset=opts.backward_jump_reset,
            history_length=opts.history_length,
        )
        # the kernels this bank uses are loaded from numba's cache (compiled there when missing, saying so
        # first) before any subscription exists: no message waits for a compilation
        warmup.warm_up(warmup.groups_for(est.bank), say=self._log.info)
        for text in est.warnings:
            self._log.warning(text)
        self.extrinsics = Extrinsics(est, cfg.output.child_frame_id)  # mountings from /tf_static
        for text in self.extrinsics.describe():
            self._log.info(text)
        monitor = whiteness_monitor(cfg)
        self.cfg, self.opts, self.est, self.monitor = cfg, opts, est, monitor
        self._declare_runtime(cfg)
        self.labels = parameter_labels(cfg.models)
        # The contract is serialised once by rosbags (as replay writes it) and published as CDR bytes.
        builder = OutputBuilder(
            typestore_types,
            cfg.model_names,
            cfg.state,
            cfg.output.frame_id,
            cfg.output.child_frame_id,
            self.labels,
            planar=cfg.two_d_mode,
        )
        self.cdr = CdrOutputs(builder, TYPESTORE.serialize_cdr)
        self.nis = NisWindow(len(cfg.models), opts.nis_window)
        self.feed = WindowFeed(self.nis, monitor)
        self.windows = {}
        self.reset_service = self.node.create_service(Trigger, '~/reset', self._on_reset)
        self._log.info(
            f'configured: {len(cfg.models)} models {list(cfg.model_names)}, mode {cfg.mode}, '
            f'topics {sorted(est.topic_types)}'
        )

    def activate(self) -> None:
        """Publishers (outputs reliable, depth node.qos.output_depth; /diagnostics), one subscription per
        configured topic, the diagnostics timer."""
        assert self.cfg is not None and self.est is not None and self.opts is not None
        assert self.cdr is not None
        types = message_types(())
        out_qos = QoSProfile(depth=self.opts.output_depth, reliability=ReliabilityPolicy.RELIABLE)
        names = topic_names(self.cfg.output.namespace, self.cfg.output.odometry_topic)
        keys = dict(TOPICS, **({PARAMETERS_TOPIC[0]: PARAMETERS_TOPIC[1]} if self.labels else {}))
        self.publishers = {
            key: self.node.create_publisher(types(t), names[key], out_qos)
            for key, t in keys.items()
        }
        self.diagnostics_pub = self.node.create_publisher(DiagnosticArray, '/diagnostics', 10)
        qos = self.subscription_qos = subscription_qos(self.opts)
        for topic, type_name in self.est.topic_types.items():
            # raw: the serialised bytes, decoded by io.cdr (no message object is built); a publisher whose
            # QoS cannot match (best effort against reliable) is an ERROR in /diagnostics (check_qos)
            events = SubscriptionEventCallbacks(
                incompatible_qos=functools.partial(self._on_incompatible_qos, topic)
            )
            self.subscriptions.append(
                self.node.create_subscription(
                    types(type_name),
                    topic,
                    functools.partial(self.on_message, topic),
                    qos,
                    raw=True,
                    event_callbacks=events,
                )
            )
        self._activate_extrinsics()
        # the compiled per-message path where it applies (decode, checks, step, outputs in one call)
        self.contract_publishers = [self.publishers[key] for key in KEYS]
        self.raw_paths = {}
        for topic in self.est.topic_types:
            path = None if self.labels else self.est.raw_path(topic, self.cdr, self._feed)
            if path is not None:
                self.raw_paths[topic] = path
        # EKF members: a message in one compiled call (MergedPath.compiled), or its rows in one
        # compiled run (not in mode imm, where that made it slower than the general path:
        # config/ugv.yaml, 218 µs an Imu message against 157; the one compiled call 106 µs)
        member = None if self.labels else self.est.merged_path()
        self.member_path = member if member is not None and member.node_topics else None
        self.active_since_ns = self.node.get_clock().now().nanoseconds
        self.timer = self.node.create_timer(self.opts.diagnostics_period, self.publish_diagnostics)
        self._activate_outputs()
        # everything built so far lives as long as the node: out of the garbage collector's walks, so
        # that a full collection does not hold a message up for tens of milliseconds
        gc.freeze()
        self._log.info(
            f'active: subscribed to {sorted(self.est.topic_types)} ({self.opts.reliability}), '
            f'publishing under {self.cfg.output.namespace}'
        )

    def _activate_extrinsics(self) -> None:
        """/tf_static subscribed when a stream takes its mounting from it (:mod:`~mm_estimator.
        estimator.extrinsics`); without tf2_msgs one warning per awaited frame at once."""
        ext, cfg = self.extrinsics, self.cfg
        if ext is None or cfg is None or not ext.pending:
            return
        tf_type = tf_message_type()
        if tf_type is None:
            self._log.warning(
                'extrinsics: /tf_static not subscribed: tf2_msgs is not installed (make tf2-msgs)'
            )
            for text in ext.expire():
                self._log.warning(text)
            return
        self.static_tf = StaticTfInput(
            self.node,
            ext,
            tf_type,
            cfg.output.transform_max_age,
            self._log.info,
            self._log.warning,
        )

    def _activate_outputs(self) -> None:
        """TF (output.publish_tf) and the output timer (output.publish_on rate / both); one log line
        saying which TF is published from what."""
        cfg = self.cfg
        assert cfg is not None
        out = cfg.output
        if out.publish_tf:
            tf_type = tf_message_type()
            if tf_type is None:
                self._log.warning(
                    'TF: not published: tf2_msgs is not installed (a ROS 2 install has it; in a venv: '
                    'make tf2-msgs); everything else works'
                )
            else:
                self.tf = TfOutput(
                    self.node,
                    out,
                    cfg.state,
                    tf_type,
                    lambda: self.node.get_clock().now().nanoseconds,
                    planar=cfg.two_d_mode,
                )
                self._log.info(self.tf.describe())
        else:
            self._log.info('TF: not published (output.publish_tf false)')
        if out.set_pose_topic:
            self.set_pose_sub = self.node.create_subscription(
                PoseWithCovarianceStamped,
                out.set_pose_topic,
                self.on_set_pose,
                QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE),
            )
        if out.on_rate:
            self._period_ns = max(1, round(1e9 / out.rate))
            self._next_tick_ns = None
            self.rate_timer = self.node.create_timer(1.0 / out.rate, self.on_tick)
            self._log.info(
                f'outputs at {out.rate:g} Hz (node clock), predicted from the latest estimate'
                + (' and on each processed measurement' if out.on_measurement else '')
            )

    def on_set_pose(self, msg: PoseWithCovarianceStamped) -> None:
        """set_pose (robot_localization's): :meth:`Estimator.set_pose` at the message's stamp (its zero
        stamp: the node clock's now); the NIS and whiteness windows restart.  Never raises."""
        est, nis, monitor = self.est, self.nis, self.monitor
        if est is None:
            return
        try:
            st = msg.header.stamp
            t = st.sec * 1_000_000_000 + st.nanosec
            if t <= 0:
                t = self.node.get_clock().now().nanoseconds
            pose = msg.pose.pose
            p, q = pose.position, pose.orientation
            self.flush()
            reason = est.set_pose(
                t, (p.x, p.y, p.z), (q.x, q.y, q.z, q.w), list(msg.pose.covariance)
            )
        except Exception as exc:  # a bug must not stop the node
            self._log.error(f'set_pose: unexpected {type(exc).__name__}: {exc}')
            return
        if reason:
            if self._throttle('set_pose rejected'):
                self._log.warning(est.last_error)
            return
        if nis is not None:
            nis.clear()
        if monitor is not None:
            monitor.reset()
        self._next_tick_ns = None
        if self.tf is not None:
            self.tf.reset()
        self._log.info(
            f'set_pose at {t * 1e-9:.9f}: pose ({p.x:g}, {p.y:g}, {p.z:g}), probabilities back to '
            f'the priors; earlier measurements are dropped'
        )

    def on_tick(self) -> None:
        """output.rate: the outputs at the ticks of the node clock's grid (multiples of 1 / rate) up to
        now that were not given yet, each predicted to its tick from the latest estimate (the filters
        unchanged).  Called by the timer and before each message (so that a tick goes out before a
        message stamped after it is applied, even when the timer is late under load).  Nothing before the
        first estimate; a tick the estimate already passed is skipped (counted).  Never raises."""
        est = self.est
        if est is None or est.bank.t_ns is None:
            return
        now = self.node.get_clock().now().nanoseconds
        nxt = self._next_tick_ns
        if nxt is None:
            # the first grid point after the first estimate
            nxt = self._next_tick_ns = (est.bank.t_ns // self._period_ns + 1) * self._period_ns
        if now < nxt:
            return
        try:
            while nxt <= now:
                last = est.bank.t_ns
                if last is not None and nxt < last:
                    self.rate_skipped += 1
                else:
                    p = est.predicted(nxt)
                    if p is not None and self.publish(p, rate=True):
                        self.rate_outputs += 1
                nxt += self._period_ns
        except Exception as exc:  # a bug must not stop the node
            if self._throttle('rate output failed'):
                self._log.error(f'output at rate: unexpected {type(exc).__name__}: {exc}')
        self._next_tick_ns = nxt
        if self.tf is not None:
            self.tf.process()

    def deactivate(self) -> None:
        """Subscriptions, publishers and the timer removed (the estimator keeps its state)."""
        self.flush()
        if self.tf is not None:
            self.tf.destroy()
            self.tf = None
        if self.static_tf is not None:
            self.static_tf.destroy()
            self.static_tf = None
        if self.rate_timer is not None:
            self.node.destroy_timer(self.rate_timer)
            self.rate_timer = None
        if self.set_pose_sub is not None:
            self.node.destroy_subscription(self.set_pose_sub)
            self.set_pose_sub = None
        self.raw_paths = {}
        self.member_path = None
        self.contract_publishers = []
        for sub in self.subscriptions:
            self.node.destroy_subscription(sub)
        self.subscriptions = []
        for pub in self.publishers.values():
            self.node.destroy_publisher(pub)
        self.publishers = {}
        if self.diagnostics_pub is not None:
            self.node.destroy_publisher(self.diagnostics_pub)
            self.diagnostics_pub = None
        if self.timer is not None:
            self.node.destroy_timer(self.timer)
            self.timer = None

    def cleanup(self) -> None:
        """Back to unconfigured: the estimator and ~/reset are dropped."""
        self.deactivate()
        if self.reset_service is not None:
            self.node.destroy_service(self.reset_service)
            self.reset_service = None
        self.est = self.cfg = self.cdr = self.nis = self.monitor = self.feed = None
        self.extrinsics = None

    # ------------------------------------------------------------------ data path

    def on_message(self, topic: str, msg: bytes | Any) -> None:
        """One message (serialised bytes, or a message object): Estimator.handle_raw / handle, then the
        output contract for each processed measurement. Never raises."""
        est = self.est
        if est is None:
            return
        self.last_receipt_ns[topic] = time.monotonic_ns()
        if self.rate_timer is not None:
            self.on_tick()
        fast = self.raw_paths.get(topic)
        if fast is not None and type(msg) is bytes:
            try:
                code = fast.step(msg)
            except Exception as exc:  # a bug must not stop the node
                if self._throttle('raw path failed'):
                    self._log.error(f'{topic}: unexpected {type(exc).__name__}: {exc}')
                return
            if code == PUBLISH:
                if self.on_measurement:
                    for k, pub in enumerate(self.contract_publishers):
                        if pub.get_subscription_count():  # no subscriber: nothing to send
                            pub.publish(fast.message(k))
                    if self.tf is not None:
                        self.tf.on_estimate(int(est.bank.t_ns or 0), est.bank.fused()[0])
                return
            if code == NOT_FINITE:
                self._not_finite(topic, int(est.bank.t_ns or 0))
                return
            fast.flush()  # the general path next: the NIS and whiteness windows in order
        est.last_error = ''
        resets = est.resets
        batched = False
        try:
            member = self.member_path
            if isinstance(msg, (bytes, bytearray, memoryview)):
                if member is not None and topic in member.node_topics and est.set_pose_ns is None:
                    processed = member.handle_raw(topic, bytes(msg))  # EKF members, compiled rows
                    batched = True
                else:
                    processed = est.handle_raw(topic, bytes(msg))
            else:
                processed = est.handle(topic, msg)
        except Exception as exc:  # the Estimator never raises; a bug must not stop the node
            if self._throttle('message failed'):
                self._log.error(f'{topic}: unexpected {type(exc).__name__}: {exc}')
            return
        if est.resets != resets:
            self.bank_resets += est.resets - resets
            self._log.warning(est.last_error or f'{topic}: bank reset')
        elif est.last_error and self._throttle('message rejected'):
            self._log.warning(est.last_error)
        # each measurement's innovations once: re-applied steps are not new data
        for p in processed:
            if not p.reapplied:
                self.record(p, batched)
        every = self.opts is not None and self.opts.publish_reapplied
        if processed and processed[-1].reapplied and not every:
            # a late measurement rolled the bank back: publish the newest estimate only (in time order);
            # node.publish_reapplied: every re-applied one, in stamp order (each stamp's last is replay's)
            processed = processed[-1:]
        if self.on_measurement:
            live = self.live_outputs()
            for p in processed:
                self.publish(p, live=live)
            if processed and self.tf is not None:
                # the estimate after the message's last step (its streams share the stamp)
                last = processed[-1]
                if math.isfinite(float(np.add.reduce(last.mean))):
                    self.tf.on_estimate(last.stamp_ns, last.mean)
        if fast is not None:
            fast.remember()

    def _feed(self, measurement: str, nis: np.ndarray, whitened: np.ndarray) -> None:
        """A raw path's sink: the NIS (k, J) and whitened innovations (k, J, m) of its last k steps into
        the NIS window and the whiteness monitor."""
        if self.nis is not None and self.monitor is not None:
            self.nis.add_many(nis, whitened.shape[2])
            self.monitor.add_whitened_many(measurement, whitened)

    def flush(self) -> None:
        """The raw paths' and the member path's pending NIS and whitened innovations into their windows."""
        for path in self.raw_paths.values():
            path.flush()
        if self.feed is not None:
            self.feed.flush()

    def _not_finite(self, what: str, stamp_ns: int) -> None:
        self.skipped_outputs += 1
        if self._throttle('not finite'):
            self._log.error(
                f'non-finite estimate after {what} at {stamp_ns * 1e-9:.9f}; not published'
            )

    def record(self, p: Processed, batched: bool = False) -> None:
        """A processed measurement's NIS and whitened innovations into the node's windows; ``batched``
        (the member path's): through :class:`~mm_estimator.ros.diagnostics.WindowFeed`, in order with
        the others (the feed is flushed before an unbatched one)."""
        nis, monitor, feed = self.nis, self.monitor, self.feed
        assert nis is not None and monitor is not None and feed is not None
        step = p.step
        if batched and step.nis is not None and step.whitened is not None:
            feed.add(p.measurement, step.nis, step.whitened)
            return
        feed.flush()
        if step.nis is not None and step.innovation is not None:
            nis.add(step.nis, step.innovation.shape[1])
            if step.whitened is not None:
                monitor.add_whitened(p.measurement, step.whitened)
            elif step.innovation_covariance is not None:
                monitor.add(p.measurement, step.innovation, step.innovation_covariance)

    @property
    def on_measurement(self) -> bool:
        """output.publish_on measurement or both: outputs on each processed measurement."""
        return self.cfg is None or self.cfg.output.on_measurement

    def live_outputs(self) -> list[tuple[str, Publisher]]:
        """The output publishers (contract, parameters) with a matched subscription now, in publishing
        order.  A topic no one subscribes to is neither encoded nor published (DDS would deliver it to no
        one: an output publisher is volatile); rmw's matched count is read per message (about 1 µs)."""
        return [(key, pub) for key, pub in self.publishers.items() if pub.get_subscription_count()]

    def publish(
        self, p: Processed, rate: bool = False, live: list[tuple[str, Publisher]] | None = None
    ) -> bool:
        """The contract messages of one processed measurement (CDR bytes), or with ``rate`` of a tick's
        prediction (and its TF), on the topics of ``live`` (default :meth:`live_outputs`); a non-finite
        one is counted, not published (False)."""
        est, cdr = self.est, self.cdr
        assert est is not None and cdr is not None
        params = (
            parameter_vector(est.bank.parameter_estimates(), self.labels) if self.labels else None
        )
        # one sum is finite exactly when every term is (or when they overflow it: not published either);
        # np.add.reduce on the arrays skips ndarray.sum's Python wrapper (a few us a message)
        add = np.add.reduce
        if not math.isfinite(
            add(p.probabilities)
            + add(p.mean)
            + add(p.covariance, axis=None)
            + (0.0 if params is None else add(params, axis=None))
        ):
            self._not_finite(p.measurement or 'a prediction to the output rate', p.stamp_ns)
            return False
        if not self.publishers:
            return False
        for key, pub in self.live_outputs() if live is None else live:
            if key == 'odometry':
                pub.publish(cdr.odometry(p.stamp_ns, p.mean, p.covariance))
            elif key == 'state':
                pub.publish(cdr.array(key, p.mean))
            elif key == 'covariance':
                pub.publish(cdr.array(key, p.covariance))
            elif key == 'model_probabilities':
                pub.publish(cdr.array(key, p.probabilities))
            elif params is not None:  # 'parameters'
                pub.publish(cdr.array(key, params))
        if rate and self.tf is not None:
            self.tf.on_estimate(p.stamp_ns, p.mean, final=True)
        return True

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """~/reset: filters and probabilities back to their priors."""
        est, cfg, nis, monitor = self.est, self.cfg, self.nis, self.monitor
        if est is None or cfg is None or nis is None or monitor is None:
            response.success, response.message = False, 'not configured'
            return response
        self.flush()
        est.reset()
        self.bank_resets += 1
        nis.clear()
        monitor.reset()
        response.success = True
        response.message = (
            f'bank reset to its priors {dict(zip(cfg.model_names, cfg.priors.tolist()))}'
        )
        self._log.info(response.message)
        return response

    # ------------------------------------------------------------------ diagnostics

    def check_graph(self) -> None:
        """Find publishers of another type on the configured topics (DDS never delivers them); log each once."""
        assert self.est is not None
        self.wrong_types = {}
        for topic, type_name in self.est.topic_types.items():
            try:
                infos = self.node.get_publishers_info_by_topic(topic)
            except Exception:  # graph queries can fail while shutting down
                continue
            for info in infos:
                if info.topic_type == type_name:
                    continue
                who = f'{info.node_namespace.rstrip("/")}/{info.node_name}'
                text = (
                    f'topic {topic}: publisher {who} publishes {info.topic_type}, but the parameters '
                    f'configure {type_name}; its messages cannot be received'
                )
                self.wrong_types.setdefault(topic, []).append(text)
                key = (topic, info.topic_type, who)
                if key not in self._reported_wrong:
                    self._reported_wrong.add(key)
                    self._log.error(text)
        self.check_qos()

    def _on_incompatible_qos(self, topic: str, info: Any) -> None:
        """rclpy's incompatible-QoS event of a subscription: a publisher on ``topic`` was discovered whose
        QoS cannot match; /diagnostics says which (check_qos), from now on."""
        policy = getattr(info.last_policy_kind, 'name', str(info.last_policy_kind))
        self.incompatible_qos[topic] = policy.removeprefix('RMW_QOS_POLICY_').lower()
        self.check_qos()

    def check_qos(self) -> None:
        """For each topic with an incompatible-QoS event: every publisher whose QoS is incompatible with the
        subscription (rclpy.qos.qos_check_compatible), one ERROR text per publisher naming the topic and both
        QoS, logged once; a publisher that left is no longer reported."""
        sub_qos = self.subscription_qos
        if sub_qos is None:
            return
        for topic, policy in self.incompatible_qos.items():
            try:
                infos = self.node.get_publishers_info_by_topic(topic)
            except Exception:  # graph queries can fail while shutting down
                continue
            for info in infos:
                compatible, _ = qos_check_compatible(info.qos_profile, sub_qos)
                if compatible != QoSCompatibility.ERROR:
                    continue
                who = f'{info.node_namespace.rstrip("/")}/{info.node_name}'
                if info.node_name == '_NODE_NAME_UNKNOWN_':  # discovered before its node's name
                    who = '(node not yet known)'
                text = (
                    f'topic {topic}: publisher {who} offers QoS {qos_text(info.qos_profile)}, '
                    f"incompatible with the subscription's {qos_text(sub_qos)} ({policy}); none of its "
                    "messages are received (node.qos.reliability sets the subscription's)"
                )
                texts = self.wrong_types.setdefault(topic, [])
                if text not in texts:
                    texts.append(text)
                key = (topic, 'qos', qos_text(info.qos_profile))  # logged once per topic and QoS
                if key not in self._reported_wrong:
                    self._reported_wrong.add(key)
                    self._log.error(text)

    def model_extra(
        self, j: int, best: int, status: dict[str, Any]
    ) -> tuple[list[KeyValue], bool]:
        """Model j's whiteness KeyValues (of its WhitenessMonitor status, and the hook's), and whether it
        warns: the most probable model failing the whiteness tests (the wrong models of a bank are
        expected to fail)."""
        extra = key_values(diagnostic_values(status))
        if self.model_status_extra is not None:
            extra += list(self.model_status_extra(j))
        return extra, j == best and status.get('white') is False

    def diagnostics(self) -> DiagnosticArray:
        """The DiagnosticArray of now: models, measurements, orientation sources, bank."""
        est, cfg, opts = self.est, self.cfg, self.opts
        assert est is not None and cfg is not None and opts is not None and self.nis is not None
        self.flush()
        now = self.node.get_clock().now()
        receipt_now = time.monotonic_ns()
        hw = self.node.get_fully_qualified_name()
        probabilities = est.bank.probabilities
        best = int(np.argmax(probabilities))
        mean_nis, dof, steps = self.nis.mean()
        statuses = []
        assert self.monitor is not None
        whiteness = self.monitor.statuses()  # every model's tests at once
        for j, name in enumerate(cfg.model_names):
            extra, warn = self.model_extra(j, best, whiteness[j])
            statuses.append(
                model_status(
                    name,
                    float(probabilities[j]),
                    float(mean_nis[j]),
                    dof,
                    steps,
                    j == best,
                    hw,
                    extra,
                    warn,
                )
            )
        streams = [
            (
                'measurement',
                m.name,
                m.topic,
                m.type,
                est.counts[m.name],
                [('gate', m_gate(est, m.name))]
                + scale_probabilities(m.name, m.noise_scale, probabilities),
            )
            for m in cfg.measurements
        ]
        streams += [
            ('orientation', s.name, s.topic, s.type, est.orientation_counts[s.name], [])
            for s in cfg.orientation_sources
        ]
        since_active = (now.nanoseconds - self.active_since_ns) * 1e-9
        for kind, name, topic, type_name, counts, extra in streams:
            seen = self.last_receipt_ns.get(topic)
            age = None if seen is None else (receipt_now - seen) * 1e-9
            window = self.windows.setdefault((kind, name), StreamWindow())
            statuses.append(
                stream_status(
                    kind,
                    name,
                    topic,
                    type_name,
                    counts,
                    window,
                    age,
                    opts.sensor_timeout,
                    hw,
                    self.wrong_types.get(topic, ()),
                    extra,
                    since_active,
                )
            )
            window.received, window.processed = counts.received, counts.processed
        statuses.append(
            bank_status(
                cfg,
                probabilities,
                self.bank_resets,
                sum(c.processed for c in est.counts.values()),
                self.skipped_outputs,
                hw,
                [
                    ('executor', opts.executor),
                    ('subscription reliability', opts.reliability),
                    ('output subscribers', self.output_subscribers()),
                    *self.output_diagnostics(),
                ],
            )
        )
        return DiagnosticArray(header=Header(stamp=now.to_msg()), status=statuses)

    def output_diagnostics(self) -> list[tuple[str, Any]]:
        """TF and output-rate KeyValues of the bank's status."""
        cfg = self.cfg
        assert cfg is not None
        out: list[tuple[str, Any]] = []
        if self.tf is not None:
            self.tf.idle()  # a held estimate goes out; pending map -> odom past their deadline counted
            out += self.tf.diagnostics()
        else:
            out.append(
                ('tf', 'off' if not cfg.output.publish_tf else 'off: tf2_msgs not installed')
            )
        if cfg.output.on_rate:
            out += [('rate outputs', self.rate_outputs), ('rate ticks skipped', self.rate_skipped)]
        est = self.est
        if est is not None and cfg.output.set_pose_topic:
            out += [
                (f'set_pose {k}', est.set_pose_counts.get(k, 0))
                for k in (
                    'applied',
                    'not_finite',
                    'bad_covariance',
                    'bad_orientation',
                    'unsupported',
                )
            ]
        return out

    def output_subscribers(self) -> int:
        """The fewest matched subscriptions over the contract publishers (0 when not active)."""
        counts = [
            pub.get_subscription_count() for key, pub in self.publishers.items() if key in TOPICS
        ]
        return min(counts) if counts else 0

    def publish_diagnostics(self) -> None:
        if self.est is None or self.diagnostics_pub is None:
            return
        try:
            self.check_graph()
            self.diagnostics_pub.publish(self.diagnostics())
        except Exception as exc:  # diagnostics must never take the node down
            if self._throttle('diagnostics failed'):
                self._log.error(f'diagnostics failed: {type(exc).__name__}: {exc}')


def m_gate(est: Estimator, name: str) -> float:
    """The gate in force for measurement ``name`` (it may have been changed at run time)."""
    for streams in est.streams.values():
        for s in streams:
            if s.cfg.name == name:
                return float(s.cfg.gate)
    return math.nan


# ----------------------------------------------------------------------------- node classes


class LifecycleEstimatorNode(LifecycleNode):
    """The estimator as a managed node: configure builds it, activate connects it."""

    def __init__(
        self,
        node_name: str,
        *,
        context: Context,
        model_status_extra: Callable[[int], list[KeyValue]] | None = None,
    ):
        super().__init__(node_name, context=context)
        self.runtime = EstimatorRuntime(self, True, model_status_extra)
        self.runtime.declare()

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.runtime.configure()
        except ConfigError as exc:
            self.get_logger().error(f'bad parameters: {exc}')
            return TransitionCallbackReturn.FAILURE
        return super().on_configure(state)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.runtime.activate()
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.runtime.deactivate()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.runtime.cleanup()
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.runtime.cleanup()
        return super().on_shutdown(state)


def make_node(
    context: Context,
    node_name: str,
    lifecycle: bool,
    model_status_extra: Callable[[int], list[KeyValue]] | None = None,
) -> tuple[Node, EstimatorRuntime]:
    """A configured, active plain Node (ConfigError before any subscription) or an unconfigured LifecycleNode."""
    if not lifecycle:
        node = Node(node_name, context=context)
        runtime = EstimatorRuntime(node, False, model_status_extra)
        runtime.declare()
        try:
            runtime.configure()
        except Exception:
            node.destroy_node()
            raise
        runtime.activate()
        return node, runtime
    managed = LifecycleEstimatorNode(
        node_name, context=context, model_status_extra=model_status_extra
    )
    return managed, managed.runtime


def make_executor(kind: str, context: Context) -> Spinner:
    """events: rclpy.experimental.EventsExecutor (the README's node section says why); single; multi."""
    if kind == 'events':
        events: Spinner = EventsExecutor(context=context)
        return events
    if kind == 'single':
        return SingleThreadedExecutor(context=context)
    return MultiThreadedExecutor(context=context)


def probe_overrides(context: Context, node_name: str) -> dict[str, Any]:
    """The parameter overrides (params files, -p) that apply to ``node_name``, read with a short-lived node.

    Needed before the node exists: ``node.lifecycle`` chooses its class and ``node.executor`` the executor.
    """
    probe = Node(
        node_name,
        context=context,
        enable_rosout=False,
        start_parameter_services=False,
        parameter_overrides=[],
    )
    try:
        return {name: p.value for name, p in probe._parameter_overrides.items()}
    finally:
        probe.destroy_node()


def spin(executor: Spinner, context: Context, stop: Callable[[], bool]) -> None:
    """Spin until ``stop()`` or shutdown: a spin_once loop, so that Python signal handlers run between events.

    (``EventsExecutor.spin()`` did not dispatch here and a signal cannot interrupt it: see the README.)
    """
    while not stop() and context.ok():
        executor.spin_once(timeout_sec=0.1)


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``mm_estimator_node``: 0 on SIGINT / SIGTERM, 2 on bad parameters (before any subscription)."""

    tmpdir = tempfile.TemporaryDirectory(prefix='mm_estimator_params_')
    argv, notes = quote_params_files(list(sys.argv if argv is None else argv), tmpdir.name)
    context = Context()
    try:
        rclpy.init(args=argv, context=context, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # rcl rejects a params file it cannot parse (e.g. a mixed-type list)
        print(f'mm_estimator_node: bad parameters: {exc}{rcl_hint(str(exc))}', file=sys.stderr)
        tmpdir.cleanup()
        return 2
    for note in notes:
        print(f'mm_estimator_node: {note}', file=sys.stderr)
    stop: list[int] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stop.append(signum))
    node = None
    try:
        opts = node_options(probe_overrides(context, NODE_NAME))
        node, _ = make_node(context, NODE_NAME, opts.lifecycle)
        executor = make_executor(opts.executor, context)
        executor.add_node(node)
        spin(executor, context, lambda: bool(stop))
        return 0
    except ConfigError as exc:
        print(f'mm_estimator_node: bad parameters: {exc}', file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        if node is not None:
            try:
                node.destroy_node()
            except Exception:
                pass
        context.try_shutdown()
        tmpdir.cleanup()


if __name__ == '__main__':
    sys.exit(main())
