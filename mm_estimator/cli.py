"""The ``mm-estimator`` command: simulate, replay, validate, fit, play and echo."""
from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path
from typing import Callable, Sequence

from .bagio import BagError
from .params import ConfigError, load_config


def _module_command(name: str, module: str, help_: str, description: str
                    ) -> Callable[[argparse._SubParsersAction], None]:
    """A subcommand whose module provides ``add_arguments(parser)`` and ``main(args) -> int``."""
    def add(sub: argparse._SubParsersAction) -> None:
        mod = importlib.import_module(f'.{module}', __package__)
        p = sub.add_parser(name, help=help_, description=description)
        mod.add_arguments(p)
        p.set_defaults(run=mod.main)
    return add


def _replay(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser('replay', help='run the bank over a bag and write the output contract',
                       description='Replay a bag (rosbag2 sqlite3/MCAP or ROS 1) through the filter bank in '
                                   'header-stamp order; write the output topics to an MCAP rosbag2.')
    p.add_argument('bag', type=Path, help='input bag (directory, .mcap, .db3 or ROS 1 .bag)')
    p.add_argument('--params', required=True, type=Path, help='ROS 2 parameters file (see README)')
    p.add_argument('--output', type=Path, help='output bag directory (MCAP rosbag2); without it nothing is written')
    p.add_argument('--overwrite', action='store_true', help='replace an existing output bag')
    p.add_argument('--summary', type=Path, help='write the summary as JSON')
    p.add_argument('--quiet', action='store_true', help='no progress bar')
    p.set_defaults(run=run_replay)


def run_replay(args: argparse.Namespace) -> int:
    from .replay import format_summary, replay, write_summary
    cfg = load_config(args.params)
    result = replay(args.bag, cfg, args.output, overwrite=args.overwrite, progress=not args.quiet)
    summary = result.summary()
    print(format_summary(summary))
    if args.output:
        print(f'output bag: {args.output}')
    if args.summary:
        write_summary(args.summary, summary)
    return 0


COMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [
    _module_command('simulate', 'simulate', 'record a scenario of the simulator as an MCAP rosbag2',
                    'Simulate a scenario and write it, with ground truth, as a rosbag2 (MCAP).'),
    _replay,
    _module_command('validate', 'validate', "test each model's innovations for whiteness (run test, portmanteau, "
                    'ACF, normality, NIS)',
                    'Replay a bag through the bank and test, per model and measurement channel, whether the '
                    'whitened innovations are white; optional figures + index.html, JSON, and an exit status for CI.'),
    _module_command('fit', 'fit', "maximum-likelihood estimate of a linear model's parameters from a bag",
                    'Estimate parameters of one linear model by maximum likelihood of the Kalman filter innovations '
                    'over a bag; report standard errors, correlations, AIC/BIC and a likelihood-ratio test; '
                    'optionally write the fitted parameters file.'),
    _module_command('play', 'player', "publish a bag's messages with their recorded timing (ros2 bag play)",
                    'Publish the messages of a bag on their recorded topics with their recorded timing, optionally '
                    '/clock; for users and tests without ros2 bag play.'),
    _module_command('echo', 'echo', 'print the messages of a topic (ros2 topic echo)',
                    'Print the messages of a topic as ros2 topic echo does; the type is found in the ROS graph.'),
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='mm-estimator', description='Multi-model estimator for ROS 2: '
                                     'a bank of Kalman filters with model probabilities and model validation.')
    sub = parser.add_subparsers(dest='command', required=True, metavar='COMMAND')
    for add in COMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except ConfigError as exc:
        print(f'mm-estimator: bad parameters: {exc}', file=sys.stderr)
        return 2
    except BagError as exc:
        print(f'mm-estimator: {exc}', file=sys.stderr)
        return 3
    except BrokenPipeError:
        return 0


if __name__ == '__main__':
    sys.exit(main())
