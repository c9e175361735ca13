"""Batch replay over many bags on Dask, side by side in one run (prints figures; asserts nothing).

200 bags are generated (the simulator's scenarios damper, maneuver, complexity, two_sensors and
damper_drift in turn, each with its own seed; 30 s each by default), each with its bundled parameters
file, and replayed:

1. a plain serial loop of ``replay()`` (what ``mm-estimator replay`` does per bag, in one process);
2. a serial loop of the batch task itself (:func:`~mm_estimator.offline.batch.run_task`: replay plus
   the sweep criteria, the truth share and the row), without Dask;
3. ``run_batch`` on a LocalCluster of 1 worker process, then on one of 2 (both started beforehand,
   and warmed by a first pass over the bags: the start-up and the first pass are reported apart).

The speed-up is (3, 1 worker) / (3, 2 workers); the overhead per bag is ((3, 1 worker) - 1) / N, split
into the task's own extra work (2 - 1) and Dask's share ((3, 1 worker) - 2).  The load average of the
machine is printed at the start and at the end: on shared cores the speed-up is only as good as the
second core is free.

    python bench/bench_batch.py [--bags 200] [--duration 30] [--rounds 1] [--keep DIR]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from distributed import Client  # noqa: E402

from mm_estimator.config.params import load_config  # noqa: E402
from mm_estimator.offline.batch import (  # noqa: E402
    BagInput,
    Task,
    make_tasks,
    open_client,
    run_batch,
    run_task,
)
from mm_estimator.offline.replay import replay  # noqa: E402
from mm_estimator.offline.simulate import simulate  # noqa: E402

SCENARIOS = ('damper', 'maneuver', 'complexity', 'two_sensors', 'damper_drift')


def load() -> str:
    return ', '.join(f'{v:.2f}' for v in os.getloadavg())


def generate(directory: Path, n: int, duration: float) -> list[BagInput]:
    inputs = []
    for i in range(n):
        scenario = SCENARIOS[i % len(SCENARIOS)]
        bag = directory / f'{scenario}_{i:03d}'
        if not (bag / 'metadata.yaml').is_file():
            simulate(scenario, 100 + i, bag, duration)
        inputs.append(BagInput(bag, ROOT / 'config' / f'{scenario}.yaml'))
    return inputs


def serial_replay(inputs: list[BagInput]) -> float:
    configs = {p: load_config(p) for p in {i.params for i in inputs}}
    start = time.perf_counter()
    for item in inputs:
        replay(item.bag, configs[item.params]).summary()
    return time.perf_counter() - start


def serial_tasks(tasks: list[Task]) -> float:
    start = time.perf_counter()
    for task in tasks:
        row = run_task(task)
        assert row['status'] == 'ok', row
    return time.perf_counter() - start


def dask_run(client: Client, tasks: list[Task], results: Path) -> tuple[float, float]:
    """(elapsed, the tasks' own wall time summed over the workers)."""
    start = time.perf_counter()
    out = run_batch(client, tasks, results, progress=False)
    elapsed = time.perf_counter() - start
    assert out.failed == 0, [r for r in out.rows if r['status'] != 'ok'][:3]
    return elapsed, sum(r['wall_time_s'] for r in out.rows)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--bags', type=int, default=200)
    parser.add_argument('--duration', type=float, default=30.0, help='seconds per bag (30)')
    parser.add_argument('--rounds', type=int, default=1, help='repeat the four runs (1)')
    parser.add_argument('--keep', type=Path, help='generate the bags here and keep them')
    args = parser.parse_args()
    own = args.keep is None
    directory = Path(tempfile.mkdtemp(prefix='bench_batch_')) if own else args.keep
    directory.mkdir(parents=True, exist_ok=True)
    try:
        print(f'load average at the start: {load()} (1, 5, 15 min); {os.cpu_count()} cores')
        t = time.perf_counter()
        inputs = generate(directory / 'bags', args.bags, args.duration)
        print(
            f'{args.bags} bags of {args.duration:g} s generated in {time.perf_counter() - t:.1f} s'
        )
        n = len(inputs)
        with contextlib.ExitStack() as stack:
            t = time.perf_counter()
            c1 = stack.enter_context(open_client(None, 1))
            c1.run(lambda: None)  # up, and the preload (imports) done
            t_start1 = time.perf_counter() - t
            t = time.perf_counter()
            c2 = stack.enter_context(open_client(None, 2))
            c2.wait_for_workers(2)
            c2.run(lambda: None)
            t_start2 = time.perf_counter() - t
            print(f'cluster start-up: {t_start1:.2f} s (1 worker), {t_start2:.2f} s (2 workers)')
            cold = [
                dask_run(
                    c,
                    make_tasks('replay', inputs, directory / f'cold_{k}', {}),
                    directory / f'cold_{k}',
                )
                for k, c in ((1, c1), (2, c2))
            ]
            print(
                f'first pass on the fresh workers: '
                f'{cold[0][0]:.2f} s (1 worker), {cold[1][0]:.2f} s (2 workers); load average {load()}'
            )
            for r in range(args.rounds):
                results = directory / f'results_{r}'
                tasks = make_tasks('replay', inputs, results, {})
                t_plain = serial_replay(inputs)
                t_task = serial_tasks(tasks)
                t1, busy1 = dask_run(c1, tasks, results / 'w1')
                t2, busy2 = dask_run(c2, tasks, results / 'w2')
                print(f'round {r + 1} (warm workers): load average now {load()}')
                print('| run | time s | per bag ms | bags/s |')
                print('|---|---|---|---|')
                for name, v in (
                    ('serial loop of replay()', t_plain),
                    ('serial loop of the batch task (no Dask)', t_task),
                    ('Dask, 1 worker process', t1),
                    ('Dask, 2 worker processes', t2),
                ):
                    print(f'| {name} | {v:.2f} | {1000 * v / n:.1f} | {n / v:.1f} |')
                print(
                    f'speed-up 2 workers vs 1: {t1 / t2:.2f}x; vs the serial replay loop: '
                    f'{t_plain / t2:.2f}x'
                )
                print(
                    f'task time in the workers (row wall_time_s): {1000 * busy1 / n:.1f} ms per bag '
                    f'with 1 worker, {1000 * busy2 / n:.1f} ms with 2 (the batch task serially: '
                    f'{1000 * t_task / n:.1f} ms); Dask between the tasks, 1 worker: '
                    f'{1000 * (t1 - busy1) / n:.1f} ms per bag'
                )
                print(
                    f'overhead per bag, 1 worker vs the serial replay loop: '
                    f'{1000 * (t1 - t_plain) / n:.1f} ms (task extras {1000 * (t_task - t_plain) / n:.1f} '
                    f'ms: truth share, likelihood, row; Dask {1000 * (t1 - t_task) / n:.1f} ms)'
                )
        print(f'load average at the end: {load()}')
    finally:
        if own:
            shutil.rmtree(directory, ignore_errors=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
