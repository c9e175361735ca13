"""Cost of late measurements: the two_sensors bag with its GNSS 200 ms late, through banks of J = 3 and 8
models (a constant velocity and coordinated turns), with node.history_length 0.5 s.

Prints, per J: the mean time of an in-order message without and with the history, and the mean time of
a late fix (restore, apply, re-apply the ~4 wheel messages after it) and per re-applied measurement.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from mm_estimator.config.params import load_params_file, parse_config
from mm_estimator.estimator.routing import Estimator
from mm_estimator.io.bagio import stream_sorted
from mm_estimator.io.cdr import decode

ROOT = Path(__file__).resolve().parents[1]


def config(J: int):
    flat = load_params_file(ROOT / 'config' / 'two_sensors.yaml')
    flat = {k: v for k, v in flat.items() if not k.startswith('model.')}
    rates = np.linspace(-0.3, 0.3, J - 1) if J > 2 else []
    names = ['cv'] + [f'ct{k}' for k in range(J - 1)]
    flat['models'] = names
    for name in names:
        p = f'model.{name}.'
        flat[p + 'prior'] = 1.0 / J
        flat[p + 'initial_covariance'] = [100.0, 100.0, 4.0, 4.0]
        flat[p + 'initialize_from_first_measurement'] = True
        flat[p + 'q'] = 0.2
    flat['model.cv.kind'] = 'constant_velocity'
    flat['model.cv.axes'] = ['x', 'y']
    for k, w in enumerate(rates):
        flat[f'model.ct{k}.kind'] = 'coordinated_turn'
        flat[f'model.ct{k}.turn_rate'] = float(w)
    flat['min_probability'] = 0.01 / J
    return parse_config(flat)


def main() -> None:
    bag = ROOT / 'bags' / 'two_sensors'
    for J in (3, 8):
        cfg = config(J)
        types = Estimator(cfg).topic_types
        items = [it for chunk in stream_sorted(bag, types) for it in chunk]
        by: dict[str, list[bytes]] = {}
        where = []
        for _, _, topic, raw in items:
            where.append(len(by.setdefault(topic, [])))
            by[topic].append(raw)
        dec = {t: decode(types[t], r) for t, r in by.items()}
        msgs = [(s, o, t, k) for (s, o, t, _), k in zip(items, where)]
        late = sorted(msgs, key=lambda m: (m[0] + (200_000_000 if m[2] == '/gps' else 0), m[1]))
        for label, order, history in (
            ('in order, no history', msgs, 0.0),
            ('in order, history 0.5 s', msgs, 0.5),
            ('gps 200 ms late, history 0.5 s', late, 0.5),
        ):
            best = {}
            for _ in range(3):
                est = Estimator(cfg, history_length=history)
                times: dict[str, list[float]] = {}
                for _, _, topic, k in order:
                    t0 = time.perf_counter()
                    est.handle_decoded(topic, dec[topic], k)
                    times.setdefault(topic, []).append(time.perf_counter() - t0)
                for topic, ts in times.items():
                    m = float(np.mean(ts[10:])) * 1e6
                    best[topic] = min(best.get(topic, m), m)
            per = ', '.join(f'{t} {us:.1f} us' for t, us in best.items())
            extra = ''
            if est.history.rollbacks:
                extra = (
                    f'; {est.history.rollbacks} roll-backs, {est.history.reapplied / est.history.rollbacks:.1f} re-applied '
                    f'each, a late fix {best["/gps"]:.1f} us = '
                    f'{best["/gps"] / (1 + est.history.reapplied / est.history.rollbacks):.1f} us per step'
                )
            print(f'J = {J}: {label}: mean per message: {per}{extra}')


if __name__ == '__main__':
    main()
