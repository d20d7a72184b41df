"""What `match A B` gains by its vote: every pair of a fitted run matched one by one as
`match` does (the pair's refined map voted on beside the check's refined maps and the legs
that ``pipeline.match_legs`` picks), against the pair's refined map alone, `eval`'s vote
over every pair, and the generator's maps, all scored against the truth.

    python benchmarks/match_vote.py RUN GT [--paths 0,2,4] [--cache FILE.pkl]

RUN is a finished run with its check (RUN/check/refined.npz made for its outputs and
[maps] section: `gencorres check RUN --force` after a change), GT its ground truth in the
FAUST_r layout (``benchmarks/conditions.py`` writes one per condition). Every pair is
refined once (``--cache`` keeps them for the next run of the script; the check's pairs are
read back), then each pair's `match` vote is replayed with the real ``PairMaps.vote`` over
only the maps `match` would have (a leg that `match` would refine from C to A is the map
A -> C inverted). Prints the mean geodesic error x100 over all pairs (and
the median pair) per row. Measured in docs/benchmarks.md, "`match` votes too": hard12's
holed scans 7.53 alone -> 4.44 with 4 paths (`eval` 4.39), its merged-limb scans 3.07 ->
2.77 (`eval` 2.62).
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(ROOT))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("gt", type=Path)
    ap.add_argument("--paths", default="0,4", help="match_paths values, comma-separated")
    ap.add_argument("--cache", type=Path, help="a pickle of every pair's refined map")
    a = ap.parse_args(argv)

    from gencorres import config as config_mod
    from gencorres import pipeline
    from gencorres.dataset import load_gt
    from gencorres.eval.protocol import score_pairs
    from gencorres.run import Run

    run = Run(a.run)
    names = run.names()
    pairs = [(x, y) for i, x in enumerate(names) for y in names[i + 1:]]
    refiner = pipeline.Refiner(dict(config_mod.for_run(run)["maps"]))
    refiner.keep_points = True
    made = pipeline.PairMaps(run, refiner)
    saved = run.path / "check" / pipeline.REFINED
    checked = made.reuse(saved)
    with np.load(saved) as z:  # the check's pairs, whatever settings it was made with
        check_pairs = [tuple(p) for p in json.loads(str(z["pairs"]))]
    print(f"{run.path}: {len(names)} shapes, {len(pairs)} pairs; the check's "
          f"{len(check_pairs)} pairs ({checked} of its refined maps taken)", flush=True)
    if a.cache is not None and a.cache.is_file():
        made.maps, made.raw, made.infos = pickle.loads(a.cache.read_bytes())
        for n in names:
            made.cache[n] = pipeline.generated(run, n)
    else:
        made.refine(pairs + [p for p in check_pairs if p not in pairs and p[::-1] not in pairs])
        if a.cache is not None:
            a.cache.write_bytes(pickle.dumps((made.maps, made.raw, made.infos)))
    every = dict(made.maps)

    def stored(p):  # each pair is refined once, A -> B or B -> A (the vote inverts a leg)
        return p if p in every else p[::-1]

    check_set = {stored(p) for p in check_pairs}

    def voted(sub: list, only=None, kept=None) -> dict:
        """The vote over the maps of ``sub`` only (the real code, as `match` runs it: only
        ``only`` made again from the consensus, where [maps] sync_again says, and only
        ``kept`` polished, where [maps] polish says)."""
        part = pipeline.PairMaps(run, refiner)
        part.cache = made.cache
        part.maps = {p: every[p] for p in sub}
        part.raw = {p: made.raw[p] for p in sub}
        part.infos = {p: made.infos[p] for p in sub}
        return part.vote(again_only=only, kept=kept)[0]

    rows = {"generator's maps": {p: made.raw[p] for p in pairs}}
    for k in [int(x) for x in a.paths.split(",")]:
        out = {}
        for A, B in pairs:
            if k == 0:  # --paths 0: the pair's refined map alone
                out[(A, B)] = every[(A, B)]
                continue
            sub = list(dict.fromkeys([(A, B)] + [stored(p) for p in pipeline.match_legs(
                run, A, B, k)([stored(p) for p in check_pairs])]))
            out[(A, B)] = voted(sub, {p for p in sub if p not in check_set} | {(A, B)},
                                {(A, B)})[(A, B)]
        rows[f"match, --paths {k}" + (" (the pair alone)" if k == 0 else "")] = out
        print(f"  --paths {k}: done", flush=True)
    rows["eval's vote over all pairs"] = {p: m for p, m in voted(
        list(dict.fromkeys(pairs + [stored(p) for p in check_pairs]))).items() if p in pairs}
    for label, maps in rows.items():  # a pair with a cloud, as `match` and `eval` finish it
        for p in pairs:
            if label != "generator's maps":
                maps[p], _ = refiner.for_points(made.cache[p[0]], made.cache[p[1]],
                                                made.raw[p], maps[p])
    meshes, gt = load_gt(a.gt, names)
    errors = score_pairs(meshes, gt, {(x, y, label): maps[(x, y)]
                                      for label, maps in rows.items() for x, y in pairs}, "heat")
    print(f"\n| maps of {len(pairs)} pairs | mean x100 | median pair |\n|---|---|---|")
    for label in rows:
        e = [100 * float(np.nanmean(errors[(x, y, label)]["err"])) for x, y in pairs]
        print(f"| {label} | {np.mean(e):.2f} | {np.median(e):.2f} |")


if __name__ == "__main__":
    main()
