"""The one result type of every identifier: :class:`Solution` (``B`` maps of ``N`` points; a single
``[N, 2]`` map drops the ``B`` axis).

MVDT-SI fills every field inside its kernels (a pytree of arrays: it passes through ``jit``, ``vmap``
and ``tree_map``); the baselines and peers fill what they report and leave the rest at the sentinels of
:func:`host_solution` (``-1``, ``NaN``, ``False``). What only one identifier reports (a peer's status
and solve time, the cascade's stages) is in ``detail``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from . import reasons
from .attitude import ARCSEC_PER_RAD, Attitude


class Solution(NamedTuple):
    """What an identifier says of ``B`` maps of ``N`` points.

    labels ``[B, N] int32``: catalog id of each point, ``-1`` = none (always -1 on padding);
    n_matched ``[B] int32``: points labelled;
    identified ``[B] bool``: the map was identified (MVDT-SI improved mode: it passed the match-count and
    residual tests; a rejected map is reported all -1 rather than wrong);
    reason ``[B] int32``: why the map was or was not identified (:mod:`mvdt_jax.reasons`: 0 identified,
    1 no hypothesis, 2 too few matches, 3 residual, 4 plate scale);
    score ``[B] float32``: s, the winning hypothesis' feature distance (inf when none);
    ref_index ``[B] int32``: observed index of the winning reference M0 (-1 when none);
    ref_view ``[B] int32``: its view (1 or 2; 0 when none);
    ref_star ``[B] int32``: catalog id the winning reference was matched to (-1 when none);
    window_certified ``[B] float32``: fraction of the map's window searches certified equal to
    brute force (1.0 for the brute-force matcher; a search with a large best ``s`` -- a view spoilt
    by a false or missing star -- often cannot be certified, which does not make it wrong);
    strip_certified ``[B] bool``: the strip search of verification provably tested every guide
    neighbour whose box could hold a point (always True with ``strip=0``);
    attitude_ok ``[B] bool``: a camera was fitted to the labelled stars (see :mod:`mvdt_jax.attitude`);
    the fields below are NaN where it is False:
    quaternion ``[B, 4]`` (camera -> J2000, scalar-last), ra_deg, dec_deg, roll_deg ``[B]`` (the
    boresight and the angle from east to the camera X axis), focal ``[B]`` (input units per radian),
    centre_xy ``[B, 2]`` (the image point of the boresight, in the input coordinates), rms_arcsec
    ``[B]`` and residual_arcsec ``[B, N]`` (NaN on unlabelled points);
    mirrored ``[B] bool``: the solution is of the mirror image of the input (``parity="mirrored"``, or
    what ``parity="auto"`` kept). Its attitude is then that of a camera whose image, mirrored, is
    the input: a physical camera cannot have taken such a frame, so never report it as one's pointing;
    detail: what only this identifier reports (``None`` for MVDT-SI; a baseline's or peer's own result;
    the cascade's :class:`~mvdt_jax.cascade.CascadeStats`).
    """

    labels: Any
    n_matched: Any
    score: Any
    ref_index: Any
    ref_view: Any
    ref_star: Any
    window_certified: Any
    strip_certified: Any
    identified: Any
    attitude_ok: Any
    quaternion: Any
    ra_deg: Any
    dec_deg: Any
    roll_deg: Any
    focal: Any
    centre_xy: Any
    rms_arcsec: Any
    residual_arcsec: Any
    reason: Any
    mirrored: Any
    detail: Any = None


def host_solution(labels, identified, *, reason=None, ra_deg=None, dec_deg=None, roll_deg=None,
                  mirrored=None, detail=None) -> Solution:
    """A :class:`Solution` of host arrays for an identifier that reports only labels (``[B, N]``), which
    maps it identified (``[B]``) and, optionally, the reason codes and its boresight and roll (degrees,
    ``[B]``); every other field at its sentinel. ``reason`` defaults to identified / no hypothesis."""
    labels = np.asarray(labels, np.int32)
    b, n = labels.shape
    identified = np.asarray(identified, bool).reshape(b)
    if reason is None:
        reason = np.where(identified, reasons.IDENTIFIED, reasons.NO_HYPOTHESIS)
    nan_b = np.full(b, np.nan, np.float32)

    def deg(x):
        return nan_b.copy() if x is None else np.asarray(x, np.float32).reshape(b)

    ra, dec, roll = deg(ra_deg), deg(dec_deg), deg(roll_deg)
    return Solution(
        labels=labels, n_matched=(labels >= 0).sum(axis=1).astype(np.int32),
        score=np.full(b, np.inf, np.float32), ref_index=np.full(b, -1, np.int32),
        ref_view=np.zeros(b, np.int32), ref_star=np.full(b, -1, np.int32),
        window_certified=np.zeros(b, np.float32), strip_certified=np.zeros(b, bool),
        identified=identified, attitude_ok=np.zeros(b, bool),
        quaternion=np.full((b, 4), np.nan, np.float32), ra_deg=ra, dec_deg=dec, roll_deg=roll,
        focal=nan_b.copy(), centre_xy=np.full((b, 2), np.nan, np.float32), rms_arcsec=nan_b.copy(),
        residual_arcsec=np.full((b, n), np.nan, np.float32), reason=np.asarray(reason, np.int32).reshape(b),
        mirrored=np.zeros(b, bool) if mirrored is None else np.asarray(mirrored, bool).reshape(b),
        detail=detail)


def attitude_of(r: Solution, flip=None) -> Attitude:
    """The camera one map's solution reports (fields without the batch axis), as the
    :class:`~mvdt_jax.attitude.Attitude` the relabelling and projection read, in the frame the kernel
    solved (``flip [2]``: the mirror flip of a mirrored solution, which brings its centre back there).
    Where ``attitude_ok`` is False the camera is an identity with unit focal length."""
    x, y, z, w = (r.quaternion[i] for i in range(4))  # scalar-last
    rot = jnp.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    ok = r.attitude_ok
    rot = jnp.where(ok, rot, jnp.eye(3, dtype=rot.dtype))
    focal = jnp.where(ok, r.focal, 1.0)
    centre = r.centre_xy if flip is None else r.centre_xy * flip
    centre = jnp.where(ok, centre, 0.0)
    zero = jnp.float32(0.0)
    return Attitude(rotation=rot, quaternion=r.quaternion, ra_deg=zero, dec_deg=zero, roll_deg=zero,
                    focal=focal, plate_scale=1.0 / focal, plate_scale_arcsec=ARCSEC_PER_RAD / focal,
                    fov_deg=zero, centre_xy=centre, residual_arcsec=r.residual_arcsec,
                    rms_arcsec=jnp.where(ok, r.rms_arcsec, 0.0), n_used=r.n_matched, ok=ok)
