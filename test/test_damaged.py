"""Damaged recordings, made from the bundled bags, are read as far as they go (one warning, exit 0); a bag
with nothing readable stays exit 3; the error line starts a line of its own."""

from __future__ import annotations

import shutil
import signal
import sqlite3
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from mm_estimator.cli.main import main as cli_main
from mm_estimator.config.params import load_config
from mm_estimator.io.bagio import TYPESTORE, BagError, open_reader
from mm_estimator.offline.replay import replay

ROOT = Path(__file__).resolve().parents[1]
BAGS = ROOT / 'bags'
MANEUVER = ROOT / 'config' / 'maneuver.yaml'
FIX = 'geometry_msgs/msg/PoseWithCovarianceStamped'


def read_all(bag: Path, warnings: list[str] | None = None) -> list[tuple[str, int, bytes]]:
    reader = open_reader(bag, warn=None if warnings is None else warnings.append)
    try:
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages(reader.connections)]
    finally:
        reader.close()


ORIGINAL = read_all(BAGS / 'maneuver')


def cut_copy(tmp: Path, size: int, keep_metadata: bool = False) -> Path:
    """bags/maneuver with its MCAP file cut to ``size`` bytes (and without metadata.yaml)."""
    bag = tmp / f'cut_{size}'
    bag.mkdir()
    data = (BAGS / 'maneuver' / 'maneuver.mcap').read_bytes()
    (bag / 'maneuver.mcap').write_bytes(data[:size])
    if keep_metadata:
        shutil.copy(BAGS / 'maneuver' / 'metadata.yaml', bag)
    return bag


def records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of an MCAP file's top-level records."""
    out, pos = [], 8
    while pos + 9 <= len(data):
        op, length = struct.unpack_from('<BQ', data, pos)
        out.append((pos, op, length))
        pos += 9 + length
    return out


def test_a_bag_without_metadata_is_read_from_its_storage_files(tmp_path, capsys):
    bag = tmp_path / 'nometa'
    bag.mkdir()
    shutil.copy(BAGS / 'maneuver' / 'maneuver.mcap', bag)
    warnings: list[str] = []
    assert read_all(bag, warnings) == ORIGINAL
    assert len(warnings) == 1 and 'no metadata.yaml' in warnings[0], warnings
    assert cli_main(['replay', str(bag), '--params', str(MANEUVER), '--quiet']) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith('warning: bag') and 'reindex' in err[0], err


def test_a_split_bag_without_metadata_is_read_in_order(tmp_path):
    """Two storage files of one recording (bag_0, bag_1 as rosbag2 names them), no metadata."""
    fixes = [m for m in ORIGINAL if m[0] == '/fix'][:300]
    parts = tmp_path / 'parts'
    parts.mkdir()
    for k, chunk in enumerate((fixes[:120], fixes[120:])):
        with Writer(tmp_path / f'p{k}', version=9, storage_plugin=StoragePlugin.MCAP) as w:
            conn = w.add_connection('/fix', FIX, typestore=TYPESTORE)
            for _, t, raw in chunk:
                w.write(conn, t, raw)
        shutil.copy(next((tmp_path / f'p{k}').glob('*.mcap')), parts / f'parts_{k}.mcap')
    warnings: list[str] = []
    assert read_all(parts, warnings) == fixes
    assert 'parts_0.mcap, parts_1.mcap' in warnings[0], warnings


@pytest.mark.parametrize('fraction', [0.1, 0.3, 0.5, 2 / 3, 0.8, 0.9, 0.97])
def test_an_mcap_cut_anywhere_is_read_as_far_as_it_goes(tmp_path, fraction):
    data = (BAGS / 'maneuver' / 'maneuver.mcap').read_bytes()
    cut = int(len(data) * fraction)
    bag = cut_copy(tmp_path, cut, keep_metadata=fraction > 0.5)
    warnings: list[str] = []
    got = read_all(bag, warnings)
    # what is read is exactly the start of the recording, byte for byte
    assert 0 < len(got) <= len(ORIGINAL) and got == ORIGINAL[: len(got)]
    last_chunk_end = max(pos + 9 + length for pos, op, length in records(data) if op == 0x06)
    assert (len(got) == len(ORIGINAL)) == (cut >= last_chunk_end)
    assert len(warnings) == 1 and 'no summary or footer' in warnings[0], warnings
    assert f'{len(got)} messages read' in warnings[0]


def test_a_cut_zstd_chunk_gives_what_streaming_decompression_yields(tmp_path):
    data = (BAGS / 'maneuver' / 'maneuver.mcap').read_bytes()
    chunks = [(pos, length) for pos, op, length in records(data) if op == 0x06]
    assert len(chunks) >= 2
    first_end = chunks[0][0] + 9 + chunks[0][1]
    in_first = read_all(cut_copy(tmp_path, first_end), [])  # exactly the first chunk
    counts = []
    for k, at in enumerate((0.2, 0.5, 0.8)):
        cut = chunks[1][0] + 9 + int(chunks[1][1] * at)
        sub = tmp_path / f'second_{k}'
        sub.mkdir()
        (sub / 'maneuver.mcap').write_bytes(data[:cut])
        warnings: list[str] = []
        got = read_all(sub, warnings)
        assert got == ORIGINAL[: len(got)]
        counts.append(len(got))
        assert 'from the chunk the file ends in' in warnings[0] and 'about' in warnings[0]
    # zstd yields a block (128 KiB of records) once the block is on disk: more of the cut chunk on
    # disk, more of its messages read
    assert len(in_first) <= counts[0] < counts[1] < counts[2] < len(ORIGINAL)


def test_a_cut_inside_a_message_loses_that_message_only(tmp_path):
    """An uncompressed-chunk MCAP cut inside a message record: every message before it is read."""
    fixes = [m for m in ORIGINAL if m[0] == '/fix'][:200]
    plain = tmp_path / 'plain'
    with Writer(plain, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection('/fix', FIX, typestore=TYPESTORE)
        for _, t, raw in fixes:
            w.write(conn, t, raw)
    data = next(plain.glob('*.mcap')).read_bytes()
    pos, op, length = next(r for r in records(data) if r[1] == 0x06)
    head = 9 + 8 + 8 + 8 + 4 + 4 + 8  # chunk record header, compression ''
    assert data[pos + 9 + 28 : pos + 9 + 32] == b'\0\0\0\0'  # uncompressed
    inner, k = pos + head, 0
    while k < 120:  # the start of message record 120 (after the schema and channel records)
        op_, len_ = struct.unpack_from('<BQ', data, inner)
        k += op_ == 0x05
        inner += 9 + len_
    for into in (1, 9, 20, 60):  # inside the message header and inside its data
        bag = tmp_path / f'in_message_{into}'
        bag.mkdir()
        (bag / 'x.mcap').write_bytes(data[: inner + into])
        assert read_all(bag, []) == fixes[:120]


def test_a_recorder_killed_mid_write(tmp_path):
    """A writer process killed (SIGKILL) while recording: its bag directory has storage and no
    metadata; replay reads the complete chunks and exits 0 with one warning."""
    bag = tmp_path / 'killed'
    script = textwrap.dedent(
        f"""
        import sys, time
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
        from mm_estimator.io.bagio import TYPESTORE, iter_bag
        msgs = [(t, m) for topic, t, m in iter_bag({str(BAGS / 'maneuver')!r}, {{'/fix': 1}})]
        w = Writer({str(bag)!r}, version=9, storage_plugin=StoragePlugin.MCAP)
        w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        w.open()
        conn = w.add_connection('/fix', {FIX!r}, typestore=TYPESTORE)
        span = msgs[-1][0] - msgs[0][0] + 100_000_000
        for k in range(8):  # 8 passes of the bag's fixes, stamps moved on: several chunks
            for t, m in msgs:
                w.write(conn, t + k * span, TYPESTORE.serialize_cdr(m, {FIX!r}))
        print('written', flush=True)
        time.sleep(600)
        """
    )
    proc = subprocess.Popen(
        [sys.executable, '-c', script], stdout=subprocess.PIPE, text=True, cwd=ROOT
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == 'written'
        time.sleep(0.2)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert not (bag / 'metadata.yaml').exists() and list(bag.glob('*.mcap'))
    warnings: list[str] = []
    got = read_all(bag, warnings)
    assert 0 < len(got) < 8 * 1200, len(got)
    assert len(warnings) == 1 and 'no metadata.yaml' in warnings[0] and 'lost' in warnings[0]
    r = subprocess.run(
        [sys.executable, '-m', 'mm_estimator.cli.main', 'replay', str(bag), '--params',
         str(MANEUVER)],
        capture_output=True, text=True, cwd=ROOT, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert 'Traceback' not in r.stderr
    assert sum(line.startswith('warning: bag') for line in r.stderr.splitlines()) == 1, r.stderr


def sqlite_bag_with_wal(tmp_path: Path, keep_metadata: bool) -> tuple[Path, int]:
    """A sqlite3 bag whose last messages are only in the write-ahead log of a writer that died."""
    full = tmp_path / 'full'
    fixes = [m for m in ORIGINAL if m[0] == '/fix'][:300]
    with Writer(full, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        conn = w.add_connection('/fix', FIX, typestore=TYPESTORE)
        for _, t, raw in fixes:
            w.write(conn, t, raw)
    bag = tmp_path / ('wal_meta' if keep_metadata else 'wal')
    shutil.copytree(full, bag)
    if not keep_metadata:
        (bag / 'metadata.yaml').unlink()
    db3 = next(bag.glob('*.db3'))
    db = sqlite3.connect(db3)
    db.execute('DELETE FROM messages WHERE id > 100')
    db.commit()
    db.close()
    src = next(full.glob('*.db3'))
    writer = textwrap.dedent(
        f"""
        import os, sqlite3
        db = sqlite3.connect({str(db3)!r})
        db.execute('PRAGMA journal_mode=WAL')
        db.execute('PRAGMA wal_autocheckpoint=0')
        db.execute("ATTACH DATABASE {str(src)} AS src".replace("{str(src)}", repr({str(src)!r})))
        db.execute('INSERT INTO messages (topic_id, timestamp, data) '
                   'SELECT topic_id, timestamp, data FROM src.messages WHERE id > 100')
        db.commit()
        os._exit(0)  # killed: no checkpoint, no close
        """
    )
    subprocess.run([sys.executable, '-c', writer], check=True)
    assert (bag / f'{db3.name}-wal').stat().st_size > 0 and (bag / f'{db3.name}-shm').exists()
    return bag, len(fixes)


@pytest.mark.parametrize('keep_metadata', [True, False])
def test_a_sqlite3_bag_with_leftover_wal_is_read_whole(tmp_path, keep_metadata):
    bag, n = sqlite_bag_with_wal(tmp_path, keep_metadata)
    before = {p.name: p.read_bytes() for p in bag.iterdir()}
    warnings: list[str] = []
    got = read_all(bag, warnings)
    assert got == [m for m in ORIGINAL if m[0] == '/fix'][:n]
    assert len(warnings) == 1 and 'write-ahead log' in warnings[0], warnings
    # the input is never written: the log was merged in a copy
    assert {p.name: p.read_bytes() for p in bag.iterdir()} == before
    assert replay(bag, load_config(MANEUVER)).processed == n


def test_nothing_readable_stays_exit_3_on_a_line_of_its_own(tmp_path, capfd):
    empty = cut_copy(tmp_path, 40)  # the header only
    junk = tmp_path / 'junk.mcap'
    junk.write_bytes(b'\x89MCAP0\r\n' + bytes(range(256)) * 4)
    for bag in (empty, junk):
        with pytest.raises(BagError, match='cannot be read'):
            read_all(bag, [])
        # with the progress bar on: the error starts a line of its own (stderr is not a TTY here)
        assert cli_main(['replay', str(bag), '--params', str(MANEUVER)]) == 3
        err = capfd.readouterr().err
        assert 'Traceback' not in err
        line = next(x for x in err.splitlines() if 'cannot be read' in x)
        assert line.startswith('mm-estimator: bag'), err


def test_an_error_while_reading_ends_the_progress_line_first(tmp_path, capfd, monkeypatch):
    from mm_estimator.io import bagio

    real = bagio._stream

    def failing(*args, **kwargs):
        yield from real(*args, **kwargs)
        raise BagError('bag x is corrupt: reading stopped')

    monkeypatch.setattr(bagio, '_stream', failing)
    code = cli_main(
        ['replay', str(BAGS / 'maneuver'), '--params', str(MANEUVER)]
    )  # a chunk, then the error
    err = capfd.readouterr().err
    assert code == 3
    line = next(x for x in err.splitlines() if 'reading stopped' in x)
    assert line.startswith('mm-estimator: bag'), err


def test_validate_and_fit_read_damaged_bags_too(tmp_path):
    from mm_estimator.offline.fit import prepare
    from mm_estimator.offline.validate import validate_bag

    size = (BAGS / 'maneuver' / 'maneuver.mcap').stat().st_size
    bag = cut_copy(tmp_path, int(size * 0.8))
    cfg = load_config(MANEUVER)
    n = sum(1 for m in read_all(bag, []) if m[0] == '/fix')
    assert 0 < n < 1200
    result = validate_bag(bag, cfg)
    assert result.counts['fix']['processed'] == n
    warnings: list[str] = []
    problem = prepare(bag, cfg, 'cv', warn=warnings.append)
    assert len(problem.steps) == n
    assert any('no summary or footer' in w for w in warnings), warnings
