"""The ``mm-estimator`` command: one subcommand per module of this package, imported on demand.

:data:`COMMANDS` names each command's module (pip's pattern): ``mm-estimator --help`` imports none of them,
``mm-estimator replay ...`` imports only :mod:`mm_estimator.cli.replay` (no Dask, pyarrow or matplotlib),
so a command costs only the start-up of what it uses.  A command whose optional dependency is not installed
says in one line what to install (:data:`MISSING`) and exits 2.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import sys
from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class Command:
    """A subcommand: ``module`` (imported when the command runs) provides ``add_arguments(parser)`` and
    ``main(args) -> int``."""

    name: str
    module: str
    help: str
    description: str


COMMANDS = (
    Command(
        'simulate',
        'mm_estimator.cli.simulate',
        'record a scenario of the simulator as an MCAP rosbag2',
        'Simulate a scenario and write it, with ground truth, as a rosbag2 (MCAP).',
    ),
    Command(
        'replay',
        'mm_estimator.cli.replay',
        'run the bank over a bag and write the output contract',
        'Replay a bag (rosbag2 sqlite3/MCAP or ROS 1) through the filter bank in header-stamp order; '
        'write the output topics to an MCAP rosbag2.',
    ),
    Command(
        'validate',
        'mm_estimator.cli.validate',
        "test each model's innovations for whiteness (run test, portmanteau, ACF, normality, NIS)",
        'Replay a bag through the bank and test, per model and measurement channel, whether the '
        'whitened innovations are white; optional figures + index.html, JSON, and an exit status for CI.',
    ),
    Command(
        'fit',
        'mm_estimator.cli.fit',
        "maximum-likelihood estimate of a linear model's parameters from a bag",
        'Estimate parameters of one linear model by maximum likelihood of the Kalman filter innovations '
        'over a bag; report standard errors, correlations, AIC/BIC and a likelihood-ratio test; '
        'optionally write the fitted parameters file.',
    ),
    Command(
        'batch',
        'mm_estimator.cli.batch',
        'replay, validate or fit many bags (and parameter sweeps) on Dask',
        'Run replay, validate or fit over many bags, optionally over a sweep of parameter values, on a '
        'Dask LocalCluster or an existing scheduler; one results table (Parquet and CSV) with a row '
        'per bag and sweep point.',
    ),
    Command(
        'play',
        'mm_estimator.cli.play',
        "publish a bag's messages with their recorded timing (ros2 bag play)",
        'Publish the messages of a bag on their recorded topics with their recorded timing, optionally '
        '/clock; for users and tests without ros2 bag play.',
    ),
    Command(
        'import-rl',
        'mm_estimator.cli.import_rl',
        "convert a robot_localization ekf/ukf node's parameters file",
        "Convert a robot_localization ekf/ukf node's ros__parameters into this project's parameters "
        "file: one omnidirectional model (RL's filter) and RL's sensors as measurements; unmapped "
        'keys on stderr.',
    ),
    Command(
        'echo',
        'mm_estimator.cli.echo',
        'print the messages of a topic (ros2 topic echo)',
        'Print the messages of a topic as ros2 topic echo does; the type is found in the ROS graph.',
    ),
)

OFFLINE_EXTRA = "pip install 'mm_estimator[offline]'"
ROS = (
    'it comes with ROS 2 Jazzy (source /opt/ros/jazzy/setup.bash), or pip install '
    '"ros-jazzy-rclpy[fastrtps]" ros-jazzy-common-interfaces (the wheels of requirements.txt)'
)
MISSING = {
    **dict.fromkeys(('dask', 'distributed', 'pyarrow', 'matplotlib'), OFFLINE_EXTRA),
    **dict.fromkeys(
        (
            'rclpy',
            'rcl_interfaces',
            'rosidl_runtime_py',
            'std_msgs',
            'std_srvs',
            'geometry_msgs',
            'sensor_msgs',
            'nav_msgs',
            'diagnostic_msgs',
            'rosgraph_msgs',
        ),
        ROS,
    ),
}
"""Optional top-level modules -> what installs them (setup.py's extra ``offline``, or ROS 2)."""


def missing_dependency(exc: ModuleNotFoundError) -> str | None:
    """What to install for a missing optional module (None: not an optional dependency, a real error)."""
    return MISSING.get((exc.name or '').split('.')[0])


def missing_line(what: str, exc: ModuleNotFoundError) -> str:
    """The one line for a missing optional module: what needs it, the module, and what installs it."""
    return f'{what} needs {exc.name}, which is not installed: {missing_dependency(exc)}'


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The parser; with ``argv``, only the command it names (its first word) is imported and given its
    arguments (the others are listed with their help only); without, every command is."""
    chosen = None if argv is None else next((a for a in argv if not a.startswith('-')), '')
    parser = argparse.ArgumentParser(
        prog='mm-estimator',
        description='Multi-model estimator for ROS 2: '
        'a bank of Kalman filters with model probabilities and model validation.',
    )
    sub = parser.add_subparsers(dest='command', required=True, metavar='COMMAND')
    for command in COMMANDS:
        p = sub.add_parser(command.name, help=command.help, description=command.description)
        if chosen is None or chosen == command.name:
            module = importlib.import_module(command.module)
            module.add_arguments(p)
            p.set_defaults(run=module.main)
    return parser


INTERRUPTIBLE = ('replay', 'validate', 'fit')
"""Commands that SIGINT / SIGTERM stop cleanly: outputs finalised, one line, exit 130 / 143."""


def main(argv: Sequence[str] | None = None) -> int:
    """Exit status: 0, 1 (validate --fail-on-reject), 2 bad parameters, a refused path or a missing optional
    dependency, 3 an unusable bag, 130 / 143 interrupted by SIGINT / SIGTERM."""
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = build_parser(argv).parse_args(argv)
    except ModuleNotFoundError as exc:
        if missing_dependency(exc) is None:
            raise
        word = next((a for a in argv if not a.startswith('-')), '')
        print(missing_line(f'mm-estimator {word}', exc), file=sys.stderr)
        return 2
    # noqa below: imported once a command is chosen, so that --help costs no config, bag or kernel import
    from mm_estimator.config.params import ConfigError  # noqa: PLC0415  after --help (start-up)
    from mm_estimator.io.bagio import BagError  # noqa: PLC0415  after --help (start-up)
    from mm_estimator.io.safety import (  # noqa: PLC0415  after --help (start-up)
        Interrupted,
        OutputError,
        interruptible,
    )

    guard = interruptible() if args.command in INTERRUPTIBLE else contextlib.nullcontext()
    try:
        with guard:
            return int(args.run(args) or 0)
    except ModuleNotFoundError as exc:
        if missing_dependency(exc) is None:
            raise
        print(missing_line(f'mm-estimator {args.command}', exc), file=sys.stderr)
        return 2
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
