"""Reliability: the Lightning layer's NonFiniteGuard stops a stage with a clear error naming the stage and the
tensor as soon as an accumulator sum or a step's scalar becomes NaN/inf (and not before)."""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest
import torch

from sdeoc_torch.bases import Monomials
from sdeoc_torch.control.lqr import LinearFeedback
from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.errors import SDEOCError, ValidationError
from sdeoc_torch.lightning import NonFiniteError, NonFiniteGuard, TrainerOptions, run_with_trainer
from sdeoc_torch.operators import GramAccumulator
from sdeoc_torch.pipelines import Pipeline, Reporter, Stage, StepStage, StreamStage
from sdeoc_torch.systems import ScalarKPI


class _PoisonAcc:
    """Sum of y; the update number ``poison_at`` (1-based) adds a NaN."""

    def __init__(self, poison_at: int) -> None:
        self.total = torch.zeros((), dtype=torch.float64)
        self.updates = 0
        self.poison_at = poison_at

    def update(self, chunk) -> None:
        self.updates += 1
        self.total = self.total + (math.nan if self.updates == self.poison_at else chunk.y.sum())

    def state_dict(self) -> dict:
        return {"total": self.total.clone(), "updates": self.updates}

    def load_state_dict(self, st: dict) -> None:
        self.total, self.updates = st["total"].clone(), int(st["updates"])


class _Stages(Pipeline):
    def __init__(self, stages) -> None:
        super().__init__()
        self._stages = stages

    def method_stages(self, system, reporter) -> Iterator[Stage]:
        yield from self._stages(system)
        self.controller = LinearFeedback(torch.ones(1, 1))


_OPTS = dict(enable_progress_bar=False, checkpoint_every_n_steps=0)


def test_poisoned_accumulator_stops_the_stage_at_that_chunk(tmp_path):
    acc = {"zero": _PoisonAcc(poison_at=3)}

    def stages(system):
        sampler = OneStepSampler(system, 0.01, 80, 4, seed=1, max_chunk_elements=10 * 4)
        assert sampler.n_chunks() == 8
        yield StreamStage("data", sampler, {"zero": "zero"}, acc, finish=lambda: {})

    with pytest.raises(NonFiniteError, match=r"stage 'data'.*accumulator 'zero' tensor total") as ei:
        run_with_trainer(_Stages(stages), ScalarKPI(), tmp_path, Reporter(), options=TrainerOptions(**_OPTS))
    assert isinstance(ei.value, SDEOCError)
    assert acc["zero"].updates == 3  # stopped right after the poisoned chunk, the other 5 were never reduced


def test_overflowing_features_in_a_real_gram_pass(tmp_path):
    # monomials up to x^40 of successors of states near 1e8 overflow float64 (1e320): the sums become inf
    x0 = torch.full((40, 1), 1e8, dtype=torch.float64)
    x0[:20] = 0.5
    basis = Monomials(1, degree=(0, 40), include_constant=True)

    def run(detect: bool):
        acc = {"zero": GramAccumulator(basis)}

        def stages(system):
            sampler = OneStepSampler(system, 0.01, 40, 2, states=x0, seed=1, max_chunk_elements=10 * 2)
            yield StreamStage("data", sampler, {"zero": "zero"}, acc, finish=lambda: {})

        run_with_trainer(_Stages(stages), ScalarKPI(), tmp_path / str(detect), Reporter(),
                         options=TrainerOptions(detect_non_finite=detect, **_OPTS))
        return acc["zero"]

    with pytest.raises(NonFiniteError, match=r"stage 'data'.*accumulator 'zero' tensor S_x"):
        run(True)
    # without the guard the same pass ends silently with non-finite sums (what the guard exists for)
    acc = run(False)
    assert not bool(torch.isfinite(acc.S_xx).all())


def test_step_scalars_checked_and_evaluation_scores_allowed(tmp_path):
    calls = []

    def step(i: int) -> dict[str, float]:
        calls.append(i)
        return {"objective": 1.0 if i < 2 else math.inf}

    def stages(system):
        yield StepStage("solve", 5, step)

    with pytest.raises(NonFiniteError, match=r"stage 'solve'.*step output 'objective'"):
        run_with_trainer(_Stages(stages), ScalarKPI(), tmp_path, Reporter(), options=TrainerOptions(**_OPTS))
    assert calls == [0, 1, 2]

    # a diverged controller's infinite cost is a measured evaluation result, not a fault
    def eval_stages(system):
        yield StepStage("evaluate_like", 1, lambda i: {"eval/lqr/J": math.inf, "eval/method/J": 3.0})

    run_with_trainer(_Stages(eval_stages), ScalarKPI(), tmp_path / "e", Reporter(), options=TrainerOptions(**_OPTS))


def test_guard_arguments():
    with pytest.raises(ValidationError, match="check_every_n_steps"):
        NonFiniteGuard("x", check_every_n_steps=0)
