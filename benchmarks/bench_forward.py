"""Forward speed of a deployed controller: validated forward, ``unchecked()``, the exported ``.pt2`` program, and
the blended density law against one ``torch.exp`` of its (P, K) basis matrix.

    python benchmarks/bench_forward.py [--P 2000] [--num 17] [--calls 1000] [--repeats 5] [--threads 1]
        [--json benchmarks/forward.json]

The law is duffing_pf's shape (benchmarks/DEPLOY.md): 17 x 17 = 289 Gaussian RBF on [-3, 3]^2 (widths = spacing),
u = Psi'W / Psi'v blended with the LQR of the linearisation near the origin (LocalDensity on {x'Px < 0.5^2}).
v > 0 and W are seeded random coefficients: the cost of a forward does not depend on their values. States: P
uniform in 1.5 x D. Each repeat times, back to back (so machine load hits all alike): ``calls`` calls of one
``torch.exp`` of a (P, K) float64 matrix (a new output each call, as a forward allocates its own), then ``calls``
calls of each form; the ratios are per repeat, the table gives their median and the per-call times' median (wall
and CPU). "generic" is the same law evaluated the way every RBF controller was before the grid factorisation (the
(P, K) matrix of bumps, then two products). The 3-D rows time the density law alone on vdp3_pf's 637-RBF basis,
against one exp of its own (P, 637) matrix.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch

import sdeoc_torch as sc
from sdeoc_torch._validation import as_states
from sdeoc_torch.control import BlendedController, DensityController, LocalDensity

F64 = torch.float64


def build(num: int, seed: int = 0) -> tuple[BlendedController, sc.ControlAffineSDE]:
    system = sc.DuffingPF()
    basis = sc.GaussianRBF.grid((1.5 * system.box).tolist(), num)
    g = torch.Generator().manual_seed(seed)
    v = torch.rand(basis.K, generator=g, dtype=F64) + 0.05
    W = torch.randn(basis.K, system.m, generator=g, dtype=F64)
    lqr = sc.lqr_of_linearization(system)
    law = BlendedController(DensityController(basis, v, W), lqr, LocalDensity.from_radius(lqr.P, 0.5))
    return law.eval(), system


def generic(law: BlendedController) -> BlendedController:
    """The same law with the grid factorisation switched off: the (P, K) evaluation (benchmark only)."""
    other = copy.deepcopy(law)
    other.global_controller._grid_sizes = None
    return other


def law_3d(seed: int = 3) -> tuple[DensityController, DensityController, torch.Tensor]:
    """vdp3_pf's basis (7 x 7 x 13 = 637 RBF on [-1.5, 1.5]^2 x [-4, 2], widths 0.75 x spacing): the density law
    on the grid factorisation and on the (P, K) path, and its box (the states are drawn in it)."""
    box = [[-1.5, 1.5], [-1.5, 1.5], [-4.0, 2.0]]
    basis = sc.GaussianRBF.grid(box, [7, 7, 13], width=[0.75 * 0.5] * 3)
    g = torch.Generator().manual_seed(seed)
    law = DensityController(basis, torch.rand(basis.K, generator=g, dtype=F64) + 0.05,
                            torch.randn(basis.K, 1, generator=g, dtype=F64))
    old = copy.deepcopy(law)
    old._grid_sizes = None
    return law.unchecked(), old.unchecked(), torch.tensor(box, dtype=F64)


def states(system, count: int, seed: int = 1) -> torch.Tensor:
    box = system.box.to(F64)
    u = torch.rand(count, system.n, generator=torch.Generator().manual_seed(seed), dtype=F64)
    return box.mean(dim=1) + (2 * u - 1) * 0.75 * (box[:, 1] - box[:, 0])


def timed(fn: Callable[[], object], calls: int) -> tuple[float, float]:
    """(wall, CPU) seconds per call over ``calls`` calls (one warm call first)."""
    fn()
    w0, c0 = time.perf_counter(), time.process_time()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - w0) / calls, (time.process_time() - c0) / calls


def forms(law: BlendedController, x: torch.Tensor, program_path: Path) -> dict[str, Callable[[], object]]:
    fast = law.unchecked()
    program = torch.export.load(program_path).module()
    old = generic(law)
    return {"validated": lambda: law(x), "unchecked": lambda: fast(x), "exported": lambda: program(x),
            "generic (P, K) path": lambda: old(x)}


def parts(law: BlendedController, x: torch.Tensor) -> dict[str, Callable[[], object]]:
    """The pieces of one validated forward, for the profile rows."""
    dc = law.global_controller.unchecked()
    loc = law.local_density.unchecked()
    old = generic(law).global_controller
    return {"input validation (as_states)": lambda: as_states(x, 2, "x"),
            "density law, grid factorisation (unchecked)": lambda: dc.control_and_density(x),
            "local density rho_L": lambda: loc(x),
            "density law, generic: distance expansion + exp (P, K)": lambda: old.basis._features(x),
            "density law, generic: all": lambda: old.control_and_density(x)}


def run(args: argparse.Namespace) -> dict:
    torch.set_num_threads(args.threads)
    law, system = build(args.num)
    K = law.global_controller.basis.K
    x = states(system, args.P)
    one = x[:1]
    tmp = Path(tempfile.mkdtemp())
    path = sc.export_controller(law, tmp / "law.pt2", example_input=x[:64])
    with torch.no_grad():
        u = law(x)
        agree = {name: float((f() - u).abs().max()) for name, f in forms(law, x, path).items()}
        rows: dict[str, dict[str, list[float]]] = {}
        load_before = os.getloadavg()
        # arguments in [-50, 0]: no underflow, so the reference exp runs at its full speed
        arg = torch.empty(args.P, K, dtype=F64).uniform_(-50.0, 0.0, generator=torch.Generator().manual_seed(2))
        grid3, old3, box3 = law_3d()
        u3 = torch.rand(args.P, 3, generator=torch.Generator().manual_seed(4), dtype=F64)
        x3 = box3[:, 0] + u3 * (box3[:, 1] - box3[:, 0])
        arg3 = torch.empty(args.P, grid3.basis.K, dtype=F64).uniform_(-50.0, 0.0)
        agree["3-D density law, generic vs grid"] = float((grid3(x3) - old3(x3)).abs().max())
        for _ in range(args.repeats):
            e3_w, e3_c = timed(lambda: torch.exp(arg3), args.calls)
            for name, fn in (("grid factorisation", lambda: grid3(x3)), ("generic (P, K) path", lambda: old3(x3))):
                w, c = timed(fn, args.calls)
                r = rows.setdefault(f"3-D, K = {grid3.basis.K}, B={args.P}: density law, {name}", {})
                r.setdefault("wall", []).append(w)
                r.setdefault("cpu", []).append(c)
                r.setdefault("ratio_cpu", []).append(c / e3_c)
                r.setdefault("ratio_wall", []).append(w / e3_w)
            exp_w, exp_c = timed(lambda: torch.exp(arg), args.calls)
            rows.setdefault("torch.exp (P, K)", {}).setdefault("wall", []).append(exp_w)
            rows["torch.exp (P, K)"].setdefault("cpu", []).append(exp_c)
            for name, fn in {**forms(law, x, path), **parts(law, x)}.items():
                w, c = timed(fn, args.calls)
                r = rows.setdefault(f"B={args.P}: {name}", {})
                r.setdefault("wall", []).append(w)
                r.setdefault("cpu", []).append(c)
                r.setdefault("ratio_cpu", []).append(c / exp_c)
                r.setdefault("ratio_wall", []).append(w / exp_w)
            for name, fn in forms(law, one, path).items():
                w, c = timed(fn, args.calls)
                r = rows.setdefault(f"B=1: {name}", {})
                r.setdefault("wall", []).append(w)
                r.setdefault("cpu", []).append(c)
        load_after = os.getloadavg()
    summary = {}
    for name, r in rows.items():
        s = {k: statistics.median(v) for k, v in r.items()}
        s["calls_per_s_cpu"] = 1.0 / s["cpu"]
        summary[name] = s
    return {"command": "python benchmarks/bench_forward.py " + " ".join(f"--{k} {v}" for k, v in vars(args).items()
                                                                       if k != "json"),
            "machine": {"platform": platform.platform(), "processor": _cpu_name(), "cores": os.cpu_count(),
                        "torch": torch.__version__, "threads": args.threads,
                        "load_average_before": load_before, "load_average_after": load_after},
            "problem": {"P": args.P, "K": K, "n": system.n, "m": system.m, "calls": args.calls,
                        "repeats": args.repeats},
            "max_abs_difference_to_validated": agree, "raw": rows, "median": summary}


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def table(res: dict) -> str:
    lines = ["| form | per call, CPU (wall) | calls/s (CPU) | x one exp (CPU; wall) |", "|---|---|---|---|"]
    for name, s in res["median"].items():
        ratio = (f"{s['ratio_cpu']:.2f}; {s['ratio_wall']:.2f}" if "ratio_cpu" in s else "1")
        lines.append(f"| {name} | {s['cpu'] * 1e6:.0f} us ({s['wall'] * 1e6:.0f} us) | "
                     f"{s['calls_per_s_cpu']:.0f} | {ratio} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--P", type=int, default=2000, help="states per call")
    p.add_argument("--num", type=int, default=17, help="RBF per dimension (K = num^2)")
    p.add_argument("--calls", type=int, default=1000)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", type=str, default="benchmarks/forward.json")
    args = p.parse_args(argv)
    res = run(args)
    Path(args.json).write_text(json.dumps(res, indent=2))
    print(json.dumps(res["machine"]))
    print(f"max |u - validated|: {res['max_abs_difference_to_validated']}")
    print(table(res))
    return res


if __name__ == "__main__":
    main()
