"""A plain NumPy, loop-by-loop implementation of faithful MVDT-SI for one map.

It follows the paper's steps literally (a Python loop over references, views, guide stars in the
brute-force search, and observed/guide star pairs in verification) and exists to check the JAX
kernels on small inputs; it is far too slow for real work. Its double-triangle feature is
:func:`mvdt_jax.features.double_triangle_np`, written independently of the
:func:`~mvdt_jax.features.double_triangle` that the database build and the JAX kernels share, on
purpose: a reference must not share code with what it checks.
"""

from __future__ import annotations

import numpy as np

from .database import GuideDatabase
from .features import TRIANGLE1_COLUMNS, double_triangle_np
from .geometry import standardise


def identify_map_numpy(db: GuideDatabase, xy, valid=None, refs=None, views: int = 2, triangles: int = 2,
                       box: float = 0.1) -> dict:
    """Faithful MVDT-SI on one map ``xy [N, 2]`` (right-handed); ``refs`` = observed indices used as
    references (default: every valid point, i.e. λ=N). Returns a dict with ``labels [N]`` (catalog
    ids, -1), ``n_matched``, ``score``, ``ref_index``, ``ref_view``, ``ref_star``."""
    xy = np.asarray(xy, dtype=np.float64)
    n = len(xy)
    valid = np.ones(n, bool) if valid is None else np.asarray(valid, bool)
    ids = np.asarray(db.ids)
    feats = np.asarray(db.features, dtype=np.float64)
    feat_ok = np.asarray(db.feature_valid)
    nbr_xy = np.asarray(db.nbr_xy, dtype=np.float64)
    nbr_index = np.asarray(db.nbr_index)
    mags = np.asarray(db.magnitudes, dtype=np.float64)
    cols = list(range(12)) if triangles == 2 else list(TRIANGLE1_COLUMNS)
    none = {"labels": np.full(n, -1), "n_matched": 0, "score": np.inf, "ref_index": -1, "ref_view": 0,
            "ref_star": -1}
    pts = [i for i in range(n) if valid[i]]
    if len(pts) < 4:
        return none
    if refs is None:
        refs = pts

    best = None  # (r, s, labels, ref, view, guide)
    for i in refs:
        others = [j for j in pts if j != i]
        dist = [np.sum((xy[j] - xy[i]) ** 2) for j in others]
        order = [others[t] for t in np.argsort(np.asarray(dist, dtype=np.float32), kind="stable")]
        for v in range(views):
            need = v + 3 if triangles == 2 else v + 2
            if len(order) < need:
                continue
            m = [i] + order[v : v + 3] + [order[v]] * max(0, v + 3 - len(order))
            if np.sum((xy[m[1]] - xy[i]) ** 2) == 0:
                continue
            f = double_triangle_np(xy[m[0]], xy[m[1]], xy[m[2]], xy[m[3 if triangles == 2 else 2]])[cols]
            s_best, k_best = np.inf, -1
            for k in range(len(ids)):  # eq. 6, brute force
                if not feat_ok[k]:
                    continue
                s = float(np.sum(np.abs(f - feats[k, cols])))
                if s < s_best:
                    s_best, k_best = s, k
            if k_best < 0:
                continue
            obs = standardise(xy, xy[i], xy[m[1]])
            labels = np.full(n, -1)
            for p in pts:
                best_mag = np.inf
                for g in range(nbr_index.shape[1]):
                    gi = nbr_index[k_best, g]
                    if gi < 0:
                        continue
                    if (abs(obs[p, 0] - nbr_xy[k_best, g, 0]) <= box / 2
                            and abs(obs[p, 1] - nbr_xy[k_best, g, 1]) <= box / 2 and mags[gi] < best_mag):
                        best_mag = mags[gi]
                        labels[p] = ids[gi]
            r = int(np.sum(labels >= 0))
            if best is None or r > best[0] or (r == best[0] and s_best < best[1]):
                best = (r, s_best, labels, i, v + 1, int(ids[k_best]))
    if best is None:
        return none
    r, s, labels, i, v, k = best
    return {"labels": labels, "n_matched": r, "score": s, "ref_index": i, "ref_view": v, "ref_star": k}
