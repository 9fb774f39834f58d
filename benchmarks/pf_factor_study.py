"""What matters for the data-driven P-F convex controller on scalar_pf: one factor at a time, judged by J/J*.

Around the recipe of benchmarks/PF_CONTROL.md (scalar_pf section: 96 Gaussian RBF on [-18, 18], width = spacing,
EDMD on one-step grid data with N = 7000, R = 2000, dt = 0.01, mass correction, delta = 0.5, h0 = Psi'1 on the kept
centres, perspective cost, the data-fitted stochastic LQR blended in on x'Px < 1) every factor is moved alone:

    estimator  edmd | nsdmd (paper weighting) | nsdmd_edmd (EDMD weighting) | pinv | gedmd
    noise      fresh noise per input mode (headline: what a plant gives) | common random numbers (a simulator)
    dt         of the data: 0.005 | 0.01 | 0.05
    box        basis (and data) box +-10 | +-14 | +-18 | +-22 at the same spacing and centre layout
    widths     0.75x | 1x | 1.5x the centre spacing
    delta      0.25 | 0.5 | 0.75 | 1.0 (radius of the removed ball B_delta)
    h0         Psi'1 on the kept centres | the indicator of D sampled at the kept centres
    reg        EDMD ridge (G + reg I): 0 | 1e-6 | 1e-4 | 1e-2 x mean(diag G)
    mass       mass correction on | off
    blend      local LQR blend on | off (the density law alone)
    x0         initial states of the data: midpoint grid (the library default) | i.i.d. uniform

Two variants: "fresh" (the headline, every factor around the fresh-noise recipe) and "common" (the same factors
around the common-noise recipe; the noise factor is shared). Every setting is estimated from the same data seeds
(``--seeds``; the common variant uses ``--common-seeds``), and every controller is judged by
:func:`sdeoc_torch.evaluation.evaluate_controllers` exactly as bench_pf_control.py does (x0 ~ U(D), Euler-Maruyama
dt = 2e-3, T = 10, the same x0 and Brownian increments for every controller of every seed, J* from the grid-HJB
policy with 4001 nodes simulated on the same noise, paired standard error, stabilised = |x_T| < 0.5 and not
diverged). One evaluate_controllers call per data seed with the same evaluation seed and the same solved reference,
so all calls share x0, noise and J* (checked).

Reported per setting: J/J* per data seed with its paired standard error, the mean over seeds, the spread over seeds,
the paired difference to the variant's baseline (same seeds) with its standard error over seeds, stabilised share,
diverged paths (summed over seeds). A setting whose program is infeasible or fails is reported as such.

    OMP_NUM_THREADS=1 python benchmarks/pf_factor_study.py [--quick] [--seed 0] [--seeds 0 1 2]
        [--common-seeds 0 1] [--n-paths 1000] [--factors box widths ...] [--plot FILE.png]
    python benchmarks/pf_factor_study.py --from-json benchmarks/out/pf_factor_study.json [--plot FILE.png]

Full mode: 3 fresh + 2 common data seeds, 1000 paths, ~110 controllers, about 27 minutes on one shared core
(measured 1525 s without the x0 factor, +158 s for it); --quick: N = 1000, R = 200, 200 paths, 4 factors, ~70 s.

Writes benchmarks/out/pf_factor_study[_quick].json and prints a markdown table. Measured results:
benchmarks/PF_FACTORS.md.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import torch

from sdeoc_torch.bases import GaussianRBF
from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.errors import InfeasibleProblemError, SolverError
from sdeoc_torch.evaluation import evaluate_controllers
from sdeoc_torch.methods import PFResult, local_lqr_from_data, pf_controller
from sdeoc_torch.operators import GramAccumulator, estimate_generators, generators_from_grams
from sdeoc_torch.options import (
    DataDesign,
    EstimationOptions,
    LocalLQROptions,
    NSDMDOptions,
    ProgramOptions,
    SolverOptions,
)
from sdeoc_torch.reference import solve_hjb_grid
from sdeoc_torch.systems import get_system

OUT = Path(__file__).resolve().parent / "out"
PROBLEM = "scalar_pf"

# the recipe of PF_CONTROL.md's scalar_pf section (CONFIGS["scalar_pf"] of bench_pf_control.py)
RECIPE: dict[str, Any] = dict(half=18.0, per_dim=96, N=7000, R=2000, dt=0.01, delta=0.5, blend_radius=1.0,
                              local_radius=1.0, T=10.0, eval_dt=2e-3, drop_tol=1e-14, constraint="equality")
# NSDMD iteration cap (as estimator_study.py): the EDMD weighting runs FISTA at ~3 ms per iteration for K = 96 and
# does not converge within it; the paper weighting's active set converges in ~10 face solves
NSDMD_MAX_ITER = 2000
SPACING = 2 * RECIPE["half"] / (RECIPE["per_dim"] - 1)  # 0.3789

BASE: dict[str, Any] = dict(estimator="edmd", noise="fresh", dt=0.01, half=18.0, wf=1.0, delta=0.5, h0="psi1",
                            reg=0.0, mass=True, blend=True, x0="grid")
FACTORS: list[tuple[str, str, list[Any]]] = [
    ("estimator", "estimator", ["edmd", "nsdmd", "nsdmd_edmd", "pinv", "gedmd"]),
    ("noise", "noise", ["fresh", "common"]),
    ("dt", "dt", [0.005, 0.01, 0.05]),
    ("box", "half", [10.0, 14.0, 18.0, 22.0]),
    ("widths", "wf", [0.75, 1.0, 1.5]),
    ("delta", "delta", [0.25, 0.5, 0.75, 1.0]),
    ("h0", "h0", ["psi1", "indicator_D"]),
    ("reg", "reg", [0.0, 1e-6, 1e-4, 1e-2]),
    ("mass", "mass", [True, False]),
    ("blend", "blend", [True, False]),
    ("x0", "x0", ["grid", "uniform"]),
    # gEDMD with the symmetric excitation u = +-10 (the vdp3 recipe): the control generator's fresh-noise error / 10
    ("design", "estimator", ["edmd", "gedmd", "gedmd_sym10"]),
]
QUICK_FACTORS = ["estimator", "noise", "delta", "blend"]
QUICK_LEVELS = {"estimator": ["edmd", "nsdmd_edmd"], "delta": [0.5, 1.0]}


def setting_key(s: dict[str, Any]) -> str:
    return ("{estimator}|{noise}|dt={dt:g}|box={half:g}|w={wf:g}|delta={delta:g}|h0={h0}|reg={reg:g}|"
            "mass={mass}|blend={blend}|x0={x0}").format(**s)


def basis_for(half: float, wf: float) -> GaussianRBF:
    """The RBF grid with the recipe's spacing and centre layout (even K: no centre at 0, the same bumps around the
    origin) on about [-half, half]; width ``wf`` x spacing. Returns the basis (its centre box is the data box)."""
    K = round(2 * half / SPACING + 1)
    if K % 2:  # keep the layout of the 96-bump grid (centres at +-(k + 1/2) h)
        K = K + 1 if abs(K + 1 - (2 * half / SPACING + 1)) < abs(K - 1 - (2 * half / SPACING + 1)) else K - 1
    h_edge = SPACING * (K - 1) / 2
    return GaussianRBF.grid([[-h_edge, h_edge]], K, width=wf * SPACING)


def data_box(basis: GaussianRBF) -> list[list[float]]:
    c = basis.centers.detach()[:, 0]
    return [[float(c.min()), float(c.max())]]


class DataCache:
    """One-step data reduced to EDMD Gram matrices (several bases on the same samples in one pass) and gEDMD
    generators, cached per (seed, noise, dt, box)."""

    def __init__(self, system: Any, N: int, R: int) -> None:
        self.system, self.N, self.R = system, N, R
        self.grams: dict[tuple, dict[float, tuple[torch.Tensor, torch.Tensor]]] = {}
        self.gedmd: dict[tuple, Any] = {}
        self.timings: dict[str, float] = {}

    def edmd_grams(self, seed: int, noise: str, dt: float, half: float, wf: float,
                   wfs: list[float], x0: str = "grid") -> tuple[torch.Tensor, torch.Tensor]:
        """``(G, A)`` as estimate_generators builds them: G ``(K, K)`` (common noise) or ``(1 + m, K, K)``,
        A ``(1 + m, K, K)``. All widths in ``wfs`` are accumulated in the same pass over the samples."""
        key = (seed, noise, dt, half, x0)
        if key not in self.grams or wf not in self.grams[key]:
            t0 = time.perf_counter()
            bases = {w: basis_for(half, w) for w in sorted(set(wfs) | {wf})}
            box = data_box(bases[wf])
            sampler = OneStepSampler(self.system, dt, self.N, self.R, states=x0, seed=seed, box=box)
            cn = noise == "common"
            Gs: dict[float, list[torch.Tensor]] = {w: [] for w in bases}
            As: dict[float, list[torch.Tensor]] = {w: [] for w in bases}
            for mode in ["zero"] + [("step", j) for j in range(self.system.m)]:
                accs = {w: GramAccumulator(b) for w, b in bases.items()}
                for chunk in sampler.chunks(inputs=mode, common_noise=cn):
                    for acc in accs.values():
                        acc.update(chunk)
                for w, acc in accs.items():
                    Gs[w].append(acc.G)
                    As[w].append(acc.A)
            self.grams[key] = {w: (Gs[w][0] if cn else torch.stack(Gs[w]), torch.stack(As[w])) for w in bases}
            self.timings[f"grams seed={seed} {noise} dt={dt:g} box={half:g} x0={x0}"] = time.perf_counter() - t0
        return self.grams[key][wf]

    def gedmd_generators(self, seed: int, noise: str, dt: float, half: float, wf: float, mass: bool,
                         x0: str = "grid", amplitude: float = 1.0) -> Any:
        key = (seed, noise, dt, half, wf, mass, x0, amplitude)
        if key not in self.gedmd:
            t0 = time.perf_counter()
            basis = basis_for(half, wf)
            design = DataDesign(dt=dt, n_states=self.N, n_realizations=self.R, states=x0,
                                common_noise=noise == "common", seed=seed,
                                excitation="step" if amplitude == 1.0 else "symmetric", amplitude=amplitude)
            estimation = EstimationOptions(estimator="gedmd", mass_correction=mass)
            self.gedmd[key] = estimate_generators(self.system, basis, design, estimation, box=data_box(basis))
            tag = f"gedmd seed={seed} {noise} dt={dt:g} box={half:g} w={wf:g} x0={x0} a={amplitude:g}"
            self.timings[tag] = time.perf_counter() - t0
        return self.gedmd[key]


def indicator_of_domain(system: Any) -> Any:
    box = system.box.to(torch.float64)

    def h0(x: torch.Tensor) -> torch.Tensor:
        return ((x >= box[:, 0]) & (x <= box[:, 1])).all(dim=1).to(torch.float64)

    return h0


def _generators(s: dict[str, Any], seed: int, data: DataCache, basis: GaussianRBF, wfs: list[float],
                info: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
    """``(M0, Mg)`` of setting ``s`` from data seed ``seed``: gEDMD through estimate_generators, the Gram-matrix
    estimators from the cached Grams (several widths share one pass over the samples)."""
    if s["estimator"].startswith("gedmd"):
        amp = 10.0 if s["estimator"] == "gedmd_sym10" else 1.0
        gen = data.gedmd_generators(seed, s["noise"], s["dt"], s["half"], s["wf"], s["mass"], s["x0"], amp)
        return gen.M0, gen.Mg
    G, A = data.edmd_grams(seed, s["noise"], s["dt"], s["half"], s["wf"], wfs, s["x0"])
    reg = s["reg"] * float(G.reshape(-1, G.shape[-1], G.shape[-1])[0].diagonal().mean())
    info["reg_abs"] = reg
    Lam = basis.gram().detach().to(torch.float64)
    mass = basis.integral().detach().to(torch.float64) if s["mass"] else None
    opts = NSDMDOptions(max_iter=NSDMD_MAX_ITER) if s["estimator"].startswith("nsdmd") else None
    M0, Mg, diag = generators_from_grams(G, A, Lam, s["dt"], "pf", s["estimator"], reg, mass, nsdmd=opts)
    if "converged" in diag:
        info["nsdmd_converged"] = diag["converged"]
        info["nsdmd_iterations"] = diag["iterations"]
    return M0, Mg


def local_lqr(system: Any, dt: float, seed: int, local: dict[tuple, Any]) -> Any:
    """The stochastic LQR fitted from fresh-noise data near 0 (as bench_pf_control.py), cached per (dt, seed).
    local_lqr_from_data draws its data with ``design.seed + 1``: the design seed ``seed + 10`` keeps the data seed
    ``seed + 11`` of the earlier runs."""
    key = (dt, seed)
    if key not in local:
        design = DataDesign(dt=dt, seed=seed + 10, common_noise=False)
        local[key] = local_lqr_from_data(system, design, LocalLQROptions(radius=RECIPE["local_radius"], n_states=400,
                                                                         n_realizations=200))
    return local[key]


def solve_program(gens: tuple[torch.Tensor, torch.Tensor], basis: GaussianRBF, system: Any, loc: Any, delta: float,
                  h0: Any = None) -> PFResult:
    """The recipe's program and blended law (:func:`pf_controller`; blend on x'Px < blend_radius^2, scale 1e6)."""
    program = ProgramOptions(delta=delta, constraint=RECIPE["constraint"])
    solver = SolverOptions(drop_tol=RECIPE["drop_tol"])
    blend = LocalLQROptions(blend_radius=RECIPE["blend_radius"], blend_scale=1e6)
    return pf_controller(gens, basis, system, loc, program, solver, blend, h0=h0)


def build_controller(s: dict[str, Any], seed: int, data: DataCache, system: Any, wfs: list[float],
                     local: dict[tuple, Any]) -> tuple[Any, dict[str, Any]]:
    """The controller of setting ``s`` from data seed ``seed`` (None when the program fails) and diagnostics."""
    info: dict[str, Any] = {}
    basis = basis_for(s["half"], s["wf"])
    info["K"] = basis.K
    info["basis_box"] = data_box(basis)[0]
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        gens = _generators(s, seed, data, basis, wfs, info)
        info["estimate_s"] = time.perf_counter() - t0
        loc = local_lqr(system, s["dt"], seed, local)
        info["K_local"] = float(loc.K.reshape(-1)[0])
        t0 = time.perf_counter()
        h0 = None if s["h0"] == "psi1" else indicator_of_domain(system)
        try:
            res = solve_program(gens, basis, system, loc, s["delta"], h0)
        except (InfeasibleProblemError, SolverError) as e:
            info["program"] = f"{type(e).__name__}: {str(e)[:240]}"
            info["program_s"] = time.perf_counter() - t0
            info["warnings"] = sorted({f"{w.category.__name__}: {str(w.message)[:160]}" for w in caught})
            return None, info
    info["warnings"] = sorted({f"{w.category.__name__}: {str(w.message)[:160]}" for w in caught})
    sol = res.solution
    info.update(program=f"{sol.status} ({sol.solver})", program_s=time.perf_counter() - t0, K_kept=res.ocp.K_kept,
                objective=sol.objective, residual=sol.residual)
    xs = torch.tensor([[1.5], [3.0], [5.0], [8.0], [10.0]], dtype=torch.float64)
    info["law"] = sol.controller(xs)[:, 0].tolist()
    return (res.controller if s["blend"] else sol.controller), info


def variant_settings(base: dict[str, Any], factors: list[tuple[str, str, list[Any]]]) -> list[tuple[str, Any, dict]]:
    """(factor, level, setting) for every factor level around ``base`` (the base itself under every factor)."""
    out = []
    for fname, key, levels in factors:
        for lv in levels:
            out.append((fname, lv, {**base, key: lv}))
    return out


def summarise(rows: list[dict[str, Any]], base_rows: list[dict[str, Any]] | None) -> dict[str, Any]:
    """Mean over seeds; the spread; the paired difference to the baseline (same seeds)."""
    ok = [r for r in rows if r.get("ratio") is not None]
    out: dict[str, Any] = {"n_seeds": len(rows), "n_failed": len(rows) - len(ok)}
    if not ok:
        return out
    ratios = [r["ratio"] for r in ok]
    out["ratio_mean"] = statistics.fmean(ratios)
    out["ratio_sd_seeds"] = statistics.stdev(ratios) if len(ratios) > 1 else float("nan")
    out["ratio_se_eval"] = statistics.fmean([r["ratio_stderr"] for r in ok])  # mean per-seed paired se
    out["stabilised_mean"] = statistics.fmean([r["stabilised"] for r in ok])
    out["n_diverged"] = sum(r["n_diverged"] for r in ok)
    if base_rows is not None:
        bmap = {b["seed"]: b for b in base_rows if b.get("ratio") is not None}
        diffs = [r["ratio"] - bmap[r["seed"]]["ratio"] for r in ok if r["seed"] in bmap]
        if diffs:
            out["diff_mean"] = statistics.fmean(diffs)
            out["diff_se_seeds"] = statistics.stdev(diffs) / math.sqrt(len(diffs)) if len(diffs) > 1 else float("nan")
    return out


def fmt(x: Any, nd: int = 3) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    if abs(x) >= 1e3:
        return f"{x:.2e}"
    return f"{x:.{nd}f}"


def check_gram_path(system: Any, data: DataCache, sd: int, wfs: list[float]) -> dict[str, Any]:
    """The cached Gram path reproduces estimate_generators (the library's own estimate) on the fresh baseline."""
    b = basis_for(BASE["half"], 1.0)
    design = DataDesign(dt=BASE["dt"], n_states=data.N, n_realizations=data.R, states="grid", common_noise=False,
                        seed=sd)
    ref_gen = estimate_generators(system, b, design, EstimationOptions(mass_correction=True), box=data_box(b))
    G, A = data.edmd_grams(sd, "fresh", BASE["dt"], BASE["half"], 1.0, wfs)
    M0, Mg, _ = generators_from_grams(G, A, b.gram().detach(), BASE["dt"], "pf", "edmd", 0.0,
                                      b.integral().detach())
    err = max(float((M0 - ref_gen.M0).abs().max() / ref_gen.M0.abs().max()),
              float((Mg - ref_gen.Mg).abs().max() / ref_gen.Mg.abs().max()))
    print(f"  check: generators from the cached Grams vs estimate_generators: max rel diff {err:.1e}", flush=True)
    if err > 1e-10:
        raise SystemExit(f"cached Gram path differs from estimate_generators by {err:.2e}")
    return {"max_rel_diff_vs_estimate_generators": err}


def score_rows(sd: int, keys: Any, infos: dict[str, dict[str, Any]], ctrls: dict[str, Any],
               res: Any) -> dict[tuple[int, str], dict[str, Any]]:
    """One result row per setting of data seed ``sd`` (settings whose program failed: diagnostics only)."""
    rows: dict[tuple[int, str], dict[str, Any]] = {}
    for key in keys:
        row: dict[str, Any] = {"seed": sd, "info": infos[key]}
        if key in ctrls:
            sc = res[key]
            row.update(J=sc.J, ratio=sc.ratio, ratio_stderr=sc.ratio_stderr, stabilised=sc.stabilised,
                       n_diverged=sc.n_diverged, J_stderr=sc.J_stderr)
        rows[(sd, key)] = row
    return rows


def variant_tables(variants: dict[str, tuple[dict[str, Any], list[int]]], factors: list[tuple[str, str, list[Any]]],
                   results: dict[tuple[int, str], dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Per variant: one row per factor level, summarised over the variant's data seeds."""
    tables: dict[str, list[dict[str, Any]]] = {}
    for vname, (base, vseeds) in variants.items():
        base_rows = [results[(sd, setting_key(base))] for sd in vseeds]
        rows = []
        for fname, lv, s in variant_settings(base, factors):
            per = [results[(sd, setting_key(s))] for sd in vseeds]
            is_base = setting_key(s) == setting_key(base)
            summ = summarise(per, None if is_base else base_rows)
            rows.append({"factor": fname, "level": lv, "is_base": is_base, "setting": s, "key": setting_key(s),
                         "per_seed": per, **summ})
        tables[vname] = rows
    return tables


def study_factors(quick: bool, only: list[str] | None) -> list[tuple[str, str, list[Any]]]:
    factors = FACTORS
    if quick:
        factors = [(f, k, QUICK_LEVELS.get(f, lv)) for f, k, lv in FACTORS if f in QUICK_FACTORS]
    if only:
        factors = [t for t in factors if t[0] in only]
    return factors


def run(quick: bool, seed: int, seeds: list[int], common_seeds: list[int], n_paths: int,
        only: list[str] | None = None) -> dict[str, Any]:
    torch.set_num_threads(1)
    system = get_system(PROBLEM)
    N, R, T = (RECIPE["N"], RECIPE["R"], RECIPE["T"]) if not quick else (1000, 200, 10.0)
    factors = study_factors(quick, only)
    wfs = next(lv for f, _, lv in factors if f == "widths") if any(f == "widths" for f, _, _ in factors) else [1.0]
    variants = {"fresh": (BASE, [seed + s for s in seeds]),
                "common": ({**BASE, "noise": "common"}, [seed + s for s in common_seeds])}
    # every (seed, setting) to evaluate, deduplicated across variants and factors
    todo: dict[int, dict[str, dict[str, Any]]] = {}
    for base, vseeds in variants.values():
        for _, _, s in variant_settings(base, factors):
            for sd in vseeds:
                todo.setdefault(sd, {})[setting_key(s)] = s
    data = DataCache(system, N, R)
    local: dict[tuple, Any] = {}
    print(f"== pf_factor_study on {PROBLEM}: N = {N}, R = {R}, n_paths = {n_paths}, T = {T}, eval dt = "
          f"{RECIPE['eval_dt']}, fresh seeds {variants['fresh'][1]}, common seeds {variants['common'][1]}, "
          f"{sum(len(v) for v in todo.values())} controllers", flush=True)
    t0 = time.perf_counter()
    reference = solve_hjb_grid(system, num=4001)  # evaluate_controllers' default in 1-D
    timings: dict[str, float] = {"hjb_grid": time.perf_counter() - t0}
    eval_seed = seed + 1
    check: dict[str, Any] = {}
    results: dict[tuple[int, str], dict[str, Any]] = {}
    J_star: float | None = None
    for sd in sorted(todo):
        ctrls: dict[str, Any] = {}
        infos: dict[str, dict[str, Any]] = {}
        tb = time.perf_counter()
        for key, s in todo[sd].items():
            tc = time.perf_counter()
            c, infos[key] = build_controller(s, sd, data, system, wfs, local)
            print(f"    seed {sd} {key}: {infos[key].get('program')}, {time.perf_counter() - tc:.1f}s", flush=True)
            if c is not None:
                ctrls[key] = c
        timings[f"build seed={sd}"] = time.perf_counter() - tb
        if sd == sorted(todo)[0]:
            check = check_gram_path(system, data, sd, wfs)
        te = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", category=UserWarning)
            res = evaluate_controllers(system, ctrls, n_paths=n_paths, T=T, dt=RECIPE["eval_dt"], seed=eval_seed,
                                       reference=reference)
        timings[f"evaluate seed={sd}"] = time.perf_counter() - te
        assert res.reference is not None
        if J_star is None:
            J_star = res.reference.J_star
            ref_summary = {"J_star": res.reference.J_star, "J_star_stderr": res.reference.J_star_stderr,
                           "value_mean": res.reference.value_mean}
        elif res.reference.J_star != J_star:
            raise SystemExit(f"J* differs between evaluation calls ({res.reference.J_star} vs {J_star}): the calls "
                             "did not share x0 and noise")
        results.update(score_rows(sd, todo[sd], infos, ctrls, res))
        print(f"  seed {sd}: {len(ctrls)} controllers built in {timings[f'build seed={sd}']:.0f}s, evaluated in "
              f"{timings[f'evaluate seed={sd}']:.0f}s (J* = {J_star:.4g})", flush=True)
    timings.update(data.timings)
    return {"problem": PROBLEM, "recipe": RECIPE, "spacing": SPACING, "base": BASE, "quick": quick,
            "sizes": {"N": N, "R": R, "n_paths": n_paths, "T": T, "eval_dt": RECIPE["eval_dt"],
                      "eval_seed": eval_seed},
            "variants": {k: {"base": v[0], "seeds": v[1]} for k, v in variants.items()},
            "reference": ref_summary, "check": check, "tables": variant_tables(variants, factors, results),
            "timings": timings}


def markdown(out: dict[str, Any]) -> str:
    lines = []
    for vname, rows in out["tables"].items():
        seeds = out["variants"][vname]["seeds"]
        lines.append(f"\n### variant: {vname} noise (data seeds {seeds}; baseline rows in bold)\n")
        lines.append("| factor | level | K | J/J* mean | per seed (paired se) | sd over seeds | diff to baseline "
                     "(se over seeds) | stab % | diverged |")
        lines.append("|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            K = r["per_seed"][0]["info"].get("K", "-")
            per = ", ".join(f"{fmt(p['ratio'], 4)} ({fmt(p['ratio_stderr'], 4)})" if p.get("ratio") is not None
                            else str(p["info"].get("program", "failed")).split(":")[0] for p in r["per_seed"])
            diff = "-" if r["is_base"] or "diff_mean" not in r else (
                f"{'+' if r['diff_mean'] >= 0 else ''}{fmt(r['diff_mean'], 4)} ({fmt(r.get('diff_se_seeds'), 4)})")
            lvl = f"{r['level']:g}" if isinstance(r["level"], float) else str(r["level"])
            mean = fmt(r.get("ratio_mean"), 4)
            if r["is_base"]:
                mean = f"**{mean}**"
            stab = fmt(100 * r["stabilised_mean"], 2) if "stabilised_mean" in r else "-"
            div = r.get("n_diverged", "-")
            if r["n_failed"]:
                div = f"{div} ({r['n_failed']} failed)"
            sd = fmt(r.get("ratio_sd_seeds"), 4)
            lines.append(f"| {r['factor']} | {lvl} | {K} | {mean} | {per} | {sd} | {diff} | {stab} | {div} |")
    return "\n".join(lines)


def plot(out: dict[str, Any], path: Path) -> None:
    """J/J* per factor level (one dot per data seed, bar = mean), one panel per variant, log scale."""
    plt.switch_backend("Agg")  # files only, no display
    tabs = out["tables"]
    fig, axes = plt.subplots(len(tabs), 1, figsize=(13, 3.6 * len(tabs)), squeeze=False)
    for ax, (vname, rows) in zip(axes[:, 0], tabs.items(), strict=True):
        labels = []
        for i, r in enumerate(rows):
            lvl = f"{r['level']:g}" if isinstance(r["level"], float) else str(r["level"])
            labels.append(f"{r['factor']}: {lvl}")
            vals = [p["ratio"] for p in r["per_seed"] if p.get("ratio") is not None]
            col = "C3" if r["is_base"] else "C0"
            top = 30.0  # points above are drawn at the top edge as triangles
            if vals:
                inr = [v for v in vals if v <= top]
                ax.scatter([i] * len(inr), inr, s=14, color=col, zorder=3)
                n_out = len(vals) - len(inr)
                if n_out:
                    ax.scatter([i], [top], marker="^", s=30, color=col, zorder=3)
                    ax.annotate(f">{top:g} x{n_out}", (i, top), fontsize=6, ha="center", va="top",
                                xytext=(0, -6), textcoords="offset points")
                ax.hlines(min(statistics.fmean(vals), top), i - 0.35, i + 0.35, color=col, lw=2)
            if r["n_failed"]:
                ax.annotate("infeasible", (i, 1.0), rotation=90, fontsize=7, ha="center", va="bottom")
        ax.axhline(1.0, color="k", lw=0.6)
        ax.axhline(1.1, color="k", lw=0.6, ls="--")
        ax.set_yscale("log")
        ax.set_ylim(0.95, 34.0)
        ax.set_xticks(range(len(rows)), labels, rotation=75, fontsize=7)
        ax.set_ylabel("J / J*")
        ax.set_title(f"scalar_pf, {vname} noise in the data: one factor at a time (red: the baseline; dots: data "
                     f"seeds {out['variants'][vname]['seeds']}; dashed: 1.10)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sizes, a few factors (< 2 minutes)")
    ap.add_argument("--seed", type=int, default=0, help="offset added to every data seed; evaluation seed = seed + 1")
    ap.add_argument("--seeds", type=int, nargs="+", default=None, help="data seeds, fresh variant (default 0 1 2)")
    ap.add_argument("--common-seeds", type=int, nargs="+", default=None, help="data seeds, common variant (0 1)")
    ap.add_argument("--n-paths", type=int, default=None, help="evaluation paths (default 1000; quick 200)")
    ap.add_argument("--factors", nargs="+", default=None, choices=[f for f, _, _ in FACTORS],
                    help="run only these factors (and the baselines)")
    ap.add_argument("--plot", type=Path, default=None, help="also write a figure (PNG) to this path")
    ap.add_argument("--from-json", type=Path, default=None, help="re-render table/figure of a saved run (no runs)")
    a = ap.parse_args()
    if a.from_json is not None:
        out = json.loads(a.from_json.read_text())
        print(markdown(out))
        if a.plot is not None:
            plot(out, a.plot)
        return
    seeds = a.seeds if a.seeds is not None else ([0] if a.quick else [0, 1, 2])
    common = a.common_seeds if a.common_seeds is not None else ([0] if a.quick else [0, 1])
    n_paths = a.n_paths if a.n_paths is not None else (200 if a.quick else 1000)
    t0 = time.perf_counter()
    out = run(a.quick, a.seed, seeds, common, n_paths, a.factors)
    out["wall_s"] = time.perf_counter() - t0
    out["machine"] = {"platform": platform.platform(), "python": sys.version.split()[0], "torch": torch.__version__,
                      "threads": torch.get_num_threads(), "cpu_count": os.cpu_count(),
                      "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS")}
    out["command"] = "python benchmarks/pf_factor_study.py " + " ".join(sys.argv[1:])
    md = markdown(out)
    print(f"J* = {out['reference']['J_star']:.4g} +- {out['reference']['J_star_stderr']:.2g}")
    print(md)
    OUT.mkdir(parents=True, exist_ok=True)
    tag = ("_quick" if a.quick else "") + ("_" + "_".join(a.factors) if a.factors else "")
    path = OUT / f"pf_factor_study{tag}.json"
    out["markdown"] = md
    path.write_text(json.dumps(out, indent=2, default=lambda o: None if isinstance(o, float) and math.isnan(o)
                               else str(o)))
    print(f"wrote {path} ({out['wall_s']:.0f}s)")
    if a.plot is not None:
        plot(out, a.plot)


if __name__ == "__main__":
    main()
