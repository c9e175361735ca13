"""The history of applied measurements, and the roll-back that applies a late one in its place.

With ``node.history_length`` > 0 the estimator keeps, for each measurement of the last history_length
seconds, the bank's state before it.  A measurement stamped before the last processed one, but at most
history_length before it, restores the state before the first later measurement, is applied, and the
later ones are applied again (robot_localization's smooth_lagged_data): the bank then is what it would
be had the measurements come in stamp order (ties: in arrival order)."""

from __future__ import annotations

import bisect
import dataclasses
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from mm_estimator.core.member_bank import AugmentedBank
from mm_estimator.estimator.streams import Bank, Measurement, Processed

Step = Callable[[Measurement, bool], 'Processed | None']
"""One measurement through the bank (``Estimator._step``): (measurement, whether it is counted) ->
its result, or None when it was rejected."""


@dataclass(frozen=True)
class Applied:
    """One measurement in the history: the bank's state before it (bank_snapshot) and the measurement."""

    t_ns: int
    before: Any
    measurement: Measurement


def bank_snapshot(bank: Bank) -> Any:
    """A copy of the bank's state (filters, probabilities, time) that :func:`bank_restore` puts back."""
    if isinstance(bank, AugmentedBank):
        return bank.snapshot()
    b: Any = bank
    return (b.x.copy(), b.P.copy(), b.pending.copy(), b.probabilities.copy(), b.t_ns, b.steps)


def bank_restore(bank: Bank, snap: Any) -> None:
    if isinstance(bank, AugmentedBank):
        bank.restore(snap)
        return
    b: Any = bank
    b.x, b.P, b.pending, b.probabilities, b.t_ns, b.steps = (
        snap[0].copy(),
        snap[1].copy(),
        snap[2].copy(),
        snap[3].copy(),
        snap[4],
        snap[5],
    )


class History:
    """The measurements applied in the last ``length`` seconds, in stamp order, each with the bank's
    state before it; iterating gives them (:class:`Applied`)."""

    def __init__(self, length: float, backward_jump_reset: float):
        self.length_ns = length * 1e9
        self.backward_jump_reset_ns = backward_jump_reset * 1e9
        self.applied: list[Applied] = []
        self.rollbacks = 0
        """Late measurements that rolled the bank back."""
        self.reapplied = 0
        """Measurements applied again after a roll-back."""

    def __len__(self) -> int:
        return len(self.applied)

    def __iter__(self) -> Iterator[Applied]:
        return iter(self.applied)

    def clear(self) -> None:
        self.applied.clear()

    def apply(
        self,
        bank: Bank,
        m: Measurement,
        step: Step,
        snapshot: Callable[[], Any] | None = None,
        restore: Callable[[Any], None] | None = None,
    ) -> list[Processed]:
        """m through ``step``; one stamped before the bank's time but at most the history's length (and
        less than backward_jump_reset) before it rolls the bank back: the state before the first later
        measurement is restored, m applied, the later ones applied again (their Processed marked
        ``reapplied``).  Older ones go to ``step`` as they are (out_of_order, or a reset).
        ``snapshot`` / ``restore``: what a roll-back saves and puts back (default: the bank's state,
        :func:`bank_snapshot`; the estimator adds its adaptive noise windows)."""
        self._snapshot = snapshot or (lambda: bank_snapshot(bank))
        self._restore = restore or (lambda snap: bank_restore(bank, snap))
        last, t = bank.t_ns, m.t_ns
        if last is not None and t < last:
            if last - t > self.length_ns or last - t > self.backward_jump_reset_ns:
                p = step(m, True)  # out_of_order or a reset
                if p is not None:
                    self._record(m, None)
                return [] if p is None else [p]
            return self._roll_back(bank, m, step)
        before = self._snapshot()
        p = step(m, True)
        self._record(m, before)
        return [] if p is None else [p]

    def _record(self, m: Measurement, before: Any) -> None:
        """Append a stepped measurement (None: the bank was reset, no history before) and drop what is
        older than the history's length."""
        if before is None:
            self.applied.clear()
            return
        self.applied.append(Applied(m.t_ns, before, m))
        horizon = m.t_ns - self.length_ns
        k = 0
        while k < len(self.applied) and self.applied[k].t_ns < horizon:
            k += 1
        if k:
            del self.applied[:k]

    def _roll_back(self, bank: Bank, m: Measurement, step: Step) -> list[Processed]:
        """Restore the state before the first measurement stamped after m, apply m, re-apply the rest."""
        i = bisect.bisect_right([a.t_ns for a in self.applied], m.t_ns)
        later = self.applied[i:]
        if not later:  # nothing after it in the history (cannot happen while last > t): as before
            p = step(m, True)
            return [] if p is None else [p]
        self._restore(later[0].before)
        del self.applied[i:]
        self.rollbacks += 1
        self.reapplied += len(later)
        out = []
        for again, mm in [(False, m)] + [(True, a.measurement) for a in later]:
            before = self._snapshot()
            p = step(mm, not again)
            self.applied.append(Applied(mm.t_ns, before, mm))
            if p is not None:
                out.append(dataclasses.replace(p, reapplied=True) if again else p)
        return out
