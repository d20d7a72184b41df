"""Spectral refinement (registration/spectral.py): bases, ZoomOut, the geodesic check."""

import numpy as np
import pytest
from conftest import sphere

from gencorres.registration import spectral


def blob(resolution=24):
    """A bumpy ellipsoid with no symmetry (so that its map to itself is unique)."""
    V, F = sphere(1.0, resolution)
    x, y, z = V.T
    r = 1.0 + 0.25 * x + 0.15 * y * z + 0.1 * np.sin(3 * y)  # (n,)
    return V * r[:, None] * np.array([2.0, 1.0, 0.7]), F


def moved_copy(V, F, seed=0):
    """The same surface rotated, shifted and with its vertices renumbered (an exact
    isometry): -> (V_B, F_B, perm) with V_B[perm[i]] = the image of V[i]."""
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    perm = rng.permutation(len(V))
    V_B = np.empty_like(V)
    V_B[perm] = V @ Q.T + np.array([3.0, -1.0, 0.5])
    return V_B, perm[F], perm


def test_basis_is_mass_orthonormal_and_starts_at_zero():
    V, F = blob()
    B = spectral.basis(V, F, k=30)
    assert B.Phi.shape == (len(V), 30)
    assert np.allclose(B.Phi.T @ (B.M[:, None] * B.Phi), np.eye(30), atol=1e-6)
    assert abs(B.evals[0]) < 1e-6 and np.all(np.diff(B.evals) >= -1e-9)
    assert np.isclose(B.M.sum(), 1.0)  # unit area
    # invariant to scale and rigid motion: the same spectrum
    B2 = spectral.basis(3.0 * moved_copy(V, F)[0], moved_copy(V, F)[1], k=30)
    assert np.allclose(B.evals[1:], B2.evals[1:], rtol=1e-5)


def in_pieces(V, F, seed=0):
    """A raw scan's kind of mesh: the surface (V, F) first, then an island cut off by a
    hole (a small closed piece just off the surface) and 40 loose vertices near it."""
    rng = np.random.default_rng(seed)
    Vi, Fi = sphere(0.15, 8)
    Vi = Vi + V[np.argmax(V[:, 0])] + np.array([0.2, 0.0, 0.0])
    loose = V[rng.choice(len(V), 40, replace=False)] * 1.02
    return np.vstack([V, Vi, loose]), np.vstack([F, Fi + len(V)])


def test_a_mesh_in_pieces_gets_the_basis_of_its_largest_piece():
    """Every extra piece would add an eigenvalue 0 and loose vertices have no mass: the
    basis is the largest piece's, the rest take their nearest vertex's rows and no mass."""
    V, F = blob()
    V2, F2 = in_pieces(V, F)
    clean, scan = spectral.basis(V, F, k=20), spectral.basis(V2, F2, k=20)
    assert scan.Phi.shape == (len(V2), 20)
    assert (scan.evals < 1e-6).sum() == 1  # one piece, one constant
    assert np.allclose(scan.evals, clean.evals)
    assert np.allclose(scan.Phi[:len(V)], clean.Phi, atol=1e-8)
    assert np.allclose(scan.M[:len(V)], clean.M) and not scan.M[len(V):].any()
    far = np.linalg.norm(V2[len(V):, None] - V[None], axis=2).argmin(1)
    assert np.allclose(scan.Phi[len(V):], clean.Phi[far])
    # ZoomOut on it repairs a corrupted map of the surface as on the clean mesh
    V_B, F_B, perm = moved_copy(V, F)
    B = spectral.basis(*in_pieces(V_B, F_B, seed=1), k=40)
    A = spectral.basis(V, F, k=40)
    T0 = perm.copy()
    bad = np.random.default_rng(1).random(len(V)) < 0.3
    T0[bad] = np.random.default_rng(2).integers(0, len(V), bad.sum())
    T1 = spectral.zoomout(A, B, T0, spectral.schedule(5, 20, 40, 5))
    assert (T1 == perm).mean() > 0.95


def test_identity_map_gives_identity_functional_map():
    V, F = blob()
    B = spectral.basis(V, F, k=20)
    C = spectral.functional_map(B, B, np.arange(len(V)), 20)
    assert np.allclose(C, np.eye(20), atol=1e-8)
    assert np.array_equal(spectral.pointwise(B, B, C), np.arange(len(V)))


def test_zoomout_recovers_an_isometry_from_a_corrupted_map():
    """A known answer: a rigidly moved, renumbered copy; the initial map is the true one
    with 30 % of its vertices sent to random places. ZoomOut from k = 5 repairs it."""
    V, F = blob()
    V_B, F_B, perm = moved_copy(V, F)
    A, B = spectral.basis(V, F, k=40), spectral.basis(V_B, F_B, k=40)
    rng = np.random.default_rng(1)
    T0 = perm.copy()
    bad = rng.random(len(V)) < 0.3
    T0[bad] = rng.integers(0, len(V), bad.sum())
    T1 = spectral.zoomout(A, B, T0, spectral.schedule(5, 20, 40, 5))
    assert (T1 == perm).mean() > 0.95 > (T0 == perm).mean()
    err0 = np.linalg.norm(V_B[T0] - V_B[perm], axis=1).mean()
    err1 = np.linalg.norm(V_B[T1] - V_B[perm], axis=1).mean()
    assert err1 < 0.1 * err0


def test_smoothing_in_space_keeps_a_true_map_and_repairs_scattered_vertices():
    """Known answers on an exact isometry: the true map is a fixed point of
    ``zoomout_smooth``, and a true map with 20 % of its vertices sent to random places is
    repaired; the refiner's last step does the same and says how much it moved."""
    from gencorres.config import PROFILES
    from gencorres.geometry.mesh import surface_area
    from gencorres.pipeline import Refiner

    V, F = blob()
    V_B, F_B, perm = moved_copy(V, F)
    A, B = spectral.basis(V, F, k=40), spectral.basis(V_B, F_B, k=40)
    U_B = V_B / np.sqrt(surface_area(V_B, F_B))
    assert (spectral.zoomout_smooth(A, B, U_B, perm, 3.0, 40) == perm).mean() > 0.99
    rng = np.random.default_rng(3)
    T0 = perm.copy()
    bad = rng.random(len(V)) < 0.2
    T0[bad] = rng.integers(0, len(V), bad.sum())
    T1 = spectral.zoomout_smooth(A, B, U_B, T0, 3.0, 40)
    assert (T1 == perm).mean() > 0.95 > (T0 == perm).mean()
    src, dst = (V, V, F, F), (V_B, V_B, F_B, F_B)  # (input, generated, faces, input faces)
    cfg = {**PROFILES["tiny"]["maps"], "check": False}
    T2, info = Refiner(cfg)("a", src, "b", dst, T0)
    assert (T2 == perm).mean() > 0.95 and info["smoothed"] >= 0.0
    _, info = Refiner({**cfg, "smooth": 0.0})("a", src, "b", dst, T0)
    assert "smoothed" not in info


def test_schedule():
    assert spectral.schedule(5, 8, 20, 5) == [5, 6, 7, 8, 13, 18, 20]
    assert spectral.schedule(5, 20, 10, 5)[-1] == 10
    # steps of 5 up to 100 (as before the wider steps), of 10 above
    assert spectral.schedule(5, 20, 100, 5)[-3:] == [90, 95, 100]
    assert spectral.schedule(5, 20, 150, 5)[-8:] == [90, 95, 100, 110, 120, 130, 140, 150]
    assert spectral.schedule(20, 20, 145, 5)[-3:] == [130, 140, 145]


def test_choose_keeps_a_repair_and_not_the_mirror_map():
    """No ground truth: between a repaired map and the mirror map of a mirror-symmetric
    shape (just as isometric), the choice is the repair, because the mirror map moves the
    sources away from the generator's map; a candidate more distorted than the
    generator's map is not kept."""
    V, F = sphere(1.0, 24)
    V = V * np.array([2.0, 1.0, 0.7])  # ellipsoid: mirror-symmetric in x
    rng = np.random.default_rng(2)
    truth = np.arange(len(V))
    T0 = truth.copy()
    bad = rng.random(len(V)) < 0.2
    T0[bad] = rng.integers(0, len(V), bad.sum())
    mirror = np.argmin(np.linalg.norm(V[:, None] * [-1, 1, 1] - V[None], axis=2), axis=1)
    i, info = spectral.choose(V, F, V, F, T0, [mirror, truth])
    assert i == 1 and info["kept"] and info["distortion_after"] < info["distortion_before"]
    i, info = spectral.choose(V, F, V, F, T0, [truth, mirror])
    assert i == 0
    worse = rng.integers(0, len(V), len(V))  # a random map
    i, info = spectral.choose(V, F, V, F, T0, [worse])
    assert i == -1 and not info["kept"]


def test_a_mirrored_candidate_is_caught_on_point_clouds():
    """Point clouds A and B (their points shuffled and jittered) with the meshes generated
    for them: the choice sees the mirror map (as isometric as the truth) through those
    meshes' geodesics and normals, as it does between meshes; the numbers it returns weigh
    the consensus."""
    from gencorres.pipeline import choose_on_points

    V, F = sphere(1.0, 24)
    V = V * np.array([2.0, 1.0, 0.7])  # ellipsoid: mirror-symmetric in x
    rng = np.random.default_rng(4)
    pa, pb = rng.permutation(len(V)), rng.permutation(len(V))
    VA = V[pa] + rng.normal(0, 1e-3, V.shape)  # point i of A is vertex pa[i]
    VB = V[pb] + rng.normal(0, 1e-3, V.shape)
    inv_b = np.argsort(pb)  # vertex v is point inv_b[v] of B
    mirror_v = np.argmin(np.linalg.norm(V[:, None] * [-1, 1, 1] - V[None], axis=2), axis=1)
    truth, mirror = inv_b[pa], inv_b[mirror_v[pa]]
    T0 = truth.copy()
    bad = rng.random(len(V)) < 0.2
    T0[bad] = rng.integers(0, len(V), bad.sum())
    src, dst = (VA, V, F, None), (VB, V, F, None)
    i, info = choose_on_points(src, dst, T0, [mirror, truth])
    assert i == 1 and info["distortion_after"] < info["distortion_before"]
    assert info["orientation_after"] > 0.9
    i, info = choose_on_points(src, dst, T0, [mirror])
    assert i == -1 and not info["kept"]
    # a mesh A and a point cloud B
    i, _ = choose_on_points((V, V, F, F), dst, inv_b[np.arange(len(V))],
                            [inv_b[mirror_v], inv_b[np.arange(len(V))]])
    assert i == 1


def test_point_clouds_get_a_basis():
    V, F = blob()
    B = spectral.basis(V, None, k=10)
    assert B.Phi.shape == (len(V), 10) and np.isclose(B.M.sum(), 1.0, rtol=1e-6)


@pytest.mark.parametrize("key, value, message", [
    ("refine", "bogus", "refine = 'bogus'"),
    ("k_init", "5,x", "separated by commas"),
    ("k_init", "5,500", "between 2 and k_final"),
    ("domain", "bogus", "domain = 'bogus'"),
    ("smooth", -1.0, "smooth = -1.0"),
    ("smooth_steps", 0, "at least one step"),
])
def test_refiner_refuses_bad_settings(key, value, message):
    from gencorres.config import PROFILES
    from gencorres.errors import GencorresError
    from gencorres.pipeline import Refiner

    with pytest.raises(GencorresError, match=message):
        Refiner({**PROFILES["quick"]["maps"], key: value})


def test_orientation_sees_a_mirror_map():
    """The identity keeps every triangle's orientation; the mirror map of a symmetric
    ellipsoid (an isometry) reverses it; the score is relative, so it holds for any
    consistent orientation of the meshes."""
    V, F = sphere(1.0, 24)
    V = V * np.array([2.0, 1.0, 0.7])
    mirror = np.argmin(np.linalg.norm(V[:, None] * [-1, 1, 1] - V[None], axis=2), axis=1)
    assert spectral.orientation(F, V, F, np.arange(len(V))) > 0.99
    assert spectral.orientation(F, V, F, mirror) < -0.9
    assert spectral.orientation(F[:, ::-1], V, F, np.arange(len(V))) < -0.99


def test_refiner_keeps_the_generator_map_where_it_cannot_refine(monkeypatch):
    """Too many vertices, or an eigensolver failure: the generator's map comes back as it
    was, with the reason; a good map on an isometric copy is kept or improved."""
    from gencorres.config import PROFILES
    from gencorres.pipeline import Refiner

    V, F = blob()
    V_B, F_B, perm = moved_copy(V, F)
    T0 = perm.copy()
    T0[::7] = T0[::-7][: len(T0[::7])]  # some wrong vertices
    src, dst = (V, None, None, F), (V_B, None, None, F_B)
    cfg = {**PROFILES["tiny"]["maps"], "max_vertices": len(V) - 1, "subsample": 0}
    T, info = Refiner(cfg)("a", src, "b", dst, T0)
    assert T is T0 and "more than" in info["why"]

    def broken(*args, **kwargs):
        raise spectral.SpectralError("Laplacian eigenvectors: no convergence")

    monkeypatch.setattr(spectral, "basis", broken)
    T, info = Refiner(PROFILES["tiny"]["maps"])("a", src, "b", dst, T0)
    assert T is T0 and "no convergence" in info["why"]
    monkeypatch.undo()
    T, info = Refiner(PROFILES["tiny"]["maps"])("a", src, "b", dst, T0)
    assert info["kept"] and (T == perm).mean() > max(0.95, (T0 == perm).mean())


def test_the_polish_keeps_the_true_map_and_mends_a_noisy_one():
    """[maps] polish: one ZoomOut step at polish_k eigenfunctions from a voted map. Between
    a shape and its moved, renumbered copy the true map is a fixed point of the step, and
    a map with a tenth of its vertices sent anywhere comes back nearly true; the basis is
    solved once at polish_k and cut to k_final for the refinement; a point cloud, or under
    "auto" a mesh with a rim, is not polished; polish_k under k_final is refused."""
    from gencorres.config import PROFILES
    from gencorres.errors import GencorresError
    from gencorres.pipeline import Refiner

    V, F = blob()
    V_B, F_B, perm = moved_copy(V, F)
    src, dst = (V, None, None, F), (V_B, None, None, F_B)
    cfg = {**PROFILES["tiny"]["maps"], "polish_k": 60}  # k_final 40
    refiner = Refiner(cfg)
    assert refiner.polishes("a", src, "b", dst)
    T, info = refiner("a", src, "b", dst, perm, polish=True)
    assert info == {"polished": True} and (T == perm).mean() > 0.99
    rng = np.random.default_rng(0)
    noisy = perm.copy()
    wrong = rng.random(len(V)) < 0.1
    noisy[wrong] = rng.integers(0, len(V), wrong.sum())
    T, _ = refiner("a", src, "b", dst, noisy, polish=True)
    assert (T == perm).mean() > 0.97, (T == perm).mean()
    assert refiner.bases["a"][0].Phi.shape[1] == 60  # solved once
    assert refiner.basis("a", V, F).Phi.shape[1] == 40  # the refinement's k_final
    holed = (V, None, None, F[:-3])  # three faces gone: a rim
    assert not refiner.polishes("a", src, "c", holed)
    assert not refiner.polishes("a", src, "d", (V, None, None, None))
    assert Refiner({**cfg, "polish": True}).polishes("a", src, "c", holed)
    with pytest.raises(GencorresError, match="polish_k = 20"):
        Refiner({**cfg, "polish_k": 20})


def test_a_pair_above_max_vertices_is_refined_on_subsamples():
    """Shapes above [maps] max_vertices are refined between subsamples of them (a mesh
    decimated, a cloud's farthest points) and the map carried back to every vertex: most
    of the generator's wrong vertices are repaired, and each vertex is sent where its
    nearest subsample vertices go (their images averaged), finer than the subsample's
    spacing: half the vertices land within half a full-size edge of their true image."""
    from gencorres.config import PROFILES
    from gencorres.geometry.mesh import mean_edge_length
    from gencorres.pipeline import Refiner

    V, F = blob()
    V_B, F_B, perm = moved_copy(V, F)
    T0 = perm.copy()
    T0[::7] = T0[::-7][: len(T0[::7])]  # some wrong vertices
    err0 = np.linalg.norm(V_B[T0] - V_B[perm], axis=1)  # (n,)
    edge = mean_edge_length(V, F)
    cfg = {**PROFILES["tiny"]["maps"], "max_vertices": len(V) - 1, "subsample": len(V) // 3}
    for FA, FB in ((F, F_B), (None, None)):  # meshes, then the same as point clouds
        src, dst = (V, V, F, FA), (V_B, V_B, F_B, FB)
        refiner = Refiner(cfg)
        T, info = refiner("a", src, "b", dst, T0)
        assert info["subsample"] == "A+B" and T.shape == T0.shape
        view = refiner.subsampled_view("a", src)[0][0]
        assert len(view) <= len(V) // 3 + 5
        err = np.linalg.norm(V_B[T] - V_B[perm], axis=1)
        assert err.mean() < 0.4 * err0.mean(), (err.mean(), err0.mean())
        assert np.median(err) < 0.5 * edge, np.median(err) / edge


def test_a_map_from_scratch_finds_the_isometry_and_not_its_mirror():
    """No generator, no start: WKS descriptors, the Laplacian, and the orientation term
    recover the map between a mirror-symmetric body and its moved, renumbered copy, where
    descriptors alone could as well give the left-right mirror map."""
    pytest.importorskip("anny")
    import fast_simplification as fs

    from gencorres.synth import BodyModel

    body = BodyModel(n_samples=10)
    V, F = fs.simplify(body.V_rest.astype(np.float32), body.F.astype(np.int32),
                       target_count=4000)
    V, F = V.astype(np.float64), F.astype(np.int64)
    V_B, F_B, perm = moved_copy(V, F, seed=3)
    A, B = spectral.basis(V, F, 60), spectral.basis(V_B, F_B, 60)
    T = spectral.from_scratch(V, F, A, V_B, F_B, B, spectral.schedule(20, 20, 60, 5))
    height = np.ptp(V[:, 2])
    err = np.linalg.norm(V_B[T] - V_B[perm], axis=1) / height  # (n,)
    mirror = np.argmin(np.linalg.norm(V[:, None] * [-1, 1, 1] - V[None], axis=2), axis=1)
    err_mirror = np.linalg.norm(V_B[T] - V_B[perm[mirror]], axis=1) / height
    print(f"from scratch: mean error {err.mean():.4f} of the height, "
          f"against the mirror map {err_mirror.mean():.4f}")
    assert err.mean() < 0.02 and err_mirror.mean() > 0.05
    assert spectral.orientation(F, V_B, F_B, T) > 0.5
    # it replaces a map with a torn part, and not the right map
    torn = perm.copy()
    torn[V[:, 2] > np.median(V[:, 2])] = perm[mirror][V[:, 2] > np.median(V[:, 2])]
    assert spectral.prefer(V, F, V_B, F_B, torn, T)[0]
    assert not spectral.prefer(V, F, V_B, F_B, perm, perm[mirror])[0]  # the mirror is out


def test_wks_is_an_intrinsic_unit_norm_signature():
    V, F = blob()
    V_B, F_B, perm = moved_copy(V, F)
    A, B = spectral.basis(V, F, 30), spectral.basis(V_B, F_B, 30)
    DA, DB = spectral.wks(A, 20), spectral.wks(B, 20)
    assert DA.shape == (len(V), 20)
    assert np.allclose((A.M[:, None] * DA ** 2).sum(0), 1.0)
    assert np.abs(DA - DB[perm]).max() < 1e-6 * np.abs(DA).max()  # the same at each point


def test_the_refiner_tries_a_map_from_scratch_in_doubt_and_survives_its_failure(monkeypatch):
    """A pair in doubt (here: said to touch a failed fit) gets a map from scratch, kept only
    where it is less distorted; a map from scratch that cannot be made leaves the refined
    map as it was, with a warning, never a crash."""
    from gencorres.config import PROFILES
    from gencorres.pipeline import Refiner

    V, F = blob()
    V_B, F_B, perm = moved_copy(V, F)
    src, dst = (V, None, None, F), (V_B, None, None, F_B)
    T0 = perm.copy()
    T, info = Refiner(PROFILES["tiny"]["maps"])("a", src, "b", dst, T0, doubt=True)
    assert "scratch_distortion" in info and isinstance(info["scratch"], bool)  # tried
    assert (T == perm).mean() > 0.95  # either way, the right map on an exact isometry

    def broken(*args, **kwargs):
        raise spectral.SpectralError("functional map from descriptors: not finite")

    monkeypatch.setattr(spectral, "descriptor_map", broken)
    T, info = Refiner(PROFILES["tiny"]["maps"])("a", src, "b", dst, T0, doubt=True)
    assert info["scratch"] is False and "scratch_distortion" not in info
    assert (T == perm).mean() > 0.95
    with pytest.raises(Exception, match="scratch = 'bogus'"):
        Refiner({**PROFILES["tiny"]["maps"], "scratch": "bogus"})


def test_a_point_cloud_is_seen_as_a_poisson_mesh_for_the_map_from_scratch():
    """Refiner.mesh_of: a mesh is itself; a point cloud gets a mesh near its points, with
    index maps both ways that land near, computed once."""
    from gencorres.config import PROFILES
    from gencorres.pipeline import Refiner

    V, F = sphere(1.0, 40)
    P = V[::2] * np.array([1.0, 0.8, 0.6])
    r = Refiner(PROFILES["quick"]["maps"])
    M, G, to_mesh, to_points = r.mesh_of("pc", (P, V * [1.0, 0.8, 0.6], F, None))
    assert len(G) <= 2 * len(P) + 2
    d_in, d_out = np.linalg.norm(M[to_mesh] - P, axis=1), np.linalg.norm(P[to_points] - M,
                                                                          axis=1)
    assert np.median(d_in) < 0.04 and np.median(d_out) < 0.04  # a vertex spacing: ~0.05
    assert d_in.max() < 0.2 and d_out.max() < 0.2
    assert r.mesh_of("pc", (P, V, F, None))[0] is M  # cached
    same = r.mesh_of("m", (V, V, F, F))
    assert same[1] is F and (same[2] == np.arange(len(V))).all()


def test_a_scan_with_broken_topology_is_refined_on_its_generated_mesh():
    """[maps] domain = "auto": a scan with a hole (its Laplacian basis bent by it) is seen
    through its generated mesh (template topology), the map carried there and back; a
    clean scan keeps its own surface; "input" never switches."""
    from gencorres.config import PROFILES
    from gencorres.pipeline import Refiner

    V, F = blob()
    V_B, F_B, perm = moved_copy(V, F)
    Y_B = V_B[perm]  # B's generated mesh: template (blob) order and faces
    holed = F[~np.isin(F, np.arange(40)).any(axis=1)]  # A's scan: a hole at vertices 0..39
    rng = np.random.default_rng(1)
    T0 = perm.copy()
    bad = rng.random(len(V)) < 0.3
    T0[bad] = rng.integers(0, len(V), bad.sum())
    src, dst = (V, V, F, holed), (V_B, Y_B, F, F_B)
    cfg = {**PROFILES["quick"]["maps"], "sync": False, "k_final": 40}
    T, info = Refiner({**cfg, "domain": "auto"})("a", src, "b", dst, T0)
    assert info["domain"] == "A" and info["kept"]
    assert (T == perm).mean() > 0.95 > (T0 == perm).mean()
    T, info = Refiner({**cfg, "domain": "auto"})("a", (V, V, F, F), "b", dst, T0)
    assert "domain" not in info  # a clean scan: its own surface
    T, info = Refiner({**cfg, "domain": "generated"})("a", (V, V, F, F), "b", dst, T0)
    assert info["domain"] == "A+B" and (T == perm).mean() > 0.95
    T, info = Refiner({**cfg, "domain": "input"})("a", src, "b", dst, T0)
    assert "domain" not in info


def test_the_commutator_gram_matrix_is_the_formed_one():
    """descriptor_map's k^4 expansion equals sum R^T R with R = kron(I, X_B^T) -
    kron(X_A, I), and is zero on a C that commutes with every pair."""
    rng = np.random.default_rng(0)
    X_A, X_B = rng.normal(size=(2, 4, 5, 5))
    Id = np.eye(5)
    R = [np.kron(Id, b.T) - np.kron(a, Id) for a, b in zip(X_A, X_B, strict=True)]
    assert np.allclose(spectral.commutator_gram(X_A, X_B), sum(r.T @ r for r in R))
    Q, _ = np.linalg.qr(rng.normal(size=(5, 5)))  # X_A = Q X_B Q^T: C = Q commutes
    c = Q.ravel()
    G = spectral.commutator_gram(np.einsum("ij,djk,lk->dil", Q, X_B, Q), X_B)
    assert abs(c @ G @ c) < 1e-9


def test_on_point_clouds_a_later_start_is_tried_only_where_the_first_is_out(monkeypatch):
    """Between meshes every start's refined map is a candidate and the check picks one; on
    a point cloud the check cannot rank two good maps, so the first start's is kept unless
    it is out, and then the next is tried."""
    from gencorres import pipeline
    from gencorres.config import PROFILES

    V, F = blob(12)
    T0 = np.arange(len(V))
    first, second = np.roll(T0, 1), np.roll(T0, 2)
    monkeypatch.setattr(spectral, "zoomout",
                        lambda A, B, T, ks: first if ks[0] == 5 else second)
    seen = []

    def check(src, dst, T0, candidates, out=()):  # the second always scores better
        seen.append(len(candidates))
        i = len(candidates) - 1
        if candidates[i] is first and "first" in out:
            return -1, {"kept": False, "candidate": -1, "distortion_after": 0.1}
        return i, {"kept": True, "candidate": i, "distortion_after": 0.05}

    cfg = {**PROFILES["quick"]["maps"], "k_init": "5,15", "sync": False,
           "smooth": 0.0}  # the choice alone
    cloud = (V, V, F, None)
    monkeypatch.setattr(pipeline, "choose_on_points", check)
    T, info = pipeline.Refiner(cfg)("a", (V, V, F, F), "b", cloud, T0)
    assert T is first and info["candidate"] == 0 and seen == [1]
    seen.clear()
    monkeypatch.setattr(pipeline, "choose_on_points",
                        lambda *a: check(*a, out=("first",)))
    T, info = pipeline.Refiner(cfg)("a", (V, V, F, F), "b", cloud, T0)
    assert T is second and info["candidate"] == 1 and seen == [1, 1]
