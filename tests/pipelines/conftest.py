"""Shared by the pipeline tests: run a pipeline's method stages in a plain loop (no evaluation)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest

from sdeoc_torch.pipelines import Pipeline, Reporter
from sdeoc_torch.pipelines.base import _run_stage


@pytest.fixture
def run_method() -> Callable[[Pipeline, Any], list[str]]:
    """``run(pipe, system)``: every method stage of ``pipe`` on ``system``; the stage names in order."""

    def run(pipe: Pipeline, system: Any) -> list[str]:
        reporter = Reporter()
        pipe.reporter = reporter
        names = []
        for stage in pipe.method_stages(system, reporter):
            _run_stage(stage, reporter)
            names.append(stage.name)
        return names

    return run
