"""Scoring of one solver's answer on one real frame, against astrometry.net's solution as truth.

Every solver's answer is turned into one record (:func:`solver_record`): a status, the sky direction of
the frame centre (its boresight) and, per labelled centroid, the centroid's 0-based pixel position and
its catalog star's RA/Dec. The rules, the same for every solver:

- **boresight error**: the angle between the sky direction the solver gives the frame centre
  (0-based ``((W - 1) / 2, (H - 1) / 2)``) and the direction the truth's WCS gives it (astropy
  ``all_pix2world``, SIP included, ``origin=0``);
- **wrong solution**: a boresight error above ``wrong_solution_px`` pixels of the truth's plate scale.
  A right identification lands within a pixel or two (the solvers fit a pinhole; the truth adds SIP),
  a wrong one degrees away, so the threshold only has to sit between the two;
- **wrong label**: a labelled centroid whose catalog star, projected by the truth's WCS
  (``all_world2pix``, SIP included, ``origin=0``), lies more than ``wrong_label_px`` from it. What it
  has to absorb: centroid errors (tenths of a pixel, more on saturated or blended stars), the truth's
  own fit residuals and its SIP extrapolation towards the corners (about a pixel), proper motion
  between the catalogs' epochs (Hipparcos at 2000, Gaia at 2025, astrometry.net's Tycho-2; below 0.1 px
  here). The next catalog star down to V 8 is tens of pixels away in these fields, so a mislabel
  shows as an offset far above it. Labels on the far side of the truth's boresight count as wrong.

Frames without truth are scored on solved / not solved and on agreement between the solvers
(:func:`agreement`): the solvers whose boresights lie within ``wrong_solution_px`` (at the frame's
nominal plate scale) of the largest group of mutually close boresights agree; the others do not.
"""

from __future__ import annotations

import math

import numpy as np

from experiments.real_frames_data import Truth, centre_px
from mvdt_jax.geometry import radec_to_unit

STATUSES = ("solved", "not solved", "error", "not installed", "not run")


def solver_record(
    status: str,
    message: str = "",
    *,
    boresight_radec=None,
    label_xy_px=None,
    label_radec_deg=None,
    label_ids=None,
    n_centroids=None,
    extract_ms=None,
    solve_ms=None,
    total_ms=None,
    **extra,
) -> dict:
    """One solver's answer on one frame (see the module docstring); ``total_ms`` defaults to
    ``extract_ms + solve_ms`` where both are known."""
    if status not in STATUSES:
        raise ValueError(f"status must be one of {STATUSES}, got {status!r}")
    xy = np.zeros((0, 2)) if label_xy_px is None else np.asarray(label_xy_px, np.float64).reshape(-1, 2)
    rd = (
        np.zeros((0, 2))
        if label_radec_deg is None
        else np.asarray(label_radec_deg, np.float64).reshape(-1, 2)
    )
    if len(xy) != len(rd):
        raise ValueError(f"{len(xy)} labelled centroids but {len(rd)} catalog positions")
    if total_ms is None and extract_ms is not None and solve_ms is not None:
        total_ms = float(extract_ms) + float(solve_ms)
    rec = {
        "status": status,
        "message": message,
        "n_centroids": n_centroids,
        "n_labelled": int(len(xy)),
        "boresight_radec_deg": None if boresight_radec is None else [float(v) for v in boresight_radec],
        "label_xy_px": xy,
        "label_radec_deg": rd,
        "label_ids": np.zeros(0, np.int64) if label_ids is None else np.asarray(label_ids, np.int64),
        "extract_ms": extract_ms,
        "solve_ms": solve_ms,
        "total_ms": total_ms,
    }
    rec.update(extra)
    return rec


def absent(status: str, message: str) -> dict:
    """The record of a solver that did not run on the frame ("not installed", "not run", "error")."""
    return solver_record(status, message)


def angle_arcsec(radec_a, radec_b) -> float:
    """Angle between two sky directions given as (RA, Dec) in degrees."""
    u, v = radec_to_unit(*radec_a), radec_to_unit(*radec_b)
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(u, v)), float(np.dot(u, v)))) * 3600.0)


def wcs_pix2radec(wcs, xy_px) -> np.ndarray:
    """``[K, 2]`` RA/Dec of 0-based pixels ``xy_px [K, 2]`` under an astropy WCS (distortion included)."""
    xy = np.asarray(xy_px, np.float64).reshape(-1, 2)
    ra, dec = wcs.all_pix2world(xy[:, 0], xy[:, 1], 0)
    return np.stack([np.asarray(ra) % 360.0, np.asarray(dec)], axis=1)


def wcs_boresight(wcs, width_px: int, height_px: int) -> tuple[float, float]:
    """Sky direction of the frame centre under ``wcs`` (an astropy WCS or a FITS header)."""
    if not hasattr(wcs, "all_pix2world"):
        from astropy.wcs import WCS

        wcs = WCS(wcs)
    ra, dec = wcs_pix2radec(wcs, centre_px(width_px, height_px))[0]
    return float(ra), float(dec)


def project_truth(truth: Truth, radec_deg) -> np.ndarray:
    """0-based pixels ``[K, 2]`` of sky points under the truth's WCS, SIP included; NaN for points on the
    far side of its boresight (a gnomonic projection folds them onto the frame)."""
    rd = np.asarray(radec_deg, np.float64).reshape(-1, 2)
    out = np.full((len(rd), 2), np.nan)
    if not len(rd):
        return out
    bore = radec_to_unit(*wcs_boresight(truth.wcs, truth.width_px, truth.height_px))
    front = radec_to_unit(rd[:, 0], rd[:, 1]) @ bore > 0.0
    if np.any(front):
        x, y = truth.wcs.all_world2pix(rd[front, 0], rd[front, 1], 0, quiet=True)
        out[front] = np.stack([x, y], axis=1)
    return out


def score(record: dict, truth: Truth | None, wrong_solution_px: float, wrong_label_px: float) -> dict:
    """The truth's verdict on one record: ``boresight_error_arcsec``, ``wrong_solution`` (bool),
    ``wrong_labels`` / ``labels_checked`` and the median label offset in px. ``None`` entries where
    there is nothing to score (no truth, or not solved)."""
    out = {
        "boresight_error_arcsec": None,
        "wrong_solution": None,
        "wrong_labels": None,
        "labels_checked": 0,
        "label_offset_median_px": None,
        "label_offsets_px": [],
    }
    if truth is None or record["status"] != "solved" or record["boresight_radec_deg"] is None:
        return out
    truth_b = wcs_boresight(truth.wcs, truth.width_px, truth.height_px)
    err = angle_arcsec(record["boresight_radec_deg"], truth_b)
    out["boresight_error_arcsec"] = err
    out["wrong_solution"] = bool(err > wrong_solution_px * truth.plate_scale_arcsec)
    xy = np.asarray(record["label_xy_px"], np.float64).reshape(-1, 2)
    if len(xy):
        proj = project_truth(truth, record["label_radec_deg"])
        off = np.hypot(*(proj - xy).T)
        out["wrong_labels"] = int(np.sum(~(off <= wrong_label_px)))  # NaN (far side) counts as wrong
        out["labels_checked"] = int(len(xy))
        fin = off[np.isfinite(off)]
        out["label_offset_median_px"] = float(np.median(fin)) if len(fin) else None
        # every offset (None: behind the truth's camera), to re-score at another tolerance
        out["label_offsets_px"] = [round(float(x), 3) if np.isfinite(x) else None for x in off]
    else:
        out["wrong_labels"] = 0
    return out


def agreement(records: dict, tol_arcsec: float) -> dict:
    """``{solver: True | False | None}`` for solved records: True when its boresight is within
    ``tol_arcsec`` of the consensus (the solved boresight with the most others within ``tol_arcsec``,
    ties to the first, and those others), False when outside it, None when no two solvers agree
    (nothing to agree with). Unsolved solvers are left out."""
    solved = {
        k: r["boresight_radec_deg"]
        for k, r in records.items()
        if r["status"] == "solved" and r["boresight_radec_deg"] is not None
    }
    names = list(solved)
    if len(names) < 2:
        return dict.fromkeys(names)
    close = {a: [b for b in names if angle_arcsec(solved[a], solved[b]) <= tol_arcsec] for a in names}
    centre = max(names, key=lambda a: len(close[a]))  # max() keeps the first of equals
    if len(close[centre]) < 2:
        return dict.fromkeys(names)
    return {a: a in close[centre] for a in names}


def nominal_scale_arcsec(fov_deg: float, width_px: int) -> float:
    """Plate scale at the centre of a pinhole frame of horizontal FOV ``fov_deg`` across ``width_px``."""
    focal = (width_px / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    return math.degrees(math.atan(1.0 / focal)) * 3600.0
