"""Three control logs that tell a log's state density from its other traits (episodes, held inputs, one successor).

    PYTHONPATH=benchmarks python benchmarks/logged_density_study.py --class-path recipe_systems:Pendulum2D \
        --episodic pend_1e6.npz --n-uniform 3000000 --box-scale 1.8 --amplitude 5 --out-prefix pend_

writes, from independent one-step transitions (start states i.i.d. uniform on ``box-scale`` x the system's box,
inputs uniform in ``|u| <= amplitude``, fresh noise, the episodic log's ``dt``):

* ``<prefix>uniform.npz``: all ``n-uniform`` of them;
* ``<prefix>episodic_density.npz``: those kept with probability proportional to the episodic log's state density
  (a 36 x 36 histogram over the sampling box, its largest cell kept with probability 1), so the same density as
  the episodic log without its episodes;
* ``<prefix>uniform_subsample.npz``: as many, drawn uniformly from the first file (the sample-size control).

Each is then judged like the episodic log (``train.py --config C --data FILE --out DIR``); the results are in
benchmarks/LOGGED.md, "What the pendulum's logs lack".
"""

from __future__ import annotations

import argparse
import importlib
from typing import Any

import numpy as np
import torch

from sdeoc_torch.data import OneStepSampler

#: histogram cells per dimension of the episodic density
BINS = 36


def _system(class_path: str) -> Any:
    module, name = class_path.split(":")
    return getattr(importlib.import_module(module), name)()


def _uniform_transitions(system: Any, n: int, box_scale: float, amplitude: float, dt: float,
                         seed: int) -> dict[str, np.ndarray]:
    box = torch.as_tensor(system.box, dtype=torch.float64) * box_scale
    sampler = OneStepSampler(system, dt, n, 1, states="uniform", seed=seed, box=box)
    parts = [(c.x, c.u[:, 0], c.y[:, 0]) for c in sampler.chunks(inputs=("random", amplitude), common_noise=False)]
    x, u, y = (torch.cat(p).numpy() for p in zip(*parts, strict=True))
    return {"x": x, "u": u, "y": y, "box": box.numpy()}


def _save(path: str, x: np.ndarray, u: np.ndarray, y: np.ndarray, dt: float) -> None:
    np.savez(path, x=x, u=u, y=y, dt=np.float64(dt), episode=np.arange(x.shape[0]) % 1000)
    print(f"{path}: {x.shape[0]} transitions")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--class-path", required=True, help="module:Class of a ControlAffineSDE, built without arguments")
    p.add_argument("--episodic", required=True, help="the episodic log (.npz with x, u, y, dt)")
    p.add_argument("--n-uniform", type=int, default=3_000_000)
    p.add_argument("--box-scale", type=float, default=1.8)
    p.add_argument("--amplitude", type=float, default=5.0)
    p.add_argument("--seed", type=int, default=11, help="seed of the uniform transitions")
    p.add_argument("--resample-seed", type=int, default=3, help="seed of the density resampling and the subsample")
    p.add_argument("--out-prefix", required=True)
    args = p.parse_args()
    episodic = np.load(args.episodic, allow_pickle=False)
    dt = float(episodic["dt"])
    data = _uniform_transitions(_system(args.class_path), args.n_uniform, args.box_scale, args.amplitude, dt, args.seed)
    x, u, y, box = data["x"], data["u"], data["y"], data["box"]
    _save(args.out_prefix + "uniform.npz", x, u, y, dt)
    hist, _ = np.histogramdd(episodic["x"], bins=BINS, range=[tuple(b) for b in box])
    cell = np.clip(((x - box[:, 0]) / (box[:, 1] - box[:, 0]) * BINS).astype(int), 0, BINS - 1)
    rng = np.random.default_rng(args.resample_seed)
    keep = rng.random(x.shape[0]) < (hist / hist.max())[tuple(cell.T)]
    _save(args.out_prefix + "episodic_density.npz", x[keep], u[keep], y[keep], dt)
    pick = rng.choice(x.shape[0], int(keep.sum()), replace=False)
    _save(args.out_prefix + "uniform_subsample.npz", x[pick], u[pick], y[pick], dt)


if __name__ == "__main__":
    main()
