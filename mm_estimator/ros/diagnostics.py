"""The node's /diagnostics: one DiagnosticStatus per model, per stream and for the bank; the windowed NIS."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

from mm_estimator.config.params import Config
from mm_estimator.estimator.streams import StreamCounts


class NisWindow:
    """The last N normalised innovation squared values of every model: mean NIS_j = (1/N) Σ ỹ^T (P^y)^{-1} ỹ."""

    def __init__(self, J: int, size: int):
        self.values = np.zeros((size, J))
        self.dof = np.zeros(size)
        self.count = 0

    def add(self, nis: np.ndarray, dof: int) -> None:
        k = self.count % len(self.dof)
        self.values[k] = nis
        self.dof[k] = dof
        self.count += 1

    def add_many(self, nis: np.ndarray, dof: int | np.ndarray) -> None:
        """:meth:`add` of each row of nis (K, J), in order; ``dof`` one m for all, or one per row (K,)."""
        size = len(self.dof)
        K = nis.shape[0]
        if K > size:
            self.count += K - size
            nis = nis[K - size :]
            if isinstance(dof, np.ndarray):
                dof = dof[K - size :]
            K = size
        at = (self.count + np.arange(K)) % size
        self.values[at] = nis
        self.dof[at] = dof
        self.count += K

    def mean(self) -> tuple[np.ndarray, float, int]:
        """(mean NIS per model, mean measurement dimension m (the expected NIS), steps in the window)."""
        n = min(self.count, len(self.dof))
        if n == 0:
            return np.full(self.values.shape[1], np.nan), math.nan, 0
        return self.values[:n].mean(axis=0), float(self.dof[:n].mean()), n

    def clear(self) -> None:
        self.count = 0


class WindowFeed:
    """The NIS and whitened innovations of processed measurements, into a :class:`NisWindow` and a
    :class:`~mm_estimator.core.monitor.WhitenessMonitor` in batches of up to ``size``
    (:meth:`NisWindow.add_many`, ``WhitenessMonitor.add_whitened_many``): the windows :meth:`flush` leaves
    are those of one ``add`` / ``add_whitened`` per measurement in the same order, for about a fifth of the
    cost per measurement.  Whoever reads the windows flushes first (the node's diagnostics, reset, set_pose)."""

    def __init__(self, nis: NisWindow, monitor: Any, size: int = 64):
        self.nis, self.monitor = nis, monitor
        self.rows = np.empty((size, nis.values.shape[1]))
        self.dofs = np.empty(size)
        self.k = 0
        self.whitened: dict[str, list[Any]] = {}
        """Per measurement: [its pending whitened innovations (size, J, m), how many]."""

    def add(self, measurement: str, nis: np.ndarray, whitened: np.ndarray) -> None:
        """One measurement's NIS (J,) and whitened innovations (J, m), copied (they may be views of
        buffers the next step overwrites)."""
        pending = self.whitened.get(measurement)
        if pending is None or pending[0].shape[1:] != whitened.shape:
            self.flush()
            pending = self.whitened[measurement] = [np.empty((len(self.dofs), *whitened.shape)), 0]
        k = self.k
        self.rows[k] = nis
        self.dofs[k] = whitened.shape[1]
        pending[0][pending[1]] = whitened
        pending[1] += 1
        self.k = k + 1
        if self.k == len(self.dofs):
            self.flush()

    def flush(self) -> None:
        """The pending measurements into the windows."""
        if self.k:
            k, self.k = self.k, 0
            self.nis.add_many(self.rows[:k], self.dofs[:k])
        for name, pending in self.whitened.items():
            if pending[1]:
                self.monitor.add_whitened_many(name, pending[0][: pending[1]])
                pending[1] = 0

    def clear(self) -> None:
        """Drop the pending measurements (the windows restart)."""
        self.k = 0
        for pending in self.whitened.values():
            pending[1] = 0


def key_values(pairs: Sequence[tuple[str, Any]]) -> list[Any]:
    return [KeyValue(key=k, value=_text(v)) for k, v in pairs]


def _text(value: Any) -> str:
    if isinstance(value, float):
        return 'nan' if math.isnan(value) else f'{value:.6g}'
    return str(value)


def status(level: int, name: str, message: str, hardware_id: str, values: list[Any]) -> Any:
    return DiagnosticStatus(
        level=level, name=name, message=message, hardware_id=hardware_id, values=values
    )


def model_status(
    name: str,
    probability: float,
    mean_nis: float,
    nis_dof: float,
    window: int,
    most_probable: bool,
    hardware_id: str,
    extra: Sequence[Any] = (),
    warn: bool = False,
) -> Any:
    """``mm_estimator: model <name>``: probability, windowed mean NIS (expected: m), most probable yes/no.

    ``extra`` are further KeyValues (the whiteness test p-values of the online monitor); ``warn`` makes
    the level WARN (the most probable model failing whiteness).
    """
    values = key_values(
        [
            ('probability', float(probability)),
            ('mean NIS', float(mean_nis)),
            ('expected mean NIS (measurement dimension)', float(nis_dof)),
            ('NIS window steps', window),
            ('most probable', 'yes' if most_probable else 'no'),
        ]
    )
    message = f'p = {probability:.4f}' + (', most probable' if most_probable else '')
    if warn:
        message += '; innovations not white'
    return status(
        DiagnosticStatus.WARN if warn else DiagnosticStatus.OK,
        f'mm_estimator: model {name}',
        message,
        hardware_id,
        values + list(extra),
    )


@dataclass
class StreamWindow:
    """Counts at the previous diagnostics report, to judge the period since then."""

    received: int = 0
    processed: int = 0


def stream_status(
    kind: str,
    name: str,
    topic: str,
    type_name: str,
    counts: StreamCounts,
    previous: StreamWindow,
    age_s: float | None,
    sensor_timeout: float,
    hardware_id: str,
    wrong_types: Sequence[str] = (),
    extra: Sequence[tuple[str, Any]] = (),
    since_active_s: float = math.inf,
) -> Any:
    """``mm_estimator: <kind> <name> (<topic>)``: received, processed, rejected by reason, age of the last message.

    ERROR: a publisher of another type is on the topic, or every message since the last report was rejected;
    WARN: no message for longer than ``sensor_timeout`` (``age_s`` None: none yet, counted from activation,
    ``since_active_s`` ago); OK otherwise.
    """
    rejected = sum(counts.rejected.values())
    new_received = counts.received - previous.received
    new_processed = counts.processed - previous.processed
    pairs: list[tuple[str, Any]] = [
        ('topic', topic),
        ('type', type_name),
        ('received', counts.received),
        ('processed', counts.processed),
        ('rejected', rejected),
    ]
    pairs += [(f'rejected {reason}', n) for reason, n in sorted(counts.rejected.items())]
    pairs.append(('age of last message [s]', 'never' if age_s is None else float(age_s)))
    if counts.last_stamp_ns is not None:
        pairs.append(('last processed stamp [s]', f'{counts.last_stamp_ns * 1e-9:.9f}'))
    pairs += list(extra)
    if wrong_types:
        level, message = DiagnosticStatus.ERROR, '; '.join(wrong_types)
    elif new_received > 0 and new_processed == 0:
        reasons = ', '.join(f'{r} {n}' for r, n in sorted(counts.rejected.items()))
        level, message = (
            DiagnosticStatus.ERROR,
            f'all {new_received} messages since the last report rejected ({reasons})',
        )
    elif age_s is None and since_active_s > sensor_timeout:
        level, message = (
            DiagnosticStatus.WARN,
            f'no message yet ({since_active_s:.1f} s since activation)',
        )
    elif age_s is None:
        level, message = DiagnosticStatus.OK, 'waiting for the first message'
    elif age_s > sensor_timeout:
        level, message = (
            DiagnosticStatus.WARN,
            f'no message for {age_s:.1f} s (timeout {sensor_timeout:g} s)',
        )
    else:
        level, message = DiagnosticStatus.OK, f'{new_received} received since the last report'
    return status(
        level, f'mm_estimator: {kind} {name} ({topic})', message, hardware_id, key_values(pairs)
    )


def bank_status(
    cfg: Config,
    probabilities: np.ndarray,
    resets: int,
    steps: int,
    skipped_outputs: int,
    hardware_id: str,
    extra: Sequence[tuple[str, Any]] = (),
) -> Any:
    """``mm_estimator: bank``: mode, most probable model, resets, processed steps, non-finite outputs skipped."""
    best = int(np.argmax(probabilities))
    pairs = [
        ('mode', cfg.mode),
        ('models', ', '.join(cfg.model_names)),
        ('most probable model', cfg.model_names[best]),
        ('most probable probability', float(probabilities[best])),
        ('min_probability', float(cfg.min_probability)),
        ('resets', resets),
        ('processed measurements', steps),
        ('non-finite outputs skipped', skipped_outputs),
    ] + list(extra)
    level = DiagnosticStatus.ERROR if skipped_outputs else DiagnosticStatus.OK
    message = f'most probable: {cfg.model_names[best]} (p = {probabilities[best]:.4f})'
    if skipped_outputs:
        message += f'; {skipped_outputs} non-finite outputs were not published'
    return status(level, 'mm_estimator: bank', message, hardware_id, key_values(pairs))
