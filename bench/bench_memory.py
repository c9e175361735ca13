"""Peak RSS of replay (no per-step arrays kept, no output bag) for 10^4, 10^5, 10^6 measurements.

Each bag holds PointStamped position fixes (dt 10 ms ± 5 %, J = 3 maneuver models); each replay runs in a
fresh process, which reports its own peak RSS (ru_maxrss).  Prints a table; asserts nothing.
Run: ``python bench/bench_memory.py [--sizes 10000 100000 1000000]``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mm_estimator.io.bagio import TYPESTORE, BagWriter

POINT = 'geometry_msgs/msg/PointStamped'
PARAMS = {
    'state': ['x', 'y', 'vx', 'vy'],
    'mode': 'floored',
    'min_probability': 0.01,
    'models': ['cv', 'ct_left', 'ct_right'],
    'model.cv.kind': 'constant_velocity',
    'model.cv.q': 0.1,
    'model.ct_left.kind': 'coordinated_turn',
    'model.ct_left.turn_rate': 0.3,
    'model.ct_left.q': 0.1,
    'model.ct_right.kind': 'coordinated_turn',
    'model.ct_right.turn_rate': -0.3,
    'model.ct_right.q': 0.1,
    'measurements': ['fix'],
    'measurement.fix.topic': '/fix',
    'measurement.fix.type': POINT,
    'measurement.fix.fields': ['point.x', 'point.y'],
    'measurement.fix.states': ['x', 'y'],
    'measurement.fix.noise': 'variances',
    'measurement.fix.variances': [0.25, 0.25],
}

CHILD = """
import resource, sys, time
from mm_estimator.config.params import parse_config
from mm_estimator.offline.replay import replay
import json
cfg = parse_config(json.loads(sys.argv[2]))
t0 = time.perf_counter()
r = replay(sys.argv[1], cfg, keep=False)
dt = time.perf_counter() - t0
print(r.processed, dt, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def write_bag(path: Path, n: int) -> None:
    T = TYPESTORE.types
    tmpl = T[POINT](
        header=T['std_msgs/msg/Header'](
            stamp=T['builtin_interfaces/msg/Time'](sec=1, nanosec=7), frame_id='odom'
        ),
        point=T['geometry_msgs/msg/Point'](x=0.0, y=0.0, z=0.0),
    )
    raw = bytes(TYPESTORE.serialize_cdr(tmpl, POINT))
    rng = np.random.default_rng(1)
    stamps = 1_000_000_000_000 + np.cumsum(
        (1e7 * (1 + 0.05 * rng.uniform(-1, 1, n))).astype(np.int64)
    )
    block = np.tile(np.frombuffer(raw, np.uint8), (n, 1))
    block[:, 4:8] = (stamps // 1_000_000_000).astype('<i4').view(np.uint8).reshape(n, 4)
    block[:, 8:12] = (stamps % 1_000_000_000).astype('<u4').view(np.uint8).reshape(n, 4)
    xy = np.cumsum(rng.normal(size=(n, 3)) * 0.05, axis=0)
    block[:, -24:] = xy.astype('<f8').view(np.uint8).reshape(n, 24)
    big = block.tobytes()
    L = len(raw)
    with BagWriter(path, {'/fix': POINT}) as w:
        for k, t in enumerate(stamps.tolist()):
            w.write_raw('/fix', t, big[k * L : (k + 1) * L])


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument('--sizes', type=int, nargs='+', default=[10_000, 100_000, 1_000_000])
    args = ap.parse_args()
    import json

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sizes:
            bag = Path(tmp) / f'b{n}'
            write_bag(bag, n)
            out = subprocess.run(
                [sys.executable, '-c', CHILD, str(bag), json.dumps(PARAMS)],
                check=True,
                capture_output=True,
                text=True,
            ).stdout.split()
            rows.append((n, int(out[0]), float(out[1]), int(out[2]) / 1024))
            subprocess.run(['rm', '-rf', str(bag)], check=True)
    print(f'{"messages":>10s} {"processed":>10s} {"replay s":>9s} {"peak RSS MB":>12s}')
    for n, p, t, mb in rows:
        print(f'{n:10d} {p:10d} {t:9.2f} {mb:12.1f}')
    print(
        f'peak RSS {rows[-1][0]:.0e} / {rows[0][0]:.0e}: {rows[-1][3] / rows[0][3]:.2f} (target <= 1.5)'
    )
    return 0


if __name__ == '__main__':
    sys.exit(main())
