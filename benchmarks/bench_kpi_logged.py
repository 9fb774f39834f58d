"""Koopman policy iteration from a log against the designed-data KPI, on the true SDE. Saves JSON.

    python benchmarks/bench_kpi_logged.py --system luo2d_kpi --sizes 100000 1000000 --amplitude 2 \
        --out benchmarks/kpi_logged.json

Per size: a random-input log (``collect``: held uniform excitation, episodes from uniform start states, fresh
noise), its transitions with ``x`` in the system's box, the Koopman generators on monomials of degree 1..4 from
one regression (``generators_from_transitions``, kind "koopman"), policy iteration on them with no simulator
call (``KoopmanPolicyIteration.from_generators``, projected closed loop, discount continuation from k0 = 0), and
the Monte Carlo check of the result. The designed-data KPI (``kpi_controller``: N = 3000 uniform states x R = 50,
u = 0 and the unit step, fresh closed-loop data per policy) gets the same check on the same paths.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from sdeoc_torch.bases import Monomials
from sdeoc_torch.collect import ExplorationOptions, collect
from sdeoc_torch.control import KoopmanPolicyIteration
from sdeoc_torch.methods import kpi_controller
from sdeoc_torch.operators import generators_from_transitions
from sdeoc_torch.options import DataDesign, EstimationOptions, MonteCarloCheck, PolicyIterationOptions
from sdeoc_torch.systems import get_system
from sdeoc_torch.transitions import TransitionData


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--system", default="luo2d_kpi")
    p.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    p.add_argument("--amplitude", type=float, default=2.0)
    p.add_argument("--hold", type=int, default=5)
    p.add_argument("--episode-length", type=int, default=200)
    p.add_argument("--dt", type=float, default=0.01)
    p.add_argument("--paths", type=int, default=2000)
    p.add_argument("--horizon", type=float, default=10.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="benchmarks/kpi_logged.json")
    return p


def _in_box(log: TransitionData, box: torch.Tensor) -> TransitionData:
    inside = ((log.x >= box[:, 0]) & (log.x <= box[:, 1])).all(dim=1)
    return TransitionData(log.x[inside], log.u[inside], log.y[inside], log.dt)


def main(argv: list[str] | None = None) -> dict:
    args = _parser().parse_args(argv)
    system = get_system(args.system)
    basis = Monomials(system.n, (1, 4))
    check = MonteCarloCheck(paths=args.paths, T=args.horizon)
    rows = []
    for N in args.sizes:
        t0 = time.perf_counter()
        log = collect(system, ExplorationOptions(amplitude=args.amplitude, hold=args.hold,
                                                 episode_length=args.episode_length, n_transitions=N,
                                                 seed=args.seed), dt=args.dt)
        data = _in_box(log, system.box)
        t1 = time.perf_counter()
        gens = generators_from_transitions(data, basis, kind="koopman",
                                           estimation=EstimationOptions(estimator="edmd", mass_correction=False))
        states = data.x[:: max(1, data.N // 200_000)].contiguous()
        res = KoopmanPolicyIteration.from_generators(system, basis, gens, states, check=check).fit()
        t2 = time.perf_counter()
        rows.append({"N": N, "in_box": data.N, "amplitude": args.amplitude, "collect_s": t1 - t0,
                     "estimate_and_fit_s": t2 - t1, "iterations": res.iterations, "mc": res.mc,
                     "policy_coef": res.policy_coef.tolist()})
    t0 = time.perf_counter()
    designed = kpi_controller(system, basis, DataDesign(dt=args.dt, n_states=3000, n_realizations=50,
                                                        states="uniform", excitation="step", amplitude=1.0),
                              PolicyIterationOptions(closed_loop="data"), check=check)
    result = {"system": args.system, "rows": rows, "designed": {"mc": designed.mc, "seconds": time.perf_counter() - t0,
                                                                 "iterations": designed.iterations},
              "torch": torch.__version__, "threads": torch.get_num_threads()}
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
