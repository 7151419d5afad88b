"""MVDT-SI on one map (paper Section 4.5): references, double-triangle matching, box verification,
and improved mode's camera fit, relabelling and rejection. Every function here is a fixed-shape program
for ONE map, jittable and vmappable; :mod:`mvdt_jax.batching` runs them over padded batches.

Pipeline for one map, ``xy [N, 2]`` (right-handed plane; any scale, rotation, translation), with ``N``
points, ``R`` references and ``V`` views, so ``Q = R * V`` hypotheses:

1. 4 nearest valid neighbours of every reference ``[R, 4]`` (step 2 chooses the references).
2. references ``[R]`` (:func:`select_references`): all valid points (``lam=None`` or ``N <= lam``) or
   ``lam`` of them chosen at random (faithful) / nearest the centroid first (``reference="centre"``) /
   brightest first (``reference="brightest"``, with a flux).
3. features ``[R, V, 12]`` (:func:`view_features`): view 1 uses (M0, M1, M2, M3), view 2 (M0, M2, M3, M4).
4. matching ``[Q]``: ``s = min_k sum_c |F_c - H_kc|`` (eq. 6, angles in radians) by exact brute
   force over all ``K`` (:func:`match_brute`) or in a window of the ``W`` guide stars whose edge-length
   sum (eq. 8) is nearest (:func:`match_window`); since ``sum|dl| >= |sum dl|`` the window answer is
   certified exact when the sums just outside it differ from the query by at least the best ``s``
   (``window_certified``).
5. verification ``[Q, N]`` (:func:`verify`): the map standardised about (M0, Mj) is laid on guide star
   k's standardised neighbourhood; a point inside a ``box x box`` square centred on a guide neighbour
   takes its id (several: the brightest), else -1; ``r`` = points labelled. Each point binary-searches
   the X-sorted neighbours and tests a strip of ``strip`` of them (certified: ``strip_certified``).
6. the hypothesis with the largest ``r`` wins (ties: smallest ``s``): :func:`hypotheses` runs 1-6.
7. :func:`finish`: the camera fitted to the winner's labels (:func:`fit_camera`), improved mode's
   relabel rounds (:func:`relabel`) and rejection, and the :class:`~mvdt_jax.Solution` of the map.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import reasons
from .attitude import fit_attitude_one, project_catalog
from .config import MVDTConfig
from .database import GuideDatabase
from .features import (
    EDGE_COLUMNS,
    TRIANGLE1_COLUMNS,
    double_triangle,
    min_first_index,
    nearest_neighbours,
    smallest_k,
)
from .geometry import sky_cell_jnp, standardise_jnp
from .result import Solution

BRUTE_BLOCK = 512  # guide stars per block of the brute-force scan (bounds memory)
# the camera fit frees the optical centre only with this many labelled stars: with fewer (a first fit
# from a hypothesis' few labels) the centre is so weakly determined that float rounding alone moved
# fits by 100s of arcsec and flipped improved mode's accept/reject in some maps (docs/ALGORITHM.md §9)
FIT_CENTRE_MIN_MATCHES = 8


def _feature_columns(triangles: int):
    cols = tuple(range(12)) if triangles == 2 else TRIANGLE1_COLUMNS
    edges = tuple(i for i, c in enumerate(cols) if c in EDGE_COLUMNS)
    return np.array(cols), np.array(edges)


def select_references(xy, valid, key, n_refs: int, rule: str, draws=None):
    """Indices ``[R]`` of the reference stars and their mask ``[R]``.

    ``random``: a uniformly random subset of the valid points (all of them when ``R >= N_valid``),
    ranked by ``draws [N]`` (uniform on [0, 1), one per point) or, without them, by draws from ``key``;
    ``centre``: the valid points nearest the centroid of the valid points first;
    ``brightest``: the valid points in ascending ``draws`` (minus the normalised flux: brightest first).
    """
    n = xy.shape[0]
    if n_refs >= n:
        return jnp.arange(n), valid
    if rule in ("random", "brightest"):
        u = jax.random.uniform(key, (n,)) if draws is None else draws
        score = jnp.where(valid, u, 2.0)
    else:
        w = valid.astype(xy.dtype)
        centroid = (w[:, None] * xy).sum(0) / jnp.maximum(w.sum(), 1.0)
        score = jnp.where(valid, jnp.sum((xy - centroid) ** 2, axis=-1), jnp.inf)
    # a few references: successive minima (a stable argsort's picks, ties by index) instead of sorting
    # every point: XLA's CPU sort is slow for short rows (docs/CASCADE.md)
    ref = (smallest_k(jnp.where(jnp.isnan(score), jnp.inf, score), n_refs)[1] if n_refs < TOP_K_FROM
           else jnp.argsort(score)[:n_refs])
    return ref, valid[ref]


def view_features(xy, nbr, nbr_ok, nbr_d2, ref, ref_ok, n_valid, views: int, triangles: int,
                  per_reference: bool = False):
    """Features ``[R, V, C]`` and their mask ``[R, V]`` (``C`` = 12, or 6 for one triangle).

    ``nbr``, ``nbr_ok``, ``nbr_d2``: :func:`nearest_neighbours` of every point ``[N, 4]`` or, with
    ``per_reference``, of the references only ``[R, 4]`` (row ``i`` for ``ref[i]``)."""
    cols, _ = _feature_columns(triangles)
    rows = jnp.arange(ref.shape[0]) if per_reference else ref
    nbr, nbr_ok, nbr_d2 = nbr[rows], nbr_ok[rows], nbr_d2[rows]
    feats, oks = [], []
    for j in range(views):
        f = double_triangle(xy[ref], xy[nbr[:, j]], xy[nbr[:, j + 1]], xy[nbr[:, j + 2]])
        need = j + 2 if triangles == 2 else j + 1
        ok = ref_ok & nbr_ok[:, need] & (nbr_d2[:, j] > 0) & (n_valid >= 4)
        feats.append(f[:, cols])
        oks.append(ok)
    return jnp.stack(feats, axis=1), jnp.stack(oks, axis=1)


TOP_K_FROM = 8  # top_smallest picks fewer than this many entries by successive minima, more by top_k


def top_smallest(d, n: int):
    """The ``n`` smallest entries of ``d [Q, W]`` per row, ascending (ties: lower column first), as
    ``(values [Q, n], columns [Q, n] int32)``: fewer than ``TOP_K_FROM`` by
    :func:`~mvdt_jax.features.smallest_k` (successive minima, several times faster than ``lax.top_k``
    over a window of 128-256 columns on XLA's CPU, the same picks; docs/CASCADE.md), more by
    ``lax.top_k``."""
    if n >= TOP_K_FROM:
        neg, j = jax.lax.top_k(-d, n)
        return -neg, j
    return smallest_k(d, n)


def match_brute(f, f_ok, db: GuideDatabase, triangles: int, n_cand: int = 1):
    """Exact eq. 6 over all guide stars: the ``n_cand`` best guide stars of every query.

    ``f [Q, C]`` -> (guide indices ``[Q, n_cand]``, s ``[Q, n_cand]`` ascending, exact ``[Q]``)."""
    cols, _ = _feature_columns(triangles)
    h = db.features[:, cols]
    k = h.shape[0]
    n_blocks = -(-k // BRUTE_BLOCK)
    pad = n_blocks * BRUTE_BLOCK - k
    h = jnp.pad(h, ((0, pad), (0, 0)))
    h_ok = jnp.pad(db.feature_valid, (0, pad))
    n_cand = min(n_cand, k)

    def block(carry, b):
        best_s, best_k = carry
        hb = jax.lax.dynamic_slice_in_dim(h, b * BRUTE_BLOCK, BRUTE_BLOCK)
        okb = jax.lax.dynamic_slice_in_dim(h_ok, b * BRUTE_BLOCK, BRUTE_BLOCK)
        d = jnp.sum(jnp.abs(f[:, None, :] - hb[None, :, :]), axis=-1)
        d = jnp.where(okb[None, :], d, jnp.inf)
        s_b, j_b = top_smallest(d, n_cand)
        # the carry (lower guide indices) comes first, so ties keep the lower index as argmin would
        s_all = jnp.concatenate([best_s, s_b], axis=1)
        k_all = jnp.concatenate([best_k, b * BRUTE_BLOCK + j_b], axis=1)
        s_new, j = top_smallest(s_all, n_cand)
        return (s_new, jnp.take_along_axis(k_all, j, axis=1)), None

    q = f.shape[0]
    init = (jnp.full((q, n_cand), jnp.inf, f.dtype), jnp.zeros((q, n_cand), jnp.int32))
    (s, kbest), _ = jax.lax.scan(block, init, jnp.arange(n_blocks))
    s = jnp.where(f_ok[:, None], s, jnp.inf)
    return kbest.astype(jnp.int32), s, jnp.ones_like(f_ok)


def match_window(f, f_ok, db: GuideDatabase, triangles: int, window: int, n_cand: int = 1):
    """Eq. 6 restricted to the ``window`` guide stars with the nearest edge-length sums (eq. 7-9).

    Returns (guide indices ``[Q, n_cand]``, s ``[Q, n_cand]`` ascending, certified-exact ``[Q]``)."""
    cols, edges = _feature_columns(triangles)
    if triangles == 2:
        return _window_search(f, f_ok, db.features_by_sum, db.sum_sorted[0], db.sum_order[0], edges,
                              window, n_cand)
    table = jnp.where(db.feature_valid[:, None], db.features[:, cols], jnp.inf)[db.sum_order[1]].T
    return _window_search(f, f_ok, table, db.sum_sorted[1], db.sum_order[1], edges, window, n_cand)


def match_skip(f, f_ok, db: GuideDatabase, window: int, n_cand: int = 1):
    """Eq. 6 against the one-missing-neighbour table (double triangles only): the ``n_cand`` best rows
    ``[Q, n_cand]`` (row ``p*K + k``: pattern ``p`` of guide star ``k``), s ascending, certified."""
    _, edges = _feature_columns(2)
    return _window_search(f, f_ok, db.skip_features_by_sum, db.skip_sum_sorted, db.skip_sum_order,
                          edges, window, n_cand)


def _window_search(f, f_ok, table_by_sum, sums, order, edges, window: int, n_cand: int):
    """The window search of eqs. 7-9 over a feature table ``table_by_sum [C, T]`` (feature-major)
    whose columns follow its ascending edge-length ``sums [T]`` (invalid columns +inf), ``order [T]``
    the row index of each entry: (rows ``[Q, n_cand]``, s ``[Q, n_cand]``, certified ``[Q]``).
    A window is one contiguous ``[C, W]`` slice per query, and eq. 6 runs along ``W`` (vectorised)."""
    k = sums.shape[0]
    w = min(window, k)
    n_cand = min(n_cand, w)
    l_f = jnp.sum(f[:, edges], axis=-1)
    pos = jnp.searchsorted(sums, l_f)
    lo = jnp.clip(pos - w // 2, 0, k - w)
    # eq. 6 accumulated one feature row at a time: each term is a [Q, W] slice that XLA fuses with the
    # sum, where a [Q, C, W] slice would materialise the whole window first (docs/ALGORITHM.md §6.4)
    d = jnp.zeros((f.shape[0], w), f.dtype)
    for c in range(table_by_sum.shape[0]):
        h_c = jax.vmap(lambda start, row=table_by_sum[c]: jax.lax.dynamic_slice_in_dim(row, start, w))(lo)
        d = d + jnp.abs(f[:, c:c + 1] - h_c)  # [Q, W]
    if n_cand == 1:  # argmin's pick (the first of equal minima, as top_k would pick; a NaN first)
        s, j = min_first_index(d, axis=1, nan_first=True)
        s, j = s[:, None], j[:, None]
    else:
        s, j = top_smallest(d, n_cand)
    kbest = order[lo[:, None] + j]
    worst = s[:, -1]
    left_gap = jnp.where(lo > 0, l_f - sums[jnp.maximum(lo - 1, 0)], jnp.inf)
    right_gap = jnp.where(lo + w < k, sums[jnp.minimum(lo + w, k - 1)] - l_f, jnp.inf)
    exact = (left_gap >= worst) & (right_gap >= worst)
    s = jnp.where(f_ok[:, None], s, jnp.inf)
    return kbest.astype(jnp.int32), s, exact


def verify(xy, valid, origin, aux, guide, db: GuideDatabase, box: float, strip: int, aux_xy=None):
    """Box verification of one hypothesis.

    ``origin``/``aux``: observed indices of M0 and Mj; ``guide``: guide star index k. The map is
    standardised about (M0, Mj) -- and, when ``aux_xy [2]`` is given (the standardised coordinates
    of the catalog star Mj stands for, in k's frame), carried into k's frame -- and every point
    looks for guide neighbours whose ``box x box``
    square holds it; among several the brightest wins. With ``strip > 0`` each point binary-searches
    k's X-sorted neighbours and tests only the ``strip`` of them starting at ``X - box/2``
    (certified exact when the next one lies beyond ``X + box/2``); ``strip = 0`` tests all ``M``.

    Returns (guide indices ``[N]`` or -1, r, certified flag, box offset ``[N]`` of each label:
    ``max(|dX|, |dY|)`` in standardised units, inf when unlabelled).
    """
    obs = standardise_jnp(xy, xy[origin], xy[aux])  # [N, 2]
    if aux_xy is not None:  # complex product: the frame with Mj at 1 -> the frame with C1 at 1
        obs = jnp.stack([obs[:, 0] * aux_xy[0] - obs[:, 1] * aux_xy[1],
                         obs[:, 0] * aux_xy[1] + obs[:, 1] * aux_xy[0]], axis=-1)
    row = db.nbr_table[guide]  # [M, 3]: X (sorted), Y, magnitude (padding: X = PAD_X, +inf)
    g_idx = db.nbr_index[guide]
    m_cap = g_idx.shape[0]
    half = 0.5 * box
    if strip <= 0 or strip >= m_cap:
        start = jnp.zeros(obs.shape[0], jnp.int32)
        cand = jnp.broadcast_to(row[None], (obs.shape[0], m_cap, 3))
        certified = jnp.bool_(True)
    else:
        lo = jnp.searchsorted(row[:, 0], obs[:, 0] - half).astype(jnp.int32)  # [N]
        # each point's strip is one contiguous slice of the row, started early where it would run
        # past the end (the extra neighbours lie left of X - box/2: outside every box)
        start = jnp.minimum(lo, m_cap - strip)
        cand = jax.vmap(lambda i: jax.lax.dynamic_slice_in_dim(row, i, strip))(start)  # [N, T, 3]
        nxt = jnp.minimum(lo + strip, m_cap - 1)
        ok_pt = (lo + strip >= m_cap) | (row[nxt, 0] > obs[:, 0] + half) | ~valid
        certified = jnp.all(ok_pt)
    cand_mag = cand[..., 2]
    inbox = ((jnp.abs(obs[:, None, 0] - cand[..., 0]) <= half)
             & (jnp.abs(obs[:, None, 1] - cand[..., 1]) <= half) & (cand_mag < jnp.inf) & valid[:, None])
    # the brightest; ties: the lowest X rank (an empty box row gives 0, as argmin does)
    mag_min, m = min_first_index(jnp.where(inbox, cand_mag, jnp.inf), axis=1)
    hit = mag_min < jnp.inf  # a point in a box has a finite magnitude there
    labels = jnp.where(hit, g_idx[start + m], -1)
    chosen = jnp.take_along_axis(cand[..., :2], m[:, None, None], axis=1)[:, 0]
    offset = jnp.where(hit, jnp.max(jnp.abs(obs - chosen), axis=-1), jnp.inf)
    return labels, jnp.sum(hit).astype(jnp.int32), certified, offset


def one_to_one(labels, offset, valid):
    """Keep each catalog star on one point only: the one nearest its box centre (then the lowest
    index). ``labels [N]`` (-1 none), ``offset [N]`` -> labels ``[N]``."""
    n = labels.shape[0]
    idx = jnp.arange(n)
    same = (labels[:, None] == labels[None, :]) & (labels[:, None] >= 0) & valid[None, :]
    beaten = same & ((offset[None, :] < offset[:, None])
                     | ((offset[None, :] == offset[:, None]) & (idx[None, :] < idx[:, None])))
    return jnp.where(jnp.any(beaten, axis=1), -1, labels)


def hypotheses(xy, valid, draws, db: GuideDatabase, cfg: MVDTConfig):
    """Steps 1-6 for one right-handed map: the winning hypothesis and its labels (guide indices).
    ``draws [N]``: the uniform numbers that rank the points for a random reference choice."""
    n = xy.shape[0]
    n_valid = jnp.sum(valid)
    n_refs = n if cfg.lam is None else min(cfg.lam, n)
    ref, ref_ok = select_references(xy, valid, None, n_refs, cfg.reference, draws=draws)
    # the references' neighbours only ([R, N] distances; with every point a reference, ref = arange(N))
    nbr, nbr_ok, nbr_d2 = nearest_neighbours(xy, valid, 4, rows=ref)
    f, f_ok = view_features(xy, nbr, nbr_ok, nbr_d2, ref, ref_ok, n_valid, cfg.views, cfg.triangles,
                            per_reference=True)
    r_, v_ = f.shape[0], f.shape[1]
    f = f.reshape(r_ * v_, -1)
    f_ok = f_ok.reshape(-1)
    if cfg.matcher == "brute":
        kbest, s, exact = match_brute(f, f_ok, db, cfg.triangles, cfg.n_cand)
    else:
        kbest, s, exact = match_window(f, f_ok, db, cfg.triangles, cfg.window, cfg.n_cand)
    skip = cfg.skip and cfg.triangles == 2
    if skip:  # candidates among the one-missing-neighbour views too
        rows, s_skip, _ = match_skip(f, f_ok, db, cfg.skip_window, cfg.n_cand)
        aux_xy = jnp.concatenate([jnp.broadcast_to(jnp.array([1.0, 0.0], f.dtype), kbest.shape + (2,)),
                                  db.skip_aux_xy[rows]], axis=1)  # [Q, c + c_skip, 2]
        kbest = jnp.concatenate([kbest, rows % db.n_stars], axis=1)
        s = jnp.concatenate([s, jnp.where(f_ok[:, None], s_skip, jnp.inf)], axis=1)
    c_ = kbest.shape[1]
    # hypotheses, ordered (reference, view, candidate)
    hyp_row = jnp.repeat(jnp.arange(r_), v_ * c_)  # the reference's row of nbr
    hyp_ref = ref[hyp_row]  # observed index of M0
    hyp_view = jnp.tile(jnp.repeat(jnp.arange(v_), c_), r_)  # 0 -> M1 is the auxiliary, 1 -> M2
    hyp_ok = jnp.repeat(f_ok, c_) & jnp.isfinite(s.reshape(-1))
    kbest, s = kbest.reshape(-1), s.reshape(-1)
    hyp_axy = aux_xy.reshape(-1, 2) if skip else jnp.zeros((kbest.shape[0], 2), f.dtype)
    if 0 < cfg.verify_top < kbest.shape[0]:  # verify only the hypotheses with the smallest s
        top = top_smallest(jnp.where(hyp_ok, s, jnp.inf)[None], cfg.verify_top)[1][0]
        hyp_row, hyp_ref, hyp_view, hyp_ok, kbest, s, hyp_axy = (
            a[top] for a in (hyp_row, hyp_ref, hyp_view, hyp_ok, kbest, s, hyp_axy))
    hyp_aux = nbr[hyp_row, hyp_view]
    labels, r, v_cert, offset = jax.vmap(
        lambda o, a, g, axy: verify(xy, valid, o, a, g, db, cfg.box, cfg.strip, axy if skip else None))(
        hyp_ref, hyp_aux, kbest, hyp_axy)
    r = jnp.where(hyp_ok, r, -1)
    q = jnp.argmin(jnp.where(hyp_ok & (r == jnp.max(r)), s, jnp.inf))
    found = jnp.any(hyp_ok)
    lab = jnp.where(found & valid, labels[q], -1)
    if cfg.one_to_one:
        lab = one_to_one(lab, offset[q], valid)
    return {
        "labels": lab, "found": found, "score": jnp.where(found, s[q], jnp.inf),
        "ref_index": jnp.where(found, hyp_ref[q], -1), "ref_view": jnp.where(found, hyp_view[q] + 1, 0),
        "ref_star": jnp.where(found, db.ids[kbest[q]], -1),
        "window_certified": jnp.sum(exact & f_ok) / jnp.maximum(jnp.sum(f_ok), 1),
        "strip_certified": jnp.all(v_cert | ~hyp_ok),
    }


def fit_camera(xy, labels, centre, db: GuideDatabase, cfg: MVDTConfig, fast: bool = False):
    """The camera fitted to the labelled points (``labels [N]`` guide indices, -1 none); ``fast`` (with a
    known centre only): :func:`fit_attitude_one`'s LAPACK-free fit."""
    w = labels >= 0
    v = jnp.where(w[:, None], db.unit_vectors[jnp.maximum(labels, 0)], 0.0)
    if cfg.known_centre:
        return fit_attitude_one(xy, v, w, centre_xy=centre, fit_centre=False, fast=fast)
    return fit_attitude_one(xy, v, w, fit_centre=cfg.fit_centre, centre_min_matches=FIT_CENTRE_MIN_MATCHES)


def relabel(xy, valid, att, db: GuideDatabase, cfg: MVDTConfig):
    """Label every point with the catalog star the fitted camera puts nearest to it (mutual nearest,
    so one-to-one), within ``clip(match_k * rms, floor, cap)`` arcsec. -> guide indices ``[N]``."""
    return relabel_near(xy, valid, att, db, cfg)[0]


def relabel_near(xy, valid, att, db: GuideDatabase, cfg: MVDTConfig):
    """:func:`relabel`'s labels ``[N]`` and, from the same distances, the arcsec from each point to the
    nearest catalog star the camera ``att`` projects in front of it ``[N]`` (inf for an invalid point or
    none). The distances are formed per coordinate and the argmins as a min and a first-index min,
    which XLA runs faster than ``argmin`` over ``[N, F]`` (docs/CASCADE.md; the same labels as
    the argmin form, tests/test_cascade.py)."""
    # the catalog stars of the boresight's sky cell (a precomputed list, not a top-k over the catalog)
    cand = db.field_index[sky_cell_jnp(att.rotation[:, 2], db.field_cells)]  # [F], -1 padding
    pxy, front = project_catalog(att, db.unit_vectors[jnp.maximum(cand, 0)])
    front = front & (cand >= 0)
    n = xy.shape[0]
    dx = xy[:, 0:1] - pxy[None, :, 0]
    dy = xy[:, 1:2] - pxy[None, :, 1]
    d = jnp.where(valid[:, None] & front[None, :], jnp.sqrt(dx * dx + dy * dy), jnp.inf)  # [N, F]
    dmin, j = min_first_index(d, axis=1)  # [N]; a row of inf: such a point is not labelled anyway
    i_best = min_first_index(d, axis=0)[1]  # [F]; a column of inf: no point's nearest star
    mutual = i_best[j] == jnp.arange(n)
    tol_arcsec = jnp.clip(cfg.match_k * att.rms_arcsec, cfg.match_floor_arcsec, cfg.match_cap_arcsec)
    ok = valid & mutual & (dmin * att.plate_scale_arcsec <= tol_arcsec) & att.ok
    return jnp.where(ok, cand[j], -1), dmin * att.plate_scale_arcsec


def identify_one(xy, valid, draws, camera, db: GuideDatabase, cfg: MVDTConfig):
    """One right-handed map ``xy [N, 2]``, ``valid [N]``; ``draws [N]``: uniform numbers ranking the
    points for a random reference choice; ``camera [3]``: optical centre (x, y) and the expected focal
    length (0 = unknown), in input units."""
    return finish(xy, valid, camera, hypotheses(xy, valid, draws, db, cfg), db, cfg)


def finish(xy, valid, camera, hyp: dict, db: GuideDatabase, cfg: MVDTConfig, with_camera: bool = False):
    """The camera fit (and improved mode's relabelling and rejection) of one map given its winning
    hypothesis ``hyp`` (from :func:`hypotheses`) -> :class:`~mvdt_jax.Solution`; with ``with_camera`` the
    triple (Solution, accepted guide indices ``[N]`` (-1 none), the fitted :class:`Attitude`)."""
    centre, focal0 = camera[:2], camera[2]
    lab = hyp["labels"]
    att = fit_camera(xy, lab, centre, db, cfg, fast=cfg.fast_first_fit and cfg.refine)
    if cfg.refine:  # a loop, not unrolled: the camera fit is compiled once more rather than per round
        def round_(_, carry):
            new_lab = relabel(xy, valid, carry[1], db, cfg)
            return new_lab, fit_camera(xy, new_lab, centre, db, cfg, fast=cfg.fast_refine_fit)

        lab, att = jax.lax.fori_loop(0, cfg.refine_rounds, round_, (lab, att))
    n_lab = jnp.sum(lab >= 0)
    accepted = hyp["found"]
    # the first test failed, in the order they run (reasons.py); NO_HYPOTHESIS wins over all of them
    reason = jnp.where(n_lab > 0, reasons.IDENTIFIED, reasons.TOO_FEW_MATCHES)
    if cfg.reject:
        enough = att.ok & (n_lab >= cfg.min_matches)
        rms_ok = att.rms_arcsec <= cfg.max_rms_arcsec
        focal_ok = (focal0 <= 0) | (jnp.abs(att.focal - focal0) <= cfg.max_focal_error * focal0)
        accepted = accepted & enough & rms_ok & focal_ok
        reason = jnp.select([~enough, ~rms_ok, ~focal_ok], [reasons.TOO_FEW_MATCHES, reasons.RESIDUAL,
                                                            reasons.PLATE_SCALE], reason)
    reason = jnp.where(hyp["found"], reason, reasons.NO_HYPOTHESIS)
    lab = jnp.where(accepted, lab, -1)
    out = jnp.where(lab >= 0, db.ids[jnp.maximum(lab, 0)], -1).astype(jnp.int32)
    solved = accepted & att.ok
    nan = jnp.float32(jnp.nan)
    res = Solution(
        labels=out,
        n_matched=jnp.sum(out >= 0).astype(jnp.int32),
        score=hyp["score"].astype(jnp.float32),
        ref_index=hyp["ref_index"].astype(jnp.int32),
        ref_view=hyp["ref_view"].astype(jnp.int32),
        ref_star=hyp["ref_star"].astype(jnp.int32),
        window_certified=hyp["window_certified"].astype(jnp.float32),
        strip_certified=hyp["strip_certified"],
        identified=accepted & jnp.any(out >= 0),
        attitude_ok=solved,
        quaternion=jnp.where(solved, att.quaternion, nan),
        ra_deg=jnp.where(solved, att.ra_deg, nan),
        dec_deg=jnp.where(solved, att.dec_deg, nan),
        roll_deg=jnp.where(solved, att.roll_deg, nan),
        focal=jnp.where(solved, att.focal, nan),
        centre_xy=jnp.where(solved, att.centre_xy, nan),
        rms_arcsec=jnp.where(solved, att.rms_arcsec, nan),
        residual_arcsec=jnp.where(solved & (out >= 0), att.residual_arcsec, nan),
        reason=reason.astype(jnp.int32),
        mirrored=jnp.bool_(False),
    )
    return (res, lab, att) if with_camera else res



def uses_keys(cfg: MVDTConfig, n: int) -> bool:
    """Whether the kernels draw from the maps' PRNG keys: a random choice of ``lam < n`` references (the
    condition of :func:`reference_draws`)."""
    return cfg.reference == "random" and cfg.lam is not None and cfg.lam < n


def reference_draws(xy, valid, keys, flux, cfg: MVDTConfig):
    """The numbers ``[B, N]`` that rank each map's points for :func:`select_references`: uniform draws
    from ``keys [B]`` (``reference="random"`` with ``lam < N``), the flux ``[B, N]`` (larger = brighter)
    scaled into [-1, 0] per map (``"brightest"``: invalid points, 2.0 there, stay last), else zeros."""
    b, n = xy.shape[:2]
    if cfg.reference == "brightest" and cfg.lam is not None and cfg.lam < n:
        f = jnp.where(valid, flux.astype(xy.dtype), 0.0)
        return -f / jnp.maximum(jnp.max(f, axis=1, keepdims=True), jnp.finfo(xy.dtype).tiny)
    if not uses_keys(cfg, n):
        return jnp.zeros((b, n), xy.dtype)  # unused: no random choice
    return jax.vmap(lambda k: jax.random.uniform(k, (n,)))(keys)
