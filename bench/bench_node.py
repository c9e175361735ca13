"""Live node throughput, loss, latency and CPU: a publisher process at 1, 2, 5, 10 kHz into the node.

For J = 3 (cv + coordinated turns at +-0.3 rad/s) and J = 8 (cv + seven turn rates), and for a
null-callback node (same executor, same QoS, the callback only counts), a publisher process sends
geometry_msgs/msg/PointStamped for a few seconds at each rate.  Reported per run:

* sent, received and processed by the node (its /diagnostics counters), lost = sent - received;
* throughput = processed / publishing time, and its share of the null node's throughput at that rate;
* latency publish -> receipt of the node's odometry output here (p50, p99): the publisher records the
  send time (CLOCK_MONOTONIC, shared by the processes) of every sequence number, the header stamp
  encodes the sequence number, and this process matches the outputs' stamps to it;
* CPU of the node process over the publishing window (utime + stime from /proc/<pid>/stat), and of
  the publisher and of this (observing) process: the three share the machine's cores.

A relay node (same executor, QoS and four output publishers, no estimation: each message is answered
with four fixed serialised outputs, the odometry carrying its stamp, each published only while it has a
matched subscription, as the node does) gives the latency floor of this set-up: what DDS, the executor
and the three processes cost without the estimator.

The publisher paces its sends by sleeping until each message is due (no busy-wait, so it does not
hold a core); when it falls behind, the messages already due go out in a burst.

Subscriptions use the node's defaults (best effort, SensorDataQoS depth 5), as on a robot.  Prints a
table, asserts nothing; about 2 minutes.  Run: ``python bench/bench_node.py [--seconds 3]``.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from array import array
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TOPIC = '/bench/fix'
NAMESPACE = '/bench'
BASE_NS = 1_000_000_000_000  # header stamp of sequence 0 (1000 s)
RATES = [1000, 2000, 5000, 10000]  # set by --rates
JITTER = {'us': 50}  # header stamps 1 ms +- up to this apart (seeded), set by --jitter-us


QOS = {'reliability': 'best_effort'}  # set by --qos
SAVE = {'dir': ''}  # set by --save-latency


def params(J: int) -> dict:
    """cv plus J - 1 coordinated turns (rates spread over +-0.5 rad/s); one 2-D position measurement."""
    rates = {3: [0.3, -0.3], 8: [0.1, -0.1, 0.2, -0.2, 0.3, -0.3, 0.5]}[J]
    names = ['cv'] + [f'ct{k}' for k in range(len(rates))]
    flat = {
        'state': ['x', 'y', 'vx', 'vy'],
        'mode': 'floored',
        'min_probability': 0.001,
        'models': names,
        'model.cv.kind': 'constant_velocity',
        'model.cv.q': 0.1,
        'model.cv.prior': 1.0 / J,
        'model.cv.initialize_from_first_measurement': True,
        'measurements': ['fix'],
        'measurement.fix.topic': TOPIC,
        'measurement.fix.type': 'geometry_msgs/msg/PointStamped',
        'measurement.fix.fields': ['point.x', 'point.y'],
        'measurement.fix.states': ['x', 'y'],
        'measurement.fix.noise': 'variances',
        'measurement.fix.variances': [1.0, 1.0],
        'output.namespace': NAMESPACE,
        'node.diagnostics_period': 0.5,
        'node.qos.reliability': QOS['reliability'],
    }
    if QOS['reliability'] == 'reliable':
        flat['node.qos.depth'] = 1000
    for name, w in zip(names[1:], rates):
        flat.update(
            {
                f'model.{name}.kind': 'coordinated_turn',
                f'model.{name}.turn_rate': w,
                f'model.{name}.q': 0.1,
                f'model.{name}.prior': 1.0 / J,
                f'model.{name}.initialize_from_first_measurement': True,
            }
        )
    return flat


# ----------------------------------------------------------------------------- helper processes


def run_publisher(rates: list[float], seconds: float, out_dir: str) -> None:
    """Publish PointStamped at each rate in turn for ``seconds``; sequence k has header stamp BASE + k ms (the
    same dt at every rate) and its send time (CLOCK_MONOTONIC ns) is saved in <out_dir>/sent_<rate>.npy.

    After each rate it prints ``done <rate>`` and waits for a line on stdin before the next one.
    QoS: best effort (as the node's default subscription), history 1000 so that nothing is dropped here.
    """
    import rclpy
    from geometry_msgs.msg import PointStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node(f'bench_publisher_{os.getpid()}', context=ctx)
    reliability = (
        ReliabilityPolicy.RELIABLE
        if QOS['reliability'] == 'reliable'
        else ReliabilityPolicy.BEST_EFFORT
    )
    pub = node.create_publisher(
        PointStamped, TOPIC, QoSProfile(depth=1000, reliability=reliability)
    )
    deadline = time.monotonic() + 30
    while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(1.0)
    msg = PointStamped()
    msg.header.frame_id = 'odom'
    seq = 0
    jitter = stamp_jitter(int(sum(r * seconds for r in rates)) + 10_000 * len(rates))
    for rate in rates:
        n = int(rate * seconds)
        sent = np.zeros((2, n), dtype=np.int64)
        t0 = time.monotonic_ns()
        period = 1e9 / rate
        for k in range(n):
            # Sleep until this message is due, never spin (a sensor does not hold a core of the
            # robot's CPU); when behind, the messages already due go out in a burst.
            target = t0 + int(k * period)
            now = time.monotonic_ns()
            if now < target:
                time.sleep((target - now) * 1e-9)
            stamp = BASE_NS + seq * 1_000_000 + int(jitter[seq])
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
            msg.point.x = 0.01 * seq  # 10 m/s along x
            sent[:, k] = seq, time.monotonic_ns()
            pub.publish(msg)
            seq += 1
        np.save(Path(out_dir) / f'sent_{int(rate)}.npy', sent)
        print(f'done {int(rate)}', flush=True)
        sys.stdin.readline()
        seq += 10_000
    node.destroy_node()
    ctx.try_shutdown()


def stamp_jitter(n: int) -> np.ndarray:
    """The header stamps' offsets from BASE + seq ms (ns, seeded, within +-JITTER us: a real sensor's
    stamps are irregular, so every step has a new dt)."""
    j = JITTER['us'] * 1000
    if not j:
        return np.zeros(n, np.int64)
    return np.random.default_rng(0).integers(-j, j + 1, size=n)


def run_null_node() -> None:
    """Subscribe with the node's executor and QoS; count; print the count on SIGINT."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    ctx = rclpy.Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('mm_estimator', context=ctx)
    count = [0]
    from std_msgs.msg import Int64

    report = node.create_publisher(Int64, '/bench/null_count', 10)

    def cb(msg) -> None:
        count[0] += 1

    node.create_timer(0.25, lambda: report.publish(Int64(data=count[0])))
    serve(ctx, node, cb)


def serve(ctx: Any, node: Any, cb: Any) -> None:
    """Subscribe ``cb`` raw (as the node does: the serialised bytes, no message object) with the node's
    QoS, spin the node's executor until SIGINT, shut down."""
    from geometry_msgs.msg import PointStamped
    from rclpy.experimental import EventsExecutor

    from mm_estimator.config.node_options import node_options
    from mm_estimator.ros.node import subscription_qos

    qos = node_options({k: v for k, v in params(3).items() if k.startswith('node.qos.')})
    node.create_subscription(PointStamped, TOPIC, cb, subscription_qos(qos), raw=True)
    stop = []
    signal.signal(signal.SIGINT, lambda *a: stop.append(1))
    ex = EventsExecutor(context=ctx)
    ex.add_node(node)
    while not stop:
        ex.spin_once(timeout_sec=0.1)
    node.destroy_node()
    ctx.try_shutdown()


def run_relay_node() -> None:
    """The latency floor: the node's executor, QoS and four output publishers, no estimation.  Each raw
    message is answered with four fixed serialised outputs of the node's sizes (J = 8), the odometry
    carrying the message's header stamp (bytes 4-12 of both CDR buffers)."""
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.serialization import serialize_message
    from rclpy.signals import SignalHandlerOptions
    from std_msgs.msg import Float64MultiArray

    from mm_estimator.io.outputs import TOPICS, topic_names

    ctx = rclpy.Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('mm_estimator', context=ctx)
    names = topic_names(NAMESPACE)
    out_qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    sizes = {'model_probabilities': 8, 'state': 4, 'covariance': 16}
    pubs, templates = [], []
    for key, type_name in TOPICS.items():
        cls = Odometry if type_name.endswith('Odometry') else Float64MultiArray
        pubs.append(node.create_publisher(cls, names[key], out_qos))
        msg = cls() if cls is Odometry else Float64MultiArray(data=[0.5] * sizes[key])
        templates.append(serialize_message(msg))
    odom = bytearray(templates[-1])
    fixed = list(zip(pubs[:-1], templates[:-1]))
    odom_pub = pubs[-1]

    def cb(raw: bytes) -> None:
        for pub, data in fixed:  # as the node: only the topics with a matched subscription
            if pub.get_subscription_count():
                pub.publish(data)
        if odom_pub.get_subscription_count():
            odom[4:12] = raw[4:12]
            odom_pub.publish(bytes(odom))

    serve(ctx, node, cb)


# ----------------------------------------------------------------------------- the bench


def rss_mb(pid: int) -> float:
    """The resident set of a process now (VmRSS, MB)."""
    for line in Path(f'/proc/{pid}/status').read_text().splitlines():
        if line.startswith('VmRSS:'):
            return int(line.split()[1]) / 1024
    return float('nan')


def cpu_seconds(pid: int) -> float:
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


class Observer:
    """This process: the node's odometry (receipt times by stamp) and /diagnostics, or the null count."""

    def __init__(self, env: dict) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import Odometry
        from rclpy.experimental import EventsExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from rclpy.signals import SignalHandlerOptions
        from std_msgs.msg import Int64

        self.ctx = rclpy.Context()
        rclpy.init(
            context=self.ctx,
            domain_id=int(env['ROS_DOMAIN_ID']),
            signal_handler_options=SignalHandlerOptions.NO,
        )
        self.node = rclpy.create_node(f'bench_observer_{os.getpid()}', context=self.ctx)
        # (stamp, receipt) ns pairs, flat in an array: no Python object per message, so that this
        # process's garbage collector has nothing to walk (a full collection over 10^5 tuples held
        # this process for tens of ms, and the latency with it)
        self.receipts = array('q')
        self.diag = None
        self.null_count = 0
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.odom = self.node.create_subscription(  # raw: the stamp is read off the bytes
            Odometry, f'{NAMESPACE}/odometry', self._odom, qos, raw=True
        )
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._diag, 10)
        self.node.create_subscription(Int64, '/bench/null_count', self._null, 10)
        self.ex = EventsExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        while not self.stop.is_set():
            self.ex.spin_once(timeout_sec=0.05)

    def _odom(self, raw: bytes) -> None:
        order = 'little' if raw[1] & 1 else 'big'  # CDR encapsulation: 0x0001 little-endian
        sec = int.from_bytes(raw[4:8], order, signed=True)
        stamp = sec * 1_000_000_000 + int.from_bytes(raw[8:12], order)
        self.receipts.extend((stamp, time.monotonic_ns()))  # one call: the pair stays together

    def _diag(self, msg) -> None:
        self.diag = msg

    def _null(self, msg) -> None:
        self.null_count = msg.data

    def count(self) -> int:
        """Odometry messages received."""
        return len(self.receipts) // 2

    def counts(self) -> tuple[int, int]:
        for s in self.diag.status if self.diag is not None else ():
            if s.name.startswith('mm_estimator: measurement fix'):
                v = {kv.key: kv.value for kv in s.values}
                return int(v['received']), int(v['processed'])
        return 0, 0

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        self.node.destroy_node()
        self.ctx.try_shutdown()


def start(cmd: list[str], env: dict) -> subprocess.Popen:
    return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def settle(read, quiet_s: float = 1.2, limit_s: float = 20.0):
    """Wait until ``read()`` stops changing for ``quiet_s``; its last value."""
    last, since, t_end = read(), time.monotonic(), time.monotonic() + limit_s
    while time.monotonic() - since < quiet_s and time.monotonic() < t_end:
        time.sleep(0.1)
        value = read()
        if value != last:
            last, since = value, time.monotonic()
    return last


def bench_target(
    kind: str, J: int, seconds: float, env: dict, tmp: Path, obs: Observer
) -> list[dict]:
    """One node (or the null node), every rate in turn from one publisher process; a row per rate."""
    if kind == 'node':
        from mm_estimator.config.params import write_params_file as write_rcl_params_file

        path = tmp / f'bench_J{J}.yaml'
        write_rcl_params_file(path, params(J))
        proc = start(
            [
                sys.executable,
                '-m',
                'mm_estimator.ros.node',
                '--ros-args',
                '--params-file',
                str(path),
                '--log-level',
                'error',
            ],
            env,
        )
    else:
        proc = start(
            [sys.executable, __file__, '--qos', QOS['reliability'], f'--{kind}-node'], env
        )
    obs.diag, obs.null_count = None, 0
    rows = []
    sampler = CpuSampler(proc.pid)
    out_dir = tmp / f'{kind}{J}'
    out_dir.mkdir()
    pub = None
    try:
        deadline = time.monotonic() + 60
        ready = {
            'node': lambda: obs.diag is not None and obs.odom.get_publisher_count() > 0,
            'relay': lambda: obs.odom.get_publisher_count() > 0,
            'null': lambda: obs.node.count_subscribers(TOPIC) > 0,
        }[kind]
        while time.monotonic() < deadline and not ready():
            time.sleep(0.1)
        pub = subprocess.Popen(
            [
                sys.executable,
                __file__,
                '--qos',
                QOS['reliability'],
                '--jitter-us',
                str(JITTER['us']),
                '--publisher',
                ','.join(map(str, RATES)),
                str(seconds),
                str(out_dir),
            ],
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        pub_cpu, obs_cpu = CpuSampler(pub.pid), CpuSampler(os.getpid())
        for rate in RATES:
            received0, processed0 = obs.counts() if kind == 'node' else (obs.null_count, 0)
            receipts0 = obs.count()
            line = pub.stdout.readline()
            if not line.startswith('done'):
                break
            sends = np.load(out_dir / f'sent_{rate}.npy')
            n = sends.shape[1]
            window_s = (sends[1, -1] - sends[1, 0]) * 1e-9
            time.sleep(0.1)
            # the CPU shares over the publishing window
            window = int(sends[1, 0]), int(sends[1, -1])
            cpu = sampler.share(*window)
            others = pub_cpu.share(*window), obs_cpu.share(*window)
            if kind == 'node':  # until the backlog is worked off: no new output and no new count
                settle(lambda: (obs.count(), obs.counts()), quiet_s=1.5, limit_s=30.0)
                received, processed = obs.counts()
                received, processed = received - received0, processed - processed0
            elif kind == 'relay':
                received = processed = settle(obs.count) - receipts0
            else:
                received = processed = settle(lambda: obs.null_count) - received0
            rows.append(
                row(
                    kind,
                    J,
                    rate,
                    n,
                    received,
                    processed,
                    window_s,
                    cpu,
                    sends,
                    obs.receipts[2 * receipts0 :] if kind != 'null' else array('q'),
                )
            )
            rows[-1]['cpu_publisher'], rows[-1]['cpu_observer'] = others
            rows[-1]['rss'] = rss_mb(proc.pid)
            pub.stdin.write('next\n')
            pub.stdin.flush()
    finally:
        if pub is not None:
            pub.stdin.close()
            pub.wait(30)
            pub_cpu.stop()
            obs_cpu.stop()
        sampler.stop()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
    return rows


class CpuSampler:
    """(CLOCK_MONOTONIC ns, CPU seconds) of one process every 20 ms, to take its CPU share over a window."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.samples: list[tuple[int, float]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.samples.append((time.monotonic_ns(), cpu_seconds(self.pid)))
            except (OSError, ValueError, IndexError):
                return
            time.sleep(0.02)

    def share(self, t0_ns: int, t1_ns: int) -> float:
        """CPU seconds used between t0 and t1 per wall second (1.0 = one core)."""
        if len(self.samples) < 2 or t1_ns <= t0_ns:
            return float('nan')
        t, c = np.array(self.samples, dtype=float).T
        return float((np.interp(t1_ns, t, c) - np.interp(t0_ns, t, c)) / ((t1_ns - t0_ns) * 1e-9))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(1)


def row(
    kind: str,
    J: int,
    rate: int,
    sent: int,
    received: int,
    processed: int,
    window_s: float,
    cpu: float,
    sends: np.ndarray,
    receipts: array,
) -> dict:
    latency = np.array([])
    if receipts:
        pairs_ns = np.frombuffer(receipts, np.int64).reshape(-1, 2)
        stamps, got = pairs_ns[:, 0], pairs_ns[:, 1]
        seq = (stamps - BASE_NS + 500_000) // 1_000_000  # the jitter is under 0.5 ms
        index = {int(s): i for i, s in enumerate(sends[0])}
        pairs = [(got[i], sends[1, index[int(s)]]) for i, s in enumerate(seq) if int(s) in index]
        latency = np.array([g - s for g, s in pairs]) * 1e-6
        if SAVE['dir']:
            np.save(Path(SAVE['dir']) / f'latency_{kind}{J}_{rate}.npy', np.array(pairs))
    return {
        'kind': kind,
        'J': J,
        'rate': rate,
        'sent': sent,
        'received': received,
        'processed': processed,
        'lost': sent - received,
        'throughput': processed / window_s if window_s > 0 else float('nan'),
        'p50': float(np.percentile(latency, 50)) if latency.size else float('nan'),
        'p99': float(np.percentile(latency, 99)) if latency.size else float('nan'),
        'cpu': cpu,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        '--seconds', type=float, default=3.0, help='publishing time per rate (default 3)'
    )
    ap.add_argument(
        '--qos',
        choices=('best_effort', 'reliable'),
        default='best_effort',
        help='subscription reliability of the node and the null node (default: the node default, '
        'best_effort SensorDataQoS; reliable: depth 1000 both ends)',
    )
    ap.add_argument(
        '--rates', default=','.join(map(str, RATES)), help='publishing rates, comma separated'
    )
    ap.add_argument('--models', default='3,8', help='the node runs, J comma separated')
    ap.add_argument(
        '--jitter-us',
        type=int,
        default=JITTER['us'],
        help='header stamps 1 ms +- up to this apart, seeded (default 50; 0: exactly 1 ms)',
    )
    ap.add_argument(
        '--rss',
        type=int,
        default=0,
        metavar='N',
        help="also: the node runtime's RSS over N raw messages in-process (J = 8)",
    )
    ap.add_argument('--no-live', action='store_true', help='skip the live runs')
    ap.add_argument(
        '--publisher', nargs=3, metavar=('RATES', 'SECONDS', 'OUT_DIR'), help=argparse.SUPPRESS
    )
    ap.add_argument('--null-node', action='store_true', help=argparse.SUPPRESS)
    ap.add_argument('--relay-node', action='store_true', help=argparse.SUPPRESS)
    ap.add_argument(
        '--save-latency',
        metavar='DIR',
        default='',
        help="also save each row's (receipt, send) ns pairs as DIR/latency_<target>_<rate>.npy",
    )
    args = ap.parse_args(argv)
    QOS['reliability'] = args.qos
    JITTER['us'] = args.jitter_us
    RATES[:] = [int(r) for r in args.rates.split(',')]
    if args.publisher:
        rates, seconds, out_dir = args.publisher
        run_publisher([float(r) for r in rates.split(',')], float(seconds), out_dir)
        return 0
    if args.null_node:
        run_null_node()
        return 0
    if args.relay_node:
        run_relay_node()
        return 0
    SAVE['dir'] = args.save_latency
    if SAVE['dir']:
        Path(SAVE['dir']).mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONPATH=str(ROOT))
    env.setdefault('ROS_DOMAIN_ID', str(60 + os.getpid() % 40))
    env.setdefault('OPENBLAS_NUM_THREADS', '1')
    print(
        f'bench_node: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at start; '
        f'{args.seconds:g} s per rate; QoS {args.qos}; stamps 1 ms +- {args.jitter_us} us; '
        f'ROS_DOMAIN_ID {env["ROS_DOMAIN_ID"]}',
        flush=True,
    )
    if not args.no_live:
        obs = Observer(env)
        rows = []
        try:
            with tempfile.TemporaryDirectory(prefix='bench_node_') as tmp:
                targets = [('null', 0), ('relay', 0)]
                targets += [('node', int(J)) for J in args.models.split(',')]
                for kind, J in targets:
                    rows += bench_target(kind, J, args.seconds, env, Path(tmp), obs)
        finally:
            obs.close()
        print_table(rows)
        print(
            f'load average {os.getloadavg()[0]:.2f} at the end (other processes share these cores)'
        )
    print(
        'node callback in-process (raw bytes through on_message, no subscriber, so no output encoded nor published), '
        'CPU us per message, best of 3 alternating runs; compiled = io.raw_step, general = '
        'Estimator.handle_raw + publish:'
    )
    for J in (3, 8):
        for jitter_us in (0, 50):
            got: dict[bool, list[float]] = {True: [], False: []}
            for _ in range(3):
                for compiled in (True, False):
                    got[compiled].append(
                        callback_cost(J, env, jitter_ns=jitter_us * 1000, compiled=compiled)[1]
                    )
            fast, slow = min(got[True]), min(got[False])
            print(
                f'  J={J}, stamps 1 ms apart {"exactly" if not jitter_us else f"+-{jitter_us} us"}: '
                f'compiled {fast:.1f}, general {slow:.1f} ({slow / fast:.1f}x); compiled: at most '
                f'{1e6 / fast:.0f} msgs/s on a free core'
            )
    if args.rss:
        for n, mb in node_rss(8, env, args.rss):
            print(f'node runtime J=8, raw messages in-process: RSS {mb:.1f} MB after {n}')
    return 0


def raw_messages(n: int, jitter_ns: int, k0: int = 0) -> list[bytes]:
    """n serialised PointStamped (CDR bytes, as a raw subscription delivers them), stamps 1 ms +-
    jitter_ns apart (seeded)."""
    from geometry_msgs.msg import PointStamped
    from rclpy.serialization import serialize_message

    jitter = (
        np.random.default_rng(k0).integers(-jitter_ns, jitter_ns + 1, size=n)
        if jitter_ns
        else np.zeros(n, int)
    )
    out = []
    m = PointStamped()
    m.header.frame_id = 'odom'
    for k in range(k0, k0 + n):
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(
            BASE_NS + k * 1_000_000 + int(jitter[k - k0]), 1_000_000_000
        )
        m.point.x = 0.01 * k
        out.append(serialize_message(m))
    return out


def node_runtime(J: int, env: dict, domain_offset: int) -> tuple[Any, Any, Any]:
    """(context, node, active EstimatorRuntime) on params(J), in this process."""
    import rclpy
    from rclpy.logging import LoggingSeverity
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from mm_estimator.ros.node import EstimatorRuntime

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(env['ROS_DOMAIN_ID']) + domain_offset)
    node = Node(
        'mm_estimator_cost',
        context=ctx,
        parameter_overrides=[Parameter(k, value=v) for k, v in params(J).items()],
    )
    node.get_logger().set_level(LoggingSeverity.ERROR)
    runtime = EstimatorRuntime(node)
    runtime.declare()
    runtime.configure()
    runtime.activate()
    return ctx, node, runtime


def callback_cost(
    J: int, env: dict, n: int = 3000, jitter_ns: int = 0, compiled: bool = True
) -> tuple[float, float]:
    """(wall, CPU) microseconds per message of the node's callback (EstimatorRuntime.on_message on the
    serialised bytes, as the raw subscription delivers them: decode, step, CDR outputs, four publishes;
    no subscriber), measured in this process on the same parameters.  With ``jitter_ns`` the stamps are
    1 ms +- up to jitter_ns apart (seeded), as a real sensor's are: every step has a new dt.  With
    ``compiled`` False the compiled per-message path is switched off (the general path only)."""
    ctx, node, runtime = node_runtime(J, env, 1)
    if not compiled:
        runtime.raw_paths = {}
    try:
        msgs = raw_messages(n, jitter_ns)
        t0, c0 = time.perf_counter(), time.process_time()
        for m in msgs:
            runtime.on_message(TOPIC, m)
        return (time.perf_counter() - t0) / n * 1e6, (time.process_time() - c0) / n * 1e6
    finally:
        node.destroy_node()
        ctx.try_shutdown()


def node_rss(J: int, env: dict, n: int, chunk: int = 10_000) -> list[tuple[int, float]]:
    """The RSS of this process (the node runtime, J models, raw messages through on_message, four
    publishes each, the diagnostics built every 1000 messages) after 0, 10^4 and then every n / 10
    of n messages (stamps 1 ms +- 50 us)."""
    ctx, node, runtime = node_runtime(J, env, 2)
    out = [(0, rss_mb(os.getpid()))]
    marks = {10_000, *range(n // 10, n + 1, max(n // 10, 1))}
    try:
        done = 0
        while done < n:
            k = min(chunk, n - done)
            for i, m in enumerate(raw_messages(k, 50_000, done)):
                runtime.on_message(TOPIC, m)
                if (done + i) % 1000 == 0:
                    runtime.diagnostics()
            done += k
            if done in marks:
                out.append((done, rss_mb(os.getpid())))
    finally:
        node.destroy_node()
        ctx.try_shutdown()
    return out


def print_table(rows: list[dict]) -> None:
    null = {r['rate']: r['throughput'] for r in rows if r['kind'] == 'null'}
    print(
        f'{"target":<10} {"rate/s":>7} {"sent":>7} {"recv":>7} {"proc":>7} {"lost":>6} {"thru/s":>8} '
        f'{"of null":>8} {"p50 ms":>8} {"p99 ms":>8} {"CPU %":>6} {"RSS MB":>7} {"pub %":>6} {"obs %":>6}'
    )
    for r in rows:
        name = f'node J={r["J"]}' if r['kind'] == 'node' else r['kind']
        share = (
            f'{100 * r["throughput"] / null[r["rate"]]:.0f}%'
            if r['kind'] == 'node' and null.get(r['rate'])
            else '-'
        )
        p50, p99 = (f'{r[k]:.2f}' if r[k] == r[k] else '-' for k in ('p50', 'p99'))
        print(
            f'{name:<10} {r["rate"]:>7} {r["sent"]:>7} {r["received"]:>7} {r["processed"]:>7} {r["lost"]:>6} '
            f'{r["throughput"]:>8.0f} {share:>8} {p50:>8} {p99:>8} {100 * r["cpu"]:>6.0f} '
            f'{r.get("rss", float("nan")):>7.1f} {100 * r["cpu_publisher"]:>6.0f} '
            f'{100 * r["cpu_observer"]:>6.0f}'
        )


if __name__ == '__main__':
    sys.exit(main())
