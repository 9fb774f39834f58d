"""Koopman policy iteration: the paper's examples at the paper's data sizes, plus the LQ check.

Usage: python benchmarks/bench_kpi.py [section ...]   (sections: lq luo2d0 luo2d scalar; default all)
Writes benchmarks/out/kpi.json (and prints a summary). Truth: the scalar stochastic Riccati equation, luo2d's
V* = 0.5 x1^2 + x2^2 at sigma = 0, the grid HJB solver (sdeoc_torch.reference) and Monte Carlo on the true SDE.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import torch

from sdeoc_torch.bases import Monomials
from sdeoc_torch.control import KoopmanPolicyIteration
from sdeoc_torch.data import simulate
from sdeoc_torch.errors import DivergenceError
from sdeoc_torch.evaluation import baseline_controllers, evaluate_controllers
from sdeoc_torch.options import DataDesign, DiscountOptions, PolicyIterationOptions
from sdeoc_torch.reference import solve_hjb_grid
from sdeoc_torch.systems import LinearSDE, get_system

OUT = Path(__file__).resolve().parent / "out"
DT = 0.01


def riccati_p(a: float, b: float, s: float, q: float, r: float) -> float:
    c = 2 * a + s * s
    return r * (c + math.sqrt(c * c + 4 * q * b * b / r)) / (2 * b * b)


def run_kpi(system: Any, basis: Monomials, n: int, r: int, k0: Any = None, policy_basis: Monomials | None = None,
            discount: str = "auto", **kw: Any) -> dict[str, Any]:
    """KPI on ``n`` i.i.d. uniform states x ``r`` realisations (the library default design); ``kw``: ``dt``,
    ``common_noise``, ``seed`` (the data design) and :class:`PolicyIterationOptions` fields."""
    t = time.perf_counter()
    design = DataDesign(dt=kw.pop("dt", DT), n_states=n, n_realizations=r, states="uniform",
                        **{k: kw.pop(k) for k in ("common_noise", "seed") if k in kw})
    try:
        kpi = KoopmanPolicyIteration(system, basis, design, PolicyIterationOptions(**kw),
                                     DiscountOptions(mode=discount), policy_basis=policy_basis)
        res = kpi.fit(k0)
    except DivergenceError as e:
        d = getattr(e, "diagnosis", {})
        return {"error": str(e), "iteration": d.get("iteration"), "spectral_abscissa": d.get("spectral_abscissa"),
                "runtime_s": time.perf_counter() - t, "_values": d.get("values"),
                "spectral_abscissae": d.get("spectral_abscissae")}
    out = res.summary()
    out["runtime_s"] = time.perf_counter() - t
    out["_result"] = res
    return out


def judge(system: Any, controllers: dict[str, Any], ref: Any, n_paths: int, T: float, dt: float,
          seed: int = 1) -> dict[str, Any]:
    """The judging protocol (docs/JUDGING.md; sdeoc_torch.evaluation): x0 ~ U(D), common random numbers, J/J*
    against the grid-HJB policy simulated on the same noise, stabilised share; baselines (LQR of the linearisation,
    analytic law)."""
    allc = dict(controllers)
    try:
        allc.update(baseline_controllers(system))
    except Exception as e:  # noqa: BLE001 -- a missing baseline must not stop the benchmark
        print("baselines unavailable:", e)
    rep = evaluate_controllers(system, allc, n_paths=n_paths, T=T, dt=dt, seed=seed, reference=ref)
    print(rep.table())
    return rep.to_dict()


def _plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, torch.Tensor):
        return obj.tolist()
    if isinstance(obj, (int, float, str, bool)) or obj is None:
        return obj
    if hasattr(obj, "__dict__"):
        return _plain(vars(obj))
    return str(obj)


class Richardson:
    """Value reference from two grid-HJB solves on the same box with spacings h and h/2. The upwind scheme is first
    order where the drift dominates (measured on luo2d against Monte Carlo of u* = -x1 x2: benchmarks/KPI.md), so
    V_0 ~ 2 V_{h/2} - V_h removes the leading error."""

    def __init__(self, system: Any, num: int | tuple[int, ...], margin: float) -> None:
        fine = tuple(2 * k - 1 for k in num) if isinstance(num, tuple) else 2 * num - 1
        t = time.perf_counter()
        self.coarse = solve_hjb_grid(system, num=num, margin=margin)
        self.fine = solve_hjb_grid(system, num=fine, margin=margin)
        self.runtime_s = time.perf_counter() - t

    def value(self, x: torch.Tensor) -> torch.Tensor:
        return 2.0 * self.fine.value(x) - self.coarse.value(x)

    def summary(self) -> dict[str, Any]:
        return {"coarse": self.coarse.summary(), "fine": self.fine.summary(), "runtime_s": self.runtime_s}


def value_error(res: Any, ref: Any, x: torch.Tensor) -> dict[str, Any]:
    v = res.value_function()(x)
    out: dict[str, Any] = {}
    refs = {"richardson": ref.value(x), "grid_fine": ref.fine.value(x)} if isinstance(ref, Richardson) else {
        "grid": ref.value(x)}
    for name, vr in refs.items():
        rel = (v - vr).abs() / vr.abs()
        i = int(rel.argmax())
        out[name] = {"max_rel": float(rel.max()), "mean_rel": float(rel.mean()), "argmax": x[i].tolist()}
    return out


def mc_value(system: Any, policy: Any, pts: torch.Tensor, paths: int, T: float, dt: float) -> torch.Tensor:
    """Monte Carlo cost-to-go of ``policy`` from each point (an upper bound on V* there). ``(P, n) -> (P,)``."""
    sim = simulate(system, policy, pts.repeat_interleave(paths, 0), T, dt, seed=11)
    return sim.cost.reshape(pts.shape[0], paths).mean(1)


def strip(d: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in d.items() if not k.startswith("_")}


# ---------------------------------------------------------------------------------------------------- sections
def section_lq() -> dict[str, Any]:
    out: dict[str, Any] = {}
    for a in (-0.5, 0.5):
        b, s, r = 1.0, 0.3, 4.0
        p = riccati_p(a, b, s, 1.0, r)
        system = LinearSDE(A=a, B=b, Q=1.0, r=r, sigma=s, box=[[-1.0, 1.0]])
        for mode in ("projected", "data"):
            for ev in ("lstsq", "solve", "series"):
                basis = Monomials(1, (1, 2))
                run = run_kpi(system, basis, 4000, 1000, policy_basis=Monomials(1, (1, 1)), closed_loop=mode,
                              evaluation=ev, max_iter=60)
                row = {"riccati_p": p, "mode": mode, "evaluation": ev, "runtime_s": run["runtime_s"]}
                if "error" in run:
                    row["error"] = run["error"]
                else:
                    w2 = run["W"][basis.index_of((2,))]
                    row.update({"p_kpi": w2, "rel_err": abs(w2 - p) / p, "gain": run["policy_coef"][0][0],
                                "gain_true": -b * p / r, "iterations": run["iterations"],
                                "converged": run["converged"], "lambda0": run["lambdas"][0]})
                out[f"a={a}/{mode}/{ev}"] = row
                print("lq", f"a={a}", mode, ev, {k: row[k] for k in row if k in ("p_kpi", "rel_err", "error")})
    # spread over data seeds at the test's sizes (N R = 4e6), projected and data
    a, b, s, r = -0.5, 1.0, 0.3, 4.0
    p = riccati_p(a, b, s, 1.0, r)
    system = LinearSDE(A=a, B=b, Q=1.0, r=r, sigma=s, box=[[-1.0, 1.0]])
    for mode in ("projected", "data"):
        errs = []
        for seed in range(8):
            run = run_kpi(system, Monomials(1, (1, 2)), 4000, 1000, policy_basis=Monomials(1, (1, 1)),
                          closed_loop=mode, seed=seed)
            errs.append((run["W"][1] - p) / p)
        out[f"seeds/{mode}"] = {"signed_rel_err": errs, "mean": sum(errs) / len(errs),
                                "max_abs": max(abs(e) for e in errs),
                                "share_within_1pct": sum(abs(e) < 0.01 for e in errs) / len(errs)}
        print("lq seeds", mode, out[f"seeds/{mode}"])
    # the "x^2 only" basis: the value is fine from closed-loop data, the projected variant cannot see u
    a, b, s, r = -0.5, 1.0, 0.3, 4.0
    system = LinearSDE(A=a, B=b, Q=1.0, r=r, sigma=s, box=[[-1.0, 1.0]])
    for mode in ("data", "projected"):
        run = run_kpi(system, Monomials(1, (2, 2)), 4000, 1000, policy_basis=Monomials(1, (1, 1)), closed_loop=mode)
        p = riccati_p(a, b, s, 1.0, r)
        out[f"x2only/{mode}"] = ({"error": run["error"]} if "error" in run else
                                 {"p_kpi": run["W"][0], "riccati_p": p, "rel_err": abs(run["W"][0] - p) / p,
                                  "gain": run["policy_coef"][0][0], "gain_true": -b * p / r})
        print("lq x^2 only", mode, out[f"x2only/{mode}"])
    return out


def luo_target(basis: Monomials) -> torch.Tensor:
    t = torch.zeros(basis.K, dtype=torch.float64)
    t[basis.index_of((2, 0))] = 0.5
    t[basis.index_of((0, 2))] = 1.0
    return t


def section_luo2d0() -> dict[str, Any]:
    system = get_system("luo2d_kpi", sigma=0.0)
    out: dict[str, Any] = {}
    # sigma = 0: all R realisations coincide, so R = 1 gives the same Gram matrices as the paper's R = 1e2
    for mode in ("data", "projected"):
        for disc in ("auto", "none"):
            basis = Monomials(2, (1, 4))
            kw: dict[str, Any] = {"closed_loop": mode, "discount": disc, "max_iter": 40}
            if disc == "none":
                kw.update(strict=False, max_iter=12)
            run = run_kpi(system, basis, 30000, 1, **kw)
            row: dict[str, Any] = {"runtime_s": run["runtime_s"]}
            if "_result" in run:
                res = run["_result"]
                dev = (res.values - luo_target(basis)).abs().max(dim=1).values
                row.update({
                    "iterations": run["iterations"], "converged": run["converged"],
                    "W": dict(zip(basis.names, [round(v, 5) for v in run["W"]], strict=True)),
                    "max_abs_dev_from_Vstar": float(dev[-1]), "dev_per_iteration": dev.tolist(),
                    "lambdas": run["lambdas"], "spectral_abscissa": run["spectral_abscissa"],
                })
            else:
                row.update(error=run["error"], spectral_abscissa=run["spectral_abscissae"])
                if run["_values"] is not None:
                    dev = (run["_values"] - luo_target(basis)).abs().max(dim=1).values
                    row["dev_per_iteration"] = dev.tolist()
                    row["norm_W_minus_Wstar_per_iteration"] = (run["_values"] - luo_target(basis)).norm(dim=1).tolist()
            out[f"{mode}/{disc}"] = row
            print("luo2d sigma=0", mode, disc, {k: row.get(k) for k in ("iterations", "max_abs_dev_from_Vstar",
                                                                        "error")})
    return out


def box_minus_ball(lo: float, hi: float, num: int, radius: float) -> torch.Tensor:
    g = torch.linspace(lo, hi, num, dtype=torch.float64)
    x = torch.cartesian_prod(g, g)
    return x[x.norm(dim=1) >= radius]


def section_luo2d() -> dict[str, Any]:
    system = get_system("luo2d_kpi")
    ref = Richardson(system, (151, 151), margin=0.5)  # h = 0.04 and 0.02 on [-3, 3]^2
    out: dict[str, Any] = {"hjb": ref.summary()}
    pts = torch.tensor([[0.5, 0.0], [0.0, 0.5], [1.0, 1.0], [1.5, 0.0], [0.0, 1.5], [2.0, -2.0], [-2.0, 2.0],
                        [2.0, 2.0]], dtype=torch.float64)
    out["pointwise"] = {"x": pts.tolist(), "grid_h0.04": ref.coarse.value(pts).tolist(),
                        "grid_h0.02": ref.fine.value(pts).tolist(), "richardson": ref.value(pts).tolist(),
                        "mc_cost_of_u*=-x1x2": mc_value(system, system.analytic_policy, pts, 400, 20.0, 0.002).tolist(),
                        "deterministic_Vstar": system.analytic_value(pts).tolist()}
    xs = box_minus_ball(-2.0, 2.0, 81, 0.5)
    controllers: dict[str, Any] = {"deterministic u* = -x1 x2": system.analytic_policy}
    for mode in ("data", "projected"):
        basis = Monomials(2, (1, 4))
        run = run_kpi(system, basis, 30000, 100, closed_loop=mode, max_iter=40)
        row: dict[str, Any] = strip(run)
        if "_result" in run:
            res = run["_result"]
            row["value_error_vs_grid"] = value_error(res, ref, xs)
            row["value_error_vs_deterministic_Vstar"] = {
                "max_rel": float(((res.value_function()(xs) - system.analytic_value(xs)).abs()
                                  / system.analytic_value(xs)).max())}
            controllers[f"kpi_{mode}"] = res.policy()
            row["pointwise_V_kpi"] = res.value_function()(pts).tolist()
            row["pointwise_mc_cost_of_kpi_policy"] = mc_value(system, res.policy(), pts, 400, 20.0, 0.002).tolist()
        out[f"kpi/{mode}"] = row
        print("luo2d", mode, row.get("value_error_vs_grid"), row.get("error"), f"{row['runtime_s']:.1f}s")
    print("luo2d pointwise", out["pointwise"])
    out["judge"] = judge(system, controllers, ref.fine, n_paths=4000, T=20.0, dt=0.005)
    return out


# configs/scalar_kpi_paper.yaml
SCALAR_DEFAULT = {"degree": (0, 4), "n_states": 5000, "n_realizations": 100, "dt": 0.0025}
SCALAR_PAPER = {"degree": (0, 3), "n_states": 500, "n_realizations": 100, "dt": 0.01}  # the paper's


def scalar_reference_check(system: Any, xs: torch.Tensor) -> dict[str, Any]:
    """Accuracy of the grid value reference on ``xs``: grids with h = 0.01, 0.005, 0.0025 on [-10, 10], the two
    Richardson pairs, and at sigma = 0 the closed form V* (paper correction 1, docs/THEORY.md#correction-1:
    r = 0.1) as outside truth."""
    out: dict[str, Any] = {}
    for name, sysm in (("sigma=0.1", system), ("sigma=0", get_system("scalar_kpi", sigma=0.0))):
        v = {num: solve_hjb_grid(sysm, num=num, margin=1.0).value(xs) for num in (2001, 4001, 8001)}
        r1, r2 = 2 * v[4001] - v[2001], 2 * v[8001] - v[4001]

        def rel(a: torch.Tensor, b: torch.Tensor) -> float:
            return float(((a - b).abs() / b.abs()).max())

        row = {f"grid_h{h}_vs_richardson_fine": rel(v[num], r2) for h, num in ((0.01, 2001), (0.005, 4001),
                                                                              (0.0025, 8001))}
        row["richardson_coarse_vs_fine"] = rel(r1, r2)
        if name == "sigma=0":
            vstar = sysm.analytic_value(xs)
            row["richardson_coarse_vs_closed_form"] = rel(r1, vstar)
            row["grid_h0.01_vs_closed_form"] = rel(v[2001], vstar)
        out[name] = row
        print("scalar reference", name, row)
    return out


def scalar_reference_shape(ref: Richardson) -> dict[str, Any]:
    """The reference's shape: V/x^2 on a few points and its L2 projections onto a few monomial sets (is the value a
    cubic? benchmarks/KPI.md)."""
    xg = torch.linspace(-5, 5, 2001, dtype=torch.float64)[:, None]
    vg = ref.value(xg)
    out: dict[str, Any] = {"x": [0.5, 1.0, 2.0, 3.0, 4.0, 5.0]}
    px = torch.tensor(out["x"], dtype=torch.float64)[:, None]
    out["V_over_x2"] = (ref.value(px) / px[:, 0] ** 2).tolist()
    for powers in ((2, 3), (2, 3, 4), (2, 4, 6)):
        P = torch.stack([xg[:, 0] ** k for k in powers], 1)
        w = torch.linalg.lstsq(P, vg[:, None]).solution[:, 0]
        rel = ((P @ w - vg).abs() / vg.abs())[xg[:, 0].abs() >= 0.5]
        out[f"L2_fit_x^{powers}"] = {"coef": w.tolist(), "max_rel": float(rel.max())}
    print("scalar reference shape", out)
    return out


def section_scalar() -> dict[str, Any]:
    system = get_system("scalar_kpi")
    xs = torch.linspace(-5, 5, 2001, dtype=torch.float64)[:, None]
    xs = xs[xs[:, 0].abs() >= 0.5]
    out: dict[str, Any] = {"reference_accuracy": scalar_reference_check(system, xs)}
    ref = Richardson(system, 2001, margin=1.0)  # h = 0.01 and 0.005 on [-10, 10]
    out["hjb"] = ref.summary()
    out["reference_shape"] = scalar_reference_shape(ref)
    gain = math.sqrt(1.0 / 0.1)  # LQR(Q = 1, R = 0.1) of x' = u: u = -sqrt(Q/R) x

    def k0(x: torch.Tensor) -> torch.Tensor:
        return -gain * x

    def cfg(base: dict[str, Any], **over: Any) -> dict[str, Any]:
        c = dict(base)
        c.update(over)
        return c

    controllers: dict[str, Any] = {"k0 = LQR": k0, "deterministic analytic": system.analytic_policy}
    variants = [
        ("PAPER x0..x3/N=500/dt=0.01/data/lstsq", SCALAR_PAPER, {}),
        ("x0..x3/N=500/dt=0.01/data/solve", SCALAR_PAPER, {"evaluation": "solve"}),
        ("x0..x3/N=500/dt=0.01/data/series", SCALAR_PAPER, {"evaluation": "series"}),
        ("x0..x3/N=500/dt=0.01/projected/lstsq", SCALAR_PAPER, {"closed_loop": "projected"}),
        ("x0..x3/N=500/dt=0.01/data/fresh-noise", SCALAR_PAPER, {"common_noise": False}),
        ("x0..x4/N=500/dt=0.01", cfg(SCALAR_PAPER, degree=(0, 4)), {}),
        ("x0..x4/N=5000/dt=0.01", cfg(SCALAR_DEFAULT, dt=0.01), {}),
        ("x0..x4/N=5000/dt=0.005", cfg(SCALAR_DEFAULT, dt=0.005), {}),
        ("DEFAULT x0..x4/N=5000/dt=0.0025", SCALAR_DEFAULT, {}),
        ("x0..x4/N=5000/dt=0.0025/projected", SCALAR_DEFAULT, {"closed_loop": "projected"}),
        ("x0..x6/N=5000/dt=0.0025", cfg(SCALAR_DEFAULT, degree=(0, 6)), {}),
        ("x0..x3/N=5000/dt=0.0025", cfg(SCALAR_DEFAULT, degree=(0, 3)), {}),
    ]
    judged = ("PAPER x0..x3/N=500/dt=0.01/data/lstsq", "x0..x3/N=500/dt=0.01/data/solve",
              "x0..x3/N=500/dt=0.01/projected/lstsq", "x0..x4/N=5000/dt=0.005", "DEFAULT x0..x4/N=5000/dt=0.0025")
    for name, c, kw in variants:
        run = run_kpi(system, Monomials(1, c["degree"]), c["n_states"], c["n_realizations"], k0=k0, max_iter=40,
                      dt=c["dt"], **kw)
        row: dict[str, Any] = strip(run)
        if "_result" in run:
            res = run["_result"]
            row["value_error_vs_grid"] = value_error(res, ref, xs)
            if name in judged:
                controllers[f"kpi {name}"] = res.policy()
        out[name] = row
        print("scalar", name, [round(w, 5) for w in row.get("W", [])], row.get("value_error_vs_grid"),
              row.get("error"))
    # seed spread (data sample and noise) of the max relative error, paper basis vs default, and the dt ladder
    seeds = list(range(9))
    for name, c in (("PAPER", SCALAR_PAPER), ("DEFAULT", SCALAR_DEFAULT), ("x0..x4/N=5000/dt=0.005",
                                                                         cfg(SCALAR_DEFAULT, dt=0.005)),
                    ("x0..x4/N=5000/dt=0.01", cfg(SCALAR_DEFAULT, dt=0.01))):
        errs, w2 = [], []
        for seed in seeds:
            run = run_kpi(system, Monomials(1, c["degree"]), c["n_states"], c["n_realizations"], k0=k0, max_iter=40,
                          dt=c["dt"], seed=seed)
            errs.append(value_error(run["_result"], ref, xs)["richardson"]["max_rel"])
            w2.append(run["W"][2])
        out[f"seeds/{name}"] = {"seeds": seeds, "max_rel": errs, "worst": max(errs), "mean": sum(errs) / len(errs),
                                "W_x2": w2}
        print("scalar seeds", name, f"worst {100 * max(errs):.2f}% mean {100 * sum(errs) / len(errs):.2f}%",
              [round(e * 100, 2) for e in errs])
    # Euler-Maruyama one-step bias of (K - I)/dt: for V = p x^2 under u = -(p/r) x (a_c = -p/r) the estimate of
    # A x^2 = (2 a_c + s^2) x^2 is (2 a_c + s^2 + a_c^2 dt) x^2, so V is too large by a_c^2 dt / |2 a_c + s^2|.
    # Measured with 10x the realisations (R = 1000) so that sampling noise is small, against the L2 fit of the
    # reference onto {x^2, x^4}.
    p_ref = out["reference_shape"]["L2_fit_x^(2, 3, 4)"]["coef"][0]
    a_c = -p_ref / system.r
    ladder = {}
    for dt in (0.01, 0.005, 0.0025):
        run = run_kpi(system, Monomials(1, (0, 4)), 5000, 1000, k0=k0, max_iter=40, dt=dt)
        ladder[str(dt)] = {"W_x2": run["W"][2], "rel_to_reference_fit": run["W"][2] / p_ref - 1.0,
                           "predicted_bias": a_c**2 * dt / abs(2 * a_c + 0.1**2),
                           "max_rel": value_error(run["_result"], ref, xs)["richardson"]["max_rel"]}
        print("scalar dt ladder", dt, ladder[str(dt)])
    out["dt_bias_R=1000"] = ladder
    out["judge"] = judge(system, controllers, ref.fine, n_paths=4000, T=20.0, dt=0.005)
    return out


def main(argv: list[str]) -> None:
    torch.set_num_threads(1)
    sections = {"lq": section_lq, "luo2d0": section_luo2d0, "luo2d": section_luo2d, "scalar": section_scalar}
    chosen = argv or list(sections)
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / "kpi.json"
    results: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}
    for name in chosen:
        t = time.perf_counter()
        results[name] = sections[name]()
        results[name]["section_runtime_s"] = time.perf_counter() - t
        path.write_text(json.dumps(_plain(results), indent=1))
    print(f"wrote {path}")


if __name__ == "__main__":
    main(sys.argv[1:])
