"""``mm-estimator echo TOPIC``: print the messages of a topic (ros2 topic echo)."""

from __future__ import annotations

import argparse

from mm_estimator.ros.echo import echo_topic


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('topic', help='topic name, e.g. /mm_estimator/model_probabilities')
    parser.add_argument(
        '--count', type=int, default=0, help='exit after N messages (0: run until interrupted)'
    )
    parser.add_argument(
        '--timeout',
        type=float,
        default=0.0,
        help='exit with status 1 after S seconds (0: no limit; also bounds the wait for the '
        'topic to appear in the graph)',
    )
    parser.add_argument(
        '--field', default='', help='print only this field, e.g. pose.pose.position'
    )
    parser.add_argument('--no-arr', action='store_true', help='print arrays as their length only')
    parser.add_argument(
        '--type',
        dest='type_name',
        default='',
        help='message type (default: discovered from the publishers in the graph)',
    )


def main(args: argparse.Namespace) -> int:
    """Print messages until --count or --timeout (:func:`~mm_estimator.ros.echo.echo_topic`)."""
    return echo_topic(args)
