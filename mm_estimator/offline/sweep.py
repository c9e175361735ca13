"""Parameter sweeps over many bags: the ranking of the sweep points and the criterion figures.

A sweep point is one value of every swept parameter (the cartesian product of the ``--sweep`` axes).
Its criteria are averaged over the bags on which it ran:

* ``mean_log_likelihood``: the lecture's prediction-error likelihood per measurement, of the bank
  (replay: log Σ_j c̄_j p(ỹ_k | m^j), see :class:`~mm_estimator.offline.batch.BankLikelihood`) or of
  the fitted model (fit: L(θ̂) / N).  Larger is better; this is the ranking.
* ``truth_share``: where the bag has ``/ground_truth/model``, the share of steps where the most
  probable model is the true one (how well the bank identifies the true model).  Ranked separately.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from mm_estimator.offline.batch import write_table
from mm_estimator.offline.report import safe_name

CRITERIA = ('mean_log_likelihood', 'truth_share')
LABELS = {
    'mean_log_likelihood': 'mean log-likelihood per measurement',
    'truth_share': 'share of steps with the true model most probable',
}


def _number(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)


def rank_points(rows: Sequence[Mapping[str, Any]], names: Sequence[str]) -> list[dict[str, Any]]:
    """One entry per sweep point: its values, bags ok / failed, each criterion's mean over the bags
    and its rank (1 = best; None when no bag gave it); sorted by the log-likelihood rank."""
    groups: dict[str, list[Mapping[str, Any]]] = {}
    values: dict[str, dict[str, Any]] = {}
    for row in rows:
        point = {n: row.get(f'sweep.{n}') for n in names}
        key = json.dumps(point, sort_keys=True, default=str)
        groups.setdefault(key, []).append(row)
        values[key] = point
    points: list[dict[str, Any]] = []
    for key, group in groups.items():
        ok = [r for r in group if r.get('status') == 'ok']
        entry: dict[str, Any] = {f'sweep.{n}': v for n, v in values[key].items()}
        entry['bags_ok'] = len(ok)
        entry['bags_failed'] = len(group) - len(ok)
        for c in CRITERIA:
            got = [x for x in (_number(r.get(c)) for r in ok) if x is not None]
            entry[c] = float(np.mean(got)) if got else None
            entry[f'{c}_bags'] = len(got)
        points.append(entry)
    for c in CRITERIA:
        order = sorted(
            (i for i, p in enumerate(points) if p[c] is not None), key=lambda i: -points[i][c]
        )
        for p in points:
            p[f'rank_{c}'] = None
        for rank, i in enumerate(order, 1):
            points[i][f'rank_{c}'] = rank
    big = len(points) + 1
    points.sort(key=lambda p: (p['rank_mean_log_likelihood'] or big, p['rank_truth_share'] or big))
    return points


def format_ranking(
    points: Sequence[Mapping[str, Any]], names: Sequence[str], top: int = 10
) -> str:
    """The first ``top`` points by mean log-likelihood, one line each."""
    lines = [
        f'{"rank":>4}  {"point":<40}  {"mean log-lik":>12}  {"truth share":>11}  '
        f'{"truth rank":>10}  bags ok/failed'
    ]
    for p in points[:top]:
        point = ', '.join(f'{n}={p[f"sweep.{n}"]}' for n in names)
        ll, share = p['mean_log_likelihood'], p['truth_share']
        lines.append(
            f'{p["rank_mean_log_likelihood"] or "-":>4}  {point:<40}  '
            f'{"-" if ll is None else f"{ll:.4f}":>12}  '
            f'{"-" if share is None else f"{100 * share:.1f}%":>11}  '
            f'{p["rank_truth_share"] or "-":>10}  {p["bags_ok"]}/{p["bags_failed"]}'
        )
    return '\n'.join(lines)


def criterion_figure(
    points: Sequence[Mapping[str, Any]], names: Sequence[str], name: str
) -> Figure | None:
    """Each criterion against the swept parameter ``name``: one line per combination of the other
    swept parameters.  None when no point has a criterion."""
    criteria = [c for c in CRITERIA if any(p[c] is not None for p in points)]
    if not criteria:
        return None
    others = [n for n in names if n != name]
    xs_all = [p[f'sweep.{name}'] for p in points]
    numeric = all(_number(x) is not None for x in xs_all)
    categories = sorted({str(x) for x in xs_all})
    fig = Figure(figsize=(7.0, 3.2 * len(criteria)), dpi=100)
    FigureCanvasAgg(fig)
    for i, c in enumerate(criteria):
        ax = fig.add_subplot(len(criteria), 1, i + 1)
        lines: dict[str, list[tuple[float, float]]] = {}
        for p in points:
            if p[c] is None:
                continue
            label = ', '.join(f'{n}={p[f"sweep.{n}"]}' for n in others)
            x = p[f'sweep.{name}']
            xv = float(x) if numeric else float(categories.index(str(x)))
            lines.setdefault(label, []).append((xv, p[c]))
        for label, xy in sorted(lines.items()):
            xy.sort()
            ax.plot([a for a, _ in xy], [b for _, b in xy], 'o-', label=label or None)
        if numeric:
            pos = [float(x) for x in xs_all]
            if min(pos) > 0 and max(pos) / min(pos) >= 10:
                ax.set_xscale('log')
        else:
            ax.set_xticks(range(len(categories)), categories)
        ax.set_xlabel(name)
        ax.set_ylabel(c)
        ax.set_title(LABELS[c], fontsize=10)
        ax.grid(True, alpha=0.3)
        if others and lines:
            ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def write_figures(
    points: Sequence[Mapping[str, Any]], names: Sequence[str], directory: Path, prefix: str
) -> list[Path]:
    """``<prefix>_<parameter>.png`` per swept parameter (written under a temporary name, then moved)."""
    written: list[Path] = []
    for name in names:
        fig = criterion_figure(points, names, name)
        if fig is None:
            continue
        path = directory / f'{prefix}_{safe_name(name)}.png'
        tmp = directory / f'.tmp-{path.name}'
        fig.savefig(tmp, format='png')
        tmp.replace(path)
        written.append(path)
    return written


def write_sweep(
    points: Sequence[Mapping[str, Any]], names: Sequence[str], results: Path, command: str
) -> list[Path]:
    """The ranking (``<command>_sweep.parquet``, ``.csv``) and one PNG per swept parameter."""
    prefix = f'{command}_sweep'
    return write_table(results, prefix, points) + write_figures(points, names, results, prefix)
