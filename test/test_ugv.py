"""The ugv scenario (bags/ugv, config/ugv.yaml): a skid-steer robot with wheel-slip episodes, a biased
gyro at 100 Hz, wheel odometry at 20 Hz, GNSS (NavSatFix) at 5 Hz with an outage.  The slip episodes
are detected, the gyro bias is estimated, and the pose's NEES at the fixes is inside its interval."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from mm_estimator.config.params import load_config, load_params_file, parse_config
from mm_estimator.io.bagio import iter_bag
from mm_estimator.offline import simulate as sim
from mm_estimator.offline.replay import process_bag

ROOT = Path(__file__).resolve().parents[1]
BAG = ROOT / 'bags' / 'ugv'


@pytest.fixture(scope='module')
def run():
    cfg = load_config(ROOT / 'config' / 'ugv.yaml')
    est, steps = process_bag(BAG, cfg)
    last = {}
    for p in steps:
        last[p.stamp_ns] = p
    assert est.corrupt == 0
    truth = {}
    for _, _, msg in iter_bag(BAG, {'/ground_truth': 'nav_msgs/msg/Odometry'}):
        t = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        q = msg.pose.pose.orientation
        truth[t] = (msg.pose.pose.position.x, msg.pose.pose.position.y, 2 * math.atan2(q.z, q.w))
    return cfg, est, last, truth


def seconds(t_ns: int) -> float:
    return (t_ns - sim.T0_NS) * 1e-9


def slipping(tau: float) -> bool:
    return any(a <= tau * 1000 < b for a, b in sim.UGV_SLIP_MS)


def test_every_message_used_but_the_no_fix_ones(run):
    _, est, _, _ = run
    counts = {k: (c.processed, dict(c.rejected)) for k, c in est.counts.items()}
    assert counts == {
        'wheel_speed': (600, {}),
        'wheel_yaw_rate': (600, {}),
        'imu_yaw': (3000, {}),
        'gyro': (3000, {}),
        'gnss': (120, {'no_fix': 15}),
    }


def test_slip_episodes_are_detected(run):
    cfg, _, last, _ = run
    slip = cfg.model_names.index('slip')
    stamps = sorted(last)
    tau = np.array([seconds(t) for t in stamps])
    p = np.array([last[t].probabilities[slip] for t in stamps])
    inside = np.array([slipping(x) for x in tau])
    for a, b in sim.UGV_SLIP_MS:
        episode = (tau * 1000 >= a) & (tau * 1000 < b)
        assert p[episode].max() > 0.9  # detected in each episode
        first = tau[episode][np.argmax(p[episode] > 0.5)]
        assert first - a / 1000 < 2.5  # within 2.5 s of its start
    assert p[inside].mean() > 0.3
    assert p[~inside].mean() < 0.1
    # and the slip model's wheel_slip state is about half the wheel speed then
    ws = cfg.state.index('wheel_slip')
    k = stamps.index(min(stamps, key=lambda t: abs(seconds(t) - 11.5)))
    est_slip = last[stamps[k]].mean[ws] / last[stamps[k]].probabilities[slip]
    assert est_slip == pytest.approx(0.75, abs=0.25)


def test_gyro_bias_is_estimated(run):
    cfg, _, last, _ = run
    b = cfg.state.index('gyro_bias_z')
    final = last[max(last)]
    sd = math.sqrt(final.covariance[b, b])
    assert abs(final.mean[b] - sim.UGV_GYRO_BIAS) < 3 * sd
    assert sd < 0.005


def test_pose_nees_at_the_fixes_is_inside_its_interval(run):
    cfg, _, last, truth = run
    idx = [cfg.state.index(s) for s in ('x', 'y', 'yaw')]
    nees = []
    for t, p in last.items():
        if p.measurement != 'gnss':
            continue
        e = p.mean[idx] - np.array(truth[t])
        e[2] = (e[2] + math.pi) % (2 * math.pi) - math.pi
        nees.append(float(e @ np.linalg.solve(p.covariance[np.ix_(idx, idx)], e)))
    N = len(nees)
    assert N == 120
    lo, hi = stats.chi2.ppf([0.025, 0.975], 3 * N) / N
    assert lo < np.mean(nees) < hi, (np.mean(nees), lo, hi)


def test_the_readme_worked_configuration_is_the_bundled_one(tmp_path):
    """README 'Using it on a robot': its wheel odometry + IMU + GNSS block parses, and equals
    config/ugv.yaml but for the initial states and covariances."""
    text = (ROOT / 'README.md').read_text()
    head = text.index('**A worked configuration: wheel odometry + IMU + GNSS**')
    start = text.index('```yaml\n', head) + len('```yaml\n')
    block = text[start : text.index('```', start)]
    path = tmp_path / 'readme.yaml'
    path.write_text(block)
    readme = load_params_file(path)
    bundled = load_params_file(ROOT / 'config' / 'ugv.yaml')
    parse_config(readme)
    dropped = ('initial_state', 'initial_covariance', 'frame_id')
    keep = {
        k: v for k, v in bundled.items() if not k.endswith(dropped) and not k.startswith('output.')
    }
    assert {k: v for k, v in readme.items() if not k.endswith(dropped)} == keep
