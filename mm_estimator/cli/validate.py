"""``mm-estimator validate``: test each model's innovations for whiteness."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mm_estimator.config.params import load_config
from mm_estimator.io.safety import (
    check_output_dir,
    check_output_file,
    exits_4_when_full,
    write_text_atomic,
)
from mm_estimator.offline.replay import strict_json
from mm_estimator.offline.smooth import check_smoothable, smooth_replay
from mm_estimator.offline.validate import TRUTH_TOPIC, Selection, ValidationError, validate_bag


def _names(text: str) -> list[str]:
    return [s.strip() for s in text.split(',') if s.strip()]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``mm-estimator validate``."""
    parser.add_argument('bag', type=Path, help='input bag (directory, .mcap, .db3 or ROS 1 .bag)')
    parser.add_argument(
        '--params', required=True, type=Path, help='ROS 2 parameters file (see README)'
    )
    parser.add_argument('--model', type=_names, help='validate only this model (NAME[,NAME])')
    parser.add_argument(
        '--report',
        type=Path,
        metavar='DIR',
        help='write PNG figures per model and index.html into DIR',
    )
    parser.add_argument(
        '--smooth',
        action='store_true',
        help='with --report: the smoothed model probabilities beside the filtered ones (replay --smooth)',
    )
    parser.add_argument(
        '--json', type=Path, metavar='FILE', help='write every result field as JSON'
    )
    parser.add_argument(
        '--level', type=float, default=0.05, help='significance level (default 0.05)'
    )
    parser.add_argument(
        '--lags',
        type=int,
        metavar='M',
        help='portmanteau lags m (default: min(25, largest integer below N/10))',
    )
    parser.add_argument(
        '--bonferroni',
        action='store_true',
        help="test a model's C channels at level / (3 C): --level becomes the family-wise level",
    )
    parser.add_argument(
        '--fail-on-reject',
        type=_names,
        metavar='NAME[,NAME]',
        default=[],
        help='exit status 1 when one of these models is rejected (or cannot be tested)',
    )
    parser.add_argument(
        '--when',
        type=_names,
        metavar='MODEL[,MODEL]',
        default=[],
        help='use only samples where the ground truth names one of these models',
    )
    parser.add_argument(
        '--settle',
        type=float,
        default=0.0,
        metavar='SECONDS',
        help='with --when: skip this long after each switch of the true model (default 0)',
    )
    parser.add_argument(
        '--start',
        type=float,
        metavar='SECONDS',
        help='use samples from this time on (seconds since the first measurement)',
    )
    parser.add_argument(
        '--end', type=float, metavar='SECONDS', help='use samples before this time'
    )
    parser.add_argument(
        '--truth-topic',
        default=TRUTH_TOPIC,
        help=f'std_msgs/msg/String topic naming the true model (default {TRUTH_TOPIC})',
    )


@exits_4_when_full('validate')
def main(args: argparse.Namespace) -> int:
    """Run the validation; 0, or 1 when a --fail-on-reject model is rejected, 2 for a bad request."""
    cfg = load_config(args.params)
    inputs = [args.bag, args.params]
    if args.json:
        check_output_file(args.json, '--json', inputs, create_dirs=True)
    if args.report:
        # matplotlib is in the extra 'offline': without it, this says so before any work is done
        from mm_estimator.offline.report import (  # noqa: PLC0415  matplotlib: only --report needs it
            write_report,
        )

        check_output_dir(args.report, '--report', [*inputs, *([args.json] if args.json else [])])
    smooth = getattr(args, 'smooth', False)
    if smooth:
        if not args.report:
            print('mm-estimator validate: --smooth needs --report DIR', file=sys.stderr)
            return 2
        check_smoothable(cfg)
    try:
        missing = [m for m in args.fail_on_reject if m not in (args.model or cfg.model_names)]
        if missing:
            raise ValidationError(
                f'--fail-on-reject {",".join(missing)}: not among the validated models '
                f'{", ".join(args.model or cfg.model_names)}'
            )
        sel = Selection(tuple(args.when), args.settle, args.start, args.end, args.truth_topic)
        result = validate_bag(
            args.bag, cfg, args.model, args.level, args.lags, sel, args.bonferroni
        )
    except ValidationError as exc:
        print(f'mm-estimator validate: {exc}', file=sys.stderr)
        return 2
    if cfg.mode == 'imm':
        print(
            'note: mode imm: each filter restarts from the mixed estimate, so its innovations are not '
            "its own model's; validate in static or floored mode",
            file=sys.stderr,
        )
    print(result.table(), end='')
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(
            args.json, json.dumps(strict_json(result.to_dict()), allow_nan=False) + '\n', '--json'
        )
        print(f'json: {args.json}')
    if args.report:
        smoothed = None
        if smooth:
            arrays = smooth_replay(args.bag, cfg, keep=True).arrays
            if len(arrays.get('stamps', ())):
                t = (arrays['stamps'] - arrays['stamps'][0]) * 1e-9
                smoothed = (t, arrays['smoothed_probabilities'])
        index = write_report(result, args.report, smoothed)
        print(f'report: {index}')
    status = 0
    for model in args.fail_on_reject:
        v = result.verdict(model)
        if v is not True:
            print(
                f'model {model} {"is rejected" if v is False else "could not be tested"}',
                file=sys.stderr,
            )
            status = 1
    return status
