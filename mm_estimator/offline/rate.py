"""Outputs at a fixed rate offline (``replay --output-rate HZ``): what the node's ``output.rate`` timer
publishes, on the bag's time.

The ticks are at t0 + k / rate (k = 1, 2, ...), t0 the stamp of the first processed measurement (nothing
before the bank is initialised).  A tick at T is the estimate predicted to T
(:meth:`~mm_estimator.estimator.Estimator.predicted`) from every measurement stamped at or before T, the
filters unchanged; ticks stop at the last message of the bag.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any

from mm_estimator.estimator.routing import Estimator
from mm_estimator.estimator.streams import Processed


def tick_stamps(t0_ns: int, rate: float, k: int) -> int:
    """The stamp of tick k: t0 + k / rate (ns, rounded)."""
    return t0_ns + round(k * 1e9 / rate)


def at_rate(
    runs: Iterable[tuple[str, Any, int, int]], est: Estimator, rate: float, measurements: bool
) -> Iterator[Processed]:
    """The messages of ``runs`` (:func:`~mm_estimator.offline.replay.decoded_runs`: topic, decoded
    batch, k0, k1, in stamp order) through ``est``, with the predictions at ``rate`` Hz between them
    (status 'predicted'); with ``measurements`` the processed measurements too."""
    t0: int | None = None
    k = 1
    for topic, d, k0, k1 in runs:
        for i in range(k0, k1):
            t = int(d.stamps[i])
            if t0 is not None:
                tick = tick_stamps(t0, rate, k)
                while tick < t:
                    p = est.predicted(tick)
                    if p is not None:
                        yield p
                    k += 1
                    tick = tick_stamps(t0, rate, k)
            out = est.handle_decoded(topic, d, i)
            if t0 is None and est.bank.t_ns is not None:
                t0 = est.bank.t_ns
            if measurements:
                yield from out
