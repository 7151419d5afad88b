"""Double-triangle features (paper Section 4.3) and nearest-neighbour ordering, as array programs.

A feature of a view with reference ``P0`` and the next three stars ``Pa, Pb, Pc`` (by distance) is 12
values: the interior angles (radians) of triangle ``(P0, Pa, Pb)`` at ``P0, Pa, Pb``, those of
``(P0, Pb, Pc)`` at ``P0, Pb, Pc``, then the edge lengths ``l0a, l0b, lab, l0b, l0c, lbc`` divided by
``l0a`` (so column 6 is 1 and ``l0b`` appears twice, as in the paper). Every value is invariant
under translation, rotation, scale and mirror images of the plane.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

EDGE_COLUMNS = (6, 7, 8, 9, 10, 11)
TRIANGLE1_COLUMNS = (0, 1, 2, 6, 7, 8)  # single-triangle (SVST-SI) slice of a feature


def _angle_np(at, p, q):
    u, v = p - at, q - at
    return np.arctan2(abs(u[0] * v[1] - u[1] * v[0]), u[0] * v[0] + u[1] * v[1])


def double_triangle_np(p0, pa, pb, pc) -> np.ndarray:
    """The 12-value feature of one view from four 2-D points (NumPy, float64).

    A reference, written independently of :func:`double_triangle` on purpose (the tests and
    :mod:`mvdt_jax.numpy_reference` check the production code against it); library code calls
    :func:`double_triangle`."""
    p0, pa, pb, pc = (np.asarray(p, dtype=np.float64) for p in (p0, pa, pb, pc))
    d = np.linalg.norm
    l0a = d(pa - p0)
    angles = [
        _angle_np(p0, pa, pb), _angle_np(pa, p0, pb), _angle_np(pb, p0, pa),
        _angle_np(p0, pb, pc), _angle_np(pb, p0, pc), _angle_np(pc, p0, pb),
    ]
    edges = np.array([l0a, d(pb - p0), d(pb - pa), d(pb - p0), d(pc - p0), d(pc - pb)]) / l0a
    return np.concatenate([angles, edges])


def double_triangle_np_batch(p0, pa, pb, pc) -> np.ndarray:
    """:func:`double_triangle_np` for arrays of points ``[..., 2]`` -> ``[..., 12]`` (float64): a
    reference for the tests, like :func:`double_triangle_np`."""
    p0, pa, pb, pc = (np.asarray(p, dtype=np.float64) for p in (p0, pa, pb, pc))

    def ang(at, p, q):
        u, v = p - at, q - at
        return np.arctan2(np.abs(u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]), np.sum(u * v, axis=-1))

    def d(v):
        return np.linalg.norm(v, axis=-1)

    l0a = d(pa - p0)
    with np.errstate(divide="ignore", invalid="ignore"):
        edges = np.stack([l0a, d(pb - p0), d(pb - pa), d(pb - p0), d(pc - p0), d(pc - pb)], -1)
        edges = edges / l0a[..., None]
    angles = np.stack([ang(p0, pa, pb), ang(pa, p0, pb), ang(pb, p0, pa),
                       ang(p0, pb, pc), ang(pb, p0, pc), ang(pc, p0, pb)], -1)
    return np.concatenate([angles, edges], axis=-1)


def _angle(at, p, q, xp, reduce_dot: bool):
    u, v = p - at, q - at
    cross = xp.abs(u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0])
    dot = xp.sum(u * v, axis=-1) if reduce_dot else u[..., 0] * v[..., 0] + u[..., 1] * v[..., 1]
    return xp.arctan2(cross, dot)  # never NaN: atan2(0, +0) = 0, atan2(0, -0) = pi


def double_triangle(p0, pa, pb, pc, xp=jnp, *, reduce_dot: bool = False):
    """Feature ``[..., 12]`` from points ``[..., 2]``. Where ``|P0 Pa| = 0`` the lengths are 0 (JAX) or
    inf/NaN (NumPy); the caller marks such views invalid.

    The one definition for device and host: ``xp=jax.numpy`` (default) in the points' dtype inside
    the identifier's kernels; ``xp=np`` the same operations, in the same order, on float64 NumPy
    arrays (the guide database build), but for the edge lengths: divided by ``|P0 Pa|`` on the host,
    times its reciprocal on the device. ``reduce_dot``: the angles' dot products as a reduction
    (``sum(u * v)``, which starts from +0) instead of ``u0 v0 + u1 v1``; the two differ only in the
    sign of a zero dot product, i.e. the angle (0 or pi) at a point that duplicates a neighbour. The
    database's skip table uses it, its main features and the identifier do not (their results as
    they have always been)."""
    if xp is np:
        p0, pa, pb, pc = (np.asarray(p, dtype=np.float64) for p in (p0, pa, pb, pc))

    def norm(v):
        return xp.sqrt(xp.sum(v * v, axis=-1))

    def angle(at, p, q):
        return _angle(at, p, q, xp, reduce_dot)

    l0a = norm(pa - p0)
    if xp is np:  # float64 division (inf/NaN where l0a = 0: the database tests isfinite)
        def scaled(ln):
            with np.errstate(divide="ignore", invalid="ignore"):
                return ln / l0a
    else:  # times the reciprocal, 0 where l0a = 0
        inv = xp.where(l0a > 0, 1.0 / xp.where(l0a > 0, l0a, 1.0), 0.0)

        def scaled(ln):
            return ln * inv
    l0b, lab, l0c, lbc = norm(pb - p0), norm(pb - pa), norm(pc - p0), norm(pc - pb)
    angles = [angle(p0, pa, pb), angle(pa, p0, pb), angle(pb, p0, pa),
              angle(p0, pb, pc), angle(pb, p0, pc), angle(pc, p0, pb)]
    edges = [scaled(ln) for ln in (l0a, l0b, lab, l0b, l0c, lbc)]
    return xp.stack(angles + edges, axis=-1)


def nearest_neighbours(xy, valid, k: int, rows=None):
    """Indices of the ``k`` nearest other valid points of every point (or of the points ``rows``).

    Args:
        xy: ``[N, 2]`` coordinates; valid: ``[N]`` bool; rows: ``[R]`` int indices of the points whose
            neighbours are wanted (default: all ``N``; a caller that needs a few references' neighbours
            forms ``[R, N]`` distances instead of ``[N, N]``).
    Returns:
        ``(index [R, k] int32, ok [R, k] bool, dist2 [R, k])`` sorted by distance; ``ok`` is False
        (index 0, dist2 inf) where fewer than ``k`` other valid points exist. Ties go to the lower index.
        The ``k`` picks are :func:`smallest_k`'s successive row minima, which XLA runs about 3 times
        faster than ``lax.top_k`` over the rows and which pick what ``top_k`` picked
        (``tests/test_features.py``).
    """
    n = xy.shape[0]
    rows = jnp.arange(n) if rows is None else jnp.asarray(rows)
    col = jnp.arange(n)[None, :]
    diff = xy[rows][:, None, :] - xy[None, :, :]
    d2 = jnp.sum(diff * diff, axis=-1)  # [R, N]
    pair_ok = valid[rows][:, None] & valid[None, :] & (rows[:, None] != col)
    d2 = jnp.where(pair_ok, d2, jnp.inf)
    dist2, picks = smallest_k(d2, k)
    ok = jnp.isfinite(dist2)
    return jnp.where(ok, picks, 0).astype(jnp.int32), ok, dist2


def min_first_index(d, axis: int, nan_first: bool = False):
    """``(min, index)`` of ``d`` along ``axis`` (an int: the other axes stay): the minimum and the first
    index holding it, ``argmin``'s pick for ``d`` without NaN (a row of +inf: index 0). Formed as a min
    and a first-index min, which XLA's CPU code runs faster than ``argmin``'s variadic reduction; the
    index is clipped into range (a row of NaN: some index, its value is NaN either way). ``nan_first``:
    a row holding a NaN gives its first NaN, as ``argmin`` does (its min is NaN too), at one more
    elementwise test."""
    w = d.shape[axis]
    v = jnp.min(d, axis=axis)
    shape = [1] * d.ndim
    shape[axis] = w
    idx = jnp.arange(w, dtype=jnp.int32).reshape(shape)
    hit = d == jnp.expand_dims(v, axis)
    if nan_first:
        hit = hit | jnp.isnan(d)
    j = jnp.min(jnp.where(hit, idx, w), axis=axis)
    return v, jnp.minimum(j, w - 1)


def smallest_k(d, k: int):
    """The ``k`` smallest entries of every row of ``d [..., W]``, ascending, as ``(values [..., k],
    columns [..., k] int32)``: successive row minima, each the first column among equal ones, then
    excluded. For ``d`` without NaN these are ``lax.top_k(-d, k)``'s picks (ties: lower column first;
    +inf entries too), which XLA's CPU code runs several times slower for small ``k``
    (tests/test_identify.py, tests/test_features.py)."""
    w = d.shape[-1]
    col = jnp.arange(w, dtype=jnp.int32)
    taken = jnp.zeros(d.shape, bool)
    vals, cols = [], []
    for _ in range(k):
        rest = jnp.where(taken, jnp.inf, d)
        v = jnp.min(rest, axis=-1)
        j = jnp.min(jnp.where((rest == v[..., None]) & ~taken, col, w), axis=-1)
        j = jnp.minimum(j, w - 1)  # a row of NaN: some column (its value is NaN either way)
        vals.append(v)
        cols.append(j)
        taken = taken | (col == j[..., None])
    return jnp.stack(vals, axis=-1), jnp.stack(cols, axis=-1)
