"""vdp3_pf: error of data-driven P-F generators against the Galerkin (model-based) ones on the 637-bump basis.

Measures what the data-driven vdp3 recipe needed (benchmarks/PF_CONTROL.md, vdp3 section): the data margin around
the basis box, the excitation amplitude with fresh noise, and the number of realisations. For each data design it
estimates ``M0``, ``Mg`` (mass-corrected) and reports, against the Galerkin generators of the same basis,

* ``coef_M0``, ``coef_Mg``: relative Frobenius error of the coefficient matrices,
* ``weak_M0``, ``weak_Mg``: the same for ``Lam M`` (the matrices tested against the basis; no ``Lam^-1``),
* ``L2_M0v``, ``L2_Mgv``: relative L2 error of the density ``Psi'(M v)`` for three test densities v (a blob at 0,
  a blob at (0, 0, -2), all ones), min and max.

    python benchmarks/vdp3_generator_study.py [--quick] [--designs NAME ...]

Writes ``benchmarks/out/vdp3_generator_study.json``. The Galerkin generators are computed once (about 90 s) and
cached in ``benchmarks/out/``. Full run: about 10 minutes on one thread of a 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import torch

from sdeoc_torch.control.model_based import galerkin_generators
from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.operators import (
    GeneratorAccumulator,
    GramAccumulator,
    design_moments,
    excitation_modes,
    generators_from_grams,
)
from sdeoc_torch.pipelines import RBFGrid
from sdeoc_torch.systems import VanDerPol3PF

OUT = Path(__file__).resolve().parent / "out"
BOX = [[-1.5, 1.5], [-1.5, 1.5], [-4.0, 2.0]]
# name -> (estimator, N, R, margin in widths, common noise, excitation, amplitude, width factor or None)
DESIGNS: dict[str, tuple] = {
    "R100_unit_nomargin": ("gedmd", 40000, 100, 0.0, False, "step", 1.0, None),
    "R100_unit_crn_nomargin": ("gedmd", 40000, 100, 0.0, True, "step", 1.0, None),
    "R100_unit_crn": ("gedmd", 40000, 100, 3.0, True, "step", 1.0, None),
    "R100_unit": ("gedmd", 40000, 100, 3.0, False, "step", 1.0, None),
    "R100_sym10": ("gedmd", 40000, 100, 3.0, False, "symmetric", 10.0, None),
    "R400_sym10": ("gedmd", 40000, 400, 3.0, False, "symmetric", 10.0, None),
    "R1000_sym10": ("gedmd", 40000, 1000, 3.0, False, "symmetric", 10.0, None),
    "R1000_sym10_w0.6": ("gedmd", 40000, 1000, 3.0, False, "symmetric", 10.0, 0.6),
    "edmd_R100_unit": ("edmd", 40000, 100, 3.0, False, "step", 1.0, None),
}
QUICK = ["R100_unit_crn_nomargin", "R100_unit_crn", "R100_unit", "R100_sym10"]


def basis_for(wf: float | None) -> Any:
    return RBFGrid([7, 7, 13], box=BOX, scale=1.0, width_factor=wf).build(VanDerPol3PF())


def model_generators(basis: Any, wf: float | None) -> tuple[torch.Tensor, torch.Tensor]:
    path = OUT / f"vdp3_model_637{'' if wf is None else f'_wf{wf:g}'}.pt"
    if path.exists():
        d = torch.load(path, weights_only=True)
        return d["M0"], d["Mg"]
    g = galerkin_generators(VanDerPol3PF(), basis, points_per_width=3.0 if wf is None else 1.5)
    OUT.mkdir(parents=True, exist_ok=True)
    torch.save({"M0": g.M0, "Mg": g.Mg}, path)
    return g.M0, g.Mg


def run_design(name: str, seed: int) -> dict[str, Any]:
    est, N, R, margin, common, exc, amp, wf = DESIGNS[name]
    system = VanDerPol3PF()
    basis = basis_for(wf)
    M0m, Mgm = model_generators(basis, wf)
    s = float(basis.widths.max())
    box = torch.tensor(BOX, dtype=torch.float64) + torch.tensor([-margin * s, margin * s], dtype=torch.float64)
    t0 = time.perf_counter()
    sampler = OneStepSampler(system, 0.01, N, R, seed=seed, box=box, states="grid")
    modes = excitation_modes(system.m, exc, amp)
    accs = {k: GeneratorAccumulator(basis, 0.01) if est == "gedmd" else GramAccumulator(basis) for k in modes}
    for k, spec in modes.items():
        for ch in sampler.chunks(inputs=spec, common_noise=common):
            accs[k].update(ch)
    t_data = time.perf_counter() - t0

    G, A, Ed = design_moments(list(accs.values()), exc, amp)
    M0, Mg, _ = generators_from_grams(G, A, basis.gram(), 0.01, kind="pf", estimator=est, mass=basis.integral(),
                                      diffusion_part=Ed)
    Mg, Mgm = Mg[0], Mgm.reshape(-1, basis.K, basis.K)[0]
    Lam = basis.gram().to(torch.float64)

    def rel(a: torch.Tensor, b: torch.Tensor) -> float:
        return float((a - b).norm() / b.norm())

    def l2(e: torch.Tensor, ref: torch.Tensor) -> float:
        return float((e @ Lam @ e / (ref @ Lam @ ref)).sqrt())

    c = basis.centers.detach().to(torch.float64)
    tests = [torch.exp(-(c ** 2).sum(1) / 0.5), torch.exp(-((c - torch.tensor([0.0, 0.0, -2.0])) ** 2).sum(1) / 0.5),
             torch.ones(basis.K, dtype=torch.float64)]
    e0 = [l2(M0 @ v - M0m @ v, M0m @ v) for v in tests]
    eg = [l2(Mg @ v - Mgm @ v, Mgm @ v) for v in tests]
    return {"design": name, "estimator": est, "N": sampler.n_states, "R": R, "margin_widths": margin,
            "common_noise": common, "excitation": exc, "amplitude": amp, "width_factor": wf,
            "cond_Lam": float(torch.linalg.cond(Lam)), "data_s": t_data,
            "coef_M0": rel(M0, M0m), "coef_Mg": rel(Mg, Mgm), "weak_M0": rel(Lam @ M0, Lam @ M0m),
            "weak_Mg": rel(Lam @ Mg, Lam @ Mgm), "L2_M0v": [min(e0), max(e0)], "L2_Mgv": [min(eg), max(eg)]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help=f"only {QUICK}")
    ap.add_argument("--designs", nargs="+", choices=sorted(DESIGNS), default=None)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    torch.set_num_threads(int(os.environ.get("BENCH_THREADS", "1")))
    names = a.designs or (QUICK if a.quick else list(DESIGNS))
    rows = []
    print("| design | coef M0 | coef Mg | weak M0 | weak Mg | L2 of M0 v | L2 of Mg v | data s |")
    print("|---|---|---|---|---|---|---|---|")
    for name in names:
        r = run_design(name, a.seed)
        rows.append(r)
        print(f"| {name} | {r['coef_M0']:.3g} | {r['coef_Mg']:.3g} | {r['weak_M0']:.2e} | {r['weak_Mg']:.2e} | "
              f"{r['L2_M0v'][0]:.3f}-{r['L2_M0v'][1]:.3f} | {r['L2_Mgv'][0]:.3f}-{r['L2_Mgv'][1]:.3f} | "
              f"{r['data_s']:.0f} |", flush=True)
    OUT.mkdir(parents=True, exist_ok=True)
    out = {"rows": rows, "command": "python benchmarks/vdp3_generator_study.py " + " ".join(sys.argv[1:]),
           "machine": {"platform": platform.platform(), "torch": torch.__version__, "threads": torch.get_num_threads()}}
    path = OUT / "vdp3_generator_study.json"
    path.write_text(json.dumps(out, indent=2))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
