"""The message-type extension point: a type the product does not support, declared once, here.

``geometry_msgs/msg/Vector3Stamped`` (its type support is installed with rclpy's geometry_msgs) is
declared by :data:`VECTOR3` and registered by :func:`register` (the node's subprocess calls it too).
Registered, it goes through the compiled decoder, the parameter schema and its README tables, replay,
the node's callback on its compiled per-message path (a linear bank) and on the general path, and the
node over DDS; its estimates equal those of the same numbers sent as PointStamped.  Unregistered, it is
an error wherever it is named, never a default.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

from mm_estimator.config.params import ConfigError, parse_config
from mm_estimator.io.bagio import TYPESTORE, BagWriter
from mm_estimator.io.message_types import (
    MESSAGE_TYPES,
    MessageType,
    covariance,
    integer,
    register_message_type,
    vector,
)

VECTOR3 = MessageType(
    'geometry_msgs/msg/Vector3Stamped',
    (vector('vector'),),
    doc='a vector (declared by test/test_message_type_extension.py)',
)
"""The whole declaration of the new type: a header, then one Vector3, no covariance."""

TOPIC = '/v'
N = 150


def register() -> MessageType:
    return register_message_type(VECTOR3)


@pytest.fixture
def registered():
    register()
    try:
        yield VECTOR3
    finally:
        del MESSAGE_TYPES[VECTOR3.name]


def params(type_name: str = VECTOR3.name, field: str = 'vector') -> dict:
    """A constant-velocity / coordinated-turn bank (linear: the node's compiled path applies)."""
    return {
        'state': ['x', 'y', 'vx', 'vy'],
        'mode': 'floored',
        'min_probability': 0.01,
        'models': ['cv', 'ct'],
        'model.cv.kind': 'constant_velocity',
        'model.cv.axes': ['x', 'y'],
        'model.cv.q': 0.1,
        'model.cv.initialize_from_first_measurement': True,
        'model.ct.kind': 'coordinated_turn',
        'model.ct.turn_rate': 0.3,
        'model.ct.q': 0.1,
        'model.ct.initialize_from_first_measurement': True,
        'measurements': ['v'],
        'measurement.v.topic': TOPIC,
        'measurement.v.type': type_name,
        'measurement.v.fields': [f'{field}.x', f'{field}.y'],
        'measurement.v.states': ['x', 'y'],
        'measurement.v.noise': 'variances',
        'measurement.v.variances': [0.04, 0.04],
        'measurement.v.frame_id': 'odom',
        'node.qos.reliability': 'reliable',
        'node.qos.depth': 1000,
        'node.qos.output_depth': 1000,
        'node.diagnostics_period': 0.25,
    }


def messages(type_name: str) -> list[tuple[int, object]]:
    """A turning target seen at 10 Hz (seeded), as messages of ``type_name`` (Vector3Stamped or
    PointStamped: the same numbers)."""
    T = TYPESTORE.types
    rng = np.random.default_rng(19)
    out = []
    for k in range(1, N + 1):
        t = 0.1 * k
        t_ns = 1_700_000_000_000_000_000 + k * 100_000_000
        sec, ns = divmod(t_ns, 10**9)
        x, y = (
            5 * np.sin(0.3 * t) + 0.2 * rng.normal(),
            5 * (1 - np.cos(0.3 * t)) + 0.2 * rng.normal(),
        )
        header = T['std_msgs/msg/Header'](
            stamp=T['builtin_interfaces/msg/Time'](sec=sec, nanosec=ns), frame_id='odom'
        )
        if type_name == VECTOR3.name:
            msg = T[type_name](
                header=header, vector=T['geometry_msgs/msg/Vector3'](x=x, y=y, z=0.0)
            )
        else:
            msg = T[type_name](header=header, point=T['geometry_msgs/msg/Point'](x=x, y=y, z=0.0))
        out.append((t_ns, msg))
    return out


def write_bag(path: Path, type_name: str) -> Path:
    with BagWriter(path, {TOPIC: type_name}) as w:
        for t_ns, msg in messages(type_name):
            w.write(TOPIC, t_ns, msg)
    return path


# ----------------------------------------------------------------------------- unknown: an error


def test_an_unregistered_type_is_refused_everywhere() -> None:
    from mm_estimator.io.cdr import decode
    from mm_estimator.io.messages import values_getter

    assert VECTOR3.name not in MESSAGE_TYPES
    with pytest.raises(ConfigError, match=r'measurement\.v\.type is .*Vector3Stamped.*allowed'):
        parse_config(params())
    for use in (lambda: decode(VECTOR3.name, [bytes(48)]), lambda: values_getter(VECTOR3.name)):
        with pytest.raises(ValueError, match='Vector3Stamped.* is not supported'):
            use()


def test_inconsistent_declarations_are_refused(registered) -> None:
    with pytest.raises(ValueError, match='registered twice'):
        register()
    bad = [
        (MessageType('a/msg/B', (vector('v', 'c'),)), 'not a block'),
        (MessageType('a/msg/B', (vector('v'), integer('i', 1), vector('w'))), 'integers only'),
        (MessageType('a/msg/B', (vector('v', 'c', 4), covariance('c', 6))), 'row 4'),
        (MessageType('a/msg/B', (vector('v'),), orientation='v'), 'not a quaternion'),
        (MessageType('a/msg/B', (vector('v'),), reader='magic'), 'reader'),
    ]
    for mt, why in bad:
        with pytest.raises(ValueError, match=why):
            register_message_type(mt)
        assert mt.name not in MESSAGE_TYPES
    from mm_estimator.io.message_types import READERS
    from mm_estimator.io.messages import READER_CLASSES

    assert tuple(READER_CLASSES) == tuple(READERS)  # every declarable reader has its class


# ----------------------------------------------------------------------------- registered


def test_schema_tables_and_decoder_have_it(registered) -> None:
    from test_cdr import expected_values, random_message

    from mm_estimator.config.docs import message_type_table, parameter_tables
    from mm_estimator.config.schema import MEASUREMENT, ORIENTATION_SOURCE
    from mm_estimator.io.cdr import OK, decode
    from mm_estimator.io.messages import values_getter

    assert VECTOR3.name in MEASUREMENT['type'].choices
    assert VECTOR3.name not in ORIENTATION_SOURCE['type'].choices  # it declares no orientation
    tables = parameter_tables()
    (row,) = [line for line in tables.splitlines() if line.startswith('| `type` | string:')][:1]
    assert f'`{VECTOR3.name}`' in row
    assert f'| `{VECTOR3.name}` | `vector.{{x,y,z}}` (no covariance) |' in message_type_table()
    rng = np.random.default_rng(3)
    for little in (True, False):
        msgs = [random_message(VECTOR3.name, rng, 'odom' * (k % 3)) for k in range(20)]
        raws = [
            bytes(TYPESTORE.serialize_cdr(m, VECTOR3.name, little_endian=little)) for m in msgs
        ]
        d = decode(VECTOR3.name, raws)
        assert (d.status == OK).all()
        for k, m in enumerate(msgs):
            assert d.frame_id(k) == m.header.frame_id
            assert d.values[k].tobytes() == expected_values(VECTOR3.name, m).tobytes()
            assert d.values[k].tobytes() == values_getter(VECTOR3.name)(m).tobytes()
    cfg = parse_config(params())
    with pytest.raises(ConfigError, match=r'measurement\.v\.fields: .*vector\.w'):
        parse_config(dict(params(), **{'measurement.v.fields': ['vector.x', 'vector.w']}))
    with pytest.raises(
        ConfigError, match=r'measurement\.v\.noise is message, but .* no covariance'
    ):
        parse_config(dict(params(), **{'measurement.v.noise': 'message'}))
    assert cfg.measurements[0].type == VECTOR3.name


def test_replay_equals_the_same_numbers_as_point_stamped(registered, tmp_path) -> None:
    from mm_estimator.offline.replay import replay

    new = replay(write_bag(tmp_path / 'v3', VECTOR3.name), parse_config(params()))
    old = replay(
        write_bag(tmp_path / 'pt', 'geometry_msgs/msg/PointStamped'),
        parse_config(params('geometry_msgs/msg/PointStamped', 'point')),
    )
    assert new.processed == old.processed == N
    for key in ('stamps_ns', 'probabilities', 'means', 'covariances'):
        np.testing.assert_array_equal(getattr(new, key), getattr(old, key))
    assert new.rejected == old.rejected


@pytest.mark.ros
def test_node_callback_compiled_and_general_paths_equal_replay(registered, tmp_path) -> None:
    """In-process, the node's callback: the compiled per-message path takes the new type (a linear
    bank), gives the general path's bytes, and replay's numbers."""
    from test_raw_step import _runtime

    from mm_estimator.offline.replay import replay

    p = params()
    ref = replay(write_bag(tmp_path / 'v3', VECTOR3.name), parse_config(p))
    raws = [bytes(TYPESTORE.serialize_cdr(m, VECTOR3.name)) for _, m in messages(VECTOR3.name)]
    raws.insert(60, raws[59][:20])  # one corrupt message: to the general path, counted
    published = {}
    for compiled in (True, False):
        ctx, node, rt = _runtime(p, 150 + os.getpid() % 50)
        try:
            assert set(rt.raw_paths) == {TOPIC}
            if not compiled:
                rt.raw_paths = {}
            general = [0]
            handle_raw = rt.est.handle_raw

            def counted(topic: str, raw: bytes, handle_raw=handle_raw, general=general):
                general[0] += 1
                return handle_raw(topic, raw)

            rt.est.handle_raw = counted
            for raw in raws:
                rt.on_message(TOPIC, raw)
            assert rt.est.corrupt == 1 and rt.est.counts['v'].processed == N
            # compiled: all but the first (it initialises the states) and the corrupt one
            assert general[0] == (2 if compiled else N + 1), general
            published[compiled] = {k: list(r.data) for k, r in rt.publishers.items()}
        finally:
            node.destroy_node()
            ctx.try_shutdown()
    assert published[True] == published[False]  # byte for byte
    out = published[True]

    def arrays(key: str) -> np.ndarray:
        return np.array(
            [TYPESTORE.deserialize_cdr(b, 'std_msgs/msg/Float64MultiArray').data for b in out[key]]
        )

    np.testing.assert_allclose(arrays('model_probabilities'), ref.probabilities, rtol=0, atol=1e-9)
    np.testing.assert_allclose(arrays('state'), ref.means, rtol=0, atol=1e-9)
    np.testing.assert_allclose(
        arrays('covariance'), ref.covariances.reshape(N, -1), rtol=0, atol=1e-9
    )


@pytest.mark.ros
@pytest.mark.slow
def test_node_over_dds_equals_replay(registered, tmp_path) -> None:
    """The node in a subprocess that registers the type (:func:`register`), the bag played into it."""
    from test_node_bags import run_and_compare
    from test_node_helpers import PY, RosHarness, dds_env

    from mm_estimator.config.params import write_params_file

    env = dds_env(20)
    bag = write_bag(tmp_path / 'v3', VECTOR3.name)
    params_file = tmp_path / 'v3.yaml'
    write_params_file(params_file, params())
    here = str(Path(__file__).resolve().parent)
    code = (
        f'import sys; sys.path.insert(0, {here!r}); import test_message_type_extension as t; '
        't.register(); from mm_estimator.ros.node import main; sys.exit(main(sys.argv))'
    )
    ros = RosHarness(env, 'mm_estimator_test_vector3')
    try:
        run_and_compare(
            ros, env, tmp_path, 'v3', 10.0, 0.0, exe=[PY, '-c', code], bag=bag, params=params_file
        )
    finally:
        ros.close()


if __name__ == '__main__':
    sys.exit(pytest.main([__file__, '-q']))
