"""Guide database (paper Sections 4.1 and 4.4), built on the host in float64, stored as float32.

For every guide star ``k`` (``K`` stars): all catalog stars whose tangent-plane distance about ``k``
is ``<= r_max`` are its neighbourhood, sorted by distance (``k`` itself first, at distance 0). The
standardised frame has its origin at ``k``, X along ``k -> C1`` (nearest neighbour), Y the
counter-clockwise normal and unit length ``|k C1|``. The double-triangle feature ``H_k`` is view 1
of that neighbourhood (see :mod:`mvdt_jax.features`). Stars with fewer than three neighbours get no
feature (``feature_valid`` False).

The host build is array code over blocks of guide stars of similar neighbourhood size (bounded
temporaries). It gives every array bit for bit as the per-star loop it replaced (which
``tests/test_database.py`` keeps): the same floating-point operations in the same order, including
the BLAS products whose fused multiply-adds round differently from elementwise sums, and the same
tie-breaking (catalog index) in every sort. :mod:`mvdt_jax.database_cache` keeps built databases on
disk.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import chain, combinations

import jax
import numpy as np
from scipy.spatial import cKDTree

from .catalog import Catalog
from .features import EDGE_COLUMNS, TRIANGLE1_COLUMNS, double_triangle
from .geometry import fov_radius_tan, sky_cell_centres, standardise, tangent_basis

# Edge-length sums of invalid features sort last: finite so that differences never give inf - inf.
INVALID_SUM = np.float32(1e30)
MIN_EDGE_RAD = 1e-9  # a C1 closer than this (a duplicate star) gives no frame
FIELD_MARGIN = 1.1  # field lists reach this times the FOV's half-diagonal angle beyond any direction
FIELD_CELLS_PER_RADIUS = 4.0  # a cell's side is about the field radius / this
PAD_X = np.float32(1e30)  # standardised X of neighbour padding: sorts after every real neighbour
_PAD_XY = np.array([PAD_X, 0.0])
# Improved mode's one-missing-neighbour views: the neighbour ranks (1 = nearest) that an observed
# view (its three nearest) shows when catalog neighbour 1, 2 or 3 is absent from the map (outside
# the frame, too faint, dropped). Row p*K + k of the skip table is pattern p of guide star k.
SKIP_PATTERNS = ((2, 3, 4), (1, 3, 4), (1, 2, 4))
BLOCK_SLOTS = 1 << 16  # neighbour slots per block of the host build: its temporaries stay in cache


def skip_patterns(skip_ranks: int = 4) -> tuple:
    """The views of ``skip_ranks`` nearest neighbours that miss one or more of the three nearest:
    ``SKIP_PATTERNS`` for 4, then every further 3-subset of ranks ``1..skip_ranks`` (6 -> 19
    patterns: two missing neighbours among the five nearest, for sparse real frames)."""
    if isinstance(skip_ranks, bool) or not isinstance(skip_ranks, int | np.integer) \
            or not 4 <= skip_ranks <= 8:
        raise ValueError(f"skip_ranks must be an integer in 4..8, got {skip_ranks!r}")
    extra = [c for c in combinations(range(1, int(skip_ranks) + 1), 3)
             if c != (1, 2, 3) and c not in SKIP_PATTERNS]
    return SKIP_PATTERNS + tuple(extra)


@jax.tree_util.register_pytree_node_class
@dataclass(frozen=True)
class GuideDatabase:
    """Padded guide database: a pytree of device arrays plus static sizes.

    Arrays (``K`` guide stars, ``M`` = neighbour capacity, neighbour 0 is the star itself):
        ids ``[K] int32``: catalog ids; magnitudes ``[K] float32``;
        unit_vectors ``[K, 3] float32``: J2000 unit vectors (for attitude / improved mode);
        features ``[K, 12] float32``: H_k (angles in radians, lengths in units of ``|k C1|``);
        feature_valid ``[K] bool``;
        sum_sorted ``[2, K] float32``: ascending edge-length sums (row 0: both triangles, eq. 8;
            row 1: the first triangle only, for single-triangle configurations), invalid last;
        sum_order ``[2, K] int32``: guide index of each sorted entry;
        nbr_table ``[K, M, 3] float32``: per neighbour (X, Y, magnitude): standardised coordinates,
            sorted by X (so that verification can binary-search a strip and read it as one
            contiguous slice), and the neighbour's magnitude; padding has ``X = PAD_X`` (sorts
            last), ``Y = 0`` and magnitude ``+inf``; ``nbr_xy`` (a property) is its ``[K, M, 2]``
            coordinate part;
        nbr_index ``[K, M] int32``: catalog index of each neighbour, ``-1`` = padding;
        c1_dist_rad ``[K] float32``: ``|k C1|`` in tangent-plane units (radians near the centre);
        skip_features ``[S*K, 12] float32``, skip_valid ``[S*K] bool``: the double-triangle
            feature of every :func:`skip_patterns` view (``S`` = 3 by default), row ``p*K + k``
            (improved mode);
        skip_sum_sorted, skip_sum_order ``[S*K]``: their ascending edge-length sums and row indices;
        skip_aux_xy ``[S*K, 2] float32``: standardised coordinates (frame of ``k -> C1``) of the
            view's first star, the one an observed view's nearest neighbour stands for;
        features_by_sum ``[12, K]``, skip_features_by_sum ``[12, S*K] float32``: the features,
            feature-major, their columns in ``sum_order[0]`` / ``skip_sum_order`` order, invalid
            ones ``+inf``, so that a window of eqs. 7-9 is one contiguous slice (what the window
            matcher reads instead of ``features``).
        field_index ``[6*G*G, F] int32``: for every cube-map cell of the sky
            (:func:`mvdt_jax.geometry.sky_cell_jnp`, ``G = field_cells``), the catalog indices
            (ascending, ``-1`` padding) of every star within ``FIELD_MARGIN`` times the FOV's
            half-diagonal angle of any direction in the cell: the catalog stars a frame whose
            boresight lies in the cell can hold (improved mode's relabelling reads it).
    Static: fov_deg, r_max (tangent units), capacity ``M``, catalog name, field_cells ``G``.
    """

    ids: jax.Array
    magnitudes: jax.Array
    unit_vectors: jax.Array
    features: jax.Array
    feature_valid: jax.Array
    sum_sorted: jax.Array
    sum_order: jax.Array
    nbr_table: jax.Array
    nbr_index: jax.Array
    c1_dist_rad: jax.Array
    skip_features: jax.Array
    skip_valid: jax.Array
    skip_sum_sorted: jax.Array
    skip_sum_order: jax.Array
    skip_aux_xy: jax.Array
    features_by_sum: jax.Array
    skip_features_by_sum: jax.Array
    field_index: jax.Array
    fov_deg: float
    r_max: float
    capacity: int
    catalog_name: str
    field_cells: int

    _ARRAYS = (
        "ids", "magnitudes", "unit_vectors", "features", "feature_valid", "sum_sorted",
        "sum_order", "nbr_table", "nbr_index", "c1_dist_rad", "skip_features", "skip_valid",
        "skip_sum_sorted", "skip_sum_order", "skip_aux_xy", "features_by_sum", "skip_features_by_sum",
        "field_index",
    )
    _STATIC = ("fov_deg", "r_max", "capacity", "catalog_name", "field_cells")
    # dtype and shape of every array: K guide stars, M = capacity, SK skip rows, C field cells, F free
    _LAYOUT = {
        "ids": ("int32", ("K",)), "magnitudes": ("float32", ("K",)),
        "unit_vectors": ("float32", ("K", 3)), "features": ("float32", ("K", 12)),
        "feature_valid": ("bool", ("K",)), "sum_sorted": ("float32", (2, "K")),
        "sum_order": ("int32", (2, "K")), "nbr_table": ("float32", ("K", "M", 3)),
        "nbr_index": ("int32", ("K", "M")), "c1_dist_rad": ("float32", ("K",)),
        "skip_features": ("float32", ("SK", 12)), "skip_valid": ("bool", ("SK",)),
        "skip_sum_sorted": ("float32", ("SK",)), "skip_sum_order": ("int32", ("SK",)),
        "skip_aux_xy": ("float32", ("SK", 2)), "features_by_sum": ("float32", (12, "K")),
        "skip_features_by_sum": ("float32", (12, "SK")), "field_index": ("int32", ("C", "F")),
    }
    _MATCHING = ("ids", "features_by_sum", "sum_sorted", "sum_order")  # the window matcher's reads
    _VERIFICATION = ("nbr_table", "nbr_index")
    _SKIP = ("skip_features_by_sum", "skip_sum_sorted", "skip_sum_order", "skip_aux_xy")

    def tree_flatten(self):
        return tuple(getattr(self, n) for n in self._ARRAYS), (
            self.fov_deg, self.r_max, self.capacity, self.catalog_name, self.field_cells,
        )

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(*children, *aux)

    def to_arrays(self) -> tuple[dict[str, np.ndarray], dict]:
        """``(arrays, static)``: every array on the host (name -> ``np.ndarray``, dtypes and shapes as
        in the class docstring) and the static fields (name -> ``float``, ``int`` or ``str``), the
        whole database as plain data; :meth:`from_arrays` takes them back."""
        return ({n: np.asarray(getattr(self, n)) for n in self._ARRAYS},
                {n: getattr(self, n) for n in self._STATIC})

    @classmethod
    def from_arrays(cls, arrays: dict, static: dict) -> GuideDatabase:
        """The database of :meth:`to_arrays`'s ``(arrays, static)``, its arrays moved to the device.
        Raises ValueError unless the names, dtypes and shapes are those of a database (the shapes
        agreeing with each other and with ``capacity`` and ``field_cells``)."""
        if set(arrays) != set(cls._ARRAYS) or set(static) != set(cls._STATIC):
            raise ValueError(f"not a guide database: arrays {sorted(arrays)}, static fields {sorted(static)}")
        st = {"fov_deg": float(static["fov_deg"]), "r_max": float(static["r_max"]),
              "capacity": int(static["capacity"]), "catalog_name": str(static["catalog_name"]),
              "field_cells": int(static["field_cells"])}
        dims = {"K": np.shape(arrays["ids"])[:1], "M": (st["capacity"],),
                "SK": np.shape(arrays["skip_valid"])[:1], "C": (6 * st["field_cells"] ** 2,),
                "F": np.shape(arrays["field_index"])[1:2]}
        for name, (dtype, shape) in cls._LAYOUT.items():
            a = arrays[name]
            want = tuple(d for s in shape for d in (dims[s] if isinstance(s, str) else (s,)))
            if not isinstance(a, np.ndarray) or a.dtype != np.dtype(dtype) or a.shape != want:
                raise ValueError(f"guide database array {name!r}: {getattr(a, 'dtype', type(a))} "
                                 f"{np.shape(a)}, expected {dtype} {want}")
        return cls(**{n: _device(arrays[n]) for n in cls._ARRAYS}, **st)

    @property
    def nbr_xy(self) -> jax.Array:
        """``[K, M, 2]`` standardised neighbour coordinates (X-sorted; padding ``X = PAD_X``)."""
        return self.nbr_table[..., :2]

    @property
    def n_stars(self) -> int:
        return int(self.ids.shape[0])

    def nbytes(self, part: str = "all") -> int:
        """Bytes on the device: ``"matching"`` (features + sorted sums: what eqs. 6-9 need),
        ``"verification"`` (standardised neighbour maps), ``"skip"`` (the extra matching table of
        improved mode's one-missing-neighbour views), or ``"all"``."""
        names = {"all": self._ARRAYS, "matching": self._MATCHING, "verification": self._VERIFICATION,
                 "skip": self._SKIP}
        if part not in names:
            raise ValueError(f"part must be one of {sorted(names)}, got {part!r}")
        return int(sum(getattr(self, n).nbytes for n in names[part]))

    def describe(self) -> dict:
        return {
            "catalog": self.catalog_name,
            "fov_deg": self.fov_deg,
            "n_stars": self.n_stars,
            "n_features": int(np.asarray(self.feature_valid).sum()),
            "capacity": self.capacity,
            "bytes_matching": self.nbytes("matching"),
            "bytes_verification": self.nbytes("verification"),
            "bytes_skip": self.nbytes("skip"),
            "skip_patterns": int(self.skip_features.shape[0]) // max(self.n_stars, 1),
            "bytes_all": self.nbytes("all"),
        }


def _query_chord(r_max: float) -> float:
    """Chord (unit-sphere distance) a little beyond the angle ``atan(r_max)``: a kd-tree query with it
    returns every star within tangent distance ``r_max`` and a few more that the exact test drops (the
    margin is far above rounding, so the candidate set never decides which stars are kept)."""
    theta = np.arctan(r_max)
    return 2.0 * np.sin(theta / 2.0) * (1.0 + 1e-9) + 1e-12


def _candidates_all(unit_vectors: np.ndarray, chord: float):
    """Every star's candidates, itself included, as CSR ``(starts [K+1], cols [P])`` (host, int64).
    One pair query and one sort of ``row * K + col`` keys instead of ``K`` Python lists."""
    k = len(unit_vectors)
    pairs = cKDTree(unit_vectors).query_pairs(chord, output_type="ndarray").astype(np.int64, copy=False)
    p = len(pairs)
    key = np.empty(2 * p + k, dtype=np.int64)  # filled in place: large temporaries cost page faults
    for half, (i, j) in enumerate(((0, 1), (1, 0))):
        out = key[half * p:(half + 1) * p]
        np.multiply(pairs[:, i], k, out=out)
        out += pairs[:, j]
    key[2 * p:] = np.arange(k, dtype=np.int64) * (k + 1)
    del pairs
    key.sort()
    starts = np.searchsorted(key, np.arange(k + 1, dtype=np.int64) * k)
    return starts, np.remainder(key, k, out=key)


def _candidates_of(unit_vectors: np.ndarray, centres: np.ndarray, chord: float):
    """:func:`_candidates_all` for some centres only (one ball query each): CSR over ``centres``."""
    hits = cKDTree(unit_vectors).query_ball_point(unit_vectors[centres], chord)
    counts = np.fromiter(map(len, hits), dtype=np.int64, count=len(hits))
    starts = np.concatenate([[0], np.cumsum(counts)])
    cols = np.fromiter(chain.from_iterable(hits), dtype=np.int64, count=int(starts[-1]))
    return starts, cols


def _sorted_block(uv, centres, e1, e2, cand, count, r_max):
    """The neighbourhoods of a block of ``B`` centres, from padded candidates ``cand [B, W]`` (catalog
    indices; columns ``>= count [B]`` are ignored). Returns ``(idx [B, N] int64, xy [B, N, 2] float64,
    n [B])``: the catalog indices and tangent coordinates of the stars within ``r_max``, sorted by
    distance, ties by catalog index, the centre first (at its computed coordinates, or at exactly 0
    when another star sorts before it); entries ``>= n`` are padding (``idx = -1``).

    Values are bit-identical to projecting each centre's stars with
    :func:`~mvdt_jax.geometry.gnomonic`, as the per-star loop this replaced did: the three dot
    products go through BLAS matrix-vector products one centre at a time, as ``v @ c`` does there,
    because BLAS rounds with fused multiply-adds that an elementwise sum does not reproduce (and a
    centre with a single candidate, itself, gets the dot product that a ``[1, 3]`` matrix gets)."""
    b, w = cand.shape
    v = np.take(uv, cand, axis=0)  # [B, W, 3], C-contiguous: each centre's candidates are one BLAS matrix
    z, g1, g2 = (np.matmul(v, np.ascontiguousarray(d)[:, :, None])[..., 0] for d in (uv[centres], e1, e2))
    alone = np.nonzero(count == 1)[0]
    if alone.size:  # a one-row matrix times a vector is a BLAS dot product, not a matrix-vector one
        for out, d in zip((z, g1, g2), (uv[centres], e1, e2), strict=True):
            out[alone, 0] = np.vecdot(v[alone, 0], d[alone])
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = g1 / z, g2 / z
    far = z <= 0
    if far.any():
        x[far] = np.nan
        y[far] = np.nan
    r = np.hypot(x, y)
    keep = (np.arange(w) < count[:, None]) & ~far & (r <= r_max)
    n = keep.sum(axis=1)
    width = int(n.max(initial=0))
    flat = _row_order(np.where(keep, r, np.inf), cand, n)[:, :width]
    live = np.arange(width) < n[:, None]
    idx = np.where(live, np.take(cand, flat), -1)
    xy = np.stack([np.take(x, flat), np.take(y, flat)], axis=-1)
    lost = np.nonzero((n == 0) | (idx[:, 0] != centres))[0] if width else np.arange(b)
    if lost.size:  # the centre is not first (a star at its very position sorts before it): move it there
        idx, xy, n = _centre_first(idx, xy, n, centres, lost)
    return idx, xy, n


def _row_order(key, tiebreak, n):
    """Per row of ``key [B, W]`` (C-contiguous; entries ``>= n [B]`` are ``+inf``), the order of
    ``np.lexsort((tiebreak, key))`` as flat indices into ``[B, W]`` arrays (``np.take`` of them
    gathers faster than ``take_along_axis``): one fast unstable sort, then the exact lexicographic
    sort for the rare rows with a tie."""
    b, w = key.shape
    base = (np.arange(b, dtype=np.int64) * w)[:, None]
    flat = np.argsort(key, axis=1) + base
    ks = np.take(key, flat)
    live = np.arange(1, w) < n[:, None]
    tied = np.nonzero(np.any((ks[:, 1:] == ks[:, :-1]) & live, axis=1))[0]
    if tied.size:
        flat[tied] = np.lexsort((tiebreak[tied], key[tied]), axis=-1) + base[tied]
    return flat


def _centre_first(idx, xy, n, centres, rows):
    """Put the centre first in ``rows`` (at tangent coordinates exactly 0), as :func:`neighbourhoods`
    always has; widens the block by one column if a centre was missing altogether."""
    missing = [s for s in rows if centres[s] not in idx[s, :n[s]]]
    if missing:
        idx = np.concatenate([idx, np.full((len(idx), 1), -1, dtype=idx.dtype)], axis=1)
        xy = np.concatenate([xy, np.zeros((len(xy), 1, 2))], axis=1)
    n = n.copy()
    for s in rows:
        i, p = idx[s, :n[s]], xy[s, :n[s]]
        sel = i != centres[s]
        m = 1 + int(sel.sum())
        idx[s, :m] = np.concatenate([[centres[s]], i[sel]])
        xy[s, :m] = np.concatenate([[[0.0, 0.0]], p[sel]])
        idx[s, m:] = -1
        xy[s, m:] = 0.0
        n[s] = m
    return idx, xy, n


def _blocks(counts: np.ndarray, slots: int = BLOCK_SLOTS):
    """Blocks of rows (each ``[B]`` int64) of similar ``counts`` (most first), ``B * max(count) <=
    slots`` (at least one row): every block's padded arrays are small, and padding is little."""
    order = np.argsort(-counts, kind="stable")
    i = 0
    while i < len(order):
        j = i + max(1, slots // max(int(counts[order[i]]), 1))
        yield order[i:j]
        i = j


def _padded(starts, cols, rows):
    """Padded candidates ``[B, W]`` of CSR ``rows`` (padding repeats a valid entry) and their counts."""
    count = starts[rows + 1] - starts[rows]
    slot = np.arange(int(count.max(initial=1)))
    pos = starts[rows][:, None] + np.minimum(slot[None, :], np.maximum(count[:, None] - 1, 0))
    return cols[np.minimum(pos, len(cols) - 1)] if len(cols) else np.zeros(pos.shape, np.int64), count


def neighbourhoods(unit_vectors: np.ndarray, centres: np.ndarray, r_max: float):
    """For each centre index, the catalog indices within tangent distance ``r_max`` and their
    tangent coordinates, sorted by distance (ties by catalog index; the centre first). Returns lists
    (``[n_i] int64`` and ``[n_i, 2] float64``; host, float64), as :func:`build_database` sees them."""
    uv = np.asarray(unit_vectors, dtype=np.float64)
    centres = np.asarray(centres, dtype=np.int64).reshape(-1)
    starts, cols = _candidates_of(uv, centres, _query_chord(r_max))
    e1s, e2s = tangent_basis(uv[centres])
    out_idx, out_xy = [None] * len(centres), [None] * len(centres)
    for rows in _blocks(starts[1:] - starts[:-1]):
        cand, count = _padded(starts, cols, rows)
        idx, xy, n = _sorted_block(uv, centres[rows], e1s[rows], e2s[rows], cand, count, r_max)
        for j, s in enumerate(rows):
            out_idx[s], out_xy[s] = idx[j, :n[j]].copy(), xy[j, :n[j]].copy()
    return out_idx, out_xy


def field_lists(unit_vectors: np.ndarray, r_max: float):
    """``(G, field_index [6*G*G, F])``: per cube-map sky cell, the catalog indices (ascending, -1
    padded to the longest list ``F``) within ``FIELD_MARGIN * atan(r_max)`` of some direction in it.
    ``G`` makes a cell's side about ``1 / FIELD_CELLS_PER_RADIUS`` of that radius (host, float64)."""
    rho = FIELD_MARGIN * np.arctan(r_max)
    cells = int(np.clip(np.ceil(FIELD_CELLS_PER_RADIUS * (np.pi / 2) / rho), 1, 256))
    centres, radii = sky_cell_centres(cells)
    tree = cKDTree(unit_vectors)
    reach = np.minimum(rho + radii + 1e-6, np.pi)  # 1e-6 rad: float32 rounding of the device's cell
    # the ball query itself (not a pair query) decides membership: no later test filters these lists
    hits = tree.query_ball_point(centres, 2.0 * np.sin(reach / 2.0), return_sorted=True)
    counts = np.fromiter(map(len, hits), dtype=np.int64, count=len(hits))
    flat = np.fromiter(chain.from_iterable(hits), dtype=np.int64, count=int(counts.sum()))
    width = max(1, int(counts.max(initial=0)))
    out = np.full((len(hits), width), -1, dtype=np.int64)
    slot = np.arange(width)
    out[slot[None, :] < counts[:, None]] = flat
    return cells, out


def _standardise_block(rows, idx, xy, n, mags, top, nbr_table, nbr_index, features, feature_valid,
                       c1_dist, near, near_ok):
    """Frame, feature and X-sorted neighbour table of guide stars ``rows [B]`` from their sorted
    neighbourhoods (:func:`_sorted_block`: ``idx [B, N]``, ``xy [B, N, 2]``, counts ``n [B]``),
    written into the full arrays of :func:`build_database` at ``rows``."""
    b, w = idx.shape
    if w < max(top, 4):  # room for the first four and the ``top`` nearest even in tiny neighbourhoods
        extra = max(top, 4) - w
        idx = np.pad(idx, ((0, 0), (0, extra)), constant_values=-1)
        xy = np.pad(xy, ((0, 0), (0, extra), (0, 0)))
    live = np.arange(idx.shape[1]) < n[:, None]
    h1 = np.hypot(xy[:, 1, 0], xy[:, 1, 1])
    framed = (n >= 2) & (h1 > MIN_EDGE_RAD)
    c1 = np.where(framed, h1, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        std = standardise(xy, xy[:, :1], xy[:, 1:2])
    if not framed.all():  # unframed rows keep raw tangent coordinates
        std = np.where(framed[:, None, None], std, xy)
    c1_dist[rows] = c1
    ok = c1 > MIN_EDGE_RAD
    fr = np.nonzero((n >= 4) & ok)[0]
    f = double_triangle(std[fr, 0], std[fr, 1], std[fr, 2], std[fr, 3], np)
    features[rows[fr]] = f
    feature_valid[rows[fr]] = np.all(np.isfinite(f), axis=1)
    near_live = live[:, :top] & ok[:, None]
    near[rows] = np.where(near_live[..., None], std[:, :top], 0.0)
    near_ok[rows] = near_live

    key = np.where(live, std[..., 0], np.inf)
    flat = _row_order(key, idx, n)[:, :w]
    live = live[:, :w]
    si = np.take(idx, flat)
    tab = np.empty((b, w, 3), dtype=np.float32)
    tab[..., :2] = np.where(live[..., None], np.take(std.reshape(-1, 2), flat, axis=0), _PAD_XY)
    tab[..., 2] = np.where(live, np.take(mags, si), np.inf)
    nbr_table[rows, :w] = tab
    nbr_table[rows, w:] = (PAD_X, 0.0, np.inf)
    nbr_index[rows, :w] = np.where(live, si, -1)
    nbr_index[rows, w:] = -1


def _skip_table(near, near_ok, patterns):
    """Improved mode's skip table from the standardised nearest neighbours of every guide star, ``near
    [K, T, 2] float64`` (valid where ``near_ok [K, T]``): ``(features [S*K, 12] float32, valid [S*K],
    edge-length sums [S*K] float64 (invalid: INVALID_SUM), aux [S*K, 2] float32)``, row ``p*K + k`` for
    pattern ``p`` of :func:`skip_patterns`. One pattern at a time: the float64 temporaries stay
    ``[K, 12]`` whatever ``S``."""
    k, s = len(near), len(patterns)
    features = np.empty((s * k, 12), dtype=np.float32)
    valid = np.empty(s * k, dtype=bool)
    sums = np.full(s * k, INVALID_SUM, dtype=np.float64)
    aux = np.empty((s * k, 2), dtype=np.float32)
    for p, (a, b, c) in enumerate(patterns):
        pa, pb, pc = near[:, a], near[:, b], near[:, c]
        f = double_triangle(np.zeros_like(pa), pa, pb, pc, np, reduce_dot=True)
        ok = near_ok[:, c] & (np.hypot(pa[:, 0], pa[:, 1]) > MIN_EDGE_RAD)
        ok &= np.all(np.isfinite(f), axis=-1)
        f = np.where(ok[:, None], f, 0.0)
        rows = slice(p * k, (p + 1) * k)
        features[rows] = f
        valid[rows] = ok
        sums[rows][ok] = f[ok][:, EDGE_COLUMNS].sum(axis=1)
        aux[rows] = np.where(ok[:, None], pa, np.array([1.0, 0.0]))
    return features, valid, sums, aux


def _device(a: np.ndarray) -> jax.Array:
    """Host array -> device array of the same dtype (a plain transfer: no conversion to compile)."""
    return jax.device_put(np.ascontiguousarray(a))


def build_database(cat: Catalog, fov_deg: float, capacity: int | None = None,
                   skip_ranks: int = 4) -> GuideDatabase:
    """Build the guide database of ``cat`` for a square FOV of ``fov_deg`` degrees.

    ``capacity`` (neighbours per star, the star itself included) defaults to the largest
    neighbourhood measured; a smaller value raises rather than truncating. ``skip_ranks``: the
    neighbour ranks improved mode's skip table draws its views from (:func:`skip_patterns`).
    """
    patterns = skip_patterns(skip_ranks)
    fov_deg = float(fov_deg)
    if not np.isfinite(fov_deg) or not 0.0 < fov_deg < 120.0:
        raise ValueError(f"fov_deg must be in (0, 120) degrees, got {fov_deg}")
    r_max = fov_radius_tan(fov_deg)
    k = len(cat)
    uv = np.asarray(cat.unit_vectors, dtype=np.float64)
    mags = np.asarray(cat.magnitudes).astype(np.float32)
    starts, cols = _candidates_all(uv, _query_chord(r_max))
    cand_counts = starts[1:] - starts[:-1]
    e1s, e2s = tangent_basis(uv)
    # written block by block at the candidates' width (never less than the kept neighbourhoods), cut
    # to ``capacity`` at the end: no float64 [K, M] intermediate
    width = max(int(cand_counts.max(initial=1)), capacity or 0)
    nbr_table = np.empty((k, width, 3), dtype=np.float32)
    nbr_index = np.empty((k, width), dtype=np.int32)
    counts = np.zeros(k, dtype=np.int64)
    features = np.zeros((k, 12), dtype=np.float64)
    feature_valid = np.zeros(k, dtype=bool)
    c1_dist = np.ones(k, dtype=np.float64)
    top = max(c for _, _, c in patterns) + 1
    near = np.zeros((k, top, 2), dtype=np.float64)  # standardised, by distance: the star, C1, C2, ...
    near_ok = np.zeros((k, top), dtype=bool)
    for rows in _blocks(cand_counts):
        cand, count = _padded(starts, cols, rows)
        idx, xy, n = _sorted_block(uv, rows, e1s[rows], e2s[rows], cand, count, r_max)
        _standardise_block(rows, idx, xy, n, mags, top, nbr_table, nbr_index, features, feature_valid,
                           c1_dist, near, near_ok)
        counts[rows] = n
    m_needed = int(counts.max())
    if capacity is None:
        capacity = m_needed
    elif capacity < m_needed:
        raise ValueError(
            f"capacity={capacity} is too small: a neighbourhood at {fov_deg} deg holds {m_needed} "
            f"stars (guide star id {int(cat.ids[int(np.argmax(counts))])}); use capacity >= {m_needed}"
        )
    nbr_table, nbr_index = nbr_table[:, :capacity], nbr_index[:, :capacity]

    sums = np.full((2, k), INVALID_SUM, dtype=np.float64)
    sums[0, feature_valid] = features[feature_valid][:, EDGE_COLUMNS].sum(axis=1)
    tri1_edges = [c for c in TRIANGLE1_COLUMNS if c in EDGE_COLUMNS]
    sums[1, feature_valid] = features[feature_valid][:, tri1_edges].sum(axis=1)
    sum_order = np.stack([np.argsort(sums[t], kind="stable") for t in range(2)])
    sum_sorted = np.take_along_axis(sums, sum_order, axis=1)
    skip_features, skip_valid, skip_sums, skip_aux = _skip_table(near, near_ok, patterns)
    skip_order = np.argsort(skip_sums, kind="stable")
    by_sum = np.where(feature_valid[:, None], features, np.inf)[sum_order[0]].T
    skip_by_sum = np.where(skip_valid[:, None], skip_features, np.float32(np.inf))[skip_order].T

    field_cells, field_index = field_lists(uv, r_max)
    put = _device
    return GuideDatabase(
        ids=put(cat.ids.astype(np.int32)),
        magnitudes=put(mags),
        unit_vectors=put(uv.astype(np.float32)),
        features=put(features.astype(np.float32)),
        feature_valid=put(feature_valid),
        sum_sorted=put(sum_sorted.astype(np.float32)),
        sum_order=put(sum_order.astype(np.int32)),
        nbr_table=put(nbr_table),
        nbr_index=put(nbr_index),
        c1_dist_rad=put(c1_dist.astype(np.float32)),
        skip_features=put(skip_features),
        skip_valid=put(skip_valid),
        skip_sum_sorted=put(skip_sums[skip_order].astype(np.float32)),
        skip_sum_order=put(skip_order.astype(np.int32)),
        skip_aux_xy=put(skip_aux),
        features_by_sum=put(by_sum.astype(np.float32)),
        skip_features_by_sum=put(skip_by_sum),
        field_index=put(field_index.astype(np.int32)),
        fov_deg=fov_deg,
        r_max=float(r_max),
        capacity=int(capacity),
        catalog_name=cat.name,
        field_cells=int(field_cells),
    )
