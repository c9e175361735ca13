"""Offline replay: a bag through the same Estimator as the node, the output contract into an MCAP bag."""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import special
from tqdm import tqdm

from mm_estimator.config.params import Config
from mm_estimator.core.bank import FilterBank
from mm_estimator.estimator.routing import Estimator
from mm_estimator.estimator.streams import Processed, StepBatch
from mm_estimator.io.bagio import (
    TYPESTORE,
    BagWriter,
    SortedChunk,
    stream_batches,
    typestore_types,
)
from mm_estimator.io.cdr import Decoded, decode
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
from mm_estimator.offline.rate import at_rate
from mm_estimator.offline.tf_bag import TF_TOPIC, TfRecorder, bag_extrinsics, tf_topics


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
    count: int | None = None  # processed measurements (when the per-step arrays were not kept)
    best_counts: np.ndarray | None = None  # (J,) how often each model was the most probable
    final: np.ndarray | None = None  # (J,) the last probabilities
    final_mean: np.ndarray | None = None  # the last fused mean and covariance
    final_covariance: np.ndarray | None = None

    @property
    def processed(self) -> int:
        return len(self.stamps_ns) if self.count is None else self.count

    def summary(self) -> dict[str, Any]:
        """final_probabilities, most_probable_share, mean_nis (with chi-square 95% interval), counts."""
        J = len(self.models)
        if self.processed and self.best_counts is not None and self.final is not None:
            share = self.best_counts / self.processed
            final = self.final
        elif self.processed:
            best = np.argmax(self.probabilities, axis=1)
            share = np.bincount(best, minlength=J) / self.processed
            final = self.probabilities[-1]
        else:
            share = np.zeros(J)
            final = np.full(J, np.nan)
        N, M = self.nis_count, self.nis_dof
        mean_nis = self.nis_sum / N if N else np.full(J, np.nan)
        # chi2(M) quantiles (scipy.stats.chi2.ppf's formula, without importing scipy.stats)
        lo, hi = (
            (2.0 * special.gammaincinv(M / 2.0, [0.025, 0.975]) / N) if N else (np.nan, np.nan)
        )
        rejected_total = sum(sum(c.values()) for c in self.rejected.values())  # corrupt among them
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
        mean, cov = self.final_mean, self.final_covariance
        if mean is None or cov is None:
            if not len(self.means):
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


def decoded_runs(
    bag: str | Path,
    est: Estimator,
    progress: bool = False,
    warn: Callable[[str], None] | None = None,
) -> Iterator[tuple[str, Decoded, int, int]]:
    """The bag's configured topics in header-stamp order, streamed: (topic, decoded batch, k0, k1) for
    each run of consecutive messages of one topic (messages k0..k1-1 of the batch), each chunk's
    messages decoded per topic in one call (io.cdr).  A message whose stamp cannot be read counts in
    the estimator's ``corrupt`` and is rejected as ``corrupt`` by its streams, as one that cannot be
    decoded is."""
    types = est.topic_types

    def corrupt(topic: str) -> None:
        est.reject_corrupt(topic, 'header.stamp unreadable: not CDR or too short')

    chunks = stream_batches(
        bag, types, warn=warn, on_corrupt=corrupt, native_ros1=True
    )  # opens the bag: errors first; ROS 1 messages decoded as they are (no conversion to CDR)
    bar = tqdm(desc=f'replay {Path(bag).name}', unit='msg', file=sys.stderr) if progress else None
    try:
        yield from _runs(chunks, types, bar)
    finally:
        if bar is not None:
            bar.close()  # its line ends before any error or warning is printed
        close = getattr(chunks, 'close', None)
        if close is not None:
            close()  # the reader


def _runs(
    chunks: Iterator[SortedChunk], types: dict[str, str], bar: Any
) -> Iterator[tuple[str, Decoded, int, int]]:
    for chunk in chunks:
        tk, raws, n = chunk.topic, chunk.raws, len(chunk.raws)
        where = np.empty(n, np.int64)  # each message's place in its topic's batch
        decoded: dict[int, Decoded] = {}
        present = np.unique(tk).tolist()
        for k in present:
            if len(present) == 1:  # one topic: the chunk as it is
                where[:] = np.arange(n)
                decoded[k] = decode(types[chunk.topics[k]], raws, chunk.ros1)
                break
            sel = np.flatnonzero(tk == k)
            where[sel] = np.arange(len(sel))
            decoded[k] = decode(
                types[chunk.topics[k]], [raws[i] for i in sel.tolist()], chunk.ros1
            )
        # runs of consecutive messages of one topic
        bounds = [0, *(np.flatnonzero(tk[1:] != tk[:-1]) + 1).tolist(), n]
        for i, e in zip(bounds[:-1], bounds[1:]):
            k, k0 = int(tk[i]), int(where[i])
            yield chunk.topics[k], decoded[k], k0, k0 + e - i
        if bar is not None:
            bar.update(n)


def _messages(
    bag: str | Path, est: Estimator, progress: bool, batched: bool = False
) -> Iterator[Processed | StepBatch]:
    """The bag's configured topics through the estimator in header-stamp order, streamed: each message
    handled one by one (Processed), or with ``batched`` each run of consecutive messages of one topic by
    :meth:`Estimator.handle_run` (Processed and StepBatch)."""
    merged = est.merged_path() if batched else None
    if merged is not None:  # robot configurations: the chunk's topics merged, compiled runs
        yield from merged_runs(decoded_runs(bag, est, progress), merged.handle)
        return
    for topic, d, k0, k1 in decoded_runs(bag, est, progress):
        if batched:
            yield from est.handle_run(topic, d, k0, k1)
        else:
            for k in range(k0, k1):
                yield from est.handle_decoded(topic, d, k)


def merged_runs(
    runs: Iterator[tuple[str, Decoded, int, int]],
    handle: Callable[[list[tuple[str, Decoded, int, int]]], Iterator[Processed | StepBatch]],
) -> Iterator[Processed | StepBatch]:
    """The runs given to ``handle`` a chunk at a time (a chunk ends where a topic's decoded batch is
    another than the one before)."""
    group: list[tuple[str, Decoded, int, int]] = []
    seen: dict[str, Decoded] = {}
    for run in runs:
        d = seen.get(run[0])
        if d is not None and d is not run[1]:
            yield from handle(group)
            group, seen = [], {}
        seen[run[0]] = run[1]
        group.append(run)
    if group:
        yield from handle(group)


def process_bag(
    bag: str | Path,
    cfg: Config,
    progress: bool = False,
    on_step: Callable[[Any], None] | None = None,
    batched: bool = False,
    step_batches: bool = False,
) -> tuple[Estimator, Iterator[Any]]:
    """The bag's configured topics in stamp order, streamed; returns (estimator, processed-measurement
    iterator: Processed, and with ``batched`` also StepBatch, runs of one stream stepped by one
    compiled call).  ``on_step`` is called with each before it is given: with ``on_step`` the
    iterator is batched only with ``step_batches`` and a linear bank (:class:`FilterBank`; the
    smoothing replay's recorder reads the bank's :attr:`FilterBank.record` rows of a StepBatch).
    The estimator's ``corrupt`` counts the messages that could not be decoded."""
    est = Estimator(cfg)
    for text in est.warnings:
        print(f'warning: {text}', file=sys.stderr)
    # sensor mountings from the bag's /tf_static, before the first message
    bag_extrinsics(bag, est)
    if on_step is None:
        return est, _messages(bag, est, progress, batched)
    batches = batched and step_batches and isinstance(est.bank, FilterBank)

    def run() -> Iterator[Processed | StepBatch]:
        for p in _messages(bag, est, progress, batches):
            on_step(p)
            yield p

    return est, run()


CHUNK = 2048
"""Processed measurements collected before their outputs are encoded and written together."""


def replay(
    bag: str | Path,
    cfg: Config,
    output: str | Path | None = None,
    overwrite: bool = False,
    progress: bool = False,
    on_step: Callable[[Any], None] | None = None,
    keep: bool = True,
    output_rate: float = 0.0,
    on_start: Callable[[Estimator], None] | None = None,
    step_batches: bool = False,
) -> ReplayResult:
    """Replay a bag; write the output contract to ``output`` (MCAP rosbag2) when given.

    Streaming: the bag is read in chunks, and the outputs are encoded and written every CHUNK
    measurements.  With ``keep`` False the per-measurement arrays of the result are not kept (memory
    flat in bag length; the summary is accumulated as the replay goes).

    The output is checked before the bag is read (OutputError) and moved into place only when complete;
    on SIGINT / SIGTERM (:class:`~mm_estimator.io.safety.Interrupted`, under ``interruptible()``) what was
    written is finalised as ``<output>.partial/<name>`` and the exception says so in its ``note``.

    ``output_rate`` > 0: the outputs at that rate on the bag's time (:func:`~mm_estimator.offline.rate.at_rate`;
    ``output.publish_on`` both: the processed measurements' too, in time order), as the node's
    ``output.rate`` timer publishes them.

    ``on_start`` is called with the estimator before the first measurement (the smoother's recorder
    reads its bank after each ``on_step``); with ``step_batches`` a linear bank's runs of one stream
    are stepped by one compiled call and ``on_step`` also gets their StepBatch (:func:`process_bag`)."""
    if output is not None:
        check_output_bag(output, overwrite, [bag], output_topics(cfg))
    labels = parameter_labels(cfg.models)
    est, steps = process_bag(
        bag, cfg, progress, on_step, not labels and not output_rate, step_batches
    )
    if on_start is not None:
        on_start(est)
    if output_rate > 0:
        steps = at_rate(
            decoded_runs(bag, est, progress), est, output_rate, cfg.output.publish_on == 'both'
        )
    topics = topic_names(cfg.output.namespace, cfg.output.odometry_topic)
    writer = None
    tf: TfRecorder | None = None
    track: list[np.ndarray] = []
    if output is not None:
        types = dict(TOPICS, **({PARAMETERS_TOPIC[0]: PARAMETERS_TOPIC[1]} if labels else {}))
        writer = BagWriter(
            output,
            {**{topics[k]: t for k, t in types.items()}, **tf_topics(cfg)},
            overwrite=overwrite,
            inputs=[bag],
        )
        tf = TfRecorder(cfg, bag) if cfg.output.publish_tf else None
        cdr = contract_encoder(cfg, labels)
        conns = [(key, topics[key]) for key in TOPICS]
    J, n = len(cfg.models), len(cfg.state)
    kept: list[tuple[np.ndarray, ...]] = []
    names: list[str] = []
    status: list[str] = []
    nis_sum = np.zeros(J)
    nis_dof = nis_count = count = written = 0
    best_counts = np.zeros(J, np.int64)
    final = np.full(J, np.nan)
    last: tuple[np.ndarray, np.ndarray] | None = None  # the last fused mean and covariance
    # the outputs not yet written: per piece (stamps, probabilities, means, covariances, names, status)
    chunk: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[str], list[str]]] = []
    single: list[Processed] = []  # consecutive Processed, made one piece by pending()
    held = 0
    params: list[np.ndarray] = []

    def pending() -> None:
        if single:
            chunk.append(
                (
                    np.fromiter((p.stamp_ns for p in single), np.int64, len(single)),
                    np.array([p.probabilities for p in single]).reshape(-1, J),
                    np.array([p.mean for p in single]).reshape(-1, n),
                    np.array([p.covariance for p in single]).reshape(-1, n, n),
                    [p.measurement for p in single],
                    [p.status for p in single],
                )
            )
            single.clear()

    def flush() -> None:
        nonlocal count, final, written, last, held
        pending()
        if not chunk:
            return
        stamps = _cat([c[0] for c in chunk])
        probs = _cat([c[1] for c in chunk])
        means = _cat([c[2] for c in chunk])
        covs = _cat([c[3] for c in chunk])
        last = means[-1], covs[-1]
        count += len(stamps)
        best_counts[:] += np.bincount(np.argmax(probs, axis=1), minlength=J)
        final = probs[-1].copy()
        if keep:
            kept.append((stamps.copy(), probs.copy(), means.copy(), covs.copy()))
            for c in chunk:
                names.extend(c[4])
                status.extend(c[5])
        if writer is not None:
            data = cdr.serialize_batch(stamps, probs, means, covs)
            columns = [(topic, data[key]) for key, topic in conns]
            if labels:
                columns.append(
                    (topics['parameters'], [cdr.array('parameters', v) for v in params])
                )
            write = writer.write_raw
            with GUARD:  # a signal waits for the chunk's messages: no half record in the bag
                for i, t in enumerate(stamps.tolist()):
                    for topic, rows in columns:
                        write(topic, t, rows[i])
                if tf is not None:
                    for t, raw in tf.add(stamps, means):
                        write(TF_TOPIC, t, raw)
                written += len(stamps)
        chunk.clear()
        params.clear()
        held = 0

    try:
        for p in steps:
            if isinstance(p, StepBatch):
                pending()
                K = len(p)
                nis_sum += p.nis.sum(axis=0)
                nis_dof += p.dof
                nis_count += K
                chunk.append(
                    (
                        p.stamps_ns,
                        p.probabilities,
                        p.means,
                        p.covariances,
                        p.names,
                        ['updated'] * K,
                    )
                )
                held += K
            else:
                nis, innovation = p.step.nis, p.step.innovation
                if nis is not None and innovation is not None:
                    nis_sum += nis
                    nis_dof += innovation.shape[1]
                    nis_count += 1
                if labels:
                    v = parameter_vector(est.bank.parameter_estimates(), labels)
                    params.append(v)
                    if keep:
                        track.append(v)
                single.append(p)
                held += 1
            if held >= CHUNK:
                flush()
        flush()
    except BaseException as exc:
        close = getattr(steps, 'close', None)
        if close is not None:
            close()  # the reading generator, and with it the progress bar (its line ends first)
        if writer is not None:
            writer.close(complete=False, input=str(bag), processed=written)
        if isinstance(exc, Interrupted):
            exc.note = f'after {count} measurements; ' + (
                f'the output of {written} is in {writer.partial} (a finalised bag); '
                f'{output} is left as it was'
                if writer is not None
                else 'nothing written'
            )
        raise
    if writer is not None:
        if tf is not None:
            with GUARD:
                for t, raw in tf.finish():
                    writer.write_raw(TF_TOPIC, t, raw)
        writer.close(complete=True, input=str(bag), processed=written)
    cat = [np.concatenate(c) for c in zip(*kept)] if kept else None
    return ReplayResult(
        cfg.model_names,
        cfg.state,
        cat[0] if cat else np.zeros(0, np.int64),
        cat[1] if cat else np.zeros((0, J)),
        cat[2] if cat else np.zeros((0, n)),
        cat[3] if cat else np.zeros((0, n, n)),
        names,
        status,
        nis_sum,
        nis_dof,
        nis_count,
        {name: dict(c.rejected) for name, c in est.counts.items()},
        est.corrupt,
        {'parameter_labels': labels, 'parameters': np.array(track).reshape(-1, 2 * len(labels))}
        if labels
        else {},
        None if keep else count,
        best_counts,
        final,
        None if last is None else last[0],
        None if last is None else last[1],
    )


def _cat(parts: list[np.ndarray]) -> np.ndarray:
    return np.concatenate(parts) if len(parts) > 1 else parts[0]


def contract_encoder(cfg: Config, labels: Sequence[str] = ()) -> CdrOutputs:
    """The output contract's CDR encoder for this configuration (its models, state and frames;
    ``labels``: the parameters estimated online), as replay and the smoothing replay write it."""
    builder = OutputBuilder(
        typestore_types,
        cfg.model_names,
        cfg.state,
        cfg.output.frame_id,
        cfg.output.child_frame_id,
        labels,
        planar=cfg.two_d_mode,
    )
    return CdrOutputs(builder, TYPESTORE.serialize_cdr)


def output_topics(cfg: Config) -> list[str]:
    """The topics replay writes for ``cfg`` (what an output bag of an earlier version may hold)."""
    return [
        *topic_names(cfg.output.namespace, cfg.output.odometry_topic).values(),
        *tf_topics(cfg),
    ]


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
    write_text_atomic(
        path, json.dumps(strict_json(summary), indent=2, allow_nan=False) + '\n', '--summary'
    )
