"""One serialised measurement message through the whole per-message path in one compiled call.

The live node's hot path (issue 11): the raw CDR bytes of a message are decoded
(:func:`mm_estimator.io.cdr.decode_into`), checked (stamp, frame, value range, the noise), stepped
through the bank (:func:`mm_estimator.core.kernel.step`'s formulas, for all J models), fused, and the
four contract messages (:mod:`mm_estimator.io.outputs`) are encoded into their CDR bytes, all inside
one numba function, :func:`raw_step`.  Python keeps the bookkeeping (counters, the bank's stamp) and
the four publishes.

It handles the usual case only; whenever anything is unusual — a message that does not decode, a
zero stamp, a wrong frame, a value out of range, a message covariance other than the last one seen,
a stamp before the last processed one, a step that is not UPDATED (gated, not positive definite, not
finite) — it returns :data:`SLOW` having changed nothing, and the caller gives the message to the
general path (:meth:`mm_estimator.estimator.routing.Estimator.handle_raw`), which counts and reports it as
it always does.  So both paths give the same numbers, and the rules live in one place.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numba import njit

from mm_estimator.core import kernel
from mm_estimator.core.bank import FilterBank
from mm_estimator.io.cdr import OK, decode_into, tables
from mm_estimator.io.messages import MAX_ABS_VALUE

PUBLISH, NOT_FINITE, SLOW = 0, 1, 2
"""raw_step's result: the bank stepped and the outputs are encoded; the bank stepped but an output is
not finite (not to be published); nothing changed (give the message to the general path)."""

KEYS = ('model_probabilities', 'state', 'covariance', 'odometry')
PENDING = 64
"""Output blocks kept before the NIS window and the whiteness monitor are fed (in one batch)."""


@njit(cache=True)
def _put(enc: np.ndarray, o: int, v: float, one: np.ndarray, bytes8: np.ndarray) -> None:
    """The little-endian bytes of the double v into enc[o : o + 8]."""
    one[0] = v
    for b in range(8):
        enc[o + b] = bytes8[b]


@njit(cache=True)
def raw_step(
    buf: np.ndarray,
    dec: np.ndarray,
    lead: np.ndarray,
    trail: np.ndarray,
    values: np.ndarray,
    iscr: np.ndarray,
    cols: np.ndarray,
    R: np.ndarray,
    cov_block: np.ndarray,
    want: np.ndarray,
    pending: np.ndarray,
    last: int,
    x: np.ndarray,
    P: np.ndarray,
    prob: np.ndarray,
    ints: np.ndarray,
    reals: np.ndarray,
    idx: np.ndarray,
    angle: np.ndarray,
    gate: float,
    imm: bool,
    out: np.ndarray,
    work: np.ndarray,
    enc: np.ndarray,
    at: np.ndarray,
    gather: np.ndarray,
    full: np.ndarray,
    scale: np.ndarray,
) -> tuple[int, int]:
    """One message buf (its CDR bytes) -> (PUBLISH, NOT_FINITE or SLOW, header stamp ns).

    Decoding: ``dec`` = [strings, check frame (0/1), frame in the child_frame_id (0/1), lo, hi, R from
    the message (0/1)] with
    ``lead``, ``trail`` the type's integers (:func:`~mm_estimator.io.cdr.decode_into`), ``values``
    (1, V) and ``iscr`` (int64 scratch, 8) for it; ``want`` the bytes of measurement.<name>.frame_id.
    A measured state still ``pending`` (per union state: to be initialised from a measurement) goes SLOW.
    Reading: z = values[cols], every |z_i| <= MAX_ABS_VALUE; R the configured noise, or with a
    message covariance R as last seen, valid while values[lo:hi] equals
    ``cov_block``; model j takes scale[j] R.  The step: :func:`~mm_estimator.core.kernel.step` from the state at stamp ``last``
    (−1: none yet), dt = (t − last) 10⁻⁹ s, IMM mixing when ``imm`` and there was a step before;
    ``out`` gets the step's output block, and when the bank stepped (PUBLISH, NOT_FINITE) the posterior p
    overwrites ``prob`` (the bank's :attr:`~mm_estimator.core.bank.FilterBank.prior`).
    Encoding: ``enc`` holds the four messages (prefixes already written), message k's data from
    ``at[2k + 1]`` to ``at[2k + 2]``: p (J), x̂ (nf), P (nf²) and the odometry's 85 doubles gathered
    from ``full`` = [x̂, P, 0, −1, 1] by ``gather``; its stamp (sec, nanosec) at at[6] + 4."""
    starts = iscr[0:1]
    ends = iscr[1:2]
    stamps = iscr[2:3]
    status = iscr[3:4]
    frame = iscr[4:8].reshape((1, 4))
    starts[0] = 0
    ends[0] = buf.shape[0]
    decode_into(buf, starts, ends, dec[0], values, stamps, frame, status, lead, trail)
    t = stamps[0]
    for i in range(idx.shape[0]):
        if pending[idx[i]]:
            return SLOW, t
    if status[0] != OK or t <= 0 or (last >= 0 and t < last):
        return SLOW, t
    v = values[0]
    if dec[1]:  # the frame
        c = 2 * dec[2]
        s, n = frame[0, c], frame[0, c + 1]
        if n != want.shape[0]:
            return SLOW, t
        for i in range(n):
            if buf[s + i] != want[i]:
                return SLOW, t
    m = cols.shape[0]
    z = work[work.shape[0] - 1, :m]  # the last scratch row: _step's scratch ends before it
    for i in range(m):
        z[i] = v[cols[i]]
        if not abs(z[i]) <= MAX_ABS_VALUE:  # NaN fails too
            return SLOW, t
    if dec[5]:
        lo = dec[3]
        for i in range(cov_block.shape[0]):
            if v[lo + i] != cov_block[i]:
                return SLOW, t
    nf, mode, floor, kind, dims, slots, local, power, table, par, M = kernel.unpack(ints, reals)
    dt = 0.0 if last < 0 else (t - last) * 1e-9
    st = kernel._step(x, P, prob, nf, mode, floor, kind, dims, slots, local, power, table, par,
                      M, idx, z, R, scale, angle, dt, imm and last >= 0, gate, out, work)  # fmt: skip
    if st != kernel.UPDATED:
        return SLOW, t
    J = x.shape[0]
    acc = 0.0
    for j in range(J):
        prob[j] = out[j]
    for i in range(nf + nf * nf):
        full[i] = out[J + i]
        acc += out[J + i]
    for j in range(J):
        acc += out[j]
    if not np.isfinite(acc):
        return NOT_FINITE, t
    one = np.empty(1)
    bytes8 = one.view(np.uint8)
    o = at[1]
    for i in range(J + nf + nf * nf):
        if i == J:
            o = at[3]
        elif i == J + nf:
            o = at[5]
        _put(enc, o, out[i], one, bytes8)
        o += 8
    o = at[6] + 4
    sec, nsec = t // 1_000_000_000, t % 1_000_000_000
    for b in range(4):
        enc[o + b] = (sec >> (8 * b)) & 0xFF
        enc[o + 4 + b] = (nsec >> (8 * b)) & 0xFF
    o = at[7]
    for i in range(gather.shape[0]):
        _put(enc, o, full[gather[i]], one, bytes8)
        o += 8
    return PUBLISH, t


class RawPath:
    """The compiled per-message path of one topic, for a :class:`FilterBank` (see the module).

    Built by :meth:`mm_estimator.estimator.routing.Estimator.raw_path` for one stream (its ``counts`` are
    kept, its ``cfg.gate`` read at every step: it may change at run time); ``step(raw)`` returns
    PUBLISH (then :meth:`message` gives the four outputs' bytes), NOT_FINITE or SLOW.  The whitened innovations and
    NIS of the steps are kept for :data:`PENDING` steps and handed to ``sink`` (:meth:`flush`) when
    full and whenever the caller needs them."""

    def __init__(
        self,
        type_name: str,
        bank: FilterBank,
        stream: Any,
        cols: np.ndarray,
        R: np.ndarray,
        from_message: bool,
        cov_block: tuple[int, int],
        frame_id: str,
        child: bool,
        idx: np.ndarray,
        angle: np.ndarray,
        templates: dict[str, tuple[bytes, int]],
        gather: np.ndarray,
        consts: np.ndarray,
        sink: Callable[[str, np.ndarray, np.ndarray], None],
    ):
        strings, count, lead, trail = tables(type_name)
        self.bank, self.stream, self.sink = bank, stream, sink
        lo, hi = cov_block
        self.dec = np.array([strings, bool(frame_id), child, lo, hi, from_message], np.int64)
        self.lead, self.trail = lead, trail
        self.values = np.zeros((1, count))
        self.iscr = np.zeros(8, np.int64)
        self.cols = np.ascontiguousarray(cols, np.int64)
        self.R = np.ascontiguousarray(R, float).reshape((1,) + R.shape[-2:])
        self.cov_block = np.full(hi - lo, np.nan)  # NaN: equal to nothing, the first goes SLOW
        self.want = np.frombuffer(frame_id.encode(), np.uint8).copy()
        self.idx, self.angle = np.ascontiguousarray(idx, np.int64), angle
        J, nf, m = bank.J, bank.nf, len(idx)
        size = kernel.out_size(J, nf, m)
        self.m = m
        self.o_nis = J + nf + nf * nf + J * m + J * m * m
        self.o_whitened = self.o_nis + 2 * J
        self.blocks = np.zeros((PENDING, size))
        self.pending = 0
        rows, width = kernel.work_shape(J, bank.n, bank.dmax, m)
        self.work = np.empty((rows + 1, max(width, m)))  # + 1 row: z
        # the four messages in one buffer: [prefix, data] each, 8-byte aligned starts
        at, parts, o = [], [], 0
        for key in KEYS:
            prefix, doubles = templates[key]
            at += [o, o + len(prefix)]
            parts.append(np.frombuffer(prefix, np.uint8))
            o += len(prefix) + 8 * doubles
            parts.append(np.zeros(8 * doubles, np.uint8))
            pad = -o % 8
            parts.append(np.zeros(pad, np.uint8))
            o += pad
        self.at = np.array(at + [o], np.int64)
        self.enc = np.concatenate(parts)
        self.ends = [int(a + 8 * templates[k][1]) for a, k in zip(self.at[1::2], KEYS)]
        self.gather = np.ascontiguousarray(gather, np.int64)
        self.full = np.concatenate((np.zeros(nf + nf * nf), consts))
        scale = getattr(stream, 'scale', None)  # the models' noise scales of this measurement
        self.scale = np.ones(J) if scale is None else np.ascontiguousarray(scale, float)

    def step(self, raw: bytes) -> int:
        """One message's CDR bytes: PUBLISH, NOT_FINITE (the bank stepped, nothing to publish) or SLOW
        (nothing changed: give it to the general path)."""
        bank = self.bank
        if self.pending == PENDING:
            self.flush()
        prob = bank.prior  # the kernel writes the posterior into it
        last = bank.t_ns
        out = self.blocks[self.pending]
        x, P = bank.x, bank.P
        ints, reals = bank.tables
        code, t = raw_step(
            np.frombuffer(raw, np.uint8), self.dec, self.lead, self.trail, self.values, self.iscr,
            self.cols, self.R, self.cov_block, self.want, bank.pending_states,
            -1 if last is None else last, x, P, prob, ints, reals, self.idx, self.angle,
            float(self.stream.cfg.gate), bank.imm, out, self.work, self.enc, self.at, self.gather,
            self.full, self.scale,
        )  # fmt: skip
        if code == SLOW:
            return SLOW
        self.pending += 1
        bank.accept(t, prob, out)
        counts = self.stream.counts
        counts.received += 1
        counts.processed += 1
        counts.last_stamp_ns = t
        return code

    def message(self, k: int) -> bytes:
        """The CDR bytes of output k (:data:`KEYS` order) of the last PUBLISH."""
        return self.enc[self.at[2 * k] : self.ends[k]].tobytes()

    def remember(self) -> None:
        """After the general path read a message covariance (checked there, the stream reader's
        :meth:`~mm_estimator.io.messages.MeasurementReader.last_covariance`): that R serves the next
        messages while their covariance block equals this one's."""
        last = self.stream.reader.last_covariance() if self.dec[5] else None
        if last is not None:
            self.cov_block[:] = last[0]
            self.R[0] = last[1]

    def flush(self) -> None:
        """Hand the pending steps' NIS (k, J) and whitened innovations (k, J, m) to the sink, with the
        measurement's name."""
        if self.pending:
            b = self.blocks[: self.pending]
            J, m, o = self.bank.J, self.m, self.o_whitened
            w = b[:, o : o + J * m].reshape(-1, J, m)
            self.sink(self.stream.cfg.name, b[:, self.o_nis : self.o_nis + J], w)
            self.pending = 0
