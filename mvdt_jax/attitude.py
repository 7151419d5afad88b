"""Camera attitude and plate scale from matched star pairs: batched, jittable, float32.

Camera model (pinhole = gnomonic projection), for one map:

- observed points ``xy [N, 2]`` in a **right-handed** plane, any unit (pixels for pixel maps -- the
  caller flips the y axis of an image whose rows grow downwards, e.g. ``(x_px, -y_px)``);
- the optical centre ``c = (cx, cy)`` (input units): the image point the boresight maps to;
- the focal length ``focal`` (input units per tangent-plane unit; tangent-plane units are radians
  near the axis), so the plate scale is ``1 / focal`` tangent units per input unit;
- the camera ray of a point is ``d = (x - cx, y - cy, focal) / norm`` in the camera frame, whose X and
  Y axes are the plane's +x and +y axes and whose Z axis is the boresight (right-handed);
- ``rotation`` (camera -> sky) maps camera rays to J2000 unit vectors: ``s = rotation @ d``; its
  columns are the camera X, Y, Z axes in J2000.

Angles: ``roll_deg`` is the angle from east to the camera X axis, counter-clockwise towards north, on
the tangent plane at the boresight (east/north basis as :func:`mvdt_jax.geometry.tangent_basis`, the
same roll as the sensor simulator's ``roll_rad``). The quaternion is **scalar-last** ``(x, y, z, w)``
with ``w >= 0`` (SciPy's ``Rotation.as_quat`` convention) and represents the same camera -> sky
rotation.

Fit (:func:`fit_attitude_one`, fixed shapes, ``w [N]`` weights with 0 = unmatched/padding):

1. first approximation: a similarity transform (complex scale, rotation and translation, weighted
   least squares) from the matched stars' gnomonic coordinates about their mean direction to ``xy``;
   its scale is the initial focal length, its translation (the image point of the mean direction)
   the initial centre unless ``centre_xy`` is given;
2. ``n_iter`` iterations (``lax.fori_loop``): (a) in the first ``N_WAHBA`` iterations the rotation is
   re-solved by the weighted SVD solution of Wahba's problem given the focal length and centre; (b) a
   Gauss-Newton step on the ray-space cost ``sum w |v - rotation @ d|^2`` (= the sum of squared angular
   residuals) in the rotation, the focal length and, when ``fit_centre``, the centre, with a
   Jacobi-scaled normal matrix. Wahba alone leaves ~1" of float32 error about the boresight for small
   fields (the SVD's absolute error against the small singular values); the joint step removes it.
   With ``fast=True`` (no LAPACK call; for a known centre) the rotation instead starts from the
   similarity's own rotation and every iteration is a Gauss-Newton step solved by an unrolled Cholesky.
   The fixed point is the angular least-squares optimum (tests compare it with SciPy).

``ok`` is False (and every field finite -- never NaN) with fewer than ``min_matches`` matches, a
degenerate geometry (all matched points coincident or collinear: the smaller/larger RMS extent of the
matched points below ``min_aspect``), a matched star behind the camera, or a non-finite fit. ``ok``
says nothing about the size of the residuals: reject wrong matches with ``rms_arcsec``.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .geometry import tangent_basis

ARCSEC_PER_RAD = 180.0 / np.pi * 3600.0
N_ITER = 6  # iterations: a fixed centre converges in 2-3, a fitted one in 4-6 (noise free)
N_ITER_FAST = 3  # Gauss-Newton iterations of the fast fit (from the similarity's rotation)
N_WAHBA = 2  # the first iterations re-solve the rotation by Wahba (SVD) before their Gauss-Newton step
MIN_MATCHES = 3
MIN_ASPECT = 1e-3  # smaller / larger RMS extent of the matched points; below it: collinear
NO_VECTOR_RESIDUAL_ARCSEC = 648000.0  # residual of a row without a catalog vector (180 deg)
GN_DAMPING = 0.0  # damping of the unit-diagonal (Jacobi-scaled) normal matrix; any LM damping slows the
# centre fit (its weak direction -- shift the centre, turn the camera -- has eigenvalues ~1e-6); a
# singular step (non-finite) is dropped instead, and the step is bounded by the clips in the loop


class Attitude(NamedTuple):
    """Fitted camera of one map (or a batch: every field gains a leading ``[B]`` axis).

    rotation ``[3, 3] float32``: camera -> sky (J2000) rotation, columns = camera X, Y, Z axes;
    quaternion ``[4] float32``: the same rotation, scalar-last ``(x, y, z, w)``, ``w >= 0``;
    ra_deg, dec_deg ``[]``: the boresight (camera +Z) in J2000; roll_deg ``[]`` in ``[0, 360)``: angle
        from east to the camera X axis, counter-clockwise towards north;
    focal ``[]``: focal length in input units (px for pixel maps) per tangent-plane unit;
    plate_scale ``[]``: tangent-plane units (radians near the axis) per input unit, ``1 / focal``;
    plate_scale_arcsec ``[]``: arcsec per input unit at the centre;
    fov_deg ``[]``: field of view across a frame ``width`` input units wide,
        ``2 atan(width / (2 focal))`` (0 when no width was given);
    centre_xy ``[2]``: the image point the boresight maps to (fitted or given), input units;
    residual_arcsec ``[N]``: angle between each point's observed ray and its catalog vector, for every
        row with a vector (also those with weight 0, so candidates can be tested); rows whose vector
        is zero (padding) get 648000 (180 deg);
    rms_arcsec ``[]``: weighted RMS of the residuals of the used rows;
    n_used ``[] int32``: rows with weight > 0;
    ok ``[] bool``: a trustworthy geometry (see the module docstring); not a residual test.
    """

    rotation: jax.Array
    quaternion: jax.Array
    ra_deg: jax.Array
    dec_deg: jax.Array
    roll_deg: jax.Array
    focal: jax.Array
    plate_scale: jax.Array
    plate_scale_arcsec: jax.Array
    fov_deg: jax.Array
    centre_xy: jax.Array
    residual_arcsec: jax.Array
    rms_arcsec: jax.Array
    n_used: jax.Array
    ok: jax.Array


# --------------------------------------------------------------------------- small kernels


def _safe_div(a, b):
    ok = b != 0
    return jnp.where(ok, a / jnp.where(ok, b, 1), 0)


def _normalise(v, axis=-1):
    n = jnp.linalg.norm(v, axis=axis, keepdims=True)
    return _safe_div(v, n), n[..., 0]


def wahba_svd(v, r, w):
    """Rotation ``R [3, 3]`` maximising ``sum_i w_i v_i . (R r_i)`` (Wahba's problem, SVD solution).

    ``v [N, 3]`` target (sky) vectors, ``r [N, 3]`` source (camera) vectors, ``w [N]`` weights.
    Degenerate inputs give some proper rotation (never NaN)."""
    b = jnp.einsum("n,ni,nj->ij", w, v, r)
    u, _, vt = jnp.linalg.svd(b)
    d = jnp.linalg.det(u) * jnp.linalg.det(vt)
    s = jnp.stack([jnp.ones((), v.dtype), jnp.ones((), v.dtype), jnp.where(d < 0, -1.0, 1.0).astype(v.dtype)])
    rot = (u * s[None, :]) @ vt
    return jnp.where(jnp.all(jnp.isfinite(rot)), rot, jnp.eye(3, dtype=v.dtype))


def matrix_to_quaternion(rot):
    """Rotation matrix ``[3, 3]`` -> unit quaternion ``[4]`` scalar-last ``(x, y, z, w)``, ``w >= 0``
    (Shepperd's method: the branch with the largest diagonal term)."""
    r = rot
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    a, b, c = r[0, 0], r[1, 1], r[2, 2]
    cand = jnp.stack([
        jnp.stack([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1], 1.0 + tr]),
        jnp.stack([1.0 + a - b - c, r[0, 1] + r[1, 0], r[0, 2] + r[2, 0], r[2, 1] - r[1, 2]]),
        jnp.stack([r[0, 1] + r[1, 0], 1.0 - a + b - c, r[1, 2] + r[2, 1], r[0, 2] - r[2, 0]]),
        jnp.stack([r[0, 2] + r[2, 0], r[1, 2] + r[2, 1], 1.0 - a - b + c, r[1, 0] - r[0, 1]]),
    ])  # each row is 4 q_k q (k = w, x, y, z), scaled by 4 q_k
    k = jnp.argmax(jnp.stack([tr, r[0, 0], r[1, 1], r[2, 2]]))
    q, _ = _normalise(cand[k])
    return jnp.where(q[3] < 0, -q, q)


def _similarity(q, t, w):
    """Weighted LS similarity ``q ~ a t + b`` (complex ``a`` = scale * e^{i angle}); ``q, t [N, 2]``.

    Returns ``(scale, angle_rad, b [2])``."""
    sw = jnp.sum(w)
    qm = _safe_div(jnp.sum(w[:, None] * q, 0), sw)
    tm = _safe_div(jnp.sum(w[:, None] * t, 0), sw)
    dq, dt = q - qm, t - tm
    den = jnp.sum(w * jnp.sum(dt * dt, -1))
    a_re = _safe_div(jnp.sum(w * (dq[:, 0] * dt[:, 0] + dq[:, 1] * dt[:, 1])), den)
    a_im = _safe_div(jnp.sum(w * (dq[:, 1] * dt[:, 0] - dq[:, 0] * dt[:, 1])), den)
    b = qm - jnp.stack([a_re * tm[0] - a_im * tm[1], a_re * tm[1] + a_im * tm[0]])
    return jnp.hypot(a_re, a_im), jnp.arctan2(a_im, a_re), b


def _rays(qn, cn, fn):
    """Camera unit rays ``[N, 3]`` of normalised points ``qn [N, 2]`` (centre ``cn [2]``, focal ``fn``)
    and the norm of the unnormalised ray ``[N]``."""
    n = jnp.concatenate([qn - cn, jnp.broadcast_to(fn, qn.shape[:1])[:, None]], axis=-1)
    return _normalise(n)


def _skew_rows(u):
    """``[N, 3, 3]`` cross-product matrices ``[u]x`` (``[u]x a = u x a``)."""
    z = jnp.zeros_like(u[:, 0])
    return jnp.stack([
        jnp.stack([z, -u[:, 2], u[:, 1]], -1),
        jnp.stack([u[:, 2], z, -u[:, 0]], -1),
        jnp.stack([-u[:, 1], u[:, 0], z], -1),
    ], axis=-2)


def _mat3_apply(v, m):
    """``v @ m`` for ``v [N, 3]``, ``m [3, 3]`` as elementwise products (a tiny matmul under ``vmap``
    lowers to a batched dot that costs more than the arithmetic)."""
    return v[:, 0:1] * m[0] + v[:, 1:2] * m[1] + v[:, 2:3] * m[2]


def _gn_step(rot, qn, vn, w, cn, fn, free, unrolled: bool = False, n_par: int = 6):
    """One Gauss-Newton step of the ray cost ``sum w |rot^T v - d(f, c)|^2`` in (omega, f, c), where
    ``rot <- rot exp([omega]x)``. Returns the step ``[6]`` (omega, f, cx, cy); ``free [6]`` masks the
    parameters (a frozen one gets 0). The normal matrix is Jacobi-scaled (unit diagonal) before the
    solve; a singular system gives a zero step. ``unrolled``: solve it by :func:`_cholesky_solve`
    (elementwise arithmetic) instead of ``jnp.linalg.solve`` (a LAPACK call). ``n_par`` (static, 4 or
    6): with 4 the centre's two parameters are left out of the system altogether (they must be frozen:
    the step is the same as the 6-parameter system's, whose frozen rows and columns are the identity)
    and their steps are 0; a smaller system is fewer operations to compile and run."""
    u = _mat3_apply(vn, rot)  # [N, 3] = rot^T v
    d, nn = _rays(qn, cn, fn)
    e = u - d  # [N, 3]
    inv_n = _safe_div(1.0, nn)[:, None]
    # Jacobian columns [N, 3] each: d(rot^T v)/d omega_i = u x e_i (the columns of [u]x), and
    # d(-ray)/d(f, cx, cy) = -(e_z - d d_z) / n, +(e_x - d d_x) / n, +(e_y - d d_y) / n
    zero = jnp.zeros_like(u[:, 0])
    cols = [
        jnp.stack([zero, u[:, 2], -u[:, 1]], -1),
        jnp.stack([-u[:, 2], zero, u[:, 0]], -1),
        jnp.stack([u[:, 1], -u[:, 0], zero], -1),
        -(jnp.eye(3, dtype=qn.dtype)[2] - d * d[:, 2:3]) * inv_n,
        (jnp.eye(3, dtype=qn.dtype)[0] - d * d[:, 0:1]) * inv_n,
        (jnp.eye(3, dtype=qn.dtype)[1] - d * d[:, 1:2]) * inv_n,
    ][:n_par]
    jac = jnp.stack(cols)  # [P, N, 3]
    wj = jac * w[None, :, None]
    h = jnp.sum(wj[:, None] * jac[None], axis=(2, 3))
    g = jnp.sum(wj * e[None], axis=(1, 2))
    scale = jax.lax.rsqrt(jnp.maximum(jnp.diagonal(h), 1e-30))
    hs = h * scale[:, None] * scale[None, :]
    m = free[:n_par]
    hs = hs * m[:, None] * m[None, :] + jnp.diag(1.0 - m) + GN_DAMPING * jnp.eye(n_par, dtype=h.dtype)
    rhs = g * scale * m
    delta = -scale * (_cholesky_solve(hs, rhs) if unrolled else jnp.linalg.solve(hs, rhs))
    delta = jnp.where(jnp.all(jnp.isfinite(delta)), delta, jnp.zeros_like(delta))
    return jnp.concatenate([delta, jnp.zeros(6 - n_par, delta.dtype)]) if n_par < 6 else delta


def _cholesky_solve(a, b):
    """``a^-1 b`` for a symmetric positive definite ``a [n, n]`` (``b [n]``) by a Cholesky factorisation
    written out element by element: no LAPACK call, which costs a tiny system more than its arithmetic
    (a singular ``a`` gives non-finite entries, which :func:`_gn_step` turns into a zero step)."""
    n = a.shape[0]
    low = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            acc = a[i, j]
            for k in range(j):
                acc = acc - low[i][k] * low[j][k]
            low[i][j] = jnp.sqrt(acc) if i == j else acc / low[j][j]
    y = []
    for i in range(n):
        acc = b[i]
        for k in range(i):
            acc = acc - low[i][k] * y[k]
        y.append(acc / low[i][i])
    x = [None] * n
    for i in reversed(range(n)):
        acc = y[i]
        for k in range(i + 1, n):
            acc = acc - low[k][i] * x[k]
        x[i] = acc / low[i][i]
    return jnp.stack(x)


def _similarity_rotation(mean_v, e1, e2, angle, t_c):
    """Camera -> sky rotation ``[3, 3]`` of the similarity ``xy ~ a t + b`` (``a = f e^{i angle}``, ``t``
    the gnomonic coordinates about ``mean_v`` in the basis ``e1, e2``): the boresight is the direction
    of tangent point ``t_c [2]`` (the optical centre's, ``(c - b) / a``), the camera X and Y axes those of
    the image's x and y (``t = e^{-i angle} u`` for camera tangent coordinates ``u``), made orthonormal."""
    z, _ = _normalise(mean_v + t_c[0] * e1 + t_c[1] * e2)
    ca, sa = jnp.cos(angle), jnp.sin(angle)
    x = ca * e1 - sa * e2
    x, _ = _normalise(x - jnp.dot(x, z) * z)
    return jnp.stack([x, jnp.cross(z, x), z], axis=1)


def _rotvec_to_matrix(omega):
    """Rodrigues: rotation ``[3, 3]`` of the rotation vector ``omega [3]`` (series near 0)."""
    th2 = jnp.sum(omega * omega)
    th = jnp.sqrt(th2)
    small = th < 1e-3
    ths = jnp.where(small, 1.0, th)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(ths) / ths)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(ths)) / (ths * ths))
    k = _skew_rows(omega[None])[0]
    # [w]x^2 = w w^T - |w|^2 I, written out: a tiny matmul lowers to a batched dot under vmap
    return jnp.eye(3, dtype=omega.dtype) * (1.0 - b * th2) + a * k + b * (omega[:, None] * omega[None, :])


def _orthonormalise(rot):
    """Nearest-rotation clean-up of ``rot [3, 3]`` by Gram-Schmidt on the first two columns."""
    x, _ = _normalise(rot[:, 0])
    y = rot[:, 1] - jnp.dot(x, rot[:, 1]) * x
    y, _ = _normalise(y)
    return jnp.stack([x, y, jnp.cross(x, y)], axis=1)


def _aspect(q, w):
    """Smaller / larger RMS extent of the weighted points ``q [N, 2]`` (0 for coincident points)."""
    sw = jnp.sum(w)
    qm = _safe_div(jnp.sum(w[:, None] * q, 0), sw)
    dq = q - qm
    cxx = _safe_div(jnp.sum(w * dq[:, 0] ** 2), sw)
    cyy = _safe_div(jnp.sum(w * dq[:, 1] ** 2), sw)
    cxy = _safe_div(jnp.sum(w * dq[:, 0] * dq[:, 1]), sw)
    half_tr = 0.5 * (cxx + cyy)
    disc = jnp.sqrt(jnp.maximum(0.25 * (cxx - cyy) ** 2 + cxy**2, 0.0))
    lo, hi = jnp.maximum(half_tr - disc, 0.0), half_tr + disc
    return jnp.sqrt(_safe_div(lo, hi))


def _angle_arcsec(a, b):
    """Angle between unit vectors ``[..., 3]`` in arcsec (atan2 of cross and dot: exact near 0)."""
    c = jnp.linalg.norm(jnp.cross(a, b), axis=-1)
    return jnp.arctan2(c, jnp.sum(a * b, -1)) * ARCSEC_PER_RAD


def _radec_deg(s):
    ra = jnp.mod(jnp.degrees(jnp.arctan2(s[1], s[0])), 360.0)
    dec = jnp.degrees(jnp.arctan2(s[2], jnp.hypot(s[0], s[1])))
    return ra, dec


# --------------------------------------------------------------------------- public API


def fit_attitude_one(xy, v, w, *, width=None, centre_xy=None, fit_centre: bool = False,
                     n_iter: int | None = None, min_matches: int = MIN_MATCHES,
                     min_aspect: float = MIN_ASPECT, centre_min_matches: int = 4,
                     fast: bool = False) -> Attitude:
    """Fit the camera of ONE map (pure ``jnp``, fixed shapes: call it inside ``jit``/``vmap``).

    Args:
        xy: ``[N, 2]`` observed points, right-handed plane, any unit (float32).
        v: ``[N, 3]`` matched catalog unit vectors (J2000); rows with ``w == 0`` are ignored by the fit.
        w: ``[N]`` weights (>= 0; 0 = unmatched / padding; booleans allowed).
        width: frame width in input units for ``fov_deg`` (scalar; None -> ``fov_deg`` = 0).
        centre_xy: ``[2]`` known optical centre (input units), or None to start from the similarity
            origin (the image point of the matched stars' mean direction).
        fit_centre: refine the centre too (needs >= 4 well spread matches; weakly determined for small
            fields -- see docs/CLI.md); otherwise it stays at ``centre_xy`` / the similarity origin.
        n_iter: Wahba + Gauss-Newton iterations (static; ``None``: ``N_ITER``).
        min_matches, min_aspect: ``ok`` thresholds (see the module docstring).
        fast: no LAPACK call (``n_iter`` defaults to ``N_ITER_FAST``): the rotation starts from the
            similarity transform (:func:`_similarity_rotation`) instead of Wahba's SVD, and the
            Gauss-Newton systems are solved by :func:`_cholesky_solve`. With a known centre
            (``fit_centre=False``) it reaches the default fit's optimum to float32 rounding
            (tests/test_attitude.py) at about a third of its cost in a batch; a fitted centre is weakly
            determined and needs the default fit's Wahba steps. Not bit-identical to the default fit,
            so :func:`mvdt_jax.identify` keeps the default; the cascade (:mod:`mvdt_jax.cascade`) uses
            it for every fit with a known centre.
    Returns:
        :class:`Attitude` (float32 fields, ``n_used`` int32, ``ok`` bool).
    """
    dt = jnp.float32
    xy = jnp.asarray(xy, dt)
    v = jnp.asarray(v, dt)
    w = jnp.asarray(w).astype(dt)
    w = jnp.where(jnp.isfinite(w) & (w > 0), w, 0.0)
    v = jnp.where(jnp.all(jnp.isfinite(v), -1, keepdims=True), v, 0.0)
    vn, vnorm = _normalise(v)
    has_vec = vnorm > 0.5  # a (roughly) unit vector; padding rows are zero
    vn = jnp.where(has_vec[:, None], vn, 0.0)
    xy_ok = jnp.all(jnp.isfinite(xy), -1)
    w = jnp.where(has_vec & xy_ok, w, 0.0)
    used = w > 0
    n_used = jnp.sum(used).astype(jnp.int32)
    xy = jnp.where(xy_ok[:, None], xy, 0.0)

    # 1. similarity on the tangent plane of the matched stars' mean direction
    mean_v, mean_norm = _normalise(jnp.sum(w[:, None] * vn, 0))
    mean_v = jnp.where(mean_norm > 0, mean_v, jnp.array([0.0, 0.0, 1.0], dt))
    e1, e2 = tangent_basis(mean_v, jnp, zero_guard=True)
    z = vn @ mean_v
    front0 = z > 1e-3
    zs = jnp.where(front0, z, 1.0)
    t = jnp.stack([vn @ e1, vn @ e2], -1) / zs[:, None]
    w_sim = jnp.where(front0, w, 0.0)
    f0, angle0, b0 = _similarity(xy, t, w_sim)
    f0 = jnp.where(jnp.isfinite(f0) & (f0 > 0), f0, 1.0)
    c0 = b0 if centre_xy is None else jnp.asarray(centre_xy, dt).reshape(2)
    c0 = jnp.where(jnp.isfinite(c0), c0, 0.0)

    # 2. normalised coordinates: qn = (xy - c0) / f0, unknowns cn (0) and fn (1)
    qn = (xy - c0) / f0
    free = jnp.array([1.0, 1.0, 1.0, 1.0] + ([1.0, 1.0] if fit_centre else [0.0, 0.0]), dt)
    if fit_centre:  # the centre needs more matches than the rotation and scale
        free = jnp.where(n_used >= centre_min_matches, free, free * jnp.array([1, 1, 1, 1, 0, 0], dt))

    def body(wahba, carry):
        rot, cn, fn = carry
        if wahba:
            rot = wahba_svd(vn, _rays(qn, cn, fn)[0], w)
        # the fast fit leaves a frozen centre out of its system (the default fit keeps the 6 x 6 solve
        # its results were recorded with)
        n_par = 4 if fast and not fit_centre else 6
        delta = _gn_step(rot, qn, vn, w, cn, fn, free, unrolled=fast, n_par=n_par)
        rot = _orthonormalise(_mat3_apply(rot, _rotvec_to_matrix(delta[:3])))
        fn = jnp.clip(fn + delta[3], 0.5, 2.0)  # the similarity scale is good to a few %
        cn = jnp.clip(cn + delta[4:], -1.0, 1.0)  # at most one focal length (45 deg) from the start
        return rot, cn, fn

    if fast:
        if n_iter is None:
            n_iter = N_ITER_FAST
        sim_ok = jnp.isfinite(angle0) & (mean_norm > 0)
        t_c = (c0 - b0) / f0  # the centre's tangent point: (c - b) / a, a = f0 e^{i angle0}
        ca, sa = jnp.cos(angle0), jnp.sin(angle0)
        t_c = jnp.stack([ca * t_c[0] + sa * t_c[1], ca * t_c[1] - sa * t_c[0]])
        rot = _similarity_rotation(mean_v, e1, e2, jnp.where(sim_ok, angle0, 0.0),
                                   jnp.where(sim_ok, t_c, 0.0))
        carry = (jnp.where(jnp.all(jnp.isfinite(rot)), rot, jnp.eye(3, dtype=dt)), jnp.zeros(2, dt),
                 jnp.ones((), dt))
        rot, cn, fn = jax.lax.fori_loop(0, n_iter, lambda _, c: body(False, c), carry)
    else:
        if n_iter is None:
            n_iter = N_ITER
        n_wahba = min(N_WAHBA, n_iter)
        carry = (jnp.eye(3, dtype=dt), jnp.zeros(2, dt), jnp.ones((), dt))
        # two loops: the SVD (a LAPACK call per map) only in the iterations that use it
        carry = jax.lax.fori_loop(0, n_wahba, lambda _, c: body(True, c), carry)
        rot, cn, fn = jax.lax.fori_loop(n_wahba, n_iter, lambda _, c: body(False, c), carry)
        if n_iter == 0:
            rot = wahba_svd(vn, _rays(qn, cn, fn)[0], w)
    d, _ = _rays(qn, cn, fn)

    # 3. outputs
    focal = fn * f0
    centre = c0 + cn * f0
    s = d @ rot.T  # observed rays in the sky
    resid = jnp.where(has_vec, _angle_arcsec(s, vn), NO_VECTOR_RESIDUAL_ARCSEC)
    rms = jnp.sqrt(_safe_div(jnp.sum(w * resid**2), jnp.sum(w)))
    bore = rot[:, 2]
    ra, dec = _radec_deg(bore)
    be1, be2 = tangent_basis(bore, jnp, zero_guard=True)
    roll = jnp.mod(jnp.degrees(jnp.arctan2(rot[:, 0] @ be2, rot[:, 0] @ be1)), 360.0)
    quat = matrix_to_quaternion(rot)
    plate = _safe_div(1.0, focal)
    if width is None:
        fov = jnp.zeros((), dt)
    else:
        fov = jnp.degrees(2.0 * jnp.arctan(0.5 * jnp.asarray(width, dt) * plate))

    in_front = jnp.all(jnp.where(used, (vn @ rot)[:, 2] > 0, True))
    finite = (jnp.all(jnp.isfinite(rot)) & jnp.isfinite(focal) & jnp.all(jnp.isfinite(centre))
              & jnp.all(jnp.isfinite(resid)) & jnp.isfinite(rms) & jnp.isfinite(fov) & (focal > 0))
    ok = (n_used >= min_matches) & (_aspect(xy, w) >= min_aspect) & in_front & finite & (mean_norm > 0)

    def clean(x, default):
        return jnp.where(finite, x, jnp.asarray(default, x.dtype))

    return Attitude(
        rotation=clean(rot, jnp.eye(3, dtype=dt)),
        quaternion=clean(quat, jnp.array([0.0, 0.0, 0.0, 1.0], dt)),
        ra_deg=clean(ra, 0.0), dec_deg=clean(dec, 0.0), roll_deg=clean(roll, 0.0),
        focal=clean(focal, 0.0), plate_scale=clean(plate, 0.0),
        plate_scale_arcsec=clean(plate * ARCSEC_PER_RAD, 0.0), fov_deg=clean(fov, 0.0),
        centre_xy=clean(centre, jnp.zeros(2, dt)),
        residual_arcsec=clean(resid, jnp.full_like(resid, NO_VECTOR_RESIDUAL_ARCSEC)),
        rms_arcsec=clean(rms, 0.0), n_used=n_used, ok=ok,
    )


@partial(jax.jit, static_argnames=("fit_centre", "n_iter", "min_matches", "min_aspect"))
def _fit_batch(xy, v, w, width, centre_xy, fit_centre, n_iter, min_matches, min_aspect):
    def one(x, vv, ww, wd, c):
        return fit_attitude_one(x, vv, ww, width=wd, centre_xy=c, fit_centre=fit_centre, n_iter=n_iter,
                                min_matches=min_matches, min_aspect=min_aspect)

    return jax.vmap(one)(xy, v, w, width, centre_xy)


def fit_attitude(xy, v, w, width=None, centre_xy=None, *, fit_centre: bool = False, n_iter: int = N_ITER,
                 min_matches: int = MIN_MATCHES, min_aspect: float = MIN_ASPECT) -> Attitude:
    """Batched, jit-compiled :func:`fit_attitude_one` (one compilation per shape and static option).

    Args:
        xy: ``[B, N, 2]`` (or one map ``[N, 2]``) right-handed observed points.
        v: ``[B, N, 3]`` matched catalog unit vectors; w: ``[B, N]`` weights, 0 = unmatched.
        width: None, a scalar or ``[B]``: frame width (input units) for ``fov_deg``.
        centre_xy: None, ``[2]`` or ``[B, 2]``: known optical centre(s).
    Returns:
        :class:`Attitude` with a leading ``[B]`` axis (none for a single ``[N, 2]`` map).
    """
    xy = jnp.asarray(xy, jnp.float32)
    single = xy.ndim == 2
    if single:
        xy = xy[None]
    if xy.ndim != 3 or xy.shape[-1] != 2:
        raise ValueError(f"xy must be [N, 2] or [B, N, 2], got {xy.shape}")
    b, n = xy.shape[:2]
    v = jnp.asarray(v, jnp.float32).reshape(b, n, 3)
    w = jnp.asarray(w).astype(jnp.float32).reshape(b, n)
    width = None if width is None else jnp.broadcast_to(jnp.asarray(width, jnp.float32), (b,))
    centre_xy = None if centre_xy is None else jnp.broadcast_to(jnp.asarray(centre_xy, jnp.float32), (b, 2))
    att = _fit_batch(xy, v, w, width, centre_xy, bool(fit_centre), int(n_iter), int(min_matches),
                     float(min_aspect))
    return jax.tree_util.tree_map(lambda a: a[0], att) if single else att


def camera_rays(attitude: Attitude, xy):
    """Unit camera-frame rays ``[..., N, 3]`` of points ``xy [..., N, 2]`` (same frame as the fit); a
    :class:`mvdt_jax.distortion.DistortedAttitude` undistorts the points first."""
    if hasattr(attitude, "k1"):  # checked while tracing: the pinhole path below is unchanged
        from .distortion import distorted_camera_rays

        return distorted_camera_rays(attitude, xy)
    xy = jnp.asarray(xy, jnp.float32)
    dxy = xy - attitude.centre_xy[..., None, :]
    f = jnp.broadcast_to(attitude.focal[..., None, None], dxy.shape[:-1] + (1,))
    return _normalise(jnp.concatenate([dxy, f], -1))[0]


def pixels_to_rays(attitude: Attitude, xy):
    """Sky (J2000) unit vectors ``[..., N, 3]`` of the observed points ``xy [..., N, 2]`` (input units,
    the right-handed frame of the fit); ``attitude`` unbatched or with the same leading axes."""
    return jnp.einsum("...ij,...nj->...ni", attitude.rotation, camera_rays(attitude, xy))


def project_catalog(attitude: Attitude, unit_vectors):
    """Project sky unit vectors ``[K, 3]`` (or ``[..., K, 3]``) into this map's frame.

    Returns ``(xy [..., K, 2], in_front [..., K])``: input units of the fit (right-handed; flip y back
    for an image), ``in_front`` False for stars at or behind the image plane (their ``xy`` is 0). A
    :class:`mvdt_jax.distortion.DistortedAttitude` gives distorted (observed) positions, and ``in_front``
    is also False beyond the fold of its polynomial
    (:func:`mvdt_jax.distortion.project_catalog_distorted`)."""
    if hasattr(attitude, "k1"):
        from .distortion import project_catalog_distorted

        return project_catalog_distorted(attitude, unit_vectors)
    rot, v = attitude.rotation, jnp.asarray(unit_vectors, jnp.float32)
    # u = v rot (camera frame), written out: a [K, 3] x [3, 3] product lowers to a batched dot under
    # vmap, which costs more than its arithmetic (as in _mat3_apply)
    u = (v[..., :, 0:1] * rot[..., None, 0, :] + v[..., :, 1:2] * rot[..., None, 1, :]
         + v[..., :, 2:3] * rot[..., None, 2, :])
    in_front = u[..., 2] > 1e-6
    uz = jnp.where(in_front, u[..., 2], 1.0)
    xy = attitude.centre_xy[..., None, :] + attitude.focal[..., None, None] * u[..., :2] / uz[..., None]
    return jnp.where(in_front[..., None], xy, 0.0), in_front
