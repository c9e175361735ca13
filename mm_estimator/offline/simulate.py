"""Simulator that records the project's test bags (rosbag2, MCAP storage).

Every scenario integrates a known true system, samples noisy sensor messages
from it and writes them, together with the ground truth, to a rosbag2 bag:

* ``/ground_truth`` (nav_msgs/msg/Odometry, frame ``odom`` -> ``base_link``):
  true position, true heading as a yaw quaternion (identity for 1-D
  scenarios) and the true velocity in the *body* frame (REP 105: the world
  velocity rotated by -yaw; for 1-D scenarios ``twist.linear.x`` is the
  velocity). Covariances are zero. Published at every measurement stamp.
* ``/ground_truth/model`` (std_msgs/msg/String): name of the true model
  (as named in the scenario's params file) at every measurement stamp. At a
  stamp ``t`` it is the model that governed the motion over the interval
  ending at ``t`` (the first stamp gets the first phase's model).

Stamps start at ``T0 = 1700000000.0 s`` and lie on a 1 ms grid; the log time
of every message equals its header stamp, and messages are written in stamp
order (ties: in the order the topics were first added). All randomness comes
from ``numpy.random.default_rng(seed)``, so a seed reproduces the message
bytes exactly. Chunks are zstd-compressed inside the MCAP file (rosbag2's
``compression_mode`` stays empty; rosbags, ``mcap`` and ``ros2 bag`` read
them transparently).

Linear continuous models ``dx = A x dt + dW`` with ``E[dW dW^T] = Q_c dt``
are discretised exactly: ``F = expm(A dt)`` and ``Q`` by Van Loan's method.
"""

from __future__ import annotations

import math
import pathlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pymap3d
from numpy.typing import NDArray
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from mm_estimator.core.models import van_loan  # the estimator's own exact discretisation

__all__ = [
    'SCENARIOS',
    'DEFAULT_DURATIONS',
    'T0_NS',
    'simulate',
]

T0_NS: int = 1_700_000_000 * 1_000_000_000
"""Stamp of the first message of every bag, in nanoseconds."""

_NS_PER_MS = 1_000_000
_BIG = 1.0e6  # "not measured" variance

Array = NDArray[np.float64]


# --------------------------------------------------------------------------
# recording helpers
# --------------------------------------------------------------------------


@dataclass
class Recording:
    """Messages of one scenario, not yet serialised.

    ``entries`` holds ``(t_ns, topic_index, sequence, message)``; topics are
    indexed in the order they were first added.
    """

    typestore: Any
    topics: list[tuple[str, str]] = field(default_factory=list)
    entries: list[tuple[int, int, int, Any]] = field(default_factory=list)
    _index: dict[str, int] = field(default_factory=dict)

    def add(self, topic: str, msgtype: str, t_ns: int, msg: Any) -> None:
        """Queue ``msg`` on ``topic`` with log time ``t_ns``."""
        idx = self._index.get(topic)
        if idx is None:
            idx = len(self.topics)
            self._index[topic] = idx
            self.topics.append((topic, msgtype))
        elif self.topics[idx][1] != msgtype:
            raise ValueError(f'topic {topic} used with two types')
        self.entries.append((int(t_ns), idx, len(self.entries), msg))

    def sorted_entries(self) -> list[tuple[int, int, int, Any]]:
        """Entries in stamp order (ties by topic index, then insertion)."""
        return sorted(self.entries, key=lambda e: (e[0], e[1], e[2]))


class _Msgs:
    """Builders for the message types used by the scenarios."""

    def __init__(self, typestore: Any) -> None:
        self.ts = typestore
        self.t = typestore.types

    def header(self, t_ns: int, frame_id: str) -> Any:
        sec, nsec = divmod(int(t_ns), 1_000_000_000)
        return self.t['std_msgs/msg/Header'](
            stamp=self.t['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec),
            frame_id=frame_id,
        )

    def vector3(self, x: float, y: float, z: float) -> Any:
        return self.t['geometry_msgs/msg/Vector3'](x=float(x), y=float(y), z=float(z))

    def point(self, x: float, y: float, z: float) -> Any:
        return self.t['geometry_msgs/msg/Point'](x=float(x), y=float(y), z=float(z))

    def yaw_quaternion(self, yaw: float) -> Any:
        return self.t['geometry_msgs/msg/Quaternion'](
            x=0.0, y=0.0, z=math.sin(0.5 * yaw), w=math.cos(0.5 * yaw)
        )

    def odometry(
        self,
        t_ns: int,
        frame_id: str,
        child_frame_id: str,
        position: Sequence[float],
        yaw: float | None,
        linear: Sequence[float],
        angular: Sequence[float],
        pose_cov: Array,
        twist_cov: Array,
    ) -> Any:
        t = self.t
        orientation = (
            t['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0, w=1.0)
            if yaw is None
            else self.yaw_quaternion(yaw)
        )
        return t['nav_msgs/msg/Odometry'](
            header=self.header(t_ns, frame_id),
            child_frame_id=child_frame_id,
            pose=t['geometry_msgs/msg/PoseWithCovariance'](
                pose=t['geometry_msgs/msg/Pose'](
                    position=self.point(*position), orientation=orientation
                ),
                covariance=np.asarray(pose_cov, dtype=np.float64).reshape(36),
            ),
            twist=t['geometry_msgs/msg/TwistWithCovariance'](
                twist=t['geometry_msgs/msg/Twist'](
                    linear=self.vector3(*linear), angular=self.vector3(*angular)
                ),
                covariance=np.asarray(twist_cov, dtype=np.float64).reshape(36),
            ),
        )

    def point_stamped(self, t_ns: int, frame_id: str, x: float, y: float, z: float) -> Any:
        return self.t['geometry_msgs/msg/PointStamped'](
            header=self.header(t_ns, frame_id), point=self.point(x, y, z)
        )

    def pose_cov_stamped(self, t_ns: int, frame_id: str, x: float, y: float, cov: Array) -> Any:
        t = self.t
        return t['geometry_msgs/msg/PoseWithCovarianceStamped'](
            header=self.header(t_ns, frame_id),
            pose=t['geometry_msgs/msg/PoseWithCovariance'](
                pose=t['geometry_msgs/msg/Pose'](
                    position=self.point(x, y, 0.0),
                    orientation=t['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0, w=1.0),
                ),
                covariance=np.asarray(cov, dtype=np.float64).reshape(36),
            ),
        )

    def imu(
        self,
        t_ns: int,
        frame_id: str,
        yaw: float,
        gyro: Sequence[float],
        orientation_cov: Array,
        gyro_cov: Array,
    ) -> Any:
        accel_cov = np.zeros(9)
        accel_cov[0] = -1.0  # sensor_msgs convention: not provided
        return self.t['sensor_msgs/msg/Imu'](
            header=self.header(t_ns, frame_id),
            orientation=self.yaw_quaternion(yaw),
            orientation_covariance=np.asarray(orientation_cov, dtype=np.float64).reshape(9),
            angular_velocity=self.vector3(*gyro),
            angular_velocity_covariance=np.asarray(gyro_cov, dtype=np.float64).reshape(9),
            linear_acceleration=self.vector3(0.0, 0.0, 0.0),
            linear_acceleration_covariance=accel_cov,
        )

    def string(self, data: str) -> Any:
        return self.t['std_msgs/msg/String'](data=data)

    def float64(self, data: float) -> Any:
        return self.t['std_msgs/msg/Float64'](data=float(data))


def _truth_planar(
    rec: Recording,
    m: _Msgs,
    t_ns: int,
    x: float,
    y: float,
    yaw: float,
    speed: float,
    yaw_rate: float,
    model: str,
) -> None:
    """Add ``/ground_truth`` (planar, body-frame twist) and ``/ground_truth/model``."""
    zeros = np.zeros(36)
    rec.add(
        '/ground_truth',
        'nav_msgs/msg/Odometry',
        t_ns,
        m.odometry(
            t_ns,
            'odom',
            'base_link',
            (x, y, 0.0),
            yaw,
            (speed, 0.0, 0.0),
            (0.0, 0.0, yaw_rate),
            zeros,
            zeros,
        ),
    )
    rec.add('/ground_truth/model', 'std_msgs/msg/String', t_ns, m.string(model))


def _truth_planar_from_velocity(
    rec: Recording,
    m: _Msgs,
    t_ns: int,
    x: float,
    y: float,
    vx: float,
    vy: float,
    ax: float,
    ay: float,
    model: str,
) -> None:
    """Ground truth of a point target: heading = direction of the velocity.

    Body twist: ``linear = R(-yaw) [vx, vy] = [|v|, 0]``,
    ``angular.z = (vx ay - vy ax) / |v|^2`` (the deterministic acceleration).
    """
    speed2 = vx * vx + vy * vy
    yaw = math.atan2(vy, vx)
    c, s = math.cos(yaw), math.sin(yaw)
    v_body_x = c * vx + s * vy  # = |v|
    yaw_rate = (vx * ay - vy * ax) / speed2 if speed2 > 1e-12 else 0.0
    _truth_planar(rec, m, t_ns, x, y, yaw, v_body_x, yaw_rate, model)


# --------------------------------------------------------------------------
# maths helpers
# --------------------------------------------------------------------------


def _sqrt_psd(q: Array) -> Array:
    """A matrix ``L`` with ``L L^T = q`` (Cholesky, eigen fallback)."""
    try:
        return np.asarray(np.linalg.cholesky(q), dtype=np.float64)
    except np.linalg.LinAlgError:
        w, v = np.linalg.eigh(q)
        return v * np.sqrt(np.clip(w, 0.0, None))


def _cv_a(omega: float = 0.0) -> Array:
    """State matrix of CV (omega = 0) / coordinated turn, state [x, y, vx, vy]."""
    return np.array(
        [
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [0.0, 0.0, 0.0, -omega],
            [0.0, 0.0, omega, 0.0],
        ]
    )


_G_VEL = np.diag([0.0, 0.0, 1.0, 1.0])


def _ca_a() -> Array:
    """State matrix of constant acceleration, state [x, y, vx, vy, ax, ay]."""
    a = np.zeros((6, 6))
    a[0, 2] = a[1, 3] = a[2, 4] = a[3, 5] = 1.0
    return a


@dataclass(frozen=True)
class _Phase:
    model: str
    duration_ms: int
    params: tuple[float, ...] = ()


class _Schedule:
    """Cyclic piecewise schedule of phases on the 1 ms clock."""

    def __init__(self, phases: Sequence[_Phase]) -> None:
        self.phases = list(phases)
        self.starts = np.cumsum([0] + [p.duration_ms for p in self.phases])
        self.period = int(self.starts[-1])

    def index(self, t_ms: int) -> tuple[int, int, int]:
        """(cycle, phase index, ms into the phase) of the phase with start <= t < end."""
        cycle, tau = divmod(int(t_ms), self.period)
        i = int(np.searchsorted(self.starts, tau, side='right')) - 1
        return cycle, i, tau - int(self.starts[i])

    def at(self, t_ms: int) -> _Phase:
        """Phase in force on [t, t + 1 ms)."""
        return self.phases[self.index(t_ms)[1]]

    def ending_at(self, t_ms: int) -> _Phase:
        """Phase that governed the interval ending at ``t`` (first phase at t = 0)."""
        return self.at(max(int(t_ms) - 1, 0))


def _n_steps(duration: float, dt: float) -> int:
    n = int(round(duration / dt))
    if n < 2:
        raise ValueError(f'duration {duration} s too short for dt = {dt} s')
    return n


# --------------------------------------------------------------------------
# scenarios
# --------------------------------------------------------------------------

DAMPER_DT = 0.05
DAMPER_M = 1.0
DAMPER_K = 4.0
DAMPER_BRANDS: dict[str, float] = {'brand_a': 0.4, 'brand_b': 1.2, 'brand_c': 3.0}
DAMPER_TRUE_BRAND = 'brand_b'
DAMPER_Q = 1.0
DAMPER_SIGMA = 0.05
DAMPER_X0 = (1.0, 0.0)
DRIFT_C_MEAN = 1.4
DRIFT_C_AMPLITUDE = 0.6
DRIFT_HALF_PERIOD = 120.0


def damper_a(c: float, k: float = DAMPER_K, m: float = DAMPER_M) -> Array:
    """``A`` of the mass-spring-damper, state [p, v]."""
    return np.array([[0.0, 1.0], [-k / m, -c / m]])


def drift_damping(t: float | Array) -> float | Array:
    """Damping of ``damper_drift``: ``c(t) = 1.4 - 0.6 cos(pi t / 120 s)``.

    Rises smoothly from 0.8 (t = 0) to 2.0 (t = 120 s), then (for longer
    durations) falls back, with period 240 s.
    """
    return DRIFT_C_MEAN - DRIFT_C_AMPLITUDE * np.cos(np.pi * np.asarray(t) / DRIFT_HALF_PERIOD)


def _damper_run(rng: np.random.Generator, duration: float, drift: bool) -> Recording:
    ts = get_typestore(Stores.ROS2_JAZZY)
    m = _Msgs(ts)
    rec = Recording(ts)
    dt = DAMPER_DT
    n = _n_steps(duration, dt)
    q_c = np.diag([0.0, DAMPER_Q])
    meas_noise = rng.standard_normal(n) * DAMPER_SIGMA
    proc_noise = rng.standard_normal((n, 2))
    if not drift:
        f, q = van_loan(damper_a(DAMPER_BRANDS[DAMPER_TRUE_BRAND]), q_c, dt)
        l_q = _sqrt_psd(q)
    x = np.array(DAMPER_X0, dtype=float)
    zeros = np.zeros(36)
    model = 'drifting' if drift else DAMPER_TRUE_BRAND
    step_ms = int(round(dt * 1000))
    for k in range(n):
        t_ns = T0_NS + k * step_ms * _NS_PER_MS
        rec.add(
            '/damper/position',
            'geometry_msgs/msg/PointStamped',
            t_ns,
            m.point_stamped(t_ns, 'odom', x[0] + meas_noise[k], 0.0, 0.0),
        )
        rec.add(
            '/ground_truth',
            'nav_msgs/msg/Odometry',
            t_ns,
            m.odometry(
                t_ns,
                'odom',
                'base_link',
                (x[0], 0.0, 0.0),
                None,
                (x[1], 0.0, 0.0),
                (0.0, 0.0, 0.0),
                zeros,
                zeros,
            ),
        )
        rec.add('/ground_truth/model', 'std_msgs/msg/String', t_ns, m.string(model))
        if drift:
            rec.add(
                '/ground_truth/damping',
                'std_msgs/msg/Float64',
                t_ns,
                m.float64(float(drift_damping(k * dt))),
            )
            # c held at its mid-step value over [t_k, t_k + dt)
            f, q = van_loan(damper_a(float(drift_damping((k + 0.5) * dt))), q_c, dt)
            l_q = _sqrt_psd(q)
        x = f @ x + l_q @ proc_noise[k]
    return rec


def scenario_damper(rng: np.random.Generator, duration: float | None = None) -> Recording:
    """Mass-spring-damper, true brand ``brand_b`` (c = 1.2).

    State [p, v]; ``dp = v dt``, ``dv = (-(k/m) p - (c/m) v) dt + dW``,
    ``E[dW^2] = q dt``; m = 1, k = 4, c = 1.2, q = 1.0, x(0) = [1, 0].
    Exact discretisation (expm + Van Loan), dt = 0.05 s, default 60 s.
    Measurement ``/damper/position`` (PointStamped, frame ``odom``):
    ``point.x = p + N(0, 0.05^2)``. Brands: a c = 0.4, b c = 1.2, c c = 3.0.
    """
    return _damper_run(rng, 60.0 if duration is None else duration, drift=False)


def scenario_damper_drift(rng: np.random.Generator, duration: float | None = None) -> Recording:
    """Mass-spring-damper whose damping drifts: ``c(t) = 1.4 - 0.6 cos(pi t / 120)``.

    Same equations, noise and measurement as ``damper``; c rises smoothly
    from 0.8 to 2.0 over the default 120 s (c held at its mid-step value
    within each 0.05 s step). True model ``drifting``; the true c at every
    stamp is on ``/ground_truth/damping`` (std_msgs/msg/Float64).
    """
    return _damper_run(rng, 120.0 if duration is None else duration, drift=True)


MANEUVER_DT = 0.1
MANEUVER_TURN_RATE = 0.3
MANEUVER_Q = 0.02
MANEUVER_SIGMA = 0.25
MANEUVER_X0 = (0.0, 0.0, 10.0, 0.0)
MANEUVER_PHASES = (
    _Phase('cv', 15_000, (0.0,)),
    _Phase('ct_left', 8_000, (MANEUVER_TURN_RATE,)),
    _Phase('cv', 15_000, (0.0,)),
    _Phase('ct_right', 8_000, (-MANEUVER_TURN_RATE,)),
)


def _fix_cov(sigma: float) -> Array:
    cov = np.zeros((6, 6))
    np.fill_diagonal(cov, [sigma**2, sigma**2, _BIG, _BIG, _BIG, _BIG])
    return cov


def scenario_maneuver(rng: np.random.Generator, duration: float | None = None) -> Recording:
    """Manoeuvring 2-D target, state [x, y, vx, vy], x(0) = [0, 0, 10, 0].

    Coordinated turn ``dx = vx, dy = vy, dvx = -w vy + a_x, dvy = w vx + a_y``
    with white acceleration (a_x, a_y) of PSD q = 0.02 m^2/s^3 on each axis,
    discretised exactly per phase. Phases repeat every 46 s: 15 s ``cv``
    (w = 0), 8 s ``ct_left`` (w = +0.3 rad/s), 15 s ``cv``, 8 s ``ct_right``
    (w = -0.3 rad/s); default 120 s. Measurement ``/fix``
    (PoseWithCovarianceStamped, 10 Hz, frame ``odom``): position x, y plus
    N(0, 0.25^2) each; covariance diag (0.0625, 0.0625, 1e6, 1e6, 1e6, 1e6).
    """
    duration = 120.0 if duration is None else duration
    ts = get_typestore(Stores.ROS2_JAZZY)
    m = _Msgs(ts)
    rec = Recording(ts)
    dt = MANEUVER_DT
    n = _n_steps(duration, dt)
    step_ms = int(round(dt * 1000))
    sched = _Schedule(MANEUVER_PHASES)
    disc: dict[float, tuple[Array, Array]] = {}
    for ph in sched.phases:
        w = ph.params[0]
        f, q = van_loan(_cv_a(w), MANEUVER_Q * _G_VEL, dt)
        disc[w] = (f, _sqrt_psd(q))
    meas_noise = rng.standard_normal((n, 2)) * MANEUVER_SIGMA
    proc_noise = rng.standard_normal((n, 4))
    cov = _fix_cov(MANEUVER_SIGMA)
    x = np.array(MANEUVER_X0, dtype=float)
    for k in range(n):
        t_ms = k * step_ms
        t_ns = T0_NS + t_ms * _NS_PER_MS
        rec.add(
            '/fix',
            'geometry_msgs/msg/PoseWithCovarianceStamped',
            t_ns,
            m.pose_cov_stamped(
                t_ns, 'odom', x[0] + meas_noise[k, 0], x[1] + meas_noise[k, 1], cov
            ),
        )
        w = sched.at(t_ms).params[0]
        _truth_planar_from_velocity(
            rec, m, t_ns, x[0], x[1], x[2], x[3], -w * x[3], w * x[2], sched.ending_at(t_ms).model
        )
        f, l_q = disc[w]
        x = f @ x + l_q @ proc_noise[k]
    return rec


COMPLEXITY_DT = 0.1
COMPLEXITY_Q_CV = 0.01  # acceleration PSD, m^2/s^3
COMPLEXITY_Q_CA = 0.001  # jerk PSD, m^2/s^5
COMPLEXITY_SIGMA = 0.5
COMPLEXITY_X0 = (0.0, 0.0, 8.0, 6.0, 0.0, 0.0)
COMPLEXITY_PHASES = (
    _Phase('cv', 15_000),
    _Phase('ca', 10_000, (1.5, -1.0)),
    _Phase('cv', 15_000),
    _Phase('ca', 10_000, (-1.0, 1.5)),
    _Phase('cv', 15_000),
    _Phase('ca', 10_000, (-0.5, -0.5)),
)


def scenario_complexity(rng: np.random.Generator, duration: float | None = None) -> Recording:
    """Target alternating constant velocity and constant acceleration.

    State [x, y, vx, vy, ax, ay], x(0) = [0, 0, 8, 6, 0, 0]. ``cv`` phases:
    a = 0, ``dv = dW``, acceleration PSD 0.01 m^2/s^3. ``ca`` phases: a is
    set to the phase's nominal value at the phase start, then ``dv = a dt``,
    ``da = dJ`` with jerk PSD 0.001 m^2/s^5. Exact discretisation. Phases
    repeat every 75 s: 15 s cv, 10 s ca a = (1.5, -1.0), 15 s cv, 10 s ca
    a = (-1.0, 1.5), 15 s cv, 10 s ca a = (-0.5, -0.5); default 90 s (ends
    with a 15 s cv phase). Measurement ``/fix`` (PoseWithCovarianceStamped,
    10 Hz): position + N(0, 0.5^2); covariance diag (0.25, 0.25, 1e6, ...).
    """
    duration = 90.0 if duration is None else duration
    ts = get_typestore(Stores.ROS2_JAZZY)
    m = _Msgs(ts)
    rec = Recording(ts)
    dt = COMPLEXITY_DT
    n = _n_steps(duration, dt)
    step_ms = int(round(dt * 1000))
    sched = _Schedule(COMPLEXITY_PHASES)
    f_cv, q_cv = van_loan(_cv_a(), COMPLEXITY_Q_CV * _G_VEL, dt)
    l_cv = _sqrt_psd(q_cv)
    f_ca, q_ca = van_loan(_ca_a(), COMPLEXITY_Q_CA * np.diag([0.0, 0.0, 0.0, 0.0, 1.0, 1.0]), dt)
    l_ca = _sqrt_psd(q_ca)
    meas_noise = rng.standard_normal((n, 2)) * COMPLEXITY_SIGMA
    proc_noise = rng.standard_normal((n, 6))
    cov = _fix_cov(COMPLEXITY_SIGMA)
    x = np.array(COMPLEXITY_X0, dtype=float)
    prev_phase: tuple[int, int] | None = None
    for k in range(n):
        t_ms = k * step_ms
        t_ns = T0_NS + t_ms * _NS_PER_MS
        cycle, i, _ = sched.index(t_ms)
        phase = sched.phases[i]
        if phase.model == 'ca':
            if prev_phase != (cycle, i):
                x[4:6] = phase.params
        else:
            x[4:6] = 0.0
        prev_phase = (cycle, i)
        rec.add(
            '/fix',
            'geometry_msgs/msg/PoseWithCovarianceStamped',
            t_ns,
            m.pose_cov_stamped(
                t_ns, 'odom', x[0] + meas_noise[k, 0], x[1] + meas_noise[k, 1], cov
            ),
        )
        _truth_planar_from_velocity(
            rec, m, t_ns, x[0], x[1], x[2], x[3], x[4], x[5], sched.ending_at(t_ms).model
        )
        if phase.model == 'ca':
            x = f_ca @ x + l_ca @ proc_noise[k]
        else:
            x[:4] = f_cv @ x[:4] + l_cv @ proc_noise[k, :4]
    return rec


TWO_SENSORS_MOUNT_YAW = 0.5
TWO_SENSORS_PSI0 = 0.3
TWO_SENSORS_WHEEL_SIGMA = 0.05
TWO_SENSORS_IMU_YAW_SIGMA = 0.01
TWO_SENSORS_GYRO_SIGMA = 0.01
TWO_SENSORS_GPS_SIGMA = 0.5
TWO_SENSORS_PERIODS_MS = {'wheel': 50, 'imu': 20, 'gps': 1000}
# (model, duration ms, (u at start, u at end, yaw rate)); u linear within a phase
TWO_SENSORS_PHASES = (
    _Phase('stopped', 4_000, (0.0, 0.0, 0.0)),
    _Phase('moving', 4_000, (0.0, 1.5, 0.0)),
    _Phase('moving', 10_000, (1.5, 1.5, 0.2)),
    _Phase('moving', 8_000, (1.5, 1.0, -0.3)),
    _Phase('moving', 4_000, (1.0, 0.0, 0.0)),
    _Phase('stopped', 5_000, (0.0, 0.0, 0.3)),  # turns on the spot
    _Phase('moving', 5_000, (0.0, 2.0, 0.1)),
    _Phase('moving', 12_000, (2.0, 2.0, -0.15)),
    _Phase('moving', 4_000, (2.0, 0.0, 0.0)),
    _Phase('stopped', 4_000, (0.0, 0.0, 0.0)),
)


def _unicycle_profile(sched: _Schedule, n_ms: int) -> tuple[Array, Array, Array, Array, Array]:
    """u(t), r(t) on the 1 ms grid and the integrated pose (x, y, psi).

    ``dx = u cos(psi)``, ``dy = u sin(psi)``, ``dpsi = r``: psi exact (r is
    constant within a phase), position by the midpoint rule per 1 ms step.
    Returns arrays of length ``n_ms + 1``: u, r (value on [t, t + 1 ms)),
    x, y, psi.
    """
    t = np.arange(n_ms + 1, dtype=np.int64)
    tau = t % sched.period
    idx = np.searchsorted(sched.starts, tau, side='right') - 1
    starts = sched.starts[idx]
    durs = np.array([p.duration_ms for p in sched.phases], dtype=float)[idx]
    par = np.array([p.params for p in sched.phases], dtype=float)[idx]
    frac = (tau - starts) / durs
    frac_mid = (tau - starts + 0.5) / durs
    u = par[:, 0] + (par[:, 1] - par[:, 0]) * frac
    u_mid = par[:, 0] + (par[:, 1] - par[:, 0]) * frac_mid
    r = par[:, 2]
    dt = 1e-3
    psi = TWO_SENSORS_PSI0 + np.concatenate([[0.0], np.cumsum(r[:-1] * dt)])
    psi_mid = psi[:-1] + 0.5 * r[:-1] * dt
    x = np.concatenate([[0.0], np.cumsum(u_mid[:-1] * np.cos(psi_mid) * dt)])
    y = np.concatenate([[0.0], np.cumsum(u_mid[:-1] * np.sin(psi_mid) * dt)])
    return u, r, x, y, psi


def scenario_two_sensors(rng: np.random.Generator, duration: float | None = None) -> Recording:
    """Ground robot (unicycle) with wheel odometry, a rotated IMU and position fixes.

    ``dx = u cos(psi)``, ``dy = u sin(psi)``, ``dpsi = r`` (no side slip),
    x(0) = y(0) = 0, psi(0) = 0.3. Deterministic 60 s profile (repeated for
    longer durations) of phases with u linear and r constant, including
    three stops (u = 0: model ``stopped``; in the second one the robot turns
    on the spot at r = 0.3); otherwise ``moving``. Default 60 s.

    * ``/wheel/odom`` (Odometry, 20 Hz, odom -> base_link):
      ``twist.linear = (u, 0, 0) + N(0, 0.05^2 I)``, angular 0; twist
      covariance diag (0.0025 x3, 1e6 x3); pose zero (identity orientation),
      pose covariance diag 1e6.
    * ``/imu`` (Imu, 50 Hz, frame ``imu_link``; base_link -> imu_link rpy
      (0, 0, 0.5)): orientation = yaw ``psi + 0.5 + N(0, 0.01^2)``
      (q_body * q_mount), covariance diag 1e-4; angular velocity
      ``(0, 0, r) + N(0, 0.01^2 I)``, covariance diag 1e-4; linear
      acceleration not provided (covariance[0] = -1).
    * ``/gps`` (PointStamped, 1 Hz, frame ``odom``): ``(x, y, 0) + N(0, 0.5^2)``
      on x and y.

    Ground truth at the union of all measurement stamps.
    """
    duration = 60.0 if duration is None else duration
    ts = get_typestore(Stores.ROS2_JAZZY)
    m = _Msgs(ts)
    rec = Recording(ts)
    n_ms = int(round(duration * 1000))
    periods = TWO_SENSORS_PERIODS_MS
    if n_ms < max(periods.values()):
        raise ValueError(f'duration {duration} s too short (need >= 1 s)')
    sched = _Schedule(TWO_SENSORS_PHASES)
    u, r, px, py, psi = _unicycle_profile(sched, n_ms)

    stamps = {name: np.arange(0, n_ms, p, dtype=np.int64) for name, p in periods.items()}
    wheel_noise = rng.standard_normal((len(stamps['wheel']), 3)) * TWO_SENSORS_WHEEL_SIGMA
    imu_yaw_noise = rng.standard_normal(len(stamps['imu'])) * TWO_SENSORS_IMU_YAW_SIGMA
    gyro_noise = rng.standard_normal((len(stamps['imu']), 3)) * TWO_SENSORS_GYRO_SIGMA
    gps_noise = rng.standard_normal((len(stamps['gps']), 2)) * TWO_SENSORS_GPS_SIGMA

    wv = TWO_SENSORS_WHEEL_SIGMA**2
    wheel_twist_cov = np.diag([wv, wv, wv, _BIG, _BIG, _BIG])
    wheel_pose_cov = np.diag([_BIG] * 6)
    imu_ori_cov = np.diag([TWO_SENSORS_IMU_YAW_SIGMA**2] * 3)
    imu_gyro_cov = np.diag([TWO_SENSORS_GYRO_SIGMA**2] * 3)

    # IMU first: at a shared stamp the orientation is then available for the wheel
    for j, t_ms in enumerate(stamps['imu']):
        t_ns = T0_NS + int(t_ms) * _NS_PER_MS
        yaw = psi[t_ms] + TWO_SENSORS_MOUNT_YAW + imu_yaw_noise[j]
        yaw = math.atan2(math.sin(yaw), math.cos(yaw))
        g = gyro_noise[j]
        # a rotation of the sensor about z leaves the z angular rate unchanged
        rec.add(
            '/imu',
            'sensor_msgs/msg/Imu',
            t_ns,
            m.imu(t_ns, 'imu_link', yaw, (g[0], g[1], r[t_ms] + g[2]), imu_ori_cov, imu_gyro_cov),
        )
    for j, t_ms in enumerate(stamps['wheel']):
        t_ns = T0_NS + int(t_ms) * _NS_PER_MS
        nz = wheel_noise[j]
        rec.add(
            '/wheel/odom',
            'nav_msgs/msg/Odometry',
            t_ns,
            m.odometry(
                t_ns,
                'odom',
                'base_link',
                (0.0, 0.0, 0.0),
                None,
                (u[t_ms] + nz[0], nz[1], nz[2]),
                (0.0, 0.0, 0.0),
                wheel_pose_cov,
                wheel_twist_cov,
            ),
        )
    for j, t_ms in enumerate(stamps['gps']):
        t_ns = T0_NS + int(t_ms) * _NS_PER_MS
        rec.add(
            '/gps',
            'geometry_msgs/msg/PointStamped',
            t_ns,
            m.point_stamped(
                t_ns, 'odom', px[t_ms] + gps_noise[j, 0], py[t_ms] + gps_noise[j, 1], 0.0
            ),
        )
    for t_ms in np.unique(np.concatenate(list(stamps.values()))):
        t_ns = T0_NS + int(t_ms) * _NS_PER_MS
        yaw = math.atan2(math.sin(psi[t_ms]), math.cos(psi[t_ms]))
        _truth_planar(
            rec,
            m,
            t_ns,
            px[t_ms],
            py[t_ms],
            yaw,
            u[t_ms],
            r[t_ms],
            sched.ending_at(int(t_ms)).model,
        )
    return rec


UGV_DATUM = (55.6572, 12.2696, 40.0)
"""latitude °, longitude °, altitude m of the ugv scenario's local ENU origin."""
UGV_GYRO_BIAS = 0.02
UGV_GYRO_SIGMA = 0.005
UGV_IMU_YAW_SIGMA = 0.01
UGV_WHEEL_SIGMA = 0.05
UGV_WHEEL_RATE_SIGMA = 0.02
UGV_GNSS_SIGMA = 0.1  # an RTK float solution: slip shows in the fixes within a second
UGV_LEVER_ARM = (0.3, 0.1, 0.5)
UGV_SLIP = 0.5
"""Fraction of the wheel speed lost in a slip episode (the robot moves at (1 - s) of it)."""
UGV_PERIODS_MS = {'imu': 10, 'wheel': 50, 'gnss': 200}
UGV_SLIP_MS = ((8_000, 12_000), (22_000, 25_000))
UGV_NO_FIX_MS = (14_000, 17_000)
"""The GNSS outage: status NO_FIX in the first interval, no messages in the second."""
UGV_SILENT_MS = (17_000, 20_000)
# (model, duration ms, (wheel speed at start, at end, yaw rate))
UGV_PHASES = (
    _Phase('no_slip', 3_000, (0.0, 1.5, 0.0)),
    _Phase('no_slip', 5_000, (1.5, 1.5, 0.25)),
    _Phase('slip', 4_000, (1.5, 1.5, 0.0)),
    _Phase('no_slip', 10_000, (1.5, 1.0, -0.2)),
    _Phase('slip', 3_000, (1.0, 1.0, 0.1)),
    _Phase('no_slip', 5_000, (1.0, 0.0, 0.0)),
)


def _ugv_geodetic(e: float, n: float, u: float) -> tuple[float, float, float]:
    """ENU about UGV_DATUM -> WGS-84 (pymap3d, the estimator's own library)."""
    lat, lon, alt = pymap3d.enu2geodetic(e, n, u, *UGV_DATUM)
    return float(lat), float(lon), float(alt)


def scenario_ugv(rng: np.random.Generator, duration: float | None = None) -> Recording:
    """A skid-steer robot with wheel-slip episodes, a biased gyro and GNSS with an outage (30 s).

    The wheels turn at speed u(t) (phases of ``UGV_PHASES``, u linear, yaw rate r constant in each);
    the robot moves at u in phase ``no_slip`` and at (1 − UGV_SLIP) u in phase ``slip`` (the wheels
    spin: wheel odometry over-reports the speed), heading ψ(0) = 0, x(0) = y(0) = 0.

    * ``/imu`` (Imu, 100 Hz, frame base_link): yaw ψ + N(0, 0.01²), covariance 1e-4; gyro z
      r + 0.02 (bias) + N(0, 0.005²), covariance 2.5e-5.
    * ``/wheel/odom`` (Odometry, 20 Hz, odom -> base_link): twist linear.x = u + N(0, 0.05²), angular.z =
      r + N(0, 0.02²), twist covariance diag(0.0025, 1e6, 1e6, 1e6, 1e6, 4e-4).
    * ``/gnss`` (NavSatFix, 5 Hz, frame gnss): the antenna at UGV_LEVER_ARM in the body frame, ENU about
      UGV_DATUM + N(0, 0.1²) horizontally, to WGS-84; covariance DIAGONAL_KNOWN (0.01, 0.01, 0.04). From
      14 to 17 s the fixes have status NO_FIX, from 17 to 20 s there are none.

    Ground truth (model ``no_slip`` / ``slip``) at every measurement stamp; its twist is the true
    body velocity and yaw rate.
    """
    return _ugv(rng, 30.0 if duration is None else duration)


UGV_MULTIPATH_SIGMA = 1.0
"""ugv_multipath: a standalone receiver's horizontal sigma (m), the one it reports, and its true one outside
the episodes."""
UGV_MULTIPATH_STARTS_MS = (27_000, 40_000, 53_000)
"""ugv_multipath: the starts of the multipath episodes (after the slip episode and the outage)."""
UGV_MULTIPATH_PHASES = (
    _Phase('no_slip', 3_000, (0.0, 1.5, 0.0)),
    _Phase('no_slip', 5_000, (1.5, 1.5, 0.25)),
    _Phase('slip', 4_000, (1.5, 1.5, 0.0)),
    _Phase('no_slip', 10_000, (1.5, 1.0, -0.2)),
    _Phase('no_slip', 8_000, (1.0, 1.5, 0.1)),
    _Phase('no_slip', 14_000, (1.5, 1.5, 0.15)),
    _Phase('no_slip', 22_000, (1.5, 1.0, -0.1)),
)
"""ugv_multipath: the ugv phases with one slip episode (8-12 s), 66 s."""


def multipath_episodes(rng: np.random.Generator) -> list[tuple[int, int, int, float, float]]:
    """The ugv_multipath episodes, drawn from rng: (start ms, ramp ms, hold ms, east m, north m) each,
    an offset of 5-15 m in a uniform direction, built up linearly over 1-2 s and held 5-10 s."""
    out = []
    for start in UGV_MULTIPATH_STARTS_MS:
        size, angle = rng.uniform(5.0, 15.0), rng.uniform(-math.pi, math.pi)
        ramp, hold = int(rng.uniform(1_000, 2_000)), int(rng.uniform(5_000, 10_000))
        out.append((start, ramp, hold, size * math.cos(angle), size * math.sin(angle)))
    return out


def multipath_offset(
    episodes: Sequence[tuple[int, int, int, float, float]], t_ms: int
) -> tuple[float, float]:
    """The (east, north) multipath error of a fix at t_ms: 0 outside the episodes, rising linearly over
    the ramp, then held, then gone."""
    for start, ramp, hold, e, n in episodes:
        if start <= t_ms < start + ramp + hold:
            f = min(1.0, (t_ms - start) / ramp)
            return f * e, f * n
    return 0.0, 0.0


def scenario_ugv_multipath(rng: np.random.Generator, duration: float | None = None) -> Recording:
    """``ugv`` (its gyro bias, wheel slip 8-12 s and GNSS outage 14-20 s; UGV_MULTIPATH_PHASES, 66 s) with a standalone GNSS receiver (sigma 1 m, reported as such)
    and multipath episodes: from each of
    UGV_MULTIPATH_STARTS_MS the fixes are off by an offset of 5-15 m that builds up over 1-2 s and is held
    5-10 s (:func:`multipath_episodes`, drawn first from rng), while the reported covariance stays
    unchanged.  Ground truth as ``ugv``."""
    episodes = multipath_episodes(rng)
    return _ugv(
        rng,
        66.0 if duration is None else duration,
        UGV_MULTIPATH_SIGMA,
        lambda t_ms: multipath_offset(episodes, t_ms),
        UGV_MULTIPATH_PHASES,
    )


def _ugv(
    rng: np.random.Generator,
    duration: float,
    gnss_sigma: float = UGV_GNSS_SIGMA,
    offset: Callable[[int], tuple[float, float]] | None = None,
    phases: Sequence[_Phase] = UGV_PHASES,
) -> Recording:
    """The ugv robot (:func:`scenario_ugv`) with a GNSS horizontal sigma and an error offset(t_ms) added
    to the fixes (east, north)."""
    ts = get_typestore(Stores.ROS2_JAZZY)
    m = _Msgs(ts)
    rec = Recording(ts)
    n_ms = int(round(duration * 1000))
    if n_ms < 1000:
        raise ValueError(f'duration {duration} s too short (need >= 1 s)')
    sched = _Schedule(phases)
    t = np.arange(n_ms + 1, dtype=np.int64)
    tau = t % sched.period
    idx = np.searchsorted(sched.starts, tau, side='right') - 1
    durs = np.array([p.duration_ms for p in sched.phases], dtype=float)[idx]
    par = np.array([p.params for p in sched.phases], dtype=float)[idx]
    slip = np.array([p.model == 'slip' for p in sched.phases])[idx]
    frac = (tau - sched.starts[idx] + 0.5) / durs
    u_wheel = par[:, 0] + (par[:, 1] - par[:, 0]) * frac
    u = np.where(slip, (1.0 - UGV_SLIP) * u_wheel, u_wheel)
    r = par[:, 2]
    dt = 1e-3
    psi = np.concatenate([[0.0], np.cumsum(r[:-1] * dt)])
    psi_mid = psi[:-1] + 0.5 * r[:-1] * dt
    px = np.concatenate([[0.0], np.cumsum(u[:-1] * np.cos(psi_mid) * dt)])
    py = np.concatenate([[0.0], np.cumsum(u[:-1] * np.sin(psi_mid) * dt)])

    stamps = {name: np.arange(0, n_ms, p, dtype=np.int64) for name, p in UGV_PERIODS_MS.items()}
    ori_cov = np.diag([UGV_IMU_YAW_SIGMA**2] * 3)
    gyro_cov = np.diag([UGV_GYRO_SIGMA**2] * 3)
    imu_noise = rng.standard_normal((len(stamps['imu']), 2))
    for j, t_ms in enumerate(stamps['imu']):
        t_ns = T0_NS + int(t_ms) * _NS_PER_MS
        yaw = psi[t_ms] + UGV_IMU_YAW_SIGMA * imu_noise[j, 0]
        yaw = math.atan2(math.sin(yaw), math.cos(yaw))
        wz = r[t_ms] + UGV_GYRO_BIAS + UGV_GYRO_SIGMA * imu_noise[j, 1]
        rec.add(
            '/imu',
            'sensor_msgs/msg/Imu',
            t_ns,
            m.imu(t_ns, 'base_link', yaw, (0.0, 0.0, wz), ori_cov, gyro_cov),
        )
    twist_cov = np.diag([UGV_WHEEL_SIGMA**2, _BIG, _BIG, _BIG, _BIG, UGV_WHEEL_RATE_SIGMA**2])
    wheel_noise = rng.standard_normal((len(stamps['wheel']), 2))
    for j, t_ms in enumerate(stamps['wheel']):
        t_ns = T0_NS + int(t_ms) * _NS_PER_MS
        rec.add(
            '/wheel/odom',
            'nav_msgs/msg/Odometry',
            t_ns,
            m.odometry(
                t_ns,
                'odom',
                'base_link',
                (0.0, 0.0, 0.0),
                None,
                (u_wheel[t_ms] + UGV_WHEEL_SIGMA * wheel_noise[j, 0], 0.0, 0.0),
                (0.0, 0.0, r[t_ms] + UGV_WHEEL_RATE_SIGMA * wheel_noise[j, 1]),
                np.diag([_BIG] * 6),
                twist_cov,
            ),
        )
    gnss_noise = rng.standard_normal((len(stamps['gnss']), 2)) * gnss_sigma
    lx, ly, lz = UGV_LEVER_ARM
    gnss_stamps = []
    for j, t_ms in enumerate(stamps['gnss']):
        if UGV_SILENT_MS[0] <= t_ms < UGV_SILENT_MS[1]:
            continue
        gnss_stamps.append(t_ms)
        t_ns = T0_NS + int(t_ms) * _NS_PER_MS
        c, s_ = math.cos(psi[t_ms]), math.sin(psi[t_ms])
        de, dn = (0.0, 0.0) if offset is None else offset(int(t_ms))
        e = px[t_ms] + c * lx - s_ * ly + gnss_noise[j, 0] + de
        n = py[t_ms] + s_ * lx + c * ly + gnss_noise[j, 1] + dn
        lat, lon, alt = _ugv_geodetic(e, n, lz)
        no_fix = UGV_NO_FIX_MS[0] <= t_ms < UGV_NO_FIX_MS[1]
        cov = np.diag([gnss_sigma**2, gnss_sigma**2, 4 * gnss_sigma**2]).reshape(9)
        rec.add(
            '/gnss',
            'sensor_msgs/msg/NavSatFix',
            t_ns,
            ts.types['sensor_msgs/msg/NavSatFix'](
                header=m.header(t_ns, 'gnss'),
                status=ts.types['sensor_msgs/msg/NavSatStatus'](
                    status=-1 if no_fix else 0, service=1
                ),
                latitude=lat,
                longitude=lon,
                altitude=alt,
                position_covariance=cov,
                position_covariance_type=2,
            ),
        )
    meas = np.unique(
        np.concatenate([stamps['imu'], stamps['wheel'], np.array(gnss_stamps, np.int64)])
    )
    for t_ms in meas:
        t_ns = T0_NS + int(t_ms) * _NS_PER_MS
        yaw = math.atan2(math.sin(psi[t_ms]), math.cos(psi[t_ms]))
        _truth_planar(
            rec,
            m,
            t_ns,
            px[t_ms],
            py[t_ms],
            yaw,
            u[t_ms],
            r[t_ms],
            sched.ending_at(int(t_ms)).model,
        )
    return rec


ScenarioFn = Callable[[np.random.Generator, float | None], Recording]
"""A scenario: ``(rng, duration or None for the default) -> Recording``."""

SCENARIOS: dict[str, ScenarioFn] = {
    'damper': scenario_damper,
    'maneuver': scenario_maneuver,
    'complexity': scenario_complexity,
    'two_sensors': scenario_two_sensors,
    'damper_drift': scenario_damper_drift,
    'ugv': scenario_ugv,
    'ugv_multipath': scenario_ugv_multipath,
}

DEFAULT_DURATIONS: dict[str, float] = {
    'damper': 60.0,
    'maneuver': 120.0,
    'complexity': 90.0,
    'two_sensors': 60.0,
    'damper_drift': 120.0,
    'ugv': 30.0,
    'ugv_multipath': 66.0,
}


# --------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------


def simulate(
    scenario: str, seed: int, output: pathlib.Path, duration: float | None = None
) -> pathlib.Path:
    """Simulate ``scenario`` with ``seed`` and write a rosbag2 (MCAP) bag at ``output``.

    ``duration`` in seconds (``None``: the scenario's default, see
    ``DEFAULT_DURATIONS``). Raises ``ValueError`` for an unknown scenario or
    a bad duration, ``FileExistsError`` if ``output`` exists. Returns the
    bag directory.
    """
    if scenario not in SCENARIOS:
        known = ', '.join(sorted(SCENARIOS))
        raise ValueError(f'unknown scenario {scenario!r}; known scenarios: {known}')
    if duration is not None and not (math.isfinite(duration) and duration > 0.0):
        raise ValueError(f'duration must be a positive number of seconds, got {duration!r}')
    output = pathlib.Path(output)
    if output.exists():
        raise FileExistsError(f'{output} exists already, not overwriting')

    rng = np.random.default_rng(seed)
    rec = SCENARIOS[scenario](rng, duration)

    writer = Writer(output, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    writer.set_custom_data('mm_estimator.scenario', scenario)
    writer.set_custom_data('mm_estimator.seed', str(int(seed)))
    writer.set_custom_data(
        'mm_estimator.duration',
        repr(float(DEFAULT_DURATIONS[scenario] if duration is None else duration)),
    )
    with writer:
        conns = [
            writer.add_connection(topic, msgtype, typestore=rec.typestore)
            for topic, msgtype in rec.topics
        ]
        for t_ns, idx, _, msg in rec.sorted_entries():
            data = rec.typestore.serialize_cdr(msg, rec.topics[idx][1])
            writer.write(conns[idx], t_ns, data)
    return output
