"""Shared parts of the in-project baselines (GMV, Pyramid, STOD, SISS).

Every baseline works on *angular distances*, so it needs the camera geometry: unlike MVDT-SI it is
given the true plate scale (``scale`` for the paper protocol, ``f_px``/``width_px`` for the sensor
protocol) and turns the centroids into unit vectors in the camera frame (x right, y up, z the
boresight, right-handed). The catalog side is a set of host-built tables:

- a sorted table of all catalog star pairs closer than the largest angle two stars of one field can
  have (``2 atan(r)`` for the circle of tangent radius ``r`` that circumscribes the square FOV):
  ``pair_dist [P] float32`` (ascending), ``pair_a, pair_b [P] int32`` (catalog indices);
- for every catalog star, its neighbours within that angle, sorted by distance, the star itself
  first: ``nbr_index [K, M2] int32`` (-1 padding), ``nbr_dist [K, M2] float32`` (inf padding) --
  used only to verify a hypothesis (relabel observed stars near the predicted catalog positions).

A hypothesis is verified the same way in every baseline: an attitude fitted to matched unit vectors
(Wahba's problem, SVD: ``obs ~ R @ cat``), every observed star labelled with the nearest catalog
star within ``match_tol`` (one observed star per catalog star), the attitude refitted to all those
matches and the labels recomputed once.

Batches: maps are compacted (valid points first) and grouped by their number of valid points into
a few static sizes (``BUCKETS``), so that the pair-wise kernels work on ``n (n-1) / 2`` real pairs
instead of the padded capacity; each size compiles once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from ..catalog import Catalog
from ..geometry import fov_radius_tan

BUCKETS = (8, 16, 24, 32, 48, 64, 96, 128, 160, 192, 256, 384, 512)
PAPER_TOL_RAD = 1.0e-5  # paper protocol: exact geometry up to float32 rounding (~1e-7 rad)
SENSOR_TOL_PX = 2.0  # sensor protocol: pair-distance tolerance in pixels (0.5 px noise per axis)
MATCH_TOL_FACTOR = 1.5  # relabel radius = factor * pair tolerance


class BaselineResult(NamedTuple):
    """Result of a baseline (``B`` maps, ``N`` points; a single map drops the ``B`` axis).

    labels ``[B, N] int32``: catalog id of each point, -1 = none (always -1 on padding);
    n_matched ``[B] int32``: points labelled; identified ``[B] bool``: a hypothesis was accepted;
    tries ``[B] int32``: hypotheses tested (Pyramid: star triples; others: fixed counts).
    """

    labels: np.ndarray
    n_matched: np.ndarray
    identified: np.ndarray
    tries: np.ndarray


def max_pair_angle(fov_deg: float) -> float:
    """Largest angle between two stars of one field: twice the half-diagonal of the square FOV
    (or of the paper's circle ``r_max``, whichever is larger), plus a small margin."""
    r = max(fov_radius_tan(fov_deg), math.tan(math.radians(fov_deg) / 2.0) * math.sqrt(2.0))
    return 2.0 * math.atan(r) * 1.001


@jax.tree_util.register_pytree_node_class
@dataclass(frozen=True)
class CatalogTables:
    """Device copies of the tables every baseline shares (a pytree; sizes are static)."""

    ids: jax.Array  # [K] int32 catalog ids
    unit_vectors: jax.Array  # [K, 3] float32
    pair_dist: jax.Array  # [P] float32 ascending
    pair_a: jax.Array  # [P] int32
    pair_b: jax.Array  # [P] int32
    nbr_index: jax.Array  # [K, M2] int32, -1 padding, the star itself first
    nbr_dist: jax.Array  # [K, M2] float32, inf padding
    fov_deg: float
    max_pair_rad: float
    catalog_name: str

    _ARRAYS = ("ids", "unit_vectors", "pair_dist", "pair_a", "pair_b", "nbr_index", "nbr_dist")

    def tree_flatten(self):
        return tuple(getattr(self, n) for n in self._ARRAYS), (
            self.fov_deg,
            self.max_pair_rad,
            self.catalog_name,
        )

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(*children, *aux)

    @property
    def n_stars(self) -> int:
        return int(self.ids.shape[0])

    @property
    def n_pairs(self) -> int:
        return int(self.pair_dist.shape[0])

    def pair_table_bytes(self) -> int:
        """Bytes of the pair table as a star tracker would store it: a float32 distance and two
        int16 catalog indices per pair (``K < 32768``)."""
        idx_bytes = 2 if self.n_stars < 32768 else 4
        return self.n_pairs * (4 + 2 * idx_bytes)


_TABLE_CACHE: dict = {}


def build_tables(cat: Catalog, fov_deg: float) -> CatalogTables:
    """Pair table and neighbour lists of ``cat`` for a square FOV of ``fov_deg`` (host, float64;
    cached per catalog and FOV)."""
    key = (cat.name, len(cat), float(fov_deg), int(np.asarray(cat.ids).sum()))
    if key in _TABLE_CACHE:
        return _TABLE_CACHE[key]
    fov_deg = float(fov_deg)
    if not np.isfinite(fov_deg) or not 0.0 < fov_deg < 90.0:
        raise ValueError(f"fov_deg must be in (0, 90) degrees, got {fov_deg}")
    uv = np.asarray(cat.unit_vectors, dtype=np.float64)
    k = len(uv)
    theta = max_pair_angle(fov_deg)
    chord = 2.0 * math.sin(theta / 2.0)
    tree = cKDTree(uv)
    pairs = tree.query_pairs(chord, output_type="ndarray")  # i < j
    a, b = pairs[:, 0], pairs[:, 1]
    d = angle_np(uv[a], uv[b])
    order = np.argsort(d, kind="stable")
    a, b, d = a[order], b[order], d[order]

    # neighbour lists (the star itself first), sorted by distance
    nb_i = np.concatenate([a, b])
    nb_j = np.concatenate([b, a])
    nb_d = np.concatenate([d, d])
    o = np.lexsort((nb_d, nb_i))
    nb_i, nb_j, nb_d = nb_i[o], nb_j[o], nb_d[o]
    counts = np.bincount(nb_i, minlength=k)
    m2 = int(counts.max()) + 1 if k else 1
    nbr_index = np.full((k, m2), -1, dtype=np.int32)
    nbr_dist = np.full((k, m2), np.inf, dtype=np.float32)
    nbr_index[:, 0] = np.arange(k)
    nbr_dist[:, 0] = 0.0
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(len(nb_i)) - np.repeat(start, counts) + 1
    nbr_index[nb_i, slot] = nb_j
    nbr_dist[nb_i, slot] = nb_d

    t = CatalogTables(
        ids=jnp.asarray(np.asarray(cat.ids).astype(np.int32)),
        unit_vectors=jnp.asarray(uv.astype(np.float32)),
        pair_dist=jnp.asarray(d.astype(np.float32)),
        pair_a=jnp.asarray(a.astype(np.int32)),
        pair_b=jnp.asarray(b.astype(np.int32)),
        nbr_index=jnp.asarray(nbr_index),
        nbr_dist=jnp.asarray(nbr_dist),
        fov_deg=fov_deg,
        max_pair_rad=float(theta),
        catalog_name=cat.name,
    )
    _TABLE_CACHE[key] = t
    return t


def window_size(tables: CatalogTables, tol: float, multiple: int = 16) -> int:
    """Static window: the largest number of table pairs any query ``[d - tol, d + tol]`` can hit."""
    key = ("window", id(tables), float(tol))
    if key in _TABLE_CACHE:
        return _TABLE_CACHE[key]
    dist = np.asarray(tables.pair_dist, dtype=np.float64)
    if dist.size == 0:
        return multiple
    hi = np.searchsorted(dist, dist + 2.0 * tol + 1e-9, side="right")
    w = int((hi - np.arange(dist.size)).max())
    w = int(math.ceil((w + 1) / multiple) * multiple)
    _TABLE_CACHE[key] = w
    return w


# --------------------------------------------------------------------------------------------
# geometry helpers


def angle_np(u, v):
    """Angle between unit vectors (NumPy), accurate for small angles."""
    c = np.linalg.norm(np.asarray(u) - np.asarray(v), axis=-1)
    return 2.0 * np.arcsin(np.clip(c / 2.0, 0.0, 1.0))


def angle_jnp(u, v):
    """Angle between unit vectors (JAX), accurate for small angles."""
    d = u - v
    c = jnp.sqrt(jnp.sum(d * d, axis=-1))
    return 2.0 * jnp.arcsin(jnp.clip(c / 2.0, 0.0, 1.0))


class Geometry(NamedTuple):
    """Camera-frame unit vectors of a batch and what the baselines need to know of the frame."""

    vectors: np.ndarray  # [B, N, 3] float32 (zeros on invalid points)
    valid: np.ndarray  # [B, N] bool
    tan_xy: np.ndarray  # [B, N, 2] float32 tangent-plane coordinates about the boresight
    edge_tan: np.ndarray  # [B, N] float32 tangent-plane distance to the frame edge (<0 outside)
    tol: float  # pair-distance tolerance (radians)
    match_tol: float  # relabel radius (radians)


def observed_geometry(
    xy,
    valid=None,
    *,
    scale=None,
    f_px=None,
    width_px=None,
    height_px=None,
    parity="physical",
    fov_deg=None,
    tol=None,
    match_tol=None,
) -> Geometry:
    """Unit vectors from centroids with the true camera geometry.

    Paper protocol: ``scale`` ``[B]`` or scalar (coordinates = tangent-plane units x scale about the
    map centre; the frame is the circle of radius ``r_max(fov_deg)``). Sensor protocol: ``f_px``
    (focal length in pixels, ``[B]`` or scalar), ``width_px`` and ``height_px`` (default: a
    square frame; the boresight at its centre ``(W/2, H/2)``). ``parity``: ``"physical"`` (a camera
    image, x right and rows down, or a right-handed plane) or ``"mirrored"`` (its mirror image,
    flipped here; docs/ALGORITHM.md §3.1).
    ``tol`` defaults to 1e-5 rad (paper) or 2 px / f (sensor); ``match_tol`` to 1.5 x tol.
    """
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim == 2:
        xy = xy[None]
    if xy.ndim != 3 or xy.shape[-1] != 2:
        raise ValueError(f"xy must have shape [N, 2] or [B, N, 2], got {xy.shape}")
    if parity not in ("physical", "mirrored"):
        raise ValueError(f"parity must be 'physical' or 'mirrored', got {parity!r}")
    mirrored = parity == "mirrored"
    b, n = xy.shape[:2]
    valid = np.ones((b, n), bool) if valid is None else np.asarray(valid, bool).reshape(b, n)
    if (scale is None) == (f_px is None):
        raise ValueError("give exactly one of scale= (paper protocol) or f_px= (sensor protocol)")
    if f_px is not None:
        if width_px is None:
            raise ValueError("the sensor geometry needs width_px")
        f = np.broadcast_to(np.asarray(f_px, np.float64), (b,))[:, None]
        cx = float(width_px) / 2.0
        cy = cx if height_px is None else float(height_px) / 2.0
        xi = (xy[..., 0] - cx) / f
        eta = (cy - xy[..., 1]) / f if mirrored else (xy[..., 1] - cy) / f
        half_x, half_y = cx / f, cy / f  # tangent half-width and half-height of the frame
        edge = np.minimum(half_x - np.abs(xi), half_y - np.abs(eta))
        if tol is None:
            tol = SENSOR_TOL_PX / float(np.min(f))
    else:
        s = np.broadcast_to(np.asarray(scale, np.float64), (b,))[:, None]
        xi = xy[..., 0] / s
        eta = (-xy[..., 1] if mirrored else xy[..., 1]) / s
        if fov_deg is None:
            raise ValueError("the paper geometry needs fov_deg (the frame is the circle r_max)")
        edge = fov_radius_tan(fov_deg) - np.hypot(xi, eta)
        if tol is None:
            tol = PAPER_TOL_RAD
    if match_tol is None:
        match_tol = MATCH_TOL_FACTOR * tol
    ok = valid & np.isfinite(xi) & np.isfinite(eta)
    v = np.stack([xi, eta, np.ones_like(xi)], axis=-1)
    v = v / np.linalg.norm(v, axis=-1, keepdims=True)
    v = np.where(ok[..., None], v, 0.0)
    tan_xy = np.where(ok[..., None], np.stack([xi, eta], -1), 0.0)
    edge = np.where(ok, edge, -1.0)
    return Geometry(
        v.astype(np.float32),
        ok,
        tan_xy.astype(np.float32),
        edge.astype(np.float32),
        float(tol),
        float(match_tol),
    )


# --------------------------------------------------------------------------------------------
# attitude and relabelling (JAX, one map; vmapped by the callers)


def wahba(obs, cat, w):
    """Rotation ``R`` minimising ``sum w |obs - R cat|^2`` (SVD solution of Wahba's problem).
    ``obs, cat [n, 3]``, ``w [n]`` (0 = ignore). Needs two non-parallel weighted pairs."""
    bmat = jnp.einsum("n,ni,nj->ij", w, obs, cat)
    u, _, vt = jnp.linalg.svd(bmat)
    d = jnp.sign(jnp.linalg.det(u) * jnp.linalg.det(vt))
    d = jnp.where(d == 0, 1.0, d)
    return u @ jnp.diag(jnp.stack([jnp.ones((), u.dtype), jnp.ones((), u.dtype), d.astype(u.dtype)])) @ vt


def _rodrigues(delta):
    th = jnp.sqrt(jnp.sum(delta * delta))
    safe = jnp.where(th > 0, th, 1.0)
    k = delta / safe
    kx = (
        jnp.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]], delta.dtype) * k[2]
        + jnp.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]], delta.dtype) * k[1]
        + jnp.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]], delta.dtype) * k[0]
    )
    eye = jnp.eye(3, dtype=delta.dtype)
    r = eye + jnp.sin(th) * kx + (1.0 - jnp.cos(th)) * (kx @ kx)
    return jnp.where(th > 0, r, eye)


def refine_rotation(rot, obs, cat, w, steps: int = 3):
    """Gauss-Newton steps on ``sum w |obs - R cat|^2`` from ``rot``: the residuals ``obs - R cat`` are
    small differences, so the small rotation is solved for in float32 without the loss of the SVD of
    ``sum w obs cat^T`` (whose roll about the boresight is ill-conditioned for a short baseline)."""
    eye = jnp.eye(3, dtype=obs.dtype)
    for _ in range(steps):
        cp = cat @ rot.T  # [n, 3]
        r = obs - cp
        a = jnp.einsum("n,nij->ij", w, eye[None] - cp[:, :, None] * cp[:, None, :])
        g = jnp.einsum("n,ni->i", w, jnp.cross(r, cp))
        a = a + 1e-12 * eye
        delta = -jnp.linalg.solve(a, g)
        delta = jnp.where(jnp.all(jnp.isfinite(delta)), delta, 0.0)
        rot = _rodrigues(delta) @ rot
    return rot


def relabel(v, valid, rot, cand, uv, match_tol):
    """Label each observed star with the nearest predicted catalog star within ``match_tol``.

    ``v [N, 3]`` camera unit vectors, ``rot [3, 3]`` (``obs ~ rot @ cat``), ``cand [C]`` catalog
    indices (-1 padding) that may be in the field. One observed star per catalog star (the
    nearest wins; ties: lower index). Returns (catalog indices ``[N]`` or -1, count)."""
    n = v.shape[0]
    cok = cand >= 0
    pred = uv[jnp.maximum(cand, 0)] @ rot.T  # [C, 3]
    diff = v[:, None, :] - pred[None, :, :]  # chord lengths: float32 cosines of arcsec angles round to 1
    d2 = jnp.sum(diff * diff, axis=-1)  # [N, C]
    d2 = jnp.where(cok[None, :] & valid[:, None], d2, jnp.inf)
    j = jnp.argmin(d2, axis=1)
    best = -jnp.min(d2, axis=1)  # larger is better
    chord = 2.0 * jnp.sin(0.5 * jnp.asarray(match_tol, v.dtype))
    hit = valid & (-best <= chord * chord)
    idx = jnp.arange(n)
    same = (j[:, None] == j[None, :]) & hit[:, None] & hit[None, :] & (idx[:, None] != idx[None, :])
    beaten = jnp.any(
        same
        & (
            (best[None, :] > best[:, None])
            | ((best[None, :] == best[:, None]) & (idx[None, :] < idx[:, None]))
        ),
        axis=1,
    )
    hit = hit & ~beaten
    lab = jnp.where(hit, cand[j], -1)
    return lab.astype(jnp.int32), jnp.sum(hit).astype(jnp.int32)


def fit_and_relabel(v, valid, obs_w, cat_idx, anchor, t: CatalogTables, match_tol, refits: int = 1):
    """Attitude from the weighted matches ``(v[i], uv[cat_idx[i]])`` (``obs_w [N]`` weights), then
    :func:`relabel` against the neighbours of catalog star ``anchor``, refitted ``refits`` times on
    all matches. Returns (labels ``[N]`` catalog indices, count, rotation)."""
    uv = t.unit_vectors
    cand = t.nbr_index[jnp.maximum(anchor, 0)]
    cat0 = uv[jnp.maximum(cat_idx, 0)]
    rot = refine_rotation(wahba(v, cat0, obs_w), v, cat0, obs_w)
    lab, cnt = relabel(v, valid, rot, cand, uv, match_tol)
    for _ in range(refits):
        w = (lab >= 0).astype(v.dtype)
        cat1 = uv[jnp.maximum(lab, 0)]
        rot2 = refine_rotation(rot, v, cat1, w, steps=2)
        rot = jnp.where(cnt >= 3, rot2, rot)
        lab2, cnt2 = relabel(v, valid, rot, cand, uv, match_tol)
        better = cnt2 >= cnt
        lab = jnp.where(better, lab2, lab)
        cnt = jnp.where(better, cnt2, cnt)
    return lab, cnt, rot


# --------------------------------------------------------------------------------------------
# batching


def bucket_of(n: int, buckets=BUCKETS) -> int:
    for s in buckets:
        if n <= s:
            return s
    return int(math.ceil(n / 64) * 64)


def run_bucketed(kernel, geo: Geometry, chunk_for, extra_args=(), buckets=BUCKETS):
    """Run ``kernel(v [c, n, 3], valid [c, n], edge [c, n], tan_xy [c, n, 2]) -> (labels [c, n]
    catalog indices, n_matched [c], identified [c], tries [c])`` on maps grouped by their number
    of valid points (compacted, valid first). ``chunk_for(n)`` gives the maps per call for bucket
    size ``n``; the last chunk of a bucket is padded with empty maps so that each size compiles once.
    Returns numpy arrays in the original point order (labels as catalog indices)."""
    v, valid, edge, txy = geo.vectors, geo.valid, geo.edge_tan, geo.tan_xy
    b, n = valid.shape
    order = np.argsort(~valid, axis=1, kind="stable")  # valid first, original order kept
    counts = valid.sum(axis=1)
    labels = np.full((b, n), -1, np.int32)
    n_matched = np.zeros(b, np.int32)
    identified = np.zeros(b, bool)
    tries = np.zeros(b, np.int32)
    if n == 0 or b == 0:
        return labels, n_matched, identified, tries
    sizes = np.array([bucket_of(int(c), buckets) for c in counts])
    for s in np.unique(sizes):
        maps = np.nonzero(sizes == s)[0]
        s = int(s)
        width = min(s, n) if s <= n else s
        cols = order[maps][:, : min(width, n)]

        def take(a, fill, maps=maps, cols=cols, width=width):
            out = np.take_along_axis(a[maps], cols.reshape(cols.shape + (1,) * (a.ndim - 2)), axis=1)
            if width > n:
                pad = [(0, 0), (0, width - n)] + [(0, 0)] * (a.ndim - 2)
                out = np.pad(out, pad, constant_values=fill)
            return out

        gv, gval, ge, gt = take(v, 0.0), take(valid, False), take(edge, -1.0), take(txy, 0.0)
        c = max(1, int(chunk_for(width)))
        if len(maps) < c:  # a power of two, so that few chunk shapes (compilations) ever occur
            c = 1 << (len(maps) - 1).bit_length()
        n_chunks = -(-len(maps) // c)
        padded = n_chunks * c

        def padb(a, fill, padded=padded):
            if padded == len(a):
                return a
            return np.concatenate([a, np.full((padded - len(a),) + a.shape[1:], fill, a.dtype)])

        gv, gval, ge, gt = padb(gv, 0.0), padb(gval, False), padb(ge, -1.0), padb(gt, 0.0)
        outs = []
        for q in range(n_chunks):
            sl = slice(q * c, (q + 1) * c)
            outs.append(
                jax.device_get(
                    kernel(
                        jnp.asarray(gv[sl]),
                        jnp.asarray(gval[sl]),
                        jnp.asarray(ge[sl]),
                        jnp.asarray(gt[sl]),
                        *extra_args,
                    )
                )
            )
        lab = np.concatenate([o[0] for o in outs])[: len(maps)]
        nm = np.concatenate([o[1] for o in outs])[: len(maps)]
        ok = np.concatenate([o[2] for o in outs])[: len(maps)]
        tr = np.concatenate([o[3] for o in outs])[: len(maps)]
        w = cols.shape[1]
        full = np.full((len(maps), n), -1, np.int32)
        np.put_along_axis(full, cols, lab[:, :w], axis=1)
        labels[maps] = full
        n_matched[maps], identified[maps], tries[maps] = nm, ok, tr
    return labels, n_matched, identified, tries


def finish(tables: CatalogTables, labels_idx, n_matched, identified, tries, valid) -> BaselineResult:
    """Catalog indices ``[B, N]`` -> catalog ids, masked by ``valid``."""
    ids = np.asarray(tables.ids)
    lab = np.where((labels_idx >= 0) & valid, ids[np.maximum(labels_idx, 0)], -1).astype(np.int32)
    nm = (lab >= 0).sum(axis=1).astype(np.int32)
    return BaselineResult(lab, nm, np.asarray(identified, bool) & (nm > 0), np.asarray(tries, np.int32))


def run_baseline(db, xy, valid, geometry: dict, solve) -> BaselineResult:
    """The entry of every baseline's ``identify``: ``xy [N, 2]`` (one map) or ``[B, N, 2]`` and
    ``valid`` -> :func:`observed_geometry` with ``geometry`` (its keywords ``scale``, ``f_px``,
    ``width_px``, ``height_px``, ``parity``, ``tol``, ``match_tol``) and ``db.fov_deg``; then
    ``solve(geo)``, the baseline's batched search, gives a :class:`BaselineResult` of ``[B, ...]``
    arrays, returned without the map axis for a single map."""
    single = np.ndim(xy) == 2
    res = solve(observed_geometry(xy, valid, fov_deg=db.fov_deg, **geometry))
    if single:
        res = BaselineResult(*(a[0] for a in res))
    return res
