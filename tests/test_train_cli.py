"""train.py driven in-process on tiny configs; the Lightning layer's checkpoint/resume of streamed Gram sums."""

from __future__ import annotations

import json
import textwrap
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from sdeoc_torch.artifacts import load_controller, load_value
from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.pipelines import Pipeline, Reporter, Stage, StreamStage
from sdeoc_torch.systems import ScalarKPI, ScalarPF


# ------------------------------------------------------------------------------------------ Lightning resume
class _BoomError(RuntimeError):
    pass


class _SumAcc:
    """Test accumulator: sums of x and of y over all chunks (exactly comparable with a direct pass)."""

    def __init__(self, fail_after: int | None = None) -> None:
        self.sx = torch.zeros((), dtype=torch.float64)
        self.sy = torch.zeros((), dtype=torch.float64)
        self.updates = 0
        self.fail_after = fail_after

    def update(self, chunk) -> None:
        if self.fail_after is not None and self.updates >= self.fail_after:
            raise _BoomError("simulated crash")
        self.sx = self.sx + chunk.x.sum()
        self.sy = self.sy + chunk.y.sum()
        self.updates += 1

    def state_dict(self) -> dict:
        return {"sx": self.sx.clone(), "sy": self.sy.clone(), "updates": self.updates}

    def load_state_dict(self, st: dict) -> None:
        self.sx, self.sy, self.updates = st["sx"].clone(), st["sy"].clone(), int(st["updates"])


class _StreamOnly(Pipeline):
    def __init__(self, acc: dict[str, _SumAcc]) -> None:
        super().__init__()
        self.acc = acc

    def method_stages(self, system, reporter) -> Iterator[Stage]:
        sampler = OneStepSampler(system, 0.01, 640, 8, seed=3, max_chunk_elements=64 * 8)
        assert sampler.n_chunks() == 10
        yield StreamStage("data", sampler, {"zero": "zero", "step": ("step", 0)}, self.acc, finish=lambda: {})
        from sdeoc_torch.control.lqr import LinearFeedback

        self.controller = LinearFeedback(torch.ones(1, 1))


def test_stream_stage_checkpoint_resume_counts_every_chunk_once(tmp_path):
    from sdeoc_torch.lightning import TrainerOptions, run_with_trainer

    system = ScalarKPI()
    sampler = OneStepSampler(system, 0.01, 640, 8, seed=3, max_chunk_elements=64 * 8)
    ref = {k: _SumAcc() for k in ("zero", "step")}
    for k, inputs in (("zero", "zero"), ("step", ("step", 0))):
        for c in sampler.chunks(inputs=inputs):
            ref[k].update(c)
    assert ref["zero"].updates == 10

    opts = TrainerOptions(enable_progress_bar=False, checkpoint_every_n_steps=3)
    acc = {"zero": _SumAcc(), "step": _SumAcc(fail_after=4)}  # crashes at the 15th chunk overall
    with pytest.raises(_BoomError):
        run_with_trainer(_StreamOnly(acc), system, tmp_path, Reporter(), options=opts)
    assert acc["step"].updates == 4
    # resume from the step-12 checkpoint with fresh accumulators: the checkpoint restores them
    acc2 = {"zero": _SumAcc(), "step": _SumAcc()}
    opts.resume = True
    run_with_trainer(_StreamOnly(acc2), system, tmp_path, Reporter(), options=opts)
    for k in ("zero", "step"):
        assert acc2[k].updates == 10
        torch.testing.assert_close(acc2[k].sx, ref[k].sx, rtol=1e-13, atol=0)
        torch.testing.assert_close(acc2[k].sy, ref[k].sy, rtol=1e-13, atol=0)
    # resuming a finished stage replays its final state and reduces nothing new
    acc3 = {"zero": _SumAcc(fail_after=0), "step": _SumAcc(fail_after=0)}
    run_with_trainer(_StreamOnly(acc3), system, tmp_path, Reporter(), options=opts)
    torch.testing.assert_close(acc3["step"].sy, ref["step"].sy, rtol=1e-13, atol=0)


# ------------------------------------------------------------------------------------------ the CLI
TINY_KPI = """
system:
  class_path: sdeoc_torch.systems.ScalarKPI
method:
  class_path: sdeoc_torch.pipelines.KPIControl
  init_args:
    basis:
      class_path: sdeoc_torch.basis_factories.MonomialBasis
      init_args: {degree: [0, 3], include_constant: true}
    k0: lqr
    design: {n_states: 120, n_realizations: 20, states: uniform}
    policy_iteration: {max_iter: 8}
evaluation: {n_paths: 64, T: 4.0, dt: 0.02, hjb_num: 61, plot_paths: 4}
trainer: {enable_progress_bar: false, checkpoint_every_n_steps: 0}
"""


def _write(tmp_path: Path, text: str, name: str = "cfg.yaml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def _events(out: Path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    files = list((out / "tensorboard").glob("events.out.tfevents.*"))
    assert files, "no event file written"
    ea = EventAccumulator(str(out / "tensorboard"), size_guidance={"images": 0, "scalars": 0})
    ea.Reload()
    return ea


def test_cli_kpi_end_to_end(tmp_path, capsys, train_module):
    cfg = _write(tmp_path, TINY_KPI)
    out = tmp_path / "run"
    res = train_module.main(["--config", str(cfg), "--out", str(out), "--method.init_args.design.n_states", "100"])
    # artifacts
    for name in ("controller.safetensors", "value.safetensors", "controller.pt2", "metrics.json", "config.yaml"):
        assert (out / name).is_file(), name
    assert not (out / "controller.pt").exists() and not (out / "value.pt").exists()
    assert "n_states: 100" in (out / "config.yaml").read_text()  # the command-line override is what ran
    ctrl = load_controller(out / "controller.safetensors")
    x = torch.linspace(-5, 5, 11, dtype=torch.float64)[:, None]
    u = ctrl(x)
    assert u.shape == (11, 1) and bool(torch.isfinite(u).all())
    # a stabilising law for dx = (0.01 x^3 + u) dt: pushes towards 0 on both sides
    assert float(u[0, 0]) > 0 > float(u[-1, 0])
    # it is the same function as the pipeline's in-memory policy
    torch.testing.assert_close(u, res["pipeline"].controller(x), rtol=0, atol=0)
    # the exported program is the same function, run by torch alone
    torch.testing.assert_close(torch.export.load(out / "controller.pt2").module()(x), u, rtol=1e-12, atol=1e-12)
    V = load_value(out / "value.safetensors")
    v = V(x)
    assert v.shape == (11,) and float(v[5].abs()) < 1e-6 and float(v.min()) > -1e-6
    m = json.loads((out / "metrics.json").read_text())
    assert m["system"] == "scalar_kpi" and m["wall_time_s"]["total"] > 0
    assert set(m["wall_time_s"]) >= {"identify", "policy_iteration", "evaluate", "total"}
    # event files: per-iteration scalars and figures
    ea = _events(out)
    tags = ea.Tags()
    assert "kpi/change" in tags["scalars"] and "kpi/spectral_abscissa" in tags["scalars"]
    steps = [e.step for e in ea.Scalars("kpi/spectral_abscissa")]
    assert steps == list(range(len(steps))) and len(steps) == m["kpi"]["iterations"]
    for img in ("figures/controller", "figures/value_iterations", "figures/trajectories"):
        assert img in tags["images"], img
        assert (out / "figures" / (img.removeprefix("figures/") + ".png")).is_file()
    printed = capsys.readouterr().out
    assert f"tensorboard --logdir {out}" in printed.splitlines()[-1]


def test_cli_refuses_a_finished_run_unless_overwrite(tmp_path, capsys, train_module):
    cfg = _write(tmp_path, TINY_KPI)
    out = tmp_path / "run"
    args = ["--config", str(cfg), "--out", str(out), "--evaluate", "false", "--runner", "plain"]
    train_module.main(args)
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    assert {"metrics.json", "controller.safetensors", "value.safetensors", "controller.pt2"} <= before.keys()
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        train_module.main(args)
    assert e.value.code != 0
    err = capsys.readouterr().err
    assert str(out) in err and "metrics.json" in err and "--overwrite" in err
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before  # nothing touched
    # a folder holding only a controller (a 0.1 one here) is a finished run too
    old = tmp_path / "old"
    old.mkdir()
    (old / "controller.pt").write_bytes(b"0.1 artifact")
    with pytest.raises(SystemExit):
        train_module.main(["--config", str(cfg), "--out", str(old), "--evaluate", "false", "--runner", "plain"])
    assert capsys.readouterr().err.count("controller.pt") == 1
    # --overwrite replaces the run and removes the old run's files the new one does not write
    res = train_module.main([*args[:4], "--overwrite", *args[4:]])
    assert res["paths"]["controller"] == out / "controller.safetensors"
    (out / "controller.pt").write_bytes(b"stale")
    train_module.main([*args, "--overwrite", "true"])
    assert not (out / "controller.pt").exists() and (out / "controller.safetensors").is_file()
    assert "overwrite: false" in (out / "config.yaml").read_text()  # a rerun of the saved config is refused again


def test_cli_bad_key_names_the_key(tmp_path, capsys, train_module):
    cfg = _write(tmp_path, TINY_KPI.replace("max_iter: 8", "max_itr: 8"))
    with pytest.raises(SystemExit) as e:
        train_module.main(["--config", str(cfg), "--out", str(tmp_path / "x")])
    assert e.value.code != 0
    assert "max_itr" in capsys.readouterr().err


def test_cli_old_flat_key_names_its_new_place(tmp_path, capsys, train_module):
    """A 0.1 config (flat keys) fails, and the message says where each key lives now."""
    old = TINY_KPI.replace("design: {n_states: 120, n_realizations: 20, states: uniform}", "n_states: 120")
    cfg = _write(tmp_path, old)
    with pytest.raises(SystemExit) as e:
        train_module.main(["--config", str(cfg), "--out", str(tmp_path / "x")])
    assert e.value.code != 0
    assert "n_states -> design.n_states" in capsys.readouterr().err
    cfg = _write(tmp_path, TINY_KPI, "c2.yaml")
    with pytest.raises(SystemExit) as e:
        train_module.main(["--config", str(cfg), "--out", str(tmp_path / "x"), "--method.init_args.n_states", "100"])
    assert e.value.code != 0
    assert "n_states -> design.n_states" in capsys.readouterr().err


def test_cli_bad_value_names_the_key(tmp_path, capsys, train_module):
    cfg = _write(tmp_path, TINY_KPI.replace("n_realizations: 20", "n_realizations: -3"))
    with pytest.raises(SystemExit):
        train_module.main(["--config", str(cfg), "--out", str(tmp_path / "x")])
    assert "n_realizations" in capsys.readouterr().err
    cfg = _write(tmp_path, TINY_KPI.replace("k0: lqr", "k0: lqq"), "c2.yaml")
    with pytest.raises(SystemExit):
        train_module.main(["--config", str(cfg), "--out", str(tmp_path / "x")])
    assert "k0" in capsys.readouterr().err
    cfg = _write(tmp_path, TINY_KPI.replace("n_states: 120", "n_states: many"), "c3.yaml")
    with pytest.raises(SystemExit):
        train_module.main(["--config", str(cfg), "--out", str(tmp_path / "x")])
    assert "n_states" in capsys.readouterr().err


def test_print_config(tmp_path, capsys, train_module):
    cfg = _write(tmp_path, TINY_KPI)
    with pytest.raises(SystemExit) as e:
        train_module.main(["--config", str(cfg), "--print_config"])
    assert e.value.code in (0, None)
    text = capsys.readouterr().out
    assert "class_path: sdeoc_torch.pipelines.KPIControl" in text and "n_realizations: 20" in text


USER_MODULE = '''
import torch
from sdeoc_torch.systems import ControlAffineSDE


class DampedScalar(ControlAffineSDE):
    """dx = (-c x + u) dt + s x dW, q = x^2 (a user's own system, outside the library)."""

    def __init__(self, c: float = 0.5, sigma: float = 0.1, r: float = 1.0, box: list = (-2.0, 2.0)) -> None:
        self.c = float(c)
        super().__init__(n=1, m=1, p=1, sigma=sigma, r=r, box=box, name="damped_scalar", q_matrix=[[1.0]])

    def f(self, x):
        return -self.c * x

    def g(self, x):
        return torch.ones(x.shape[0], 1, 1, dtype=x.dtype, device=x.device)

    def noise(self, x):
        return x[:, :, None]
'''


def test_user_defined_system_by_import_path(tmp_path, monkeypatch, train_module):
    mod_dir = tmp_path / "userpkg"
    mod_dir.mkdir()
    (mod_dir / "my_sde_mod.py").write_text(USER_MODULE)
    monkeypatch.syspath_prepend(str(mod_dir))
    text = TINY_KPI.replace("sdeoc_torch.systems.ScalarKPI", "my_sde_mod.DampedScalar\n  init_args: {c: 0.7}")
    text = text.replace("k0: lqr", "k0: zero")
    cfg = _write(tmp_path, text)
    out = tmp_path / "run"
    res = train_module.main(["--config", str(cfg), "--out", str(out), "--evaluate", "false", "--runner", "plain"])
    sysobj = res["pipeline"].system
    assert type(sysobj).__name__ == "DampedScalar" and sysobj.c == 0.7
    # LQ problem with multiplicative noise: V = P x^2 with 2 (-c) P + s^2 P + 1 - P^2 / r = 0 (scalar Riccati)
    c, s, r = 0.7, 0.1, 1.0
    a = -2 * c + s**2
    P = r * (a + (a * a + 4 / r) ** 0.5) / 2
    V = load_value(out / "value.safetensors")
    x = torch.tensor([[1.0]], dtype=torch.float64)
    assert abs(float(V(x)) - P) < 0.05 * P
    u = load_controller(out / "controller.safetensors")(x)
    assert abs(float(u) + P / r) < 0.1 * P / r


TINY_PF_MODEL = """
system:
  class_path: sdeoc_torch.systems.ScalarPF
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    basis:
      class_path: sdeoc_torch.basis_factories.RBFGrid
      init_args: {num_per_dim: 41, scale: 1.4}
    estimation: {generators: model}
    local: {n_states: 100, n_realizations: 50}
trainer: {enable_progress_bar: false, checkpoint_every_n_steps: 0}
"""


def test_cli_pf_box_selection_from_the_config(tmp_path, train_module):
    """``selection`` reaches PFControl from YAML; the Lightning runner runs every candidate's stages and the run
    keeps one (every candidate reported in metrics.json)."""
    text = TINY_PF_MODEL.replace("    local: {n_states: 100, n_realizations: 50}\n",
                                 "    local: {n_states: 100, n_realizations: 50}\n"
                                 "    selection: {scales: [1.4, 1.0], check: {paths: 32, T: 5.0}}\n")
    out = tmp_path / "sel"
    train_module.main(["--config", str(_write(tmp_path, text)), "--out", str(out), "--evaluate", "false"])
    m = json.loads((out / "metrics.json").read_text())
    record = m["basis_selection"]
    assert [c["scale"] for c in record["candidates"]] == [1.4, 1.0] and record["chosen_scale"] in (1.4, 1.0)
    assert {"program", "box1_program", "closed_loop", "box1_closed_loop", "selection"} <= set(m["wall_time_s"])
    assert load_controller(out / "controller.safetensors") is not None


def test_cli_pf_model_based_matches_hjb_away_from_origin(tmp_path, train_module):
    """Model-based generators: the P-F law agrees with the independent grid-HJB optimum for |x| in [3, 8]."""
    from sdeoc_torch.reference import solve_hjb_grid

    out = tmp_path / "pf"
    train_module.main(["--config", str(_write(tmp_path, TINY_PF_MODEL)), "--out", str(out), "--evaluate", "false"])
    ctrl = load_controller(out / "controller.safetensors")
    x = torch.tensor([[3.0], [5.0], [8.0], [-3.0], [-8.0]], dtype=torch.float64)
    ref = solve_hjb_grid(ScalarPF(), num=201)
    u, u_star = ctrl(x), ref.policy(x)
    assert bool(((u - u_star).abs() <= 0.15 * u_star.abs()).all()), (u.T, u_star.T)
    ea = _events(out)
    for tag in ("program/objective", "program/solve_time_s", "program/optimal"):
        assert tag in ea.Tags()["scalars"], tag
    assert ea.Scalars("program/optimal")[0].value == 1.0
    assert "figures/density" in ea.Tags()["images"]
    m = json.loads((out / "metrics.json").read_text())
    assert m["program"]["status"] == "optimal" and m["wall_time_s"]["program"] > 0
