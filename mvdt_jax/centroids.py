"""What an extractor returns: :class:`Centroids`, the stars of one frame, and the rejection reasons it
counts (:data:`REJECT_REASONS`). Shared by the sep path (:mod:`mvdt_jax.image`) and the fast one
(:mod:`mvdt_jax.extract`), neither of which imports the other at load time."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

# the sep path uses the first five; the fast path (mvdt_jax.extract) also rejects peaks that do not stand
# out from their surroundings (a slope, a lit object, foliage: "clutter"), bumps merged into a brighter
# neighbour, and counts the peaks beyond its static capacity, which it never measured
REJECT_REASONS = ("faint", "hot_pixel", "saturated", "edge", "beyond_max_sources", "clutter", "blended",
                  "beyond_capacity")


class Centroids(NamedTuple):
    """Stars found in one frame, brightest (largest ``flux``) first; K = ``len(flux)``.

    Pixel coordinates are 0-based pixel centres (the centre of the top-left pixel is ``(0, 0)``).
    """

    xy_px: np.ndarray  # [K, 2] float64: (x = column, y = row), windowed centroid
    flux: np.ndarray  # [K] float64: background-subtracted sum over the detection footprint (data units)
    peak: np.ndarray  # [K] float64: highest background-subtracted pixel (data units)
    npix: np.ndarray  # [K] int: pixels in the detection footprint
    flag: np.ndarray  # [K] int: sep's extraction flags (sep.OBJ_MERGED, ...); fast: mvdt_jax.extract.FLAG_*
    width_px: int
    height_px: int
    background: float  # median background level (data units)
    background_rms: float  # median noise per pixel used for the threshold (data units)
    n_detected: int  # sources sep detected, before any rejection
    rejected: dict  # reason (REJECT_REASONS) -> count; the kept K plus these sum to n_detected
