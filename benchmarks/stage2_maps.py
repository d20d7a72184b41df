"""Template-to-all maps of a gencorres run in the evaluator's layout, and the pairs file.

    python benchmarks/stage2_maps.py RUN OUT [--stage 2]

Writes OUT/maps/Y__T.txt (the map of input Y to the template input T, from
RUN/stage{2,3}/maps/Y.txt) and OUT/pairs.txt (one 'Y T' line per input other than T), so
that `run_baselines.py DATA --pairs OUT/pairs.txt --shapes all --extra gencorres=OUT/maps`
scores the run and the baselines on the same template-to-all pairs."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--stage", type=int, default=2)
    args = ap.parse_args()
    st = args.run / f"stage{args.stage}"
    template = json.loads((args.run / "stage2" / "template.json").read_text())["source"]
    names = [s["name"] for s in json.loads((args.run / "inputs.json").read_text())["shapes"]]
    if template not in names:
        raise SystemExit(f"the template {template} is not an input: no ground truth for it")
    (args.out / "maps").mkdir(parents=True, exist_ok=True)
    lines = []
    for n in names:
        if n == template:
            continue
        shutil.copy(st / "maps" / f"{n}.txt", args.out / "maps" / f"{n}__{template}.txt")
        lines.append(f"{n} {template}")
    (args.out / "pairs.txt").write_text("\n".join(lines) + "\n")
    print(f"{len(lines)} maps to template {template} in {args.out}")


if __name__ == "__main__":
    main()
