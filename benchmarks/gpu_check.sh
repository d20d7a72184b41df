#!/usr/bin/env bash
# The CUDA path end to end: the tiny profile on CPU and on CUDA, same seed, compared by
# benchmarks/gpu_check.py (tolerances stated there). Usage: bash benchmarks/gpu_check.sh OUT
set -euo pipefail
out=${1:-gpu_check}
cd "$(dirname "$0")/.."
python -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)" || {
  echo "gpu_check: no CUDA device here"; exit 1; }
python - "$out/scans" <<'PY'
import sys
import numpy as np
import open3d as o3d
from gencorres.io import write_off
m = o3d.geometry.TriangleMesh.create_sphere(1.0, 24)
V, F = np.asarray(m.vertices), np.asarray(m.triangles)
for k, a in enumerate([(1, 1, 1), (1.3, 1, .85), (.85, 1.15, 1.25), (1.2, .8, 1), (1, 1.3, .9)]):
    write_off(f"{sys.argv[1]}/e{k}.off", V * np.array(a) * 30, F)
PY
for dev in cpu cuda; do
  /usr/bin/time -v gencorres -q fit "$out/scans" --out "$out/run_$dev" --profile tiny \
    --device "$dev" --workers 2 --force 2> "$out/time_$dev.txt" || { cat "$out/time_$dev.txt"; exit 1; }
  grep -E "Elapsed|Maximum resident" "$out/time_$dev.txt" | sed "s/^/$dev: /"
done
python benchmarks/gpu_check.py "$out/run_cpu" "$out/run_cuda"
