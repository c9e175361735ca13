"""Replay throughput, side by side in one run (prints ratios; asserts nothing).

1. rosbags' plain read-and-deserialise of the maneuver bag (all its messages, and the /fix topic alone), the
   fastest plain way: ``rosbags.rosbag2.Reader`` + ``Typestore.deserialize_cdr`` with one typestore (AnyReader,
   which builds a typestore from the bag's definitions at every open, is shown too);
2. `replay()` of that bag with J = 3 (without and with writing the output bag);
3. filterpy's MMAEFilterBank of the same three models on the same measurements (arrays extracted
   beforehand, so it is charged for filtering only), and our FilterBank on the same arrays (step + fusion);
4. the bank's cost per measurement for J = 1, 3, 8, 32 (coordinated-turn models of different rates), from a
   fresh bank (the covariance transient included) and in steady state.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from filterpy.kalman import KalmanFilter, MMAEFilterBank  # noqa: E402
from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.rosbag2 import Reader  # noqa: E402

from mm_estimator.config.params import load_config  # noqa: E402
from mm_estimator.core.bank import FilterBank  # noqa: E402
from mm_estimator.core.models import build_model  # noqa: E402
from mm_estimator.io.bagio import TYPESTORE, iter_bag  # noqa: E402
from mm_estimator.offline.replay import replay  # noqa: E402

BAG = ROOT / 'bags' / 'maneuver'
PARAMS = ROOT / 'config' / 'maneuver.yaml'


def best_of(fn, repeat=5):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def read_all(topics=None):
    """rosbags' plain read: Reader + deserialize_cdr (one typestore, its generated code reused)."""
    n = 0
    with Reader(BAG) as reader:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        for conn, _, raw in reader.messages(connections=conns):
            TYPESTORE.deserialize_cdr(raw, conn.msgtype)
            n += 1
    return n


def read_all_anyreader(topics=None):
    n = 0
    with AnyReader([BAG], default_typestore=TYPESTORE) as reader:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        for conn, _, raw in reader.messages(connections=conns):
            reader.deserialize(raw, conn.msgtype)
            n += 1
    return n


def filterpy_bank(cfg, zs, dt, R):
    filters = []
    for m in cfg.models:
        F, Q = m.discretise(dt)
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.F, kf.Q, kf.R = F, Q, R
        kf.H = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
        kf.x = m.initial_state.copy()
        kf.P = m.initial_covariance.copy()
        filters.append(kf)
    bank = MMAEFilterBank(filters, list(cfg.priors), dim_x=4)
    for z in zs:
        bank.predict()
        bank.update(z)


def our_bank(cfg, zs, dt_ns, R):
    """The estimator's FilterBank on the same extracted arrays as filterpy's bank: step + fusion per measurement."""
    bank = FilterBank(cfg.models, np.array(cfg.priors), cfg.state, cfg.mode, cfg.min_probability)
    idx = bank.measurement_indices(('x', 'y'))
    t = 1_000_000_000
    for z in zs:
        t += dt_ns
        bank.step(t, idx, z, R)
        bank.fused()


def bank_cost(J, steps=3000):
    """(us per measurement from a fresh bank, us in steady state, steps that computed the covariance)."""
    rates = np.linspace(-0.5, 0.5, J)
    models = [
        build_model(
            f'ct{j}', 'coordinated_turn', {'axes': ('x', 'y'), 'q': 0.1, 'turn_rate': float(w)}
        )
        for j, w in enumerate(rates)
    ]
    rng = np.random.default_rng(0)
    Z = rng.normal(size=(steps, 2))
    R = np.eye(2)
    computed = []

    def go(bank):
        t = bank.t_ns or 1_000_000_000
        idx = bank.measurement_indices(('x', 'y'))
        for k in range(steps):
            t += 100_000_000
            bank.step(t, idx, Z[k], R)
            bank.fused()
        computed.append(bank.covariance_steps)

    def fresh():
        return FilterBank(models, np.full(J, 1.0 / J), ('x', 'y', 'vx', 'vy'), 'floored', 0.1 / J)

    cold = best_of(lambda: go(fresh()), 3) / steps
    warm_bank = fresh()
    go(warm_bank)
    go(warm_bank)  # converged: the same covariance step after step
    warm = best_of(lambda: go(warm_bank), 3) / steps
    return cold, warm, computed[0]


def main() -> int:
    cfg = load_config(PARAMS)
    fix = [m for _, _, m in iter_bag(BAG, {'/fix': 1})]
    zs = np.array([[m.pose.pose.position.x, m.pose.pose.position.y] for m in fix])
    R = np.array(fix[0].pose.covariance).reshape(6, 6)[:2, :2]
    n_fix = len(fix)
    n_all = read_all()
    t_read_all = best_of(read_all)
    t_read_fix = best_of(lambda: read_all({'/fix'}))
    t_read_any = best_of(read_all_anyreader)
    t_replay = best_of(lambda: replay(BAG, cfg))
    with tempfile.TemporaryDirectory() as tmp:
        t_replay_out = best_of(lambda: replay(BAG, cfg, Path(tmp) / 'out', overwrite=True))
    t_filterpy = best_of(lambda: filterpy_bank(cfg, zs, 0.1, R), 3)
    t_bank = best_of(lambda: our_bank(cfg, zs, 100_000_000, R))

    print(f'maneuver bag: {n_all} messages, {n_fix} measurements on /fix, J = {len(cfg.models)}')
    print(f'{"":44s} {"time":>9s} {"rate":>14s}')
    rows = [
        ('rosbags read+deserialise, whole bag', t_read_all, n_all, 'msg/s'),
        ('  (the same with AnyReader)', t_read_any, n_all, 'msg/s'),
        ('rosbags read+deserialise, /fix only', t_read_fix, n_fix, 'msg/s'),
        ('replay (no output bag)', t_replay, n_fix, 'meas/s'),
        ('replay (writing the output bag)', t_replay_out, n_fix, 'meas/s'),
        ('filterpy MMAEFilterBank (filtering only)', t_filterpy, n_fix, 'meas/s'),
        ('our FilterBank, same arrays (filtering only)', t_bank, n_fix, 'meas/s'),
    ]
    for name, t, n, unit in rows:
        print(f'{name:44s} {t * 1e3:7.1f}ms {n / t:10.0f} {unit}')
    print()
    print(
        f'replay vs filterpy MMAEFilterBank throughput:         {t_filterpy / t_replay:5.1f}x '
        f'(with output bag {t_filterpy / t_replay_out:.1f}x; target >= 10x)'
    )
    print(
        f'filtering only, our bank vs filterpy MMAEFilterBank:   {t_filterpy / t_bank:5.1f}x (the same arrays, '
        'no bag reading on either side)'
    )
    print(
        f'replay time vs rosbags read of the whole bag:           {t_read_all / t_replay:5.2f} '
        f'(with output bag {t_read_all / t_replay_out:.2f}; target >= 0.5)'
    )
    print(
        f'replay rate vs rosbags read rate of the measured topic: {(n_fix / t_replay) / (n_fix / t_read_fix):5.2f}'
    )
    print()
    print(
        'bank cost per measurement (predict + update + probabilities + fuse), coordinated-turn models, 3000 steps:'
    )
    for J in (1, 3, 8, 32):
        cold, warm, computed = bank_cost(J)
        print(
            f'  J = {J:2d}: {cold * 1e6:7.1f} us from a fresh bank ({computed} steps computed the covariance), '
            f'{warm * 1e6:6.1f} us in steady state'
        )
    return 0


if __name__ == '__main__':
    sys.exit(main())
