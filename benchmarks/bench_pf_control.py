"""P-F convex optimal control: data-driven and model-based, judged by the protocol of docs/JUDGING.md.

For each problem: a Gaussian RBF basis on a box wider than D, generators either from one-step data (EDMD, the mass
correction, unit-step control data with or without common random numbers) or from the model (Galerkin), the density
program (B_delta removed, perspective cost), a local stochastic LQR fitted from data near the origin, the blended law
(the library's recipe: :func:`sdeoc_torch.methods.local_lqr_from_data` and :func:`sdeoc_torch.methods.pf_controller`),
and :func:`sdeoc_torch.evaluation.evaluate_controllers` (x0 ~ U(D), common random numbers, J/J* against the grid-HJB
policy, share stabilised) next to the baselines (LQR of the linearisation, the analytic law where one exists).
Also: the input bound on a dense grid and a state constraint in closed loop (scalar_pf).

    python benchmarks/bench_pf_control.py --problem scalar_pf [--quick]

Prints the tables and writes ``benchmarks/out/pf_control_<problem>.json``. Sizes are modest on purpose (two shared
CPU cores); ``--quick`` shrinks them further for a smoke run. Measured figures: ``benchmarks/PF_CONTROL.md``
(2 shared vCPUs, torch CPU, one thread). Expect scalar_pf ~9 min (most of it the evaluation and the constraint
checks), duffing_pf ~3 min, vdp3_pf ~20-30 min (three 637-bump programs of 2-7 min each, the Galerkin and data
generators, 300 paths x 10^4 steps per controller). vdp3_pf: the model-based blended law met the target at
T = 20 (99.67%, J 72.1 vs >= 225.1 for the LQR of the linearisation); the data-driven ones did not.

This script measures the paper's data design (u = 0 and u = e_j, states on the basis box, the estimator in
CONFIGS). The configs now use the design that works from fresh noise (gEDMD, u = +-10, states on the basis box plus
3 widths); its numbers come from ``train.py``, ``benchmarks/vdp3_generator_study.py`` and
``benchmarks/pf_factor_study.py --factors design`` (PF_CONTROL.md, session 2 table).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from sdeoc_torch.bases import GaussianRBF
from sdeoc_torch.control.density_ocp import DensityOCP
from sdeoc_torch.control.model_based import galerkin_generators
from sdeoc_torch.data import simulate
from sdeoc_torch.errors import InfeasibleProblemError
from sdeoc_torch.evaluation import baseline_controllers, evaluate_controllers
from sdeoc_torch.methods import local_lqr_from_data, pf_controller
from sdeoc_torch.operators import estimate_generators
from sdeoc_torch.options import DataDesign, EstimationOptions, LocalLQROptions, ProgramOptions, SolverOptions
from sdeoc_torch.reference import solve_hjb_grid
from sdeoc_torch.systems import get_system

OUT = Path(__file__).resolve().parent / "out"

# per problem: basis box half-width, RBF per dim, width (= spacing unless given), data sizes, delta, blend radius,
# evaluation sizes. Widths are standard deviations (exp(-d^2 / (2 s^2))).
CONFIGS: dict[str, dict[str, Any]] = {
    "scalar_pf": dict(basis_half=18.0, per_dim=96, width=None, N=7000, R=2000, dt=0.01, delta=0.5, blend_radius=1.0,
                      local_radius=1.0, n_paths=2000, T=10.0, eval_dt=2e-3, collocation=None, constraint="equality",
                      drop_tol=1e-14, gal_ppw=2.5, gal_margin=6.0),
    # duffing: with the local law only on x'Px < 0.3^2 the paths stalled at |x| ~ 0.4 (36% stabilised; the density
    # law is weak next to the removed bumps); blend_ball: the local region covers the Euclidean ball of that radius
    "duffing_pf": dict(basis_half=3.0, per_dim=17, width=None, N=20000, R=200, dt=0.01, delta=0.3, blend_ball=0.6,
                       local_radius=0.3, n_paths=1000, T=15.0, eval_dt=2e-3, collocation=41, constraint="equality",
                       drop_tol=1e-14, gal_ppw=2.5, gal_margin=6.0),
    # vdp3: x3' = x3 - x3^2 + 0.5 u escapes in finite time for x3 << 0, and the reflecting basis box is a free wall
    # to the program: on [-1.6, 1.6]^3 (8^3) every P-F law diverged; on [-1.5, 1.5]^2 x [-3, 2] (7 x 7 x 11) the
    # model-based law still pushed x3 to the wall at -3 (17 of 300 diverged). [-4, 2] in x3, odd counts (a centre at
    # 0), delta = 0.3 (the origin bump only), the >= form, collocation spacing 0.35: model-based 99.67% at T = 20.
    "vdp3_pf": dict(basis_box=[[-1.5, 1.5], [-1.5, 1.5], [-4.0, 2.0]], per_dim=[7, 7, 13], width=None, N=40000,
                    R=100, dt=0.01, delta=0.3, blend_ball=0.6, local_radius=0.3, n_paths=300, T=20.0, eval_dt=2e-3,
                    collocation_h=0.35, constraint="inequality", drop_tol=1e-10, gal_ppw=2.0, gal_margin=5.0,
                    estimator="gedmd"),
}


def _basis_box(system: Any, cfg: dict[str, Any]) -> list[list[float]]:
    if "basis_box" in cfg:
        return [list(map(float, b)) for b in cfg["basis_box"]]
    return [[-cfg["basis_half"], cfg["basis_half"]]] * system.n


def _basis(system: Any, cfg: dict[str, Any]) -> GaussianRBF:
    return GaussianRBF.grid(_basis_box(system, cfg), cfg["per_dim"], width=cfg["width"])


def _collocation(basis: GaussianRBF, cfg: dict[str, Any]) -> Any:
    """An int (points per dimension, DensityOCP's default box) or, with ``collocation_h``, a grid of that spacing on
    the basis box widened by one width (anisotropic boxes)."""
    h = cfg.get("collocation_h")
    if h is None:
        return cfg["collocation"]
    c, s = basis.centers.detach(), basis.widths.detach()
    lo, hi = (c - s).min(0).values, (c + s).max(0).values
    axes = [torch.linspace(float(a), float(b), round(float(b - a) / h) + 1, dtype=torch.float64)
            for a, b in zip(lo, hi, strict=True)]
    return torch.cartesian_prod(*axes).reshape(-1, basis.n)


def _program_options(basis: GaussianRBF, cfg: dict[str, Any]) -> tuple[ProgramOptions, SolverOptions]:
    """The density program of ``cfg`` (B_delta, constraint form, collocation) and its solve (``drop_tol``)."""
    return (ProgramOptions(delta=cfg["delta"], constraint=cfg["constraint"], collocation=_collocation(basis, cfg)),
            SolverOptions(drop_tol=cfg["drop_tol"]))


def _program(gen: Any, basis: GaussianRBF, system: Any, cfg: dict[str, Any], forbidden: Any = None,
             forbidden_tol: float = 0.0, **program: Any) -> Any:
    """The unblended program alone (the constraint checks): ``program`` overrides fields of the ProgramOptions;
    the forbidden set is a DensityOCP argument that :func:`pf_controller` does not take."""
    t0 = time.perf_counter()
    prog, solver = _program_options(basis, cfg)
    ocp = DensityOCP(gen, basis, system, replace(prog, **program), solver, forbidden=forbidden,
                     forbidden_tol=forbidden_tol)
    sol = ocp.solve()
    return ocp, sol, time.perf_counter() - t0


def _local_lqr(system: Any, cfg: dict[str, Any], seed: int, out: dict[str, Any]) -> Any:
    """The local stochastic LQR from data near the origin (fresh noise per input mode: what a plant gives).
    local_lqr_from_data draws its data with ``design.seed + 1``: the design seed ``seed + 10`` keeps the data seed
    ``seed + 11`` of the earlier runs."""
    t0 = time.perf_counter()
    design = DataDesign(dt=cfg["dt"], seed=seed + 10, common_noise=False)
    loc = local_lqr_from_data(system, design, LocalLQROptions(radius=cfg["local_radius"], n_states=400,
                                                              n_realizations=200))
    K_model, _ = system.stochastic_lqr()
    out["local_lqr"] = {"K_data": loc.K.tolist(), "P_data": loc.P.tolist(), "K_model": K_model.tolist()}
    out["timings"]["local_lqr"] = time.perf_counter() - t0
    print(f"local stochastic LQR from data: K = {loc.K.numpy().round(4).tolist()} (model: "
          f"{K_model.numpy().round(4).tolist()})", flush=True)
    return loc


def _blend(loc: Any, cfg: dict[str, Any]) -> LocalLQROptions:
    """Where the local law is blended in: the support {x'Px < c} contains the ball |x| <= blend_ball, or is
    {x'Px < blend_radius^2}; scale 1e6 (the local law dominates inside its support)."""
    if "blend_ball" in cfg:
        radius = cfg["blend_ball"] * float(torch.linalg.eigvalsh(loc.P).max()) ** 0.5
    else:
        radius = cfg["blend_radius"]
    return LocalLQROptions(blend_radius=radius, blend_scale=1e6)


def _score_row(res: Any, name: str) -> dict[str, Any]:
    sc = res[name]
    return {"J": sc.J, "J_stderr": sc.J_stderr, "ratio": sc.ratio, "ratio_stderr": sc.ratio_stderr,
            "stabilised": sc.stabilised, "n_diverged": sc.n_diverged}


def _laws(system: Any, sols: dict[str, Any], out: dict[str, Any]) -> None:
    """1-D: the unblended laws at a few points next to the grid HJB policy."""
    ref = solve_hjb_grid(system, num=2001)
    xs = torch.tensor([[1.5], [3.0], [5.0], [8.0], [10.0]], dtype=torch.float64)
    out["laws"]["x"] = xs[:, 0].tolist()
    out["laws"]["hjb"] = ref.policy(xs)[:, 0].tolist()
    for name, sol in sols.items():
        out["laws"][name] = sol.controller(xs)[:, 0].tolist()
    print("laws at x =", out["laws"]["x"])
    for k, v in out["laws"].items():
        if k != "x":
            print(f"  {k:<12}", [round(a, 3) for a in v])


def _pf_laws(system: Any, basis: GaussianRBF, cfg: dict[str, Any], seed: int, loc: Any,
             out: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any], Any]:
    """The blended and unblended P-F laws from the model's and the data's generators: (controllers, solutions,
    Galerkin generators)."""
    controllers: dict[str, Any] = {}
    sols: dict[str, Any] = {}
    program, solver = _program_options(basis, cfg)
    blend = _blend(loc, cfg)

    def add(name: str, gen: Any) -> None:
        t0 = time.perf_counter()
        res = pf_controller(gen, basis, system, loc, program, solver, blend)
        ts = out["timings"][f"program_{name}"] = time.perf_counter() - t0
        sol = res.solution
        print(f"  program[{name}]: {sol.status} by {sol.solver} in {ts:.1f}s, objective {sol.objective:.5g}, "
              f"residual {sol.residual:.1e}, K kept {res.ocp.K_kept}", flush=True)
        controllers[f"pf_{name}"] = res.controller
        controllers[f"pf_{name}_raw"] = sol.controller
        sols[name] = sol

    # model-based (Galerkin) generators
    t0 = time.perf_counter()
    gal = galerkin_generators(system, basis, points_per_width=cfg["gal_ppw"], margin_widths=cfg["gal_margin"])
    out["timings"]["galerkin"] = time.perf_counter() - t0
    add("model", gal)
    # data-driven EDMD + mass correction, with and without common random numbers across the input modes
    estimation = EstimationOptions(estimator=cfg.get("estimator", "edmd"), mass_correction=True)
    for cn in (True, False):
        tag = "data_crn" if cn else "data_fresh"
        t0 = time.perf_counter()
        design = DataDesign(dt=cfg["dt"], n_states=cfg["N"], n_realizations=cfg["R"], states="grid",
                            common_noise=cn, seed=seed)
        gen = estimate_generators(system, basis, design, estimation, box=_basis_box(system, cfg))
        out["timings"][f"estimate_{tag}"] = time.perf_counter() - t0
        print(f"  estimated {tag} in {out['timings'][f'estimate_{tag}']:.1f}s", flush=True)
        add(tag, gen)
    return controllers, sols, gal


def run(problem: str, quick: bool = False, seed: int = 0) -> dict[str, Any]:
    torch.set_num_threads(int(os.environ.get("BENCH_THREADS", "1")))
    cfg = dict(CONFIGS[problem])
    if quick:
        cfg.update(N=max(500, cfg["N"] // 10), R=max(50, cfg["R"] // 10), n_paths=200, T=min(cfg["T"], 8.0))
    system = get_system(problem)
    basis = _basis(system, cfg)
    out: dict[str, Any] = {"problem": problem, "config": cfg, "K": basis.K,
                           "width": float(basis.widths[0, 0]), "timings": {}, "laws": {}}
    print(f"== {problem}: K = {basis.K} RBF on {_basis_box(system, cfg)}, width {float(basis.widths[0, 0]):.4f}, "
          f"N = {cfg['N']}, R = {cfg['R']}, dt = {cfg['dt']}, delta = {cfg['delta']}", flush=True)
    loc = _local_lqr(system, cfg, seed, out)
    controllers, sols, gal = _pf_laws(system, basis, cfg, seed, loc, out)
    controllers["local_lqr_alone"] = loc.controller  # sanity check: the data-fitted stochastic LQR everywhere
    controllers.update(baseline_controllers(system, ("lqr_linearization", "analytic")))
    t0 = time.perf_counter()
    warnings.simplefilter("ignore", category=UserWarning)
    res = evaluate_controllers(system, controllers, n_paths=cfg["n_paths"], T=cfg["T"], dt=cfg["eval_dt"],
                               seed=seed + 1, reference=system.n <= 2)
    out["timings"]["evaluation"] = time.perf_counter() - t0
    print(res.table(), flush=True)
    out["evaluation"] = res.to_dict()
    out["scores"] = {name: _score_row(res, name) for name in res.scores}
    if system.n == 1:
        _laws(system, sols, out)
    # input bound and state constraint (scalar_pf; model-based generators)
    if problem == "scalar_pf":
        out["constraints"] = constraint_checks(system, basis, cfg, gal, seed)
    return out


def _input_bound_checks(system: Any, basis: GaussianRBF, cfg: dict[str, Any], gal: Any, seed: int,
                        res: dict[str, Any]) -> None:
    xs = torch.linspace(-cfg["basis_half"], cfg["basis_half"], 20001, dtype=torch.float64).reshape(-1, 1)
    # |u| <= 20 is reported infeasible (the drift 0.01 x^3 exceeds 20 for |x| > 12.6, inside the basis box, so no
    # bounded law brings that mass back); 60 exceeds the drift on the whole basis box and binds near its edge.
    for M in (20.0, 60.0):
        for mode in ("coefficients", "collocation"):
            key = f"input_bound_{mode}_{M:g}"
            try:
                _, sol, ts = _program(gal, basis, system, cfg, input_bound=M, input_bound_mode=mode)
            except InfeasibleProblemError as e:
                res[key] = {"M": M, "infeasible": True, "message": str(e)[:300]}
                print(f"  input bound |u| <= {M} ({mode}): infeasible (reported, no controller)", flush=True)
                continue
            umax = float(sol.controller(xs).abs().max())
            ev = evaluate_controllers(system, {"pf_bounded": sol.controller}, n_paths=1000, T=cfg["T"],
                                      dt=cfg["eval_dt"], seed=seed + 5)
            res[key] = {"M": M, "max_u_dense_grid": umax, "solve_s": ts, **_score_row(ev, "pf_bounded"),
                        "J_star": ev.reference.J_star if ev.reference is not None else None}
            print(f"  input bound |u| <= {M} ({mode}): max |u| on 20001 points of the basis box = {umax:.6g}; "
                  f"J/J* = {ev['pf_bounded'].ratio:.4f}, stabilised {100 * ev['pf_bounded'].stabilised:.2f}%",
                  flush=True)


def constraint_checks(system: Any, basis: GaussianRBF, cfg: dict[str, Any], gal: Any, seed: int) -> dict[str, Any]:
    res: dict[str, Any] = {}
    _input_bound_checks(system, basis, cfg, gal, seed, res)
    # state constraint: F = [6, inf) (a box past the basis edge), x0 ~ U[-10, 4]
    F = [[6.0, 100.0]]
    _, sol, ts = _program(gal, basis, system, cfg, forbidden=F, forbidden_tol=1e-4, constraint="inequality")
    g = torch.Generator().manual_seed(seed + 9)
    x0 = -10.0 + 14.0 * torch.rand(1000, 1, generator=g, dtype=torch.float64)
    sim = simulate(system, sol.controller, x0, T=cfg["T"], dt=cfg["eval_dt"], seed=seed + 10, record_every=5)
    assert sim.paths is not None
    frac = float((sim.paths[:, :, 0] >= 6.0).double().mean())
    stab = float(((sim.x_final.abs()[:, 0] < 0.5) & ~sim.diverged).double().mean())
    res["state_constraint"] = {"F": F, "forbidden_mass": sol.info["forbidden_mass"],
                               "total_mass": sol.info["total_mass"], "time_fraction_in_F": frac,
                               "stabilised": stab, "n_diverged": int(sim.diverged.sum()), "solve_s": ts}
    print(f"  state constraint F = [6, inf): int_F rho = {sol.info['forbidden_mass']:.2e} of "
          f"{sol.info['total_mass']:.3g}; closed loop from U[-10, 4]: time fraction in F = {frac:.2e}, "
          f"stabilised {100 * stab:.2f}%, diverged {int(sim.diverged.sum())}", flush=True)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--problem", choices=sorted(CONFIGS), default="scalar_pf")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    t0 = time.perf_counter()
    out = run(a.problem, quick=a.quick, seed=a.seed)
    out["wall_s"] = time.perf_counter() - t0
    out["machine"] = {"platform": platform.platform(), "python": sys.version.split()[0], "torch": torch.__version__,
                      "threads": torch.get_num_threads(), "cpu_count": os.cpu_count()}
    out["command"] = "python benchmarks/bench_pf_control.py " + " ".join(sys.argv[1:])
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"pf_control_{a.problem}{'_quick' if a.quick else ''}.json"
    path.write_text(json.dumps(out, indent=2, default=lambda o: None if isinstance(o, float) and math.isnan(o)
                               else str(o)))
    print(f"wrote {path} ({out['wall_s']:.0f}s)")


if __name__ == "__main__":
    main()
