"""Pyramid (Mortari, Samaan, Bruccoleri & Junkins 2004; the paper's refs. 13 and 25).

The classic magnitude-free lost-in-space method. Star triples ``(i, j, k)`` are taken in Mortari's
order (``dj = 1..n-2``, ``dk = 1..n-dj-1``, ``i = 1..n-dj-dk``, ``j = i + dj``, ``k = j + dk``),
which keeps a false star from spoiling many consecutive triples. For each triple:

1. the three observed angles are looked up in the sorted catalog pair table (k-vector role:
   ``searchsorted`` windows of width ``2 tol``); candidate catalog triangles ``(a, b, c)`` are the
   joins of the ``ij`` and ``ik`` windows on the shared star whose third side ``bc`` matches ``jk``
   and whose handedness (sign of ``det[a, b, c]``) equals that of the observed triple;
2. every other observed star ``r`` is tried as the confirming fourth star: a catalog star within
   ``max_pair`` of ``a`` whose angles to ``a, b, c`` all match ``r``'s; a candidate triangle is
   confirmed by an ``r`` with exactly one such catalog star;
3. the triple is accepted when exactly one candidate triangle is confirmed; its four (or more, with
   every confirming star) matches give an attitude, and every observed star is labelled by catalog
   proximity (refitted once). Otherwise the next triple is tried, up to ``max_triples``.

Host implementation (NumPy, one map at a time): the search is sequential by nature -- it stops at
the first triple that verifies, usually the first -- so it is not vmapped; each triple is a handful
of vectorised NumPy operations. ``identify`` therefore costs the same per map in a batch as alone.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..catalog import Catalog
from .common import BaselineResult, CatalogTables, angle_np, build_tables, run_baseline

NAME = "Pyramid"


@dataclass(frozen=True)
class PyramidDatabase:
    tables: CatalogTables
    host: dict

    @property
    def fov_deg(self) -> float:
        return self.tables.fov_deg

    def nbytes(self) -> int:
        """Bytes matching needs: the pair table (float32 distance + two int16 indices per pair)."""
        return self.tables.pair_table_bytes()


def build_pyramid_database(cat: Catalog, fov_deg: float) -> PyramidDatabase:
    t = build_tables(cat, fov_deg)
    host = {
        "dist": np.asarray(t.pair_dist, np.float64),
        "a": np.asarray(t.pair_a, np.int64),
        "b": np.asarray(t.pair_b, np.int64),
        "uv": np.asarray(cat.unit_vectors, np.float64),
        "nbr": np.asarray(t.nbr_index, np.int64),
        "nbr_dist": np.asarray(t.nbr_dist, np.float64),
        "ids": np.asarray(t.ids, np.int64),
    }
    return PyramidDatabase(t, host)


def mortari_triples(n: int, limit: int):
    """The first ``limit`` triples ``(i, j, k)`` of Mortari's enumeration for ``n`` stars."""
    out = []
    for dj in range(1, n - 1):
        for dk in range(1, n - dj):
            for i in range(0, n - dj - dk):
                out.append((i, i + dj, i + dj + dk))
                if len(out) >= limit:
                    return out
    return out


def _window(h, d, tol):
    lo = np.searchsorted(h["dist"], d - tol, side="left")
    hi = np.searchsorted(h["dist"], d + tol, side="right")
    return h["a"][lo:hi], h["b"][lo:hi]


def _oriented(h, d, tol):
    a, b = _window(h, d, tol)
    return np.concatenate([a, b]), np.concatenate([b, a])


def candidate_triangles(h, vi, vj, vk, tol):
    """Catalog triangles ``(a, b, c)`` matching the observed triple (angles within ``tol``, same
    handedness). Returns three index arrays."""
    dij, dik, djk = angle_np(vi, vj), angle_np(vi, vk), angle_np(vj, vk)
    a1, b1 = _oriented(h, dij, tol)
    a2, c2 = _oriented(h, dik, tol)
    if a1.size == 0 or a2.size == 0:
        e = np.zeros(0, np.int64)
        return e, e, e
    o = np.argsort(a2, kind="stable")
    a2s, c2s = a2[o], c2[o]
    lo = np.searchsorted(a2s, a1, side="left")
    hi = np.searchsorted(a2s, a1, side="right")
    cnt = hi - lo
    tot = int(cnt.sum())
    if tot == 0:
        e = np.zeros(0, np.int64)
        return e, e, e
    rep = np.repeat(np.arange(a1.size), cnt)
    offs = np.arange(tot) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    a, b, c = a1[rep], b1[rep], c2s[lo[rep] + offs]
    uv = h["uv"]
    keep = (b != c) & (np.abs(angle_np(uv[b], uv[c]) - djk) <= tol)
    a, b, c = a[keep], b[keep], c[keep]
    s_obs = np.sign(np.linalg.det(np.stack([vi, vj, vk])))
    s_cat = np.sign(np.einsum("ti,ti->t", np.cross(uv[a], uv[b]), uv[c]))
    keep = s_cat == s_obs
    return a[keep], b[keep], c[keep]


def wahba_np(obs, cat):
    bmat = obs.T @ cat
    u, _, vt = np.linalg.svd(bmat)
    d = np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0
    return u @ np.diag([1.0, 1.0, d]) @ vt


def relabel_np(v, rot, cand, uv, match_tol):
    """Nearest predicted catalog star within ``match_tol`` for each row of ``v`` (one-to-one)."""
    cand = cand[cand >= 0]
    pred = uv[cand] @ rot.T
    d2 = ((v[:, None, :] - pred[None, :, :]) ** 2).sum(-1)
    j = d2.argmin(axis=1)
    best = d2[np.arange(len(v)), j]
    chord = 2.0 * np.sin(match_tol / 2.0)
    hit = best <= chord * chord
    lab = np.where(hit, cand[j], -1)
    # one observed star per catalog star: the nearest wins
    for c in np.unique(lab[lab >= 0]):
        rows = np.nonzero(lab == c)[0]
        if len(rows) > 1:
            keep = rows[np.argmin(best[rows])]
            lab[rows[rows != keep]] = -1
    return lab


def identify_one(db: PyramidDatabase, v, tol, match_tol, max_triples=500, max_candidates=64, min_matches=4):
    """Pyramid on one map's valid unit vectors ``v [n, 3]``. Returns (catalog indices ``[n]``,
    triples tried)."""
    h = db.host
    n = len(v)
    out = np.full(n, -1, np.int64)
    if n < 4:
        return out, 0
    uv = h["uv"]
    tried = 0
    for i, j, k in mortari_triples(n, max_triples):
        tried += 1
        a, b, c = candidate_triangles(h, v[i], v[j], v[k], tol)
        if a.size == 0 or a.size > max_candidates:
            continue
        others = np.array([r for r in range(n) if r not in (i, j, k)])
        dr = np.stack(
            [angle_np(v[i], v[others]), angle_np(v[j], v[others]), angle_np(v[k], v[others])]
        )  # [3, R]
        cand = h["nbr"][a]  # [T, M2]
        cok = cand >= 0
        cc = np.maximum(cand, 0)
        da = h["nbr_dist"][a]  # [T, M2]
        db_ = angle_np(uv[cc], uv[b][:, None, :])
        dc = angle_np(uv[cc], uv[c][:, None, :])
        m = (
            cok[:, None, :]
            & (np.abs(da[:, None, :] - dr[0][None, :, None]) <= tol)
            & (np.abs(db_[:, None, :] - dr[1][None, :, None]) <= tol)
            & (np.abs(dc[:, None, :] - dr[2][None, :, None]) <= tol)
        )  # [T, R, M2]
        nmatch = m.sum(axis=2)  # [T, R]
        confirmed = (nmatch == 1).any(axis=1)
        if confirmed.sum() != 1:
            continue
        t = int(np.argmax(confirmed))
        rs = np.nonzero(nmatch[t] == 1)[0]
        fourth = cand[t, m[t, rs].argmax(axis=1)]
        obs_idx = np.concatenate([[i, j, k], others[rs]])
        cat_idx = np.concatenate([[a[t], b[t], c[t]], fourth])
        rot = wahba_np(v[obs_idx], uv[cat_idx])
        lab = relabel_np(v, rot, h["nbr"][a[t]], uv, match_tol)
        ok = lab >= 0
        if ok.sum() >= 3:
            rot = wahba_np(v[ok], uv[lab[ok]])
            lab2 = relabel_np(v, rot, h["nbr"][a[t]], uv, match_tol)
            if (lab2 >= 0).sum() >= ok.sum():
                lab = lab2
        if (lab >= 0).sum() >= min_matches:
            return lab, tried
        # a confirmed pyramid whose attitude labels too few stars: keep searching
    return out, tried


def identify(
    db: PyramidDatabase,
    xy,
    valid=None,
    *,
    max_triples: int = 500,
    max_candidates: int = 64,
    min_matches: int = 4,
    **geometry,
):
    """Identify star maps with the Pyramid algorithm (host loop over maps), given the true camera
    geometry (see :func:`mvdt_jax.baselines.common.observed_geometry`). ``max_triples`` bounds the
    search per map. Returns a :class:`~mvdt_jax.baselines.common.BaselineResult`."""

    def solve(geo):
        b, n = geo.valid.shape
        ids = db.host["ids"]
        labels = np.full((b, n), -1, np.int32)
        tries = np.zeros(b, np.int32)
        for m in range(b):
            idx = np.nonzero(geo.valid[m])[0]
            v = geo.vectors[m, idx].astype(np.float64)
            v /= np.linalg.norm(v, axis=1, keepdims=True) if len(v) else 1.0
            t0 = time.perf_counter()
            lab, tr = identify_one(db, v, geo.tol, geo.match_tol, max_triples, max_candidates, min_matches)
            del t0
            labels[m, idx] = np.where(lab >= 0, ids[np.maximum(lab, 0)], -1)
            tries[m] = tr
        nm = (labels >= 0).sum(axis=1).astype(np.int32)
        return BaselineResult(labels, nm, nm > 0, tries)

    return run_baseline(db, xy, valid, geometry, solve)
