"""The output contract: the messages published for each processed measurement.

Under ``output.namespace`` (default ``/mm_estimator``):

* ``model_probabilities`` std_msgs/msg/Float64MultiArray, dim label ``models``
* ``state``               std_msgs/msg/Float64MultiArray, dim label ``state``
* ``covariance``          std_msgs/msg/Float64MultiArray, dims ``rows`` x ``cols``, row-major
* ``odometry``            nav_msgs/msg/Odometry

Messages are built from a ``types`` callable (type name -> class) so that the node (rclpy classes)
and replay (rosbags classes) publish the same thing.  Every field is passed explicitly.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numba import njit

from mm_estimator.io.transforms import PLANAR_EXCLUDED

TOPICS = {
    'model_probabilities': 'std_msgs/msg/Float64MultiArray',
    'state': 'std_msgs/msg/Float64MultiArray',
    'covariance': 'std_msgs/msg/Float64MultiArray',
    'odometry': 'nav_msgs/msg/Odometry',
}

POSE_STATES = ('x', 'y', 'z', 'roll', 'pitch', 'yaw')
TWIST_STATES = ('vx', 'vy', 'vz', 'wx', 'wy', 'wz')
BODY_TWIST_STATES = ('vx', 'vy', 'vz', 'vroll', 'vpitch', 'vyaw')
"""robot_localization's twist (kind ``omnidirectional``, a state with ``vroll``): already in the body
frame, published as it is."""
UNKNOWN_VARIANCE = -1.0


@njit(cache=True)
def odometry_kernel(
    mean: np.ndarray,
    cov: np.ndarray,
    consts: np.ndarray,
    gather: np.ndarray,
    rpy: np.ndarray,
    yaw: int,
    unknown: np.ndarray,
    out: np.ndarray,
) -> None:
    """The 85 doubles of :meth:`OutputBuilder.odometry_values` into out, compiled (a message's outputs in
    about a microsecond, where the numpy version took 13 µs).

    out = [x̂, vec P, 0, −1, 1][gather]; with roll/pitch/yaw states (``rpy`` their indices, −1 absent: 0)
    the quaternion of R = Rz(yaw) Ry(pitch) Rx(roll) at out[3:7]; with a world-frame yaw (``yaw`` >= 0)
    the twist t and its covariance C turned into the body: t ← R_b t, C ← R_b C R_bᵀ with
    R_b = diag(R₂, 1, R₂, 1), R₂ = [[cos ψ, sin ψ], [−sin ψ, cos ψ]], then the ``unknown`` diagonal
    entries −1."""
    n = mean.shape[0]
    nn = n * n
    for k in range(out.shape[0]):
        g = gather[k]
        if g < n:
            out[k] = mean[g]
        elif g < n + nn:
            out[k] = cov[(g - n) // n, (g - n) % n]
        else:
            out[k] = consts[g - n - nn]
    if rpy[0] >= 0 or rpy[1] >= 0 or rpy[2] >= 0:
        h = np.zeros(3)
        for a in range(3):
            if rpy[a] >= 0:
                h[a] = mean[rpy[a]] / 2
        cr, sr = math.cos(h[0]), math.sin(h[0])
        cp, sp = math.cos(h[1]), math.sin(h[1])
        cy, sy = math.cos(h[2]), math.sin(h[2])
        out[3] = sr * cp * cy - cr * sp * sy
        out[4] = cr * sp * cy + sr * cp * sy
        out[5] = cr * cp * sy - sr * sp * cy
        out[6] = cr * cp * cy + sr * sp * sy
    if yaw >= 0:
        c, s = math.cos(mean[yaw]), math.sin(mean[yaw])
        for i in (43, 46):  # linear, angular: (x, y) turned by −yaw
            a, b = out[i], out[i + 1]
            out[i], out[i + 1] = c * a + s * b, -s * a + c * b
        for i in (0, 3):  # rows of C, then its columns
            for j in range(6):
                a, b = out[49 + 6 * i + j], out[49 + 6 * (i + 1) + j]
                out[49 + 6 * i + j], out[49 + 6 * (i + 1) + j] = c * a + s * b, -s * a + c * b
        for i in (0, 3):
            for j in range(6):
                a, b = out[49 + 6 * j + i], out[49 + 6 * j + i + 1]
                out[49 + 6 * j + i], out[49 + 6 * j + i + 1] = c * a + s * b, -s * a + c * b
        for k in unknown:
            out[k] = UNKNOWN_VARIANCE


"""Odometry covariance diagonal of a component the fused state does not have (the sensor_msgs
convention for 'not provided'); its row and column are otherwise zero."""


PARAMETERS_TOPIC = ('parameters', 'std_msgs/msg/Float64MultiArray')
"""Published only when some model estimates parameters online (kind augmented_linear): the estimates
followed by their standard deviations; dims ``estimate_std`` (2) x ``<model>.<parameter>,...`` (p)."""


def topic_names(namespace: str, odometry_topic: str = '') -> dict[str, str]:
    """Topic key -> name: ``<namespace>/<key>``; ``odometry_topic`` (when not '') for the odometry."""
    ns = namespace.rstrip('/')
    names = {key: f'{ns}/{key}' for key in (*TOPICS, PARAMETERS_TOPIC[0])}
    if odometry_topic:
        names['odometry'] = odometry_topic
    return names


def parameter_labels(models: Sequence[Any]) -> list[str]:
    """``<model>.<parameter>`` of every parameter estimated online, in model order."""
    return [f'{m.name}.{n}' for m in models for n in getattr(m, 'estimate', ())]


def parameter_vector(
    estimates: dict[str, dict[str, tuple[float, float]]], labels: Sequence[str]
) -> np.ndarray:
    """[θ̂..., std...] in label order from a bank's parameter_estimates()."""
    pairs = [estimates[label.split('.', 1)[0]][label.split('.', 1)[1]] for label in labels]
    return np.array([v for v, _ in pairs] + [s for _, s in pairs])


class OutputBuilder:
    """Builds the four contract messages from (stamp, probabilities, fused mean, fused covariance)."""

    def __init__(
        self,
        types: Callable[[str], Any],
        model_names: Sequence[str],
        state: Sequence[str],
        frame_id: str,
        child_frame_id: str,
        parameters: Sequence[str] = (),
        planar: bool = False,
    ):
        """``planar`` (robot_localization's two_d_mode): the pose's z, roll and pitch are published as 0
        whatever the state holds (:data:`~mm_estimator.io.transforms.PLANAR_EXCLUDED`; their variances
        stay the state's)."""
        self.T = types
        self.state = tuple(state)
        n = len(self.state)
        self.model_names = tuple(model_names)
        self.parameters = tuple(parameters)
        p = len(self.parameters)
        self.dims = {
            'model_probabilities': [('models', len(model_names), len(model_names))],
            'state': [('state', n, n)],
            'covariance': [('rows', n, n * n), ('cols', n, n)],
        }
        if p:
            self.dims['parameters'] = [
                ('estimate_std', 2, 2 * p),
                (','.join(self.parameters), p, p),
            ]
        self._layouts = {key: self._layout(dims) for key, dims in self.dims.items()}
        self.frame_id, self.child_frame_id = frame_id, child_frame_id
        index = {s: i for i, s in enumerate(self.state)}
        pose_idx = [index.get(s, -1) for s in POSE_STATES]
        body = 'vroll' in index
        twist_idx = [index.get(s, -1) for s in (BODY_TWIST_STATES if body else TWIST_STATES)]
        value_idx = [
            -1 if planar and s in PLANAR_EXCLUDED else i for s, i in zip(POSE_STATES, pose_idx)
        ]
        self._rpy = value_idx[3:]
        self._has_rpy = any(i >= 0 for i in self._rpy)
        self._yaw = (
            None if body else index.get('yaw')
        )  # world-frame velocities: rotated to the body
        # The 85 values are gathered in one indexing from [mean, cov (row-major), 0, -1, 1]; with yaw the
        # twist block is gathered with 0 on the unknown diagonal, rotated, and then marked unknown.
        ZERO, UNKNOWN, ONE = n + n * n, n + n * n + 1, n + n * n + 2
        self._consts = np.array([0.0, UNKNOWN_VARIANCE, 1.0])

        def vec(ids: list[int]) -> list[int]:
            return [i if i >= 0 else ZERO for i in ids]

        def block(ids: list[int], unknown: int) -> list[int]:
            return [
                n + a * n + b if a >= 0 and b >= 0 else (unknown if r == c else ZERO)
                for r, a in enumerate(ids)
                for c, b in enumerate(ids)
            ]

        quaternion = [ZERO, ZERO, ZERO, ONE]
        twist_unknown = ZERO if self._yaw is not None else UNKNOWN
        self._gather = np.array(
            vec(value_idx[:3])
            + quaternion
            + block(pose_idx, UNKNOWN)
            + vec(twist_idx)
            + block(twist_idx, twist_unknown)
        )
        self._twist_unknown_diag = [49 + 7 * r for r, i in enumerate(twist_idx) if i < 0]
        # odometry_kernel's index arrays
        self._rpy_index = np.array(self._rpy, np.int64)
        self._unknown_diag = np.array(self._twist_unknown_diag, np.int64)

    def _layout(self, dims: list[tuple[str, int, int]]) -> Any:
        T = self.T
        return T('std_msgs/msg/MultiArrayLayout')(
            dim=[
                T('std_msgs/msg/MultiArrayDimension')(label=name, size=s, stride=st)
                for name, s, st in dims
            ],
            data_offset=0,
        )

    def array(self, key: str, data: np.ndarray) -> Any:
        return self.T('std_msgs/msg/Float64MultiArray')(
            layout=self._layouts[key], data=np.ascontiguousarray(data, dtype=np.float64).ravel()
        )

    def stamp(self, t_ns: int) -> Any:
        return self.T('builtin_interfaces/msg/Time')(
            sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000
        )

    def odometry_values(self, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
        """The 85 doubles of an Odometry after its header, in message order: position (3), orientation
        quaternion (4), pose covariance (36), linear and angular twist (6), twist covariance (36).

        Components the fused state lacks are 0 with variance −1 (rows and columns otherwise 0).
        Orientation comes from roll/pitch/yaw states (identity otherwise).  The twist is in the child
        (body) frame: the world-frame velocity is rotated by −yaw when the state has yaw; without yaw the
        orientation is the identity, so body axes are world axes.  An ``omnidirectional`` state (RL's,
        with ``vroll``) is in the body frame already: vx, vy, vz, vroll, vpitch, vyaw as they are.
        """
        out = np.empty(85)
        odometry_kernel(
            np.ascontiguousarray(mean, np.float64),
            np.ascontiguousarray(cov, np.float64),
            self._consts,
            self._gather,
            self._rpy_index,
            -1 if self._yaw is None else self._yaw,
            self._unknown_diag,
            out,
        )
        return out

    def odometry(self, t_ns: int, mean: np.ndarray, cov: np.ndarray) -> Any:
        """nav_msgs/msg/Odometry from :meth:`odometry_values`."""
        T = self.T
        o = self.odometry_values(mean, cov)
        Vec = T('geometry_msgs/msg/Vector3')
        header = T('std_msgs/msg/Header')(stamp=self.stamp(t_ns), frame_id=self.frame_id)
        pose = T('geometry_msgs/msg/PoseWithCovariance')(
            pose=T('geometry_msgs/msg/Pose')(
                position=T('geometry_msgs/msg/Point')(x=float(o[0]), y=float(o[1]), z=float(o[2])),
                orientation=T('geometry_msgs/msg/Quaternion')(
                    x=float(o[3]), y=float(o[4]), z=float(o[5]), w=float(o[6])
                ),
            ),
            covariance=o[7:43].copy(),
        )
        twist = T('geometry_msgs/msg/TwistWithCovariance')(
            twist=T('geometry_msgs/msg/Twist')(
                linear=Vec(x=float(o[43]), y=float(o[44]), z=float(o[45])),
                angular=Vec(x=float(o[46]), y=float(o[47]), z=float(o[48])),
            ),
            covariance=o[49:85].copy(),
        )
        return T('nav_msgs/msg/Odometry')(
            header=header, child_frame_id=self.child_frame_id, pose=pose, twist=twist
        )

    def messages(
        self, t_ns: int, probabilities: np.ndarray, mean: np.ndarray, cov: np.ndarray
    ) -> dict[str, Any]:
        """The four contract messages, by topic key."""
        return {
            'model_probabilities': self.array('model_probabilities', probabilities),
            'state': self.array('state', mean),
            'covariance': self.array('covariance', cov),
            'odometry': self.odometry(t_ns, mean, cov),
        }


class CdrOutputs:
    """The contract messages serialised to CDR without building message objects (the replay hot path).

    Each message's bytes are a fixed prefix followed by float64 data: the prefix is taken from the
    serialisation of a template message by ``serialize`` (rosbags' serialize_cdr), and the split is
    checked against a second template, so the result is byte-identical to serialising the message.
    """

    def __init__(
        self, builder: OutputBuilder, serialize: Callable[[Any, str], bytes | memoryview]
    ):
        self.builder = builder
        n, J = len(builder.state), len(builder.model_names)
        self._prefix: dict[str, bytes] = {}
        sizes = [('model_probabilities', J), ('state', n), ('covariance', n * n)]
        if builder.parameters:
            sizes.append(('parameters', 2 * len(builder.parameters)))
        for key, size in sizes:
            self._prefix[key] = self._split(
                serialize,
                key,
                size,
                functools.partial(builder.array, key),
                'std_msgs/msg/Float64MultiArray',
            )
        t0 = 1_000_000_007
        tmpl = bytes(serialize(builder.odometry(t0, np.zeros(n), np.eye(n)), TOPICS['odometry']))
        head = len(tmpl) - 85 * 8
        check = bytes(
            serialize(
                builder.odometry(t0, np.arange(1.0, n + 1), np.eye(n) * 2.0), TOPICS['odometry']
            )
        )
        if tmpl[:head] != check[:head] or tmpl[4:12] != np.array([1, 7], '<i4').tobytes():
            raise RuntimeError('unexpected CDR layout of nav_msgs/msg/Odometry')
        self._odom_head = bytearray(tmpl[:head])

    @staticmethod
    def _split(
        serialize: Callable[[Any, str], bytes | memoryview],
        key: str,
        size: int,
        build: Callable[[np.ndarray], Any],
        type_: str,
    ) -> bytes:
        a = bytes(serialize(build(np.zeros(size)), type_))
        b = bytes(serialize(build(np.arange(1.0, size + 1)), type_))
        head = len(a) - 8 * size
        if a[:head] != b[:head] or b[head:] != np.arange(1.0, size + 1).astype('<f8').tobytes():
            raise RuntimeError(f'unexpected CDR layout of {type_}')
        return a[:head]

    def array(self, key: str, data: np.ndarray) -> bytes:
        """CDR bytes of the Float64MultiArray ``key`` holding ``data``."""
        return self._prefix[key] + data.astype('<f8', copy=False).tobytes()

    def serialize(
        self, t_ns: int, probabilities: np.ndarray, mean: np.ndarray, cov: np.ndarray
    ) -> dict[str, bytes]:
        """CDR bytes of the four contract messages, by topic key."""
        p = self._prefix
        return {
            'model_probabilities': p['model_probabilities']
            + probabilities.astype('<f8', copy=False).tobytes(),
            'state': p['state'] + mean.astype('<f8', copy=False).tobytes(),
            'covariance': p['covariance'] + cov.astype('<f8', copy=False).tobytes(),
            'odometry': self.odometry(t_ns, mean, cov),
        }

    def odometry(self, t_ns: int, mean: np.ndarray, cov: np.ndarray) -> bytes:
        """CDR bytes of the Odometry alone (the node encodes only the outputs someone subscribes to)."""
        head = self._odom_head
        head[4:8] = (t_ns // 1_000_000_000).to_bytes(4, 'little', signed=True)
        head[8:12] = (t_ns % 1_000_000_000).to_bytes(4, 'little')
        return (
            bytes(head)
            + self.builder.odometry_values(mean, cov).astype('<f8', copy=False).tobytes()
        )

    @property
    def gathered(self) -> bool:
        """Whether an Odometry's 85 doubles are a plain gather of [x̂, P, 0, −1, 1] (no roll, pitch or
        yaw state to turn into a quaternion and a body-frame twist)."""
        b = self.builder
        return not b._has_rpy and b._yaw is None

    def templates(self) -> tuple[dict[str, tuple[bytes, int]], np.ndarray, np.ndarray]:
        """What a compiled encoder needs (:mod:`mm_estimator.io.raw_step`): per contract topic key its
        CDR prefix and the number of doubles after it (the Odometry's prefix is its header, stamp at
        bytes 4 .. 12), and for a :attr:`gathered` Odometry the gather indices into [x̂, P, 0, −1, 1]
        and those three constants."""
        b = self.builder
        n, J = len(b.state), len(b.model_names)
        sizes = {'model_probabilities': J, 'state': n, 'covariance': n * n}
        out = {key: (self._prefix[key], size) for key, size in sizes.items()}
        out['odometry'] = (bytes(self._odom_head), 85)
        return out, b._gather, b._consts

    def odometry_values_batch(self, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
        """:meth:`odometry_values` of K estimates at once (K, 85)."""
        b = self.builder
        K = means.shape[0]
        if b._has_rpy or b._yaw is not None:  # orientation states: one at a time
            return np.array([b.odometry_values(m, c) for m, c in zip(means, covs)]).reshape(K, 85)
        full = np.concatenate(
            (means, covs.reshape(K, -1), np.broadcast_to(b._consts, (K, 3))), axis=1
        )
        return full[:, b._gather]

    def serialize_batch(
        self,
        stamps_ns: np.ndarray,
        probabilities: np.ndarray,
        means: np.ndarray,
        covs: np.ndarray,
    ) -> dict[str, list[bytes]]:
        """CDR bytes of the four contract messages of K estimates (stamps (K,), probabilities (K, J),
        means (K, n), covariances (K, n, n)), by topic key: all encoded in a few array operations."""
        K = len(stamps_ns)
        out: dict[str, list[bytes]] = {}
        for key, data in (
            ('model_probabilities', probabilities),
            ('state', means),
            ('covariance', covs.reshape(K, -1)),
        ):
            out[key] = self._rows(self._prefix[key], data.reshape(K, -1))
        head = np.frombuffer(bytes(self._odom_head), np.uint8)
        block = np.empty((K, len(head) + 85 * 8), np.uint8)
        block[:, : len(head)] = head
        stamps = np.asarray(stamps_ns, np.int64)
        block[:, 4:8] = (stamps // 1_000_000_000).astype('<i4').view(np.uint8).reshape(K, 4)
        block[:, 8:12] = (stamps % 1_000_000_000).astype('<u4').view(np.uint8).reshape(K, 4)
        vals = np.ascontiguousarray(self.odometry_values_batch(means, covs), dtype='<f8')
        block[:, len(head) :] = vals.view(np.uint8).reshape(K, 85 * 8)
        out['odometry'] = self._split_rows(block)
        return out

    @staticmethod
    def _rows(prefix: bytes, data: np.ndarray) -> list[bytes]:
        K = data.shape[0]
        block = np.empty((K, len(prefix) + 8 * data.shape[1]), np.uint8)
        block[:, : len(prefix)] = np.frombuffer(prefix, np.uint8)
        block[:, len(prefix) :] = (
            np.ascontiguousarray(data, dtype='<f8').view(np.uint8).reshape(K, -1)
        )
        return CdrOutputs._split_rows(block)

    @staticmethod
    def _split_rows(block: np.ndarray) -> list[bytes]:
        L = block.shape[1]
        big = block.tobytes()
        return [big[i : i + L] for i in range(0, len(big), L)]
