"""Frame-level stages of the fast extractor (:mod:`mvdt_jax.extract`): robust block statistics without
sorting, the background and noise meshes, their interpolation, the matched filter and the peak search.

Each function works on one frame (batched by :mod:`mvdt_jax.extract`); shapes are in the docstrings,
``plan`` is an :class:`mvdt_jax.extract.ExtractPlan` (static sizes) and ``knobs`` its runtime options
(:class:`mvdt_jax.extract.Knobs`). Why each stage is built as it is: the docstring of
:mod:`mvdt_jax.extract`.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

import jax.numpy as jnp
import numpy as np
from jax import lax

if TYPE_CHECKING:  # annotations only: extract imports these modules
    from .extract import ExtractPlan, Knobs

_TEXTURE_NOISE = 1.3  # a block noisier than 1.3 x its neighbourhood keeps its own noise (texture)


# ------------------------------------------------------------------------------ robust statistics


def masked_quantile(values, mask, q: float, steps: int = 24, geometric: bool = False):
    """The ``q`` quantile of ``values [..., n]`` where ``mask`` (bisection: no sort, which is slow on CPU).

    Linear bisection between the masked min and max (precision ``range / 2^steps``), or, with
    ``geometric``, between ``max * 2^-24`` and ``max`` of non-negative values (relative precision
    ``2^(24 / 2^steps)``; returns 0 when at least the quantile of the values lie below ``max * 2^-24``).
    NaN where the mask is empty. Returns ``[...]`` float32.
    """
    values = values.astype(jnp.float32)
    if isinstance(mask, np.ndarray):  # a static mask: counted here (XLA would fold the constant slowly)
        n = np.sum(mask, axis=-1)
        target = (q * n).astype(np.float32)
    else:
        n = jnp.sum(mask, axis=-1)
        target = q * n.astype(jnp.float32)
    hi = jnp.max(jnp.where(mask, values, -jnp.inf), axis=-1)
    if geometric:
        hi = jnp.maximum(hi, 0.0)
        lo = hi * 2.0 ** -24
        zero = jnp.sum(mask & (values <= lo[..., None]), axis=-1).astype(jnp.float32) >= target

        def cut(lo, hi):
            return jnp.sqrt(lo * hi)
    else:
        lo = jnp.min(jnp.where(mask, values, jnp.inf), axis=-1)

        def cut(lo, hi):
            return 0.5 * (lo + hi)

    def step(_, bounds):
        lo, hi = bounds
        mid = cut(lo, hi)
        below = jnp.sum(mask & (values <= mid[..., None]), axis=-1).astype(jnp.float32)
        up = below < target  # fewer than the quantile's share at or below mid: it lies above
        return jnp.where(up, mid, lo), jnp.where(up, hi, mid)

    lo, hi = lax.fori_loop(0, steps, step, (lo, hi))
    out = cut(lo, hi)
    if geometric:
        out = jnp.where(zero, 0.0, out)
    return jnp.where(n > 0, out, jnp.nan)


def small_median(a):
    """The median of a small array (a mesh: hundreds of values), by sorting: one operation, where a
    bisection would launch dozens of tiny ones."""
    s = jnp.sort(a.reshape(-1))
    n = s.shape[0]
    return 0.5 * (s[(n - 1) // 2] + s[n // 2])


def median9(stack):
    """Median of ``stack [9, ...]`` along axis 0 with a 19-exchange sorting network (no sort)."""
    p = list(stack)

    def srt(i, j):
        p[i], p[j] = jnp.minimum(p[i], p[j]), jnp.maximum(p[i], p[j])

    for i, j in ((1, 2), (4, 5), (7, 8), (0, 1), (3, 4), (6, 7), (1, 2), (4, 5), (7, 8), (0, 3), (5, 8),
                 (4, 7), (3, 6), (1, 4), (2, 5), (4, 7), (4, 2), (6, 4), (4, 2)):
        srt(i, j)
    return p[4]


def median_filter3(mesh):
    """``mesh [ny, nx]`` 3 x 3 median-filtered, edges replicated."""
    ny, nx = mesh.shape
    p = jnp.pad(mesh, 1, mode="edge")
    return median9(jnp.stack([p[dy:dy + ny, dx:dx + nx] for dy in range(3) for dx in range(3)]))


# ------------------------------------------------------------------------------------ background


def _blocks(plan: ExtractPlan) -> tuple:
    return -(-plan.height_px // plan.box_px), -(-plan.width_px // plan.box_px)


def _block_sums(a, blocks: tuple, box: int, cell: int, fill):
    """``a [h, w]`` padded with ``fill`` to ``blocks = (nby, nbx)`` blocks of ``box`` pixels, summed over
    cells of ``cell x cell`` pixels -> ``[nby, nbx, m * m]`` (``m = box / cell``). The sum runs before the
    transpose, which then moves only ``1 / cell^2`` of the data."""
    nby, nbx = blocks
    xp = np if isinstance(a, np.ndarray) else jnp  # numpy for the static counts
    a = xp.pad(a, ((0, nby * box - a.shape[0]), (0, nbx * box - a.shape[1])), constant_values=fill)
    m = box // cell
    s = a.reshape(nby * m, cell, nbx * m, cell).sum(axis=(1, 3)) if cell > 1 else a
    return s.reshape(nby, m, nbx, m).transpose(0, 2, 1, 3).reshape(nby, nbx, m * m)


def _static_counts(plan: ExtractPlan, stride: int, cell: int) -> np.ndarray:
    """Pixels of the frame in each cell of :func:`_block_sums` (numpy; the padding counts 0)."""
    ones = np.ones((-(-plan.height_px // stride), -(-plan.width_px // stride)), np.float32)
    return np.asarray(_block_sums(ones, _blocks(plan), plan.box_px // stride, cell, 0.0))


def _block_samples(filtered, plan: ExtractPlan):
    """Every ``sample_stride_px``-th pixel of the filtered frame, per block: ``[nby, nbx, n]`` and its
    mask (the padding of partial blocks is out)."""
    st = plan.sample_stride_px
    cells = _block_sums(filtered[::st, ::st], _blocks(plan), plan.box_px // st, 1, 0.0)
    return cells, _static_counts(plan, st, 1) > 0


def background_mesh(filtered, plan: ExtractPlan):
    """Block levels ``[nby, nbx]``: the median of each block's samples of the filtered frame, then 3 x 3
    median-filtered. A filtered pixel is already the mean of the dozen pixels under the kernel, so the
    median of a block's 16 x 16 samples is about as precise as the median of all its pixels' means,
    and reading one pixel in ``stride^2`` costs a sixteenth of a pass."""
    cells, mask = _block_samples(filtered, plan)
    return median_filter3(masked_quantile(cells, mask, 0.5, steps=18))  # to range / 2^18: far below the noise


def _interp_matrix(positions: np.ndarray, n_px: int, box: int) -> np.ndarray:
    """``[n_blocks, len(positions)]`` float32 weights of linear interpolation between the centres of the
    blocks of ``box`` pixels along an axis of ``n_px`` pixels, constant beyond the outer centres (numpy;
    a partial last block sits at the centre of its own pixels)."""
    n_blocks = -(-n_px // box)
    starts = np.arange(n_blocks) * box
    centres = (starts + np.minimum(starts + box, n_px) - 1) / 2.0
    pos = np.asarray(positions, np.float64)
    m = np.zeros((n_blocks, len(pos)), np.float32)
    if n_blocks == 1:
        m[0] = 1.0
        return m
    i1 = np.clip(np.searchsorted(centres, pos, side="right"), 1, n_blocks - 1)
    i0 = i1 - 1
    w1 = np.clip((pos - centres[i0]) / (centres[i1] - centres[i0]), 0.0, 1.0)
    m[i0, np.arange(len(pos))] = 1.0 - w1
    m[i1, np.arange(len(pos))] += w1
    return m


def upsample(mesh, plan: ExtractPlan, step: int = 1, offset: float = 0.0):
    """``mesh [nby, nbx]`` on the grid of pixels ``(step * i + offset, step * j + offset)`` covering the
    frame (``ceil(H / step) x ceil(W / step)``), bilinear between block centres.

    Two matrix products with a few dozen inner terms; the large one (as large as the grid) runs over
    the mesh's shorter side. The products are written so that, vmapped, the large one comes out in the
    frame's natural layout (else XLA transposes the result: a copy as large as the grid)."""
    h, w = -(-plan.height_px // step), -(-plan.width_px // step)
    ay = jnp.asarray(_interp_matrix(step * np.arange(h) + offset, plan.height_px, plan.box_px))  # [nby, h]
    ax = jnp.asarray(_interp_matrix(step * np.arange(w) + offset, plan.width_px, plan.box_px))  # [nbx, w]
    if mesh.shape[0] <= mesh.shape[1]:
        return ay.T @ (mesh @ ax)  # [h, nby] @ [nby, w]
    return (mesh.T @ ay).T @ ax  # [h, nbx] @ [nbx, w]


def _axis_weights(pos, n_px: int, box: int):
    """Interpolation weights ``[..., n_blocks]`` of the positions ``pos`` (pixels, float32) between
    the block centres of an axis of ``n_px`` pixels, as :func:`upsample` interpolates: two nonzero
    weights per position, constant beyond the outer centres. The centres are evenly spaced but for a
    partial last block, whose centre is nearer: the uniform index is right there too."""
    n_blocks = -(-n_px // box)
    starts = np.arange(n_blocks) * box
    centres = (starts + np.minimum(starts + box, n_px) - 1) / 2.0
    if n_blocks == 1:
        return jnp.ones((*pos.shape, 1), jnp.float32)
    i1 = jnp.clip(jnp.floor((pos - float(centres[0])) / box).astype(jnp.int32) + 1, 1, n_blocks - 1)
    c = jnp.asarray(centres, jnp.float32)
    w1 = jnp.clip((pos - c[i1 - 1]) / (c[i1] - c[i1 - 1]), 0.0, 1.0)
    blocks = jnp.arange(n_blocks)
    return (jnp.where(blocks == (i1 - 1)[..., None], (1.0 - w1)[..., None], 0.0)
            + jnp.where(blocks == i1[..., None], w1[..., None], 0.0))


def mesh_at(mesh, plan: ExtractPlan, y, x):
    """``mesh [nby, nbx]`` interpolated as :func:`upsample` does at the pixel positions ``y, x``
    (equal shapes ``[...]``, float32): ``sum_ab wy_a mesh_ab wx_b`` per point."""
    wy = _axis_weights(y, plan.height_px, plan.box_px)
    wx = _axis_weights(x, plan.width_px, plan.box_px)
    return jnp.sum((wy @ mesh) * wx, axis=-1)


def mesh_patches(mesh, plan: ExtractPlan, py, px, offsets):
    """``mesh [nby, nbx]`` interpolated on the patches ``(py + oy, px + ox)`` for the offsets ``[P]``:
    ``[C, P, P]``, as two small matrix products per patch (``wy @ mesh @ wx^T``): gathering four mesh
    values for each patch pixel cost more than the whole rest of the measurement on a CPU."""
    off = np.asarray(offsets, np.float32)
    wy = _axis_weights(py.astype(jnp.float32)[:, None] + off, plan.height_px, plan.box_px)  # [C, P, nby]
    wx = _axis_weights(px.astype(jnp.float32)[:, None] + off, plan.width_px, plan.box_px)  # [C, P, nbx]
    return jnp.einsum("cia,ab,cjb->cij", wy, mesh, wx)


def _edge_norm(n: int, taps: tuple) -> np.ndarray:
    """``1 / (sum of the taps that fall inside)`` for each of ``n`` positions (numpy ``[n]``)."""
    r = len(taps) // 2
    inside = np.convolve(np.ones(n), np.asarray(taps), mode="same") if n >= len(taps) else np.array(
        [sum(t for i, t in enumerate(taps) if 0 <= k + i - r < n) for k in range(n)])
    return (1.0 / inside).astype(np.float32)


def smooth(a, taps: tuple):
    """``a [H, W]`` convolved with the separable kernel ``outer(taps, taps)``; near the border the taps
    that fall off the frame are dropped and the rest renormalised (as :func:`filter_frame`)."""
    h, w = a.shape
    return filter_frame(a, taps, 0)[:h, :w]


def _row_pass(a, taps: tuple):
    """``a [h, w]`` filtered along axis 0 with zeros beyond its first and last rows: the inner rows by
    shifted slices, the ``t`` rows at each end one by one (no padded copy of the frame)."""
    h = a.shape[0]
    t = len(taps) // 2
    if h <= 2 * t:
        p = jnp.pad(a, ((t, t), (0, 0)))
        return sum(tap * p[i:i + h] for i, tap in enumerate(taps))

    def one(y):  # row y of the output, from the rows of a that exist
        return sum(tap * a[y + i - t] for i, tap in enumerate(taps) if 0 <= y + i - t < h)

    inner = sum(tap * a[i:i + h - 2 * t] for i, tap in enumerate(taps))
    top = jnp.stack([one(y) for y in range(t)])
    bottom = jnp.stack([one(y) for y in range(h - t, h)])
    return jnp.concatenate([top, inner, bottom])


def filter_frame(img, taps: tuple, margin: int):
    """The matched filter of the frame ``img [h, w]``, renormalised where the taps fall off the frame,
    set in a border of -inf ``margin`` pixels wide (one more row / column for an odd size: whole 2 x 2
    tiles): ``[2 ceil(h/2) + 2 margin, 2 ceil(w/2) + 2 margin]``. The peak search reads its inner ring,
    the patches its margin, the background samples its interior.

    Zero padding and a static weight (replicating the edge is a concatenation: a full extra copy).
    Each pass ends in a padding because XLA writes a padding out: the pass before it is computed once,
    where fused into the 5 (or 9) shifted reads that follow it would be computed at each; the frame
    itself is never copied."""
    h, w = img.shape
    t = len(taps) // 2
    norm_y, norm_x = _edge_norm(h, taps), _edge_norm(w, taps)
    rows = jnp.pad(_row_pass(img, taps) * norm_y[:, None], ((0, 0), (t, t)))  # [h, w + 2 t]
    out = sum(tap * rows[:, i:i + w] for i, tap in enumerate(taps)) * norm_x[None, :]
    extra_y, extra_x = -h % 2, -w % 2
    return jnp.pad(out, ((margin, margin + extra_y), (margin, margin + extra_x)), constant_values=-jnp.inf)


def noise_mesh(filtered, bg_mesh, plan: ExtractPlan):
    """Noise of the filtered frame per block ``[nby, nbx]``: 1.4826 x median |S - background| on every
    ``sample_stride_px``-th pixel, median-filtered, and floored at the frame's median; and that median."""
    nby, nbx = _blocks(plan)
    st = plan.sample_stride_px
    cells, mask = _block_samples(filtered, plan)
    level = _block_sums(upsample(bg_mesh, plan, step=st), (nby, nbx), plan.box_px // st, 1, 0.0)
    sigma = 1.4826 * masked_quantile(jnp.abs(cells - level), mask, 0.5, steps=12, geometric=True)
    floor = small_median(sigma)
    # the median filter removes dips (an estimate low by chance) and lone bumps; a block whose own noise
    # is well above its neighbourhood's (foliage next to clean sky) keeps it: 256 samples measure the
    # MAD to about 6 %, so 1.3 x is not chance
    smooth_sigma = median_filter3(sigma)
    return jnp.maximum(jnp.where(sigma > _TEXTURE_NOISE * smooth_sigma, sigma, smooth_sigma), floor), floor


# ----------------------------------------------------------------------------------------- peaks


def _is_peak(c, before, after):
    """A peak exceeds its 4 neighbours before it in raster order and is not exceeded by the 4 after it:
    a flat top gives one peak, at its first pixel."""
    return (c > before) & (c >= after)


def find_peaks(filtered, margin: int, bg_tiles, sigma_tiles, plan: ExtractPlan, knobs: Knobs):
    """The ``capacity`` most significant local maxima of ``filtered`` at or above the threshold: the
    ``[H, W]`` frame in a border of -inf ``margin >= 1`` pixels wide (:func:`filter_frame`).

    A peak of the filtered frame (:func:`_is_peak` over the 8 neighbours: a smooth background does not
    move a star's maximum) counts when its S/N, ``(filtered - background) / sigma``, reaches
    ``threshold_sigma``; ``bg_tiles``, ``sigma_tiles [ceil(H/2), ceil(W/2)]`` are the background and the
    noise at the centres of 2 x 2 tiles (both vary over a block, tens of pixels: no full-size map of
    either is ever written). Two peaks cannot share a 2 x 2 tile (they would be
    neighbours), so the best S/N of each tile loses nothing: it is a reduction that reads the frame
    once, and ``lax.top_k`` then runs on a quarter of the pixels. The pixel of each chosen tile is
    found again from its 4 x 4 neighbourhood.

    Returns ``(py, px)`` int32 ``[C]`` (row, column of the peak pixel; 0 in empty slots), ``snr`` ``[C]``
    (descending; -inf in empty slots), and ``n_peaks`` (all peaks above the threshold, measured or not).
    """
    h, w = plan.height_px, plan.width_px
    h2, w2 = -(-h // 2), -(-w // 2)
    hp, wp = 2 * h2, 2 * w2  # the frame padded to whole tiles; p holds one more pixel all round
    m = margin

    def at(a, b, dy, dx):  # the pixels (2 i + a + dy, 2 j + b + dx) of every tile (i, j): [h2, w2]
        y0, x0 = m + a + dy, m + b + dx
        return filtered[y0:y0 + hp:2, x0:x0 + wp:2]

    inv_sigma = jnp.where(sigma_tiles > 0, 1.0 / jnp.maximum(sigma_tiles, jnp.finfo(jnp.float32).tiny), 0.0)

    def score(a, b):  # the S/N of the tiles' pixel (a, b) where it is a peak, else -inf
        c = at(a, b, 0, 0)
        before = functools.reduce(jnp.maximum, [at(a, b, -1, -1), at(a, b, -1, 0), at(a, b, -1, 1),
                                                at(a, b, 0, -1)])
        after = functools.reduce(jnp.maximum, [at(a, b, 0, 1), at(a, b, 1, -1), at(a, b, 1, 0),
                                               at(a, b, 1, 1)])
        snr = (c - bg_tiles) * inv_sigma
        return jnp.where(_is_peak(c, before, after) & (snr >= knobs.threshold_sigma), snr, -jnp.inf)

    # the four pixels of each tile as strided views: no full-size S/N map is written and read back
    # (large frames fall out of the cache)
    best = functools.reduce(jnp.maximum, [score(a, b) for a in (0, 1) for b in (0, 1)]).reshape(-1)
    # (XLA computes it twice, fused into the count and into the selection's input: cheaper, measured,
    # than every way found to make it write it out once)
    n_peaks = jnp.sum(jnp.sum((best > -jnp.inf).reshape(h2, w2), axis=1, dtype=jnp.int32))
    top, tile = lax.top_k(best, min(plan.capacity, h2 * w2))
    ti, tj = tile // w2, tile % w2
    # the tile's 2 x 2 pixels and their neighbours: rows 2 ti - 1 .. 2 ti + 2 of the frame
    win = filtered[(m - 1 + 2 * ti)[:, None, None] + np.arange(4)[None, :, None],
                   (m - 1 + 2 * tj)[:, None, None] + np.arange(4)[None, None, :]]  # [C, 4, 4]
    nb = [[win[:, 1 + dy:3 + dy, 1 + dx:3 + dx] for dx in (-1, 0, 1)] for dy in (-1, 0, 1)]
    peak4 = _is_peak(nb[1][1], functools.reduce(jnp.maximum, [nb[0][0], nb[0][1], nb[0][2], nb[1][0]]),
                     functools.reduce(jnp.maximum, [nb[1][2], nb[2][0], nb[2][1], nb[2][2]]))
    ph = jnp.argmax(peak4.reshape(-1, 4), axis=1)
    py, px = ti * 2 + ph // 2, tj * 2 + ph % 2
    if plan.capacity > h2 * w2:  # a frame smaller than the capacity: pad the slots
        pad = plan.capacity - h2 * w2
        top = jnp.pad(top, (0, pad), constant_values=-jnp.inf)
        py, px = jnp.pad(py, (0, pad)), jnp.pad(px, (0, pad))
    empty = top == -jnp.inf
    return (jnp.where(empty, 0, py).astype(jnp.int32), jnp.where(empty, 0, px).astype(jnp.int32), top,
            n_peaks)
