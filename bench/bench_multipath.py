"""The bank with GNSS fault hypotheses against one model with a 3-sigma gate and one with adaptive noise, on
the ugv_multipath bag (issue 22): position RMSE inside and outside the multipath episodes and p(GNSS
degraded or failed), printed side by side.

    python bench/bench_multipath.py [--bag bags/ugv_multipath] [--config config/ugv_multipath.yaml]
"""

from __future__ import annotations

import argparse
import copy
import math
from pathlib import Path
from typing import Any

import numpy as np

from mm_estimator.config.params import load_params_file, parse_config
from mm_estimator.io.bagio import iter_bag
from mm_estimator.offline import simulate as sim
from mm_estimator.offline.replay import process_bag

ROOT = Path(__file__).resolve().parents[1]
FAULTS = ('no_slip_gnss_degraded', 'no_slip_gnss_failed')


def variants(flat: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The configurations compared: the bank as configured, and its model no_slip alone with a 3-sigma
    gate on the GNSS and alone with adaptive GNSS noise."""
    single = {
        k: v
        for k, v in flat.items()
        if not k.startswith('model.') or k.startswith('model.no_slip.')
    }
    single = {k: v for k, v in single.items() if 'measurement_noise_scale' not in k}
    single.update(
        {
            'models': ['no_slip'],
            'mode': 'floored',
            'min_probability': 0.0,
            'model.no_slip.prior': 1.0,
        }
    )
    single.pop('mean_sojourn_times', None)
    single['mode'] = 'static'
    state = [s for s in flat['state'] if s != 'wheel_slip']
    single['state'] = state
    single['measurement.wheel_speed.states'] = ['v']
    gated = dict(single, **{'measurement.gnss.gate': 3.0})
    adaptive = dict(single, **{'measurement.gnss.noise': 'adaptive'})
    return {'bank with fault hypotheses': dict(flat), 'single, 3-sigma gate': gated,
            'single, adaptive noise': adaptive}  # fmt: skip


def truth_of(bag: Path) -> dict[int, tuple[float, float]]:
    out = {}
    for _, _, msg in iter_bag(bag, {'/ground_truth': 'nav_msgs/msg/Odometry'}):
        t = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        out[t] = (msg.pose.pose.position.x, msg.pose.pose.position.y)
    return out


def evaluate(bag: Path, flat: dict[str, Any], seed: int = 1) -> dict[str, Any]:
    """Per configuration: RMSE inside the episodes, outside them (away from the outage and > 3 s after an
    episode's end), p(degraded or failed) (banks with those models): its max in the 2 s after each
    episode start and its mean outside."""
    cfg = parse_config(flat)
    est, steps = process_bag(bag, cfg)
    last = {}
    for p in steps:
        last[p.stamp_ns] = p
    truth = truth_of(bag)
    episodes = sim.multipath_episodes(np.random.default_rng(seed))
    stamps = np.array(sorted(t for t in last if t in truth))
    tau = (stamps - sim.T0_NS) // 1_000_000
    ix, iy = cfg.state.index('x'), cfg.state.index('y')
    err = np.array(
        [
            math.hypot(last[t].mean[ix] - truth[t][0], last[t].mean[iy] - truth[t][1])
            for t in stamps
        ]
    )
    inside = np.zeros(len(tau), bool)
    after = np.zeros(len(tau), bool)
    for a, ramp, hold, _, _ in episodes:
        inside |= (tau >= a) & (tau < a + ramp + hold)
        after |= (tau >= a + ramp + hold) & (tau < a + ramp + hold + 3_000)
    outage = (tau >= sim.UGV_NO_FIX_MS[0]) & (tau < sim.UGV_SILENT_MS[1] + 3_000)
    outside = ~inside & ~after & ~outage & (tau >= 1_000)
    out: dict[str, Any] = {
        'rmse_inside': float(np.sqrt(np.mean(err[inside] ** 2))),
        'rmse_outside': float(np.sqrt(np.mean(err[outside] ** 2))),
        'final': np.array([last[stamps[-1]].mean[ix], last[stamps[-1]].mean[iy]]),
    }
    faults = [cfg.model_names.index(m) for m in FAULTS if m in cfg.model_names]
    if faults:
        pf = np.array([sum(last[t].probabilities[j] for j in faults) for t in stamps])
        out['p_fault_start'] = [
            float(pf[(tau >= a) & (tau < a + 2_000)].max()) for a, *_ in episodes
        ]
        out['p_fault_outside'] = float(pf[outside].mean())
        out['p_fault_delay'] = [  # seconds from each start to the first p(fault) > 0.8
            float(tau[(tau >= a) & (pf > 0.8)][0] - a) * 1e-3 for a, *_ in episodes
        ]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--bag', default=str(ROOT / 'bags' / 'ugv_multipath'))
    ap.add_argument('--config', default=str(ROOT / 'config' / 'ugv_multipath.yaml'))
    args = ap.parse_args()
    flat = load_params_file(args.config)
    rows = {name: evaluate(Path(args.bag), copy.deepcopy(f)) for name, f in variants(flat).items()}
    print(
        '| configuration | RMSE inside episodes m | RMSE outside m '
        '| p(fault) max in 2 s after each start | s to p(fault) > 0.8 | p(fault) mean outside |'
    )
    print('|---|---:|---:|---|---|---:|')
    for name, r in rows.items():
        ps = ', '.join(f'{p:.3f}' for p in r.get('p_fault_start', [])) or '—'
        pd = ', '.join(f'{p:.1f}' for p in r.get('p_fault_delay', [])) or '—'
        po = f'{r["p_fault_outside"]:.4f}' if 'p_fault_outside' in r else '—'
        print(
            f'| {name} | {r["rmse_inside"]:.3f} | {r["rmse_outside"]:.3f} | {ps} | {pd} | {po} |'
        )
    bank, gated = rows['bank with fault hypotheses'], rows['single, 3-sigma gate']
    print(
        f'inside: bank / gated = {bank["rmse_inside"] / gated["rmse_inside"]:.2f} (target <= 0.5); '
        f'outside: {bank["rmse_outside"] / gated["rmse_outside"]:.2f} (target <= 1)'
    )


if __name__ == '__main__':
    main()
