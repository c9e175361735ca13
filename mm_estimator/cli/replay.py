"""``mm-estimator replay BAG``: run the bank over a bag and write the output contract."""

from __future__ import annotations

import argparse
from pathlib import Path

from mm_estimator.config.params import ConfigError, load_config
from mm_estimator.io.safety import check_output_bag, check_output_file, exits_4_when_full
from mm_estimator.offline.replay import format_summary, output_topics, replay, write_summary
from mm_estimator.offline.smooth import check_smoothable, format_smoothed, smooth_replay
from mm_estimator.offline.smooth import output_topics as smoothed_output_topics


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('bag', type=Path, help='input bag (directory, .mcap, .db3 or ROS 1 .bag)')
    parser.add_argument(
        '--params', required=True, type=Path, help='ROS 2 parameters file (see README)'
    )
    parser.add_argument(
        '--output',
        type=Path,
        help='output bag directory (MCAP rosbag2); without it nothing is written',
    )
    parser.add_argument(
        '--overwrite',
        action='store_true',
        help='replace an existing output bag that replay wrote (never anything else)',
    )
    parser.add_argument(
        '--output-rate',
        type=float,
        default=0.0,
        metavar='HZ',
        help='outputs at HZ on the bag time (ticks t0 + k/HZ, each predicted from the latest estimate), '
        'as the node with output.rate; output.publish_on both: and on each measurement',
    )
    parser.add_argument('--summary', type=Path, help='write the summary as JSON')
    parser.add_argument('--quiet', action='store_true', help='no progress bar')
    parser.add_argument(
        '--smooth',
        action='store_true',
        help='also the fixed-interval smoothed estimates (<ns>/smoothed/...; see README "Offline smoothing")',
    )


@exits_4_when_full('replay')
def main(args: argparse.Namespace) -> int:
    """Replay the bag; print the summary; 0 on success, 4 when an output does not fit."""
    cfg = load_config(args.params)
    inputs = [args.bag, args.params]
    smooth = getattr(args, 'smooth', False)
    if smooth and args.output_rate:
        raise ConfigError(
            "--smooth and --output-rate cannot be combined (the smoother smooths the measurements' outputs)"
        )
    if args.output_rate < 0 or args.output_rate != args.output_rate:
        raise ConfigError(f'--output-rate must be a positive number of Hz, got {args.output_rate}')
    if smooth:
        check_smoothable(cfg)
    if args.output:
        topics = smoothed_output_topics(cfg) if smooth else output_topics(cfg)
        check_output_bag(args.output, args.overwrite, inputs, topics)
    if args.summary:
        check_output_file(
            args.summary, '--summary', [*inputs, *([args.output] if args.output else [])]
        )
    if smooth:
        smoothed = smooth_replay(
            args.bag, cfg, args.output, overwrite=args.overwrite, progress=not args.quiet
        )
        summary = smoothed.summary()
        print(format_summary(summary))
        print(format_smoothed(summary))
    else:
        result = replay(
            args.bag,
            cfg,
            args.output,
            overwrite=args.overwrite,
            progress=not args.quiet,
            output_rate=args.output_rate,
        )
        summary = result.summary()
        print(format_summary(summary))
    if args.output:
        print(f'output bag: {args.output}')
    if args.summary:
        write_summary(args.summary, summary)
    return 0
