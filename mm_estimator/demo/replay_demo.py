"""`make demo-replay`: replay the maneuver bag with a compact live view of the model probabilities."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from mm_estimator.config.params import load_config
from mm_estimator.io.bagio import iter_bag
from mm_estimator.offline.replay import format_summary, replay

ROOT = Path(__file__).resolve().parents[2]
BAR = 12


def bars(names: tuple[str, ...], probabilities) -> str:
    """One bar per model, e.g. ``cv ████████░░░░ 0.67``."""
    out = []
    for name, p in zip(names, probabilities):
        filled = int(round(p * BAR))
        out.append(f'{name} {"█" * filled}{"░" * (BAR - filled)} {p:4.2f}')
    return '  '.join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('--bag', type=Path, default=ROOT / 'bags' / 'maneuver')
    ap.add_argument('--params', type=Path, default=ROOT / 'config' / 'maneuver.yaml')
    ap.add_argument('--output', type=Path, default=ROOT / 'out' / 'maneuver_estimate')
    ap.add_argument(
        '--every',
        type=float,
        default=4.0,
        help='bag seconds between live lines (a line is also printed at each switch)',
    )
    ap.add_argument(
        '--speed', type=float, default=20.0, help='bag seconds shown per wall second (0: no pause)'
    )
    args = ap.parse_args(argv)
    cfg = load_config(args.params)
    names = cfg.model_names
    width = max(map(len, names))
    state: dict[str, Any] = {'next': None, 't0': None, 'best': None}
    truth = {
        t: m.data for _, t, m in iter_bag(args.bag, {'/ground_truth/model': 'std_msgs/msg/String'})
    }
    print(
        f'replaying {args.bag} with {args.params.name}: models {", ".join(names)}, mode {cfg.mode}'
    )

    def show(p) -> None:
        t = p.stamp_ns * 1e-9
        if state['t0'] is None:
            state['t0'] = state['next'] = t
        best = names[int(p.probabilities.argmax())]
        if t >= state['next'] or best != state['best']:
            state['next'] = t + args.every
            mark = '  <- switch' if state['best'] not in (None, best) else ''
            state['best'] = best
            print(
                f'  t={t - state["t0"]:6.1f} s  {bars(names, p.probabilities)}  most probable: {best:<{width}} true: {truth.get(p.stamp_ns, "?")}{mark}',
                flush=True,
            )
            if args.speed > 0:
                time.sleep(args.every / args.speed)

    result = replay(args.bag, cfg, args.output, overwrite=True, on_step=show)
    print()
    print(format_summary(result.summary()))
    print(
        f'\noutput bag (MCAP rosbag2 with the output topics under {cfg.output.namespace}): {args.output}'
    )
    return 0


if __name__ == '__main__':
    sys.exit(main())
