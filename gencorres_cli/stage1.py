"""Stage I over a run folder: training samples, VAE training with the induced-correspondence
regularizers, checkpoints and resume, latents and the reconstruction report."""

from __future__ import annotations

import hashlib
import logging
import time

import numpy as np
import torch

from gencorres import distributed, progress
from gencorres.config import choice
from gencorres.fsutil import write_json, write_npz
from gencorres.geometry.nearest import chamfer
from gencorres.models.implicit import ImplicitVAE, latent_regularizer, sald_loss
from gencorres.models.meshing import closed_surface, cloud_mesh, extract_surface
from gencorres.models.regularizers import Capped, decoder_as_numpy, induced_losses
from gencorres.models.sampling import sald_samples
from gencorres.run import Run
from gencorres.training import (
    Interrupted,
    begin,
    load_checkpoint,
    pick_device,
    save_checkpoint,
    stop_everywhere,
    write_log,
)

log = logging.getLogger("gencorres")

LOG_FIELDS = ["epoch", "step", "loss", "sald_value", "sald_grad", "latent", "r_geo", "r_cyc",
              "reg_evals", "reg_skipped", "reg_capped", "seconds"]


def build_model(c: dict) -> ImplicitVAE:
    return ImplicitVAE(latent=c["latent"], width=c["width"], layers=c["layers"],
                       encoder_width=c["encoder_width"])


# ----------------------------------------------------------------------------- samples

def sald_target(V: np.ndarray, F: np.ndarray | None, N: np.ndarray | None,
                on_poisson: bool = True, close_holes: bool = True) -> tuple:
    """The surface stage I's SALD distances are measured to, for one input (normalized
    frame): a point cloud (F None) as its screened-Poisson mesh where ``on_poisson``
    (models/meshing.cloud_mesh: a surface between the points, so no point-spacing bumps in
    the distances and no noise across the surface), a mesh with holes or a missing hand or
    foot as the watertight surface through it where ``close_holes``
    (models/meshing.closed_surface, the same as stage II's template: the distances across a
    hole are to its cap, as on the shapes that have skin there, not to the hole's rim);
    anything else, or where Poisson gives nothing, as it is.
    V (v, 3), F (m, 3) or None, N (v, 3) or None -> (V, F, N), N None for a mesh made here
    or passed through closed_surface (sald_samples takes a mesh's face normals)."""
    if F is None and on_poisson:
        mesh = cloud_mesh(V, N)
        if mesh is not None:
            return (*mesh, None)
    elif F is not None and close_holes:
        closed = closed_surface(V, F)  # the mesh itself where it has no rim
        if closed is not None:
            return (*closed, None)
    return V, F, N


def left_off(name: str, P: np.ndarray, mesh: tuple) -> float:
    """The share of a cloud's points P (p, 3) (normalized frame) that its Poisson mesh
    (stage I's target) leaves off (models/meshing.points_left_off, stray points not
    counted), with a warning naming the shape where that is more than ``LEFT_OFF_WARN``:
    stage I then learns the shape without that part (a hand cut off at the wrist by
    normals signed the wrong way there). -> float."""
    from gencorres.models.meshing import LEFT_OFF_WARN, points_left_off

    share = points_left_off(mesh, P)
    if share > LEFT_OFF_WARN:
        log.warning("%s: the Poisson surface of its points leaves %.0f %% of them off (a "
                    "part cut off where it joins the body, such as a hand at the wrist, by "
                    "normals signed the wrong way there); stage I learns the shape without "
                    "that part. Outward normals in the file (PLY nx ny nz) avoid this",
                    name, 100 * share)
    return share


def ensure_samples(run: Run, c: dict) -> dict:
    """SALD samples of every input and augmentation shape in the normalized frame, cached
    in stage1/samples/."""
    folder = run.stage(1) / "samples"
    on_poisson = choice("stage1", "points_target", c.get("points_target", "poisson")) == "poisson"
    close_holes = choice("stage1", "holes", c.get("holes", "close")) == "close"
    names = run.training_names()
    todo = [n for n in names if not (folder / f"{n}.npz").is_file()]
    if todo and distributed.is_main():
        norms = run.normalizations()
        shapes = {s.name: s for s in run.load_shapes(augment=True)}
        from gencorres.io import estimate_normals

        bar = progress.bar(len(todo), "samples", unit="shape")
        for name in todo:
            s = shapes[name]
            V = norms[name].to_unit(s.V)
            N = s.N
            if s.F is None and N is None:
                N = estimate_normals(s.V)
            if N is not None:
                N = norms[name].normals_to_unit(N)
            rng = np.random.default_rng([c["seed"], names.index(name)])
            P = V
            V, F, N = sald_target(V, s.F, N, on_poisson, close_holes)
            data = sald_samples(V, F, N, c["n_surface"], c["n_query"], rng=rng)
            if s.F is None and F is not None:  # a cloud seen through its Poisson mesh
                data["left_off"] = np.float32(left_off(name, P, (V, F)))
            data["height"] = np.float32(np.ptp(s.V, axis=0).max())  # input units
            write_npz(folder / f"{name}.npz", **data)
            bar.update(1)
        bar.close()
    distributed.barrier()  # the other ranks read what rank 0 wrote
    out = {}
    for n in names:
        with np.load(folder / f"{n}.npz") as z:
            out[n] = {k: z[k] for k in z.files}
    return out


# ----------------------------------------------------------------------------- training

def epoch_count(c: dict, n_train: int, n_inputs: int) -> int:
    """The epochs stage I runs over ``n_train`` shapes: ``steps`` optimizer steps where that
    is set, else as many steps as ``epochs`` epochs over the ``n_inputs`` inputs alone take
    (the same number, without augmentation shapes)."""
    per_epoch = lambda n: -(-n // max(1, min(c["batch"], n)))  # noqa: E731  (ceil)
    budget = c["steps"] or c["epochs"] * per_epoch(n_inputs)
    return max(1, -(-budget // per_epoch(n_train)))


def epoch_batches(rng: np.random.Generator, S: int, n_inputs: int, B: int,
                  input_share: float) -> list[np.ndarray]:
    """One epoch's batches of shape indices into the S training shapes, the n_inputs inputs
    first: a permutation cut into ceil(S / B) batches of B (a last batch of one is topped up
    to B, to keep pairs for the interpolated latents). With augmentation shapes (S >
    n_inputs), each batch holds round(input_share * B) inputs (at least 1), taken in turn
    from a permutation of the inputs that restarts when spent, and augmentation shapes for
    the rest: without it each input is seen S / n_inputs times less often per step, and its
    reconstruction, the generator's fit to the user's shapes, coarsens (3.2 -> 5.4 % of the
    height at 12 + 36 shapes). -> list of (b,) int arrays."""
    if S <= n_inputs or input_share <= 0:
        order = rng.permutation(S)
        out = [order[b0:b0 + B] for b0 in range(0, S, B)]
        if len(out) > 1 and len(out[-1]) < 2:  # topped up: the last shape is still seen
            out[-1] = np.concatenate([out[-1], order[:B - 1]])
        return out
    k_in = int(min(B - 1, n_inputs, max(1, round(input_share * B))))
    n_steps = -(-S // B)
    inputs = np.concatenate([rng.permutation(n_inputs)
                             for _ in range(-(-n_steps * k_in // n_inputs))])
    extra = n_inputs + np.concatenate([rng.permutation(S - n_inputs)
                                       for _ in range(-(-n_steps * (B - k_in)
                                                        // (S - n_inputs)))])
    return [np.concatenate([inputs[i * k_in:(i + 1) * k_in],
                            extra[i * (B - k_in):(i + 1) * (B - k_in)]])
            for i in range(n_steps)]


def learning_rate(c: dict, epoch: int, epochs: int | None = None) -> float:
    """lr until lr_decay_start of the ``epochs`` (default c["epochs"]), then an exponential
    decay that reaches lr * lr_final at the last epoch (at a constant 1e-3 the loss kept
    oscillating to the end, so the last checkpoint landed wherever the last spike left
    it)."""
    E = epochs or c["epochs"]
    start = int(c["lr_decay_start"] * E)
    if epoch < start or E - 1 <= start:
        return c["lr"]
    return c["lr"] * c["lr_final"] ** ((epoch - start) / (E - 1 - start))


def record_values(capped: Capped, seen: dict, n: int, dev) -> None:
    """Every rank's regularizer values of this step (``seen``: (key, k) -> value, this
    rank's latents k of ``n``) into ``capped``'s windows, alike on every rank: summed over
    the ranks with a count of each, in latent order."""
    slots = [(key, k) for key in ("r_geo", "r_cyc") for k in range(n)]
    sums = distributed.sum_values([seen.get(q, 0.0) for q in slots]
                                  + [float(q in seen) for q in slots], dev)
    values, counts = sums[:len(slots)], sums[len(slots):]
    for key in ("r_geo", "r_cyc"):
        capped.add(key, [v for q, v, m in zip(slots, values, counts, strict=True)
                         if q[0] == key and m > 0])


def train(run: Run, cfg: dict, resume: bool = False, device: str = "auto") -> dict:
    """Train the implicit generator; returns the stage report. Resumes from the last
    checkpoint when ``resume``; refuses to overwrite one otherwise."""
    c = cfg["stage1"]
    st = run.stage(1)
    dev, ckpt_path, rng, gen = begin(run, 1, c, resume, device, rank_seeded=True)
    samples = ensure_samples(run, c)
    names = run.training_names()  # the inputs, then the augmentation shapes
    E = epoch_count(c, len(names), len(run.names()))
    model = build_model(c).to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=c["lr"])
    epoch0, step, rows = 0, 0, []
    grad_mean = None  # running mean of the gradient norm (clip_grad)
    cap_history = None  # the recent regularizer values ([stage1] reg_cap)
    if resume and ckpt_path.exists():
        state = load_checkpoint(ckpt_path, dev, rng, gen)
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        epoch0, step, rows = state["epoch"], state["step"], state["log"]
        grad_mean = state.get("grad_mean")
        cap_history = state.get("reg_history")
        log.info("resuming stage I at epoch %d", epoch0)

    to_t = lambda a: torch.as_tensor(a, device=dev)  # noqa: E731
    surf = to_t(np.stack([samples[n]["surface"] for n in names]))  # (S, Ns, 3)
    nrms = to_t(np.stack([samples[n]["normals"] for n in names]))  # (S, Ns, 3)
    qry = to_t(np.stack([samples[n]["query"] for n in names]))  # (S, Nq, 3)
    dst = to_t(np.stack([samples[n]["dist"] for n in names]))  # (S, Nq)
    grd = to_t(np.stack([samples[n]["grad"] for n in names]))  # (S, Nq, 3)
    S, Ns, Nq = len(names), surf.shape[1], qry.shape[1]
    B = min(c["batch"], S)
    n_in = len(run.names())  # the inputs come first in `names`
    reg_from = int(c["reg_start"] * E)
    n_surf_q = c["batch_points"] // 4
    world, me = distributed.world_size(), distributed.rank()
    R = int(c.get("reg_latents", 1))  # regularizer latents per process and step
    capped = Capped(c.get("reg_cap", 0.0), c.get("reg_window", 32), cap_history)

    t0 = time.perf_counter()
    bar = progress.bar(E, progress.stage_label(1, "implicit generator"), unit="epoch",
                       initial=epoch0)
    for epoch in range(epoch0, E):
        for group in opt.param_groups:
            group["lr"] = learning_rate(c, epoch, E)
        acc = {k: 0.0 for k in ("loss", "sald_value", "sald_grad", "latent", "r_geo", "r_cyc")}
        n_steps, reg_evals, reg_skipped, reg_capped = 0, 0, 0, 0
        for batch in epoch_batches(rng, S, n_in, B, c["input_share"]):
            idx = torch.as_tensor(batch, device=dev)
            # the draws the whole batch shares, alike on every rank
            pe = torch.as_tensor(rng.integers(0, Ns, c["enc_points"]), device=dev)
            eps = torch.randn(len(idx), c["latent"], device=dev)  # the encoder's noise (b, d)
            pq = torch.as_tensor(rng.integers(0, Nq, c["batch_points"] - n_surf_q), device=dev)
            ps = torch.as_tensor(rng.integers(0, Ns, n_surf_q), device=dev)
            # this rank's part of the batch, its loss weighted by its share (one process:
            # the whole batch, weight 1)
            pos, w = distributed.batch_share(len(idx))
            mine = idx[pos]
            loss = torch.zeros((), device=dev)
            if len(pos):
                z, mu, logvar = model.encode(surf[mine][:, pe], noise=eps[pos])
                q = torch.cat([qry[mine][:, pq], surf[mine][:, ps]], dim=1)
                d = torch.cat([dst[mine][:, pq], torch.zeros(len(pos), n_surf_q, device=dev)],
                              1)
                gq = torch.cat([grd[mine][:, pq], nrms[mine][:, ps]], dim=1)
                rec, v_term, g_term = sald_loss(model.decoder, z, q, d, gq, c["grad_weight"])
                lat = latent_regularizer(mu, logvar)
                loss = (rec + c["kl_weight"] * lat) * w
                for k, val in (("sald_value", v_term), ("sald_grad", g_term), ("latent", lat)):
                    acc[k] += w * float(val.detach())
            if (epoch >= reg_from and (c["geo"] or c["cycle"])
                    and step % c["reg_every"] == 0):
                z_mine = z if len(pos) else torch.zeros(0, c["latent"], device=dev)
                z_all = distributed.fill_batch(z_mine, pos, len(idx))  # (b, d), detached
                seen = {}  # (key, k) -> this rank's value of term key at latent k
                for k in range(world * R):  # latent k is evaluated by rank k // R
                    a, b = rng.choice(len(idx), 2, replace=len(idx) < 2)
                    t = float(rng.random())
                    if k // R != me:
                        continue
                    zr = (1 - t) * z_all[a] + t * z_all[b]
                    reg = induced_losses(model.decoder, zr, c["reg_grid"], c["reg_faces"],
                                         c["alpha"], c["mu"], c["arap_only"], c["norm"],
                                         c["n_dirs"] or None, c["eps_cyc"], c["geo"],
                                         c["cycle"], gen)
                    if reg is None:
                        reg_skipped += 1
                        log.warning("epoch %d: a latent with no surface; regularizers "
                                    "skipped", epoch)
                        continue
                    reg_evals += 1
                    for key, lam in (("r_geo", c["lambda_geo"]), ("r_cyc", c["lambda_cyc"])):
                        if key in reg:  # the mean over the step's world * R latents
                            value = float(reg[key].detach())
                            w_cap = capped.weight(key, value)  # < 1 for an outlier
                            reg_capped += w_cap < 1.0
                            loss = loss + lam * w_cap / (world * R) * reg[key].to(loss.dtype)
                            acc[key] += value
                            seen[key, k] = value
                record_values(capped, seen, world * R, dev)
            opt.zero_grad(set_to_none=True)
            if loss.requires_grad:
                loss.backward()
            distributed.sum_gradients(model.parameters())
            if c["clip_grad"]:  # clip to a multiple of the running mean norm
                limit = float("inf") if grad_mean is None else c["clip_grad"] * grad_mean
                total = min(float(torch.nn.utils.clip_grad_norm_(model.parameters(), limit)),
                            limit)
                grad_mean = total if grad_mean is None else 0.99 * grad_mean + 0.01 * total
            opt.step()
            step += 1
            n_steps += 1
            acc["loss"] += float(loss.detach())
        if world > 1:  # the epoch's sums over the ranks
            acc = distributed.sum_dict({**acc, "evals": reg_evals, "skipped": reg_skipped,
                                        "capped": reg_capped}, dev)
            reg_evals, reg_skipped = int(acc.pop("evals")), int(acc.pop("skipped"))
            reg_capped = int(acc.pop("capped"))
        row = {"epoch": epoch + 1, "step": step, "reg_evals": reg_evals,
               "reg_skipped": reg_skipped, "reg_capped": reg_capped,
               "seconds": round(time.perf_counter() - t0, 2)}
        for k in ("loss", "sald_value", "sald_grad", "latent"):
            row[k] = round(acc[k] / max(n_steps, 1), 6)
        for k in ("r_geo", "r_cyc"):
            row[k] = round(acc[k] / reg_evals, 6) if reg_evals else ""
        rows.append(row)
        bar.set_postfix(loss=f"{row['loss']:.4f}", r_geo=row["r_geo"] or "-")
        bar.update(1)
        last = epoch + 1 == E
        stop = stop_everywhere(dev) and not last
        if (epoch + 1) % c["checkpoint_every"] == 0 or last or stop:
            save_checkpoint(ckpt_path, {
                "model": model.state_dict(), "optimizer": opt.state_dict(),
                "epoch": epoch + 1, "step": step, "log": rows, "grad_mean": grad_mean,
                "config": c, "reg_history": capped.state()}, rng, gen)
            write_log(st / "loss.csv", rows, LOG_FIELDS)
        if stop:
            bar.close()
            raise Interrupted(f"stage I stopped after epoch {epoch + 1} of {E}; "
                              f"checkpoint saved in {ckpt_path}")
    bar.close()
    train_s = time.perf_counter() - t0
    report = (finish(run, cfg, model, samples, dev, train_s, E, step)
              if distributed.is_main() else None)
    distributed.barrier()
    return report or run.stage_report(1)


def encode_all(model: ImplicitVAE, samples: dict, names: list[str], c: dict,
               dev) -> np.ndarray:
    """mu of every input (S, d), from a fixed subset of its surface samples."""
    rng = np.random.default_rng(c["seed"] + 1)
    with torch.no_grad():
        mus = []
        for n in names:
            P = samples[n]["surface"]
            pick = rng.choice(len(P), min(c["enc_points"], len(P)), replace=False)
            _, mu, _ = model.encode(torch.as_tensor(P[pick][None], device=dev), sample=False)
            mus.append(mu[0].cpu().numpy())
    return np.stack(mus)


def encode_points(model: ImplicitVAE, P: np.ndarray, n_points: int, dev, seed: int = 0,
                  F: np.ndarray | None = None):
    """mu (d,) of a shape in the normalized frame: its vertices or points P (p, 3) and its
    faces F (m, 3) or None, from n_points drawn uniformly over its surface with a fixed
    seed (models/sampling.surface_points), as the encoder saw the shapes in training: a
    mesh's or a scanner's vertices are far from uniform."""
    from gencorres.models.sampling import surface_points

    S = surface_points(P, F, n_points, np.random.default_rng(seed))  # (n_points, 3)
    with torch.no_grad():
        _, mu, _ = model.encode(torch.as_tensor(S[None], dtype=torch.float32,
                                                device=dev), sample=False)
    return mu[0].cpu().numpy()


def finish(run: Run, cfg: dict, model, samples: dict, dev, train_s: float, epochs: int,
           steps: int) -> dict:
    """Latents (of the inputs, then the augmentation shapes), reconstructions of the inputs
    and their Chamfer to them (% of the shape's height)."""
    c = cfg["stage1"]
    st = run.stage(1)
    every = run.training_names()
    mus_all = encode_all(model, samples, every, c, dev)
    write_npz(st / "latents.npz", names=np.array(every), mu=mus_all)
    names = run.names()
    mus = mus_all[:len(names)]
    norms = run.normalizations()
    per_shape, empty = {}, []
    bar = progress.bar(len(names), "reconstruct", unit="shape")
    for n, mu in zip(names, mus, strict=True):
        mesh = extract_surface(decoder_as_numpy(model.decoder, torch.as_tensor(mu, device=dev)),
                               resolution=c["grid"])
        bar.update(1)
        if mesh is None:
            empty.append(n)
            continue
        V = norms[n].to_input(mesh[0])
        P = norms[n].to_input(samples[n]["surface"].astype(np.float64))
        ch = chamfer(V, P)
        per_shape[n] = {"chamfer": ch, "chamfer_pct_height": 100 * ch / float(
            samples[n]["height"]), "vertices": int(len(V))}
        if "left_off" in samples[n]:  # a cloud: the share of its points its target left off
            per_shape[n]["poisson_left_off"] = round(float(samples[n]["left_off"]), 4)
    bar.close()
    vals = [v["chamfer_pct_height"] for v in per_shape.values()]
    report = {"train_seconds": round(train_s, 1), "shapes": len(names),
              "augmentation_shapes": len(every) - len(names), "epochs": epochs,
              "steps": steps,
              "no_surface": empty, "mean_chamfer_pct_height": float(np.mean(vals)) if vals
              else None, "max_chamfer_pct_height": float(np.max(vals)) if vals else None,
              "per_shape": per_shape, "config": c}
    write_json(st / "report.json", report)
    # the id tells this model from any other (Run.digest: the stages made from it); taken
    # from its weights, so a resumed run with nothing left to train keeps it
    write_json(st / "done.json", {"epochs": epochs, "steps": steps, "id": weights_id(model)})
    return report


def weights_id(model: torch.nn.Module) -> str:
    """A hash of a model's parameters and buffers (names, values): the same weights, the
    same id."""
    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def load_model(run: Run, device: str = "auto"):
    """The trained model and the latents: (model, names, mu (S, d), cfg section, device);
    the names are the inputs', then the augmentation shapes' (``Run.training_names``)."""
    st = run.stage(1)
    run.require_stage(1)
    dev = pick_device(device)
    state = torch.load(st / "checkpoint.pt", map_location=dev, weights_only=False)
    c = state["config"]
    model = build_model(c).to(dev)
    model.load_state_dict(state["model"])
    model.eval()
    names, mu = latents(run)
    return model, names, mu, c, dev


def latents(run: Run) -> tuple[list, np.ndarray]:
    """Stage I's encoder codes mu_i = h^psi(S_i): (names, mu (S, d)), the inputs' names,
    then the augmentation shapes' (``Run.training_names``)."""
    with np.load(run.stage(1) / "latents.npz") as z:
        return [str(x) for x in z["names"]], z["mu"]


def stage_done(run: Run) -> dict | None:
    return run.stage_report(1)
