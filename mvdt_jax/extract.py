"""A fast star extractor: frames in, centroids out, as one jitted, batched array program.

:func:`extract_batch` runs on ``[B, H, W]`` frames of one size in one compiled call (vmapped on an
accelerator, one frame after the other on a CPU: :func:`_compiled` says why) and returns padded arrays
(:class:`ExtractResult`); :func:`to_centroids` turns one frame of it into the
:class:`mvdt_jax.image.Centroids` that the ``sep`` path returns (:func:`mvdt_jax.image.extract_centroids`
with ``method="fast"`` and :func:`mvdt_jax.image.extract_centroids_batch` call this module). Sizes and
capacities are static, decided on the host (:func:`make_plan`): one compilation per frame size, patch,
capacity, K and batch bucket (1, 2, 4, 8 frames); thresholds and the other options are runtime scalars
(:class:`Knobs`), so changing them compiles nothing.

Stages (frame-wide in :mod:`mvdt_jax.extract_frame`, per peak in :mod:`mvdt_jax.extract_peaks`):

1. **matched filter** (:func:`filter_frame`): a separable Gaussian of ``filter_sigma_px`` (the PSF model:
   a point source's S/N is within 10 % of its optimum for a filter within a factor 1.5 of the PSF's
   width), truncated at 2 sigma, unit sum (the filtered frame keeps the data's units), renormalised
   where it falls off the frame. The frame is not background-subtracted first: the filter of the
   smooth background is the background, so every stage subtracts the interpolated mesh where it reads.
2. **background** (:func:`background_mesh`): blocks of ``background_box_px`` (sep's mesh size), each
   measured on 16 x 16 of its filtered pixels: the median of those samples (each already the mean of
   the dozen pixels under the kernel) is about as precise as a median of every pixel, at a sixteenth
   of the reads, and ignores the few a star, a hot pixel or a tree edge lights. The mesh is 3 x 3
   median-filtered (sep's ``fw = fh = 3``: a block covered by a bright star or an object takes its
   neighbours' level) and interpolated bilinearly between block centres: linear, so it never
   overshoots beside a sharp roof or tree edge as a cubic spline does (an overshoot is a false ridge).
3. **noise** (:func:`noise_mesh`): 1.4826 x the median |filtered - background| of the same samples.
   Measuring the filtered frame itself catches what a per-pixel estimate misses: noise correlated
   between neighbours (JPEG blocks, debayering) and the 8-bit quantisation of a dark sky, as the
   threshold sees them. Median-filtered too (an estimate low by chance would let noise peaks
   through), but a block noisier than 1.3 x its neighbourhood (foliage beside clean sky) keeps its
   own; never below the frame's median noise. The medians are bisections (no sort: slow on a CPU).
4. **peaks** (:func:`find_peaks`): local maxima of the filtered frame over the 8 neighbours (a tie goes
   to the first in raster order, so a flat top gives one peak) with S/N >= ``threshold_sigma``; the
   most significant ``capacity`` are taken with ``lax.top_k`` over 2 x 2 tiles (two maxima cannot share
   a tile: they would be neighbours; so the tile's best loses nothing and the selection runs on a
   quarter of the pixels). More peaks than ``capacity`` are counted (``overflow``, ``beyond_capacity``),
   never silently dropped.
5. **measurement** (:func:`measure`), in a ``(2 r + 1)^2`` patch sliced around each peak: its nearest
   peaks (blends, crowding, the footprint's share), the footprint (pixels above the threshold nearer to
   this peak than to a resolved neighbour), flux (background-subtracted sum over it), peak, the
   isophotal centroid; then, for the K kept only, the windowed centroid (:func:`refine`: SExtractor's
   XWIN, from the peak pixel, with the PSF model's sigma as the window).
6. **rejection**, each peak counted under the first that applies: ``faint`` (flux <= 0), ``clutter`` (it
   does not stand out from its surroundings -- the median and spread of the patch border -- or it is
   crowded by resolved peaks: a slope of sky glow, a lit roof, foliage), ``hot_pixel``
   (:mod:`mvdt_jax.image`'s rule on the 3 x 3 box of the brightest pixel; cosmic-ray hits too),
   ``saturated`` (its raw brightest pixel at or above ``saturation``), ``blended`` (below), ``edge``
   (isophotal centroid within ``edge_px`` of the border); peaks whose footprint has fewer than
   ``min_area_px`` pixels are not detections at all (as in sep). The ``max_sources`` largest fluxes are
   kept.

**Blends** are split deliberately: a peak with a brighter one within the patch radius is kept apart
(``FLAG_NEIGHBOUR``) only when the filtered frame dips between them by ``dip_sigma`` times the noise and
``dip_fraction`` of its height (a resolved pair: each its own footprint and windowed centroid);
otherwise it is a bump on the brighter star's wing (noise, a JPEG ringing, a bloom) and is merged
into it (``blended``). ``deblend=False`` merges every such peak. Peaks closer than the 8-neighbourhood
are one peak.

Coordinates are 0-based pixel centres, ``x`` = column, ``y`` = row (downwards), as in
:mod:`mvdt_jax.image`. Inside the kernel, empty slots of padded outputs hold NaN (floats) or -1 (ints)
and ``valid`` marks the filled ones.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .centroids import REJECT_REASONS, Centroids
from .extract_frame import (  # noqa: F401 (the stages, public here)
    background_mesh,
    filter_frame,
    find_peaks,
    masked_quantile,
    median_filter3,
    mesh_at,
    noise_mesh,
    small_median,
    smooth,
    upsample,
)
from .extract_peaks import (  # noqa: F401
    FLAG_ISOPHOTAL,
    FLAG_NEIGHBOUR,
    FLAG_TRUNCATED,
    KERNEL_REASONS,
    measure,
    refine,
    windowed_centroid,
)

_SAMPLES_PER_BLOCK_SIDE = 16  # background and noise: the median of 16 x 16 filtered pixels per block
_MAX_BATCH = 8  # larger batches run in chunks of 8 images (vmapped, memory grows with the chunk)

TRACE_COUNT = [0]  # traces of the kernel (one per compilation): tests check a same-shape call adds none


@dataclass(frozen=True)
class ExtractPlan:
    """Every choice of an extraction (hashable): frame size, capacities and options.

    Build it with :func:`make_plan`, which checks the options; the fields are in pixels where they say
    ``_px`` and in noise sigmas (of the filtered frame) where they say ``_sigma``. The fields named in
    :data:`KNOB_FIELDS` are runtime scalars of the kernel; the others are static (a compilation each).
    """

    height_px: int
    width_px: int
    box_px: int  # background block side (a multiple of sample_stride_px)
    sample_stride_px: int  # background and noise are measured on every sample_stride_px-th pixel
    filter_sigma_px: float
    patch_radius_px: int  # measurement patch (2 r + 1)^2 around each peak
    capacity: int  # peaks measured per image
    max_sources: int  # K: stars returned per image
    threshold_sigma: float
    min_area_px: int
    edge_px: float
    hot_pixel_max_npix: int
    hot_pixel_peak_fraction: float
    saturation: float  # inf: none
    deblend: bool
    dip_sigma: float
    dip_fraction: float
    compactness: float

    @property
    def filter_taps(self) -> tuple:
        """1-D Gaussian taps of the matched filter (unit sum), ``2 * ceil(2 sigma) + 1`` of them (beyond
        2 sigma a tap weighs under 14 % of the centre's and adds little S/N for its cost)."""
        r = max(1, int(math.ceil(2.0 * self.filter_sigma_px)))
        t = np.exp(-0.5 * (np.arange(-r, r + 1) / self.filter_sigma_px) ** 2)
        return tuple(float(v) for v in t / t.sum())

    @property
    def noise_gain(self) -> float:
        """Noise of the filtered frame over the noise of a white-noise frame (the 2-D kernel's L2 norm)."""
        return float(np.sum(np.square(self.filter_taps)))


KNOB_FIELDS = ("threshold_sigma", "min_area_px", "edge_px", "hot_pixel_max_npix", "hot_pixel_peak_fraction",
               "saturation", "dip_sigma", "dip_fraction", "compactness", "deblend")


class Knobs(NamedTuple):
    """The options that are runtime scalars of the kernel (float32, ``deblend`` as 0 / 1): changing them
    reuses the compiled program; only sizes and capacities (the rest of :class:`ExtractPlan`) are static."""

    threshold_sigma: jax.Array
    min_area_px: jax.Array
    edge_px: jax.Array
    hot_pixel_max_npix: jax.Array
    hot_pixel_peak_fraction: jax.Array
    saturation: jax.Array
    dip_sigma: jax.Array
    dip_fraction: jax.Array
    compactness: jax.Array
    deblend: jax.Array


def knob_vector(plan: ExtractPlan) -> np.ndarray:
    """The runtime options of ``plan`` as one float32 vector ``[len(KNOB_FIELDS)]`` (one transfer)."""
    return np.array([float(getattr(plan, name)) for name in KNOB_FIELDS], np.float32)


def knobs_of(plan: ExtractPlan) -> Knobs:
    """The runtime options of ``plan`` as float32 scalars."""
    return Knobs(*(np.float32(v) for v in knob_vector(plan)))


@functools.lru_cache(maxsize=256)
def static_part(plan: ExtractPlan) -> ExtractPlan:
    """``plan`` with its runtime options reset to the defaults: the key of one compilation."""
    return dataclasses.replace(plan, **{name: getattr(_DEFAULT_PLAN, name) for name in KNOB_FIELDS})


def make_plan(height_px: int, width_px: int, *, threshold_sigma: float = 5.0, min_area_px: int = 5,
              max_sources: int | None = 60, capacity: int | None = None, edge_px: float = 3.0,
              hot_pixel_max_npix: int = 1, hot_pixel_peak_fraction: float = 0.6,
              saturation: float | None = None, background_box_px: int = 64, filter_sigma_px: float = 1.0,
              patch_radius_px: int = 8, deblend: bool = True, dip_sigma: float = 3.0,
              dip_fraction: float = 0.05, compactness: float = 0.5) -> ExtractPlan:
    """The plan of one frame size and set of options (the module docstring says what each stage does).

    Args (those shared with :func:`mvdt_jax.image.extract_centroids` mean the same there):
        threshold_sigma: detection S/N in the matched-filtered frame; min_area_px: fewest footprint
            pixels of a detection; max_sources: K, the brightest kept (None: all measured, K =
            capacity); capacity: peaks measured (default ``max(256, 4 K)``, 1024 without K: hot pixels
            and rejected peaks take places too; more are counted as ``beyond_capacity``); edge_px,
            hot_pixel_max_npix, hot_pixel_peak_fraction, saturation (None: off): the rejections;
            background_box_px: mesh block side (shrunk to a quarter of a small frame's side, as the sep
            path does); deblend: keep resolved pairs apart (False: merge every secondary peak).
        filter_sigma_px: the PSF model (matched filter and centroid window), pixels; patch_radius_px:
            measurement patch; dip_sigma, dip_fraction: the dip that resolves a pair; compactness: the
            share of its height a peak must stand above its patch border (clutter).
    Raises:
        ValueError: one line naming a bad option.
    """
    h, w = int(height_px), int(width_px)
    if h < 1 or w < 1:
        raise ValueError(f"the frame must have at least one pixel, got {h} x {w}")

    def positive(name, v, integer=False, allow_zero=False):
        ok = isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool) \
            and math.isfinite(float(v)) and (float(v) >= 0 if allow_zero else float(v) > 0)
        if not ok or (integer and float(v) != int(v)):
            kind = "integer" if integer else "number"
            raise ValueError(f"{name} must be a {'non-negative' if allow_zero else 'positive'} {kind}, "
                             f"got {v!r}")

    positive("threshold_sigma", threshold_sigma)
    positive("min_area_px", min_area_px, integer=True, allow_zero=True)
    if max_sources is not None:
        positive("max_sources", max_sources, integer=True, allow_zero=True)
    if capacity is not None:
        positive("capacity", capacity, integer=True)
    positive("edge_px", edge_px, allow_zero=True)
    positive("hot_pixel_max_npix", hot_pixel_max_npix, integer=True, allow_zero=True)
    positive("hot_pixel_peak_fraction", hot_pixel_peak_fraction)
    positive("background_box_px", background_box_px, integer=True)
    positive("filter_sigma_px", filter_sigma_px)
    positive("patch_radius_px", patch_radius_px, integer=True)
    positive("dip_sigma", dip_sigma, allow_zero=True)
    positive("dip_fraction", dip_fraction, allow_zero=True)
    positive("compactness", compactness, allow_zero=True)
    if saturation is not None and not (isinstance(saturation, int | float | np.integer | np.floating)
                                       and not math.isnan(float(saturation))):
        raise ValueError(f"saturation must be a number or None, got {saturation!r}")
    if int(patch_radius_px) < 2:
        raise ValueError(f"patch_radius_px must be at least 2 (the hot-pixel box and a border), got "
                         f"{patch_radius_px}")
    k = None if max_sources is None else int(max_sources)
    cap = int(capacity) if capacity is not None else (max(256, 4 * k) if k is not None else 1024)
    cap = max(cap, 1)
    k = cap if k is None else min(k, cap)
    box = int(max(4, min(int(background_box_px), w // 4 or 1, h // 4 or 1)))
    if box >= 2 * _SAMPLES_PER_BLOCK_SIDE:  # a whole number of samples per block side
        box -= box % _SAMPLES_PER_BLOCK_SIDE
        stride = box // _SAMPLES_PER_BLOCK_SIDE
    else:  # a small frame: every pixel is a sample
        stride = 1
    return ExtractPlan(h, w, box, stride, float(filter_sigma_px), int(patch_radius_px),
                       cap, k, float(threshold_sigma), int(min_area_px), float(edge_px),
                       int(hot_pixel_max_npix), float(hot_pixel_peak_fraction),
                       math.inf if saturation is None else float(saturation), bool(deblend),
                       float(dip_sigma), float(dip_fraction), float(compactness))


_DEFAULT_PLAN = make_plan(1, 1)


class ExtractResult(NamedTuple):
    """Padded results of a batch of ``B`` frames (host numpy arrays); slot ``k`` of image ``b`` is a star
    where ``valid[b, k]``, stars brightest (largest flux) first.

    xy_px ``[B, K, 2]`` float32 (x = column, y = row; NaN when not valid); flux, peak ``[B, K]`` float32
    (background-subtracted data units; NaN); npix, flag ``[B, K]`` int32 (-1); valid ``[B, K]`` bool;
    rejected ``[B, R]`` int32 counts in :data:`mvdt_jax.image.REJECT_REASONS` order; n_detected ``[B]``;
    overflow ``[B]`` bool (more peaks than the capacity: the faintest were not measured, counted in
    ``rejected`` as ``beyond_capacity``); background ``[B]`` (median level, data units); noise_px ``[B]``
    (the frame's median noise per pixel, white-equivalent, data units).
    """

    xy_px: np.ndarray
    flux: np.ndarray
    peak: np.ndarray
    npix: np.ndarray
    flag: np.ndarray
    valid: np.ndarray
    rejected: np.ndarray
    n_detected: np.ndarray
    overflow: np.ndarray
    background: np.ndarray
    noise_px: np.ndarray


# ------------------------------------------------------------------------------------------ kernel


def extract_one(img, knobs: Knobs, plan: ExtractPlan) -> dict:
    """The whole extractor on one frame ``img [H, W]`` float32 (traced; batched by :func:`_compiled`).

    The pixels must be finite (:func:`extract_batch` replaces the others). Returns a dict of the
    :class:`ExtractResult` fields for one image (``[K]`` arrays and scalars).
    """
    TRACE_COUNT[0] += 1
    # the filtered frame is written once, in a border of the patch radius; every later stage reads
    # slices of it. The filter of the smooth (piecewise linear) background is the background itself:
    # the filtered frame is not background-subtracted, each stage subtracts the mesh where it reads
    r = plan.patch_radius_px
    h, w = plan.height_px, plan.width_px
    filtered_r = filter_frame(img, plan.filter_taps, r)
    filtered = filtered_r[r:r + h, r:r + w]
    bg_mesh = background_mesh(filtered, plan)
    sig_mesh, sig_floor = noise_mesh(filtered, bg_mesh, plan)
    sig_tiles = upsample(sig_mesh, plan, 2, 0.5)
    py, px, snr, n_peaks = find_peaks(filtered_r, r, upsample(bg_mesh, plan, 2, 0.5), sig_tiles, plan, knobs)
    alive = snr > -jnp.inf
    sigma_c = sig_tiles[py // 2, px // 2]  # the noise the peak was detected against
    m = measure(img, filtered_r, r, bg_mesh, sigma_c, py, px, alive, plan, knobs)

    reason = m["reason"]
    keep = reason == -1
    k = plan.max_sources
    top, idx = lax.top_k(jnp.where(keep, m["flux"], -jnp.inf), max(k, 1))  # K = 0: one slot, never valid
    valid = (top > -jnp.inf) & (jnp.arange(max(k, 1)) < k)
    x, y, flag = refine(m, idx, plan)
    counts = {name: jnp.sum(reason == i).astype(jnp.int32) for i, name in enumerate(KERNEL_REASONS)}
    counts["beyond_max_sources"] = (jnp.sum(keep) - jnp.sum(valid)).astype(jnp.int32)
    n_unexamined = jnp.maximum(n_peaks - plan.capacity, 0).astype(jnp.int32)
    counts["beyond_capacity"] = n_unexamined
    rejected = jnp.stack([counts.get(name, jnp.zeros((), jnp.int32)) for name in REJECT_REASONS])
    n_small = jnp.sum(reason == -2).astype(jnp.int32)
    nan = jnp.float32(jnp.nan)
    return dict(
        xy_px=jnp.where(valid[:, None], jnp.stack([x, y], axis=1), nan),
        flux=jnp.where(valid, m["flux"][idx], nan), peak=jnp.where(valid, m["peak"][idx], nan),
        npix=jnp.where(valid, m["npix"][idx], -1), flag=jnp.where(valid, flag, -1), valid=valid,
        rejected=rejected, n_detected=n_peaks - n_small, overflow=n_unexamined > 0,
        background=small_median(bg_mesh),
        noise_px=sig_floor / plan.noise_gain)


@functools.lru_cache(maxsize=64)
def _compiled(plan: ExtractPlan, backend: str):
    """The jitted batch kernel of a static plan (see :func:`static_part`): ``(images, knobs)``.

    On an accelerator the frames are vmapped (one wide program fills the device); on a CPU they run
    one after the other inside the one compiled call (``lax.map``; the blank frames that pad a batch
    to its bucket are skipped by ``lax.cond``): a frame's passes then stay in the cache, where the
    vmapped passes over 4 frames at once ran at half the speed per frame (4 ESA frames on this 2-core
    machine, minimum of 10 calls: 20 ms per frame vmapped, 10 ms in lax.map and in single calls)."""
    def one(img, knobs):
        return extract_one(img, knobs, plan)

    if backend != "cpu":
        return jax.jit(lambda images, vec, n_real: jax.vmap(one, in_axes=(0, None))(images, Knobs(*vec)))

    def frames(images, vec, n_real):
        knobs = Knobs(*vec)
        if images.shape[0] == 1:  # no loop: XLA splits a loop-free frame's passes over the cores
            return jax.tree_util.tree_map(lambda a: a[None], one(images[0], knobs))
        blank = jax.eval_shape(one, images[0], knobs)

        def each(args):  # the blank frames that pad a batch to its bucket cost nothing here
            i, img = args
            return lax.cond(i < n_real, lambda: one(img, knobs),
                            lambda: jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), blank))

        return lax.map(each, (jnp.arange(images.shape[0]), images))

    return jax.jit(frames)


def _bucket(n: int) -> int:
    """Batch sizes are padded to 1, 2, 4 or 8 images: at most four compilations per plan."""
    return 1 << max(0, (n - 1).bit_length()) if n < _MAX_BATCH else _MAX_BATCH


def extract_batch(images, plan: ExtractPlan) -> ExtractResult:
    """Run the extractor on ``images [B, H, W]`` (any real dtype; converted to float32) of one size.

    Batches are cut into chunks of at most 8 images and each chunk padded to a power of two (with
    blank frames, which find nothing) so that any ``B`` reuses at most four compilations. Returns an
    :class:`ExtractResult` of host arrays with ``B`` rows.
    """
    a = np.asarray(images)
    if a.ndim != 3:
        raise ValueError(f"images must be [B, H, W], got shape {a.shape}")
    if a.shape[1:] != (plan.height_px, plan.width_px):
        raise ValueError(f"images are {a.shape[1]} x {a.shape[2]} px, the plan is for "
                         f"{plan.height_px} x {plan.width_px}")
    if a.dtype.kind not in "biuf":
        raise ValueError(f"pixel type {a.dtype} is not a real number")
    a = a.astype(np.float32, copy=False)
    if a.size and not np.isfinite(a.max() - a.min()):  # NaN or inf somewhere (or a range beyond float32)
        a = a.copy()  # as read_image does: the median of the finite pixels (a blank frame if none)
        finite = np.isfinite(a)
        for i in np.flatnonzero(~finite.reshape(len(a), -1).all(axis=1)):  # only the images with NaN/inf
            a[i][~finite[i]] = np.median(a[i][finite[i]]) if finite[i].any() else 0.0
    backend = jax.default_backend()
    fn = _compiled(static_part(plan), backend)
    knobs = knob_vector(plan)
    parts = []
    for start in range(0, a.shape[0], _MAX_BATCH):
        chunk = a[start:start + _MAX_BATCH]
        n = chunk.shape[0]
        size = _bucket(n)
        if size > n:
            chunk = np.concatenate([chunk, np.zeros((size - n, *chunk.shape[1:]), np.float32)])
        out = jax.device_get(fn(chunk, knobs, np.int32(n)))
        parts.append({key: v[:n] for key, v in out.items()})
    if not parts:
        return _empty_result(plan, 0)
    return ExtractResult(**{key: np.concatenate([p[key] for p in parts]) for key in parts[0]})


def _empty_result(plan: ExtractPlan, b: int) -> ExtractResult:
    k = max(plan.max_sources, 1)
    return ExtractResult(np.full((b, k, 2), np.nan, np.float32), np.full((b, k), np.nan, np.float32),
                         np.full((b, k), np.nan, np.float32), np.full((b, k), -1, np.int32),
                         np.full((b, k), -1, np.int32), np.zeros((b, k), bool),
                         np.zeros((b, len(REJECT_REASONS)), np.int32), np.zeros(b, np.int32),
                         np.zeros(b, bool), np.zeros(b, np.float32), np.zeros(b, np.float32))


def to_centroids(result: ExtractResult, i: int, plan: ExtractPlan) -> Centroids:
    """Image ``i`` of a batch as :class:`mvdt_jax.image.Centroids` (brightest first, float64 coordinates)."""
    v = result.valid[i]
    return Centroids(result.xy_px[i][v].astype(np.float64), result.flux[i][v].astype(np.float64),
                     result.peak[i][v].astype(np.float64), result.npix[i][v].astype(int),
                     result.flag[i][v].astype(int), plan.width_px, plan.height_px,
                     float(result.background[i]), float(result.noise_px[i]), int(result.n_detected[i]),
                     {name: int(c) for name, c in zip(REJECT_REASONS, result.rejected[i], strict=True)})
