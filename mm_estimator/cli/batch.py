"""``mm-estimator batch replay|validate|fit``: a command over many bags (and sweep points) on Dask."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from mm_estimator.cli.fit import _bound
from mm_estimator.cli.fit import _names as _fit_names
from mm_estimator.cli.validate import _names
from mm_estimator.config.params import ConfigError
from mm_estimator.offline.batch import (
    STATUS_OK,
    BatchError,
    collect_inputs,
    failure_lines,
    make_tasks,
    open_client,
    parse_sweep,
    run_batch,
)
from mm_estimator.offline.fit import METHODS
from mm_estimator.offline.sweep import format_ranking, rank_points, write_sweep
from mm_estimator.offline.validate import TRUTH_TOPIC

INTERRUPTED = 130


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        'bags',
        nargs='*',
        type=Path,
        metavar='BAG',
        help='bags (rosbag2 directory, .mcap, .db3 or ROS 1 .bag), or directories searched for bags',
    )
    p.add_argument(
        '--manifest',
        type=Path,
        help='a file with one bag per line, optionally followed by its own parameters file '
        '(BAG [PARAMS]; # comments; paths relative to the manifest)',
    )
    p.add_argument(
        '--params', type=Path, help='parameters file of every bag without its own (see README)'
    )
    p.add_argument(
        '--results',
        required=True,
        type=Path,
        help='directory of the results table (<command>.parquet, .csv) and per-bag outputs (runs/)',
    )
    p.add_argument(
        '--sweep',
        action='append',
        default=[],
        metavar='NAME=V1,V2,...',
        help='run every bag at each value of the scalar parameter NAME (e.g. model.cv.q, '
        'min_probability); repeatable: the cartesian product',
    )
    p.add_argument(
        '--scheduler',
        metavar='tcp://HOST:8786',
        help='use this Dask scheduler (default: a LocalCluster on this machine)',
    )
    p.add_argument(
        '--workers',
        type=int,
        help='worker processes of the local cluster (default: one per core)',
    )
    p.add_argument(
        '--memory-limit',
        default='auto',
        help="memory per local worker before its nanny restarts it, e.g. 2GiB (default 'auto')",
    )
    p.add_argument(
        '--resume',
        action='store_true',
        help='skip the bags (and sweep points) whose results are present from an earlier run',
    )
    p.add_argument('--quiet', action='store_true', help='no progress bar')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """batch {replay,validate,fit} BAG... [--manifest FILE] --params FILE --results DIR [...]."""
    sub = parser.add_subparsers(dest='batch_command', required=True, metavar='COMMAND')
    p = sub.add_parser('replay', help='replay every bag: the replay summary per bag')
    _common(p)
    p.add_argument(
        '--no-truth',
        dest='truth',
        action='store_false',
        help='do not read /ground_truth/model for the truth share (saves a second open of each bag)',
    )
    p.add_argument(
        '--write-bags',
        action='store_true',
        help='write each output bag to <results>/runs/<bag>-<hash>/output',
    )

    p = sub.add_parser('validate', help='validate every bag: the whiteness verdicts per bag')
    _common(p)
    p.add_argument('--model', type=_names, help='validate only these models (NAME[,NAME])')
    p.add_argument('--level', type=float, default=0.05, help='significance level (0.05)')
    p.add_argument('--lags', type=int, metavar='M', help='portmanteau lags (default as validate)')
    p.add_argument('--bonferroni', action='store_true', help='as validate --bonferroni')
    p.add_argument('--when', type=_names, default=[], metavar='MODEL[,MODEL]')
    p.add_argument('--settle', type=float, default=0.0, metavar='SECONDS')
    p.add_argument('--start', type=float, metavar='SECONDS')
    p.add_argument('--end', type=float, metavar='SECONDS')
    p.add_argument('--truth-topic', default=TRUTH_TOPIC)
    p.add_argument(
        '--report',
        action='store_true',
        help='write each report (figures, index.html) to <results>/runs/<bag>-<hash>/report',
    )

    p = sub.add_parser('fit', help='fit every bag: the estimates per bag')
    _common(p)
    p.add_argument('--estimate', required=True, type=_fit_names, help='as fit --estimate')
    p.add_argument('--model', help='the linear model to fit (default: the first linear one)')
    p.add_argument('--compare', type=_fit_names, default=None, metavar='NAME[,NAME]|none')
    p.add_argument('--positive', type=_fit_names, default=None)
    p.add_argument('--bound', type=_bound, action='append', default=[], metavar='NAME=LOW:HIGH')
    p.add_argument('--method', default='L-BFGS-B', choices=METHODS)


def options(args: argparse.Namespace) -> dict[str, Any]:
    """The command's own options, as the task carries them (plain data)."""
    if args.batch_command == 'replay':
        return {'write_bags': args.write_bags, 'truth': args.truth}
    if args.batch_command == 'validate':
        return {
            'models': args.model,
            'level': args.level,
            'lags': args.lags,
            'bonferroni': args.bonferroni,
            'when': list(args.when),
            'settle': args.settle,
            'start': args.start,
            'end': args.end,
            'truth_topic': args.truth_topic,
            'report': args.report,
        }
    return {
        'estimate': list(args.estimate),
        'model': args.model,
        'compare': args.compare,
        'positive': args.positive,
        'bounds': {name: list(rng) for name, rng in args.bound},
        'method': args.method,
    }


def main(args: argparse.Namespace) -> int:
    """0 when every row is ok, 1 when some failed, 2 for a bad request, 130 after Ctrl-C."""
    try:
        return _main(args)
    except KeyboardInterrupt:
        print(
            f'mm-estimator batch: interrupted; the finished rows are kept in {args.results}/runs '
            '(--resume goes on from them)',
            file=sys.stderr,
        )
        return INTERRUPTED


def _main(args: argparse.Namespace) -> int:
    command = args.batch_command
    try:
        inputs = collect_inputs(args.bags, args.manifest, args.params)
        axes = parse_sweep(args.sweep)
        tasks = make_tasks(command, inputs, args.results, options(args), axes)
    except BatchError as exc:
        print(f'mm-estimator batch: {exc}', file=sys.stderr)
        return 2
    except ConfigError as exc:
        print(f'mm-estimator batch: bad parameters: {exc}', file=sys.stderr)
        return 2
    if args.workers is not None and args.scheduler:
        print(
            'mm-estimator batch: --workers sizes the local cluster; with --scheduler the '
            "cluster's own workers run the tasks",
            file=sys.stderr,
        )
        return 2
    if args.workers is not None and args.workers < 1:
        print('mm-estimator batch: --workers must be at least 1', file=sys.stderr)
        return 2
    with open_client(args.scheduler, args.workers, args.memory_limit) as client:
        result = run_batch(client, tasks, args.results, args.resume, not args.quiet)
    if result.interrupted:
        print(
            f'mm-estimator batch: interrupted; {len(result.rows)} of {len(tasks)} rows kept in '
            f'{args.results}',
            file=sys.stderr,
        )
        return INTERRUPTED
    ok = sum(1 for r in result.rows if r.get('status') == STATUS_OK)
    print(
        f'{command}: {len(tasks)} runs ({len(inputs)} bags x {len(tasks) // max(len(inputs), 1)} '
        f'parameter sets): {ok} ok, {len(tasks) - ok} failed; computed {result.computed}, '
        f'skipped {result.skipped} (--resume)'
    )
    for line in failure_lines(result.rows):
        print(f'failed: {line}', file=sys.stderr)
    for path in result.files:
        print(f'table: {path}')
    if axes:
        names = [n for n, _ in axes]
        points = rank_points(result.rows, names)
        files = write_sweep(points, names, args.results, command)
        print(format_ranking(points, names))
        for path in files:
            print(f'sweep: {path}')
    return 0 if ok == len(tasks) else 1
