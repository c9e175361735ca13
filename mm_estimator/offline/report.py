"""Validation report: PNG figures per model and an ``index.html`` that shows them with the tables.

Per model (the lecture's three looks at the output prediction error):

* ``<model>_residuals.png`` - whitened innovations against time, with the ±z_{1-α/2} band
  (whiteness, instationarity, outliers);
* ``<model>_normal.png``    - normal probability plot: ordered residuals against N(0, 1) quantiles,
  the fitted line and the identity (departure from normality, outliers; not about whiteness);
* ``<model>_acf.png``       - ρ̂(k), k = 1..m, with the limits ±z_{1-α/2}/√N (lags outside in red);

and ``probabilities.png``, p(m^j | Y_k) against time (with the true model as a strip when the bag has it).
Rendering uses matplotlib's Agg canvas directly (no pyplot, no global backend change).
"""

from __future__ import annotations

import html
import json
import re
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from scipy import stats

from mm_estimator.offline.validate import ChannelResult, ValidationResult

DPI = 100


def safe_name(name: str) -> str:
    """A file-name-safe form of a model name."""
    return re.sub(r'[^A-Za-z0-9_.-]', '_', name) or 'model'


def _figure(
    rows: int, cols: int = 1, width: float = 9.0, height: float = 2.6
) -> tuple[Figure, np.ndarray]:
    fig = Figure(figsize=(width, max(2.8, height * rows)), dpi=DPI, layout='constrained')
    FigureCanvasAgg(fig)
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False).ravel())
    return fig, axes


def _title(c: ChannelResult) -> str:
    if c.report is None:
        return f'{c.name}: not tested ({c.reason})'
    r = c.report
    return (
        f'{c.name}: {"white" if r.white else "NOT white"}  (N {r.n}, run p {r.run.p_value_exact:.3g}, '
        f'Q({r.m}) p {r.box_pierce.p_value:.3g})'
    )


def residual_figure(result: ValidationResult, model: str) -> Figure:
    """Whitened residual w_k of every channel against time, with ±z_{1-α/2}."""
    chans = result.model_channels(model)
    fig, axes = _figure(len(chans))
    level = chans[0].level if chans else result.level
    z = stats.norm.ppf(1 - level / 2)
    for ax, c in zip(axes, chans):
        ax.plot(c.t, c.residual, '.', ms=2.5, color='tab:blue')
        for b in (-z, z):
            ax.axhline(b, color='tab:red', lw=0.8, ls='--')
        ax.axhline(0.0, color='k', lw=0.6)
        ax.set_title(_title(c), fontsize=9)
        ax.set_ylabel('whitened innovation')
    axes[-1].set_xlabel('time since first measurement [s]')
    fig.suptitle(f'{model}: residuals (band ±{z:.2f})', fontsize=11)
    return fig


def normal_figure(result: ValidationResult, model: str) -> Figure:
    """Normal probability plot per channel: e_(i) against Φ^{-1} quantiles, fit and identity lines."""
    chans = result.model_channels(model)
    fig, axes = _figure(1, len(chans), width=4.5 * len(chans), height=4.0)
    for ax, c in zip(axes, chans):
        ax.set_title(c.name, fontsize=9)
        if c.report is None:
            ax.text(
                0.5, 0.5, c.reason, ha='center', va='center', transform=ax.transAxes, fontsize=8
            )
            continue
        nr = c.report.normality
        q = nr.theoretical_quantiles
        ax.plot(q, nr.ordered_values, '.', ms=3, color='tab:blue', label='ordered residuals')
        ax.plot(
            q,
            nr.intercept + nr.slope * q,
            color='tab:orange',
            lw=1,
            label=f'fit, slope {nr.slope:.2f}',
        )
        ax.plot(q, q, color='k', lw=0.8, ls=':', label='N(0, 1)')
        ax.set_xlabel('standard normal quantile')
        ax.set_ylabel('ordered residual')
        ax.legend(fontsize=7, loc='upper left')
        ax.set_title(
            f'{c.name}: normality p {nr.p_value:.3g}, {nr.n_outliers} outliers', fontsize=9
        )
    fig.suptitle(f'{model}: normal probability plot', fontsize=11)
    return fig


def acf_figure(result: ValidationResult, model: str) -> Figure:
    """ρ̂(k), k = 1..m, with the ±z/√N limits; lags outside the limits in red."""
    chans = result.model_channels(model)
    fig, axes = _figure(len(chans))
    for ax, c in zip(axes, chans):
        ax.set_title(_title(c), fontsize=9)
        if c.report is None:
            continue
        a = c.report.acf
        k, rho = a.lags[1:], a.rho[1:]
        colours = np.where(np.abs(rho) > a.limit, 'tab:red', 'tab:blue')
        ax.vlines(k, 0.0, rho, colors=colours, lw=2)
        ax.scatter(k, rho, c=colours, s=10, zorder=3)
        for b in (-a.limit, a.limit):
            ax.axhline(b, color='tab:red', lw=0.8, ls='--')
        ax.axhline(0.0, color='k', lw=0.6)
        ax.set_xlim(0.5, k[-1] + 0.5)
        ax.set_ylabel('autocorrelation')
    axes[-1].set_xlabel('lag k')
    level = chans[0].level if chans else result.level
    fig.suptitle(f'{model}: ACF with {100 * (1 - level):.3g}% limits', fontsize=11)
    return fig


def truth_legs(t: np.ndarray, names: list[str]) -> list[tuple[str, float, float]]:
    """Runs of equal true-model names as (name, start, end); a leg ends where the next begins."""
    legs: list[tuple[str, float, float]] = []
    for i, name in enumerate(names):
        if legs and legs[-1][0] == name:
            legs[-1] = (name, legs[-1][1], float(t[i]))
        else:
            if legs:
                legs[-1] = (legs[-1][0], legs[-1][1], float(t[i]))
            legs.append((name, float(t[i]), float(t[i])))
    return legs


def probability_figure(
    result: ValidationResult, smoothed: tuple[np.ndarray, np.ndarray] | None = None
) -> Figure:
    """p(m^j | Y_k) of every model against time; the true model as a coloured strip when known; with
    ``smoothed`` (times, (N, J)) also the smoothed p(m^j | Y_N), dashed in the same colours."""
    fig = Figure(figsize=(9.0, 3.6), dpi=DPI, layout='constrained')
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    colours = {m: f'C{i}' for i, m in enumerate(result.all_models)}
    for j, m in enumerate(result.all_models):
        ax.plot(result.prob_t, result.probabilities[:, j], lw=1.2, color=colours[m], label=m)
        if smoothed is not None:
            ax.plot(
                smoothed[0],
                smoothed[1][:, j],
                lw=1.2,
                ls='--',
                color=colours[m],
                label=f'{m} smoothed',
            )
    if result.truth is not None and result.truth[0].size:
        for name, t0, t1 in truth_legs(*result.truth):
            ax.axvspan(
                t0, t1, ymin=1.01, ymax=1.06, color=colours.get(name, 'grey'), clip_on=False, lw=0
            )
        ax.text(
            1.0, 1.07, 'true model', transform=ax.transAxes, ha='right', va='bottom', fontsize=8
        )
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel('time since first measurement [s]')
    ax.set_ylabel('model probability')
    ax.legend(fontsize=8, loc='center right')
    ax.set_title(
        f'model probabilities ({result.mode}'
        + ('; solid filtered, dashed smoothed)' if smoothed is not None else ')'),
        fontsize=10,
        pad=18,
    )
    return fig


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, format='png')
    return path


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return f'{v:.3g}'
    if isinstance(v, list):
        return ', '.join(map(str, v)) if v else '-'
    return html.escape('' if v is None else str(v))


_COLUMNS = [
    ('channel', 'channel'),
    ('n', 'N'),
    ('sign_changes', 'sign changes'),
    ('expected_sign_changes', 'expected'),
    ('run_p', 'run p'),
    ('portmanteau_q', 'Q(m)'),
    ('lags', 'm'),
    ('portmanteau_p', 'Box-Pierce p'),
    ('ljung_box_p', 'Ljung-Box p'),
    ('lags_outside', 'lags outside'),
    ('normality_p', 'normality p'),
    ('white', 'verdict'),
]


def _model_html(result: ValidationResult, model: str, images: list[str]) -> str:
    v = result.verdict(model)
    word = {True: 'white', False: 'NOT white: rejected', None: 'not tested'}[v]
    rows = []
    for c in result.model_channels(model):
        row = c.row()
        if c.report is None:
            rows.append(
                f'<tr><td>{_fmt(c.name)}</td><td>{row["n"]}</td>'
                f'<td colspan="{len(_COLUMNS) - 2}">not tested: {_fmt(c.reason)}</td></tr>'
            )
            continue
        cells = []
        for key, _ in _COLUMNS:
            val = row[key]
            if key == 'white':
                cells.append(
                    f'<td class="{"ok" if val else "bad"}">{"white" if val else "not white"}</td>'
                )
            else:
                cells.append(f'<td>{_fmt(val)}</td>')
        rows.append('<tr>' + ''.join(cells) + '</tr>')
    nis = []
    for n in (x for x in result.nis if x.model == model):
        if n.test is None:
            nis.append(f'<li>{_fmt(n.measurement)}: {_fmt(n.reason)}</li>')
            continue
        t = n.test
        nis.append(
            f'<li>NIS {_fmt(n.measurement)}: N {t.n}, m {t.m}, mean {t.mean:.3f}, '
            f'{100 * t.level:.0f}% interval [{t.lower:.3f}, {t.upper:.3f}] '
            f'<b class="{"ok" if t.inside else "bad"}">{"inside" if t.inside else "outside"}</b>, '
            f'p {t.p_value:.3g}</li>'
        )
    head = ''.join(f'<th>{h}</th>' for _, h in _COLUMNS)
    imgs = ''.join(f'<p><img src="{html.escape(i)}" alt="{html.escape(i)}"></p>' for i in images)
    return (
        f'<h2 id="{html.escape(safe_name(model))}">{html.escape(model)}: '
        f'<span class="{"ok" if v else "bad"}">{word}</span></h2>\n'
        f'<table><tr>{head}</tr>{"".join(rows)}</table>\n<ul>{"".join(nis)}</ul>\n{imgs}\n'
    )


def write_report(
    result: ValidationResult,
    directory: str | Path,
    smoothed: tuple[np.ndarray, np.ndarray] | None = None,
) -> Path:
    """Write the figures and ``index.html`` into ``directory``; returns the index path.  ``smoothed``
    (times, (N, J)): the smoothed probabilities, drawn in the probability figure too."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    _save(probability_figure(result, smoothed), out / 'probabilities.png')
    sections = []
    for model in result.models:
        base = safe_name(model)
        images = []
        for kind, make in (
            ('residuals', residual_figure),
            ('normal', normal_figure),
            ('acf', acf_figure),
        ):
            name = f'{base}_{kind}.png'
            _save(make(result, model), out / name)
            images.append(name)
        sections.append(_model_html(result, model, images))
    sel = result.selection
    summary = ''.join(
        f'<li><a href="#{html.escape(safe_name(m))}">{html.escape(m)}</a>: '
        f'{ {True: "white", False: "rejected", None: "not tested"}[result.verdict(m)] }</li>'
        for m in result.models
    )
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>mm_estimator validation: {html.escape(result.bag)}</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:auto}} table{{border-collapse:collapse}}
td,th{{border:1px solid #bbb;padding:2px 6px;text-align:right}} .ok{{color:#070}} .bad{{color:#b00}}
img{{max-width:100%}}</style></head><body>
<h1>Model validation</h1>
<p>bag <code>{html.escape(result.bag)}</code>, mode {html.escape(result.mode)}, level {result.level:g}
{'(Bonferroni: each test at level / (3 channels))' if result.bonferroni else ''}, lags {result.lags or 'default'}</p>
<p>selection: <code>{html.escape(json.dumps(sel.to_dict()))}</code></p>
<p>A model is rejected when the whitened innovations of any channel are not white: run test,
Box-Pierce or Ljung-Box p below the level.</p>
<ul>{summary}</ul>
<p><img src="probabilities.png" alt="probabilities.png"></p>
{''.join(sections)}
</body></html>
"""
    index = out / 'index.html'
    index.write_text(page)
    return index
