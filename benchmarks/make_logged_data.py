"""Write a log of random-input episodes of any control-affine SDE, in the format sdeoc_torch.load_transitions reads.

    python benchmarks/make_logged_data.py --system duffing_pf --n-transitions 1000000 --episode-length 200 \
        --amplitude 5 --hold 5 --base-policy zero --dt 0.01 --seed 0 --out duffing_1e6.npz

``--class-path module:Class`` names any importable ControlAffineSDE subclass (constructed without arguments)
instead of a registered system. ``--base-policy lqr`` adds the stochastic LQR law of the system's linearisation,
``u = -K x``, to the held excitation; every logged input is clipped to ``|u| <= amplitude``. Start states are
uniform on the system's box (``--start-box`` scales it about its centre), noise is fresh on every step, and
diverged episodes are cut off at the divergence. A JSON summary (counts, shares, settings) is printed and, with
``--summary FILE``, saved.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from pathlib import Path

import torch

from sdeoc_torch.collect import ExplorationOptions, collect
from sdeoc_torch.systems import ControlAffineSDE, get_system
from sdeoc_torch.transitions import TransitionData, save_transitions


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--system", help="a registered system name (sdeoc_torch.get_system)")
    which.add_argument("--class-path", help="module:Class of a ControlAffineSDE subclass, built without arguments")
    p.add_argument("--n-transitions", type=int, required=True)
    p.add_argument("--episode-length", type=int, default=200, help="steps per episode")
    p.add_argument("--amplitude", type=float, default=5.0, help="input bound |u| <= amplitude")
    p.add_argument("--hold", type=int, default=5, help="steps an excitation value is held")
    p.add_argument("--base-policy", choices=("zero", "lqr"), default="zero")
    p.add_argument("--dt", type=float, default=0.01)
    p.add_argument("--start-box", type=float, default=1.0,
                   help="scale of the system's box about its centre for the start states")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="the .npz file to write")
    p.add_argument("--summary", help="also save the JSON summary here")
    return p


def _system(args: argparse.Namespace) -> ControlAffineSDE:
    if args.system is not None:
        return get_system(args.system)
    module, _, name = args.class_path.partition(":")
    if not name:
        raise SystemExit(f"--class-path must be module:Class, got {args.class_path!r}")
    cls = getattr(importlib.import_module(module), name)
    system = cls()
    if not isinstance(system, ControlAffineSDE):
        raise SystemExit(f"{args.class_path} is not a ControlAffineSDE subclass")
    return system


def _base_policy(system: ControlAffineSDE, kind: str):
    if kind == "zero":
        return None
    K, _ = system.stochastic_lqr()
    K = K.to(torch.float64)
    return lambda x: -x @ K.T


def _summary(system: ControlAffineSDE, data: TransitionData, args: argparse.Namespace, seconds: float) -> dict:
    box = system.box
    inside = ((data.x >= box[:, 0]) & (data.x <= box[:, 1])).all(1)
    mid = box.mean(1)
    return {
        "system": system.name, "n_transitions": data.N, "n_episodes": int(data.episode.unique().numel()),
        "dt": data.dt, "amplitude": args.amplitude, "hold": args.hold, "episode_length": args.episode_length,
        "base_policy": args.base_policy, "seed": args.seed, "max_abs_u": float(data.u.abs().max()),
        "share_in_box": float(inside.double().mean()),
        "share_low_half_per_axis": [float(v) for v in (data.x < mid).double().mean(0)],
        "seconds": round(seconds, 3), "out": Path(args.out).name, "torch": torch.__version__,
        "threads": torch.get_num_threads(),
    }


def main(argv: list[str] | None = None) -> dict:
    args = _parser().parse_args(argv)
    system = _system(args)
    mid = system.box.mean(1, keepdim=True)
    box = mid + (system.box - mid) * args.start_box
    options = ExplorationOptions(amplitude=args.amplitude, hold=args.hold, episode_length=args.episode_length,
                                 n_transitions=args.n_transitions, start_box=box,
                                 base_policy=_base_policy(system, args.base_policy), seed=args.seed)
    t0 = time.perf_counter()
    data = collect(system, options, dt=args.dt)
    seconds = time.perf_counter() - t0
    save_transitions(args.out, data)
    summary = _summary(system, data, args, seconds)
    text = json.dumps(summary, indent=2)
    sys.stdout.write(text + "\n")
    if args.summary:
        Path(args.summary).write_text(text + "\n")
    return summary


if __name__ == "__main__":
    main()
