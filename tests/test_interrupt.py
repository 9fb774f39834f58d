"""SIGTERM and SIGINT stop a run within seconds in any stage -- a data pass and a native program solve included --
keep what is finished and say how to resume.

The subprocess tests run ``train.py`` on pipelines written to a temporary module: a data pass of slow chunks, and
a program stage whose cvxpy/Clarabel solve runs for minutes in native code. The 10 s bound is the interruption
contract itself (the old code needed the whole stage: 112 s on a 4-D run), not a speed measurement.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
import torch

from sdeoc_torch import interrupt
from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.interrupt import Interrupted, SignalScope
from sdeoc_torch.pipelines import Pipeline, Reporter, StepStage, run_pipeline
from sdeoc_torch.systems import ScalarKPI

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")

SLOW = '''
import time

import cvxpy as cp
import numpy as np
import torch

from sdeoc_torch.control.lqr import LinearFeedback
from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.pipelines import Pipeline, StepStage, StreamStage
from sdeoc_torch.progress import note


class SlowSum:
    def __init__(self, seconds):
        self.seconds, self.n = seconds, 0
        self.sx = torch.zeros((), dtype=torch.float64)

    def update(self, chunk):
        time.sleep(self.seconds)
        self.sx = self.sx + chunk.x.sum()
        self.n += 1

    def state_dict(self):
        return {"sx": self.sx.clone(), "n": self.n}

    def load_state_dict(self, st):
        self.sx, self.n = st["sx"].clone(), int(st["n"])


class SlowData(Pipeline):
    """A data pass of `chunks` chunks of `seconds` each; the metrics record the sum and the updates."""

    def __init__(self, chunks: int = 60, seconds: float = 0.25) -> None:
        super().__init__()
        self.chunks, self.seconds = chunks, seconds

    def method_stages(self, system, reporter):
        sampler = OneStepSampler(system, 0.01, 16 * self.chunks, 4, seed=3, max_chunk_elements=16 * 4)
        acc = SlowSum(self.seconds)
        yield StreamStage("data", sampler, {"zero": "zero"}, {"zero": acc}, finish=lambda: {})
        self.metrics["sum"], self.metrics["updates"] = float(acc.sx), acc.n
        self.controller = LinearFeedback(torch.ones(1, 1))


class SlowSolve(Pipeline):
    """A program stage: a dense QP that Clarabel solves for minutes in native code."""

    def __init__(self, size: int = 3500) -> None:
        super().__init__()
        self.size = size

    def method_stages(self, system, reporter):
        yield StepStage("program", 1, self._solve)
        self.controller = LinearFeedback(torch.ones(1, 1))

    def _solve(self, _):
        rng = np.random.default_rng(0)
        M = rng.standard_normal((self.size, self.size))
        x = cp.Variable(self.size)
        P = cp.psd_wrap(M.T @ M + np.eye(self.size))
        prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(x, P) + rng.standard_normal(self.size) @ x),
                          [x >= -1, x <= 1])
        note(solver="CLARABEL")
        prob.solve(solver="CLARABEL")
        return {"program/objective": float(prob.value)}
'''


def _config(tmp_path: Path, method: str, runner: str = "lightning") -> Path:
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(textwrap.dedent(f"""
        system: {{class_path: sdeoc_torch.systems.ScalarKPI}}
        method: {{class_path: slowstages.{method}}}
        runner: {runner}
        evaluate: false
        trainer: {{checkpoint_every_n_steps: 7, progress_every_s: 0.5}}
        """))
    (tmp_path / "slowstages.py").write_text(SLOW)
    return cfg


def _start(tmp_path: Path, cfg: Path, *extra: str) -> subprocess.Popen:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    cmd = [sys.executable, str(REPO / "train.py"), "--config", str(cfg), "--out", str(tmp_path / "run"), *extra]
    return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _signal_when(p: subprocess.Popen, pattern: str, sig: int, timeout: float = 300.0) -> tuple[float, str]:
    """Read the output until a line matches ``pattern``, send ``sig``; return the seconds from the signal to the
    exit and the whole output."""
    lines: list[str] = []
    hit = threading.Event()

    def read() -> None:
        assert p.stdout is not None
        for line in p.stdout:
            lines.append(line)
            if re.search(pattern, line):
                hit.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    if not hit.wait(timeout):
        p.kill()
        pytest.fail("the stage never started:\n" + "".join(lines))
    t0 = time.perf_counter()
    p.send_signal(sig)
    try:
        p.wait(timeout=60)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()
    waited = time.perf_counter() - t0
    reader.join(5)
    return waited, "".join(lines)


def test_signal_in_a_data_pass_stops_saves_the_chunks_done_and_resumes(tmp_path):
    cfg = _config(tmp_path, "SlowData")
    p = _start(tmp_path, cfg)
    waited, out = _signal_when(p, r"data: \d+/60 chunks", signal.SIGINT)
    assert waited < 10.0, out
    assert p.returncode == 128 + signal.SIGINT, out
    assert "interrupted by SIGINT in stage 'data'" in out
    done = int(re.search(r"stage 'data': (\d+) of 60 chunks done, saved", out).group(1))
    assert 0 < done < 60, out
    resume = re.search(r"resume with:\n  (.*)\n", out).group(1)
    assert resume.endswith("--trainer.resume true") and "train.py" in resume
    assert (tmp_path / "run" / "checkpoints" / "00_data" / "last.ckpt").is_file()

    # the printed command resumes: every chunk counted once, the sum that of an uninterrupted pass
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(tmp_path))
    args = resume.split()[2:]  # after "python train.py"
    res = subprocess.run([sys.executable, str(REPO / "train.py"), *args], cwd=REPO, env=env, capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["updates"] == 60
    sampler = OneStepSampler(ScalarKPI(), 0.01, 16 * 60, 4, seed=3, max_chunk_elements=16 * 4)
    total = sum(float(c.x.sum()) for c in sampler.chunks(inputs="zero"))
    assert metrics["sum"] == pytest.approx(total, rel=1e-12)


@pytest.mark.parametrize("runner, sig", [("lightning", signal.SIGTERM), ("plain", signal.SIGINT)])
def test_signal_during_a_native_program_solve_stops_within_seconds(tmp_path, runner, sig):
    cfg = _config(tmp_path, "SlowSolve", runner)
    p = _start(tmp_path, cfg)
    # the counter names the solver once the solve has begun; by then the problem is being canonicalised or
    # solved in native code, which holds the calling thread for minutes
    waited, out = _signal_when(p, r"program: .*solver=CLARABEL", sig)
    assert waited < 10.0, out
    assert p.returncode == 128 + sig, out
    assert f"interrupted by {signal.Signals(sig).name} in stage 'program'" in out
    if runner == "lightning":
        assert re.search(r"resume with:\n  .*train\.py .*--trainer\.resume true\n", out), out
    else:
        assert "plain runner keeps no checkpoints" in out and "run again from the beginning:" in out, out


# ------------------------------------------------------------------------------------------- in-process units
def test_call_returns_and_raises_like_a_plain_call():
    with SignalScope(grace_s=600):
        assert interrupt.call(lambda a, b=1: a + b, 2, b=3) == 5
        err = ValueError("boom")
        with pytest.raises(ValueError) as info:
            interrupt.call(lambda: (_ for _ in ()).throw(err))
        assert info.value is err
        with torch.no_grad():  # the worker gets the caller's autograd mode
            assert interrupt.call(torch.is_grad_enabled) is False
        assert interrupt.call(torch.is_grad_enabled) is True
    assert interrupt.call(threading.current_thread) is threading.current_thread()  # no scope: a plain call


def test_signal_interrupts_a_call_blocked_in_a_long_call_and_the_scope_restores_handlers():
    before = signal.getsignal(signal.SIGTERM)
    release = threading.Event()
    def blocked() -> bool:  # the signal comes while the worker blocks (as in a native solver)
        signal.raise_signal(signal.SIGTERM)
        return release.wait(120)

    with SignalScope(grace_s=600):
        with pytest.raises(Interrupted) as info:
            interrupt.call(blocked)
        assert info.value.signum == signal.SIGTERM and not info.value.safe
        assert info.value.exit_code == 143 and "interrupted by SIGTERM" in str(info.value)
        assert interrupt.requested() == signal.SIGTERM
        with pytest.raises(Interrupted):
            interrupt.check()
    release.set()
    assert signal.getsignal(signal.SIGTERM) is before and interrupt.requested() is None
    interrupt.check()  # outside a scope: nothing requested


def test_run_pipeline_raises_interrupted_naming_the_stage():
    release = threading.Event()

    def step(_: int) -> dict[str, float]:
        signal.raise_signal(signal.SIGINT)
        return {"waited": float(release.wait(120))}

    class Blocking(Pipeline):
        def method_stages(self, system, reporter):
            yield StepStage("program", 1, step)

    with pytest.raises(Interrupted) as info:
        run_pipeline(Blocking(), ScalarKPI(), reporter=Reporter())
    release.set()
    assert info.value.stage == "program" and not info.value.resumable
    assert "plain runner keeps no checkpoints" in str(info.value)
