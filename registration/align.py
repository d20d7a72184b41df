"""Rigid pre-alignment: each shape of a collection turned, moved and scaled onto one
reference before stage I, so that the shape space learns pose and build, not where the
scanner stood ("the shapes must be rigidly pre-aligned" is what users hold against every
peer; issue 15, item 4). Numpy in, numpy out.

A shape's frame is the similarity x_ref = R (x - c) / s, with

    c   its centre (area-weighted for a mesh, the mean for a point cloud)
    s   the square root of its surface area (``geometry/mesh.area_of``: pose changes area
        little, unlike height or radius), so that every shape has unit area
    R   the rotation that puts it on the reference A, chosen among candidates:

      spectral  an intrinsic map T: A -> B from scratch (WKS descriptors, then ZoomOut; it
                knows a head from a foot whatever way B faces), then Kabsch on the pairs
                (a, T a), refitted without the pairs the map got wrong. It is placed by that
                rotation, not by the ICP below (ICP between two poses settles where the
                surfaces overlap most, 10-30 degrees from the rotation the true
                correspondences give).
      mirrored  intrinsic descriptors cannot tell a body from its mirror image, and a
                rotation fitted to a mirrored T turns the body to face backwards; T composed
                with A's own symmetry map (``mirror_map``) is fitted instead.
      screened  the best of the 72 rotations of ``guided.rotation_samples`` (the identity
                among them), each moved by rigid ICP (``guided.screen_rotations``).

    The orientation test (``spectral.orientation``) says whether T keeps orientation
    (then "spectral" is taken), mirrors (then "mirrored"), or cannot say (half-mirrored
    maps): then the candidates are scored after rigid ICP onto A by the two-sided capped
    distance (``guided.two_sided``), and a spectral one is kept unless the screened
    rotation lies ``margin`` times closer. A point cloud's map has no orientation
    operators and its test reads estimated normals: nothing is vouched for. So a point
    cloud is passed in as a Poisson mesh of its points (gencorres/prealign.py).

    deformed  for a cloud's Poisson mesh or a scan with holes, whose intrinsic maps and
              orientation test are wrong too often, every candidate (the spectral ones, the
              input orientation, five screened rotations) is judged by fitting A's mesh
              onto B so placed with ARAP and scoring the fit as stage II scores its
              hypotheses (``place_deformed``). The placements it is least sure of are
              tested again with the best-placed shapes as the source instead of the
              reference (``second_opinions``): a body in a pose far from the reference's
              fits it badly from every start, a shape nearer its pose well.

The reference A is chosen from intrinsic quantities only (Laplacian spectra) and put in
its own principal frame (``canonical``). Every step turns with the shape, so a collection
in random orientations and scales gets the frames of the aligned one (measured on the hard
synthetic set: the same shapes in the generators' frame to 0.1 % of their size).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

log = logging.getLogger("gencorres")


@dataclass
class Light:
    """A shape reduced for alignment: centred at the origin, unit area, at most a few
    thousand vertices (a decimated mesh or a subset of a point cloud)."""

    V: np.ndarray  # (n, 3)
    F: np.ndarray | None  # (m, 3) or None for a point cloud
    c: np.ndarray  # (3,) centre of the full shape, input frame
    s: float  # sqrt(area) of the full shape, input units
    N: np.ndarray | None = None  # (n, 3) a point cloud's oriented normals, if known


def centre_and_size(V: np.ndarray, F: np.ndarray | None) -> tuple[np.ndarray, float]:
    """(c (3,), s): the area-weighted centre of a mesh (the mean of a point cloud) and the
    square root of its surface area."""
    from gencorres.geometry.mesh import area_of, face_areas

    if F is not None and len(F):
        a = face_areas(V, F)  # (m,)
        c = (a[:, None] * V[F].mean(1)).sum(0) / max(a.sum(), 1e-30)
    else:
        c = V.mean(0)
    return c, float(np.sqrt(max(area_of(V, F if F is not None and len(F) else None), 1e-30)))


def outward(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """F with its winding flipped where the mesh's signed volume is negative (inside out),
    so that ``spectral.orientation`` reads orientation the same way on every shape."""
    vol = np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum()
    return F[:, ::-1].copy() if vol < 0 else F


def lighten(V: np.ndarray, F: np.ndarray | None, N: np.ndarray | None = None,
            max_vertices: int = 4000, seed: int = 0) -> Light:
    """The shape centred and scaled to unit area and made light: a mesh decimated
    (fast-simplification) to about ``max_vertices`` and wound outward; a point cloud
    subsampled to ``max_vertices`` points, with its normals ``N`` (consistently oriented,
    e.g. io.estimate_normals; they decide the orientation test) where given. (A Poisson
    mesh of a raw cloud is no help here: where the estimated normals flip, it grows shells
    that double its area.)"""
    from gencorres.geometry.mesh import largest_component
    from gencorres.models.meshing import simplify

    c, s = centre_and_size(V, F)
    X = (V - c) / s
    if F is None or not len(F):
        keep = np.arange(len(V))
        if len(V) > max_vertices:
            keep = np.sort(np.random.default_rng(seed).choice(len(V), max_vertices,
                                                              replace=False))
        return Light(X[keep], None, c, s, None if N is None else N[keep])
    if len(X) > max_vertices:
        X, F = simplify(X, F, 2 * max_vertices)
        X, F, _ = largest_component(X, F)
    return Light(X, outward(X, F), c, s)


def oriented_triangles(V: np.ndarray, N: np.ndarray) -> np.ndarray:
    """One small triangle per point of a cloud (the point and its two nearest others),
    wound counter-clockwise about its normal: enough surface for ``spectral.orientation``.
    (n, 3), (n, 3) -> (n, 3) int64."""
    from gencorres.geometry.nearest import Nearest

    nb, _ = Nearest(V).knn(V, 3)  # (n, 3), the point itself first
    F = np.asarray(nb, dtype=np.int64)
    cr = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])  # (n, 3)
    flip = np.einsum("ij,ij->i", cr, N) < 0
    F[flip] = F[flip][:, [0, 2, 1]]
    return F


def principal_axes(L: Light) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The principal axes of a lightened shape's surface (area-weighted face centroids; a
    point cloud's points: vertex density, denser at hands and face, does not bias them):
    -> (axes (3, 3), rows by decreasing spread; the centred points (q, 3); weights (q,))."""
    from gencorres.geometry.mesh import face_areas

    if L.F is not None:
        P, w = L.V[L.F].mean(1), face_areas(L.V, L.F)  # (m, 3), (m,)
    else:
        P, w = L.V, np.ones(len(L.V))
    w = w / w.sum()
    P = P - (w[:, None] * P).sum(0)
    _, vecs = np.linalg.eigh((w[:, None] * P).T @ P)  # ascending
    return vecs[:, ::-1].T.copy(), P, w


def canonical(L: Light) -> np.ndarray:
    """The rotation C (3, 3) that puts a lightened shape in its principal frame
    (``principal_axes``), the two axes whose third moments are largest made to point
    where their skewness is positive, the third completing a right-handed frame. It turns
    with the shape, so that the reference, too, comes out the same whatever way it was
    scanned."""
    C, P, w = principal_axes(L)
    skew = ((P @ C.T) ** 3 * w[:, None]).sum(0)  # (3,)
    order = np.argsort(-np.abs(skew))
    for i in order[:2]:
        if skew[i] < 0:
            C[i] = -C[i]
    if np.linalg.det(C) < 0:
        C[order[2]] = -C[order[2]]
    return C


def spectrum(b, k: int = 20) -> np.ndarray:
    """The first ``k`` nonzero eigenvalues of a unit-area shape's Laplacian (its "shape
    DNA"): rotation- and nearly pose-invariant. (k,)"""
    return np.asarray(b.evals[1:k + 1], dtype=np.float64)


def reference(spectra: list, is_mesh: list) -> int:
    """The shape to align the others to: among the meshes (all shapes where there are none),
    the one whose spectrum has the smallest sum of |log| ratios to the others' (a medoid of
    build; from intrinsic quantities only, so turning the shapes does not change it)."""
    L = np.log(np.maximum(np.stack(spectra), 1e-12))  # (S, k)
    D = np.abs(L[:, None] - L[None]).sum(-1).sum(1)  # (S,)
    pool = [i for i, m in enumerate(is_mesh) if m] or list(range(len(spectra)))
    return min(pool, key=lambda i: (D[i], i))


def robust_kabsch(A: np.ndarray, B: np.ndarray, rounds: int = 3):
    """Rigid (R, t) with R a + t ~ b for the rows of A, B (k, 3), refitted on the pairs
    within twice the median residual (a map's wrong pairs drop out)."""
    from gencorres.registration.arap import kabsch

    w = np.ones(len(A))
    for _ in range(rounds):
        R, t = kabsch(A, B, w)
        r = np.linalg.norm(A @ R.T + t - B, axis=1)  # (k,)
        w = (r <= 2.0 * np.median(r) + 1e-12).astype(np.float64)
    return R, t


def mirror_map(A: Light, basis_A=None) -> np.ndarray | None:
    """The lightened mesh A's intrinsic symmetry as a vertex map A -> A (for a body, each
    point to its left-right counterpart): the orientation-reversing self-map
    (``spectral.descriptor_map`` with ``reversing``, then ZoomOut). A map A -> B that
    mirrors the body, composed with it, no longer does. (A rigid reflection cannot stand
    in for it: a body in an asymmetric pose has no mirror plane, and measured on the hard
    synthetic set, the reflection fitted to the true symmetric correspondences was as
    often a poor fit as not.) -> (n_A,), or None for a point cloud or where the eigensolver
    fails."""
    from gencorres.registration import spectral

    if A.F is None:
        return None
    try:
        b = basis_A if basis_A is not None else spectral.basis(A.V, A.F, 50)
        ks = spectral.schedule(20, 20, min(50, b.Phi.shape[1]), 5)
        C = spectral.descriptor_map(A.V, A.F, b, A.V, A.F, b, k=ks[0], reversing=True)
        return spectral.zoomout(b, b, spectral.pointwise(b, b, C), ks)
    except spectral.SpectralError:
        return None


def candidates(A: Light, B: Light, basis_A, basis_B, sym_A: np.ndarray | None,
               pairs: int = 2000) -> tuple[list, dict]:
    """Rotations R (3, 3) with B ~ R A from the intrinsic map A -> B (see the module
    docstring); ``sym_A``: A's ``mirror_map``. -> ([(name, R, vouched)], info). Empty where
    the eigensolver fails."""
    from gencorres.geometry.mesh import farthest_points
    from gencorres.registration import spectral

    meshes = A.F is not None and B.F is not None
    try:
        ks = spectral.schedule(20, 20, min(50, basis_A.Phi.shape[1]), 5)
        # the orientation operators need faces: a point cloud's map may come out mirrored,
        # and the orientation test below (on its normals) says which
        C = spectral.descriptor_map(A.V, A.F, basis_A, B.V, B.F, basis_B, k=ks[0],
                                    w_orient=3.0 if meshes else 0.0)
        T = spectral.zoomout(basis_A, basis_B, spectral.pointwise(basis_A, basis_B, C), ks)
    except spectral.SpectralError as exc:
        return [], {"spectral": str(exc)}
    F_A = A.F if A.F is not None else (None if A.N is None else oriented_triangles(A.V, A.N))
    o = 0.0
    if F_A is not None and (B.F is not None or B.N is not None):
        o = spectral.orientation(F_A, B.V, B.F, T, B.N)
    s = farthest_points(A.V, min(pairs, len(A.V)))  # (q,) pairs spread over A
    out = []
    if o > -0.2:
        out.append(("spectral", robust_kabsch(A.V[s], B.V[T[s]])[0], o >= 0.2))
    if o < 0.2 and sym_A is not None:  # T mirrors: T composed with A's symmetry does not
        out.append(("spectral_mirrored", robust_kabsch(A.V[s], B.V[T[sym_A[s]]])[0],
                    o <= -0.2))
    return out, {"orientation": round(float(o), 3)}


def coarse(L: Light, faces: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """A lightened mesh decimated further, for the deformed test (``deformed``): its largest
    piece, about ``faces`` faces. -> (V (n, 3), F (m, 3))."""
    from gencorres.geometry.mesh import largest_component
    from gencorres.models.meshing import simplify

    V, F = simplify(L.V, L.F, faces) if len(L.F) > faces else (L.V, L.F)
    V, F, _ = largest_component(V, F)
    return V, F


# the deformed test's ARAP weights: stiff to loose, fewer steps than a stage II fit
DEFORMED_SCHEDULE = (50.0, 20.0, 8.0)
# the candidates within DEFORMED_CLOSE of the best score (at most DEFORMED_RESCORED of
# them, and a vouched one) are tested again from starts turned by +-DEFORMED_JITTER
# degrees about each axis, each keeping its lowest score: from a start 5-9 degrees off,
# the same fit lands in another minimum (a body's true placement scored 1.59-2.58 from
# seven such starts, the body facing backwards 2.26-2.71)
DEFORMED_JITTER = 8.0
DEFORMED_CLOSE = 1.25
DEFORMED_RESCORED = 2


def jittered(R: np.ndarray, t: np.ndarray, degrees: float) -> list:
    """The rigid move (R, t) (B.V @ R.T + t on A) turned by +-``degrees`` about each axis of
    A's frame (about A's centre, the origin): 6 moves [(R', t')]."""
    from scipy.spatial.transform import Rotation

    out = []
    for axis in np.eye(3):
        for sign in (1.0, -1.0):
            J = Rotation.from_rotvec(sign * np.radians(degrees) * axis).as_matrix()
            out.append((J @ R, J @ t))
    return out


def deformed(A_coarse: tuple, B: Light, moves: list, geodesic_weight: float = 5.0,
             jitter: float = 0.0, from_move: bool = True):
    """The deformed test of rigid placements of B on the reference A: for each (R, t) in
    ``moves`` (B.V @ R.T + t on A), A's ``coarse`` mesh fitted by ARAP ICP onto B so placed,
    scored as stage II scores its hypotheses (registration/guided.fit_scores: residual,
    coverage, stretch and the geodesic distortion of the map A -> B that the fit gives).
    Rigid scores cannot tell a body from the same body facing backwards or upside down
    once the poses differ (measured on the hard set's clouds: the true rotation scored
    worse than one 126-177 degrees off for 4 of 11 shapes); a fit from a wrong placement
    must tear the template apart or leave it off the surface. ``jitter`` > 0: each move is
    also tried from its 6 ``jittered`` starts (``from_move`` false: from those only) and
    keeps its lowest score (and that fit).
    -> (scores (k,), the fits' vertices in B's own frame [(n_A, 3)], row i where A's
    coarse vertex i landed)."""
    from dataclasses import replace

    from gencorres.geometry.mesh import vertex_normals
    from gencorres.registration.arap import arap_icp
    from gencorres.registration.guided import fit_scores

    VA, FA = A_coarse
    own = from_move or jitter <= 0
    starts = [([(R, t)] if own else []) + (jittered(R, t, jitter) if jitter > 0 else [])
              for R, t in moves]  # the same number of starts for every move
    fits = []
    for R, t in (m for group in starts for m in group):
        X = B.V @ R.T + t  # (n, 3) B on A
        r = arap_icp(VA, FA, X, vertex_normals(X, B.F), init=VA, schedule=DEFORMED_SCHEDULE)
        # (n_A, 3) the fit in B's own frame: one set of geodesics on B for all moves
        fits.append(replace(r, V=(r.V - t) @ R))
    every, _ = fit_scores(VA, FA, fits, B.V, B.F, geodesic_weight)  # (len(moves) * per,)
    per = len(starts[0]) if starts else 1
    best = every.reshape(len(moves), per).argmin(axis=1) + per * np.arange(len(moves))
    return every[best], [fits[j].V for j in best]


def distinct_screens(X: np.ndarray, P: np.ndarray, taken: list, screened: int,
                     distinct: float, screen_points: int, identity: bool) -> list:
    """The ``screened`` best rigid screens of X (n, 3) onto the points P (p, 3)
    (``guided.screen_rotations``) that lie ``distinct`` degrees from every rotation in
    ``taken`` and from each other: the deformed test's rigid candidates. -> [(R, t)]."""
    from gencorres.registration.guided import rotation_angle, screen_rotations

    out: list = []
    for _, R, t in screen_rotations(X, (P, None), screen_points, identity=identity):
        if len(out) == screened:
            break
        if all(rotation_angle(R, Q) > distinct for Q in [*taken, *(r for r, _ in out)]):
            out.append((R, t))
    return out


def place_deformed(A: Light, B: Light, spec: list, A_coarse: tuple, info: dict,
                   margin: float = 1.1, distinct: float = 40.0, screened: int = 5,
                   screen_points: int = 1500,
                   moves_out: list | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """``place`` for a shape whose intrinsic map is not to be trusted on its own (a point
    cloud's Poisson mesh, a scan with holes): the spectral candidates ``spec``, the
    ``screened`` best rigid screens that lie ``distinct`` degrees from every other
    candidate, and the identity (moved by ICP) all go through the ``deformed`` test; the
    lowest score wins, except that a candidate the orientation test vouched for is kept
    unless another scores ``margin`` times lower. A spectral winner is placed by its own
    rotation, any other by its fit's pairs.
    (Measured within 45 degrees of the truth: hard12's clouds 8 -> 11 of 12, its scans with
    holes 8 -> 12, hardB's 9 -> 10 and 7 -> 10 of 10; docs/benchmarks.md, "The alignment's
    deformed test".) ``moves_out``: a list that receives the moves tried, [(R, t)]."""
    from gencorres.geometry.nearest import Nearest
    from gencorres.registration.arap import kabsch, rigid_align
    from gencorres.registration.guided import rotation_angle

    size = float(np.linalg.norm(np.ptp(A.V, axis=0)))
    moves = [(name, R_AB.T, np.zeros(3), vouched) for name, R_AB, vouched in spec]
    X = rigid_align(B.V, Nearest(A.V), 0.3 * size)  # the input orientation, moved by ICP
    moves.append(("identity", *kabsch(B.V, X), False))
    for k, (R, t) in enumerate(distinct_screens(B.V, A.V, [m[1] for m in moves], screened,
                                                distinct, screen_points, identity=True)):
        moves.append((f"screened{k}", R, t, False))
    scores, landed = deformed(A_coarse, B, [(R, t) for _, R, t, _ in moves])
    if moves_out is not None:
        moves_out.extend((R, t) for _, R, t, _ in moves)
    near_best = scores <= DEFORMED_CLOSE * scores.min()  # tested again from jittered starts:
    close = [int(i) for i in np.argsort(scores)[:DEFORMED_RESCORED] if near_best[i]]
    close += [i for i, m in enumerate(moves) if m[3] and near_best[i] and i not in close]
    again, fits_again = deformed(A_coarse, B, [moves[i][1:3] for i in close],
                                 jitter=DEFORMED_JITTER, from_move=False)  # own start: scored
    for i, v, X in zip(close, again, fits_again, strict=True):
        if v < scores[i]:
            scores[i], landed[i] = v, X
    best = int(np.argmin(scores))
    vouched = [i for i, m in enumerate(moves) if m[3]]
    if vouched and scores[vouched[0]] <= margin * scores[best]:
        best = vouched[0]
    name, R, t, _ = moves[best]
    if not name.startswith("spectral"):
        # a rigid screen's rotation, where the surfaces overlap most (10-60 degrees from
        # the truth): placed by its fit's pairs instead (a spectral one keeps its own:
        # refitted, it moved 27 -> 63 degrees from the truth on one cloud)
        R, t = robust_kabsch(landed[best], A_coarse[0])
    info.update({"chosen": name, "vouched": bool(moves[best][3]),
                 "deformed": {m[0]: round(float(v), 4)
                 for m, v in zip(moves, scores, strict=True)},
                 "rescored": [moves[i][0] for i in close],
                 "refit_degrees": round(rotation_angle(R, moves[best][1]), 1)})
    return R, t, info


def best_scores(placed: dict) -> dict:
    """{key: the lowest deformed score} of each placement in ``placed`` ({key: info}, as
    ``frames`` and inputs.json record them) that the deformed test made."""
    return {k: min(p["deformed"].values()) for k, p in placed.items() if p.get("deformed")}


def coarse_placed(L: Light, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``coarse`` of the lightened shape L placed on the reference (L.V @ R.T + t): a
    judge's mesh for the deformed test. -> (V (n, 3), F (m, 3))."""
    return coarse(Light(L.V @ R.T + t, L.F, L.c, L.s))


def second_opinions(light: list, R: list, t: list, placed: dict, moves_of: dict,
                    A_coarse: tuple, sources: int = 4, margin: float = 0.9,
                    agree: float = 1.2, vote: float = 1.0, screened: int = 5,
                    distinct: float = 40.0,
                    screen_points: int = 1500, progress=None, more=None) -> None:
    """The deformed test again, for the placements in doubt, with other shapes than the
    reference as the source: a body in a pose far from the reference's fits badly from
    every start, and the test cannot tell its true placement from one turned 115 degrees
    (hard12's clouds: 2.35 against 2.33), where a shape nearer its pose, fitted onto it,
    scores the true placement 0.68 and the next 1.48.

    In doubt: a shape placed by the deformed test (``placed[i]`` has its "deformed"
    scores) whose best score lies above the median of them all. Sources: the ``sources``
    shapes with the lowest best scores (each at most the median; placed by the deformed
    test, so a mesh), as placed (in the reference's frame: ``R[j]``, ``t[j]``). Each
    doubtful shape's moves of the first pass (``moves_of[i]``), its placement and the
    ``screened`` best rigid screens against the source that lie ``distinct`` degrees from
    the others (``distinct_screens``) go through the deformed test from each source;
    where the lowest score of all is below ``margin`` x its first one, and the reference
    (``A_coarse``) fitted onto the placement that fit's pairs give scores it at most
    ``agree`` x the first (a source can fit a body turned round well
    too: one cloud's right placement 1.48 from the reference, turned 163 degrees 0.92 from
    another shape; the reference's own 1.42 for a placement turned 169 degrees, 1.57 for
    the right one that another shape found at 0.76), the shape is placed so, unless that
    placement lies within ``distinct`` degrees of its first (the same placement: the first
    is kept), and then only where the judges, each source and the reference fitted onto
    both placements, score the new one lower on the whole: the geometric mean of their
    ratios new / first below ``vote``. One source can fit a body turned round better than
    its right placement (on raw scans a body placed right was turned 141 degrees by one
    source's 1.24 against the reference's 1.80, two judges of five preferring it, the
    other three more strongly against), and a judge that is itself placed facing
    backwards prefers the others turned too; of the seven second opinions measured on
    hard12 (docs/benchmarks.md, "The second opinions weighed"), the mean ratio decides
    all seven right, the count of judges six. ``R``, ``t`` and ``placed`` are updated in
    place ("second_opinion" says which source, the scores, each source's [first, new], how
    many judges preferred the new and their mean ratio). ``more(n)``: n steps of work are
    added (one per doubtful shape and source), ``progress(1)`` called as each is done."""
    from gencorres.registration.guided import rotation_angle

    best = best_scores(placed)
    if len(best) < 3:
        return
    med = float(np.median(list(best.values())))
    trusted = [j for j in sorted(best, key=best.get) if best[j] <= med][:sources]
    on_ref = {j: coarse_placed(light[j], R[j], t[j]) for j in trusted}
    doubt = [i for i in sorted(best) if best[i] > med]
    log.info("alignment: %d placements in doubt tested again from %d other shapes",
             len(doubt), len(trusted))
    if more is not None:
        more(len(doubt) * len(trusted))
    for i in doubt:
        B, found = light[i], None
        first = {}  # source -> its score of the first placement
        for j in trusted:  # (never empty: the lowest score is at most the median)
            moves = [(R[i], t[i]), *moves_of[i]]
            moves += distinct_screens(B.V, on_ref[j][0], [m[0] for m in moves], screened,
                                      distinct, screen_points, identity=False)
            scores, landed = deformed(on_ref[j], B, moves)
            first[j] = float(scores[0])
            m = int(np.argmin(scores))
            if found is None or scores[m] < found[0]:
                found = (float(scores[m]), j, landed[m])
            if progress is not None:
                progress(1)
        opinion = {"source": int(found[1]), "score": round(found[0], 4),
                   "first": round(best[i], 4), "taken": False}
        Rn, tn = robust_kabsch(found[2], on_ref[found[1]][0])
        opinion["degrees"] = round(rotation_angle(Rn, R[i]), 1)
        if found[0] < margin * best[i] and opinion["degrees"] > distinct:
            (ref,), _ = deformed(A_coarse, B, [(Rn, tn)], jitter=DEFORMED_JITTER)
            # every source scores both placements (the same fit, from each of them)
            new = {j: float(deformed(on_ref[j], B, [(Rn, tn)])[0][0]) for j in trusted}
            ratios = [new[j] / first[j] for j in trusted] + [float(ref) / best[i]]
            opinion.update(reference=round(float(ref), 4),
                           sources={int(j): [round(first[j], 4), round(new[j], 4)]
                                    for j in trusted},
                           prefer=int(sum(q < 1.0 for q in ratios)),
                           ratio=round(float(np.exp(np.mean(np.log(ratios)))), 4))
            # the judges (the sources and the reference) weigh in by how much better or
            # worse each fits the new placement than the first: their geometric mean
            opinion["taken"] = bool(ref <= agree * best[i] and opinion["ratio"] < vote)
            if opinion["taken"]:
                R[i], t[i] = Rn, tn
        placed[i]["second_opinion"] = opinion


def tilt(R: np.ndarray, u: np.ndarray) -> float:
    """Degrees between the direction u (3,) and R u: how far the rotation R (3, 3) tips u."""
    return float(np.degrees(np.arccos(np.clip(float(u @ (R @ u)), -1.0, 1.0))))


def shared_axis(R: list, within: float = 45.0, share: float = 0.75, least: int = 10,
                directions: int = 4000) -> np.ndarray | None:
    """The direction u (3,) of the reference's input frame that the placements R [(3, 3)]
    (each shape's input frame onto the reference's) tip by at most ``within`` degrees for
    at least ``share`` of the shapes (and ``least`` at the fewest): the inputs' common up,
    where the collection was scanned upright in any heading. None where no direction is so
    shared. Of 1000 collections in random orientations (the reference's identity and
    random rotations), 2 of 12 shapes and 4 of 10 share a direction so, 87 of 8 (hence
    ``least``). The right placements of hard12's bodies (any heading, hard poses) tip its
    up axis by 0-53 degrees (the Kabsch rotation between two poses leans), so a few right
    ones fall outside ``within``, which the share allows for."""
    if len(R) < least:
        return None
    k = np.arange(directions) + 0.5  # a Fibonacci half sphere: u and -u are the same axis
    z = 1.0 - k / directions
    phi = np.pi * (1.0 + np.sqrt(5.0)) * k
    r = np.sqrt(1.0 - z ** 2)
    U = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)  # (K, 3)
    Rs = np.stack(R)  # (S, 3, 3)
    c_min = np.cos(np.radians(within))
    cos = np.einsum("sij,kj,ki->sk", Rs, U, U)  # (S, K) cos of each tip
    kept = (cos >= c_min).sum(axis=0)  # (K,)
    best = int(np.argmax(kept))
    if kept[best] < max(least, int(np.ceil(share * len(R)))):
        return None
    u, c = U[best], cos[:, best]  # (3,), (S,)
    for _ in range(3):  # settled on the shapes that keep it: the mean of R u and R^T u
        on = Rs[c >= c_min]  # (s, 3, 3)
        m = (on @ u).sum(0) + (on.transpose(0, 2, 1) @ u).sum(0)
        u = m / max(np.linalg.norm(m), 1e-12)
        c = np.einsum("sij,j,i->s", Rs, u, u)
    return u


def upright(light: list, R: list, t: list, placed: dict, A_coarse: tuple, u: np.ndarray,
            judged: list, limit: float = 90.0, margin: float = 1.25, yaws: int = 12,
            progress=None, more=None) -> None:
    """The placements that tip the collection's shared up axis u (``shared_axis``) by more
    than ``limit`` degrees, tried again upright: a collection scanned standing keeps its
    up in every scan, and a placement upside down or toppled among standing ones is wrong
    unless that body lies down. (A guard: no placement of hard12's conditions tipped it;
    every one more than 45 degrees off was a turn about it, a body facing backwards, which
    this does not mend: docs/benchmarks.md, "Every alignment error is a body facing
    backwards".) Each such
    shape i (``judged[i]``, a mesh) is placed by ``yaws`` turns about u, each fitted and
    scored by the deformed test (``deformed``, the reference's ``A_coarse`` onto it), with
    the best of them and the placement as it is scored again from jittered starts; the
    upright one is taken where it scores at most ``margin`` x the placement's own score
    (a body lying down scores far worse upright). Placed by its fit's pairs where those
    keep it within limit / 2 of upright, else by the turn itself. ``R``, ``t`` and
    ``placed`` are updated in place (``placed[i]["upright"]``: the tip, both scores, the
    degrees turned, whether it was taken)."""
    from scipy.spatial.transform import Rotation

    from gencorres.registration.guided import rotation_angle

    tipped = [i for i in range(len(R)) if judged[i] and light[i].F is not None
              and tilt(R[i], u) > limit]
    if not tipped:
        return
    log.info("alignment: %d placements tip the inputs' shared up axis; tried upright",
             len(tipped))
    if more is not None:
        more(len(tipped))
    turns = [Rotation.from_rotvec(a * u).as_matrix()
             for a in 2.0 * np.pi * np.arange(yaws) / yaws]  # (3, 3) each, about u
    for i in tipped:
        B = light[i]
        moves = [(R[i], t[i]), *((Q, np.zeros(3)) for Q in turns)]
        scores, landed = deformed(A_coarse, B, moves)
        up = 1 + int(np.argmin(scores[1:]))
        again, fits = deformed(A_coarse, B, [moves[0], moves[up]], jitter=DEFORMED_JITTER,
                               from_move=False)  # their own starts are scored above
        first, best = float(min(scores[0], again[0])), float(min(scores[up], again[1]))
        X = fits[1] if again[1] <= scores[up] else landed[up]
        record = {"tilt": round(tilt(R[i], u), 1), "first": round(first, 4),
                  "score": round(best, 4), "taken": bool(best <= margin * first)}
        if record["taken"]:
            Rn, tn = robust_kabsch(X, A_coarse[0])
            if tilt(Rn, u) > limit / 2:  # its fit's pairs lean it over: the turn itself
                Rn, tn = moves[up]
            record["degrees"] = round(rotation_angle(Rn, R[i]), 1)
            R[i], t[i] = Rn, tn
        placed.setdefault(i, {})["upright"] = record
        if progress is not None:
            progress(1)


FACING_MARGIN = 1.05  # the facing test's margin (``facing_verdict``)


def facing_verdict(ratio: float, margin: float = FACING_MARGIN) -> tuple[bool, bool]:
    """The facing test's rule on a judges' mean ratio turned / placed: (turn it: below
    1 / ``margin``; too close to tell, kept and named: within ``margin`` of 1 either way).
    The same for the fit's inputs (``facing``) and for a new file (prealign.facing_for)."""
    return ratio < 1.0 / margin, 1.0 / margin <= ratio < margin


def facing_axis(u: np.ndarray | None, A: Light) -> np.ndarray:
    """The axis (3,) the facing test turns about: the inputs' shared up axis u where there
    is one, else the reference A's longest principal axis (a standing body's height, a
    lying one's length: a turn about either swaps front and back)."""
    return np.asarray(u, float) if u is not None else principal_axes(A)[0][0]


def half_turn(u: np.ndarray) -> np.ndarray:
    """The rotation H (3, 3) by 180 degrees about the unit direction u (3,): 2 u u^T - I."""
    return 2.0 * np.outer(u, u) - np.eye(3)


def turn_ratio(judges: list, B: Light, R: np.ndarray, t: np.ndarray, H: np.ndarray) -> float:
    """How much better the judges fit B turned by H than as placed: the geometric mean,
    over the judges (coarse meshes (V, F) in the reference's frame, e.g. ``coarse`` of a
    placed shape), of the deformed score of B placed by (H R, H t) over its score placed
    by (R, t) (B.V @ R.T + t on the reference). Below 1: turned fits better."""
    moves = [(R, t), (H @ R, H @ t)]
    ratios = []
    for J in judges:
        scores, _ = deformed(J, B, moves)
        ratios.append(float(scores[1] / scores[0]))
    return float(np.exp(np.mean(np.log(ratios))))


def facing(light: list, R: list, t: list, placed: dict, A_coarse: tuple, u: np.ndarray,
           judges: int = 4, margin: float = FACING_MARGIN, progress=None,
           more=None) -> None:
    """Each placement that the deformed test made, against the same placement turned by
    180 degrees about the up axis u (3,) (``half_turn``: facing the other way). Every
    placement more than 45 degrees off measured on hard12's conditions was such a turn (a
    body facing backwards is nearly an isometry of itself facing forwards, the left-right
    and front-back swaps together), and a body so placed passed stage II and the check in
    silence. Neither the first pass nor the second opinions look at that turn as such: a
    wrong placement can rank among the best-scored (``points_2k``'s anny_007 and anny_011,
    third and fourth of eleven), and its turn need not be among the candidates.

    The judges: the reference (``A_coarse``) and the ``judges`` best-scored shapes (lowest
    deformed score), each fitted onto both placements by the deformed test; the turn is
    taken where the geometric mean of their ratios turned / placed is below 1 / ``margin``
    (as ``second_opinions`` weighs). The judges are cleared first, best-scored first, each
    by the reference and the judges cleared before it (a judge facing backwards prefers
    the others turned too); then every other placement by all of them. A wrong turn of a
    judge spreads to the shapes after it: on hard12's clouds with outliers, turning at any
    ratio below 1, one judge placed right was turned at 0.959 and two more right ones
    after it at 0.979 and 0.9997, hence the margin; a ratio within ``margin`` of 1 either
    way is too close to tell, kept as placed and marked "near" (named by prealign).
    Measured on five of hard12's conditions: docs/benchmarks.md, "Facing the other way".
    ``placed[i]["facing"]`` records the ratio, the judges, whether the turn was taken and
    "near". ``R``, ``t`` updated in place."""
    best = best_scores(placed)
    if len(best) < 3:
        return
    H = half_turn(u)
    order = sorted(best, key=best.get)
    trusted = order[:judges]
    tested = trusted + [i for i in order if i not in trusted]
    log.info("alignment: %d placements tested against their turn about the up axis",
             len(tested))
    if more is not None:
        more(len(tested))
    cleared: list = []
    on_ref: dict = {}
    for i in tested:
        B = light[i]
        judged_by = [A_coarse, *(on_ref[j] for j in cleared if j != i)]
        ratio = turn_ratio(judged_by, B, R[i], t[i], H)
        taken, near = facing_verdict(ratio, margin)
        if taken:
            R[i], t[i] = H @ R[i], H @ t[i]
        placed[i]["facing"] = {"ratio": round(ratio, 4), "judges": len(judged_by),
                               "taken": bool(taken), "near": bool(near)}
        if i in trusted:  # cleared: a judge of the ones after it, as it now stands
            cleared.append(i)
            on_ref[i] = coarse_placed(B, R[i], t[i])
        if progress is not None:
            progress(1)


def place(A: Light, B: Light, basis_A, basis_B, sym_A: np.ndarray | None,
          margin: float = 1.1, screen_points: int = 1500, A_coarse: tuple | None = None,
          moves_out: list | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """The rigid motion that puts B on the reference A, both ``lighten``ed:
    -> (R (3, 3), t (3,), info) with B.V @ R.T + t on A, info saying which candidate won
    and the scores. A spectral candidate that the orientation test vouched for is taken;
    otherwise the spectral candidates and the best screened rotation are scored, and the
    better spectral one is kept unless the screened one lies ``margin`` times closer.
    With ``A_coarse`` (A's ``coarse`` mesh) and B a mesh, every candidate goes through the
    deformed test instead (``place_deformed``, which records its moves in ``moves_out``)."""
    from gencorres.geometry.mesh import farthest_points
    from gencorres.geometry.nearest import Nearest
    from gencorres.registration.arap import rigid_align
    from gencorres.registration.guided import screen_rotations, two_sided

    spec, info = candidates(A, B, basis_A, basis_B, sym_A)
    if A_coarse is not None and B.F is not None:
        return place_deformed(A, B, spec, A_coarse, info, margin, screen_points=screen_points,
                              moves_out=moves_out)
    to_A, size = Nearest(A.V), float(np.linalg.norm(np.ptp(A.V, axis=0)))
    cap = 0.1 * size
    sub = farthest_points(B.V, min(screen_points, len(B.V)))  # (q,)
    A_sub = A.V[farthest_points(A.V, min(screen_points, len(A.V)))]
    found = []  # (score, name, R, t)
    for name, R_AB, vouched in spec:
        # scored after rigid ICP, but placed by the map's own rotation: ICP between two
        # poses settles where the surfaces overlap most, 10-30 degrees from the rotation
        # that the true correspondences give (measured on the hard synthetic set)
        X = rigid_align(B.V[sub] @ R_AB, to_A, 0.3 * size)  # R_AB^T b: B turned onto A
        found.append((two_sided(X, to_A, A_sub, cap), name, R_AB.T, np.zeros(3)))
        if vouched and A.F is not None and B.F is not None:
            info.update({"chosen": name, "score": round(found[-1][0], 5)})
            return R_AB.T, np.zeros(3), info
    screened = screen_rotations(B.V, (A.V, None), screen_points, identity=True)
    score, R, t = screened[0]
    chosen = (score, "screened", R, t)
    if found:
        best = min(found, key=lambda f: f[0])
        if best[0] <= margin * score:
            chosen = best
    if A.F is None or B.F is None:
        # on point clouds the orientation test vouches for nothing (measured: a third of
        # the placements it passed were turned 110-180 degrees): the identity (after the
        # ICP the screen gives it) stays unless another placement lies ``margin`` closer
        X = rigid_align(B.V[sub], to_A, 0.3 * size)
        found.append((two_sided(X, to_A, A_sub, cap), "identity", np.eye(3), np.zeros(3)))
        if found[-1][0] <= margin * min(chosen[0], score):
            chosen = found[-1]
    info.update({"chosen": chosen[1], "score": round(chosen[0], 5),
                 "scores": {f[1]: round(f[0], 5) for f in [*found, (score, "screened")]}})
    return chosen[2], chosen[3], info


def frames(shapes: list, max_vertices: int = 4000, k: int = 50, rotate: bool = True,
           rescale: bool = True, turnable: list | None = None, radius: float = 0.9,
           progress=None, may_lead: list | None = None,
           doubtful: list | None = None, second: bool = True, vote: float = 1.0,
           shared_up: list | None = None, face: bool = True,
           more=None) -> tuple[list, dict]:
    """Per-shape similarities that put a collection in one frame. ``shapes``: [(V (n, 3),
    F (m, 3) or None, N (n, 3) or None)] in input units (N: a point cloud's consistently
    oriented normals, e.g. io.estimate_normals). -> ([(center (3,), scale, R (3, 3))] with
    x_unit = R (x - center) / scale inside the ball of ``radius``, info), the reference at
    the origin in its principal frame (``canonical``). ``rotate`` False keeps every R the
    identity; ``turnable[i]`` False gives shape i the reference's frame turn only (it keeps
    its input orientation relative to the reference's); ``rescale`` False gives all shapes
    the same scale (their median size); ``may_lead[i]`` False: shape i is not chosen as the
    reference (default: any may); ``doubtful[i]`` True: shape i is placed through the
    deformed test (``place_deformed``; default: none), and ``second`` True gives those in
    doubt ``second_opinions`` (``vote``: the geometric mean of its judges' score ratios,
    new / first, below which a new placement is taken). ``shared_up[i]`` True: shape i
    votes on the inputs' shared up axis (``shared_axis``) and, where they have one, is
    tried again upright if its placement tips it over (``upright``); None: no such test.
    ``face`` True: every placement by the deformed test is weighed against itself turned
    about the up axis (``facing``; the shared one, else the reference's longest axis).
    ``progress(n)`` is called as work is done, ``more(n)`` where n steps are added to it
    (the second opinions, the upright tries and the facing test, known after the first
    pass)."""
    from gencorres.registration import spectral

    light = [lighten(V, F, N, max_vertices, seed=i) for i, (V, F, N) in enumerate(shapes)]
    if not rescale:
        med = float(np.median([L.s for L in light]))
        light = [Light(L.V * L.s / med, L.F, L.c, med, L.N) for L in light]
    turnable = [True] * len(shapes) if turnable is None else list(turnable)
    info: dict = {}
    R = [np.eye(3) for _ in shapes]
    t = [np.zeros(3) for _ in shapes]
    bases: list = [None] * len(shapes)
    if rotate:
        for i, L in enumerate(light):
            if turnable[i]:
                try:
                    bases[i] = spectral.basis(L.V, L.F, k)
                except spectral.SpectralError as exc:
                    log.warning("alignment: shape %d has no Laplacian basis (%s); it keeps "
                                "its orientation", i, exc)
            if progress is not None:
                progress(1)
    ok = [i for i, b in enumerate(bases) if b is not None]
    if len(ok) > 1:
        lead = [i for i in ok if may_lead is None or may_lead[i]] or ok
        r = lead[reference([spectrum(bases[i]) for i in lead],
                           [shapes[i][1] is not None for i in lead])]
        A = light[r]
        sym_A = mirror_map(A, bases[r])
        doubt = [False] * len(shapes) if doubtful is None else list(doubtful)
        A_coarse = coarse(A) if A.F is not None and any(doubt[i] for i in ok) else None
        info["reference"] = r
        info["placed"] = {}
        moves_of: dict = {}
        for i in ok:
            if i != r:
                if doubt[i]:
                    moves_of[i] = []
                R[i], t[i], info["placed"][i] = place(A, light[i], bases[r], bases[i], sym_A,
                                                      A_coarse=A_coarse if doubt[i] else None,
                                                      moves_out=moves_of.get(i))
            if progress is not None:
                progress(1)
        if second and A_coarse is not None:
            second_opinions(light, R, t, info["placed"], moves_of, A_coarse, vote=vote,
                            progress=progress, more=more)
        u = None
        if shared_up is not None and A.F is not None:
            u = shared_axis([R[i] for i in ok if shared_up[i]])
            info["up_axis"] = None if u is None else [round(float(x), 4) for x in u]
            if u is not None:
                judged = [bool(shared_up[i]) and i in ok and i != r for i in range(len(R))]
                upright(light, R, t, info["placed"], A_coarse if A_coarse is not None
                        else coarse(A), u, judged, progress=progress, more=more)
        if face and A_coarse is not None:
            info["facing_axis"] = "shared up" if u is not None else "reference's longest"
            facing(light, R, t, info["placed"], A_coarse, facing_axis(u, A),
                   progress=progress, more=more)
        C = canonical(A)  # the reference's own principal frame, for every shape
        R = [C @ Ri for Ri in R]
        t = [C @ ti for ti in t]
    elif progress is not None and rotate:
        progress(len(ok))
    g = max(float(np.linalg.norm((V - L.c) / L.s @ Ri.T + ti, axis=1).max())
            for (V, _, _), L, Ri, ti in zip(shapes, light, R, t, strict=True)) / radius
    out = []
    for L, Ri, ti in zip(light, R, t, strict=True):
        # x_unit = (R (x - c) / s + t) / g = R (x - (c - s R^T t)) / (s g)
        out.append((L.c - L.s * (Ri.T @ ti), L.s * g, Ri))
    return out, info
