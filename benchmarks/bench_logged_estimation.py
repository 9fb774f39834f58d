"""Cost of the estimators on logged transitions: generators_from_transitions (both regression targets) and
local_lqr_from_transitions on a random-input log of a benchmark system, at several log sizes. Saves JSON.

    python benchmarks/bench_logged_estimation.py --system duffing_pf --sizes 100000 1000000 \
        --num-per-dim 17 --scale 1.5 --out benchmarks/logged_estimation.json

The log: ``collect`` with a held uniform excitation (``--amplitude``, ``--hold``), episodes of
``--episode-length`` steps from uniform start states on the system's box, fresh noise. Timed: the estimator
only (the log is made once, at the largest size, and cut to each size).
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import torch

from sdeoc_torch.basis_factories import RBFGrid
from sdeoc_torch.collect import ExplorationOptions, collect
from sdeoc_torch.methods import local_lqr_from_transitions
from sdeoc_torch.operators import generators_from_transitions
from sdeoc_torch.options import EstimationOptions, LocalLQROptions
from sdeoc_torch.systems import get_system
from sdeoc_torch.transitions import TransitionData


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--system", default="duffing_pf")
    p.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    p.add_argument("--num-per-dim", type=int, default=17)
    p.add_argument("--scale", type=float, default=1.5)
    p.add_argument("--estimators", nargs="+", default=["edmd", "gedmd"])
    p.add_argument("--amplitude", type=float, default=5.0)
    p.add_argument("--hold", type=int, default=5)
    p.add_argument("--episode-length", type=int, default=200)
    p.add_argument("--dt", type=float, default=0.01)
    p.add_argument("--radius", type=float, default=0.3, help="the local LQR's fit box half-width")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="benchmarks/logged_estimation.json")
    return p


def _timed(fn):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t0, time.process_time() - c0


def main(argv: list[str] | None = None) -> dict:
    args = _parser().parse_args(argv)
    system = get_system(args.system)
    basis = RBFGrid(num_per_dim=args.num_per_dim, scale=args.scale).grid(system)
    options = ExplorationOptions(amplitude=args.amplitude, hold=args.hold, episode_length=args.episode_length,
                                 n_transitions=max(args.sizes), seed=args.seed)
    log, wall, cpu = _timed(lambda: collect(system, options, dt=args.dt))
    local = LocalLQROptions(radius=args.radius)
    rows = []
    for N in sorted(args.sizes):
        part = TransitionData(log.x[:N], log.u[:N], log.y[:N], log.dt)
        for est in args.estimators:
            estimation = EstimationOptions(estimator=est, reg=1e-10, mass_correction=True)
            g, w, c = _timed(lambda part=part, estimation=estimation: generators_from_transitions(
                part, basis, kind="pf", estimation=estimation))
            rows.append({"what": f"generators_from_transitions[{est}, pf]", "N": N, "K": basis.K, "wall_s": w,
                         "cpu_s": c, "cond": g.metadata["diagnostics"]["cond"]})
        _, w, c = _timed(lambda part=part: local_lqr_from_transitions(system, part, local))
        rows.append({"what": "local_lqr_from_transitions", "N": N, "wall_s": w, "cpu_s": c})
    result = {"system": args.system, "K": basis.K, "m": system.m, "dt": args.dt, "log_seconds": wall,
              "log_cpu_seconds": cpu, "threads": torch.get_num_threads(), "torch": torch.__version__,
              "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "rows": rows}
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
