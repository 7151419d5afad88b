"""Projection and frames: unit vectors, tangent bases, gnomonic projection, rotations.

Conventions (docs/ALGORITHM.md, "Notation" and §3):
- unit vectors are ``[..., 3]`` in the ICRS/J2000 equatorial frame;
- the tangent basis about a centre ``c`` is ``(e1, e2, c)``, right-handed, with ``e1`` pointing east
  (increasing RA) and ``e2`` north; at the poles ``e1`` falls back to the +x direction;
- gnomonic (tangent-plane) coordinates of ``v`` about ``c`` are ``(v.e1, v.e2) / (v.c)``, dimensionless
  (radians near the centre); only defined for ``v.c > 0``.

Host-side functions here use NumPy (float64); the ``*_jnp`` variants are for jitted kernels;
:func:`tangent_basis` serves both (its ``xp`` argument).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def radec_to_unit(ra_deg, dec_deg) -> np.ndarray:
    """RA/Dec in degrees ``[...]`` -> unit vectors ``[..., 3]`` (paper eq. 1)."""
    ra = np.deg2rad(np.asarray(ra_deg, dtype=np.float64))
    dec = np.deg2rad(np.asarray(dec_deg, dtype=np.float64))
    return np.stack([np.cos(ra) * np.cos(dec), np.sin(ra) * np.cos(dec), np.sin(dec)], axis=-1)


def unit_to_radec(v) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors ``[..., 3]`` -> (ra_deg in [0, 360), dec_deg)."""
    v = np.asarray(v, dtype=np.float64)
    v = v / np.linalg.norm(v, axis=-1, keepdims=True)
    ra = np.rad2deg(np.arctan2(v[..., 1], v[..., 0])) % 360.0
    dec = np.rad2deg(np.arcsin(np.clip(v[..., 2], -1.0, 1.0)))
    return ra, dec


POLAR_TOL = 1e-12  # |z x c| below which c is a pole: east falls back to +x


def tangent_basis(c, xp=np, *, zero_guard: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """East/north basis ``(e1, e2)`` ``[..., 3]`` of the tangent plane at unit vector(s) ``c [..., 3]``.

    The one definition for host and device: ``xp=np`` (default) works in float64 on NumPy arrays;
    ``xp=jax.numpy`` runs the same operations in ``c``'s dtype inside jitted kernels (simulators,
    attitude fit; there ``c`` is one vector ``[3]``, vmapped by the callers). ``zero_guard``: divide
    as ``where(d != 0, a / d, 0)`` (the attitude fit's form): the same values, as no divisor here is
    0, but another XLA graph, whose fused float32 arithmetic rounds differently; kept so that the
    attitudes stay bit-identical to what they have always been."""
    if xp is np:
        c = np.asarray(c, dtype=np.float64)
    one = c.ndim == 1  # one vector: scalar norms and a dot product, as the kernels have always traced

    def norm(v, keepdims=not one):
        return xp.linalg.norm(v, axis=-1, keepdims=keepdims)

    def div(a, d, zero):
        if zero_guard:
            ok = d != 0
            return xp.where(ok, a / xp.where(ok, d, 1), 0)
        return a / (xp.where(d > 0, d, 1.0) if zero else d)

    e1 = xp.cross(xp.asarray([0.0, 0.0, 1.0], dtype=c.dtype), c)
    n = norm(e1)
    e1 = xp.where(n > POLAR_TOL, div(e1, n, True), xp.asarray([1.0, 0.0, 0.0], dtype=c.dtype))
    # make e1 exactly orthogonal to c even in the polar fallback
    dot = xp.dot(e1, c) if one and xp is not np else xp.sum(e1 * c, axis=-1, keepdims=True)
    e1 = e1 - dot * c
    e1 = div(e1, norm(e1, keepdims=not one or zero_guard), False)
    e2 = xp.cross(c, e1)
    return e1, e2


def gnomonic(v, c, e1=None, e2=None) -> tuple[np.ndarray, np.ndarray]:
    """Tangent-plane coordinates of ``v [..., 3]`` about centre ``c [3]``.

    Returns ``(xi_eta [..., 2], cos_angle [...])``; points with ``cos_angle <= 0`` (the far
    hemisphere) get NaN coordinates.
    """
    if e1 is None or e2 is None:
        e1, e2 = tangent_basis(c)
    v = np.asarray(v, dtype=np.float64)
    z = v @ c
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = np.stack([v @ e1, v @ e2], axis=-1) / z[..., None]
    xy[z <= 0] = np.nan
    return xy, z


def inverse_gnomonic(xi_eta, c, e1=None, e2=None) -> np.ndarray:
    """Tangent-plane coordinates ``[..., 2]`` about ``c [3]`` -> unit vectors ``[..., 3]``."""
    if e1 is None or e2 is None:
        e1, e2 = tangent_basis(c)
    p = np.asarray(xi_eta, dtype=np.float64)
    v = c + p[..., :1] * e1 + p[..., 1:2] * e2
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def fov_radius_tan(fov_deg: float) -> float:
    """``r_max = L / sqrt(2)`` with ``L = 2 pi S / 360`` (paper eq. 4): the tangent-plane radius of the
    circle circumscribing a square FOV of side ``S`` degrees."""
    return 2.0 * np.pi * float(fov_deg) / 360.0 / np.sqrt(2.0)


def standardise(points_xy, origin_xy, aux_xy):
    """Standardised frame (Section 4.1/4.2): origin at ``origin``, X along origin->aux, Y its
    counter-clockwise normal, unit length ``|origin aux|``. NumPy; ``points [..., 2]``."""
    d = np.asarray(aux_xy) - np.asarray(origin_xy)
    q = np.asarray(points_xy) - np.asarray(origin_xy)
    n2 = np.sum(d * d, axis=-1)
    x = (q[..., 0] * d[..., 0] + q[..., 1] * d[..., 1]) / n2
    y = (d[..., 0] * q[..., 1] - d[..., 1] * q[..., 0]) / n2
    return np.stack([x, y], axis=-1)


def standardise_jnp(points_xy, origin_xy, aux_xy):
    """As :func:`standardise`, in JAX; a zero-length axis gives 0 (the caller masks such views)."""
    d = aux_xy - origin_xy
    q = points_xy - origin_xy
    n2 = jnp.sum(d * d, axis=-1)
    inv = jnp.where(n2 > 0, 1.0 / jnp.where(n2 > 0, n2, 1.0), 0.0)
    x = (q[..., 0] * d[..., 0] + q[..., 1] * d[..., 1]) * inv
    y = (d[..., 0] * q[..., 1] - d[..., 1] * q[..., 0]) * inv
    return jnp.stack([x, y], axis=-1)


def rotation_about_axis(axis, angle_rad) -> np.ndarray:
    """3x3 right-handed rotation by ``angle_rad`` about unit ``axis [3]`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * k + (1 - np.cos(angle_rad)) * (k @ k)


def sky_cell_jnp(v, cells: int):
    """Cube-map cell ``[] int32`` of a direction ``v [3]`` (any length): the face of the largest
    coordinate (``2 * axis + (negative)``), then a ``cells x cells`` grid in the gnomonic
    coordinates ``(v[(a+1)%3], v[(a+2)%3]) / |v[a]|`` on ``[-1, 1]^2``; the index is
    ``(face * cells + iu) * cells + iv``.
    :func:`sky_cell_centres` gives the cells' geometry on the host."""
    a = jnp.argmax(jnp.abs(v))
    va = v[a]
    den = jnp.maximum(jnp.abs(va), 1e-30)
    u = v[(a + 1) % 3] / den
    w = v[(a + 2) % 3] / den
    iu = jnp.clip(jnp.floor((u + 1.0) * 0.5 * cells), 0, cells - 1).astype(jnp.int32)
    iw = jnp.clip(jnp.floor((w + 1.0) * 0.5 * cells), 0, cells - 1).astype(jnp.int32)
    face = 2 * a.astype(jnp.int32) + (va < 0).astype(jnp.int32)
    return (face * cells + iu) * cells + iw


def sky_cell_centres(cells: int):
    """Host geometry of the :func:`sky_cell_jnp` cells: unit centre directions ``[6*cells^2, 3]`` and
    each cell's angular radius in radians ``[6*cells^2]`` (the largest angle from its centre to a
    corner, which bounds every direction in the cell)."""
    edges = np.linspace(-1.0, 1.0, cells + 1)
    mid = 0.5 * (edges[:-1] + edges[1:])
    centres, radii = [], []
    for face in range(6):
        a, neg = face // 2, face % 2
        sign = -1.0 if neg else 1.0

        def direction(u, w, a=a, sign=sign):
            d = np.zeros(np.broadcast(u, w).shape + (3,))
            d[..., a] = sign
            d[..., (a + 1) % 3] = u
            d[..., (a + 2) % 3] = w
            return d / np.linalg.norm(d, axis=-1, keepdims=True)

        uu, ww = np.meshgrid(mid, mid, indexing="ij")
        c = direction(uu, ww)  # [cells, cells, 3]
        r = np.zeros((cells, cells))
        for du in (0, 1):
            for dw in (0, 1):
                cu, cw = np.meshgrid(edges[du:cells + du], edges[dw:cells + dw], indexing="ij")
                corner = direction(cu, cw)
                r = np.maximum(r, np.arccos(np.clip(np.sum(c * corner, -1), -1.0, 1.0)))
        centres.append(c.reshape(-1, 3))
        radii.append(r.reshape(-1))
    return np.concatenate(centres), np.concatenate(radii)
