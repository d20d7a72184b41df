"""The evaluator on known answers: geodesics, the protocol's pairs, errors of known maps."""

import json

import numpy as np
import pytest
from conftest import grid, sphere

from gencorres.eval.protocol import (
    FAUST_TEST,
    cumulative_curve,
    ground_truth_map,
    make_pairs,
    score_pairs,
    select_shapes,
    summarize,
)
from gencorres.geometry.geodesic import geodesic_rows


def test_geodesics_on_a_plane_are_euclidean():
    V, F = grid(25)
    src = np.array([0, 312])
    truth = np.linalg.norm(V[src][:, None] - V[None], axis=2)
    exact = geodesic_rows(V, F, src, "exact")
    assert np.allclose(exact, truth, atol=1e-9)
    heat = geodesic_rows(V, F, src, "heat")
    far = truth > 0.2
    assert (np.abs(heat - truth)[far] / truth[far]).mean() < 0.03
    dij = geodesic_rows(V, F, src, "dijkstra")
    assert (dij >= truth - 1e-12).all() and (dij - truth).max() > 0.01  # the floor


def test_geodesics_on_a_sphere_are_great_circles():
    V, F = sphere(radius=2.0, resolution=40)
    src = np.array([0, 100])
    cosang = np.clip(V[src] @ V.T / 4.0, -1, 1)
    truth = 2.0 * np.arccos(cosang)
    for method, tol in [("exact", 0.02), ("heat", 0.05)]:
        D = geodesic_rows(V, F, src, method)
        assert np.abs(D - truth).mean() / truth.mean() < tol, method


def test_disconnected_components_count_as_far():
    V, F = grid(6)
    V2 = np.vstack([V, V + [5.0, 0, 0]])
    F2 = np.vstack([F, F + len(V)])
    D = geodesic_rows(V2, F2, np.array([0]), "dijkstra")
    assert np.isfinite(D).all()
    assert D[0, len(V):].min() == pytest.approx(D[0, :len(V)].max())


@pytest.mark.parametrize("method", ["heat", "exact", "dijkstra"])
def test_loose_vertices_count_as_far_and_change_nothing_else(method):
    """A scan's loose vertices (holes, outliers), first and last: the solvers see the
    surface alone, and a loose vertex is as far as the farthest surface point."""
    V, F = grid(8)
    V2 = np.vstack([[[9.0, 9.0, 9.0]], V, [[7.0, 7.0, 7.0]]])
    D = geodesic_rows(V2, F + 1, np.array([1, 20]), method)
    D0 = geodesic_rows(V, F, np.array([0, 19]), method)
    assert np.allclose(D[:, 1:-1], D0)
    assert np.allclose(D[:, [0, -1]], D0.max(axis=1, keepdims=True))


def test_pairs_and_shape_selection(tmp_path):
    names = [f"tr_reg_{i:03d}" for i in range(100)]
    chosen = select_shapes(None, names)
    assert chosen == FAUST_TEST
    assert len(make_pairs(chosen, "190")) == 190
    assert len(make_pairs(chosen, "380")) == 380
    assert len(make_pairs(chosen, "400")) == 400
    assert make_pairs(chosen, "190")[0] == ("tr_reg_080", "tr_reg_081")
    assert select_shapes("10..12", names) == ["tr_reg_010", "tr_reg_011", "tr_reg_012"]
    assert select_shapes(None, ["b", "a"]) == ["a", "b"]
    f = tmp_path / "pairs.txt"
    f.write_text("a b\n# comment\nb__a\n")
    assert make_pairs(["a", "b"], str(f)) == [("a", "b"), ("b", "a")]
    with pytest.raises(ValueError):
        select_shapes("x,y", ["a"])


def _two_spheres():
    V, F = sphere(resolution=24)
    rng = np.random.default_rng(0)
    perm = rng.permutation(len(V))  # Y is X with its vertices shuffled
    inv = np.argsort(perm)
    VY, FY = V[perm], inv[F]
    K = np.arange(0, len(V), 3)
    gt_X, gt_Y = K, inv[K]  # template sample k sits at X vertex K[k]
    return (V, F), (VY, FY), gt_X, gt_Y, perm


def test_identity_map_scores_zero_and_a_wrong_map_does_not():
    X, Y, gt_X, gt_Y, perm = _two_spheres()
    meshes = {"X": X, "Y": Y}
    gt = {"X": gt_X, "Y": gt_Y}
    right = perm  # vertex i of Y is vertex perm[i] of X
    implied = ground_truth_map(gt_Y, gt_X, Y[0])
    assert np.array_equal(implied[gt_Y], gt_X)
    antipodal = np.argmax(-(X[0][perm] @ X[0].T), axis=1)  # the vertex of X opposite
    errors = score_pairs(meshes, gt, {("Y", "X"): right, ("X", "X"): np.arange(len(X[0]))},
                         "exact")
    assert errors[("Y", "X")]["err"].max() == 0
    assert errors[("X", "X")]["err"].max() == 0
    bad = score_pairs(meshes, gt, {("Y", "X"): antipodal}, "exact")
    # antipodes on the unit sphere are pi apart; sqrt(area) = sqrt(4 pi)
    assert np.median(bad[("Y", "X")]["err"]) == pytest.approx(np.pi / np.sqrt(4 * np.pi),
                                                              rel=0.05)
    assert summarize(bad, [("Y", "X")])["share_above_10"] == 1.0


def test_cumulative_curve_is_monotone_to_one():
    t, frac = cumulative_curve(np.array([0.0, 1.0, 2.0, 30.0]))
    assert frac[0] == 0.25 and frac[-1] == 0.75
    assert (np.diff(frac) >= 0).all()


def test_eval_faust_command_on_a_tiny_set(tmp_path):
    """Two shapes in the FAUST_r layout: perfect maps score 0, the report files exist."""
    from click.testing import CliRunner

    from gencorres.cli import cli
    from gencorres.io import write_map, write_off, write_vts

    X, Y, gt_X, gt_Y, perm = _two_spheres()
    data = tmp_path / "data"
    write_off(data / "off" / "a.off", *Y)
    write_off(data / "off" / "b.off", *X)
    write_vts(data / "corres" / "a.vts", gt_Y)
    write_vts(data / "corres" / "b.vts", gt_X)
    maps = tmp_path / "maps"
    write_map(maps / "a__b.txt", perm)
    res = CliRunner().invoke(cli, ["eval", "faust", str(data), "--maps", str(maps),
                                   "--geodesics", "exact"])
    assert res.exit_code == 0, res.output
    assert "pairs: 1 (unordered) over 2 shapes" in res.output
    report = json.loads((maps / "eval" / "report.json").read_text())
    assert report["mean_x100"] == 0.0 and report["pairs"] == 1
    assert (maps / "eval" / "curve.png").read_bytes()[:4] == b"\x89PNG"
    assert (maps / "eval" / "worst_pairs.png").read_bytes()[:4] == b"\x89PNG"
    assert (maps / "eval" / "pairs.csv").read_text().startswith("source,target")
    (maps / "a__b.txt").unlink()
    res = CliRunner().invoke(cli, ["eval", "faust", str(data), "--maps", str(maps)])
    assert res.exit_code == 1
    assert "a__b.txt" in str(res.exception)
    res = CliRunner().invoke(cli, ["eval", "faust", str(data), "--maps", str(maps),
                                   "--refine", "zoomout"])
    assert res.exit_code == 2 and "--refine applies to --model" in res.output


def test_zoomout_baseline_on_point_clouds_maps_a_cloud_onto_itself(synth_set):
    """`run_baselines.py --methods zoomout_poisson`: a cloud is meshed by Poisson, the map is
    made between the meshes and read back at the points; a cloud onto itself comes back as
    (nearly) the identity, through both lookups (points the Poisson mesh leaves off, a hand
    cut at the wrist, come back at the wrist: the mean stays under a mirror's 0.2)."""
    pytest.importorskip("pyFM")
    from benchmarks.baselines import zoomout_poisson
    from gencorres.io import read_shape

    V = read_shape(synth_set / "off" / "anny_000.off").V
    pred = zoomout_poisson(V, None, V, None)  # (n,)
    assert pred.shape == (len(V),) and pred.dtype == np.int64
    err = np.linalg.norm(V[pred] - V, axis=1) / np.ptp(V, axis=0).max()
    assert np.median(err) < 0.01 and err.mean() < 0.05, (np.median(err), err.mean())


def test_zoomout_baseline_leaves_vertices_in_no_face_out(synth_set):
    """A scan's holes keep their vertices (they index the truth) in no face; pyFM gives
    them no area and divides by it. The baseline leaves them out, as trimesh's loading
    would, and maps each by its nearest used vertex: the used ones still map onto
    themselves."""
    pytest.importorskip("pyFM")
    from benchmarks.baselines import zoomout
    from gencorres.io import read_shape

    s = read_shape(synth_set / "off" / "anny_000.off")
    V, F = s.V, s.F
    keep = np.ones(len(F), bool)
    keep[:50] = False  # a hole: its corners lose (some of) their faces
    loose = np.setdiff1d(np.arange(len(V)), np.unique(F[keep]))
    assert len(loose) > 0
    pred = zoomout(V, F[keep], V, F)
    assert pred.shape == (len(V),) and pred.min() >= 0 and pred.max() < len(V)
    err = np.linalg.norm(V[pred] - V, axis=1) / np.ptp(V, axis=0).max()
    assert np.median(err) < 0.01, np.median(err)
