"""sensor_msgs/msg/NavSatFix: local ENU about a datum, covariance by type, no_fix, lever arm, yaw offset,
outages."""

from __future__ import annotations

import math

import numpy as np
import pymap3d
import pytest

from mm_estimator.config.params import ConfigError, parse_config
from mm_estimator.core.nonlinear import lever_arm_quantities
from mm_estimator.estimator.routing import Estimator
from mm_estimator.io.bagio import TYPESTORE
from mm_estimator.io.cdr import decode
from mm_estimator.io.message_types import NAVSAT
from mm_estimator.io.messages import values_getter

T = TYPESTORE.types
DATUM = (55.6572, 12.2696, 40.0)  # somewhere in Denmark


def header(t: float, frame: str = 'gps') -> object:
    sec = int(math.floor(t))
    return T['std_msgs/msg/Header'](
        stamp=T['builtin_interfaces/msg/Time'](sec=sec, nanosec=round((t - sec) * 1e9)),
        frame_id=frame,
    )


def fix(t, enu, cov=(0.25, 0.25, 1.0), cov_type=2, status=0, datum=DATUM):
    lat, lon, alt = pymap3d.enu2geodetic(*enu, *datum)
    C = np.zeros(9)
    if len(cov) == 3:
        C[[0, 4, 8]] = cov
    else:
        C[:] = cov
    return T[NAVSAT](
        header=header(t),
        status=T['sensor_msgs/msg/NavSatStatus'](status=status, service=1),
        latitude=float(lat),
        longitude=float(lon),
        altitude=float(alt),
        position_covariance=C,
        position_covariance_type=cov_type,
    )


def velocity(t, v, var=0.01):
    Tw = T['geometry_msgs/msg/Twist']
    V = T['geometry_msgs/msg/Vector3']
    cov = np.zeros(36)
    cov[[0, 7, 14, 21, 28, 35]] = var
    return T['geometry_msgs/msg/TwistWithCovarianceStamped'](
        header=header(t, 'odom'),
        twist=T['geometry_msgs/msg/TwistWithCovariance'](
            twist=Tw(linear=V(x=v[0], y=v[1], z=0.0), angular=V(x=0.0, y=0.0, z=0.0)),
            covariance=cov,
        ),
    )


def flat_cv(**gnss):
    flat = {
        'state': ['x', 'y', 'z', 'vx', 'vy'],
        'mode': 'static',
        'models': ['cv'],
        'model.cv.kind': 'constant_velocity',
        'model.cv.axes': ['x', 'y', 'z'],
        'model.cv.q': 0.1,
        'model.cv.initial_covariance': [1e4] * 6,
        'measurements': ['gnss'],
        'measurement.gnss.topic': '/fix',
        'measurement.gnss.type': NAVSAT,
        'measurement.gnss.fields': ['position.x', 'position.y', 'position.z'],
        'measurement.gnss.states': ['x', 'y', 'z'],
    }
    flat.update({f'measurement.gnss.{k}': v for k, v in gnss.items()})
    return flat


def readings(est, msgs):
    return [m for msg in msgs for m in est.decode('/fix', msg)]


def test_values_of_objects_equal_raw_decoding():
    rng = np.random.default_rng(3)
    msgs = [
        fix(1.0 + k, rng.normal(size=3) * 100, cov_type=k % 4, status=k % 3 - 1) for k in range(8)
    ]
    get = values_getter(NAVSAT)
    for little in (True, False):
        raws = [bytes(TYPESTORE.serialize_cdr(m, NAVSAT, little_endian=little)) for m in msgs]
        d = decode(NAVSAT, raws)
        for k, m in enumerate(msgs):
            assert d.values[k].tobytes() == get(m).tobytes()


def test_enu_about_the_first_good_fix_or_the_datum():
    est = Estimator(parse_config(flat_cv()))
    ms = readings(
        est,
        [
            fix(1.0, (5.0, 5.0, 5.0), status=-1),  # no fix: neither measured nor the datum
            fix(2.0, (10.0, 20.0, 1.0)),
            fix(3.0, (13.0, 24.0, 0.0)),
        ],
    )
    assert est.counts['gnss'].rejected == {'no_fix': 1}
    assert [m.t_ns for m in ms] == [2_000_000_000, 3_000_000_000]
    np.testing.assert_allclose(ms[0].z, 0.0, atol=1e-9)
    np.testing.assert_allclose(ms[1].z, (3.0, 4.0, -1.0), atol=1e-4)  # tangent planes differ
    est = Estimator(parse_config(flat_cv(datum=list(DATUM))))
    (m,) = readings(est, [fix(2.0, (10.0, 20.0, 1.0))])
    np.testing.assert_allclose(m.z, (10.0, 20.0, 1.0), atol=1e-6)
    np.testing.assert_allclose(m.R, np.diag([0.25, 0.25, 1.0]))


def test_covariance_by_type_and_bad_fixes_counted():
    est = Estimator(parse_config(flat_cv(datum=list(DATUM))))
    full = [1.0, 0.5, 0.1, 0.5, 2.0, 0.2, 0.1, 0.2, 3.0]
    ms = readings(
        est,
        [
            fix(1.0, (0, 0, 0), cov=full, cov_type=3),  # KNOWN
            fix(2.0, (0, 0, 0), cov=full, cov_type=1),  # APPROXIMATED
            fix(3.0, (0, 0, 0), cov=full, cov_type=2),  # DIAGONAL_KNOWN
            fix(4.0, (0, 0, 0), cov=full, cov_type=0),  # UNKNOWN
            fix(5.0, (0, 0, 0), cov=full, cov_type=7),
            fix(6.0, (0, 0, 0), cov=(-1.0, 1.0, 1.0)),
            fix(7.0, (0, 0, 0), status=-2),
        ],
    )
    np.testing.assert_allclose(ms[0].R, np.reshape(full, (3, 3)))
    np.testing.assert_allclose(ms[1].R, np.reshape(full, (3, 3)))
    np.testing.assert_allclose(ms[2].R, np.diag([1.0, 2.0, 3.0]))
    assert len(ms) == 3
    assert est.counts['gnss'].rejected == {'no_covariance': 1, 'bad_covariance': 2, 'no_fix': 1}
    bad = fix(8.0, (0, 0, 0))
    bad.latitude = math.nan
    assert readings(est, [bad]) == []
    bad.latitude = 123.0
    assert readings(est, [bad]) == []
    assert est.counts['gnss'].rejected['not_finite'] == 1
    assert est.counts['gnss'].rejected['absurd_value'] == 1


def test_yaw_offset_rotates_enu_into_the_world_frame():
    # an IMU that reads 0 facing north: the world x axis is north, y is west
    est = Estimator(parse_config(flat_cv(datum=list(DATUM), yaw_offset=math.pi / 2)))
    (m,) = readings(est, [fix(1.0, (3.0, 4.0, 1.0), cov=(1.0, 4.0, 9.0))])
    np.testing.assert_allclose(m.z, (4.0, -3.0, 1.0), atol=1e-6)
    np.testing.assert_allclose(m.R, np.diag([4.0, 1.0, 9.0]), atol=1e-12)


def test_configured_variances_and_misplaced_parameters():
    est = Estimator(
        parse_config(flat_cv(datum=list(DATUM), noise='variances', variances=[1.0, 2.0, 3.0]))
    )
    (m,) = readings(est, [fix(1.0, (1.0, 2.0, 3.0), cov_type=0)])
    np.testing.assert_allclose(m.R, np.diag([1.0, 2.0, 3.0]))
    flat = flat_cv()
    flat['measurement.gnss.type'] = 'geometry_msgs/msg/PointStamped'
    flat['measurement.gnss.fields'] = ['point.x', 'point.y', 'point.z']
    flat['measurement.gnss.lever_arm'] = [1.0, 0.0, 0.0]
    with pytest.raises(ConfigError, match='lever_arm applies to type sensor_msgs/msg/NavSatFix'):
        parse_config(flat)
    with pytest.raises(ConfigError, match='datum'):
        parse_config(flat_cv(datum=[100.0, 0.0, 0.0]))


def unicycle_flat(**gnss):
    flat = {
        'state': ['x', 'y', 'yaw', 'v', 'wz'],
        'mode': 'static',
        'models': ['car'],
        'model.car.kind': 'unicycle',
        'model.car.q': [0.1, 0.1],
        'model.car.initial_covariance': [100.0, 100.0, 10.0, 10.0, 10.0],
        'measurements': ['gnss', 'heading'],
        'measurement.gnss.topic': '/fix',
        'measurement.gnss.type': NAVSAT,
        'measurement.gnss.fields': ['position.x', 'position.y'],
        'measurement.gnss.states': ['x', 'y'],
        'measurement.gnss.datum': list(DATUM),
        'measurement.heading.topic': '/heading',
        'measurement.heading.type': 'geometry_msgs/msg/PoseStamped',
        'measurement.heading.fields': ['pose.orientation.yaw'],
        'measurement.heading.states': ['yaw'],
        'measurement.heading.noise': 'variances',
        'measurement.heading.variances': [1e-6],
    }
    flat.update({f'measurement.gnss.{k}': v for k, v in gnss.items()})
    return flat


def test_lever_arm_quantities_and_their_gradient():
    f = lever_arm_quantities('ax', 'ay', 2, 0.7, -0.3)
    x = np.array([1.0, 2.0, 0.4, 1.0, 0.0])
    for q in ('ax', 'ay'):
        _, g = f[q](x)
        e = np.zeros(5)
        e[2] = 1e-6
        num = (f[q](x + e)[0] - f[q](x - e)[0]) / 2e-6
        assert g[2] == pytest.approx(num, abs=1e-8)
        assert np.count_nonzero(g) == 1
    assert f['ax'](x)[0] == pytest.approx(0.7 * math.cos(0.4) + 0.3 * math.sin(0.4))


def test_lever_arm_with_a_heading_state():
    """The body stands at the origin facing north (yaw π/2); the antenna 1 m ahead and 0.5 m to the left
    is at (−0.5, 1): the fixes there put the body at the origin."""
    cfg = parse_config(unicycle_flat(lever_arm=[1.0, 0.5, 0.2]))
    gnss = cfg.measurements[0]
    assert gnss.states == ('x + antenna_x_gnss', 'y + antenna_y_gnss')
    est = Estimator(cfg)
    Pose = T['geometry_msgs/msg/PoseStamped']
    qz = math.sin(math.pi / 4)
    orient = T['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=qz, w=math.cos(math.pi / 4))
    for k in range(50):
        t = 1.0 + 0.2 * k
        est.handle(
            '/heading',
            Pose(
                header=header(t, 'map'),
                pose=T['geometry_msgs/msg/Pose'](
                    position=T['geometry_msgs/msg/Point'](x=0.0, y=0.0, z=0.0), orientation=orient
                ),
            ),
        )
        est.handle('/fix', fix(t + 0.1, (-0.5, 1.0, 0.2), cov=(1e-4, 1e-4, 1e-4)))
    mean, _ = est.bank.fused()
    np.testing.assert_allclose(mean[:2], 0.0, atol=1e-3)
    assert mean[2] == pytest.approx(math.pi / 2, abs=1e-3)
    # z: the vertical lever arm is subtracted from the fix
    (m,) = est.decode('/fix', fix(20.0, (0.0, 0.0, 0.2)))
    assert m.z.tolist() == pytest.approx([0.0, 0.0], abs=1e-6)


def test_lever_arm_without_a_heading_warns():
    flat = flat_cv(lever_arm=[1.0, 0.0, 0.0])
    cfg = parse_config(flat)
    assert cfg.measurements[0].states == ('x', 'y', 'z')
    assert any('lever_arm' in w for w in Estimator(cfg).warnings)


def test_outage_and_return_of_fixes_keep_the_probabilities():
    """A robot driving at 1 m/s with wheel velocity at 20 Hz and fixes at 5 Hz; the fixes stop for 20 s
    (10 s of status NO_FIX, then 10 s of nothing) and return.  The calm model (the truth's) stays the most
    probable throughout, and the position's error is inside 3 sigma at the first fix back."""
    flat = {
        'state': ['x', 'y', 'vx', 'vy'],
        'mode': 'imm',
        'min_probability': 0.0,
        'mean_sojourn_times': [20.0, 5.0],
        'models': ['calm', 'agile'],
        'model.calm.kind': 'constant_velocity',
        'model.calm.axes': ['x', 'y'],
        'model.calm.q': 0.01,
        'model.agile.kind': 'constant_velocity',
        'model.agile.axes': ['x', 'y'],
        'model.agile.q': 4.0,
        'measurements': ['gnss', 'wheel'],
        'measurement.gnss.topic': '/fix',
        'measurement.gnss.type': NAVSAT,
        'measurement.gnss.fields': ['position.x', 'position.y'],
        'measurement.gnss.states': ['x', 'y'],
        'measurement.gnss.datum': list(DATUM),
        'measurement.wheel.topic': '/vel',
        'measurement.wheel.type': 'geometry_msgs/msg/TwistWithCovarianceStamped',
        'measurement.wheel.fields': ['twist.twist.linear.x', 'twist.twist.linear.y'],
        'measurement.wheel.states': ['vx', 'vy'],
    }
    for m in ('calm', 'agile'):
        flat[f'model.{m}.initial_covariance'] = [100.0, 100.0, 4.0, 4.0]
        flat[f'model.{m}.initialize_from_first_measurement'] = True
    est = Estimator(parse_config(flat))
    rng = np.random.default_rng(7)
    dt = 0.05
    pos = np.zeros(2)
    vel = np.array([1.0, 0.0])
    probs = []  # (t, p_calm, which)
    errors = []
    for k in range(1, 1601):  # 80 s
        t = 10.0 + k * dt
        vel = vel + rng.normal(scale=math.sqrt(0.01 * dt), size=2)
        pos = pos + vel * dt
        out = est.handle('/vel', velocity(t, vel + rng.normal(scale=0.1, size=2)))
        if k % 4 == 0:
            enu = (*(pos + rng.normal(scale=0.5, size=2)), 0.0)
            if 30.0 <= t - 10.0 < 40.0:
                out += est.handle('/fix', fix(t, enu, status=-1))
            elif 40.0 <= t - 10.0 < 50.0:
                pass
            else:
                out += est.handle('/fix', fix(t, enu))
        for p in out:
            probs.append((t - 10.0, p.probabilities[0], p.measurement))
            if p.measurement == 'gnss':
                err = p.mean[:2] - pos
                errors.append((t - 10.0, float(err @ np.linalg.solve(p.covariance[:2, :2], err))))
    assert est.counts['gnss'].rejected == {'no_fix': 50}
    p = np.array([row[1] for row in probs])
    t = np.array([row[0] for row in probs])
    settled = t > 5.0
    assert p[settled].min() > 0.8, p[settled].min()
    after = (t >= 50.0) & (t < 55.0)
    before = (t >= 25.0) & (t < 30.0)
    assert abs(p[after].mean() - p[before].mean()) < 0.1
    first_back = next(e for tt, e in errors if tt >= 50.0)
    assert first_back < 11.8  # chi-square(2) at 0.997
