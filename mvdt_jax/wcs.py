"""FITS TAN WCS of a solved frame, and astrometry.net's solutions read as reference cameras.

Camera convention (the project's, for a physical, unmirrored image as image libraries read it):

- pixel ``(x_px, y_px)``, 0-based, x = column (right), y = row (**down**), pixel centres at integers
  (the centre of the top-left pixel is ``(0, 0)``);
- camera frame: X along +x, Y along +y (down), Z = X x Y = the boresight, looking out into the scene;
- a pixel's camera ray is ``d = normalise(x - cx, y - cy, f)`` with the optical centre ``(cx, cy)``
  and the focal length ``f`` in px; ``rotation [3, 3]`` (camera -> J2000) maps it to the sky,
  ``s = rotation @ d``; its columns are the camera X, Y, Z axes in J2000.

For this pinhole model the FITS TAN projection is exactly linear: with ``b`` the Z column and
``(e, n)`` the east/north basis at ``b`` (:func:`mvdt_jax.geometry.tangent_basis`), the intermediate
world coordinates ``(s.e, s.n) / s.b`` (radians) are ``(1 / f) [[X.e, Y.e], [X.n, Y.n]] @ (x - cx,
y - cy)``. Hence ``CD`` (deg/px) is ``(180 / pi) / f`` times that matrix, ``CRPIX = (cx + 1, cy + 1)``
(FITS pixels are 1-based: astropy's ``origin=1``; ``origin=0`` gives this module's 0-based pixels),
``CRVAL`` the RA/Dec of ``b``, and ``det(CD) = (180 / pi / f)^2 (X x Y).(e x n) > 0`` for a physical
camera (a mirrored frame, e.g. one whose rows were flipped, has ``det(CD) < 0``). At a pole FITS takes
east along the meridian ``CRVAL1``; :func:`tan_wcs_header` then writes ``CRVAL1 = 270`` so that it is
``tangent_basis``'s fallback (+x) and ``roll_deg`` reads as in :mod:`mvdt_jax.attitude`.

RA/Dec are J2000 / ICRS degrees throughout; FK5 J2000 headers (astrometry.net writes ``EQUINOX 2000``
without ``RADESYS``) are read as ICRS (the frames differ by tens of milliarcseconds).
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import warnings
from typing import NamedTuple

import numpy as np
from astropy.io import fits
from astropy.time import Time
from astropy.wcs import WCS, FITSFixedWarning

from mvdt_jax.geometry import radec_to_unit, tangent_basis, unit_to_radec

ARCSEC_PER_RAD = 180.0 / np.pi * 3600.0
SIP_INVERSE_TOL_PX = 1e-3  # largest error of the fitted inverse SIP polynomials (AP/BP) over the frame
ORTHONORMAL_TOL = 1e-4  # |R^T R - I| accepted as a rotation; float32 attitudes sit far below it


class WcsCamera(NamedTuple):
    """The pinhole camera of a TAN WCS (the project's pixel convention, see the module docstring).

    rotation ``[3, 3] float64``: camera -> J2000, columns = camera X, Y, Z axes; orthogonal, with
        ``det = parity`` (a mirrored WCS gives a reflection: ``rotation @ d`` is still each pixel's sky
        direction, but flip y to get a proper rotation);
    focal_px: focal length in px (``1 / plate scale`` in rad/px, geometric mean of the two axes);
    centre_px ``[2]``: 0-based pixel of the boresight (``CRPIX - 1``);
    ra_deg, dec_deg: the boresight (``CRVAL``); roll_deg in ``[0, 360)``: angle from east to the camera
        X axis, counter-clockwise towards north (as :class:`mvdt_jax.attitude.Attitude`);
    plate_scale_arcsec_per_px: at the centre, ``ARCSEC_PER_RAD / focal_px``;
    fov_deg: horizontal field of view across the width, ``2 atan(width / (2 focal))``; NaN when the
        width is unknown;
    parity: +1 physical (``det CD > 0`` in column/row pixels), -1 mirrored;
    skew: ``1 - sigma_min / sigma_max`` of the CD matrix, 0 for a scaled rotation (the pinhole model
        keeps only its nearest scaled rotation);
    width_px, height_px: the frame size (``IMAGEW``/``IMAGEH``, ``NAXISn`` or the caller's), 0 when unknown.
    """

    rotation: np.ndarray
    focal_px: float
    centre_px: np.ndarray
    ra_deg: float
    dec_deg: float
    roll_deg: float
    plate_scale_arcsec_per_px: float
    fov_deg: float
    parity: int
    skew: float
    width_px: int = 0
    height_px: int = 0


class AstrometryNetSolution(NamedTuple):
    """An astrometry.net solution: its ``.wcs`` file as a camera, and its ``.corr`` matches.

    camera: :class:`WcsCamera` of the ``.wcs`` file (linear TAN part; SIP terms ignored);
    width_px, height_px: the solved image's size (``IMAGEW``/``IMAGEH``);
    field_xy_px ``[M, 2] float64``: matched field (image) stars, 0-based pixels (the ``.corr``
        columns ``field_x``/``field_y`` minus 1); ``[0, 2]`` without a ``.corr`` file;
    index_radec_deg ``[M, 2] float64``: their index (catalog) stars' RA/Dec (``index_ra``/``index_dec``);
    match_weight ``[M] float64``: astrometry.net's match probability of each pair (``match_weight``;
        NaN when the table lacks it) -- loose matches near the tolerance have low weights;
    header: the ``.wcs`` header as read (SIP terms included; :func:`project_radec` uses them).
    """

    camera: WcsCamera
    width_px: int
    height_px: int
    field_xy_px: np.ndarray
    index_radec_deg: np.ndarray
    match_weight: np.ndarray
    header: fits.Header


# --------------------------------------------------------------------------- helpers


def _orthonormal(rotation) -> np.ndarray:
    """``[3, 3]`` orthogonal matrix (proper or a reflection), re-orthonormalised in float64."""
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise ValueError(f"rotation must be a finite [3, 3] matrix, got shape {r.shape}")
    err = np.abs(r.T @ r - np.eye(3)).max()
    if err > ORTHONORMAL_TOL:
        raise ValueError(f"rotation is not orthonormal (max |R^T R - I| = {err:.2e})")
    u, _, vt = np.linalg.svd(r)
    return u @ vt  # nearest orthogonal matrix; keeps the sign of the determinant


def _as_wcs(obj) -> WCS:
    """A celestial 2-axis :class:`astropy.wcs.WCS` from a Header, a WCS or a FITS file path."""
    if isinstance(obj, (str, os.PathLike)):
        obj = _read_header(obj)
    if isinstance(obj, WCS):
        w = obj.deepcopy()
    elif isinstance(obj, fits.Header):
        with warnings.catch_warnings():
            # a header-only primary HDU (NAXIS = 0) with a 2-axis WCS is what astrometry.net writes
            warnings.simplefilter("ignore", FITSFixedWarning)
            w = WCS(obj)
    else:
        raise ValueError(f"expected an astropy Header, WCS or FITS path, got {type(obj).__name__}")
    if not w.has_celestial:
        raise ValueError("the WCS has no celestial (RA/Dec) axes")
    w = w.celestial
    w.wcs.set()
    ctype = [c.upper() for c in w.wcs.ctype]
    if not (ctype[w.wcs.lng].startswith("RA--") and ctype[w.wcs.lat].startswith("DEC-")):
        raise ValueError(f"expected equatorial RA/Dec axes, got CTYPE {ctype}")
    if any(c[5:8] != "TAN" for c in ctype):
        raise ValueError(f"expected a TAN (gnomonic) projection, got CTYPE {ctype}")
    radesys = w.wcs.radesys.strip().upper()
    if radesys not in ("", "ICRS", "FK5") or (radesys == "FK5" and abs(w.wcs.equinox - 2000.0) > 1e-6):
        raise ValueError(f"expected ICRS or FK5 J2000 coordinates, got RADESYS {radesys!r} "
                         f"EQUINOX {w.wcs.equinox}")
    return w


def _read_header(path) -> fits.Header:
    try:
        return fits.getheader(os.fspath(path), 0)
    except OSError as exc:
        raise OSError(f"cannot read FITS file '{path}': {exc.strerror or exc}") from exc


def _meridian_basis(ra_deg: float, dec_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """East/north unit vectors ``[3]`` at (ra, dec) as FITS defines them: along the parallel and the
    meridian of ``ra``. Equal to :func:`mvdt_jax.geometry.tangent_basis` except at a pole, where FITS
    takes the limit along the meridian ``CRVAL1`` and ``tangent_basis`` falls back to east = +x."""
    ra, dec = np.deg2rad(ra_deg), np.deg2rad(dec_deg)
    east = np.array([-np.sin(ra), np.cos(ra), 0.0])
    north = np.array([-np.sin(dec) * np.cos(ra), -np.sin(dec) * np.sin(ra), np.cos(dec)])
    return east, north


def _intermediate_matrix_rad(w: WCS) -> np.ndarray:
    """``[2, 2]`` rad/px: (east, north) tangent-plane coordinates per (x, y) pixel step at CRPIX."""
    m = np.asarray(w.pixel_scale_matrix, dtype=np.float64)  # CD, PC * CDELT or CROTA, world rows
    if w.wcs.lng == 1:  # DEC first: put RA's row first
        m = m[::-1]
    # LONPOLE phi_p is the native longitude of the celestial north pole; the native longitude of an
    # intermediate point (x, y) is arg(-y, x), so north is (sin phi_p, -cos phi_p) and east is the
    # direction 90 deg clockwise from it (180 deg, the TAN default, leaves x east and y north)
    phi_p = np.deg2rad(w.wcs.lonpole)
    east = np.array([-np.cos(phi_p), -np.sin(phi_p)])
    north = np.array([np.sin(phi_p), -np.cos(phi_p)])
    return np.deg2rad(np.stack([east, north]) @ m)


def _frame_size(header: fits.Header | None, w: WCS, width_px, height_px) -> tuple[int, int]:
    size = []
    for given, key, naxis, axis in ((width_px, "IMAGEW", "NAXIS1", 0), (height_px, "IMAGEH", "NAXIS2", 1)):
        value = given
        if value is None and header is not None:
            value = header.get(key) or (header.get(naxis) if header.get("NAXIS", 0) >= 2 else None)
        if value is None and w.pixel_shape is not None:
            value = w.pixel_shape[axis]
        value = 0 if value is None else int(value)
        if value < 0:
            raise ValueError(f"frame size must be non-negative, got {key} = {value}")
        size.append(value)
    return size[0], size[1]


# --------------------------------------------------------------------------- public API


def tan_wcs_header(rotation, focal_px, centre_px, width_px, height_px, *, date_obs=None,
                   extra=None, k1=0.0, k2=0.0, distortion_scale_px=None) -> fits.Header:
    """FITS TAN WCS header of a solved frame (TAN-SIP with radial distortion).

    rotation ``[3, 3]``: camera -> J2000 (columns = camera X, Y, Z); a reflection (mirrored camera)
        is accepted and gives ``det(CD) < 0``;
    focal_px: focal length in px; centre_px ``[2]``: 0-based optical centre ``(cx, cy)`` in px;
    width_px, height_px: frame size in px (``IMAGEW``/``IMAGEH``);
    date_obs: optional observation time (ISO string, :class:`datetime.datetime` or astropy ``Time``)
        written as ``DATE-OBS``;
    extra: optional mapping of further keywords, ``{key: value}`` or ``{key: (value, comment)}``;
    k1, k2: radial distortion of :mod:`mvdt_jax.distortion` (undistortion ``delta (1 + k1 rho^2 +
        k2 rho^4)`` about the optical centre, ``rho = |delta| / distortion_scale_px``; default scale: half
        the width, as :class:`mvdt_jax.distortion.DistortedAttitude.scale` of a fit in pixels). Both 0
        (the default): the header is exactly the TAN header of before.

    Returns a header with ``CTYPE RA---TAN/DEC--TAN``, ``CUNIT deg``, ``CRVAL`` (boresight RA/Dec),
    ``CRPIX = centre + 1``, ``CD1_1..CD2_2`` (deg/px), ``RADESYS ICRS``, ``EQUINOX 2000``, ``IMAGEW``/
    ``IMAGEH``; ``astropy.wcs.WCS(header)`` reproduces the pinhole model exactly. With distortion,
    ``CTYPE`` ends in ``-SIP`` and the SIP terms of :func:`sip_radial_coefficients` follow (forward
    ``A``/``B``, exact; inverse ``AP``/``BP`` a fitted odd polynomial, its largest error over the frame in
    a ``COMMENT``; :func:`sip_radial_inverse`); ``all_pix2world`` gives the distorted camera's rays.
    """
    r = _orthonormal(rotation)
    f = float(focal_px)
    if not (np.isfinite(f) and f > 0):
        raise ValueError(f"focal_px must be finite and positive, got {focal_px}")
    c = np.asarray(centre_px, dtype=np.float64)
    if c.shape != (2,) or not np.all(np.isfinite(c)):
        raise ValueError(f"centre_px must be 2 finite numbers, got {centre_px}")
    w_px, h_px = int(width_px), int(height_px)
    if w_px <= 0 or h_px <= 0:
        raise ValueError(f"frame size must be positive, got {width_px} x {height_px}")
    k1, k2 = float(k1), float(k2)
    if not (np.isfinite(k1) and np.isfinite(k2)):
        raise ValueError(f"k1, k2 must be finite, got {k1}, {k2}")
    sip = None
    if k1 != 0.0 or k2 != 0.0:
        scale = 0.5 * w_px if distortion_scale_px is None else float(distortion_scale_px)
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"distortion_scale_px must be finite and positive, got {distortion_scale_px}")
        corners = np.array([[0.0, 0.0], [w_px - 1.0, 0.0], [0.0, h_px - 1.0], [w_px - 1.0, h_px - 1.0]])
        r_corner = float(np.max(np.hypot(*(corners - c).T)))
        sip = sip_radial_coefficients(k1, k2, scale)
        inverse, inv_order, inv_err = sip_radial_inverse(k1, k2, scale, r_corner)

    x_axis, y_axis, bore = r[:, 0], r[:, 1], r[:, 2]
    ra, dec = (float(v) for v in unit_to_radec(bore))
    if np.hypot(bore[0], bore[1]) < 1e-12:
        # at a pole FITS's east follows the meridian CRVAL1; 270 deg makes it tangent_basis's +x, so
        # roll_deg reads as in mvdt_jax.attitude
        ra = 270.0
    east, north = _meridian_basis(ra, dec)
    cd = np.rad2deg(np.array([[x_axis @ east, y_axis @ east], [x_axis @ north, y_axis @ north]])) / f

    h = fits.Header()
    h["WCSAXES"] = (2, "number of WCS axes")
    if sip is None:
        h["CTYPE1"] = ("RA---TAN", "RA, gnomonic (TAN) projection")
        h["CTYPE2"] = ("DEC--TAN", "Dec, gnomonic (TAN) projection")
    else:
        h["CTYPE1"] = ("RA---TAN-SIP", "RA, gnomonic (TAN) projection + SIP distortion")
        h["CTYPE2"] = ("DEC--TAN-SIP", "Dec, gnomonic (TAN) projection + SIP distortion")
    h["CUNIT1"] = ("deg", "unit of CRVAL1 and CD1_j")
    h["CUNIT2"] = ("deg", "unit of CRVAL2 and CD2_j")
    h["CRVAL1"] = (ra, "[deg] RA of the boresight")
    h["CRVAL2"] = (dec, "[deg] Dec of the boresight")
    h["CRPIX1"] = (float(c[0] + 1.0), "[px] column of the boresight (1-based)")
    h["CRPIX2"] = (float(c[1] + 1.0), "[px] row of the boresight (1-based)")
    h["CD1_1"] = (float(cd[0, 0]), "[deg/px] dRA-direction (east) per column")
    h["CD1_2"] = (float(cd[0, 1]), "[deg/px] dRA-direction (east) per row")
    h["CD2_1"] = (float(cd[1, 0]), "[deg/px] dDec-direction (north) per column")
    h["CD2_2"] = (float(cd[1, 1]), "[deg/px] dDec-direction (north) per row")
    h["RADESYS"] = ("ICRS", "celestial reference system")
    h["EQUINOX"] = (2000.0, "[yr] equinox of the coordinates")
    h["LONPOLE"] = (180.0, "[deg] native longitude of the celestial pole")
    h["IMAGEW"] = (w_px, "image width, in pixels")
    h["IMAGEH"] = (h_px, "image height, in pixels")
    if date_obs is not None:
        if hasattr(date_obs, "isot"):
            date_obs = date_obs.isot
        elif isinstance(date_obs, (_dt.datetime, _dt.date)):
            date_obs = date_obs.isoformat()
        try:
            mjd = Time(str(date_obs), scale="utc").mjd
        except ValueError as exc:
            raise ValueError(f"date_obs {date_obs!r} is not an ISO time (e.g. 2024-05-01T22:00:00)") from exc
        h["DATE-OBS"] = (str(date_obs), "observation time (UTC)")
        h["MJD-OBS"] = (float(mjd), "[d] observation time, MJD")  # else astropy's datfix warns
    if sip is not None:
        order = max(p + q for p, q in sip[0])
        for axis, terms in zip("AB", sip, strict=True):
            h[f"{axis}_ORDER"] = (order, "SIP polynomial order, pixel -> undistorted")
            for (p, q), value in terms.items():
                h[f"{axis}_{p}_{q}"] = value
        for axis, terms in zip(("AP", "BP"), inverse, strict=True):
            h[f"{axis}_ORDER"] = (inv_order, "SIP inverse polynomial order (fitted)")
            for (p, q), value in terms.items():
                h[f"{axis}_{p}_{q}"] = value
    for key, value in (extra or {}).items():
        h[key] = value
    if sip is not None:
        h["COMMENT"] = (f"Radial distortion k1 = {k1:.8g}, k2 = {k2:.8g} in half-widths of {scale:g} px "
                        "(mvdt_jax.distortion).")
        h["COMMENT"] = f"SIP inverse AP/BP: largest error {inv_err:.2g} px out to the frame corners."
        h["COMMENT"] = "TAN-SIP WCS of a solved frame, made by mvdt-jax (pinhole model + radial distortion)."
    else:
        h["COMMENT"] = "TAN WCS of a solved frame, made by mvdt-jax (pinhole model, no SIP)."
    h["COMMENT"] = "Pixels: FITS 1-based convention, centre of the first pixel = (1, 1)."
    return h


def write_wcs(path, header, *, overwrite: bool = True) -> None:
    """Write ``header`` (a :class:`astropy.io.fits.Header` or :class:`astropy.wcs.WCS`) as a FITS file
    with an empty primary HDU, like astrometry.net's ``.wcs`` files; ``WCS(fits.getheader(path))``
    reads it back. Raises ``OSError`` (path not writable, or it exists and not ``overwrite``) or
    ``ValueError`` (not a header, or keywords FITS cannot store) with a one-line message."""
    if isinstance(header, WCS):
        header = header.to_header(relax=True)
    if not isinstance(header, fits.Header):
        raise ValueError(f"expected an astropy Header or WCS, got {type(header).__name__}")
    try:
        hdu = fits.PrimaryHDU(header=header.copy())
        hdu.writeto(os.fspath(path), overwrite=overwrite, output_verify="exception")
    except OSError as exc:
        raise OSError(f"cannot write WCS file '{path}': {exc.strerror or str(exc).splitlines()[0]}") from exc
    except (fits.VerifyError, ValueError) as exc:
        lines = [line for line in str(exc).splitlines() if line.strip()]
        raise ValueError(f"cannot write WCS file '{path}': {lines[-1] if lines else exc}") from exc


def _radial_sip_terms(c_px) -> tuple[dict, dict]:
    """SIP ``(A, B)`` terms ``{(p, q): value}`` of the radial polynomial ``delta sum_j c_j |delta|^(2j)``,
    ``c_px[j - 1]`` the coefficient of ``|delta|^(2j)`` (px^-2j): ``u (u^2 + v^2)^j`` expanded binomially."""
    a, b = {}, {}
    for j, c in enumerate(c_px, start=1):
        if c == 0.0:
            continue
        for i in range(j + 1):
            coef = float(c) * math.comb(j, i)
            a[(2 * i + 1, 2 * (j - i))] = a.get((2 * i + 1, 2 * (j - i)), 0.0) + coef
            b[(2 * i, 2 * (j - i) + 1)] = b.get((2 * i, 2 * (j - i) + 1), 0.0) + coef
    return a, b


def sip_radial_coefficients(k1: float, k2: float, scale_px: float) -> tuple[dict, dict]:
    """Forward SIP terms ``(A, B)``, ``{(p, q): value}``, of the radial undistortion of
    :mod:`mvdt_jax.distortion` about ``CRPIX``: exactly ``A_3_0 = A_1_2 = B_2_1 = B_0_3 = k1 / s^2`` and
    ``A_5_0 = A_1_4 = B_4_1 = B_0_5 = k2 / s^4``, ``A_3_2 = B_2_3 = 2 k2 / s^4`` (``s = scale_px``)."""
    return _radial_sip_terms([k1 / scale_px**2, k2 / scale_px**4])


def sip_radial_inverse(k1: float, k2: float, scale_px: float, r_max_px: float,
                       tol_px: float = SIP_INVERSE_TOL_PX) -> tuple[tuple[dict, dict], int, float]:
    """Inverse SIP terms ``((AP, BP), order, max_error_px)``: the odd radial polynomial ``delta_u (1 +
    sum_j g_j |delta_u|^(2j))`` (``j = 1..m``) least-squares fitted to the exact inverse of the radial
    undistortion out to the observed radius ``r_max_px`` (+5 %), ``m`` the smallest (at most 6) whose
    largest error is below ``tol_px``. Raises ``ValueError`` when the polynomial folds within that radius
    (no one-to-one camera)."""
    rho_d = np.linspace(0.0, 1.05 * r_max_px / scale_px, 2001)
    r2 = rho_d**2
    if np.any(1.0 + 3.0 * k1 * r2 + 5.0 * k2 * r2 * r2 <= 0.0):
        raise ValueError(f"k1 = {k1:g}, k2 = {k2:g} fold the distortion inside the frame (radius "
                         f"{r_max_px:.0f} px, scale {scale_px:g} px)")
    rho_u = rho_d * (1.0 + k1 * r2 + k2 * r2 * r2)
    target = (rho_d - rho_u) * scale_px  # px: distorted minus undistorted radius
    for m in range(1, 7):
        cols = np.stack([rho_u ** (2 * j + 1) * scale_px for j in range(1, m + 1)], -1)
        g, *_ = np.linalg.lstsq(cols, target, rcond=None)
        err = float(np.max(np.abs(cols @ g - target)))
        if err <= tol_px:
            break
    c_px = [gj / scale_px ** (2 * j) for j, gj in enumerate(g, start=1)]
    return _radial_sip_terms(c_px), 2 * m + 1, err


class RadialDistortionFit(NamedTuple):
    """The radial part of a WCS's SIP distortion (:func:`radial_distortion_from_wcs`).

    k1, k2: undistortion coefficients of :mod:`mvdt_jax.distortion` about ``CRPIX``; scale_px: their unit
    of radius (half the width); rms_px, max_px: how far the SIP's forward displacement over the frame
    is from that radial model (0 for a header :func:`tan_wcs_header` wrote; > 0 for a general SIP);
    sip_max_px: the largest SIP displacement over the frame (the distortion's size).
    """

    k1: float
    k2: float
    scale_px: float
    rms_px: float
    max_px: float
    sip_max_px: float


def radial_distortion_from_wcs(header_or_wcs, width_px=None, height_px=None, terms: int = 2,
                               grid: int = 25) -> RadialDistortionFit:
    """Read a (TAN-)SIP WCS's distortion back as the radial model of :mod:`mvdt_jax.distortion`: the
    forward ``A``/``B`` displacement on a ``grid x grid`` pixel grid over the frame, least-squares fitted by
    ``delta (k1 rho^2 + k2 rho^4)`` (``terms`` 1 or 2) about ``CRPIX`` with ``rho`` in half-widths. Exact
    for :func:`tan_wcs_header`'s headers; for another solver's SIP (e.g. astrometry.net's, whose
    ``CRPIX`` need not be the optical centre) the best radial approximation, with its residual. A header
    without SIP gives zeros."""
    if terms not in (1, 2):
        raise ValueError(f"terms must be 1 or 2, got {terms!r}")
    header = header_or_wcs if isinstance(header_or_wcs, fits.Header) else None
    if isinstance(header_or_wcs, (str, os.PathLike)):
        header = _read_header(header_or_wcs)
    w = _as_wcs(header if header is not None else header_or_wcs)
    width, height = _frame_size(header, w, width_px, height_px)
    if width <= 0 or height <= 0:
        raise ValueError("the frame size is unknown: give width_px and height_px")
    scale = 0.5 * width
    if w.sip is None:
        return RadialDistortionFit(0.0, 0.0, scale, 0.0, 0.0, 0.0)
    gx, gy = np.meshgrid(np.linspace(0.0, width - 1.0, grid), np.linspace(0.0, height - 1.0, grid))
    u = gx.ravel() + 1.0 - w.sip.crpix[0]  # SIP's offsets from the 1-based CRPIX
    v = gy.ravel() + 1.0 - w.sip.crpix[1]

    def poly(m):
        p, q = np.nonzero(m)
        return np.sum(m[p, q] * u[:, None] ** p * v[:, None] ** q, axis=1) if len(p) else np.zeros_like(u)
    disp = np.concatenate([poly(w.sip.a), poly(w.sip.b)])
    rho2 = (u**2 + v**2) / scale**2
    cols = np.stack([np.concatenate([u, v]) * np.tile(rho2, 2) ** j for j in range(1, terms + 1)], -1)
    k, *_ = np.linalg.lstsq(cols, disp, rcond=None)
    res = np.hypot(*(cols @ k - disp).reshape(2, -1))
    return RadialDistortionFit(float(k[0]), float(k[1]) if terms == 2 else 0.0, scale,
                               float(np.sqrt(np.mean(res**2))), float(res.max()),
                               float(np.hypot(*disp.reshape(2, -1)).max()))


def camera_from_wcs(header_or_wcs, width_px=None, height_px=None) -> WcsCamera:
    """The pinhole :class:`WcsCamera` of a TAN WCS (``CD``, ``PC`` + ``CDELT`` or ``CROTA``; any
    ``LONPOLE``).

    header_or_wcs: :class:`astropy.io.fits.Header`, :class:`astropy.wcs.WCS` or a FITS file path;
    width_px, height_px: frame size in px when the header has no ``IMAGEW``/``IMAGEH``/``NAXISn``
        (width sets ``fov_deg``).

    Only the linear TAN part is read: SIP distortion terms (``A_p_q``, ``B_p_q``, ...) are ignored, so
    astrometry.net's TAN-SIP solutions are read as their linear TAN part, and ``CRPIX`` -- the
    solution's tangent point, wherever the solver put it -- becomes the optical centre. A CD matrix
    that is not a scaled rotation is replaced by its nearest scaled rotation (``skew`` says how far).
    """
    header = header_or_wcs if isinstance(header_or_wcs, fits.Header) else None
    if isinstance(header_or_wcs, (str, os.PathLike)):
        header = _read_header(header_or_wcs)
    w = _as_wcs(header if header is not None else header_or_wcs)

    a = _intermediate_matrix_rad(w)
    det = float(np.linalg.det(a))
    if not (np.isfinite(det) and det != 0.0):
        raise ValueError("the WCS pixel -> sky matrix is singular")
    u, sv, vt = np.linalg.svd(a)
    q = u @ vt  # nearest orthogonal matrix, det = sign(det a)
    scale_rad = np.sqrt(abs(det))
    focal = 1.0 / scale_rad

    ra0, dec0 = (float(v) for v in w.wcs.crval[[w.wcs.lng, w.wcs.lat]])
    east, north = _meridian_basis(ra0, dec0)
    bore = np.cross(east, north)  # = radec_to_unit(ra0, dec0), exactly orthogonal to the basis
    x_axis = q[0, 0] * east + q[1, 0] * north
    y_axis = q[0, 1] * east + q[1, 1] * north
    rotation = np.stack([x_axis, y_axis, bore], axis=1)
    e_att, n_att = tangent_basis(bore)  # the attitude module's basis (differs from FITS's at a pole)
    roll = float(np.rad2deg(np.arctan2(x_axis @ n_att, x_axis @ e_att)) % 360.0)
    roll = 0.0 if roll >= 360.0 else roll  # a tiny negative angle rounds to 360 in the modulo

    width, height = _frame_size(header, w, width_px, height_px)
    fov = float(np.rad2deg(2.0 * np.arctan(width / (2.0 * focal)))) if width > 0 else float("nan")
    return WcsCamera(
        rotation=rotation, focal_px=float(focal), centre_px=np.asarray(w.wcs.crpix, np.float64) - 1.0,
        ra_deg=ra0 % 360.0, dec_deg=dec0, roll_deg=roll,
        plate_scale_arcsec_per_px=float(scale_rad * ARCSEC_PER_RAD), fov_deg=fov,
        parity=1 if det > 0 else -1, skew=float(1.0 - sv[1] / sv[0]), width_px=width, height_px=height,
    )


def boresight_roll_difference_arcsec(rot_a, rot_b) -> tuple[float, float]:
    """Attitude difference of two cameras ``rot_a``, ``rot_b`` ``[3, 3]`` (camera -> J2000).

    Returns ``(boresight_arcsec, roll_arcsec)``: the angle between the two boresights (Z columns), and
    the roll of ``b`` relative to ``a`` -- the angle from ``a``'s X axis to ``b``'s X axis carried along
    the great circle to ``a``'s boresight, counter-clockwise from east towards north (right-handed
    about the boresight, the sense of ``roll_deg``), wrapped to ``[-180, 180)`` deg. For a rotation about
    the boresight it is ``roll_b - roll_a``; unlike that difference it does not change with the
    meridians' convergence when the boresight moves. NaN roll for opposite boresights.
    """
    a, b = _orthonormal(rot_a), _orthonormal(rot_b)
    za, zb = a[:, 2], b[:, 2]
    axis = np.cross(zb, za)
    sin_t, cos_t = np.linalg.norm(axis), float(zb @ za)
    tilt = np.arctan2(sin_t, cos_t)
    if sin_t < 1e-15 and cos_t < 0:
        return float(tilt * ARCSEC_PER_RAD), float("nan")
    xb = b[:, 0]
    if sin_t > 0:  # Rodrigues: the rotation by tilt about zb x za takes zb to za
        k = axis / sin_t
        xb = xb * cos_t + np.cross(k, xb) * sin_t + k * (k @ xb) * (1.0 - cos_t)
    # right-handed about za (east towards north on the sky), whatever the parity of the cameras
    roll = np.arctan2(np.cross(a[:, 0], xb) @ za, a[:, 0] @ xb)
    roll = (roll + np.pi) % (2.0 * np.pi) - np.pi
    return float(tilt * ARCSEC_PER_RAD), float(roll * ARCSEC_PER_RAD)


def read_astrometry_net(wcs_path, corr_path=None) -> AstrometryNetSolution:
    """Read astrometry.net's ``.wcs`` solution (and optionally its ``.corr`` match table).

    wcs_path: the ``.wcs`` file (header-only FITS, TAN or TAN-SIP; read as its linear TAN part by
        :func:`camera_from_wcs`); the image size comes from its ``IMAGEW``/``IMAGEH`` keywords;
    corr_path: the ``.corr`` FITS table (first binary table); its 1-based ``field_x``/``field_y``
        become 0-based ``field_xy_px [M, 2]``, ``index_ra``/``index_dec`` ``index_radec_deg [M, 2]``
        and ``match_weight`` ``match_weight [M]``.

    Raises ``OSError`` for an unreadable file and ``ValueError`` for a missing keyword or column.
    """
    header = _read_header(wcs_path)
    if "IMAGEW" not in header or "IMAGEH" not in header:
        raise ValueError(f"'{wcs_path}' has no IMAGEW/IMAGEH keywords (not an astrometry.net .wcs file?)")
    width, height = int(header["IMAGEW"]), int(header["IMAGEH"])
    camera = camera_from_wcs(header, width, height)
    field_xy = np.zeros((0, 2))
    index_radec = np.zeros((0, 2))
    weight = np.zeros(0)
    if corr_path is not None:
        try:
            with fits.open(os.fspath(corr_path)) as hdul:
                tables = [hdu for hdu in hdul if isinstance(hdu, fits.BinTableHDU)]
                if not tables:
                    raise ValueError(f"'{corr_path}' has no binary table (not an astrometry.net .corr file?)")
                data = tables[0].data
                names = {n.lower(): n for n in data.columns.names}
                wanted = ("field_x", "field_y", "index_ra", "index_dec")
                missing = [c for c in wanted if c not in names]
                if missing:
                    raise ValueError(f"'{corr_path}' lacks column(s) {', '.join(missing)}; it has "
                                     f"{', '.join(data.columns.names)}")
                cols = [np.asarray(data[names[c]], dtype=np.float64) for c in wanted]
                weight = (np.asarray(data[names["match_weight"]], dtype=np.float64) if "match_weight" in names
                          else np.full(len(data), np.nan))
        except OSError as exc:
            raise OSError(f"cannot read .corr file '{corr_path}': {exc.strerror or exc}") from exc
        field_xy = np.stack([cols[0], cols[1]], axis=-1) - 1.0  # FITS 1-based -> 0-based pixel centres
        index_radec = np.stack([cols[2], cols[3]], axis=-1)
    return AstrometryNetSolution(camera, width, height, field_xy, index_radec, weight, header)


def project_radec(header_or_camera, ra_deg, dec_deg) -> np.ndarray:
    """0-based pixel positions ``[K, 2]`` (column, row) of sky points ``ra_deg``, ``dec_deg`` (``[K]``
    or scalars, broadcast together), for overlays.

    header_or_camera: a :class:`WcsCamera` (the pinhole model), or a Header / WCS / FITS path /
    :class:`AstrometryNetSolution` (through astropy's ``all_world2pix``, SIP included when present).
    Points on the far side of the boresight get NaN.
    """
    ra, dec = np.broadcast_arrays(np.asarray(ra_deg, np.float64), np.asarray(dec_deg, np.float64))
    ra, dec = ra.reshape(-1), dec.reshape(-1)
    v = radec_to_unit(ra, dec)
    if isinstance(header_or_camera, WcsCamera):
        cam = header_or_camera
        d = v @ np.asarray(cam.rotation, np.float64)  # camera-frame rays, rotation^T @ v
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = np.asarray(cam.centre_px, np.float64) + cam.focal_px * d[:, :2] / d[:, 2:3]
        front = d[:, 2] > 0
    else:
        src = header_or_camera
        w = _as_wcs(src.header if isinstance(src, AstrometryNetSolution) else src)
        ra0, dec0 = w.wcs.crval[[w.wcs.lng, w.wcs.lat]]
        front = v @ radec_to_unit(ra0, dec0) > 0
        xy = np.full((ra.size, 2), np.nan)
        if np.any(front):
            world = np.zeros((int(front.sum()), 2))
            world[:, w.wcs.lng], world[:, w.wcs.lat] = ra[front], dec[front]
            xy[front] = w.all_world2pix(world, 0, quiet=True)
    xy[~front] = np.nan
    return xy
