"""Ground-truth collections in the FAUST_r layout, and folders of map files.

    DIR/off/NAME.off (or DIR/shapes/NAME.*)   the meshes
    DIR/corres/NAME.vts                       line k: 1-based vertex of NAME for template sample k
    DIR/corres/NAME.sym.vts                   (optional) the same for the mirrored template
    DIR/meta.json                             (optional) units and how the set was made
    MAPDIR/Y__X.txt | .npy                    line i: 0-based vertex of X for vertex i of Y
"""

from __future__ import annotations

import json
from pathlib import Path

from gencorres.errors import GencorresError, ShapeError
from gencorres.io import MESH_EXTS, read_map, read_shape, read_vts


def mesh_folder(root) -> Path:
    root = Path(root)
    for sub in ("off", "shapes"):
        if (root / sub).is_dir():
            return root / sub
    raise GencorresError(f"{root}: not a FAUST_r-layout folder (no off/ or shapes/ inside)")


def gt_names(root) -> list[str]:
    """Names of the shapes that have both a mesh and a .vts file."""
    folder = mesh_folder(root)
    corres = Path(root) / "corres"
    if not corres.is_dir():
        raise GencorresError(f"{root}: no corres/ folder with the .vts ground truth")
    names = sorted(p.stem for p in folder.iterdir() if p.suffix.lower() in MESH_EXTS)
    return [n for n in names if (corres / f"{n}.vts").is_file()]


def load_gt(root, names: list[str]):
    """Meshes and 0-based ground truth of ``names``: (meshes: name -> (V, F), gt: name -> (K,))."""
    folder = mesh_folder(root)
    corres = Path(root) / "corres"
    meshes, gt = {}, {}
    for name in names:
        files = [p for p in folder.glob(f"{name}.*") if p.suffix.lower() in MESH_EXTS]
        if not files:
            raise ShapeError(folder / f"{name}.off", "missing: no such mesh")
        shape = read_shape(sorted(files)[0])
        if shape.F is None:
            raise ShapeError(shape.path, "ground truth must be a mesh (geodesics), got points")
        meshes[name] = (shape.V, shape.F)
        gt[name] = read_vts(corres / f"{name}.vts", len(shape.V))
    lengths = {len(v) for v in gt.values()}
    if len(lengths) > 1:
        raise GencorresError(f"{corres}: the .vts files have different lengths {sorted(lengths)}"
                             " (they must list the same template samples)")
    return meshes, gt


def read_meta(root) -> dict | None:
    p = Path(root) / "meta.json"
    if p.is_file():
        try:
            return json.loads(p.read_text())
        except ValueError as exc:
            raise GencorresError(f"{p}: unreadable JSON ({exc})")
    return None


def map_path(mapdir, Y: str, X: str) -> Path | None:
    for ext in (".txt", ".npy"):
        p = Path(mapdir) / f"{Y}__{X}{ext}"
        if p.is_file():
            return p
    return None


def load_maps(mapdir, pairs, meshes) -> dict:
    """Read the map file of every pair; one error lists every missing or bad file."""
    mapdir = Path(mapdir)
    if not mapdir.is_dir():
        raise GencorresError(f"{mapdir}: missing: no such folder of maps")
    maps, missing, bad = {}, [], []
    for (Y, X) in pairs:
        p = map_path(mapdir, Y, X)
        if p is None:
            missing.append(f"{Y}__{X}.txt")
            continue
        try:
            maps[(Y, X)] = read_map(p, len(meshes[Y][0]), len(meshes[X][0]))
        except ShapeError as exc:
            bad.append(str(exc))
    if missing or bad:
        lines = []
        if missing:
            shown = ", ".join(missing[:10]) + (" ..." if len(missing) > 10 else "")
            lines.append(f"{len(missing)} map file(s) missing in {mapdir}: {shown}")
        lines += bad
        raise GencorresError("\n".join(lines))
    return maps


def unit_to_cm(meta: dict | None) -> float | None:
    units = (meta or {}).get("units")
    return {"metres": 100.0, "meters": 100.0, "m": 100.0, "cm": 1.0, "mm": 0.1}.get(units)
