"""Frames in, identities, attitude and WCS out: the pipeline behind ``python -m mvdt_jax identify``.

A *frame* is one centroid list of one camera image: ``xy_px [N, 2]`` in pixels, x = column (to the
right), y = row (downwards), 0-based with the centre of the top-left pixel at (0, 0) -- what
:func:`mvdt_jax.image.extract_centroids` returns and every image library reads. The camera
(:class:`Camera`) is a pinhole of horizontal field ``fov_deg`` across ``width_px``, its optical axis at
the frame centre unless given. Its parity (SPEC "Parity") is ``"physical"`` for a camera image; a
mirror image (the contest2019 maps) needs ``"mirrored"``; ``"auto"`` tries both.

:func:`solve_frames` identifies many frames of one camera with one call of :func:`mvdt_jax.identify`
(one compilation for the batch), fits the camera to each frame's labelled stars (one batched fit) and
returns a :class:`FrameSolution` per frame: labels, per-point sky directions and residuals, the
attitude, a FITS TAN WCS header and a JSON-ready summary. :class:`Solver` keeps the catalog, the
database and the compiled kernels for repeated calls from Python. A frame that cannot be identified
is reported as such (all labels -1 and a message), never with a guessed answer.
"""

from __future__ import annotations

import functools
import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .config import FRAME_DATABASE, FRAME_PROFILE
from .geometry import unit_to_radec
from .parity import MIRROR_FLIP, PARITIES
from .solvers import MapBatch, MapCamera, MVDTSolver

MIN_ATTITUDE_MATCHES = 3  # identified stars needed to fit (and so to check) an attitude
WARN_RMS_PX = 3.0  # residual RMS (in pixels) above which the labels are flagged as doubtful
WARN_FOV_DEVIATION = 0.05  # |fitted FOV / given FOV - 1| above which the labels are flagged as doubtful
# improved mode for real frames runs config.FRAME_PROFILE on a config.FRAME_DATABASE database: real frames
# lose stars inside the field too; slower per map than the simulation default, which a few frames allow
MAX_RMS_PX = 3.0  # improved mode's residual limit for a frame (in pixels at the centre)
# automatic catalog depth (auto_mag_limit): the grid searched and its bounds (V magnitudes)
DEPTH_STEP_MAG = 0.25
DEPTH_MIN_MAG = 6.0
DEPTH_MAX_MAG = 8.0
MAG_LIMIT_RANGE = (2.0, 12.0)  # what --mag-limit accepts
# the chance test (coincidence_probability): a solution is kept only when random points would match
# as many catalog stars as closely with at most this probability, over all the hypotheses tried
MAX_FALSE_ALARM = 1e-4
CHANCE_RADIUS_RMS = 3.0  # a chance coincidence: a point within this many residual RMS of a star ...
CHANCE_RADIUS_MIN_PX = 1.0  # ... and at least this many pixels


class SolveError(ValueError):
    """A bad option or input of the frame pipeline; the message is one line for the user."""


@dataclass(frozen=True)
class Camera:
    """Pinhole camera of a frame (frozen, validated by :meth:`validate`).

    fov_deg: horizontal field of view across ``width_px`` (degrees);
    width_px, height_px: frame size (pixels);
    centre_px: optical centre ``(x, y)`` in pixel-centre coordinates; ``None`` = the frame centre,
        ``((W - 1) / 2, (H - 1) / 2)`` (= ``(W/2, H/2)`` from the top-left corner of the first pixel);
    parity: ``"physical"`` (a camera image), ``"mirrored"`` or ``"auto"`` (SPEC "Parity");
    fit_centre: fit the optical centre instead of taking ``centre_px`` (needs many stars).
    """

    fov_deg: float
    width_px: int
    height_px: int
    centre_px: tuple | None = None
    parity: str = "physical"
    fit_centre: bool = False

    def validate(self) -> Camera:
        fov = self.fov_deg
        if not (isinstance(fov, int | float) and math.isfinite(fov) and 0 < fov < 90):
            raise SolveError(f"the field of view must be in (0, 90) degrees, got {self.fov_deg!r}")
        for name in ("width_px", "height_px"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                raise SolveError(f"{name} must be a positive integer, got {v!r}")
        if self.parity not in PARITIES:
            raise SolveError(f"parity must be one of {', '.join(PARITIES)}, got {self.parity!r}")
        if self.centre_px is not None:
            c = np.asarray(self.centre_px, np.float64)
            if c.shape != (2,) or not np.all(np.isfinite(c)):
                raise SolveError(f"the optical centre must be two finite pixel coordinates, got "
                                 f"{self.centre_px!r}")
        return self

    @property
    def focal_px(self) -> float:
        """Focal length implied by the horizontal FOV (pixels per radian at the centre)."""
        return (self.width_px / 2.0) / math.tan(math.radians(self.fov_deg) / 2.0)

    @property
    def optical_centre_px(self) -> tuple:
        if self.centre_px is not None:
            return (float(self.centre_px[0]), float(self.centre_px[1]))
        return ((self.width_px - 1) / 2.0, (self.height_px - 1) / 2.0)

    @property
    def solid_angle_sr(self) -> float:
        """Solid angle of the frame (a pinhole rectangle about its centre)."""
        a = math.atan(self.width_px / (2.0 * self.focal_px))
        b = math.atan(self.height_px / (2.0 * self.focal_px))
        return 4.0 * math.asin(math.sin(a) * math.sin(b))


class Frame(NamedTuple):
    """One centroid list: ``point_ids [N]`` (str), ``xy_px [N, 2]`` (see the module docstring), and
    optionally ``flux [N]`` (brightness, larger = brighter) and the ``file`` it came from."""

    point_ids: np.ndarray
    xy_px: np.ndarray
    flux: np.ndarray | None = None
    file: str = ""


class FrameSolution(NamedTuple):
    """One frame, identified or not.

    summary: JSON-ready dict (file, camera, catalog and depth, parity, counts, message, notes, time,
        reference, attitude or None); per point ``labels [N]`` (catalog ids, -1 none), ``ra_deg``,
        ``dec_deg [N]`` (J2000 direction of each observed ray; NaN when not identified),
        ``residual_arcsec [N]`` (NaN on unlabelled points); ``att``: the fitted
        :class:`mvdt_jax.attitude.Attitude` of the frame (host arrays; ``None`` when not identified;
        for a mirrored solution it is the attitude of the mirror image); ``wcs``: a FITS TAN WCS
        header of the frame (``None`` when not identified); ``cat``: the catalog; ``result``: this
        frame's :class:`mvdt_jax.Identification`.
    """

    summary: dict
    labels: np.ndarray
    ra_deg: np.ndarray
    dec_deg: np.ndarray
    residual_arcsec: np.ndarray
    att: object
    wcs: object
    cat: object
    result: object


# --------------------------------------------------------------------------- catalog depth


@functools.lru_cache(maxsize=2)
def _sky_magnitudes(catalog: str) -> np.ndarray:
    """Every star's magnitude in ``catalog`` (sorted), for the density rule."""
    from .catalog import load_catalog

    return np.sort(load_catalog(catalog, mag_limit=99.0).magnitudes)


def auto_mag_limit(n_points: int, camera: Camera, catalog: str = "hipparcos") -> float:
    """The catalog depth for a frame of ``n_points`` detections: the faintest-needed V limit (on a
    ``DEPTH_STEP_MAG`` grid in ``[DEPTH_MIN_MAG, DEPTH_MAX_MAG]``) at which the catalog's mean star
    density times the frame's solid angle reaches ``n_points``. A camera that detects more stars over
    the same field sees deeper, and a catalog shallower than the detections leaves most of them
    unmatched (false stars to the identifier)."""
    mags = _sky_magnitudes(catalog)
    per_frame = camera.solid_angle_sr / (4.0 * math.pi)
    grid = np.arange(DEPTH_MIN_MAG, DEPTH_MAX_MAG + 1e-9, DEPTH_STEP_MAG)
    expected = np.searchsorted(mags, grid, side="right") * per_frame
    enough = np.flatnonzero(expected >= n_points)
    return float(grid[enough[0]] if enough.size else grid[-1])


RECOMMENDED_DEPTH_FILE = Path(__file__).resolve().parent / "data" / "recommended_depth.json"
PRESET_FOV_TOLERANCE = 0.02  # a frame is a preset camera's when its size matches and its FOV is this close


@functools.lru_cache(maxsize=4)
def _recommendations(path: str) -> dict:
    try:
        return dict(json.loads(Path(path).read_text(encoding="utf-8")).get("cameras", {}))
    except (OSError, ValueError):
        return {}


def recommended_mag_limit(camera: Camera, path=None) -> tuple[float, str] | None:
    """The measured catalog depth for a camera preset's frames: ``(V limit, preset name)`` when
    ``camera`` has a preset's width and height and its FOV within ``PRESET_FOV_TOLERANCE``, else
    ``None``. The depths come from the camera protocol's grids (``python experiments/camera_report.py``
    writes ``mvdt_jax/data/recommended_depth.json``; docs/EXPERIMENTS.md)."""
    for name, r in sorted(_recommendations(str(path or RECOMMENDED_DEPTH_FILE)).items()):
        if (int(r["width_px"]), int(r["height_px"])) == (int(camera.width_px), int(camera.height_px)) and \
                abs(float(camera.fov_deg) / float(r["fov_deg"]) - 1.0) <= PRESET_FOV_TOLERANCE:
            return float(r["mag_limit"]), name
    return None


def choose_mag_limit(n_points: int, camera: Camera, catalog: str = "hipparcos") -> tuple[float, str]:
    """``--mag-limit auto``: a preset camera's measured depth (:func:`recommended_mag_limit`, rule
    ``"preset NAME"``), else the density rule (:func:`auto_mag_limit`, rule ``"auto"``)."""
    rec = recommended_mag_limit(camera)
    if rec is not None and catalog == "hipparcos":
        return rec[0], f"preset {rec[1]}"
    return auto_mag_limit(n_points, camera, catalog), "auto"


def check_mag_limit(catalog: str, mag_limit):
    """``mag_limit`` checked for ``catalog``: ``None``/``"auto"`` or a number in ``MAG_LIMIT_RANGE``."""
    if mag_limit is None or mag_limit == "auto":
        return None
    try:
        m = float(mag_limit)
    except (TypeError, ValueError):
        raise SolveError(f"the magnitude limit must be a number or auto, got {mag_limit!r}") from None
    if not (math.isfinite(m) and MAG_LIMIT_RANGE[0] <= m <= MAG_LIMIT_RANGE[1]):
        lo, hi = MAG_LIMIT_RANGE
        raise SolveError(f"the magnitude limit must be in [{lo:g}, {hi:g}], got {m:g}")
    if catalog == "contest2019":
        raise SolveError("the contest2019 catalog has a fixed depth (V <= 6.0): a magnitude limit needs "
                         "--catalog hipparcos")
    return m


@functools.lru_cache(maxsize=4)
def catalog_database(catalog: str, fov_deg: float, mag_limit: float | None = None, skip_ranks: int = 4,
                     cache_dir="auto"):
    """``(Catalog, GuideDatabase)`` for a camera of horizontal field ``fov_deg``, kept in this process
    and on disk (:func:`mvdt_jax.database_cache.load_or_build_database`; ``cache_dir=None``: not on
    disk)."""
    from .catalog import load_catalog
    from .database_cache import load_or_build_database

    try:
        cat = (load_catalog(catalog) if mag_limit is None
               else load_catalog(catalog, mag_limit=float(mag_limit)))
    except ImportError as exc:
        raise SolveError(f"catalog {catalog!r} is not available: {exc}") from None
    return cat, load_or_build_database(cat, fov_deg, skip_ranks=skip_ranks, cache_dir=cache_dir)


# --------------------------------------------------------------------------- the pipeline


def _pad(n: int) -> int:
    """Static point capacity for ``n`` points (few distinct shapes -> few compilations)."""
    return max(16, 1 << (max(n, 1) - 1).bit_length())


def _finite_or_none(x, digits=None):
    x = float(x)
    if not math.isfinite(x):
        return None
    return round(x, digits) if digits is not None else x


def _check_frames(frames: Sequence[Frame]) -> list:
    out = []
    for f in frames:
        xy = np.asarray(f.xy_px, np.float64).reshape(-1, 2)
        if len(f.point_ids) != len(xy):
            raise SolveError(f"{f.file or 'frame'}: {len(f.point_ids)} point ids for {len(xy)} points")
        if not np.all(np.isfinite(xy)):
            raise SolveError(f"{f.file or 'frame'}: non-finite centroid coordinates")
        out.append(f._replace(xy_px=xy))
    return out


def frame_max_rms_arcsec(camera: Camera) -> float:
    """The improved mode's residual limit for a frame of ``camera`` (:data:`MAX_RMS_PX` at the centre,
    in arcsec): :func:`solve_frames`'s default ``max_rms_arcsec``."""
    return MAX_RMS_PX * 3600.0 * math.degrees(math.atan(1.0 / camera.focal_px))


def solve_frames(frames: Sequence[Frame], camera: Camera, *, catalog: str = "hipparcos", mag_limit=None,
                 mode: str = "improved", lam: int | None = None, seed: int = 0, capacity: int | None = None,
                 overrides: dict | None = None, database_cache="auto") -> list[FrameSolution]:
    """Identify frames of one camera and fit it to each: one identify call and one camera fit for all.

    Args:
        frames: :class:`Frame` s (centroids in pixels, see the module docstring).
        camera: the :class:`Camera` (its FOV, size, centre and parity are shared by the frames).
        catalog: ``"hipparcos"`` or ``"contest2019"``; mag_limit: catalog depth (V) for hipparcos, or
            ``None``/``"auto"``: :func:`choose_mag_limit` (a preset camera's measured depth, else
            :func:`auto_mag_limit` of the median number of points per frame).
        mode: ``"improved"`` (default) or ``"faithful"``; lam: λ (``None`` = all points); seed: the
            random reference choice when ``N > λ``.
        capacity: static point capacity (default: the next power of two >= the largest frame, at
            least 16); a frame with more points raises.
        overrides: identifier config fields passed on (experiments only).
        database_cache: where the guide database is kept on disk (``"auto"``, a folder, ``None``: not
            kept; :mod:`mvdt_jax.database_cache`).
    Returns:
        one :class:`FrameSolution` per frame, in order.
    """
    import jax

    from .attitude import fit_attitude, pixels_to_rays

    if mode not in ("improved", "faithful"):
        raise SolveError(f"mode must be improved or faithful, got {mode!r}")
    camera = camera.validate()
    frames = _check_frames(frames)
    if not frames:
        return []
    t0 = time.perf_counter()
    counts = np.array([len(f.xy_px) for f in frames])
    depth = check_mag_limit(catalog, mag_limit)
    depth_rule = "given"
    if depth is None and catalog == "hipparcos":
        depth, depth_rule = choose_mag_limit(int(np.median(counts)), camera, catalog)
    elif depth is None:
        depth_rule = "fixed"
    ranks = FRAME_DATABASE["skip_ranks"] if mode == "improved" else 4
    cat, db = catalog_database(catalog, float(camera.fov_deg), depth, ranks, database_cache)
    cap = _pad(int(counts.max())) if capacity is None else int(capacity)
    if counts.max() > cap:
        raise SolveError(f"a frame holds {int(counts.max())} points, more than the capacity {cap}")
    b = len(frames)
    xy = np.zeros((b, cap, 2), np.float32)
    valid = np.zeros((b, cap), bool)
    for i, f in enumerate(frames):
        xy[i, :len(f.xy_px)] = f.xy_px
        valid[i, :len(f.xy_px)] = True
    centre = np.asarray(camera.optical_centre_px, np.float64)
    ov = dict(overrides or {})
    focal_px = camera.focal_px
    if mode == "improved":
        # the user gave the FOV: a solution must have its plate scale (max_focal_error), and the
        # residual limit is set in pixels (centroids of real frames are often worse than 0.5 px)
        ov.setdefault("max_rms_arcsec", frame_max_rms_arcsec(camera))
        ov.setdefault("focal", focal_px)
        for name, value in FRAME_PROFILE.items():
            ov.setdefault(name, value)
    # the MVDT-SI entry of the solver registry, told the camera's centre (unless fitted) and focal length
    focal = ov.pop("focal", None)
    solver = MVDTSolver("MVDT-SI", db, mode=mode, lam=lam, options=ov, check=True)
    map_camera = MapCamera(parity=camera.parity, centre_px=None if camera.fit_centre else tuple(centre),
                           focal_px=focal)
    res = solver.solve(MapBatch(xy, valid, key=seed), map_camera).detail
    res = jax.tree_util.tree_map(np.asarray, res)
    labels = np.where(valid, res.labels, -1).astype(np.int64)
    mirrored = np.asarray(res.mirrored, bool).reshape(b)

    # the camera fitted to each frame's labels (in the frame the identifier solved: mirrored ones flipped)
    flip = np.where(mirrored[:, None], MIRROR_FLIP[None, :], 1.0)  # [B, 2]
    idx = cat.index_of(np.maximum(labels, 0))
    use = (labels >= 0) & (idx >= 0)
    n_labelled = use.sum(axis=1)
    xy_fit = xy.astype(np.float64) * flip[:, None, :]
    v = np.where(use[..., None], cat.unit_vectors[np.maximum(idx, 0)], 0.0)
    att_b = fit_attitude(xy_fit, v, use, width=float(camera.width_px), centre_xy=centre[None, :] * flip,
                         fit_centre=camera.fit_centre)
    rays_b = np.asarray(pixels_to_rays(att_b, np.asarray(xy_fit, np.float32)), np.float64)
    att_b = jax.tree_util.tree_map(np.asarray, att_b)
    elapsed = time.perf_counter() - t0

    out = []
    for i, f in enumerate(frames):
        n = len(f.xy_px)
        att = jax.tree_util.tree_map(lambda a, i=i: a[i], att_b)
        att = att._replace(residual_arcsec=att.residual_arcsec[:n])
        one = jax.tree_util.tree_map(lambda a, i=i: a[i], res)
        out.append(_frame_solution(f, labels[i, :n], att, rays_b[i, :n], one, bool(mirrored[i]),
                                   int(n_labelled[i]), camera, cat, catalog, depth, depth_rule, mode, lam,
                                   elapsed / b))
    return out


def catalog_stars_in_frame(att, cat, camera: Camera, mirrored: bool) -> int:
    """How many catalog stars the fitted camera ``att`` puts inside the frame."""
    u = np.asarray(cat.unit_vectors, np.float64) @ np.asarray(att.rotation, np.float64)  # camera frame
    front = u[:, 2] > 1e-6
    z = np.where(front, u[:, 2], 1.0)[:, None]
    xy = np.asarray(att.centre_xy, np.float64) + float(att.focal) * u[:, :2] / z
    if mirrored:  # the fit's frame is (x, -y)
        xy[:, 1] = -xy[:, 1]
    inside = (front & (xy[:, 0] >= -0.5) & (xy[:, 0] <= camera.width_px - 0.5) & (xy[:, 1] >= -0.5)
              & (xy[:, 1] <= camera.height_px - 0.5))
    return int(inside.sum())


def coincidence_probability(n_points: int, n_matched: int, n_catalog: int, radius_px: float,
                            area_px2: float) -> float:
    """An upper bound on the chance that ``n_points`` random points in a frame of ``area_px2`` pixels
    match ``n_matched`` or more of the ``n_catalog`` catalog stars in it within ``radius_px``, over the
    ``n_points**2`` hypotheses (references x candidates) a search may try: ``min(1, n_points**2 *
    P(X >= n_matched))`` with ``X ~ Binomial(n_catalog, 1 - exp(-n_points pi r^2 / area))``. A true
    solution has many stars matched to a fraction of a pixel (vanishing chance); a wrong one found
    among dense catalog stars and many points has a few matches at a few pixels."""
    from scipy.stats import binom

    p = -math.expm1(-n_points * math.pi * radius_px**2 / area_px2)
    tail = float(binom.sf(n_matched - 1, max(n_catalog, n_matched), p))
    return min(1.0, float(n_points) ** 2 * tail)


def _frame_solution(f: Frame, labels, att, rays, one, mirrored: bool, n_labelled: int, camera: Camera, cat,
                    catalog, depth, depth_rule, mode, lam, time_s) -> FrameSolution:
    """Summary and outputs of one frame after the batched identification and fit."""
    n = len(f.xy_px)
    notes = []
    outside = int(np.sum((f.xy_px[:, 0] < -0.5) | (f.xy_px[:, 0] > camera.width_px - 0.5)
                         | (f.xy_px[:, 1] < -0.5) | (f.xy_px[:, 1] > camera.height_px - 0.5)))
    if outside:
        notes.append(f"{outside} point(s) lie outside the {camera.width_px} x {camera.height_px} px frame")
    ra = np.full(n, np.nan)
    dec = np.full(n, np.nan)
    resid = np.full(n, np.nan)
    ok = False
    chance = None
    if n_labelled >= MIN_ATTITUDE_MATCHES and bool(att.ok):
        rms_px = float(att.rms_arcsec) / float(att.plate_scale_arcsec)
        n_cat = catalog_stars_in_frame(att, cat, camera, mirrored)
        radius_px = max(CHANCE_RADIUS_MIN_PX, CHANCE_RADIUS_RMS * rms_px)
        chance = coincidence_probability(n, n_labelled, n_cat, radius_px,
                                         float(camera.width_px) * float(camera.height_px))
    # improved mode rejects a solution that could be chance; faithful mode (the paper, which rejects
    # nothing) keeps it and flags it implausible
    if chance is not None and chance > MAX_FALSE_ALARM and mode == "improved":
        message = (f"not identified: {n_labelled} matches at {rms_px:.2f} px RMS among {n_cat} catalog stars "
                   f"in the frame could be chance (false-alarm probability {chance:.1e} > "
                   f"{MAX_FALSE_ALARM:g})")
    elif chance is not None:
        ok = True
        ra, dec = unit_to_radec(rays)
        resid = np.where(labels >= 0, att.residual_arcsec.astype(np.float64), np.nan)
        message = f"identified {n_labelled} of {n} points"
    elif n_labelled >= MIN_ATTITUDE_MATCHES:
        message = (f"not identified: the {n_labelled} matched stars give no usable attitude "
                   "(degenerate geometry)")
    elif n_labelled == 0 and mode == "improved":
        message = "not identified: no hypothesis passed the improved mode's match-count and residual tests"
    else:
        message = (f"not identified: {n_labelled} star(s) matched, at least {MIN_ATTITUDE_MATCHES} are "
                   "needed to fit and check an attitude")
    if not ok:
        labels = np.full(n, -1, np.int64)
        att = None
    rms_px = None
    plausible = None
    attitude = None
    wcs = None
    if ok:
        rms_px = float(att.rms_arcsec) / float(att.plate_scale_arcsec)
        fov_dev = float(att.fov_deg) / float(camera.fov_deg) - 1.0
        plausible = (rms_px <= WARN_RMS_PX and abs(fov_dev) <= WARN_FOV_DEVIATION
                     and chance <= MAX_FALSE_ALARM)
        if chance > MAX_FALSE_ALARM:
            notes.append(f"{n_labelled} matches at {rms_px:.2f} px RMS could be chance (false-alarm "
                         f"probability {chance:.1e}): the labels are probably wrong")
        if rms_px > WARN_RMS_PX:
            notes.append(f"residual RMS {rms_px:.1f} px is large: some labels are probably wrong")
        if abs(fov_dev) > WARN_FOV_DEVIATION:
            notes.append(f"the fitted FOV {float(att.fov_deg):.3f} deg differs from the given "
                         f"{camera.fov_deg:g} by {100 * fov_dev:+.1f} %: the labels are probably wrong "
                         "(or the frame width is)")
        if mirrored:
            notes.append("the frame is a MIRROR image of the sky (solved with the y axis flipped): no "
                         "physical camera takes such a frame, so the attitude is that of its mirror image")
        centre_in = np.asarray(att.centre_xy, np.float64) * (MIRROR_FLIP if mirrored else 1.0)
        attitude = {
            "ra_deg": _finite_or_none(att.ra_deg, 6),
            "dec_deg": _finite_or_none(att.dec_deg, 6),
            "roll_deg": _finite_or_none(att.roll_deg, 4),
            "quaternion_xyzw": [round(float(q), 8) for q in att.quaternion],
            "fitted_fov_deg": _finite_or_none(att.fov_deg, 5),
            "plate_scale_arcsec_per_px": _finite_or_none(att.plate_scale_arcsec, 4),
            "focal_px": _finite_or_none(att.focal, 3),
            "centre_px": [round(float(centre_in[0]), 3), round(float(centre_in[1]), 3)],
            "centre_fitted": bool(camera.fit_centre),
            "rms_arcsec": _finite_or_none(att.rms_arcsec, 3),
            "rms_px": round(rms_px, 4),
            "n_used": int(att.n_used),
            "mirrored": mirrored,
        }
        wcs = frame_wcs(att, centre_in, camera, mirrored)
    summary = {
        "file": str(f.file),
        "catalog": catalog,
        "mag_limit": depth,
        "mag_limit_rule": depth_rule,
        "n_catalog_stars": int(len(cat)),
        "fov_deg": float(camera.fov_deg),
        "width_px": int(camera.width_px),
        "height_px": int(camera.height_px),
        "parity": camera.parity,
        "mode": mode,
        "lam": "N" if lam is None else lam,
        "n_points": n,
        "n_identified": int(np.sum(labels >= 0)),
        "identified": ok,
        "mirrored": mirrored if ok else None,
        "plausible": plausible,
        "false_alarm_probability": chance,
        "message": message,
        "notes": notes,
        "time_s": round(time_s, 4),
        "reference": None,
        "attitude": attitude,
    }
    ref_index = int(one.ref_index)
    if ok and 0 <= ref_index < n:
        summary["reference"] = {"point_id": str(f.point_ids[ref_index]), "star_id": int(one.ref_star)}
    return FrameSolution(summary, labels, ra, dec, resid, att, wcs, cat, one)


def frame_wcs(att, centre_px, camera: Camera, mirrored: bool):
    """FITS TAN WCS header of a solved frame (``None`` where :mod:`mvdt_jax.wcs` is unavailable). A
    mirrored solution was fitted in the flipped frame ``(x, -y)``: its CD matrix's y column changes sign,
    so ``det CD < 0`` says the image is mirrored."""
    try:
        from .wcs import tan_wcs_header
    except ImportError:  # pragma: no cover - astropy is a dependency
        return None
    header = tan_wcs_header(np.asarray(att.rotation, np.float64), float(att.focal),
                            np.asarray(centre_px, np.float64), int(camera.width_px), int(camera.height_px))
    if mirrored:
        for key in ("CD1_2", "CD2_2"):
            header[key] = -header[key]
    return header


class Solver:
    """Catalog, database and compiled kernels held for repeated identification of one camera's frames.

    ``Solver(camera, catalog="hipparcos", mag_limit=7.0)`` then ``solver.solve(xy_px)`` (one frame) or
    ``solver.solve_many(frames)`` (one batched call). Frames are padded to ``capacity`` points (static:
    one compilation for every frame of up to that many points); a frame with more points keeps its
    ``capacity`` brightest where fluxes are given, and raises otherwise. ``mag_limit=None`` takes
    :func:`choose_mag_limit` of ``expected_points`` (default: the capacity / 2).
    """

    def __init__(self, camera: Camera, *, catalog: str = "hipparcos", mag_limit=None,
                 mode: str = "improved", lam: int | None = None, seed: int = 0, capacity: int = 64,
                 expected_points: int | None = None):
        self.camera = camera.validate()
        self.catalog, self.mode, self.lam, self.seed = catalog, mode, lam, seed
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 4:
            raise SolveError(f"capacity must be an integer >= 4, got {capacity!r}")
        self.capacity = capacity
        depth = check_mag_limit(catalog, mag_limit)
        if depth is None and catalog == "hipparcos":
            depth, _ = choose_mag_limit(expected_points or capacity // 2, self.camera, catalog)
        self.mag_limit = depth
        ranks = FRAME_DATABASE["skip_ranks"] if mode == "improved" else 4
        self.cat, self.db = catalog_database(catalog, float(self.camera.fov_deg), depth, ranks)

    def _trim(self, frame: Frame) -> Frame:
        n = len(frame.xy_px)
        if n <= self.capacity:
            return frame
        if frame.flux is None:
            raise SolveError(f"{frame.file or 'frame'}: {n} points, more than the solver's capacity "
                             f"{self.capacity}, and no flux to keep the brightest")
        keep = np.sort(np.argsort(-np.asarray(frame.flux), kind="stable")[:self.capacity])
        return Frame(np.asarray(frame.point_ids)[keep], np.asarray(frame.xy_px)[keep],
                     np.asarray(frame.flux)[keep], frame.file)

    def solve_many(self, frames: Sequence[Frame]) -> list[FrameSolution]:
        """:func:`solve_frames` of ``frames`` with this solver's camera, catalog and depth."""
        return solve_frames([self._trim(f) for f in frames], self.camera, catalog=self.catalog,
                            mag_limit=self.mag_limit, mode=self.mode, lam=self.lam, seed=self.seed,
                            capacity=self.capacity)

    def solve(self, xy_px, point_ids=None, flux=None) -> FrameSolution:
        """One frame: ``xy_px [N, 2]`` pixels; ``point_ids`` default ``"1".."N"``."""
        xy = np.asarray(xy_px, np.float64).reshape(-1, 2)
        ids = np.array([str(i + 1) for i in range(len(xy))]) if point_ids is None else np.asarray(point_ids)
        return self.solve_many([Frame(ids, xy, None if flux is None else np.asarray(flux, np.float64))])[0]


def guess_frame_size(xy_px) -> tuple:
    """Frame size ``(width, height)`` guessed from the points: the width is the power of two nearest
    (in ratio) to the largest coordinate (489 -> 512, 513.7 -> 512, 1000 -> 1024; the boundary between
    512 and 1024 is 724) and the frame square. Pass the size when it is known: the optical centre is
    taken at the frame centre."""
    xy = np.asarray(xy_px, np.float64).reshape(-1, 2)
    m = float(np.max(xy)) if xy.size else 0.0
    if not m >= 1.0:
        raise SolveError("cannot guess the frame size from the coordinates (none is >= 1): pass the width")
    width = int(2 ** round(math.log2(m)))
    return width, width


def solve_centroids(point_ids, xy_px, *, fov_deg: float, catalog: str = "contest2019", width_px=None,
                    height_px=None, lam=None, mode: str = "improved", parity: str = "physical", seed: int = 0,
                    fit_centre: bool = False, centre_px=None, mag_limit=None, flux=None, file: str = "",
                    overrides=None) -> FrameSolution:
    """One centroid list: :func:`solve_frames` of one :class:`Frame` with a camera made from the
    arguments (``width_px``/``height_px`` default: :func:`guess_frame_size`, noted in the summary)."""
    xy = np.asarray(xy_px, np.float64).reshape(-1, 2)
    notes = []
    if width_px is None or height_px is None:
        gw, gh = guess_frame_size(xy)
        width_px = gw if width_px is None else width_px
        height_px = gh if height_px is None else height_px
        notes.append(f"frame size not given: taken as {width_px} x {height_px} px from the points")
    camera = Camera(fov_deg=float(fov_deg), width_px=width_px, height_px=height_px,
                    centre_px=None if centre_px is None else tuple(centre_px), parity=parity,
                    fit_centre=fit_centre)
    sol = solve_frames([Frame(np.asarray(point_ids), xy, flux, file)], camera, catalog=catalog,
                       mag_limit=mag_limit, mode=mode, lam=lam, seed=seed, overrides=overrides)[0]
    if notes:
        sol.summary["notes"] = notes + sol.summary["notes"]
    return sol


def unidentified_reason(summary: dict, best_match: dict | None = None, evidence: Sequence[str] = (),
                        retry: dict | None = None, retry_note: str = "") -> str:
    """Why a frame was not identified, as ``"; "``-joined clauses (``""`` when it was identified).

    ``summary``: the frame's :attr:`FrameSolution.summary`; its message comes first. ``best_match``:
    the identification's best feature match ``{"point_id", "view", "star_id", "score"}`` (from
    :attr:`FrameSolution.result`: ``ref_index`` -> point id, ``ref_view``, ``ref_star``, ``score``;
    left out when ``point_id`` is ``None``). ``evidence``: the caller's own clauses (what an independent
    solver or the caller's checks say about the frame), in order. ``retry``: the same frame solved
    again in improved mode with identifier overrides ``retry["overrides"]``, a dict with that run's
    summary keys ``message``, ``identified`` and ``attitude``: what it gives (``retry_note`` right after
    its message when it identified the frame), its residual RMS and fitted FOV, and whether the
    default residual limit (:func:`frame_max_rms_arcsec` of ``summary``'s camera) rejects it."""
    if summary["identified"]:
        return ""
    parts = [summary["message"]]
    if best_match and best_match.get("point_id") is not None:
        parts.append(f"best feature match {best_match['point_id']} (view {best_match['view']}) -> "
                     f"{best_match['star_id']} at s = {best_match['score']:.3f}")
    parts += list(evidence)
    if retry:
        ov = ", ".join(f"{k}={v:g}" for k, v in retry["overrides"].items())
        txt = f"with {ov}: {retry['message']}"
        if retry["identified"]:
            txt += retry_note
        if retry["identified"] and retry["attitude"]:
            a = retry["attitude"]
            dev = 100 * (a["fitted_fov_deg"] / summary["fov_deg"] - 1)
            txt += (f", RMS {a['rms_arcsec']:.1f}″ = {a['rms_px']:.2f} px,"
                    f" fitted FOV {a['fitted_fov_deg']:.3f}° ({dev:+.1f} %)")
            camera = Camera(fov_deg=float(summary["fov_deg"]), width_px=int(summary["width_px"]),
                            height_px=int(summary["height_px"]))
            lim = frame_max_rms_arcsec(camera)
            if a["rms_arcsec"] > lim:
                txt += f"; the default max_rms_arcsec = {lim:g}″ rejects that"
        parts.append(txt)
    return "; ".join(parts)
