"""Reliability: the bad-input table of docs/BAD_INPUT.md, one parametrised case per row. Each case calls a public
entry point with one bad argument and checks the library's error (class and the argument named in the message)."""

from __future__ import annotations

import math
import re
from typing import Any, ClassVar

import pytest
import torch
from torch.overrides import TorchFunctionMode
from torch.utils._pytree import tree_flatten

from sdeoc_torch.artifacts import load_controller
from sdeoc_torch.bases import GaussianRBF, Monomials
from sdeoc_torch.control.blending import BlendedController, LocalDensity
from sdeoc_torch.control.density_ocp import DensityController, DensityOCP
from sdeoc_torch.control.kpi import KoopmanPolicyIteration, PolynomialPolicy, ValueFunction
from sdeoc_torch.control.lqr import LinearFeedback
from sdeoc_torch.data import OneStepSampler, simulate
from sdeoc_torch.errors import ArtifactError, ValidationError
from sdeoc_torch.evaluation import evaluate_controllers
from sdeoc_torch.operators import (
    GeneratorAccumulator,
    GramAccumulator,
    edmd,
    estimate_generators,
    nsdmd,
    nsdmd_objective,
    pf_from_koopman,
)
from sdeoc_torch.options import DataDesign, EstimationOptions, ProgramOptions
from sdeoc_torch.pipelines import EvaluationConfig, PFControl
from sdeoc_torch.reference import solve_hjb_grid
from sdeoc_torch.systems import LinearSDE, ScalarKPI, ScalarPF, get_system

F64 = torch.float64
NAN, INF = math.nan, math.inf
S = ScalarPF()
RBF = GaussianRBF.grid([[-10, 10]], 5)
X = torch.zeros(4, 1, dtype=F64)
Y = torch.zeros(4, 3, 1, dtype=F64)
EYE = torch.eye(3, dtype=F64)


def _nan(t: torch.Tensor) -> torch.Tensor:
    t = t.clone()
    t.view(-1)[0] = NAN
    return t


def _gram(x, y, **kw):
    GramAccumulator(RBF, **kw).update_xy(x, y)


def _k(x):
    return -x


# (row id, callable, expected error, message must match)
CASES = [
    # systems constructors
    ("system r=0", lambda: ScalarPF(r=0.0), ValidationError, "r"),
    ("system r<0", lambda: ScalarPF(r=-1.0), ValidationError, "r"),
    ("system r=nan", lambda: ScalarPF(r=NAN), ValidationError, "r"),
    ("system sigma<0", lambda: ScalarPF(sigma=-0.1), ValidationError, "sigma"),
    ("system sigma=inf", lambda: ScalarPF(sigma=INF), ValidationError, "sigma"),
    ("system inverted box", lambda: ScalarPF(box=[[1.0, -1.0]]), ValidationError, "box"),
    ("system inf box", lambda: ScalarPF(box=[[-1.0, INF]]), ValidationError, "box"),
    ("system box wrong n", lambda: ScalarPF(box=[[-1.0, 1.0], [-1.0, 1.0]]), ValidationError, "box"),
    ("get_system unknown", lambda: get_system("nope"), ValidationError, "nope"),
    ("LinearSDE A non-square", lambda: LinearSDE(torch.zeros(2, 3), torch.zeros(2, 1)), ValidationError, "A"),
    # OneStepSampler
    ("sampler dt=0", lambda: OneStepSampler(S, 0.0, 10, 2), ValidationError, "dt"),
    ("sampler dt=nan", lambda: OneStepSampler(S, NAN, 10, 2), ValidationError, "dt"),
    ("sampler n_states=0", lambda: OneStepSampler(S, 0.01, 0, 2), ValidationError, "n_states"),
    ("sampler n_realizations=0", lambda: OneStepSampler(S, 0.01, 10, 0), ValidationError, "n_realizations"),
    ("sampler states NaN", lambda: OneStepSampler(S, 0.01, 4, 2, states=_nan(X)), ValidationError, "states"),
    ("sampler states wrong n", lambda: OneStepSampler(S, 0.01, 4, 2, states=torch.zeros(4, 2, dtype=F64)),
     ValidationError, "states"),
    ("sampler states int", lambda: OneStepSampler(S, 0.01, 4, 2, states=torch.zeros(4, 1, dtype=torch.long)),
     ValidationError, "states"),
    ("sampler states design unknown", lambda: OneStepSampler(S, 0.01, 4, 2, states="bogus"), ValidationError,
     "states"),
    ("sampler max_chunk_elements=0", lambda: OneStepSampler(S, 0.01, 4, 2, max_chunk_elements=0),
     ValidationError, "max_chunk_elements"),
    ("sampler inputs unknown", lambda: next(OneStepSampler(S, 0.01, 4, 2).chunks(inputs="bogus")),
     ValidationError, "inputs"),
    ("sampler step input out of range", lambda: next(OneStepSampler(S, 0.01, 4, 2).chunks(inputs=("step", 3))),
     ValidationError, "step"),
    # simulate
    ("simulate x0 NaN", lambda: simulate(S, _k, _nan(X), 1.0, 0.1), ValidationError, "x0"),
    ("simulate x0 empty", lambda: simulate(S, _k, X[:0], 1.0, 0.1), ValidationError, "x0"),
    ("simulate x0 wrong n", lambda: simulate(S, _k, torch.zeros(3, 2, dtype=F64), 1.0, 0.1), ValidationError, "x0"),
    ("simulate T=0", lambda: simulate(S, _k, X, 0.0, 0.1), ValidationError, "T"),
    ("simulate dt<0", lambda: simulate(S, _k, X, 1.0, -0.1), ValidationError, "dt"),
    ("simulate controller wrong shape", lambda: simulate(S, lambda x: torch.zeros(x.shape[0], 2, dtype=F64), X,
                                                         1.0, 0.1), ValidationError, "controller"),
    # bases
    ("rbf width 0", lambda: GaussianRBF(torch.zeros(2, 1), torch.zeros(2, 1)), ValidationError, "widths"),
    ("rbf width<0", lambda: GaussianRBF(torch.zeros(2, 1), -torch.ones(2, 1)), ValidationError, "widths"),
    ("rbf centers NaN", lambda: GaussianRBF(_nan(torch.zeros(2, 1)), torch.ones(2, 1)), ValidationError, "centers"),
    ("rbf centers/widths mismatch", lambda: GaussianRBF(torch.zeros(2, 1), torch.ones(3, 1)), ValidationError,
     "widths"),
    ("rbf grid inverted box", lambda: GaussianRBF.grid([[1, -1]], 5), ValidationError, "box"),
    ("rbf grid num 0", lambda: GaussianRBF.grid([[-1, 1]], 0), ValidationError, "num_per_dim"),
    ("rbf forward wrong n", lambda: RBF(torch.zeros(3, 2, dtype=F64)), ValidationError, "x"),
    ("rbf forward NaN", lambda: RBF(_nan(X)), ValidationError, "x"),
    ("monomials n=0", lambda: Monomials(0), ValidationError, "n"),
    ("monomials inverted degree", lambda: Monomials(1, degree=(3, 1)), ValidationError, "degree"),
    ("monomials forward wrong n", lambda: Monomials(2)(X), ValidationError, "x"),
    # Gram accumulation
    ("gram x NaN", lambda: _gram(_nan(X), Y), ValidationError, "x"),
    ("gram y inf", lambda: _gram(X, Y.clone().fill_(INF)), ValidationError, "y"),
    ("gram y missing realisation axis", lambda: _gram(X, X), ValidationError, "y"),
    ("gram x/y batch mismatch", lambda: _gram(X, Y[:2]), ValidationError, "y"),
    ("gram max_elements=0", lambda: GramAccumulator(RBF, max_elements=0), ValidationError, "max_elements"),
    ("gram G before data", lambda: GramAccumulator(RBF).G, ValidationError, "."),
    # estimators
    ("edmd G NaN", lambda: edmd(_nan(EYE), EYE), ValidationError, "G"),
    ("edmd G non-square", lambda: edmd(torch.zeros(3, 2, dtype=F64), EYE), ValidationError, "G"),
    ("edmd A wrong K", lambda: edmd(EYE, torch.eye(2, dtype=F64)), ValidationError, "A"),
    ("edmd reg<0", lambda: edmd(EYE, EYE, reg=-1.0), ValidationError, "reg"),
    ("edmd G zero", lambda: edmd(torch.zeros(3, 3, dtype=F64), EYE), ValidationError, "G"),
    ("nsdmd G NaN", lambda: nsdmd(_nan(EYE), EYE, EYE), ValidationError, "G"),
    ("nsdmd weighting unknown", lambda: nsdmd(EYE, EYE, EYE, weighting="bogus"), ValidationError, "weighting"),
    ("estimate_generators dt=0", lambda: estimate_generators(S, RBF, DataDesign(dt=0.0, n_states=10,
                                                                                n_realizations=2)),
     ValidationError, "design.dt"),
    ("estimate_generators n_states=0", lambda: estimate_generators(S, RBF, DataDesign(dt=0.01, n_states=0,
                                                                                      n_realizations=2)),
     ValidationError, "design.n_states"),
    ("estimate_generators kind unknown", lambda: estimate_generators(S, RBF, DataDesign(dt=0.01, n_states=10,
                                                                                        n_realizations=2),
                                                                     kind="bogus"),
     ValidationError, "kind"),
    ("estimate_generators estimator unknown", lambda: estimate_generators(S, RBF, DataDesign(dt=0.01, n_states=10,
                                                                                             n_realizations=2),
                                                                          EstimationOptions(estimator="bogus")),
     ValidationError, "estimator"),
    ("estimate_generators excitation unknown", lambda: estimate_generators(S, RBF, DataDesign(
        dt=0.01, n_states=10, n_realizations=2, excitation="ramp")), ValidationError, "design.excitation"),
    ("estimate_generators step_amplitude=0", lambda: estimate_generators(S, RBF, DataDesign(
        dt=0.01, n_states=10, n_realizations=2, amplitude=0.0)), ValidationError, "design.amplitude"),
    ("estimate_generators nsdmd symmetric", lambda: estimate_generators(S, RBF, DataDesign(
        dt=0.01, n_states=10, n_realizations=2, excitation="symmetric"), EstimationOptions(estimator="nsdmd")),
     ValidationError, "design.excitation"),
    ("PFControl excitation unknown", lambda: PFControl(design=DataDesign(excitation="ramp")), ValidationError,
     "design.excitation"),
    ("PFControl step_amplitude<0", lambda: PFControl(design=DataDesign(amplitude=-1.0)), ValidationError,
     "design.amplitude"),
    ("PFControl data_margin<0", lambda: PFControl(design=DataDesign(margin=-1.0)), ValidationError, "design.margin"),
    ("PFControl collocation=[1]", lambda: PFControl(program=ProgramOptions(collocation=[8, 1])), ValidationError,
     "program.collocation"),
    ("EvaluationConfig baseline unknown", lambda: EvaluationConfig(baselines=["lqr"]), ValidationError, "baselines"),
    # controller synthesis
    ("DensityOCP r=0", lambda: DensityOCP(M0=-EYE[:5, :5].new_ones(5, 5) * 0 - torch.eye(5, dtype=F64),
                                          Mg=torch.zeros(1, 5, 5, dtype=F64), basis=RBF, r=0.0), ValidationError, "r"),
    ("DensityOCP Mg wrong K", lambda: DensityOCP(M0=-torch.eye(5, dtype=F64), Mg=torch.zeros(1, 4, 4, dtype=F64),
                                                 basis=RBF, r=1.0), ValidationError, "Mg"),
    ("DensityOCP M0 NaN", lambda: DensityOCP(M0=_nan(-torch.eye(5, dtype=F64)), Mg=torch.zeros(1, 5, 5, dtype=F64),
                                             basis=RBF, r=1.0), ValidationError, "M0"),
    ("DensityOCP delta<0", lambda: DensityOCP(M0=-torch.eye(5, dtype=F64), Mg=torch.zeros(1, 5, 5, dtype=F64),
                                              basis=RBF, r=1.0, program=ProgramOptions(delta=-1.0)), ValidationError,
     "delta"),
    ("KPI dt=0", lambda: KoopmanPolicyIteration(ScalarKPI(), Monomials(1, (1, 2)),
                                                DataDesign(dt=0.0, n_states=10, n_realizations=2)),
     ValidationError, "design.dt"),
    ("KPI n_states=0", lambda: KoopmanPolicyIteration(ScalarKPI(), Monomials(1, (1, 2)),
                                                      DataDesign(n_states=0, n_realizations=2)),
     ValidationError, "design.n_states"),
    ("KPI basis wrong n", lambda: KoopmanPolicyIteration(ScalarKPI(), Monomials(2, (1, 2)),
                                                         DataDesign(n_states=10, n_realizations=2)),
     ValidationError, "basis"),
    ("KPI design not a DataDesign", lambda: KoopmanPolicyIteration(ScalarKPI(), Monomials(1, (1, 2)), {"dt": 0.01}),
     ValidationError, "design"),
    # reference and judging
    ("hjb num too small", lambda: solve_hjb_grid(S, num=2), ValidationError, "num"),
    ("hjb inverted box", lambda: solve_hjb_grid(S, num=11, box=[[1, -1]]), ValidationError, "box"),
    ("hjb margin<0", lambda: solve_hjb_grid(S, num=11, margin=-1.0), ValidationError, "margin"),
    ("evaluate n_paths=0", lambda: evaluate_controllers(S, {"k": _k}, n_paths=0, T=1.0, dt=0.1,
                                                        reference=False), ValidationError, "n_paths"),
    ("evaluate T=0", lambda: evaluate_controllers(S, {"k": _k}, n_paths=4, T=0.0, dt=0.1, reference=False),
     ValidationError, "T"),
    ("evaluate dt=nan", lambda: evaluate_controllers(S, {"k": _k}, n_paths=4, T=1.0, dt=NAN, reference=False),
     ValidationError, "dt"),
    ("evaluate no controllers", lambda: evaluate_controllers(S, {}, n_paths=4, T=1.0, dt=0.1, reference=False),
     ValidationError, "controllers"),
]


@pytest.mark.parametrize(("row", "call", "err", "match"), CASES, ids=[c[0] for c in CASES])
def test_bad_input_row(row, call, err, match):
    with pytest.raises(err, match=match):
        call()


# ---- devices (docs/BAD_INPUT.md "Devices"). CI has no GPU: tensors on the "meta" device (shapes, no data) stand in
# for a second device. Meta kernels do not all check their operands' devices (a meta @ cpu matmul returns meta), so
# the "follows the input" cases run under _SameDevice, which refuses any torch call whose tensor operands (other
# than 0-dim scalars, which CUDA also accepts from the CPU) lie on more than one device -- what a GPU kernel does.
META = torch.device("meta")
XM, YM = X.to(META), Y.to(META)


class _SameDevice(TorchFunctionMode):
    _MOVES: ClassVar[set[Any]] = {torch.Tensor.to, torch.Tensor.copy_, torch.Tensor.cpu, torch.Tensor.cuda,
                                  torch.Tensor.new_tensor}

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func not in self._MOVES:
            flat, _ = tree_flatten((args, kwargs))
            devices = {t.device for t in flat if isinstance(t, torch.Tensor) and t.dim() > 0}
            if len(devices) > 1:
                raise RuntimeError(f"{getattr(func, '__name__', func)} mixes devices {sorted(map(str, devices))}")
        return func(*args, **kwargs)


def test_same_device_mode_catches_what_meta_kernels_let_through():
    coef = torch.ones(2, 1, dtype=F64)
    assert (XM.expand(4, 2) @ coef).device.type == "meta"  # the meta kernel alone does not object
    with _SameDevice(), pytest.raises(RuntimeError, match="mixes devices"):
        XM.expand(4, 2) @ coef


def _after_cpu_chunk(acc):
    acc.update_xy(X + 0.1, Y + 0.2)
    return acc


DEVICE_CASES = [
    ("gram y on another device than x", lambda: GramAccumulator(RBF).update_xy(X, YM), "y", "x"),
    ("gram chunk on another device than the sums", lambda: _after_cpu_chunk(GramAccumulator(RBF)).update_xy(XM, YM),
     "x", "this accumulator's sums"),
    ("gram (generic basis) chunk on another device than the sums",
     lambda: _after_cpu_chunk(GramAccumulator(Monomials(1, (1, 2)))).update_xy(XM, YM), "x", "this accumulator's sums"),
    ("generator accumulator y on another device than x",
     lambda: GeneratorAccumulator(RBF, dt=0.01).update_xy(X, YM), "y", "x"),
    ("generator accumulator chunk on another device than the sums",
     lambda: _after_cpu_chunk(GeneratorAccumulator(RBF, dt=0.01)).update_xy(XM, YM), "x", "this accumulator's sums"),
    ("edmd A on another device than G", lambda: edmd(EYE, EYE.to(META)), "A", "G"),
    ("pf_from_koopman Lam on another device than K", lambda: pf_from_koopman(EYE, EYE.to(META)), "Lam", "K"),
    ("nsdmd A on another device than G", lambda: nsdmd(EYE, EYE.to(META), EYE), "A", "G"),
    ("nsdmd Lam on another device than G", lambda: nsdmd(EYE, EYE, EYE.to(META)), "Lam", "G"),
    ("nsdmd P0 on another device than G", lambda: nsdmd(EYE, EYE, EYE, P0=EYE.to(META)), "P0", "G"),
    ("nsdmd_objective P on another device than G", lambda: nsdmd_objective(EYE, EYE, EYE, EYE.to(META)), "P", "G"),
]


@pytest.mark.parametrize(("row", "call", "arg", "where"), DEVICE_CASES, ids=[c[0] for c in DEVICE_CASES])
def test_device_mismatch_row(row, call, arg, where):
    with pytest.raises(ValidationError, match=rf"^{arg} is on device meta, {re.escape(where)}.* on cpu: move it"):
        call()


def _modules_following_the_input():
    mono = Monomials(1, (1, 2))
    dc = DensityController(RBF, torch.ones(RBF.K, dtype=F64), torch.ones(RBF.K, 1, dtype=F64))
    fb = LinearFeedback(torch.ones(1, 1, dtype=F64))
    loc = LocalDensity.from_radius(torch.eye(1, dtype=F64), 1.0)
    vf = ValueFunction(mono, torch.ones(2, dtype=F64))
    return [
        ("GaussianRBF forward", RBF, (4, RBF.K)),
        ("GaussianRBF jacobian", RBF.jacobian, (4, RBF.K, 1)),
        ("GaussianRBF hessian", RBF.hessian, (4, RBF.K, 1, 1)),
        ("GaussianRBF float32 input", lambda x: RBF(x.float()), (4, RBF.K)),
        ("Monomials forward", mono, (4, 2)),
        ("PolynomialPolicy", PolynomialPolicy(mono, torch.ones(2, 1, dtype=F64)), (4, 1)),
        ("ValueFunction", vf, (4,)),
        ("ValueFunction gradient", vf.gradient, (4, 1)),
        ("LinearFeedback", fb, (4, 1)),
        ("DensityController", dc, (4, 1)),
        ("LocalDensity", loc, (4,)),
        ("BlendedController", BlendedController(dc, fb, loc), (4, 1)),
    ]


@pytest.mark.parametrize("case", range(len(_modules_following_the_input())),
                         ids=[c[0] for c in _modules_following_the_input()])
def test_modules_follow_the_input_device(case):
    _, module, shape = _modules_following_the_input()[case]
    with _SameDevice():
        out = module(XM)  # parameters/buffers on the CPU, input on another device
    assert out.device.type == "meta" and tuple(out.shape) == shape


def test_artifact_bad_files(tmp_path):
    with pytest.raises(ArtifactError, match="does not exist"):
        load_controller(tmp_path / "missing.pt")
    with pytest.raises(ArtifactError):
        load_controller(tmp_path)  # a directory
    (tmp_path / "empty.pt").write_bytes(b"")
    with pytest.raises(ArtifactError):
        load_controller(tmp_path / "empty.pt")


def test_evaluate_accepts_states_outside_the_box():
    # documented behaviour (docs/BAD_INPUT.md): given x0 outside D are simulated as given, not clipped or refused
    x0 = torch.tensor([[50.0], [-50.0]], dtype=F64)
    res = evaluate_controllers(S, {"k": _k}, n_paths=2, T=0.5, dt=0.01, x0=x0, reference=False)
    sim = simulate(S, _k, x0, 0.5, 0.01)
    # same law, independent noise: the judged cost agrees with a direct simulation from those states
    assert math.isfinite(res.scores["k"].J) and 0.5 < res.scores["k"].J / float(sim.cost.mean()) < 2.0


def test_non_finite_controls_mark_paths_diverged():
    res = simulate(S, lambda x: torch.full_like(x, NAN), torch.zeros(3, 1, dtype=F64), 0.5, 0.1)
    assert bool(res.diverged.all())


_TRAIN_BAD = [
    ("unknown key", ["--method.init_args.n_sates", "10"], "n_sates"),
    ("old flat key", ["--method.init_args.n_states", "10"], r"n_states -> design\.n_states"),
    ("non-positive n_states", ["--method.init_args.design.n_states", "0"], r"design\.n_states"),
    ("non-finite dt", ["--method.init_args.design.dt", "nan"], r"design\.dt"),
    ("bad trainer strategy", ["--trainer.strategy", "bogus"], "strategy"),
    ("unknown system class", ["--system", "sdeoc_torch.systems.Nope"], "Nope|system"),
]


@pytest.mark.parametrize(("row", "extra", "match"), _TRAIN_BAD, ids=[r[0] for r in _TRAIN_BAD])
def test_train_config_errors_name_the_key(tmp_path, capsys, train_module, row, extra, match):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("system: {class_path: sdeoc_torch.systems.ScalarPF}\n"
                   "method:\n  class_path: sdeoc_torch.pipelines.PFControl\n  init_args: {design: {n_states: 10}}\n")
    with pytest.raises(SystemExit) as ei:
        train_module.main(["--config", str(cfg), "--out", str(tmp_path / "o"), *extra])
    assert ei.value.code != 0
    assert re.search(match, capsys.readouterr().err)
