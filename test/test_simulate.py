"""Tests of mm_estimator.offline.simulate: bag format, determinism and physics of each scenario."""

from __future__ import annotations

import collections
import math
import pathlib
import sys
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

try:
    from mm_estimator.offline import simulate as sim
except ImportError:  # running from a source checkout without the package installed
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
    from mm_estimator.offline import simulate as sim

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
MEASUREMENT_TOPICS = {
    'damper': ['/damper/position'],
    'damper_drift': ['/damper/position'],
    'maneuver': ['/fix'],
    'complexity': ['/fix'],
    'two_sensors': ['/wheel/odom', '/imu', '/gps'],
    'ugv': ['/wheel/odom', '/imu', '/gnss'],
    'ugv_multipath': ['/wheel/odom', '/imu', '/gnss'],
}


class Bag:
    """A bag read back: per topic, lists of log times, messages and raw bytes."""

    def __init__(self, path: pathlib.Path) -> None:
        self.path = path
        self.t: dict[str, list[int]] = collections.defaultdict(list)
        self.msgs: dict[str, list[Any]] = collections.defaultdict(list)
        self.raw: list[tuple[str, int, bytes]] = []
        with AnyReader([path], default_typestore=TYPESTORE) as reader:
            for conn, t, raw in reader.messages():
                self.t[conn.topic].append(t)
                self.msgs[conn.topic].append(reader.deserialize(raw, conn.msgtype))
                self.raw.append((conn.topic, t, bytes(raw)))

    def stamps(self, topic: str) -> np.ndarray:
        return np.array(self.t[topic], dtype=np.int64)


def _yaw(q: Any) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _truth_arrays(bag: Bag) -> dict[str, np.ndarray]:
    """Ground truth as arrays; world velocity = R(yaw) * body twist."""
    gt = bag.msgs['/ground_truth']
    yaw = np.array([_yaw(m.pose.pose.orientation) for m in gt])
    bx = np.array([m.twist.twist.linear.x for m in gt])
    by = np.array([m.twist.twist.linear.y for m in gt])
    return {
        't': (bag.stamps('/ground_truth') - sim.T0_NS) * 1e-9,
        'x': np.array([m.pose.pose.position.x for m in gt]),
        'y': np.array([m.pose.pose.position.y for m in gt]),
        'yaw': yaw,
        'bx': bx,
        'by': by,
        'vx': np.cos(yaw) * bx - np.sin(yaw) * by,
        'vy': np.sin(yaw) * bx + np.cos(yaw) * by,
        'wz': np.array([m.twist.twist.angular.z for m in gt]),
        'model': np.array([m.data for m in bag.msgs['/ground_truth/model']]),
    }


def _assert_std(residual: np.ndarray, sigma: float) -> None:
    """Sample std within 10% of sigma (wider, 4 standard errors, for small samples)."""
    residual = np.asarray(residual, dtype=float).ravel()
    tol = max(0.10, 4.0 / math.sqrt(2.0 * residual.size))
    assert abs(residual.mean()) < 4.0 * sigma / math.sqrt(residual.size)
    assert abs(residual.std() / sigma - 1.0) < tol, (residual.std(), sigma, tol)


def _neg_log_likelihood(e: np.ndarray, q: np.ndarray) -> float:
    """-2 log-likelihood (up to a constant) of zero-mean residuals e with covariance q."""
    return float(
        np.einsum('ki,ij,kj->', e, np.linalg.inv(q), e) + len(e) * np.linalg.slogdet(q)[1]
    )


@pytest.fixture(scope='module')
def bags(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Bag]:
    root = tmp_path_factory.mktemp('bags')
    return {name: Bag(sim.simulate(name, 1, root / name)) for name in sim.SCENARIOS}


# ---------------------------------------------------------------- API / format


def test_scenario_names() -> None:
    assert set(sim.SCENARIOS) == {
        'damper',
        'maneuver',
        'complexity',
        'two_sensors',
        'damper_drift',
        'ugv',
        'ugv_multipath',
    }


@pytest.mark.parametrize('scenario', ['damper', 'two_sensors'])
def test_deterministic(tmp_path: pathlib.Path, scenario: str) -> None:
    a = Bag(sim.simulate(scenario, 7, tmp_path / 'a', duration=5.0))
    b = Bag(sim.simulate(scenario, 7, tmp_path / 'b', duration=5.0))
    c = Bag(sim.simulate(scenario, 8, tmp_path / 'c', duration=5.0))
    assert a.raw == b.raw
    assert [r[:2] for r in a.raw] == [r[:2] for r in c.raw]
    assert a.raw != c.raw


def test_unknown_scenario(tmp_path: pathlib.Path) -> None:
    with pytest.raises(ValueError, match='damper.*maneuver|known'):
        sim.simulate('nonsense', 1, tmp_path / 'x')
    assert not (tmp_path / 'x').exists()


def test_output_exists(tmp_path: pathlib.Path) -> None:
    out = tmp_path / 'exists'
    out.mkdir()
    with pytest.raises(FileExistsError):
        sim.simulate('damper', 1, out, duration=1.0)


def test_cli(tmp_path: pathlib.Path) -> None:
    import argparse

    from mm_estimator.cli import simulate as sim_cli

    parser = argparse.ArgumentParser()
    sim_cli.add_arguments(parser)
    args = parser.parse_args(
        ['complexity', '--seed', '3', '--output', str(tmp_path / 'b'), '--duration', '2.0']
    )
    assert sim_cli.main(args) == 0
    assert len(Bag(tmp_path / 'b').t['/fix']) == 20
    assert sim_cli.main(args) == 1  # exists now


@pytest.mark.parametrize('scenario', list(sim.SCENARIOS))
def test_bag_format(bags: dict[str, Bag], scenario: str) -> None:
    bag = bags[scenario]
    size = sum(f.stat().st_size for f in bag.path.iterdir())
    assert size <= 2_000_000
    # file order == stamp order, log time == header stamp, first stamp = T0
    with open(bag.path / f'{bag.path.name}.mcap', 'rb') as f:
        times = [msg.log_time for _, _, msg in make_reader(f).iter_messages(log_time_order=False)]
    assert times == sorted(times)
    assert times[0] == sim.T0_NS
    for topic, msgs in bag.msgs.items():
        for t, m in zip(bag.t[topic], msgs):
            if hasattr(m, 'header'):
                assert m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec == t
    # ground truth (pose + model) at every measurement stamp
    gt = set(bag.t['/ground_truth'])
    assert bag.t['/ground_truth'] == bag.t['/ground_truth/model']
    meas = set()
    for topic in MEASUREMENT_TOPICS[scenario]:
        meas |= set(bag.t[topic])
    assert meas == gt
    for m in bag.msgs['/ground_truth']:
        assert m.header.frame_id == 'odom' and m.child_frame_id == 'base_link'


# ---------------------------------------------------------------- physics


def test_damper(bags: dict[str, Bag]) -> None:
    bag = bags['damper']
    tr = _truth_arrays(bag)
    z = np.array([m.point.x for m in bag.msgs['/damper/position']])
    assert all(m.header.frame_id == 'odom' for m in bag.msgs['/damper/position'])
    _assert_std(z - tr['x'], sim.DAMPER_SIGMA)
    assert set(tr['model']) == {'brand_b'}
    assert np.allclose(tr['yaw'], 0.0) and np.allclose(tr['by'], 0.0)
    assert np.allclose(np.diff(tr['t']), 0.05)
    assert tr['x'].std() > 0.15  # clearly excited
    # the brand whose exact transition best predicts the truth is brand_b
    x = np.stack([tr['x'], tr['bx']], axis=1)
    sse: dict[str, float] = {}
    for brand, c in sim.DAMPER_BRANDS.items():
        f, q = sim.van_loan(sim.damper_a(c), np.diag([0.0, sim.DAMPER_Q]), 0.05)
        e = x[1:] - x[:-1] @ f.T
        sse[brand] = _neg_log_likelihood(e, q)
    assert min(sse, key=sse.get) == 'brand_b'
    # and the innovations have the discretised covariance
    f, q = sim.van_loan(sim.damper_a(1.2), np.diag([0.0, sim.DAMPER_Q]), 0.05)
    e = x[1:] - x[:-1] @ f.T
    _assert_std(e[:, 1], math.sqrt(q[1, 1]))


def test_damper_drift(bags: dict[str, Bag]) -> None:
    bag = bags['damper_drift']
    tr = _truth_arrays(bag)
    c = np.array([m.data for m in bag.msgs['/ground_truth/damping']])
    assert bag.t['/ground_truth/damping'] == bag.t['/ground_truth']
    assert set(tr['model']) == {'drifting'}
    assert c[0] == pytest.approx(0.8) and c[-1] == pytest.approx(2.0, abs=1e-3)
    assert np.all(np.diff(c) > 0.0)
    assert np.allclose(c, sim.drift_damping(tr['t']))
    z = np.array([m.point.x for m in bag.msgs['/damper/position']])
    _assert_std(z - tr['x'], sim.DAMPER_SIGMA)
    # the damping that best explains the first 40 s (true c 0.8..1.1) is lower than
    # the one for the last 40 s (true c 1.85..2.0)
    x = np.stack([tr['x'], tr['bx']], axis=1)

    def best_c(sl: slice) -> float:
        grid = np.linspace(0.4, 3.0, 27)
        cost = []
        for cc in grid:
            f, q = sim.van_loan(sim.damper_a(cc), np.diag([0.0, 1.0]), 0.05)
            e = x[1:][sl] - x[:-1][sl] @ f.T
            cost.append(_neg_log_likelihood(e, q))
        return float(grid[int(np.argmin(cost))])

    early, late = best_c(slice(0, 800)), best_c(slice(1600, None))
    assert early < 1.4 < late, (early, late)


def _phase_windows(t: np.ndarray, model: np.ndarray) -> list[tuple[str, int, int]]:
    """(model, first index, last index) of each run of the ground-truth model label."""
    runs = []
    start = 0
    for i in range(1, len(model) + 1):
        if i == len(model) or model[i] != model[start]:
            runs.append((str(model[start]), start, i - 1))
            start = i
    # label at a stamp refers to the interval ending there: the run starts one stamp earlier
    return [(mdl, max(a - 1, 0), b) for mdl, a, b in runs]


def test_maneuver(bags: dict[str, Bag]) -> None:
    bag = bags['maneuver']
    tr = _truth_arrays(bag)
    fixes = bag.msgs['/fix']
    zx = np.array([m.pose.pose.position.x for m in fixes])
    zy = np.array([m.pose.pose.position.y for m in fixes])
    _assert_std(zx - tr['x'], sim.MANEUVER_SIGMA)
    _assert_std(zy - tr['y'], sim.MANEUVER_SIGMA)
    cov = np.array(fixes[0].pose.covariance).reshape(6, 6)
    assert (
        cov[0, 0] == sim.MANEUVER_SIGMA**2
        and cov[1, 1] == sim.MANEUVER_SIGMA**2
        and np.all(np.diag(cov)[2:] >= 1e5)
    )
    assert np.count_nonzero(cov - np.diag(np.diag(cov))) == 0
    assert np.allclose(tr['by'], 0.0, atol=1e-9)  # body frame: all velocity along x
    speed = np.hypot(tr['vx'], tr['vy'])
    assert 7.0 < speed.min() and speed.max() < 13.0
    # rotating the body twist back reproduces the motion of the position
    dt = np.diff(tr['t'])
    vx_mid = 0.5 * (tr['vx'][1:] + tr['vx'][:-1])
    assert np.abs(np.diff(tr['x']) / dt - vx_mid).max() < 0.2
    heading = np.unwrap(tr['yaw'])
    windows = _phase_windows(tr['t'], tr['model'])
    assert [w[0] for w in windows[:6]] == ['cv', 'ct_left', 'cv', 'ct_right', 'cv', 'ct_left']
    expected = {'cv': 0.0, 'ct_left': 0.3, 'ct_right': -0.3}
    for mdl, a, b in windows:
        duration = tr['t'][b] - tr['t'][a]
        change = heading[b] - heading[a]
        assert change == pytest.approx(expected[mdl] * duration, abs=0.3), (mdl, a, b)
        if mdl != 'cv':
            assert duration == pytest.approx(8.0)
            assert np.allclose(tr['wz'][a:b], expected[mdl])


def test_complexity(bags: dict[str, Bag]) -> None:
    bag = bags['complexity']
    tr = _truth_arrays(bag)
    fixes = bag.msgs['/fix']
    zx = np.array([m.pose.pose.position.x for m in fixes])
    zy = np.array([m.pose.pose.position.y for m in fixes])
    _assert_std(zx - tr['x'], 0.5)
    _assert_std(zy - tr['y'], 0.5)
    assert fixes[0].pose.covariance[0] == 0.25 and fixes[0].pose.covariance[7] == 0.25
    windows = _phase_windows(tr['t'], tr['model'])
    assert [w[0] for w in windows] == ['cv', 'ca', 'cv', 'ca', 'cv', 'ca', 'cv']
    nominal = iter([p.params for p in sim.COMPLEXITY_PHASES if p.model == 'ca'])
    for mdl, a, b in windows:
        dv = np.array([tr['vx'][b] - tr['vx'][a], tr['vy'][b] - tr['vy'][a]])
        if mdl == 'ca':
            expected = np.array(next(nominal)) * (tr['t'][b] - tr['t'][a])
            assert np.abs(dv - expected).max() < 2.5, (dv, expected)
        else:
            assert np.abs(dv).max() < 2.0, dv


def test_two_sensors(bags: dict[str, Bag]) -> None:
    bag = bags['two_sensors']
    tr = _truth_arrays(bag)
    index = {t: i for i, t in enumerate(bag.t['/ground_truth'])}
    assert len(bag.t['/wheel/odom']) == 1200 and len(bag.t['/imu']) == 3000
    assert len(bag.t['/gps']) == 60
    # at a shared stamp the IMU (orientation source) comes before the wheel odometry
    with open(bag.path / 'two_sensors.mcap', 'rb') as f:
        first = [
            ch.topic
            for _, ch, msg in make_reader(f).iter_messages(log_time_order=False)
            if msg.log_time == sim.T0_NS
        ]
    assert first.index('/imu') < first.index('/wheel/odom')
    # IMU: yaw - mounting yaw = heading; gyro z = yaw rate
    imu_idx = np.array([index[t] for t in bag.t['/imu']])
    imu = bag.msgs['/imu']
    assert all(m.header.frame_id == 'imu_link' for m in imu)
    yaw_err = np.array(
        [
            math.remainder(_yaw(m.orientation) - 0.5 - tr['yaw'][i], math.tau)
            for m, i in zip(imu, imu_idx)
        ]
    )
    _assert_std(yaw_err, 0.01)
    _assert_std(np.array([m.angular_velocity.z for m in imu]) - tr['wz'][imu_idx], 0.01)
    assert imu[0].linear_acceleration_covariance[0] == -1.0
    assert np.allclose(imu[0].orientation_covariance, np.diag([1e-4] * 3).ravel())
    # wheel odometry: body-frame velocity (u, 0, 0)
    w_idx = np.array([index[t] for t in bag.t['/wheel/odom']])
    wheel = bag.msgs['/wheel/odom']
    assert all(m.child_frame_id == 'base_link' for m in wheel)
    _assert_std(np.array([m.twist.twist.linear.x for m in wheel]) - tr['bx'][w_idx], 0.05)
    _assert_std(np.array([m.twist.twist.linear.y for m in wheel]), 0.05)
    _assert_std(np.array([m.twist.twist.linear.z for m in wheel]), 0.05)
    tcov = np.array(wheel[0].twist.covariance).reshape(6, 6)
    assert np.allclose(np.diag(tcov)[:3], 0.0025) and np.all(np.diag(tcov)[3:] >= 1e5)
    # gps
    g_idx = np.array([index[t] for t in bag.t['/gps']])
    gps = bag.msgs['/gps']
    _assert_std(
        np.array([[m.point.x, m.point.y] for m in gps])
        - np.stack([tr['x'][g_idx], tr['y'][g_idx]], axis=1),
        0.5,
    )
    # no side slip, forward speed >= 0, motion consistent with heading
    assert np.allclose(tr['by'], 0.0) and tr['bx'].min() >= 0.0
    dt = np.diff(tr['t'])
    ym = tr['yaw'][:-1] + 0.5 * np.diff(np.unwrap(tr['yaw']))
    dx, dy = np.diff(tr['x']) / dt, np.diff(tr['y']) / dt
    assert np.abs(-np.sin(ym) * dx + np.cos(ym) * dy).max() < 1e-3  # lateral velocity
    # model label: stopped <=> u = 0 (up to the label convention at phase boundaries)
    stopped = tr['model'] == 'stopped'
    assert set(tr['model']) == {'moving', 'stopped'}
    assert np.all(tr['bx'][stopped] == 0.0)
    moving_inner = (tr['model'] == 'moving') & (tr['bx'] > 0.0)
    assert moving_inner.sum() >= (tr['model'] == 'moving').sum() - 6
    assert 0.15 < stopped.mean() < 0.3
    assert tr['model'][0] == 'stopped' and tr['model'][-1] == 'stopped'
    # while stopped the position does not change
    assert np.ptp(tr['x'][stopped & (tr['t'] < 4.0)]) == 0.0
