"""Memory/time benchmark of the one-step sampler at the paper's vdp3_pf size (N = 5e5, R = 1e3, n = 3).

Streams every chunk (or a prefix with --max-chunks, extrapolating the time), touching it by summing y, and writes
peak RSS (getrusage) and wall time as JSON to benchmarks/out/bench_data_memory.json. Goal: peak RSS < 1 GB.

    python benchmarks/bench_data_memory.py [--n-states 5e5] [--n-realizations 1000] [--max-chunks K] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time

import torch

from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.systems import get_system


def _rss_mb() -> float:
    """Peak resident set size of this process so far, MiB (ru_maxrss is KiB on Linux, bytes on macOS)."""
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / (1024 * 1024) if sys.platform == "darwin" else r / 1024


def _current_rss_mb() -> float | None:
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", default="vdp3_pf")
    ap.add_argument("--n-states", type=float, default=5e5)
    ap.add_argument("--n-realizations", type=float, default=1e3)
    ap.add_argument("--dt", type=float, default=0.01)
    ap.add_argument("--max-chunk-elements", type=int, default=2**22)
    ap.add_argument("--max-chunks", type=int, default=None, help="stream only this many chunks; extrapolate time")
    ap.add_argument("--inputs", default="zero", help="'zero' or 'step' (unit step on input 0)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "out", "bench_data_memory.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    system = get_system(args.system)
    rss_import = _rss_mb()
    sampler = OneStepSampler(system, args.dt, int(args.n_states), int(args.n_realizations), seed=0,
                             max_chunk_elements=args.max_chunk_elements, device=args.device)
    inputs = "zero" if args.inputs == "zero" else ("step", 0)
    total = len(sampler)
    todo = total if args.max_chunks is None else min(total, args.max_chunks)
    checksum = 0.0
    samples = 0
    t0 = time.perf_counter()
    t_first = None
    for i in range(todo):
        c = sampler.chunk(i, inputs=inputs)
        checksum += float(c.y.sum())  # touch every element
        samples += c.y.shape[0] * c.y.shape[1]
        if i == 0:
            t_first = time.perf_counter() - t0
        if (i + 1) % max(1, todo // 10) == 0:
            el = time.perf_counter() - t0
            print(f"  chunk {i + 1}/{todo}  {el:.1f} s  peak RSS {_rss_mb():.0f} MiB", flush=True)
    if args.device.startswith("cuda"):
        torch.cuda.synchronize()
    wall = time.perf_counter() - t0
    result = {
        "system": args.system,
        "n_states": sampler.n_states,
        "n_realizations": sampler.n_realizations,
        "n": system.n,
        "dt": args.dt,
        "inputs": args.inputs,
        "max_chunk_elements": args.max_chunk_elements,
        "chunk_shape": [sampler.states_per_chunk, sampler.realizations_per_chunk, system.n],
        "n_chunks_total": total,
        "n_chunks_streamed": todo,
        "samples_streamed": samples,
        "wall_s": wall,
        "wall_s_full_extrapolated": wall * total / todo,
        "extrapolated": todo < total,
        "first_chunk_s": t_first,
        "samples_per_s": samples / wall,
        "peak_rss_mib": _rss_mb(),
        "peak_rss_after_import_mib": rss_import,
        "current_rss_mib": _current_rss_mb(),
        "goal_peak_rss_mib": 1024,
        "checksum_sum_y": checksum,
        "threads": args.threads,
        "device": args.device,
        "torch": torch.__version__,
        "python": platform.python_version(),
    }
    if args.device.startswith("cuda"):
        result["cuda_peak_allocated_mib"] = torch.cuda.max_memory_allocated() / 2**20
        result["cuda_device"] = torch.cuda.get_device_name()
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(result, fh, indent=2)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
