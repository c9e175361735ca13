"""``mm-estimator fit``: maximum-likelihood estimates of model parameters from a bag."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mm_estimator.config.params import load_config
from mm_estimator.io.safety import (
    GUARD,
    check_output_file,
    exits_4_when_full,
    replace_durably,
    write_text_atomic,
)
from mm_estimator.offline.fit import DEFAULT_RANGE, METHODS, FitError, fit_bag, write_fitted
from mm_estimator.offline.replay import strict_json


def _names(text: str) -> list[str]:
    text = text.strip()
    if text.lower() in ('', 'none', '-'):
        return []
    return [t.strip() for t in text.split(',') if t.strip()]


def _bound(text: str) -> tuple[str, tuple[float | None, float | None]]:
    try:
        name, rng = text.split('=', 1)
        lo, hi = rng.split(':', 1)
        return name.strip(), (float(lo) if lo.strip() else None, float(hi) if hi.strip() else None)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f'--bound takes NAME=LOW:HIGH (either side may be empty), got {text!r}'
        ) from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """fit BAG --params FILE --estimate NAME[,NAME...] [--model M] [--output FITTED.yaml] [--compare ...]."""
    parser.add_argument(
        'bag', type=Path, help='input bag (rosbag2 directory, .mcap, .db3 or ROS 1 .bag)'
    )
    parser.add_argument(
        '--params', required=True, type=Path, help='ROS 2 parameters file (see README)'
    )
    parser.add_argument(
        '--estimate',
        required=True,
        type=_names,
        help='comma-separated parameters to estimate: names in model.<M>.parameter_names, q '
        '(q[<axis>] per axis) of a kinematic kind, or r:<measurement> for a measurement variance '
        '(noise: variances; r:<measurement>[i], i = 0, 1, 2 for the body axes of a rotate_by one)',
    )
    parser.add_argument(
        '--model',
        help='the model to fit (default: the first model of kind linear, else the first kinematic '
        'one)',
    )
    parser.add_argument(
        '--output', type=Path, help='write the parameters file with the fitted values'
    )
    parser.add_argument(
        '--compare',
        type=_names,
        default=None,
        metavar='NAME[,NAME]|none',
        help='likelihood-ratio test against the nested model in which only these of the '
        'estimated parameters are free (the others at their configured values); '
        '"none": all fixed',
    )
    parser.add_argument(
        '--positive',
        type=_names,
        default=None,
        help='parameters estimated through log (default: those with a start value > 0)',
    )
    parser.add_argument(
        '--bound',
        type=_bound,
        action='append',
        default=[],
        metavar='NAME=LOW:HIGH',
        help='bounds of a parameter in its own units (repeatable); default for a positive '
        f'parameter: [start/{DEFAULT_RANGE:g}, start*{DEFAULT_RANGE:g}]',
    )
    parser.add_argument(
        '--method',
        default='L-BFGS-B',
        choices=METHODS,
        help='optimiser of scipy.optimize.minimize on the (log-)transformed vector: L-BFGS-B '
        '(default; central-difference gradient), trust-exact (central-difference gradient '
        'and Hessian), Nelder-Mead or Powell (no derivatives)',
    )
    parser.add_argument('--summary', type=Path, help='write the result as JSON')
    parser.add_argument('--quiet', action='store_true', help='no progress lines on stderr')


@exits_4_when_full('fit')
def main(args: argparse.Namespace) -> int:
    """Run the fit; print the table; exit 0, or 2 with a message for a request that cannot be fitted."""
    cfg = load_config(args.params)
    inputs = [args.bag, args.params]
    if args.output:
        check_output_file(args.output, '--output', inputs)
    if args.summary:
        check_output_file(
            args.summary, '--summary', [*inputs, *([args.output] if args.output else [])]
        )
    progress = None if args.quiet else (lambda text: print(text, file=sys.stderr, flush=True))
    try:
        result = fit_bag(
            args.bag,
            cfg,
            args.estimate,
            args.model,
            positive=args.positive,
            bounds=dict(args.bound),
            compare=args.compare,
            method=args.method,
            progress=progress,
        )
    except FitError as exc:
        print(f'mm-estimator fit: {exc}', file=sys.stderr)
        return 2
    print(result.format())
    if args.output:
        with GUARD:  # under a temporary name beside it, then moved into place
            tmp = args.output.with_name(f'.{args.output.name}.tmp')
            try:
                write_fitted(tmp, cfg, result)
                replace_durably(tmp, args.output)
            except BaseException:
                tmp.unlink(missing_ok=True)
                raise
        print(f'fitted parameters: {args.output}')
    if args.summary:
        write_text_atomic(
            args.summary,
            json.dumps(strict_json(result.to_dict()), indent=2, allow_nan=False) + '\n',
            '--summary',
        )
    return 0
