"""Progress on stderr: tqdm bars (rate and ETA) and one-line stage headers, silent under
--quiet. Inside a multi-stage command (``fit``) the bars say "stage k/N" and each stage
header the time the whole command has taken so far."""

from __future__ import annotations

import contextlib
import sys
import time

from tqdm import tqdm

QUIET = False
ROMAN = {1: "I", 2: "II", 3: "III"}
_plan = {"total": None, "t0": None}


def bar(total: int, desc: str, unit: str = "it", initial: int = 0):
    """A tqdm bar; a disabled one under --quiet. ``initial``: work already done before a
    resume (counted in the bar, not in its rate)."""
    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, disable=QUIET,
                dynamic_ncols=True, leave=True, initial=initial)


def grow(b, n: int):
    """``n`` more steps of work for the bar ``b``, found while it runs."""
    b.total = (b.total or 0) + n
    b.refresh()


@contextlib.contextmanager
def stages(total: int):
    """A command that runs ``total`` stages in a row: numbers the bars and headers."""
    old = dict(_plan)
    _plan.update(total=total, t0=time.perf_counter())
    try:
        yield
    finally:
        _plan.update(old)


def stage_label(k: int, name: str) -> str:
    """A bar's description: "stage 2/3 template fitting", or "stage II template fitting"
    for a stage run on its own."""
    return f"stage {k}/{_plan['total']} {name}" if _plan["total"] else \
        f"stage {ROMAN.get(k, k)} {name}"


def elapsed_min() -> float | None:
    """Minutes since the multi-stage command started (None outside one)."""
    return None if _plan["t0"] is None else (time.perf_counter() - _plan["t0"]) / 60


def header(k: int, name: str, detail: str = ""):
    """One line when a stage starts, with the whole command's time so far."""
    if QUIET:
        return
    so_far = elapsed_min()
    when = f" ({so_far:.1f} min into the fit)" if so_far is not None and so_far > 0.05 else ""
    print(f"{stage_label(k, name)}{': ' + detail if detail else ''}{when}", file=sys.stderr,
          flush=True)


def message(text: str):
    """A progress line on stderr (not under --quiet)."""
    if not QUIET:
        print(text, file=sys.stderr, flush=True)
