"""Per-peak measurement of the fast extractor (:mod:`mvdt_jax.extract`): a patch gathered around each
peak gives its blends, footprint, flux, hot-pixel and clutter tests, and the windowed centroid.

Arrays are ``[C, ...]`` over the C peak slots of one frame (batched by :mod:`mvdt_jax.extract`);
patches are ``[C, P, P]`` with ``P = 2 r + 1`` around the peak pixel, in the frame's pixel units.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

if TYPE_CHECKING:  # annotations only: extract imports these modules
    from .extract import ExtractPlan, Knobs

from .extract_frame import masked_quantile, mesh_patches

FLAG_NEIGHBOUR = 1  # a brighter, resolved peak lies within the patch: kept apart, its light may bias the flux
FLAG_TRUNCATED = 2  # the measurement patch crosses the frame border
FLAG_ISOPHOTAL = 256  # the windowed centroid failed or moved too far: the isophotal centroid is reported
KERNEL_REASONS = ("faint", "clutter", "hot_pixel", "saturated", "blended", "edge")  # the order they apply
_NEIGHBOURS = 4  # the nearest peaks looked at: blends, crowding and the footprint split
_CROWD = 3  # a peak with 3 resolved others within twice the patch radius is part of a textured object
_CLUTTER_SPREAD = 1.5  # a border spread above 1.5 x the noise is texture, not a noise fluctuation
_CORE_LEVEL = 0.25  # hot-pixel rule (as mvdt_jax.image): a neighbour at this fraction of the peak is lit
WINDOW_ITERATIONS = 5  # the windowed centroid moves by under 1e-3 px after 5 iterations (real frames)
_WINDOW_NSIG = 4.0  # the window reaches 4 sigma (SExtractor's WINPOS_NSIG)


def _windows(padded, pad: int, py, px, r: int, h: int, w: int):
    """The ``(2 r + 1)^2`` patches centred on ``(py, px)`` of an ``[h, w]`` frame given with ``pad >= r``
    pixels all round: ``[C, P, P]`` and the in-frame mask. One slice per peak: a gather of every
    pixel costs several times more on a CPU."""
    size = 2 * r + 1

    def one(y, x):
        return lax.dynamic_slice(padded, (y + pad - r, x + pad - r), (size, size))

    win = jax.vmap(one)(py, px)
    return win, _inside(py, px, r, h, w)


def _inside(py, px, r: int, h: int, w: int):
    """``[C, P, P]``: the patch pixels that lie in the ``[h, w]`` frame."""
    off = np.arange(-r, r + 1)
    iny = (py[:, None] + off >= 0) & (py[:, None] + off < h)
    inx = (px[:, None] + off >= 0) & (px[:, None] + off < w)
    return iny[:, :, None] & inx[:, None, :]


def _gather(a, py, px, r: int):
    """The patches of the unpadded frame ``a [h, w]``: ``[C, P, P]`` (0 off the frame) and the in-frame
    mask, pixel by pixel: cheaper than a padded copy of a large frame for a few hundred patches."""
    h, w = a.shape
    off = np.arange(-r, r + 1)
    yy = jnp.clip(py[:, None] + off, 0, h - 1)
    xx = jnp.clip(px[:, None] + off, 0, w - 1)
    inside = _inside(py, px, r, h, w)
    return jnp.where(inside, a[yy[:, :, None], xx[:, None, :]], 0.0), inside


def windowed_centroid(values, inside, x0, y0, sig, gx, gy, iterations: int = WINDOW_ITERATIONS):
    """SExtractor's windowed centroid (XWIN) in patches: ``x <- x + 2 sum(w I dx) / sum(w I)`` with
    ``w = exp(-d^2 / 2 sig^2)``, iterated from ``(x0, y0)``.

    values, inside ``[C, P, P]``; x0, y0, sig ``[C]`` (patch coordinates, pixels); gx, gy ``[P, P]`` pixel
    offsets (a patch of radius about ``4 sig``: SExtractor's window reaches ``4 sig`` too, here as a
    square, so that the Gaussian factorises into a row and a column weight and each step costs two
    short exponentials per pixel row instead of one per pixel). The factor 2 makes the iteration
    converge on the centre of a Gaussian star (the weighted mean of a Gaussian under a Gaussian window
    of the same width lies halfway). Returns ``(x, y, ok)``: ok is False where the weighted sum was
    not positive at some step.
    """
    img = jnp.where(inside, values, 0.0)
    cols, rows = jnp.asarray(gx[0]), jnp.asarray(gy[:, 0])  # [P] column and row offsets
    inv2s2 = (0.5 / (sig * sig))[:, None]

    def step(_, state):
        x, y, ok = state
        dxs, dys = cols[None, :] - x[:, None], rows[None, :] - y[:, None]  # [C, P]
        wx, wy = jnp.exp(-dxs * dxs * inv2s2), jnp.exp(-dys * dys * inv2s2)
        u = jnp.sum(img * wx[:, None, :], axis=2)  # [C, P]: each row weighted along x
        v = jnp.sum(img * (wx * dxs)[:, None, :], axis=2)
        den = jnp.sum(wy * u, axis=1)
        good = den > 0
        safe = jnp.where(good, den, 1.0)
        x = jnp.where(good, x + 2.0 * jnp.sum(wy * v, axis=1) / safe, x)
        y = jnp.where(good, y + 2.0 * jnp.sum(wy * dys * u, axis=1) / safe, y)
        return x, y, ok & good

    # a few steps on K small patches: unrolled, they fuse into a handful of kernels
    return lax.fori_loop(0, iterations, step, (x0, y0, jnp.ones_like(x0, bool)), unroll=True)


def _patch_grid(r: int) -> tuple:
    """Offsets ``(oy, ox)`` int32 ``[P, P]`` of a patch of radius ``r``."""
    off = np.arange(-r, r + 1, dtype=np.int32)
    oy, ox = np.meshgrid(off, off, indexing="ij")
    return oy, ox


def measure(img, filtered, pad: int, bg_mesh, sigma_c, py, px, alive, plan: ExtractPlan,
            knobs: Knobs) -> dict:
    """Blends, footprint, flux, isophotal centroid and rejection of each peak, from a patch around it.

    img: the raw ``[H, W]`` frame; filtered: the matched-filtered one with ``pad >= r`` pixels all round
    (:func:`mvdt_jax.extract_frame.filter_frame`; masked here); bg_mesh
    ``[nby, nbx]`` (the background, interpolated at the patch pixels); sigma_c ``[C]`` the filtered
    noise at each peak; py, px ``[C]`` int32 peak pixels in descending S/N; alive ``[C]`` bool (a peak
    in the slot). Returns a dict of
    ``[C]`` arrays -- x, y (isophotal centroid, pixels), flux, peak, npix, flag, reason (index into
    :data:`KERNEL_REASONS`; -1 kept, -2 not a detection: footprint below ``min_area_px``; -3 empty
    slot), px, py -- and the patches ``vals``, ``inside`` ``[C, P, P]`` (background-subtracted pixels,
    in-frame mask) that :func:`refine` measures the kept ones in.

    The footprint is the pixels above the threshold that are nearer to this peak than to any resolved
    neighbour (:func:`_neighbours`): neighbours share out a blend, and a neighbour's light neither
    moves this centroid nor adds to this flux.
    """
    r = plan.patch_radius_px
    oy, ox = _patch_grid(r)
    gy, gx = oy.astype(np.float32), ox.astype(np.float32)
    h, w = plan.height_px, plan.width_px
    raw, inside = _gather(img, py, px, r)  # [C, P, P]
    bg = mesh_patches(bg_mesh, plan, py, px, np.arange(-r, r + 1))
    vals = jnp.where(inside, raw - bg, 0.0)
    filt = jnp.where(inside, _windows(filtered, pad, py, px, r, h, w)[0] - bg, 0.0)  # filtered bg: bg
    centre = filt[:, r, r]

    merged, resolved_nb, crowded, ny, nx, near = _neighbours(filt, centre, sigma_c, py, px, alive, r, knobs)
    ny, nx = ny[:, :, None, None], nx[:, :, None, None]
    own = jnp.all(~near[:, :, None, None] | ((gy * gy + gx * gx) <= (gy - ny) ** 2 + (gx - nx) ** 2), axis=1)
    fp = inside & own & (filt >= (knobs.threshold_sigma * sigma_c)[:, None, None])
    fp = fp.at[:, r, r].set(True)  # the peak itself passed the detection test
    npix = jnp.sum(fp, axis=(1, 2)).astype(jnp.int32)
    flux = jnp.sum(jnp.where(fp, vals, 0.0), axis=(1, 2))
    wts = jnp.where(fp, jnp.maximum(vals, 0.0), 0.0)  # the isophotal centroid: the fallback of the window
    sw = jnp.sum(wts, axis=(1, 2))
    safe = jnp.where(sw > 0, sw, 1.0)
    x = px.astype(jnp.float32) + jnp.sum(wts * gx, axis=(1, 2)) / safe
    y = py.astype(jnp.float32) + jnp.sum(wts * gy, axis=(1, 2)) / safe

    hot, peak, raw_peak = _hot_pixel(vals, raw, r, knobs)
    compact = _stands_out(filt, inside, centre, sigma_c, knobs)
    edge = (jnp.minimum(x, y) < knobs.edge_px) | (x > w - 1 - knobs.edge_px) | (y > h - 1 - knobs.edge_px)
    tests = [~(jnp.isfinite(flux) & (flux > 0)), ~compact | crowded, hot, raw_peak >= knobs.saturation,
             merged, edge]
    reason = jnp.full(centre.shape, -1, jnp.int32)
    for i, bad in reversed(list(enumerate(tests))):  # the first test that applies names the reason
        reason = jnp.where(bad, i, reason)
    reason = jnp.where(npix.astype(jnp.float32) < knobs.min_area_px, -2, reason)
    reason = jnp.where(alive, reason, -3)
    flag = (jnp.where(resolved_nb, FLAG_NEIGHBOUR, 0)
            | jnp.where(jnp.all(inside, axis=(1, 2)), 0, FLAG_TRUNCATED)).astype(jnp.int32)
    return dict(x=x, y=y, flux=flux, peak=peak, npix=npix, flag=flag, reason=reason, vals=vals,
                inside=inside, px=px, py=py)


def _neighbours(filt, centre, sigma_c, py, px, alive, r: int, knobs: Knobs) -> tuple:
    """The peaks around each peak, from its :data:`_NEIGHBOURS` nearest within twice the patch radius.

    Blends: a peak whose nearest brighter neighbour lies within the patch radius is merged into it (a
    bump on its wing) unless the filtered frame dips between them by ``dip_sigma`` noise and
    ``dip_fraction`` of the peak's height on the straight way (then resolved: kept apart).
    Crowding: :data:`_CROWD` resolved neighbours (foliage, a lit roof, a cloud edge). The sky at
    5 sigma is sparse (the densest development frame, about 220 detections in 0.8 Mpx, expects 0.2
    others within 16 px), and a bright star's own bumps are merged, so they do not count.

    Returns ``merged``, ``resolved_nb``, ``crowded`` ``[C]`` bool and, for the footprint split, the
    neighbours' offsets ``ny, nx`` ``[C, M]`` (pixels) with ``near [C, M]`` (a resolved one within reach).
    """
    n = centre.shape[0]
    m = min(_NEIGHBOURS, max(n - 1, 1))
    dyy = (py[None, :] - py[:, None]).astype(jnp.float32)
    dxx = (px[None, :] - px[:, None]).astype(jnp.float32)
    others = alive[None, :] & alive[:, None] & ~np.eye(n, dtype=bool)
    neg_d2, nj = lax.top_k(jnp.where(others, -(dyy * dyy + dxx * dxx), -jnp.inf), m)  # [C, M], nearest first
    d2 = -neg_d2
    ny, nx = jnp.take_along_axis(dyy, nj, axis=1), jnp.take_along_axis(dxx, nj, axis=1)
    # the peaks come in descending S/N; within a patch the noise is one level: an earlier one is brighter
    brighter = (nj < jnp.arange(n)[:, None]) & (d2 <= float(r * r))
    first = jnp.argmax(brighter, axis=1)
    has_nb = jnp.any(brighter, axis=1)
    by = jnp.take_along_axis(ny, first[:, None], axis=1)
    bx = jnp.take_along_axis(nx, first[:, None], axis=1)
    t = (np.arange(1, 2 * r + 1, dtype=np.float32) / (2 * r + 1))[None, :]
    ly = jnp.clip(jnp.round(r + t * by), 0, 2 * r).astype(jnp.int32)
    lx = jnp.clip(jnp.round(r + t * bx), 0, 2 * r).astype(jnp.int32)
    line = jnp.take_along_axis(filt.reshape(n, -1), ly * (2 * r + 1) + lx, axis=1)
    dip = centre - jnp.min(line, axis=1)
    resolved = (dip >= knobs.dip_sigma * sigma_c) & (dip >= knobs.dip_fraction * centre) & (knobs.deblend > 0)
    merged = has_nb & ~resolved
    near = (d2 <= float(4 * r * r)) & ~merged[nj]
    crowded = jnp.sum(near, axis=1) >= _CROWD
    return merged, has_nb & resolved, crowded, ny, nx, near


def _hot_pixel(vals, raw, r: int, knobs: Knobs) -> tuple:
    """:mod:`mvdt_jax.image`'s hot-pixel rule on the 3 x 3 box around the brightest pixel of the central
    3 x 3 (the filtered maximum may sit beside it): ``(hot, peak, raw_peak)`` ``[C]``."""
    n = vals.shape[0]
    p = 2 * r + 1
    core = vals[:, r - 1:r + 2, r - 1:r + 2].reshape(n, 9)
    k = jnp.argmax(core, axis=1)
    peak = jnp.max(core, axis=1)
    o = np.arange(-1, 2)
    box_at = ((r + k // 3 - 1)[:, None] + np.repeat(o, 3)[None]) * p \
        + (r + k % 3 - 1)[:, None] + np.tile(o, 3)[None]  # the flat indices of its 3 x 3 box
    box = jnp.take_along_axis(vals.reshape(n, -1), box_at, axis=1)  # 0 off the frame, as image.py's
    box_sum = jnp.sum(box, axis=1)
    peak_fraction = jnp.where(box_sum > 0, peak / jnp.where(box_sum > 0, box_sum, 1.0), 1.0)
    n_core = jnp.sum(box >= _CORE_LEVEL * peak[:, None], axis=1).astype(jnp.float32)
    raw_peak = jnp.take_along_axis(raw.reshape(n, -1), box_at[:, 4:5], axis=1)[:, 0]
    hot = (n_core <= knobs.hot_pixel_max_npix) | (peak_fraction >= knobs.hot_pixel_peak_fraction)
    return hot, peak, raw_peak


def _stands_out(filt, inside, centre, sigma_c, knobs: Knobs):
    """Whether each peak stands out from its surroundings ``[C]``: above the median of the patch border
    by ``compactness`` of its height (a slope or a lit object raises its border as much as its centre),
    and by ``threshold_sigma`` times the border's spread where that exceeds the noise by more than its
    own uncertainty could explain (64 correlated border pixels measure it to about 20 %): in foliage,
    on a roof or in cloud the surroundings themselves are full of bright spots."""
    def edge(a):  # the patch's border, by slices (a static gather costs more)
        return jnp.concatenate([a[:, 0, :], a[:, -1, :], a[:, 1:-1, 0], a[:, 1:-1, -1]], axis=1)

    ring_vals, ring_in = edge(filt), edge(inside)
    ring = masked_quantile(ring_vals, ring_in, 0.5, steps=12)  # to range / 4096
    ring = jnp.where(jnp.isfinite(ring), ring, 0.0)
    spread = 1.4826 * masked_quantile(jnp.abs(ring_vals - ring[:, None]), ring_in, 0.5, steps=9,
                                      geometric=True)  # to 3.3 %: enough for a factor 1.5
    local_noise = jnp.maximum(sigma_c, jnp.where(jnp.isfinite(spread), spread, 0.0) / _CLUTTER_SPREAD)
    height = centre - ring
    return (height >= knobs.compactness * centre) & (height >= knobs.threshold_sigma * local_noise)


def refine(m: dict, idx, plan: ExtractPlan) -> tuple:
    """Windowed centroids of the peaks ``idx [K]`` of :func:`measure`'s output: ``(x, y, flag)`` ``[K]``,
    iterated from the peak pixel; the isophotal centroid is kept (``FLAG_ISOPHOTAL``) where the window
    fails or moves by more than max(1 px, its sigma). Only the K stars returned are refined, in the
    central ``4 sigma`` of their patches.

    The window's sigma is the PSF model of the matched filter, ``filter_sigma_px``: a window as wide as
    the PSF gives nearly the least noisy centroid, and one much below 0.9 px is biased towards the
    pixel centre. (A width per star from its footprint's moments, as the sep path takes, grows with
    the star's brightness and adds noise: 0.065 px median distance to astrometry.net's ``.corr``
    positions against 0.043 px with 1 px, pooled over the 18 development frames that have them.)
    """
    sig = plan.filter_sigma_px
    rw = min(plan.patch_radius_px, int(math.ceil(_WINDOW_NSIG * sig)))
    r = plan.patch_radius_px
    oy, ox = _patch_grid(rw)
    cx, cy = m["px"][idx].astype(jnp.float32), m["py"][idx].astype(jnp.float32)  # the peak pixels
    x0, y0 = m["x"][idx] - cx, m["y"][idx] - cy  # the isophotal centroid, in patch coordinates
    sub = (slice(None), slice(r - rw, r + rw + 1), slice(r - rw, r + rw + 1))
    start = jnp.zeros(x0.shape, jnp.float32)  # the peak: a resolved neighbour's light never pulls it off
    xw, yw, ok = windowed_centroid(m["vals"][idx][sub], m["inside"][idx][sub], start, start,
                                   jnp.full(x0.shape, sig, jnp.float32), ox.astype(np.float32),
                                   oy.astype(np.float32))
    moved = jnp.hypot(xw, yw)
    win_ok = ok & jnp.isfinite(moved) & (moved < max(1.0, sig))
    flag = m["flag"][idx] | jnp.where(win_ok, 0, FLAG_ISOPHOTAL).astype(jnp.int32)
    return cx + jnp.where(win_ok, xw, x0), cy + jnp.where(win_ok, yw, y0), flag
