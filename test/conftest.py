"""Shared test set-up: DDS stays on this machine, in a domain of the suite's own; the bundled damper bags."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Every test that starts a node or a publisher inherits these (the Makefile sets them too).
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', '42')

ROOT = Path(__file__).resolve().parents[1]


def _bundled_or_simulated(name: str, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The bundled bag bags/<name>, or the same scenario simulated with seed 1 when it is not there."""
    bag = ROOT / 'bags' / name
    if (bag / 'metadata.yaml').is_file():
        return bag
    from mm_estimator.offline.simulate import simulate

    return Path(simulate(name, 1, tmp_path_factory.mktemp(name) / name))


@pytest.fixture(scope='module')
def damper_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _bundled_or_simulated('damper', tmp_path_factory)


@pytest.fixture(scope='module')
def drift_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _bundled_or_simulated('damper_drift', tmp_path_factory)
