"""Radial lens distortion in the camera fit: batched, jittable, float32 (the pinhole fit is
:mod:`mvdt_jax.attitude`; this module adds one or two radial terms to it).

Model (an *undistortion* polynomial, the direction of FITS SIP's forward ``A``/``B`` polynomials, which
take observed pixels to undistorted "intermediate" pixels about ``CRPIX``): an observed point's offset
from the optical centre ``c``, ``delta_d = xy - c`` (input units, px for pixel maps), is undistorted by

    ``delta_u = delta_d (1 + k1 rho^2 + k2 rho^4)``,  ``rho = |delta_d| / scale``,

with ``scale`` = half the frame width (``rho`` in half-widths, as :mod:`mvdt_jax.camera_sim`), and
``delta_u`` goes through the pinhole of :mod:`mvdt_jax.attitude`: the camera ray is
``(delta_u, focal) / norm``. The distortion centre is the optical centre. ``k1 > 0`` is barrel
distortion (the lens pulls stars towards the centre; the undistortion pushes them out), ``k1 < 0``
pincushion. Catalog -> pixel (:func:`distort_offsets`) inverts the radial polynomial by Newton steps.

How the coefficients relate to the other models (series inversion, ``rho`` in half-widths ``s``):

- the simulator's ``r_d = r_u (1 + k1_sim rho_u^2)`` (forward, undistorted radius): ``k1 = -k1_sim``,
  ``k2 = 3 k1_sim^2`` to that order (the next term, ``12 k1_sim^3 rho^6``, is left out);
- tetra3rs's ``RadialDistortion(k1=K1, k2=K2)`` (Brown-Conrady, forward ideal -> distorted,
  ``x_d = x_u (1 + K1 r^2 + K2 r^4)`` with ``r`` in pixels about its ``center``):
  ``k1 = -K1 s^2``, ``k2 = (3 K1^2 - K2) s^4`` (tests/test_distortion.py checks it against tetra3rs);
- FITS SIP (:func:`mvdt_jax.wcs.tan_wcs_header`): with ``CRPIX`` = the optical centre, the model is
  exactly ``A_3_0 = A_1_2 = B_2_1 = B_0_3 = k1 / s^2`` and ``A_5_0 = A_1_4 = B_4_1 = B_0_5 = k2 / s^4``,
  ``A_3_2 = B_2_3 = 2 k2 / s^4``.

Fit (:func:`fit_attitude_distorted_one`): the similarity start and Wahba steps of
:func:`mvdt_jax.attitude.fit_attitude_one`, then Gauss-Newton steps on the same ray-space cost
``sum w |v - rotation @ d|^2`` in the rotation, the focal length, the centre (if fitted) and the
distortion terms together, each step (or the fraction of it in ``STEP_FRACTIONS`` that lowers the cost
most) taken only when it lowers the cost. The terms are fitted only where the matched stars determine them
(:func:`distortion_terms`): enough matches (``DIST_MIN_MATCHES``, ``DIST2_MIN_MATCHES``) and enough
radial spread (a term of ``rho^2`` is a change of focal length when every star sits at one radius:
the weighted standard deviation of ``rho^2`` must reach ``DIST_MIN_SPREAD`` / ``DIST2_MIN_SPREAD``, and
the outermost star ``DIST_MIN_RHO`` / ``DIST2_MIN_RHO``). Otherwise the term is 0 and
``n_terms`` (the number of terms fitted) says so. Then, statistically: while the fitted mapping's
position at the frame's corner has a standard error (from the covariance of the focal length and the
terms, :func:`_edge_sigma`) above ``DIST_MAX_EDGE_SIGMA`` (1 px), the highest term is dropped and the
rest refitted: with 18-22 stars of 1-2 px centroid noise (real frames), k2 is free to swing the
corners by tens of pixels while fitting the stars no better. ``ok``, ``rms_arcsec`` and
``residual_arcsec`` mean what they mean in :class:`mvdt_jax.attitude.Attitude` (the rays are the
undistorted ones).

The plain fit is not changed by this module: :func:`mvdt_jax.attitude.fit_attitude_one` (what the
identification kernels call) gives the same bits with or without it. :func:`mvdt_jax.attitude.camera_rays`,
:func:`~mvdt_jax.attitude.pixels_to_rays` and :func:`~mvdt_jax.attitude.project_catalog` apply the
distortion when given a :class:`DistortedAttitude`.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .attitude import (
    ARCSEC_PER_RAD,
    MIN_ASPECT,
    MIN_MATCHES,
    N_WAHBA,
    NO_VECTOR_RESIDUAL_ARCSEC,
    Attitude,
    _angle_arcsec,
    _aspect,
    _mat3_apply,
    _normalise,
    _orthonormalise,
    _radec_deg,
    _rotvec_to_matrix,
    _safe_div,
    _similarity,
    matrix_to_quaternion,
    wahba_svd,
)
from .geometry import tangent_basis

N_ITER_DISTORTION = 8  # Wahba + Gauss-Newton iterations (noise free, k1 = 0.15 or a fitted centre: 4 suffice)
N_NEWTON = 6  # Newton steps of the radial inversion (quadratic convergence from the first-order start)
DIST_MIN_MATCHES = 8  # k1 (with 3 rotation angles, the focal length and perhaps the centre: 5-7 unknowns)
DIST2_MIN_MATCHES = 12
DIST_MIN_SPREAD = 0.03  # weighted std of rho^2 (a frame uniformly covered: ~0.3)
DIST2_MIN_SPREAD = 0.08
DIST_MIN_RHO = 0.4  # outermost matched star, half-widths from the centre
DIST2_MIN_RHO = 0.7
STEP_FRACTIONS = (1.0, 0.5, 0.25, 0.125, 0.0)  # the line search of each Gauss-Newton step
DIST_MAX_EDGE_SIGMA = 1.0  # input units (px): a term leaving the frame's corner this uncertain is dropped
N_REFIT = 4  # Gauss-Newton iterations after each such test (a dropped term: the rest converge in 2-3)
K_MAX = 1.0  # |k| bound of a Gauss-Newton step (k = 1: 100 % of the radius at the half-width)
INVERT_TOL = 1e-5  # |rho (1 + k1 rho^2 + k2 rho^4) - rho_u| accepted after the Newton steps (half-widths)


class DistortedAttitude(NamedTuple):
    """Fitted camera with radial distortion: the fields of :class:`mvdt_jax.attitude.Attitude` (same
    meanings; ``focal``, ``fov_deg`` and ``plate_scale`` are the pinhole's, i.e. of undistorted offsets;
    ``residual_arcsec`` / ``rms_arcsec`` between undistorted rays and catalog vectors), and

    k1, k2 ``[] float32``: the undistortion coefficients (module docstring; 0 for a term not fitted);
    scale ``[]``: the unit of ``rho`` in input units (half the frame width);
    n_terms ``[] int32``: terms fitted (0, 1 or 2): fewer than asked when the matched stars do not
        determine them (:func:`distortion_terms`, then ``DIST_MAX_EDGE_SIGMA``);
    edge_sigma ``[]``: standard error (input units) of the final mapping's radial position at the frame's
        corner (or the outermost star, if further), from the covariance of the focal length and the
        terms; -1 where it cannot be computed (a singular system).

    A batch has a leading ``[B]`` axis on every field.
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
    k1: jax.Array
    k2: jax.Array
    scale: jax.Array
    n_terms: jax.Array
    edge_sigma: jax.Array

    @property
    def pinhole(self) -> Attitude:
        """The :class:`Attitude` fields alone (the camera without its distortion)."""
        return Attitude(*self[: len(Attitude._fields)])


# --------------------------------------------------------------------------- the radial model


def _radial_factor(rho2, k1, k2):
    return 1.0 + k1 * rho2 + k2 * rho2 * rho2


def undistort_offsets(dxy, k1, k2, scale):
    """Undistorted offsets ``[..., N, 2]`` of observed offsets ``dxy [..., N, 2]`` from the optical
    centre: ``dxy (1 + k1 rho^2 + k2 rho^4)``, ``rho = |dxy| / scale`` (``k1, k2, scale`` scalars or with
    the leading axes of ``dxy``)."""
    dxy = jnp.asarray(dxy, jnp.float32)
    s = jnp.asarray(scale, jnp.float32)[..., None, None]
    rho2 = jnp.sum((dxy / s) ** 2, -1, keepdims=True)
    return dxy * _radial_factor(rho2, jnp.asarray(k1, jnp.float32)[..., None, None],
                                jnp.asarray(k2, jnp.float32)[..., None, None])


def distort_offsets(dxy_u, k1, k2, scale, n_newton: int = N_NEWTON):
    """Observed offsets ``[..., N, 2]`` whose undistortion is ``dxy_u [..., N, 2]`` (the inverse of
    :func:`undistort_offsets`), by ``n_newton`` Newton steps on the radius from ``rho_u / (1 + k1 rho_u^2 +
    k2 rho_u^4)``. Returns ``(dxy_d, ok [..., N])``: ``ok`` False where the polynomial folds before that
    radius (its derivative ``1 + 3 k1 rho^2 + 5 k2 rho^4`` is not positive: no observed point maps there)
    or the steps did not converge (``INVERT_TOL``); such points keep ``dxy_u``."""
    dxy_u = jnp.asarray(dxy_u, jnp.float32)
    s = jnp.asarray(scale, jnp.float32)[..., None]
    a1 = jnp.asarray(k1, jnp.float32)[..., None]
    a2 = jnp.asarray(k2, jnp.float32)[..., None]
    rho_u = jnp.sqrt(jnp.sum(dxy_u * dxy_u, -1)) / s  # [..., N]
    rho = rho_u / _radial_factor(rho_u * rho_u, a1, a2)

    def step(_, r):
        r2 = r * r
        g = r * _radial_factor(r2, a1, a2) - rho_u
        dg = 1.0 + 3.0 * a1 * r2 + 5.0 * a2 * r2 * r2
        return r - _safe_div(g, dg)

    rho = jax.lax.fori_loop(0, n_newton, step, rho)
    r2 = rho * rho
    ok = ((1.0 + 3.0 * a1 * r2 + 5.0 * a2 * r2 * r2 > 0) & (rho >= 0) & jnp.isfinite(rho)
          & (jnp.abs(rho * _radial_factor(r2, a1, a2) - rho_u) <= INVERT_TOL * (1.0 + rho_u)))
    ratio = jnp.where(rho_u > 0, _safe_div(rho, rho_u), 1.0)
    return jnp.where(ok[..., None], dxy_u * ratio[..., None], dxy_u), ok


def distortion_terms(rho2, w, terms: int):
    """Terms (int32, 0..``terms``) the matched stars determine: ``rho2 [N]`` their squared radii in
    half-widths, ``w [N]`` weights. k1 needs ``DIST_MIN_MATCHES`` stars, a weighted std of ``rho^2`` of
    ``DIST_MIN_SPREAD`` and the outermost at ``DIST_MIN_RHO``; k2 the ``DIST2_*`` values."""
    used = w > 0
    n = jnp.sum(used)
    sw = jnp.sum(w)
    mean = _safe_div(jnp.sum(w * rho2), sw)
    std = jnp.sqrt(_safe_div(jnp.sum(w * (rho2 - mean) ** 2), sw))
    outer = jnp.sqrt(jnp.max(jnp.where(used, rho2, 0.0)))
    one = (n >= DIST_MIN_MATCHES) & (std >= DIST_MIN_SPREAD) & (outer >= DIST_MIN_RHO)
    two = one & (n >= DIST2_MIN_MATCHES) & (std >= DIST2_MIN_SPREAD) & (outer >= DIST2_MIN_RHO)
    t = jnp.where(two, 2, jnp.where(one, 1, 0)) if terms >= 2 else jnp.where(one, 1, 0)
    return jnp.minimum(t, terms).astype(jnp.int32)


# --------------------------------------------------------------------------- the fit


def _rays_distorted(qn, cn, fn, k, a):
    """Undistorted camera rays ``[N, 3]`` of normalised points ``qn [N, 2]`` (``(xy - c0) / f0``), the norm
    of the unnormalised ray, the offsets ``p = qn - cn``, ``rho^2`` and the radial factor. ``a = f0 /
    scale`` turns normalised offsets into half-widths."""
    p = qn - cn
    rho2 = a * a * jnp.sum(p * p, -1)
    fac = _radial_factor(rho2, k[0], k[1])
    n = jnp.concatenate([p * fac[:, None], jnp.broadcast_to(fn, qn.shape[:1])[:, None]], axis=-1)
    d, nn = _normalise(n)
    return d, nn, p, rho2, fac


def _normal_equations(rot, qn, vn, w, cn, fn, k, a):
    """Gauss-Newton normal matrix ``h [8, 8]`` and gradient ``g [8]`` of ``sum w |rot^T v - d(f, c, k)|^2``
    in (omega [3], f, cx, cy, k1, k2), ``rot <- rot exp([omega]x)`` (normalised units)."""
    u = _mat3_apply(vn, rot)
    d, nn, p, rho2, fac = _rays_distorted(qn, cn, fn, k, a)
    e = u - d
    inv_n = _safe_div(1.0, nn)[:, None]
    zero = jnp.zeros_like(u[:, 0])

    def col(t):  # d(-ray)/d(theta) for an unnormalised-ray derivative t [N, 3]
        return -(t - d * jnp.sum(d * t, -1, keepdims=True)) * inv_n

    dfac = k[0] + 2.0 * k[1] * rho2  # d(fac)/d(rho^2)
    g2 = 2.0 * a * a * dfac
    # du/dp = fac I + 2 a^2 fac' p p^T; the centre enters as p = qn - cn
    du_dcx = -jnp.stack([fac + g2 * p[:, 0] ** 2, g2 * p[:, 0] * p[:, 1], zero], -1)
    du_dcy = -jnp.stack([g2 * p[:, 0] * p[:, 1], fac + g2 * p[:, 1] ** 2, zero], -1)
    cols = [
        jnp.stack([zero, u[:, 2], -u[:, 1]], -1),
        jnp.stack([-u[:, 2], zero, u[:, 0]], -1),
        jnp.stack([u[:, 1], -u[:, 0], zero], -1),
        col(jnp.stack([zero, zero, jnp.ones_like(zero)], -1)),
        col(du_dcx),
        col(du_dcy),
        col(jnp.concatenate([p * rho2[:, None], zero[:, None]], -1)),
        col(jnp.concatenate([p * (rho2 * rho2)[:, None], zero[:, None]], -1)),
    ]
    jac = jnp.stack(cols)  # [8, N, 3]
    wj = jac * w[None, :, None]
    h = jnp.sum(wj[:, None] * jac[None], axis=(2, 3))
    g = jnp.sum(wj * e[None], axis=(1, 2))
    return h, g


def _masked_inverse_scaled(h, free):
    """``(inv, scale)``: the inverse of the Jacobi-scaled ``h`` restricted to the ``free`` parameters (frozen
    rows and columns the identity), and the scale: ``h^-1`` on the free block is ``scale inv scale``."""
    scale = jax.lax.rsqrt(jnp.maximum(jnp.diagonal(h), 1e-30))
    hs = h * scale[:, None] * scale[None, :]
    return hs * free[:, None] * free[None, :] + jnp.diag(1.0 - free), scale


def _gn_step_distorted(rot, qn, vn, w, cn, fn, k, a, free):
    """One Gauss-Newton step in (omega [3], f, cx, cy, k1, k2); ``free [8]`` masks the parameters.
    Jacobi-scaled normal matrix, a singular system gives a zero step (as
    :func:`mvdt_jax.attitude._gn_step`)."""
    h, g = _normal_equations(rot, qn, vn, w, cn, fn, k, a)
    hs, scale = _masked_inverse_scaled(h, free)
    delta = -scale * jnp.linalg.solve(hs, g * scale * free)
    return jnp.where(jnp.all(jnp.isfinite(delta)), delta, jnp.zeros_like(delta))


def _edge_sigma(carry, qn, vn, w, a, free, f0, rho_ref):
    """Standard error (input units) of the fitted camera's radial mapping at ``rho_ref`` half-widths from
    the centre: the angle of the ray of an observed point there, propagated from the covariance of (f, k1,
    k2) (``sigma^2 (J^T W J)^-1``, ``sigma^2`` the ray cost per degree of freedom, two per star), times
    the focal length's px per radian there. What a term the stars do not determine costs at the edge."""
    rot, cn, fn, k = carry
    h, _ = _normal_equations(rot, qn, vn, w, cn, fn, k, a)
    e = _mat3_apply(vn, rot) - _rays_distorted(qn, cn, fn, k, a)[0]
    dof = 2.0 * jnp.sum((w > 0).astype(w.dtype)) - jnp.sum(free)
    sigma2 = _safe_div(jnp.sum(w * jnp.sum(e * e, -1)), jnp.maximum(dof, 1.0))
    hs, scale = _masked_inverse_scaled(h, free)
    cov = sigma2 * scale[:, None] * jnp.linalg.inv(hs) * scale[None, :] * free[:, None] * free[None, :]
    r = rho_ref / a  # normalised offset of the point
    rho2 = rho_ref * rho_ref
    r_u = r * _radial_factor(rho2, k[0], k[1])
    den = r_u * r_u + fn * fn
    zero = jnp.zeros((), qn.dtype)
    grad = jnp.stack([zero, zero, zero, -r_u / den, zero, zero, fn / den * r * rho2,
                      fn / den * r * rho2 * rho2])
    var = jnp.sum(grad[:, None] * cov * grad[None, :])
    sig = jnp.sqrt(jnp.maximum(var, 0.0)) * f0 * den / fn  # d(r)/d(theta) = f (1 + tan^2 theta)
    return jnp.where(jnp.isfinite(sig), sig, jnp.inf)


def fit_attitude_distorted_one(xy, v, w, *, width, height=None, centre_xy=None, fit_centre: bool = False,
                               terms: int = 1, n_iter: int | None = None, min_matches: int = MIN_MATCHES,
                               min_aspect: float = MIN_ASPECT,
                               centre_min_matches: int = 4) -> DistortedAttitude:
    """Fit the camera of ONE map with radial distortion (pure ``jnp``, fixed shapes: call it inside
    ``jit``/``vmap``).

    Args:
        xy ``[N, 2]``, v ``[N, 3]``, w ``[N]``, centre_xy, fit_centre, min_matches, min_aspect,
            centre_min_matches: as :func:`mvdt_jax.attitude.fit_attitude_one`;
        width: frame width in input units (scalar, required): ``scale = width / 2`` is the unit of ``rho``,
            and ``fov_deg`` is across it;
        height: frame height (scalar; None: a square frame): the corners, ``hypot(width, height) / width``
            half-widths from the centre, are where ``edge_sigma`` is evaluated (or the outermost star,
            if further): a term must be determined out to where catalog stars will be projected;
        terms: radial terms to fit (static): 1 (k1) or 2 (k1, k2); fewer where the stars do not
            determine them (``n_terms``; module docstring);
        n_iter: iterations (static; ``None``: ``N_ITER_DISTORTION``).
    Returns:
        :class:`DistortedAttitude`.
    """
    if terms not in (1, 2):
        raise ValueError(f"terms must be 1 or 2, got {terms!r}")
    if width is None:
        raise ValueError("width (the frame width, input units) is required: it sets the distortion's scale")
    n_iter = N_ITER_DISTORTION if n_iter is None else int(n_iter)
    dt = jnp.float32
    xy = jnp.asarray(xy, dt)
    v = jnp.asarray(v, dt)
    w = jnp.asarray(w).astype(dt)
    w = jnp.where(jnp.isfinite(w) & (w > 0), w, 0.0)
    v = jnp.where(jnp.all(jnp.isfinite(v), -1, keepdims=True), v, 0.0)
    vn, vnorm = _normalise(v)
    has_vec = vnorm > 0.5
    vn = jnp.where(has_vec[:, None], vn, 0.0)
    xy_ok = jnp.all(jnp.isfinite(xy), -1)
    w = jnp.where(has_vec & xy_ok, w, 0.0)
    used = w > 0
    n_used = jnp.sum(used).astype(jnp.int32)
    xy = jnp.where(xy_ok[:, None], xy, 0.0)
    width = jnp.asarray(width, dt)
    scale = 0.5 * width

    # 1. the similarity start of the pinhole fit
    mean_v, mean_norm = _normalise(jnp.sum(w[:, None] * vn, 0))
    mean_v = jnp.where(mean_norm > 0, mean_v, jnp.array([0.0, 0.0, 1.0], dt))
    e1, e2 = tangent_basis(mean_v, jnp, zero_guard=True)
    z = vn @ mean_v
    front0 = z > 1e-3
    zs = jnp.where(front0, z, 1.0)
    t = jnp.stack([vn @ e1, vn @ e2], -1) / zs[:, None]
    f0, _, b0 = _similarity(xy, t, jnp.where(front0, w, 0.0))
    f0 = jnp.where(jnp.isfinite(f0) & (f0 > 0), f0, 1.0)
    c0 = b0 if centre_xy is None else jnp.asarray(centre_xy, dt).reshape(2)
    c0 = jnp.where(jnp.isfinite(c0), c0, 0.0)
    qn = (xy - c0) / f0
    a = _safe_div(f0, scale)

    # 2. which terms the geometry of the stars determines (radii about the starting centre)
    rho2_start = a * a * jnp.sum(qn * qn, -1)
    n_terms = distortion_terms(rho2_start, w, terms)
    corner = jnp.sqrt(2.0) if height is None else jnp.hypot(width, jnp.asarray(height, dt)) / width
    rho_ref = jnp.maximum(jnp.sqrt(jnp.max(jnp.where(used, rho2_start, 0.0))), corner)
    centre_free = 1.0 if fit_centre else 0.0
    if fit_centre:
        centre_free = jnp.where(n_used >= centre_min_matches, 1.0, 0.0)

    def free_of(n_terms):
        return jnp.stack([jnp.ones((), dt)] * 4 + [jnp.asarray(centre_free, dt)] * 2
                         + [(n_terms >= 1).astype(dt), (n_terms >= 2).astype(dt)])

    free = free_of(n_terms)

    def take(carry, delta, free):
        rot, cn, fn, k = carry
        rot = _orthonormalise(_mat3_apply(rot, _rotvec_to_matrix(delta[:3])))
        fn = jnp.clip(fn + delta[3], 0.5, 2.0)
        cn = jnp.clip(cn + delta[4:6], -1.0, 1.0)
        k = jnp.clip(k + delta[6:8], -K_MAX, K_MAX) * free[6:8]
        return rot, cn, fn, k

    def cost(carry):
        rot, cn, fn, k = carry
        e = _mat3_apply(vn, rot) - _rays_distorted(qn, cn, fn, k, a)[0]
        return jnp.sum(w * jnp.sum(e * e, -1))

    def body(wahba, carry, free):
        rot, cn, fn, k = carry
        if wahba:
            rot = wahba_svd(vn, _rays_distorted(qn, cn, fn, k, a)[0], w)
        carry = (rot, cn, fn, k)
        delta = _gn_step_distorted(rot, qn, vn, w, cn, fn, k, a, free)
        # the step, or a fraction of it, whichever lowers the cost most (0: none does): with a free centre
        # on a narrow field the system is nearly singular (a centre shift is nearly a turn) and a full
        # step can overshoot along that direction, which the pinhole fit's clips alone do not stop
        trials = jax.vmap(lambda f: take(carry, f * delta, free))(jnp.asarray(STEP_FRACTIONS, dt))
        best = jnp.argmin(jax.vmap(cost)(trials))
        return jax.tree_util.tree_map(lambda t: t[best], trials)

    carry = (jnp.eye(3, dtype=dt), jnp.zeros(2, dt), jnp.ones((), dt), jnp.zeros(2, dt))
    n_wahba = min(N_WAHBA, n_iter)
    carry = jax.lax.fori_loop(0, n_wahba, lambda _, c: body(True, c, free), carry)
    carry = jax.lax.fori_loop(n_wahba, n_iter, lambda _, c: body(False, c, free), carry)
    if n_iter == 0:
        rot, cn, fn, k = carry
        carry = (wahba_svd(vn, _rays_distorted(qn, cn, fn, k, a)[0], w), cn, fn, k)
    # 3. statistics: the highest term is dropped (and the rest refitted) while the stars leave the edge of
    # the mapping uncertain by more than DIST_MAX_EDGE_SIGMA (a noisy k2 can swing the corners by tens of
    # pixels while it fits the stars no worse)
    for _ in range(terms):
        sig = _edge_sigma(carry, qn, vn, w, a, free, f0, rho_ref)
        n_terms = jnp.where((n_terms > 0) & (sig > DIST_MAX_EDGE_SIGMA), n_terms - 1, n_terms)
        free = free_of(n_terms)
        rot, cn, fn, k = carry
        carry = jax.lax.fori_loop(0, N_REFIT, partial(lambda fr, _, c: body(False, c, fr), free),
                                  (rot, cn, fn, k * free[6:8]))
    edge_sigma = _edge_sigma(carry, qn, vn, w, a, free, f0, rho_ref)
    rot, cn, fn, k = carry
    d = _rays_distorted(qn, cn, fn, k, a)[0]

    # 4. outputs (as fit_attitude_one's)
    focal = fn * f0
    centre = c0 + cn * f0
    s = d @ rot.T
    resid = jnp.where(has_vec, _angle_arcsec(s, vn), NO_VECTOR_RESIDUAL_ARCSEC)
    rms = jnp.sqrt(_safe_div(jnp.sum(w * resid**2), jnp.sum(w)))
    bore = rot[:, 2]
    ra, dec = _radec_deg(bore)
    be1, be2 = tangent_basis(bore, jnp, zero_guard=True)
    roll = jnp.mod(jnp.degrees(jnp.arctan2(rot[:, 0] @ be2, rot[:, 0] @ be1)), 360.0)
    quat = matrix_to_quaternion(rot)
    plate = _safe_div(1.0, focal)
    fov = jnp.degrees(2.0 * jnp.arctan(0.5 * width * plate))
    in_front = jnp.all(jnp.where(used, (vn @ rot)[:, 2] > 0, True))
    finite = (jnp.all(jnp.isfinite(rot)) & jnp.isfinite(focal) & jnp.all(jnp.isfinite(centre))
              & jnp.all(jnp.isfinite(resid)) & jnp.isfinite(rms) & jnp.isfinite(fov) & (focal > 0)
              & jnp.all(jnp.isfinite(k)) & (scale > 0))
    ok = (n_used >= min_matches) & (_aspect(xy, w) >= min_aspect) & in_front & finite & (mean_norm > 0)

    def clean(x, default):
        return jnp.where(finite, x, jnp.asarray(default, x.dtype))

    return DistortedAttitude(
        rotation=clean(rot, jnp.eye(3, dtype=dt)),
        quaternion=clean(quat, jnp.array([0.0, 0.0, 0.0, 1.0], dt)),
        ra_deg=clean(ra, 0.0), dec_deg=clean(dec, 0.0), roll_deg=clean(roll, 0.0),
        focal=clean(focal, 0.0), plate_scale=clean(plate, 0.0),
        plate_scale_arcsec=clean(plate * ARCSEC_PER_RAD, 0.0), fov_deg=clean(fov, 0.0),
        centre_xy=clean(centre, jnp.zeros(2, dt)),
        residual_arcsec=clean(resid, jnp.full_like(resid, NO_VECTOR_RESIDUAL_ARCSEC)),
        rms_arcsec=clean(rms, 0.0), n_used=n_used, ok=ok,
        k1=clean(k[0], 0.0), k2=clean(k[1], 0.0), scale=jnp.where(jnp.isfinite(scale), scale, 0.0),
        n_terms=jnp.where(finite, n_terms, 0).astype(jnp.int32),
        edge_sigma=clean(jnp.where(jnp.isfinite(edge_sigma), edge_sigma, -1.0), -1.0),
    )


@partial(jax.jit, static_argnames=("fit_centre", "terms", "n_iter", "min_matches", "min_aspect"))
def _fit_batch(xy, v, w, width, height, centre_xy, fit_centre, terms, n_iter, min_matches, min_aspect):
    def one(x, vv, ww, wd, ht, c):
        return fit_attitude_distorted_one(x, vv, ww, width=wd, height=ht, centre_xy=c, fit_centre=fit_centre,
                                          terms=terms, n_iter=n_iter, min_matches=min_matches,
                                          min_aspect=min_aspect)

    return jax.vmap(one)(xy, v, w, width, height, centre_xy)


def fit_attitude_distorted(xy, v, w, width, centre_xy=None, *, height=None, fit_centre: bool = False,
                           terms: int = 1, n_iter: int = N_ITER_DISTORTION, min_matches: int = MIN_MATCHES,
                           min_aspect: float = MIN_ASPECT) -> DistortedAttitude:
    """Batched, jit-compiled :func:`fit_attitude_distorted_one` (one compilation per shape and static option).

    Args:
        xy ``[B, N, 2]`` (or one map ``[N, 2]``), v ``[B, N, 3]``, w ``[B, N]``: as
            :func:`mvdt_jax.attitude.fit_attitude`;
        width: a scalar or ``[B]``: frame width (input units), required (the distortion's scale);
        centre_xy: None, ``[2]`` or ``[B, 2]``; height: None (square frames), a scalar or ``[B]``;
        terms: 1 or 2.
    Returns:
        :class:`DistortedAttitude` with a leading ``[B]`` axis (none for a single ``[N, 2]`` map).
    """
    if terms not in (1, 2):
        raise ValueError(f"terms must be 1 or 2, got {terms!r}")
    if width is None:
        raise ValueError("width (the frame width, input units) is required: it sets the distortion's scale")
    xy = jnp.asarray(xy, jnp.float32)
    single = xy.ndim == 2
    if single:
        xy = xy[None]
    if xy.ndim != 3 or xy.shape[-1] != 2:
        raise ValueError(f"xy must be [N, 2] or [B, N, 2], got {xy.shape}")
    b, n = xy.shape[:2]
    if np.size(v) != b * n * 3 or np.size(w) != b * n:
        raise ValueError(f"v and w must be [B, N, 3] and [B, N] for xy {tuple(xy.shape)}, got {np.shape(v)} "
                         f"and {np.shape(w)}")
    v = jnp.asarray(v, jnp.float32).reshape(b, n, 3)
    w = jnp.asarray(w).astype(jnp.float32).reshape(b, n)
    width = jnp.broadcast_to(jnp.asarray(width, jnp.float32), (b,))
    height = None if height is None else jnp.broadcast_to(jnp.asarray(height, jnp.float32), (b,))
    centre_xy = None if centre_xy is None else jnp.broadcast_to(jnp.asarray(centre_xy, jnp.float32), (b, 2))
    att = _fit_batch(xy, v, w, width, height, centre_xy, bool(fit_centre), int(terms), int(n_iter),
                     int(min_matches), float(min_aspect))
    return jax.tree_util.tree_map(lambda x: x[0], att) if single else att


# --------------------------------------------------------------------------- companions


def distorted_camera_rays(att: DistortedAttitude, xy):
    """Undistorted unit camera rays ``[..., N, 3]`` of observed points ``xy [..., N, 2]``."""
    xy = jnp.asarray(xy, jnp.float32)
    du = undistort_offsets(xy - att.centre_xy[..., None, :], att.k1, att.k2, att.scale)
    f = jnp.broadcast_to(att.focal[..., None, None], du.shape[:-1] + (1,))
    return _normalise(jnp.concatenate([du, f], -1))[0]


def project_catalog_distorted(att: DistortedAttitude, unit_vectors):
    """Observed (distorted) positions of sky unit vectors ``[K, 3]`` (or ``[..., K, 3]``).

    Returns ``(xy [..., K, 2], valid [..., K])``: input units of the fit; ``valid`` False for stars at or
    behind the image plane or beyond the fold of the distortion polynomial (their ``xy`` is 0)."""
    rot, v = att.rotation, jnp.asarray(unit_vectors, jnp.float32)
    u = (v[..., :, 0:1] * rot[..., None, 0, :] + v[..., :, 1:2] * rot[..., None, 1, :]
         + v[..., :, 2:3] * rot[..., None, 2, :])
    in_front = u[..., 2] > 1e-6
    uz = jnp.where(in_front, u[..., 2], 1.0)
    du = att.focal[..., None, None] * u[..., :2] / uz[..., None]
    dd, inv_ok = distort_offsets(du, att.k1, att.k2, att.scale)
    valid = in_front & inv_ok
    return jnp.where(valid[..., None], att.centre_xy[..., None, :] + dd, 0.0), valid
