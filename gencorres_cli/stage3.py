"""Stage III over a run folder: the mesh generator on the template, regressed onto the stage II
results, then refined by Chamfer to the inputs plus lambda_d r_d (paper section 6).

    RUN/stage3/hierarchy.npz     the template's mesh hierarchy and its up/down operators
    RUN/stage3/checkpoint.pt     generator, latents, optimizer, RNG states, log (for --resume)
    RUN/stage3/loss.csv          one row per epoch: phase, loss, fit term, r_d, seconds
    RUN/stage3/generator.pt      the finished generator and latents (what `match` loads)
    RUN/stage3/shapes/NAME.ply   the generated mesh of NAME, template topology, input frame
    RUN/stage3/maps/NAME.txt     for each vertex of NAME, its template vertex (0-based)
    RUN/stage3/report.json       Chamfer to the inputs (% of height), stage II vs stage III
    RUN/stage3/again/NAME.npz    ``[stage3] rounds`` > 1: the fits made again from the last
                                 round's generator (X (n_t, 3), normalized frame), which
                                 the next round learns from; round.json says which round

The weight lambda_d is relative: at the first refinement epoch the r_d term is scaled to
lambda_d times the Chamfer term (the two have unrelated units, and the paper's absolute
weight depends on its data scaling), and that scale is then held fixed.

``[stage3] rounds`` > 1: after a round, the maps between its generated meshes (refined and
voted on as stage II's ``from_maps`` does from stage II's fits) make every fit again, and
the next round learns the generator afresh from those: the generator smooths the fits'
errors over the shape space, so its maps are better than the fits it learnt from, and the
fits made from them are better again (hard12's 5k clouds, all pairs: the generator's maps
3.80 -> 2.73; docs/benchmarks.md, "Stage III in two rounds").
"""

from __future__ import annotations

import json
import logging
import shutil
import time

import numpy as np
import torch

from gencorres import distributed, progress, training
from gencorres.config import choice
from gencorres.errors import GencorresError
from gencorres.fsutil import atomic_path, write_json, write_npz
from gencorres.geometry.nearest import chamfer as chamfer_np
from gencorres.io import write_map, write_ply
from gencorres.run import Run

log = logging.getLogger("gencorres")

LOG_FIELDS = ["epoch", "phase", "loss", "fit", "r_d", "seconds"]


def channels(c: dict) -> tuple:
    w = c["width"]
    return tuple([2 * w] + [w] * (c["levels"] - 2) + [max(w // 2, 2)])[:c["levels"]]


def stage_done(run: Run) -> dict | None:
    return run.stage_report(3)


def _inputs(run: Run, seed: int = 0, again: bool = False):
    """Stage II results X (S, n, 3) (its fits made again from the maps, RUN/stage2/mapped,
    where it made them; ``again``: the fits of RUN/stage3/again, made from the last
    round's generator) and what the refinement's Chamfer term pulls each
    generated mesh onto (normalized frame): a mesh's surface samples of stage I (by area,
    on the closed surface where the scan had holes), a point cloud's own points (its
    inliers, drawn by the surface each stands for, as many as stage I's samples; ``seed``).

    Not a cloud's stage I samples: those lie on the Poisson mesh of its points, which on
    10 of hard12's 12 vertex clouds cut a hand off at the wrist (both arms on one), and the
    Chamfer term then pulled the template's hand into the wrist and the arm off the
    points: 10-44 % of a cloud's points lay more than 3 % of the height from its
    generated mesh, where its stage II fit left 0.2-11 % (docs/benchmarks.md, "Stage III
    on clouds: the Chamfer term to the points")."""
    from gencorres.geometry.points import inliers
    from gencorres.models.sampling import draw_by_area

    names = run.names()
    st2 = run.stage(2)
    run.require_stage(2)
    # stage II's fits as made again from the collection's maps where it made them
    # ([stage2] from_maps), else as it fitted them
    sub = "mapped" if all((st2 / "mapped" / f"{n}.npz").is_file() for n in names) else "fits"
    src = run.stage(3) / "again" if again else st2 / sub
    X = []
    for n in names:
        with np.load(src / f"{n}.npz") as f:
            X.append(f["X"])
    P = []
    norms = run.normalizations()
    for i, n in enumerate(names):
        with np.load(run.stage(1) / "samples" / f"{n}.npz") as s:
            p, height = s["surface"].astype(np.float64), float(s["height"])
        shape = run.input_shape(n)
        if shape.F is None:  # a cloud: its own points, not its Poisson mesh's
            Q = norms[n].to_unit(shape.V)
            Q = Q[inliers(Q)]
            p = Q[draw_by_area(Q, len(p), np.random.default_rng([seed, i]))]
        P.append((p, height))
    with np.load(st2 / "template.npz") as t:
        V, F = t["V"], t["F"]
    return names, np.stack(X), P, V, F


def hierarchy(run: Run, V, F, levels: int) -> dict:
    from gencorres.models.mesh_generator import build_hierarchy, hierarchy_arrays, load_hierarchy

    path = run.stage(3) / "hierarchy.npz"
    if path.is_file():
        h = load_hierarchy(path)
        if len(h["up"]) == levels and len(h["V"][0]) == len(V):
            return h
    distributed.barrier()  # every rank has looked before rank 0 replaces the file
    if distributed.is_main():
        h = build_hierarchy(V, F, levels)
        write_npz(path, **hierarchy_arrays(h))
    distributed.barrier()
    return h if distributed.is_main() else load_hierarchy(path)


def _acap_list(Y: np.ndarray, F: np.ndarray, dev) -> list:
    """L_acap (3n, 3n) of each generated mesh Y (S, n, 3), scipy CSR."""
    from gencorres.models.regularizers import acap_hessian

    return [acap_hessian(y, F) for y in Y]


def _r_d_between(gen, Z, a, b, t, L_acap: list, c: dict, dirs):
    """r_d (``Eq:Explicit:Regu``) at latents on the lines through pairs of training codes,
    z = (1 - t) Z[a] + t Z[b] with t in [-0.2, 1.2] (between and a little around them), so
    that the generator is as-rigid/as-conformal-as-possible where no input pins it, not
    only at the codes. L_acap there: the blend of the two codes' (same template, same
    sparsity), with t clipped to [0, 1] so that it stays positive semidefinite.
    a, b: (k,) indices; t: (k,); dirs: (n_dirs, k, d)."""
    from gencorres.models.mesh_generator import r_d

    tt = torch.as_tensor(t, dtype=Z.dtype, device=Z.device)[:, None]
    z = (1 - tt) * Z[a] + tt * Z[b]  # (k, d)
    tc = np.clip(t, 0.0, 1.0)
    L = [(1 - w) * L_acap[i] + w * L_acap[j] for i, j, w in zip(a, b, tc, strict=True)]
    return r_d(gen, z, gen(z), L, c["n_dirs"], c["fd_step"], c["norm"], directions=dirs)


def encoder_codes(run: Run, names: list) -> np.ndarray:
    """The stage I encoder's codes mu_i = h^psi(S_i) of the inputs ``names``: (S, d)."""
    from gencorres.stage1 import latents

    every, mu = latents(run)
    return np.stack([mu[every.index(n)] for n in names]).astype(np.float64)


def refine(run: Run, cfg: dict, resume: bool = False, device: str = "auto") -> dict:
    """Train the mesh generator ([stage3] of ``cfg``), in ``[stage3] rounds`` rounds (see
    the module's text; one where ``stage2.maps_skipped`` says why, as under torchrun);
    returns the stage report. ``resume``: the round at hand continued from its checkpoint
    (RUN/stage3/again/round.json says which round that is)."""
    from gencorres.stage2 import maps_skipped

    c = cfg["stage3"]
    rounds = int(c.get("rounds", 1))
    if rounds < 1:
        raise GencorresError(f"[stage3] rounds = {rounds}: give 1 or more")
    again = run.stage(3) / "again"
    why = maps_skipped(run, run.names(), cfg["maps"]) if rounds > 1 else None
    if why:
        log.info("[stage3] rounds = %d: one round only (%s)", rounds, why)
        rounds = 1
    made = []  # what each later round learnt from
    first = 1
    if resume and (again / "round.json").is_file():
        state = json.loads((again / "round.json").read_text())
        first, made = int(state["round"]), state["made"]
    if first > rounds:  # made for more rounds than this run now has (torchrun: one)
        first, made = 1, []
    if first == 1 and distributed.is_main():
        shutil.rmtree(again, ignore_errors=True)
    distributed.barrier()
    for r in range(first, rounds + 1):
        report = _train(run, cfg, resume and r == first, device, r, rounds, made)
        if r < rounds:
            made.append(_fits_again(run, cfg, r + 1))
            write_json(again / "round.json", {"round": r + 1, "made": made})
            (run.stage(3) / "checkpoint.pt").unlink(missing_ok=True)  # the next round's own
    return report


def _fits_again(run: Run, cfg: dict, r: int) -> dict:
    """Every fit made again from the maps between the last round's generated meshes
    (RUN/stage3/shapes; ``stage2.remade_from_maps``), written to RUN/stage3/again for
    round ``r``. -> what was done: {"round", "pairs", "seconds", "moved_most": the three
    fits moved most from stage II's, [name, mean displacement / sqrt(template area)]}."""
    from gencorres.stage2 import moved_most, remade_from_maps

    with np.load(run.stage(2) / "template.npz") as t:
        V, F = t["V"], t["F"]
    X_new, rep = remade_from_maps(run, run.names(), V, F, run.failed(),
                                  run.stage(3) / "shapes", cfg["maps"])
    again = run.stage(3) / "again"
    for n, X in X_new.items():
        write_npz(again / f"{n}.npz", X=X)
    far = moved_most(rep["moved"])
    log.info("stage III round %d learns from the fits made again from %d maps of round %d; "
             "moved most: %s", r, rep["pairs"], r - 1, ", ".join(f"{n} {m:.3f}" for n, m in far))
    return {"round": r, "pairs": rep["pairs"], "seconds": rep["seconds"], "moved_most": far}


def _train(run: Run, cfg: dict, resume: bool, device: str, r: int = 1, rounds: int = 1,
           made: list | None = None) -> dict | None:
    """Round ``r`` of ``rounds`` of stage III's training; the last writes the stage report
    (with ``made``: what the later rounds learnt from) and returns it."""
    from gencorres.geometry.nearest import Nearest
    from gencorres.models.mesh_generator import (
        MeshGenerator,
        anchor_term,
        chamfer,
        codes_init,
        generate_all,
        pca_init,
        r_d,
    )

    c = cfg["stage3"]
    choice("stage3", "codes", c["codes"])
    st = run.stage(3)
    dev, ckpt_path, rng, tgen = training.begin(run, 3, c, resume, device)
    names, X_init, P, V, F = _inputs(run, c["seed"], again=r > 1)
    if distributed.is_main():
        run.record_upstream(3)  # the stage II fits it is made from (Run.stale)
    S = len(names)
    h = hierarchy(run, V, F, c["levels"])
    tied = c["codes"] == "encoder"
    if tied:  # the inputs' own codes from stage I's encoder, held fixed
        Z0, mean, basis = codes_init(X_init, encoder_codes(run, names))
        c = dict(c, latent=int(Z0.shape[1]))  # the generator is built (and loaded) with it
    else:
        Z0, mean, basis = pca_init(X_init, c["latent"])
    gen = MeshGenerator(h, c["latent"], channels(c), mean, basis).to(dev)
    Z = torch.nn.Parameter(torch.as_tensor(Z0, device=dev), requires_grad=not tied)
    groups = [{"params": gen.parameters(), "lr": c["lr"]}]
    if not tied:
        groups.append({"params": [Z], "lr": c["latent_lr"]})
    opt = torch.optim.Adam(groups)
    epoch0, rows, rd_scale, acap_meshes = 0, [], None, None
    # an earlier round's checkpoint (that round finished) is not this round's: left unread
    state = (training.load_checkpoint(ckpt_path, dev, rng, tgen, expect={"round": r})
             if resume and ckpt_path.exists() else None)
    if state is not None:
        gen.load_state_dict(state["generator"])
        with torch.no_grad():
            Z.copy_(state["Z"])
        opt.load_state_dict(state["optimizer"])
        epoch0, rows, rd_scale = state["epoch"], state["log"], state["rd_scale"]
        acap_meshes = state["acap_meshes"]
        log.info("resuming stage III (round %d) at epoch %d", r, epoch0)

    Xt = torch.as_tensor(X_init, dtype=torch.float32, device=dev)  # (S, n, 3)
    Nt = None  # (S, n, 3) unit normals of the fits, where the anchor holds the tangent part
    if c["anchor"] and c.get("anchor_tangent", False):
        from gencorres.geometry.mesh import vertex_normals

        Nt = torch.as_tensor(np.stack([vertex_normals(X, F) for X in X_init]),
                             dtype=torch.float32, device=dev)
    Pt = [torch.as_tensor(p, dtype=torch.float32, device=dev) for p, _ in P]  # (p, 3) each
    near = [Nearest(p) for p, _ in P]
    E1, E2 = c["regress_epochs"], c["refine_epochs"]
    B = min(c["batch"], S)
    # L_acap of the generated meshes, held fixed between refreshes (kept in the checkpoint so
    # that a resumed run is the same run)
    L_acap = None if acap_meshes is None else _acap_list(acap_meshes, F, dev)
    t0 = time.perf_counter()
    label = "mesh generator" + (f", round {r} of {rounds}" if rounds > 1 else "")
    bar = progress.bar(E1 + E2, progress.stage_label(3, label), unit="epoch", initial=epoch0)
    for epoch in range(epoch0, E1 + E2):
        phase = "regress" if epoch < E1 else "refine"
        if phase == "refine" and (L_acap is None or (epoch - E1) % c["acap_every"] == 0):
            acap_meshes = generate_all(gen, Z.detach(), B).astype(np.float32)
            L_acap = _acap_list(acap_meshes.astype(np.float64), F, dev)
        order = rng.permutation(S)
        acc = {"loss": 0.0, "fit": 0.0, "r_d": 0.0}
        steps = 0
        for b0 in range(0, S, B):
            idx = order[b0:b0 + B]
            # r_d's directions for the whole batch, drawn alike on every rank
            dirs = (torch.randn(c["n_dirs"], len(idx), c["latent"], generator=tgen)
                    if phase == "refine" else None)
            between = phase == "refine" and c.get("between", 0) > 0 and S > 1
            if between:  # latents between and around the batch's codes, drawn alike too
                partner = order[rng.integers(0, S, len(idx))]
                t_mix = rng.uniform(-0.2, 1.2, len(idx))
                dirs_mix = torch.randn(c["n_dirs"], len(idx), c["latent"], generator=tgen)
            # this rank's part of the batch; each term is its share of the batch mean
            pos, w = distributed.batch_share(len(idx))
            mine = idx[pos]
            fit = reg = loss = torch.zeros((), device=dev)
            if len(pos):
                Y = gen(Z[mine])  # (b, n, 3)
            if phase == "regress" and len(pos):
                fit = ((Y - Xt[mine]) ** 2).sum(-1).mean() * w
                loss = fit
            elif phase == "refine":
                if len(pos):
                    fit = sum(chamfer(Y[k], Pt[i], near[i]) for k, i in enumerate(mine)) / len(
                        idx)
                    reg = r_d(gen, Z[mine], Y, [L_acap[i] for i in mine], c["n_dirs"],
                              c["fd_step"], c["norm"], directions=dirs[:, pos]) * w
                    if between:
                        reg = (reg + c["between"] * w * _r_d_between(
                            gen, Z, mine, partner[pos], t_mix[pos], L_acap, c,
                            dirs_mix[:, pos])) / (1 + c["between"])
                if rd_scale is None:  # lambda_d is relative to the Chamfer term
                    f_all, r_all = distributed.sum_values([float(fit.detach()),
                                                           float(reg.detach())], dev)
                    rd_scale = f_all / max(r_all, 1e-30)
                loss = fit + c["lambda_d"] * rd_scale * reg
                if c["anchor"] and len(pos):
                    loss = loss + c["anchor"] * anchor_term(Y, Xt[mine],
                                                            None if Nt is None else Nt[mine]) * w
            opt.zero_grad(set_to_none=True)
            if loss.requires_grad:
                loss.backward()
            distributed.sum_gradients([*gen.parameters(), Z])
            opt.step()
            steps += 1
            for k, v in (("loss", loss), ("fit", fit), ("r_d", reg)):
                acc[k] += float(v.detach())
        if distributed.world_size() > 1:  # the epoch's sums over the ranks
            acc = distributed.sum_dict(acc, dev)
        row = {"epoch": epoch + 1, "phase": phase, "seconds": round(time.perf_counter() - t0, 2)}
        row.update({k: round(v / steps, 8) for k, v in acc.items()})
        rows.append(row)
        bar.set_postfix(phase=phase, fit=f"{row['fit']:.2e}")
        bar.update(1)
        last = epoch + 1 == E1 + E2
        stop = training.stop_everywhere(dev) and not last
        if (epoch + 1) % c["checkpoint_every"] == 0 or last or stop:
            training.save_checkpoint(ckpt_path, {
                "generator": gen.state_dict(), "Z": Z.detach(), "optimizer": opt.state_dict(),
                "epoch": epoch + 1, "log": rows, "rd_scale": rd_scale,
                "acap_meshes": acap_meshes, "config": c, "round": r}, rng, tgen)
            training.write_log(st / "loss.csv", rows, LOG_FIELDS)
        if stop:
            bar.close()
            raise training.Interrupted(f"stage III stopped after epoch {epoch + 1} of "
                                       f"{E1 + E2}; checkpoint saved in {ckpt_path}")
    bar.close()
    train_s = time.perf_counter() - t0
    report = None
    if distributed.is_main():
        with atomic_path(st / "generator.pt") as tmp:
            torch.save({"generator": gen.state_dict(), "Z": Z.detach().cpu(), "names": names,
                        "config": c, "channels": channels(c)}, tmp)
        Y = generate_all(gen, Z.detach(), B)
        report = finish(run, names, Y, X_init, P, F, train_s, c,
                        None if r < rounds else (made or []))
    distributed.barrier()
    return report or run.stage_report(3)


def finish(run: Run, names, Y, X_init, P, F, train_s: float, c: dict,
           made: list | None = None) -> dict:
    """Generated shapes and maps, and the Chamfer of the fits learnt from (stage II's, or
    the last round's made again) and of stage III to the inputs. ``made``: None for a round
    before the last (its shapes and maps only, which the next round's fits are made from;
    no report, so the stage is not done), else what the later rounds learnt from (the
    report's "rounds")."""
    from gencorres.geometry.nearest import Nearest

    st = run.stage(3)
    norms = run.normalizations()
    per = {}
    for i, n in enumerate(names):
        norm = norms[n]
        write_ply(st / "shapes" / f"{n}.ply", norm.to_input(Y[i]), F)
        shape = run.input_shape(n)
        idx, _ = Nearest(Y[i])(norm.to_unit(shape.V))
        write_map(st / "maps" / f"{n}.txt", idx)
        p, height = P[i]
        Pin = norm.to_input(p)
        per[n] = {"chamfer_pct_height_stage2": 100 * chamfer_np(norm.to_input(X_init[i]), Pin)
                  / height,
                  "chamfer_pct_height": 100 * chamfer_np(norm.to_input(Y[i]), Pin) / height}
    m2 = float(np.mean([v["chamfer_pct_height_stage2"] for v in per.values()]))
    m3 = float(np.mean([v["chamfer_pct_height"] for v in per.values()]))
    report = {"train_seconds": round(train_s, 1), "shapes": len(names),
              "mean_chamfer_pct_height": m3, "mean_chamfer_pct_height_stage2": m2,
              "per_shape": per, "config": c}
    if made is None:
        return report
    if made:
        report["rounds"] = made
    write_json(st / "report.json", report)
    write_json(st / "done.json", {"epochs": c["regress_epochs"] + c["refine_epochs"]})
    return report


def load_generator(run: Run, device: str = "auto"):
    """(generator, names, Z (S, d) tensor, template faces, hierarchy) of a finished stage III."""
    from gencorres.models.mesh_generator import MeshGenerator, load_hierarchy

    st = run.stage(3)
    run.require_stage(3)
    dev = training.pick_device(device)
    state = torch.load(st / "generator.pt", map_location=dev, weights_only=False)
    h = load_hierarchy(st / "hierarchy.npz")
    gen = MeshGenerator(h, state["config"]["latent"], state["channels"]).to(dev)
    gen.load_state_dict(state["generator"])
    gen.eval()
    return gen, state["names"], state["Z"].to(dev), h["F"][0], state["config"]

