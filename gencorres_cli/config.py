"""Profiles and configuration: every value has a default in a profile, any can be
overridden in a TOML file (``--config``), and the resolved configuration is written to the
run folder with every default spelled out."""

from __future__ import annotations

import copy
from pathlib import Path

import tomllib

from gencorres.errors import GencorresError

_STAGE1_QUICK = {
    "latent": 64,  # latent dimension d
    "width": 192,  # decoder width
    "layers": 6,  # decoder hidden layers (skip connection at the middle)
    "encoder_width": 128,
    "n_surface": 8192,  # cached surface samples per shape
    "n_query": 16384,  # cached off-surface samples per shape
    "enc_points": 1024,  # points given to the encoder per step
    "batch_points": 1536,  # query points per shape per step
    "batch": 8,  # shapes per step
    "epochs": 700,
    "lr": 1e-3,
    "lr_decay_start": 0.7,  # fraction of the epochs after which the learning rate decays
    "lr_final": 0.1,  # ... exponentially, to this fraction of lr at the last epoch
    "grad_weight": 0.1,  # SALD gradient term
    # clip each step's gradient norm to this multiple of its running mean (0 = off): rare
    # regularizer evaluations with an outlying r_cyc otherwise throw the decoder off
    "clip_grad": 2.0,
    "kl_weight": 1e-5,  # SALD latent regularizer (SALD: 1e-3; collapses the latents here)
    "geo": True,  # r_geo
    "cycle": True,  # r_cyc
    "arap_only": False,  # L_bar = L_arap (the paper's ablation)
    # the paper's values (its r_geo carries a Vol(B_d)/d factor we drop, and r_cyc divides by
    # eps once, so the effective scales differ); they need clip_grad (docs/benchmarks.md)
    "lambda_geo": 1e-3,
    "lambda_cyc": 1e-4,
    "eps_cyc": 1e-3,
    # a regularizer evaluation above reg_cap x the median of its last reg_window values
    # pulls only as hard as one at that cap (0 = off): r_geo is heavy-tailed (latents whose
    # mesh is thin or torn give 10-100x the median), and those evaluations alone inflated a
    # point cloud's generator (docs/benchmarks.md, "Stage I on clouds")
    "reg_cap": 3.0,
    "reg_window": 32,
    "alpha": 10.0,  # L_bar = alpha L_arap + L_acap
    "mu": 1e-4,  # damping of the quadratic program
    "norm": "trace",  # 'trace' (the paper) or 'nuclear' (the authors' code)
    "n_dirs": 0,  # latent directions for Hutchinson traces; 0 = exact traces
    "reg_start": 0.5,  # fraction of the epochs trained before the regularizers start
    "reg_every": 4,  # steps between regularizer evaluations
    "reg_latents": 1,  # latents per regularizer evaluation and process (N ranks: N of them)
    # marching-cubes grid for the regularizer's meshes: coarser grids lose thin limbs from
    # the largest component, and r_geo never sees them
    "reg_grid": 64,
    "reg_faces": 2000,  # faces of the simplified regularizer mesh (the paper: 2000)
    "grid": 64,  # marching-cubes grid for outputs
    "checkpoint_every": 50,  # epochs between checkpoints
    # optimizer steps in all; 0 = as many as `epochs` epochs over the inputs alone take, so
    # that augmentation shapes ([augment]) cost no more steps, only more variety per step
    "steps": 0,
    # with augmentation shapes, the share of each batch that is the user's inputs (0 = a
    # plain shuffle of all shapes, where 12 inputs among 48 are a quarter of every batch)
    "input_share": 0.5,
    # a point cloud's SALD distances: to its screened-Poisson mesh ("poisson"; the points
    # where Poisson gives nothing) or to the nearest of its points ("points"). With the
    # regularizers on, the generator trained on the points lay 0.02 outside 25-50 % of
    # the body (meshes 1-6 %; Poisson 5-22 %): docs/benchmarks.md, "Stage I on clouds"
    "points_target": "poisson",
    # a scan with holes (or a missing hand or foot): SALD distances to the watertight
    # surface through it ("close": models/meshing.closed_surface, as stage II's template;
    # on hard12's holed scans over two seeds the generator's maps 6.45 against 7.37) or to
    # the open scan as it is ("keep"): docs/benchmarks.md, "Stage I on scans with holes"
    "holes": "close",
    "seed": 0,
    "threads": 0,  # torch CPU threads; 0 = torch's default (all cores)
}

_STAGE2 = {
    "steps": 10,  # intermediate shapes on each latent line (the paper: T = 10)
    "grid": 64,  # marching-cubes grid of the intermediate shapes
    "path_faces": 12000,  # faces of each intermediate shape after simplification
    "template_faces": 12000,  # the template is simplified to this many faces
    # where the medoid input is a point cloud, its template: "poisson" (a Poisson mesh of
    # its points, normals oriented by the generator's surface) or "generator" (the
    # generator's surface at its latent, marching cubes at twice stage I's grid)
    "template_from_points": "poisson",
    # where the template candidate is a scan with holes (or a missing hand or foot):
    # "close" makes the template the watertight surface through it (screened Poisson of
    # samples of it; holes filled, a stump capped), "keep" takes the scan as it is
    "template_holes": "close",
    # inputs nearest the medoid of the codes that may be the template: the one with the
    # fewest handles and holes wins (merged limbs carry into every fit), the nearest on a tie
    "template_candidates": 4,
    # true: a point cloud whose Poisson mesh leaves more than 2 % of its points off (a hand
    # or a limb cut off) ranks after every whole candidate, and where the first candidates
    # are all cut the search goes on through up to 3x as many for a whole one
    # (stage2.template_rank); none whole: the choice of false. On hard12's 5k clouds (the
    # medoid's mesh 9.5 % cut, a whole one 5th nearest) all pairs x100 4.56 -> 4.12 final,
    # 10.72 -> 7.16 the generator's, 10 of 12 bodies better, on the same stage I; on their
    # 2k clouds (all cut) taking the least cut one far from the medoid went 5.77 -> 12.47,
    # hence the fallback (docs/benchmarks.md, "Cloud templates cut at a wrist", "A whole
    # cloud as the template")
    "template_whole": True,
    "knn": 25,  # neighbours in the fallback graph (the paper: 25 for humans)
    # a failed fit is refitted from this many passed shapes (the last hop of its shortest
    # path in that graph, then its nearest passed codes; a shape that its neighbour refit
    # made fail is none of them), the best score kept
    "fallback_parents": 3,
    # rounds of that fallback: each later one refits what still fails from the shapes the
    # round before made pass (a path through several refitted neighbours). 1: one hop. On
    # hard12's clouds a second round made the one named fit pass, but worse than the
    # failed one (true error 0.046 -> 0.101 sqrt(area)): not the default
    "fallback_rounds": 1,
    # each fit that passed is refitted from the first-pass fits of this many passed shapes
    # nearest its code; a refit that passes and scores lower replaces it, or one whose only
    # failure is ambiguity that scores more than ambiguous_margin lower, named (the template's
    # starts can land a limb of a cloud whose arms touch the body on the torso, and the fit
    # pass the test: docs/benchmarks.md, "Stage II: passed fits refitted from their
    # neighbours"). 0: off. Each costs one fit per shape
    "neighbour_refits": 2,
    # last, every fit made again from the collection's maps: each shape's map to the
    # template's input refined (ZoomOut) and voted on as `eval`'s maps are ([maps]), and
    # the template deformed as rigidly as possible onto where they put its vertices; stage
    # III learns from these (stage2/mapped). On the same stage I and II, all pairs,
    # generator / final: hard12's raw scans 9.54 / 2.98 -> 3.04 / 2.80, its 5k clouds 7.16
    # / 4.12 -> 4.32 / 3.00; costs the maps of the check's hub pairs once more (40-50 pairs
    # on 12 shapes; docs/benchmarks.md, "Stage II's fits made again from the maps")
    "from_maps": True,
    "max_residual": 1.0,  # quality test: mean distance to the input, in mean edge lengths
    "min_coverage": 0.5,  # quality test: share of template vertices with a kept pair
    "max_distortion": 0.25,  # quality test: mean |log edge-length ratio| from the template
    # quality test: geodesic distortion of the fit's map template -> input (sees a part of
    # the template on the wrong part of the input; geometry/geodesic.isometry_distortion)
    "max_geodesic": 0.10,
    # ... and on point clouds (their kNN-graph geodesics run higher: at 0.10 it named right
    # clouds, 0.11-0.14), a limit of their own: right clouds measured at 0.05-0.16, wrong
    # ones at 0.16-0.17, one of them passed in silence without it (docs/benchmarks.md,
    # "Point clouds with augmentation"); geodesic_on_points = true holds clouds to
    # max_geodesic instead
    "max_geodesic_points": 0.15,
    "geodesic_on_points": False,
    # quality test: a fit is in doubt where another hypothesis scores within this share of
    # it (a rigid restart's score counted with the turn margin) yet lies `ambiguous_apart`
    # x sqrt(area) away on average: the score cannot decide between two different fits
    "ambiguous_margin": 0.10,
    "ambiguous_apart": 0.05,
    # ... or where one that is no rigid restart scores within `ambiguous_far_margin` yet
    # lies `ambiguous_far_apart` away: the other starts put the fit somewhere else entirely
    "ambiguous_far_margin": 0.50,
    "ambiguous_far_apart": 0.15,
    # ... or where two of them score within this share (1.0: under twice its score) and
    # both lie `ambiguous_far_apart` away: the fit is outvoted by the other starts
    "ambiguous_outvoted_margin": 1.0,
    "direct": True,  # also fit straight to the input; keep whichever fit scores better
    # more hypotheses (rigid restarts of the template, the spectral start): "doubt" where the
    # best fit's geodesic distortion is above `doubt`, "always", or "off"
    "hypotheses": "doubt",
    "doubt": 0.05,
    # among them, the start from a map from scratch (WKS functional map; a point cloud's
    # goes through a Poisson mesh of its points, oriented by the generator's surface)
    "spectral": True,
    # ... a point cloud's: "poisson", or "least_distorted" of four maps (through its
    # Poisson mesh and the generator's surface, each also refined by ZoomOut in the cloud's
    # basis: stage2.cloud_spectral_start). Off: on hard12's clouds its starts were better
    # (true error 0.150 -> 0.130, 0.140 -> 0.111 with true normals) but the fitted
    # hypotheses and the kept fits nearly the same, for 15 % more of stage II's time on a
    # cloud in doubt (docs/benchmarks.md, "the spectral start chosen among four maps")
    "spectral_points": "poisson",
    "geodesic_weight": 5.0,  # a hypothesis' score: fit_score + this x geodesic distortion
    # a rigid restart (turn1, turn2) is kept only where its score is this share below the
    # best of the others: the shapes are turned onto one reference before stage I, so a
    # large turn is the unlikely answer (on the hard set's point clouds a turn that won by
    # 0.3 % put the body back to front, 73.5 against the path's 19.2); 0 in a run that did
    # not turn its shapes ([align] rotate = false)
    "turn_margin": 0.05,
    # partial scans (a mesh with a boundary: holes, a missing hand): no template vertex is
    # pulled onto the input's rim (the hole's edge, where the closest point of everything
    # over the gap lands), and the geodesic test leaves out the pairs that land there
    "partial": True,
    "workers": 0,  # parallel shape fits; 0 = the number of cores
}

_STAGE3_QUICK = {
    "latent": 32,  # auto-decoder code dimension
    # the inputs' codes: 'free' (an auto-decoder's, started at the PCA of the stage II
    # results and learned) or 'encoder' (stage I's encoder codes mu_i = h^psi(S_i), held
    # fixed, as in the paper; `latent` is then stage I's). 'encoder' on hardB: generator's
    # maps 2.44 -> 3.73, final 1.79 -> 1.78 (docs/benchmarks.md, "Stage III tied to the
    # encoder's codes")
    "codes": "free",
    "width": 32,  # Chebyshev channels (coarse to fine: 2w, w, w, w/2)
    "levels": 4,  # coarser levels of the template (the paper: 4)
    "regress_epochs": 100,  # regression onto the stage II results (the paper's init)
    "refine_epochs": 300,  # Chamfer to the inputs + lambda_d r_d
    "batch": 8,
    "lr": 1e-3,
    "latent_lr": 1e-2,
    "lambda_d": 1.0,  # weight of r_d relative to the Chamfer term (see stage3.py)
    # weight of the regression to stage II's fits kept during refinement (relative to the
    # Chamfer term), on the part of each vertex's displacement in the fit's tangent plane
    # only (anchor_tangent; the Chamfer term may still move it along the normal:
    # mesh_generator.anchor_term). Without it the Chamfer term slides the vertices along
    # the surface, away from the correspondences that the fits made again from the maps
    # ([stage2] from_maps) carry: with it, on the same stages I and II, all pairs,
    # generator / final: hard12's raw scans 3.04 / 2.80 -> 2.81 / 2.77, its 5k clouds 4.32
    # / 3.00 -> 3.80 / 2.99 (the whole displacement anchored: 3.90 / 3.02; on the fits
    # before from_maps existed, the whole displacement: the clouds' final 4.01 -> 4.39);
    # docs/benchmarks.md, "Stage III held to the fits made again from the maps"
    "anchor": 1.0,
    "anchor_tangent": True,
    # rounds of training: after each but the last, the maps between its generated meshes
    # make every fit again (as [stage2] from_maps does from stage II's fits) and the next
    # round learns from those (stage3.py). 2 on hard12, all pairs, the generator's maps:
    # 5k clouds 3.80 -> 2.73, clean meshes 2.44 -> 1.94 (final 1.94 -> 1.93), merged-limb
    # scans 2.57 -> 2.58; stage III's minutes twice, plus the maps (docs/benchmarks.md,
    # "Stage III in two rounds"). Under torchrun, or with a template file: one round
    "rounds": 2,
    "n_dirs": 2,  # random latent directions per shape for r_d
    # r_d also at latents between and around the codes (on the line through each batch code
    # and a random other, t in [-0.2, 1.2]), with this weight relative to r_d at the codes
    # (0: at the codes only). Off by default: at 1 on the hard set it changed neither the
    # generator's maps (12.25 -> 12.25) nor the final ones (2.59 -> 2.62) and made stage
    # III 2.7x slower (docs/benchmarks.md, "Stage III between the codes")
    "between": 0.0,
    "fd_step": 1e-2,  # finite-difference step of J v
    "norm": "trace",  # 'trace' or 'nuclear', as in stage I
    "acap_every": 25,  # epochs between recomputations of L_acap at the generated meshes
    "checkpoint_every": 50,
    "match_steps": 200,  # `match` of a new file: Adam steps of regression, then of Chamfer
    "seed": 0,
    "threads": 0,
}

# unorganized shapes that stages I and II also learn from (gencorres/augment.py)
_AUGMENT = {
    "n": 0,  # synthetic anny bodies placed in the inputs' frame (`fit --augment N`)
    "dir": "",  # a folder of the user's own unlabelled shapes (`fit --augment-from DIR`)
    "seed": 0,
}

# rigid pre-alignment before stage I (gencorres/prealign.py, registration/align.py)
_ALIGN = {
    "rotate": True,  # turn every mesh onto one reference (intrinsic map + Kabsch)
    "rescale": True,  # scale every shape to the same surface area
    # turn point clouds too, each through a Poisson mesh of its points (their own
    # Laplacian placed a third of the hard set's clouds 110-180 degrees off; the Poisson
    # meshes, since normals are signed from outside, 10 of 11 within 48); off: they keep
    # their input orientation
    "points": True,
    # point clouds and scans with holes (inputs only) placed by the deformed test: the
    # reference fitted by ARAP onto each candidate placement, the best fit's placement
    # kept (within 45 degrees on hard12: clouds 8 -> 11 of 12, scans with holes 8 -> 12)
    "deformed": True,
    # a scan with holes seen through the watertight surface through it (as stage I and
    # stage II's template see it), still placed by the deformed test: on raw scans
    # (conditions.py `scan`: noise handles, six holes, turned) the scan as it is placed 5
    # of 12 43-177 degrees off, closed 1 (173); hard12's scans with holes and a missing
    # hand or foot: all 12 within 35 degrees (docs/benchmarks.md, "Raw scans: the
    # alignment through the closed surface"). "keep": the scan as it is
    "holes": "close",
    # the placements the deformed test is least sure of (best score above the median)
    # tested again with the best-placed shapes as the source (registration/align.py,
    # second_opinions): a pose far from the reference's fits badly from every start
    "second_opinions": True,
    # a second opinion's placement is taken only where its judges (each source and the
    # reference, fitted onto both placements) score it lower than the first: the
    # geometric mean of their ratios new / first below this
    "vote": 1.0,
    # where the inputs share an up axis (at least 10 of them, three quarters placed within
    # 45 degrees of keeping it: scanned standing, in any heading), a placement that tips it
    # over by more than 90 degrees is tried again upright (turns about that axis through
    # the deformed test) and turned so where that scores within 1.25x; one that stays
    # tipped is named (registration/align.py, upright)
    "upright": True,
    # every placement by the deformed test weighed against itself turned 180 degrees
    # about the up axis (the shared one, else the reference's longest axis): a body facing
    # backwards was every alignment error measured, and it passes stage II in silence. The
    # reference and the 4 best-placed shapes judge (cleared first, best first); the turn is
    # taken where the geometric mean of their ratios turned / placed is below 1 / 1.05, and
    # a ratio within 5 % of 1 either way is kept and named (registration/align.py, facing)
    "facing": True,
    "max_vertices": 4000,  # shapes are decimated / subsampled to this for the alignment
}

# maps between shapes (`match`, `eval`): the generator's map refined by ZoomOut
_MAPS = {
    "refine": "zoomout",  # 'zoomout' or 'none'
    # ZoomOut's first basis sizes, one refined candidate each: 5 can move whole limbs, 15
    # is the fallback where 5 lands on the mirror-image map (registration/spectral.py)
    "k_init": "5,15",
    "k_fine": 20,  # steps of 1 up to here, then of `step`
    # the last basis size. 150 rather than 100: on hard poses ZoomOut's own fixed point
    # (started from the truth) is 1.91 against 2.10, and `eval` on hard12's meshes gives
    # 1.98 against 2.13 all pairs (docs/benchmarks.md, "The refinement's final basis
    # size"); 200 rather than 150 since the voted maps are polished (`polish`): the
    # refined maps' consensus, all pairs, clean meshes 1.925 -> 1.901, merged-limb scans
    # 2.565 -> 2.499, holed scans 4.406 -> 4.336 (docs/benchmarks.md, "The voted maps
    # polished"). The cost: benchmarks/bench_refine.py
    "k_final": 200,
    "step": 5,
    "check": True,  # choose between the candidates and the generator's map by geodesics
    # a map from scratch (WKS functional map + ZoomOut; registration/spectral.from_scratch)
    # where ours is in doubt ("doubt": its geodesic distortion above scratch_doubt, or a
    # shape of the pair failed its fit), for every pair ("always"), or never ("off"); it
    # replaces ours where it keeps orientation and is under scratch_ratio x as distorted
    "scratch": "doubt",
    "scratch_doubt": 0.05,
    "scratch_ratio": 1.0,
    # the map from scratch for point clouds too, between Poisson meshes of their points;
    # off: on a tiny-profile check it made the maps worse (docs/benchmarks.md)
    "scratch_points": False,
    # the last step of each pair's refinement (before the consensus): ZoomOut steps at
    # k_final whose nearest-neighbour step also asks the map to be smooth in space
    # (registration/spectral.zoomout_smooth), with this weight on the coordinates (0: off).
    # On the hard set's vertex-only clouds 5.33 -> 4.01 x100 all pairs, clean meshes 1.98
    # -> 1.96, merged-limb scans 6.61 -> 6.62 (docs/benchmarks.md, "The final maps
    # smoothed in space")
    "smooth": 3.0,
    "smooth_steps": 10,
    # over a collection of pairs (eval): each map replaced by the consensus (per vertex,
    # the geometric median) of itself and the maps composed through the other shapes
    "sync": True,
    # how the paths vote: "equal", weighted by "distortion" (1 / cost^2, cost the sum of
    # the legs' isometric distortions), or "auto": weighted, but a pair with a point cloud
    # in a leg (its distortion is measured on a kNN graph) or a closed scan with handles
    # the template lacks (merged limbs: its geodesics take short cuts) votes equally; and
    # how many rounds (each round's maps the legs of the next). Refined maps of finished
    # runs, all pairs, x100, one round -> two, weighted: clean meshes 1.94 -> 1.92,
    # faust20 (12 shapes) 1.38 -> 1.37, merged-limb scans 2.70 -> 2.62; 5k clouds equal
    # votes, two rounds 4.36 against 5.00 weighted once (docs/benchmarks.md, "The
    # consensus: equal votes on clouds, two rounds"); merged-limb scans weighted -> "auto"
    # 2.62 -> 2.57 on two fits (`eval` of the second 2.62 -> 2.58); holed scans (they keep
    # the weights) 4.41, equal 4.56 (docs/benchmarks.md, "Merged scans vote equally")
    "sync_votes": "auto",
    "sync_rounds": 2,
    # the generator's own map of a refined pair votes in the pair's consensus beside the
    # refined map (weighted by its own distortion, as the refined map by its; no leg of
    # other paths): true, false, or "auto": where either shape is a mesh with a rim (holes,
    # a missing part), whose bent Laplacian basis makes ZoomOut err where the generator
    # does not. The same refined maps, all pairs x100, off -> on: hard12's holed scans
    # 4.82 -> 4.39 (the generator's maps alone 4.56); the tiny profile's 6 clean bodies
    # 2.79 -> 2.38; but hard12's merged-limb scans 2.62 -> 2.72 (one body whose fit was off
    # in a part, repaired by the refinement and the paths, pulled back: +1.07 on its 11
    # pairs), so "auto" leaves watertight meshes and clouds as they were
    # (docs/benchmarks.md, "The generator's map votes too")
    "sync_generator": "auto",
    # maps with a point cloud: "generator" (the generator's own map, through the template,
    # not refined), "refined" (ZoomOut and the consensus, as between meshes), or "auto":
    # both made, and the generator's kept unless the refinement moved it by more than
    # points_moved (the mean distance between the two maps' points on B, x100 of
    # sqrt(area), the errors' unit). A cloud's Laplacian basis (tufted local triangulations
    # across touching limbs) gives ZoomOut a fixed point off the truth (from the true maps
    # themselves 3.07 on hard12's 5k clouds; meshes 2.07), so its small moves are bias and
    # its large ones corrections. All pairs, x100, generator / refined / auto: 5k clouds
    # 2.73 / 2.98 / 2.73, the held-out layout's clouds 2.01 / 2.24 / 2.01, 2k clouds 7.79 /
    # 5.02 / 5.03 (stage III in two rounds; in one: 3.80 / 2.99 / 2.98, 2.66 / 2.23 / 2.08,
    # 15.11 / 5.77 / 5.77). Between meshes the refinement's small moves are gains (raw scans
    # of the held-out layout 2.51 / 2.22; the rule there: 2.51): meshes are always refined
    # (docs/benchmarks.md, "Clouds: the generator's map unless the refinement moved it far")
    "points": "auto",
    "points_moved": 3.0,
    # then the pairs with a point cloud ("points"; "all", "off") refined again from the
    # consensus maps (ZoomOut from again_from eigenfunctions to k_final, smoothed) and voted
    # on again: a cloud's ZoomOut depends on its start, and the consensus is a better one.
    # 5k vertex clouds 4.36 -> 4.34 and 4.63 -> 4.23 all pairs (right shapes 3.34 -> 3.07,
    # 3.56 -> 3.03); meshes nothing (clean 1.95 -> 1.96, merged 2.57 -> 2.58), so "points"
    # (docs/benchmarks.md, "The consensus: equal votes, two rounds"). About 3 s a pair
    # and pass; `again_passes` times, each from the last pass's consensus: a second pass
    # 4.34 -> 4.31 and 4.23 -> 4.12 (right shapes 3.07 -> 2.99, 3.03 -> 3.01), a third
    # nothing (docs/benchmarks.md, "Cloud pairs refined again twice")
    "sync_again": "points",
    "again_from": 30,
    "again_passes": 2,
    # last, each voted map between two meshes with no rim ("auto"; true: any two meshes,
    # false: none) polished: one ZoomOut step at polish_k eigenfunctions (k_final or more)
    # from it. All pairs x100, the consensus of maps refined to k_final 200 -> polished
    # at 250: clean meshes 1.901 -> 1.854, merged-limb scans 2.499 -> 2.449; holed scans
    # (a rim: left out by "auto") 4.336 -> 5.255 (docs/benchmarks.md, "The voted maps
    # polished")
    "polish": "auto",
    "polish_k": 250,
    # a shape whose maps disagree with the paths through the other shapes (the median over
    # its pairs of how far the direct map lands from them, in bounding-box diagonals, above
    # this) is named by `eval` and, like a failed fit, no intermediate of the consensus.
    # On hard12's 5k clouds the bodies whose fits passed wrong scored 0.067-0.089, the
    # right ones 0.054 at most (docs/benchmarks.md, "Maps that disagree with the
    # collection"). 0: off
    "disagree": 0.06,
    # the check after every fit (`gencorres check`): without ground truth, each shape
    # mapped to a few others and voted on as above, the shapes whose maps disagree named
    # (RUN/check/report.json; `match` flags their maps). Every pair among check_hubs shapes
    # spread over the collection, each other shape with its check_links nearest hubs:
    # S x check_links + check_hubs^2 / 2 maps (44 instead of 66 for 12 shapes, about 8 s a
    # pair on 5k vertices). On hard12's 5k clouds it named the three bodies that all 66
    # pairs named, and no other (docs/benchmarks.md). check_hubs = 0: no check
    "check_hubs": 8,
    "check_links": 4,
    # `match A B` where A or B is a shape of the run (the other may be a new file): the
    # pair's refined map voted on as `eval`'s are, through the check's refined maps
    # (RUN/check/refined.npz, no work) and the legs to the match_paths shapes of the run
    # nearest both in stage I's codes (refined then unless the check has them; about 8 s
    # a pair on 5k vertices). hard12's holed scans, every pair matched one by one, x100:
    # 7.53 (0: the pair alone) -> 4.44 (4), `eval`'s vote over all pairs 4.39; its
    # merged-limb scans 3.07 -> 2.71 (docs/benchmarks.md, "`match` votes too")
    "match_paths": 4,
    # partial scans: mark with -1 (map files, `eval` skips them and reports coverage) the
    # vertices of A whose point on B's generated mesh lies farther than partial_share x
    # sqrt(area) from B's own surface (B lacks that part: a hand, a foot, a patch).
    # "auto": where B is a mesh with a rim (a boundary or loose vertices), true, false
    "partial": "auto",
    "partial_share": 0.04,
    # what ZoomOut's Laplacian bases are built on: each shape's own surface ("input"), its
    # generated mesh (template topology, fitted to the shape: "generated"), or the generated
    # mesh only where the shape's own topology differs from the template's ("auto": point
    # clouds, scans whose limbs merged or with holes, whose bases the broken surface bends)
    "domain": "input",
    # larger shapes are refined on a subsample of `subsample` vertices (a mesh decimated,
    # a cloud's farthest points), the map carried back to every vertex through nearest
    # vertices: the dense spectral nearest-neighbour step costs n_A x n_B x k_final.
    # subsample = 0: larger shapes keep the generator's map
    "max_vertices": 20000,
    "subsample": 6000,
}

PROFILES = {
    "quick": {"stage1": _STAGE1_QUICK, "stage2": _STAGE2, "stage3": _STAGE3_QUICK,
              "maps": _MAPS, "augment": _AUGMENT, "align": _ALIGN},
    "paper": {"stage1": {**_STAGE1_QUICK, "latent": 256, "width": 512, "layers": 8,
                         "enc_points": 8192, "batch_points": 8192, "batch": 16,
                         "epochs": 2000, "reg_start": 0.25, "reg_every": 1},
              "stage2": _STAGE2,
              "stage3": {**_STAGE3_QUICK, "latent": 128, "width": 64,
                         "regress_epochs": 2000, "refine_epochs": 1000, "batch": 16},
              "maps": _MAPS, "augment": _AUGMENT, "align": _ALIGN},
    "tiny": {"stage1": {**_STAGE1_QUICK, "latent": 8, "width": 32, "layers": 4,
                        "encoder_width": 32, "n_surface": 1024, "n_query": 2048,
                        "enc_points": 256, "batch_points": 256, "batch": 4, "epochs": 6,
                        "reg_start": 0.3, "reg_every": 1, "reg_grid": 16, "reg_faces": 300,
                        "grid": 24, "checkpoint_every": 2},
             "stage2": {**_STAGE2, "steps": 2, "grid": 32, "path_faces": 3000,
                        "template_faces": 3000, "fallback_parents": 1,
                        "neighbour_refits": 0, "from_maps": False},
             "stage3": {**_STAGE3_QUICK, "latent": 8, "width": 8, "levels": 3,
                        "anchor": 0.0,  # measured with from_maps only, off here
                        "rounds": 1,
                        "regress_epochs": 40, "refine_epochs": 20, "batch": 4,
                        "acap_every": 10, "checkpoint_every": 5, "match_steps": 40},
             "maps": {**_MAPS, "k_final": 40, "polish_k": 100},
             "augment": _AUGMENT, "align": _ALIGN},
}


# the keys that take one of a few words: each is checked when the configuration is read, so
# that a misspelt value is refused before any work (not after an alignment and a stage)
CHOICES = {
    ("stage1", "norm"): ("trace", "nuclear"),
    ("stage1", "points_target"): ("poisson", "points"),
    ("stage1", "holes"): ("close", "keep"),
    ("stage2", "template_from_points"): ("poisson", "generator"),
    ("stage2", "template_holes"): ("close", "keep"),
    ("align", "holes"): ("close", "keep"),
    ("stage2", "hypotheses"): ("doubt", "always", "off"),
    ("stage2", "spectral_points"): ("poisson", "least_distorted"),
    ("stage3", "codes"): ("free", "encoder"),
    ("stage3", "norm"): ("trace", "nuclear"),
    ("maps", "refine"): ("zoomout", "none"),
    ("maps", "scratch"): ("doubt", "always", "off"),
    ("maps", "domain"): ("input", "generated", "auto"),
    ("maps", "sync_votes"): ("auto", "equal", "distortion"),
    ("maps", "sync_again"): ("points", "all", "off"),
    ("maps", "points"): ("auto", "generator", "refined"),
}


def choice(section: str, key: str, value, where: str = ""):
    """``value`` of ``[section] key`` where it is one of CHOICES's words, else a
    GencorresError that names them (and ``where`` the value came from, a file)."""
    words = CHOICES[(section, key)]
    if value not in words:
        listed = ", ".join(repr(w) for w in words[:-1]) + f" or {words[-1]!r}"
        raise GencorresError(f"{where + ': ' if where else ''}[{section}] {key} = {value!r}: "
                             f"choose {listed}")
    return value


def resolve(profile: str = "quick", config_file=None, overrides: dict | None = None) -> dict:
    """Profile defaults, then the TOML file, then command-line overrides {section: {k: v}}."""
    if profile not in PROFILES:
        raise GencorresError(f"unknown profile {profile!r}; choose from {', '.join(PROFILES)}")
    cfg = copy.deepcopy(PROFILES[profile])
    cfg["profile"] = profile
    user: dict = {}
    if config_file is not None:
        path = Path(config_file)
        try:
            user = tomllib.loads(path.read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise GencorresError(f"{path}: cannot read the configuration ({exc})")
        _merge(cfg, user, str(path))
    for section, values in (overrides or {}).items():
        cfg.setdefault(section, {}).update(values)
    for (section, key) in CHOICES:
        if key in cfg.get(section, {}):
            given = key in user.get(section, {})
            choice(section, key, cfg[section][key], str(config_file) if given else "")
    return cfg


# keys that take a bool or "auto" (the default "auto" is a string, so the type check of
# the other keys would refuse true and false)
BOOL_OR_AUTO = {("maps", "partial"), ("maps", "sync_generator"), ("maps", "polish")}


def _merge(cfg: dict, user: dict, where: str):
    for section, values in user.items():
        if section == "profile":
            continue
        if section not in cfg or not isinstance(values, dict):
            raise GencorresError(f"{where}: unknown section [{section}]")
        for key, value in values.items():
            if key not in cfg[section]:
                raise GencorresError(f"{where}: unknown key {key!r} in [{section}]")
            default = cfg[section][key]
            if (section, key) in BOOL_OR_AUTO:
                if not (isinstance(value, bool) or value == "auto"):
                    raise GencorresError(f"{where}: [{section}] {key} = {value!r} should be "
                                         'true, false or "auto"')
                cfg[section][key] = value
                continue
            if isinstance(default, bool) != isinstance(value, bool) or (
                    isinstance(default, (int, float)) and not isinstance(value, (int, float))) or (
                    isinstance(default, str) and not isinstance(value, str)):
                raise GencorresError(f"{where}: [{section}] {key} = {value!r} should be like "
                                     f"{default!r}")
            cfg[section][key] = type(default)(value) if not isinstance(default, bool) else value


def to_toml(cfg: dict) -> str:
    """The resolved configuration as TOML (flat sections of scalars)."""

    def fmt(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        return repr(v)

    lines = [f"profile = {fmt(cfg.get('profile', 'quick'))}", ""]
    for section, values in cfg.items():
        if isinstance(values, dict):
            lines.append(f"[{section}]")
            lines += [f"{k} = {fmt(v)}" for k, v in values.items()]
            lines.append("")
    return "\n".join(lines)


def for_run(run) -> dict:
    """The configuration a run was made with (RUN/config.toml), completed with its profile's
    defaults for any section the file lacks; the quick profile where there is no file."""
    path = Path(run.path) / "config.toml"
    if not path.is_file():
        return resolve("quick")
    try:
        profile = tomllib.loads(path.read_text()).get("profile", "quick")
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise GencorresError(f"{path}: cannot read the configuration ({exc})")
    return resolve(profile, path)


def differences(a: dict, b: dict, ignore=()) -> list[str]:
    """'[section] key: a vs b' for every value two configurations disagree on, except the
    keys (in any section) and the sections named in ``ignore``."""
    out = []
    for section in sorted((set(a) | set(b)) - set(ignore)):
        sa, sb = a.get(section), b.get(section)
        if isinstance(sa, dict) and isinstance(sb, dict):
            out += [f"[{section}] {k}: {sa.get(k)!r} vs {sb.get(k)!r}"
                    for k in sorted(set(sa) | set(sb))
                    if k not in ignore and sa.get(k) != sb.get(k)]
        elif sa != sb:
            out.append(f"{section}: {sa!r} vs {sb!r}")
    return out
