"""Stage II pieces: ARAP ICP on known deformations, the guided path, the fallback graph."""

import numpy as np
import pytest
from conftest import sphere

from gencorres.geometry.mesh import vertex_normals
from gencorres.registration.arap import arap_icp, landmark_arap, procrustes_rotations
from gencorres.registration.guided import guided_fit, knn_graph, path_to, shortest_path_parents


def test_procrustes_recovers_a_rotation():
    from scipy.spatial.transform import Rotation

    V, F = sphere(resolution=10)
    R = Rotation.from_rotvec([0.3, -0.5, 0.2]).as_matrix()
    from gencorres.geometry.mesh import directed_edges

    Rs = procrustes_rotations(V, V @ R.T, directed_edges(F))
    assert np.allclose(Rs, R[None], atol=1e-9)


def test_rigid_motion_is_recovered():
    from scipy.spatial.transform import Rotation

    V, F = sphere(resolution=24)
    V = V * np.array([1.0, 0.6, 1.4])  # no symmetry that a sliding fit could use
    R = Rotation.from_rotvec([0.0, 0.0, 0.15]).as_matrix()
    T = V @ R.T + [0.05, 0.0, 0.0]
    res = arap_icp(V, F, T, vertex_normals(T, F))
    assert np.linalg.norm(res.V - T, axis=1).mean() < 0.01
    assert res.distortion < 0.01


def test_flipped_point_cloud_normals_drop_no_pairs_when_unoriented():
    """A point cloud whose estimated normals flipped on half of it: the oriented gate drops
    that half (coverage about 0.5), the unoriented one keeps it and fits as well as with
    the true normals."""
    V, F = sphere(resolution=24)
    T = V * np.array([1.1, 0.7, 1.3])
    N = vertex_normals(T, F)
    N_flip = np.where((T[:, 2] > 0)[:, None], -N, N)
    oriented = arap_icp(V, F, T, N_flip)
    free = arap_icp(V, F, T, N_flip, unoriented=True)
    right = arap_icp(V, F, T, N)
    assert oriented.coverage < 0.7
    assert free.coverage > 0.95 and np.isclose(free.coverage, right.coverage, atol=0.02)
    assert free.residual < 1.2 * right.residual + 1e-4


def test_a_piece_with_no_data_pair_stays_put_instead_of_breaking_the_solve():
    """A loose triangle far from the target (a bit that simplification pinched off): no
    data term reaches it, so without the anchor the system is singular."""
    V, F = sphere(resolution=20)
    n = len(V)
    V2 = np.vstack([V, [[5.0, 5.0, 5.0], [5.1, 5.0, 5.0], [5.0, 5.1, 5.0]]])
    F2 = np.vstack([F, [[n, n + 1, n + 2]]])
    T = V * 1.1
    res = arap_icp(V2, F2, T, vertex_normals(T, F))
    assert np.abs(res.V[n:] - V2[n:]).max() < 1e-4
    assert np.linalg.norm(res.V[:n] - T, axis=1).mean() < 0.02


def _body_pair(kind_b, n_src=2500, n_tgt=4000, steps=0, seed=3):
    """The same anny body in a relaxed pose (source mesh) and a second pose (target points),
    the target re-meshed on its own; ground truth by barycentric transfer."""
    pytest.importorskip("anny")
    import fast_simplification as fs
    import open3d as o3d

    from gencorres.synth import BodyModel, sample_pose

    body = BodyModel(n_samples=10)
    ph = {"gender": 0.3, "age": 0.7, "muscle": 0.5, "weight": 0.5, "height": 0.5,
          "proportions": 0.5}
    rng = np.random.default_rng(seed)
    pose_a, pose_b = sample_pose(rng, "relaxed"), sample_pose(rng, kind_b)
    A = body.body_vertices(ph, pose_a)
    S, SF = fs.simplify(A.astype(np.float32), body.F.astype(np.int32), target_count=2 * n_src)
    S, SF = S.astype(np.float64), SF.astype(np.int64)

    def target(t):
        pose = {k: [(1 - t) * a + t * b for a, b in zip(pose_a[k], pose_b[k], strict=True)]
                for k in pose_a}
        B = body.body_vertices(ph, pose)
        P, PF = fs.simplify(B.astype(np.float32), body.F.astype(np.int32),
                            target_count=2 * n_tgt)
        P, PF = P.astype(np.float64), PF.astype(np.int64)
        return B, (P, vertex_normals(P, PF))

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(A.astype(np.float32)),
                        o3d.core.Tensor(body.F.astype(np.uint32)))
    ans = scene.compute_closest_points(o3d.core.Tensor(S.astype(np.float32)))
    tri, uv = ans["primitive_ids"].numpy(), ans["primitive_uvs"].numpy()
    w = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
    B, final = target(1.0)
    GT = np.einsum("ij,ijk->ik", w, B[body.F[tri]])
    path = [target(t)[1] for t in np.linspace(0, 1, steps + 2)[1:-1]]
    return S, SF, final, path, GT, float(np.ptp(A[:, 2]))


def test_arap_icp_recovers_a_known_body_deformation():
    S, SF, (P, N), _, GT, height = _body_pair("relaxed")
    res = arap_icp(S, SF, P, N)
    err = np.linalg.norm(res.V - GT, axis=1).mean() / height
    assert err < 0.01, f"mean vertex error {100 * err:.2f}% of height"


def test_landmarks_of_a_rigid_motion_on_one_half_carry_the_whole_mesh():
    """landmark_arap: a rigid motion has zero ARAP energy, so the vertices of one half of
    an ellipsoid pulled to where that motion takes them carry the other half along with
    it (from the rest shape: the rotations spread by alternation, a hundred iterations
    for a turn of a radian), and a free vertex's target is never read (NaN there)."""
    from scipy.spatial.transform import Rotation

    V, F = sphere(resolution=16)
    V = V * np.array([1.0, 0.6, 1.4])
    R = Rotation.from_rotvec([0.4, -0.2, 0.9]).as_matrix()
    moved = V @ R.T + [0.3, -0.1, 0.2]
    w = (V[:, 2] > 0).astype(float)  # (n,) the upper half pinned
    assert 0.3 < w.mean() < 0.7
    targets = np.where(w[:, None] > 0, moved, np.nan)
    X = landmark_arap(V, F, targets, w, iters=100)
    assert np.abs(X - moved).max() < 1e-3 * np.ptp(V), np.abs(X - moved).max()


def test_landmarks_on_a_third_of_a_body_recover_its_new_pose():
    """A known deformation recovered: a body in a relaxed pose, a third of its vertices
    (at random, with noise of 0.3 % of the height) pulled to where the second pose puts
    them; the rest follow as rigidly as possible, within 1 % of the height on average."""
    S, SF, _, _, GT, height = _body_pair("relaxed")
    rng = np.random.default_rng(0)
    w = (rng.random(len(S)) < 1 / 3).astype(float)
    targets = GT + rng.normal(scale=0.003 * height, size=GT.shape)
    X = landmark_arap(S, SF, targets, w)
    free = w == 0
    err = np.linalg.norm(X - GT, axis=1) / height
    moved = np.linalg.norm(S - GT, axis=1) / height
    assert moved[free].mean() > 0.03  # the pose did move them
    assert err[free].mean() < 0.01, f"free vertices {100 * err[free].mean():.2f}% of height"


def test_guided_path_beats_direct_registration_on_a_large_pose_change():
    S, SF, final, path, GT, height = _body_pair("arms_up", steps=4)
    direct = arap_icp(S, SF, *final)
    guided, missing = guided_fit(S, SF, S, path, final)
    assert missing == 0
    e_direct = np.linalg.norm(direct.V - GT, axis=1).mean() / height
    e_guided = np.linalg.norm(guided.V - GT, axis=1).mean() / height
    assert e_guided < 0.6 * e_direct, (e_guided, e_direct)
    assert e_guided < 0.02


def test_missing_path_shapes_are_counted():
    V, F = sphere(resolution=12)
    res, missing = guided_fit(V, F, V, [None, (V * 1.01, vertex_normals(V, F)), None],
                              (V * 1.02, vertex_normals(V, F)))
    assert missing == 2 and res.residual < 0.01


def test_fallback_graph_goes_around_failed_nodes():
    Z = np.array([[0.0], [1.0], [2.0], [3.0], [2.5]])  # a line; node 4 sits between 2 and 3
    W = knn_graph(Z, 2)
    allowed = np.array([True, True, False, True, True])
    pred = shortest_path_parents(W, 0, allowed)
    assert path_to(pred, 1) == [0, 1]
    assert 2 not in path_to(pred, 3)[:-1]  # never through the failed node
    assert path_to(pred, 2)[-1] == 2  # the failed node itself is still reached


def test_box_rotations_are_the_24_proper_ones():
    from gencorres.registration.guided import box_rotations

    G = box_rotations()
    assert G.shape == (24, 3, 3) and np.allclose(G[0], np.eye(3))
    assert np.allclose(np.einsum("kij,kil->kjl", G, G), np.eye(3)[None])  # orthogonal
    assert np.allclose(np.linalg.det(G), 1.0)
    assert len({tuple(g.ravel()) for g in G.round().astype(int)}) == 24


def test_a_rigid_restart_finds_a_body_turned_around():
    """The template facing the other way, lying on its side: ICP from where it stands does
    not get there; one of the rigid restarts does (the same mesh, so the answer is known)."""
    pytest.importorskip("anny")
    import fast_simplification as fs
    from scipy.spatial.transform import Rotation

    from gencorres.geometry.nearest import Nearest
    from gencorres.registration.arap import rigid_align
    from gencorres.registration.guided import rigid_starts
    from gencorres.synth import BodyModel

    body = BodyModel(n_samples=10)
    V, F = fs.simplify(body.V_rest.astype(np.float32), body.F.astype(np.int32),
                       target_count=3000)
    V, F = V.astype(np.float64), F.astype(np.int64)
    R = Rotation.from_euler("zx", [180, 90], degrees=True).as_matrix()
    T = (V - V.mean(0)) @ R.T + [0.1, 0.2, 0.0]
    target = (T, vertex_normals(T, F))
    height = np.ptp(V[:, 2])
    stay = rigid_align(V.copy(), Nearest(T), 0.3 * height, target[1])
    assert np.linalg.norm(stay - T, axis=1).mean() > 0.1 * height  # the wrong minimum
    starts = rigid_starts(V, target)
    err = [np.linalg.norm(X - T, axis=1).mean() / height for X in starts]
    print("rigid restarts, mean vertex error / height:", np.round(err, 4))
    assert len(starts) == 2 and min(err) < 0.01


def test_isometry_distortion_is_zero_for_isometries_and_sees_a_torn_map():
    pytest.importorskip("potpourri3d")
    from gencorres.geometry.geodesic import isometry_distortion
    from gencorres.geometry.mesh import surface_area

    V, F = sphere(resolution=24)
    V = V * np.array([1.0, 0.7, 1.6])
    moved = V @ np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]).T + 3.0
    ident = np.arange(len(V))
    # the upper half mirrored, the lower half in place: the map tears at the equator
    from gencorres.geometry.nearest import nearest

    torn = np.where(V[:, 2] > 0, nearest(V * [-1, -1, 1], V), ident)
    d, D_B, s = isometry_distortion(V, F, moved, F, [ident, torn])
    assert d[0] < 1e-9 and d[1] > 0.05, d
    assert D_B.shape == (2, len(s), len(V))
    # a point cloud (no faces): geodesics on its kNN graph, area given (0.030 for the
    # identity: the graph's shortcuts, and the two poles of this UV sphere, spaced wider
    # than their dense first ring, are taken for strays and only hung from it; 0.0295
    # with them in the graph)
    d_pc, _, _ = isometry_distortion(V, F, moved, None, [ident, torn],
                                     area_B=surface_area(V, F))
    assert d_pc[0] < 0.035 and d_pc[1] > 3 * d_pc[0], d_pc


def test_a_reused_factorization_solves_the_next_iterations_system():
    """arap.solve_reusing: CG preconditioned by the stage's first factorization reaches the
    exact solution of a changed data term; where CG is cut short, A is factorized."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from gencorres.geometry.mesh import graph_laplacian
    from gencorres.registration.arap import solve_reusing

    V, F = sphere()
    n = len(V)
    rng = np.random.default_rng(0)
    L2 = sp.kron(2.0 * graph_laplacian(n, F), sp.identity(3), format="csc")
    A0 = (L2 + sp.diags(rng.uniform(0.0, 1.0, 3 * n))).tocsc()
    A1 = (L2 + sp.diags(rng.uniform(0.0, 1.0, 3 * n))).tocsc()  # the next iteration's
    b = rng.normal(size=3 * n)
    _, lu0 = solve_reusing(A0, b, np.zeros(3 * n))
    x, lu = solve_reusing(A1, b, np.zeros(3 * n), lu0)
    exact = spla.spsolve(A1, b)
    assert lu is lu0
    assert np.abs(x - exact).max() < 1e-5 * np.abs(exact).max()
    x, lu = solve_reusing(A1, b, np.zeros(3 * n), lu0, maxiter=1)
    assert lu is not lu0 and np.allclose(x, exact)


def test_the_symmetric_factorization_solves_arap_systems_with_less_fill():
    """arap.factorize (minimum degree on A^T + A, diagonal pivots) solves an ARAP ICP
    system, Laplacian plus point-to-plane 3x3 blocks, as exactly as a generic solve, with
    fewer entries in its factors than SuperLU's default ordering."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from gencorres.geometry.mesh import graph_laplacian
    from gencorres.registration.arap import factorize

    V, F = sphere(resolution=30)
    n = len(V)
    rng = np.random.default_rng(1)
    N = rng.normal(size=(n, 3))
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    blocks = 0.1 * np.eye(3) + N[:, :, None] * N[:, None, :]  # (n, 3, 3) data term
    D = sp.block_diag(list(blocks), format="csc")
    A = (sp.kron(2.0 * graph_laplacian(n, F), sp.identity(3)) + D).tocsc()
    b = rng.normal(size=3 * n)
    lu = factorize(A)
    exact = spla.spsolve(A, b)
    assert np.abs(lu.solve(b) - exact).max() < 1e-9 * np.abs(exact).max()
    default = spla.splu(A)
    assert lu.L.nnz + lu.U.nnz < default.L.nnz + default.U.nnz


def test_a_scan_with_a_hole_pulls_nothing_onto_its_rim():
    """The target: a body-like ellipsoid with its top cap cut away (a scan's hole), and the
    template its whole surface. With the rim left out of the data term the template's dome
    over the hole follows ARAP and stays on the true surface; with the rim as data, the
    dome is dragged down onto its edge. Left loose in the file instead, the hole's vertices
    count as rim too."""
    from gencorres.geometry.mesh import rim, submesh

    V, F = sphere(resolution=24)
    V = V * np.array([0.5, 0.3, 1.2])
    cap = V[:, 2] > 1.0  # the hole: the top 8 % of the height
    F_loose = F[~cap[F].any(axis=1)]
    assert rim(len(V), F_loose)[cap].all()
    P, PF, _ = submesh(V, F_loose, ~cap)  # the scan as a scanner gives it
    edge = rim(len(P), PF)
    assert 0 < edge.sum() < 0.2 * len(P)
    N = vertex_normals(P, PF)
    with_rim = arap_icp(V, F, P, N, rim=edge)
    without = arap_icp(V, F, P, N)
    gap_with = np.linalg.norm(with_rim.V[cap] - V[cap], axis=1).max()
    gap_without = np.linalg.norm(without.V[cap] - V[cap], axis=1).max()
    assert gap_with < 0.01, gap_with
    assert gap_without > 5 * gap_with and gap_without > 0.02, (gap_without, gap_with)
    # a closed mesh has no rim
    assert not rim(len(V), F).any()


def test_geodesic_distortion_leaves_out_the_pairs_that_land_on_a_rim():
    """A right map onto a scan with a hole reads as distorted where geodesics must go round
    the hole, or where the template's dome lands on the hole's edge; left out, it is near
    an isometry again, and a torn map still shows."""
    pytest.importorskip("potpourri3d")
    from gencorres.geometry.geodesic import isometry_distortion
    from gencorres.geometry.mesh import rim, surface_area
    from gencorres.geometry.nearest import nearest

    V, F = sphere(resolution=24)
    V = V * np.array([1.0, 0.7, 1.6])
    cap = V[:, 2] > 1.3
    F_hole = F[~cap[F].any(axis=1)]
    edge = rim(len(V), F_hole)
    on = np.flatnonzero(~cap)
    # the template's vertices over the hole land on its rim (as a fit's closest points do)
    ident = np.arange(len(V))
    ident[cap] = on[nearest(V[cap], V[on])]
    torn = np.where(V[:, 2] > 0, nearest(V * [-1, -1, 1], V), ident)
    torn[cap] = ident[cap]
    area = surface_area(V, F)
    d_all, _, _ = isometry_distortion(V, F, V, F_hole, [ident, torn], area_B=area)
    d_skip, _, _ = isometry_distortion(V, F, V, F_hole, [ident, torn], area_B=area, skip_B=edge)
    assert d_skip[0] < 0.5 * d_all[0] and d_skip[0] < 0.01, (d_skip, d_all)
    assert d_skip[1] > 0.05, d_skip


def test_a_map_is_never_sent_onto_a_loose_vertex():
    """A scan's loose vertices (debris, what a hole left) are no surface: geometry/mesh.
    surface_vertex sends each to the nearest vertex in a face, and leaves the rest (and a
    point cloud's points) as they are."""
    from gencorres.geometry.mesh import surface_vertex

    V, F = sphere(resolution=12)
    cap = V[:, 2] > 0.9
    F_hole = F[~cap[F].any(axis=1)]
    snap = surface_vertex(V, F_hole)
    used = np.zeros(len(V), dtype=bool)
    used[np.unique(F_hole)] = True
    assert (snap[used] == np.flatnonzero(used)).all()  # surface vertices stay
    assert used[snap].all()  # every vertex now names one in a face
    d_snap = np.linalg.norm(V[snap[~used]] - V[~used], axis=1)
    d_best = np.min(np.linalg.norm(V[~used][:, None] - V[used][None], axis=2), axis=1)
    assert np.allclose(d_snap, d_best)  # the nearest of them
    assert (surface_vertex(V, F) == np.arange(len(V))).all()
    assert (surface_vertex(V, None) == np.arange(len(V))).all()


def test_a_map_is_never_sent_onto_a_stray_point_of_a_cloud():
    """A point cloud's strays (geometry/points.inliers) are no surface either: each is sent
    to the nearest inlier, the points on the sphere stay."""
    from gencorres.geometry.mesh import surface_vertex

    i = np.arange(2000) + 0.5  # a Fibonacci sphere: evenly spread points
    z, phi = 1.0 - 2.0 * i / 2000, np.pi * (1.0 + 5 ** 0.5) * i
    V = np.stack([np.sqrt(1 - z ** 2) * np.cos(phi), np.sqrt(1 - z ** 2) * np.sin(phi), z], 1)
    rng = np.random.default_rng(0)
    stray = rng.uniform(-1.5, 1.5, size=(20, 3))
    stray = stray[np.abs(np.linalg.norm(stray, axis=1) - 1.0) > 0.3]  # well off the sphere
    P = np.vstack([V, stray])
    snap = surface_vertex(P, None)
    assert (snap[:len(V)] == np.arange(len(V))).all()
    assert (snap[len(V):] < len(V)).all()
    d = np.linalg.norm(P[snap[len(V):]] - stray, axis=1)
    assert np.allclose(d, np.min(np.linalg.norm(stray[:, None] - V[None], axis=2), axis=1))
