"""The command line imports only the command that runs, and every deferred import says why.

``mm-estimator --help`` and ``mm-estimator replay`` import neither Dask, distributed, pyarrow nor
matplotlib (nor rclpy, nor scipy.stats): checked in a fresh interpreter through ``sys.modules``.
"""

from __future__ import annotations

import ast
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ('dask', 'distributed', 'pyarrow', 'matplotlib', 'rclpy', 'scipy.stats')

PROBE = """
import json, sys
from mm_estimator.cli.main import main
try:
    status = main(sys.argv[1:])
except SystemExit as exc:
    status = exc.code
print(json.dumps({'status': status, 'modules': sorted(sys.modules)}), file=sys.stderr)
"""


def imported(*argv: str) -> tuple[int, set[str]]:
    """Exit status of ``mm-estimator ARGV`` in a new interpreter, and the modules it imported."""
    proc = subprocess.run(
        [sys.executable, '-c', PROBE, *argv], capture_output=True, text=True, timeout=600, cwd=ROOT
    )
    report = json.loads(proc.stderr.strip().splitlines()[-1])
    return report['status'], set(report['modules'])


def heavy(modules: set[str]) -> list[str]:
    return sorted(m for m in modules if any(m == h or m.startswith(h + '.') for h in HEAVY))


def test_help_imports_no_command() -> None:
    status, modules = imported('--help')
    assert status == 0
    assert heavy(modules) == []
    # no command module, and not the estimator's kernels either: --help is argparse and the registry
    assert sorted(m for m in modules if m.startswith('mm_estimator.')) == [
        'mm_estimator.cli',
        'mm_estimator.cli.main',
    ]


def test_replay_imports_neither_dask_nor_matplotlib(tmp_path: Path) -> None:
    summary = tmp_path / 'summary.json'
    status, modules = imported(
        'replay',
        str(ROOT / 'bags' / 'damper'),
        '--params',
        str(ROOT / 'config' / 'damper.yaml'),
        '--summary',
        str(summary),
        '--quiet',
    )
    assert status == 0
    assert json.loads(summary.read_text())['processed'] > 0
    assert heavy(modules) == []
    assert 'mm_estimator.cli.replay' in modules
    assert not {'mm_estimator.cli.batch', 'mm_estimator.cli.validate'} & modules


def test_a_command_imports_only_its_module() -> None:
    status, modules = imported('validate', '--help')
    assert status == 0
    assert {m for m in modules if m.startswith('mm_estimator.cli.')} == {
        'mm_estimator.cli.main',
        'mm_estimator.cli.validate',
    }
    assert heavy(modules) == []  # matplotlib only with --report


def test_every_command_of_the_registry_has_its_module() -> None:
    import importlib

    from mm_estimator.cli.main import COMMANDS, build_parser

    parser = build_parser()  # every command imported, as tests and tools use it
    names = {c.name for c in COMMANDS}
    assert set(parser._subparsers._group_actions[0].choices) == names  # type: ignore[union-attr]
    for command in COMMANDS:
        module = importlib.import_module(command.module)
        assert callable(module.add_arguments) and callable(module.main), command.name
    with pytest.raises(SystemExit):
        build_parser(['nonsense']).parse_args(['nonsense'])


DEFERRED = re.compile(r'#\s*noqa:\s*PLC0415\s+(\S.{8,})')
"""The convention (pyproject.toml, [tool.ruff.lint]): an import inside a function carries
``# noqa: PLC0415  <why it is deferred>`` on its first line."""


def test_every_deferred_import_says_why() -> None:
    found = []
    for path in sorted((ROOT / 'mm_estimator').rglob('*.py')):
        lines = path.read_text().splitlines()
        tree = ast.parse('\n'.join(lines))
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for inner in ast.walk(node):
                    if isinstance(inner, (ast.Import, ast.ImportFrom)):
                        line = lines[inner.lineno - 1]
                        where = f'{path.relative_to(ROOT)}:{inner.lineno}'
                        assert DEFERRED.search(line), (
                            f'{where}: a deferred import without its reason'
                        )
                        found.append(where)
    # the ones this issue is about: the command modules (cli/main.py) and filterpy's
    assert any(w.startswith('mm_estimator/cli/main.py') for w in found)
    assert any(w.startswith('mm_estimator/core/augmented_linear.py') for w in found)


@pytest.mark.ros  # imports rclpy
def test_the_node_module_imports_only_what_the_node_uses() -> None:
    probe = 'import json, sys, mm_estimator.ros.node; print(json.dumps(sorted(sys.modules)))'
    proc = subprocess.run(
        [sys.executable, '-c', probe], capture_output=True, text=True, timeout=600, cwd=ROOT
    )
    modules = set(json.loads(proc.stdout))
    # scipy.stats (1-2 s) only where a whiteness test runs; no batch, plotting or offline code
    assert [m for m in heavy(modules) if not m.startswith('rclpy')] == []
    assert not {m for m in modules if m.startswith(('mm_estimator.offline', 'mm_estimator.cli'))}
