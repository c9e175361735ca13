"""The batched replay of a robot configuration: the runs of a bag's chunk (several topics interleaved in
stamp order) through a bank of EKF members (and linear models) in compiled calls
(:class:`MergedPath`).

Each message of a batchable stream is one row: every stream of the chunk's topics is read for all of
its messages at once (:func:`~mm_estimator.io.batch_readers.batch_reader`), the rows merged in the
bag's order (a message feeding several streams gives one row per stream, in the order of the
configuration, as :meth:`~mm_estimator.estimator.routing.Estimator.decode_values` reads them), then
one call of :func:`~mm_estimator.core.member_run.run_rows` steps them until the first row that the
checks marked bad or that is not UPDATED.  That row goes through the general path (the stream's reader
and :meth:`~mm_estimator.estimator.routing.Estimator.apply`), which counts and reports it as it always
does; so both paths give the same numbers, and the rules live in one place.  Messages of a topic that
is not batchable (an orientation source on it, a reader with state between messages, ...) go through
:meth:`~mm_estimator.estimator.routing.Estimator.handle_decoded` at their place.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING

import numpy as np

from mm_estimator.core.bank import StepResult
from mm_estimator.core.kernel import UPDATED, out_size
from mm_estimator.core.member_bank import AugmentedBank
from mm_estimator.core.member_run import MemberRun
from mm_estimator.estimator.streams import (
    Measurement,
    MixedBatch,
    Processed,
    StepBatch,
    Stream,
    frame_of,
)
from mm_estimator.io.batch_readers import BatchRead, batch_reader
from mm_estimator.io.cdr import OK, REASONS, Decoded, decode
from mm_estimator.io.member_step import PARTIAL, MemberStep, row_spec

if TYPE_CHECKING:
    from mm_estimator.estimator.routing import Estimator

Run = tuple[str, Decoded, int, int]


def frame_ok(d: Decoded, frame_id: str, child: bool) -> np.ndarray:
    """(K,) whether each message's frame_id (child_frame_id with ``child``) is ``frame_id``."""
    want = np.frombuffer(frame_id.encode(), np.uint8)
    start, length = d.frame[:, 2 * child], d.frame[:, 2 * child + 1]
    ok = length == len(want)
    if len(want) and len(d.buffer):
        at = np.minimum(start[:, None] + np.arange(len(want)), len(d.buffer) - 1)
        ok &= (d.buffer[at] == want).all(axis=1)
    return np.asarray(ok, np.bool_)


class MergedPath:
    """The batched path of an :class:`~mm_estimator.estimator.routing.Estimator` (module docstring);
    :func:`merged_path` says whether it applies."""

    def __init__(self, est: Estimator, streams: Sequence[Stream], readers: Sequence[BatchRead]):
        self.est = est
        self.streams = list(streams)
        self.readers = list(readers)
        bank = est.bank
        assert isinstance(bank, AugmentedBank)
        self.bank = bank
        self.run = MemberRun(
            bank,
            [bank._as_layout(s.idx) for s in streams],
            [s.angle for s in streams],
            [s.cfg.gate for s in streams],
            [s.scale for s in streams],
        )
        gid = {id(s): g for g, s in enumerate(streams)}
        self.topic_streams: dict[str, np.ndarray] = {}
        for topic, ss in est.streams.items():
            if topic not in est.orientation_readers and all(id(s) in gid for s in ss):
                self.topic_streams[topic] = np.array([gid[id(s)] for s in ss], np.int64)
        self.names = [s.cfg.name for s in streams]
        self.topic_list = {t: gs.tolist() for t, gs in self.topic_streams.items()}
        self.layouts = [bank._as_layout(s.idx) for s in streams]
        self.gid_of = {id(s): g for g, s in enumerate(streams)}
        self.compiled: dict[str, MemberStep] = {}
        """The topics whose messages one compiled call reads and steps (:mod:`mm_estimator.io.member_step`):
        every stream of the topic read by :func:`~mm_estimator.io.member_step.row_spec`."""
        for topic, gs in self.topic_streams.items():
            specs = [row_spec(self.streams[g].reader) for g in gs.tolist()]
            if all(sp is not None for sp in specs):
                ss = [self.streams[g] for g in gs.tolist()]
                self.compiled[topic] = MemberStep(
                    est.topic_types[topic], self.run, ss, gs.tolist(),
                    [self.layouts[g] for g in gs.tolist()], specs,  # type: ignore[arg-type]
                    [(s.cfg.frame_id, frame_of(s.cfg)[1]) for s in ss],
                )  # fmt: skip

        self.node_topics = set(self.compiled) if bank.mode == 'imm' else set(self.topic_streams)
        """The topics the node gives to :meth:`handle_raw`: in mode imm those of :attr:`compiled` only
        (the rows' run is slower there than the general path, its transition matrices per call)."""

    def handle_raw(self, topic: str, raw: bytes) -> list[Processed]:
        """:meth:`Estimator.handle_raw <mm_estimator.estimator.routing.Estimator.handle_raw>` of one
        serialised message of a topic in :attr:`topic_streams` (the node's per-message path of
        EKF-member banks): the same measurements processed, counted and rejected, to rounding.  A topic
        in :attr:`compiled` goes through its one compiled call first; a message it does not take (SLOW)
        through :meth:`handle_decoded`, whose noise it then remembers."""
        fast = self.compiled.get(topic)
        if fast is not None and self.est.set_pose_ns is None:
            got = fast.step(raw)
            if got is not None:
                return self._fast(fast, *got)
        d = decode(self.est.topic_types[topic], (raw,))
        out = self.handle_decoded(topic, d, 0)
        if fast is not None and d.status[0] == OK:
            fast.remember(d.values[0])
        return out

    def _fast(self, fast: MemberStep, outs: np.ndarray, count: int, t: int) -> list[Processed]:
        """The Processed of a message stepped by :meth:`MemberStep.step`, its streams counted; after a
        PARTIAL step, the row that stopped the run and the next ones as :meth:`handle_decoded` goes on."""
        J, nf = self.bank.J, self.bank.nf
        o = J + nf
        o2 = o + nf * nf
        shape = (nf, nf)
        block_result = StepResult.from_block
        out: list[Processed] = []
        for r, (stream, name, m, size) in enumerate(fast.rows):
            counts = stream.counts
            counts.received += 1
            if r >= count:
                continue
            counts.processed += 1
            counts.last_stamp_ns = t
            block = outs[r]
            out.append(
                Processed(
                    t,
                    name,
                    'updated',
                    block[:J],
                    block[J:o],
                    block[o:o2].reshape(shape),
                    block_result('updated', block[:size], J, m, nf),
                )
            )
        if fast.code == PARTIAL:
            ms = [
                Measurement(
                    stream,
                    t,
                    fast.Z[r, : fast.ms[r]].copy(),
                    fast.R[r, : fast.ms[r] ** 2].reshape(fast.ms[r], fast.ms[r]).copy(),
                )  # fmt: skip
                for r, stream in enumerate(fast.streams)
                if r >= count
            ]
            out += self.est.apply(ms[0])
            out += self._measurements(ms[1:])
        return out

    def handle_decoded(self, topic: str, d: Decoded, k: int) -> list[Processed]:
        """Message k of a decoded batch of a topic in :attr:`topic_streams`: its measurements read by
        the streams' readers (:meth:`Estimator.decode_values`, which checks and counts them), then
        stepped by one compiled call (:meth:`MemberRun.run`, no Python per step); a measurement of a
        stream with a state still pending, one whose gravity is removed with the filter's orientation
        (an Imu without its own, :attr:`Measurement.gravity_axes`: at its step), and the one that
        stopped the run (gated, out of order, not finite), through :meth:`Estimator.apply`, which
        counts and reports it as always."""
        est = self.est
        status = int(d.status[k])
        if status != OK:
            est.reject_corrupt(topic, REASONS[status])
            return []
        ms = est.decode_values(
            topic,
            int(d.stamps[k]),
            lambda child: d.child_frame_id(k) if child else d.frame_id(k),
            d.values[k],
        )
        return self._measurements(ms)

    def _measurements(self, ms: Sequence[Measurement]) -> list[Processed]:
        """A message's measurements (read and counted) through :meth:`_step_rows` and
        :meth:`Estimator.apply` (:meth:`handle_decoded`)."""
        est = self.est
        out: list[Processed] = []
        i = 0
        while i < len(ms):
            j = i
            while (
                j < len(ms)
                and ms[j].gravity_axes is None  # gravity by the filter's orientation: at its step
                and not self.bank._pending(self.layouts[self.gid_of[id(ms[j].stream)]])
            ):
                j += 1
            if j > i:
                i += self._step_rows(ms[i:j], out)
            if i < len(
                ms
            ):  # pending, gravity by the filter, or the row that stopped the run: the general path
                out += est.apply(ms[i])
                i += 1
        return out

    def _step_rows(self, ms: Sequence[Measurement], out: list[Processed]) -> int:
        """Measurements through :meth:`MemberRun.run` until the first not UPDATED; their Processed
        appended to out; returns how many were."""
        run = self.run
        n, mmax = len(ms), run.mmax
        sid = np.empty(n, np.int64)
        stamps = np.empty(n, np.int64)
        Z = np.zeros((n, mmax))
        R = np.zeros((n, mmax * mmax))
        for r, m in enumerate(ms):
            g = sid[r] = self.gid_of[id(m.stream)]
            stamps[r] = m.t_ns
            size = len(m.z)
            Z[r, :size] = m.z
            R[r, : size * size] = np.ravel(m.R)
            run.set_gate(g, m.stream.cfg.gate)
        outs = np.empty((n, run.width))
        count, _ = run.run(sid, stamps, Z, R, outs)
        J, nf = self.bank.J, self.bank.nf
        for r in range(count):
            m, block = ms[r], outs[r]
            counts = m.stream.counts
            counts.processed += 1
            counts.last_stamp_ns = m.t_ns
            size = len(m.z)
            out.append(
                Processed(
                    m.t_ns,
                    m.stream.cfg.name,
                    'updated',
                    block[:J],
                    block[J : J + nf],
                    block[J + nf : J + nf + nf * nf].reshape(nf, nf),
                    StepResult.from_block('updated', block[: out_size(J, nf, size)], J, size, nf),
                )
            )
        return count

    def _read(self, topic: str, d: Decoded) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Every stream of the topic read for all messages of d: (Z, R, ok) each."""
        base = (d.status == OK) & (d.stamps > 0)
        got = []
        for g in self.topic_streams[topic].tolist():
            Z, R, ok = self.readers[g](d.values)
            ok = ok & base
            cfg = self.streams[g].cfg
            if cfg.frame_id:
                ok &= frame_ok(d, cfg.frame_id, frame_of(cfg)[1])
            got.append((Z, R, ok))
        return got

    def handle(self, runs: Sequence[Run]) -> Iterator[Processed | StepBatch]:
        """The runs of one chunk, in order (module docstring)."""
        run = self.run
        mmax = run.mmax
        read: dict[int, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
        # per row: its stream (−1: the whole message through the general path), message, position among
        # its topic's streams, source; built as lists (a run is often one message: no numpy per run)
        gid_l: list[int] = []
        kk_l: list[int] = []
        pos_l: list[int] = []
        src_l: list[int] = []
        sources: list[tuple[str, Decoded]] = []
        where: dict[int, int] = {}
        for topic, d, k0, k1 in runs:
            at = where.get(id(d))
            if at is None:
                at = where[id(d)] = len(sources)
                sources.append((topic, d))
            gs = self.topic_list.get(topic)
            n = k1 - k0
            if gs is None:
                gid_l += [-1] * n
                kk_l += range(k0, k1)
                pos_l += [0] * n
                src_l += [at] * n
                continue
            if id(d) not in read:
                read[id(d)] = self._read(topic, d)
            S = len(gs)
            for km in range(k0, k1):
                gid_l += gs
                kk_l += [km] * S
                pos_l += range(S)
            src_l += [at] * (n * S)
        if not gid_l:
            return
        gid = np.array(gid_l, np.int64)
        kk = np.array(kk_l, np.int64)
        pos = np.array(pos_l, np.int64)
        srcs = np.array(src_l, np.int64)
        N = len(gid)
        Z = np.zeros((N, mmax))
        R = np.zeros((N, mmax * mmax))
        ok = np.zeros(N, np.bool_)
        stamps = np.zeros(N, np.int64)
        for si, (topic, d) in enumerate(sources):
            here = srcs == si
            stamps[here] = d.stamps[kk[here]]
            got = read.get(id(d))
            if got is None:
                continue
            for i in range(len(self.topic_streams[topic])):
                sel = np.flatnonzero(here & (pos == i))
                if not len(sel):
                    continue
                Zs, Rs, oks = got[i]
                m = Zs.shape[1]
                k = kk[sel]
                Z[sel, :m] = Zs[k]
                R[sel, : m * m] = Rs[0].ravel() if Rs.shape[0] == 1 else Rs[k].reshape(-1, m * m)
                ok[sel] = oks[k]
        for gi, stream in enumerate(self.streams):
            run.set_gate(gi, stream.cfg.gate)
        pend = self._pending()
        good = ok & ~pend[np.maximum(gid, 0)] if pend.any() else ok
        outs = np.empty((N, run.width))
        J, nf = self.bank.J, self.bank.nf
        r = 0
        while r < N:
            if not good[r]:
                yield from self._general(sources[srcs[r]], int(kk[r]), int(gid[r]), int(pos[r]))
                r += 1
                pend = self._pending()  # a reset may make states pending again
                good = ok & ~pend[np.maximum(gid, 0)]
                continue
            bad = np.flatnonzero(~good[r:])
            e = r + (int(bad[0]) if len(bad) else N - r)
            count, status = run.run(gid[r:e], stamps[r:e], Z[r:e], R[r:e], outs[r:e])
            if count:
                done = gid[r : r + count]
                per = np.bincount(done, minlength=len(self.streams))
                for i in np.flatnonzero(per).tolist():
                    c = self.streams[i].counts
                    c.received += int(per[i])
                    c.processed += int(per[i])
                    c.last_stamp_ns = int(stamps[r + int(np.flatnonzero(done == i)[-1])])
                yield MixedBatch(
                    '',
                    stamps[r : r + count],
                    outs[r : r + count],
                    J,
                    nf,
                    mmax,
                    [self.names[i] for i in done.tolist()],
                    run.o_nis[done],
                    int(run.ms[done].sum()),
                )
                r += count
            if r < e:  # the row that stopped the run: the general path, as usual
                assert status != UPDATED
                yield from self._general(sources[srcs[r]], int(kk[r]), int(gid[r]), int(pos[r]))
                r += 1
                pend = self._pending()
                good = ok & ~pend[np.maximum(gid, 0)]

    def _pending(self) -> np.ndarray:
        """(S,) whether some state a stream measures is still to be initialised from it."""
        return np.array([self.bank._pending(layout) for layout in self.layouts], np.bool_)

    def _general(
        self, source: tuple[str, Decoded], k: int, g: int, pos: int
    ) -> Iterator[Processed]:
        """Row (message k of the source, stream g, the pos-th of its topic) through the general path."""
        est = self.est
        topic, d = source
        if g < 0:
            yield from est.handle_decoded(topic, d, k)
            return
        status = int(d.status[k])
        if status != OK:
            if pos == 0:  # the message, counted once as corrupt (each of its streams rejects it)
                est.reject_corrupt(topic, REASONS[status])
            return
        m = est._read(
            self.streams[g],
            int(d.stamps[k]),
            lambda child: d.child_frame_id(k) if child else d.frame_id(k),
            d.values[k],
        )
        if m is not None:
            yield from est.apply(m)


def merged_path(est: Estimator) -> MergedPath | None:
    """The batched path of the estimator, or None: it needs a compiled bank of EKF members (no
    augmented models, linear models with F, Q in closed form), no history, no adaptive noise, no
    set_pose applied, and some topic whose streams all have a vectorised reader
    (:func:`batch_reader`) and that is no orientation source."""
    bank = est.bank
    if (
        not isinstance(bank, AugmentedBank)
        or not bank._compiled
        or bank.packing is None
        or (bank.inner is not None and not bank.inner._plain)
        or est.history.length_ns > 0
        or est.set_pose_ns is not None
        or est._adaptive
    ):
        return None
    streams, readers = [], []
    for ss in est.streams.values():
        for s in ss:
            reader = batch_reader(s.reader)
            if reader is not None:
                streams.append(s)
                readers.append(reader)
    if not streams:
        return None
    path = MergedPath(est, streams, readers)
    return path if path.topic_streams else None
