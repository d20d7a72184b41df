"""The whole pipeline on six synthetic humans with the tiny profile: fit (and its skipping),
match between run shapes and between new files, eval against the ground truth, and the
maps beating the rigid baseline on the same pairs."""

import json
import re
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from gencorres.cli import cli
from gencorres.io import read_map, read_shape, write_off

# one process builds the fitted run (`-n 2 --dist loadgroup`, setup.cfg): the module's
# tests share it, and a second process would fit it again (3 minutes)
pytestmark = pytest.mark.xdist_group("fitted")


def invoke(*args):
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def fitted(synth_set, tmp_path_factory):
    run = tmp_path_factory.mktemp("fit") / "run"
    res = invoke("-q", "fit", synth_set / "off", "--out", run, "--profile", "tiny",
                 "--workers", "2")
    assert res.exit_code == 0, res.output
    return run


def test_fit_writes_the_outputs_and_skips_what_is_done(fitted, synth_set):
    names = sorted(p.stem for p in (synth_set / "off").glob("*.off"))
    report = json.loads((fitted / "report.json").read_text())
    assert report["outputs_from"] == "stage3" and report["shapes"] == len(names)
    tmpl = read_shape(fitted / "stage2" / "template.ply")
    for n in names:
        shape = read_shape(synth_set / "off" / f"{n}.off")
        gen = read_shape(fitted / "shapes" / f"{n}.ply")
        assert np.array_equal(gen.F, tmpl.F)  # template topology
        m = read_map(fitted / "maps" / f"{n}.txt", len(shape.V), len(tmpl.V))
        assert len(m) == len(shape.V)
    assert {"stage1", "stage2", "stage3"} <= set(report["seconds"])
    align = json.loads((fitted / "inputs.json").read_text()).get("align", {})
    before = (fitted / "stage3" / "generator.pt").stat().st_mtime_ns
    res = invoke("fit", synth_set / "off", "--out", fitted)
    assert res.exit_code == 0, res.output
    if "seconds" in align:  # the summary's time line and total count the alignment too
        assert report["alignment"]["seconds"] == align["seconds"]
        total = (align["seconds"] + sum(report["seconds"].values())) / 60
        assert f"time: alignment {align['seconds'] / 60:.1f} min" in res.output, res.output
        # the total as printed (to 0.1 min; a sum of tenths of seconds can fall on a
        # rounding boundary, 159.0 s = 2.65 min, where the order of the additions decides)
        printed = re.search(r"; total ([0-9.]+) min", res.output)
        assert printed and abs(float(printed[1]) - total) <= 0.05 + 1e-9, res.output
    assert res.output.count("done before, skipped") == 4  # three stages and the check
    assert (fitted / "stage3" / "generator.pt").stat().st_mtime_ns == before


def test_stage3_tied_to_the_encoders_codes_keeps_them(fitted, tmp_path):
    """[stage3] codes = "encoder": the mesh generator is trained at the inputs' own stage I
    codes (centred and scaled), which stay fixed, and a run loads it with that latent."""
    import torch

    from gencorres import config, stage3
    from gencorres.models.mesh_generator import codes_init
    from gencorres.run import Run

    run = Run(shutil.copytree(fitted, tmp_path / "run"))
    shutil.rmtree(run.stage(3))
    cfg = config.for_run(run)
    cfg["stage3"] = dict(cfg["stage3"], codes="encoder")
    stage3.refine(run, cfg)
    gen, names, Z, _, c = stage3.load_generator(run)
    mu = stage3.encoder_codes(run, names)
    X = np.stack([np.load(run.stage(2) / "fits" / f"{n}.npz")["X"] for n in names])
    assert Z.shape == mu.shape and c["latent"] == mu.shape[1]
    assert np.allclose(Z.cpu().numpy(), codes_init(X, mu)[0], atol=1e-6)
    with torch.no_grad():
        Y = gen(Z).cpu().numpy()
    assert np.sqrt(((Y - X) ** 2).sum(-1).mean()) < 0.05  # near the fits (unit frame)
    cfg["stage3"]["codes"] = "learned"
    shutil.rmtree(run.stage(3))
    with pytest.raises(Exception, match="choose 'free' or 'encoder'"):
        stage3.refine(run, cfg)


def test_fit_refuses_another_configuration(fitted, synth_set):
    res = CliRunner().invoke(cli, ["fit", str(synth_set / "off"), "--out", str(fitted),
                                   "--profile", "quick"])
    assert res.exit_code != 0 and "another configuration" in str(res.exception)


def test_match_run_shapes_and_new_files(fitted, synth_set, tmp_path):
    """A new file that is a copy of a run shape (moved, with noise) must get the map of
    that run shape: the maps' images on B agree far better than a wrong map would."""
    import gencorres

    a, b = "anny_000", "anny_003"
    SA = read_shape(synth_set / "off" / f"{a}.off")
    VB = read_shape(synth_set / "off" / f"{b}.off").V
    height = np.ptp(VB, axis=0).max()
    out = tmp_path / "a2b.txt"
    res = invoke("-q", "match", a, b, out, "--model", fitted)
    assert res.exit_code == 0, res.output
    m = read_map(out, len(SA.V), len(VB))
    assert np.array_equal(gencorres.match(fitted, a, b), m)  # the API is the same map

    def gap(T):  # mean distance on B between where T and m send each vertex of A
        return np.linalg.norm(VB[T] - VB[m], axis=1).mean() / height

    rng = np.random.default_rng(0)
    # new files: a turned, scaled, moved, slightly noisy copy of each, under names the run
    # does not know (the run aligns a new file onto its reference as it did its inputs)
    from scipy.spatial.transform import Rotation

    s = read_shape(synth_set / "off" / f"{a}.off")
    Q = Rotation.from_euler("zx", [120, 40], degrees=True).as_matrix()
    write_off(tmp_path / "new_a.off", 1.5 * (s.V + rng.normal(0, 1e-4, s.V.shape)) @ Q.T
              + 0.01, s.F)
    out2 = tmp_path / "new.npy"
    res = invoke("-q", "match", tmp_path / "new_a.off", b, out2, "--model", fitted)
    assert res.exit_code == 0, res.output
    m2 = np.load(out2)
    assert m2.shape == (len(SA.V),) and m2.min() >= 0 and m2.max() < len(VB)
    # a new shape given as arrays, on the other side: run shape A -> arrays of B (each new
    # shape is fitted to the run first, minutes for a user: one as a file, one as arrays)
    SB = read_shape(synth_set / "off" / f"{b}.off")
    m3, said = gencorres.match(fitted, a, (SB.V @ Q.T + 0.01, SB.F), return_info=True)
    assert said["via"] >= 2, said  # voted on through the run's shapes, the new one's too
    # scored against the ground truth, the new shapes' maps are as good as the run
    # shapes' (the tiny profile's generator is coarse, so they are not the same map)
    from gencorres.dataset import load_gt
    from gencorres.eval.protocol import score_pairs

    meshes, gt = load_gt(synth_set, [a, b])
    err = {k: 100 * float(score_pairs(meshes, gt, {(a, b): T}, "heat")[(a, b)]["err"].mean())
           for k, T in (("run", m), ("files", m2), ("arrays", m3),
                        ("wrong", m[rng.permutation(len(m))]))}
    print(f"error x100 of the map {a} -> {b}: {err}; distance on B to the run-shape map / "
          f"height: files {gap(m2):.3f}, arrays {gap(m3):.3f}")
    for k in ("files", "arrays"):
        assert err[k] < max(1.5 * err["run"], err["run"] + 2.0), err
    assert err["run"] < 0.3 * err["wrong"], err
    res = CliRunner().invoke(cli, ["match", "nobody", b, str(out), "--model", str(fitted)])
    assert res.exit_code != 0 and "neither a shape of" in str(res.exception)
    # a mistyped B is refused before the new file A is fitted (minutes of work)
    res = CliRunner().invoke(cli, ["match", str(tmp_path / "new_a.off"), "anny_03", str(out),
                                   "--model", str(fitted)])
    assert res.exit_code != 0 and "B = anny_03: neither a shape of" in str(res.exception)
    assert "encoding" not in res.output


def test_match_between_run_shapes_is_voted_on_through_other_shapes(fitted, synth_set,
                                                                    tmp_path):
    """``match A B`` between two shapes of the run votes on the pair's refined map with the
    paths through other shapes, as `eval`'s maps are (the check's refined maps and legs to
    the nearest shapes), and ``--paths 0`` keeps the pair's refined map alone: the vote
    moves the map and it scores no worse against the truth; the legs avoid failed fits."""
    import gencorres
    from gencorres import pipeline
    from gencorres.dataset import load_gt
    from gencorres.eval.protocol import score_pairs
    from gencorres.run import Run

    a, b = "anny_001", "anny_004"
    alone, said_alone = gencorres.match(fitted, a, b, paths=0, return_info=True)
    voted, said = gencorres.match(fitted, a, b, return_info=True)
    assert said_alone["via"] == 0 and said["via"] >= 2, (said_alone, said)
    assert not np.array_equal(alone, voted)
    meshes, gt = load_gt(synth_set, [a, b])
    err = {k: 100 * float(score_pairs(meshes, gt, {(a, b): T}, "heat")[(a, b)]["err"].mean())
           for k, T in (("alone", alone), ("voted", voted))}
    print(f"match {a} -> {b}, error x100: {err}")
    assert err["voted"] <= err["alone"] + 0.05, err
    out = tmp_path / "a2b.txt"
    res = invoke("match", a, b, out, "--model", fitted)
    assert res.exit_code == 0 and "through other shapes" in res.output, res.output
    n_B = len(read_shape(synth_set / "off" / f"{b}.off").V)
    assert np.array_equal(read_map(out, len(voted), n_B), voted)
    res = CliRunner().invoke(cli, ["match", a, b, str(out), "--model", str(fitted),
                                   "--paths", "-1"])
    assert res.exit_code == 2 and "--paths" in res.output, res.output
    # the legs: the check's pairs as they are, then A - C and C - B to the nearest shapes,
    # each in the direction the check has it; never through a failed fit
    run = Run(fitted)
    others = [n for n in run.names() if n not in (a, b)]
    known = [(others[0], a)]
    legs = pipeline.match_legs(run, a, b, 2)(known)
    assert legs[0] == known[0] and len(legs) == 5
    Cs = {n for p in legs[1:] for n in p} - {a, b}
    assert len(Cs) == 2 and all({a, c} in map(set, legs) and {c, b} in map(set, legs)
                                for c in Cs)
    assert (a, others[0]) not in legs[1:]  # the check's direction kept
    failed_one = sorted(Cs)[0]
    run.failed = lambda: {failed_one: ["made to fail by the test"]}
    legs = pipeline.match_legs(run, a, b, 2)([])
    assert len(legs) == 4 and failed_one not in {n for p in legs for n in p}


def test_a_new_file_gets_the_frame_of_the_input_it_copies(fitted, synth_set):
    """``match`` of a file the run does not know finds its frame as the fit found the
    inputs': a turned and scaled copy of an input lands where that input does."""
    from scipy.spatial.transform import Rotation

    from gencorres import config as config_mod
    from gencorres import prealign
    from gencorres.io import Shape
    from gencorres.run import Run

    run = Run(fitted)
    assert run.inputs()["align"]["reference"] in run.names()
    s = read_shape(synth_set / "off" / "anny_002.off")
    Q = Rotation.from_euler("xz", [70, -150], degrees=True).as_matrix()
    copy = Shape("copy", s.path, 0.7 * s.V @ Q.T + 3.0, s.F)
    frame = prealign.frame_for(run, copy, config_mod.for_run(run))
    U, U_copy = run.normalization("anny_002").to_unit(s.V), frame.to_unit(copy.V)
    assert np.sqrt(((U - U_copy) ** 2).sum(1).mean()) < 0.01


def test_eval_run_beats_the_rigid_baseline(fitted, synth_set, tmp_path):
    from benchmarks.baselines import rigid_icp
    from gencorres.dataset import load_gt
    from gencorres.eval.protocol import make_pairs, score_pairs, summarize

    run = tmp_path / "run"
    shutil.copytree(fitted, run)
    res = invoke("-q", "eval", run, "--gt", synth_set)
    assert res.exit_code == 0, res.output
    ours = json.loads((run / "eval" / "all_pairs" / "report.json").read_text())
    assert ours["pairs"] == 15
    pairs = make_pairs(sorted(ours["shapes"]), "190")
    meshes, gt = load_gt(synth_set, sorted({n for p in pairs for n in p}))
    maps = {(Y, X): rigid_icp(*meshes[Y], *meshes[X]) for Y, X in pairs}
    rigid = summarize(score_pairs(meshes, gt, maps, "heat"), pairs)
    assert ours["mean_x100"] < rigid["mean_x100"], (ours["mean_x100"], rigid["mean_x100"])
    t2a = json.loads((run / "eval" / "template_to_all" / "report.json").read_text())
    assert t2a["pairs"] == 5
    # the ZoomOut refinement said what it did, per pair; without it the maps are the
    # generator's, and the refined ones are at least as good on these shapes
    rows = (run / "eval" / "all_pairs" / "refine.csv").read_text().splitlines()
    assert rows[0].startswith("source,target,kept") and len(rows) == 16
    # each map is the consensus of itself and the paths through the other 4 shapes, except
    # the shapes whose fit failed (every path through one shares its wrong legs)
    from gencorres.run import Run

    failed = set(Run(run).failed())
    assert set(ours.get("failed_shapes", [])) == failed
    # nor through a shape whose maps disagree with the paths through the others ([maps]
    # disagree): each shape's median disagreement is reported, those above it named
    ref = ours["refinement"]
    assert ref["disagreement"] and set(ref["disagreement"]) <= set(ours["shapes"])
    doubted = set(ref.get("disagreeing", []))
    assert doubted == {n for n, m in ref["disagreement"].items() if m > 0.06} - failed
    col = rows[0].split(",").index("via")
    src, dst = rows[0].split(",").index("source"), rows[0].split(",").index("target")
    for r in rows[1:]:
        f = r.split(",")
        assert int(f[col]) == len(set(ours["shapes"]) - {f[src], f[dst]} - failed
                                  - doubted), r
    if failed:  # the errors are also given without the pairs that touch them
        assert ours["without_failed"]["pairs"] == sum(
            not set(p) & failed for p in make_pairs(sorted(ours["shapes"]), "190"))
    # the generator's own maps are scored beside the refined ones
    gen = ours["generator"]
    assert gen["pairs"] == 15 and (run / "eval" / "all_pairs" / "generator" / "maps").is_dir()
    # `--refine none` scores exactly those maps (on the template-to-all pairs, the cheaper)
    res = invoke("-q", "eval", run, "--gt", synth_set, "--refine", "none", "--pairs",
                 "template", "--out", run / "eval_raw")
    assert res.exit_code == 0, res.output
    raw = json.loads((run / "eval_raw" / "template_to_all" / "report.json").read_text())
    assert not (run / "eval_raw" / "template_to_all" / "refine.csv").exists()
    assert abs(raw["mean_x100"] - t2a["generator"]["mean_x100"]) < 1e-9  # the same maps
    print("all pairs, refined vs generator's maps:", ours["mean_x100"], gen["mean_x100"])
    # where the generator's maps are good already (2.5 on these aligned bodies), ZoomOut
    # and the consensus move them a little either way: no worse than 10 % (measured 4 %
    # with 5000 ground-truth samples and 7 % with the suite's 1500 and one thread a worker)
    assert ours["mean_x100"] <= gen["mean_x100"] * 1.10, (ours["mean_x100"], gen["mean_x100"])


def test_eval_run_scores_a_sample_of_pairs_or_only_template_to_all(fitted, synth_set,
                                                                   tmp_path):
    import gencorres

    res = invoke("-q", "eval", fitted, "--gt", synth_set, "--refine", "none", "--pairs", "4",
                 "--out", tmp_path / "some")
    assert res.exit_code == 0, res.output
    rep = json.loads((tmp_path / "some" / "random_pairs" / "report.json").read_text())
    assert rep["pairs"] == 4 and not (tmp_path / "some" / "all_pairs").exists()
    again = gencorres.evaluate(fitted, synth_set, refine="none", pairs=4,
                               out=tmp_path / "again")
    assert again["random_pairs"]["mean_x100"] == rep["mean_x100"]  # the same seeded draw
    only = gencorres.evaluate(fitted, synth_set, refine="none", pairs="template",
                              out=tmp_path / "t2a")
    assert set(only) == {"template_to_all"} and only["template_to_all"]["pairs"] == 5
    res = CliRunner().invoke(cli, ["eval", str(fitted), "--gt", str(synth_set), "--pairs",
                                   "many"])
    assert res.exit_code == 2 and "--pairs" in res.output


def test_eval_faust_on_a_run_scores_the_protocol_pairs_with_the_consensus(fitted, synth_set,
                                                                          tmp_path):
    out = tmp_path / "faust"
    res = invoke("-q", "eval", "faust", synth_set, "--model", fitted,
                 "--shapes", "0..3", "--out", out)
    assert res.exit_code == 0, res.output
    assert json.loads((out / "report.json").read_text())["pairs"] == 6
    rows = (out / "refine.csv").read_text().splitlines()
    col = rows[0].split(",").index("via")
    assert [r.split(",")[col] for r in rows[1:]] == ["2"] * 6  # 2 paths besides each map


def _panel_hue_spread(png: bytes, row: int, col: int, rows: int, cols: int) -> float:
    """How much the hue varies over the drawn pixels of one panel (circular spread, in
    radians). Shading and the blending of edges with the white background keep a
    pixel's hue, so one colour everywhere gives about 0."""
    import io

    import matplotlib.colors
    import matplotlib.image

    img = matplotlib.image.imread(io.BytesIO(png), format="png")[..., :3]  # (H, W, 3)
    H, W = img.shape[:2]
    top = int(0.05 * H) + 12  # below the titles
    panel = img[top + row * (H - top) // rows:top + (row + 1) * (H - top) // rows - 12,
                col * W // cols:(col + 1) * W // cols].reshape(-1, 3)
    hsv = matplotlib.colors.rgb_to_hsv(np.clip(panel, 0, 1))
    drawn = hsv[(hsv[:, 1] > 0.15) & (hsv[:, 2] > 0.2)]  # coloured, not background or text
    assert len(drawn) > 500, "the panel is empty"
    R = np.abs(np.exp(2j * np.pi * drawn[:, 0]).mean())
    return float(np.sqrt(-2 * np.log(max(R, 1e-12))))


def test_show_carries_the_template_colours_through_each_map(fitted, tmp_path):
    import gencorres

    out = tmp_path / "show.png"
    res = invoke("show", fitted, "anny_000", "anny_002", "--out", out)
    assert res.exit_code == 0, res.output
    assert "the template and 2 shapes, front and back" in res.output
    png = out.read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    # a map that sends every vertex of anny_000 to template vertex 0 paints it one colour:
    # the picture must follow the map, front (row 0) and back (row 1)
    run = tmp_path / "run"
    shutil.copytree(fitted, run)
    n = len(read_map(run / "maps" / "anny_000.txt"))
    (run / "maps" / "anny_000.txt").write_text("0\n" * n)
    collapsed = gencorres.show(run, ["anny_000", "anny_002"])
    for row in (0, 1):
        real = _panel_hue_spread(png, row, 1, 2, 3)
        one = _panel_hue_spread(collapsed, row, 1, 2, 3)
        assert one < 0.25 * real, (row, one, real)
        # the other shape's panel is unchanged
        assert np.isclose(_panel_hue_spread(collapsed, row, 2, 2, 3),
                          _panel_hue_spread(png, row, 2, 2, 3))


def _copy_with_a_cloud(fitted, tmp_path, name="anny_000"):
    """A copy of the fitted run whose input ``name`` is read as a point cloud (its own
    vertices in a .npy file). -> (the copy's path, those vertices (n, 3))."""
    run = tmp_path / "run"
    shutil.copytree(fitted, run)
    inputs = json.loads((run / "inputs.json").read_text())
    entry = next(e for e in inputs["shapes"] if e["name"] == name)
    V = read_shape(entry["source"]).V
    np.save(tmp_path / f"{name}.npy", V)
    entry["source"] = str(tmp_path / f"{name}.npy")
    (run / "inputs.json").write_text(json.dumps(inputs))
    return run, V


def test_show_colours_a_point_cloud_input_through_its_own_map(fitted, tmp_path):
    """A point-cloud input is drawn as its own points in the colours its map gives them
    (not as its generated mesh, which looks right whatever the map)."""
    import gencorres

    run, _ = _copy_with_a_cloud(fitted, tmp_path)
    real = gencorres.show(run, ["anny_000"])
    n = len(read_map(run / "maps" / "anny_000.txt"))
    (run / "maps" / "anny_000.txt").write_text("0\n" * n)
    one = gencorres.show(run, ["anny_000"])
    for row in (0, 1):
        spread_real = _panel_hue_spread(real, row, 1, 2, 2)
        spread_one = _panel_hue_spread(one, row, 1, 2, 2)
        assert spread_one < 0.25 * spread_real, (row, spread_one, spread_real)


def test_fit_refuses_bad_files_before_any_work(synth_set, tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    good = (synth_set / "off" / "anny_000.off").read_text()
    (scans / "good.off").write_text(good)
    (scans / "cut.off").write_text(good[: len(good) // 3])
    (scans / "empty.off").write_text("")
    np.save(scans / "nan.npy", np.full((200, 3), np.nan))
    run = tmp_path / "run"
    res = CliRunner().invoke(cli, ["fit", str(scans), "--out", str(run)])
    assert res.exit_code != 0
    msg = str(res.exception)
    assert all(n in msg for n in ("cut.off", "empty.off", "nan.npy")), msg
    assert not (run / "stage1").exists()


def test_fit_checks_its_maps_and_match_flags_a_shape_the_check_names(fitted, synth_set,
                                                                    tmp_path):
    """`fit` ends with the check of its maps (RUN/check/report.json, its names in
    RUN/report.json); a shape it names is flagged by `match` as a failed fit is, `check`
    keeps a check of the current outputs (--force makes it again), and a check of outputs
    made again since is not used."""
    import gencorres
    from gencorres.run import Run

    names = sorted(p.stem for p in (synth_set / "off").glob("*.off"))
    chk = json.loads((fitted / "check" / "report.json").read_text())
    assert chk["pairs"] == 15  # six shapes: all their pairs
    assert set(chk["disagreement"]) | set(chk["unchecked"]) | set(Run(fitted).failed()) \
        == set(names)
    top = json.loads((fitted / "report.json").read_text())
    assert top["disagreeing"] == chk["disagreeing"] and "check" in top["seconds"]
    assert (fitted / "check" / "refine.csv").read_text().count("\n") == 16

    run = tmp_path / "run"
    shutil.copytree(fitted, run)
    template = top["template"]
    victim = next(n for n in names if n != template and n not in Run(run).failed())
    forged = dict(chk, disagreeing={victim: 0.2},
                  disagreement={**chk["disagreement"], victim: 0.2})
    (run / "check" / "report.json").write_text(json.dumps(forged))
    res = invoke("check", run)
    assert res.exit_code == 0, res.output
    assert "already done" in res.output and "the maps of 1 shape disagree" in res.output
    assert f"{victim}: 0.200 of the diagonal" in res.output
    _, info = gencorres.match(run, victim, template, refine="none", return_info=True)
    assert list(info["failed"]) == ["A"] and "disagree" in info["failed"]["A"][0]
    # outputs made again since (another map file): the check is not used
    out_map = run / "maps" / f"{victim}.txt"
    kept = out_map.read_bytes()
    lines = kept.decode().splitlines()
    same = Run(run)  # one Run hashes the outputs once, and again when a file changes
    digest = same.outputs_digest()
    assert same.outputs_digest() == digest
    out_map.write_text("\n".join(["1" if lines[0] == "0" else "0", *lines[1:]]) + "\n")
    assert same.outputs_digest() != digest
    assert Run(run).check_report() is None and Run(run).disagreeing() == {}
    _, info = gencorres.match(run, victim, template, refine="none", return_info=True)
    assert info["failed"] == {}
    out_map.write_bytes(kept)
    assert Run(run).check_report() is not None  # the same outputs: the (forged) check again
    res = invoke("check", run, "--force")
    assert res.exit_code == 0 and "check done in" in res.output, res.output
    again = json.loads((run / "check" / "report.json").read_text())
    assert again["disagreeing"] == chk["disagreeing"]  # the same outputs, the same verdict
    assert Run(run).check_report() is not None


def test_a_failed_fit_is_named_by_fit_match_and_eval(fitted, synth_set, tmp_path):
    """A shape whose stage II fit failed: `fit` names it with the reason, `match` says so
    for a pair that has it, `eval` gives the errors with and without it."""
    import gencorres

    run = tmp_path / "run"
    shutil.copytree(fitted, run)
    template = json.loads((run / "report.json").read_text())["template"]
    victim = next(n for n in sorted(json.loads((run / "stage2" / "report.json").read_text())[
        "shapes"]) if n != template)
    why = ["geodesic distortion 0.300 > 0.1"]
    for f in (run / "stage2" / "report.json", run / "report.json"):
        r = json.loads(f.read_text())
        r["failed"] = {victim: why}
        f.write_text(json.dumps(r))
    res = CliRunner().invoke(cli, ["fit", str(synth_set / "off"), "--out", str(run)])
    assert res.exit_code == 0, res.output
    assert "the template fit of 1 shape failed" in res.output
    assert f"{victim}: geodesic distortion 0.300" in res.output
    other = next(n for n in ("anny_000", "anny_001") if n != victim)
    _, info = gencorres.match(run, victim, other, refine="none", return_info=True)
    assert info["failed"] == {"A": [f"its template fit failed ({why[0]})"]}
    _, info = gencorres.match(run, other, template, refine="none", return_info=True)
    assert info["failed"] == {}
    t2a = gencorres.evaluate(run, synth_set, refine="none", pairs="template",
                             out=tmp_path / "ev")["template_to_all"]
    assert t2a["failed_shapes"] == [victim] and t2a["pairs"] == 5
    assert t2a["without_failed"]["pairs"] == 4


def test_a_part_missing_from_b_is_marked_and_skipped_by_the_evaluator():
    """B is A's surface with a cap cut off (its generated mesh, the completed shape, still
    has it): the vertices of A on the cap, and only those, get -1; the evaluator skips
    them and reports the coverage."""
    from conftest import sphere

    from gencorres.eval.protocol import score_pairs, summarize
    from gencorres.geometry.mesh import submesh
    from gencorres.pipeline import map_between, no_counterpart

    V, F = sphere(1.0, 30)
    cap = V[:, 2] > 0.6
    VB, FB, kept = submesh(V, F, ~cap)
    src, dst = (V, V, F, F), (VB, V, F, FB)
    gone = no_counterpart(src, dst)
    assert gone[cap].mean() > 0.5 and not gone[V[:, 2] < 0.45].any()
    T = np.where(gone, -1, map_between(src, dst))
    # samples: the vertices off the cap and the marked ones on it (an unmarked cap vertex
    # has no true counterpart to score against)
    gt_A = np.flatnonzero(~cap | gone)
    new_index = -np.ones(len(V), dtype=np.int64)
    new_index[kept] = np.arange(len(kept))
    gt_B = np.maximum(new_index[gt_A], 0)  # a cut sample's truth: any (it is skipped)
    err = score_pairs({"A": (V, F), "B": (VB, FB)}, {"A": gt_A, "B": gt_B},
                      {("A", "B"): T}, "dijkstra")
    s = summarize(err, [("A", "B")])
    assert np.isclose(s["coverage"], 1 - gone[gt_A].mean()) and s["mean_x100"] < 1.0


def test_partial_auto_marks_maps_onto_a_mesh_with_a_rim_only(tmp_path):
    """[maps] partial = "auto" (the default): on where B is a mesh with a hole or a loose
    vertex, off onto a closed mesh and onto a point cloud; true and false still force it,
    and any other value is refused by name."""
    from conftest import sphere

    from gencorres.config import resolve
    from gencorres.errors import GencorresError
    from gencorres.geometry.mesh import submesh
    from gencorres.pipeline import Refiner

    V, F = sphere(1.0, 20)
    VB, FB, _ = submesh(V, F, V[:, 2] < 0.6)
    maps = resolve("tiny")["maps"]
    assert maps["partial"] == "auto"
    auto = Refiner(maps)
    assert auto.partial_for((VB, V, F, FB))  # holed
    assert not auto.partial_for((V, V, F, F))  # closed
    assert not auto.partial_for((V, V, F, None))  # a cloud
    assert Refiner({**maps, "partial": True}).partial_for((V, V, F, F))
    assert not Refiner({**maps, "partial": False}).partial_for((VB, V, F, FB))
    for text, ok in (("true", True), ('"auto"', "auto")):
        (tmp_path / "c.toml").write_text(f"[maps]\npartial = {text}\n")
        assert resolve("tiny", tmp_path / "c.toml")["maps"]["partial"] == ok
    (tmp_path / "c.toml").write_text('[maps]\npartial = "sometimes"\n')
    with pytest.raises(GencorresError, match=r"c\.toml: \[maps\] partial = 'sometimes'"):
        resolve("tiny", tmp_path / "c.toml")


def test_vertices_outside_the_basis_keep_the_generator_s_map():
    """A scan with a hole whose vertices stay, unconnected (loose: no surface there): the
    Laplacian basis is the largest piece's, the loose vertices only copy their nearest
    rim vertex's rows, so ZoomOut would send each where the rim goes; the refinement keeps
    the generator's map T0 for them and refines the rest, and refine.csv says how many."""
    from conftest import sphere

    from gencorres.config import resolve
    from gencorres.pipeline import REFINE_FIELDS, Refiner

    V, F = sphere(1.0, 24)
    hole = np.linalg.norm(V - V[np.argmax(V[:, 0])], axis=1) < 0.45
    F_in = F[~hole[F].any(1)]  # the hole's faces removed, its vertices kept (loose)
    shape = (V, V, F, F_in)
    refine = Refiner({**resolve("tiny")["maps"], "smooth": 0.0})
    loose = ~np.isin(np.arange(len(V)), F_in)
    # the generator's map of the scan onto its copy: the identity, a quarter of the surface
    # vertices sent to their nearest neighbour instead (ZoomOut mends most of those)
    rng = np.random.default_rng(0)
    T0 = np.arange(len(V))
    noisy = np.flatnonzero(~loose & (rng.random(len(V)) < 0.25))
    T0[noisy] = np.argsort(np.linalg.norm(V[noisy][:, None] - V[None], axis=2), 1)[:, 1]
    T, info = refine("A", shape, "B", (V + 0.0, V, F, F_in), T0)
    assert info["kept"] and (T[noisy] == noisy).mean() > 0.5  # refined
    assert loose.sum() > 20 and np.array_equal(T[loose], T0[loose])
    assert info["outside_basis"] == pytest.approx(loose.mean(), abs=1e-5)
    assert "outside_basis" in REFINE_FIELDS
    # what the basis gives them instead: the rows of vertices on the surface (their rim's)
    b = refine.basis("A", V, F_in)
    gap = np.abs(b.Phi[loose][:, None] - b.Phi[~loose][None]).max(2).min(1)  # (n_loose,)
    assert np.allclose(gap, 0.0) and np.all(b.M[loose] == 0)


def test_a_large_scan_s_loose_vertices_keep_the_generator_s_map_through_its_subsample():
    """A shape above ``[maps] max_vertices`` is refined on a decimated copy, which has no
    loose vertices; carried back, the full scan's loose vertices would take the map of
    their nearest subsample vertices (the hole's rim). They keep T0, as in the basis."""
    from conftest import sphere

    from gencorres.config import resolve
    from gencorres.pipeline import Refiner

    V, F = sphere(1.0, 24)
    hole = np.linalg.norm(V - V[np.argmax(V[:, 0])], axis=1) < 0.45
    F_in = F[~hole[F].any(1)]
    loose = ~np.isin(np.arange(len(V)), F_in)
    refine = Refiner({**resolve("tiny")["maps"], "smooth": 0.0,
                      "max_vertices": len(V) - 1, "subsample": len(V) // 2})
    T0 = np.arange(len(V))[::-1].copy()  # any map: the loose vertices must keep theirs
    T, info = refine("A", (V, V, F, F_in), "B", (V + 0.0, V, F, F_in), T0)
    assert info["subsample"] == "A+B" and loose.sum() > 20
    assert np.array_equal(T[loose], T0[loose])
    assert info["outside_basis"] == pytest.approx(loose.mean(), abs=1e-5)


def test_refine_alone_makes_its_generator_the_run_s_outputs(fitted, tmp_path):
    """`refine RUN --force` after an edit of RUN/config.toml redoes stage III and publishes
    it: RUN/shapes and RUN/maps are the new stage III's (which `match`, `eval` and `show`
    read), not the last fit's. (Edited too: the tangent anchor to stage II's fits on, the
    quick profile's stage III, which the tiny one leaves off.)"""
    run = tmp_path / "run"
    shutil.copytree(fitted, run)
    cfg = (run / "config.toml").read_text()
    assert "refine_epochs = 20" in cfg and "anchor = 0.0" in cfg and "anchor_tangent = true" in cfg
    (run / "config.toml").write_text(cfg.replace("refine_epochs = 20", "refine_epochs = 3")
                                     .replace("anchor = 0.0", "anchor = 1.0"))
    res = invoke("-q", "refine", run, "--force")
    assert res.exit_code == 0, res.output
    assert json.loads((run / "stage3" / "report.json").read_text())["config"]["anchor"] == 1.0
    name = sorted(p.name for p in (run / "stage3" / "shapes").iterdir())[0]
    new = (run / "stage3" / "shapes" / name).read_bytes()
    assert new != (fitted / "shapes" / name).read_bytes()  # another generator
    assert (run / "shapes" / name).read_bytes() == new
    stem = name.rsplit(".", 1)[0]
    assert (run / "maps" / f"{stem}.txt").read_bytes() == (
        run / "stage3" / "maps" / f"{stem}.txt").read_bytes()
    assert json.loads((run / "report.json").read_text())["outputs_from"] == "stage3"


def test_a_stage_made_from_an_earlier_one_is_never_published_as_current(fitted, synth_set,
                                                                         tmp_path, caplog):
    """A stage II fit made again (here: one fit's vertices moved, as a refit would) leaves
    stage III made from the earlier fits: reading the run's outputs warns, and `fit` makes
    stage III again instead of skipping it and publishing the old generator. A stage I
    made again (`implicit --force`) marks stage II out of date in the same way."""
    import gencorres
    from gencorres.io import read_shape as read
    from gencorres.run import Run

    run = tmp_path / "run"
    shutil.copytree(fitted, run)
    r = Run(run)
    assert r.stale(2) is None and r.stale(3) is None  # a finished fit is current
    digest = r.digest(2)
    assert digest == Run(fitted).digest(2)  # content, not the copy's file times
    fit = sorted((run / "stage2" / "fits").glob("*.npz"))[1]
    with np.load(fit) as f:
        arrays = dict(f)
    arrays["X"] = arrays["X"] + 0.01
    np.savez(fit, **arrays)
    assert r.digest(2) != digest
    assert "stage III was made from an earlier stage II" in r.stale(3)
    with caplog.at_level("WARNING", logger="gencorres"):
        gencorres.match(run, "anny_000", "anny_001", refine="none")
    assert "still the earlier fit's" in caplog.text
    # `register` (stage II alone, nothing left to fit) makes the fits the run's outputs
    # until stage III is made again
    caplog.clear()
    with caplog.at_level("WARNING", logger="gencorres"):
        gencorres.register(run)
    assert json.loads((run / "report.json").read_text())["outputs_from"] == "stage2"
    assert "RUN/shapes and RUN/maps are now stage II's" in caplog.text
    before = (run / "stage3" / "generator.pt").read_bytes()
    caplog.clear()
    with caplog.at_level("WARNING", logger="gencorres"):
        res = invoke("fit", synth_set / "off", "--out", run)
    assert res.exit_code == 0, res.output
    assert "stage III was made from an earlier stage II; making it again" in caplog.text
    assert (run / "stage3" / "generator.pt").read_bytes() != before
    assert r.stale(3) is None
    name = fit.stem
    assert np.array_equal(read(run / "shapes" / f"{name}.ply").V,
                          read(run / "stage3" / "shapes" / f"{name}.ply").V)
    # stage I made again: stage II is out of date (kept until `fit` makes it again)
    done = json.loads((run / "stage1" / "done.json").read_text())
    (run / "stage1" / "done.json").write_text(json.dumps(done | {"id": "another training"}))
    assert "stage II was made from an earlier stage I" in r.stale(2)


def test_stage3_pulls_a_cloud_onto_its_own_points_not_its_stage1_surface(fitted, tmp_path):
    """Stage III's Chamfer targets: a mesh input's stage I surface samples, a point cloud's
    own points (not the Poisson mesh stage I learnt it through, which can cut a hand off):
    here a cloud whose stage I samples were moved far away still gets its points."""
    from gencorres.geometry.nearest import Nearest
    from gencorres.run import Run
    from gencorres.stage3 import _inputs

    run, V_in = _copy_with_a_cloud(fitted, tmp_path)
    samples = run / "stage1" / "samples" / "anny_000.npz"
    with np.load(samples) as z:
        data = dict(z)
    data["surface"] = data["surface"] + 5.0  # a stage I surface nowhere near the points
    np.savez(samples, **data)
    r = Run(run)
    names, _, P, _, _ = _inputs(r)
    p, _ = P[names.index("anny_000")]
    Q = r.normalization("anny_000").to_unit(V_in)
    assert p.shape == data["surface"].shape
    assert Nearest(Q)(p)[1].max() < 1e-6  # every target is one of the cloud's points
    with np.load(run / "stage1" / "samples" / "anny_001.npz") as z:
        assert np.array_equal(P[names.index("anny_001")][0], z["surface"].astype(np.float64))


def test_the_vote_refines_pairs_again_from_the_consensus_where_asked(fitted, monkeypatch):
    """[maps] sync_again: after the consensus, the pairs it names ("points": those with a
    point cloud; "all") are refined once more from their consensus maps and voted on
    again. A collection of meshes under "points" gets exactly the maps of "off"; under
    "all" every pair is made again and some map moves; the naming and the disagreements
    are the first vote's whatever the setting; [maps] again_passes = 2 refines each such
    pair twice, the second time from the first pass's consensus; ``again_only`` limits
    them. (And [maps] sync_votes = "auto" weighs a mesh run's votes by distortion.)"""
    import itertools

    from gencorres import config, pipeline
    from gencorres.run import Run

    run = Run(fitted)
    names = [n for n in run.names() if n not in run.failed()][:4]
    pairs = list(itertools.combinations(names, 2))  # 6 pairs, two paths each
    made = pipeline.PairMaps(run, pipeline.Refiner(dict(config.for_run(run)["maps"])))
    made.reuse(run.path / "check" / pipeline.REFINED)  # the fit's check refined them
    made.refine(pairs)
    made.refiner.polish = False  # the polish after the vote and the passes: last
    votes = {}
    for mode in ("off", "points", "all"):
        made.refiner.sync_again = mode
        votes[mode] = made.vote()
    (off, i_off), (pts, i_pts), (every, i_all) = votes["off"], votes["points"], votes["all"]
    assert all(np.array_equal(pts[p], off[p]) and not i_pts[p]["again"] for p in pairs)
    assert all(i_all[p]["again"] for p in pairs)
    assert any(not np.array_equal(every[p], off[p]) for p in pairs)
    for p in pairs:
        assert i_all[p]["via"] == 2
        assert np.allclose(i_all[p]["consistency_before"], i_off[p]["consistency_before"],
                           equal_nan=True)
        assert i_all[p]["disagree"] == i_off[p]["disagree"]
    assert made.vote(again=False)[1][pairs[0]]["again"] is False
    # again_only (`match` with its legs): only those pairs are made again
    only = made.vote(again_only={pairs[0]})[1]
    assert only[pairs[0]]["again"] and not any(only[p]["again"] for p in pairs[1:])
    # passes: the refinement called once per pair and pass, each from the last consensus
    starts, call = [], pipeline.Refiner.__call__

    def counted(self, key_A, src, key_B, dst, T0, doubt=False, again=False):
        starts.append(((key_A, key_B), T0.copy()))
        return call(self, key_A, src, key_B, dst, T0, doubt, again)

    monkeypatch.setattr(pipeline.Refiner, "__call__", counted)
    made.refiner.sync_again, made.refiner.again_passes = "all", 1
    once = made.vote()[0]
    assert len(starts) == len(pairs)
    starts.clear()
    made.refiner.again_passes = 2
    twice = made.vote()[0]
    assert len(starts) == 2 * len(pairs)
    first, second = dict(starts[:len(pairs)]), dict(starts[len(pairs):])
    assert set(first) == set(second) == set(pairs)
    assert all(np.array_equal(first[p], off[p]) for p in pairs)  # from the first consensus
    assert all(np.array_equal(second[p], once[p]) for p in pairs)  # from the first pass's
    assert all(np.array_equal(twice[p], every[p]) for p in pairs)  # the default: 2
    monkeypatch.undo()
    # "auto" weighs the votes of meshes by their distortion, as "distortion" does
    made.refiner.sync_again = "off"
    made.refiner.sync_votes = "distortion"
    weighted = made.vote()[0]
    assert all(np.array_equal(weighted[p], off[p]) for p in pairs)
    # [maps] polish ("auto": closed meshes, every pair here): each voted map given one
    # ZoomOut step at polish_k, last; none in the check's vote alone (again=False)
    assert not any(i_off[p]["polished"] for p in pairs)
    made.refiner.polish = "auto"
    polished, i_polished = made.vote()
    assert all(i_polished[p]["polished"] for p in pairs)
    assert any(not np.array_equal(polished[p], off[p]) for p in pairs)
    assert not any(made.vote(again=False)[1][p]["polished"] for p in pairs)
    kept = made.vote(kept={pairs[0]})  # `match`: only the pair asked for
    assert kept[1][pairs[0]]["polished"] and not any(kept[1][p]["polished"] for p in pairs[1:])
    assert np.array_equal(kept[0][pairs[0]], polished[pairs[0]])


def test_eval_takes_the_maps_the_check_refined_and_they_are_the_ones_it_would_make(
        fitted, synth_set, tmp_path):
    """The check after a fit saves its refined maps (RUN/check/refined.npz) and `eval`
    takes them instead of refining those pairs again: the same maps and the same record of
    what was done as a refinement made afresh; for other [maps] settings, or once the
    outputs are published again, none is taken."""
    from gencorres import config, pipeline
    from gencorres.run import Run

    run = Run(shutil.copytree(fitted, tmp_path / "run"))
    saved = run.path / "check" / pipeline.REFINED
    cfg = dict(config.for_run(run)["maps"])
    made = pipeline.PairMaps(run, pipeline.Refiner(cfg))
    assert made.reuse(saved) == json.loads((saved.parent / "report.json").read_text())["pairs"]
    pairs = sorted(made.known)[:2]
    made.refine(pairs)
    fresh = pipeline.PairMaps(run, pipeline.Refiner(cfg))
    fresh.refine(pairs)
    assert made.reused == 2 and fresh.reused == 0
    for p in pairs:
        assert np.array_equal(made.maps[p], fresh.maps[p]), p
    assert (pipeline.refine_csv([made.infos[p] for p in pairs])
            == pipeline.refine_csv([fresh.infos[p] for p in pairs]))
    # another basis size, or --refine none: nothing taken
    assert pipeline.PairMaps(run, pipeline.Refiner({**cfg, "k_final": 30})).reuse(saved) == 0
    assert pipeline.PairMaps(run, pipeline.Refiner({**cfg, "refine": "none"})).reuse(saved) == 0
    # a key that only says how the maps are voted on or matched: all taken
    assert pipeline.PairMaps(run, pipeline.Refiner({**cfg, "sync_generator": True,
                                                    "match_paths": 0})).reuse(saved) > 0
    # a map file published again (another inode, same bytes would hash alike: new bytes)
    m = run.path / "maps" / f"{run.names()[0]}.txt"
    m.write_text(m.read_text() + "\n")
    assert pipeline.PairMaps(run, pipeline.Refiner(cfg)).reuse(saved) == 0
    # an unreadable file is refined again, with a warning, not an error
    saved.write_bytes(b"not an npz")
    assert pipeline.PairMaps(run, pipeline.Refiner(cfg)).reuse(saved) == 0


def _fit_error(run, names, fits: dict, gt_dir) -> dict:
    """Template-to-all error of fits {name: X (n_t, 3), normalized frame} against the ground
    truth: each ground-truth sample of the template's input sent to its nearest template
    vertex on the template's own fit, that vertex's place on the other shape's fit, its
    distance to the sample's true place / sqrt(area) (mean over the samples), per shape."""
    from gencorres.dataset import load_gt
    from gencorres.geometry.mesh import surface_area
    from gencorres.geometry.nearest import Nearest

    meshes, gt = load_gt(gt_dir, names)
    norms, T = run.normalizations(), run.template_name()
    t = Nearest(fits[T])(norms[T].to_unit(meshes[T][0][gt[T]]))[0]  # (k,) template vertices
    out = {}
    for n in names:
        if n != T:
            V, F = meshes[n]
            d = np.linalg.norm(norms[n].to_input(fits[n][t]) - V[gt[n]], axis=1)
            out[n] = float(d.mean() / np.sqrt(surface_area(V, F)))
    return out


def test_stage2_fits_made_again_from_the_maps_lie_nearer_the_truth(fitted, synth_set, tmp_path,
                                                                     capsys, monkeypatch):
    """[stage2] from_maps (on in the quick and paper profiles): each fit made again from the
    voted maps to the template's input (RUN/stage2/mapped, one per input, the template's
    own fit as it is), here on a copy of the tiny run, whose stage II fits lie far from the
    truth (few steps, a small generator) where the refined maps do not: nearer the ground
    truth on average (measured 2.85 -> 2.59 x100 of sqrt(area)), none farther; stage III
    then learns from them, and the digest stage III records of stage II changes with them.
    Off: no folder, stage III learns from the fits."""
    from gencorres import stage2, stage3
    from gencorres.run import Run

    run = Run(shutil.copytree(fitted, tmp_path / "run"))
    names = run.names()
    rep = json.loads((run.stage(2) / "report.json").read_text())
    with np.load(run.stage(2) / "template.npz") as t:
        V, F = t["V"], t["F"]
    before = run.digest(2)
    r = stage2.fits_from_maps(run, {"from_maps": True}, names, V, F, rep["failed"])
    assert "skipped" not in r and r["pairs"] >= len(names) - 1
    assert sorted(r["moved"]) == sorted(set(names) - {run.template_name()})
    load = {sub: {n: np.load(run.stage(2) / sub / f"{n}.npz")["X"] for n in names}
            for sub in ("fits", "mapped")}
    T = run.template_name()
    assert np.array_equal(load["mapped"][T], load["fits"][T])
    e2, em = (_fit_error(run, names, load[sub], synth_set) for sub in ("fits", "mapped"))
    print("stage II fits / made again from the maps:", {n: (round(100 * e2[n], 2),
                                                           round(100 * em[n], 2)) for n in e2})
    assert np.mean(list(em.values())) < np.mean(list(e2.values()))
    assert all(em[n] < e2[n] + 0.005 for n in e2)  # none made worse (measured: +0.07 at most)
    assert run.digest(2) != before
    assert np.array_equal(stage3._inputs(run)[1], np.stack([load["mapped"][n] for n in names]))
    # stage III made again from them (its stage II changed), and `eval` scores stage II's
    # own fits beside the generator's maps: the implicit generator's guidance stays in view
    (run.stage(2) / "report.json").write_text(json.dumps({**rep, "from_maps": r}))  # as
    res = invoke("-q", "refine", run.path)  # register writes it
    assert res.exit_code == 0, res.output
    from gencorres import progress
    from gencorres.cli import _fit_summary

    assert run.report()["stage2_from_maps"]["pairs"] == r["pairs"]
    monkeypatch.setattr(progress, "QUIET", False)  # `-q` above left it on
    capsys.readouterr()
    _fit_summary(run.path, run.report())
    assert f"stage II fits made again from {r['pairs']} maps" in capsys.readouterr().out
    res = invoke("eval", run.path, "--gt", synth_set, "--pairs", "template")
    assert res.exit_code == 0, res.output
    assert "stage II's fits:" in res.output and "generator's maps:" in res.output
    t2a = json.loads((run.path / "eval" / "template_to_all" / "report.json").read_text())
    assert t2a["stage2"]["pairs"] == t2a["generator"]["pairs"] == len(names) - 1
    assert len(list((run.path / "eval" / "template_to_all" / "stage2" / "maps").iterdir())
               ) == len(names) - 1
    off = stage2.fits_from_maps(run, {"from_maps": False}, names, V, F, rep["failed"])
    assert off == {"skipped": "[stage2] from_maps = false"}
    assert not (run.stage(2) / "mapped").exists() and run.digest(2) == before
    assert np.array_equal(stage3._inputs(run)[1], np.stack([load["fits"][n] for n in names]))


def test_stage3_in_two_rounds_learns_again_from_the_fits_its_generator_s_maps_make(
        fitted, synth_set, tmp_path, monkeypatch, capsys):
    """[stage3] rounds = 2 (the quick and paper profiles; tiny: 1): after the first round,
    the maps between its generated meshes make every fit again (RUN/stage3/again, one per
    input, the template's own stage II fit as it is, round.json) and the second round
    learns from those; the report and the fit's summary say so. A crash before the fits are
    made again (after round 1's last checkpoint) is resumed: round 1 is not trained again,
    round 2 starts afresh, not from round 1's checkpoint."""
    import torch

    from gencorres import stage3
    from gencorres.run import Run

    run = Run(shutil.copytree(fitted, tmp_path / "run"))
    cfg = (run.path / "config.toml").read_text()
    assert "rounds = 1" in cfg  # tiny
    (run.path / "config.toml").write_text(cfg.replace("rounds = 1", "rounds = 2")
                                          .replace("refine_epochs = 20", "refine_epochs = 4"))
    real = stage3._fits_again

    def crash(*a, **k):
        raise RuntimeError("power cut")

    monkeypatch.setattr(stage3, "_fits_again", crash)
    with pytest.raises(RuntimeError, match="power cut"):
        invoke("-q", "refine", run.path, "--force")
    assert stage3.stage_done(run) is None
    state = torch.load(run.stage(3) / "checkpoint.pt", weights_only=False)
    assert state["round"] == 1 and state["epoch"] == 44  # round 1 finished, round 2 not begun
    monkeypatch.setattr(stage3, "_fits_again", real)
    res = invoke("-q", "refine", run.path, "--resume")
    assert res.exit_code == 0, res.output
    state = torch.load(run.stage(3) / "checkpoint.pt", weights_only=False)
    assert state["round"] == 2 and state["epoch"] == 44
    assert [row["epoch"] for row in state["log"]] == list(range(1, 45))  # afresh
    names, T = run.names(), run.template_name()
    again = {n: np.load(run.stage(3) / "again" / f"{n}.npz")["X"] for n in names}
    fits = {n: np.load(run.stage(2) / "fits" / f"{n}.npz")["X"] for n in names}
    assert np.array_equal(again[T], fits[T])
    assert all(not np.allclose(again[n], fits[n]) for n in names if n != T)
    assert json.loads((run.stage(3) / "again" / "round.json").read_text())["round"] == 2
    np.testing.assert_array_equal(stage3._inputs(run, again=True)[1],
                                  np.stack([again[n] for n in names]))
    r3 = json.loads((run.stage(3) / "report.json").read_text())
    assert [r["round"] for r in r3["rounds"]] == [2] and r3["rounds"][0]["pairs"] >= len(names) - 1
    assert run.report()["stage3_rounds"] == r3["rounds"]
    e2, ea = (_fit_error(run, names, f, synth_set) for f in (fits, again))
    print("stage II fits / made again from round 1's generator:",
          {n: (round(100 * e2[n], 2), round(100 * ea[n], 2)) for n in e2})
    from gencorres import progress
    from gencorres.cli import _fit_summary

    monkeypatch.setattr(progress, "QUIET", False)  # `-q` above left it on
    capsys.readouterr()
    _fit_summary(run.path, run.report())
    out = capsys.readouterr().out
    assert f"stage III round 2 learnt from the fits made again from {r3['rounds'][0]['pairs']} " \
        "maps of round 1" in out and "the fits stage III's last round learnt from" in out


def test_maps_with_a_point_cloud_keep_the_generator_s_unless_the_refinement_moved_it_far(
        fitted, tmp_path):
    """[maps] points: "generator" keeps the generator's own map for every pair with a point
    cloud (the consensus and ZoomOut change only the others); "refined" refines them as
    between meshes; "auto" (the default) makes both and keeps the generator's where the
    refined map lies within [maps] points_moved of it (mean distance on B, x100 of
    sqrt(area)), the refined one elsewhere; meshes' pairs are refined whatever it says.
    Bad values are refused."""
    from gencorres import pipeline
    from gencorres.api import match, refinement_summary
    from gencorres.config import for_run
    from gencorres.errors import GencorresError
    from gencorres.geometry.mesh import surface_area
    from gencorres.run import Run

    run, _ = _copy_with_a_cloud(fitted, tmp_path)
    r = Run(run)
    names = r.names()[:3]  # anny_000 and two meshes: two pairs with the cloud, one without
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    cfg = for_run(r)["maps"]
    assert cfg["points"] == "auto" and cfg["points_moved"] == 3.0

    def made(points, **more):
        return pipeline.pair_maps(r, pairs, pipeline.Refiner({**cfg, "points": points,
                                                              **more}))

    cloud = [p for p in pairs if "anny_000" in p]
    maps, infos, raw = made("generator")
    assert all(np.array_equal(maps[p], raw[p]) for p in cloud)
    assert not all(np.array_equal(maps[p], raw[p]) for p in pairs if p not in cloud)
    assert all(infos[p]["why"] == pipeline.POINTS_KEPT for p in cloud)
    assert refinement_summary([infos[p] for p in pairs])["generator_kept"] == len(cloud)
    refined, _, _ = made("refined")
    assert not all(np.array_equal(refined[p], raw[p]) for p in cloud)
    # "auto": each cloud pair's move measured between the refined and the generator's map
    moved = {}
    for Y, X in cloud:
        Y_X, F = r.generated(X)
        V_X = r.input_shape(X).V
        moved[(Y, X)] = 100 * np.linalg.norm(V_X[refined[(Y, X)]] - V_X[raw[(Y, X)]],
                                             axis=1).mean() / np.sqrt(surface_area(Y_X, F))
    assert max(moved.values()) > 0
    limit = float(np.median(list(moved.values())))  # some pairs on each side
    maps, infos, _ = made("auto", points_moved=limit)
    for p in pairs:
        if p in cloud:
            assert abs(infos[p]["points_moved"] - moved[p]) < 1e-3, (p, infos[p], moved[p])
            near = moved[p] <= limit
            assert infos[p]["generator_kept"] == near
            assert np.array_equal(maps[p], raw[p] if near else refined[p]), p
        else:  # meshes: refined, whatever the rule says
            assert "points_moved" not in infos[p] and np.array_equal(maps[p], refined[p])
    kept = sum(moved[p] <= limit for p in cloud)
    assert refinement_summary([infos[p] for p in pairs]).get("generator_kept", 0) == kept
    # `match` (voted on through the others, as `eval`) applies the same rule, and says which
    # map it kept
    out = tmp_path / "a2b.txt"
    res = invoke("match", "anny_000", names[1], out, "--model", run)
    assert res.exit_code == 0, res.output
    T, info = match(run, "anny_000", names[1], return_info=True)
    assert np.array_equal(read_map(out), T)
    assert info["generator_kept"] == (info["points_moved"] <= cfg["points_moved"])
    said = "the generator's own map kept" if info["generator_kept"] else "the refined map kept"
    assert f"{said}: the refinement moved it by {info['points_moved']:.2f}" in res.output
    if info["generator_kept"]:
        assert np.array_equal(T, raw[("anny_000", names[1])])
    for bad in ({"points": "mesh"}, {"points_moved": -1}):
        with pytest.raises(GencorresError, match="points"):
            pipeline.Refiner({**cfg, **bad})


def test_the_generator_s_map_votes_where_a_shape_of_the_pair_has_a_rim():
    """[maps] sync_generator "auto": a pair with a holed scan (a boundary, or loose
    vertices) lets the generator's map vote in its consensus; closed meshes and point
    clouds do not; true and false say so for every pair, and another value is refused."""
    from conftest import sphere

    from gencorres.config import resolve
    from gencorres.errors import GencorresError
    from gencorres.pipeline import Refiner

    V, F = sphere(1.0, 16)
    hole = np.linalg.norm(V - V[np.argmax(V[:, 0])], axis=1) < 0.45
    closed, cloud = (V, V, F, F), (V, V, F, None)
    holed = (V, V, F, F[~hole[F].any(1)])  # the hole's vertices left loose
    keep = np.flatnonzero(~hole)  # the same hole as a boundary: its vertices dropped
    new = np.full(len(V), -1)
    new[keep] = np.arange(len(keep))
    cut = (V[keep], V, F, new[F[~hole[F].any(1)]])
    maps = resolve("tiny")["maps"]
    auto = Refiner(maps)
    assert auto.sync_generator == "auto"
    assert auto.generator_votes("holed", holed, "closed", closed)
    assert auto.generator_votes("closed", closed, "cut", cut)
    assert not auto.generator_votes("closed", closed, "closed", closed)
    assert not auto.generator_votes("cloud", cloud, "closed", closed)
    assert Refiner({**maps, "sync_generator": True}).generator_votes("closed", closed,
                                                                     "cloud", cloud)
    assert not Refiner({**maps, "sync_generator": False}).generator_votes("holed", holed,
                                                                          "cut", cut)
    with pytest.raises(GencorresError, match="sync_generator"):
        Refiner({**maps, "sync_generator": "yes"})


def _torus(R=1.0, r=0.4, n=24, m=12):
    """A closed grid torus (genus 1): V (n m, 3), F (2 n m, 3)."""
    u, v = np.meshgrid(np.arange(n) * 2 * np.pi / n, np.arange(m) * 2 * np.pi / m,
                       indexing="ij")
    V = np.stack([(R + r * np.cos(v)) * np.cos(u), (R + r * np.cos(v)) * np.sin(u),
                  r * np.sin(v)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n), np.arange(m), indexing="ij")
    a, b = i * m + j, ((i + 1) % n) * m + j
    c, d = ((i + 1) % n) * m + (j + 1) % m, i * m + (j + 1) % m
    F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                        np.stack([a, c, d], -1).reshape(-1, 3)])
    return V, F


def test_scans_with_handles_the_template_lacks_vote_equally_in_the_consensus():
    """[maps] sync_votes "auto": a pair with a point cloud, or with a closed mesh that has
    more handles than its generated mesh (limbs merged into the body: its geodesics take
    short cuts, so its distortion ranks maps poorly), votes equally; a closed mesh of the
    template's genus, or one with holes, by its maps' distortion; "equal" and
    "distortion" say so for every shape."""
    from conftest import sphere

    from gencorres.config import resolve
    from gencorres.pipeline import Refiner, has_handles

    S, FS = sphere(1.0, 16)
    T, FT = _torus()
    assert has_handles((T, S, FS, FT))  # a torus fitted by a sphere-topology template
    assert not has_handles((T, T, FT, FT))  # the template has the handle too
    assert not has_handles((S, S, FS, FS))
    assert not has_handles((T, S, FS, FT[5:]))  # open: a rim (the holes' rule instead)
    assert not has_handles((T, S, FS, None))  # a cloud (votes equally all the same)
    maps = resolve("tiny")["maps"]
    auto = Refiner(maps)
    assert auto.votes_equally("merged", (T, S, FS, FT))
    assert auto.votes_equally("cloud", (S, S, FS, None))
    assert not auto.votes_equally("closed", (S, S, FS, FS))
    assert not auto.votes_equally("holed", (T, S, FS, FT[5:]))
    assert Refiner({**maps, "sync_votes": "equal"}).votes_equally("closed", (S, S, FS, FS))
    assert not Refiner({**maps, "sync_votes": "distortion"}).votes_equally(
        "merged", (T, S, FS, FT))


def test_sync_generator_takes_true_false_or_auto_from_a_configuration_file(tmp_path):
    from gencorres.config import resolve
    from gencorres.errors import GencorresError

    for text, value in (("false", False), ("true", True), ('"auto"', "auto")):
        (tmp_path / "c.toml").write_text(f"[maps]\nsync_generator = {text}\n")
        assert resolve("quick", tmp_path / "c.toml")["maps"]["sync_generator"] == value
    (tmp_path / "c.toml").write_text('[maps]\nsync_generator = "yes"\n')
    with pytest.raises(GencorresError, match="sync_generator"):
        resolve("quick", tmp_path / "c.toml")
