"""The fault campaign of issue 12, one case per finding: outputs never destroy anything, signals finalise the
output, hostile parameters files exit 2 with a message naming the parameter, numbers at the edges."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import pytest

from mm_estimator.cli.main import main as cli_main
from mm_estimator.config.params import (
    ConfigError,
    load_params_file,
    parse_config,
    write_params_file,
)

ROOT = Path(__file__).resolve().parents[1]
BAGS = ROOT / 'bags'
CONFIG = ROOT / 'config'


def changed(name: str, **changes: Any) -> dict[str, Any]:
    """The bundled parameters file ``name`` as a flat dict, with ``a__b=value`` changes (None removes)."""
    flat = copy.deepcopy(load_params_file(CONFIG / name))
    for key, value in changes.items():
        key = key.replace('__', '.')
        if value is None:
            flat.pop(key, None)
        else:
            flat[key] = value
    return flat


def one_line_error(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip()
    assert 'Traceback' not in err and len(err.splitlines()) == 1, err
    return err


# ----------------------------------------------------------------------------- matrix expressions


@pytest.mark.parametrize(
    ('changes', 'match'),
    [
        ({'parameter_values': [4.0, 0.0, 0.4]}, r"A\[2\] = '-k/m' .*m = 0\.0.*ZeroDivisionError"),
        ({'A': ['0', '1', 'exp(1000)', '-c/m']}, r"A\[2\] = 'exp\(1000\)' .*OverflowError"),
        ({'A': ['0', '1', 'k(1)', '-c/m']}, r"A\[2\] = 'k\(1\)' calls"),
        ({'A': ['0', '1', 'sqrt(-k)', '-c/m']}, r"A\[2\] = 'sqrt\(-k\)' .*math domain"),
        ({'A': ['0', '1', '(-k)**0.5', '-c/m']}, r"A\[2\] = '\(-k\)\*\*0\.5' is .*j\)"),
    ],
    ids=['zero-division', 'overflow', 'call-of-a-parameter', 'domain', 'complex'],
)
def test_expression_evaluation_errors_exit_2_naming_the_entry(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], changes: dict[str, Any], match: str
) -> None:
    flat = changed('damper.yaml', **{f'model__brand_a__{k}': v for k, v in changes.items()})
    with pytest.raises(ConfigError, match=r'model\.brand_a\.' + match):
        parse_config(flat)
    params = tmp_path / 'p.yaml'
    write_params_file(params, flat)
    assert cli_main(['replay', str(BAGS / 'damper'), '--params', str(params), '--quiet']) == 2
    assert 'model.brand_a.A[2]' in one_line_error(capsys)


@pytest.mark.parametrize(
    'entry',
    ['1e400', float('inf'), float('nan'), '1e300*1e300'],
    ids=['1e400', 'inf', 'nan', 'product'],
)
def test_non_finite_matrix_entries_are_refused_at_start_up(entry: Any) -> None:
    flat = changed('damper.yaml', model__brand_a__A=['0', '1', entry, '-c/m'])
    with pytest.raises(ConfigError, match=r'model\.brand_a\.A\[2\].*(finite|beyond)'):
        parse_config(flat)


@pytest.mark.parametrize(
    'entry', ['9**9**9', '9' * 400 + '**2', '(' * 300 + 'k' + ')' * 300, 'k' + '*k' * 400]
)
def test_expression_work_is_bounded(entry: str) -> None:
    flat = changed('damper.yaml', model__brand_a__A=['0', '1', entry, '-c/m'])
    # (on integers, 9**9**9 computes a number of 370 million digits: minutes of CPU, then memory)
    with pytest.raises(ConfigError, match=r'model\.brand_a\.A\[2\] = .*(Overflow|beyond|longer)'):
        parse_config(flat)
