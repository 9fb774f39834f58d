"""Shared test setup: the repository root on ``sys.path`` (so ``train.py`` imports as ``train`` and the
``benchmarks`` scripts as a package, however pytest is started), once, before any test module is collected.

Tests that drive the script in-process take the ``train_module`` fixture (the imported ``train`` module); tests
that start it as a subprocess take ``repo_root`` for its path and for ``PYTHONPATH``.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import pytest
import torch
from hypothesis import settings

REPO_ROOT = Path(__file__).resolve().parents[1]

# property tests draw the same examples on every run (a CI run must not depend on the day's random examples)
settings.register_profile("repo", derandomize=True)
settings.load_profile("repo")


def _ensure_repo_root_on_path() -> None:
    if str(REPO_ROOT) not in sys.path:
        sys.path.insert(0, str(REPO_ROOT))


_ensure_repo_root_on_path()


@pytest.fixture(scope="session", autouse=True)
def _one_torch_thread() -> Iterator[None]:
    """One intra-op thread for the whole session: the suite runs on 2 shared cores (CI), where torch's default of
    one thread per core made the solver-heavy tests several times slower (oversubscription with cvxpy's solvers)."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The repository root (where ``train.py``, ``configs/`` and ``examples/`` live)."""
    return REPO_ROOT


@pytest.fixture(scope="session")
def train_module() -> ModuleType:
    """The training script imported as a module (``train.main(argv)`` runs it in this process)."""
    import train

    return train
