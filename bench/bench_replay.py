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
from mm_estimator.core.kinds import build_model  # noqa: E402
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


def bank_cost(J, steps=3000, in_place=False):
    """us per measurement (step + fusion), coordinated-turn models, stamps 1 ms ± 5 % (every dt new);
    ``in_place``: FilterBank.update (the outputs in the bank's own buffers) instead of step."""
    rates = np.linspace(-0.5, 0.5, J)
    models = [
        build_model(
            f'ct{j}', 'coordinated_turn', {'axes': ('x', 'y'), 'q': 0.1, 'turn_rate': float(w)}
        )
        for j, w in enumerate(rates)
    ]
    rng = np.random.default_rng(0)
    Z = rng.normal(size=(steps, 2))
    dts = (1_000_000 * (1.0 + 0.05 * rng.uniform(-1, 1, steps))).astype(np.int64).tolist()
    R = np.eye(2)

    def go():
        bank = FilterBank(models, np.full(J, 1.0 / J), ('x', 'y', 'vx', 'vy'), 'floored', 0.1 / J)
        t = 1_000_000_000
        idx = bank.measurement_indices(('x', 'y'))
        step = bank.update if in_place else bank.step
        for k in range(steps):
            t += dts[k]
            step(t, idx, Z[k], R)
            bank.fused()

    return best_of(go, 5) / steps


def jittered_bag(path, n=20_000, dt=0.01, jitter=0.05, seed=3):
    """n position fixes (PoseWithCovarianceStamped on /fix), dt ± jitter, a turning target."""
    from mm_estimator.io.bagio import BagWriter

    rng = np.random.default_rng(seed)
    T = TYPESTORE.types
    stamps = 1_700_000_000_000_000_000 + np.cumsum(
        (dt * 1e9 * (1.0 + jitter * rng.uniform(-1, 1, n))).astype(np.int64)
    )
    heading = np.cumsum(rng.normal(scale=0.002, size=n))
    xy = np.cumsum(np.stack([np.cos(heading), np.sin(heading)], 1) * 5.0 * dt, axis=0)
    xy += rng.normal(scale=0.5, size=(n, 2))
    cov = np.zeros(36)
    cov[0] = cov[7] = 0.25
    cov[14] = cov[21] = cov[28] = cov[35] = 1e3
    with BagWriter(path, {'/fix': 'geometry_msgs/msg/PoseWithCovarianceStamped'}) as w:
        for t, (x, y) in zip(stamps.tolist(), xy.tolist()):
            msg = T['geometry_msgs/msg/PoseWithCovarianceStamped'](
                header=T['std_msgs/msg/Header'](
                    stamp=T['builtin_interfaces/msg/Time'](
                        sec=t // 1_000_000_000, nanosec=t % 1_000_000_000
                    ),
                    frame_id='odom',
                ),
                pose=T['geometry_msgs/msg/PoseWithCovariance'](
                    pose=T['geometry_msgs/msg/Pose'](
                        position=T['geometry_msgs/msg/Point'](x=x, y=y, z=0.0),
                        orientation=T['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0, w=1.0),
                    ),
                    covariance=cov,
                ),
            )
            w.write('/fix', t, msg)
    return n


def filterpy_replay(cfg, bag):
    """rosbags reading + filterpy's MMAEFilterBank, closed-form F and Q for each measurement's dt."""
    filters = []
    for m in cfg.models:
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.H = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
        kf.x = m.initial_state.copy()
        kf.P = m.initial_covariance.copy()
        filters.append(kf)
    bank = MMAEFilterBank(filters, list(cfg.priors), dim_x=4)
    last = None
    with Reader(bag) as reader:
        for conn, _, raw in reader.messages(connections=reader.connections):
            msg = TYPESTORE.deserialize_cdr(raw, conn.msgtype)
            st = msg.header.stamp
            t = st.sec * 1_000_000_000 + st.nanosec
            z = np.array([msg.pose.pose.position.x, msg.pose.pose.position.y])
            R = np.array(msg.pose.covariance).reshape(6, 6)[:2, :2]
            if last is not None:
                for m, kf in zip(cfg.models, filters):
                    kf.F, kf.Q = m.discretise((t - last) * 1e-9)
                bank.predict()
            for kf in filters:
                kf.R = R
            bank.update(z)
            last = t


def jittered_rows(tmp):
    """The main workload: 20k fixes with ±5 % jitter, J = 3 (maneuver models), floored."""
    cfg = load_config(PARAMS)
    bag = Path(tmp) / 'jittered'
    n = jittered_bag(bag)
    global BAG
    old, BAG = BAG, bag
    t_read = best_of(read_all, 3)
    BAG = old
    t_replay = best_of(lambda: replay(bag, cfg, keep=False), 3)
    t_out = best_of(lambda: replay(bag, cfg, Path(tmp) / 'jout', overwrite=True, keep=False), 3)
    t_fp = best_of(lambda: filterpy_replay(cfg, bag), 1)
    return n, t_read, t_replay, t_out, t_fp


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        n, t_read, t_replay, t_out, t_fp = jittered_rows(tmp)
    print(f'jittered bag: {n} PoseWithCovarianceStamped fixes, dt 10 ms ± 5 %, J = 3, floored')
    rows = [
        ('rosbags read+deserialise', t_read),
        ('replay (no output bag)', t_replay),
        ('replay (writing the output bag)', t_out),
        ('rosbags + filterpy MMAEFilterBank', t_fp),
    ]
    for name, t in rows:
        print(f'  {name:40s} {t * 1e3:8.1f} ms {n / t:10.0f} meas/s')
    print(
        f'  replay vs filterpy: {t_fp / t_replay:5.1f}x without output (target >= 30x), '
        f'{t_fp / t_out:5.1f}x with the output bag (target >= 15x); '
        f'replay / rosbags read time: {t_replay / t_read:.2f} (target <= 1)'
    )
    cfg = load_config(PARAMS)
    n_fix = sum(1 for _ in iter_bag(BAG, {'/fix': 1}))
    t_read_all = best_of(read_all)
    t_r = best_of(lambda: replay(BAG, cfg))
    with tempfile.TemporaryDirectory() as tmp:
        t_ro = best_of(lambda: replay(BAG, cfg, Path(tmp) / 'out', overwrite=True))
    print(f'maneuver bag (regular stamps): {n_fix} fixes, J = {len(cfg.models)}')
    print(
        f'  rosbags read+deserialise (whole bag) {t_read_all * 1e3:6.1f} ms, replay {t_r * 1e3:6.1f} ms, '
        f'with output {t_ro * 1e3:6.1f} ms'
    )
    print()
    print(
        'bank step + fused() per measurement from Python, coordinated-turn models, stamps 1 ms ± 5 % '
        '(targets: J = 3 <= 5 us, J = 8 <= 10 us):'
    )
    for J in (1, 3, 8, 32):
        print(
            f'  J = {J:2d}: update (in place) {bank_cost(J, in_place=True) * 1e6:6.1f} us, '
            f'step (arrays of its own) {bank_cost(J) * 1e6:6.1f} us'
        )
    return 0


if __name__ == '__main__':
    sys.exit(main())
