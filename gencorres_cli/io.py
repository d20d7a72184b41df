"""Shape input and output.

Meshes (.ply .obj .off .stl) and point clouds (.ply without faces, .pcd .xyz .pts .npy).
STL, PCD, XYZ and PTS go through Open3D; PLY, OFF, OBJ and NPY are parsed with numpy here,
because Open3D's PLY reader crashes the process on some malformed files, its OFF reader
returns uninitialized memory on a bad number, and its OBJ reader may reorder vertices
(every vertex map depends on the file's vertex order). Every file is checked before it is
parsed: a header that declares more elements than the file can hold is refused without
allocating, so a truncated or hostile file gives a clear error, never a huge allocation or
a hang.

A file with vertices but no faces is read as a point cloud, whatever its format.
"""

from __future__ import annotations

import os
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gencorres.errors import GencorresError, ShapeError
from gencorres.fsutil import atomic_path, write_text
from gencorres.geometry.mesh import remove_degenerate_faces, surface_area, weld

MESH_EXTS = (".ply", ".obj", ".off", ".stl")
POINT_EXTS = (".ply", ".pcd", ".xyz", ".pts", ".npy")
SHAPE_EXTS = tuple(sorted(set(MESH_EXTS + POINT_EXTS)))
MIN_POINTS = 100


@dataclass
class Shape:
    """One input shape. V: (n, 3) float64; F: (m, 3) int64 or None (point cloud);
    N: (n, 3) unit normals or None."""

    name: str
    path: Path
    V: np.ndarray
    F: np.ndarray | None = None
    N: np.ndarray | None = None
    problems: list[str] = field(default_factory=list)

    @property
    def kind(self) -> str:
        return "mesh" if self.F is not None else "points"


# --------------------------------------------------------------------------- header checks

def _read_head(path: Path, nbytes: int = 65536) -> bytes:
    with open(path, "rb") as fh:
        return fh.read(nbytes)


_PLY_TYPES = {"char": "i1", "uchar": "u1", "int8": "i1", "uint8": "u1", "short": "i2",
              "ushort": "u2", "int16": "i2", "uint16": "u2", "int": "i4", "uint": "u4",
              "int32": "i4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
              "float64": "f8"}


@dataclass
class _PlyElement:
    name: str
    count: int
    props: list  # (name, type) or (name, count_type, item_type) for a list property

    @property
    def min_bytes(self) -> int:  # a list may be empty: its count only
        return sum(np.dtype(_PLY_TYPES[p[1]]).itemsize for p in self.props)


def _ply_header(path: Path, size: int):
    """Parse and check a PLY header. Returns (format, elements, offset of the body)."""
    head = _read_head(path)
    if not head.startswith(b"ply"):
        raise ShapeError(path, "unreadable: not a PLY file (no 'ply' magic)")
    end = head.find(b"end_header")
    if end < 0:
        raise ShapeError(path, "unreadable: PLY header has no end_header (truncated?)")
    body_start = head.find(b"\n", end) + 1
    fmt, elements = None, []
    for line in head[:end].decode("ascii", errors="replace").splitlines():
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info", "ply"):
            continue
        if tok[0] == "format" and len(tok) >= 2:
            fmt = tok[1]
        elif tok[0] == "element" and len(tok) == 3 and tok[2].isdigit():
            elements.append(_PlyElement(tok[1], int(tok[2]), []))
        elif (tok[0] == "property" and elements and len(tok) == 5 and tok[1] == "list"
              and tok[2] in _PLY_TYPES and tok[3] in _PLY_TYPES):
            elements[-1].props.append((tok[4], tok[2], tok[3]))
        elif tok[0] == "property" and elements and len(tok) == 3 and tok[1] in _PLY_TYPES:
            elements[-1].props.append((tok[2], tok[1]))
        else:
            raise ShapeError(path, f"unreadable: bad PLY header line {line.strip()!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise ShapeError(path, f"unreadable: unknown PLY format {fmt!r}")
    # ascii: at least one digit and one separator per property
    need = body_start + sum(e.count * (2 * len(e.props) if fmt == "ascii" else e.min_bytes)
                            for e in elements)
    if need > size:
        counts = ", ".join(f"{e.count} {e.name}" for e in elements)
        raise ShapeError(path, f"truncated: header declares {counts} but the file has only "
                               f"{size} bytes")
    return fmt, elements, body_start


def _load_ply(path: Path, name: str, size: int) -> Shape:
    """PLY (ascii and binary) by numpy. Open3D's reader crashes the process on some
    malformed files, so it is not used for PLY. Vertex x, y, z (and nx, ny, nz when present)
    and the face lists are read; other elements are skipped. Polygons are fan-triangulated."""
    fmt, elements, offset = _ply_header(path, size)
    raw = path.read_bytes()[offset:]
    data = {}
    if fmt == "ascii":
        lines = raw.decode("ascii", errors="replace").split("\n")
        lines = [ln for ln in lines if ln.strip()]
        pos = 0
        for e in elements:
            rows = lines[pos:pos + e.count]
            if len(rows) < e.count:
                raise ShapeError(path, f"truncated: {e.count} {e.name} declared, "
                                       f"{len(rows)} found")
            pos += e.count
            if e.name in ("vertex", "face"):
                data[e.name] = _ply_ascii_element(path, e, rows)
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        pos = 0
        for e in elements:
            arr, pos = _ply_binary_element(path, e, raw, pos, endian)
            data[e.name] = arr
    if "vertex" not in data:
        raise ShapeError(path, "no points: the PLY file has no vertex element")
    vert = data["vertex"]
    names = [p[0] for p in next(e for e in elements if e.name == "vertex").props]
    if not {"x", "y", "z"} <= set(names):
        raise ShapeError(path, "unreadable: PLY vertices have no x, y, z properties")
    V = np.stack([vert[k] for k in ("x", "y", "z")], axis=1).astype(np.float64)
    N = None
    if {"nx", "ny", "nz"} <= set(names):
        N = np.stack([vert[k] for k in ("nx", "ny", "nz")], axis=1).astype(np.float64)
    F = data.get("face")
    if F is not None and len(F) == 0:
        F = None
    return Shape(name, path, V, F, N if F is None else None)


def _ply_ascii_element(path, e: _PlyElement, rows: list[str]):
    if e.name == "vertex":
        if any(len(p) == 3 for p in e.props):
            raise ShapeError(path, "unreadable: list property in PLY vertices")
        try:
            table = np.array([r.split()[:len(e.props)] for r in rows], dtype=np.float64)
        except ValueError:
            raise ShapeError(path, "unreadable: a PLY vertex line does not hold numbers")
        table = table.reshape(len(rows), len(e.props))
        return {p[0]: table[:, i] for i, p in enumerate(e.props)}
    try:  # faces: the first list property holds the vertex indices
        return _fan([[int(x) for x in r.split()] for r in rows])
    except ValueError:
        raise ShapeError(path, "unreadable: a PLY face line is not 'k i1 .. ik'")


def _fan(rows: list[list[int]]) -> np.ndarray:
    """Triangles from 'k i1 .. ik' rows (fan triangulation of polygons)."""
    if all(len(r) >= 4 and r[0] == 3 for r in rows):
        return np.array([r[1:4] for r in rows], dtype=np.int64).reshape(-1, 3)
    tris = []
    for r in rows:  # polygons: a loop over faces, for the rare non-triangle input
        k = r[0]
        if k < 3 or len(r) < k + 1:
            raise ValueError("bad polygon")
        tris += [(r[1], r[1 + i], r[2 + i]) for i in range(1, k - 1)]
    return np.array(tris, dtype=np.int64).reshape(-1, 3)


def _ply_binary_element(path, e: _PlyElement, raw: bytes, pos: int, endian: str):
    lists = [p for p in e.props if len(p) == 3]
    if not lists:
        dt = np.dtype([(p[0], endian + _PLY_TYPES[p[1]]) for p in e.props])
        nbytes = dt.itemsize * e.count
        if pos + nbytes > len(raw):
            raise ShapeError(path, f"truncated: {e.count} {e.name} declared, the file ends early")
        return np.frombuffer(raw, dtype=dt, count=e.count, offset=pos), pos + nbytes
    if len(e.props) == 1:  # the usual face element: one list; try all-triangles first
        _, ct, it = e.props[0]
        dt = np.dtype([("k", endian + _PLY_TYPES[ct]), ("i", endian + _PLY_TYPES[it], 3)])
        nbytes = dt.itemsize * e.count
        if pos + nbytes <= len(raw):
            arr = np.frombuffer(raw, dtype=dt, count=e.count, offset=pos)
            if (arr["k"] == 3).all():
                return arr["i"].astype(np.int64), pos + nbytes
    # general case: walk the items (polygons or extra properties; rare input)
    rows = []
    for _ in range(e.count):
        row = None
        for p in e.props:
            if len(p) == 2:
                pos += np.dtype(_PLY_TYPES[p[1]]).itemsize
                continue
            ct, it = np.dtype(endian + _PLY_TYPES[p[1]]), np.dtype(endian + _PLY_TYPES[p[2]])
            if pos + ct.itemsize > len(raw):
                raise ShapeError(path, f"truncated: {e.count} {e.name} declared, the file ends "
                                       "early")
            k = int(np.frombuffer(raw, ct, 1, pos)[0])
            pos += ct.itemsize
            if pos + k * it.itemsize > len(raw):
                raise ShapeError(path, f"truncated: {e.count} {e.name} declared, the file ends "
                                       "early")
            if row is None:
                row = [k] + np.frombuffer(raw, it, k, pos).astype(np.int64).tolist()
            pos += k * it.itemsize
        rows.append(row or [0])
    if e.name != "face":
        return None, pos
    try:
        return _fan(rows), pos
    except ValueError:
        raise ShapeError(path, "unreadable: a PLY face is not a polygon of 3+ vertices")


def _off_header(path: Path, size: int):
    head = _read_head(path, 4096).decode("ascii", errors="replace")
    tokens = re.sub(r"#[^\n]*", " ", head).split()
    if not tokens or not tokens[0].endswith("OFF"):
        raise ShapeError(path, "unreadable: not an OFF file (no 'OFF' header)")
    rest = tokens[0][3:] and [tokens[0][3:]]
    counts = (rest or []) + tokens[1:4]
    try:
        nv, nf = int(counts[0]), int(counts[1])
    except (ValueError, IndexError):
        raise ShapeError(path, "unreadable: OFF header has no vertex/face counts")
    if nv < 0 or nf < 0:
        raise ShapeError(path, "unreadable: negative counts in OFF header")
    if nv * 6 + nf * 8 > size:  # "x y z\n" and "3 a b c\n" at their shortest
        raise ShapeError(path, f"truncated: header declares {nv} vertices and {nf} faces but "
                               f"the file has only {size} bytes")
    return nv, nf


def _stl_check(path: Path, size: int):
    head = _read_head(path, 84)
    if head[:5].lower() == b"solid" and b"\0" not in head[5:80]:
        return  # ASCII STL: no declared count
    if len(head) < 84:
        raise ShapeError(path, "truncated: binary STL shorter than its 84-byte header")
    (count,) = struct.unpack("<I", head[80:84])
    if 84 + 50 * count > size:
        raise ShapeError(path, f"truncated: binary STL declares {count} triangles but the "
                               f"file has only {size} bytes")


def _pcd_check(path: Path, size: int):
    head = _read_head(path, 8192).decode("ascii", errors="replace")
    m = re.search(r"^POINTS\s+(\d+)", head, re.M)
    if m and int(m.group(1)) * 2 > size:
        raise ShapeError(path, f"truncated: PCD declares {m.group(1)} points but the file has "
                               f"only {size} bytes")


# --------------------------------------------------------------------------- readers

def _o3d():
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    return o3d


def read_shape(path, name: str | None = None) -> Shape:
    """Read one mesh or point cloud. Raises ShapeError (file and reason) if it cannot be
    used; the returned shape's ``problems`` is empty."""
    path = Path(path)
    shape = _load(path, name or path.stem)
    problems = check_shape(shape)
    if problems:
        raise ShapeError(path, "; ".join(problems))
    if shape.N is not None:
        shape.N = usable_normals(shape.V, shape.N)
    return shape


def usable_normals(V: np.ndarray, N: np.ndarray) -> np.ndarray | None:
    """A file's normals N (n, 3) made unit; where one is zero or not finite (a vertex in no
    face when they were computed: Poisson reads it as bad data, and the data term's normal
    gate drops it), the nearest point's usable one. None (estimate them instead) where
    fewer than half are usable. -> (n, 3) or None."""
    from gencorres.geometry.nearest import Nearest

    N = np.asarray(N, dtype=np.float64)
    if N.shape != np.shape(V):
        return None
    length = np.linalg.norm(N, axis=1)  # (n,)
    good = np.isfinite(length) & (length > 1e-12)
    if good.mean() < 0.5:
        return None
    N = np.where(good[:, None], N / np.where(good, length, 1.0)[:, None], 0.0)
    if not good.all():
        on = np.flatnonzero(good)
        N[~good] = N[on[Nearest(V[on])(V[~good])[0]]]
    return N


def _load(path: Path, name: str) -> Shape:
    ext = path.suffix.lower()
    if not path.exists():
        raise ShapeError(path, "missing: no such file")
    if not path.is_file():
        raise ShapeError(path, "unreadable: not a regular file")
    if ext not in SHAPE_EXTS:
        raise ShapeError(path, f"unreadable: unsupported extension {ext!r} "
                               f"(supported: {' '.join(SHAPE_EXTS)})")
    try:
        size = path.stat().st_size
        if size == 0:
            raise ShapeError(path, "empty: the file has 0 bytes")
        if ext == ".npy":
            return _load_npy(path, name)
        if ext == ".ply":
            return _load_ply(path, name, size)
        if ext == ".off":
            _off_header(path, size)
            return _load_off(path, name)
        if ext == ".obj":
            return _load_obj(path, name)
        elif ext == ".stl":
            _stl_check(path, size)
        elif ext == ".pcd":
            _pcd_check(path, size)
        o3d = _o3d()
        if ext in (".pcd", ".xyz", ".pts"):
            pc = o3d.io.read_point_cloud(str(path))
            V = np.asarray(pc.points, dtype=np.float64).copy()
            N = np.asarray(pc.normals, dtype=np.float64).copy() if pc.has_normals() else None
            return Shape(name, path, V, None, N)
        mesh = o3d.io.read_triangle_mesh(str(path))
        V = np.asarray(mesh.vertices, dtype=np.float64).copy()
        F = np.asarray(mesh.triangles, dtype=np.int64).copy()
        if ext == ".stl" and len(F):  # STL stores three corners per triangle: weld them
            V, F = weld(V, F)
        if len(F) == 0:
            if len(V) == 0:
                raise ShapeError(path, "unreadable: the reader found no vertices and no faces "
                                       "(corrupt or truncated?)")
            return Shape(name, path, V, None)
        return Shape(name, path, V, F)
    except ShapeError:
        raise
    except MemoryError:
        raise ShapeError(path, "unreadable: the file would not fit in memory")
    except (OSError, ValueError, RuntimeError, UnicodeError, struct.error) as exc:
        raise ShapeError(path, f"unreadable: {exc}")


def _load_off(path: Path, name: str) -> Shape:
    """OFF (and COFF/NOFF) by numpy: Open3D's OFF reader returns uninitialized memory on a
    bad number or a short file, so it is not used. Polygons are fan-triangulated."""
    text = path.read_text(encoding="ascii", errors="replace")
    lines = [ln.split("#")[0].strip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln]
    head = lines[0].split()
    if len(head) > 1:  # "OFF nv nf ne" on one line
        counts, body = head[1:], lines[1:]
    else:
        counts, body = lines[1].split(), lines[2:]
    nv, nf = int(counts[0]), int(counts[1])
    if len(body) < nv + nf:
        raise ShapeError(path, f"truncated: header declares {nv} vertices and {nf} faces, the "
                               f"file has {len(body)} data lines")
    try:
        V = np.array([ln.split()[:3] for ln in body[:nv]], dtype=np.float64).reshape(nv, 3)
    except ValueError:
        raise ShapeError(path, "unreadable: a vertex line does not hold 3 numbers")
    F = None
    if nf:
        rows = [ln.split() for ln in body[nv:nv + nf]]
        try:
            if all(len(r) >= 4 and r[0] == "3" for r in rows):
                F = np.array([r[1:4] for r in rows], dtype=np.int64)
            else:
                tris = []
                for r in rows:  # polygons: fan triangulation (a loop over faces, rare input)
                    k = int(r[0])
                    ids = [int(x) for x in r[1:1 + k]]
                    if len(ids) != k or k < 3:
                        raise ValueError
                    tris += [(ids[0], ids[i], ids[i + 1]) for i in range(1, k - 1)]
                F = np.array(tris, dtype=np.int64).reshape(-1, 3)
        except ValueError:
            raise ShapeError(path, "unreadable: a face line is not 'k i1 .. ik'")
    return Shape(name, path, V, F if F is not None and len(F) else None)


def _load_obj(path: Path, name: str) -> Shape:
    """OBJ by numpy, keeping the file's vertex order (Open3D's reader may reorder vertices,
    which would break every vertex map). 'v' and 'f' records; 'f a/b/c ...' and negative
    indices are understood; polygons are fan-triangulated."""
    V, faces = [], []
    for ln, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines()):
        if line.startswith("v "):
            V.append(line.split()[1:4])
        elif line.startswith("f "):
            try:
                ids = [int(t.split("/")[0]) for t in line.split()[1:]]
            except ValueError:
                raise ShapeError(path, f"unreadable: line {ln + 1} is not a face 'f i j k'")
            faces.append([len(ids)] + [i - 1 if i > 0 else len(V) + i for i in ids])
    try:
        V = np.array(V, dtype=np.float64).reshape(-1, 3)
    except ValueError:
        raise ShapeError(path, "unreadable: a 'v' line does not hold 3 numbers")
    if len(V) == 0:
        raise ShapeError(path, "no points: the OBJ file has no 'v' lines")
    try:
        F = _fan(faces) if faces else None
    except ValueError:
        raise ShapeError(path, "unreadable: a face has fewer than 3 vertices")
    return Shape(name, path, V, F)


def _load_npy(path: Path, name: str) -> Shape:
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except ValueError as exc:
        raise ShapeError(path, f"unreadable: not a plain numeric .npy array ({exc})")
    if arr.ndim != 2 or arr.shape[1] not in (3, 6):
        raise ShapeError(path, f"unreadable: .npy array has shape {arr.shape}, expected "
                               "(n, 3) points or (n, 6) points and normals")
    if not np.issubdtype(arr.dtype, np.number):
        raise ShapeError(path, f"unreadable: .npy array has dtype {arr.dtype}")
    arr = np.asarray(arr, dtype=np.float64)
    N = arr[:, 3:6].copy() if arr.shape[1] == 6 else None
    return Shape(name, path, arr[:, :3].copy(), None, N)


def check_shape(shape: Shape) -> list[str]:
    """The problems that make a shape unusable (an empty list for a good one)."""
    V, F = shape.V, shape.F
    if len(V) == 0:
        return ["no points"]
    problems = []
    bad = ~np.isfinite(V).all(axis=1)
    if bad.any():
        problems.append(f"{int(bad.sum())} vertices with NaN/inf coordinates")
        return problems
    if F is not None:
        if F.min() < 0 or F.max() >= len(V):
            problems.append("faces index vertices that do not exist")
            return problems
        if surface_area(V, remove_degenerate_faces(F)) <= 1e-12 * max(np.ptp(V), 1e-30) ** 2:
            problems.append("degenerate: zero surface area")
    if len(V) < MIN_POINTS:
        problems.append(f"degenerate: {len(V)} points, fewer than {MIN_POINTS}")
    elif np.ptp(V, axis=0).max() == 0:
        problems.append("degenerate: all points coincide")
    return problems


@dataclass
class FolderReport:
    """What a folder scan found: good shapes in name order, and every problem by file."""

    shapes: list[Shape]
    problems: dict[str, list[str]]  # file path -> reasons
    ignored: list[Path]
    entries: list[tuple[Path, Shape | None]]  # every shape file in order, None when unusable

    @property
    def ok(self) -> bool:
        return not self.problems


def list_shape_files(folder) -> tuple[list[Path], list[Path]]:
    folder = Path(folder)
    if not folder.exists():
        raise GencorresError(f"{folder}: missing: no such file or folder")
    if not folder.is_dir():
        return [folder], []
    files, ignored = [], []
    for p in sorted(folder.iterdir()):
        if p.name.startswith("."):
            continue
        if p.suffix.lower() in SHAPE_EXTS:
            files.append(p)
        elif p.is_file():
            ignored.append(p)
    return files, ignored


def scan_folder(folder, load_normals: bool = False) -> FolderReport:
    """Read and validate every shape file of ``folder`` (or one file) before any work.

    Each unusable file is reported by path with its reasons: missing, empty, unreadable,
    no points, NaN/inf coordinates, degenerate (zero area, fewer than 100 points), and
    duplicate names (two files with one stem)."""
    files, ignored = list_shape_files(folder)
    stems: dict[str, list[Path]] = {}
    for p in files:
        stems.setdefault(p.stem, []).append(p)
    shapes, problems, entries = [], {}, []
    for p in files:
        reasons = []
        twins = [q.name for q in stems[p.stem] if q != p]
        if twins:
            reasons.append(f"duplicate name {p.stem!r} (also {', '.join(twins)})")
        shape = None
        try:
            shape = read_shape(p)
        except ShapeError as exc:
            reasons.append(exc.reason)
        if reasons:
            problems[str(p)] = reasons
            entries.append((p, None))
            continue
        if load_normals and shape.F is None and shape.N is None:
            shape.N = estimate_normals(shape.V)
        shapes.append(shape)
        entries.append((p, shape))
    if not files:
        problems[str(folder)] = ["no shape files (" + " ".join(SHAPE_EXTS) + ")"]
    return FolderReport(shapes, problems, ignored, entries)


def require_folder(folder, load_normals: bool = True) -> list[Shape]:
    """Scan a folder and raise one GencorresError listing every bad file, or return shapes."""
    report = scan_folder(folder, load_normals=load_normals)
    if not report.ok:
        lines = [f"  {path}: {'; '.join(r)}" for path, r in report.problems.items()]
        raise GencorresError(f"{len(report.problems)} unusable file(s) in {folder}:\n"
                             + "\n".join(lines))
    return report.shapes


# --------------------------------------------------------------------------- normals

def estimate_normals(V: np.ndarray, k: int = 30) -> np.ndarray:
    """Unit normals of a point cloud: Open3D's KNN plane fit, each signed from outside
    (geometry/points.orient_normals: the outer sheet of an offset surface of the points;
    the tangent-plane graph's propagation flips whole patches where limbs touch). A cloud
    too small for that keeps the sign that points away from the centroid on the whole.
    Outliers (geometry/points.inliers) are left out of the plane fits and of the offset
    surface, and point away from the inliers' centroid: a scan's stray points, each with
    an offset bubble of its own, made that surface enclose the wrong side of the body (on
    hard bodies with 2 % strays in their bounding box, the Poisson mesh of the points had
    3x the body's area and 6-10 handles; docs/benchmarks.md, "Point clouds with
    outliers"). (n, 3) -> (n, 3)"""
    from gencorres.geometry.points import inliers, orient_normals

    V = np.asarray(V, dtype=np.float64)
    o3d = _o3d()
    keep = inliers(V) if len(V) > k else np.arange(len(V))
    if len(keep) < 3:
        keep = np.arange(len(V))

    def plane_normals(P):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=int(min(k, len(P) - 1))))
        N = np.asarray(pc.normals).copy()
        if np.sum(np.einsum("ij,ij->i", N, P - P.mean(axis=0))) < 0:
            N = -N
        return N

    if len(keep) == len(V):  # no strays: one plane fit
        return orient_normals(V, plane_normals(V))
    P = V[keep]
    N = plane_normals(V)  # the strays' own planes
    N[keep] = orient_normals(P, plane_normals(P))
    stray = np.ones(len(V), dtype=bool)
    stray[keep] = False
    away = np.einsum("ij,ij->i", N[stray], V[stray] - P.mean(axis=0)) < 0
    N[np.flatnonzero(stray)[away]] *= -1.0
    return N


# --------------------------------------------------------------------------- normalization

@dataclass
class Normalization:
    """A similarity into the generators' frame: x_unit = R (x - center) / scale. One for
    the whole collection (R the identity), or one per shape where the run aligned its
    inputs (registration/align.py)."""

    center: np.ndarray  # (3,)
    scale: float
    R: np.ndarray | None = None  # (3, 3) rotation; None = the identity

    def to_unit(self, X: np.ndarray) -> np.ndarray:
        """Points (n, 3), input frame -> unit frame."""
        X = X - self.center
        return (X if self.R is None else X @ self.R.T) / self.scale

    def to_input(self, X: np.ndarray) -> np.ndarray:
        """Points (n, 3), unit frame -> input frame."""
        X = X * self.scale
        return (X if self.R is None else X @ self.R) + self.center

    def normals_to_unit(self, N: np.ndarray) -> np.ndarray:
        """Directions (n, 3), input frame -> unit frame (turned, not scaled)."""
        return N if self.R is None else N @ self.R.T

    def to_dict(self) -> dict:
        d = {"center": [float(c) for c in self.center], "scale": float(self.scale)}
        if self.R is not None:
            d["rotation"] = [[float(x) for x in row] for row in self.R]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Normalization":
        R = d.get("rotation")
        return cls(np.asarray(d["center"], dtype=np.float64), float(d["scale"]),
                   None if R is None else np.asarray(R, dtype=np.float64))


def fit_normalization(shapes, radius: float = 0.9) -> Normalization:
    """The similarity that centres the collection (mean of the bounding-box centres) and
    scales it so that every shape lies in the ball of ``radius``: a point cloud's inliers
    (``geometry/points.inliers``), so that stray points in the air neither move the centre
    nor shrink the bodies."""
    from gencorres.geometry.points import inliers

    body = [s.V if s.F is not None else s.V[inliers(s.V)] for s in shapes]
    centers = np.array([(V.min(axis=0) + V.max(axis=0)) / 2 for V in body])
    center = centers.mean(axis=0)
    r = max(float(np.linalg.norm(V - center, axis=1).max()) for V in body)
    return Normalization(center, r / radius if r > 0 else 1.0)


# --------------------------------------------------------------------------- writers

def write_off(path, V: np.ndarray, F: np.ndarray) -> None:
    """Write an OFF mesh (atomically)."""
    F = np.asarray(F, dtype=np.int64)
    lines = [f"OFF\n{len(V)} {len(F)} 0\n"]
    lines.append("".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in np.asarray(V)))
    lines.append("".join(f"3 {a} {b} {c}\n" for a, b, c in F))
    write_text(path, "".join(lines))


def write_ply(path, V: np.ndarray, F: np.ndarray | None = None, N: np.ndarray | None = None,
              colors: np.ndarray | None = None) -> None:
    """Write a binary PLY mesh, or a point cloud when F is None (atomically)."""
    o3d = _o3d()
    if F is not None:
        geom = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(V, np.float64)),
                                         o3d.utility.Vector3iVector(np.asarray(F, np.int32)))
        if colors is not None:
            geom.vertex_colors = o3d.utility.Vector3dVector(np.asarray(colors, np.float64))
        writer = o3d.io.write_triangle_mesh
    else:
        geom = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(V, np.float64)))
        if N is not None:
            geom.normals = o3d.utility.Vector3dVector(np.asarray(N, np.float64))
        if colors is not None:
            geom.colors = o3d.utility.Vector3dVector(np.asarray(colors, np.float64))
        writer = o3d.io.write_point_cloud
    with atomic_path(path) as tmp:
        if not writer(str(tmp), geom, write_ascii=False):
            raise GencorresError(f"cannot write {path}: Open3D refused the file")


def write_mesh(path, V, F) -> None:
    ext = Path(path).suffix.lower()
    if ext == ".off":
        write_off(path, V, F)
    elif ext == ".ply":
        write_ply(path, V, F)
    else:
        raise GencorresError(f"{path}: can only write .ply or .off meshes")


# --------------------------------------------------------------------------- maps and .vts

def write_map(path, idx: np.ndarray) -> None:
    """A vertex map: one 0-based index per line (.txt) or an int64 array (.npy)."""
    idx = np.asarray(idx, dtype=np.int64)
    if str(path).endswith(".npy"):
        with atomic_path(path) as tmp:
            np.save(tmp, idx)
    else:
        write_text(path, "".join(f"{i}\n" for i in idx))


def _read_int_lines(path: Path) -> np.ndarray:
    if not path.exists():
        raise ShapeError(path, "missing: no such file")
    if path.stat().st_size == 0:
        raise ShapeError(path, "empty: the file has 0 bytes")
    try:
        if path.suffix == ".npy":
            arr = np.load(path, allow_pickle=False)
        else:
            arr = np.loadtxt(path, dtype=np.int64, ndmin=1, comments="#")
    except ValueError as exc:
        raise ShapeError(path, f"unreadable: expected one integer per line ({exc})")
    if arr.ndim != 1 or not np.issubdtype(arr.dtype, np.integer):
        raise ShapeError(path, f"unreadable: expected one integer per line, got shape "
                               f"{arr.shape} of {arr.dtype}")
    return arr.astype(np.int64)


def read_map(path, n_source: int | None = None, n_target: int | None = None) -> np.ndarray:
    """Read a 0-based vertex map and check its length and index range; -1 marks a source
    vertex with no counterpart on the target (a partial target, `[maps] partial`)."""
    path = Path(path)
    idx = _read_int_lines(path)
    if n_source is not None and len(idx) != n_source:
        raise ShapeError(path, f"has {len(idx)} lines, expected one per source vertex "
                               f"({n_source})")
    if len(idx) and (idx.min() < -1 or (n_target is not None and idx.max() >= n_target)):
        raise ShapeError(path, f"indices must lie in 0..{(n_target or 0) - 1} (0-based; -1: "
                               f"no counterpart), found {idx.min()}..{idx.max()}")
    return idx


def read_vts(path, n_vertices: int | None = None) -> np.ndarray:
    """Read a FAUST_r .vts file (1-based vertex per template sample); returns 0-based."""
    path = Path(path)
    idx = _read_int_lines(path)
    if idx.min() < 1 or (n_vertices is not None and idx.max() > n_vertices):
        raise ShapeError(path, f".vts indices are 1-based and must lie in 1..{n_vertices}, found"
                               f" {idx.min()}..{idx.max()}")
    return idx - 1


def write_vts(path, idx0: np.ndarray) -> None:
    """Write 0-based indices as a 1-based .vts file."""
    write_text(path, "".join(f"{i + 1}\n" for i in np.asarray(idx0, dtype=np.int64)))


def file_size_str(path) -> str:
    try:
        n = os.path.getsize(path)
    except OSError:
        return "-"
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
