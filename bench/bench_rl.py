"""robot_localization's Jackal configuration, converted by import-rl, replayed on bags/jackal/test2.bag:
measurements/s through ``replay()`` after start-up (best of 3), side by side with the bundled Jackal
configuration (config/jackal.yaml: two unicycle EKF members, an orientation source), in one run (prints
the figures; asserts nothing)."""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mm_estimator.cli.main import main  # noqa: E402
from mm_estimator.config.params import load_config  # noqa: E402
from mm_estimator.offline.replay import replay  # noqa: E402

BAG = ROOT / 'bags' / 'jackal' / 'test2.bag'


def rate(cfg) -> tuple[float, int, float]:
    replay(BAG, cfg)  # start-up: compiled code loaded, the bag's reader warm
    best, n = float('inf'), 0
    for _ in range(3):
        t0 = time.perf_counter()
        n = replay(BAG, cfg).processed
        best = min(best, time.perf_counter() - t0)
    return n / best, n, best


def run() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        params = Path(tmp) / 'jackal_rl.yaml'
        src = ROOT / 'config' / 'robot_localization' / 'rl_test_ekf_bag2.yaml'
        assert main(['import-rl', str(src), '--output', str(params)]) == 0
        rl = load_config(params)
    today = load_config(ROOT / 'config' / 'jackal.yaml')
    for name, cfg in (('config/jackal.yaml (2 unicycle members)', today),
                      ('import-rl rl_test_ekf_bag2.yaml (1 omnidirectional member)', rl)):  # fmt: skip
        r, n, t = rate(cfg)
        print(f'{name}: {n} measurements in {t:.2f} s = {r / 1000:.1f}k/s')


if __name__ == '__main__':
    run()
