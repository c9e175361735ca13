"""What flows through the estimator: the bank it drives, its streams and their counters, the
measurements read from messages, and what a processed measurement gives."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from mm_estimator.config.params import MeasurementConfig
from mm_estimator.core.bank import StepResult
from mm_estimator.core.noise import AdaptiveNoise
from mm_estimator.io.message_types import CHILD, message_type
from mm_estimator.io.messages import MeasurementReader, NavSatReader


class Bank(Protocol):
    """What the Estimator drives: :class:`~mm_estimator.core.bank.FilterBank` and
    :class:`~mm_estimator.core.member_bank.AugmentedBank` both are one."""

    t_ns: int | None
    probabilities: np.ndarray
    floor: float

    def measurement_indices(self, states: Sequence[str]) -> Any:
        """The bank's own description of H for these measured states (what ``step`` takes as idx)."""

    def step(
        self,
        t_ns: int,
        idx: Any,
        z: np.ndarray,
        R: np.ndarray,
        angle: np.ndarray | None = None,
        gate: float = 0.0,
        scale: np.ndarray | None = None,
    ) -> StepResult: ...

    def reset(self) -> None: ...

    def predict_to(self, t_ns: int) -> None: ...

    def set_pose(self, t_ns: int, names: Sequence[str], z: np.ndarray, Z: np.ndarray) -> None: ...

    def markov_matrix(self, dt_ns: int) -> np.ndarray: ...

    def fused(self) -> tuple[np.ndarray, np.ndarray]: ...

    def parameter_estimates(self) -> dict[str, dict[str, tuple[float, float]]]: ...


@dataclass
class StreamCounts:
    received: int = 0
    processed: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    last_stamp_ns: int | None = None


@dataclass
class Stream:
    """One configured measurement: its reader, H (the bank's indices of its states) and counters."""

    cfg: MeasurementConfig
    reader: MeasurementReader | NavSatReader
    idx: Any  # the bank's measurement_indices of the stream's states
    angle: np.ndarray | None
    counts: StreamCounts
    scale: np.ndarray | None = None
    """(J,) the models' noise scales s_j of this measurement (model j takes s_j R); None: all 1."""
    adaptive: AdaptiveNoise | None = None
    """``noise: adaptive``: the covariance-matching window (:mod:`mm_estimator.core.noise`)."""


@dataclass(frozen=True)
class Measurement:
    """One measurement read from a message: z = H x + v, v ~ N(0, R), H = I[stream.idx], at t_ns."""

    stream: Stream
    t_ns: int
    z: np.ndarray
    R: np.ndarray
    G: np.ndarray | None = None
    """rotate_by: the rows of R_world_body the vector was rotated by (R = G R_body Gᵀ)."""
    gravity_axes: np.ndarray | None = None
    """An Imu acceleration without orientation (robot_localization's way): per row of z, the body axis
    whose gravity is removed with the filter's roll and pitch when it is applied (−1: none;
    :func:`~mm_estimator.io.robot_localization.filter_gravity_rows`)."""


@dataclass
class Processed:
    """One processed measurement: what the output contract publishes for it."""

    stamp_ns: int
    measurement: str
    status: str
    probabilities: np.ndarray
    mean: np.ndarray
    covariance: np.ndarray
    step: StepResult
    reapplied: bool = False
    """A measurement applied again after a late one rolled the bank back
    (:meth:`mm_estimator.estimator.history.History.apply`)."""


@dataclass
class StepBatch:
    """Consecutive processed measurements of one stream, stepped by one compiled call
    (:meth:`~mm_estimator.core.bank.FilterBank.run`): their stamps (K,) and the kernel's output blocks
    (K, :func:`~mm_estimator.core.kernel.out_size`), each what a :class:`Processed` of status
    'updated' holds."""

    measurement: str
    stamps_ns: np.ndarray
    blocks: np.ndarray
    J: int
    nf: int
    m: int

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @property
    def probabilities(self) -> np.ndarray:
        return self.blocks[:, : self.J]

    @property
    def means(self) -> np.ndarray:
        return self.blocks[:, self.J : self.J + self.nf]

    @property
    def covariances(self) -> np.ndarray:
        J, nf = self.J, self.nf
        return self.blocks[:, J + nf : J + nf + nf * nf].reshape(-1, nf, nf)

    @property
    def nis(self) -> np.ndarray:
        """(K, J) ỹᵀ (P^y)⁻¹ ỹ per step and model."""
        o = self.J + self.nf + self.nf * self.nf + self.J * (self.m + self.m * self.m)
        return self.blocks[:, o : o + self.J]

    @property
    def names(self) -> list[str]:
        """The measurement of each step."""
        return [self.measurement] * len(self)

    @property
    def dof(self) -> int:
        """Σ_k m_k: the NIS degrees of freedom of the steps."""
        return self.m * len(self)


@dataclass
class MixedBatch(StepBatch):
    """Consecutive processed measurements of several streams, stepped by one compiled call
    (:mod:`mm_estimator.estimator.merged`): step k's block in blocks[k] (its first
    :func:`~mm_estimator.core.kernel.out_size` (J, nf, m_k) doubles), its measurement ``row_names[k]``,
    its NIS at ``o_nis[k]``; ``total_dof`` = Σ_k m_k."""

    row_names: list[str] = field(default_factory=list)
    o_nis: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    total_dof: int = 0

    @property
    def nis(self) -> np.ndarray:
        return self.blocks[np.arange(len(self))[:, None], self.o_nis[:, None] + np.arange(self.J)]

    @property
    def names(self) -> list[str]:
        return self.row_names

    @property
    def dof(self) -> int:
        return self.total_dof


def frame_of(cfg: MeasurementConfig) -> tuple[str, bool]:
    """(field, whether it is the child frame) that measurement.<name>.frame_id is checked against: the
    frame its type declares for its fields (an Odometry's twist is in its ``child_frame_id``, REP 105;
    everything else in ``header.frame_id``, :meth:`~mm_estimator.io.message_types.MessageType.frame_of`)."""
    where = message_type(cfg.type).frame_of(cfg.fields)
    return where, where == CHILD
