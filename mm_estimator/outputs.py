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

import math
from typing import Any, Callable, Sequence

import numpy as np

from .messages import rpy_to_quaternion

TOPICS = {'model_probabilities': 'std_msgs/msg/Float64MultiArray',
          'state': 'std_msgs/msg/Float64MultiArray',
          'covariance': 'std_msgs/msg/Float64MultiArray',
          'odometry': 'nav_msgs/msg/Odometry'}

POSE_STATES = ('x', 'y', 'z', 'roll', 'pitch', 'yaw')
TWIST_STATES = ('vx', 'vy', 'vz', 'wx', 'wy', 'wz')
UNKNOWN_VARIANCE = -1.0
"""Odometry covariance diagonal of a component the fused state does not have (the sensor_msgs
convention for 'not provided'); its row and column are otherwise zero."""


def topic_names(namespace: str) -> dict[str, str]:
    ns = namespace.rstrip('/')
    return {key: f'{ns}/{key}' for key in TOPICS}


class OutputBuilder:
    """Builds the four contract messages from (stamp, probabilities, fused mean, fused covariance)."""

    def __init__(self, types: Callable[[str], Any], model_names: Sequence[str], state: Sequence[str],
                 frame_id: str, child_frame_id: str):
        self.T = types
        self.state = tuple(state)
        n = len(self.state)
        self._layouts = {
            'model_probabilities': self._layout([('models', len(model_names), len(model_names))]),
            'state': self._layout([('state', n, n)]),
            'covariance': self._layout([('rows', n, n * n), ('cols', n, n)]),
        }
        self.frame_id, self.child_frame_id = frame_id, child_frame_id
        index = {s: i for i, s in enumerate(self.state)}
        self._pose_idx = [index.get(s, -1) for s in POSE_STATES]
        self._twist_idx = [index.get(s, -1) for s in TWIST_STATES]
        self._has_yaw = 'yaw' in index

    def _layout(self, dims: list[tuple[str, int, int]]) -> Any:
        T = self.T
        return T('std_msgs/msg/MultiArrayLayout')(
            dim=[T('std_msgs/msg/MultiArrayDimension')(label=l, size=s, stride=st) for l, s, st in dims],
            data_offset=0)

    def array(self, key: str, data: np.ndarray) -> Any:
        return self.T('std_msgs/msg/Float64MultiArray')(layout=self._layouts[key],
                                                          data=np.ascontiguousarray(data, dtype=np.float64).ravel())

    def stamp(self, t_ns: int) -> Any:
        return self.T('builtin_interfaces/msg/Time')(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)

    def odometry(self, t_ns: int, mean: np.ndarray, cov: np.ndarray) -> Any:
        """Pose and twist with 6x6 covariances from the fused state; twist in the child (body) frame.

        Orientation comes from roll/pitch/yaw states when present (identity otherwise, marked unknown).
        The world-frame velocity [vx, vy, vz] is rotated into the body frame by −yaw when the fused
        state has yaw; without yaw the published orientation is the identity, so body = world axes.
        """
        T = self.T
        pose_v, pose_c = _block(mean, cov, self._pose_idx)
        twist_v, twist_c = _block(mean, cov, self._twist_idx)
        if self._has_yaw:
            yaw = pose_v[5]
            c, s = math.cos(yaw), math.sin(yaw)
            Rt = np.eye(6)
            Rt[:2, :2] = [[c, s], [-s, c]]
            known = np.diag(twist_c) >= 0
            twist_v = Rt @ twist_v
            twist_c = np.where(np.outer(known, known), Rt @ np.where(np.outer(known, known), twist_c, 0) @ Rt.T,
                               twist_c)
        qx, qy, qz, qw = rpy_to_quaternion(*(0.0 if i < 0 else float(mean[i]) for i in self._pose_idx[3:]))
        Vec = T('geometry_msgs/msg/Vector3')
        header = T('std_msgs/msg/Header')(stamp=self.stamp(t_ns), frame_id=self.frame_id)
        pose = T('geometry_msgs/msg/PoseWithCovariance')(
            pose=T('geometry_msgs/msg/Pose')(
                position=T('geometry_msgs/msg/Point')(x=float(pose_v[0]), y=float(pose_v[1]), z=float(pose_v[2])),
                orientation=T('geometry_msgs/msg/Quaternion')(x=qx, y=qy, z=qz, w=qw)),
            covariance=pose_c.ravel())
        twist = T('geometry_msgs/msg/TwistWithCovariance')(
            twist=T('geometry_msgs/msg/Twist')(linear=Vec(x=float(twist_v[0]), y=float(twist_v[1]), z=float(twist_v[2])),
                                               angular=Vec(x=float(twist_v[3]), y=float(twist_v[4]), z=float(twist_v[5]))),
            covariance=twist_c.ravel())
        return T('nav_msgs/msg/Odometry')(header=header, child_frame_id=self.child_frame_id, pose=pose, twist=twist)

    def messages(self, t_ns: int, probabilities: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> dict[str, Any]:
        """The four contract messages, by topic key."""
        return {'model_probabilities': self.array('model_probabilities', probabilities),
                'state': self.array('state', mean),
                'covariance': self.array('covariance', cov),
                'odometry': self.odometry(t_ns, mean, cov)}


def _block(mean: np.ndarray, cov: np.ndarray, idx: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Values and 6x6 covariance of the components idx (−1: unknown -> 0 value, variance −1)."""
    sel = np.array([max(i, 0) for i in idx])
    known = np.array([i >= 0 for i in idx])
    v = np.where(known, mean[sel], 0.0)
    c = np.where(np.outer(known, known), cov[np.ix_(sel, sel)], 0.0)
    c[np.diag_indices(6)] = np.where(known, np.diag(c), UNKNOWN_VARIANCE)
    return v, c
