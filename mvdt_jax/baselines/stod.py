"""STOD (approx.): search tree with an optimised database (Pham, Low & Chen 2013; the paper's ref. 27).

What is known of it (Pham et al. 2013 and Sun & Zhou's Section 5.2.2): a reference star near the
image centre is described by its neighbouring stars within a pattern radius, and the database is a
search tree keyed first by *the number of neighbouring stars* and then by their angular distances;
"STOD fails [with false/missing stars] because it searches the tree database with the number of
neighboring stars as the parameter". The rest is our choice (documented in ``docs/BASELINES.md``):

- pattern of a star: the sorted angular distances to every catalog star within the pattern radius
  ``rho = pattern_frac * FOV`` (default FOV / 4), and their number ``n``;
- reference candidates: the ``n_refs`` observed stars nearest the frame centre whose whole pattern
  circle lies inside the frame (so that no true neighbour can be cut off by the edge);
- matching: a catalog star matches when its neighbour count equals the observed one and every
  sorted distance agrees within ``tol``; a reference with exactly one match (and at least
  ``min_neighbours`` neighbours) gives a hypothesis. The tree is only an access structure: we scan
  the same keys exhaustively with one vectorised comparison over all ``K`` patterns, which returns
  the identical candidate set;
- verification: attitude from the reference and its nearest neighbour(s) (the three pairings of the
  two nearest observed and catalog neighbours are tried, in case two distances swapped), every star
  labelled by catalog proximity; the hypothesis labelling most stars wins, fewer than
  ``min_matches`` -> unidentified.

Array program: jit + vmap over maps (bucketed by size), ``n_refs`` references in parallel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ..catalog import Catalog
from .common import (
    CatalogTables,
    angle_jnp,
    build_tables,
    finish,
    fit_and_relabel,
    run_baseline,
    run_bucketed,
)

NAME = "STOD (approx.)"


@jax.tree_util.register_pytree_node_class
@dataclass(frozen=True)
class STODDatabase:
    tables: CatalogTables
    pattern: jax.Array  # [K, L] float32 sorted neighbour distances within rho (inf padding)
    count: jax.Array  # [K] int32 neighbours within rho
    pattern_index: jax.Array  # [K, L] int32 catalog index of each pattern neighbour (-1 padding)
    rho: float

    def tree_flatten(self):
        return (self.tables, self.pattern, self.count, self.pattern_index), (self.rho,)

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(*children, *aux)

    @property
    def fov_deg(self) -> float:
        return self.tables.fov_deg

    def nbytes(self) -> int:
        """Bytes matching needs, stored compactly: one float32 per (star, neighbour) distance, a
        uint8 count and a uint32 offset per star (the padded device arrays are larger)."""
        k = int(self.count.shape[0])
        return int(np.asarray(self.count).sum()) * 4 + k * (1 + 4)


def build_stod_database(cat: Catalog, fov_deg: float, pattern_frac: float = 0.25) -> STODDatabase:
    t = build_tables(cat, fov_deg)
    rho = math.radians(float(fov_deg) * float(pattern_frac))
    nd = np.asarray(t.nbr_dist)[:, 1:]
    ni = np.asarray(t.nbr_index)[:, 1:]
    inside = nd <= rho
    count = inside.sum(axis=1)
    cap = max(1, int(count.max()))
    pattern = np.where(inside, nd, np.inf)[:, :cap].astype(np.float32)
    pidx = np.where(inside, ni, -1)[:, :cap].astype(np.int32)
    return STODDatabase(t, jnp.asarray(pattern), jnp.asarray(count.astype(np.int32)), jnp.asarray(pidx), rho)


def _stod_one(
    v, valid, edge, txy, sdb: STODDatabase, tol, match_tol, n_refs: int, min_neighbours: int, min_matches: int
):
    t = sdb.tables
    n = v.shape[0]
    cap = sdb.pattern.shape[1]
    rho = sdb.rho
    need = math.tan(rho) * 1.02 + 2.0 * 1e-9
    eligible = valid & (edge >= need)
    r2 = jnp.sum(txy * txy, axis=-1)
    score = jnp.where(eligible, r2, jnp.inf)
    nr = min(n_refs, n)
    neg, refs = jax.lax.top_k(-score, nr)
    ref_ok = jnp.isfinite(neg)

    d = angle_jnp(v[refs][:, None, :], v[None, :, :])  # [R, N]
    idx = jnp.arange(n)
    nb = valid[None, :] & (idx[None, :] != refs[:, None]) & (d <= rho)
    cnt = jnp.sum(nb, axis=1)
    ds = jnp.where(nb, d, jnp.inf)
    order = jnp.argsort(ds, axis=1)
    ds = jnp.take_along_axis(ds, order, axis=1)
    L = min(cap, n)
    obs = ds[:, :L]  # [R, L]
    if L < cap:
        obs = jnp.concatenate([obs, jnp.full((nr, cap - L), jnp.inf, obs.dtype)], axis=1)
    pos = jnp.arange(cap)
    inpat = pos[None, :] < cnt[:, None]  # [R, cap]
    diff = jnp.abs(sdb.pattern[None, :, :] - obs[:, None, :])  # [R, K, cap]
    agree = jnp.all(jnp.where(inpat[:, None, :], diff <= tol, True), axis=-1)
    match = agree & (sdb.count[None, :] == cnt[:, None])  # [R, K]
    n_match = jnp.sum(match, axis=1)
    kstar = jnp.argmax(match, axis=1).astype(jnp.int32)
    hyp_ok = ref_ok & (n_match == 1) & (cnt >= min_neighbours) & (cnt <= cap)

    # attitude hypotheses per reference: (j_a <-> c_b) for (a, b) in (0, 0), (0, 1), (1, 0)
    pa = jnp.array([0, 0, 1], jnp.int32)
    pb = jnp.array([0, 1, 0], jnp.int32)
    ref_f = jnp.repeat(refs, 3)
    k_f = jnp.repeat(kstar, 3)
    r_i = jnp.repeat(jnp.arange(nr), 3)
    ja = jnp.tile(pa, nr)
    cb = jnp.tile(pb, nr)
    j_f = order[r_i, jnp.minimum(ja, n - 1)]
    c_f = sdb.pattern_index[k_f, jnp.minimum(cb, cap - 1)]
    ok_f = hyp_ok[r_i] & (cnt[r_i] > jnp.maximum(ja, cb)) & (c_f >= 0)

    def hyp(ref, k, j, c):
        w = jnp.zeros(n, v.dtype).at[ref].set(1.0).at[j].set(1.0)
        cat_idx = jnp.zeros(n, jnp.int32).at[ref].set(k).at[j].set(jnp.maximum(c, 0))
        lab, nlab, _ = fit_and_relabel(v, valid, w, cat_idx, k, t, match_tol)
        return lab, nlab

    labs, nlabs = jax.vmap(hyp)(ref_f, k_f, j_f, c_f)
    nlabs = jnp.where(ok_f, nlabs, -1)
    q = jnp.argmax(nlabs)
    best_lab, best_cnt = labs[q], nlabs[q]
    accept = best_cnt >= min_matches
    lab = jnp.where(accept & valid, best_lab, -1).astype(jnp.int32)
    return lab, jnp.sum(lab >= 0).astype(jnp.int32), accept, jnp.sum(hyp_ok).astype(jnp.int32)


@partial(jax.jit, static_argnames=("n_refs", "min_neighbours", "min_matches"))
def _stod_batch(v, valid, edge, txy, sdb, tol, match_tol, *, n_refs, min_neighbours, min_matches):
    fn = partial(
        _stod_one,
        sdb=sdb,
        tol=tol,
        match_tol=match_tol,
        n_refs=n_refs,
        min_neighbours=min_neighbours,
        min_matches=min_matches,
    )
    return jax.vmap(fn)(v, valid, edge, txy)


def identify(
    db: STODDatabase,
    xy,
    valid=None,
    *,
    n_refs: int = 3,
    min_neighbours: int = 3,
    min_matches: int = 4,
    memory_budget: float = 1.5e8,
    **geometry,
):
    """Identify star maps with STOD (approx.), given the true camera geometry (see
    :func:`mvdt_jax.baselines.common.observed_geometry`). Returns a
    :class:`~mvdt_jax.baselines.common.BaselineResult`; ``tries`` = references with a unique match."""

    def solve(geo):
        k, cap = db.pattern.shape

        def chunk_for(n):
            per_map = n_refs * k * cap * 5 + 9 * n * db.tables.nbr_index.shape[1] * 16
            return max(1, min(64, int(memory_budget // per_map)))

        kernel = partial(
            _stod_batch, n_refs=int(n_refs), min_neighbours=int(min_neighbours), min_matches=int(min_matches)
        )
        out = run_bucketed(
            kernel, geo, chunk_for, extra_args=(db, jnp.float32(geo.tol), jnp.float32(geo.match_tol))
        )
        return finish(db.tables, *out, geo.valid)

    return run_baseline(db, xy, valid, geometry, solve)
