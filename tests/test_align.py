"""Rigid pre-alignment (registration/align.py): a collection in random orientations and
scales gets the frames of the aligned one, and the rotations between bodies are those the
true correspondences give."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gencorres.io import Normalization, read_shape, read_vts
from gencorres.registration import align
from gencorres.registration.arap import kabsch


def _bodies(synth_set, n=4):
    paths = sorted((synth_set / "off").glob("*.off"))[:n]
    shapes = [read_shape(p) for p in paths]
    gt = [read_vts(synth_set / "corres" / f"{p.stem}.vts") for p in paths]
    return shapes, gt


def _turned_pair(synth_set, degrees_zx):
    """Two bodies lightened, the second turned by Euler angles (z, x) in degrees, and the
    Kabsch motion of its true correspondences onto the first: (A, B, R_true, t_true)."""
    shapes, gt = _bodies(synth_set, 2)
    Q = Rotation.from_euler("zx", degrees_zx, degrees=True).as_matrix()
    A = align.lighten(shapes[0].V, shapes[0].F, max_vertices=1500)
    B = align.lighten(shapes[1].V @ Q.T, shapes[1].F, max_vertices=1500)
    XA = (shapes[0].V[gt[0]] - A.c) / A.s
    XB = ((shapes[1].V @ Q.T)[gt[1]] - B.c) / B.s
    R_true, t_true = kabsch(XB, XA)  # B -> A
    return A, B, R_true, t_true


def _angle(R) -> float:
    return float(np.degrees(Rotation.from_matrix(R).magnitude()))


def test_a_turned_and_scaled_collection_gets_the_aligned_frames(synth_set):
    shapes, gt = _bodies(synth_set)
    rng = np.random.default_rng(4)
    Q = Rotation.random(len(shapes), random_state=rng).as_matrix()  # (S, 3, 3)
    scale = np.exp(rng.uniform(np.log(0.5), np.log(2.0), len(shapes)))
    shift = rng.normal(0, 1.0, (len(shapes), 3))
    turned = [(k * s.V @ q.T + d, s.F, None)
              for s, q, k, d in zip(shapes, Q, scale, shift, strict=True)]
    f0, i0 = align.frames([(s.V, s.F, None) for s in shapes], max_vertices=1500)
    f1, i1 = align.frames(turned, max_vertices=1500)
    assert i0["reference"] == i1["reference"]  # chosen from intrinsic spectra
    r = i0["reference"]
    errors = []
    for i, s in enumerate(shapes):
        U0 = Normalization(*f0[i]).to_unit(s.V)
        U1 = Normalization(*f1[i]).to_unit(turned[i][0])
        assert np.abs(U0).max() < 0.9 + 1e-9
        # the same shape in the generators' frame, whatever way it was scanned
        assert np.sqrt(((U0 - U1) ** 2).sum(1).mean()) < 0.01, i
        if i != r:
            # the rotation onto the reference is the one the true correspondences give
            R_gt, _ = kabsch(s.V[gt[i]], shapes[r].V[gt[r]])  # (3, 3) body i -> reference
            errors.append(_angle(f0[r][2].T @ f0[i][2] @ R_gt.T))
    # between two poses the "true" rotation is itself loose (a wide step against raised
    # arms: 53 degrees from the whole-body Kabsch fit); most bodies land within 25
    assert np.median(errors) < 25.0 and max(errors) < 70.0, errors
    areas = [align.centre_and_size(Normalization(*f).to_unit(s.V), s.F)[1]
             for f, s in zip(f0, shapes, strict=True)]
    assert np.ptp(areas) < 1e-6  # every shape scaled to the same area


def test_without_rotation_and_rescaling_the_shapes_keep_their_orientation(synth_set):
    shapes, _ = _bodies(synth_set, 3)
    f, info = align.frames([(s.V, s.F, None) for s in shapes], rotate=False, rescale=False)
    assert "reference" not in info
    assert all(np.allclose(R, np.eye(3)) for _, _, R in f)
    assert len({round(k, 9) for _, k, _ in f}) == 1  # one scale for all


def test_a_mirrored_map_gives_the_rotation_and_not_the_body_turned_around():
    """Intrinsic maps cannot tell a body from its mirror image; fitted by a rotation, a
    mirrored map turns the shape around. Composed with the shape's own symmetry map, it
    gives the right rotation. On a shape with an exact mirror plane (x = 0) and no other
    symmetry."""
    from gencorres.geometry.nearest import nearest
    from tests.conftest import sphere

    V, F = sphere(resolution=16)
    V = V * np.array([1.0, 0.5, 2.0])  # like a body: thinner front to back than across
    V[:, 1] += 0.3 * V[:, 2] ** 2  # bent forward: no front-back or up-down symmetry
    V[:, 2] += 0.2 * V[:, 1] ** 3
    sym = nearest(V * [-1.0, 1.0, 1.0], V)  # (n,) each vertex to its mirror image
    assert np.abs(V[sym] - V * [-1.0, 1.0, 1.0]).max() < 1e-9
    Q = Rotation.from_euler("zy", [100, 30], degrees=True).as_matrix()
    A = align.Light(V, F, np.zeros(3), 1.0)
    B = align.Light(V @ Q.T, F, np.zeros(3), 1.0)
    T = sym  # A -> B through the symmetry: a mirrored map
    R_m, _ = align.robust_kabsch(A.V, B.V[T[sym]])  # as candidates() composes it
    assert _angle(R_m.T @ Q) < 1e-6
    from gencorres.registration.arap import kabsch

    R_plain, _ = kabsch(A.V, B.V[T])  # the mirrored map fitted as it is
    assert _angle(R_plain.T @ Q) > 90.0


def test_an_intrinsic_map_places_a_turned_body(synth_set):
    from gencorres.registration import spectral

    shapes, _ = _bodies(synth_set, 1)
    A = align.lighten(shapes[0].V, shapes[0].F, max_vertices=1500)
    Q = Rotation.from_euler("zy", [100, 30], degrees=True).as_matrix()
    B = align.Light(A.V @ Q.T, A.F, A.c, A.s)
    bA, bB = spectral.basis(A.V, A.F, 50), spectral.basis(B.V, B.F, 50)
    R, _, info = align.place(A, B, bA, bB, align.mirror_map(A, bA))
    assert info["chosen"] == "spectral" and info["orientation"] > 0.2
    assert _angle(R @ Q) < 5.0, info  # R turns B back onto A


def test_canonical_frame_turns_with_the_shape():
    from tests.conftest import sphere

    V, F = sphere(resolution=16)
    V = V * np.array([2.0, 1.0, 0.5])
    V[V[:, 0] > 1.5] *= 1.2  # a bump on one end: skewed along the long axis
    V[V[:, 1] > 0.8, 1] *= 1.3  # and one along the middle axis
    L = align.Light(V, F, np.zeros(3), 1.0)
    C = align.canonical(L)
    assert np.isclose(np.linalg.det(C), 1.0)
    Q = Rotation.from_euler("xyz", [40, -70, 15], degrees=True).as_matrix()
    C_turned = align.canonical(align.Light(V @ Q.T, F, np.zeros(3), 1.0))
    assert np.allclose(C_turned @ Q, C, atol=1e-6)


def test_a_normalization_with_a_rotation_round_trips():
    rng = np.random.default_rng(0)
    R = Rotation.random(random_state=rng).as_matrix()
    n = Normalization(np.array([1.0, -2.0, 0.5]), 3.0, R)
    X, N = rng.normal(size=(10, 3)), rng.normal(size=(10, 3))
    assert np.allclose(n.to_input(n.to_unit(X)), X)
    assert np.allclose(n.normals_to_unit(N), N @ R.T)
    back = Normalization.from_dict(n.to_dict())
    assert np.allclose(back.to_unit(X), n.to_unit(X))
    assert "rotation" not in Normalization(np.zeros(3), 1.0).to_dict()  # old runs' format


@pytest.mark.parametrize("with_normals", [True, False])
def test_point_clouds_keep_their_orientation_unless_asked(synth_set, with_normals):
    from gencorres.io import estimate_normals

    shapes, _ = _bodies(synth_set, 3)
    items = [(s.V, s.F, None) for s in shapes[:2]]
    P = shapes[2].V
    items.append((P, None, estimate_normals(P) if with_normals else None))
    f, info = align.frames(items, max_vertices=1500, turnable=[True, True, False])
    C = f[info["reference"]][2]  # the reference's principal frame, which every shape shares
    assert np.allclose(f[2][2], C)
    assert 2 not in info["placed"]


def test_a_template_file_in_any_orientation_is_turned_onto_the_reference(synth_set, tmp_path):
    """`fit --template FILE`: the file is placed as an input would be, so a turned, scaled and
    shifted copy of an input lands where that input lies in the generators' frame."""
    from gencorres import config, prealign
    from gencorres.io import write_off
    from gencorres.run import Run
    from gencorres.stage2 import template_from_file

    shapes, _ = _bodies(synth_set, 4)
    run = Run(tmp_path / "run")
    run.initialize(shapes)
    cfg = config.resolve("tiny")
    cfg["align"]["max_vertices"] = 1500
    (tmp_path / "run" / "config.toml").write_text(config.to_toml(cfg))
    prealign.ensure(run, cfg)
    s = shapes[2]
    q = Rotation.from_euler("xyz", [70, -140, 25], degrees=True).as_matrix()
    write_off(tmp_path / "turned.off", 1.7 * s.V @ q.T + np.array([3.0, -1.0, 0.5]), s.F)
    V, F, norm = template_from_file(run, tmp_path / "turned.off")
    U = run.normalization(s.name).to_unit(s.V)  # the input itself, as stage I saw it
    assert np.array_equal(F, s.F)
    assert np.sqrt(((V - U) ** 2).sum(1).mean()) < 0.02
    back = norm.to_input(V)  # the template's own frame round-trips to the file
    assert np.allclose(back, 1.7 * s.V @ q.T + np.array([3.0, -1.0, 0.5]), atol=1e-6)
    with pytest.raises(Exception, match="must be a mesh"):
        np.savetxt(tmp_path / "cloud.xyz", s.V)
        template_from_file(run, tmp_path / "cloud.xyz")


def test_a_stop_asked_for_during_the_alignment_ends_it_and_records_nothing(synth_set,
                                                                          tmp_path):
    """Ctrl-C or SIGTERM while the shapes are aligned (15 minutes on 12 clouds) stops the
    alignment at its next step, not after it; the run keeps no frames, so the fit aligns
    them again when it continues."""
    from gencorres import config, prealign
    from gencorres.run import Run
    from gencorres.training import Interrupted, StopOnSignal

    shapes, _ = _bodies(synth_set, 3)
    run = Run(tmp_path / "run")
    run.initialize(shapes)
    cfg = config.resolve("tiny")
    with StopOnSignal() as stop:
        stop.requested = True  # as the signal handler sets it
        with pytest.raises(Interrupted, match="during the alignment"):
            prealign.ensure(run, cfg)
    assert "frames" not in run.inputs()


def test_clouds_with_augmentation_meshes_are_placed_on_an_input_as_clouds(synth_set,
                                                                          tmp_path,
                                                                          monkeypatch):
    """A collection of point clouds with `--augment` meshes: the reference is one of the
    inputs and the meshes are aligned through the Poisson meshes of their vertices, as the
    clouds are (a mesh as the reference misplaced most clouds)."""
    from gencorres import config, prealign
    from gencorres.run import Run

    shapes, _ = _bodies(synth_set, 5)
    for s in shapes[:3]:
        np.savetxt(tmp_path / f"{s.name}.xyz", s.V)
    clouds = [read_shape(tmp_path / f"{s.name}.xyz") for s in shapes[:3]]
    run = Run(tmp_path / "run")
    run.initialize(clouds)
    run.set_augment([read_shape(s.path, f"aug_{k}") for k, s in enumerate(shapes[3:])], {})
    cfg = config.resolve("tiny")
    cfg["align"]["max_vertices"] = 1500
    (tmp_path / "run" / "config.toml").write_text(config.to_toml(cfg))
    seen = []
    real = prealign.shape_tuple
    monkeypatch.setattr(prealign, "shape_tuple",
                        lambda s, r, p=False, **kw: seen.append((s.name, p))
                        or real(s, r, p, **kw))
    record = prealign.ensure(run, cfg)
    monkeypatch.undo()
    assert record["reference"] in {s.name for s in clouds}
    assert dict(seen) == {**{s.name: False for s in clouds}, "aug_0": True, "aug_1": True}
    V, F, _ = real(shapes[3], True, True)  # a mesh seen as a cloud: a Poisson mesh
    assert F is not None and len(V) != len(shapes[3].V)
    assert set(run.normalizations()) == {s.name for s in clouds} | {"aug_0", "aug_1"}


def test_the_deformed_test_tells_a_turned_body_from_one_facing_backwards(synth_set):
    """Two bodies in different poses, the second turned 130 degrees: the reference fitted
    onto the placement the true correspondences give scores lower than onto the body
    facing backwards or upside down, each tried from its jittered starts too; a vouched
    candidate that is upside down loses to the others, and a right one is kept. (From one
    start the scores move with it: the true placement by the Kabsch rotation of 1500
    samples scored 2.58 against 2.28 backwards, by that of 5000 samples, 9 degrees away,
    1.90 against 2.30; with the jittered starts 1.55 and 1.59 against 2.26 and 2.30.)"""
    from gencorres.registration import spectral

    A, L, R_true, _ = _turned_pair(synth_set, [130, 20])
    flip = Rotation.from_euler("z", 180, degrees=True).as_matrix()  # facing backwards
    over = Rotation.from_euler("x", 180, degrees=True).as_matrix()  # upside down
    moves = [(R_true, np.zeros(3)), (flip @ R_true, np.zeros(3)), (over @ R_true, np.zeros(3))]
    scores, _ = align.deformed(align.coarse(A), L, moves, jitter=align.DEFORMED_JITTER)
    assert scores[0] < min(scores[1:]) / 1.2, scores
    A_coarse = align.coarse(A)
    # a vouched candidate upside down (candidates give R_AB, with B ~ R_AB A)
    R, _, info = align.place_deformed(A, L, [("spectral", (over @ R_true).T, True)], A_coarse, {})
    assert info["chosen"] != "spectral" and _angle(R @ (over @ R_true).T) > 90.0, info
    bA, bB = spectral.basis(A.V, A.F, 50), spectral.basis(L.V, L.F, 50)
    R0, _, plain = align.place(A, L, bA, bB, align.mirror_map(A, bA))
    R, _, info = align.place(A, L, bA, bB, align.mirror_map(A, bA), A_coarse=A_coarse)
    assert plain["chosen"] == info["chosen"] == "spectral" and np.allclose(R, R0), info


def test_a_placement_in_doubt_is_taken_from_a_shape_that_fits_it_better(synth_set):
    """A second opinion: body B, turned 140 degrees and placed wrong (a poor score), is
    tested again from a trusted shape in its own pose (here a copy of it, placed right),
    and placed by that fit; a shape whose first score is not in doubt keeps its placement.
    Known answer: the Kabsch rotation of B's true correspondences onto the reference."""
    A, B, R_true, t_true = _turned_pair(synth_set, [140, 25])
    wrong = Rotation.from_euler("z", 180, degrees=True).as_matrix() @ R_true
    light = [A, B, B, B]  # 0 the reference; 2 and 3 copies of B, placed right
    R = [np.eye(3), wrong, R_true, R_true]
    t = [np.zeros(3), np.zeros(3), t_true, t_true]
    placed = {1: {"deformed": {"spectral": 2.4}}, 2: {"deformed": {"spectral": 0.5}},
              3: {"deformed": {"spectral": 0.6}}}
    moves_of = {1: [(wrong, np.zeros(3))], 2: [], 3: []}
    work = {"added": 0, "done": 0}  # the progress bar: steps added, then done
    align.second_opinions(light, R, t, placed, moves_of, align.coarse(A), sources=1,
                          screened=3, progress=lambda n: work.update(done=work["done"] + n),
                          more=lambda n: work.update(added=work["added"] + n))
    assert work == {"added": 1, "done": 1}  # one shape in doubt, one source
    assert placed[1]["second_opinion"]["taken"] and placed[1]["second_opinion"]["source"] == 2
    assert _angle(R[1] @ R_true.T) < 20.0, placed[1]
    assert "second_opinion" not in placed[2] and np.allclose(R[2], R_true)


# (first, new) scores of each judge: the reference, then sources 2-5; the first pass
# scored the placement 1.8 (the reference's first)
_ONE_FAR_BETTER = [(1.8, 2.0), (1.5, 0.5), (1.8, 2.0), (1.8, 2.0), (1.8, 2.0)]
_RAW_SCAN = [(1.8, 2.0), (1.36, 1.24), (1.64, 1.40), (1.95, 2.20), (1.44, 1.78)]
_MOST_BETTER = [(1.8, 1.95), (1.6, 1.0), (1.5, 1.2), (1.45, 1.1), (1.6, 2.05)]


@pytest.mark.parametrize("judges, taken", [
    (_ONE_FAR_BETTER, True),   # one source fits it at a third of its first score
    (_RAW_SCAN, False),        # raw scans' anny_004: two prefer it a little, three
                               # (the reference among them) prefer the first more
    (_MOST_BETTER, True),      # holes' anny_010: three sources prefer it clearly
])
def test_a_second_opinion_is_taken_where_its_judges_score_it_lower_on_the_whole(
        monkeypatch, judges, taken):
    """The second opinions' judges weighed, on scripted scores (the deformed test stands
    in: each judge scores a move by whether it is near the first placement or near the
    new one). Shape 1 is in doubt (first score 1.8, placed by ``first``, vouched for by
    the orientation test); shapes 2-5 are the sources, source 2 fits the new placement
    (150 degrees away) best of all. It is taken where the geometric mean of the judges'
    ratios new / first is below 1, whatever the count of judges on each side."""
    rng = np.random.default_rng(0)
    first = Rotation.from_euler("xyz", [20, 40, 10], degrees=True).as_matrix()
    new = Rotation.from_euler("z", 150, degrees=True).as_matrix() @ first
    # each shape its own point count, by which the stand-ins tell the judges apart
    light = [align.Light(rng.normal(size=(60 + 5 * i, 3)), None, np.zeros(3), 1.0)
             for i in range(6)]
    of = {len(light[j].V): judges[0 if j == 0 else j - 1] for j in (0, 2, 3, 4, 5)}

    def scripted(A_coarse, B, moves, geodesic_weight=5.0, jitter=0.0, from_move=True):
        VA = A_coarse[0]
        near_first, near_new = of[len(VA)]
        scores = [near_new if _angle(R @ new.T) < 30 else
                  near_first if _angle(R @ first.T) < 30 else 3.0 for R, _ in moves]
        # where A's vertices landed, in B's frame: Kabsch gives the move back
        return np.array(scores), [(VA - t) @ R for R, t in moves]

    monkeypatch.setattr(align, "deformed", scripted)
    monkeypatch.setattr(align, "coarse", lambda L: (L.V, L.F))
    R = [np.eye(3), first] + [np.eye(3)] * 4
    t = [np.zeros(3)] * 6
    placed = {1: {"deformed": {"spectral": 1.8}, "vouched": True},
              **{j: {"deformed": {"spectral": 0.5}} for j in range(2, 6)}}
    moves_of = {1: [(first, np.zeros(3)), (new, np.zeros(3))]}
    align.second_opinions(light, R, t, placed, moves_of, (light[0].V, None), screened=0)
    opinion = placed[1]["second_opinion"]
    ratio = np.exp(np.mean([np.log(n / f) for f, n in judges]))
    assert opinion["source"] == 2 and opinion["degrees"] > 140, opinion
    assert opinion["ratio"] == pytest.approx(ratio, abs=1e-3) and opinion["taken"] == taken
    assert opinion["prefer"] == sum(n < f for f, n in judges), opinion
    assert _angle(R[1] @ (new if taken else first).T) < 1e-6


def _standing(rng, n: int, up: np.ndarray, lean: float = 0.12) -> list:
    """n rotations about ``up`` by any angle, each leaning a little (a pose): (3, 3) each."""
    return [Rotation.from_rotvec(rng.uniform(0, 2 * np.pi) * up).as_matrix()
            @ Rotation.from_rotvec(rng.normal(size=3) * lean).as_matrix() for _ in range(n)]


def test_the_shared_up_axis_of_standing_shapes_is_found_and_random_ones_share_none():
    rng = np.random.default_rng(3)
    up = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
    upside_down = Rotation.from_rotvec(np.pi * np.array([1.0, 0, 0])).as_matrix()
    R = [np.eye(3), *_standing(rng, 9, up), upside_down, upside_down]  # 10 of 12 standing
    u = align.shared_axis(R)
    assert u is not None and abs(u @ up) > np.cos(np.radians(8)), u
    assert align.tilt(upside_down, u) > 150 and max(align.tilt(Q, u) for Q in R[:10]) < 45
    # in random orientations no direction is kept by three quarters of the placements
    for seed in range(20):
        rand = [np.eye(3), *Rotation.random(11, random_state=seed).as_matrix()]
        assert align.shared_axis(rand) is None, seed
    assert align.shared_axis(R[:8]) is None  # too few shapes to say


@pytest.mark.parametrize("upright_score, taken", [(1.9, True), (3.0, False)])
def test_a_placement_that_tips_the_shared_up_axis_is_tried_upright(monkeypatch,
                                                                   upright_score, taken):
    """Scripted deformed test: shape 1 is placed upside down (score 1.8); among the turns
    about the up axis, the one at 90 degrees scores ``upright_score`` (the others 3.5).
    Within 1.25x of the placement's own score it is taken; a body that fits far worse
    upright (one lying down among standing ones) stays as placed, named as tipped."""
    rng = np.random.default_rng(0)
    up = np.array([0.0, 0.0, 1.0])
    flipped = Rotation.from_rotvec([np.pi, 0, 0]).as_matrix()
    right = Rotation.from_rotvec([0, 0, np.pi / 2]).as_matrix()
    light = [align.Light(rng.normal(size=(50, 3)), np.zeros((1, 3), int), np.zeros(3), 1.0)
             for _ in range(3)]

    def scripted(A_coarse, B, moves, geodesic_weight=5.0, jitter=0.0, from_move=True):
        scores = [1.8 if _angle(R @ flipped.T) < 1 else
                  upright_score if _angle(R @ right.T) < 1 else 3.5 for R, _ in moves]
        return np.array(scores), [(A_coarse[0] - t) @ R for R, t in moves]

    monkeypatch.setattr(align, "deformed", scripted)
    R, t = [np.eye(3), flipped, np.eye(3)], [np.zeros(3)] * 3
    placed = {1: {}, 2: {}}
    align.upright(light, R, t, placed, (light[0].V, None), up, [False, True, True])
    record = placed[1]["upright"]
    assert record["tilt"] == 180.0 and record["first"] == 1.8 and record["taken"] == taken
    assert _angle(R[1] @ (right if taken else flipped).T) < 1e-6
    assert "upright" not in placed[2]  # standing already: not tried


def test_a_body_facing_backwards_is_turned_round_by_judges_cleared_first(monkeypatch):
    """Scripted deformed test: every shape's truth is the identity; shapes 3 and 5 are
    placed turned 180 degrees about the up axis, and 3 is the second best-scored, so a
    judge. A judge fits a shape better (1.0 against 1.3) where the two face the same way
    (a judge placed facing backwards prefers the others turned too); the reference barely
    tells (1.0 against 1.02). Judges are cleared best first: 2 by the reference alone
    (kept, the ratio within 5 % of 1: near), 3 by the reference and 2 (turned round), 4
    by all of them (kept); then 5, the one not a judge (turned round)."""
    rng = np.random.default_rng(1)
    up = np.array([0.0, 0.0, 1.0])
    H = align.half_turn(up)
    assert np.allclose(H @ up, up) and np.allclose(H @ [1, 0, 0], [-1, 0, 0])
    light = [align.Light(rng.normal(size=(40 + 5 * i, 3)), np.zeros((1, 3), int),
                         np.zeros(3), 1.0) for i in range(6)]
    by_size = {len(L.V): k for k, L in enumerate(light)}

    def scripted(A_coarse, B, moves, geodesic_weight=5.0, jitter=0.0, from_move=True):
        j = by_size[len(A_coarse[0])]  # the judge, and whether it is placed turned
        judge_turned = not np.allclose(A_coarse[0], light[j].V)
        agree, differ = (1.0, 1.02) if j == 0 else (1.0, 1.3)
        scores = [agree if (_angle(Rm) > 90) == judge_turned else differ for Rm, _ in moves]
        return np.array(scores), [A_coarse[0] for _ in moves]

    monkeypatch.setattr(align, "deformed", scripted)
    monkeypatch.setattr(align, "coarse", lambda L: (L.V, L.F))
    R = [np.eye(3), np.eye(3), np.eye(3), H, np.eye(3), H]
    t = [np.zeros(3)] * 6
    placed = {i: {"deformed": {"spectral": s}} for i, s in
              zip(range(1, 6), (2.0, 0.5, 0.6, 0.7, 1.5), strict=True)}
    work = {"added": 0, "done": 0}
    align.facing(light, R, t, placed, (light[0].V, None), up, judges=3,
                 progress=lambda n: work.update(done=work["done"] + n),
                 more=lambda n: work.update(added=work["added"] + n))
    assert work == {"added": 5, "done": 5}
    assert all(_angle(Ri) < 1e-6 for Ri in R), [_angle(Ri) for Ri in R]
    f = {i: placed[i]["facing"] for i in placed}
    assert [f[i]["taken"] for i in (1, 2, 3, 4, 5)] == [False, False, True, False, True]
    assert f[2]["judges"] == 1 and f[2]["near"] and f[2]["ratio"] == pytest.approx(1.02)
    assert f[3]["judges"] == 2 and f[4]["judges"] == 3 and f[5]["judges"] == 4
    assert f[5]["ratio"] == pytest.approx(np.exp(np.mean(np.log([1 / 1.02] + [1 / 1.3] * 3))),
                                          abs=1e-4)


def _scripted_ensure(synth_set, run_dir, monkeypatch, how: dict, cfg=None):
    """prealign.ensure on three bodies with ``align.frames`` scripted to say ``how``:
    -> (the record, the shapes' names, the keywords frames was asked with, the config)."""
    from gencorres import config, prealign
    from gencorres.run import Run

    shapes, _ = _bodies(synth_set, 3)
    run = Run(run_dir)
    run.initialize(shapes)
    cfg = config.resolve("tiny") if cfg is None else cfg
    asked = {}

    def scripted(seen, **kw):
        asked.update(kw)
        return [(np.zeros(3), 1.0, np.eye(3))] * len(seen), how

    monkeypatch.setattr(align, "frames", scripted)
    record = prealign.ensure(run, cfg)
    return record, [s.name for s in shapes], asked, cfg, run


def test_turned_round_and_unsure_placements_are_named(synth_set, tmp_path, monkeypatch,
                                                     caplog):
    """What the facing test says reaches inputs.json and the log by name: the shapes
    turned round, and a shape whose judges could barely tell which way it faces (a
    warning telling the user to look at it); ``[align] facing = false`` asks for none."""
    import logging

    how = {"reference": 0, "facing_axis": "shared up", "placed": {
        1: {"chosen": "screened0", "facing": {"ratio": 0.88, "judges": 5, "taken": True,
                                              "near": False}},
        2: {"chosen": "spectral", "facing": {"ratio": 1.012, "judges": 5, "taken": False,
                                             "near": True}}}}
    with caplog.at_level(logging.INFO, logger="gencorres"):
        record, names, asked, cfg, run = _scripted_ensure(synth_set, tmp_path / "run",
                                                          monkeypatch, how)
    assert asked["face"] is True
    assert record["turned_round"] == [names[1]] and record["facing_unsure"] == [names[2]]
    assert run.inputs()["align"]["turned_round"] == [names[1]]
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any(names[2] in m and "(ratio turned / placed 1.012, kept as placed)" in m
               for m in warned), warned
    cfg["align"]["facing"] = False
    _, _, asked, _, _ = _scripted_ensure(synth_set, tmp_path / "run2", monkeypatch, how, cfg)
    assert asked["face"] is False


def test_a_shape_left_tipped_against_the_shared_up_axis_is_named(synth_set, tmp_path,
                                                                  monkeypatch, caplog):
    """What the alignment says of the upright tries reaches inputs.json and the log by
    name: the inputs' up axis, the shapes turned upright, and a shape that stays tipped
    (a warning telling the user to look at it). The alignment itself is scripted."""
    import logging

    how = {"reference": 0, "up_axis": [0.0, 0.0, 1.0], "placed": {
        1: {"chosen": "spectral", "upright": {"tilt": 150.0, "first": 1.1, "score": 1.2,
                                              "taken": True, "degrees": 170.0}},
        2: {"chosen": "spectral", "upright": {"tilt": 120.0, "first": 0.9, "score": 2.4,
                                              "taken": False}}}}
    with caplog.at_level(logging.INFO, logger="gencorres"):
        record, names, asked, cfg, run = _scripted_ensure(synth_set, tmp_path / "run",
                                                          monkeypatch, how)
    assert asked["shared_up"] == [True, True, True] and asked["vote"] == 1.0
    assert record["up_axis"] == [0.0, 0.0, 1.0]
    assert record["upright"] == [names[1]] and record["tipped"] == [names[2]]
    assert run.inputs()["align"]["tipped"] == [names[2]]
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any(names[2] in m and "tipped 120 degrees" in m for m in warned), warned
    cfg["align"]["upright"] = False  # the test off: no shape votes
    _, _, asked, _, _ = _scripted_ensure(synth_set, tmp_path / "run2", monkeypatch, how, cfg)
    assert asked["shared_up"] is None


def test_clouds_and_scans_with_holes_are_doubtful_whole_meshes_are_not(sphere_mesh):
    from gencorres.io import Shape
    from gencorres.prealign import doubtful

    V, F = sphere_mesh
    assert not doubtful(Shape("whole", "whole.off", V, F), True)
    assert doubtful(Shape("cloud", "cloud.xyz", V, None), True)
    # clouds that keep their orientation ([align] points = false) are not placed at all
    assert not doubtful(Shape("cloud", "cloud.xyz", V, None), False)
    assert doubtful(Shape("holed", "holed.off", V, F[F.min(1) > 5]), True)  # a cap cut away


def test_a_scan_with_holes_is_aligned_through_its_closed_surface_where_asked(sphere_mesh):
    """[align] holes = "close": the alignment sees a mesh with a rim through the watertight
    surface through it (on the sphere with a cap cut away: no rim left, and it lies on the
    sphere), still as a shape in doubt; a whole mesh, or "keep", is seen as it is."""
    from gencorres.config import resolve
    from gencorres.errors import GencorresError
    from gencorres.geometry.mesh import rim
    from gencorres.io import Shape
    from gencorres.prealign import doubtful, shape_tuple

    V, F = sphere_mesh
    holed = Shape("holed", "holed.off", V, F[F.min(1) > 5])
    Vc, Fc, N = shape_tuple(holed, True, close_holes=True)
    assert N is None and not rim(len(Vc), Fc).any()
    assert np.abs(np.linalg.norm(Vc, axis=1) - 1.0).max() < 0.05
    assert doubtful(holed, True)  # still placed by the deformed test
    kept = shape_tuple(holed, True, close_holes=False)
    assert kept[0] is holed.V and kept[1] is holed.F
    whole = shape_tuple(Shape("whole", "whole.off", V, F), True, close_holes=True)
    assert whole[0] is V and whole[1] is F
    with pytest.raises(GencorresError, match=r"\[align\] holes = 'open'"):
        resolve(overrides={"align": {"holes": "open"}})


def test_a_new_file_placed_facing_backwards_is_turned_round_by_the_runs_inputs(
        synth_set, tmp_path, monkeypatch):
    """``match`` of a new file weighs its placement against its turn as the fit weighed
    the inputs' (prealign.facing_for): a turned copy of an input, placed through the
    deformed test and then turned round on purpose (the placement wrapped to face
    backwards), is turned back by the reference and the inputs the deformed test placed
    (one of them the body it copies), and lands where that input does; with ``[align]
    facing = false`` it stays turned."""
    from gencorres import config, prealign
    from gencorres.io import Shape
    from gencorres.run import Run

    shapes, _ = _bodies(synth_set, 3)
    run = Run(tmp_path / "run")
    run.initialize(shapes)
    cfg = config.resolve("tiny")
    cfg["align"]["max_vertices"] = 1500  # the deformed tests on small meshes: quicker
    record = prealign.ensure(run, cfg)
    for name in record["placed"]:  # as if the deformed test had placed the other inputs
        record["placed"][name]["deformed"] = {"spectral": 1.0}
    run.set_frames(run.normalizations(), record)
    place = align.place

    def backwards(A, B, *args, **kw):  # the real placement, then turned round
        R, t, info = place(A, B, *args, **kw)
        H = align.half_turn(align.principal_axes(A)[0][0])
        return H @ R, H @ t, info

    monkeypatch.setattr(align, "place", backwards)
    monkeypatch.setattr(prealign, "doubtful", lambda s, points: True)
    s = shapes[1]
    Q = Rotation.from_euler("xz", [40, 110], degrees=True).as_matrix()
    copy = Shape("copy", s.path, 1.3 * s.V @ Q.T - 2.0, s.F)
    U = run.normalization(s.name).to_unit(s.V)

    def landed(c):
        return float(np.sqrt(((U - prealign.frame_for(run, copy, c).to_unit(copy.V)) ** 2)
                             .sum(1).mean()))

    on = landed(cfg)
    cfg["align"]["facing"] = False
    off = landed(cfg)
    assert on < 0.02 and off > 0.1, (on, off)
