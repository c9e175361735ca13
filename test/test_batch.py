"""Batch runs on Dask (mm-estimator batch): equal to the serial commands bag by bag, a bad bag fails
alone, --resume does not recompute, a real scheduler + worker processes, worker deaths, Ctrl-C, and a
sweep that ranks the simulator's true q first."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest
import yaml
from distributed import Client

from mm_estimator.cli.main import main
from mm_estimator.offline.batch import (
    BagInput,
    BatchError,
    Task,
    collect_inputs,
    make_tasks,
    parse_sweep,
    run_batch,
    run_task,
    sweep_points,
)
from mm_estimator.offline.simulate import MANEUVER_Q, simulate
from mm_estimator.offline.sweep import rank_points, write_sweep

ROOT = Path(__file__).resolve().parents[1]
MANEUVER = ROOT / 'config' / 'maneuver.yaml'
DAMPER = ROOT / 'config' / 'damper.yaml'
SEEDS = (13, 14, 15)  # 15 s of the maneuver scenario: its first straight leg (cv, q = 0.02)


@pytest.fixture(scope='module')
def bags(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Three short maneuver bags (the first 15 s: the cv leg only)."""
    root = tmp_path_factory.mktemp('bags')
    return [simulate('maneuver', s, root / f'maneuver_{s}', 15.0) for s in SEEDS]


@pytest.fixture(scope='module')
def corrupt(tmp_path_factory: pytest.TempPathFactory, bags: list[Path]) -> list[Path]:
    """A bag directory with garbage metadata, and a bag whose MCAP file is cut inside its first chunk's
    first block (a bag cut further on is read as far as it goes: test_damaged.py)."""
    root = tmp_path_factory.mktemp('corrupt')
    garbage = root / 'garbage'
    garbage.mkdir()
    (garbage / 'metadata.yaml').write_text('not a bag\n')
    cut = root / 'cut'
    shutil.copytree(bags[0], cut)
    mcap = next(cut.glob('*.mcap'))
    mcap.write_bytes(mcap.read_bytes()[:2000])
    return [garbage, cut]


@pytest.fixture(scope='module')
def cv_params(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """maneuver.yaml with the cv model alone (static mode)."""
    doc = yaml.safe_load(MANEUVER.read_text())
    p = doc['mm_estimator']['ros__parameters']
    p.update(models=['cv'], mode='static', model={'cv': dict(p['model']['cv'], prior=1.0)})
    p.pop('min_probability')
    path = tmp_path_factory.mktemp('params') / 'cv.yaml'
    path.write_text(yaml.safe_dump(doc))
    return path


@pytest.fixture(scope='module')
def client() -> Iterator[Client]:
    """An in-process Dask cluster (threads): the engine's logic without process start-up."""
    with Client(processes=False, n_workers=1, threads_per_worker=1, dashboard_address=None) as c:
        yield c


def _serial_summary(args: list[str], tmp: Path, name: str) -> dict[str, Any]:
    out = tmp / f'{name}.json'
    assert main([*args, '--summary', str(out), '--quiet']) == 0
    return json.loads(out.read_text())


def _rows(path: Path) -> dict[str, dict[str, Any]]:
    return {Path(r['bag']).name: r for r in pq.read_table(path).to_pylist()}


# ----------------------------------------------------------------------------- inputs and sweeps


def test_inputs_directory_manifest_and_per_bag_params(tmp_path: Path, bags: list[Path]) -> None:
    manifest = tmp_path / 'list.txt'
    manifest.write_text(f'# bags\n{bags[0]} {DAMPER}\n\n"{bags[1]}"\n')
    got = collect_inputs([bags[0].parent], manifest, MANEUVER)
    assert [(i.bag.name, i.params.name) for i in got] == [
        (bags[0].name, 'maneuver.yaml'),
        (bags[1].name, 'maneuver.yaml'),
        (bags[2].name, 'maneuver.yaml'),
        (bags[0].name, 'damper.yaml'),
    ]
    with pytest.raises(BatchError, match='no parameters file'):
        collect_inputs([bags[0]], None, None)
    empty = tmp_path / 'empty'
    empty.mkdir()
    with pytest.raises(BatchError, match='no bag'):
        collect_inputs([empty], None, MANEUVER)


def test_sweep_points_are_the_cartesian_product() -> None:
    axes = parse_sweep(['model.cv.q=0.01,0.1', 'min_probability=0.001,0.01,0.05'])
    assert axes == [('model.cv.q', [0.01, 0.1]), ('min_probability', [0.001, 0.01, 0.05])]
    points = sweep_points(axes)
    assert len(points) == 6 and points[1] == {'model.cv.q': 0.01, 'min_probability': 0.01}
    with pytest.raises(BatchError):
        parse_sweep(['model.cv.q'])


def test_a_misspelt_sweep_name_stops_before_anything_runs(
    tmp_path: Path, bags: list[Path]
) -> None:
    err = main(
        ['batch', 'replay', str(bags[0]), '--params', str(MANEUVER), '--results', str(tmp_path)]
        + ['--sweep', 'model.cv.qq=1.0,2.0', '--quiet']
    )
    assert err == 2 and not (tmp_path / 'runs').exists()


# ----------------------------------------------------------------------------- the command


def test_batch_equals_serial_and_a_bad_bag_fails_alone(
    tmp_path: Path, bags: list[Path], corrupt: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    """The real thing: a LocalCluster of 2 worker processes, started by the command."""
    results = tmp_path / 'results'
    args = [str(b) for b in [corrupt[0], *bags, corrupt[1]]]
    status = main(
        ['batch', 'replay', *args, '--params', str(MANEUVER), '--results', str(results)]
        + ['--workers', '2', '--quiet']
    )
    assert status == 1  # some rows failed
    err = capsys.readouterr().err
    assert 'garbage: bad_bag' in err and 'cut: bad_bag' in err and 'Traceback' not in err
    rows = _rows(results / 'replay.parquet')
    assert {n: r['status'] for n, r in rows.items()} == {
        'garbage': 'bad_bag',
        'cut': 'bad_bag',
        **{b.name: 'ok' for b in bags},
    }
    assert 'cannot be read' in rows['garbage']['error'] and rows['cut']['error']
    csv = (results / 'replay.csv').read_text().splitlines()
    assert len(csv) == 1 + 5 and csv[0].startswith('"key","command","bag"')
    for bag in bags:
        serial = _serial_summary(
            ['replay', str(bag), '--params', str(MANEUVER)], tmp_path, bag.name
        )
        row = rows[bag.name]
        batch = json.loads((Path(row['output']) / 'summary.json').read_text())
        assert batch == serial
        for j, m in enumerate(serial['models']):
            assert row[f'final_probability.{m}'] == serial['final_probabilities'][j]
            assert row[f'mean_nis.{m}'] == serial['mean_nis'][j]
            assert row[f'most_probable_share.{m}'] == serial['most_probable_share'][j]
        assert row['processed'] == serial['processed'] == 150
        assert row['truth_share'] > 0.9 and row['wall_time_s'] > 0
        assert row['worker'].split(':')[1] != str(os.getpid())  # ran in a worker process


def test_validate_and_fit_batches_equal_the_serial_commands(
    tmp_path: Path, client: Client, damper_bag: Path
) -> None:
    bag = tmp_path / 'damper_short'
    simulate('damper', 3, bag, 20.0)
    inputs = [BagInput(bag, DAMPER), BagInput(damper_bag, DAMPER)]
    tasks = make_tasks('validate', inputs, tmp_path / 'v', {'level': 0.05})
    out = run_batch(client, tasks, tmp_path / 'v', progress=False)
    assert [r['status'] for r in out.rows] == ['ok', 'ok']
    for b, row in zip((bag, damper_bag), out.rows):
        serial = tmp_path / f'{b.name}.json'
        assert main(['validate', str(b), '--params', str(DAMPER), '--json', str(serial)]) == 0
        got = json.loads((Path(row['output']) / 'validation.json').read_text())
        assert got == json.loads(serial.read_text())
        assert row['white.brand_c'] is got['verdicts']['brand_c']['white']
    fit = {'estimate': ['c'], 'model': 'brand_a', 'compare': []}
    tasks = make_tasks('fit', [BagInput(bag, DAMPER)], tmp_path / 'f', fit)
    (row,) = run_batch(client, tasks, tmp_path / 'f', progress=False).rows
    serial = _serial_summary(
        ['fit', str(bag), '--params', str(DAMPER), '--model', 'brand_a', '--estimate', 'c']
        + ['--compare', 'none'],
        tmp_path,
        'fit',
    )
    assert row['status'] == 'ok' and row['estimate.c'] == serial['values'][0]
    assert row['log_likelihood'] == serial['log_likelihood'] and row['lr_p'] is not None
    saved = json.loads((Path(row['output']) / 'fit.json').read_text())
    assert saved == serial
    assert (
        main(['replay', str(bag), '--params', str(Path(row['output']) / 'fitted.yaml'), '--quiet'])
        == 0
    )


def test_resume_does_not_recompute(
    tmp_path: Path, client: Client, bags: list[Path], corrupt: list[Path]
) -> None:
    inputs = [BagInput(b, MANEUVER) for b in [*bags, corrupt[0]]]
    tasks = make_tasks('replay', inputs, tmp_path, {})
    first = run_batch(client, tasks, tmp_path, progress=False)
    assert (first.computed, first.skipped, first.failed) == (4, 0, 1)
    done = [Path(t.run_dir) / name for t in tasks[:3] for name in ('row.json', 'summary.json')]
    stamps = {p: p.stat().st_mtime_ns for p in done}
    log = tmp_path / 'calls.txt'  # the task is pickled even in-process: count through a file

    def counted(task: Task) -> dict[str, Any]:
        with log.open('a') as f:
            f.write(task.bag + '\n')
        return run_task(task)

    def calls() -> list[str]:
        return log.read_text().splitlines() if log.exists() else []

    again = run_batch(client, tasks, tmp_path, resume=True, progress=False, function=counted)
    assert (again.computed, again.skipped) == (1, 3)  # only the failed bag is tried again
    assert calls() == [str(corrupt[0])]
    assert {p: p.stat().st_mtime_ns for p in done} == stamps
    assert [r['key'] for r in again.rows] == [
        t.key for t in tasks
    ]  # the table: every bag, in order
    assert _rows(tmp_path / 'replay.parquet')[bags[1].name]['processed'] == 150
    log.unlink()
    fresh = run_batch(client, tasks, tmp_path, resume=False, progress=False, function=counted)
    assert fresh.computed == 4 and len(calls()) == 4  # without --resume everything runs again


# ----------------------------------------------------------------------------- sweeps


def test_sweep_ranks_the_true_q_first(
    tmp_path: Path, client: Client, bags: list[Path], cv_params: Path
) -> None:
    qs = [MANEUVER_Q / 100, MANEUVER_Q / 10, MANEUVER_Q, MANEUVER_Q * 10, MANEUVER_Q * 100]
    axes = [('model.cv.q', qs)]
    tasks = make_tasks('replay', [BagInput(b, cv_params) for b in bags], tmp_path, {}, axes)
    assert len(tasks) == 15
    out = run_batch(client, tasks, tmp_path, progress=False)
    assert out.failed == 0
    points = rank_points(out.rows, ['model.cv.q'])
    assert [p['sweep.model.cv.q'] for p in points][:2] == [MANEUVER_Q, MANEUVER_Q * 10]
    assert points[0]['rank_mean_log_likelihood'] == 1 and points[0]['bags_ok'] == 3
    assert points[0]['truth_share'] == 1.0  # one model: always the true one
    files = write_sweep(points, ['model.cv.q'], tmp_path, 'replay')
    assert [f.name for f in files] == [
        'replay_sweep.parquet',
        'replay_sweep.csv',
        'replay_sweep_model.cv.q.png',
    ]
    assert files[2].read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_sweep_of_the_floor_ranks_by_truth_share(
    tmp_path: Path, client: Client, bags: list[Path]
) -> None:
    """The three-model bank: every point has a truth share, ranked on its own."""
    tasks = make_tasks(
        'replay', [BagInput(bags[0], MANEUVER)], tmp_path, {}, [('min_probability', [0.001, 0.1])]
    )
    rows = run_batch(client, tasks, tmp_path, progress=False).rows
    assert [r['sweep.min_probability'] for r in rows] == [0.001, 0.1]
    points = rank_points(rows, ['min_probability'])
    assert sorted(p['rank_truth_share'] for p in points) == [1, 2]
    assert all(0.0 < p['truth_share'] <= 1.0 for p in points)


# ----------------------------------------------------------------------------- a real cluster


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return int(s.getsockname()[1])


def _dask(*args: str, env: dict[str, str]) -> subprocess.Popen[bytes]:
    exe = Path(sys.executable).parent / 'dask'
    return subprocess.Popen(
        [str(exe), *args],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


def _die(task: Task) -> dict[str, Any]:
    """Kills the worker process running it (as the OOM killer would)."""
    os._exit(1)


def _die_once(task: Task) -> dict[str, Any]:
    """Kills its worker at the first attempt (a marker file beside the results), runs at the second."""
    marker = Path(task.run_dir).parent.parent / f'attempted-{task.index}'
    if not marker.exists():
        marker.write_text('')
        os._exit(1)
    return run_task(task)


@pytest.mark.slow
def test_a_scheduler_and_two_worker_processes(
    tmp_path: Path, bags: list[Path], corrupt: list[Path]
) -> None:
    """``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1, as on a cluster; a worker
    that dies gets its task retried once, then the task is reported."""
    port = _free_port()
    address = f'tcp://127.0.0.1:{port}'
    env = dict(
        os.environ,
        DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES='1',
        PYTHONPATH=os.pathsep.join([str(Path(__file__).parent), os.environ.get('PYTHONPATH', '')]),
    )
    procs = [
        _dask(
            'scheduler',
            '--host',
            '127.0.0.1',
            '--port',
            str(port),
            '--no-dashboard',
            '--dashboard-address',
            '127.0.0.1:0',
            env=env,
        )
    ]
    try:
        for _ in range(2):
            procs.append(
                _dask(
                    'worker',
                    address,
                    '--host',
                    '127.0.0.1',
                    '--nthreads',
                    '1',
                    '--nworkers',
                    '1',
                    '--no-dashboard',
                    '--death-timeout',
                    '60',
                    env=env,
                )
            )
        with Client(address, timeout=60) as c:
            c.wait_for_workers(2, timeout=120)
            pids = set(c.run(os.getpid).values())
            results = tmp_path / 'results'
            status = main(
                ['batch', 'replay', *map(str, [*bags, corrupt[0]]), '--params', str(MANEUVER)]
                + ['--results', str(results), '--scheduler', address, '--quiet']
            )
            assert status == 1
            rows = _rows(results / 'replay.parquet')
            assert [rows[b.name]['status'] for b in bags] == ['ok'] * 3
            assert rows['garbage']['status'] == 'bad_bag'
            assert {int(r['worker'].split(':')[1]) for r in rows.values()} <= pids
            serial = _serial_summary(
                ['replay', str(bags[2]), '--params', str(MANEUVER)], tmp_path, 's'
            )
            assert (
                json.loads((Path(rows[bags[2].name]['output']) / 'summary.json').read_text())
                == serial
            )

            tasks = make_tasks('replay', [BagInput(bags[0], MANEUVER)], tmp_path / 'once', {})
            (row,) = run_batch(
                c, tasks, tmp_path / 'once', progress=False, function=_die_once
            ).rows
            assert row['status'] == 'ok' and (tmp_path / 'once' / 'attempted-0').exists()
            c.wait_for_workers(2, timeout=120)  # the nanny restarts the dead worker
            tasks = make_tasks('replay', [BagInput(bags[1], MANEUVER)], tmp_path / 'dies', {})
            (row,) = run_batch(c, tasks, tmp_path / 'dies', progress=False, function=_die).rows
            assert row['status'] == 'worker_died' and 'died' in row['error']
    finally:
        for p in reversed(procs):
            os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


@pytest.mark.slow
def test_ctrl_c_keeps_the_finished_rows(tmp_path: Path, bags: list[Path]) -> None:
    """SIGINT to the command's process group (as a terminal's Ctrl-C): exit 130, one line, no
    traceback, the finished rows in the table."""
    many = tmp_path / 'many'
    many.mkdir()
    for i in range(40):
        os.symlink(bags[i % 3], many / f'bag_{i:02d}')
    results = tmp_path / 'results'
    cmd = [sys.executable, '-m', 'mm_estimator.cli.main', 'batch', 'replay', str(many)]
    cmd += ['--params', str(MANEUVER), '--results', str(results), '--workers', '1', '--quiet']
    cmd += ['--sweep', 'model.cv.q=0.1,0.2,0.3']
    proc = subprocess.Popen(
        cmd, stderr=subprocess.PIPE, stdout=subprocess.PIPE, start_new_session=True
    )
    try:
        deadline = time.monotonic() + 120
        while len(list((results / 'runs').glob('*/row.json'))) < 3:
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.1)
        os.killpg(proc.pid, signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    text = err.decode()
    assert proc.returncode == 130, text
    assert 'Traceback' not in text, text
    lines = [line for line in text.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith('mm-estimator batch: interrupted'), text
    kept = pq.read_table(results / 'replay.parquet').to_pylist()
    assert 3 <= len(kept) < 120 and all(r['status'] == 'ok' for r in kept)
    assert len(kept) == len(list((results / 'runs').glob('*/row.json')))


def test_command_line_options_reach_the_tasks(tmp_path: Path) -> None:
    from mm_estimator.cli.batch import options
    from mm_estimator.cli.main import build_parser

    args = build_parser().parse_args(
        ['batch', 'fit', 'b1', '--params', 'p.yaml', '--results', str(tmp_path)]
        + ['--estimate', 'c,k', '--model', 'brand_a', '--compare', 'none', '--bound', 'c=0.1:5']
    )
    assert options(args) == {
        'estimate': ['c', 'k'],
        'model': 'brand_a',
        'compare': [],
        'positive': None,
        'bounds': {'c': [0.1, 5.0]},
        'method': 'L-BFGS-B',
    }
    args = build_parser().parse_args(
        ['batch', 'validate', 'b1', '--results', str(tmp_path), '--model', 'cv', '--when', 'cv']
        + ['--bonferroni', '--report', '--sweep', 'min_probability=0.01,0.02']
    )
    got = options(args)
    assert (
        got['models'] == ['cv'] and got['when'] == ['cv'] and got['bonferroni'] and got['report']
    )
    assert args.sweep == ['min_probability=0.01,0.02'] and args.params is None
    args = build_parser().parse_args(['batch', 'replay', 'b1', '--results', 'r', '--no-truth'])
    assert options(args) == {'write_bags': False, 'truth': False}


def test_the_streamed_truth_share_equals_the_one_of_the_arrays(bags: list[Path]) -> None:
    from mm_estimator.config.params import load_config
    from mm_estimator.offline.batch import truth_share
    from mm_estimator.offline.replay import replay

    cfg = load_config(MANEUVER)
    (task,) = make_tasks('replay', [BagInput(bags[1], MANEUVER)], bags[1].parent / 'unused', {})
    row = run_task(task)
    result = replay(bags[1], cfg)
    share, steps = truth_share(bags[1], cfg.model_names, result.stamps_ns, result.probabilities)
    assert (row['truth_share'], row['truth_steps']) == (share, steps)
    assert steps == 150 and 0.9 < share < 1.0
