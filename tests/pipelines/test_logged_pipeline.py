"""Logged data through the pipelines and train.py: P-F and KPI end to end from a file, a task without dynamics,
the agreement of task and system, and estimation that never calls the system."""

from __future__ import annotations

import json
import math
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

import sdeoc_torch as st
from sdeoc_torch.control import BlendedController, BoxWeight, CoveredController
from sdeoc_torch.evaluation import evaluate_controllers
from sdeoc_torch.operators import generators_from_transitions
from sdeoc_torch.options import EstimationOptions, LocalLQROptions
from sdeoc_torch.pipelines import LoggedData, LogSource, PFControl, RBFGrid, run_pipeline
from sdeoc_torch.progress import current
from sdeoc_torch.systems import DuffingPF, Luo2dKPI
from sdeoc_torch.task import NoDynamicsError, Task
from sdeoc_torch.transitions import TransitionData, save_transitions

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


#: the regression of the generators on the log itself (the default fits an SDE to it instead)
_REGRESSION = LoggedData(model="generators")


def _log(system, n: int, path: Path, seed: int = 0) -> Path:
    opts = st.ExplorationOptions(amplitude=5.0, hold=5, episode_length=100, n_transitions=n, seed=seed)
    save_transitions(path, st.collect(system, opts, dt=0.01))
    return path


@pytest.fixture(scope="module")
def duffing_log(tmp_path_factory) -> Path:
    return _log(DuffingPF(), 20000, tmp_path_factory.mktemp("logs") / "duffing.npz")


@pytest.fixture(scope="module")
def luo_log(tmp_path_factory) -> Path:
    return _log(Luo2dKPI(), 20000, tmp_path_factory.mktemp("logs") / "luo.npz")


@pytest.fixture(scope="module")
def train_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("train_cli", Path(__file__).resolve().parents[2] / "train.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


_PF = """
system: {class_path: sdeoc_torch.systems.DuffingPF}
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    basis: {class_path: sdeoc_torch.basis_factories.RBFGrid, init_args: {num_per_dim: 6}}
data: {model: generators}
evaluation: {n_paths: 40, T: 4.0, dt: 0.01, hjb_num: [31, 31], plot_paths: 0, baselines: [lqr_linearization]}
"""

_KPI = """
system: {class_path: sdeoc_torch.systems.Luo2dKPI}
method:
  class_path: sdeoc_torch.pipelines.KPIControl
  init_args:
    basis: {class_path: sdeoc_torch.basis_factories.MonomialBasis, init_args: {degree: [1, 4]}}
    policy_iteration: {closed_loop: projected}
data: {held_out: 0.25, split_seed: 3, model: generators}
evaluation: {n_paths: 100, T: 6.0, dt: 0.01, hjb_num: [41, 41], plot_paths: 0, baselines: [analytic]}
"""


def _config(tmp_path: Path, text: str, name: str = "cfg.yaml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def test_pf_from_a_log_through_train_py(tmp_path, duffing_log, train_module) -> None:
    cfg = _config(tmp_path, _PF)
    res = train_module.main(["--config", str(cfg), "--data", str(duffing_log), "--out", str(tmp_path / "run"),
                             "--runner", "plain"])
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    # the split counts whole episodes of 100 steps: 200 episodes, a fifth of them held out
    assert metrics["data"]["N_train"] + metrics["data"]["N_held"] == 20000
    assert metrics["data"]["N_held"] == 40 * 100
    assert metrics["generators"]["n_transitions"] == metrics["data"]["N_train"]
    assert metrics["generators"]["mass_correction"] is True
    assert len(metrics["validation"]["relative"]) == 36
    # the basis lies on the central 99% of the logged states, per axis (numpy's quantiles of the whole log: the
    # split moves them a little), widened to hold D = [-2, 2]^2, not on the default 1.8 x D = [-3.6, 3.6]^2
    box = torch.tensor(metrics["recipe"]["basis_box"])
    x = np.load(duffing_log)["x"]
    q = np.quantile(x, [0.005, 0.995], axis=0).T
    expected = torch.tensor(np.stack([np.minimum(q[:, 0], -2.0), np.maximum(q[:, 1], 2.0)], axis=1))
    assert torch.allclose(box, expected, atol=0.15)
    # the law hands over to the local LQR only where the log is thin: most of D is covered
    assert 0.5 < metrics["program"]["coverage"]["mean_weight_on_box"] <= 1.0
    ev = metrics["evaluation"]["scores"]["method"]
    assert ev["stabilised"] >= 0.9
    assert (tmp_path / "run" / "controller.safetensors").is_file()
    assert res["pipeline"].source is not None


def test_kpi_from_a_log_through_train_py(tmp_path, luo_log, train_module) -> None:
    cfg = _config(tmp_path, _KPI)
    train_module.main(["--config", str(cfg), "--data", str(luo_log), "--out", str(tmp_path / "run")])
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["data"]["held_out"] == 0.25 and metrics["data"]["split_seed"] == 3
    assert 0 < metrics["data"]["N_in_box"] <= metrics["data"]["N_train"]
    assert metrics["generators"]["data"] == "transitions"
    score = metrics["evaluation"]["scores"]["method"]
    # J* is the Monte Carlo of the grid-HJB law on the same paths
    assert score["stabilised"] == 1.0
    assert score["ratio"] < 1.05
    assert (tmp_path / "run" / "value.safetensors").is_file()


def test_kpi_on_the_sde_fitted_to_a_log(tmp_path, luo_log, train_module) -> None:
    """The default: a control-affine SDE fitted to the log, KPI's designed recipe on it with the model's own rows,
    the model validated on the held-out episodes, the true system judging only."""
    cfg = _config(tmp_path, """
        system: {class_path: sdeoc_torch.systems.Luo2dKPI}
        method: {class_path: sdeoc_torch.pipelines.KPIControl}
        evaluation: {n_paths: 100, T: 6.0, dt: 0.01, hjb_num: [41, 41], plot_paths: 0, baselines: [analytic]}
        """)
    res = train_module.main(["--config", str(cfg), "--data", str(luo_log), "--out", str(tmp_path / "run"),
                             "--runner", "plain"])
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert {"data", "sde_fit", "identify", "policy_iteration", "validation"} <= set(res["pipeline"].timings)
    val = metrics["validation"]
    assert len(val["relative"]) == 2 and val["model"]["noise_free_origin"] is True
    # the held-out residual has the size of the fitted noise, and no less on held-out rows than on training rows
    assert 0.8 < val["noise_calibration"] < 1.25
    assert val["relative_max"] < 1.0 and val["relative_max"] >= 0.95 * max(val["train_relative"])
    score = metrics["evaluation"]["scores"]["method"]
    assert score["stabilised"] == 1.0 and score["ratio"] < 1.05


def test_a_task_without_dynamics(tmp_path, luo_log, train_module) -> None:
    text = _KPI.replace("system: {class_path: sdeoc_torch.systems.Luo2dKPI}",
                        "task: {n: 2, m: 1, box: [[-2.0, 2.0], [-2.0, 2.0]], q_matrix: [[1.0, 0.0], [0.0, 1.0]], "
                        "r: 1.0, name: luo_task}")
    cfg = _config(tmp_path, text)
    train_module.main(["--config", str(cfg), "--data", str(luo_log), "--out", str(tmp_path / "run")])
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["system"] == "luo_task"
    assert "evaluation" not in metrics  # nothing to simulate: held-out validation instead
    val = metrics["validation"]
    assert len(val["relative"]) == 14 and val["n_held"] == metrics["data"]["N_held"]
    assert (tmp_path / "run" / "figures" / "validation.png").is_file()
    ctrl = st.load_controller(tmp_path / "run" / "controller.safetensors")
    # the learned law of a task judged afterwards by the true system
    res = evaluate_controllers(Luo2dKPI(), {"method": ctrl}, n_paths=100, T=6.0, dt=0.01, seed=1, reference=True)
    assert res.scores["method"].stabilised == 1.0 and res.scores["method"].ratio < 1.05


def test_a_task_without_dynamics_on_the_fitted_sde(tmp_path, luo_log, train_module) -> None:
    cfg = _config(tmp_path, """
        task: {n: 2, m: 1, box: [[-2.0, 2.0], [-2.0, 2.0]], q_matrix: [[1.0, 0.0], [0.0, 1.0]], r: 1.0, name: t}
        method: {class_path: sdeoc_torch.pipelines.KPIControl}
        """)
    train_module.main(["--config", str(cfg), "--data", str(luo_log), "--out", str(tmp_path / "run"),
                       "--runner", "plain"])
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["system"] == "t" and "evaluation" not in metrics
    assert len(metrics["validation"]["relative"]) == 2  # the model's one-step prediction of each coordinate
    ctrl = st.load_controller(tmp_path / "run" / "controller.safetensors")
    res = evaluate_controllers(Luo2dKPI(), {"method": ctrl}, n_paths=100, T=6.0, dt=0.01, seed=1, reference=True)
    assert res.scores["method"].stabilised == 1.0 and res.scores["method"].ratio < 1.05


def test_task_and_system_must_agree(tmp_path, luo_log, train_module, capsys) -> None:
    text = _KPI + "task: {n: 2, m: 1, box: [[-3.0, 3.0], [-2.0, 2.0]], q_matrix: [[1.0, 0.0], [0.0, 1.0]]}\n"
    cfg = _config(tmp_path, text)
    with pytest.raises(SystemExit):
        train_module.main(["--config", str(cfg), "--data", str(luo_log), "--out", str(tmp_path / "run")])
    assert "disagree" in capsys.readouterr().err


def test_a_task_needs_a_log(tmp_path, train_module, capsys) -> None:
    text = _KPI.replace("data: {held_out: 0.25, split_seed: 3, model: generators}\n", "").replace(
        "system: {class_path: sdeoc_torch.systems.Luo2dKPI}", "task: {n: 2, m: 1, box: [[-2, 2], [-2, 2]], r: 1.0, "
        "q_matrix: [[1, 0], [0, 1]]}")
    with pytest.raises(SystemExit):
        train_module.main(["--config", str(_config(tmp_path, text)), "--out", str(tmp_path / "run")])
    assert "needs a log" in capsys.readouterr().err


class _WatchedDuffing(DuffingPF):
    """Duffing whose dynamics raise when called inside a method stage, and record every call's stage."""

    method_stages = ("data", "generators", "local_lqr", "program", "identify", "policy_iteration")

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[str | None] = []

    def _watch(self, what: str) -> None:
        stage = current()
        self.calls.append(None if stage is None else stage.name)
        if stage is not None and stage.name in self.method_stages:
            raise RuntimeError(f"{what} called during the {stage.name!r} stage")

    def f(self, x):
        self._watch("f")
        return super().f(x)

    def g(self, x):
        self._watch("g")
        return super().g(x)

    def noise(self, x):
        self._watch("noise")
        return super().noise(x)


@pytest.mark.parametrize("model", ["generators", "sde"])
def test_estimation_never_calls_the_system(duffing_log, model) -> None:
    system = _WatchedDuffing()
    pipe = PFControl(basis=RBFGrid(num_per_dim=6)).use_log(LogSource(LoggedData(path=str(duffing_log), model=model)))
    cfg = st.pipelines.EvaluationConfig(n_paths=40, T=4.0, dt=0.01, hjb_num=[31, 31], plot_paths=0, baselines=[])
    run_pipeline(pipe, system, evaluation=cfg)
    assert not [c for c in system.calls if c in system.method_stages]
    # every call of the dynamics comes from the judge (or from the diagnostics of the finished law, no stage)
    assert {c for c in system.calls} <= {None, "reference", "evaluate"}
    assert ("sde_fit" in pipe.timings) == (model == "sde")
    assert "evaluate" in system.calls  # the judge simulated the system, after the estimation
    assert isinstance(pipe.system, _WatchedDuffing) and isinstance(pipe.source.task, Task)
    # the law judged afterwards by a normal system
    res = evaluate_controllers(DuffingPF(), {"method": pipe.controller}, n_paths=40, T=4.0, dt=0.01, seed=2)
    score = res.scores["method"]
    # x0 ~ U(D) has mean norm ~1.5: in 4 s every path is pulled well in (a 6 x 6 basis from a small log)
    assert math.isfinite(score.J) and score.n_diverged == 0 and score.mean_final_norm < 0.5


def test_a_log_that_covers_part_of_the_box(tmp_path) -> None:
    """Episodes that start in the left half of D and stay there under small inputs: the functions on the right
    that see no data are pruned (the regression could not estimate them), and the law is the local LQR where the
    log never went and the P-F law where it is dense."""
    system = DuffingPF()
    opts = st.ExplorationOptions(amplitude=1.0, hold=5, episode_length=50, n_transitions=30000, seed=4,
                                 start_box=[[-2.0, 0.3], [-1.0, 1.0]])
    log = st.collect(system, opts, dt=0.01)
    assert float(log.x[:, 0].max()) < 1.0  # the log never reaches the right of D
    pipe = PFControl(basis=RBFGrid(num_per_dim=8)).use_log(LogSource(log, options=_REGRESSION))
    cfg = st.pipelines.EvaluationConfig(n_paths=20, T=2.0, dt=0.01, hjb_num=[31, 31], plot_paths=0, baselines=[])
    run_pipeline(pipe, system, evaluation=cfg)
    assert pipe.metrics["recipe"]["removed_without_data"] > 0
    ctrl = pipe.controller
    assert isinstance(ctrl, CoveredController)
    right = torch.tensor([[1.8, 0.0], [1.8, 1.5], [2.0, -1.0]], dtype=torch.float64)
    assert float(ctrl.weight(right).max()) < 0.5  # mostly the local LQR where the log never went
    assert float(ctrl.weight(log.x[:5000]).median()) > 0.95  # the P-F law where the log is
    off = PFControl(basis=RBFGrid(num_per_dim=8), local=LocalLQROptions(coverage_share=0.0)).use_log(
        LogSource(log, options=_REGRESSION))
    run_pipeline(off, system, evaluation=cfg)
    # share 0: no hand-over for thin data, only past the outermost bumps (1 on the centres' box)
    assert isinstance(off.controller, CoveredController) and isinstance(off.controller.inner, BlendedController)
    assert isinstance(off.controller.weight, BoxWeight) and float(off.controller.weight(log.x[:5000]).median()) == 1.0


def test_task_refuses_dynamics_and_reads_its_cost() -> None:
    task = Task(2, 1, [[-2, 2], [-1, 1]], q_matrix=[[2.0, 0.0], [0.0, 1.0]], r=0.5)
    x = torch.tensor([[1.0, 2.0], [0.5, -1.0]], dtype=torch.float64)
    assert torch.allclose(task.q(x), torch.tensor([6.0, 1.5], dtype=torch.float64))
    for call in (task.f, task.g, task.noise):
        with pytest.raises(NoDynamicsError, match="task without dynamics"):
            call(x)
    assert task.noise_vanishes_at_origin() and not Task(1, 1, [-1, 1], q_matrix=[[1.0]], discount=0.1
                                                        ).noise_vanishes_at_origin()
    by_name = Task(1, 1, [-1, 1], q="math:fabs")  # any importable (B, n) -> (B,) function
    assert by_name.q(torch.tensor([-3.0])) == 3.0
    with pytest.raises(st.ValidationError, match="exactly one state cost"):
        Task(1, 1, [-1, 1])
    with pytest.raises(st.ValidationError, match="positive semidefinite"):
        Task(1, 1, [-1, 1], q_matrix=[[-1.0]])
    with pytest.raises(st.ValidationError, match="module:function"):
        Task(1, 1, [-1, 1], q="no_colon")
    view = Task.from_system(DuffingPF())
    assert view.n == 2 and view.r == DuffingPF().r and torch.equal(view.box, DuffingPF().box)
    with pytest.raises(NoDynamicsError):
        view.f(x)


def test_held_out_prediction_error_of_a_linear_sde() -> None:
    """dx = (a x + b u) dt + s dW: for the observable x the best one-step prediction leaves the noise, RMS
    s sqrt(dt); persistence also misses the drift, RMS sqrt(E[(a x + b u)^2] dt^2 + s^2 dt)."""
    a, b, s, dt, N = -1.0, 2.0, 0.3, 0.01, 200000
    gen = torch.Generator().manual_seed(0)
    x = 2 * torch.rand(N, 1, generator=gen, dtype=torch.float64) - 1
    u = 2 * torch.rand(N, 1, generator=gen, dtype=torch.float64) - 1
    drift = a * x + b * u
    y = x + drift * dt + s * dt**0.5 * torch.randn(N, 1, generator=gen, dtype=torch.float64)
    data = TransitionData(x, u, y, dt, episode=torch.arange(N) // 1000)
    basis = st.bases.Monomials(1, degree=(0, 1))  # [1, x]: L_u x = a x + b u needs the constant
    source = LogSource(data, Task(1, 1, [-1, 1], q_matrix=[[1.0]]), LoggedData(held_out=0.3, split_seed=1))
    source.task_for(None)
    source.load()
    gens = generators_from_transitions(source.splits()[0], basis, kind="koopman",
                                       estimation=EstimationOptions(estimator="edmd", mass_correction=False))
    # psi(x)' L0 c and psi(x)' Lg c: the column of x holds (0, a) and (b, 0)
    assert gens.M0[1, 1].item() == pytest.approx(a, abs=0.15) and gens.Mg[0, 0, 1].item() == pytest.approx(b, abs=0.1)
    val = source.validate(gens, basis)
    held = source.splits()[1]
    expected0 = float(((a * held.x + b * held.u) ** 2).mean() * dt**2 + s**2 * dt) ** 0.5
    assert val["rmse"][0] == 0.0 and val["relative"][0] == 0.0  # the constant does not move
    assert val["rmse"][1] == pytest.approx(s * dt**0.5, rel=0.02)
    assert val["rmse_persistence"][1] == pytest.approx(expected0, rel=0.02)
    assert val["relative"][1] == pytest.approx(val["rmse"][1] / val["rmse_persistence"][1])


def test_a_divergence_on_the_fitted_model_says_what_to_change() -> None:
    from sdeoc_torch.errors import DivergenceError
    from sdeoc_torch.pipelines import KPIControl

    err = DivergenceError("KPI: Monte Carlo check failed", diagnosis={"stage": "check"})
    pipe = KPIControl()
    assert pipe.on_fitted_model(err) is err  # designed data: the simulator itself was checked
    log = st.collect(DuffingPF(), st.ExplorationOptions(amplitude=5.0, hold=5, episode_length=100,
                                                        n_transitions=20000, seed=1), dt=0.01)
    source = LogSource(log)
    source.task_for(DuffingPF())
    source.load()
    source.fit_model()
    assert isinstance(source.model, st.FittedSDE)
    pipe.use_log(source)
    told = pipe.on_fitted_model(err)
    assert isinstance(told, DivergenceError) and str(told).startswith(str(err))
    assert "data.model: generators" in str(told) and "data.sde.degree" in str(told)
    assert told.diagnosis == {"stage": "check", "on_fitted_model": True}


def _gain_log(gain, N: int = 200_000, seed: int = 0) -> TransitionData:
    """dx = (-x + gain(x) u) dt + 0.3 x dW on [-2, 2], independent transitions with inputs uniform in [-3, 3]."""
    gen = torch.Generator().manual_seed(seed)
    dt = 0.01
    x = 4 * torch.rand(N, 1, generator=gen, dtype=torch.float64) - 2
    u = 6 * torch.rand(N, 1, generator=gen, dtype=torch.float64) - 3
    y = x + (-x + gain(x) * u) * dt + 0.3 * x * dt**0.5 * torch.randn(N, 1, generator=gen, dtype=torch.float64)
    return TransitionData(x, u, y, dt, episode=torch.arange(N) // 1000)


def _fit_with_warnings(data: TransitionData, options: LoggedData) -> tuple[LogSource, dict, list[str]]:
    source = LogSource(data, Task(1, 1, [-2, 2], q_matrix=[[1.0]]), options)
    source.task_for(None)
    source.load()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = source.fit_model()
    return source, out, [str(w.message) for w in caught if issubclass(w.category, st.transitions.LoggedDataWarning)]


def test_a_fit_far_from_the_log_warns_what_to_change() -> None:
    """The sde_fit stage measures the fit's lack of fit on the held-out episodes. An input gain 1 / (1 + 4 x^2) is
    far from a cubic on [-2, 2]: "sde" keeps the model and the warning names what to change, "auto" (the default)
    turns to the regression of the generators and says so. A gain 1 + 0.5 x^2 is in the span: no warning, and
    "auto" keeps the fitted SDE."""
    far = _gain_log(lambda x: 1 / (1 + 4 * x**2))
    source, out, messages = _fit_with_warnings(far, LoggedData(held_out=0.3, split_seed=1, model="sde"))
    lof = source.model.meta["lack_of_fit"]
    assert lof["share"] > 0.05 and lof["z"] > 3 and out["sde/lack_of_fit"] == lof["share"]
    assert len(messages) == 1 and all(k in messages[0] for k in ("data.sde.degree", "data.sde.rbf_per_dim",
                                                                  "data.model: generators"))
    assert source.fits_sde and source.model_record()["used"] == "sde"
    source, _, messages = _fit_with_warnings(far, LoggedData(held_out=0.3, split_seed=1))
    assert LoggedData().model == "auto" and not source.fits_sde
    assert source.model_record() == {"requested": "auto", "used": "generators", "lack_of_fit": lof}
    assert len(messages) == 1 and "regress the generators on the log instead" in messages[0]
    source, _, messages = _fit_with_warnings(_gain_log(lambda x: 1 + 0.5 * x**2),
                                             LoggedData(held_out=0.3, split_seed=1))
    assert source.model.meta["lack_of_fit"]["z"] < 3 and messages == [] and source.fits_sde


def test_auto_runs_the_regression_route_after_a_fit_that_misses_the_log() -> None:
    """Through the pipeline: data, sde_fit, then P-F's regression stages on the log (its data stage not repeated);
    the validation judges the regressed generators, and metrics.json records the route."""
    from sdeoc_torch.pipelines import Reporter
    from sdeoc_torch.pipelines.base import _run_stage

    task = Task(1, 1, [-2, 2], q_matrix=[[1.0]])
    source = LogSource(_gain_log(lambda x: 1 / (1 + 4 * x**2)), task, LoggedData(held_out=0.3, split_seed=1))
    pipe = PFControl(basis=RBFGrid(num_per_dim=15)).use_log(source)
    names = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for stage in pipe.stages(None, Reporter()):
            _run_stage(stage, pipe.reporter)
            names.append(stage.name)
    assert names == ["data", "sde_fit", "generators", "local_lqr", "program", "validation"]
    assert pipe.metrics["log_model"]["used"] == "generators" and "noise_calibration" not in pipe.metrics["validation"]
    assert pipe.controller is not None


def test_a_divergence_after_the_fallback_says_the_fitted_sde_was_set_aside() -> None:
    from sdeoc_torch.errors import DivergenceError
    from sdeoc_torch.pipelines import KPIControl

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        source, _, _ = _fit_with_warnings(_gain_log(lambda x: 1 / (1 + 4 * x**2)),
                                          LoggedData(held_out=0.3, split_seed=1))
    pipe = KPIControl().use_log(source)
    assert pipe.regressed_log is source  # "auto" turned to the regression
    told = pipe.on_fitted_model(DivergenceError("KPI did not reach a stabilising policy", diagnosis={}))
    share = 100 * source.model.meta["lack_of_fit"]["share"]
    assert "set aside" in str(told) and f"{share:.1f}%" in str(told) and "data.model: sde" in str(told)
    assert told.diagnosis == {"on_fitted_model": True}
