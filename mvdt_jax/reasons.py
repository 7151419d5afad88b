"""Why a map was or was not identified: one small integer per map, the same codes for every solver
(:mod:`mvdt_jax.identifiers`).

The codes are ordered as the tests run: a map that failed several tests carries the first it failed.
"""

from __future__ import annotations

import numpy as np

IDENTIFIED = 0  # labels reported
NO_HYPOTHESIS = 1  # no pattern could be formed or matched (too few points, no candidate, no solution found)
TOO_FEW_MATCHES = 2  # the best hypothesis labelled fewer stars than the solver accepts
RESIDUAL = 3  # the fitted camera's residual is above the solver's limit
PLATE_SCALE = 4  # the fitted focal length is off the given one by more than the solver accepts
REASONS = ("identified", "no hypothesis", "too few matches", "residual", "plate scale")
"""The name of each code (``REASONS[code]``)."""


def reason_names(codes) -> np.ndarray:
    """``codes [...]`` (ints) -> their names (str array of the same shape)."""
    codes = np.asarray(codes)
    if codes.size and (codes.min() < 0 or codes.max() >= len(REASONS)):
        raise ValueError(f"reason codes must be in 0..{len(REASONS) - 1}, got {np.unique(codes)}")
    return np.asarray(REASONS, dtype=object)[codes]
