"""``mm-estimator play BAG``: publish a bag's messages on their recorded topics with their recorded timing.

What ``ros2 bag play`` does, for machines without rosbag2_py: the message with log time t goes out at
wall time t0 + (t − t_first) / rate.  rosbag2 (CDR) messages are published as their serialized bytes,
unchanged; ROS 1 bags (or ``--convert``) are deserialised with rosbags and converted field by field
into rclpy messages (:func:`to_rclpy`).  Publishers are reliable, depth 1000 (``--depth``), so a
reliable subscriber that keeps up loses nothing; before the first message the player waits for a
subscriber on the topics given by ``--wait-for`` (default: every played topic, at most
``--wait-timeout`` seconds), then ``--start-delay`` seconds more for the subscriber side of
discovery.  ``--clock`` also publishes rosgraph_msgs/msg/Clock on /clock with each message's log time
(for nodes with ``use_sim_time: true``).

Latency: ``--delay TOPIC=SECONDS`` (repeatable) and ``--random-delay MAX`` (each other played topic a
uniform delay in [0, MAX) s from ``--delay-seed``, :func:`topic_delays`) send a message at its log time
plus its topic's delay (bag seconds; header stamps unchanged), so that messages arrive out of stamp
order as on a robot where streams have different latencies (:func:`delayed`).  With delays, /clock
carries the send time.
"""

from __future__ import annotations

import array
import heapq
import math
import os
import sys
import time
from collections import Counter
from collections.abc import Callable, Generator, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.duration import Duration
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock

from mm_estimator.io.bagio import BagError, open_reader
from mm_estimator.ros.echo import message_class

DEFAULT_DEPTH = 1000


# ----------------------------------------------------------------------------- message conversion


def _field_base(type_str: str) -> tuple[str, str]:
    """rclpy field type -> (element type, 'scalar' | 'fixed' | 'sequence')."""
    if type_str.startswith('sequence<'):
        return type_str[len('sequence<') : -1].split(',')[0].strip(), 'sequence'
    if type_str.endswith(']'):
        return type_str[: type_str.index('[')], 'fixed'
    return type_str, 'scalar'


def to_rclpy(src: Any, cls: Any) -> Any:
    """A rosbags (or any attribute-named) message as an instance of the rclpy class ``cls``, by field names.

    Nested messages recurse; primitive arrays become numpy arrays (fixed size) or array.array
    (sequences), as rclpy stores them; fields the source lacks keep rclpy's defaults.
    """
    msg = cls()
    for name, type_str in cls.get_fields_and_field_types().items():
        if not hasattr(src, name):
            continue
        setattr(msg, name, _convert(getattr(src, name), type_str, getattr(msg, name)))
    return msg


def _convert(value: Any, type_str: str, current: Any) -> Any:
    base, kind = _field_base(type_str)
    nested = '/' in base
    if kind == 'scalar':
        if nested:
            return to_rclpy(value, type(current))
        if base in ('string', 'wstring') or base.startswith(('string<', 'wstring<')):
            return str(value)
        if base == 'boolean':
            return bool(value)
        if base in ('float', 'double'):
            return float(value)
        if base in ('octet', 'byte'):
            return bytes([int(value)]) if not isinstance(value, bytes) else value
        if base == 'char':
            return value if isinstance(value, str) else chr(int(value))
        return int(value)
    if nested:
        pkg, name = base.split('/')
        element = message_class(f'{pkg}/msg/{name}')
        return [to_rclpy(v, element) for v in value]
    if kind == 'fixed' and isinstance(current, np.ndarray):
        return np.asarray(value, dtype=current.dtype)
    if isinstance(current, array.array):
        return array.array(
            current.typecode, np.asarray(value).astype(np.dtype(current.typecode)).tobytes()
        )
    if base in ('octet', 'byte'):
        return [bytes([int(v)]) for v in value]
    if base == 'boolean':
        return [bool(v) for v in value]
    if base.startswith(('string', 'wstring')):
        return [str(v) for v in value]
    return list(np.asarray(value).tolist())


# ----------------------------------------------------------------------------- latency


class DelayError(ValueError):
    """A bad --delay / --random-delay value (the command exits 2)."""


def parse_delay(text: str) -> tuple[str, float]:
    """``TOPIC=SECONDS`` -> (topic, seconds); DelayError naming the bad value (seconds finite, >= 0)."""
    topic, sep, value = text.rpartition('=')
    if not sep or not topic:
        raise DelayError(f'{text!r}: expected TOPIC=SECONDS, e.g. /gnss=0.2')
    try:
        seconds = float(value)
    except ValueError:
        raise DelayError(f'{text!r}: {value!r} is not a number of seconds') from None
    if not math.isfinite(seconds) or seconds < 0:
        raise DelayError(f'{text!r}: the delay must be finite and >= 0 s, got {value}')
    return topic, seconds


def topic_delays(
    topics: Iterable[str],
    fixed: Mapping[str, float] | None = None,
    random_max: float = 0.0,
    seed: int = 0,
) -> dict[str, float]:
    """Seconds of delay per played topic: ``fixed`` ones as given, every other one uniform in
    [0, random_max) from numpy's default_rng(seed), drawn in sorted topic order (0 when random_max is 0).
    DelayError for a fixed delay on a topic that is not played, or a bad random_max."""
    played = sorted(set(topics))
    fixed = dict(fixed or {})
    unknown = sorted(set(fixed) - set(played))
    if unknown:
        raise DelayError(f'--delay on {unknown}: not played; the played topics are {played}')
    for topic, seconds in fixed.items():
        if not math.isfinite(seconds) or seconds < 0:
            raise DelayError(f'--delay {topic}={seconds}: must be finite and >= 0 s')
    if not math.isfinite(random_max) or random_max < 0:
        raise DelayError(f'--random-delay {random_max}: must be finite and >= 0 s')
    rng = np.random.default_rng(seed)
    out = {}
    for topic in played:
        draw = float(rng.uniform(0.0, random_max)) if random_max > 0 else 0.0
        out[topic] = fixed.get(topic, draw)
    return out


def delayed(
    items: Iterable[tuple[int, str, Any]], delays_ns: Mapping[str, int]
) -> Iterator[tuple[int, int, str, Any]]:
    """(send_ns, log_ns, topic, payload) in send order, send = log + the topic's delay (>= 0; ties in
    log order).  Buffers only the messages whose send time is still ahead of the latest log time."""
    heap: list[tuple[int, int, int, str, Any]] = []
    for seq, (log_ns, topic, payload) in enumerate(items):
        heapq.heappush(heap, (log_ns + delays_ns.get(topic, 0), seq, log_ns, topic, payload))
        # every later message is sent at or after its log time, which is >= this one's
        while heap and heap[0][0] <= log_ns:
            send, _, log, t, p = heapq.heappop(heap)
            yield send, log, t, p
    while heap:
        send, _, log, t, p = heapq.heappop(heap)
        yield send, log, t, p


# ----------------------------------------------------------------------------- playback


@dataclass
class PlayStats:
    """What was played: messages per topic, wall seconds, bag seconds, worst lateness behind schedule."""

    sent: Counter[str] = field(default_factory=Counter)
    wall_s: float = 0.0
    bag_s: float = 0.0
    max_late_s: float = 0.0
    unmatched: list[str] = field(default_factory=list)

    def text(self) -> str:
        topics = ', '.join(f'{t} {n}' for t, n in sorted(self.sent.items()))
        late = f'; at most {self.max_late_s * 1e3:.1f} ms behind schedule'
        return (
            f'played {sum(self.sent.values())} messages ({topics}) in {self.wall_s:.2f} s '
            f'(bag {self.bag_s:.2f} s){late}'
        )


def bag_topics(bag: str | Path, topics: Sequence[str] | None) -> dict[str, str]:
    """topic -> type of the bag's topics to play (all, or ``topics``; BagError names missing ones)."""

    reader = open_reader(bag, warn=None)  # a damaged bag: bag_items' reading of it warns
    try:
        present = {c.topic: c.msgtype for c in reader.connections}
    finally:
        reader.close()
    wanted = list(present) if not topics else list(topics)
    missing = [t for t in wanted if t not in present]
    if missing:
        raise BagError(f'topics {missing} are not in bag {bag}; it has {sorted(present)}')
    return {t: present[t] for t in wanted}


def bag_items(
    bag: str | Path, types: dict[str, str], convert: bool, duration: float | None
) -> Generator[tuple[int, str, Any], None, None]:
    """(log_ns, topic, payload) in log order: payload is the recorded CDR bytes, or an rclpy message when
    converting (ROS 1 bags, ``convert``); only the first ``duration`` seconds when given."""

    reader = open_reader(bag)
    try:
        conns = [c for c in reader.connections if c.topic in types]
        convert = convert or not getattr(reader, 'is2', True)
        classes = {t: message_class(ty) for t, ty in types.items()}
        limit = None if not duration or duration <= 0 else int(duration * 1e9)
        first = None
        for conn, log_ns, raw in reader.messages(connections=conns):
            first = log_ns if first is None else first
            if limit is not None and log_ns - first > limit:
                break
            if convert:
                payload = to_rclpy(reader.deserialize(raw, conn.msgtype), classes[conn.topic])
            else:
                payload = bytes(raw)
            yield log_ns, conn.topic, payload
    finally:
        reader.close()


def wait_for_subscribers(
    publishers: dict[str, Any], topics: Sequence[str], timeout: float, log: Callable[[str], None]
) -> list[str]:
    """Wait until each of ``topics`` has a subscriber (at most ``timeout`` s); returns those still without one."""
    deadline = time.monotonic() + timeout
    waiting = [t for t in topics if t in publishers]
    while waiting and time.monotonic() < deadline:
        waiting = [t for t in waiting if publishers[t].get_subscription_count() == 0]
        if waiting:
            time.sleep(0.02)
    if waiting:
        log(f'play: no subscriber on {waiting} after {timeout:g} s; playing anyway')
    return waiting


def play(
    bag: str | Path,
    rate: float = 1.0,
    clock: bool = False,
    loop: bool = False,
    topics: Sequence[str] | None = None,
    start_delay: float = 0.5,
    wait_timeout: float = 10.0,
    wait_for: Sequence[str] | None = None,
    duration: float | None = None,
    depth: int = DEFAULT_DEPTH,
    convert: bool = False,
    context: Any = None,
    log: Callable[[str], None] | None = None,
    should_stop: Callable[[], bool] = lambda: False,
    start_paused: bool = False,
    delays: Mapping[str, float] | None = None,
    random_delay: float = 0.0,
    delay_seed: int = 0,
) -> PlayStats:
    """Publish the bag with log-time spacing / rate; returns what was sent.  Uses its own rclpy context
    unless one is given; waits (at most 5 s) for reliable subscribers to acknowledge everything at the end.
    ``start_paused``: after the wait for subscribers, start only when a line arrives on stdin.
    ``delays`` (topic -> s), ``random_delay``, ``delay_seed``: see :func:`topic_delays`; DelayError."""

    if rate <= 0:
        raise ValueError(f'--rate must be positive, got {rate}')
    log = log or (lambda text: print(text, file=sys.stderr, flush=True))
    delays_ns: dict[str, int] = {}
    if delays or random_delay:
        chosen = topic_delays(bag_topics(bag, topics), delays, random_delay, delay_seed)
        delays_ns = {t: round(d * 1e9) for t, d in chosen.items()}
        log('play: delays ' + ', '.join(f'{t} {d:.6f} s' for t, d in chosen.items()))
    own = context is None
    if own:
        context = Context()
        rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node(
        f'mm_estimator_player_{os.getpid()}', context=context, start_parameter_services=False
    )
    stats = PlayStats()
    try:
        types = bag_topics(bag, topics)
        qos = QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)
        pubs = {t: node.create_publisher(message_class(ty), t, qos) for t, ty in types.items()}
        clock_pub = None
        if clock:
            clock_pub = node.create_publisher(Clock, '/clock', qos)
        if wait_timeout > 0:
            stats.unmatched = wait_for_subscribers(
                pubs, list(wait_for) if wait_for else list(types), wait_timeout, log
            )
        if start_paused:
            log('play: paused; press Enter to start')
            sys.stdin.readline()
        time.sleep(max(0.0, start_delay))
        t0 = time.perf_counter()
        offset_ns = 0
        while True:
            last_ns = _play_once(
                bag,
                types,
                convert,
                duration,
                pubs,
                clock_pub,
                rate,
                t0,
                offset_ns,
                stats,
                should_stop,
                delays_ns,
            )
            if not loop or should_stop() or last_ns is None:
                break
            offset_ns = last_ns + int(0.1 * 1e9 * rate)  # a 0.1 s (wall) pause between loops
        stats.wall_s = time.perf_counter() - t0
        for pub in [*pubs.values(), *([clock_pub] if clock_pub else [])]:
            pub.wait_for_all_acked(Duration(seconds=5))
    finally:
        node.destroy_node()
        if own:
            context.try_shutdown()
    return stats


def _play_once(
    bag: str | Path,
    types: dict[str, str],
    convert: bool,
    duration: float | None,
    pubs: dict[str, Any],
    clock_pub: Any,
    rate: float,
    t0: float,
    offset_ns: int,
    stats: PlayStats,
    should_stop: Callable[[], bool],
    delays_ns: Mapping[str, int] | None = None,
) -> int | None:
    """One pass over the bag: message k at wall t0 + (offset + send_k − log_0) / rate, send_k = log_k plus
    its topic's delay (:func:`delayed`).  Returns the last offset time."""

    items = bag_items(bag, types, convert, duration)
    firsts: list[
        int
    ] = []  # log_0: the bag's first log time (the first message sent may be a later one)

    def noting_first() -> Iterator[tuple[int, str, Any]]:
        for item in items:
            if not firsts:
                firsts.append(item[0])
            yield item

    at = None
    clock_msg = Clock()
    for send_ns, _log_ns, topic, payload in delayed(noting_first(), delays_ns or {}):
        if should_stop():
            break
        first = firsts[0]
        at = offset_ns + send_ns - first
        target = t0 + at * 1e-9 / rate
        delay = target - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        else:
            stats.max_late_s = max(stats.max_late_s, -delay)
        if clock_pub is not None:
            clock_msg.clock.sec, clock_msg.clock.nanosec = divmod(send_ns, 1_000_000_000)
            clock_pub.publish(clock_msg)
        pubs[topic].publish(payload)
        stats.sent[topic] += 1
        stats.bag_s = max(stats.bag_s, (send_ns - first) * 1e-9)
    items.close()
    return at
