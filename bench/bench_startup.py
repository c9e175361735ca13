"""Start-up times, side by side: this tree against another checkout (``--before DIR``, e.g. an older commit
extracted with ``git archive COMMIT | tar -x -C DIR``), same interpreter, alternating runs, warm caches.

* node: exec of ``python -m mm_estimator.ros.node --ros-args --params-file config/maneuver.yaml`` until it
  logs "active" (subscriptions and publishers created), then SIGINT; and the node's CPU time (user +
  system, all threads) by then: on a loaded machine the wall time is mostly waiting for a core, the CPU
  time is about what a quiet machine's wall time would be;
* ``mm-estimator --help``: exec to exit;
* replay: exec of ``mm-estimator replay`` on a bag holding only the first message of bags/maneuver, to exit
  (start-up to the first message, its step and the summary).

Each tree's numba cache is warmed first (its warm-up run once, not timed: the "before" tree compiles there
if its cache is cold).  Median (and min, max) of ``--runs`` (5) starts per tree; prints a table and the
ratios; asserts nothing.  Run: ``python bench/bench_startup.py --before /tmp/main-46c8cb2``.
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PARAMS = ROOT / 'config' / 'maneuver.yaml'
WARM = {  # the warm-up commands of each layout (before the warm-up module, the three kernel modules)
    'new': [['-m', 'mm_estimator.warmup']],
    'old': [['-m', 'mm_estimator.core.kernel'], ['-m', 'mm_estimator.io.cdr'],
            ['-m', 'mm_estimator.io.raw_step']],
}  # fmt: skip


def env_for(tree: Path) -> dict[str, str]:
    env = dict(os.environ)
    env['PYTHONPATH'] = str(tree)  # ahead of the editable install's finder
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env.setdefault('ROS_DOMAIN_ID', '77')
    env['PYTHONDONTWRITEBYTECODE'] = '1'
    return env


def warm(tree: Path) -> None:
    layout = 'new' if (tree / 'mm_estimator' / 'warmup.py').is_file() else 'old'
    for args in WARM[layout]:
        subprocess.run([sys.executable, *args], cwd=tree, env=env_for(tree), check=True,
                       stdout=subprocess.DEVNULL)  # fmt: skip
    # byte-compiled modules too (a user's install has them): one import of everything timed below
    subprocess.run(
        [sys.executable, '-m', 'compileall', '-q', str(tree / 'mm_estimator')], check=True
    )


def cpu_seconds(pid: int) -> float:
    """user + system CPU seconds of a process so far (all its threads), from /proc/<pid>/stat."""
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def node_start(tree: Path, timeout: float = 300.0) -> tuple[float, float]:
    """Seconds from exec to the node's "active" line, and the node's CPU seconds by then."""
    cmd = [
        sys.executable,
        '-m',
        'mm_estimator.ros.node',
        '--ros-args',
        '--params-file',
        str(PARAMS),
    ]
    env = env_for(tree)
    env['RCUTILS_LOGGING_BUFFERED_STREAM'] = '0'
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=tempfile.gettempdir(), env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)  # fmt: skip
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            if '] active:' in line or ': active:' in line:
                return time.monotonic() - t0, cpu_seconds(proc.pid)
            if time.monotonic() - t0 > timeout:
                break
        raise RuntimeError(f'{tree}: the node did not log "active" (exit {proc.poll()})')
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def command_time(tree: Path, *args: str) -> float:
    t0 = time.monotonic()
    subprocess.run([sys.executable, '-m', 'mm_estimator.cli.main', *args], cwd=tempfile.gettempdir(),
                   env=env_for(tree), check=True, stdout=subprocess.DEVNULL)  # fmt: skip
    return time.monotonic() - t0


def one_message_bag(directory: Path) -> Path:
    """bags/maneuver's first message alone, as an MCAP rosbag2."""
    from rosbags.rosbag2 import Reader, StoragePlugin, Writer

    out = directory / 'first'
    with Reader(ROOT / 'bags' / 'maneuver') as reader:
        conn = next(c for c in reader.connections if c.topic == '/fix')
        _, stamp, raw = next(reader.messages(connections=[conn]))
        with Writer(out, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
            c = writer.add_connection(conn.topic, conn.msgtype, typestore=None,
                                      msgdef=conn.msgdef.data, rihs01=conn.digest)  # fmt: skip
            writer.write(c, stamp, raw)
    return out


def summary(xs: list[float]) -> str:
    return f'{statistics.median(xs):6.2f} s  ({min(xs):.2f}-{max(xs):.2f})'


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--before', type=Path, required=True, help='the other checkout')
    parser.add_argument('--runs', type=int, default=5)
    args = parser.parse_args()
    trees = {'before': args.before.resolve(), 'after': ROOT}
    for tree in trees.values():
        warm(tree)
    with tempfile.TemporaryDirectory() as tmp:
        bag = one_message_bag(Path(tmp))
        times: dict[str, dict[str, list[float]]] = {k: {} for k in trees}
        for _ in range(args.runs):
            for name, tree in trees.items():  # alternating: the machine's load falls on both alike
                t = times[name]
                wall, cpu = node_start(tree)
                t.setdefault('node exec -> active', []).append(wall)
                t.setdefault('  its CPU time', []).append(cpu)
                t.setdefault('mm-estimator --help', []).append(command_time(tree, '--help'))
                t.setdefault('replay, one message', []).append(
                    command_time(tree, 'replay', str(bag), '--params', str(PARAMS), '--quiet')
                )
    print(f'start-up, median of {args.runs} (min-max); before = {trees["before"]}')
    print(f'{"":22} {"before":>24} {"after":>24}  after/before')
    for what in times['after']:
        b, a = times['before'][what], times['after'][what]
        ratio = statistics.median(a) / statistics.median(b)
        print(f'{what:22} {summary(b):>24} {summary(a):>24}  {ratio:.2f}')
    print(f'load average at the end: {os.getloadavg()[0]:.1f} ({os.cpu_count()} cores)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
