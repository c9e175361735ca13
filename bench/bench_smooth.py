"""Smoothing replay (``replay --smooth``) against plain replay, side by side (prints; asserts nothing).

1. Time on the 20k jittered bag of ``bench_replay.py`` (PoseWithCovarianceStamped fixes, dt 10 ms ± 5 %, J = 3
   maneuver models, floored and imm): plain replay, the smoothing replay, and of it the backward pass alone;
   the smoothing replay with its forward pass in compiled runs (the default) and one measurement at a time;
   the backward pass with Kim's mode recursion (``kim``) beside the default (``backward_likelihood``);
   ``b/f``: the backward pass's time over the forward one's (the smoothing replay less its backward pass).
2. Peak RSS (ru_maxrss, each run in a fresh process) of plain replay and of the smoothing replay on the bags
   of ``bench_memory.py`` (PointStamped fixes, J = 3) of 10^4, 10^5, 10^6 measurements; no output bag.
Run: ``python bench/bench_smooth.py [--sizes 10000 100000 1000000]`` (``--sizes`` with no value: the times only).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'bench'))

from bench_memory import PARAMS, write_bag  # noqa: E402
from bench_replay import jittered_bag  # noqa: E402

CHILD = """
import json, resource, sys, time
from mm_estimator.config.params import load_config, parse_config
import mm_estimator.offline.smooth as S
from mm_estimator.offline.replay import replay
bag, params, what = sys.argv[1], sys.argv[2], sys.argv[3]
cfg = load_config(params) if params.endswith('.yaml') else parse_config(json.loads(params))
spent = [0.0]
inner = S.backward
def timed(*a):
    t = time.perf_counter(); inner(*a); spent[0] += time.perf_counter() - t
S.backward = timed
if what == 'smooth-kim':
    S.PROBABILITIES = 'kim'
t0 = time.perf_counter()
if what == 'plain':
    n = replay(bag, cfg, keep=False).processed
else:
    n = S.smooth_replay(bag, cfg, compiled_forward=what != 'smooth-one-at-a-time').replay.processed
dt = time.perf_counter() - t0
print(n, dt, spent[0], resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def run(bag: Path, params: str, what: str) -> tuple[int, float, float, float]:
    out = subprocess.run(
        [sys.executable, '-c', CHILD, str(bag), params, what],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.split()
    return int(out[0]), float(out[1]), float(out[2]), int(out[3]) / 1024


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument('--sizes', type=int, nargs='*', default=[10_000, 100_000, 1_000_000])
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / 'jittered'
        jittered_bag(bag)
        print('20k jittered bag, J = 3 (times in s); forward: compiled runs | one at a time')
        print(
            f'{"params":>18s} {"replay":>8s} {"smooth":>8s} {"backward":>9s} {"forward":>8s}'
            f' {"b/f":>5s} | {"smooth":>8s} {"backward":>9s} {"forward":>8s} | {"kim: backward":>13s}'
        )
        for params in ('maneuver.yaml', 'maneuver_imm.yaml'):
            p = str(ROOT / 'config' / params)
            _, plain, _, _ = run(bag, p, 'plain')
            _, smooth, back, _ = run(bag, p, 'smooth')
            _, smooth1, back1, _ = run(bag, p, 'smooth-one-at-a-time')
            _, _, back_kim, _ = run(bag, p, 'smooth-kim')
            print(
                f'{params:>18s} {plain:8.3f} {smooth:8.3f} {back:9.3f} {smooth - back:8.3f}'
                f' {back / (smooth - back):5.2f} | {smooth1:8.3f} {back1:9.3f} {smooth1 - back1:8.3f} | {back_kim:13.3f}'
            )
        print(
            f'\n{"messages":>10s} {"replay MB":>10s} {"smooth MB":>10s} {"ratio":>6s}'
            f' {"replay s":>9s} {"smooth s":>9s}'
        )
        for n in args.sizes:
            bag = Path(tmp) / f'b{n}'
            write_bag(bag, n)
            _, tp, _, plain_mb = run(bag, json.dumps(PARAMS), 'plain')
            _, t, _, smooth_mb = run(bag, json.dumps(PARAMS), 'smooth')
            print(
                f'{n:10d} {plain_mb:10.1f} {smooth_mb:10.1f} {smooth_mb / plain_mb:6.2f}'
                f' {tp:9.1f} {t:9.1f}'
            )
            subprocess.run(['rm', '-rf', str(bag)], check=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
