"""Several processes on one run (``torchrun``): the process group, who writes, and the
collective steps the stages share. One process (no ``WORLD_SIZE`` in the environment, or
1) is the default, and then every function here is a no-op, so a single process computes
exactly what it always did.

    torchrun --nproc-per-node N $(which gencorres) fit SCANS --out RUN
    torchrun --nnodes M --node-rank K --rdzv-endpoint HOST:PORT --nproc-per-node N \\
        $(which gencorres) fit SCANS --out RUN           (on each of M machines)

Stages I and III split every batch of shapes over the ranks (rank r takes positions r,
r + N, ... of the batch), weight each rank's loss by its share of the batch and sum the
gradients over the ranks (one flattened all-reduce per step), so that N ranks take the
same step as one process with the whole batch; the random draws that the whole batch
shares (permutations, point subsets, the encoder's noise, r_d's directions) are drawn on
every rank from generators seeded alike. Each rank evaluates its own regularizer latents.
Stage II shards the shapes over the ranks. Rank 0 alone writes the shared files (the
per-shape stage II fits are written by the rank that fits them).
"""

from __future__ import annotations

import atexit
import datetime
import os

import torch

from gencorres.errors import GencorresError

TIMEOUT = datetime.timedelta(minutes=30)  # a collective waits this long for a lost rank


def _dist():
    import torch.distributed as dist

    return dist if dist.is_available() and dist.is_initialized() else None


def world_size() -> int:
    dist = _dist()
    return dist.get_world_size() if dist else 1


def rank() -> int:
    dist = _dist()
    return dist.get_rank() if dist else 0


def is_main() -> bool:
    return rank() == 0


def setup(device: str = "auto") -> int:
    """Join the process group that torchrun describes in the environment (gloo on CPU,
    NCCL on CUDA; each rank on its local GPU). Returns the world size (1: no group)."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or _dist() is not None:
        return world_size()
    import torch.distributed as dist

    from gencorres.training import pick_device

    use_cuda = pick_device(device).type == "cuda"  # refuses cuda without CUDA
    if use_cuda:
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    try:
        dist.init_process_group("nccl" if use_cuda else "gloo", timeout=TIMEOUT)
    except Exception as exc:  # noqa: BLE001 - a rendezvous that fails, in one line
        raise GencorresError(f"cannot join the torchrun process group: {exc}")
    # leave the group while the interpreter is whole: gloo's worker threads, left to the
    # interpreter's teardown, abort the process now and then ("terminate called without an
    # active exception", SIGABRT), and torchrun then fails a run that had finished. That
    # alone did not stop it (CI, twice in 268 tests): the command line also ends each rank
    # at once after leaving the group (cli._exit); this is for callers of the Python API
    atexit.register(teardown)
    if not is_main():
        from gencorres import progress

        progress.QUIET = True  # one set of progress bars: rank 0's
    return world_size()


def teardown():
    """Leave the process group (a no-op without one); registered at exit by ``setup``."""
    dist = _dist()
    if dist:
        dist.destroy_process_group()


def barrier():
    dist = _dist()
    if dist:
        dist.barrier()


def batch_share(n: int) -> tuple[list[int], float]:
    """This rank's part of an n-item batch: (its positions r, r + N, ..., its share of the
    batch, the weight of its mean loss). One process: every position, weight 1."""
    positions = list(range(rank(), n, world_size()))
    return positions, len(positions) / n


def shard(items: list) -> list:
    """This rank's share of a list of independent jobs."""
    return items[rank()::world_size()]


def sum_gradients(params):
    """Sum every parameter's gradient over the ranks, in one flattened all-reduce (None
    gradients count as zeros and become zeros)."""
    dist = _dist()
    if not dist:
        return
    params = [p for p in params if p.requires_grad]
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    flat = torch.cat([p.grad.reshape(-1) for p in params])
    dist.all_reduce(flat)
    offset = 0
    for p in params:
        p.grad.copy_(flat[offset:offset + p.numel()].view_as(p))
        offset += p.numel()


def sum_values(values: list[float], device="cpu") -> list[float]:
    """Floats summed over the ranks (the epoch's accumulated losses, counts)."""
    dist = _dist()
    if not dist:
        return list(values)
    t = torch.tensor(values, dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return t.tolist()


def sum_dict(values: dict, device="cpu") -> dict:
    """A dict of floats summed over the ranks, key by key (as it is without a group)."""
    return dict(zip(values, sum_values(list(values.values()), device), strict=True))


def any_rank(flag: bool, device="cpu") -> bool:
    """True on every rank if it is true on any (so that all ranks stop at the same step)."""
    dist = _dist()
    if not dist:
        return flag
    t = torch.tensor([1.0 if flag else 0.0], device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


def gather_objects(obj) -> list:
    """Every rank's ``obj``, in rank order (a list of one without a group)."""
    dist = _dist()
    if not dist:
        return [obj]
    out = [None] * world_size()
    dist.all_gather_object(out, obj)
    return out


def fill_batch(local: torch.Tensor, positions: list[int], n: int) -> torch.Tensor:
    """The whole batch (n, ...) of a per-item tensor of which this rank holds ``positions``
    (detached; summed over the ranks, each position held by one rank)."""
    if world_size() == 1:
        return local.detach()
    full = local.new_zeros((n, *local.shape[1:]))
    full[positions] = local.detach()
    _dist().all_reduce(full)
    return full
