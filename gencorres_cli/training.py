"""What the training stages (I and III) share: the device choice, checkpoints that carry
every random state (so that a resumed run is the same run, bit for bit), the per-epoch
loss log, and a stop on Ctrl-C / SIGTERM that saves a checkpoint first."""

from __future__ import annotations

import csv
import io
import logging
import signal
import threading

import numpy as np
import torch

from gencorres import progress
from gencorres.errors import GencorresError
from gencorres.fsutil import atomic_path, write_text

log = logging.getLogger("gencorres")


def pick_device(name: str) -> torch.device:
    """``auto`` (CUDA where there is one, else the CPU), ``cpu`` or ``cuda``."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise GencorresError("--device cuda: no CUDA device is available here")
    if name not in ("cpu", "cuda"):
        raise GencorresError(f"device {name!r}: choose auto, cpu or cuda")
    return torch.device(name)


def limit_threads(n: int | None):
    """At most ``n`` CPU threads in this process, for torch and for the BLAS and OpenMP
    pools of numpy and scipy (threadpoolctl; each of numpy and scipy loads an OpenBLAS of
    its own); None or 0 leaves them as they are. torch's limit alone is not enough: stage
    II, the alignment and the refinement are numpy and scipy, and two processes on two
    cores that each keep OpenBLAS's default pool (one thread a core) spin against each
    other: two ARAP ICPs at once (stage II's core) took 2.2x as long as with one thread
    each (benchmarks/bench_threads.py), and with four jobs on the cores vector dots of the
    size of its CG solve 25-35x (docs/benchmarks.md, "CPU threads")."""
    if not n:
        return
    import scipy.linalg  # noqa: F401  (scipy's BLAS loaded, so that it is limited too)
    import scipy.sparse.linalg  # noqa: F401
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(int(n))
    threadpool_limits(limits=int(n))  # called, not entered: it holds until the process ends


def begin(run, k: int, c: dict, resume: bool, device: str, rank_seeded: bool = False):
    """The common start of a training stage k with config section ``c``: the device, the
    checkpoint path (an existing one is refused unless ``resume``), the CPU threads
    (``limit_threads``) and global seed, and the stage's own random generators: a numpy
    one that every rank draws alike, and a torch one, alike too unless ``rank_seeded``
    (then rank r adds r to the seed; rank 0 and a single process draw the same).
    -> (device, checkpoint path, numpy Generator, torch Generator)"""
    from gencorres import distributed

    dev = pick_device(device)
    ckpt_path = run.stage(k) / "checkpoint.pt"
    if ckpt_path.exists() and not resume:
        raise GencorresError(f"{ckpt_path} exists: pass --resume to continue it, or --force to "
                             f"start stage {progress.ROMAN.get(k, k)} over")
    limit_threads(c.get("threads"))
    torch.manual_seed(c["seed"])  # the networks' initial weights, alike on every rank
    return (dev, ckpt_path, np.random.default_rng(c["seed"]),
            torch.Generator().manual_seed(c["seed"] + (distributed.rank() if rank_seeded
                                                       else 0)))


def save_checkpoint(path, state: dict, rng: np.random.Generator, gen: torch.Generator):
    """Write ``state`` plus the random states (numpy generator, torch global, and every
    rank's torch generator) to ``path`` (temporary name, then renamed; rank 0 writes, every
    rank must call it)."""
    from gencorres import distributed

    gens = distributed.gather_objects(gen.get_state())
    if not distributed.is_main():
        return
    state = {**state, "numpy_rng": rng.bit_generator.state, "torch_gen": gens[0],
             "torch_rng": torch.get_rng_state(), "world_size": len(gens)}
    if len(gens) > 1:
        state["torch_gen_ranks"] = gens
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def load_checkpoint(path, dev, rng: np.random.Generator, gen: torch.Generator,
                    expect: dict | None = None) -> dict | None:
    """Read a checkpoint of :func:`save_checkpoint` and restore its random states into
    ``rng``, ``gen`` and torch's global generator; returns the state. ``expect``: entries
    the state must hold (a missing one counts as 1: a checkpoint from before it was
    written); where one differs, nothing is restored and None is returned."""
    try:
        state = torch.load(path, map_location=dev, weights_only=False)
    except Exception as exc:  # noqa: BLE001 - a truncated or foreign file
        raise GencorresError(f"{path}: unreadable checkpoint ({type(exc).__name__}); start "
                             "the stage over with --force")
    if any(state.get(k, 1) != v for k, v in (expect or {}).items()):
        return None
    from gencorres import distributed

    n = state.get("world_size", 1)
    if n != distributed.world_size():
        raise GencorresError(f"{path} was written by {n} process(es), this launch has "
                             f"{distributed.world_size()}: relaunch with "
                             f"--nproc-per-node/--nnodes making {n}, or --force to start "
                             "the stage over")
    rng.bit_generator.state = state["numpy_rng"]
    gen.set_state(state["torch_gen_ranks"][distributed.rank()] if n > 1 else state["torch_gen"])
    torch.set_rng_state(state["torch_rng"])
    return state


def write_log(path, rows: list[dict], fields: list[str]):
    """The per-epoch loss log as CSV (rank 0 writes)."""
    from gencorres import distributed

    if not distributed.is_main():
        return
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields)
    w.writeheader()
    w.writerows(rows)
    write_text(path, buf.getvalue())


class Interrupted(GencorresError):
    """A stage stopped by Ctrl-C or SIGTERM after saving what it had."""


class StopOnSignal:
    """While active, the first SIGINT or SIGTERM only sets ``requested`` (the loop saves a
    checkpoint at its next epoch boundary and raises :class:`Interrupted`); a second one
    stops at once. Only in the main thread (elsewhere signals cannot be caught); nested
    uses share the outer one."""

    _active: StopOnSignal | None = None

    def __init__(self):
        self.requested = False
        self._old = {}

    def __enter__(self):
        if StopOnSignal._active is not None:
            return StopOnSignal._active
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        StopOnSignal._active = self
        return self

    def __exit__(self, *exc):
        if StopOnSignal._active is self:
            for sig, old in self._old.items():
                signal.signal(sig, old)
            StopOnSignal._active = None
        return False

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        log.warning("stop requested: saving what is done, then stopping (again to stop at once)")


def stop_requested() -> bool:
    """Whether a stop was asked for in this process's :class:`StopOnSignal` (False if
    none)."""
    return StopOnSignal._active is not None and StopOnSignal._active.requested


def stop_everywhere(device="cpu") -> bool:
    """:func:`stop_requested` on any rank, the same answer on every rank (a collective:
    every rank calls it at the same step, so that all stop together)."""
    from gencorres import distributed

    return distributed.any_rank(stop_requested(), device)
