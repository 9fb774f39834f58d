"""Multi-process Gram accumulation: state sharding, exact all-reduce, the 2-process gloo run of train.py against
one process, rank-0-only outputs, resume guards, trainer options, and the GPU benchmark's --small CPU mode."""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.distributed as dist

from sdeoc_torch.bases import GaussianRBF
from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.distributed import (
    all_reduce_accumulators,
    all_reduce_gram,
    env_is_rank_zero,
    process_info,
    shard_items,
    sharded_gram_pass,
)
from sdeoc_torch.errors import ValidationError
from sdeoc_torch.operators import GeneratorAccumulator, GramAccumulator
from sdeoc_torch.systems import DuffingPF, ScalarPF

N_STATES, N_REAL, CHUNK = 1025, 24, 64 * 24  # 513 / 512 states per rank -> 9 / 8 chunks: rank 1 gets padding


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm())


def _direct_grams(system, basis, n_states, n_real, seed, modes, chunk=CHUNK, **kw) -> dict[str, GramAccumulator]:
    """One-process reference: every chunk of every mode through a fresh accumulator (no Lightning, no sharding)."""
    sampler = OneStepSampler(system, 0.01, n_states, n_real, seed=seed, max_chunk_elements=chunk, **kw)
    out = {}
    for k, inputs in modes.items():
        acc = GramAccumulator(basis)
        for c in sampler.chunks(inputs=inputs):
            acc.update(c)
        out[k] = acc
    return out


# ------------------------------------------------------------------------------------------------- sharding
def test_shard_items_cover_every_state_once_with_equal_step_counts():
    sampler = OneStepSampler(ScalarPF(), 0.01, N_STATES, 4, seed=0, max_chunk_elements=64 * 4)
    for world in (1, 2, 3, 7):
        seen: list[int] = []
        lengths = set()
        for r in range(world):
            shard, items = shard_items(sampler, ["a", "b"], r, world)
            lengths.add(len(items))
            for it in items:
                if it is not None and it[0] == "a":
                    seen.extend(range(*sampler.chunk(it[1], state_range=shard).state_slice))
        assert sorted(seen) == list(range(N_STATES))  # disjoint and complete: no DistributedSampler duplicates
        assert len(lengths) == 1  # every rank takes the same number of steps
    shard, items = shard_items(sampler, ["a"], 1, 2)
    assert shard == (513, 1025) and items.count(None) == 1 and len(items) == 9


def test_shard_items_errors():
    sampler = OneStepSampler(ScalarPF(), 0.01, 10, 4, seed=0)
    with pytest.raises(ValidationError, match="modes"):
        shard_items(sampler, [], 0, 2)
    with pytest.raises(ValidationError, match="rank"):
        shard_items(sampler, ["a"], 2, 2)
    with pytest.raises(ValidationError, match="world_size"):
        shard_items(sampler, ["a"], 0, 0)
    with pytest.raises(ValidationError, match="n_states"):
        shard_items(sampler, ["a"], 0, 11)  # more ranks than states

    class NoShard:
        def n_chunks(self, state_range=None):
            return 3

    assert shard_items(NoShard(), ["a"], 0, 1) == (None, [("a", 0), ("a", 1), ("a", 2)])
    with pytest.raises(ValidationError, match="sampler"):
        shard_items(NoShard(), ["a"], 0, 2)


def test_reduce_without_process_group_and_errors(monkeypatch):
    assert process_info() == (0, 1)
    basis = GaussianRBF.grid(ScalarPF().box, 5)
    acc = GramAccumulator(basis)
    assert all_reduce_gram(acc) is acc and acc.S_xx is None  # no group: nothing happens
    with pytest.raises(ValidationError, match="acc"):
        all_reduce_gram(object())  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match="accumulators"):
        all_reduce_accumulators([acc])  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match="same keys"):
        sharded_gram_pass(OneStepSampler(ScalarPF(), 0.01, 10, 2), {"zero": acc}, {"step": ("step", 0)})
    import sdeoc_torch.distributed as sd

    monkeypatch.setattr(sd, "process_info", lambda group=None: (0, 2))
    with pytest.raises(ValidationError, match="cannot be reduced"):
        all_reduce_accumulators({"x": object()})


def test_env_rank_zero(monkeypatch):
    for k in ("RANK", "NODE_RANK", "GROUP_RANK", "LOCAL_RANK", "SLURM_PROCID", "SLURM_NTASKS"):
        monkeypatch.delenv(k, raising=False)
    assert env_is_rank_zero()
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert not env_is_rank_zero()
    monkeypatch.setenv("LOCAL_RANK", "0")
    monkeypatch.setenv("SLURM_PROCID", "3")
    assert env_is_rank_zero()  # a single-task SLURM job: SLURM_PROCID alone does not make a rank
    monkeypatch.setenv("SLURM_NTASKS", "4")
    assert not env_is_rank_zero()


def test_one_process_group_reduce_keeps_sums_and_fills_empty(tmp_path):
    """World size 1 gloo group: the reduction is the identity; an accumulator without data gets zero sums."""
    system = DuffingPF()
    basis = GaussianRBF.grid(system.box, 3)
    ref = _direct_grams(system, basis, 200, 8, 1, {"zero": "zero"})["zero"]
    acc = _direct_grams(system, basis, 200, 8, 1, {"zero": "zero"})["zero"]
    empty = GramAccumulator(basis)
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'pg'}", rank=0, world_size=1)
    try:
        all_reduce_gram(acc)
        all_reduce_gram(empty)
    finally:
        dist.destroy_process_group()
    assert torch.equal(acc.S_xx, ref.S_xx) and torch.equal(acc.S_xy, ref.S_xy)
    assert (acc.n_pairs, acc.n_states) == (1600, 200)
    assert empty.S_xx.shape == (9, 9) and float(empty.S_xx.abs().sum()) == 0.0 and empty.n_pairs == 0


# ------------------------------------------------------------------------------------------------- the module
def test_gram_module_holds_no_buffers_and_refuses_other_world_size():
    from sdeoc_torch.lightning import GramEstimationModule
    from sdeoc_torch.pipelines import Reporter, StreamStage

    system = ScalarPF()
    basis = GaussianRBF.grid(system.box, 5)
    sampler = OneStepSampler(system, 0.01, 100, 4)
    stage = StreamStage("data", sampler, {"zero": "zero"}, {"zero": GramAccumulator(basis)}, finish=lambda: {})
    mod = GramEstimationModule(stage, set(), Reporter())
    # nothing for DDP to broadcast or a state-dict sync to overwrite: the sums live outside the module's state
    assert list(mod.parameters()) == [] and list(mod.buffers()) == [] and mod.state_dict() == {}
    ckpt = {"sdeoc_stage": {"name": "data", "world_size": 2, "ranks": [{}, {}]}}
    with pytest.raises(RuntimeError, match="same number"):
        mod.on_load_checkpoint(ckpt)


def test_trainer_options_errors():
    from sdeoc_torch.lightning import AccumulationStrategy, TrainerOptions

    for kw, name in (({"strategy": "ddp_spawn"}, "strategy"), ({"process_group_backend": "mpi"}, "backend"),
                     ({"devices": 0}, "devices"), ({"num_nodes": 0}, "num_nodes"),
                     ({"strategy": "single", "devices": 2}, "single"), ({"accelerator": ""}, "accelerator"),
                     ({"checkpoint_every_n_steps": -1}, "checkpoint_every_n_steps")):
        with pytest.raises(ValidationError, match=name):
            TrainerOptions(**kw)
    assert TrainerOptions().lightning_strategy() == "auto" and not TrainerOptions().multi_process()
    assert isinstance(TrainerOptions(devices=2).lightning_strategy(), AccumulationStrategy)
    assert TrainerOptions(num_nodes=2).multi_process()
    with pytest.raises(ValueError, match="popen"):
        AccumulationStrategy(start_method="spawn")


# ------------------------------------------------------------------------------------------------- 2 processes
CAPTURE = '''
import torch
import torch.distributed as dist
from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.distributed import all_reduce_accumulators, sharded_gram_pass
from sdeoc_torch.operators import GeneratorAccumulator, GramAccumulator
from sdeoc_torch.pipelines import PFControl
from sdeoc_torch.systems import DuffingPF
from sdeoc_torch.bases import GaussianRBF


class CapturePF(PFControl):
    """PFControl that saves the Gram sums it estimates from, per rank, and exercises the plain helpers."""

    def __init__(self, dump: str = "", **kw):
        super().__init__(**kw)
        self.dump = dump

    def _estimate(self, system, basis, accs):
        rank, world = (dist.get_rank(), dist.get_world_size()) if dist.is_initialized() else (0, 1)
        out = {"grams": {k: a.state_dict() for k, a in accs.items()}}
        if world > 1:  # plain torch.distributed path on the Trainer's process group: 2-D system, 3 modes
            d = DuffingPF()
            b = GaussianRBF.grid(d.box, 4)
            modes = {"zero": "zero", "step": ("step", 0), "rand": "random", "gen": "zero"}
            pa = {k: GramAccumulator(b) for k in modes}
            pa["gen"] = GeneratorAccumulator(b, 0.01)  # gEDMD sums reduce the same way
            s = OneStepSampler(d, 0.01, 301, 10, seed=7, max_chunk_elements=64 * 10 * 2)
            out["plain_local"] = sharded_gram_pass(s, pa, modes, reduce=True)
            out["plain"] = {k: a.state_dict() for k, a in pa.items()}
            try:
                all_reduce_accumulators({"bad": object()})
            except Exception as e:
                out["error"] = f"{type(e).__name__}: {e}"
        torch.save(out, f"{self.dump}/grams_w{world}_r{rank}.pt")
        return super()._estimate(system, basis, accs)
'''

CONFIG = """
system:
  class_path: sdeoc_torch.systems.ScalarPF
method:
  class_path: ddp_capture.CapturePF
  init_args:
    dump: {dump}
    recipe: paper  # the paper's data (common noise, u = 0 / unit step, EDMD Gram sums): compared with direct sums
    basis:
      class_path: sdeoc_torch.basis_factories.RBFGrid
      init_args: {{num_per_dim: 31, scale: 1.4, width_factor: 1.0}}
    design: {{n_states: {n}, n_realizations: {r}, max_chunk_elements: {chunk}, seed: 3}}
    local: {{n_states: 100, n_realizations: 20}}
evaluate: false
trainer: {{enable_progress_bar: false, checkpoint_every_n_steps: 5}}
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _controller_values(out: Path) -> torch.Tensor:
    from sdeoc_torch.artifacts import load_controller

    return load_controller(out / "controller.safetensors")(torch.linspace(-10.0, 10.0, 201).reshape(-1, 1))


def test_two_process_gloo_run_equals_one_process(tmp_path, monkeypatch, train_module, repo_root):
    """train.py --trainer.devices 2 (Lightning launches the 2nd process; gloo on CPU) against one process."""
    (tmp_path / "ddp_capture.py").write_text(CAPTURE)
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(CONFIG.format(dump=tmp_path, n=N_STATES, r=N_REAL, chunk=CHUNK))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(repo_root)]),
           "MASTER_PORT": str(_free_port()), "OMP_NUM_THREADS": "1"}
    for k in ("RANK", "LOCAL_RANK", "NODE_RANK", "WORLD_SIZE", "GROUP_RANK"):
        env.pop(k, None)
    proc = subprocess.Popen([sys.executable, str(repo_root / "train.py"), "--config", str(cfg), "--out",
                             str(tmp_path / "ddp"), "--threads", "1", "--trainer.devices", "2"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=str(tmp_path))
    try:
        # meanwhile: the same run in this process (one process), and the plain references
        monkeypatch.syspath_prepend(str(tmp_path))
        args = ["--config", str(cfg), "--out", str(tmp_path / "one"), "--threads", "1"]
        train_module.main(args)
        first = torch.load(tmp_path / "grams_w1_r0.pt")
        u_first = _controller_values(tmp_path / "one")
        # resuming the finished run: the stream stage replays its checkpointed sums (no chunk counted twice),
        # the step stages without a checkpointable state are recomputed (the same controller up to the solver);
        # --overwrite: a finished run's folder is refused without it
        train_module.main([*args, "--trainer.resume", "true", "--overwrite"])
        again = torch.load(tmp_path / "grams_w1_r0.pt")
        for k in first["grams"]:
            assert torch.equal(again["grams"][k]["S_xy"], first["grams"][k]["S_xy"])
            assert again["grams"][k]["n_pairs"] == first["grams"][k]["n_pairs"]
        assert _rel(_controller_values(tmp_path / "one"), u_first) <= 1e-6  # re-solved: to the solver's tolerance
        system = ScalarPF()
        basis = GaussianRBF.grid(torch.tensor([[-14.0, 14.0]]), 31)
        ref = _direct_grams(system, basis, N_STATES, N_REAL, 3, {"zero": "zero", "step0": ("step", 0)},
                            box=[[-14.0, 14.0]], states="grid")  # PFControl's default initial states
        d = DuffingPF()
        plain_ref = _direct_grams(d, GaussianRBF.grid(d.box, 4), 301, 10, 7,
                                  {"zero": "zero", "step": ("step", 0), "rand": "random"}, chunk=64 * 10 * 2)
        log, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, log[-3000:]
    one = torch.load(tmp_path / "grams_w1_r0.pt")
    r0, r1 = torch.load(tmp_path / "grams_w2_r0.pt"), torch.load(tmp_path / "grams_w2_r1.pt")
    for k, acc in ref.items():
        for name in ("S_xx", "S_xy"):
            truth = getattr(acc, name)
            assert _rel(r0["grams"][k][name], truth) <= 1e-12  # 2 processes vs a direct one-process pass
            assert _rel(one["grams"][k][name], truth) <= 1e-12
            assert torch.equal(r0["grams"][k][name], r1["grams"][k][name])  # every rank holds the same sums
        for g in (r0["grams"][k], r1["grams"][k]):  # exact counts: no state padded in or counted twice
            assert (g["n_states"], g["n_pairs"]) == (N_STATES, N_STATES * N_REAL)
    # the plain helper under the same 2-process group: disjoint shards, exact counts, sums to 1e-12
    assert r0["plain_local"][0] + r1["plain_local"][0] == 301
    gen = GeneratorAccumulator(GaussianRBF.grid(d.box, 4), 0.01)
    for c in OneStepSampler(d, 0.01, 301, 10, seed=7, max_chunk_elements=64 * 10 * 2).chunks():
        gen.update(c)
    plain_ref["gen"] = gen
    for k, acc in plain_ref.items():
        for name in ("S_xx", "S_xy", "S_b", "S_a"):
            if hasattr(acc, name):
                assert _rel(r0["plain"][k][name], getattr(acc, name)) <= 1e-12
        assert (r1["plain"][k]["n_states"], r1["plain"][k]["n_pairs"]) == (301, 3010)
    assert "cannot be reduced" in r0["error"] and "cannot be reduced" in r1["error"]
    # the checkpoint holds both ranks' partial (unreduced) sums; rank 1 took one empty step per mode
    ck = torch.load(tmp_path / "ddp" / "checkpoints" / "00_data" / "last.ckpt", weights_only=False)["sdeoc_stage"]
    assert ck["world_size"] == 2 and [r["accumulators"]["zero"]["n_states"] for r in ck["ranks"]] == [513, 512]
    assert sum(m == "__pad__" for m, _ in ck["ranks"][1]["done"]) == 2
    # the fits downstream ran replicated; rank 0 alone wrote the outputs, equal to the one-process run's
    u1, u2 = _controller_values(tmp_path / "one"), _controller_values(tmp_path / "ddp")
    assert _rel(u2, u1) <= 1e-6  # convex solves on inputs equal to ~1e-16: agree to the solver's tolerance
    m1 = json.loads((tmp_path / "one" / "metrics.json").read_text())
    m2 = json.loads((tmp_path / "ddp" / "metrics.json").read_text())
    assert math.isclose(m2["program"]["objective"], m1["program"]["objective"], rel_tol=1e-6)
    assert len(list((tmp_path / "ddp" / "tensorboard").glob("events.out.tfevents.*"))) == 1


def test_cli_rejects_ddp_with_plain_runner(tmp_path, train_module):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(textwrap.dedent("""
        system: {class_path: sdeoc_torch.systems.ScalarPF}
        method: {class_path: sdeoc_torch.pipelines.PFControl}
    """))
    with pytest.raises(SystemExit):
        train_module.main(
            ["--config", str(cfg), "--out", str(tmp_path / "o"), "--runner", "plain", "--trainer.devices", "2"]
        )


# ------------------------------------------------------------------------------------------------- GPU bench
def test_gpu_bench_small_on_cpu(tmp_path):
    from benchmarks import gpu_bench

    out = tmp_path / "b.json"
    res = gpu_bench.main(["--small", "--device", "cpu", "--out", str(out), "--threads", "1"])
    assert json.loads(out.read_text()) == json.loads(json.dumps(res))
    g = res["gram"]
    assert g["fraction"] == 1.0 and g["pairs_done"] == g["N"] * g["R"] and g["check_rel_diff"] <= 1e-12
    # trace G = mean_i sum_k psi_k(x_i)^2 recomputed in numpy from the basis definition (s = std)
    system = gpu_bench.VanDerPol3PF()
    basis = GaussianRBF.grid(system.box, gpu_bench.SMALL["per_dim"], width=gpu_bench.SMALL["width"])
    x = OneStepSampler(system, 0.01, g["N"], g["R"], seed=0).initial_states().numpy()
    c, s = basis.centers.numpy(), basis.widths.numpy()
    psi = np.exp(-(((x[:, None, :] - c[None]) / s[None]) ** 2).sum(-1) / 2)
    assert math.isclose(g["trace_G"], float((psi**2).sum(1).mean()), rel_tol=1e-12)
    assert [r["K"] for r in res["nsdmd"]] == [16, 27]
    for r in res["nsdmd"]:
        assert all(r["converged"]) and r["min_entry"] >= 0.0 and r["max_column_sum_error"] <= 1e-12
