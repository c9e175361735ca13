"""Streaming replay: the merge by header stamp in bounded chunks equals sorting the whole bag."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mm_estimator.config.params import load_config
from mm_estimator.io.bagio import (
    TYPESTORE,
    BagWriter,
    iter_bag,
    raw_stamp,
    raw_stamps,
    stream_sorted,
)
from mm_estimator.offline.replay import replay

ROOT = Path(__file__).resolve().parents[1]
POINT = 'geometry_msgs/msg/PointStamped'


def _point(t_ns: int, frame: str = 'map'):
    T = TYPESTORE.types
    return T[POINT](
        header=T['std_msgs/msg/Header'](
            stamp=T['builtin_interfaces/msg/Time'](
                sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000
            ),
            frame_id=frame,
        ),
        point=T['geometry_msgs/msg/Point'](x=1.0, y=2.0, z=3.0),
    )


def test_streaming_merge_equals_sorting_the_whole_bag(tmp_path):
    """Three topics whose log times lag their header stamps by different, random latencies (each topic
    logged in the order of its stamps, ties across topics): small chunks and a small buffer give the order of a full sort
    by (stamp, bag order)."""
    rng = np.random.default_rng(7)
    topics = {f'/s{i}': POINT for i in range(3)}
    records = []
    for i, topic in enumerate(topics):
        stamps = 1_000_000_000 + np.cumsum(rng.integers(1, 5, size=400)) * 1_000_000
        latency = rng.integers(0, 40_000_000, size=400) + 10_000_000 * i
        # a topic's messages are logged in the order of their stamps (one publisher, FIFO)
        log = np.maximum.accumulate(stamps + latency)
        for t, lg in zip(stamps.tolist(), log.tolist()):
            records.append((lg, t, topic))
    records.sort()  # the bag's (log time) order
    with BagWriter(tmp_path / 'bag', topics) as w:
        for log, t, topic in records:
            w.write(topic, log, _point(t))
    # the old way: read the whole bag, sort by (stamp, bag order)
    full = sorted(
        (m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec, order, topic)
        for order, (topic, _, m) in enumerate(iter_bag(tmp_path / 'bag', topics))
    )
    assert len(full) == 1200
    got = []
    for chunk in stream_sorted(tmp_path / 'bag', topics, chunk=17, max_buffer=1000):
        assert len(chunk) <= 17 + 1000
        got.extend((t, topic) for t, _, topic, raw in chunk if raw_stamp(raw) == t)
    assert got == [(t, topic) for t, _, topic in full]


def test_replay_without_keeping_the_arrays_gives_the_same_summary():
    bag, params = ROOT / 'bags' / 'maneuver', ROOT / 'config' / 'maneuver.yaml'
    cfg = load_config(params)
    kept, streamed = replay(bag, cfg), replay(bag, cfg, keep=False)
    assert streamed.processed == kept.processed > 1000
    assert streamed.summary() == kept.summary()
    assert len(streamed.stamps_ns) == 0


def test_raw_stamps_equals_raw_stamp_per_message():
    """The vectorised stamp read equals the per-message one: both byte orders, negative seconds, a
    nanosec above 2^31, a short buffer and one that is not CDR."""
    little = TYPESTORE.serialize_cdr(_point(1_700_000_000_123_456_789), POINT)
    big = TYPESTORE.serialize_cdr(_point(5_000_000_007), POINT, little_endian=False)
    odd = bytearray(little)
    odd[4:8] = (-3).to_bytes(4, 'little', signed=True)
    odd[8:12] = (3_000_000_000).to_bytes(4, 'little')
    raws = [little, big, bytes(odd), little[:10], b'\x07' + little[1:]]
    stamps, ok = raw_stamps(raws)
    assert (
        ok.tolist() == [raw_stamp(r) is not None for r in raws] == [True, True, True, False, False]
    )
    assert [int(t) for t, good in zip(stamps, ok) if good] == [raw_stamp(r) for r in raws[:3]]
