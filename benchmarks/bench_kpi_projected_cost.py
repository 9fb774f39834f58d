"""KPI with a cost no polynomial basis holds (q = 1 - cos 2x, tests/control/test_kpi_cost.py's CosineCost), carried
as its projection on monomials of degree 1..6: the stated residual, the value against the grid HJB of the true cost,
and J/J* by the judging protocol. Saves benchmarks/kpi_projected_cost.json.

    python benchmarks/bench_kpi_projected_cost.py
"""

from __future__ import annotations

import json
import sys
import time
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "control"))

from test_kpi_cost import CosineCost, _kpi  # noqa: E402

from sdeoc_torch.evaluation import evaluate_controllers  # noqa: E402
from sdeoc_torch.reference import solve_hjb_grid  # noqa: E402


def main() -> None:
    torch.set_default_dtype(torch.float64)
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = _kpi(0.05).fit()
    fit_s = time.perf_counter() - t0
    ref = solve_hjb_grid(CosineCost(), num=2001)
    x = torch.linspace(-1.2, 1.2, 25)[:, None]
    v, vr = res.value_function()(x).detach(), ref.value(x)
    ev = evaluate_controllers(CosineCost(), {"kpi": res.policy()}, n_paths=2000, T=20.0, dt=0.005, seed=0,
                              reference=ref)
    out = {"q_residual": res.meta["q_residual"], "iterations": res.iterations, "fit_s": fit_s,
           "V_max_rel_err_vs_grid": float((v - vr).abs().max() / vr.abs().max()),
           "J_ratio": ev["kpi"].ratio, "J_ratio_stderr": ev["kpi"].ratio_stderr, "stabilised": ev["kpi"].stabilised,
           "warnings": [str(w.message) for w in caught if "q is carried" in str(w.message)]}
    (ROOT / "benchmarks" / "kpi_projected_cost.json").write_text(json.dumps(out, indent=2))
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
