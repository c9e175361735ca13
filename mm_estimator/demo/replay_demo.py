"""`make demo-replay`: replay the maneuver bag with a compact live view of the model probabilities."""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path
from typing import Any, TextIO

from mm_estimator.config.params import load_config
from mm_estimator.io.bagio import iter_bag
from mm_estimator.offline.replay import format_summary, replay

ROOT = Path(__file__).resolve().parents[2]
BAR = 12


def bars(names: tuple[str, ...], probabilities, bar: int = BAR, best: int = -1) -> str:
    """One bar of ``bar`` cells per model, e.g. ``cv ████████░░░░ 0.67``; the model ``best`` marked ``*``."""
    out = []
    for j, (name, p) in enumerate(zip(names, probabilities)):
        filled = int(round(p * bar))
        out.append(
            f'{"*" if j == best else " "}{name} {"█" * filled}{"░" * (bar - filled)} {p:4.2f}'
        )
    return ' '.join(out)


def columns() -> int:
    """The terminal's width (80 when it cannot tell, e.g. piped; COLUMNS overrides)."""
    return shutil.get_terminal_size((80, 24)).columns


def live_line(t: float, names: tuple[str, ...], probabilities, truth: str, width: int) -> str:
    """``t=  12.3 s  cv ███░ 0.67 *ct_left ██░░ 0.20 ...  true: ct_left`` in fewer than ``width``
    characters: the bars shrink to fit (3 to 20 cells), and what still does not fit is cut."""
    head, tail = f't={t:6.1f} s ', f'  true: {truth}'
    # the same bar length on every line: room for the longest model name (and ' <-') after 'true:'
    fixed = (
        len(head) + len('  true: ') + max(map(len, names)) + 3 + sum(len(n) + 8 for n in names) - 1
    )
    bar = max(3, min(20, (width - 1 - fixed) // max(1, len(names))))
    best = int(max(range(len(names)), key=lambda j: probabilities[j]))
    return (head + bars(names, probabilities, bar, best) + tail)[: width - 1]


class LiveLine:
    """Lines that redraw in place on a terminal (carriage return, erase to the end of the line) and are
    plain lines when the output is piped or a file."""

    def __init__(self, stream: TextIO | None = None):
        self.stream = stream or sys.stdout
        self.tty = self.stream.isatty()
        self.pending = False

    def show(self, line: str, keep: bool = False) -> None:
        """Show ``line``: on a terminal over the previous one (``keep``: and start a new one after it)."""
        if self.tty:
            self.stream.write(f'\r{line}\x1b[K' + ('\n' if keep else ''))
            self.pending = not keep
        else:
            self.stream.write(line + '\n')
        self.stream.flush()

    def done(self) -> None:
        """End the line being redrawn (a terminal's cursor goes to the next line)."""
        if self.pending:
            self.stream.write('\n')
            self.stream.flush()
            self.pending = False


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
    width = columns()
    view = LiveLine()
    state: dict[str, Any] = {'next': None, 't0': None, 'best': None}
    truth = {
        t: m.data for _, t, m in iter_bag(args.bag, {'/ground_truth/model': 'std_msgs/msg/String'})
    }
    print(
        f'replaying {args.bag.name} with {args.params.name}: models {", ".join(names)}, mode {cfg.mode}'
    )

    def show(p) -> None:
        t = p.stamp_ns * 1e-9
        if state['t0'] is None:
            state['t0'] = state['next'] = t
        best = names[int(p.probabilities.argmax())]
        if t >= state['next'] or best != state['best']:
            state['next'] = t + args.every
            switched = state['best'] not in (None, best)
            state['best'] = best
            truth_now = truth.get(p.stamp_ns, '?') + (' <-' if switched else '')
            # a switch stays on the screen; the other lines redraw in place on a terminal
            view.show(
                live_line(t - state['t0'], names, p.probabilities, truth_now, width), switched
            )
            if args.speed > 0:
                time.sleep(args.every / args.speed)

    result = replay(args.bag, cfg, args.output, overwrite=True, on_step=show)
    view.done()
    print()
    print(format_summary(result.summary()))
    print(
        f'\noutput bag (MCAP rosbag2 with the output topics under {cfg.output.namespace}): {args.output}'
    )
    return 0


if __name__ == '__main__':
    sys.exit(main())
