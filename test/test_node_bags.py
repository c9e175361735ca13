"""The live node against replay: every bundled bag played into a running node equals replay() on the bag.

Also the package as ``ros2 run`` finds it: built with colcon in a temporary workspace, the executable
resolved through ament_index (``get_package_prefix('mm_estimator') + lib/mm_estimator/mm_estimator_node``)
and started with a params file; it appears in the ROS graph publishing the contract topics.

The node subscribes reliable here (``node.qos.reliability:=reliable``, depth 1000) and publishes with
depth 1000 (``node.qos.output_depth``): with the defaults (best-effort SensorDataQoS in, depth 10 out)
a loaded 2-core machine dropped a few messages at start-up in about one run of three, and outputs when
this test process fell behind at 400 outputs/s; these tests assert that none is lost.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from test_node_helpers import (
    PY,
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

from mm_estimator.config.params import load_config, load_params_file, write_params_file
from mm_estimator.estimator.routing import Estimator
from mm_estimator.io.bagio import iter_bag
from mm_estimator.offline.replay import replay

pytestmark = pytest.mark.ros  # DDS participants and ROS 2 subprocesses

BAGS = ROOT / 'bags'
RELIABLE = [
    '-p',
    'node.qos.reliability:=reliable',
    '-p',
    'node.qos.depth:=1000',
    '-p',
    'node.qos.output_depth:=1000',
    '-p',
    'node.diagnostics_period:=0.25',
]

# (bag, rate, seconds of the bag to play (0 = all)): every bundled bag whole at 10x or 20x, and a
# 1x prefix of the three-topic bag (orientation source + two measurements, cross-topic ordering),
# and ugv_multipath (EKF members with measurement-fault hypotheses).
# (damper runs on sim time: node use_sim_time:=true, player --clock.)
CASES = [
    ('two_sensors', 10.0, 0.0),
    ('damper_drift', 20.0, 0.0),
    ('complexity', 20.0, 0.0),
    ('two_sensors', 1.0, 6.0),
    ('ugv_multipath', 1.0, 6.0),  # EKF members with measurement-fault hypotheses (issue 22)
]


@pytest.fixture(scope='module')
def env() -> dict[str, str]:
    return dds_env(140)


@pytest.fixture(scope='module')
def ros(env: dict[str, str]):
    harness = RosHarness(env, 'mm_estimator_test_bags')
    yield harness
    harness.close()


NODE_UP_S = 300.0
"""How long a node may take to come up: a few seconds here with warm caches; the limit holds on a machine
four times slower, under load, and is reached only by a node that hangs (the wait ends as soon as it is up)."""


def _bag(name: str) -> Path:
    bag = BAGS / name
    if not (bag / 'metadata.yaml').is_file():
        pytest.fail(f'bundled bag {bag} is missing (make bags)')
    return bag


def _topics(cfg) -> list[str]:
    return sorted({m.topic for m in cfg.measurements} | {s.topic for s in cfg.orientation_sources})


def _expected(bag: Path, cfg, duration: float):
    """replay() of the bag, cut to the messages the player sends for ``duration`` s (log time = stamp here)."""
    ref = replay(bag, cfg)
    if not duration:
        return ref, ref.processed
    first = next(iter_bag(bag, {t: '' for t in _topics(cfg)}))[1]
    return ref, int(np.searchsorted(ref.stamps_ns, first + int(duration * 1e9), side='right'))


def _played_counts(bag: Path, cfg, duration: float) -> dict[str, int]:
    """Messages per measurement topic the player sends."""
    counts: dict[str, int] = {}
    first = None
    for topic, t, _ in iter_bag(bag, {t: '' for t in _topics(cfg)}):
        first = t if first is None else first
        if duration and t - first > duration * 1e9:
            break
        counts[topic] = counts.get(topic, 0) + 1
    return counts


def run_and_compare(
    ros: RosHarness,
    env: dict[str, str],
    tmp_path: Path,
    bag_name: str,
    rate: float,
    duration: float,
    exe: list[str] | None = None,
    node_env: dict[str, str] | None = None,
    extra_args: tuple[str, ...] = (),
    player_args: tuple[str, ...] = (),
    before_play=None,
    after_play=None,
    sim_time_from: int | None = None,
    bag: Path | None = None,
    params: Path | None = None,
) -> Outputs:
    """Start the node, play the bag, and compare every output with replay to 1e-9; returns the outputs.

    ``before_play(out)`` runs once the node is up, ``after_play(out)`` once every output arrived.  With
    ``sim_time_from`` (ns) the test first drives /clock from there, 0.3 s at each poll (ClockTicks), until
    the node's diagnostics timer (on sim time) has reported, before the bag's own /clock starts.  ``bag`` and
    ``params`` default to the bundled bag ``bag_name`` and its config/<bag_name>.yaml.
    """
    bag = bag or _bag(bag_name)
    params = params or ROOT / 'config' / f'{bag_name}.yaml'
    cfg = load_config(params)
    ref, expected = _expected(bag, cfg, duration)
    out = Outputs(ros, cfg.output.namespace)
    node = NodeProcess(
        ['--params-file', str(params), *RELIABLE, *extra_args],
        node_env or env,
        tmp_path / f'node_{bag_name}.log',
        exe,
    )
    extra = ['--duration', str(duration)] if duration else []
    # started now (its imports overlap the node's start-up), playing once this process says so
    player = start_player(bag, env, rate, _topics(cfg), [*extra, *player_args], paused=True)
    try:
        assert wait_for(lambda: out.matched() or not node.alive(), NODE_UP_S), (
            'the node did not come up'
        )
        assert node.alive(), node.text()
        clock = None if sim_time_from is None else ClockTicks(ros, sim_time_from)

        def node_sees_us() -> bool:
            s = out.status('mm_estimator: bank')
            seen = s is not None and int(values(s)['output subscribers']) >= 1
            if not seen and clock is not None:
                clock.tick()  # on sim time the diagnostics timer fires only when /clock advances
            return seen

        # the node's side of the match: its output publishers see this process's subscriptions
        try:
            assert wait_for(node_sees_us, NODE_UP_S, step=0.3), node.text()
        finally:
            if clock is not None:
                clock.close()
        if before_play is not None:
            before_play(out)
        resume_player(player)
        summary = finish_player(player)
        assert wait_for(lambda: out.count() >= expected, 60), (
            f'{out.count()} of {expected} outputs arrived ({out.counts()}; missing stamps at '
            f'{out.missing(ref.stamps_ns[:expected])}; node: {[values(s) for s in out.statuses()]}); '
            f'player: {summary}; node log:\n{node.text()}'
        )
        wait_for(lambda: False, 0.5)  # late extra outputs (there must be none) would arrive now
        n = out.count()
        assert n == expected, f'{n} outputs, replay processed {expected}'
        np.testing.assert_array_equal(out.stamps()[:n], ref.stamps_ns[:n])
        np.testing.assert_allclose(
            np.array(out.probabilities), ref.probabilities[:n], rtol=0, atol=1e-9
        )
        np.testing.assert_allclose(np.array(out.state), ref.means[:n], rtol=0, atol=1e-9)
        np.testing.assert_allclose(
            np.array(out.covariance), ref.covariances[:n].reshape(n, -1), rtol=0, atol=1e-9
        )
        if after_play is not None:
            after_play(out)
        # none lost: the node's own counters (from /diagnostics) say every played measurement was received
        played = _played_counts(bag, cfg, duration)

        def counted() -> bool:
            st = [out.status(f'mm_estimator: measurement {m.name} ') for m in cfg.measurements]
            return all(
                s is not None and int(values(s)['received']) == played[m.topic]
                for s, m in zip(st, cfg.measurements)
            )

        assert wait_for(counted, 10), [
            values(out.status(f'mm_estimator: measurement {m.name} ')) for m in cfg.measurements
        ]
        bank = out.status('mm_estimator: bank')
        assert int(values(bank)['processed measurements']) == expected
        assert values(bank)['non-finite outputs skipped'] == '0'
        assert node.alive()
    finally:
        if player.poll() is None:
            player.kill()
            player.wait()
        rc = node.stop()
        out.close()
    assert rc == 0, node.text()
    return out


@pytest.mark.parametrize(
    'bag_name,rate,duration',
    CASES,
    ids=[f'{b}-{r:g}x' + (f'-{d:g}s' if d else '') for b, r, d in CASES],
)
def test_bag_into_node_equals_replay(ros, env, tmp_path, bag_name, rate, duration):
    run_and_compare(ros, env, tmp_path, bag_name, rate, duration)


class ClockTicks:
    """/clock from ``start_ns`` on: ``tick()`` advances it by 0.3 s (more than the node's diagnostics period),
    so that the node's timer on sim time fires again, until the wait for its report ends; at most 28 s of
    sim time (the caller starts 30 s before the bag's own /clock).  Reliable, kept until ``close()``: no
    tick is lost to a publisher destroyed before delivering it."""

    STEP_NS = 300_000_000
    SPAN_NS = 28_000_000_000

    def __init__(self, ros: RosHarness, start_ns: int):
        from rosgraph_msgs.msg import Clock

        self.ros, self.Clock, self.start, self.t = ros, Clock, start_ns, start_ns
        self.pub = ros.publisher(Clock, '/clock', 10)
        assert wait_for(lambda: self.pub.get_subscription_count() > 0, NODE_UP_S)
        self.publish()

    def publish(self) -> None:
        msg = self.Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(self.t, 10**9)
        self.pub.publish(msg)

    def tick(self) -> None:
        if self.t + self.STEP_NS <= self.start + self.SPAN_NS:
            self.t += self.STEP_NS
            self.publish()

    def close(self) -> None:
        self.ros.node.destroy_publisher(self.pub)


def tick_clock(ros: RosHarness, times_ns: list[int]) -> None:
    """Publish /clock at these times (once the node subscribes to /clock)."""
    from rosgraph_msgs.msg import Clock

    pub = ros.publisher(Clock, '/clock', 10)
    try:
        assert wait_for(lambda: pub.get_subscription_count() > 0, 20)
        wait_for(lambda: False, 0.3)
        for t in times_ns:
            msg = Clock()
            msg.clock.sec, msg.clock.nanosec = divmod(t, 10**9)
            pub.publish(msg)
            wait_for(lambda: False, 0.05)
    finally:
        ros.node.destroy_publisher(pub)


def test_damper_on_sim_time_equals_replay(ros, env, tmp_path):
    """use_sim_time:=true with the player's /clock at 10x: the filters are unchanged (header stamps drive
    them) and the diagnostics are stamped with bag time (the timer runs on /clock)."""
    bag_start = next(iter_bag(_bag('damper')))[1]
    before, bag_end = bag_start - 30 * 10**9, bag_start + 60 * 10**9

    def final_report(out: Outputs) -> None:
        # the bag's /clock stops with the bag: advance it once more so the node reports its final counts
        out.diagnostics.clear()
        tick_clock(ros, [bag_end + 2 * 10**9])
        assert wait_for(lambda: len(out.diagnostics) > 0, 10), (
            'no diagnostics after the last /clock'
        )

    out = run_and_compare(
        ros,
        env,
        tmp_path,
        'damper',
        10.0,
        0.0,
        extra_args=('-p', 'use_sim_time:=true'),
        player_args=('--clock',),
        after_play=final_report,
        sim_time_from=before,
    )
    stamps = [m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in out.diagnostics]
    assert stamps and all(before <= s <= bag_end + 2 * 10**9 for s in stamps), stamps[:5]


# ----------------------------------------------------------------------------- as ros2 run finds it

PACKAGE_FILES = ('setup.py', 'setup.cfg', 'package.xml', 'requirements.txt', 'README.md')
PACKAGE_DIRS = ('mm_estimator', 'resource', 'config', 'launch')


@pytest.fixture(scope='module')
def colcon_install(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """colcon build of a copy of the package (no .venv, no bags) in a temporary workspace; the install base."""
    ws = tmp_path_factory.mktemp('colcon_ws')
    src = ws / 'src' / 'mm_estimator'
    src.mkdir(parents=True)
    for name in PACKAGE_FILES:
        if (ROOT / name).is_file():
            shutil.copy2(ROOT / name, src / name)
    for name in PACKAGE_DIRS:
        if (ROOT / name).is_dir():
            shutil.copytree(
                ROOT / name, src / name, ignore=shutil.ignore_patterns('__pycache__', '*.pyc')
            )
    cmd = [
        PY,
        '-m',
        'colcon',
        '--log-base',
        str(ws / 'log'),
        'build',
        '--base-paths',
        str(ws / 'src'),
        '--build-base',
        str(ws / 'build'),
        '--install-base',
        str(ws / 'install'),
    ]
    done = subprocess.run(cmd, cwd=ws, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, (
        f'colcon build failed (is colcon-common-extensions installed?):\n'
        f'{done.stdout}\n{done.stderr}'
    )
    # numba's cache is keyed by the source files' paths: compile the installed copy's kernels once, as
    # the README tells a colcon user to (ros2 run mm_estimator mm_estimator_warmup; otherwise the node's
    # first start compiles them).  Minutes on a slow machine: the limit is a hang's, not a speed's.
    prefix = ws / 'install' / 'mm_estimator'
    site = next(prefix.glob('lib/python3*/site-packages'))
    warm = subprocess.run(
        [str(prefix / 'lib' / 'mm_estimator' / 'mm_estimator_warmup')],
        env=dict(os.environ, PYTHONPATH=str(site), AMENT_PREFIX_PATH=str(prefix)),
        capture_output=True,
        text=True,
        timeout=3600,
    )
    assert warm.returncode == 0, warm.stdout + warm.stderr
    assert warm.stdout.startswith("compiling the estimator's kernels once, about "), warm.stdout
    return ws / 'install'


def _prefix_env(env: dict[str, str], install: Path) -> tuple[dict[str, str], Path]:
    """The environment of a sourced install (AMENT_PREFIX_PATH, PYTHONPATH) and the package prefix."""
    prefix = install / 'mm_estimator'
    site = next(prefix.glob('lib/python3*/site-packages'))
    node_env = dict(env, AMENT_PREFIX_PATH=str(prefix), PYTHONPATH=str(site))
    return node_env, prefix


def test_colcon_install_layout(colcon_install, env):
    """ament_index finds the package; the executable, the launch file and the configs are installed."""
    node_env, prefix = _prefix_env(env, colcon_install)
    found = subprocess.run(
        [
            PY,
            '-c',
            'from ament_index_python.packages import get_package_prefix as g; '
            "print(g('mm_estimator'))",
        ],
        env=node_env,
        capture_output=True,
        text=True,
    )
    assert found.returncode == 0, found.stderr
    assert Path(found.stdout.strip()) == prefix
    exe = prefix / 'lib' / 'mm_estimator' / 'mm_estimator_node'
    assert exe.is_file() and os.access(exe, os.X_OK)
    launch = prefix / 'share' / 'mm_estimator' / 'launch' / 'mm_estimator.launch.py'
    assert launch.is_file()
    import re

    default = re.search(r"DEFAULT_CONFIG = '([^']+)'", launch.read_text()).group(1)
    assert (prefix / 'share' / 'mm_estimator' / 'config' / default).is_file()
    # the built copy is what the installed executable imports, not the repository
    where = subprocess.run(
        [PY, '-c', 'import mm_estimator; print(mm_estimator.__file__)'],
        env=node_env,
        capture_output=True,
        text=True,
        cwd=colcon_install,
    )
    assert str(colcon_install) in where.stdout, where.stdout + where.stderr


def test_ros2_run_node_in_graph_and_maneuver_equals_replay(colcon_install, ros, env, tmp_path):
    """The installed executable (resolved as ros2 run does) on config/maneuver.yaml: in the graph with the
    contract publishers and the /fix subscription, and the maneuver bag at 20x equals replay."""
    from ament_index_python.packages import get_package_prefix

    node_env, prefix = _prefix_env(env, colcon_install)
    saved = os.environ.get('AMENT_PREFIX_PATH')
    os.environ['AMENT_PREFIX_PATH'] = str(prefix)
    try:
        exe = (
            Path(get_package_prefix('mm_estimator')) / 'lib' / 'mm_estimator' / 'mm_estimator_node'
        )
    finally:
        if saved is None:
            os.environ.pop('AMENT_PREFIX_PATH')
        else:
            os.environ['AMENT_PREFIX_PATH'] = saved
    assert exe.is_file()
    seen: dict[str, object] = {}

    def in_graph(out: Outputs) -> None:
        assert wait_for(lambda: 'mm_estimator' in ros.node_names(), 10), ros.node_names()
        g = ros.node
        for key in ('model_probabilities', 'state', 'covariance', 'odometry'):
            infos = g.get_publishers_info_by_topic(f'/mm_estimator/{key}')
            assert [i.node_name for i in infos] == ['mm_estimator'], (key, infos)
        assert wait_for(
            lambda: (
                [i.node_name for i in g.get_subscriptions_info_by_topic('/fix')]
                == ['mm_estimator']
            ),
            10,
        )
        assert wait_for(lambda: out.status('mm_estimator: measurement fix') is not None, 10)
        seen['status'] = out.status('mm_estimator: measurement fix')

    run_and_compare(
        ros,
        env,
        tmp_path,
        'maneuver',
        20.0,
        0.0,
        exe=[str(exe)],
        node_env=node_env,
        before_play=in_graph,
    )
    assert seen['status'] is not None
    # the warm-up step after colcon build compiled every kernel this node uses: its start compiled nothing
    log = (tmp_path / 'node_maneuver.log').read_text()
    assert 'active: subscribed to' in log, log
    assert "compiling the estimator's kernels" not in log, log


def test_member_path_into_node_equals_replay(ros, env, tmp_path):
    """config/ugv_multipath.yaml in mode floored (four unicycle EKF members): the node sends the IMU
    and wheel messages to its per-message path of EKF-member banks (MergedPath.handle_raw, not used in
    mode imm) and answers every message as replay does, to 1e-9; NavSatFix keeps the general path."""
    flat = load_params_file(ROOT / 'config' / 'ugv_multipath.yaml')
    flat['mode'] = 'floored'
    flat.pop('mean_sojourn_times')
    params = tmp_path / 'ugv_floored.yaml'
    write_params_file(params, flat)
    assert Estimator(load_config(params)).merged_path() is not None
    run_and_compare(ros, env, tmp_path, 'ugv_multipath', 1.0, 6.0, params=params)
