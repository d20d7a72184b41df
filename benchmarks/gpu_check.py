"""The CUDA path end to end: the tiny profile fitted on CPU and on CUDA with the same seed,
then the losses, shapes and maps compared (run on a machine with a GPU:
`bash benchmarks/gpu_check.sh OUT`).

Tolerances (CUDA kernels are not bit-identical to the CPU's, and training amplifies the
differences, so the checks widen along the pipeline):
  stage I   first epoch's loss within 1e-3 (relative); last epoch's within 10 %
  stage III last epoch's fit term within 25 %; Chamfer to the inputs within 25 %
  maps      at least half of the input vertices map to within 2 mean template edge
            lengths of where the CPU run maps them
Prints one line per check and exits 1 if any fails.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np


def last_rows(path: Path) -> tuple[dict, dict]:
    rows = list(csv.DictReader(open(path)))
    return rows[0], rows[-1]


def rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(a), abs(b), 1e-12)


def main(cpu: Path, cuda: Path) -> int:
    from gencorres.geometry.mesh import mean_edge_length
    from gencorres.io import read_map, read_shape

    checks = []
    a0, a1 = last_rows(cpu / "stage1" / "loss.csv")
    b0, b1 = last_rows(cuda / "stage1" / "loss.csv")
    checks.append(("stage I first-epoch loss", rel(float(a0["loss"]), float(b0["loss"])), 1e-3))
    checks.append(("stage I last-epoch loss", rel(float(a1["loss"]), float(b1["loss"])), 0.10))
    _, a3 = last_rows(cpu / "stage3" / "loss.csv")
    _, b3 = last_rows(cuda / "stage3" / "loss.csv")
    checks.append(("stage III last-epoch fit", rel(float(a3["fit"]), float(b3["fit"])), 0.25))
    ra = json.loads((cpu / "report.json").read_text())
    rb = json.loads((cuda / "report.json").read_text())
    checks.append(("stage III Chamfer to the inputs", rel(ra["stage3_chamfer_pct_height"],
                                                           rb["stage3_chamfer_pct_height"]),
                   0.25))
    tmpl = read_shape(cpu / "stage2" / "template.ply")
    edge = mean_edge_length(tmpl.V, tmpl.F)
    close = []
    for f in sorted((cpu / "maps").glob("*.txt")):
        ma, mb = read_map(f), read_map(cuda / "maps" / f.name)
        close.append(np.mean(np.linalg.norm(tmpl.V[ma] - tmpl.V[mb], axis=1) < 2 * edge))
    checks.append(("maps: share of vertices within 2 edges (1 - share)", 1 - min(close), 0.5))
    failed = 0
    for name, value, limit in checks:
        ok = value <= limit
        failed += not ok
        print(f"{'ok  ' if ok else 'FAIL'} {name}: {value:.3g} (limit {limit:g})")
    print(f"seconds per stage, cpu: {ra['seconds']}; cuda: {rb['seconds']}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]), Path(sys.argv[2])))
