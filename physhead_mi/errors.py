"""The project's error base class: every domain error derives from it.

The CLI maps a :class:`PhysheadError` (and only it, besides the few standard errors it names) to
one line on stderr and exit code 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import numpy as np


class PhysheadError(Exception):
    """A user-facing error: bad input, a refused output folder, a failed stage. Its message names
    the file, the key or element, and what is allowed."""


def check_finite(name: str, a) -> np.ndarray:
    """``a`` as float64, or a ValueError naming the first NaN/inf entry (NaN/inf input is refused
    where it enters, never propagated)."""
    a = np.asarray(a, dtype=np.float64)
    bad = ~np.isfinite(a)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{name}: non-finite value {a[idx]} at index {idx}; NaN/inf input is rejected")
    return a
