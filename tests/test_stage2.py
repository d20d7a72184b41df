"""Stage II end to end on tiny data: outputs, valid maps, resume, the graph fallback."""

import json

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import sphere

from gencorres import config
from gencorres.cli import cli
from gencorres.io import read_map, read_shape, write_off


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    d = tmp_path_factory.mktemp("stage2")
    scans = d / "scans"
    V, F = sphere(resolution=16)
    for k, axes in enumerate([(1, 1, 1), (1.3, 1, 0.85), (0.85, 1.15, 1.25), (1.2, 0.8, 1)]):
        write_off(scans / f"e{k}.off", V * np.array(axes) * 30.0, F)
    run = d / "run"
    # the exact ground truth below is the inputs' own vertex order in their own frame;
    # the alignment would turn each ellipsoid by one of its symmetries (all equally good)
    (d / "keep.toml").write_text("[align]\nrotate = false\n")
    res = CliRunner().invoke(cli, ["-q", "implicit", str(scans), "--out", str(run),
                                   "--profile", "tiny", "--epochs", "8", "--config",
                                   str(d / "keep.toml")], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    return d


def _copy_run(trained, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(trained / "run", run)
    return run


def _two_shapes(trained, tmp_path, cfg):
    """A copy of the trained run with its template chosen: (run, template, A, B), A and B
    two inputs that are not the template."""
    from gencorres import stage2
    from gencorres.run import Run

    run = _copy_run(trained, tmp_path)
    stage2.choose_template(Run(run), cfg)
    template = json.loads((run / "stage2" / "template.json").read_text())["source"]
    A, B = [f"e{k}" for k in range(4) if f"e{k}" != template][:2]
    return run, template, A, B


def test_register_writes_valid_maps_and_resumes(trained, tmp_path):
    run = _copy_run(trained, tmp_path)
    res = CliRunner().invoke(cli, ["-q", "register", str(run), "--workers", "1", "--steps",
                                   "2"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    st = run / "stage2"
    tmpl = read_shape(st / "template.ply")
    report = json.loads((st / "report.json").read_text())
    assert report["total"] == 4
    # the ellipsoids share the sphere's vertex order, so vertex i of every input truly
    # corresponds to vertex i of the template's source input: the exact ground truth
    source = json.loads((st / "template.json").read_text())["source"]
    truth = read_shape(trained / "scans" / f"{source}.off").V  # template frame
    size = np.ptp(truth, axis=0).max()
    for k in range(4):
        shape = read_shape(trained / "scans" / f"e{k}.off")
        m = read_map(st / "maps" / f"e{k}.txt", len(shape.V), len(tmpl.V))
        fitted = read_shape(st / "shapes" / f"e{k}.ply")
        assert np.array_equal(fitted.F, tmpl.F)  # template topology
        err = np.linalg.norm(tmpl.V[m] - truth, axis=1) / size  # (n,)
        mirrored = np.linalg.norm(tmpl.V[m] - truth * [-1, 1, 1], axis=1) / size
        print(f"e{k} -> template {source}: mean error {err.mean():.4f} of the size, "
              f"90th percentile {np.quantile(err, 0.9):.4f} (mirror {mirrored.mean():.3f})")
        assert err.mean() < 0.05 and np.quantile(err, 0.9) < 0.15, (k, err.mean())
        # the fitted template lies on the input
        assert np.abs(np.linalg.norm(fitted.V / (np.ptp(shape.V, 0) / 2), axis=1) - 1).mean() \
            < 0.05
    # a rerun finds every fit done and redoes nothing
    before = {p.name: p.stat().st_mtime_ns for p in (st / "fits").iterdir()}
    res = CliRunner().invoke(cli, ["-q", "register", str(run), "--workers", "1"],
                             catch_exceptions=False)
    assert res.exit_code == 0
    assert before == {p.name: p.stat().st_mtime_ns for p in (st / "fits").iterdir()}


def test_a_broken_path_falls_back_to_the_graph(trained, tmp_path, monkeypatch):
    from gencorres import stage2
    from gencorres.run import Run

    run = _copy_run(trained, tmp_path)
    # the path alone: another hypothesis that fits well would make the fallback needless
    cfg = dict(config.resolve("quick")["stage2"], steps=2, direct=False, hypotheses="off")
    stage2.choose_template(Run(run), cfg)
    template = json.loads((run / "stage2" / "template.json").read_text())["source"]
    victim = next(f"e{k}" for k in range(4) if f"e{k}" != template)
    real = stage2._fit_job

    def fit_with_a_hole(name, parent, cfg):
        if name == victim and parent is None:  # the direct path cannot be decoded
            with monkeypatch.context() as m:
                m.setattr(stage2, "decode_points", lambda *a, **k: None)
                return real(name, parent, cfg)
        return real(name, parent, cfg)

    monkeypatch.setattr(stage2, "_fit_job", fit_with_a_hole)
    report = stage2.register(Run(run), cfg, workers=1)
    assert report["fallback_tried"] >= 1
    assert report["shapes"][victim]["route"].startswith("graph via ")
    assert report["shapes"][victim]["missing"] == 0
    # every refit is kept as it ends: a resumed run (here: the victim's fit lost) reads them
    # back instead of fitting again, and keeps the same one
    refits = sorted((run / "stage2" / "fallback").glob(f"{victim}__*.npz"))
    assert len(refits) >= 1
    with np.load(run / "stage2" / "fits" / f"{victim}.npz") as f:
        X = f["X"].copy()
    (run / "stage2" / "fits" / f"{victim}.npz").unlink()
    (run / "stage2" / "report.json").unlink()

    def no_refit(name, parent, cfg):
        assert parent is None, "a kept refit was fitted again"
        return fit_with_a_hole(name, parent, cfg)

    monkeypatch.setattr(stage2, "_fit_job", no_refit)
    again = stage2.register(Run(run), cfg, workers=1)
    assert again["shapes"][victim]["route"] == report["shapes"][victim]["route"]
    with np.load(run / "stage2" / "fits" / f"{victim}.npz") as f:
        assert np.array_equal(f["X"], X)


def test_a_later_fallback_round_chains_through_a_refitted_neighbour(trained, tmp_path,
                                                                     monkeypatch):
    """Two fits fail: A from the template, B from anything but A. Round 1 refits A from the
    passed shapes (it passes) and B from the same (it fails again); round 2 refits B from A,
    the path template -> ... -> A -> B. With one round B stays failed and is named."""
    from gencorres import stage2
    from gencorres.run import Run

    cfg = dict(config.resolve("quick")["stage2"], steps=2, direct=False, hypotheses="off")
    run, template, A, B = _two_shapes(trained, tmp_path, cfg)
    real = stage2._fit_job
    parents = []

    def fit_with_holes(name, parent, cfg):
        parents.append((name, parent))
        if (name == A and parent is None) or (name == B and parent != A):
            with monkeypatch.context() as m:  # this path cannot be decoded
                m.setattr(stage2, "decode_points", lambda *a, **k: None)
                return real(name, parent, cfg)
        return real(name, parent, cfg)

    monkeypatch.setattr(stage2, "_fit_job", fit_with_holes)
    report = stage2.register(Run(run), dict(cfg, fallback_rounds=2), workers=1)
    assert report["fallback_tried"] == 2 and report["fallback_rounds"] == 2
    assert report["shapes"][A]["route"].startswith("graph via ")
    assert report["shapes"][B]["route"] == f"graph via {A}" and report["shapes"][B]["passed"]
    first_refit_of_A = min(i for i, (n, p) in enumerate(parents) if n == A and p)
    assert (B, A) in parents and parents.index((B, A)) > first_refit_of_A
    one = _copy_run(trained, tmp_path / "one")
    stage2.choose_template(Run(one), cfg)
    report = stage2.register(Run(one), dict(cfg, fallback_rounds=1), workers=1)
    assert report["fallback_rounds"] == 1 and not report["shapes"][B]["passed"]
    assert B in report["failed"]


def test_a_passed_fit_is_replaced_by_a_neighbours_refit_only_where_it_scores_lower(
        trained, tmp_path, monkeypatch):
    """[stage2] neighbour_refits: every passed fit is refitted from its nearest passed
    shape's first-pass fit. Where the first-pass fit scores worse (here: A's, its score
    made 10x worse) the refit replaces it; where the refit scores worse (B's refits) the
    first pass stays. A resumed run fits nothing again and keeps the same fits."""
    from gencorres import stage2
    from gencorres.run import Run

    cfg = dict(config.resolve("quick")["stage2"], steps=2, direct=False, hypotheses="off",
               neighbour_refits=1)
    run, template, A, B = _two_shapes(trained, tmp_path, cfg)
    real = stage2._fit_job
    calls = []

    def worse(r):
        return dict(r, scores={k: 10 * v for k, v in r["scores"].items()})

    def fit(name, parent, cfg):
        calls.append((name, parent))
        r = real(name, parent, cfg)
        if (name == A and parent is None) or (name == B and parent is not None):
            return worse(r)
        return r

    monkeypatch.setattr(stage2, "_fit_job", fit)
    report = stage2.register(Run(run), cfg, workers=1)
    shapes = report["shapes"]
    assert all(s["passed"] for s in shapes.values()), report["failed"]
    refits = [(n, p) for n, p in calls if p is not None]
    # each non-template shape once, from a passed shape that is neither itself nor the
    # template (whose fit is the first pass's own start)
    assert sorted(n for n, _ in refits) == sorted(n for n in shapes if n != template)
    assert all(p not in (n, template) for n, p in refits)
    assert shapes[A]["route"] == f"refit from {dict(refits)[A]}"
    assert shapes[B]["route"] == "from template"
    with np.load(run / "stage2" / "fits" / f"{A}.npz") as f:
        X = f["X"].copy()
    (run / "stage2" / "report.json").unlink()

    def none(name, parent, cfg):
        raise AssertionError(f"{name} from {parent} was fitted again")

    monkeypatch.setattr(stage2, "_fit_job", none)
    again = stage2.register(Run(run), cfg, workers=1)
    assert {n: s["route"] for n, s in again["shapes"].items()} == \
        {n: s["route"] for n, s in shapes.items()}
    with np.load(run / "stage2" / "fits" / f"{A}.npz") as f:
        assert np.array_equal(f["X"], X)


def test_a_shape_named_after_its_neighbour_refit_is_no_parent_of_the_fallback(
        trained, tmp_path, monkeypatch):
    """A fails the first pass; B passes it, then its refit from a neighbour scores half as
    much but is ambiguous and replaces it (outscored_by's second rule): B is named, and
    A's fallback is refitted from the shapes that still pass, never from B."""
    from gencorres import stage2
    from gencorres.run import Run

    cfg = dict(config.resolve("quick")["stage2"], steps=2, direct=False, hypotheses="off",
               neighbour_refits=1)
    run, template, A, B = _two_shapes(trained, tmp_path, cfg)
    real = stage2._fit_job
    calls = []

    def fit(name, parent, cfg):
        calls.append((name, parent))
        if name == A and parent is None:  # the direct path cannot be decoded
            with monkeypatch.context() as m:
                m.setattr(stage2, "decode_points", lambda *a, **k: None)
                return real(name, parent, cfg)
        r = real(name, parent, cfg)
        if name == B and parent is not None:  # in doubt: a rival within 2 %, far away
            return dict(r, scores={k: 0.5 * v for k, v in r["scores"].items()},
                        rivals=[{"hypothesis": "direct", "margin": 0.02, "apart": 0.5}])
        return r

    monkeypatch.setattr(stage2, "_fit_job", fit)
    report = stage2.register(Run(run), cfg, workers=1)
    shapes = report["shapes"]
    assert shapes[B]["route"].startswith("refit from ") and not shapes[B]["passed"]
    assert B in report["failed"] and report["failed"][B][0].startswith("ambiguous")
    fallback = [p for n, p in calls if n == A and p is not None]
    assert fallback and B not in fallback, fallback
    assert (B, None) in calls and sum(n == B for n, _ in calls) == 2  # no fallback for B


def test_a_refit_replaces_a_passed_fit_by_passing_lower_or_by_scoring_much_lower_in_doubt():
    """outscored_by: a refit that passes and scores lower wins; where none passes, one
    whose only failure is ambiguity wins only by more than the margin, and one that fails
    otherwise (residual, geodesic...) never does."""
    from gencorres.stage2 import outscored_by

    def fit(score, *fails):
        return {"hypothesis": "path", "scores": {"path": score}, "fails": list(fails)}

    kept = fit(1.70)
    fails = lambda r: r["fails"]  # noqa: E731
    amb = "ambiguous: direct scores within 6 % of it but lies 0.05 sqrt(area) away"
    a, b = fit(1.60), fit(1.50)
    assert outscored_by(kept, [a, b, fit(1.30, amb)], fails, 0.10) is b  # passing first
    assert outscored_by(kept, [fit(1.80)], fails, 0.10) is None  # scores higher
    c = fit(1.39, amb)
    assert outscored_by(kept, [fit(1.65, amb), c], fails, 0.10) is c  # 18 % lower
    assert outscored_by(kept, [fit(1.60, amb)], fails, 0.10) is None  # 6 % lower: no
    assert outscored_by(kept, [fit(1.20, "residual 1.30 > 1.0 edge lengths")], fails,
                        0.10) is None
    assert outscored_by(kept, [fit(1.20, amb, "geodesic distortion 0.2 > 0.15")], fails,
                        0.10) is None


def test_a_passed_fit_is_refitted_from_its_nearest_passed_codes_but_the_template():
    from gencorres.stage2 import neighbour_parents

    names = ["t", "a", "b", "c", "d"]
    mu = np.array([[0.9], [1.0], [1.2], [3.0], [0.0]])  # (S, d) latent codes
    passed = {n: n != "b" for n in names}
    assert neighbour_parents(names, mu, passed, "a", 2, "t") == ["d", "c"]
    assert neighbour_parents(names, mu, passed, "a", 1, "t") == ["d"]
    assert neighbour_parents(names, mu, passed, "c", 5, "t") == ["a", "d"]
    assert neighbour_parents(names, mu, passed, "a", 0, "t") == []


def test_every_fit_says_which_hypothesis_won_and_failures_are_named(trained, tmp_path):
    from gencorres import stage2
    from gencorres.run import Run

    run = _copy_run(trained, tmp_path)
    cfg = dict(config.resolve("quick")["stage2"], steps=2, hypotheses="always")
    report = stage2.register(Run(run), cfg, workers=1)
    template = json.loads((run / "stage2" / "template.json").read_text())["source"]
    info = Run(run).inputs()
    turned = "frames" in info and info.get("align", {}).get("rotate", False)
    margin = cfg["turn_margin"] if turned else 0.0
    for name, s in report["shapes"].items():
        if name == template:
            assert s["hypothesis"] == "template" and s["passed"]
            continue
        # the path, the direct fit, two rigid restarts and (where the map from scratch keeps
        # orientation) the spectral start were all tried and scored
        tried = {"path", "direct", "turn1", "turn2"}
        assert tried <= set(s["scores"]) <= tried | {"spectral"}, s["scores"]
        # the lowest score, where a rigid restart must win by the turn margin (in a run
        # that turned its shapes onto one reference; by nothing otherwise)
        # (scores as reported, to 5 digits: an ellipsoid's two turns can tie)
        assert s["scores"][s["hypothesis"]] == s["scores"][stage2.pick(s["scores"], margin)]
        assert s["geodesic"] >= 0 and s["passed"] == (not s["failures"])
    assert sum(report["hypotheses_kept"].values()) == 4
    assert set(report["failed"]) == {n for n, s in report["shapes"].items() if not s["passed"]}
    # a stricter test fails every fit but the template's, and says why in words
    strict = dict(cfg, max_geodesic=1e-9)
    import shutil

    shutil.rmtree(run / "stage2" / "fits")
    (run / "stage2" / "report.json").unlink()
    report = stage2.register(Run(run), dict(strict, hypotheses="off"), workers=1)
    assert set(report["failed"]) == set(report["shapes"]) - {template}
    assert all("geodesic distortion" in " ".join(w) for w in report["failed"].values())
    assert Run(run).failed() == report["failed"]


def test_a_point_cloud_gets_every_hypothesis_and_a_valid_fit(trained, tmp_path):
    """A point-cloud target (no faces): geodesics on its kNN graph score the hypotheses,
    and the spectral start goes through a Poisson mesh of its points."""
    from gencorres import stage2
    from gencorres.run import Run
    from gencorres.stage1 import encode_points, load_model

    run = _copy_run(trained, tmp_path)
    cfg = dict(config.resolve("quick")["stage2"], steps=2, hypotheses="always", grid=32,
               path_faces=3000, spectral_points="least_distorted")
    stage2.choose_template(Run(run), cfg)
    model, names, mu, c1, dev = load_model(Run(run), "cpu")
    with np.load(run / "stage2" / "template.npz") as t:
        V, F, z_t = t["V"], t["F"], t["z"]
    norm = Run(run).normalization()
    P = norm.to_unit(read_shape(trained / "scans" / "e2.off").V)
    from gencorres.io import estimate_normals

    N = estimate_normals(P)
    z = encode_points(model, P, c1["enc_points"], dev)
    res, missing, info = stage2.carry(model, dev, V, F, V, z_t, z, (P, N), cfg, None)
    assert {"path", "direct", "turn1", "turn2"} <= set(info["scores"])
    assert info["hypothesis"] == stage2.pick(info["scores"], cfg["turn_margin"])
    via = info["spectral_via"]  # which of the cloud's maps started "spectral", if any
    assert ("spectral" in info["scores"]) == (via is not None and via["kept"] is not None)
    if "spectral" in info["scores"]:
        assert via["kept"] in via["distortion"] and via["kept"].split("+")[0] in (
            "poisson", "generator")
    assert res.V.shape == V.shape and np.isfinite(res.V).all()
    assert all(np.isfinite(g) and g >= 0 for g in info["geodesics"].values())


def test_a_point_cloud_template_is_a_poisson_mesh_oriented_by_the_generator():
    """An ellipsoid's points whose estimated normals flipped on half of it, and a coarse
    "generator surface" of it: the template is a single closed surface on the points (not
    the coarse one), with outward normals everywhere."""
    from gencorres.geometry.mesh import components, vertex_normals
    from gencorres.geometry.nearest import Nearest
    from gencorres.stage2 import points_template

    axes = np.array([1.0, 0.6, 0.4]) * 0.8
    V, F = sphere(resolution=60)
    P = V * axes
    N = vertex_normals(P, F)
    N_flip = np.where((P[:, 0] > 0)[:, None], -N, N)
    VD, FD = sphere(resolution=8)
    VD = VD * axes * 1.03  # coarse and a little off: only its orientation is used
    VT, FT = points_template(P, N_flip, VD, FD)
    assert components(len(VT), FT).max() == 0
    d_tp = Nearest(P)(VT)[1]
    assert np.median(d_tp) < 0.01 and np.median(Nearest(VD)(VT)[1]) > 2 * np.median(d_tp)
    c = VT - VT.mean(0)
    assert (np.einsum("ij,ij->i", vertex_normals(VT, FT), c) > 0).mean() > 0.95


def test_a_point_cloud_template_keeps_right_normals_a_wrong_generator_would_turn():
    """The other way round: the points' own normals are right and the "generator surface"
    is inside out on half of it (as a generator trained on sparse clouds can be wrong in
    places). Turning the normals toward it would grow a sheet of surface off the points;
    the Poisson mesh that stays on them is kept."""
    from gencorres.geometry.mesh import surface_area, vertex_normals
    from gencorres.geometry.nearest import Nearest
    from gencorres.models.meshing import off_points, poisson
    from gencorres.stage2 import points_template

    axes = np.array([1.0, 0.6, 0.4]) * 0.8
    V, F = sphere(resolution=60)
    P = V * axes
    N = vertex_normals(P, F)
    VD, FD = sphere(resolution=8)
    VD = VD * axes * 1.03
    FD = np.where((VD[FD].mean(1)[:, 0] > 0)[:, None], FD[:, ::-1], FD)  # half inside out
    VT, FT = points_template(P, N, VD, FD)
    assert np.median(Nearest(P)(VT)[1]) < 0.01
    assert abs(surface_area(VT, FT) / surface_area(P, F) - 1.0) < 0.1
    # the mesh through the turned normals strays from the points: off_points sees it
    turned = np.where((P[:, 0] > 0)[:, None], -N, N)
    bad = poisson(P, turned)
    assert bad is None or off_points(bad, P) > 2 * off_points((VT, FT), P)


def test_handles_and_holes_count_what_a_template_should_not_have():
    from gencorres.geometry.mesh import handles_and_holes

    V, F = sphere(resolution=16)
    assert handles_and_holes(V, F) == (0, 0)
    assert handles_and_holes(V, F[~(F == 0).any(axis=1)]) == (0, 1)  # a fan removed: a hole
    # a torus: one handle
    u, v = np.meshgrid(np.arange(24) * 2 * np.pi / 24, np.arange(12) * 2 * np.pi / 12,
                       indexing="ij")
    T = np.stack([(2 + np.cos(v)) * np.cos(u), (2 + np.cos(v)) * np.sin(u), np.sin(v)],
                 -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(24), np.arange(12), indexing="ij")
    a, b = i * 12 + j, ((i + 1) % 24) * 12 + j
    c, d = ((i + 1) % 24) * 12 + (j + 1) % 12, i * 12 + (j + 1) % 12
    FT = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                         np.stack([a, c, d], -1).reshape(-1, 3)])
    assert handles_and_holes(T, FT) == (1, 0)


def test_the_template_is_the_cleanest_surface_near_the_medoid(trained, tmp_path):
    """The medoid's scan with a hole, taken as it is (``template_holes = "keep"``), loses
    the template to a clean neighbour, and template.json says why; closed (the default) it
    stays the template, without the hole."""
    from gencorres import stage2
    from gencorres.run import Run

    run = _copy_run(trained, tmp_path)
    cfg = dict(config.resolve("quick")["stage2"])
    stage2.choose_template(Run(run), cfg)
    medoid = json.loads((run / "stage2" / "template.json").read_text())["source"]
    info = json.loads((run / "inputs.json").read_text())
    entry = next(e for e in info["shapes"] if e["name"] == medoid)
    shape = read_shape(entry["source"])
    holed = tmp_path / f"{medoid}.off"
    write_off(holed, shape.V, shape.F[~(shape.F == 0).any(axis=1)])  # a hole at vertex 0
    entry["source"] = str(holed)
    (run / "inputs.json").write_text(json.dumps(info))
    stage2.choose_template(Run(run), cfg)  # closed
    chosen = json.loads((run / "stage2" / "template.json").read_text())
    assert chosen["source"] == medoid and chosen["candidates"][0]["handles_and_holes"] == [0, 0]
    cfg["template_holes"] = "keep"
    stage2.choose_template(Run(run), cfg)
    chosen = json.loads((run / "stage2" / "template.json").read_text())
    assert chosen["source"] != medoid
    first, kept = chosen["candidates"][0], chosen["candidates"][-1]
    assert first["name"] == medoid and first["handles_and_holes"][1] >= 1
    assert kept["name"] == chosen["source"] and kept["handles_and_holes"] == [0, 0]
    # one candidate only: the medoid, holes and all
    stage2.choose_template(Run(run), dict(cfg, template_candidates=1))
    assert json.loads((run / "stage2" / "template.json").read_text())["source"] == medoid


def test_a_cloud_whose_poisson_mesh_cuts_a_limb_off_is_no_template(trained, tmp_path,
                                                                   monkeypatch, caplog):
    """Point-cloud candidates (scripted ``_candidate``: the inputs' own meshes with the
    share of points each leaves off and its handles). By default the nearest without
    handles is the template, cut or not, and a warning names a cut one. With
    ``template_whole``, a cut one loses to a whole one with a handle, even past the first
    candidates (the search goes on while the best is cut, up to CLOUD_SEARCH x
    template_candidates, and stops at a whole clean one); where every one is cut, the
    choice without it stands (the nearest clean one, not the least cut farther off),
    named."""
    import logging

    from gencorres import stage2
    from gencorres.run import Run

    run = _copy_run(trained, tmp_path)
    cfg = dict(config.resolve("quick")["stage2"], template_candidates=1, template_whole=True)
    info = json.loads((run / "inputs.json").read_text())
    for e in info["shapes"]:
        e.pop("faces", None)  # clouds, as far as the choice goes
    (run / "inputs.json").write_text(json.dumps(info))
    real = stage2._candidate

    def scripted(left_of, handles_of):
        def candidate(entry, *args):
            mesh, _, _ = real(entry, *args)
            return mesh, (handles_of.get(entry["name"], 0), 0), left_of[entry["name"]]
        return candidate

    def choose(left_of, handles_of, n):
        monkeypatch.setattr(stage2, "_candidate", scripted(left_of, handles_of))
        stage2.choose_template(Run(run), dict(cfg, template_candidates=n))
        return json.loads((run / "stage2" / "template.json").read_text())

    caplog.set_level(logging.WARNING, logger="gencorres")
    names = [e["name"] for e in info["shapes"]]
    # every candidate cut, the third nearest least: all are looked at, and the nearest is
    # the template as without template_whole (a less cut one farther off measured worse),
    # named; the nearest with a handle: the nearest clean one
    chosen = choose(dict.fromkeys(names, 0.25), {}, 4)
    order = [c["name"] for c in chosen["candidates"]]  # nearest the medoid first
    assert sorted(order) == sorted(names) and all("left_off" in c for c in chosen["candidates"])
    caplog.clear()
    chosen = choose(dict.fromkeys(names, 0.25) | {order[2]: 0.12}, {}, 4)
    assert chosen["source"] == order[0] and len(chosen["candidates"]) == 4
    assert any(order[0] in r.getMessage() and "25 %" in r.getMessage()
               for r in caplog.records), [r.getMessage() for r in caplog.records]
    chosen = choose(dict.fromkeys(names, 0.25) | {order[2]: 0.12}, {order[0]: 1}, 4)
    assert chosen["source"] == order[1]
    # the nearest cut, the next less so, the third whole with a handle, the fourth whole
    # and clean but past the search (3 x 1 candidates): the third
    caplog.clear()
    chosen = choose({order[0]: 0.30, order[1]: 0.10, order[2]: 0.0, order[3]: 0.0},
                    {order[2]: 1}, 1)
    assert chosen["source"] == order[2]
    assert [c["name"] for c in chosen["candidates"]] == order[:3]
    assert not any("leaves" in r.getMessage() for r in caplog.records)
    # the nearest whole: the only candidate looked at
    chosen = choose({order[0]: 0.0, order[1]: 0.30, order[2]: 0.0, order[3]: 0.0}, {}, 1)
    assert chosen["source"] == order[0] and len(chosen["candidates"]) == 1
    # the default: handles and holes alone decide, the nearest clean one is kept though cut
    cfg["template_whole"] = False
    caplog.clear()
    chosen = choose({order[0]: 0.30, order[1]: 0.0, order[2]: 0.0, order[3]: 0.0}, {}, 4)
    assert chosen["source"] == order[0] and len(chosen["candidates"]) == 1
    assert chosen["candidates"][0]["left_off"] == 0.3
    assert any(order[0] in r.getMessage() and "30 %" in r.getMessage()
               for r in caplog.records), [r.getMessage() for r in caplog.records]


def test_a_rigid_restart_must_win_by_the_margin():
    from gencorres.stage2 import pick

    close = {"path": 1.569, "direct": 1.793, "turn1": 1.613, "turn2": 1.564}
    assert pick(close, 0.0) == "turn2"
    assert pick(close, 0.05) == "path"  # 0.3 % better is no reason to turn the body
    assert pick({"path": 2.0, "direct": 1.9, "turn1": 1.5}, 0.05) == "turn1"
    assert pick({"turn1": 1.0, "turn2": 0.9}, 0.05) == "turn2"  # nothing else to keep


def test_a_failed_refit_replaces_a_failed_fit_only_with_a_lower_score_and_no_turn():
    """The fallback's rule: a refit that passes always replaces the kept fit; one that
    fails only with a lower score, and never as a rigid restart (the inputs are turned
    onto one reference: a failed turn is no evidence that they were turned wrong)."""
    from gencorres.stage2 import replaces

    old = {"hypothesis": "path", "scores": {"path": 1.82, "turn2": 2.07}, "missing": 0}
    turned = {"hypothesis": "turn2", "scores": {"path": 1.9, "turn2": 1.65}}
    direct = {"hypothesis": "direct", "scores": {"direct": 1.7}}
    assert replaces(turned, old, r_failed=False) and replaces(direct, old, r_failed=False)
    assert not replaces(turned, old, r_failed=True)  # lower score, but a failed turn
    assert replaces(direct, old, r_failed=True)  # lower score, no turn
    assert not replaces({"hypothesis": "path", "scores": {"path": 1.9}}, old, r_failed=True)
    assert replaces(turned, dict(old, missing=3), r_failed=True)  # the old one had holes


def test_a_failed_fit_is_refitted_from_its_path_and_its_nearest_passed_codes():
    from gencorres.stage2 import fallback_parents

    names = ["a", "b", "c", "d", "e"]
    mu = np.array([[0.0], [1.0], [1.2], [3.0], [5.0]])  # (S, d) latent codes
    stats = {n: {"passed": n not in ("a", "c")} for n in names}
    # the shortest path template -> d -> a: d first, then the nearest passed codes to a
    assert fallback_parents(names, mu, stats, "a", [0, 4, 1], 3) == ["d", "b", "e"]
    assert fallback_parents(names, mu, stats, "a", [0, 4, 1], 1) == ["d"]
    # no path through other inputs: the nearest passed codes only, never a failed one
    assert fallback_parents(names, mu, stats, "c", [0, 3], 2) == ["b", "d"]


def test_a_fit_the_score_cannot_tell_from_a_different_one_is_ambiguous():
    """stage2.rivals and Quality.failures: a rival hypothesis within the margin that lies
    far from the kept fit fails it; one that lies on it (the same fit reached another
    way), or scores clearly worse, does not; a rigid restart counts with the turn margin."""
    from gencorres.registration.arap import ArapResult
    from gencorres.registration.guided import Quality
    from gencorres.stage2 import rivals

    V = np.random.default_rng(0).normal(size=(200, 3))

    def fit(shift):
        return ArapResult(V + shift, 0.0, 1.0, 0.0)

    fits = {"spectral": fit(0.0), "path": fit(0.01), "direct": fit(0.5), "turn1": fit(0.5)}
    scores = {"spectral": 1.00, "path": 1.02, "direct": 1.50, "turn1": 1.04}
    quality = Quality()
    ok = ArapResult(V, 0.0, 1.0, 0.0)
    found = {c["hypothesis"]: c for c in rivals(fits, scores, "spectral", 1.0, 0.05)}
    assert found["path"]["margin"] == 0.02 and found["path"]["apart"] < 0.05
    assert found["turn1"]["margin"] == round(1.04 / 0.95 - 1.0, 4)  # 9.5 %: within 10 %
    assert quality.failures(ok, 1.0, 0.0, list(found.values())) == [
        "ambiguous: turn1 scores within 9 % of it but lies 0.87 sqrt(area) away"]
    # the turn a little further off, or no turn margin given to it: not ambiguous / ambiguous
    scores["turn1"] = 1.06
    assert quality.failures(ok, 1.0, 0.0, rivals(fits, scores, "spectral", 1.0, 0.05)) == []
    scores["direct"] = 1.05  # a fit far away, 5 % worse
    assert quality.failures(ok, 1.0, 0.0, rivals(fits, scores, "spectral", 1.0, 0.05))[0] \
        .startswith("ambiguous: direct")


def test_a_rival_that_lies_far_needs_a_large_margin_and_a_turn_does_not_count():
    """Quality.failures' second rule: a rival that is no rigid restart, scoring within 50 %
    of the kept fit but lying farther than 0.15 sqrt(area) from it, makes the fit
    ambiguous; a rigid restart (always far) does not, nor a rival near the fit."""
    from gencorres.registration.arap import ArapResult
    from gencorres.registration.guided import Quality

    ok = ArapResult(np.zeros((10, 3)), 0.0, 1.0, 0.0)
    quality = Quality()

    def rival(h, margin, apart):
        return [{"hypothesis": h, "margin": margin, "apart": apart}]

    assert quality.failures(ok, 1.0, 0.0, rival("direct", 0.39, 0.20)) == [
        "ambiguous: direct scores within 39 % of it but lies 0.20 sqrt(area) away"]
    assert quality.failures(ok, 1.0, 0.0, rival("turn1", 0.39, 0.60)) == []
    assert quality.failures(ok, 1.0, 0.0, rival("direct", 0.39, 0.10)) == []
    assert quality.failures(ok, 1.0, 0.0, rival("direct", 0.55, 0.20)) == []
    loose = Quality(far_margin=0.6)
    assert loose.failures(ok, 1.0, 0.0, rival("direct", 0.55, 0.20))


def test_a_fit_that_both_other_starts_put_elsewhere_is_outvoted():
    """Quality.failures' third rule: two rivals that are no rigid restart, each scoring
    less than twice the kept fit and both lying farther than 0.15 sqrt(area) from it,
    make it ambiguous (hard12's merged-limb body anny_010: spectral kept, path and direct
    at margins 0.505 and 0.515, 0.22 and 0.23 away, wrong in all its pairs); one such
    rival alone does not (right cloud fits with only a spectral rival at 0.505), nor two
    turns, nor two that score more than twice the kept fit."""
    from gencorres.registration.arap import ArapResult
    from gencorres.registration.guided import Quality

    ok = ArapResult(np.zeros((10, 3)), 0.0, 1.0, 0.0)
    quality = Quality.from_config(config.resolve("quick")["stage2"])

    def r(h, margin, apart):
        return {"hypothesis": h, "margin": margin, "apart": apart}

    merged_010 = [r("path", 0.5049, 0.2204), r("direct", 0.5145, 0.2315),
                  r("turn1", 0.5904, 0.1497), r("turn2", 1.1797, 0.5606)]
    assert quality.failures(ok, 1.0, 0.0, merged_010) == [
        "ambiguous: path (50 % worse, 0.22 sqrt(area) away) and direct (51 % worse, 0.23 "
        "sqrt(area) away) agree it lies elsewhere"]
    one = [r("spectral", 0.5054, 0.1668), r("direct", 0.2779, 0.041), r("turn2", 0.61, 0.58)]
    assert quality.failures(ok, 1.0, 0.0, one) == []
    assert quality.failures(ok, 1.0, 0.0, [r("turn1", 0.6, 0.3), r("turn2", 0.7, 0.4)]) == []
    assert quality.failures(ok, 1.0, 0.0, [r("path", 1.2, 0.3), r("direct", 1.5, 0.4)]) == []
    assert quality.failures(ok, 1.0, 0.0, [r("path", 0.6, 0.3), r("direct", 0.7, 0.1)]) == []


def test_the_geodesic_test_holds_point_clouds_to_their_own_limit():
    from gencorres.registration.arap import ArapResult
    from gencorres.registration.guided import Quality

    ok = ArapResult(np.zeros((4, 3)), 0.0, 1.0, 0.0)
    quality = Quality.from_config(config.resolve("quick")["stage2"])
    assert quality.failures(ok, 1.0, 0.2) == ["geodesic distortion 0.200 > 0.1"]
    # a cloud: its own, higher limit (kNN-graph geodesics), unless held to the meshes'
    assert quality.failures(ok, 1.0, 0.12, points=True) == []
    assert quality.failures(ok, 1.0, 0.17, points=True) == ["geodesic distortion 0.170 > 0.15"]
    strict = Quality.from_config(dict(config.resolve("quick")["stage2"],
                                      geodesic_on_points=True))
    assert strict.failures(ok, 1.0, 0.2, points=True) == ["geodesic distortion 0.200 > 0.1"]


def test_a_cloud_s_spectral_start_is_the_least_distorted_of_its_maps():
    """Stage II's spectral start on a point cloud maps the template from scratch onto two
    meshes of the cloud (its Poisson mesh, the generator's surface), each map also refined
    in the cloud's own basis, and keeps the least distorted on the points. Here the cloud
    is a body's moved, renumbered vertices, whose Poisson mesh (fingers fused) misleads
    the map from scratch, and the "generator's surface" is exact: the start must be the
    truth, not the mirror image, not the Poisson mesh's map, nor one refined by ZoomOut
    (whose cloud Laplacian moves even a perfect map by 2-3 % of the height)."""
    pytest.importorskip("anny")
    import fast_simplification as fs

    from gencorres.geometry.mesh import surface_area
    from gencorres.stage2 import cloud_spectral_start
    from gencorres.synth import BodyModel

    body = BodyModel(n_samples=10)
    V, F = fs.simplify(body.V_rest.astype(np.float32), body.F.astype(np.int32),
                       target_count=4000)
    V, F = V.astype(np.float64), F.astype(np.int64)
    V /= np.ptp(V[:, 2])  # height 1
    rng = np.random.default_rng(0)
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    Q *= np.sign(np.linalg.det(Q))  # a rotation, no reflection
    perm = rng.permutation(len(V))
    P = np.empty_like(V)
    P[perm] = V @ Q.T  # (n, 3): P[perm[i]] = the image of V[i]
    X0, info = cloud_spectral_start(V, F, P, None, (P, perm[F]), surface_area(V, F), k=60,
                                    explain=True)
    err = np.linalg.norm(X0 - P[perm], axis=1).mean()
    mirror = np.argmin(np.linalg.norm(V[:, None] * [-1, 1, 1] - V[None], axis=2), axis=1)
    err_mirror = np.linalg.norm(X0 - P[perm[mirror]], axis=1).mean()
    print(f"spectral start on the cloud: mean error {err:.4f} of the height (against the "
          f"mirror map {err_mirror:.4f}); {info}")
    assert err < 0.005 and err_mirror > 0.05
    assert info["kept"] == "generator" and len(info["distortion"]) == 4
    # no surface to map onto: no start rather than a guess
    assert cloud_spectral_start(V, F, P, None, None, surface_area(V, F), k=60) is None
    from gencorres.errors import GencorresError
    from gencorres.stage2 import spectral_points

    assert spectral_points({}) == "poisson"  # the default (docs/benchmarks.md)
    with pytest.raises(GencorresError, match="spectral_points = 'four'.*least_distorted"):
        spectral_points({"spectral_points": "four"})


def test_a_scan_with_holes_as_template_candidate_is_closed(tmp_path):
    """A template candidate that is a scan with holes (``[stage2] template_holes =
    "close"``, the default) is the watertight surface through it, so that no fit inherits
    its holes; "keep" takes the scan as it is; anything else is refused by name."""
    from gencorres.io import Normalization
    from gencorres.stage2 import _candidate

    V, F = sphere(1.0, 30)
    c = V[F].mean(1)
    path = tmp_path / "holed.off"
    write_off(path, V, F[(c[:, 2] < 0.85) & (c[:, 0] < 0.9)])
    entry = {"source": str(path), "name": "holed"}
    norm = Normalization(np.zeros(3), 1.0)
    cfg = config.resolve("tiny")["stage2"]
    mesh, defects, left = _candidate(entry, None, np.zeros(4), {}, cfg, norm, "cpu")
    assert defects == (0, 0) and len(mesh[0]) != len(V) and left == 0.0
    _, defects, _ = _candidate(entry, None, np.zeros(4), {},
                               {**cfg, "template_holes": "keep"}, norm, "cpu")
    assert defects == (0, 2)
    with pytest.raises(Exception, match="template_holes = 'fill'"):
        _candidate(entry, None, np.zeros(4), {}, {**cfg, "template_holes": "fill"}, norm,
                   "cpu")


def test_a_refit_s_spectral_start_goes_through_its_parent_s_surface():
    """Known answer: the parent is an asymmetric blob with the template fitted exactly onto
    it (its own vertices), the target a moved, renumbered copy (an exact isometry): the
    template lands on its true places through the parent's map from scratch."""
    from test_spectral import blob, moved_copy

    from gencorres.geometry.mesh import surface_area
    from gencorres.stage2 import spectral_start_via

    Q, QF = blob(16)
    P, PF, perm = moved_copy(Q, QF)
    X0 = spectral_start_via(Q, QF, Q.copy(), P, PF, k=40)
    err = np.linalg.norm(X0 - P[perm], axis=1)  # (n,) from each vertex's true place
    assert np.median(err) < 1e-9 and err.mean() < 0.02 * np.sqrt(surface_area(P, PF))
