"""The frame pipeline's last step: the camera with radial distortion fitted to the identified stars,
and every point labelled again against the catalog stars that camera puts in the frame.

An identifier's labels come from a pinhole camera and a generous match radius (improved MVDT-SI's
relabel accepts up to ``match_cap_arcsec``): on a wide lens the edge stars sit pixels from where a
pinhole puts them, and a faint catalog star beside a detected one can take its label. Here, per frame:

1. the camera is fitted with radial distortion (:func:`mvdt_jax.distortion.fit_attitude_distorted`, the
   terms the stars determine; none on a narrow field or with few stars) to the labelled points, once
   more without any label far off the others' camera (:data:`OUTLIER_K`);
2. every point is labelled again, loosely (within ``clip(MATCH_K * rms, MATCH_MIN_PX, LOOSE_MAX_PX)``
   pixels of the catalog star the camera puts nearest, one-to-one): the edge stars a pinhole missed come
   in, a label the identifier got wrong goes, and the camera is fitted again with them -- now the edges
   determine the distortion;
3. the catalog stars within the frame's circumscribed circle are projected through it, and each point
   takes the star nearest to it when (a) it lies within ``clip(MATCH_K * rms, MATCH_MIN_PX,
   MATCH_MAX_PX)`` pixels, (b) the point is that star's nearest point too (one-to-one), and (c) no other
   star of comparable brightness (within :data:`BLEND_MAG`) lies within :data:`BLEND_FACTOR` times that
   radius: such a point may be a blend of both, and is left unlabelled rather than given either;
4. the camera is fitted again to those labels: the reported camera, rays and residuals.

Shapes: ``B`` frames of ``N`` (padded) points, ``S`` catalog candidates per frame (padded to a power of
two, so that few shapes compile). Pixels are the frame the identifier solved (a mirrored solution's
y flipped), 0-based.
"""

from __future__ import annotations

import warnings

import jax
import numpy as np

from .attitude import pixels_to_rays
from .distortion import fit_attitude_distorted, project_catalog_distorted

MATCH_K = 4.0  # match radius: this many times the fit's RMS ...
MATCH_MIN_PX = 1.0  # ... clipped to [MATCH_MIN_PX, MATCH_MAX_PX] pixels: centroids of real frames
MATCH_MAX_PX = 3.0  # scatter by a fraction of a pixel, and a star further off is not this one
LOOSE_MAX_PX = 8.0  # step 2's radius at most: an unmodelled lens moves the edge stars a few pixels
OUTLIER_K = 5.0  # step 1: a label whose residual exceeds this many times the median ...
OUTLIER_MIN_PX = 3.0  # ... and this many pixels is dropped before the first fit is used
BLEND_FACTOR = 2.0  # another star within this many match radii ...
BLEND_MAG = 1.5  # ... and less than this much fainter than the nearest: the point may be a blend
DISTORTION_TERMS = 2  # the terms asked for (the fit keeps those the stars determine)


def refine_frames(xy, valid, labels, cat, *, width, height, centre, fit_centre: bool, flip=None):
    """The refined cameras and labels of ``B`` identified frames.

    ``xy [B, N, 2]`` px (the solved frame), ``valid [B, N]``, ``labels [B, N]`` catalog ids (-1 none),
    ``cat``: the :class:`~mvdt_jax.catalog.Catalog` of the ids; ``width``, ``height`` px; ``centre``:
    ``[B, 2]`` optical centres (the solved frame) or ``None`` with ``fit_centre``; ``flip [B, 2]``: what
    takes the solved frame's pixels back to the image's (``(1, -1)`` for a mirrored solution; default
    ones), for the test of which stars fall inside the image.
    Returns ``(cameras, labels [B, N] int64, rays [B, N, 3])``: the
    :class:`~mvdt_jax.distortion.DistortedAttitude` of each frame (host arrays, leading ``[B]``), the new
    labels and the J2000 ray of every point."""
    xy = np.asarray(xy, np.float32)
    att = _fit(xy, labels, cat, width, height, centre, fit_centre)
    # a label far off the camera of the others is not trusted even for a first fit (least squares follow it)
    res_px = np.asarray(att.residual_arcsec) / np.asarray(att.plate_scale_arcsec)[:, None]
    with warnings.catch_warnings():  # a frame without labels has no median: NaN, as meant
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(np.where(labels >= 0, res_px, np.nan), axis=1, keepdims=True)
    outlier = (labels >= 0) & (res_px > np.maximum(OUTLIER_MIN_PX, OUTLIER_K * np.nan_to_num(med)))
    if outlier.any():
        labels = np.where(outlier, -1, labels)
        att = _fit(xy, labels, cat, width, height, centre, fit_centre)
    flip = np.ones((len(xy), 2), np.float32) if flip is None else np.asarray(flip, np.float32)
    loose = relabel_frames(xy, valid, att, cat, width, height, flip, max_px=LOOSE_MAX_PX, blends=False)
    loose = np.where((loose >= 0).sum(1, keepdims=True) >= 3, loose, labels)  # too few: keep the first
    att = _fit(xy, loose, cat, width, height, centre, fit_centre)
    new = relabel_frames(xy, valid, att, cat, width, height, flip)
    att = _fit(xy, new, cat, width, height, centre, fit_centre)
    rays = np.asarray(_rays(att, xy), np.float64)
    return jax.device_get(att), new, rays


def _fit(xy, labels, cat, width, height, centre, fit_centre):
    idx = cat.index_of(np.maximum(labels, 0))
    use = (labels >= 0) & (idx >= 0)
    v = np.where(use[..., None], cat.unit_vectors[np.maximum(idx, 0)], 0.0).astype(np.float32)
    return fit_attitude_distorted(xy, v, use, float(width), centre, height=float(height),
                                  fit_centre=fit_centre, terms=DISTORTION_TERMS)


@jax.jit
def _rays(att, xy):
    return pixels_to_rays(att, xy)


@jax.jit
def _project(att, uv):
    return project_catalog_distorted(att, uv)


def relabel_frames(xy, valid, att, cat, width, height, flip, *, max_px: float = MATCH_MAX_PX,
                   blends: bool = True) -> np.ndarray:
    """Steps 2 and 3 of the module docstring for every frame: labels ``[B, N]`` (catalog ids, -1 none),
    within ``clip(MATCH_K * rms, MATCH_MIN_PX, max_px)``; ``blends``: leave a possible blend
    unlabelled."""
    att_h = jax.device_get(att)
    b, n = xy.shape[:2]
    bore = np.asarray(att_h.rotation, np.float64)[:, :, 2]  # [B, 3]
    # the frame's circumscribed circle (with the distortion's reach), as an angle from the boresight
    reach = 1.2 * np.arctan(0.5 * np.hypot(width, height) / np.asarray(att_h.focal, np.float64))
    near = (np.asarray(cat.unit_vectors, np.float64) @ bore.T) > np.cos(reach)[None, :]  # [K, B]
    counts = near.sum(0)
    s = max(8, 1 << int(max(counts.max(), 1) - 1).bit_length())
    cand = np.full((b, s), -1, np.int64)
    for i in range(b):  # per frame: the catalog rows near its boresight (host index work only)
        rows = np.flatnonzero(near[:, i])
        cand[i, :len(rows)] = rows
    uv = np.where((cand >= 0)[..., None], cat.unit_vectors[np.maximum(cand, 0)], 0.0).astype(np.float32)
    pxy, ok = jax.device_get(_project(att, uv))
    img = pxy * flip[:, None, :]  # in the image's pixels, where the frame's edges are
    ok = ok & (cand >= 0) & (img[..., 0] >= -0.5) & (img[..., 0] <= width - 0.5) & (img[..., 1] >= -0.5) \
        & (img[..., 1] <= height - 0.5)
    rms_px = np.asarray(att_h.rms_arcsec, np.float64) / np.asarray(att_h.plate_scale_arcsec, np.float64)
    tol = np.clip(MATCH_K * np.nan_to_num(rms_px, nan=max_px), MATCH_MIN_PX, max_px)  # [B]
    mags = np.where(cand >= 0, np.asarray(cat.magnitudes)[np.maximum(cand, 0)], np.inf)
    d = np.hypot(xy[:, :, None, 0] - pxy[:, None, :, 0], xy[:, :, None, 1] - pxy[:, None, :, 1])  # [B, N, S]
    d = np.where(valid[:, :, None] & ok[:, None, :], d, np.inf)
    j = np.argmin(d, axis=2)  # [B, N] nearest star
    d1 = np.take_along_axis(d, j[..., None], 2)[..., 0]
    mutual = np.take_along_axis(np.argmin(d, axis=1), j, 1) == np.arange(n)[None, :]
    m1 = np.take_along_axis(mags, j, 1)
    # another star near the point, not much fainter than the nearest: a blend may have moved the centroid
    rival = (d <= BLEND_FACTOR * tol[:, None, None]) & (mags[:, None, :] < m1[..., None] + BLEND_MAG)
    rival &= (np.arange(s)[None, None, :] != j[..., None]) & blends
    keep = valid & mutual & (d1 <= tol[:, None]) & ~rival.any(2) & np.asarray(att_h.ok)[:, None]
    return np.where(keep, np.asarray(cat.ids)[np.maximum(np.take_along_axis(cand, j, 1), 0)], -1)
