"""TF offline: a bag's /tf_static as the sensors' mountings, and the /tf the node would publish, for replay.

* :func:`bag_extrinsics`: the estimator's streams that take their mounting from /tf_static
  (:mod:`mm_estimator.estimator.extrinsics`) get it from the bag's own /tf_static, read before the
  first measurement (the node gets the same transforms at start-up: /tf_static is transient local).
* :class:`TfRecorder`: what the node's :class:`~mm_estimator.ros.tf.TfOutput` publishes on /tf for the
  same estimates: one transform per stamp (the last estimate at it), in stamp order, stamped +
  ``output.transform_time_offset``; world frame == odom frame: T(odom, base) = the fused pose; else
  T(map, odom) = T(map, base) T(odom, base)⁻¹ with T(odom, base) from the bag's /tf, interpolated
  between the two around the stamp, each within ``output.transform_max_age`` (none: not written,
  counted in :attr:`TfRecorder.no_transform`).
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from mm_estimator.config.params import Config
from mm_estimator.estimator.extrinsics import Extrinsics
from mm_estimator.estimator.routing import Estimator
from mm_estimator.io.bagio import TYPESTORE, typestore_types
from mm_estimator.io.transforms import (
    TF_TYPE,
    PoseTransform,
    TfEncoder,
    Transform,
    TransformBuffer,
    bag_transforms,
    compose,
    inverse,
)

TF_TOPIC = '/tf'
TF_STATIC_TOPIC = '/tf_static'


def _stderr(text: str) -> None:
    print(text, file=sys.stderr)


def bag_extrinsics(
    bag: str | Path, est: Estimator, say: Callable[[str], None] = _stderr
) -> Extrinsics:
    """The mountings from the bag's /tf_static (module docstring); what is taken, and the warnings for
    the frames it lacks, to ``say``."""
    ext = Extrinsics(est, est.cfg.output.child_frame_id)
    for line in ext.describe():
        say(line)
    if ext.targets:
        for line in ext.update(bag_transforms(bag, TF_STATIC_TOPIC)):
            say(line)
        for line in ext.expire():
            say(f'warning: {line}')
    return ext


class TfRecorder:
    """The /tf messages (CDR bytes, with their log time: the estimate's stamp) of replay's estimates."""

    def __init__(self, cfg: Config, bag: str | Path):
        out = cfg.output
        self.parent, self.child = out.tf_frames
        self.odom, self.base = out.odom_frame, out.child_frame_id
        self.relay = self.child == self.odom  # map -> odom from odom -> base on the bag's /tf
        self.offset_ns = round(out.transform_time_offset * 1e9)
        self.max_age_ns = round(out.transform_max_age * 1e9)
        self.pose = PoseTransform(cfg.state, planar=cfg.two_d_mode)
        self.encoder = TfEncoder(typestore_types, TYPESTORE.serialize_cdr, self.parent, self.child)
        self.buffer = TransformBuffer(keep_ns=2**62)
        if self.relay:
            for parent, child, T in bag_transforms(bag, TF_TOPIC):
                if parent == self.odom and child == self.base:
                    self.buffer.add(T)
        self.held: tuple[int, np.ndarray] | None = None
        self.last_ns: int | None = None
        self.written = 0
        self.no_transform = 0

    def add(self, stamps: np.ndarray, means: np.ndarray) -> list[tuple[int, bytes]]:
        """Estimates in (stamp order, as given to the outputs): the /tf messages due (the last estimate
        of a stamp goes out when a later stamp comes; one stamped before the last given is ignored)."""
        if not self.relay and len(stamps) > 1 and self._in_order(stamps):
            return self._add_ordered(stamps, means)
        out: list[tuple[int, bytes]] = []
        for t, mean in zip(stamps.tolist(), means):
            held = self.held
            if held is not None:
                if t == held[0]:
                    self.held = (t, np.array(mean))
                    continue
                if t < held[0]:
                    continue
                out += self._emit()
            if self.last_ns is not None and t <= self.last_ns:
                continue
            self.held = (t, np.array(mean))
        return out

    def _in_order(self, stamps: np.ndarray) -> bool:
        """Stamps non-decreasing and after what was given (the held one may repeat): no estimate of
        these is ignored, so :meth:`_add_ordered` gives what the loop of :meth:`add` gives."""
        first = int(stamps[0])
        if self.held is not None:
            after = first >= self.held[0]
        else:
            after = self.last_ns is None or first > self.last_ns
        return after and bool(np.all(stamps[1:] >= stamps[:-1]))

    def _add_ordered(self, stamps: np.ndarray, means: np.ndarray) -> list[tuple[int, bytes]]:
        """:meth:`add` of stamps in order, odom -> base: the last estimate of each stamp but the final
        one (held), posed and encoded at once."""
        keep = np.flatnonzero(
            stamps[1:] != stamps[:-1]
        )  # the last of each stamp, but the final one
        out: list[tuple[int, bytes]] = []
        if self.held is not None and int(stamps[0]) != self.held[0]:
            out += self._emit()
        self.held = (int(stamps[-1]), np.array(means[-1]))  # (a copy: the rows may be reused)
        if not len(keep):
            return out
        ts = stamps[keep]
        t, q = self.pose.batch(np.asarray(means)[keep])
        self.last_ns = int(ts[-1])
        self.written += len(ts)
        raws = self.encoder.encode_batch(ts + self.offset_ns, t, q)
        return out + list(zip(ts.tolist(), raws))

    def finish(self) -> list[tuple[int, bytes]]:
        """The last held estimate's /tf."""
        return self._emit()

    def _emit(self) -> list[tuple[int, bytes]]:
        held, self.held = self.held, None
        if held is None:
            return []
        t, mean = held
        self.last_ns = t
        T = self.pose(t, np.asarray(mean))
        if self.relay:
            T_ob = self.buffer.at(t, self.max_age_ns)
            if T_ob is None:
                self.no_transform += 1
                return []
            T = compose(T, inverse(T_ob), t)
        self.written += 1
        return [(t, self.encoder.encode(Transform(t + self.offset_ns, T.t, T.q)))]


def tf_topics(cfg: Config) -> dict[str, str]:
    """{'/tf': TFMessage} when replay writes TF (``output.publish_tf``), else {}."""
    return {TF_TOPIC: TF_TYPE} if cfg.output.publish_tf else {}
