"""Progress of a run: start and end lines, periodic counters (log lines, a bar on a terminal, TensorBoard scalars),
in both runners; the quick configs do not turn them off."""

from __future__ import annotations

import io
import logging
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
import yaml
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sdeoc_torch.control.lqr import LinearFeedback
from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.errors import ValidationError
from sdeoc_torch.lightning import TensorBoardReporter, TrainerOptions, run_with_trainer
from sdeoc_torch.pipelines import Pipeline, Reporter, Stage, StepStage, StreamStage, run_pipeline
from sdeoc_torch.progress import LOGGER_NAME, ProgressOptions, StageProgress, advance, note
from sdeoc_torch.systems import ScalarKPI

REPO = Path(__file__).resolve().parents[1]
FAST = ProgressOptions(every_s=0.05, bar=False)


class _Counters(logging.Handler):
    """Collects the progress lines; ``wait(k)`` blocks until ``k`` periodic counter lines of a stage came."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.lines: list[str] = []
        self._cond = threading.Condition()

    def emit(self, record: logging.LogRecord) -> None:
        with self._cond:
            self.lines.append(record.getMessage())
            self._cond.notify_all()

    def counters(self, stage: str) -> list[str]:
        return [ln for ln in self.lines if ln.startswith(f"{stage}: ")]

    def wait(self, stage: str, k: int, timeout: float = 60.0) -> None:
        with self._cond:
            assert self._cond.wait_for(lambda: len(self.counters(stage)) >= k, timeout), self.lines


@pytest.fixture
def counters() -> Iterator[_Counters]:
    handler = _Counters()
    log = logging.getLogger(LOGGER_NAME)
    old = log.level
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    yield handler
    log.removeHandler(handler)
    log.setLevel(old)


class _Acc:
    def __init__(self, on_update=None) -> None:
        self.n = 0
        self.sx = torch.zeros((), dtype=torch.float64)
        self.on_update = on_update

    def update(self, chunk) -> None:
        self.n += 1
        self.sx = self.sx + chunk.x.sum()
        if self.on_update is not None:
            self.on_update(self.n)

    def state_dict(self) -> dict:
        return {"n": self.n, "sx": self.sx.clone()}

    def load_state_dict(self, st: dict) -> None:
        self.n, self.sx = int(st["n"]), st["sx"].clone()


class _SlowPipeline(Pipeline):
    """A data pass of 6 chunks, then one 'solve' step that lasts until two counter lines of it were logged (a
    fake slow stage: no sleeping for a guessed time) and that reports scalars and notes on the way."""

    def __init__(self, counters: _Counters) -> None:
        super().__init__()
        self.counters = counters
        self.acc = _Acc()

    def method_stages(self, system, reporter) -> Iterator[Stage]:
        sampler = OneStepSampler(system, 0.01, 6 * 16, 4, seed=1, max_chunk_elements=16 * 4)
        assert sampler.n_chunks() == 6
        self.acc.on_update = lambda n: self.counters.wait("data", 1) if n == 3 else None  # mid-pass
        yield StreamStage("data", sampler, {"zero": "zero"}, {"zero": self.acc}, finish=lambda: {})

        def solve(_: int) -> dict[str, float]:
            note(solver="FAKE")
            reporter.scalar("solve/lambda", 0.25, 3)
            reporter.scalar("solve/abscissa", -1.5, 3)
            self.counters.wait("solve", 2)
            return {"solve/objective": 1.0}

        yield StepStage("solve", 1, solve)
        self.controller = LinearFeedback(torch.ones(1, 1))


def _check_lines(counters: _Counters) -> None:
    lines = counters.lines
    assert "stage 'data' started (6 chunks)" in lines
    assert any(ln.startswith("stage 'data' done in ") and "6/6 chunks (100%)" in ln for ln in lines), lines
    data = counters.counters("data")
    assert data and all("/6 chunks (" in ln for ln in data), data  # chunks done / total
    assert "stage 'solve' started" in lines
    solve = counters.counters("solve")
    assert len(solve) >= 2
    # the elapsed time, the solver's name and the latest step's scalars, in the order reported
    assert all(" s" in ln and "solver=FAKE" in ln for ln in solve[1:]), solve
    assert "step 3: solve/lambda=0.25 solve/abscissa=-1.5" in solve[-1], solve
    assert any(ln.startswith("stage 'solve' done in ") for ln in lines), lines


def test_plain_runner_logs_start_end_and_periodic_counters(counters):
    reporter = Reporter()
    run_pipeline(_SlowPipeline(counters), ScalarKPI(), reporter=reporter, progress=FAST)
    _check_lines(counters)
    # the counters as scalars too (TensorBoard in the Lightning layer): elapsed time and chunks done
    assert reporter.scalars["progress/solve/elapsed_s"]
    done = [v for _, v in reporter.scalars["progress/data/done"]]
    assert done[-1] == 6.0 and reporter.scalars["progress/data/fraction"][-1][1] == 1.0


def test_lightning_runner_logs_counters_and_writes_them_to_tensorboard(counters, tmp_path):
    reporter = TensorBoardReporter(tmp_path)
    opts = TrainerOptions(progress_every_s=0.05, enable_progress_bar=False, checkpoint_every_n_steps=0)
    pipe = _SlowPipeline(counters)
    run_with_trainer(pipe, ScalarKPI(), tmp_path, reporter, options=opts)
    reporter.close()
    _check_lines(counters)
    assert pipe.acc.n == 6
    ea = EventAccumulator(str(tmp_path / "tensorboard"), size_guidance={"scalars": 0})
    ea.Reload()
    tags = ea.Tags()["scalars"]
    assert {"progress/data/done", "progress/data/fraction", "progress/solve/elapsed_s"} <= set(tags), tags
    assert ea.Scalars("progress/data/done")[-1].value == 6.0


def test_counter_text_with_a_patched_clock():
    now = [100.0]
    p = StageProgress("data", total=120, unit="chunks", options=ProgressOptions(enabled=False),
                      clock=lambda: now[0])
    with p:
        now[0] += 12.0
        p.update(40)
        p.note(solver="CLARABEL")
        assert p.describe() == "data: 40/120 chunks (33%), 12.0 s, about 24.0 s left; solver=CLARABEL"
        now[0] += 100.0
        p.update(120)
        assert p.describe(scalars=False).startswith("data: 120/120 chunks (100%), 1 min 52 s")
    assert p.status == "done" and p.elapsed() == pytest.approx(112.0)


def test_bar_on_a_terminal_and_nothing_when_disabled():
    class _Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    tty = _Tty()
    with StageProgress("data", total=4, unit="chunks", options=ProgressOptions(stream=tty)) as p:
        p.advance(2)
        p.tick()  # what the background thread does every period
    text = tty.getvalue()
    assert "\r" in text and "[############            ] data: 2/4 chunks (50%)" in text
    assert text.endswith("\r\x1b[K")  # the bar is cleared before the end line is logged

    quiet = io.StringIO()  # not a terminal: log lines, no bar
    with StageProgress("x", total=2, options=ProgressOptions(stream=quiet)) as p:
        p.tick()
    assert quiet.getvalue() == ""


def test_note_and_advance_without_an_open_stage_do_nothing():
    note(solver="X")
    advance(3)  # library code calls these unconditionally


def test_quick_configs_do_not_turn_progress_off():
    for path in sorted((REPO / "configs").glob("*.yaml")):
        cfg = yaml.safe_load(path.read_text())
        assert (cfg.get("trainer") or {}).get("enable_progress_bar", True) is not False, path.name


def test_progress_options_are_checked():
    with pytest.raises(ValidationError, match=r"progress\.every_s"):
        ProgressOptions(every_s=0)
    with pytest.raises(ValidationError, match=r"trainer\.progress_every_s"):
        TrainerOptions(progress_every_s=-1.0)
