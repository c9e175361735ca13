"""``mm-estimator import-rl FILE --output PARAMS.yaml``: a robot_localization ekf/ukf node's parameters as
this project's parameters file (:mod:`mm_estimator.offline.import_rl`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mm_estimator.config.params import ConfigError, params_text, parse_config
from mm_estimator.io.safety import check_output_file, write_text_atomic
from mm_estimator.offline.import_rl import RLFormatError, convert, read_rl_file


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('file', type=Path, help="robot_localization's parameters file (YAML)")
    parser.add_argument(
        '--node', help='the ekf/ukf node to convert (needed when the file has several)'
    )
    parser.add_argument('--output', required=True, type=Path, help='the parameters file to write')
    parser.add_argument(
        '--strict', action='store_true', help='exit 2 when some key cannot be mapped'
    )
    parser.add_argument(
        '--imm',
        action='store_true',
        help="add the hypothesis 'stationary' beside RL's model (mode imm, mean_sojourn_times)",
    )


def main(args: argparse.Namespace) -> int:
    """Convert; the unmapped keys on stderr, one a line, with why; 0 (2 with --strict and unmapped keys,
    or a malformed file)."""
    check_output_file(args.output, '--output', [args.file])
    try:
        node, params = read_rl_file(args.file, args.node)
        conv = convert(params, args.imm)
    except RLFormatError as exc:
        print(f'mm-estimator import-rl: {exc}', file=sys.stderr)
        return 2
    try:
        parse_config(conv.flat)  # what is written must load
    except ConfigError as exc:  # pragma: no cover - a converter bug
        raise ConfigError(f'the conversion of {args.file} does not load: {exc}') from exc
    for key, why in conv.unmapped.items():
        print(f'import-rl: {node}: {key} not mapped: {why}', file=sys.stderr)
    if args.strict and conv.unmapped:
        print(
            f'mm-estimator import-rl: {len(conv.unmapped)} keys not mapped (--strict); '
            'nothing written',
            file=sys.stderr,
        )
        return 2
    write_text_atomic(args.output, params_text(conv.flat))
    print(
        f'{args.output}: {node} as {len(conv.flat["measurements"])} measurements of '
        f'{len(conv.flat["models"])} model(s)'
    )
    return 0
