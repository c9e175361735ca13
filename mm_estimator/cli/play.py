"""``mm-estimator play``: publish a bag's messages with their recorded timing (ros2 bag play)."""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from mm_estimator.io.bagio import BagError
from mm_estimator.ros.player import DEFAULT_DEPTH, DelayError, parse_delay, play


def _delay(text: str) -> tuple[str, float]:
    try:
        return parse_delay(text)
    except DelayError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not a number of seconds') from None
    if not value >= 0 or value == float('inf'):
        raise argparse.ArgumentTypeError(f'must be finite and >= 0 s, got {text}')
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        'bag', type=Path, help='bag to play (rosbag2 directory, .mcap, .db3 or ROS 1 .bag)'
    )
    parser.add_argument(
        '--rate', type=float, default=1.0, help='playback speed factor (default 1.0)'
    )
    parser.add_argument(
        '--clock',
        action='store_true',
        help='also publish /clock (rosgraph_msgs/msg/Clock) with the log time of each message',
    )
    parser.add_argument(
        '--loop', action='store_true', help='play again from the start until interrupted'
    )
    parser.add_argument(
        '--topics', nargs='+', metavar='TOPIC', help='play only these topics (default: all)'
    )
    parser.add_argument(
        '--duration', type=float, default=0.0, help='play only the first S seconds of the bag'
    )
    parser.add_argument(
        '--start-delay',
        type=float,
        default=0.5,
        help='seconds to wait after the subscribers are matched, before the first message (0.5)',
    )
    parser.add_argument(
        '--wait-for',
        nargs='+',
        metavar='TOPIC',
        help='topics that must have a subscriber before playing (default: every played topic)',
    )
    parser.add_argument(
        '--wait-timeout',
        type=float,
        default=10.0,
        help='at most this many seconds of waiting for subscribers (0: do not wait; default 10)',
    )
    parser.add_argument(
        '--depth',
        type=int,
        default=DEFAULT_DEPTH,
        help=f'history depth of the reliable publishers (default {DEFAULT_DEPTH})',
    )
    parser.add_argument(
        '--start-paused',
        action='store_true',
        help='after the wait for subscribers, start when a line (Enter) arrives on stdin',
    )
    parser.add_argument(
        '--convert',
        action='store_true',
        help='deserialise and convert each message to rclpy '
        'instead of publishing the recorded CDR bytes (always done for ROS 1 bags)',
    )
    parser.add_argument(
        '--delay',
        type=_delay,
        action='append',
        default=[],
        metavar='TOPIC=SECONDS',
        help="send TOPIC's messages SECONDS (bag time) after their log time, header stamps unchanged, "
        'so that they arrive after later-stamped messages of other topics (repeatable)',
    )
    parser.add_argument(
        '--random-delay',
        type=_seconds,
        default=0.0,
        metavar='MAX',
        help='delay every played topic without --delay by a random constant in [0, MAX) s '
        '(drawn with --delay-seed; the delays are printed on stderr)',
    )
    parser.add_argument(
        '--delay-seed', type=int, default=0, help='seed of --random-delay (default 0)'
    )
    parser.add_argument('--quiet', action='store_true', help='no summary line')


def main(args: argparse.Namespace) -> int:
    """Play once (or with --loop until SIGINT); 0 when done, 2 for a --delay on a topic not played,
    3 for an unreadable bag or missing topics."""
    stop: list[int] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stop.append(signum))
    try:
        stats = play(
            args.bag,
            rate=args.rate,
            clock=args.clock,
            loop=args.loop,
            topics=args.topics,
            start_delay=args.start_delay,
            wait_timeout=args.wait_timeout,
            wait_for=args.wait_for,
            duration=args.duration,
            depth=args.depth,
            convert=args.convert,
            should_stop=lambda: bool(stop),
            start_paused=args.start_paused,
            delays=dict(args.delay),
            random_delay=args.random_delay,
            delay_seed=args.delay_seed,
        )
    except DelayError as exc:
        print(f'play: {exc}', file=sys.stderr)
        return 2
    except (BagError, ValueError) as exc:
        print(f'play: {exc}', file=sys.stderr)
        return 3
    if not args.quiet:
        print(stats.text(), flush=True)
    return 0
