"""The node as a managed lifecycle node (node.lifecycle: true), and the node refusing bad parameters files."""

from __future__ import annotations

import numpy as np
import pytest
from test_node import PARAMS, PRIORS, TOPIC, pose
from test_node_helpers import NodeProcess, Outputs, RosHarness, dds_env, wait_for

from mm_estimator.config.params import write_params_file as write_rcl_params_file

pytestmark = pytest.mark.ros  # DDS participants and ROS 2 subprocesses


@pytest.fixture(scope='module')
def env() -> dict[str, str]:
    return dds_env(180)


@pytest.fixture(scope='module')
def ros(env):
    harness = RosHarness(env, 'mm_estimator_test_lifecycle')
    yield harness
    harness.close()


def _state(ros) -> str:
    from lifecycle_msgs.srv import GetState

    return ros.call(GetState, '/mm_estimator/get_state', GetState.Request()).current_state.label


def _change(ros, transition: int) -> bool:
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState

    return ros.call(
        ChangeState,
        '/mm_estimator/change_state',
        ChangeState.Request(transition=Transition(id=transition)),
    ).success


def _subscribers(ros) -> list[str]:
    return [i.node_name for i in ros.node.get_subscriptions_info_by_topic(TOPIC)]


def test_lifecycle_transitions(ros, env, tmp_path):
    """configure / activate / deactivate / cleanup through /mm_estimator/change_state (SingleThreadedExecutor)."""
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from lifecycle_msgs.msg import Transition

    params = tmp_path / 'lifecycle.yaml'
    write_rcl_params_file(
        params, dict(PARAMS, **{'node.lifecycle': True, 'node.executor': 'single'})
    )
    node = NodeProcess(['--params-file', str(params)], env, tmp_path / 'node.log')
    out = Outputs(ros)
    pub = ros.publisher(PoseWithCovarianceStamped, TOPIC)
    try:
        assert _state(ros) == 'unconfigured'
        assert _subscribers(ros) == []
        assert _change(ros, Transition.TRANSITION_CONFIGURE) and _state(ros) == 'inactive'
        assert (
            _subscribers(ros) == []
            and ros.node.get_publishers_info_by_topic('/mm_estimator/odometry') == []
        )

        assert _change(ros, Transition.TRANSITION_ACTIVATE) and _state(ros) == 'active'
        assert wait_for(lambda: _subscribers(ros) == ['mm_estimator'] and out.matched(), 20)
        assert wait_for(lambda: pub.get_subscription_count() > 0, 10)
        wait_for(lambda: False, 0.3)
        for k in range(3):
            pub.publish(pose(10.0 + 0.1 * k, 1.0 * k, 0.0))
        assert wait_for(lambda: out.count() == 3, 20), node.text()
        moved = out.probabilities[-1]

        assert _change(ros, Transition.TRANSITION_DEACTIVATE) and _state(ros) == 'inactive'
        assert wait_for(lambda: _subscribers(ros) == [], 10)
        assert wait_for(
            lambda: ros.node.get_publishers_info_by_topic('/mm_estimator/odometry') == [], 10
        )

        # re-activated, the estimator goes on from where it was
        assert _change(ros, Transition.TRANSITION_ACTIVATE)
        assert wait_for(lambda: _subscribers(ros) == ['mm_estimator'] and out.matched(), 20)
        assert wait_for(lambda: pub.get_subscription_count() > 0, 10)
        wait_for(lambda: False, 0.3)
        pub.publish(pose(10.3, 3.0, 0.0))
        assert wait_for(lambda: out.count() == 4, 20), node.text()
        assert not np.allclose(out.probabilities[-1], PRIORS)
        assert out.stamps()[-1] == 10_300_000_000

        # cleanup drops the estimator: configured again it starts from the priors
        assert _change(ros, Transition.TRANSITION_DEACTIVATE) and _change(
            ros, Transition.TRANSITION_CLEANUP
        )
        assert _state(ros) == 'unconfigured'
        assert _change(ros, Transition.TRANSITION_CONFIGURE) and _change(
            ros, Transition.TRANSITION_ACTIVATE
        )
        assert wait_for(lambda: _subscribers(ros) == ['mm_estimator'] and out.matched(), 20)
        assert wait_for(lambda: pub.get_subscription_count() > 0, 10)
        wait_for(lambda: False, 0.3)
        pub.publish(pose(1.0, 0.0, 0.0))  # earlier than before: fine for a fresh estimator
        assert wait_for(lambda: out.count() == 5, 20), node.text()
        np.testing.assert_allclose(out.probabilities[-1], PRIORS, atol=1e-12)
        assert not np.allclose(moved, PRIORS)
        assert node.alive()
    finally:
        ros.node.destroy_publisher(pub)
        out.close()
        rc = node.stop()
    assert rc == 0, node.text()


def test_lifecycle_configure_with_bad_parameters_fails_and_stays_up(ros, env, tmp_path):
    from lifecycle_msgs.msg import Transition

    params = tmp_path / 'bad_lifecycle.yaml'
    write_rcl_params_file(params, dict(PARAMS, **{'node.lifecycle': True, 'mode': 'bogus'}))
    node = NodeProcess(['--params-file', str(params)], env, tmp_path / 'node.log')
    try:
        assert _state(ros) == 'unconfigured'
        assert not _change(ros, Transition.TRANSITION_CONFIGURE)
        assert _state(ros) == 'unconfigured'
        assert wait_for(lambda: "parameter mode is 'bogus'" in node.text(), 10), node.text()
        assert node.alive()
    finally:
        rc = node.stop()
    assert rc == 0, node.text()


def test_bad_parameters_files_exit_nonzero_with_the_reason(env, tmp_path):
    """ConfigError (schema), an rcl parse error (mixed list) and a bad node option: exit 2, before subscribing."""
    schema = tmp_path / 'schema.yaml'
    write_rcl_params_file(schema, dict(PARAMS, mode='bogus'))
    mixed = tmp_path / 'mixed.yaml'
    mixed.write_text(
        'mm_estimator:\n  ros__parameters:\n    state: [x, "y"]\n    model:\n      cv:\n'
        '        initial_state: [0, 1.5]\n'
    )
    option = tmp_path / 'option.yaml'
    write_rcl_params_file(option, dict(PARAMS, **{'node.executor': 'fast'}))
    cases = {
        schema: "bad parameters: parameter mode is 'bogus'; allowed: static, floored, imm",
        mixed: 'Sequence should be of same type',
        option: "parameter node.executor is 'fast'; allowed: events, single, multi",
    }
    procs = {
        p: NodeProcess(['--params-file', str(p)], env, tmp_path / f'{p.stem}.log') for p in cases
    }
    for path, text in cases.items():
        proc = procs[path]
        assert proc.wait(60) == 2, proc.text()
        log = proc.text()
        assert text in log, log
        assert 'active:' not in log  # no subscription was made
    assert 'hint: every entry of a list parameter must have the same type' in procs[mixed].text()
