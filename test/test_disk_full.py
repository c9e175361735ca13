"""An output that does not fit (a file-size limit, as a full disk): one line naming the output and the
cause, exit 4, the partial output removed, the input and the previous output untouched; files moved into
place are fsynced (file, then directory) around the rename."""

from __future__ import annotations

import hashlib
import os
import resource
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from mm_estimator.io import safety
from mm_estimator.io.bagio import BagWriter

ROOT = Path(__file__).resolve().parents[1]
BAG = ROOT / 'bags' / 'maneuver'
PARAMS = ROOT / 'config' / 'maneuver.yaml'


def tree_digest(path: Path) -> dict[str, str]:
    return {
        str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(path.rglob('*'))
        if p.is_file()
    }


def cli(args: list[str], limit: int | None = None) -> subprocess.CompletedProcess[str]:
    """The command in a process whose files may not grow beyond ``limit`` bytes (RLIMIT_FSIZE; SIGXFSZ
    ignored, so that write() fails with EFBIG as on a full disk instead of killing the process)."""

    def pre() -> None:
        if limit is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)

    return subprocess.run(
        [sys.executable, '-m', 'mm_estimator.cli.main', *args],
        capture_output=True, text=True, cwd=ROOT, timeout=300, preexec_fn=pre,
    )  # fmt: skip


def test_output_bag_that_does_not_fit_exits_4_and_keeps_the_previous(tmp_path: Path) -> None:
    out = tmp_path / 'out'
    first = cli(['replay', str(BAG), '--params', str(PARAMS), '--output', str(out), '--quiet'])
    assert first.returncode == 0, first.stderr
    previous, inputs = tree_digest(out), tree_digest(BAG)
    size = next(out.glob('*.mcap')).stat().st_size
    assert size > 400_000
    for limit in (200_000, size - 1000):  # mid-write, and at the end (summary and footer)
        r = cli(
            ['replay', str(BAG), '--params', str(PARAMS), '--output', str(out), '--overwrite'],
            limit=limit,
        )
        assert r.returncode == 4, (limit, r.stderr)
        err = [line for line in r.stderr.splitlines() if line.startswith('mm-estimator')]
        assert len(err) == 1 and 'Traceback' not in r.stderr, r.stderr
        assert f'--output {out}' in err[0] and 'File too large (EFBIG)' in err[0], err
        assert 'removed' in err[0]
        assert err[0] == r.stderr.strip().splitlines()[-1]
        assert not (tmp_path / 'out.partial').exists()  # the partial output is removed
        assert tree_digest(out) == previous and tree_digest(BAG) == inputs


def test_a_summary_that_does_not_fit_exits_4_and_keeps_the_previous(tmp_path: Path) -> None:
    summary = tmp_path / 's.json'
    summary.write_text('previous\n')
    r = cli(
        ['replay', str(BAG), '--params', str(PARAMS), '--summary', str(summary), '--quiet'], 200
    )
    assert r.returncode == 4, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith(f'mm-estimator replay: --summary {summary}: File too large'), r.stderr
    assert summary.read_text() == 'previous\n'
    assert [p.name for p in tmp_path.iterdir()] == ['s.json']  # no temporary file left


def test_files_are_fsynced_before_and_directories_after_the_rename(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    events: list[tuple[str, str]] = []
    real_fsync, real_replace, real_rename = os.fsync, os.replace, os.rename
    real_exchange = safety._exchange

    def fsync(fd: int) -> None:
        events.append(('fsync', os.readlink(f'/proc/self/fd/{fd}')))
        real_fsync(fd)

    def replace(a: str | Path, b: str | Path) -> None:
        events.append(('replace', str(a)))
        real_replace(a, b)

    def rename(a: str | Path, b: str | Path) -> None:
        events.append(('rename', str(a)))
        real_rename(a, b)

    def exchange(a: Path, b: Path) -> bool:
        events.append(('exchange', str(a)))
        return real_exchange(a, b)

    monkeypatch.setattr(os, 'fsync', fsync)
    monkeypatch.setattr(os, 'replace', replace)
    monkeypatch.setattr(os, 'rename', rename)
    monkeypatch.setattr(safety, '_exchange', exchange)
    target = tmp_path / 'x.json'
    safety.write_text_atomic(target, 'new\n')
    kinds = [(k, Path(p).name) for k, p in events]
    moved = next(i for i, (k, _) in enumerate(kinds) if k == 'replace')
    assert kinds[moved - 1][0] == 'fsync' and kinds[moved - 1][1].startswith('.x.json.')
    assert kinds[moved + 1] == ('fsync', tmp_path.name)  # the directory, after
    # an output bag: every file and its directory before the move, the parent after
    topics = {'/a': 'std_msgs/msg/String'}
    for round_ in range(2):  # a new bag, then one replacing it (--overwrite)
        events.clear()
        w = BagWriter(tmp_path / 'bag', topics, overwrite=bool(round_))
        w.write(
            '/a',
            1,
            __import__('mm_estimator.io.bagio', fromlist=['x']).TYPESTORE.types[
                'std_msgs/msg/String'
            ](data='x'),
        )
        files = {p.name for p in w.partial.iterdir()} | {'mm_estimator_output.json'}
        w.close(complete=True)
        move = next(i for i, (k, _) in enumerate(events) if k in ('rename', 'exchange'))
        synced = {Path(p).name for k, p in events[:move] if k == 'fsync'}
        assert files | {'bag', 'bag.partial'} <= synced, (files, synced)
        assert ('fsync', str(tmp_path)) in events[move:]
        assert sorted(p.name for p in tmp_path.iterdir()) == ['bag', 'x.json']
