"""Batched star-map simulators, jit-compiled and keyed (same key -> same maps).

Protocols (docs/ALGORITHM.md §5):
- ``paper`` (Section 5.2): centre on a uniformly drawn guide star; the map is every guide star
  within ``r_max`` of it on its tangent plane; scale by U(1, 5); drop ``phi`` random stars; add
  ``sigma`` false stars uniform in the circle of radius ``r_max``; rotate by U(0, 2 pi); shuffle.
  Coordinates are dimensionless tangent-plane units times the scale, right-handed (parity
  ``"physical"``).
- ``sensor`` (realistic): boresight uniform on the sphere, roll uniform; an ideal pinhole camera of
  horizontal field ``fov_deg`` on a ``width_px`` x ``height_px`` pixel grid (square by default), the
  optical axis at the frame centre; pixel coordinates from the top-left corner, x to the right, y
  growing downwards, looking out along the boresight: a physical camera image (parity
  ``"physical"``, docs/ALGORITHM.md §3.1), not its mirror image; the frame spans ``[0, W) x [0, H)`` with
  the optical axis at ``(W/2, H/2)`` (the maps' ``camera`` says so); Gaussian centroid noise
  ``noise_px``; stars closer than ``merge_px`` merged into the brighter (flux-weighted centroid, the
  brighter id; chains followed, so a star's flux always ends in a kept blob); ``phi`` missing stars;
  ``sigma`` false stars uniform in the frame.
- ``camera`` (camera-realistic, :mod:`mvdt_jax.camera_sim`): a deep SKY catalog seen through a
  :class:`~mvdt_jax.Camera` and :class:`~mvdt_jax.camera_sim.Detector` (soft detection limit, magnitude
  and colour scatter, flux-
  dependent centroid noise, radial distortion, false detections as a rate, chained merging, the
  brightest ``max_detections`` kept), labelled with the guide database's ids; same frame conventions
  as ``sensor``. ``sigma``/``phi`` must be 0 (the detector sets false and missing stars).

Every map is padded to ``n_max`` points, valid points first in random order; a map with more than
``n_max`` points raises instead of being truncated.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .camera import Camera
from .database import GuideDatabase
from .geometry import tangent_basis
from .star_maps import StarMaps, as_key, check_count

PROTOCOLS = ("paper", "sensor", "camera")


def _shuffle_compact(key, xy, valid, truth, n_max):
    """Valid points first in random order, padding after; truncate to ``n_max`` (flag overflow)."""
    u = jax.random.uniform(key, valid.shape)
    order = jnp.argsort(jnp.where(valid, u, 2.0 + u))[:n_max]
    overflow = jnp.sum(valid) > n_max
    v = valid[order]
    return jnp.where(v[:, None], xy[order], 0.0), v, jnp.where(v, truth[order], -1), overflow


def _drop(key, ok, phi):
    """Mask that drops ``phi`` uniformly chosen points among ``ok``."""
    score = jnp.where(ok, jax.random.uniform(key, ok.shape), 2.0)
    rank = jnp.argsort(jnp.argsort(score))
    return ok & (rank >= phi)


def _paper_one(key, db: GuideDatabase, sigma, phi, n_max: int, n_false_slots: int):
    key_centre, key_scale, key_rot, key_drop, key_false_r, key_false_t, key_order = jax.random.split(key, 7)
    k = db.ids.shape[0]
    centre = jax.random.randint(key_centre, (), 0, k)
    idx = db.nbr_index[centre]
    ok = idx >= 0
    pts = jnp.where(ok[:, None], db.nbr_xy[centre], 0.0) * db.c1_dist_rad[centre]  # tangent units
    truth = jnp.where(ok, db.ids[jnp.maximum(idx, 0)], -1)
    keep = _drop(key_drop, ok, phi)

    slots = jnp.arange(n_false_slots)
    r = db.r_max * jnp.sqrt(jax.random.uniform(key_false_r, (n_false_slots,)))
    t = 2.0 * jnp.pi * jax.random.uniform(key_false_t, (n_false_slots,))
    fxy = jnp.stack([r * jnp.cos(t), r * jnp.sin(t)], axis=-1)

    xy = jnp.concatenate([pts, fxy])
    valid = jnp.concatenate([keep, slots < sigma])
    truth = jnp.concatenate([truth, jnp.full((n_false_slots,), -1, truth.dtype)])

    scale = jax.random.uniform(key_scale, (), minval=1.0, maxval=5.0)
    angle = jax.random.uniform(key_rot, (), maxval=2.0 * jnp.pi)
    c, s = jnp.cos(angle), jnp.sin(angle)
    rot = jnp.array([[c, -s], [s, c]])
    xy = scale * (xy @ rot.T)
    xy, valid, truth, overflow = _shuffle_compact(key_order, xy, valid, truth, n_max)
    info = {"centre_id": db.ids[centre], "scale": scale, "rotation_rad": angle}
    return xy, valid, truth, overflow, info


def merge_into_brighter(pos, mag, ok, merge_px: float):
    """Blends of a frame's stars, brightest first: ``pos [C, 2]`` px, ``mag [C]`` (ascending: slot order is
    brightness order), ``ok [C]``. A star with a brighter star within ``merge_px`` is absorbed by the first
    such, and chains are followed to their end (C within ``merge_px`` of B and B of A: C's flux goes to
    A's blob, since B is absorbed too). Returns the blobs' flux-weighted centroids ``[C, 2]`` (in the
    slot of the blob's brightest star) and which slots hold a blob ``[C]``."""
    n = pos.shape[0]
    d2 = jnp.sum((pos[:, None] - pos[None]) ** 2, axis=-1)
    slot = jnp.arange(n)
    brighter_close = (d2 < merge_px**2) & ok[:, None] & ok[None, :] & (slot[None, :] < slot[:, None])
    absorbed = jnp.any(brighter_close, axis=1)
    parent = jnp.where(absorbed, jnp.argmax(brighter_close, axis=1), slot)
    # pointer jumping: parents point to lower slots only, so ceil(log2 n) rounds reach every root
    for _ in range(max(1, math.ceil(math.log2(max(n, 2))))):
        parent = parent[parent]
    flux = jnp.where(ok, 10.0 ** (-0.4 * mag), 0.0)
    member = (parent[None, :] == slot[:, None]) & ok[None, :]  # [blob, star]
    w = jnp.where(member, flux[None, :], 0.0)
    merged = (w @ pos) / jnp.maximum(w.sum(axis=1), 1e-30)[:, None]
    return merged, ok & ~absorbed


def _sensor_one(key, db: GuideDatabase, sigma, phi, n_max: int, n_false_slots: int, n_cand: int,
                width_px: int, height_px: int, noise_px: float, merge_px: float):
    key_bore, key_roll, key_noise, key_drop, key_false, key_order = jax.random.split(key, 6)
    b = jax.random.normal(key_bore, (3,))
    b = b / jnp.linalg.norm(b)
    roll = jax.random.uniform(key_roll, (), maxval=2.0 * jnp.pi)
    e1, e2 = tangent_basis(b, jnp)
    cr, sr = jnp.cos(roll), jnp.sin(roll)
    ex, ey = cr * e1 + sr * e2, -sr * e1 + cr * e2
    uv = db.unit_vectors
    z = uv @ b
    zs = jnp.where(z > 0, z, 1.0)
    f_px = (width_px / 2.0) / jnp.tan(jnp.deg2rad(db.fov_deg) / 2.0)
    # camera X = ex (columns), Y = ey (rows, downwards), Z = b: a right-handed frame, so the image is
    # the sky as a real camera records it (e1/e2 are east/north: north up puts east on the left). The
    # frame is drawn in (x, height above the bottom edge) and turned into rows at the end: the same
    # draws as the mirrored frames the committed sensor results were made with, mirrored back
    x = width_px / 2.0 + f_px * (uv @ ex) / zs
    up = height_px / 2.0 - f_px * (uv @ ey) / zs
    inframe = (z > 0) & (x >= 0) & (x < width_px) & (up >= 0) & (up < height_px)
    vals, ci = jax.lax.top_k(jnp.where(inframe, -db.magnitudes, -jnp.inf), n_cand)  # brightest first
    cok = jnp.isfinite(vals)
    overflow = jnp.sum(inframe) > n_cand
    pos = jnp.stack([x[ci], up[ci]], axis=-1)
    mag = db.magnitudes[ci]

    merged, keep = merge_into_brighter(pos, mag, cok, merge_px)
    merged = merged + noise_px * jax.random.normal(key_noise, merged.shape)
    keep = _drop(key_drop, keep, phi)
    truth = jnp.where(keep, db.ids[ci], -1)

    fxy = jax.random.uniform(key_false, (n_false_slots, 2)) * jnp.array([width_px, height_px], jnp.float32)
    xy = jnp.concatenate([merged, fxy])
    xy = jnp.stack([xy[:, 0], height_px - xy[:, 1]], axis=-1)  # height above the bottom -> image row
    valid = jnp.concatenate([keep, jnp.arange(n_false_slots) < sigma])
    truth = jnp.concatenate([truth, jnp.full((n_false_slots,), -1, truth.dtype)])
    xy, valid, truth, overflow2 = _shuffle_compact(key_order, xy, valid, truth, n_max)
    info = {"boresight": b, "roll_rad": roll, "f_px": f_px}
    return xy, valid, truth, overflow | overflow2, info


@partial(jax.jit, static_argnames=("protocol", "n_max", "n_false_slots", "n_cand", "width_px",
                                   "height_px", "noise_px", "merge_px"))
def _simulate_batch(keys, db, sigma, phi, *, protocol, n_max, n_false_slots, n_cand, width_px,
                    height_px, noise_px, merge_px):
    if protocol == "paper":
        fn = partial(_paper_one, db=db, n_max=n_max, n_false_slots=n_false_slots)
    else:
        fn = partial(_sensor_one, db=db, n_max=n_max, n_false_slots=n_false_slots, n_cand=n_cand,
                     width_px=width_px, height_px=height_px, noise_px=noise_px, merge_px=merge_px)
    return jax.vmap(lambda k: fn(k, sigma=sigma, phi=phi))(keys)


def simulate(db: GuideDatabase, key, n_maps: int = 1024, protocol: str = "paper", sigma: int = 0,
             phi: int = 0, n_max: int | None = None, *, width_px: int = 1024, height_px: int | None = None,
             noise_px: float = 0.5, merge_px: float = 2.0, n_candidates: int | None = None,
             camera=None, detector=None, sky=None) -> StarMaps:
    """Simulate ``n_maps`` star maps of ``db``'s FOV.

    Args:
        db: guide database (its catalog and ``fov_deg`` define the sky and the field).
        key: a ``jax.random`` key or an int seed; map ``b`` uses ``split(key, n_maps)[b]``.
        protocol: ``"paper"`` or ``"sensor"``; sigma: false stars per map; phi: missing stars per map.
        n_max: static point capacity (default: database capacity + sigma). Keep it fixed across a
            sweep so that :func:`mvdt_jax.identify` compiles once.
        width_px, height_px, noise_px, merge_px, n_candidates: sensor protocol only (``fov_deg`` of
            ``db`` spans the width; ``height_px`` defaults to ``width_px``, and must not exceed it: the
            database covers a square field; ``n_candidates``: how many catalog stars a frame may hold
            before merging; default capacity + 16).
        camera, detector, sky: camera protocol only: a :class:`~mvdt_jax.Camera` with a
            :class:`~mvdt_jax.camera_sim.Detector` (or a preset name of
            :func:`~mvdt_jax.camera_sim.camera_presets`) and the sky :class:`~mvdt_jax.catalog.Catalog`
            it sees; there ``n_max`` defaults to ``detector.max_detections`` and ``n_candidates`` is
            the number of sky stars a frame may hold (default: the most any frame can hold).
    Returns:
        :class:`StarMaps` with ``xy [B, n_max, 2]``, ``valid [B, n_max]``, ``truth [B, n_max]``.
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; allowed: {', '.join(PROTOCOLS)}")
    n_maps = check_count("n_maps", n_maps)
    if n_maps == 0:
        raise ValueError("n_maps must be >= 1")
    sigma = check_count("sigma", sigma)
    phi = check_count("phi", phi)
    if protocol == "camera":
        if sigma or phi:
            raise ValueError("protocol='camera' takes its false and missing stars from the camera model "
                             "(false_rate, detect_mag50): sigma and phi must be 0")
        from .camera_sim import simulate_camera

        return simulate_camera(db, key, n_maps, camera=camera, detector=detector, sky=sky, n_max=n_max,
                               n_sky_cand=n_candidates)
    if camera is not None or detector is not None or sky is not None:
        raise ValueError(f"camera, detector and sky are for protocol='camera' only, not {protocol!r}")
    if n_max is None:
        n_max = db.capacity + sigma
    n_max = check_count("n_max", n_max)
    if n_max < 1:
        raise ValueError("n_max must be >= 1")
    if protocol == "sensor":
        if not (isinstance(width_px, int | np.integer) and width_px > 0):
            raise ValueError(f"width_px must be a positive integer, got {width_px!r}")
        if height_px is None:
            height_px = width_px
        if not (isinstance(height_px, int | np.integer) and 0 < height_px <= width_px):
            raise ValueError(f"height_px must be a positive integer <= width_px={width_px}, "
                             f"got {height_px!r}")
        if not (np.isfinite(noise_px) and noise_px >= 0 and np.isfinite(merge_px) and merge_px >= 0):
            raise ValueError("noise_px and merge_px must be finite and >= 0")
    n_cand = int(n_candidates) if n_candidates is not None else min(db.n_stars, db.capacity + 16)
    keys = jax.random.split(as_key(key), n_maps)
    xy, valid, truth, overflow, info = _simulate_batch(
        keys, db, jnp.int32(sigma), jnp.int32(phi), protocol=protocol, n_max=n_max,
        n_false_slots=n_max, n_cand=n_cand, width_px=int(width_px),
        height_px=int(width_px if height_px is None else height_px), noise_px=float(noise_px),
        merge_px=float(merge_px),
    )
    if bool(jnp.any(overflow)):
        raise ValueError(
            f"{int(jnp.sum(overflow))} of {n_maps} simulated maps hold more points than n_max={n_max} "
            f"(or a sensor frame more than n_candidates={n_cand} catalog stars): raise n_max / n_candidates"
        )
    if protocol == "paper":  # each map's scale is its focal length (map units per tangent-plane unit)
        camera = Camera(focal_px=np.asarray(info["scale"], np.float64))
    else:  # the optical axis at the frame centre, in the simulator's corner-based coordinates
        h = int(width_px if height_px is None else height_px)
        camera = Camera(width_px=int(width_px), height_px=h, fov_deg=float(db.fov_deg),
                        centre_px=(width_px / 2.0, h / 2.0))
    return StarMaps(xy=xy, valid=valid, truth=truth, camera=camera, info=info)
