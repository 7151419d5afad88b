"""SISS (approx.): star identification with star-ID shortlisting (Mehta, Chen & Low 2018; ref. 29).

What is known of it (Mehta et al. 2018 and Sun & Zhou's Section 5.2.2): a reference star's angular
distances to its neighbours are looked up in a catalog pair table; the catalog stars that occur in
the most matching pairs are *shortlisted* as the reference's identity, and the shortlist is then
verified against the neighbour pattern; it is robust to false and missing stars. The rest is our
choice (documented in ``docs/BASELINES.md``):

- references: the ``n_refs`` observed stars nearest the frame centre, each with its
  ``n_neighbours`` nearest observed neighbours within ``rho = pattern_frac * FOV`` (default FOV/2);
- shortlisting: every catalog pair within ``tol`` of a reference-neighbour distance votes for both of
  its stars (the scatter or the quantised dense count of :mod:`mvdt_jax.baselines.gmv`); the
  ``shortlist`` catalog stars with most votes are kept per reference;
- pattern check: a shortlisted star scores the number of the reference's neighbour distances that one
  of *its* catalog neighbours reproduces within ``tol``; the ``n_verify`` best (reference, star)
  pairs go on;
- verification: attitude from the reference and one neighbour (its two nearest neighbours, each with
  the ``n_partners`` catalog neighbours whose distance agrees best), every star labelled by catalog
  proximity; the hypothesis labelling most stars wins, fewer than ``min_matches`` -> unidentified.

Array program: jit + vmap over maps (bucketed by size); all references and shortlisted candidates
are scored in parallel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp

from ..catalog import Catalog
from .common import (
    CatalogTables,
    angle_jnp,
    build_tables,
    finish,
    fit_and_relabel,
    run_baseline,
    run_bucketed,
    window_size,
)
from .gmv import GMVDatabase

NAME = "SISS (approx.)"


@dataclass(frozen=True)
class SISSDatabase:
    tables: CatalogTables
    gmv: GMVDatabase  # shares the pair table and its cumulative counts

    @property
    def fov_deg(self) -> float:
        return self.tables.fov_deg

    def nbytes(self) -> int:
        """Bytes matching needs: the pair table (float32 distance + two int16 indices per pair)."""
        return self.tables.pair_table_bytes()


def build_siss_database(cat: Catalog, fov_deg: float) -> SISSDatabase:
    t = build_tables(cat, fov_deg)
    return SISSDatabase(t, GMVDatabase(t))


def _siss_one(
    v,
    valid,
    edge,
    txy,
    t: CatalogTables,
    cum,
    tol,
    match_tol,
    step,
    rho,
    window: int,
    dense: bool,
    n_refs: int,
    n_neighbours: int,
    shortlist: int,
    n_verify: int,
    n_partners: int,
    min_matches: int,
):
    n = v.shape[0]
    k = t.n_stars
    idx = jnp.arange(n)
    r2 = jnp.sum(txy * txy, axis=-1)
    nr = min(n_refs, n)
    neg, refs = jax.lax.top_k(-jnp.where(valid, r2, jnp.inf), nr)
    ref_ok = jnp.isfinite(neg)
    d = angle_jnp(v[refs][:, None, :], v[None, :, :])  # [R, N]
    nb = valid[None, :] & (idx[None, :] != refs[:, None]) & (d <= rho)
    ln = min(n_neighbours, n)
    negd, nbr = jax.lax.top_k(-jnp.where(nb, d, jnp.inf), ln)  # nearest first
    nd = -negd  # [R, L]
    nok = jnp.isfinite(nd) & ref_ok[:, None]
    nd = jnp.where(nok, nd, 0.0)

    # shortlisting votes [R, K]
    if dense:
        q1 = cum.shape[0]
        lo = jnp.clip(jnp.round((nd - tol) / step), 0, q1 - 1).astype(jnp.int32)
        hi = jnp.clip(jnp.round((nd + tol) / step), 0, q1 - 1).astype(jnp.int32)
        w = nok.astype(jnp.float32)
        rows = jnp.broadcast_to(jnp.arange(nr)[:, None], nd.shape)
        m = jnp.zeros((nr, q1), jnp.float32).at[rows, hi].add(w).at[rows, lo].add(-w)
        votes = jnp.round(m @ cum).astype(jnp.int32)
    else:
        lo = jnp.searchsorted(t.pair_dist, nd - tol, side="left")
        hi = jnp.searchsorted(t.pair_dist, nd + tol, side="right")
        pidx = lo[..., None] + jnp.arange(window, dtype=lo.dtype)  # [R, L, W]
        ok = nok[..., None] & (pidx < hi[..., None])
        pidx = jnp.minimum(pidx, t.n_pairs - 1)
        rows = jnp.broadcast_to(jnp.arange(nr)[:, None, None], pidx.shape)
        ent = jnp.concatenate(
            [
                jnp.where(ok, rows * k + t.pair_a[pidx], nr * k).reshape(-1),
                jnp.where(ok, rows * k + t.pair_b[pidx], nr * k).reshape(-1),
            ]
        )
        votes = jnp.zeros(nr * k + 1, jnp.int32).at[ent].add(1, mode="promise_in_bounds")[:-1].reshape(nr, k)
    _, short = jax.lax.top_k(votes, shortlist)  # [R, S]

    # pattern check: neighbour distances reproduced by the candidate's catalog neighbours
    cd = t.nbr_dist[short]  # [R, S, M2]
    hitm = jnp.abs(cd[:, :, None, :] - nd[:, None, :, None]) <= tol  # [R, S, L, M2]
    hitm = hitm & nok[:, None, :, None]
    score = jnp.sum(jnp.any(hitm, axis=-1), axis=-1)  # [R, S]
    score = jnp.where(ref_ok[:, None], score, -1)
    flat = score.reshape(-1)
    nv = min(n_verify, flat.shape[0])
    top_s, top = jax.lax.top_k(flat, nv)
    # hypotheses [H]: (reference, neighbour jn, partner p) for the n_verify best (reference, star) pairs
    r_h = top // shortlist
    a_h = short[r_h, top % shortlist]  # [nv]
    jn_n = min(2, ln)
    j_h = nbr[r_h][:, :jn_n]  # [nv, J]
    dj_h = nd[r_h][:, :jn_n]
    nok_h = nok[r_h][:, :jn_n]
    nbi = t.nbr_index[a_h]  # [nv, M2]
    gap = jnp.where(nbi >= 0, jnp.abs(t.nbr_dist[a_h][:, None, :] - dj_h[:, :, None]), jnp.inf)
    gap = gap.at[:, :, 0].set(jnp.inf)  # not the star itself
    ng, part = jax.lax.top_k(-gap, n_partners)  # [nv, J, P]
    c_h = jnp.take_along_axis(nbi[:, None, :], part, axis=2)  # [nv, J, P]
    ok_h = (top_s[:, None, None] >= 2) & nok_h[:, :, None] & (-ng <= tol) & (c_h >= 0)
    shape = ok_h.shape
    ref_f = jnp.broadcast_to(refs[r_h][:, None, None], shape).reshape(-1)
    a_f = jnp.broadcast_to(a_h[:, None, None], shape).reshape(-1)
    j_f = jnp.broadcast_to(j_h[:, :, None], shape).reshape(-1)
    c_f = jnp.maximum(c_h, 0).reshape(-1)
    ok_f = ok_h.reshape(-1)

    def hyp(ref, a, j, c):
        w = jnp.zeros(n, v.dtype).at[ref].set(1.0).at[j].set(1.0)
        cat_idx = jnp.zeros(n, jnp.int32).at[ref].set(a).at[j].set(c)
        lab, nlab, _ = fit_and_relabel(v, valid, w, cat_idx, a, t, match_tol)
        return lab, nlab

    labs, nlabs = jax.vmap(hyp)(ref_f, a_f, j_f, c_f)
    nlabs = jnp.where(ok_f, nlabs, -1)
    q = jnp.argmax(nlabs)
    best_lab, best_cnt = labs[q], nlabs[q]
    accept = best_cnt >= min_matches
    lab = jnp.where(accept & valid, best_lab, -1).astype(jnp.int32)
    return lab, jnp.sum(lab >= 0).astype(jnp.int32), accept, jnp.int32(nv)


@partial(
    jax.jit,
    static_argnames=(
        "window",
        "dense",
        "n_refs",
        "n_neighbours",
        "shortlist",
        "n_verify",
        "n_partners",
        "min_matches",
    ),
)
def _siss_batch(v, valid, edge, txy, t, cum, tol, match_tol, step, rho, **static):
    fn = partial(_siss_one, t=t, cum=cum, tol=tol, match_tol=match_tol, step=step, rho=rho, **static)
    return jax.vmap(fn)(v, valid, edge, txy)


def identify(
    db: SISSDatabase,
    xy,
    valid=None,
    *,
    pattern_frac: float = 0.5,
    n_refs: int = 4,
    n_neighbours: int = 16,
    shortlist: int = 8,
    n_verify: int = 2,
    n_partners: int = 3,
    min_matches: int = 4,
    method: str = "auto",
    quantum: float = 0.25,
    dense_above: int = 256,
    memory_budget: float = 1.5e8,
    **geometry,
):
    """Identify star maps with SISS (approx.), given the true camera geometry (see
    :func:`mvdt_jax.baselines.common.observed_geometry`). Returns a
    :class:`~mvdt_jax.baselines.common.BaselineResult`."""

    def solve(geo):
        t = db.tables
        w = window_size(t, geo.tol)
        dense = method == "dense" or (method == "auto" and w > dense_above)
        step = float(quantum) * geo.tol
        cum = db.gmv.cumulative_counts(step) if dense else jnp.zeros((1, 1), jnp.float32)
        rho = math.radians(db.fov_deg * float(pattern_frac))
        m2 = t.nbr_index.shape[1]

        def chunk_for(n):
            per_map = (
                n_refs * (cum.shape[0] + 2 * t.n_stars) * 4
                + n_refs * shortlist * n_neighbours * m2
                + (0 if dense else n_refs * n_neighbours * w * 24)
                + 12 * n * m2 * 16
            )
            return max(1, min(64, int(memory_budget // per_map)))

        kernel = partial(
            _siss_batch,
            window=w,
            dense=dense,
            n_refs=int(n_refs),
            n_neighbours=int(n_neighbours),
            shortlist=int(shortlist),
            n_verify=int(n_verify),
            n_partners=int(n_partners),
            min_matches=int(min_matches),
        )
        out = run_bucketed(
            kernel,
            geo,
            chunk_for,
            extra_args=(
                t,
                cum,
                jnp.float32(geo.tol),
                jnp.float32(geo.match_tol),
                jnp.float32(step),
                jnp.float32(rho),
            ),
        )
        return finish(t, *out, geo.valid)

    return run_baseline(db, xy, valid, geometry, solve)
