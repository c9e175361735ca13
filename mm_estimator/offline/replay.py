"""Offline replay: a bag through the same Estimator as the node, the output contract into an MCAP bag."""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats
from tqdm import tqdm

from mm_estimator.config.params import Config
from mm_estimator.estimator import Estimator, Processed
from mm_estimator.io.bagio import TYPESTORE, BagWriter, read_sorted, typestore_types
from mm_estimator.io.outputs import (
    PARAMETERS_TOPIC,
    TOPICS,
    CdrOutputs,
    OutputBuilder,
    parameter_labels,
    parameter_vector,
    topic_names,
)
from mm_estimator.io.safety import GUARD, Interrupted, check_output_bag, write_text_atomic


@dataclass
class ReplayResult:
    """Per processed measurement: stamps, probabilities (N, J), fused means (N, n), covariances (N, n, n)."""

    models: tuple[str, ...]
    state: tuple[str, ...]
    stamps_ns: np.ndarray
    probabilities: np.ndarray
    means: np.ndarray
    covariances: np.ndarray
    measurement: list[str]
    status: list[str]
    nis_sum: np.ndarray
    nis_dof: int
    nis_count: int
    rejected: dict[str, dict[str, int]]
    corrupt: int
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def processed(self) -> int:
        return len(self.stamps_ns)

    def summary(self) -> dict[str, Any]:
        """final_probabilities, most_probable_share, mean_nis (with chi-square 95% interval), counts."""
        J = len(self.models)
        if self.processed:
            best = np.argmax(self.probabilities, axis=1)
            share = np.bincount(best, minlength=J) / self.processed
            final = self.probabilities[-1]
        else:
            share = np.zeros(J)
            final = np.full(J, np.nan)
        N, M = self.nis_count, self.nis_dof
        mean_nis = self.nis_sum / N if N else np.full(J, np.nan)
        lo, hi = (stats.chi2.ppf([0.025, 0.975], M) / N) if N else (np.nan, np.nan)
        rejected_total = sum(sum(c.values()) for c in self.rejected.values()) + self.corrupt
        labels = self.extra.get('parameter_labels', [])
        last = self.extra['parameters'][-1] if labels and len(self.extra['parameters']) else []
        parameters = {
            label: {'estimate': float(last[i]), 'std': float(last[len(labels) + i])}
            for i, label in enumerate(labels)
            if len(last)
        }
        return {
            'models': list(self.models),
            'final_probabilities': [float(v) for v in final],
            'most_probable_share': [float(v) for v in share],
            'mean_nis': [float(v) for v in mean_nis],
            'mean_nis_interval_95': [float(lo), float(hi)],
            'mean_nis_dof_per_step': M / N if N else None,
            'processed': self.processed,
            'rejected': rejected_total,
            'rejected_by_reason': {k: dict(v) for k, v in self.rejected.items() if v},
            'corrupt_messages': self.corrupt,
            'parameters': parameters,
            **self.final_estimate(),
        }

    def final_estimate(self) -> dict[str, Any]:
        """final_state and final_covariance_diagonal (state name -> value) and final_odometry_pose (the last
        odometry output's position and orientation quaternion); None when nothing was processed."""
        if not self.processed:
            return dict.fromkeys(
                ('final_state', 'final_covariance_diagonal', 'final_odometry_pose')
            )
        mean, cov = self.means[-1], self.covariances[-1]
        builder = OutputBuilder(typestore_types, self.models, self.state, '', '')
        o = builder.odometry_values(mean, cov)
        return {
            'final_state': dict(zip(self.state, map(float, mean))),
            'final_covariance_diagonal': dict(zip(self.state, map(float, np.diagonal(cov)))),
            'final_odometry_pose': {
                'position': dict(zip('xyz', map(float, o[0:3]))),
                'orientation': dict(zip('xyzw', map(float, o[3:7]))),
            },
        }


def process_bag(
    bag: str | Path,
    cfg: Config,
    progress: bool = False,
    on_step: Callable[[Processed], None] | None = None,
) -> tuple[Estimator, Iterator[Processed], int]:
    """Read the bag's configured topics in stamp order; returns (estimator, processed-measurement iterator, corrupt)."""
    est = Estimator(cfg)
    for text in est.warnings:
        print(f'warning: {text}', file=sys.stderr)
    items, corrupt = read_sorted(bag, est.topic_types)
    if progress and len(items) > 20000:
        items = tqdm(items, desc=f'replay {Path(bag).name}', unit='msg', file=sys.stderr)

    def run() -> Iterator[Processed]:
        for _, _, topic, msg in items:
            for p in est.handle(topic, msg):
                if on_step is not None:
                    on_step(p)
                yield p

    return est, run(), corrupt


def replay(
    bag: str | Path,
    cfg: Config,
    output: str | Path | None = None,
    overwrite: bool = False,
    progress: bool = False,
    on_step: Callable[[Processed], None] | None = None,
) -> ReplayResult:
    """Replay a bag; write the output contract to ``output`` (MCAP rosbag2) when given.

    The output is checked before the bag is read (OutputError) and moved into place only when complete;
    on SIGINT / SIGTERM (:class:`~mm_estimator.io.safety.Interrupted`, under ``interruptible()``) what was
    written is finalised as ``<output>.partial/<name>`` and the exception says so in its ``note``."""
    if output is not None:
        check_output_bag(output, overwrite, [bag], output_topics(cfg))
    est, steps, corrupt = process_bag(bag, cfg, progress, on_step)
    topics = topic_names(cfg.output.namespace)
    writer = None
    labels = parameter_labels(cfg.models)
    track: list[np.ndarray] = []
    if output is not None:
        types = dict(TOPICS, **({PARAMETERS_TOPIC[0]: PARAMETERS_TOPIC[1]} if labels else {}))
        writer = BagWriter(
            output, {topics[k]: t for k, t in types.items()}, overwrite=overwrite, inputs=[bag]
        )
        cdr = CdrOutputs(
            OutputBuilder(
                typestore_types,
                cfg.model_names,
                cfg.state,
                cfg.output.frame_id,
                cfg.output.child_frame_id,
                labels,
            ),
            TYPESTORE.serialize_cdr,
        )
        conns = [(key, topics[key]) for key in TOPICS]
    stamps, probs, means, covs, names, status = [], [], [], [], [], []
    J = len(cfg.models)
    nis_sum = np.zeros(J)
    nis_dof = nis_count = written = 0
    try:
        for p in steps:
            stamps.append(p.stamp_ns)
            probs.append(
                p.probabilities
            )  # the bank replaces, never mutates, its probability array
            means.append(p.mean)
            covs.append(p.covariance)
            names.append(p.measurement)
            status.append(p.status)
            if p.step.nis is not None:
                nis_sum += p.step.nis
                nis_dof += p.step.innovation.shape[1]
                nis_count += 1
            if labels:
                track.append(parameter_vector(est.bank.parameter_estimates(), labels))
            if writer is not None:
                data = cdr.serialize(p.stamp_ns, p.probabilities, p.mean, p.covariance)
                with GUARD:  # a signal waits for the step's messages: no half record in the bag
                    for key, topic in conns:
                        writer.write_raw(topic, p.stamp_ns, data[key])
                    if labels:
                        writer.write_raw(
                            topics['parameters'], p.stamp_ns, cdr.array('parameters', track[-1])
                        )
                    written += 1
    except BaseException as exc:
        close = getattr(steps, 'close', None)
        if close is not None:
            close()  # the reading generator, and with it the progress bar (its line ends first)
        if writer is not None:
            writer.close(complete=False, input=str(bag), processed=written)
        if isinstance(exc, Interrupted):
            exc.note = f'after {len(stamps)} measurements; ' + (
                f'the output of {written} is in {writer.partial} (a finalised bag); '
                f'{output} is left as it was'
                if writer is not None
                else 'nothing written'
            )
        raise
    if writer is not None:
        writer.close(complete=True, input=str(bag), processed=written)
    n = len(cfg.state)
    return ReplayResult(
        cfg.model_names,
        cfg.state,
        np.array(stamps, dtype=np.int64),
        np.array(probs).reshape(-1, J),
        np.array(means).reshape(-1, n),
        np.array(covs).reshape(-1, n, n),
        names,
        status,
        nis_sum,
        nis_dof,
        nis_count,
        {name: dict(c.rejected) for name, c in est.counts.items()},
        corrupt,
        {'parameter_labels': labels, 'parameters': np.array(track).reshape(-1, 2 * len(labels))}
        if labels
        else {},
    )


def output_topics(cfg: Config) -> list[str]:
    """The topics replay writes for ``cfg`` (what an output bag of an earlier version may hold)."""
    return list(topic_names(cfg.output.namespace).values())


def format_summary(summary: dict[str, Any]) -> str:
    """The replay table: per model final probability, most-probable share, mean NIS and its interval."""
    lo, hi = summary['mean_nis_interval_95']
    width = max(8, *(len(m) for m in summary['models']))
    lines = [
        f'{"model":<{width}}  {"final p":>9}  {"most prob.":>10}  {"mean NIS":>9}  95% interval',
        '-' * (width + 48),
    ]
    for m, p, s, nis in zip(
        summary['models'],
        summary['final_probabilities'],
        summary['most_probable_share'],
        summary['mean_nis'],
    ):
        inside = 'inside' if lo <= nis <= hi else 'outside'
        lines.append(
            f'{m:<{width}}  {p:9.4f}  {100 * s:9.1f}%  {nis:9.3f}  [{lo:.3f}, {hi:.3f}] {inside}'
        )
    for label, v in summary.get('parameters', {}).items():
        lines.append(f'parameter {label}: {v["estimate"]:.6g} ± {v["std"]:.3g} (1 std)')
    lines.append(
        f'processed {summary["processed"]} measurements, rejected {summary["rejected"]}'
        + (f' {summary["rejected_by_reason"]}' if summary['rejected_by_reason'] else '')
    )
    return '\n'.join(lines)


def strict_json(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None (JSON null: strict parsers refuse NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    return value


def write_summary(path: str | Path, summary: dict[str, Any]) -> None:
    """The summary as strict JSON (NaN as null), written under a temporary name and moved into place."""
    write_text_atomic(path, json.dumps(strict_json(summary), indent=2, allow_nan=False) + '\n')
