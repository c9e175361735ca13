"""An orientation source's recent orientations, and the orientation at a measurement's stamp."""

from __future__ import annotations

import bisect
import math

import numpy as np

from mm_estimator.config.params import MeasurementConfig
from mm_estimator.io.messages import BadMessage


class OrientationBuffer:
    """An orientation source's recent orientations (R_world_body) by stamp.

    :meth:`at` gives the orientation at a measurement's stamp: the one of that stamp, the slerp
    (scipy.spatial.transform.Slerp) between the two that bracket it, or the nearest when it is outside
    them; the nearest farther than ``max_age`` seconds (0: no limit) is ``stale_orientation``."""

    KEEP = 256
    """Orientations kept (2.5 s of a 100 Hz IMU: late measurements find theirs)."""

    def __init__(self, max_age: float = 0.0):
        from scipy.spatial import (  # noqa: PLC0415  0.3-1 s of start-up: only orientation sources need it
            transform,
        )

        self._transform = transform
        self.max_age_ns = max_age * 1e9 if max_age > 0 else math.inf
        self.clear()

    def clear(self) -> None:
        self.stamps: list[int] = []
        self.rotations: list[np.ndarray] = []

    def add(self, t: int, R: np.ndarray) -> None:
        if not self.stamps or t >= self.stamps[-1]:
            i = len(self.stamps)
        else:  # a late orientation message: in its place
            i = bisect.bisect_right(self.stamps, t)
        self.stamps.insert(i, t)
        self.rotations.insert(i, R)
        if len(self.stamps) > self.KEEP:
            del self.stamps[0], self.rotations[0]

    def at(self, t: int, cfg: MeasurementConfig) -> np.ndarray | None:
        """R_world_body at stamp t; None before any orientation; BadMessage 'stale_orientation'."""
        ts = self.stamps
        if not ts:
            return None
        i = bisect.bisect_right(ts, t)
        if i > 0 and ts[i - 1] == t:
            return self.rotations[i - 1]
        if 0 < i < len(ts):
            age = min(t - ts[i - 1], ts[i] - t)
        else:
            age = abs(t - ts[-1 if i else 0])
        if age > self.max_age_ns:
            raise BadMessage(
                'stale_orientation',
                f'{cfg.topic}: the nearest orientation of {cfg.rotate_by} is {age * 1e-9:.3f} s '
                f'from the stamp (max_age {self.max_age_ns * 1e-9:g} s)',
            )
        if i == len(ts):
            return self.rotations[-1]
        if i == 0:
            return self.rotations[0]
        t0, t1 = ts[i - 1], ts[i]
        pair = self._transform.Rotation.from_matrix([self.rotations[i - 1], self.rotations[i]])
        slerp = self._transform.Slerp([0.0, 1.0], pair)
        out: np.ndarray = slerp([(t - t0) / (t1 - t0)]).as_matrix()[0]
        return out
