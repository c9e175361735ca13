"""The layer contract (import-linter, contracts in pyproject.toml) holds, and it would catch a break."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINT_IMPORTS = Path(sys.executable).with_name('lint-imports')


def _lint(where: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(LINT_IMPORTS), '--config', str(where / 'pyproject.toml'), '--no-cache'],
        cwd=where,
        capture_output=True,
        text=True,
        timeout=300,
        env={'PYTHONPATH': str(where), 'PATH': '/usr/bin:/bin'},
    )


def _copy(tmp_path: Path) -> Path:
    shutil.copytree(
        ROOT / 'mm_estimator',
        tmp_path / 'mm_estimator',
        ignore=shutil.ignore_patterns('__pycache__'),
    )
    shutil.copy(ROOT / 'pyproject.toml', tmp_path / 'pyproject.toml')
    return tmp_path


def test_the_layer_contract_holds(tmp_path):
    r = _lint(_copy(tmp_path))
    assert r.returncode == 0, r.stdout + r.stderr
    assert 'broken' in r.stdout and '0 broken' in r.stdout


def test_rclpy_imported_from_the_core_breaks_it(tmp_path):
    where = _copy(tmp_path)
    models = where / 'mm_estimator' / 'core' / 'models.py'
    models.write_text('import rclpy  # noqa\n' + models.read_text())
    r = _lint(where)
    assert r.returncode != 0
    assert 'import no rclpy' in r.stdout and 'BROKEN' in r.stdout


def test_the_core_importing_the_schema_breaks_the_layers(tmp_path):
    where = _copy(tmp_path)
    bank = where / 'mm_estimator' / 'core' / 'bank.py'
    bank.write_text('import mm_estimator.config.schema  # noqa\n' + bank.read_text())
    r = _lint(where)
    assert r.returncode != 0 and 'Layers' in r.stdout and 'BROKEN' in r.stdout
