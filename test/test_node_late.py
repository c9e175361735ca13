"""Late measurements in the live node: a bag played with delayed topics (``mm-estimator play --delay``,
``--random-delay``) into a running node with ``node.history_length`` gives, for every stamp, what replay of
the undelayed bag gives.

The player sends each message at its log time plus its topic's delay (bag seconds, header stamps
unchanged), so a GNSS fix stamped t reaches the node after the IMU and wheel messages stamped up to
t + delay; the node rolls the bank back and re-applies them (:meth:`Estimator.apply`).

What is compared: with ``node.publish_reapplied: true`` the node publishes every re-applied estimate, so a
stamp is published once more for each roll-back that re-applies it; the LAST output published for each
stamp must equal replay's (last) output at that stamp to 1e-9 (probabilities, state, covariance, and the
odometry's 85 doubles), and the stamps published must be exactly replay's.  With the default (``false``,
the newest only) the outputs stay in stamp order, and an output is replay's exactly when no measurement
stamped at or before it was still on its way (:func:`test_default_publishes_in_time_order_newest_corrected`).

Equal stamps on different topics are applied in arrival order (a late one after those applied at its
stamp, as the estimator documents); the ugv bag stamps its 100, 20 and 5 Hz topics on one grid, so
random per-topic delays would change the order at equal stamps (in the EKF/IMM bank that changes the
estimates by up to 0.5).  The random-delay test therefore plays a copy of the bag's first seconds whose
wheel and GNSS stamps are moved 1 and 2 ms later (:func:`untied_bag`): one stamp order, whatever the
delays.  The 200 ms GNSS delay keeps the bag's order at equal stamps (IMU, wheel, GNSS): the bundled bag.

Domain: ROS_DOMAIN_ID 60 + pid % 40 (the other node test modules use 100 and up).
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from test_node_helpers import (
    ROOT,
    NodeProcess,
    Outputs,
    RosHarness,
    dds_env,
    finish_player,
    resume_player,
    start_player,
    values,
    wait_for,
)

from mm_estimator.config.params import load_config
from mm_estimator.io.bagio import TYPESTORE, open_reader, typestore_types
from mm_estimator.io.outputs import OutputBuilder
from mm_estimator.offline.replay import replay

BAG = ROOT / 'bags' / 'ugv'
PARAMS = ROOT / 'config' / 'ugv.yaml'
TOPICS = ['/gnss', '/imu', '/wheel/odom']
SECONDS = 4.0  # of the ugv bag played: about 400 IMU, 80 wheel and 20 GNSS messages
RATE = 4.0
HISTORY = ['-p', 'node.history_length:=0.5']
NODE_ARGS = [
    '-p',
    'node.qos.reliability:=reliable',
    '-p',
    'node.qos.depth:=1000',
    '-p',
    'node.qos.output_depth:=10000',
    '-p',
    'node.diagnostics_period:=0.25',
]


@pytest.fixture(scope='module')
def env() -> dict[str, str]:
    return dds_env(60)


@pytest.fixture(scope='module')
def ros(env: dict[str, str]):
    harness = RosHarness(env, 'mm_estimator_test_late')
    yield harness
    harness.close()


@pytest.fixture(scope='module')
def cfg():
    return load_config(PARAMS)


@pytest.fixture(scope='module')
def ugv_slice(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The first SECONDS of the ugv bag, as recorded (replay of the whole bag takes seconds)."""
    return untied_bag(BAG, tmp_path_factory.mktemp('late') / 'ugv', SECONDS, {})


# ----------------------------------------------------------------------------- references


def untied_bag(src: Path, dst: Path, seconds: float, shift_ns: dict[str, int]) -> Path:
    """The first ``seconds`` of ``src`` (topics TOPICS) with each topic's header stamps and log times moved
    by ``shift_ns[topic]`` (the CDR header's stamp patched in place), as an MCAP rosbag2."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    reader = open_reader(src)
    writer = Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    try:
        conns = [c for c in reader.connections if c.topic in TOPICS]
        out = {
            c.topic: writer.add_connection(c.topic, c.msgtype, typestore=TYPESTORE) for c in conns
        }
        first = None
        for conn, log_ns, raw in reader.messages(connections=conns):
            first = log_ns if first is None else first
            if log_ns - first > seconds * 1e9:
                break
            data = bytearray(raw)
            assert data[1] == 1, 'little-endian CDR'
            sec, nsec = struct.unpack_from(
                '<iI', data, 4
            )  # std_msgs/Header.stamp after the encapsulation
            stamp = sec * 1_000_000_000 + nsec + shift_ns.get(conn.topic, 0)
            struct.pack_into('<iI', data, 4, *divmod(stamp, 1_000_000_000))
            writer.write(out[conn.topic], log_ns + shift_ns.get(conn.topic, 0), bytes(data))
    finally:
        writer.close()
        reader.close()
    return dst


def reference(bag: Path, cfg):
    """replay() of the undelayed bag and the number of measurements it processed."""
    ref = replay(bag, cfg)
    return ref, len(ref.stamps_ns)


def odometry_values(msg) -> np.ndarray:
    """The 85 doubles of an rclpy Odometry after its header (:meth:`OutputBuilder.odometry_values`)."""
    p, t = msg.pose.pose, msg.twist.twist
    return np.r_[
        p.position.x, p.position.y, p.position.z,
        p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w,
        np.asarray(msg.pose.covariance),
        t.linear.x, t.linear.y, t.linear.z, t.angular.x, t.angular.y, t.angular.z,
        np.asarray(msg.twist.covariance),
    ]  # fmt: skip


def last_of_each_stamp(stamps: np.ndarray) -> dict[int, int]:
    """stamp -> index of the last output with that stamp."""
    return {int(s): i for i, s in enumerate(stamps.tolist())}


def assert_like_replay(got: dict[str, np.ndarray], ref, n: int, cfg, stamps=None) -> None:
    """For each stamp (of ``stamps``, default: every one replay gives), the last output the node published
    with that stamp equals replay's last output at it, to 1e-9; every stamp replay gives was published and
    no other.  ``got``: stamps (N,), probabilities (N, J), state (N, n), covariance (N, n*n), odometry (N, 85)."""
    mine, theirs = last_of_each_stamp(got['stamps']), last_of_each_stamp(ref.stamps_ns[:n])
    missing = sorted(set(theirs) - set(mine))
    extra = sorted(set(mine) - set(theirs))
    assert not missing and not extra, f'stamps missing {missing[:5]}, extra {extra[:5]}'
    keys = sorted(theirs) if stamps is None else sorted(stamps)
    i = [mine[s] for s in keys]
    j = [theirs[s] for s in keys]
    builder = OutputBuilder(
        typestore_types, cfg.model_names, cfg.state, cfg.output.frame_id, cfg.output.child_frame_id,
        planar=cfg.two_d_mode,
    )  # fmt: skip
    odom = np.array([builder.odometry_values(ref.means[k], ref.covariances[k]) for k in j])
    for name, a, b in (
        ('probabilities', got['probabilities'][i], ref.probabilities[j]),
        ('state', got['state'][i], ref.means[j]),
        ('covariance', got['covariance'][i], ref.covariances[j].reshape(len(j), -1)),
        ('odometry', got['odometry'][i], odom),
    ):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9, err_msg=name)


def arrays(out: Outputs) -> dict[str, np.ndarray]:
    n = out.count()
    return {
        'stamps': out.stamps()[:n],
        'probabilities': np.array(out.probabilities[:n]),
        'state': np.array(out.state[:n]),
        'covariance': np.array(out.covariance[:n]),
        'odometry': np.array([odometry_values(m) for m in out.odometry[:n]]),
    }


# ----------------------------------------------------------------------------- the node


def run_delayed(
    ros: RosHarness,
    env: dict[str, str],
    tmp_path: Path,
    bag: Path,
    cfg,
    n_processed: int,
    node_args: list[str],
    player_args: list[str],
    params: Path = PARAMS,
    rate: float = RATE,
    topics: list[str] = TOPICS,
) -> tuple[dict[str, np.ndarray], dict[str, dict[str, str]], str]:
    """Start the node on ``params``, play the bag's ``topics`` with ``player_args`` (the delays) at
    ``rate``; once the node has processed ``n_processed`` measurements and its outputs stopped arriving:
    (the outputs, the measurement statuses by name, the player's summary)."""
    out = Outputs(ros, cfg.output.namespace)
    node = NodeProcess(
        ['--params-file', str(params), *NODE_ARGS, *node_args], env, tmp_path / 'node.log'
    )
    player = start_player(bag, env, rate, topics, player_args, paused=True)
    try:
        assert wait_for(lambda: out.matched() or not node.alive(), 60), 'the node did not come up'
        assert node.alive(), node.text()
        assert wait_for(
            lambda: (
                (s := out.status('mm_estimator: bank')) is not None
                and int(values(s)['output subscribers']) >= 1
            ),
            30,
        ), node.text()
        resume_player(player)

        def processed() -> int:
            bank = out.status('mm_estimator: bank')
            return -1 if bank is None else int(values(bank)['processed measurements'])

        if not wait_while_progressing(processed, n_processed):
            player.kill()
            raise AssertionError(
                f'processed {processed()} of {n_processed}; player: {player.communicate()[0]}; '
                f'node:\n{node.text()}'
            )
        # the outputs stopped arriving: ten polls 50 ms apart saw the same counts, the same on every
        # topic (a reliable topic that lost a sample under load gets it again only at the writer's
        # next heartbeat, so one topic may lag the others for a while)
        counts: list[tuple[int, ...]] = []
        assert wait_for(
            lambda: (
                counts.append(tuple(out.counts().values()))
                or (counts[-10:] == [counts[-1]] * 10 and len(set(counts[-1])) == 1)
            ),
            20,
        ), counts[-1]
        summary = finish_player(player)
        statuses = {
            m.name: values(out.status(f'mm_estimator: measurement {m.name} '))
            for m in cfg.measurements
        }
        assert node.alive()
        got = arrays(out)
        assert len(set(out.counts().values())) == 1, out.counts()
    finally:
        if player.poll() is None:
            player.kill()
            player.wait()
        rc = node.stop()
        out.close()
    assert rc == 0, node.text()
    return got, statuses, summary


def wait_while_progressing(count, target: int, quiet: float = 30.0) -> bool:
    """Wait until ``count()`` reaches ``target``, as long as it keeps growing: False once it stood still
    for ``quiet`` seconds (a loaded machine slows the node; a node that stopped does not move)."""
    last = -2
    while not wait_for(lambda: count() >= target, quiet):
        now = count()
        if now <= last:
            return False
        last = now
    return True


@pytest.mark.ros
def test_gnss_200_ms_late_into_node_equals_replay(ros, env, tmp_path, cfg, ugv_slice):
    """The ugv bag with /gnss sent 200 ms after its stamps: every stamp's last output is replay's."""
    ref, n = reference(ugv_slice, cfg)
    got, statuses, summary = run_delayed(
        ros, env, tmp_path, ugv_slice, cfg, n,
        [*HISTORY, '-p', 'node.publish_reapplied:=true'],
        ['--delay', '/gnss=0.2'],
    )  # fmt: skip
    assert not any('rejected out_of_order' in s for s in statuses.values()), statuses
    fixes = int(statuses['gnss']['processed'])
    assert fixes == ref.measurement[:n].count('gnss') >= 20
    # each fix re-applied about 0.2 s of IMU and wheel measurements (100 Hz x 2 + 20 Hz x 2): published again
    assert len(got['stamps']) > n + fixes * 30, (len(got['stamps']), n, summary)
    assert_like_replay(got, ref, n, cfg)


@pytest.mark.ros
def test_random_per_topic_delays_into_node_equal_replay(ros, env, tmp_path, cfg):
    """Each topic delayed by a seeded random constant in [0, 0.3) s (--random-delay 0.3 --delay-seed 1)
    on the untied copy of the bag: every stamp's last output is replay's of the undelayed copy."""
    from mm_estimator.ros.player import topic_delays

    bag = untied_bag(
        BAG, tmp_path / 'ugv_untied', SECONDS, {'/wheel/odom': 1_000_000, '/gnss': 2_000_000}
    )
    delays = topic_delays(TOPICS, None, 0.3, 1)
    # the draws reorder all three streams: no two delays within 20 ms, GNSS not the latest
    spread = sorted(delays.values())
    assert min(np.diff(spread)) > 0.02 and delays['/gnss'] < max(spread), delays
    ref, n = reference(bag, cfg)
    got, statuses, summary = run_delayed(
        ros, env, tmp_path, bag, cfg, n,
        [*HISTORY, '-p', 'node.publish_reapplied:=true'],
        ['--random-delay', '0.3', '--delay-seed', '1'],
    )  # fmt: skip
    assert not any('rejected out_of_order' in s for s in statuses.values()), statuses
    assert len(got['stamps']) > n + 100, (len(got['stamps']), n, summary)
    assert_like_replay(got, ref, n, cfg)


GNSS_DELAY = 0.1


@pytest.mark.ros
def test_default_publishes_in_time_order_newest_corrected(ros, env, tmp_path, cfg, ugv_slice):
    """node.publish_reapplied false (the default), /gnss 100 ms late: the outputs are in stamp order, one
    per processed measurement plus one per roll-back (the newest, again); an output equals replay's when
    no fix stamped at or before it was still on its way, and one published while a fix was on its way
    (stamps in [fix, fix + 0.1 s) but the newest before the fix arrived) does not."""
    ref, n = reference(ugv_slice, cfg)
    got, statuses, summary = run_delayed(
        ros, env, tmp_path, ugv_slice, cfg, n, HISTORY, ['--delay', f'/gnss={GNSS_DELAY}']
    )
    stamps = got['stamps']
    assert np.all(np.diff(stamps) >= 0), 'outputs out of stamp order'
    fixes = ref.stamps_ns[:n][np.array(ref.measurement[:n]) == 'gnss']
    assert int(statuses['gnss']['processed']) == len(fixes) >= 20
    # the fix's own estimate is not published, the newest re-applied one is: n - fixes + fixes
    assert len(stamps) == n, (len(stamps), n, summary)
    unique = np.unique(ref.stamps_ns[:n])
    pending, stale = set(), set()
    for u in fixes.tolist():
        window = unique[(unique >= u) & (unique < u + GNSS_DELAY * 1e9)]
        pending |= set(window.tolist())
        stale |= set(window[:-1].tolist())  # the last may be the newest when the fix arrives
    clean = set(unique.tolist()) - pending
    assert len(clean) > 100 and len(stale) > 100, (len(clean), len(stale))
    assert_like_replay(got, ref, n, cfg, clean)
    mine, theirs = last_of_each_stamp(stamps), last_of_each_stamp(ref.stamps_ns[:n])
    for s in sorted(stale):
        assert np.abs(got['state'][mine[s]] - ref.means[theirs[s]]).max() > 1e-6, s


# ----------------------------------------------------------------------------- the comparison can fail


def test_comparison_fails_without_history(cfg, ugv_slice):
    """The same comparison on the estimates an estimator computes from the messages in the order the
    delayed player sends them: equal with a 0.5 s history (every estimate kept, as publish_reapplied),
    failing without one (each fix out_of_order)."""
    from mm_estimator.estimator.routing import Estimator
    from mm_estimator.io.bagio import stream_sorted
    from mm_estimator.ros.player import delayed

    ref, n = reference(ugv_slice, cfg)
    types = Estimator(cfg).topic_types
    items = [
        (stamp, topic, raw) for c in stream_sorted(ugv_slice, types) for stamp, _, topic, raw in c
    ]
    sent = [(t, raw) for _, _, t, raw in delayed(items, {'/gnss': 200_000_000})]
    assert [t for t, _ in sent] != [t for _, t, _ in items]
    builder = OutputBuilder(
        typestore_types, cfg.model_names, cfg.state, cfg.output.frame_id, cfg.output.child_frame_id,
        planar=cfg.two_d_mode,
    )  # fmt: skip

    def outputs(history: float) -> tuple[dict[str, np.ndarray], Estimator]:
        est = Estimator(cfg, history_length=history)
        ps = [p for t, raw in sent for p in est.handle_raw(t, raw)]
        return {
            'stamps': np.array([p.stamp_ns for p in ps]),
            'probabilities': np.array([p.probabilities for p in ps]),
            'state': np.array([p.mean for p in ps]),
            'covariance': np.array([p.covariance.ravel() for p in ps]),
            'odometry': np.array([builder.odometry_values(p.mean, p.covariance) for p in ps]),
        }, est

    got, est = outputs(0.5)
    assert est.history.rollbacks >= 15
    assert_like_replay(got, ref, n, cfg)
    got, est = outputs(0.0)
    assert est.counts['gnss'].rejected['out_of_order'] >= 15
    with pytest.raises(AssertionError):
        assert_like_replay(got, ref, n, cfg)


# ----------------------------------------------------------------------------- the player's delays


def test_delayed_sends_at_log_time_plus_topic_delay():
    from mm_estimator.ros.player import delayed

    items = [(t, topic, f'{topic}{t}') for t in range(0, 100, 10) for topic in ('/a', '/b')]
    sent = list(delayed(iter(items), {'/b': 20}))
    assert [s for s, *_ in sent] == sorted(s for s, *_ in sent)
    assert sorted(p for *_, p in sent) == sorted(p for *_, p in items)
    for send, log, topic, payload in sent:
        assert send == log + (20 if topic == '/b' else 0) and payload == f'{topic}{log}'
    # equal send times go in log order: /b stamped 0 (sent at 20) before /a stamped 20
    assert [p for *_, p in sent][:6] == ['/a0', '/a10', '/b0', '/a20', '/b10', '/a30']
    assert list(delayed(iter(items), {})) == [(t, t, topic, p) for t, topic, p in items]


def test_topic_delays_seeded_and_checked():
    from mm_estimator.ros.player import DelayError, topic_delays

    a = topic_delays(TOPICS, {'/gnss': 0.2}, 0.3, 7)
    assert a == topic_delays(reversed(TOPICS), {'/gnss': 0.2}, 0.3, 7)  # seeded, in sorted order
    assert a['/gnss'] == 0.2 and all(0 <= a[t] < 0.3 for t in TOPICS)
    assert a != topic_delays(TOPICS, {'/gnss': 0.2}, 0.3, 8)
    assert topic_delays(TOPICS) == dict.fromkeys(TOPICS, 0.0)
    with pytest.raises(DelayError, match=r"\['/nope'\].*not played"):
        topic_delays(TOPICS, {'/nope': 0.1})
    with pytest.raises(DelayError, match='-1'):
        topic_delays(TOPICS, None, -1.0)


@pytest.mark.parametrize(
    'args,message',
    [
        (['--delay', '/gnss'], "'/gnss': expected TOPIC=SECONDS"),
        (['--delay', '/gnss=soon'], "'soon' is not a number of seconds"),
        (['--delay', '/gnss=-0.2'], 'must be finite and >= 0 s, got -0.2'),
        (['--delay', '/gnss=inf'], 'must be finite and >= 0 s, got inf'),
        (['--random-delay', 'nan'], 'must be finite and >= 0 s, got nan'),
        (['--delay', '/nope=0.2'], "--delay on ['/nope']: not played"),
    ],
)
def test_play_rejects_bad_delays_with_exit_2(args, message, capsys):
    """Exit 2 and one line naming the bad value, before any DDS participant (no wait: --wait-timeout 0)."""
    from mm_estimator.cli.main import main

    try:
        rc = main(['play', str(BAG), '--topics', *TOPICS, '--wait-timeout', '0', *args])
    except SystemExit as exc:  # argparse's own error exit
        rc = exc.code
    assert rc == 2
    err = capsys.readouterr().err
    assert message in err, err
