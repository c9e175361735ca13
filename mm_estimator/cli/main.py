"""The ``mm-estimator`` command: one subcommand per module of this package."""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from types import ModuleType

from mm_estimator.cli import batch, echo, fit, import_rl, play, replay, simulate, validate
from mm_estimator.config.params import ConfigError
from mm_estimator.io.bagio import BagError
from mm_estimator.io.safety import Interrupted, OutputError, interruptible


@dataclass(frozen=True)
class Command:
    """A subcommand: its module provides ``add_arguments(parser)`` and ``main(args) -> int``."""

    name: str
    module: ModuleType
    help: str
    description: str


COMMANDS = (
    Command(
        'simulate',
        simulate,
        'record a scenario of the simulator as an MCAP rosbag2',
        'Simulate a scenario and write it, with ground truth, as a rosbag2 (MCAP).',
    ),
    Command(
        'replay',
        replay,
        'run the bank over a bag and write the output contract',
        'Replay a bag (rosbag2 sqlite3/MCAP or ROS 1) through the filter bank in header-stamp order; '
        'write the output topics to an MCAP rosbag2.',
    ),
    Command(
        'validate',
        validate,
        "test each model's innovations for whiteness (run test, portmanteau, ACF, normality, NIS)",
        'Replay a bag through the bank and test, per model and measurement channel, whether the '
        'whitened innovations are white; optional figures + index.html, JSON, and an exit status for CI.',
    ),
    Command(
        'fit',
        fit,
        "maximum-likelihood estimate of a linear model's parameters from a bag",
        'Estimate parameters of one linear model by maximum likelihood of the Kalman filter innovations '
        'over a bag; report standard errors, correlations, AIC/BIC and a likelihood-ratio test; '
        'optionally write the fitted parameters file.',
    ),
    Command(
        'batch',
        batch,
        'replay, validate or fit many bags (and parameter sweeps) on Dask',
        'Run replay, validate or fit over many bags, optionally over a sweep of parameter values, on a '
        'Dask LocalCluster or an existing scheduler; one results table (Parquet and CSV) with a row '
        'per bag and sweep point.',
    ),
    Command(
        'play',
        play,
        "publish a bag's messages with their recorded timing (ros2 bag play)",
        'Publish the messages of a bag on their recorded topics with their recorded timing, optionally '
        '/clock; for users and tests without ros2 bag play.',
    ),
    Command(
        'import-rl',
        import_rl,
        "convert a robot_localization ekf/ukf node's parameters file",
        "Convert a robot_localization ekf/ukf node's ros__parameters into this project's parameters file: one omnidirectional model (RL's filter) and RL's sensors as measurements; unmapped keys on stderr.",
    ),
    Command(
        'echo',
        echo,
        'print the messages of a topic (ros2 topic echo)',
        'Print the messages of a topic as ros2 topic echo does; the type is found in the ROS graph.',
    ),
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='mm-estimator',
        description='Multi-model estimator for ROS 2: '
        'a bank of Kalman filters with model probabilities and model validation.',
    )
    sub = parser.add_subparsers(dest='command', required=True, metavar='COMMAND')
    for command in COMMANDS:
        p = sub.add_parser(command.name, help=command.help, description=command.description)
        command.module.add_arguments(p)
        p.set_defaults(run=command.module.main)
    return parser


INTERRUPTIBLE = ('replay', 'validate', 'fit')
"""Commands that SIGINT / SIGTERM stop cleanly: outputs finalised, one line, exit 130 / 143."""


def main(argv: Sequence[str] | None = None) -> int:
    """Exit status: 0, 1 (validate --fail-on-reject), 2 bad parameters or a refused path, 3 an unusable bag,
    130 / 143 interrupted by SIGINT / SIGTERM."""
    args = build_parser().parse_args(argv)
    guard = interruptible() if args.command in INTERRUPTIBLE else contextlib.nullcontext()
    try:
        with guard:
            return int(args.run(args) or 0)
    except ConfigError as exc:
        print(f'mm-estimator: bad parameters: {exc}', file=sys.stderr)
        return 2
    except OutputError as exc:
        print(f'mm-estimator {args.command}: {exc}', file=sys.stderr)
        return 2
    except BagError as exc:
        print(f'mm-estimator: {exc}', file=sys.stderr)
        return 3
    except Interrupted as exc:
        print(
            f'mm-estimator {args.command}: interrupted by {exc.name}'
            + (f' {exc.note}' if exc.note else '; nothing written'),
            file=sys.stderr,
        )
        return exc.status
    except BrokenPipeError:
        return 0


if __name__ == '__main__':
    sys.exit(main())
