#!/usr/bin/env bash
# GPU benchmark, prepared to run in under 5 minutes on one GPU: paper-size vdp3_pf Gram accumulation
# (N = 5e5, R = 1e3, K = 512: as much as fits in the Gram budget, the measured fraction reported) and NSDMD
# at K = 225 and 512. Prints one JSON line (also written to benchmarks/out/gpu_bench.json).
#
#   bash benchmarks/gpu.sh                       # on a machine with a CUDA GPU
#   BUDGET=120 bash benchmarks/gpu.sh            # shorter
#   bash benchmarks/gpu.sh --small --device cpu  # tiny CPU check of the script (what CI runs)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
BUDGET=${BUDGET:-200}   # seconds for the measured work; imports, data for NSDMD and the check come on top
if command -v nvidia-smi >/dev/null 2>&1; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader >&2 || true
fi
"$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, 'available', torch.cuda.is_available())" >&2
# hard stop at 5 minutes whatever happens
exec timeout 295 "$PY" benchmarks/gpu_bench.py --budget "$BUDGET" "$@"
