"""Batch runs: replay, validate or fit over many bags (and sweep points) on Dask distributed.

One *task* is one bag with one parameter set (the bag's parameters file, possibly with a sweep point
applied) and one command.  :func:`run_task` runs it on a Dask worker through the command's public
function (:func:`~mm_estimator.offline.replay.replay`, :func:`~mm_estimator.offline.validate.validate_bag`,
:func:`~mm_estimator.offline.fit.fit_bag`) and returns its *row*: the command's summary numbers,
flattened to columns, plus ``status``, ``error``, ``wall_time_s`` and ``output``.  It never raises for a
bad bag or bad parameters: the row says why, and the other tasks go on.

:func:`run_batch` submits the tasks to a :class:`distributed.Client` (a ``LocalCluster`` or an
existing scheduler), gathers the rows with ``as_completed`` as they finish, persists each row at once
(``<results>/runs/<key>/row.json``, so an interrupted run keeps its finished rows and ``resume`` skips
them) and writes the table (``<results>/<command>.parquet`` and ``.csv``, each under a temporary name
and then moved into place).  A worker that dies while running a task (killed, out of memory) is
Dask's business: the scheduler reschedules the task on another worker, and after
``distributed.scheduler.allowed-failures`` deaths (1 for the clusters made here: one retry) the
future raises ``KilledWorker``, which becomes the task's row with status ``worker_died``.

What a worker writes itself (so it must be on storage shared with the client when workers run on
other machines): replay's output bag and validate's report, under ``<results>/runs/<key>/``.
Everything else travels back in the row and is written by the client.
"""

from __future__ import annotations

import bisect
import contextlib
import hashlib
import inspect
import json
import logging
import math
import os
import re
import shlex
import shutil
import signal
import socket
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import dask
import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import yaml
from distributed import Client, Future, LocalCluster, Worker, as_completed
from distributed.client import FutureCancelledError
from distributed.scheduler import KilledWorker
from tqdm import tqdm

from mm_estimator.config.params import (
    Config,
    ConfigError,
    load_params_file,
    parse_config,
    write_params_file,
)
from mm_estimator.estimator.streams import Processed
from mm_estimator.io.bagio import BagError
from mm_estimator.offline.fit import FitError, fit_bag, fitted_parameters
from mm_estimator.offline.replay import replay
from mm_estimator.offline.report import write_report
from mm_estimator.offline.validate import (
    TRUTH_TOPIC,
    Selection,
    ValidationError,
    read_truth,
    truth_labels,
    validate_bag,
)

COMMANDS = ('replay', 'validate', 'fit')
BAG_SUFFIXES = ('.mcap', '.db3', '.bag')
RUNS = 'runs'
ROW_FILE = 'row.json'
SUMMARY_FILES = {'replay': 'summary.json', 'validate': 'validation.json', 'fit': 'fit.json'}
STATUS_OK = 'ok'
TMP_PREFIX = '.tmp-'

# ----------------------------------------------------------------------------- inputs


class BatchError(ValueError):
    """A batch that cannot be started as asked (no bags, a bag without parameters, a bad sweep)."""


@dataclass(frozen=True)
class BagInput:
    """One bag and the parameters file it runs with."""

    bag: Path
    params: Path


def is_bag(path: Path) -> bool:
    """A rosbag2 directory (metadata.yaml) or a bag file (.mcap, .db3, .bag)."""
    if path.is_dir():
        return (path / 'metadata.yaml').is_file()
    return path.suffix in BAG_SUFFIXES


def find_bags(directory: Path) -> list[Path]:
    """The bags under ``directory``, sorted: rosbag2 directories (also through symbolic links; not
    searched further) and bag files."""
    found: list[Path] = []
    for root, dirs, files in os.walk(directory):
        here = Path(root)
        bag_dirs = {d for d in dirs if (here / d / 'metadata.yaml').is_file()}
        found.extend(here / d for d in bag_dirs)
        dirs[:] = sorted(d for d in dirs if d not in bag_dirs)
        found.extend(here / f for f in files if Path(f).suffix in BAG_SUFFIXES)
    return sorted(found)


def read_manifest(path: Path) -> list[tuple[Path, Path | None]]:
    """Manifest lines ``BAG [PARAMS]`` (shell quoting; ``#`` comments); paths relative to the file."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise BatchError(f'manifest {path} cannot be read: {exc}') from exc
    entries: list[tuple[Path, Path | None]] = []
    for number, line in enumerate(text.splitlines(), 1):
        try:
            words = shlex.split(line, comments=True)
        except ValueError as exc:
            raise BatchError(f'manifest {path} line {number}: {exc}') from exc
        if not words:
            continue
        if len(words) > 2:
            raise BatchError(
                f'manifest {path} line {number}: expected "BAG [PARAMS]", got {len(words)} fields'
            )
        bag = path.parent / words[0]
        params = path.parent / words[1] if len(words) == 2 else None
        entries.append((bag, params))
    return entries


def collect_inputs(
    bags: Sequence[Path], manifest: Path | None, params: Path | None
) -> list[BagInput]:
    """Bags from the arguments (a directory that is not a bag is searched) and the manifest, each with
    its parameters file (the manifest's, else ``params``); duplicates dropped, order kept."""
    entries: list[tuple[Path, Path | None]] = []
    for bag in bags:
        if bag.is_dir() and not is_bag(bag):
            found = find_bags(bag)
            if not found:
                raise BatchError(
                    f'directory {bag} holds no bag (rosbag2 directory, .mcap, .db3, .bag)'
                )
            entries.extend((b, None) for b in found)
        else:
            entries.append((bag, None))
    if manifest is not None:
        entries.extend(read_manifest(manifest))
    if not entries:
        raise BatchError('no bags: give BAG arguments, a directory of bags or --manifest FILE')
    out: list[BagInput] = []
    seen: set[tuple[Path, Path]] = set()
    for bag, own in entries:
        chosen = own or params
        if chosen is None:
            raise BatchError(f'bag {bag} has no parameters file: give --params FILE')
        item = BagInput(bag.absolute(), chosen.absolute())
        if (item.bag, item.params) not in seen:
            seen.add((item.bag, item.params))
            out.append(item)
    return out


# ----------------------------------------------------------------------------- sweeps


def parse_sweep(specs: Sequence[str]) -> list[tuple[str, list[Any]]]:
    """``NAME=V1,V2,...`` (repeatable) -> [(name, values)]; values are read as YAML scalars."""
    axes: list[tuple[str, list[Any]]] = []
    for spec in specs:
        name, sep, values = spec.partition('=')
        name = name.strip()
        if not sep or not name or not values.strip():
            raise BatchError(f'--sweep takes NAME=V1,V2,..., got {spec!r}')
        if any(name == n for n, _ in axes):
            raise BatchError(f'--sweep {name} is given twice')
        parsed: list[Any] = []
        for token in values.split(','):
            value = yaml.safe_load(token.strip())
            if not isinstance(value, (int, float, str, bool)):
                raise BatchError(f'--sweep {name}: {token!r} is not a scalar value')
            if (type(value), value) not in [(type(v), v) for v in parsed]:  # given twice: once
                parsed.append(value)
        axes.append((name, parsed))
    return axes


def sweep_points(axes: Sequence[tuple[str, Sequence[Any]]]) -> list[dict[str, Any]]:
    """The cartesian product of the sweep axes, the last axis fastest; [{}] without a sweep."""
    points: list[dict[str, Any]] = [{}]
    for name, values in axes:
        points = [{**p, name: v} for p in points for v in values]
    return points


def apply_point(flat: Mapping[str, Any], point: Mapping[str, Any]) -> dict[str, Any]:
    """The flat parameters with the sweep point set (an int given for a float parameter is a float)."""
    out = dict(flat)
    for name, value in point.items():
        old = out.get(name)
        if isinstance(old, (list, tuple)):
            raise ConfigError(
                f'--sweep {name}: the parameter is a list, only scalars can be swept'
            )
        if isinstance(old, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        out[name] = value
    return out


# ----------------------------------------------------------------------------- tasks


@dataclass(frozen=True)
class Task:
    """One bag x one parameter set x one command: what a worker needs (picklable, no open files)."""

    key: str
    index: int
    command: str
    bag: str
    params_file: str
    flat: dict[str, Any]
    point: dict[str, Any]
    options: dict[str, Any]
    run_dir: str


def _key(command: str, bag: Path, flat: Mapping[str, Any], options: Mapping[str, Any]) -> str:
    """``<bag name>-<hash>``: the hash covers the command, the bag path, the parameters and options."""
    text = json.dumps(
        {'command': command, 'bag': str(bag), 'params': flat, 'options': options},
        sort_keys=True,
        default=str,
    )
    digest = hashlib.sha1(text.encode()).hexdigest()[:12]
    stem = re.sub(r'[^A-Za-z0-9_.-]+', '_', bag.name or 'bag')
    return f'{stem}-{digest}'


def make_tasks(
    command: str,
    inputs: Sequence[BagInput],
    results: Path,
    options: Mapping[str, Any] | None = None,
    sweep: Sequence[tuple[str, Sequence[Any]]] = (),
) -> list[Task]:
    """One task per bag and sweep point.  Every parameters file and sweep point is parsed here, so a
    bad file or a misspelt sweep name stops the batch before anything runs (ConfigError)."""
    if command not in COMMANDS:
        raise BatchError(f'unknown command {command!r}; one of {", ".join(COMMANDS)}')
    options = dict(options or {})
    files: dict[Path, dict[str, Any]] = {}
    checked: set[tuple[Path, str]] = set()
    tasks: list[Task] = []
    for item in inputs:
        if item.params not in files:
            files[item.params] = load_params_file(item.params)
        for point in sweep_points(sweep):
            flat = apply_point(files[item.params], point)
            mark = (item.params, json.dumps(point, sort_keys=True))
            if mark not in checked:
                try:
                    parse_config(flat)
                except ConfigError as exc:
                    where = f' with --sweep {point}' if point else ''
                    raise ConfigError(f'{item.params}{where}: {exc}') from exc
                checked.add(mark)
            key = _key(command, item.bag, flat, options)
            tasks.append(
                Task(
                    key,
                    len(tasks),
                    command,
                    str(item.bag),
                    str(item.params),
                    flat,
                    point,
                    options,
                    str(results / RUNS / key),
                )
            )
    return tasks


# ----------------------------------------------------------------------------- criteria


class BankLikelihood:
    """The bank's predictive log-likelihood, log p(y_k | Y_{k-1}) = log Σ_j c̄_j p(ỹ_k | m^j), summed
    over the updated measurements (an ``on_step`` callback of replay).

    c̄ are the model probabilities before the step: the previous posterior (static, floored), or
    c̄_j = Σ_i M_ij μ_i (imm).  Its mean over the measurements is the sweep's criterion: the lecture's
    prediction-error likelihood L(θ) of the whole bank, per measurement."""

    def __init__(self, cfg: Config):
        self.prior: list[float] = [float(v) for v in cfg.priors]
        self.M = cfg.transition_matrix if cfg.mode == 'imm' else None
        self.total = 0.0
        self.count = 0
        self.per_model = [0.0] * len(cfg.models)

    def __call__(self, p: Processed) -> None:
        # J Python floats: cheaper than numpy's per-call overhead for the J of a robot (as the bank)
        ll = p.step.log_likelihood
        if p.status == 'updated' and ll is not None:
            c = self.prior if self.M is None else (self.M.T @ np.asarray(self.prior)).tolist()
            lls = ll.tolist()
            terms = [a + math.log(b) for a, b in zip(lls, c) if b > 0.0 and math.isfinite(a)]
            if terms:
                top = max(terms)
                self.total += top + math.log(math.fsum(math.exp(t - top) for t in terms))
                self.count += 1
                for j, a in enumerate(lls):
                    if math.isfinite(a):
                        self.per_model[j] += a
        self.prior = p.probabilities.tolist()

    @property
    def mean(self) -> float | None:
        return self.total / self.count if self.count else None


def truth_share(
    bag: str | Path,
    models: Sequence[str],
    stamps_ns: np.ndarray,
    probabilities: np.ndarray,
    truth: tuple[np.ndarray, list[str]] | None = None,
    topic: str = TRUTH_TOPIC,
) -> tuple[float | None, int]:
    """Share of the steps, among those whose true model (``/ground_truth/model``) is one of ``models``,
    where the most probable model is the true one; (None, 0) when the bag has no truth."""
    if truth is None:
        try:
            truth = read_truth(bag, topic)
        except ValidationError:
            return None, 0
    if truth is None or not len(stamps_ns):
        return None, 0
    labels, _ = truth_labels(np.asarray(stamps_ns, dtype=np.int64), truth)
    index = {m: j for j, m in enumerate(models)}
    known = np.array([label in index for label in labels], dtype=bool)
    if not known.any():
        return None, 0
    true_j = np.array([index.get(label, -1) for label in labels])
    best = np.argmax(probabilities, axis=1)
    return float(np.mean(best[known] == true_j[known])), int(known.sum())


# ----------------------------------------------------------------------------- the task


def _finite(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _replace_dir(tmp: Path, final: Path) -> None:
    """Move a finished output from its temporary name into place (a previous one of ours replaced)."""
    if final.is_dir():
        shutil.rmtree(final)
    elif final.exists():
        final.unlink()
    os.replace(tmp, final)


def _clear_own_temporaries(run_dir: Path) -> None:
    """Temporary outputs left in this task's run directory by an attempt on a worker that died."""
    if run_dir.is_dir():
        for p in run_dir.iterdir():
            if p.name.startswith(TMP_PREFIX):
                shutil.rmtree(p) if p.is_dir() else p.unlink()


def _replay_columns(summary: Mapping[str, Any]) -> dict[str, Any]:
    row: dict[str, Any] = {}
    models = summary['models']
    for key, column in (
        ('final_probabilities', 'final_probability'),
        ('most_probable_share', 'most_probable_share'),
        ('mean_nis', 'mean_nis'),
    ):
        for m, v in zip(models, summary[key]):
            row[f'{column}.{m}'] = _finite(v)
    lo, hi = summary['mean_nis_interval_95']
    row['mean_nis_lo'], row['mean_nis_hi'] = _finite(lo), _finite(hi)
    for key in ('processed', 'rejected', 'corrupt_messages'):
        row[key] = summary[key]
    row['rejected_by_reason'] = json.dumps(summary['rejected_by_reason'], sort_keys=True)
    for label, v in summary.get('parameters', {}).items():
        row[f'parameter.{label}'] = _finite(v['estimate'])
        row[f'parameter_std.{label}'] = _finite(v['std'])
    return row


class TruthShare:
    """Counts, step by step (an ``on_step`` callback), how often the most probable model is the true one
    (the latest ``/ground_truth/model`` sample at or before the step's stamp, as
    :func:`~mm_estimator.offline.validate.truth_labels`), over the steps whose true model is one of
    ``models``: no per-step array is kept."""

    def __init__(self, truth: tuple[np.ndarray, list[str]], models: Sequence[str]):
        self.t = [int(v) for v in truth[0]]
        index = {m: j for j, m in enumerate(models)}
        self.true_j = [index.get(name, -1) for name in truth[1]]
        self.hits = 0
        self.steps = 0

    def __call__(self, p: Processed) -> None:
        k = bisect.bisect_right(self.t, p.stamp_ns) - 1
        if k >= 0 and self.true_j[k] >= 0:
            self.steps += 1
            self.hits += int(np.argmax(p.probabilities)) == self.true_j[k]

    @property
    def share(self) -> float | None:
        return self.hits / self.steps if self.steps else None


STREAMING = 'keep' in inspect.signature(replay).parameters
"""replay(keep=False), the streaming replay (compiled hot path issue), keeps no per-step arrays: the
memory of a task is then independent of the bag's length.  The batch needs none of them."""


def _run_replay(task: Task, cfg: Config, run_dir: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    lik = BankLikelihood(cfg)
    truth: TruthShare | None = None
    if task.options.get('truth', True):  # a second open of the bag, for its truth topic only
        try:
            known = read_truth(task.bag)
        except ValidationError:  # a truth topic of another type: no truth share
            known = None
        truth = None if known is None else TruthShare(known, cfg.model_names)

    def on_step(p: Processed) -> None:
        lik(p)
        if truth is not None:
            truth(p)

    output: Path | None = None
    tmp: Path | None = None
    if task.options.get('write_bags'):
        run_dir.mkdir(parents=True, exist_ok=True)
        tmp = run_dir / f'{TMP_PREFIX}output-{uuid.uuid4().hex[:8]}'
        output = run_dir / 'output'
    streaming: dict[str, Any] = {'keep': False} if STREAMING else {}
    try:
        result = replay(task.bag, cfg, tmp, on_step=on_step, **streaming)
        if tmp is not None and output is not None:
            _replace_dir(tmp, output)
    finally:
        if tmp is not None and tmp.exists():
            shutil.rmtree(tmp) if tmp.is_dir() else tmp.unlink()
    summary = result.summary()
    row = _replay_columns(summary)
    row['mean_log_likelihood'] = lik.mean
    row['log_likelihood_steps'] = lik.count
    for m, v in zip(cfg.model_names, lik.per_model):
        row[f'mean_log_likelihood.{m}'] = float(v) / lik.count if lik.count else None
    if task.options.get('truth', True):
        row['truth_share'] = None if truth is None else truth.share
        row['truth_steps'] = 0 if truth is None else truth.steps
    if output is not None:
        row['output'] = str(output)
    return row, summary


def _run_validate(task: Task, cfg: Config, run_dir: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    o = task.options
    sel = Selection(
        tuple(o.get('when') or ()),
        float(o.get('settle') or 0.0),
        o.get('start'),
        o.get('end'),
        o.get('truth_topic') or TRUTH_TOPIC,
    )
    result = validate_bag(
        task.bag,
        cfg,
        o.get('models'),
        float(o.get('level', 0.05)),
        o.get('lags'),
        sel,
        bool(o.get('bonferroni', False)),
    )
    row: dict[str, Any] = {}
    for m in result.models:
        row[f'white.{m}'] = result.verdict(m)
    for c in result.channels:
        r = c.row()
        for k in ('run_p', 'portmanteau_p', 'ljung_box_p'):
            row[f'{k}.{c.model}.{c.name}'] = _finite(r.get(k))
    for nis in result.nis:
        d = nis.to_dict()
        row[f'mean_nis.{nis.model}.{nis.measurement}'] = _finite(d.get('mean'))
    row['processed'] = len(result.prob_t)
    if result.truth is not None:
        t_ns = np.round(np.asarray(result.prob_t) * 1e9).astype(np.int64)
        truth = (np.round(np.asarray(result.truth[0]) * 1e9).astype(np.int64), result.truth[1])
        share, n = truth_share(task.bag, result.all_models, t_ns, result.probabilities, truth)
    else:
        share, n = None, 0
    row['truth_share'], row['truth_steps'] = share, n
    if o.get('report'):
        run_dir.mkdir(parents=True, exist_ok=True)
        tmp = run_dir / f'{TMP_PREFIX}report-{uuid.uuid4().hex[:8]}'
        try:
            write_report(result, tmp)
            _replace_dir(tmp, run_dir / 'report')
        finally:
            if tmp.exists():
                shutil.rmtree(tmp)
        row['output'] = str(run_dir / 'report' / 'index.html')
    return row, result.to_dict()


def _run_fit(task: Task, cfg: Config, run_dir: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    o = task.options
    result = fit_bag(
        task.bag,
        cfg,
        o['estimate'],
        o.get('model'),
        positive=o.get('positive'),
        bounds={k: tuple(v) for k, v in (o.get('bounds') or {}).items()},
        compare=o.get('compare'),
        method=o.get('method', 'L-BFGS-B'),
    )
    d = result.to_dict()
    row: dict[str, Any] = {'model': result.model}
    for name, v, se in zip(result.names, d['values'], d['std_errors']):
        row[f'estimate.{name}'] = v
        row[f'std_error.{name}'] = se
    for k in ('log_likelihood', 'aic', 'bic', 'n', 'iterations', 'converged'):
        row[k] = d[k]
    row['mean_log_likelihood'] = d['log_likelihood'] / result.n if result.n else None
    row['fit_message'] = result.message
    if result.comparison is not None:
        c = result.comparison.to_dict()
        row['lr'], row['lr_p'] = _finite(c.get('lr')), _finite(c.get('p_value'))
    d['fitted_parameters'] = fitted_parameters(cfg, result)
    return row, d


RUNNERS: dict[str, Callable[[Task, Config, Path], tuple[dict[str, Any], dict[str, Any]]]] = {
    'replay': _run_replay,
    'validate': _run_validate,
    'fit': _run_fit,
}


def base_row(task: Task) -> dict[str, Any]:
    """The columns every row has, before the command's own."""
    row: dict[str, Any] = {
        'key': task.key,
        'command': task.command,
        'bag': task.bag,
        'params': task.params_file,
    }
    for name, value in task.point.items():
        row[f'sweep.{name}'] = value
    row.update(status='', error='', wall_time_s=None, output=task.run_dir, worker='')
    return row


def run_task(task: Task) -> dict[str, Any]:
    """Run one task (on a worker); its row and the command's full summary (``row['_summary']``).

    Never raises for a bad bag, bad parameters or a failing command: status ``bad_bag``,
    ``bad_parameters`` or ``error`` with the message."""
    start = time.perf_counter()
    row = base_row(task)
    row['worker'] = f'{socket.gethostname()}:{os.getpid()}'
    run_dir = Path(task.run_dir)
    try:
        _clear_own_temporaries(run_dir)
        cfg = parse_config(task.flat)
        columns, summary = RUNNERS[task.command](task, cfg, run_dir)
        row.update(columns)
        row['status'] = STATUS_OK
        row['_summary'] = summary
    except ConfigError as exc:
        row.update(status='bad_parameters', error=str(exc))
    except BagError as exc:
        row.update(status='bad_bag', error=str(exc))
    except (ValidationError, FitError) as exc:
        row.update(status='error', error=str(exc))
    except Exception as exc:  # one bad bag fails alone: whatever it raised is its row's error
        row.update(status='error', error=f'{type(exc).__name__}: {exc}')
    row['wall_time_s'] = time.perf_counter() - start
    return row


# ----------------------------------------------------------------------------- persistence


def _write_atomic(path: Path, write: Callable[[Path], object]) -> None:
    """Write through ``write(tmp)`` to a temporary name beside ``path``, then move it into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f'{TMP_PREFIX}{path.name}-{os.getpid()}-{uuid.uuid4().hex[:8]}')
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_json(path: Path, data: Any) -> None:
    _write_atomic(path, lambda tmp: tmp.write_text(json.dumps(data, indent=2) + '\n'))


def save_row(task: Task, row: Mapping[str, Any]) -> None:
    """The command's summary (what the serial command's --summary / --json writes), the fitted
    parameters file of a fit, then the row itself (last: its presence means the task is done)."""
    run_dir = Path(task.run_dir)
    summary = row.get('_summary')
    if summary is not None:
        summary = dict(summary)
        fitted = summary.pop('fitted_parameters', None)
        write_json(run_dir / SUMMARY_FILES[task.command], summary)
        if fitted is not None:
            _write_atomic(run_dir / 'fitted.yaml', lambda tmp: write_params_file(tmp, fitted))
    write_json(run_dir / ROW_FILE, {k: v for k, v in row.items() if k != '_summary'})


def load_row(task: Task) -> dict[str, Any] | None:
    """The persisted row of a finished task, or None."""
    path = Path(task.run_dir) / ROW_FILE
    try:
        row = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return row if isinstance(row, dict) and row.get('key') == task.key else None


def _column_type(values: list[Any]) -> pa.DataType:
    present = [v for v in values if v is not None]
    if present and all(isinstance(v, bool) for v in present):
        return pa.bool_()
    if present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        return pa.int64()
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
        return pa.float64()
    return pa.string()


def rows_table(rows: Sequence[Mapping[str, Any]]) -> pa.Table:
    """One column per key of any row (first-seen order), typed from its values (null where absent)."""
    names: list[str] = []
    for row in rows:
        names.extend(k for k in row if k not in names and not k.startswith('_'))
    arrays = []
    for name in names:
        values = [row.get(name) for row in rows]
        kind = _column_type(values)
        if kind == pa.string():
            values = [
                None if v is None else v if isinstance(v, str) else json.dumps(v) for v in values
            ]
        elif kind == pa.float64():
            values = [None if v is None else float(v) for v in values]
        arrays.append(pa.array(values, type=kind))
    return pa.table(arrays, names=names)


def write_table(results: Path, name: str, rows: Sequence[Mapping[str, Any]]) -> list[Path]:
    """``<results>/<name>.parquet`` and ``.csv``, each written under a temporary name, then moved."""
    table = rows_table(rows)
    parquet, csv = results / f'{name}.parquet', results / f'{name}.csv'
    _write_atomic(parquet, lambda tmp: pq.write_table(table, tmp))
    _write_atomic(csv, lambda tmp: pacsv.write_csv(table, tmp))
    return [parquet, csv]


# ----------------------------------------------------------------------------- the cluster

ALLOWED_FAILURES = 1
"""Deaths of a worker running a task before the task is reported (KilledWorker): one retry."""


def dask_setup(worker: Worker) -> None:
    """Preload of the local cluster's worker processes (run by Dask at each worker start, restarts
    included): Ctrl-C is the client's to handle, so a worker ignores SIGINT (the terminal sends it to
    the whole process group) and is stopped by the client closing the cluster."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


@contextlib.contextmanager
def open_client(
    scheduler: str | None = None,
    workers: int | None = None,
    memory_limit: str | float | None = 'auto',
    host: str = '127.0.0.1',
) -> Iterator[Client]:
    """A Client of the scheduler at ``scheduler`` (``tcp://HOST:8786``), or of a LocalCluster of
    ``workers`` single-threaded worker processes (default: one per core) on ``host``, no dashboard.

    The local scheduler retries a task whose worker died once (``allowed-failures``); a worker over
    ``memory_limit`` (per worker; ``'auto'``: the machine's memory / workers) is restarted by its
    nanny, which counts as a death.  An existing scheduler uses its own configuration."""
    if scheduler:
        with Client(scheduler) as client:
            yield client
        return
    n = workers or os.cpu_count() or 1
    settings = {
        'distributed.scheduler.allowed-failures': ALLOWED_FAILURES,
        # the statistical profiler samples the task's thread every 10 ms: not wanted per bag
        'distributed.worker.profile.enabled': False,
    }
    with dask.config.set(settings):
        with (
            LocalCluster(
                n_workers=n,
                threads_per_worker=1,
                processes=True,
                host=host,
                scheduler_port=0,
                dashboard_address=None,
                # no dashboard; the scheduler's small HTTP server (health, metrics) on a free port
                scheduler_kwargs={'dashboard_address': f'{host}:0'},
                silence_logs=logging.ERROR,
                memory_limit=memory_limit,
                preload=[__name__],
            ) as cluster,
            Client(cluster) as client,
        ):
            yield client


# ----------------------------------------------------------------------------- the batch


@dataclass
class BatchResult:
    """The rows in task order, what was computed or skipped, and whether the run was interrupted."""

    rows: list[dict[str, Any]]
    computed: int = 0
    skipped: int = 0
    failed: int = 0
    interrupted: bool = False
    files: list[Path] = field(default_factory=list)


def _died_row(task: Task, exc: BaseException) -> dict[str, Any]:
    row = base_row(task)
    if isinstance(exc, KilledWorker):
        row.update(status='worker_died', error=f'the worker running it died twice: {exc}')
    else:
        row.update(status='error', error=f'{type(exc).__name__}: {exc}')
    return row


def _completed(futures: Sequence[Future[Any]], stop: threading.Event) -> Iterator[Future[Any]]:
    """The futures as they finish, until all have or ``stop`` is set (looked at every 50 ms)."""
    pending = as_completed(futures)
    while not stop.is_set() and not pending.is_empty():
        batch = pending.next_batch(block=False)
        if not batch:
            stop.wait(0.05)
        yield from batch  # finished already: their rows are kept


def run_batch(
    client: Client,
    tasks: Sequence[Task],
    results: Path,
    resume: bool = False,
    progress: bool = True,
    on_row: Callable[[dict[str, Any]], None] | None = None,
    function: Callable[[Task], dict[str, Any]] = run_task,
) -> BatchResult:
    """Submit the tasks to ``client``; persist each row as it arrives; write the table at the end
    (also after Ctrl-C, with the finished rows: ``interrupted`` is then True)."""
    results.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any] | None] = [None] * len(tasks)
    out = BatchResult([])
    todo: list[Task] = []
    position = {id(task): i for i, task in enumerate(tasks)}
    for task in tasks:
        old = load_row(task) if resume else None
        if old is not None and old.get('status') == STATUS_OK:
            rows[position[id(task)]] = old
            out.skipped += 1
        else:
            todo.append(task)
    bar = tqdm(
        total=len(tasks),
        initial=out.skipped,
        desc=f'batch {tasks[0].command if tasks else ""}',
        unit='bag',
        file=sys.stderr,
        disable=not progress,
        dynamic_ncols=True,
    )
    futures: list[Future[dict[str, Any]]] = []
    stop = threading.Event()
    handler = None
    if threading.current_thread() is threading.main_thread():
        # Ctrl-C sets a flag that the loop below reads between rows: a KeyboardInterrupt raised
        # wherever the main thread is (inside Dask's client, which may catch it) could be lost
        handler = signal.signal(signal.SIGINT, lambda signum, frame: stop.set())
    try:
        futures = [client.submit(function, t, pure=False) for t in todo]
        by_future = {f.key: t for f, t in zip(futures, todo)}
        for fut in _completed(futures, stop):
            task = by_future[fut.key]
            try:
                row = fut.result()
            except (KilledWorker, FutureCancelledError, Exception) as exc:
                row = _died_row(task, exc)
            fut.release()
            save_row(task, row)
            row.pop('_summary', None)
            rows[position[id(task)]] = row
            out.computed += 1
            if row['status'] != STATUS_OK:
                out.failed += 1
            bar.update(1)
            bar.set_postfix(failed=out.failed, refresh=False)
            if on_row is not None:
                on_row(row)
        if stop.is_set():
            raise KeyboardInterrupt
    except KeyboardInterrupt:
        out.interrupted = True
        bar.leave = False  # the caller's one line says what happened
        client.cancel(futures, force=True)
    finally:
        if handler is not None:
            signal.signal(signal.SIGINT, handler)
        bar.close()
        out.rows = [r for r in rows if r is not None]
        out.failed = sum(1 for r in out.rows if r.get('status') != STATUS_OK)
        if out.rows or not out.interrupted:
            out.files = write_table(results, tasks[0].command if tasks else 'batch', out.rows)
    return out


def failure_lines(rows: Iterable[Mapping[str, Any]]) -> list[str]:
    """One line per failed row: the bag, its status and why."""
    return [
        f'{r["bag"]}{" " + json.dumps(_point(r)) if _point(r) else ""}: {r["status"]}: {r["error"]}'
        for r in rows
        if r.get('status') != STATUS_OK
    ]


def _point(row: Mapping[str, Any]) -> dict[str, Any]:
    return {k[len('sweep.') :]: v for k, v in row.items() if k.startswith('sweep.')}
