"""How soon a ``train.py`` run stops after SIGTERM or SIGINT, in a data pass and in the program solve.

    python benchmarks/bench_interrupt.py --json benchmarks/interrupt.json --label after
    python benchmarks/bench_interrupt.py --repo /path/to/older/checkout --json before.json --label before

Each case starts ``python train.py --config configs/vdp3_pf.yaml --out <tmp> --evaluate false`` in ``--repo``
(default: this checkout) with ``OMP_NUM_THREADS=1``, waits until the stage runs, sends the signal and times the
exit (the process is killed after ``--limit`` seconds). The stage is found from files both old and new versions
write: the program solve starts when ``checkpoints/02_local_lqr/last.ckpt`` appears (then ``--delay`` more
seconds, so that the native solver is running); the data pass is signalled ``--data-after`` seconds after the
start (past the imports, well before the pass ends). Results: benchmarks/INTERRUPT.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _case(repo: Path, stage: str, sig: signal.Signals, args: argparse.Namespace) -> dict:
    out = Path(tempfile.mkdtemp(prefix=f"interrupt_{stage}_"))
    cmd = [sys.executable, "train.py", "--config", "configs/vdp3_pf.yaml", "--out", str(out), "--evaluate", "false"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    t_start = time.perf_counter()
    p = subprocess.Popen(cmd, cwd=repo, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    marker = out / "checkpoints" / "02_local_lqr" / "last.ckpt"
    while p.poll() is None:
        if stage == "program" and marker.is_file():
            time.sleep(args.delay)
            break
        if stage == "data" and time.perf_counter() - t_start >= args.data_after:
            break
        time.sleep(0.05)
    if p.poll() is not None:
        return {"stage": stage, "signal": sig.name, "error": "the run ended before the signal"}
    t_signal = time.perf_counter()
    p.send_signal(sig)
    killed = False
    try:
        p.wait(timeout=args.limit)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()
        killed = True
    t_exit = time.perf_counter()
    output = p.stdout.read() if p.stdout is not None else ""
    return {"stage": stage, "signal": sig.name, "seconds_to_exit": round(t_exit - t_signal, 2),
            "signalled_after_s": round(t_signal - t_start, 1), "returncode": p.returncode, "killed": killed,
            "resume_command_printed": "--trainer.resume true" in output, "last_lines": output.splitlines()[-4:]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repo", type=Path, default=ROOT, help="checkout whose train.py is run")
    ap.add_argument("--label", default="after")
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "interrupt.json")
    ap.add_argument("--delay", type=float, default=3.0, help="seconds into the program stage")
    ap.add_argument("--data-after", type=float, default=15.0, help="seconds after the start (data pass)")
    ap.add_argument("--limit", type=float, default=180.0, help="kill after this many seconds")
    args = ap.parse_args()
    rows = []
    for stage in ("data", "program"):
        for sig in (signal.SIGTERM, signal.SIGINT):
            row = {"label": args.label, **_case(args.repo, stage, sig, args)}
            print(json.dumps(row), flush=True)
            rows.append(row)
    record = {"machine": f"{platform.node()} {platform.processor() or platform.machine()}, {os.cpu_count()} cores",
              "python": platform.python_version(), "rows": rows}
    old = json.loads(args.json.read_text()) if args.json.is_file() else {}
    old[args.label] = record
    args.json.write_text(json.dumps(old, indent=2))


if __name__ == "__main__":
    main()
