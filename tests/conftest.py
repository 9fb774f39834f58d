"""Shared test setup: the repository root on ``sys.path`` (so ``train.py`` imports as ``train`` and the
``benchmarks`` scripts as a package, however pytest is started), once, before any test module is collected.

Tests that drive the script in-process take the ``train_module`` fixture (the imported ``train`` module); tests
that start it as a subprocess take ``repo_root`` for its path and for ``PYTHONPATH``.
"""

from __future__ import annotations

import sys
from pathlib import Path
from types import ModuleType

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


def _ensure_repo_root_on_path() -> None:
    if str(REPO_ROOT) not in sys.path:
        sys.path.insert(0, str(REPO_ROOT))


_ensure_repo_root_on_path()


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The repository root (where ``train.py``, ``configs/`` and ``examples/`` live)."""
    return REPO_ROOT


@pytest.fixture(scope="session")
def train_module() -> ModuleType:
    """The training script imported as a module (``train.main(argv)`` runs it in this process)."""
    import train

    return train
