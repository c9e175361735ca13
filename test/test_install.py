"""A plain ``pip install`` of the package (no extra, no ROS 2): the CLI works, and what needs more says so.

The test builds the wheel of a copy of the sources, makes a new venv without pip, links into it exactly the
distributions the wheel's metadata requires (its Requires-Dist without extras, and theirs, taken from this
environment: no download), and installs the wheel there with ``pip --python``.  In that venv Dask,
distributed, pyarrow, matplotlib and rclpy are not importable (matplotlib is left out although filterpy
declares it, so a real ``pip install .`` has it: filterpy imports it only in its plotting helpers), so:

* ``mm-estimator --help`` and ``mm-estimator replay`` work (replay under NUMBA_DISABLE_JIT=1: a fresh install
  has no compiled kernels yet, and compiling them is not what this test is about);
* ``batch`` and ``validate --report`` say in one line to ``pip install 'mm_estimator[offline]'``, exit 2;
* ``play``, ``echo`` and ``mm_estimator_node`` say in one line that they need rclpy, exit 2.
"""

from __future__ import annotations

import importlib.metadata as md
import os
import shutil
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ('mm_estimator', 'config', 'launch', 'resource', 'setup.py', 'setup.cfg', 'pyproject.toml',
           'requirements.txt', 'package.xml', 'README.md')  # fmt: skip
OPTIONAL = ('dask', 'distributed', 'pyarrow', 'matplotlib', 'rclpy')


def requires(dist: md.Distribution, extras: tuple[str, ...] = ()) -> list[str]:
    """The names of the distributions ``dist`` requires (markers evaluated here, without extras)."""
    from packaging.requirements import Requirement

    out = []
    for text in dist.requires or []:
        req = Requirement(text)
        env = {'extra': extras[0] if extras else ''}
        if req.marker is None or req.marker.evaluate(env):
            out.append(req.name)
    return out


def closure(names: list[str]) -> dict[str, md.Distribution]:
    """The distributions of ``names`` and everything they require, from this environment."""
    found: dict[str, md.Distribution] = {}
    todo = list(names)
    while todo:
        name = todo.pop()
        key = name.lower().replace('_', '-')
        if key in found:
            continue
        dist = md.distribution(name)
        found[key] = dist
        todo.extend(requires(dist))
    return found


def link_distributions(dists: dict[str, md.Distribution], site: Path) -> None:
    """Symlink each distribution's top-level files and its .dist-info into ``site``."""
    for dist in dists.values():
        tops = {Path(f).parts[0] for f in dist.files or [] if not str(f).startswith('..')}
        for top in tops:
            src = Path(str(dist.locate_file(top)))
            dst = site / top
            if src.exists() and not dst.exists() and top != '__pycache__':
                dst.symlink_to(src)


@pytest.fixture(scope='module')
def bare(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    t0 = time.monotonic()
    base = tmp_path_factory.mktemp('bare')
    src = base / 'src'
    src.mkdir()
    for name in SOURCES:
        path = ROOT / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=shutil.ignore_patterns('__pycache__'))
        elif path.exists():
            shutil.copy2(path, src / name)
    wheels = base / 'wheels'
    pip = [sys.executable, '-m', 'pip', '--disable-pip-version-check', '--no-input']
    subprocess.run([*pip, 'wheel', '--quiet', '--no-deps', '-w', str(wheels),
                    str(src)], check=True, cwd=src, timeout=600)  # fmt: skip
    (wheel,) = wheels.glob('mm_estimator-*.whl')
    venv = base / 'venv'
    subprocess.run([sys._base_executable, '-m', 'venv', '--without-pip', str(venv)], check=True)  # type: ignore[attr-defined]
    py = venv / 'bin' / 'python'
    site = Path(
        subprocess.run([str(py), '-c', 'import sysconfig; print(sysconfig.get_path("purelib"))'],
                       check=True, capture_output=True, text=True).stdout.strip()
    )  # fmt: skip
    with zipfile.ZipFile(wheel) as zf:
        meta = next(n for n in zf.namelist() if n.endswith('.dist-info/METADATA'))
        text = zf.read(meta).decode()
    base_requires = [
        line.split(':', 1)[1].split(';')[0].strip()
        for line in text.splitlines()
        if line.startswith('Requires-Dist:') and 'extra ==' not in line
    ]
    from packaging.requirements import Requirement

    names = [Requirement(r).name for r in base_requires]
    dists = closure(names)
    # filterpy's requirement: left out here, to see what --report says
    assert 'matplotlib' in dists
    del dists['matplotlib']
    link_distributions(dists, site)
    subprocess.run([*pip, '--python', str(py), 'install', '--quiet', '--no-deps', '--no-index',
                    str(wheel)], check=True, timeout=600)  # fmt: skip
    env = {
        k: v for k, v in os.environ.items() if not k.startswith(('PYTHON', 'AMENT', 'ROS_PACK'))
    }
    env['PATH'] = f'{venv / "bin"}{os.pathsep}{env.get("PATH", "")}'
    print(f'bare venv ready in {time.monotonic() - t0:.1f} s')
    return {'venv': venv, 'py': py, 'env': env, 'requires': names, 'cwd': base}


def run(bare: dict, *cmd: str, **env: str) -> subprocess.CompletedProcess[str]:
    exe = Path(str(bare['venv'])) / 'bin' / cmd[0]
    return subprocess.run(
        [str(exe), *cmd[1:]],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=str(bare['cwd']),
        env={**bare['env'], **env},  # type: ignore[dict-item]
    )


@pytest.mark.slow
def test_the_bare_install_has_no_optional_dependency(bare: dict) -> None:
    assert 'tqdm' in bare['requires']
    probe = f'import importlib.util as u; print([m for m in {OPTIONAL!r} if u.find_spec(m)])'
    out = subprocess.run([str(bare['py']), '-c', probe], capture_output=True, text=True,
                         env=bare['env'], cwd=str(bare['cwd']), check=True)  # fmt: skip
    assert out.stdout.strip() == '[]'
    where = subprocess.run([str(bare['py']), '-c', 'import mm_estimator; print(mm_estimator.__file__)'],
                           capture_output=True, text=True, env=bare['env'], cwd=str(bare['cwd']))  # fmt: skip
    assert str(bare['venv']) in where.stdout, where  # the installed copy, not the sources


@pytest.mark.slow
def test_help_and_replay_work_after_a_plain_install(bare: dict, tmp_path: Path) -> None:
    proc = run(bare, 'mm-estimator', '--help')
    assert proc.returncode == 0 and 'replay' in proc.stdout and 'batch' in proc.stdout, proc
    out = tmp_path / 'out'
    proc = run(bare, 'mm-estimator', 'replay', str(ROOT / 'bags' / 'damper'), '--params',
               str(ROOT / 'config' / 'damper.yaml'), '--output', str(out), NUMBA_DISABLE_JIT='1')  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert 'processed 1200 measurements' in proc.stdout
    assert (out / 'metadata.yaml').is_file()


@pytest.mark.slow
@pytest.mark.parametrize(
    'cmd',
    [
        ('mm-estimator', 'batch', 'replay', 'b1', '--params', 'p.yaml', '--results', 'r'),
        (
            'mm-estimator',
            'validate',
            str(ROOT / 'bags' / 'damper'),
            '--params',
            str(ROOT / 'config' / 'damper.yaml'),
            '--report',
            'rep',
        ),
    ],  # fmt: skip
    ids=['batch', 'validate-report'],
)
def test_a_command_needing_the_extra_says_which(bare: dict, cmd: tuple[str, ...]) -> None:
    proc = run(bare, *cmd)
    assert proc.returncode == 2, proc
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert f'mm-estimator {cmd[1]} needs' in lines[0]
    assert "pip install 'mm_estimator[offline]'" in lines[0]
    assert not (Path(str(bare['cwd'])) / 'rep').exists()


@pytest.mark.slow
@pytest.mark.parametrize(
    'cmd',
    [
        ('mm-estimator', 'play', str(ROOT / 'bags' / 'damper')),
        ('mm-estimator', 'echo', '/x'),
        ('mm_estimator_node', '--ros-args', '--params-file', str(ROOT / 'config' / 'damper.yaml')),
    ],
    ids=['play', 'echo', 'node'],
)
def test_a_command_needing_ros_says_so(bare: dict, cmd: tuple[str, ...]) -> None:
    proc = run(bare, *cmd)
    assert proc.returncode == 2, proc
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert 'needs rclpy, which is not installed' in lines[0] and 'ROS 2 Jazzy' in lines[0]
