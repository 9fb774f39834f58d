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
from sdeoc_torch.reference import solve_hjb_grid
from sdeoc_torch.systems import LinearSDE, get_system

OUT = Path(__file__).resolve().parent / "out"
DT = 0.01


def riccati_p(a: float, b: float, s: float, q: float, r: float) -> float:
    c = 2 * a + s * s
    return r * (c + math.sqrt(c * c + 4 * q * b * b / r)) / (2 * b * b)


def run_kpi(system: Any, basis: Monomials, n: int, r: int, k0: Any = None, **kw: Any) -> dict[str, Any]:
    t = time.perf_counter()
    try:
        res = KoopmanPolicyIteration(system, basis, DT if "dt" not in kw else kw.pop("dt"), n, r, **kw).fit(k0)
    except DivergenceError as e:
        d = getattr(e, "diagnosis", {})
        return {"error": str(e), "iteration": d.get("iteration"), "spectral_abscissa": d.get("spectral_abscissa"),
                "runtime_s": time.perf_counter() - t}
    out = res.summary()
    out["runtime_s"] = time.perf_counter() - t
    out["_result"] = res
    return out


def judge(system: Any, controllers: dict[str, Any], ref: Any, n_paths: int, T: float, dt: float,  # noqa: N803
          seed: int = 1) -> dict[str, Any]:
    """Closed-loop cost from x0 ~ U(D) with common random numbers; J/J* against the grid HJB policy simulated on the
    same paths (evaluate_controllers from sdeoc_torch.evaluation is used when it exists)."""
    try:
        from sdeoc_torch.evaluation import evaluate_controllers  # type: ignore[attr-defined]
    except ImportError:
        evaluate_controllers = None
    if evaluate_controllers is not None:
        rep = evaluate_controllers(system, controllers, n_paths=n_paths, T=T, dt=dt, seed=seed, reference=ref)
        return {"protocol": "sdeoc_torch.evaluation.evaluate_controllers", "report": _plain(rep)}
    gen = torch.Generator().manual_seed(seed)
    box = system.box
    x0 = box[:, 0] + torch.rand(n_paths, system.n, generator=gen, dtype=torch.float64) * (box[:, 1] - box[:, 0])
    allc = dict(controllers)
    allc["hjb_grid"] = ref.controller()
    rows: dict[str, Any] = {}
    for name, c in allc.items():
        sim = simulate(system, c, x0, T, dt, seed=seed)
        ok = ~sim.diverged
        near = (sim.x_final.norm(dim=1) < 0.05 * float((box[:, 1] - box[:, 0]).max())) & ok
        cost = sim.cost
        rows[name] = {
            "J": float(cost.mean()), "J_stderr": float(cost.std() / math.sqrt(n_paths)),
            "diverged_share": float(sim.diverged.double().mean()), "stabilised_share": float(near.double().mean()),
        }
    jstar = rows["hjb_grid"]["J"]
    for v in rows.values():
        v["J_over_Jstar"] = v["J"] / jstar
    rows["E_V_grid(x0)"] = float(ref.value(x0).mean())
    return {"protocol": f"fallback: simulate(), {n_paths} paths, T={T}, dt={dt}, common noise; J* = grid HJB policy",
            "rows": rows}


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


def value_error(res: Any, ref: Any, x: torch.Tensor) -> dict[str, float]:
    v = res.value_function()(x)
    vr = ref.value(x)
    rel = (v - vr).abs() / vr.abs()
    return {"max_rel": float(rel.max()), "mean_rel": float(rel.mean()), "argmax": x[int(rel.argmax())].tolist()}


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
                row.update(error=run["error"])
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
    t = time.perf_counter()
    ref = solve_hjb_grid(system, num=(201, 201))
    out: dict[str, Any] = {"hjb": {**ref.summary(), "runtime": time.perf_counter() - t}}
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
        out[f"kpi/{mode}"] = row
        print("luo2d", mode, row.get("value_error_vs_grid"), row.get("error"), f"{row['runtime_s']:.1f}s")
    out["judge"] = judge(system, controllers, ref, n_paths=4000, T=20.0, dt=0.005)
    print("luo2d judge", json.dumps(out["judge"], indent=1)[:2000])
    return out


def section_scalar() -> dict[str, Any]:
    system = get_system("scalar_kpi")
    t = time.perf_counter()
    ref = solve_hjb_grid(system, num=2001)
    out: dict[str, Any] = {"hjb": {**ref.summary(), "runtime": time.perf_counter() - t}}
    xs = torch.linspace(-5, 5, 2001, dtype=torch.float64)[:, None]
    xs = xs[xs[:, 0].abs() >= 0.5]
    gain = math.sqrt(1.0 / 0.1)  # LQR(Q = 1, R = 0.1) of x' = u: u = -sqrt(Q/R) x

    def k0(x: torch.Tensor) -> torch.Tensor:
        return -gain * x

    controllers: dict[str, Any] = {"k0 = LQR": k0, "deterministic analytic": system.analytic_policy}
    variants = [
        ("x0..x3/data/lstsq", (0, 3), {"closed_loop": "data", "evaluation": "lstsq"}),
        ("x0..x3/data/solve", (0, 3), {"closed_loop": "data", "evaluation": "solve"}),
        ("x0..x3/data/series", (0, 3), {"closed_loop": "data", "evaluation": "series"}),
        ("x0..x3/projected/lstsq", (0, 3), {"closed_loop": "projected", "evaluation": "lstsq"}),
        ("x0..x4/data/lstsq", (0, 4), {"closed_loop": "data", "evaluation": "lstsq"}),
        ("x0..x4/data/lstsq/dt=0.001", (0, 4), {"closed_loop": "data", "evaluation": "lstsq", "dt": 0.001}),
        ("x0..x3/data/lstsq/fresh-noise", (0, 3), {"closed_loop": "data", "common_noise": False}),
    ]
    for name, deg, kw in variants:
        basis = Monomials(1, deg)
        run = run_kpi(system, basis, 500, 100, k0=k0, max_iter=40, **kw)
        row: dict[str, Any] = strip(run)
        if "_result" in run:
            res = run["_result"]
            row["value_error_vs_grid"] = value_error(res, ref, xs)
            if name in ("x0..x3/data/lstsq", "x0..x3/data/solve", "x0..x4/data/lstsq", "x0..x3/projected/lstsq"):
                controllers[f"kpi {name}"] = res.policy()
        out[name] = row
        print("scalar", name, row.get("W"), row.get("value_error_vs_grid"), row.get("error"))
    out["judge"] = judge(system, controllers, ref, n_paths=4000, T=20.0, dt=0.005)
    print("scalar judge", json.dumps(out["judge"], indent=1)[:2000])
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
