"""Reliability: train.py is deterministic on CPU (same seed -> the same metrics.json numbers, the same controller),
and a run killed with SIGKILL in the middle of the streamed data pass resumes from its checkpoint
(``--trainer.resume true``) to the result of an uninterrupted run."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

from sdeoc_torch.artifacts import load_controller

# scalar_pf, P-F method with data-driven EDMD generators; 320 chunks x 2 input modes, a checkpoint after every
# 20 chunks, so the data pass lasts a few seconds and the kill lands inside it
TINY_PF = """
system:
  class_path: sdeoc_torch.systems.ScalarPF
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    basis:
      class_path: sdeoc_torch.basis_factories.RBFGrid
      init_args: {num_per_dim: 15, scale: 1.4}
    design: {n_states: 1600, n_realizations: 10, max_chunk_elements: 50, seed: 11}
    local: {n_states: 50, n_realizations: 20}
evaluation: {n_paths: 32, T: 2.0, dt: 0.02, hjb_num: 41, plot_paths: 0}
trainer: {enable_progress_bar: false, checkpoint_every_n_steps: 20}
"""
N_ITEMS = 640  # (1600 states / 5 per chunk) x 2 input modes


def _numbers(obj, prefix=""):
    """Flatten metrics.json into {path: number} without the wall-clock timings."""
    out = {}
    if isinstance(obj, dict):
        for k, v in obj.items():
            if "time" in str(k):
                continue
            out.update(_numbers(v, f"{prefix}/{k}"))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out.update(_numbers(v, f"{prefix}[{i}]"))
    elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
        out[prefix] = float(obj)
    return out


def _same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    diff = {k: (a[k], b[k]) for k in a if not (a[k] == b[k] or (math.isnan(a[k]) and math.isnan(b[k])))}
    assert not diff, f"metrics differ: {diff}"


def _run(train, cfg: Path, out: Path, *extra: str) -> dict:
    # one thread everywhere: the killed subprocess ran on one, and a GEMM's reduction order (hence the last bits
    # of the Gram sums) depends on the thread count
    threads = torch.get_num_threads()
    try:
        train.main(["--config", str(cfg), "--out", str(out), "--evaluate", "false", "--threads", "1", *extra])
    finally:
        torch.set_num_threads(threads)
    return json.loads((out / "metrics.json").read_text())


def test_same_seed_same_numbers_and_sigkill_resume(tmp_path, train_module, repo_root):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(textwrap.dedent(TINY_PF))
    probe = torch.linspace(-10, 10, 201, dtype=torch.float64)[:, None]

    # a run killed with SIGKILL once the data pass has written its first checkpoints
    killed = tmp_path / "killed"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, str(repo_root / "train.py"), "--config", str(cfg), "--out", str(killed),
                             "--evaluate", "false", "--threads", "1"], cwd=repo_root, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    data_ckpt = killed / "checkpoints" / "00_data" / "last.ckpt"
    try:
        t0 = time.monotonic()
        while not data_ckpt.is_file():
            assert proc.poll() is None, "train.py ended before writing a data checkpoint"
            assert time.monotonic() - t0 < 120, "no data checkpoint after 120 s"
            time.sleep(0.02)
        time.sleep(0.3)  # a few more chunks
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert not (killed / "metrics.json").exists()
    assert not (killed / "checkpoints" / "01_generators").exists(), "the kill missed the data pass"
    st = torch.load(data_ckpt, weights_only=True)["sdeoc_stage"]
    n_done = len(st["ranks"][0]["done"])
    assert 0 < n_done < N_ITEMS, n_done  # really interrupted mid-pass

    # resumed from the checkpoint
    resumed = _numbers(_run(train_module, cfg, killed, "--trainer.resume", "true"))
    # two uninterrupted runs with the same seed
    ref = _numbers(_run(train_module, cfg, tmp_path / "ref", "--trainer.checkpoint_every_n_steps", "0"))
    again = _numbers(_run(train_module, cfg, tmp_path / "again"))
    assert len(ref) >= 5 and "/program/objective" in ref
    _same(ref, again)
    _same(ref, resumed)
    u = [load_controller(d / "controller.safetensors")(probe) for d in (tmp_path / "ref", tmp_path / "again", killed)]
    # the metrics above agree exactly; the controllers' outputs agree to the convex solver's reproducibility
    # (a re-solve in the same process is not bit for bit: measured differences in the last few digits)
    for other in u[1:]:
        torch.testing.assert_close(other, u[0], rtol=1e-8, atol=1e-10)
    assert float(u[0].abs().max()) > 0  # a real controller, not a zero placeholder


class _CrashError(RuntimeError):
    pass


def test_mid_pass_resume_reduces_every_chunk_exactly_once(tmp_path):
    """In-process: a pass that crashes after 25 of 60 chunks of one mode resumes from its last periodic checkpoint
    (21 done) and ends with Gram sums equal to a direct pass (bit for bit: same chunks, same order)."""
    from sdeoc_torch.bases import GaussianRBF
    from sdeoc_torch.control.lqr import LinearFeedback
    from sdeoc_torch.data import OneStepSampler
    from sdeoc_torch.lightning import TrainerOptions, run_with_trainer
    from sdeoc_torch.operators import GramAccumulator
    from sdeoc_torch.pipelines import Pipeline, Reporter, StreamStage
    from sdeoc_torch.systems import ScalarPF

    basis = GaussianRBF.grid([[-14, 14]], 15)

    class Acc(GramAccumulator):
        fail_after: int | None = None
        updates = 0

        def update(self, c) -> None:
            if self.fail_after is not None and self.updates >= self.fail_after:
                raise _CrashError
            self.updates += 1
            super().update(c)

    def sampler(system):
        return OneStepSampler(system, 0.01, 300, 10, seed=11, max_chunk_elements=50)

    class P(Pipeline):
        def __init__(self, accs) -> None:
            super().__init__()
            self.accs = accs

        def method_stages(self, system, reporter):
            yield StreamStage("data", sampler(system), {"zero": "zero", "step0": ("step", 0)}, self.accs,
                              finish=lambda: {})
            self.controller = LinearFeedback(torch.ones(1, 1))

    system = ScalarPF()
    ref = {k: GramAccumulator(basis) for k in ("zero", "step0")}
    s = sampler(system)
    assert s.n_chunks() == 60
    for k, inp in (("zero", "zero"), ("step0", ("step", 0))):
        for c in s.chunks(inputs=inp):
            ref[k].update(c)
    opts = TrainerOptions(enable_progress_bar=False, checkpoint_every_n_steps=7)
    a = {k: Acc(basis) for k in ("zero", "step0")}
    a["zero"].fail_after = 25
    with pytest.raises(_CrashError):
        run_with_trainer(P(a), system, tmp_path, Reporter(), options=opts)
    st = torch.load(tmp_path / "checkpoints" / "00_data" / "last.ckpt", weights_only=True)["sdeoc_stage"]
    assert len(st["ranks"][0]["done"]) == 21  # the periodic checkpoint after chunk 21 (every 7)
    opts.resume = True
    b = {k: Acc(basis) for k in ("zero", "step0")}
    run_with_trainer(P(b), system, tmp_path, Reporter(), options=opts)
    assert (b["zero"].updates, b["step0"].updates) == (39, 60)  # only what the checkpoint lacked
    for k in ref:
        assert b[k].n_states == ref[k].n_states == 300
        assert torch.equal(b[k].G, ref[k].G) and torch.equal(b[k].A, ref[k].A)
