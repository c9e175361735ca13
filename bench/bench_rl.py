"""robot_localization's Jackal configuration, converted by import-rl, replayed on bags/jackal/test2.bag:
measurements/s through ``replay()`` after start-up (best of 3), the batched path of robot
configurations (:mod:`mm_estimator.estimator.merged`: the chunk's topics merged in stamp order, one
compiled call per run of rows) side by side with the general path (every measurement through Python,
``Estimator.merged_path`` switched off) in one run, for the converted file, config/ugv.yaml and the
bundled Jackal configuration (config/jackal.yaml: its odometry is rotated by an orientation source, so
it keeps the general path), and the converted file on the same messages copied to MCAP (test2.bag is
ROS 1 with bz2 chunks).  test2.bag is read both ways side by side: natively (the replay's route:
ROS 1 messages decoded as they are, a bag chunk at a time, the next chunk decompressed in a thread,
:mod:`mm_estimator.io.ros1bag`) and by the former route (rosbags' ``messages()`` and its conversion of
every message to CDR, ``stream_batches(native_ros1=False)``).  Also where the time goes: the reading
split (CPU and wall seconds of bz2, of rosbags' message iteration, of the conversion, of the whole
reading, both routes) and the CPU seconds of reading the bag (decoded, no estimation) and of the
compiled runs.  Prints the figures; asserts nothing.

Run: ``python bench/bench_rl.py`` (about a minute on a quiet machine); ``--reading`` prints the
reading split only."""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mm_estimator.cli.main import main  # noqa: E402
from mm_estimator.config.params import load_config  # noqa: E402
from mm_estimator.core import member_run  # noqa: E402
from mm_estimator.estimator.routing import Estimator  # noqa: E402
from mm_estimator.io import bagio, ros1bag  # noqa: E402
from mm_estimator.io.bagio import TYPESTORE, BagWriter, open_reader, stream_batches  # noqa: E402
from mm_estimator.offline import replay as replay_module  # noqa: E402
from mm_estimator.offline.replay import decoded_runs, replay  # noqa: E402

BAG = ROOT / 'bags' / 'jackal' / 'test2.bag'
UGV = ROOT / 'bags' / 'ugv' / 'ugv.mcap'


@contextlib.contextmanager
def former_route() -> Iterator[None]:
    """The replay reads ROS 1 bags by the former route: rosbags converts every message to CDR."""
    real = replay_module.stream_batches

    def converted(*args: Any, **kw: Any) -> Any:
        return real(*args, **{**kw, 'native_ros1': False})

    replay_module.stream_batches = converted  # type: ignore[assignment]
    try:
        yield
    finally:
        replay_module.stream_batches = real


@contextlib.contextmanager
def serial_chunks() -> Iterator[None]:
    """The native route without its decompression thread: each chunk decompressed when it is needed."""
    real = bagio.chunk_runs

    def serial(*args: Any) -> Any:
        return real(*args, prefetch=False)

    bagio.chunk_runs = serial  # type: ignore[assignment]
    try:
        yield
    finally:
        bagio.chunk_runs = real


def timed(f: Callable[[], Any], repeats: int = 3) -> tuple[float, float]:
    """(CPU s of the process, all threads; wall s) of f, the least of ``repeats``."""
    cpu = wall = float('inf')
    for _ in range(repeats):
        c0, w0 = time.process_time(), time.perf_counter()
        f()
        cpu, wall = min(cpu, time.process_time() - c0), min(wall, time.perf_counter() - w0)
    return cpu, wall


def reading_split(cfg) -> None:
    """Where the reading of test2.bag goes, the former route against the native one, in one run."""
    est = Estimator(cfg)
    types = est.topic_types
    reader = open_reader(BAG)
    conns = [c for c in reader.connections if c.topic in types]
    bag1 = reader.readers[0]
    n = sum(c.msgcount for c in conns)

    def bz2_only() -> None:
        with open(BAG, 'rb') as f:
            for ch in bag1.chunks.values():
                f.seek(ch.datapos)
                ch.decompressor(f.read(ch.datasize))

    def iterate() -> None:
        for _ in reader.messages(connections=conns):
            pass

    def convert() -> None:
        for c, _, raw in reader.messages(connections=conns):
            TYPESTORE.ros1_to_cdr(raw, c.msgtype)

    def runs() -> None:
        for _ in ros1bag.chunk_runs(bag1, conns):
            pass

    def read_all() -> None:
        for _ in decoded_runs(BAG, est):
            pass

    def read_former() -> None:
        with former_route():
            read_all()

    def read_serial() -> None:
        with serial_chunks():
            read_all()

    rows = (
        (f'bz2 decompression of the {len(bag1.chunks)} chunks', bz2_only),
        ("former: rosbags' messages() (bz2 included)", iterate),
        ('former: messages() + ros1_to_cdr of each message', convert),
        ('former: the whole reading (open, convert, merge, decode: decoded_runs)', read_former),
        ('native: ros1bag.chunk_runs (bz2 in a thread, the records)', runs),
        ('native: the whole reading (open, merge, decode: decoded_runs)', read_all),
        ('native without the decompression thread: the whole reading', read_serial),
    )
    m = est_count(cfg)
    print(f'reading test2.bag ({n} messages of the converted file, {m} measurements):')
    got = {}
    for label, f in rows:
        f()  # compiled code loaded, files in the page cache
        got[label] = timed(f)
        cpu, wall = got[label]
        print(
            f'  {label}: CPU {cpu:.3f} s, wall {wall:.3f} s ({1e6 * cpu / m:.1f} us CPU per measurement)'
        )
    reader.close()
    former, native = got[rows[3][0]], got[rows[5][0]]
    print(
        f'  the whole reading, former / native: CPU {former[0] / native[0]:.1f}x, '
        f'wall {former[1] / native[1]:.1f}x'
    )


def est_count(cfg) -> int:
    return replay(BAG, cfg).processed


def rate(cfg, bag) -> tuple[float, int, float]:
    replay(bag, cfg)  # start-up: compiled code loaded, the bag's reader warm
    best, n = float('inf'), 0
    for _ in range(3):
        t0 = time.perf_counter()
        n = replay(bag, cfg).processed
        best = min(best, time.perf_counter() - t0)
    return n / best, n, best


def reading_routes(cfg, mcap: Path) -> None:
    """The converted file's batched replay (measurements/s after start-up, best of 3, wall and CPU) on
    test2.bag read natively, on test2.bag by the former route and on its MCAP copy, the three
    interleaved round by round (the machine's load falls on each alike)."""
    variants = (
        ('test2.bag read natively', BAG, contextlib.nullcontext),
        ("test2.bag by the former route (rosbags' conversion to CDR)", BAG, former_route),
        ('test2.bag read natively without the decompression thread', BAG, serial_chunks),
        ('test2.bag copied to MCAP (CDR)', mcap, contextlib.nullcontext),
    )
    best = {label: [float('inf'), float('inf')] for label, _, _ in variants}
    n = 0
    for r in range(4):  # round 0: start-up
        for label, bag, route in variants:
            with route():
                c0, w0 = time.process_time(), time.perf_counter()
                n = replay(bag, cfg).processed
                cpu, wall = time.process_time() - c0, time.perf_counter() - w0
            if r:
                best[label] = [min(best[label][0], wall), min(best[label][1], cpu)]
    print(f'import-rl rl_test_ekf_bag2.yaml, batched replay() of {n} measurements (best of 3):')
    for label, (wall, cpu) in best.items():
        print(
            f'  {label}: {wall:.3f} s = {n / wall / 1000:.1f}k/s wall; CPU {cpu:.3f} s = '
            f'{n / cpu / 1000:.1f}k measurements per CPU second'
        )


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
    reading_split(rl)
    if '--reading' in sys.argv[1:]:
        tmp.cleanup()
        return
    mcap = as_mcap(rl, Path(tmp.name) / 'test2_mcap')
    reading_routes(rl, mcap)
    cases = (
        ('import-rl rl_test_ekf_bag2.yaml (1 omnidirectional member, 4 measurements), test2.bag read natively', rl, BAG),
        ('the same on test2.bag copied to MCAP (CDR)', rl, mcap),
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
