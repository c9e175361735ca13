"""``mm-estimator simulate``: record a scenario of the simulator as an MCAP rosbag2."""

from __future__ import annotations

import argparse
import pathlib
import sys

from mm_estimator.offline.simulate import SCENARIOS, simulate


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``simulate`` arguments: SCENARIO --seed N --output DIR [--duration S]."""
    parser.add_argument(
        'scenario',
        choices=list(SCENARIOS),
        metavar='SCENARIO',
        help='one of: ' + ', '.join(SCENARIOS),
    )
    parser.add_argument('--seed', type=int, default=1, help='random seed (default 1)')
    parser.add_argument(
        '--output',
        type=pathlib.Path,
        required=True,
        help='bag directory to create (must not exist)',
    )
    parser.add_argument(
        '--duration',
        type=float,
        default=None,
        help='duration in seconds (default: the scenario default)',
    )


def main(args: argparse.Namespace) -> int:
    """Run ``simulate`` from parsed arguments; 0 on success, 1 on error."""
    try:
        path = simulate(args.scenario, args.seed, args.output, args.duration)
    except (ValueError, FileExistsError) as exc:
        print(f'mm-estimator simulate: error: {exc}', file=sys.stderr)
        return 1
    print(f'wrote {path}')
    return 0
