"""The node's compiled per-message path of EKF-member banks (mm_estimator.io.member_step, through
MergedPath.handle_raw) equals the general path (Estimator.handle_raw) on damaged CDR buffers.

Every message of bags/jackal/test2.bag (sensor_msgs/Imu: three streams, nav_msgs/Odometry: one), a few
of each damaged in their bytes: a NaN, a quaternion that is not a unit one, a zero stamp, a
covariance not positive definite, a new (valid) covariance, a value beyond MAX_ABS_VALUE, a stamp
going back, a truncated buffer, an Imu without orientation (gravity removed with the filter's), a
wrong frame_id, an Inf in an Odometry; at J = 1 and J = 3 (floored), in mode imm (J = 2), and J = 1
in two_d_mode with the Imu mounted rotated; with and without a gate that stops a message's rows part
way (PARTIAL).  The same Processed to 1e-9 and the same counts, and the compiled call served most
messages.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_merged_replay import _same  # the same outputs, to 1e-9

from mm_estimator.cli.main import main
from mm_estimator.config.params import load_params_file, parse_config
from mm_estimator.estimator.routing import Estimator
from mm_estimator.estimator.streams import Processed
from mm_estimator.io.bagio import stream_batches
from mm_estimator.io.cdr import decode
from mm_estimator.io.member_step import FAST, PARTIAL, SLOW
from mm_estimator.io.message_types import message_type

ROOT = Path(__file__).resolve().parents[1]
JACKAL = ROOT / 'bags' / 'jackal' / 'test2.bag'
IMU, ODOM = '/imu/data', '/jackal_velocity_controller/odom'


@pytest.fixture(scope='module')
def flat(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp('rl') / 'jackal_rl_imm.yaml'
    src = ROOT / 'config' / 'robot_localization' / 'rl_test_ekf_bag2.yaml'
    assert main(['import-rl', str(src), '--imm', '--output', str(out)]) == 0
    return load_params_file(out)


def _config(flat: dict[str, Any], case: str, gated: bool) -> Any:
    """'j1': RL's model alone; 'j3': with a stationary one and an agile copy (floored), as
    bench/bench_member_path.py; 'imm': the converted file with --imm (rl and stationary, mode imm);
    'two_d': J = 1 in two_d_mode, the Imu mounted rotated (its message covariances rotated too).  ``gated``: a tight gate on the Imu's angular velocity (its second
    row)."""
    flat = dict(flat)
    if case == 'j3':
        for key, value in list(flat.items()):
            if key.startswith('model.rl.'):
                flat['model.agile.' + key[len('model.rl.') :]] = value
        flat['model.agile.process_noise'] = [2.0 * v for v in flat['model.rl.process_noise']]
        flat['models'] = ['rl', 'stationary', 'agile']
        for name in flat['models']:
            flat[f'model.{name}.prior'] = 1.0 / 3
    elif case in ('j1', 'two_d'):
        flat = {k: v for k, v in flat.items() if not k.startswith('model.stationary.')}
        flat['models'] = ['rl']
        flat['model.rl.prior'] = 1.0
    if case == 'two_d':
        flat['two_d_mode'] = True
        for m in ('imu0_orientation', 'imu0_angular_velocity', 'imu0_acceleration'):
            flat[f'measurement.{m}.mounting_rpy'] = [0.1, -0.2, 1.3]
    if case != 'imm':
        flat['mode'] = 'floored'
        flat.pop('mean_sojourn_times', None)
    flat['measurement.imu0_orientation.frame_id'] = 'base_link'  # the bag's: checked
    flat['measurement.odom0_twist.frame_id'] = 'base_link'  # the child_frame_id
    if gated:
        flat['measurement.imu0_angular_velocity.gate'] = 5.0
    return parse_config(flat)


def _offset(type_name: str, raw: bytes) -> int:
    """Where the doubles of a message start in its buffer (after its strings, 8-byte aligned in the
    body, which starts at byte 4)."""
    d = decode(type_name, (raw,))
    c = 2 if type_name == 'nav_msgs/msg/Odometry' else 0
    end = int(d.frame[0, c] + d.frame[0, c + 1] + 1) - 4
    return 4 + ((end + 7) & ~7)


def _put(raw: bytearray, type_name: str, field: str, value: float, i: int = 0) -> None:
    col = message_type(type_name).value_index()[field] + i
    struct.pack_into('<d', raw, _offset(type_name, bytes(raw)) + 8 * col, value)


def _damaged(msgs: list[tuple[str, bytes]], types: dict[str, str]) -> list[tuple[str, bytes]]:
    """A few damaged copies of each kind in place (module docstring)."""
    out = list(msgs)
    rng = np.random.default_rng(11)
    imu = [i for i, (t, _) in enumerate(msgs) if t == IMU]
    odom = [i for i, (t, _) in enumerate(msgs) if t == ODOM]
    kinds = ['nan', 'quat', 'zero', 'cov', 'newcov', 'big', 'back', 'short', 'noq', 'frame']
    for i, kind in zip(rng.choice(imu[50:], 3 * len(kinds), replace=False).tolist(), kinds * 3):
        t, raw0 = msgs[i]
        raw, ty = bytearray(raw0), types[t]
        if kind == 'nan':
            _put(raw, ty, 'angular_velocity', np.nan, 1)
        elif kind == 'quat':
            for k, v in enumerate((0.5, 0.5, 0.5, 0.9)):
                _put(raw, ty, 'orientation', v, k)
        elif kind == 'zero':
            raw[4:12] = bytes(8)
        elif kind == 'cov':
            _put(raw, ty, 'angular_velocity_covariance', -1.0, 4)  # not positive definite
        elif kind == 'newcov':
            _put(raw, ty, 'linear_acceleration_covariance', 0.5, 0)
        elif kind == 'big':
            _put(raw, ty, 'linear_acceleration', 2e9, 2)
        elif kind == 'back':
            sec, nsec = struct.unpack_from('<iI', raw, 4)
            struct.pack_into('<iI', raw, 4, sec - 1, nsec)
        elif kind == 'short':
            raw = raw[:100]
        elif kind == 'noq':
            _put(raw, ty, 'orientation_covariance', -1.0)
        else:
            raw[16] ^= 1  # base_link -> case of the first letter
        out[i] = (t, bytes(raw))
    for i in rng.choice(odom[50:], 6, replace=False).tolist():
        t, raw0 = msgs[i]
        raw = bytearray(raw0)
        _put(raw, types[t], 'twist.twist.linear', np.inf, 0)
        out[i] = (t, bytes(raw))
    return out


@pytest.mark.parametrize(
    ('case', 'gated'),
    [(c, g) for c in ('j1', 'j3', 'imm') for g in (False, True)] + [('two_d', False)],
)
def test_compiled_member_path_damaged(flat: dict[str, Any], case: str, gated: bool) -> None:
    cfg = _config(flat, case, gated)
    assert (cfg.mode == 'imm') == (case == 'imm')
    a, b = Estimator(cfg), Estimator(cfg)
    merged = a.merged_path()
    assert merged is not None and set(merged.compiled) == {IMU, ODOM}
    types = a.topic_types
    msgs = [
        (c.topics[k], raw)
        for c in stream_batches(JACKAL, types)
        for k, raw in zip(c.topic.tolist(), c.raws)
    ]
    msgs = _damaged(msgs, types)
    got_a: list[Processed] = []
    got_b: list[Processed] = []
    codes = {FAST: 0, PARTIAL: 0, SLOW: 0}
    for topic, raw in msgs:
        got_a += merged.handle_raw(topic, raw)
        got_b += b.handle_raw(topic, raw)
        codes[merged.compiled[topic].code] += 1
    assert len(got_a) > (7000 if gated else 10000)
    _same(got_a, got_b)
    counts_a = {n: (c.received, c.processed, dict(c.rejected)) for n, c in a.counts.items()}
    counts_b = {n: (c.received, c.processed, dict(c.rejected)) for n, c in b.counts.items()}
    assert counts_a == counts_b
    assert a.corrupt == b.corrupt == 3
    reasons = {r for _, _, rej in counts_a.values() for r in rej}
    want = {'not_finite', 'bad_orientation', 'zero_stamp', 'bad_covariance', 'corrupt'}
    want |= {'absurd_value', 'wrong_frame', 'out_of_order'}
    assert want <= reasons, reasons
    assert codes[FAST] > (0.5 if gated else 0.9) * len(msgs), codes
    if gated:
        assert counts_a['imu0_angular_velocity'][2].get('gated', 0) > 0
        assert codes[PARTIAL] > 0
