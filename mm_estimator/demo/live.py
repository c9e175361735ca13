"""The live demo: the ROS 2 node on a parameters file, a bag played into it, the model probabilities as they arrive.

``run_live_demo(bag, params)`` starts ``mm_estimator_node`` (a subprocess), plays the bag into it with
``mm-estimator play`` (a subprocess), prints one line per ~0.5 s of bag time with a bar per model (from
the node's ``model_probabilities`` and ``odometry`` topics), then a summary: final probabilities, the
share of steps each model was the most probable, and the node's received / processed counts from
``/diagnostics``.  DDS stays on this machine: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a
ROS_DOMAIN_ID of its own are set when unset.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.experimental.events_executor import EventsExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Float64MultiArray, String

from mm_estimator import warmup
from mm_estimator.config.params import ConfigError, load_config
from mm_estimator.demo.replay_demo import LiveLine, columns, live_line
from mm_estimator.io.outputs import topic_names

ROOT = Path(__file__).resolve().parents[2]


def isolate_dds() -> None:
    """ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a domain of this process's own, unless already set."""
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    os.environ.setdefault('ROS_DOMAIN_ID', str(150 + os.getpid() % 80))


class Listener:
    """Subscribes to the node's probabilities, odometry stamps, the bag's true model and /diagnostics."""

    def __init__(self, node: Any, namespace: str):

        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        names = topic_names(namespace)
        self.lock = threading.Lock()
        self.probabilities: list[np.ndarray] = []
        self.stamps: list[int] = []
        self.truth = '?'
        self.diagnostics: Any = None
        self.subs = [
            node.create_subscription(
                Float64MultiArray, names['model_probabilities'], self._p, qos
            ),
            node.create_subscription(Odometry, names['odometry'], self._o, qos),
            node.create_subscription(String, '/ground_truth/model', self._t, qos),
            node.create_subscription(DiagnosticArray, '/diagnostics', self._d, 10),
        ]

    def _p(self, msg: Any) -> None:
        with self.lock:
            self.probabilities.append(np.array(msg.data))

    def _o(self, msg: Any) -> None:
        with self.lock:
            self.stamps.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)

    def _t(self, msg: Any) -> None:
        self.truth = msg.data

    def _d(self, msg: Any) -> None:
        if any(s.name.startswith('mm_estimator:') for s in msg.status):
            self.diagnostics = msg

    def matched(self) -> bool:
        return self.subs[0].get_publisher_count() > 0 and self.subs[1].get_publisher_count() > 0

    def steps(self) -> list[tuple[int, np.ndarray]]:
        with self.lock:
            n = min(len(self.stamps), len(self.probabilities))
            return list(zip(self.stamps[:n], self.probabilities[:n]))


def counts_from_diagnostics(msg: Any) -> dict[str, tuple[int, int]]:
    """{status name: (received, processed)} of the node's measurement statuses."""
    out = {}
    for s in msg.status if msg is not None else ():
        values = {kv.key: kv.value for kv in s.values}
        if ' measurement ' in s.name and 'received' in values:
            out[s.name.replace('mm_estimator: measurement ', '')] = (
                int(values['received']),
                int(values['processed']),
            )
    return out


def _spin(executor: Any, stop: threading.Event) -> None:
    while not stop.is_set():
        executor.spin_once(timeout_sec=0.05)


def _start_node(params: Path) -> subprocess.Popen:
    cmd = [
        sys.executable,
        '-m',
        'mm_estimator.ros.node',
        '--ros-args',
        '--params-file',
        str(params),
        '-p',
        'node.qos.reliability:=reliable',
        '-p',
        'node.qos.depth:=1000',
        '-p',
        'node.qos.output_depth:=1000',
        '--log-level',
        'warn',
    ]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _stop(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def run_live_demo(
    bag: Path, params: Path, rate: float = 4.0, every: float = 0.5, timeout: float = 60.0
) -> int:
    """Node + player + live view; 0 when every measurement played was processed, 1 otherwise, 2 bad parameters."""
    isolate_dds()

    try:
        cfg = load_config(params)
    except ConfigError as exc:
        print(f'live demo: bad parameters: {exc}', file=sys.stderr)
        return 2
    names = cfg.model_names
    topics = sorted(
        {m.topic for m in cfg.measurements} | {s.topic for s in cfg.orientation_sources}
    )
    intro = (
        f'live demo: mm_estimator_node on {params.name} (models {", ".join(names)}, mode {cfg.mode}); '
        f'playing {bag.name} at {rate:g}x into {", ".join(topics)} '
        f'(ROS_DOMAIN_ID {os.environ["ROS_DOMAIN_ID"]})'
    )
    print(textwrap.fill(intro, columns() - 1, subsequent_indent='  '), flush=True)
    # compiled here, saying so first, when the cache is cold (make venv compiled them already): the node
    # then loads them from the cache
    warmup.warm_up(warmup.cold(), say=lambda line: print(line, flush=True))
    node_proc = _start_node(params)
    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    viewer = rclpy.create_node(f'mm_estimator_live_demo_{os.getpid()}', context=context)
    listener = Listener(viewer, cfg.output.namespace)
    executor = EventsExecutor(context=context)
    executor.add_node(viewer)
    stop = threading.Event()
    spinner = threading.Thread(target=_spin, args=(executor, stop), daemon=True)
    spinner.start()
    player = None
    try:
        deadline = time.monotonic() + timeout
        while not listener.matched():
            if node_proc.poll() is not None:
                err = node_proc.stderr.read() if node_proc.stderr is not None else ''
                print(
                    f'live demo: the node exited with status {node_proc.returncode}:\n{err}',
                    file=sys.stderr,
                )
                return 2
            if time.monotonic() > deadline:
                print('live demo: the node did not come up', file=sys.stderr)
                return 1
            time.sleep(0.1)
        player = subprocess.Popen(
            [
                sys.executable,
                '-m',
                'mm_estimator.cli.main',
                'play',
                str(bag),
                '--rate',
                str(rate),
                '--wait-for',
                *topics,
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        shown = _live_view(listener, names, player, every)
        played = player.communicate()[0].strip()
        _drain(listener)
        width = columns() - 1
        print('\n' + '\n'.join(textwrap.fill(line, width) for line in played.splitlines()))
        return _summary(listener, names, shown)
    except KeyboardInterrupt:
        return 130
    finally:
        if player is not None and player.poll() is None:
            player.send_signal(signal.SIGINT)
            player.wait(10)
        _stop(node_proc)
        stop.set()
        spinner.join(2)
        viewer.destroy_node()
        context.try_shutdown()


def _live_view(
    listener: Listener, names: tuple[str, ...], player: subprocess.Popen, every: float
) -> int:
    """Print one line per ``every`` s of bag time while the player runs; returns the steps shown so far."""
    width = columns()
    view = LiveLine()
    t0 = next_t = None
    k = 0
    while True:
        running = player.poll() is None
        steps = listener.steps()
        for stamp, p in steps[k:]:
            t = stamp * 1e-9
            if t0 is None or next_t is None:
                t0 = next_t = t
            if t >= next_t:
                next_t += every * max(1, int((t - next_t) // every) + 1)
                view.show(live_line(t - t0, names, p, listener.truth, width))
        k = len(steps)
        if not running:
            view.done()
            return k
        time.sleep(0.05)


def _drain(listener: Listener, quiet_s: float = 1.5) -> None:
    """Wait until no new output arrived for ``quiet_s`` and a fresh /diagnostics came in."""
    last, since = -1, time.monotonic()
    while time.monotonic() - since < quiet_s:
        n = len(listener.steps())
        if n != last:
            last, since = n, time.monotonic()
        time.sleep(0.1)
    listener.diagnostics = None
    deadline = time.monotonic() + 5.0
    while listener.diagnostics is None and time.monotonic() < deadline:
        time.sleep(0.1)


def _summary(listener: Listener, names: tuple[str, ...], shown: int) -> int:
    steps = listener.steps()
    if not steps:
        print('no output received from the node')
        return 1
    P = np.array([p for _, p in steps])
    share = np.bincount(P.argmax(axis=1), minlength=len(names)) / len(P)
    width = max(8, *(len(n) for n in names))
    print(f'{"model":<{width}}  {"final p":>9}  {"most probable":>13}')
    for name, p, s in zip(names, P[-1], share):
        print(f'{name:<{width}}  {p:9.4f}  {100 * s:12.1f}%')
    counts = counts_from_diagnostics(listener.diagnostics)
    for stream, (received, processed) in counts.items():
        print(f'{stream}: received {received}, processed {processed}')
    processed_total = sum(p for _, p in counts.values())
    print(f'outputs received here: {len(P)}')
    return 0 if counts and processed_total == len(P) else 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--bag', type=Path, default=ROOT / 'bags' / 'maneuver')
    ap.add_argument('--params', type=Path, default=ROOT / 'config' / 'maneuver.yaml')
    ap.add_argument('--rate', type=float, default=4.0, help='playback speed (default 4x)')
    ap.add_argument(
        '--every', type=float, default=0.5, help='bag seconds between lines (default 0.5)'
    )
    args = ap.parse_args(argv)
    return run_live_demo(args.bag, args.params, args.rate, args.every)


if __name__ == '__main__':
    sys.exit(main())
