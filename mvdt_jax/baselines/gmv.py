"""GMV: geometric voting (Kolomenkin, Pollak, Shimshoni & Lindenbaum 2008; the paper's ref. 28).

1. Voting: every pair of observed stars ``(i, j)`` with angular distance ``d_ij`` looks up the catalog
   pairs ``(a, b)`` with ``|d_ab - d_ij| <= tol`` (a sorted pair table + ``searchsorted`` + a static
   window); each such pair gives one vote to ``a`` and one to ``b`` for both ``i`` and ``j``. Each
   observed star takes the catalog star with most votes.
2. Verification voting: every pair of assigned stars whose catalog distance agrees with the observed
   one (within ``tol``) gives a vote to both; stars with at least ``verify_fraction`` of the largest
   count (and at least ``min_votes``) are accepted.
3. With at least 3 accepted stars an attitude is fitted to them and every observed star is labelled
   by catalog proximity (``relabel=True``, the default; ``relabel=False`` keeps the accepted voting
   assignments only, as the original voting stage does).

Array programs (maps vmapped in chunks, bucketed by their number of stars), two exact-equivalent
ways of counting the stage-1 votes:

- ``scatter`` (exact windows): one scatter-add of ``4 P W`` entries into ``[n, K]`` (``P = n (n-1)/2``
  observed pairs, ``W`` the static window). Cheap when the tolerance is small (paper protocol).
- ``dense`` (quantised windows): the window edges are rounded to a grid of step ``tol * quantum``
  and the votes become one matrix product ``M [n, Q] @ C [Q, K]`` where ``C[q, a]`` counts the catalog
  pairs of star ``a`` closer than ``q`` grid steps and ``M`` holds +1/-1 at each observed pair's
  window edges. Its cost grows as ``n`` instead of ``n^2 W``, which matters when the tolerance is
  pixel-sized (sensor protocol); the edges move by at most ``tol * quantum / 2``.
``method="auto"`` takes ``dense`` when the window exceeds ``dense_above`` pairs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ..catalog import Catalog
from .common import (
    CatalogTables,
    angle_jnp,
    angle_np,
    build_tables,
    finish,
    fit_and_relabel,
    run_baseline,
    run_bucketed,
    window_size,
)

NAME = "GMV"


@dataclass(frozen=True)
class GMVDatabase:
    tables: CatalogTables
    _cache: dict = field(default_factory=dict, compare=False, repr=False)

    def cumulative_counts(self, step: float):
        """``C [Q+1, K] float32``: catalog pairs of each star closer than ``q * step`` (cached)."""
        key = float(step)
        if key not in self._cache:
            t = self.tables
            d = np.asarray(t.pair_dist, np.float64)
            q = int(np.ceil(t.max_pair_rad / step)) + 2
            m = np.minimum(np.floor(d / step).astype(np.int64) + 1, q)
            k = t.n_stars
            hist = np.zeros((q + 1) * k, np.float64)
            for side in (np.asarray(t.pair_a), np.asarray(t.pair_b)):
                hist += np.bincount(m * k + side, minlength=(q + 1) * k)
            c = np.cumsum(hist.reshape(q + 1, k), axis=0).astype(np.float32)
            self._cache.clear()
            self._cache[key] = jnp.asarray(c)
        return self._cache[key]

    @property
    def fov_deg(self) -> float:
        return self.tables.fov_deg

    def nbytes(self) -> int:
        """Bytes matching needs: the pair table (float32 distance + two int16 indices per pair)."""
        return self.tables.pair_table_bytes()


def build_gmv_database(cat: Catalog, fov_deg: float) -> GMVDatabase:
    return GMVDatabase(build_tables(cat, fov_deg))


def _votes_scatter(d, pok, iu, ju, n, t: CatalogTables, tol, window: int):
    k = t.n_stars
    lo = jnp.searchsorted(t.pair_dist, d - tol, side="left")
    hi = jnp.searchsorted(t.pair_dist, d + tol, side="right")
    idx = lo[:, None] + jnp.arange(window, dtype=lo.dtype)[None, :]  # [P, W]
    ok = pok[:, None] & (idx < hi[:, None])
    idx = jnp.minimum(idx, t.n_pairs - 1)
    a = t.pair_a[idx]
    b = t.pair_b[idx]
    dump = n * k  # an extra slot takes the masked entries

    def flat(row, col):
        return jnp.where(ok, row[:, None] * k + col, dump)

    entries = jnp.concatenate([flat(iu, a), flat(iu, b), flat(ju, a), flat(ju, b)], axis=0).reshape(-1)
    votes = jnp.zeros(n * k + 1, jnp.int32).at[entries].add(1, mode="promise_in_bounds")
    return votes[:-1].reshape(n, k)


def _edge_bins(d, tol, step, q_max):
    lo = jnp.clip(jnp.round((d - tol) / step), 0, q_max).astype(jnp.int32)
    hi = jnp.clip(jnp.round((d + tol) / step), 0, q_max).astype(jnp.int32)
    return lo, hi


def _votes_dense(d, pok, iu, ju, n, cum, tol, step):
    q1 = cum.shape[0]
    lo, hi = _edge_bins(d, tol, step, q1 - 1)
    w = pok.astype(jnp.float32)
    m = jnp.zeros((n, q1), jnp.float32)
    for row in (iu, ju):
        m = m.at[row, hi].add(w).at[row, lo].add(-w)
    return jnp.round(m @ cum).astype(jnp.int32)


def _gmv_one(
    v,
    valid,
    t: CatalogTables,
    cum,
    tol,
    match_tol,
    step,
    window: int,
    dense: bool,
    verify_fraction: float,
    min_votes: int,
    relabel: bool,
    min_matches: int,
):
    n = v.shape[0]
    iu, ju = np.triu_indices(n, 1)
    iu = jnp.asarray(iu, jnp.int32)
    ju = jnp.asarray(ju, jnp.int32)
    d = angle_jnp(v[iu], v[ju])  # [P]
    pok = valid[iu] & valid[ju] & (d <= t.max_pair_rad + tol)
    if dense:
        votes = _votes_dense(d, pok, iu, ju, n, cum, tol, step)
    else:
        votes = _votes_scatter(d, pok, iu, ju, n, t, tol, window)
    assign = jnp.argmax(votes, axis=1).astype(jnp.int32)
    vmax = jnp.max(votes, axis=1)
    aok = valid & (vmax > 0)

    # verification voting
    uv = t.unit_vectors
    cd = angle_jnp(uv[assign[iu]], uv[assign[ju]])
    good = aok[iu] & aok[ju] & pok & (assign[iu] != assign[ju]) & (jnp.abs(cd - d) <= tol)
    g = good.astype(jnp.int32)
    vv = jnp.zeros(n, jnp.int32).at[iu].add(g).at[ju].add(g)
    thr = jnp.maximum(
        jnp.int32(min_votes), jnp.ceil(verify_fraction * jnp.max(vv).astype(jnp.float32)).astype(jnp.int32)
    )
    verified = aok & (vv >= thr)
    n_ver = jnp.sum(verified)
    if relabel:
        anchor = assign[jnp.argmax(jnp.where(verified, vv, -1))]
        lab, cnt, _ = fit_and_relabel(v, valid, verified.astype(v.dtype), assign, anchor, t, match_tol)
        accept = (n_ver >= 3) & (cnt >= min_matches)
    else:
        lab = jnp.where(verified, assign, -1)
        cnt = n_ver.astype(jnp.int32)
        accept = n_ver >= 2
    lab = jnp.where(accept & valid, lab, -1).astype(jnp.int32)
    return lab, jnp.sum(lab >= 0).astype(jnp.int32), accept, jnp.int32(1)


@partial(
    jax.jit, static_argnames=("window", "dense", "verify_fraction", "min_votes", "relabel", "min_matches")
)
def _gmv_batch(
    v,
    valid,
    edge,
    txy,
    t,
    cum,
    tol,
    match_tol,
    step,
    *,
    window,
    dense,
    verify_fraction,
    min_votes,
    relabel,
    min_matches,
):
    fn = partial(
        _gmv_one,
        t=t,
        cum=cum,
        tol=tol,
        match_tol=match_tol,
        step=step,
        window=window,
        dense=dense,
        verify_fraction=verify_fraction,
        min_votes=min_votes,
        relabel=relabel,
        min_matches=min_matches,
    )
    return jax.vmap(fn)(v, valid)


def identify(
    db: GMVDatabase,
    xy,
    valid=None,
    *,
    verify_fraction: float = 0.5,
    min_votes: int = 2,
    relabel: bool = True,
    min_matches: int = 4,
    method: str = "auto",
    quantum: float = 0.25,
    dense_above: int = 256,
    memory_budget: float = 1.5e8,
    **geometry,
):
    """Identify star maps by geometric voting, given the true camera geometry.

    Args:
        db: from :func:`build_gmv_database` (same FOV as the maps).
        xy, valid: ``[N, 2]`` / ``[B, N, 2]`` centroids and mask.
        scale (paper protocol) or f_px + width_px (sensor protocol), parity: see
            :func:`mvdt_jax.baselines.common.observed_geometry`.
        tol, match_tol: pair-distance tolerance and relabel radius in radians (defaults by protocol).
        verify_fraction, min_votes: acceptance of the verification voting.
        relabel: label every star by catalog proximity after an attitude fit (default True).
        min_matches: fewer labelled stars than this -> the map is reported unidentified.
        method: ``"scatter"`` (exact windows), ``"dense"`` (window edges on a grid of step
            ``quantum * tol``) or ``"auto"`` (dense when the window exceeds ``dense_above``).
    Returns:
        :class:`~mvdt_jax.baselines.common.BaselineResult` (labels are catalog ids, -1 = none).
    """

    def solve(geo):
        t = db.tables
        if method not in ("auto", "scatter", "dense"):
            raise ValueError(f"method must be 'auto', 'scatter' or 'dense', got {method!r}")
        w = window_size(t, geo.tol)
        dense = method == "dense" or (method == "auto" and w > dense_above)
        step = float(quantum) * geo.tol
        cum = db.cumulative_counts(step) if dense else jnp.zeros((1, 1), jnp.float32)

        def chunk_for(n):
            if dense:
                per_map = n * (cum.shape[0] + 2 * t.n_stars) * 4 + n * n * 64
            else:
                per_map = 4 * (n * (n - 1) // 2) * w * 12 + n * t.n_stars * 4
            return max(1, min(64, int(memory_budget // max(per_map, 1))))

        kernel = partial(
            _gmv_batch,
            window=w,
            dense=dense,
            verify_fraction=float(verify_fraction),
            min_votes=int(min_votes),
            relabel=bool(relabel),
            min_matches=int(min_matches),
        )
        out = run_bucketed(
            kernel,
            geo,
            chunk_for,
            extra_args=(t, cum, jnp.float32(geo.tol), jnp.float32(geo.match_tol), jnp.float32(step)),
        )
        return finish(t, *out, geo.valid)

    return run_baseline(db, xy, valid, geometry, solve)


def votes_numpy(db: GMVDatabase, v, valid, tol):
    """Plain loop version of stages 1-2 for one map (tests): returns (assign [n] catalog indices,
    vote maxima [n], verification votes [n])."""
    t = db.tables
    dist = np.asarray(t.pair_dist, np.float64)
    pa, pb = np.asarray(t.pair_a), np.asarray(t.pair_b)
    uv = np.asarray(t.unit_vectors, np.float64)
    v = np.asarray(v, np.float64)
    n, k = len(v), t.n_stars
    votes = np.zeros((n, k), np.int64)
    d = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            if not (valid[i] and valid[j]):
                continue
            d[i, j] = d[j, i] = angle_np(v[i], v[j])
            if d[i, j] > t.max_pair_rad + tol:
                continue
            lo = np.searchsorted(dist, np.float32(d[i, j] - tol), side="left")
            hi = np.searchsorted(dist, np.float32(d[i, j] + tol), side="right")
            for p in range(lo, hi):
                for s in (i, j):
                    votes[s, pa[p]] += 1
                    votes[s, pb[p]] += 1
    assign = votes.argmax(axis=1)
    vmax = votes.max(axis=1)
    vv = np.zeros(n, np.int64)
    for i in range(n):
        for j in range(i + 1, n):
            if valid[i] and valid[j] and vmax[i] > 0 and vmax[j] > 0 and assign[i] != assign[j]:
                if (
                    d[i, j] <= t.max_pair_rad + tol
                    and abs(angle_np(uv[assign[i]], uv[assign[j]]) - d[i, j]) <= tol
                ):
                    vv[i] += 1
                    vv[j] += 1
    return assign, vmax, vv
