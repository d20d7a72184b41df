"""Progress bars (rate and ETA) on stderr, silent under --quiet or when not wanted."""

from __future__ import annotations

import sys

from tqdm import tqdm

QUIET = False


def bar(total: int, desc: str, unit: str = "it"):
    """A tqdm bar; a disabled one under --quiet."""
    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, disable=QUIET,
                dynamic_ncols=True, leave=True)
