"""The node's in-process per-message cost for banks of omnidirectional EKF members (the converted
robot_localization Jackal file, J = 1, and J = 3: RL's model, a stationary one and an agile one with
twice the process noise, mode floored): each CDR message of bags/jackal/test2.bag through
the node's per-message path of EKF-member banks (``MergedPath.handle_raw``: one compiled call,
``mm_estimator.io.member_step``: decode, the rows, the checks, ``run_rows``), beside it the previous
member path (the same with ``MergedPath.compiled`` emptied: decode, the streams' Python readers, the
message's rows stepped by one compiled ``run_rows`` call, Python results) and the general path ``Estimator.handle_raw`` (decode, the readers, every measurement the message feeds,
the bank step, the fusion): what the node does per message before encoding and publishing, CPU µs
per message by topic (mean and p99; an Imu message feeds three measurements).  Beside it, the batched replay's CPU
per measurement on the same bag in the same run.  Prints the figures; asserts nothing.

Run: ``python bench/bench_member_path.py``."""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mm_estimator.cli.main import main  # noqa: E402
from mm_estimator.config.params import load_params_file, parse_config  # noqa: E402
from mm_estimator.core import member_run  # noqa: E402
from mm_estimator.estimator.routing import Estimator  # noqa: E402
from mm_estimator.io.bagio import stream_batches  # noqa: E402
from mm_estimator.offline.replay import replay  # noqa: E402

BAG = ROOT / 'bags' / 'jackal' / 'test2.bag'


def configs() -> dict[str, object]:
    with tempfile.TemporaryDirectory() as tmp:
        src = ROOT / 'config' / 'robot_localization' / 'rl_test_ekf_bag2.yaml'
        one, two = Path(tmp) / 'rl.yaml', Path(tmp) / 'rl_imm.yaml'
        assert main(['import-rl', str(src), '--output', str(one)]) == 0
        assert main(['import-rl', str(src), '--imm', '--output', str(two)]) == 0
        flat1, flat = load_params_file(one), load_params_file(two)
    for key, value in list(flat.items()):
        if key.startswith('model.rl.'):
            flat['model.agile.' + key[len('model.rl.') :]] = value
    flat['model.agile.process_noise'] = [2.0 * v for v in flat['model.rl.process_noise']]
    flat['models'] = ['rl', 'stationary', 'agile']
    flat['mode'] = 'floored'
    flat.pop('mean_sojourn_times', None)
    flat['model.rl.prior'] = flat['model.stationary.prior'] = flat['model.agile.prior'] = 1.0 / 3
    return {
        'J = 1 (converted file)': parse_config(flat1),
        'J = 3 omnidirectional, floored': parse_config(flat),
    }


def messages(cfg) -> list[tuple[str, bytes]]:
    types = Estimator(cfg).topic_types
    return [
        (c.topics[k], raw)
        for c in stream_batches(BAG, types)
        for k, raw in zip(c.topic.tolist(), c.raws)
    ]


def handler(cfg, member: str):
    """A fresh estimator's per-message entry: the node's path of EKF-member banks
    (MergedPath.handle_raw; 'compiled': with its one compiled call, 'rows': without it) or the general
    path ('general', Estimator.handle_raw)."""
    est = Estimator(cfg)
    if member == 'general':
        return est.handle_raw
    path = est.merged_path()
    assert path is not None
    if member == 'rows':
        path.compiled.clear()
    else:
        assert path.compiled
    return lambda topic, raw: (
        path.handle_raw(topic, raw) if topic in path.topic_streams else est.handle_raw(topic, raw)
    )


KERNEL = [0.0]
"""CPU seconds spent in member_run.run_rows (the compiled steps and fusion) since the last reset."""


def _timed_run_rows():
    """run_rows timed; the compiled per-message call has it inside (not timed apart)."""
    real = member_run.run_rows

    def timed(*args):
        t0 = time.process_time()
        got = real(*args)
        KERNEL[0] += time.process_time() - t0
        return got

    return timed


def per_message(cfg, msgs, member: str) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """CPU µs per message by topic, and (previous member path) the mean µs of those in run_rows."""
    handle = handler(cfg, member)
    for topic, raw in msgs[:200]:  # start-up: compiled code loaded
        handle(topic, raw)
    handle = handler(cfg, member)
    spent: dict[str, list[float]] = {}
    kernel: dict[str, float] = {}
    clock = time.process_time
    for topic, raw in msgs:
        KERNEL[0] = 0.0
        t0 = clock()
        handle(topic, raw)
        spent.setdefault(topic, []).append(clock() - t0)
        kernel[topic] = kernel.get(topic, 0.0) + KERNEL[0]
    return (
        {t: 1e6 * np.array(v) for t, v in spent.items()},
        {t: 1e6 * kernel[t] / len(v) for t, v in spent.items()},
    )


def run() -> None:
    member_run.run_rows = _timed_run_rows()
    for name, cfg in configs().items():
        msgs = messages(cfg)
        general, _ = per_message(cfg, msgs, member='general')
        rows, kernel = per_message(cfg, msgs, member='rows')
        compiled, _ = per_message(cfg, msgs, member='compiled')
        for topic, us in general.items():
            new, old = compiled[topic], rows[topic]
            print(f'{name}: {topic}: {len(us)} messages, compiled member path {new.mean():.1f} us per '
                  f'message (p99 {np.percentile(new, 99):.0f} us), previous member path '
                  f'{old.mean():.0f} us (p99 {np.percentile(old, 99):.0f} us; of which run_rows '
                  f'{kernel[topic]:.0f} us), general path {us.mean():.0f} us '
                  f'(p99 {np.percentile(us, 99):.0f} us): {old.mean() / new.mean():.1f}x and '
                  f'{us.mean() / new.mean():.1f}x')  # fmt: skip
        replay(BAG, cfg)
        t0 = time.process_time()
        n = replay(BAG, cfg).processed
        print(f'{name}: batched replay {1e6 * (time.process_time() - t0) / n:.1f} us CPU per measurement '
              f'(bag reading included), {n} measurements')  # fmt: skip
    print('target (issue 20): <= 40 us per message at J = 3 in the node (the member path is what the '
          'node runs for these topics)')  # fmt: skip


if __name__ == '__main__':
    run()
