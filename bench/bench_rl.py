"""robot_localization's Jackal configuration, converted by import-rl, replayed on bags/jackal/test2.bag:
measurements/s through ``replay()`` after start-up (best of 3), the batched path of robot
configurations (:mod:`mm_estimator.estimator.merged`: the chunk's topics merged in stamp order, one
compiled call per run of rows) side by side with the general path (every measurement through Python,
``Estimator.merged_path`` switched off) in one run, for the converted file, config/ugv.yaml and the
bundled Jackal configuration (config/jackal.yaml: its odometry is rotated by an orientation source, so
it keeps the general path), and the converted file on the same messages copied to MCAP (test2.bag is
ROS 1 with bz2 chunks: rosbags' decompression and conversion to CDR are a large part of its
replay).  Also where the time goes: CPU seconds of reading the bag (decoded, no
estimation) and of the compiled runs.  Prints the figures; asserts nothing.

Run: ``python bench/bench_rl.py`` (about a minute on a quiet machine)."""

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
from mm_estimator.core import member_run  # noqa: E402
from mm_estimator.estimator.routing import Estimator  # noqa: E402
from mm_estimator.io.bagio import BagWriter, stream_batches  # noqa: E402
from mm_estimator.offline.replay import decoded_runs, replay  # noqa: E402

BAG = ROOT / 'bags' / 'jackal' / 'test2.bag'
UGV = ROOT / 'bags' / 'ugv' / 'ugv.mcap'


def rate(cfg, bag) -> tuple[float, int, float]:
    replay(bag, cfg)  # start-up: compiled code loaded, the bag's reader warm
    best, n = float('inf'), 0
    for _ in range(3):
        t0 = time.perf_counter()
        n = replay(bag, cfg).processed
        best = min(best, time.perf_counter() - t0)
    return n / best, n, best


def parts(cfg, bag) -> tuple[float, float, float]:
    """CPU s of: the whole batched replay, reading the bag (decoded runs only), the compiled runs."""
    spent = [0.0]
    real = member_run.run_rows

    def timed(*args):
        t0 = time.process_time()
        got = real(*args)
        spent[0] += time.process_time() - t0
        return got

    member_run.run_rows = timed
    try:
        t0 = time.process_time()
        replay(bag, cfg)
        total = time.process_time() - t0
    finally:
        member_run.run_rows = real
    reading = float('inf')
    for _ in range(2):
        t0 = time.process_time()
        for _ in decoded_runs(bag, Estimator(cfg)):
            pass
        reading = min(reading, time.process_time() - t0)
    return total, reading, spent[0]


def as_mcap(cfg, out: Path) -> Path:
    """The configured topics of test2.bag (ROS 1, bz2 chunks: rosbags decompresses and converts each
    message to CDR) copied once into an MCAP bag of the same CDR messages, stamped as they are."""
    types = Estimator(cfg).topic_types
    writer = BagWriter(out, types, inputs=[BAG])
    for chunk in stream_batches(BAG, types):
        for k, t, raw in zip(chunk.topic.tolist(), chunk.stamps.tolist(), chunk.raws):
            writer.write_raw(chunk.topics[k], t, raw)
    writer.close(complete=True, input=str(BAG))
    return out


def run() -> None:
    tmp = tempfile.TemporaryDirectory()
    params = Path(tmp.name) / 'jackal_rl.yaml'
    src = ROOT / 'config' / 'robot_localization' / 'rl_test_ekf_bag2.yaml'
    assert main(['import-rl', str(src), '--output', str(params)]) == 0
    rl = load_config(params)
    mcap = as_mcap(rl, Path(tmp.name) / 'test2_mcap')
    cases = (
        ('import-rl rl_test_ekf_bag2.yaml (1 omnidirectional member, 4 measurements)', rl, BAG),
        ('the same on test2.bag copied to MCAP (no ROS 1 conversion)', rl, mcap),
        ('config/ugv.yaml (2 unicycle members, imm, GNSS on the general path)', load_config(ROOT / 'config' / 'ugv.yaml'), UGV),
        ('config/jackal.yaml (2 unicycle members, orientation source: general path)', load_config(ROOT / 'config' / 'jackal.yaml'), BAG),
    )  # fmt: skip
    real = Estimator.merged_path
    for name, cfg, bag in cases:
        figures = []
        for label, path in (('batched', real), ('general', lambda self: None)):
            Estimator.merged_path = path  # type: ignore[method-assign]
            try:
                r, n, t = rate(cfg, bag)
            finally:
                Estimator.merged_path = real  # type: ignore[method-assign]
            figures.append(r)
            print(f'{name}: {label} {n} measurements in {t:.3f} s = {r / 1000:.1f}k/s')
        print(f'  batched / general = {figures[0] / figures[1]:.1f}x')
        if real(Estimator(cfg)) is not None:
            total, reading, runs = parts(cfg, bag)
            print(
                f'  CPU of the batched replay {total:.3f} s: reading the bag {reading:.3f} s, '
                f'compiled runs {runs:.3f} s ({1e6 * runs / n:.1f} us per measurement), '
                f'the rest {total - reading - runs:.3f} s'
            )
    tmp.cleanup()


if __name__ == '__main__':
    run()
