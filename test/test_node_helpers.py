"""Helpers of the node tests (no tests here): the test process's own rclpy side and node subprocesses.

Every DDS participant of these tests runs with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a
ROS_DOMAIN_ID of the test module's own (:func:`dds_env`), passed explicitly to each subprocess.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
NODE_NAME = 'mm_estimator'


def dds_env(base: int) -> dict[str, str]:
    """The environment for a test module: LOCALHOST discovery and a domain in [base, base + 40)."""
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_DOMAIN_ID'] = str(base + os.getpid() % 40)
    env['PYTHONUNBUFFERED'] = '1'
    env.pop('ROS_LOCALHOST_ONLY', None)
    return env


def wait_for(predicate: Callable[[], bool], timeout: float, step: float = 0.05) -> bool:
    """Poll ``predicate`` until true or ``timeout`` seconds passed; returns its last value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step)
    return bool(predicate())


class RosHarness:
    """The test process's rclpy context, one node and an EventsExecutor spinning in a thread."""

    def __init__(self, env: dict[str, str], name: str = 'mm_estimator_test'):
        import rclpy
        from rclpy.experimental import EventsExecutor
        from rclpy.signals import SignalHandlerOptions

        self.context = rclpy.Context()
        rclpy.init(
            context=self.context,
            domain_id=int(env['ROS_DOMAIN_ID']),
            signal_handler_options=SignalHandlerOptions.NO,
        )
        self.node = rclpy.create_node(f'{name}_{os.getpid()}', context=self.context)
        self.executor = EventsExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def collect(
        self,
        msg_type: Any,
        topic: str,
        depth: int = 1000,
        reliable: bool = True,
        convert: Callable[[Any], Any] | None = None,
    ) -> tuple[list[Any], Any]:
        """Subscribe; returns (the list the messages are appended to, the subscription)."""
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        got: list[Any] = []
        qos = QoSProfile(
            depth=depth,
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        )
        sub = self.node.create_subscription(
            msg_type, topic, lambda m: got.append(convert(m) if convert else m), qos
        )
        return got, sub

    def publisher(self, msg_type: Any, topic: str, depth: int = 1000) -> Any:
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        return self.node.create_publisher(
            msg_type, topic, QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)
        )

    def call(self, srv_type: Any, name: str, request: Any, timeout: float = 20.0) -> Any:
        """Call a service (waiting for it); the response, or AssertionError on timeout."""
        client = self.node.create_client(srv_type, name)
        try:
            assert client.wait_for_service(timeout_sec=timeout), f'service {name} did not appear'
            future = client.call_async(request)
            assert wait_for(future.done, timeout), f'service {name} did not answer'
            return future.result()
        finally:
            self.node.destroy_client(client)

    def node_names(self) -> list[str]:
        return [n for n, _ in self.node.get_node_names_and_namespaces()]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.node.destroy_node()
        self.context.try_shutdown()


class NodeProcess:
    """``mm_estimator_node`` in a subprocess (``python -m mm_estimator.ros.node`` unless ``exe`` is given)."""

    def __init__(
        self,
        ros_args: Sequence[str],
        env: dict[str, str],
        log: Path,
        exe: Sequence[str] | None = None,
    ):
        self.log = log
        cmd = list(exe or [PY, '-m', 'mm_estimator.ros.node']) + ['--ros-args', *ros_args]
        self._file = open(log, 'w')
        self.proc = subprocess.Popen(cmd, env=env, stdout=self._file, stderr=subprocess.STDOUT)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def text(self) -> str:
        if not self._file.closed:
            self._file.flush()
        return self.log.read_text()

    def wait(self, timeout: float = 60.0) -> int:
        try:
            return self.proc.wait(timeout)
        finally:
            self._file.close()

    def stop(self) -> int:
        """SIGINT, then the exit status (killed after 15 s)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._file.close()
        return self.proc.returncode


class Outputs:
    """The contract topics of a node, collected in the test process (reliable, deep queues)."""

    def __init__(self, ros: RosHarness, namespace: str = '/mm_estimator'):
        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import Odometry
        from std_msgs.msg import Float64MultiArray

        ns = namespace.rstrip('/')
        arr = lambda m: np.array(m.data)  # noqa: E731
        self.probabilities, s1 = ros.collect(
            Float64MultiArray, f'{ns}/model_probabilities', 10000, convert=arr
        )
        self.state, s2 = ros.collect(Float64MultiArray, f'{ns}/state', 10000, convert=arr)
        self.covariance, s3 = ros.collect(
            Float64MultiArray, f'{ns}/covariance', 10000, convert=arr
        )
        self.odometry, s4 = ros.collect(Odometry, f'{ns}/odometry', 10000)
        self.diagnostics, s5 = ros.collect(DiagnosticArray, '/diagnostics', 1000)
        self.subs = [s1, s2, s3, s4]
        self._diag_sub = s5
        self.ros = ros

    def close(self) -> None:
        for sub in self.subs + [self._diag_sub]:
            self.ros.node.destroy_subscription(sub)
        self.subs = []

    def matched(self) -> bool:
        """Every output topic has matched the node's publisher (so nothing published from now is missed)."""
        return all(s.get_publisher_count() > 0 for s in self.subs)

    def counts(self) -> dict[str, int]:
        return {
            'probabilities': len(self.probabilities),
            'state': len(self.state),
            'covariance': len(self.covariance),
            'odometry': len(self.odometry),
        }

    def missing(self, expected_stamps: np.ndarray) -> list[int]:
        """Indices of the expected stamps no odometry arrived for (the first 20)."""
        got = set(self.stamps().tolist())
        return [i for i, t in enumerate(expected_stamps.tolist()) if t not in got][:20]

    def statuses(self) -> list[Any]:
        return list(self.diagnostics[-1].status) if self.diagnostics else []

    def count(self) -> int:
        return min(
            len(self.probabilities), len(self.state), len(self.covariance), len(self.odometry)
        )

    def stamps(self) -> np.ndarray:
        return np.array(
            [m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in self.odometry],
            dtype=np.int64,
        )

    def clear(self) -> None:
        for lst in (
            self.probabilities,
            self.state,
            self.covariance,
            self.odometry,
            self.diagnostics,
        ):
            lst.clear()

    def status(self, prefix: str) -> Any:
        """The latest DiagnosticStatus whose name starts with ``prefix`` (None if none yet)."""
        for msg in reversed(self.diagnostics):
            for s in msg.status:
                if s.name.startswith(prefix):
                    return s
        return None

    def all_finite(self) -> bool:
        arrays = [*self.probabilities, *self.state, *self.covariance]
        odom = [
            np.r_[
                m.pose.covariance,
                m.twist.covariance,
                m.pose.pose.position.x,
                m.pose.pose.position.y,
                m.twist.twist.linear.x,
                m.twist.twist.linear.y,
            ]
            for m in self.odometry
        ]
        return all(np.isfinite(a).all() for a in arrays + odom)


def values(status: Any) -> dict[str, str]:
    """The KeyValues of a DiagnosticStatus as a dict."""
    return {kv.key: kv.value for kv in status.values}


def level(status: Any) -> int:
    return status.level[0] if isinstance(status.level, (bytes, bytearray)) else int(status.level)


def start_player(
    bag: Path,
    env: dict[str, str],
    rate: float,
    topics: Sequence[str],
    extra: Sequence[str] = (),
    paused: bool = False,
) -> subprocess.Popen:
    """The player as a subprocess; it waits (up to 60 s) for a subscriber on every topic, then 0.5 s more
    (``paused``: and for a line on its stdin, :func:`resume_player`, before that)."""
    cmd = [
        PY,
        '-m',
        'mm_estimator.cli.main',
        'play',
        str(bag),
        '--rate',
        str(rate),
        '--topics',
        *topics,
        '--wait-timeout',
        '60',
        '--start-delay',
        '0.5',
        *(['--start-paused'] if paused else []),
        *extra,
    ]
    return subprocess.Popen(
        cmd,
        env=env,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def resume_player(player: subprocess.Popen) -> None:
    player.stdin.write('\n')
    player.stdin.flush()


def finish_player(player: subprocess.Popen, timeout: float = 240.0) -> str:
    """Wait for the player; its output (AssertionError when it failed)."""
    out = (
        player.communicate(timeout=timeout)[0]
        if player.stdin is None or player.stdin.closed
        else player.communicate(input='', timeout=timeout)[0]
    )
    assert player.returncode == 0, f'player failed ({player.returncode}): {out}'
    return out.strip()
