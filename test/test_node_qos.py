"""A publisher whose QoS cannot match the node's subscription: an ERROR in /diagnostics, over DDS.

The node subscribes to /fix reliably (``node.qos.reliability: reliable``); a best-effort publisher there
is never matched (DDS delivers it nothing), which rclpy reports as the subscription's incompatible-QoS
event.  The node's status of that measurement is ERROR, naming the topic and both QoS, while the
publisher exists, and is no longer once it is gone.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from test_node_helpers import ROOT, NodeProcess, Outputs, RosHarness, dds_env, level, wait_for

pytestmark = pytest.mark.ros

UP_S = (
    300.0  # a node with warm caches is up in seconds; the limit is a hang's (4x slower machines)
)
STATUS = 'mm_estimator: measurement fix'


@pytest.fixture(scope='module')
def env() -> dict[str, str]:
    return dds_env(180)


@pytest.fixture(scope='module')
def ros(env: dict[str, str]):
    harness = RosHarness(env, 'mm_estimator_test_qos')
    yield harness
    harness.close()


def test_best_effort_publisher_against_reliable_subscription_is_an_error(
    ros: RosHarness, env: dict[str, str], tmp_path: Path
) -> None:
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    out = Outputs(ros)
    node = NodeProcess(
        ['--params-file', str(ROOT / 'config' / 'maneuver.yaml'), '-p',
         'node.qos.reliability:=reliable', '-p', 'node.diagnostics_period:=0.2'],
        env,
        tmp_path / 'node.log',
    )  # fmt: skip
    pub = None
    try:
        assert wait_for(lambda: out.matched() or not node.alive(), UP_S), node.text()
        assert node.alive(), node.text()

        def message() -> str:
            s = out.status(STATUS)
            return '' if s is None else s.message

        # before: no complaint about QoS
        assert wait_for(lambda: out.status(STATUS) is not None, 60), node.text()
        assert 'incompatible' not in message()
        pub = ros.node.create_publisher(
            PoseWithCovarianceStamped,
            '/fix',
            QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT),
        )
        out.diagnostics.clear()
        # (its node's name may reach the node's graph after the event: the status names it then)
        name = ros.node.get_name()
        assert wait_for(lambda: 'incompatible' in message() and name in message(), 120), (
            message(),
            node.text(),
        )
        status = out.status(STATUS)
        assert level(status) == 2  # DiagnosticStatus.ERROR
        text = status.message
        assert 'topic /fix' in text
        assert 'best_effort, volatile' in text  # the publisher's
        assert "subscription's reliable, volatile" in text  # the node's
        assert f'publisher /{name} offers' in text  # which publisher
        # logged once as well
        assert node.text().count('offers QoS best_effort') == 1, node.text()
        # the publisher gone: no longer reported
        ros.node.destroy_publisher(pub)
        pub = None
        out.diagnostics.clear()
        assert wait_for(
            lambda: out.status(STATUS) is not None and 'incompatible' not in message(), 120
        ), message()
        assert node.alive()
    finally:
        if pub is not None:
            ros.node.destroy_publisher(pub)
        out.close()
        node.stop()
