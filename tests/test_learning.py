"""Learnable bases: VAMP-2 against numpy and OU closed forms, finite-difference gradients, fitting, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch.func import functional_call

from sdeoc_torch.bases import GaussianRBF, Monomials
from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.errors import SDEOCError, ValidationError
from sdeoc_torch.learning import (
    VAMP2,
    BasisLearningOptions,
    LearnedRBF,
    ParameterBounds,
    PredictionError,
    as_one_step_data,
    basis_optimizer,
    fit_basis,
    frozen_copy,
    vamp2_score,
)
from sdeoc_torch.options import DataDesign
from sdeoc_torch.pipelines import PFControl, Reporter, StreamStage
from sdeoc_torch.systems import OrnsteinUhlenbeck, get_system


def _np_vamp2(px: np.ndarray, py: np.ndarray, eps: float, mean_free: bool) -> float:
    """The textbook formula with eigh-based inverse square roots (independent of the Cholesky route)."""
    n, r, k = py.shape
    if mean_free:
        px = px - px.mean(0)
        py = py - py.reshape(-1, k).mean(0)
    c00 = px.T @ px / n
    c01 = px.T @ py.mean(1) / n
    c11 = py.reshape(-1, k).T @ py.reshape(-1, k) / (n * r)

    def isqrt(c: np.ndarray) -> np.ndarray:
        w, v = np.linalg.eigh(c + eps * np.eye(k))
        return (v / np.sqrt(w)) @ v.T

    m = isqrt(c00) @ c01 @ isqrt(c11)
    return float((m * m).sum())


def _ou_pairs(theta: float, sigma: float, dt: float, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Stationary OU states and their exact transitions, drawn with numpy (outside the library)."""
    rng = np.random.default_rng(seed)
    v = sigma**2 / (2 * theta)
    x = rng.normal(0.0, math.sqrt(v), size=(n, 1))
    e = math.exp(-theta * dt)
    y = e * x + math.sqrt(v * (1 - e * e)) * rng.normal(size=(n, 1))
    return torch.from_numpy(x), torch.from_numpy(y).unsqueeze(1)


# ---------------------------------------------------------------------------------------------------- the score
@pytest.mark.parametrize("mean_free", [False, True])
@pytest.mark.parametrize("eps", [0.0, 1e-3])
def test_vamp2_equals_numpy_formula(mean_free: bool, eps: float) -> None:
    rng = np.random.default_rng(0)
    px = rng.normal(size=(300, 5)) + 0.3
    py = 0.7 * px[:, None, :] + rng.normal(size=(300, 4, 5))
    got = float(vamp2_score(torch.from_numpy(px), torch.from_numpy(py), eps=eps, mean_free=mean_free))
    assert got == pytest.approx(_np_vamp2(px, py, eps, mean_free), rel=1e-10)


def test_vamp2_invariant_to_linear_maps_and_bounded_by_k() -> None:
    rng = np.random.default_rng(1)
    px = torch.from_numpy(rng.normal(size=(200, 4)))
    py = torch.from_numpy(0.5 * rng.normal(size=(200, 3, 4))) + px[:, None, :]
    T = torch.from_numpy(rng.normal(size=(4, 4)))  # invertible almost surely
    s = vamp2_score(px, py, eps=0.0)
    assert float(vamp2_score(px @ T, py @ T, eps=0.0)) == pytest.approx(float(s), rel=1e-9)
    assert 0.0 < float(s) <= 4.0
    # y = x exactly: every singular value is 1, the score is K
    assert float(vamp2_score(px, px[:, None, :].expand(200, 3, 4), eps=0.0)) == pytest.approx(4.0, rel=1e-12)


def test_vamp2_of_stationary_ou_is_exp_minus_2_theta_dt() -> None:
    theta, sigma, dt = 1.0, 0.8, 0.1
    x, y = _ou_pairs(theta, sigma, dt, 200_000, seed=3)
    rho2 = math.exp(-2 * theta * dt)  # corr(x_t, x_{t+dt})^2 of the stationary OU
    # MC standard error of a squared correlation ~ 2 rho (1 - rho^2) / sqrt(N) = 7e-4; allow 5 of them
    tol = 5 * 2 * math.sqrt(rho2) * (1 - rho2) / math.sqrt(x.shape[0])
    mono = Monomials(1, degree=(1, 1))
    mf = VAMP2(eps=0.0, mean_free=True)(mono, x, y)
    assert float(mf) == pytest.approx(rho2, abs=tol)
    # not mean-free with the constant in the basis: the constant adds exactly one singular value 1
    affine = Monomials(1, degree=(0, 1), include_constant=True)
    assert float(VAMP2(eps=0.0)(affine, x, y)) == pytest.approx(1.0 + rho2, abs=tol)


def test_vamp2_of_euler_maruyama_ou_pairs_matches_em_closed_form() -> None:
    # the sampler's one-step EM law: y = (1 - theta dt) x + sigma sqrt(dt) xi; from stationary x (var v),
    # corr^2 = (1 - theta dt)^2 v / ((1 - theta dt)^2 v + sigma^2 dt), which differs from exp(-2 theta dt) at O(dt^2)
    # (0.615 vs 0.670 at dt = 0.2)
    theta, sigma, dt = 1.0, 0.8, 0.2
    v = sigma**2 / (2 * theta)
    x0 = torch.from_numpy(np.random.default_rng(4).normal(0.0, math.sqrt(v), size=(100_000, 1)))
    sys_ = OrnsteinUhlenbeck(theta=theta, sigma=sigma)
    data = as_one_step_data(OneStepSampler(sys_, dt, None, 1, states=x0, seed=5))
    a = 1 - theta * dt
    em = a * a * v / (a * a * v + sigma**2 * dt)
    tol = 5 * 2 * math.sqrt(em) * (1 - em) / math.sqrt(x0.shape[0])
    got = float(VAMP2(eps=0.0, mean_free=True)(Monomials(1, degree=(1, 1)), data.x, data.y))
    assert got == pytest.approx(em, abs=tol)
    assert abs(em - math.exp(-2 * theta * dt)) > 4 * tol  # the check can tell EM from the exact law


# ---------------------------------------------------------------------------------------------------- gradients
def _small_problem(seed: int = 0) -> tuple[GaussianRBF, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(60, 1, generator=g, dtype=torch.float64) * 4 - 2
    y = (0.9 * x)[:, None, :] + 0.3 * torch.randn(60, 3, 1, generator=g, dtype=torch.float64)
    basis = GaussianRBF(torch.tensor([[-1.5], [-0.4], [0.3], [1.2]]), torch.tensor([0.6, 0.8, 0.5, 0.9]),
                        trainable_centers=True, trainable_widths=True)
    return basis, x, y


@pytest.mark.parametrize("objective", [VAMP2(eps=1e-6), VAMP2(eps=1e-6, mean_free=True),
                                       PredictionError(lambda z: torch.cat([z, z * z], 1), reg=1e-6)])
def test_gradient_flows_to_centres_and_widths_finite_differences(objective) -> None:
    basis, x, y = _small_problem()

    def f(c: torch.Tensor, rw: torch.Tensor) -> torch.Tensor:
        return objective(lambda z: functional_call(basis, {"centers": c, "raw_widths": rw}, (z,)), x, y)

    c0 = basis.centers.detach().clone().requires_grad_(True)
    r0 = basis.raw_widths.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(f, (c0, r0), eps=1e-6, atol=1e-6, rtol=1e-4)
    # and through the module's own parameters (what fit_basis differentiates)
    objective(basis, x, y).backward()
    assert float(basis.centers.grad.abs().max()) > 1e-6
    assert float(basis.raw_widths.grad.abs().max()) > 1e-6


# ---------------------------------------------------------------------------------------------------- fitting
def _ou_data(seed: int, n: int = 800) -> tuple[torch.Tensor, torch.Tensor]:
    sys_ = OrnsteinUhlenbeck(theta=1.0, sigma=0.8, box=[[-2.0, 2.0]])
    d = as_one_step_data(OneStepSampler(sys_, 0.05, n, 8, seed=seed))
    return d.x, d.y


def _narrow_basis() -> GaussianRBF:
    # a deliberately poor start: bumps bunched on one side with small widths
    return GaussianRBF(torch.linspace(-2.0, -1.0, 5).reshape(-1, 1), 0.15, trainable_centers=True,
                       trainable_widths=True)


def _bounds(basis: GaussianRBF, data, **kw) -> ParameterBounds:
    """The feasible set fit_basis uses by default, with the given centre box / width bounds."""
    return ParameterBounds.default(basis, as_one_step_data(data), **kw)


def test_fit_basis_increases_held_out_score() -> None:
    train, held = _ou_data(0, n=400), _ou_data(1, n=400)
    basis = _narrow_basis()
    res = fit_basis(basis, train, VAMP2(eps=1e-8), steps=30, lr=0.5, seed=0, batch_states=256,
                    batch_realizations=4, validation=held, eval_every=10,
                    bounds=_bounds(basis, train, width_bounds=(0.05, 4.0), center_box=[[-2.0, 2.0]]))
    assert res.steps == 30 and len(res.train) == 30
    assert [s for s, _ in res.validation] == [0, 10, 20, 30]
    # the held-out score (data never used in training) goes up substantially (measured 2.08 -> 4.40 of at most
    # K = 5 over seeds 0-2), and stays <= K
    assert res.final_validation > res.initial_validation + 1.5
    assert res.final_validation <= basis.K
    # an independent recomputation of the held-out score with the numpy formula
    with torch.no_grad():
        px, py = basis(held[0]).numpy(), basis(held[1].reshape(-1, 1)).reshape(held[1].shape[0], -1, 5).numpy()
    assert _np_vamp2(px, py, 1e-8, False) == pytest.approx(res.final_validation, rel=1e-8)


def test_fit_basis_is_seeded_and_respects_bounds() -> None:
    train = _ou_data(0, n=300)
    runs = []
    for seed in (0, 0, 1):
        b = _narrow_basis()
        fit_basis(b, train, steps=15, lr=2.0, seed=seed, batch_states=64, batch_realizations=2,
                  bounds=_bounds(b, train, width_bounds=(0.1, 0.5), center_box=[[-1.8, 1.8]]))
        runs.append(b)
        s = b.widths.detach()
        assert float(s.min()) >= 0.1 - 1e-12 and float(s.max()) <= 0.5 + 1e-12
        assert float(b.centers.min()) >= -1.8 and float(b.centers.max()) <= 1.8
    assert torch.equal(runs[0].centers, runs[1].centers) and torch.equal(runs[0].raw_widths, runs[1].raw_widths)
    assert not torch.equal(runs[0].centers, runs[2].centers)


def test_pinned_bumps_do_not_move_and_callback_can_stop() -> None:
    train = _ou_data(0, n=200)
    b = GaussianRBF(torch.linspace(-1.5, 1.5, 5).reshape(-1, 1), 0.4, trainable_centers=True, trainable_widths=True)
    mask = b.centers_within(0.1)
    assert int(mask.sum()) == 1
    before_c, before_s = b.centers.detach().clone(), b.widths.detach().clone()
    bounds = ParameterBounds.default(b, as_one_step_data(train)).pin(b, mask)
    seen: list[int] = []
    res = fit_basis(b, train, steps=50, lr=1.0, seed=0, bounds=bounds,
                    callback=lambda info: seen.append(info["step"]) or info["step"] >= 7)
    assert res.steps == 7 and seen == list(range(1, 8))
    assert torch.equal(b.centers.detach()[mask], before_c[mask])
    assert torch.allclose(b.widths.detach()[mask], before_s[mask], rtol=1e-12)
    assert not torch.allclose(b.centers.detach()[~mask], before_c[~mask])


def test_frozen_copy_and_widths_only() -> None:
    train = _ou_data(0, n=200)
    b = GaussianRBF(torch.linspace(-1.5, 1.5, 5).reshape(-1, 1), 0.4, trainable_widths=True)
    c0 = b.centers.clone()
    fit_basis(b, train, steps=5, lr=1.0, seed=0)
    assert torch.equal(b.centers, c0) and not torch.allclose(b.widths, torch.full_like(b.widths, 0.4))
    f = frozen_copy(b)
    assert not list(f.parameters()) and torch.allclose(f(train[0]), b(train[0]).detach(), rtol=1e-12)


def test_learned_rbf_uses_the_pipelines_own_data_and_returns_a_frozen_basis() -> None:
    sys_ = get_system("scalar_pf")
    fac = LearnedRBF(9, scale=1.4, learning=BasisLearningOptions(learn_states=100, steps=3, batch_states=50,
                                                                 batch_realizations=5))
    design = DataDesign(dt=0.01, n_states=300, n_realizations=20, seed=3, states="uniform", margin=0.0)
    d = fac.learning_data(sys_, design)
    # what PFControl samples for its u = 0 data with the same settings (seed, box, dt, R, N)
    full = as_one_step_data(OneStepSampler(sys_, 0.01, 300, 20, seed=3, box=fac.basis_box(sys_)))
    assert torch.equal(d.x, full.x[:100]) and torch.equal(d.y, full.y[:100])
    basis = fac.build(sys_, design)
    assert isinstance(basis, GaussianRBF) and basis.K == 9 and not list(basis.parameters())
    assert fac.result is not None and fac.result.steps == 3
    # the centre at the origin is pinned (default pin_radius 0.5), the others moved
    assert torch.equal(basis.centers[4], fac.initial.centers[4])
    assert not torch.equal(basis.centers, fac.initial.centers)


@pytest.mark.parametrize("learn_widths", [False, True])
@pytest.mark.parametrize("learn_states", [50, 400])
def test_learned_rbf_learns_on_the_pipelines_actual_data_design(learn_states: int, learn_widths: bool) -> None:
    """The learning data come from the pipeline's own DataDesign: the same sampling box (the margin included),
    the same state design and, when all states are used, the same initial states as the pipeline's data stage."""
    sys_ = get_system("duffing_pf")
    opts = BasisLearningOptions(learn_states=learn_states, steps=2, batch_states=32, batch_realizations=4,
                                learn_widths=learn_widths)
    fac = LearnedRBF(5, scale=1.2, learning=opts)
    design = DataDesign(dt=0.01, n_states=200, n_realizations=5, states="grid", margin=2.0, seed=11)
    pipe = PFControl(basis=fac, design=design)
    stage = next(s for s in pipe.stages(sys_, Reporter()) if isinstance(s, StreamStage))  # builds (learns) the basis
    assert fac.result is not None and fac.result.steps == 2
    data_sampler = stage.sampler
    learn_sampler = fac.learning_sampler(sys_, design)
    # the margin widens the grid's box on every side
    assert bool((data_sampler.box[:, 0] < fac.basis_box(sys_)[:, 0]).all())
    assert torch.equal(learn_sampler.box, data_sampler.box)
    assert learn_sampler.state_design == data_sampler.state_design == "grid"
    assert learn_sampler.dt == data_sampler.dt and learn_sampler.seed == data_sampler.seed
    assert learn_sampler.n_realizations == data_sampler.n_realizations
    if learn_states >= design.n_states:
        assert learn_sampler.n_states == data_sampler.n_states
        assert torch.equal(learn_sampler.x0, data_sampler.x0)
    else:
        assert learn_sampler.n_states < data_sampler.n_states


# ---------------------------------------------------------------------------------------------------- errors
def test_error_paths() -> None:
    train = _ou_data(0, n=100)
    good = _narrow_basis
    with pytest.raises(ValidationError, match="steps"):
        fit_basis(good(), train, steps=0)
    for lr in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValidationError, match="lr"):
            fit_basis(good(), train, lr=lr)
    with pytest.raises(ValidationError, match="trainable"):
        fit_basis(GaussianRBF(torch.zeros(3, 1), 1.0), train)
    with pytest.raises(ValidationError, match="trainable"):
        basis_optimizer(GaussianRBF(torch.zeros(3, 1), 1.0), 0.1)
    with pytest.raises(ValidationError, match="GaussianRBF"):
        fit_basis(Monomials(1, degree=(1, 2)), train)
    with pytest.raises(ValidationError, match="seed"):
        fit_basis(good(), train, seed=-1)
    with pytest.raises(ValidationError, match="callback"):
        fit_basis(good(), train, callback=3)
    with pytest.raises(ValidationError, match="objective"):
        fit_basis(good(), train, objective="vamp")
    with pytest.raises(ValidationError, match="batch_states"):
        fit_basis(good(), train, batch_states=1)
    with pytest.raises(ValidationError, match="n = 2"):
        fit_basis(GaussianRBF(torch.zeros(3, 2), 1.0, trainable_centers=True), train)
    with pytest.raises(ValidationError, match="width_bounds"):
        fit_basis(good(), train, bounds=_bounds(good(), train, width_bounds=(0.5, 0.1)))
    with pytest.raises(ValidationError, match="width_bounds"):
        fit_basis(good(), train, bounds=_bounds(good(), train, width_bounds=(0.0, 1.0)))
    with pytest.raises(ValidationError, match="center_box"):
        fit_basis(good(), train, bounds=_bounds(good(), train, center_box=[[1.0, -1.0]]))
    # data
    x, y = train
    with pytest.raises(ValidationError, match="data"):
        fit_basis(good(), "pairs")
    with pytest.raises(ValidationError, match=r"data.y"):
        fit_basis(good(), (x, y[:10]))
    bad = y.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValidationError, match=r"data.y"):
        fit_basis(good(), (x, bad))
    with pytest.raises(ValidationError, match=r"data.x"):
        fit_basis(good(), (x.clone().fill_(float("inf")), y))
    with pytest.raises(ValidationError, match="at least 2"):
        fit_basis(good(), (x[:1], y[:1]))
    # the score
    with pytest.raises(ValidationError, match="eps"):
        VAMP2(eps=-1.0)
    with pytest.raises(ValidationError, match="psi_x"):
        vamp2_score(torch.ones(1, 3), torch.ones(1, 3))
    with pytest.raises(ValidationError, match="psi_y"):
        vamp2_score(torch.ones(5, 3), torch.ones(5, 2, 4))
    with pytest.raises(ValidationError, match="psi_x"):
        vamp2_score(torch.full((5, 3), float("nan")), torch.ones(5, 3))
    with pytest.raises(SDEOCError, match="eps"):  # identical features, eps = 0: C00 singular
        vamp2_score(torch.ones(5, 3), torch.ones(5, 3), eps=0.0)
    with pytest.raises(ValidationError, match="observables"):
        PredictionError(observables=3)
    with pytest.raises(ValidationError, match="at least 4"):
        PredictionError(lambda z: z)(good(), x[:3], y[:3])
    # bounds and the factory
    b = good()
    with pytest.raises(ValidationError, match="mask"):
        ParameterBounds().pin(b, torch.ones(b.K, dtype=torch.bool))
    with pytest.raises(ValidationError, match="mask"):
        ParameterBounds().pin(b, torch.ones(2, dtype=torch.bool))
    with pytest.raises(ValidationError, match="objective"):
        LearnedRBF(5, objective="likelihood")
    with pytest.raises(ValidationError, match="nothing to learn"):
        LearnedRBF(5, learning=BasisLearningOptions(learn_centers=False, learn_widths=False))
    with pytest.raises(ValidationError, match="pin_radius"):
        LearnedRBF(5, learning=BasisLearningOptions(pin_radius=-1.0))


# ---------------------------------------------------------------------------------------------------- Lightning
def test_lightning_module_matches_fit_basis_and_logs_to_tensorboard(tmp_path) -> None:
    pytest.importorskip("lightning")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from sdeoc_torch.lightning.basis_learning import BasisLearningModule, train_basis

    train, held = _ou_data(0, n=300), _ou_data(1, n=200)
    kw = {"steps": 12, "lr": 0.5, "seed": 4, "batch_states": 64, "batch_realizations": 4}
    limits = {"width_bounds": (0.05, 4.0), "center_box": [[-2.0, 2.0]]}
    plain = _narrow_basis()
    res = fit_basis(plain, train, VAMP2(eps=1e-8), validation=held, eval_every=6,
                    bounds=_bounds(plain, train, **limits), **kw)
    lbasis = _narrow_basis()
    module = BasisLearningModule(lbasis, train, VAMP2(eps=1e-8), validation=held, eval_every=6,
                                 bounds=_bounds(lbasis, train, **limits), **kw)
    train_basis(module, log_dir=tmp_path)
    assert module.basis.centers.dtype == torch.float64
    assert torch.allclose(module.basis.centers.detach(), plain.centers.detach(), rtol=0, atol=1e-10)
    assert torch.allclose(module.basis.raw_widths.detach(), plain.raw_widths.detach(), rtol=0, atol=1e-10)
    assert [s for s, _ in module.history["validation"]] == [0, 6, 12]
    assert module.history["validation"][-1][1] == pytest.approx(res.final_validation, rel=1e-9)
    events = list(tmp_path.rglob("events.out.tfevents.*"))
    assert events
    acc = EventAccumulator(str(events[0].parent))
    acc.Reload()
    tags = acc.Tags()["scalars"]
    assert "basis/vamp2" in tags and "basis/vamp2_validation" in tags
    logged = [e.value for e in acc.Scalars("basis/vamp2")]
    assert len(logged) == 12
    assert logged == pytest.approx([v for _, v in res.train], rel=1e-6)  # float32 in the event file
