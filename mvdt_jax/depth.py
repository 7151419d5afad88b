"""How deep a catalog the frame pipeline uses (V magnitude limit), and the catalogs at that depth.

A camera that detects more stars over the same field sees deeper, and a catalog shallower than the
detections leaves most of them unmatched (false stars to the identifier); one much deeper crowds every
neighbourhood. The rule (:func:`choose_mag_limit`): a camera preset's measured depth when the frame is a
preset camera's (package data ``mvdt_jax/data/recommended_depth.json``, written by
``python experiments/camera_report.py`` from the camera protocol's grids), else the depth whose mean
star density over the frame matches its number of detections (:func:`auto_mag_limit`).
"""

from __future__ import annotations

import functools
import json
import math
from importlib import resources
from pathlib import Path

import numpy as np

from .camera import Camera

DEPTH_STEP_MAG = 0.25  # automatic depth: the grid searched (V magnitudes) ...
DEPTH_MIN_MAG = 6.0  # ... and its bounds
DEPTH_MAX_MAG = 8.0
MAG_LIMIT_RANGE = (2.0, 12.0)  # what a given magnitude limit may be
PRESET_FOV_TOLERANCE = 0.02  # a frame is a preset camera's when its size matches and its FOV is this close


HIPPARCOS_COMPLETE_MAG = 8.0  # Hipparcos is complete to about V = 8; a deeper limit takes the gaia catalog
MAX_CATALOG_DEPTH = {"hipparcos": 9.0, "gaia": 9.5}  # the deepest limit a frame's retries reach


def max_catalog_depth(catalog: str) -> float:
    """The deepest V limit worth using with ``catalog`` (``-inf`` for a catalog of a fixed depth)."""
    return MAX_CATALOG_DEPTH.get(catalog, -np.inf)


def catalog_for_depth(catalog: str, mag_limit: float | None) -> str:
    """The catalog that holds the stars of ``catalog`` to ``mag_limit``: Hipparcos-2 lacks a growing
    share of the stars fainter than :data:`HIPPARCOS_COMPLETE_MAG`, and the bundled Gaia DR3 +
    Hipparcos catalog (the same HIP ids for its Hipparcos stars) holds them."""
    if catalog == "hipparcos" and mag_limit is not None and mag_limit > HIPPARCOS_COMPLETE_MAG:
        return "gaia"
    return catalog


class DepthError(ValueError):
    """A bad catalog or magnitude limit; the message is one line for the user."""


@functools.lru_cache(maxsize=2)
def _sky_magnitudes(catalog: str) -> np.ndarray:
    """Every star's magnitude in ``catalog`` (sorted), for the density rule."""
    from .catalog import load_catalog

    return np.sort(load_catalog(catalog, mag_limit=99.0).magnitudes)


def auto_mag_limit(n_points: int, camera: Camera, catalog: str = "hipparcos") -> float:
    """The catalog depth for a frame of ``n_points`` detections: the faintest-needed V limit (on a
    ``DEPTH_STEP_MAG`` grid in ``[DEPTH_MIN_MAG, DEPTH_MAX_MAG]``) at which the catalog's mean star
    density times the frame's solid angle reaches ``n_points``."""
    mags = _sky_magnitudes(catalog)
    per_frame = camera.solid_angle_sr / (4.0 * math.pi)
    grid = np.arange(DEPTH_MIN_MAG, DEPTH_MAX_MAG + 1e-9, DEPTH_STEP_MAG)
    expected = np.searchsorted(mags, grid, side="right") * per_frame
    enough = np.flatnonzero(expected >= n_points)
    return float(grid[enough[0]] if enough.size else grid[-1])


@functools.lru_cache(maxsize=4)
def _recommendations(path: str | None) -> dict:
    try:
        text = (Path(path).read_text(encoding="utf-8") if path is not None else
                resources.files("mvdt_jax.data").joinpath("recommended_depth.json").read_text(encoding="utf-8"))
        return dict(json.loads(text).get("cameras", {}))
    except (OSError, ValueError):
        return {}


def recommended_mag_limit(camera: Camera, path=None) -> tuple[float, str] | None:
    """The measured catalog depth for a camera preset's frames: ``(V limit, preset name)`` when
    ``camera`` has a preset's width and height and its FOV within ``PRESET_FOV_TOLERANCE``, else
    ``None``. ``path``: another recommendations file (default: the package's)."""
    fov = camera.horizontal_fov_deg
    if fov is None or not camera.has_frame:
        return None
    for name, r in sorted(_recommendations(None if path is None else str(path)).items()):
        if (int(r["width_px"]), int(r["height_px"])) == (int(camera.width_px), int(camera.height)) and \
                abs(float(fov) / float(r["fov_deg"]) - 1.0) <= PRESET_FOV_TOLERANCE:
            return float(r["mag_limit"]), name
    return None


def choose_mag_limit(n_points: int, camera: Camera, catalog: str = "hipparcos") -> tuple[float, str]:
    """The depth for frames of ``n_points`` detections: a preset camera's measured depth
    (:func:`recommended_mag_limit`, rule ``"preset NAME"``), else the density rule
    (:func:`auto_mag_limit`, rule ``"auto"``)."""
    rec = recommended_mag_limit(camera)
    if rec is not None and catalog in ("hipparcos", "gaia"):
        return rec[0], f"preset {rec[1]}"
    return auto_mag_limit(n_points, camera, catalog), "auto"


def check_mag_limit(catalog: str, mag_limit):
    """``mag_limit`` checked for ``catalog``: ``None``/``"auto"`` or a number in ``MAG_LIMIT_RANGE``."""
    if mag_limit is None or mag_limit == "auto":
        return None
    try:
        m = float(mag_limit)
    except (TypeError, ValueError):
        raise DepthError(f"the magnitude limit must be a number or auto, got {mag_limit!r}") from None
    if not (math.isfinite(m) and MAG_LIMIT_RANGE[0] <= m <= MAG_LIMIT_RANGE[1]):
        lo, hi = MAG_LIMIT_RANGE
        raise DepthError(f"the magnitude limit must be in [{lo:g}, {hi:g}], got {m:g}")
    if catalog == "contest2019":
        raise DepthError("the contest2019 catalog has a fixed depth (V <= 6.0): a magnitude limit needs "
                         "--catalog hipparcos")
    return m


@functools.lru_cache(maxsize=8)
def load_frame_catalog(catalog: str, mag_limit: float | None = None):
    """The :class:`~mvdt_jax.catalog.Catalog` ``catalog`` at ``mag_limit`` (``None``: its own depth),
    kept in this process."""
    from .catalog import load_catalog

    try:
        if mag_limit is None:
            return load_catalog(catalog)
        return load_catalog(catalog, mag_limit=float(mag_limit))
    except ImportError as exc:
        raise DepthError(f"catalog {catalog!r} is not available: {exc}") from None
