"""Guide database (paper Sections 4.1 and 4.4), built on the host in float64, stored as float32.

For every guide star ``k`` (``K`` stars): all catalog stars whose tangent-plane distance about ``k``
is ``<= r_max`` are its neighbourhood, sorted by distance (``k`` itself first, at distance 0). The
standardised frame has its origin at ``k``, X along ``k -> C1`` (nearest neighbour), Y the
counter-clockwise normal and unit length ``|k C1|``. The double-triangle feature ``H_k`` is view 1
of that neighbourhood (see :mod:`mvdt_jax.features`). Stars with fewer than three neighbours get no
feature (``feature_valid`` False).
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from .catalog import Catalog
from .features import EDGE_COLUMNS, TRIANGLE1_COLUMNS, double_triangle_np, double_triangle_np_batch
from .geometry import fov_radius_tan, gnomonic, sky_cell_centres, standardise, tangent_basis

# Edge-length sums of invalid features sort last: finite so that differences never give inf - inf.
INVALID_SUM = np.float32(1e30)
MIN_EDGE_RAD = 1e-9  # a C1 closer than this (a duplicate star) gives no frame
FIELD_MARGIN = 1.1  # field lists reach this times the FOV's half-diagonal angle beyond any direction
FIELD_CELLS_PER_RADIUS = 4.0  # a cell's side is about the field radius / this
PAD_X = np.float32(1e30)  # standardised X of neighbour padding: sorts after every real neighbour
# Improved mode's one-missing-neighbour views: the neighbour ranks (1 = nearest) that an observed
# view (its three nearest) shows when catalog neighbour 1, 2 or 3 is absent from the map (outside
# the frame, too faint, dropped). Row p*K + k of the skip table is pattern p of guide star k.
SKIP_PATTERNS = ((2, 3, 4), (1, 3, 4), (1, 2, 4))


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


def neighbourhoods(unit_vectors: np.ndarray, centres: np.ndarray, r_max: float):
    """For each centre index, the catalog indices within tangent distance ``r_max`` and their
    tangent coordinates, sorted by distance (host, float64). Returns lists."""
    tree = cKDTree(unit_vectors)
    theta = np.arctan(r_max)
    chord = 2.0 * np.sin(theta / 2.0) * (1.0 + 1e-9) + 1e-12
    hits = tree.query_ball_point(unit_vectors[centres], chord)
    e1s, e2s = tangent_basis(unit_vectors[centres])
    out_idx, out_xy = [], []
    for n, c in enumerate(centres):
        idx = np.asarray(hits[n], dtype=np.int64)
        xy, z = gnomonic(unit_vectors[idx], unit_vectors[c], e1s[n], e2s[n])
        r = np.hypot(xy[:, 0], xy[:, 1])
        keep = (z > 0) & (r <= r_max)
        idx, xy, r = idx[keep], xy[keep], r[keep]
        # ties broken by catalog index so that the order is reproducible
        order = np.lexsort((idx, r))
        idx, xy = idx[order], xy[order]
        if idx.size == 0 or idx[0] != c:  # the centre always comes first
            sel = idx != c
            idx = np.concatenate([[c], idx[sel]])
            xy = np.concatenate([[[0.0, 0.0]], xy[sel]])
        out_idx.append(idx)
        out_xy.append(xy)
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
    hits = [np.sort(np.asarray(h, dtype=np.int64))
            for h in tree.query_ball_point(centres, 2.0 * np.sin(reach / 2.0))]
    width = max(1, max(len(h) for h in hits))
    out = np.full((len(hits), width), -1, dtype=np.int64)
    for i, h in enumerate(hits):
        out[i, :len(h)] = h
    return cells, out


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
    nbr_idx, nbr_tan = neighbourhoods(uv, np.arange(k), r_max)
    counts = np.array([len(i) for i in nbr_idx])
    m_needed = int(counts.max())
    if capacity is None:
        capacity = m_needed
    elif capacity < m_needed:
        raise ValueError(
            f"capacity={capacity} is too small: a neighbourhood at {fov_deg} deg holds {m_needed} "
            f"stars (guide star id {int(cat.ids[int(np.argmax(counts))])}); use capacity >= {m_needed}"
        )

    nbr_xy = np.zeros((k, capacity, 2), dtype=np.float64)
    nbr_xy[:, :, 0] = PAD_X
    nbr_index = np.full((k, capacity), -1, dtype=np.int64)
    features = np.zeros((k, 12), dtype=np.float64)
    feature_valid = np.zeros(k, dtype=bool)
    c1_dist = np.ones(k, dtype=np.float64)
    n_skip = len(patterns)
    top = max(c for _, _, c in patterns) + 1
    near = np.zeros((k, top, 2), dtype=np.float64)  # standardised, by distance: the star, C1, C2, ...
    near_ok = np.zeros((k, top), dtype=bool)
    for s in range(k):
        idx, xy = nbr_idx[s], nbr_tan[s]
        n = len(idx)
        if n >= 2 and np.hypot(*xy[1]) > MIN_EDGE_RAD:
            c1_dist[s] = np.hypot(*xy[1])
            std = standardise(xy, xy[0], xy[1])
        else:  # no frame: keep raw tangent coordinates (used only by the paper simulator)
            std = xy
        if n >= 4 and c1_dist[s] > MIN_EDGE_RAD:
            features[s] = double_triangle_np(std[0], std[1], std[2], std[3])
            feature_valid[s] = np.all(np.isfinite(features[s]))
        if c1_dist[s] > MIN_EDGE_RAD:
            near[s, :min(n, top)] = std[:top]
            near_ok[s, :min(n, top)] = True
        by_x = np.lexsort((idx, std[:, 0]))
        nbr_xy[s, :n] = std[by_x]
        nbr_index[s, :n] = idx[by_x]

    sums = np.full((2, k), INVALID_SUM, dtype=np.float64)
    sums[0, feature_valid] = features[feature_valid][:, EDGE_COLUMNS].sum(axis=1)
    tri1_edges = [c for c in TRIANGLE1_COLUMNS if c in EDGE_COLUMNS]
    sums[1, feature_valid] = features[feature_valid][:, tri1_edges].sum(axis=1)
    sum_order = np.stack([np.argsort(sums[t], kind="stable") for t in range(2)])
    sum_sorted = np.take_along_axis(sums, sum_order, axis=1)
    pat = np.array(patterns)  # [S, 3] neighbour ranks
    pa, pb, pc = (near[:, pat[:, j]].transpose(1, 0, 2) for j in range(3))  # [S, K, 2]
    skip_features = double_triangle_np_batch(np.zeros_like(pa), pa, pb, pc)
    skip_valid = near_ok[:, pat[:, 2]].T & (np.hypot(pa[..., 0], pa[..., 1]) > MIN_EDGE_RAD)
    skip_valid &= np.all(np.isfinite(skip_features), axis=-1)
    skip_features = np.where(skip_valid[..., None], skip_features, 0.0).reshape(n_skip * k, 12)
    skip_aux = np.where(skip_valid[..., None], pa, np.array([1.0, 0.0])).reshape(n_skip * k, 2)
    skip_valid = skip_valid.reshape(-1)
    skip_sums = np.full(n_skip * k, INVALID_SUM, dtype=np.float64)
    skip_sums[skip_valid] = skip_features[skip_valid][:, EDGE_COLUMNS].sum(axis=1)
    skip_order = np.argsort(skip_sums, kind="stable")
    by_sum = np.where(feature_valid[:, None], features, np.inf)[sum_order[0]].T
    skip_by_sum = np.where(skip_valid[:, None], skip_features, np.inf)[skip_order].T

    field_cells, field_index = field_lists(uv, r_max)
    nbr_mag = np.where(nbr_index >= 0, cat.magnitudes[np.maximum(nbr_index, 0)], np.inf)
    return GuideDatabase(
        ids=jnp.asarray(cat.ids.astype(np.int32)),
        magnitudes=jnp.asarray(cat.magnitudes.astype(np.float32)),
        unit_vectors=jnp.asarray(uv.astype(np.float32)),
        features=jnp.asarray(features.astype(np.float32)),
        feature_valid=jnp.asarray(feature_valid),
        sum_sorted=jnp.asarray(sum_sorted.astype(np.float32)),
        sum_order=jnp.asarray(sum_order.astype(np.int32)),
        nbr_table=jnp.asarray(np.concatenate([nbr_xy, nbr_mag[..., None]], axis=-1).astype(np.float32)),
        nbr_index=jnp.asarray(nbr_index.astype(np.int32)),
        c1_dist_rad=jnp.asarray(c1_dist.astype(np.float32)),
        skip_features=jnp.asarray(skip_features.astype(np.float32)),
        skip_valid=jnp.asarray(skip_valid),
        skip_sum_sorted=jnp.asarray(skip_sums[skip_order].astype(np.float32)),
        skip_sum_order=jnp.asarray(skip_order.astype(np.int32)),
        skip_aux_xy=jnp.asarray(skip_aux.astype(np.float32)),
        features_by_sum=jnp.asarray(by_sum.astype(np.float32)),
        skip_features_by_sum=jnp.asarray(skip_by_sum.astype(np.float32)),
        field_index=jnp.asarray(field_index.astype(np.int32)),
        fov_deg=fov_deg,
        r_max=float(r_max),
        capacity=int(capacity),
        catalog_name=cat.name,
        field_cells=int(field_cells),
    )
