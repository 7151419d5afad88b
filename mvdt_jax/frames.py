"""Frames in, identities, attitude and WCS out: a thin layer over any identifier (:class:`Solver`).

A *frame* is one centroid list of one camera image: ``xy_px [N, 2]`` in pixels, x = column (to the
right), y = row (downwards), 0-based with the centre of the top-left pixel at (0, 0) -- what
:func:`mvdt_jax.image.extract_centroids` returns and every image library reads. Its camera is a
:class:`~mvdt_jax.Camera` with the frame size and the horizontal field of view (the optical centre at the
frame centre unless given; parity ``"physical"`` for a camera image, docs/ALGORITHM.md §3.1).

:class:`Solver` holds the catalog (at the depth :mod:`mvdt_jax.depth` chooses), the identifier's
database and its compiled kernels, and identifies many frames of one camera in one call of
:func:`mvdt_jax.solve`. Around the identifier it adds what frames need: the catalog depth, the chance
test (a solution random points could have given is rejected), the attitude summary with the fitted FOV
and plate scale, per-point sky directions and residuals, and a FITS TAN WCS. The camera is the one the
identifier fitted (MVDT-SI reports it); an identifier that reports labels only gets a camera fitted to
them here. A frame that cannot be identified is reported as such (all labels -1 and a message), never
with a guessed answer.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import reasons
from .camera import Camera, CameraError
from .depth import (
    DepthError,
    catalog_for_depth,
    check_mag_limit,
    choose_mag_limit,
    load_frame_catalog,
    max_catalog_depth,
)
from .geometry import unit_to_radec
from .identifiers import MVDT, Cascade, Identifier, solve
from .parity import MIRROR_FLIP

MIN_POINTS = 4  # MVDT-SI needs a reference and three neighbours
MIN_ATTITUDE_MATCHES = 3  # identified stars needed to fit (and so to check) an attitude
WARN_RMS_PX = 3.0  # residual RMS (in pixels) above which the labels are flagged as doubtful
WARN_FOV_DEVIATION = 0.05  # |fitted FOV / given FOV - 1| above which the labels are flagged as doubtful
MAX_RMS_PX = 3.0  # improved mode's residual limit for a frame (in pixels at the centre)
# improved mode for real frames: a wider candidate search and a database of views that miss up to four of
# a reference's 7 nearest catalog neighbours, for frames whose detections miss many catalog stars inside
# the field too (docs/ALGORITHM.md §7); slower per map than the simulation default, which frames allow
FRAME_PROFILE = dict(skip_window=2048, n_cand=10)
FRAME_SKIP_RANKS = 7
# the chance test (coincidence_probability): a solution is kept only when random points would match
# as many catalog stars as closely with at most this probability, over all the hypotheses tried
MAX_FALSE_ALARM = 1e-4
CHANCE_RADIUS_RMS = 3.0  # a chance coincidence: a point within this many residual RMS of a star ...
CHANCE_RADIUS_MIN_PX = 1.0  # ... and at least this many pixels
BRIGHTNESS_MIN_STARS = 5  # labelled points with a flux needed to test their brightness order
# a frame left unidentified at the chosen depth is tried again these steps (V mag) deeper / shallower:
# the density rule sees a frame's count, not how many of its detections are stars the catalog holds
RETRY_STEPS_MAG = (0.5, -0.5, 1.0)
MIN_RETRY_MAG = 5.0
RETRY_BUDGET_S = 60.0
DEFAULT_FOV_RANGE_DEG = (4.0, 32.0)  # searched when a frame's FOV is not given
FOV_STEP = math.sqrt(2.0)  # ratio of the FOVs the search tries


class FrameError(ValueError):
    """A bad option or input of the frame pipeline; the message is one line for the user."""


class Frame(NamedTuple):
    """One centroid list: ``point_ids [N]`` (str), ``xy_px [N, 2]`` (see the module docstring), and
    optionally ``flux [N]`` (brightness, larger = brighter) and the ``file`` it came from."""

    point_ids: np.ndarray
    xy_px: np.ndarray
    flux: np.ndarray | None = None
    file: str = ""


@dataclass(frozen=True, eq=False)
class FrameSolution:
    """One frame, identified or not.

    summary: JSON-ready dict (file, camera, catalog and depth, parity, identifier, counts, message,
        notes, time, reference, attitude or None); per point ``labels [N]`` (catalog ids, -1 none),
        ``ra_deg``, ``dec_deg [N]`` (J2000 direction of each observed ray; NaN when not identified),
        ``residual_arcsec [N]`` (NaN on unlabelled points); ``att``: the frame's camera as a
        :class:`mvdt_jax.attitude.Attitude` (host arrays; ``None`` when not identified; for a mirrored
        solution that of the mirror image); ``cat``: the catalog; ``result``: this frame's row of the
        identifier's :class:`mvdt_jax.Solution`; :attr:`wcs`: its FITS WCS header.
    """

    summary: dict
    labels: np.ndarray
    ra_deg: np.ndarray
    dec_deg: np.ndarray
    residual_arcsec: np.ndarray
    att: object
    cat: object
    result: object
    wcs_args: tuple | None = None  # (centre_px, camera, mirrored) of a solved frame

    @functools.cached_property
    def wcs(self):
        """A FITS TAN WCS header of the frame (``None`` when not identified); made on first use: an
        astropy header takes longer to build than the frame takes to identify."""
        return None if self.wcs_args is None else frame_wcs(self.att, *self.wcs_args)


def frame_max_rms_arcsec(camera: Camera) -> float:
    """Improved mode's residual limit for a frame of ``camera``: :data:`MAX_RMS_PX` at the centre, in
    arcsec."""
    return MAX_RMS_PX * 3600.0 * math.degrees(math.atan(1.0 / camera.focal))


def frame_identifier(camera: Camera, mode: str = "improved", lam: int | None = None, *,
                     brightness: bool = True, cascade: bool = True):
    """The MVDT-SI identifier the frame pipeline uses by default. Improved mode (λ=N) with
    :data:`FRAME_PROFILE` on a database of :data:`FRAME_SKIP_RANKS` skip ranks and a residual limit in
    pixels (centroids of real frames are often worse than 0.5 px), through the cascade
    (:class:`~mvdt_jax.Cascade`, the same labels, most frames decided by its cheap first stage) whose
    first stage takes the brightest points as references where the frames carry a measured brightness
    (``brightness``: the brightest detections are the least likely to be noise) -- or, with ``lam`` or
    ``cascade=False``, improved mode itself; or faithful mode (the paper)."""
    if mode == "faithful":
        return MVDT.faithful(lam)
    if mode != "improved":
        raise FrameError(f"mode must be improved or faithful, got {mode!r}")
    improved = MVDT.improved(lam, max_rms_arcsec=frame_max_rms_arcsec(camera), skip_ranks=FRAME_SKIP_RANKS,
                             **FRAME_PROFILE)
    if lam is not None or not cascade:
        return improved
    from .cascade import CascadeConfig

    return Cascade(improved, CascadeConfig(stage1_reference="brightest" if brightness else "centre"))


def check_fov_range(fov_range_deg) -> tuple[float, float]:
    """``(lo, hi)`` degrees, ``0 < lo <= hi < 90``, or a one-line :class:`FrameError`."""
    try:
        lo, hi = (float(x) for x in fov_range_deg)
    except (TypeError, ValueError):
        raise FrameError(f"the FOV range must be two numbers (lo, hi) in degrees, got "
                         f"{fov_range_deg!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi < 90):
        raise FrameError(f"the FOV range must satisfy 0 < lo <= hi < 90 degrees, got {lo:g}:{hi:g}")
    return lo, hi


def fov_ladder(lo: float, hi: float) -> list[float]:
    """The FOVs (degrees) a search of ``[lo, hi]`` tries: a geometric ladder of ratio
    :data:`FOV_STEP` from ``hi`` down to below ``lo`` (a database built for a FOV ``F`` holds every
    neighbourhood a frame of a FOV down to ``F / FOV_STEP`` needs), tried from the middle outwards,
    where most cameras are."""
    steps = max(1, math.ceil(math.log(hi / lo) / math.log(FOV_STEP) - 1e-9))
    ladder = [hi / FOV_STEP**j for j in range(steps)] if hi > lo else [hi]
    mid = math.sqrt(lo * hi)
    return sorted(ladder, key=lambda f: abs(math.log(f / mid)))


def _attempt(s: FrameSolution) -> dict:
    """What one depth gave a frame, for its summary's ``depths_tried``."""
    return {"mag_limit": s.summary["mag_limit"], "rule": s.summary["mag_limit_rule"],
            "identified": s.summary["identified"], "message": s.summary["message"]}


def _without_brightness(ident):
    """``ident``, or for a cascade whose first stage ranks references by brightness the same cascade
    ranking them centre-first (a batch without measured brightness)."""
    if isinstance(ident, Cascade) and ident.config.stage1_reference == "brightest":
        return replace(ident, config=replace(ident.config, stage1_reference="centre"))
    return ident


def _pad(n: int) -> int:
    """Static point capacity for ``n`` points (few distinct shapes -> few compilations)."""
    return max(16, 1 << (max(n, 1) - 1).bit_length())


def _finite_or_none(x, digits=None):
    x = float(x)
    if not math.isfinite(x):
        return None
    return round(x, digits) if digits is not None else x


def _describe(ident) -> tuple[str, object]:
    """The summary's ``mode`` and ``lam`` for an identifier (the name and ``None`` for a non-MVDT one)."""
    # Cascade.improved is the wrapped MVDT; on an MVDT ``improved`` is the classmethod, not a config.
    inner = ident.improved if isinstance(ident, Cascade) else ident
    if isinstance(inner, MVDT):
        return inner.mode, "N" if inner.config.lam is None else inner.config.lam
    return ident.name, None


class Solver:
    """Frames of one camera: ``Solver(camera)`` then ``solver.solve(xy_px)`` (one frame) or
    ``solver.solve_many(frames)`` (one batched call).

    Args:
        camera: the :class:`~mvdt_jax.Camera` (the frame size needed; its optical centre, ``fit_centre``
            and parity are shared by the frames). Without a FOV (or focal length) the FOV is searched
            over ``fov_range_deg`` (default :data:`DEFAULT_FOV_RANGE_DEG`; :func:`fov_ladder`) and each
            solution reports the FOV it fitted.
        identifier: any registered identifier (:mod:`mvdt_jax.identifiers`), used as it is; default
            :func:`frame_identifier` of the camera in ``mode`` (``"improved"``: MVDT-SI for frames through
            the cascade, or with ``lam`` references; ``"faithful"``: the paper).
        catalog: ``"hipparcos"`` (deeper than V = 8 it takes ``"gaia"``:
            :func:`~mvdt_jax.depth.catalog_for_depth`), ``"gaia"`` or ``"contest2019"``; mag_limit: the
            catalog depth (V) for hipparcos or gaia,
            or ``None``/``"auto"``: :func:`mvdt_jax.depth.choose_mag_limit` of the batch's median number
            of points (a database per depth, kept).
        seed: the identifier's random choices (MVDT-SI faithful mode: references when ``N > lam``).
        retry_budget_s: with an automatic depth, how long frames left unidentified may be tried again at
            other depths (seconds after the first attempt; a new depth builds, or loads, its database and
            compiles the identifier for its shapes, unless XLA's persistent cache has them).
        refine: fit the camera with radial distortion to the identified stars and label every point
            again against the catalog stars it puts in the frame (:mod:`mvdt_jax.refine`; not for
            faithful mode, which stays the paper's).
        use_brightness: where the frames carry a measured flux, also judge a solution by how well the
            points' brightness orders as their stars' magnitudes (:func:`brightness_probability`): the
            chance test accepts it when either test, or both together, rule out chance.
        capacity: static point capacity (default: the next power of two >= the largest frame, at
            least 16); a frame with more points keeps its ``capacity`` brightest where fluxes are given,
            and raises otherwise.
        database_cache: where MVDT-SI's guide databases are kept on disk (``"auto"``, a folder, ``None``:
            not kept; :mod:`mvdt_jax.database_cache`).
    """

    def __init__(self, camera: Camera, *, identifier: Identifier | None = None, mode: str = "improved",
                 lam: int | None = None, catalog: str = "hipparcos", mag_limit=None, seed: int = 0,
                 capacity: int | None = None, database_cache="auto", retry_budget_s: float = RETRY_BUDGET_S,
                 fov_range_deg=None, use_brightness: bool = True, refine: bool = True,
                 _fov_known: bool = True):
        if not isinstance(camera, Camera):
            raise FrameError(f"camera must be a mvdt_jax.Camera, got {type(camera).__name__}")
        if not camera.has_frame:
            raise FrameError("a frame's camera needs its size (width_px, height_px)")
        self.fov_range_deg = None
        if camera.horizontal_fov_deg is None:  # the FOV is searched (MVDT-SI's features are scale-free)
            self.fov_range_deg = check_fov_range(DEFAULT_FOV_RANGE_DEG if fov_range_deg is None
                                                 else fov_range_deg)
        elif fov_range_deg is not None:
            raise FrameError("give the camera's FOV or a range to search, not both")
        self._fov_known = bool(_fov_known)
        self.use_brightness = bool(use_brightness)
        self.refine = bool(refine)
        self._bands: dict = {}
        if capacity is not None and (isinstance(capacity, bool) or not isinstance(capacity, int)
                                     or capacity < MIN_POINTS):
            raise FrameError(f"capacity must be an integer >= {MIN_POINTS}, got {capacity!r}")
        self.camera = camera
        if identifier is not None and (mode, lam) != ("improved", None):
            raise FrameError("give an identifier or the default identifier's mode and lam, not both")
        self._identifier_given, self.mode, self.lam = identifier, mode, lam
        self.identifier = (identifier if identifier is not None else
                           frame_identifier(camera, mode, lam) if self.fov_range_deg is None else None)
        self.catalog, self.seed, self.capacity, self.database_cache = catalog, seed, capacity, database_cache
        if not (isinstance(retry_budget_s, int | float) and retry_budget_s >= 0):
            raise FrameError(f"retry_budget_s must be a number >= 0, got {retry_budget_s!r}")
        self.retry_budget_s = float(retry_budget_s)
        try:
            self.mag_limit = check_mag_limit(catalog, mag_limit)
        except DepthError as exc:
            raise FrameError(str(exc)) from None

    def database(self, mag_limit: float | None):
        """``(Catalog, database)`` at ``mag_limit`` (kept in this process for the few last depths and
        identifier kinds; MVDT-SI's also on disk)."""
        try:
            cat = load_frame_catalog(catalog_for_depth(self.catalog, mag_limit), mag_limit)
        except DepthError as exc:
            raise FrameError(str(exc)) from None
        cache = self.database_cache if self.identifier.family == "mvdt" else None
        return cat, _frame_database(self.identifier, cat, float(self.camera.horizontal_fov_deg), cache)

    def depth(self, counts) -> tuple[float | None, str]:
        """The catalog depth for frames of ``counts`` points and the rule that chose it."""
        if self.mag_limit is not None:
            return self.mag_limit, "given"
        if self.catalog == "contest2019":
            return None, "fixed"
        return choose_mag_limit(int(np.median(counts)), self.camera, self.catalog)

    def solve(self, frame, point_ids=None, flux=None) -> FrameSolution:
        """One frame: a :class:`Frame`, or ``xy_px [N, 2]`` pixels (``point_ids`` default ``"1".."N"``)."""
        if not isinstance(frame, Frame):
            xy = np.asarray(frame, np.float64).reshape(-1, 2)
            ids = (np.array([str(i + 1) for i in range(len(xy))]) if point_ids is None
                   else np.asarray(point_ids))
            frame = Frame(ids, xy, None if flux is None else np.asarray(flux, np.float64))
        return self.solve_many([frame])[0]

    def solve_many(self, frames: Sequence[Frame], _trial: int = 1) -> list[FrameSolution]:
        """Identify ``frames`` -> one :class:`FrameSolution` each: one call of the identifier for all at
        the depth :meth:`depth` chooses; then, with an automatic depth, the frames left unidentified are
        tried again deeper and shallower (:data:`RETRY_STEPS_MAG`) while ``retry_budget_s`` lasts. Each
        summary lists what was tried (``depths_tried``). Every attempt is one more chance for a chance
        match: the ``k``-th accepts a false-alarm probability of ``MAX_FALSE_ALARM / k`` only (so all
        of them together stay near ``MAX_FALSE_ALARM``: ``sum 1/k`` is about 2 for the first four)."""
        frames = [self._trim(f) for f in _check_frames(frames)]
        if not frames:
            return []
        if self.fov_range_deg is not None:
            return self._search_fov(frames)
        depth, rule = self.depth([len(f.xy_px) for f in frames])
        trial = int(_trial)
        out = self._solve_at(frames, depth, rule, MAX_FALSE_ALARM / trial)
        tried = [[_attempt(s)] for s in out]
        t0 = time.perf_counter()  # the budget of the retries (the first attempt may compile)
        for step in (RETRY_STEPS_MAG if rule not in ("given", "fixed") else ()):
            todo = [i for i, s in enumerate(out)
                    if not s.summary["identified"] and len(frames[i].xy_px) >= MIN_POINTS]
            d = depth + step
            if not todo or not MIN_RETRY_MAG <= d <= max_catalog_depth(self.catalog):
                continue
            if time.perf_counter() - t0 > self.retry_budget_s:
                for i in todo:
                    out[i].summary["notes"].append(f"not retried at other depths: the "
                                                   f"{self.retry_budget_s:g} s budget is spent")
                break
            trial += 1
            again = self._solve_at([frames[i] for i in todo], d, f"retry {step:+g} from {depth:g}",
                                   MAX_FALSE_ALARM / trial)
            for i, s in zip(todo, again, strict=True):
                tried[i].append(_attempt(s))
                if s.summary["identified"]:
                    out[i] = s
        for s, t in zip(out, tried, strict=True):
            s.summary["depths_tried"] = t
        return out

    def _search_fov(self, frames: list) -> list[FrameSolution]:
        """Frames of a camera whose FOV is not known: solved in turn with the FOVs of
        :func:`fov_ladder` over the range (each a camera of that FOV, the identifier not told the focal
        length), every frame keeping the first identified solution, whose fitted FOV it reports. The
        ladder bounds the search; each FOV's depth retries have the time budget."""
        out: list = [None] * len(frames)
        tried: list = [[] for _ in frames]
        for j, fov in enumerate(fov_ladder(*self.fov_range_deg)):
            todo = [i for i, s in enumerate(out) if s is None or not s.summary["identified"]]
            if not todo:
                break
            band = self._band(fov)
            first = 1 + j * (1 + len(RETRY_STEPS_MAG))  # at most this many attempts came before
            for i, sol in zip(todo, band.solve_many([frames[i] for i in todo], _trial=first), strict=True):
                tried[i] += [dict(t, fov_deg=round(fov, 3)) for t in sol.summary["depths_tried"]]
                if out[i] is None or sol.summary["identified"]:
                    out[i] = sol
        for s, t in zip(out, tried, strict=True):
            s.summary["depths_tried"] = t
            s.summary["fov_searched_deg"] = list(self.fov_range_deg)
        return out

    def _band(self, fov: float) -> Solver:
        """The solver of one FOV of the search: a camera of that FOV whose identifier is not told it."""
        if fov not in self._bands:
            cam = replace(self.camera, fov_deg=fov)
            self._bands[fov] = Solver(cam, identifier=self._identifier_given, mode=self.mode, lam=self.lam,
                                      catalog=self.catalog, mag_limit=self.mag_limit, seed=self.seed,
                                      capacity=self.capacity, database_cache=self.database_cache,
                                      retry_budget_s=self.retry_budget_s, use_brightness=self.use_brightness,
                                      refine=self.refine, _fov_known=False)
        return self._bands[fov]

    def _solve_at(self, frames: list, depth, depth_rule: str, alpha: float) -> list[FrameSolution]:
        """``frames`` identified in one call of the identifier with the catalog at ``depth``, a solution
        kept when its false-alarm probability is at most ``alpha``."""
        t0 = time.perf_counter()
        counts = np.array([len(f.xy_px) for f in frames])
        cat, db = self.database(depth)
        cap = _pad(int(counts.max())) if self.capacity is None else self.capacity
        b = len(frames)
        xy = np.zeros((b, cap, 2), np.float32)
        valid = np.zeros((b, cap), bool)
        flux = np.zeros((b, cap), np.float32) if all(f.flux is not None for f in frames) else None
        for i, f in enumerate(frames):
            xy[i, :len(f.xy_px)] = f.xy_px
            valid[i, :len(f.xy_px)] = True
            if flux is not None:
                flux[i, :len(f.xy_px)] = f.flux
        ident = self.identifier if flux is not None else _without_brightness(self.identifier)
        told = self.camera if self._fov_known else self.camera.told(focal=False)
        sol = solve(ident, db, xy, valid, camera=told, flux=flux, key=self.seed)
        sol = jax.device_get(sol._replace(detail=None))
        cams = frame_cameras(sol, xy, valid, cat, self.camera, fit=self.identifier.family != "mvdt")
        mode, lam = _describe(self.identifier)
        rejects = not (self.identifier.family == "mvdt" and mode == "faithful")
        if self.refine and rejects:  # faithful mode stays the paper's: its labels as they are
            cams = self._refined(cams, xy, valid, cat)
        elapsed = time.perf_counter() - t0
        context = dict(camera=self.camera, cat=cat, catalog=cat.name, depth=depth, depth_rule=depth_rule,
                       mode=mode, lam=lam, rejects_chance=rejects, time_s=elapsed / b,
                       fov_known=self._fov_known, use_brightness=self.use_brightness,
                       per_point=hypotheses_per_point(ident), alpha=alpha)
        out = []
        for i, f in enumerate(frames):
            n = len(f.xy_px)
            row = jax.tree_util.tree_map(lambda a, i=i: a[i], sol)
            att, rays, labels, mirrored = (c[i] for c in cams)
            out.append(_frame_solution(f, labels[:n], att, rays[:n], row, mirrored, **context))
        return out

    def _refined(self, cams, xy, valid, cat):
        """``cams`` (:func:`frame_cameras`) after :func:`mvdt_jax.refine.refine_frames`: the camera with
        radial distortion, the labels again against the catalog stars it puts in the frame, the rays."""
        from .refine import refine_frames

        atts, _, labels, mirrored = cams
        flip = np.where(mirrored[:, None], MIRROR_FLIP[None, :], 1.0).astype(np.float32)
        xy_fit = xy * flip[:, None, :]
        centre = self.camera.centre
        centre = None if centre is None else np.asarray(centre, np.float32)[None, :] * flip
        att, labels, rays = refine_frames(xy_fit, valid, labels, cat, width=self.camera.width_px,
                                          height=self.camera.height, centre=centre,
                                          fit_centre=centre is None, flip=flip)
        atts = [jax.tree_util.tree_map(lambda a, i=i: a[i], att) for i in range(len(labels))]
        return atts, rays, labels, mirrored

    def _trim(self, frame: Frame) -> Frame:
        n = len(frame.xy_px)
        if self.capacity is None or n <= self.capacity:
            return frame
        if frame.flux is None:
            raise FrameError(f"{frame.file or 'frame'}: {n} points, more than the solver's capacity "
                             f"{self.capacity}, and no flux to keep the brightest")
        keep = np.sort(np.argsort(-np.asarray(frame.flux), kind="stable")[:self.capacity])
        return Frame(np.asarray(frame.point_ids)[keep], np.asarray(frame.xy_px)[keep],
                     np.asarray(frame.flux)[keep], frame.file)


_DATABASES: dict = {}
_DATABASES_KEPT = 4


def _frame_database(ident, cat, fov_deg: float, cache_dir):
    """The identifier's database of ``cat`` at ``fov_deg``, built once for each recipe (identifiers of
    one kind with the same database options share it)."""
    inner = getattr(ident, "improved", ident)
    key = (ident.family, getattr(inner, "skip_ranks", None), getattr(ident, "kind", None), id(cat), fov_deg,
           cache_dir)
    if key not in _DATABASES:
        if len(_DATABASES) >= _DATABASES_KEPT:
            _DATABASES.pop(next(iter(_DATABASES)))
        _DATABASES[key] = (cat, ident.build_database(cat, fov_deg, cache_dir=cache_dir))
    return _DATABASES[key][1]


def _check_frames(frames: Sequence[Frame]) -> list:
    out = []
    for f in frames:
        xy = np.asarray(f.xy_px, np.float64).reshape(-1, 2)
        if len(f.point_ids) != len(xy):
            raise FrameError(f"{f.file or 'frame'}: {len(f.point_ids)} point ids for {len(xy)} points")
        if not np.all(np.isfinite(xy)):
            raise FrameError(f"{f.file or 'frame'}: non-finite centroid coordinates")
        if f.flux is not None and len(np.ravel(f.flux)) != len(xy):
            raise FrameError(f"{f.file or 'frame'}: {len(np.ravel(f.flux))} fluxes for {len(xy)} points")
        out.append(f._replace(xy_px=xy))
    return out


def frame_cameras(sol, xy, valid, cat, camera: Camera, fit: bool = False):
    """Per frame of a host :class:`~mvdt_jax.Solution` ``sol`` (``[B, ...]``) of ``xy [B, N, 2]``: the
    camera as an :class:`~mvdt_jax.attitude.Attitude` (host arrays) in the frame the identifier solved
    (mirrored ones flipped), each point's ray ``[N, 3]`` (J2000), the labels ``[N]`` (int64, -1 on
    padding) and the mirrored flag. The identifier's own camera (MVDT-SI reports it), or with ``fit`` (an
    identifier that reports labels only) a camera fitted here to its labels (one batched fit)."""
    from .attitude import fit_attitude

    labels = np.where(valid, sol.labels, -1).astype(np.int64)
    mirrored = np.asarray(sol.mirrored, bool).reshape(-1)
    flip = np.where(mirrored[:, None], MIRROR_FLIP[None, :], 1.0).astype(np.float32)  # [B, 2]
    xy_fit = (xy * flip[:, None, :]).astype(np.float32)
    width = np.float32(camera.width_px)
    if not fit:  # the identifier's camera
        att, rays = _reported_cameras(sol._replace(detail=None), flip, xy_fit, width)
    else:  # labels only: fit the camera to them
        idx = cat.index_of(np.maximum(labels, 0))
        use = (labels >= 0) & (idx >= 0)
        v = np.where(use[..., None], cat.unit_vectors[np.maximum(idx, 0)], 0.0)
        centre = camera.centre
        att = fit_attitude(xy_fit, v, use, width=float(width),
                           centre_xy=None if centre is None else np.asarray(centre)[None, :] * flip,
                           fit_centre=centre is None)
        rays = _rays(att, xy_fit)
    att, rays = jax.device_get((att, rays))
    atts = [jax.tree_util.tree_map(lambda a, i=i: a[i], att) for i in range(len(labels))]
    return atts, np.asarray(rays, np.float64), labels, mirrored


@jax.jit
def _reported_cameras(sol, flip, xy_fit, width):
    """The cameras a :class:`~mvdt_jax.Solution` ``[B, ...]`` reports, as Attitudes in the solved frames
    (with the fitted FOV across ``width``), and the rays of ``xy_fit [B, N, 2]``: one compiled program,
    where eager array operations would cost more than the identification of a frame."""
    from .attitude import pixels_to_rays
    from .result import attitude_of

    att = jax.vmap(attitude_of)(sol, flip)
    fov = 2.0 * jnp.degrees(jnp.arctan(width / (2.0 * att.focal)))
    att = att._replace(ra_deg=sol.ra_deg, dec_deg=sol.dec_deg, roll_deg=sol.roll_deg, fov_deg=fov,
                       n_used=sol.n_matched)
    return att, pixels_to_rays(att, xy_fit)


@jax.jit
def _rays(att, xy_fit):
    from .attitude import pixels_to_rays

    return pixels_to_rays(att, xy_fit)


def catalog_stars_in_frame(att, cat, camera: Camera, mirrored: bool) -> int:
    """How many catalog stars the fitted camera ``att`` puts inside the frame."""
    u = np.asarray(cat.unit_vectors, np.float64) @ np.asarray(att.rotation, np.float64)  # camera frame
    front = u[:, 2] > 1e-6
    z = np.where(front, u[:, 2], 1.0)[:, None]
    xy = np.asarray(att.centre_xy, np.float64) + float(att.focal) * u[:, :2] / z
    if mirrored:  # the fit's frame is (x, -y)
        xy[:, 1] = -xy[:, 1]
    inside = (front & (xy[:, 0] >= -0.5) & (xy[:, 0] <= camera.width_px - 0.5) & (xy[:, 1] >= -0.5)
              & (xy[:, 1] <= camera.height - 0.5))
    return int(inside.sum())


def coincidence_probability(n_points: int, n_matched: int, n_catalog: int, radius_px: float,
                            area_px2: float, per_point: int = 1) -> float:
    """An upper bound on the chance that ``n_points`` random points in a frame of ``area_px2`` pixels
    match ``n_matched`` or more of the ``n_catalog`` catalog stars in it within ``radius_px``, over the
    ``n_points**2 * per_point`` hypotheses a search may try (every point a reference, each with
    ``per_point`` candidate views and stars, against every point): ``min(1, hypotheses * P(X >=
    n_matched))`` with ``X ~ Binomial(n_catalog, 1 - exp(-n_points pi r^2 / area))``. A true solution has
    many stars matched to a fraction of a pixel (vanishing chance); a wrong one found among dense catalog
    stars and many points has a few matches at a few pixels."""
    from scipy.stats import binom

    p = -math.expm1(-n_points * math.pi * radius_px**2 / area_px2)
    tail = float(binom.sf(n_matched - 1, max(n_catalog, n_matched), p))
    return min(1.0, float(n_points) ** 2 * per_point * tail)


def hypotheses_per_point(ident) -> int:
    """How many hypotheses an identifier forms per reference point (views x candidates per view):
    MVDT-SI's ``views * n_cand`` (improved mode's one-missing-neighbour candidates too); 1 for the
    others, whose searches this does not model."""
    cfg = getattr(getattr(ident, "improved", ident), "config", None)
    if cfg is None:
        return 1
    return cfg.views * cfg.n_cand * (2 if cfg.skip else 1)


def brightness_probability(flux, mags) -> float | None:
    """The chance that the measured brightness of the labelled points ranks with their catalog stars'
    magnitudes at least this well when the labels are unrelated to the stars (one-sided Spearman test;
    ``flux [L]``, larger = brighter; ``mags [L]`` V): near 0 for a true solution, whose brighter points
    are the brighter stars; ``None`` with fewer than :data:`BRIGHTNESS_MIN_STARS` usable pairs. A
    wrong solution's labels are stars the points are not, so their order is unrelated to the flux."""
    from scipy.stats import spearmanr

    flux, mags = np.asarray(flux, np.float64), np.asarray(mags, np.float64)
    ok = np.isfinite(flux) & (flux > 0) & np.isfinite(mags)
    if ok.sum() < BRIGHTNESS_MIN_STARS or np.ptp(flux[ok]) == 0 or np.ptp(mags[ok]) == 0:
        return None
    return float(spearmanr(-np.log(flux[ok]), mags[ok], alternative="greater").pvalue)


def fisher_combination(*p_values) -> float:
    """Fisher's combination of independent tests' p-values (``-2 sum ln p`` against chi^2 with ``2 k``
    degrees of freedom): the false-alarm probability of a solution judged by the geometric chance test
    and the brightness test together. It exceeds the geometric one alone when the brightness says
    nothing (``p`` near 1), so a frame keeps the smaller of the two: a solution is accepted when either
    is below :data:`MAX_FALSE_ALARM`, a false-alarm rate of at most twice that (a union bound)."""
    from scipy.stats import chi2

    p = np.clip(np.asarray(p_values, np.float64), 1e-300, 1.0)
    return float(chi2.sf(-2.0 * np.sum(np.log(p)), 2 * len(p)))


def _unidentified_message(n: int, n_labelled: int, reason: int, rejects_chance: bool) -> str:
    if n == 0:
        return "not identified: no stars found"
    if n < MIN_POINTS:
        return f"not identified: {n} point(s), at least {MIN_POINTS} are needed"
    if n_labelled >= MIN_ATTITUDE_MATCHES:
        return f"not identified: the {n_labelled} matched stars give no usable attitude (degenerate geometry)"
    if n_labelled == 0 and int(reason) == reasons.IDENTIFIED:  # the identifier's, undone by the refinement
        return ("not identified: the identifier's labels did not hold up against the catalog stars its "
                "camera, refitted with distortion, puts in the frame")
    if n_labelled == 0 and rejects_chance:
        why = reasons.REASONS[int(reason)] if 0 <= int(reason) < len(reasons.REASONS) else "unknown"
        return f"not identified: no hypothesis passed the identifier's tests (first failed: {why})"
    return (f"not identified: {n_labelled} star(s) matched, at least {MIN_ATTITUDE_MATCHES} are needed to "
            "fit and check an attitude")


def _frame_solution(f: Frame, labels, att, rays, one, mirrored: bool, *, camera: Camera, cat, catalog, depth,
                    depth_rule, mode, lam, rejects_chance: bool, time_s, fov_known: bool = True,
                    use_brightness: bool = True, per_point: int = 1, alpha: float = MAX_FALSE_ALARM
                    ) -> FrameSolution:
    """Summary and outputs of one frame after the batched identification."""
    n = len(f.xy_px)
    labels = np.asarray(labels, np.int64)
    notes = []
    outside = int(np.sum((f.xy_px[:, 0] < -0.5) | (f.xy_px[:, 0] > camera.width_px - 0.5)
                         | (f.xy_px[:, 1] < -0.5) | (f.xy_px[:, 1] > camera.height - 0.5)))
    if outside:
        notes.append(f"{outside} point(s) lie outside the {camera.width_px} x {camera.height} px frame")
    n_labelled = int(np.sum(labels >= 0))
    ra = np.full(n, np.nan)
    dec = np.full(n, np.nan)
    resid = np.full(n, np.nan)
    ok = False
    chance = None
    p_brightness = None
    if n_labelled >= MIN_ATTITUDE_MATCHES and bool(att.ok):
        rms_px = float(att.rms_arcsec) / float(att.plate_scale_arcsec)
        n_cat = catalog_stars_in_frame(att, cat, camera, mirrored)
        radius_px = max(CHANCE_RADIUS_MIN_PX, CHANCE_RADIUS_RMS * rms_px)
        chance = coincidence_probability(n, n_labelled, n_cat, radius_px,
                                         float(camera.width_px) * float(camera.height), per_point)
        if f.flux is not None:
            lab = labels >= 0
            mags = np.asarray(cat.magnitudes)[cat.index_of(labels[lab])]
            p_brightness = brightness_probability(np.asarray(f.flux)[lab], mags)
            if use_brightness and p_brightness is not None:  # the brightness order may rescue a solution
                chance = min(chance, fisher_combination(chance, p_brightness))
    # an identifier that rejects doubtful solutions rejects one that could be chance; faithful MVDT-SI
    # (the paper, which rejects nothing) keeps it and flags it implausible
    if not fov_known and chance is not None and rms_px > MAX_RMS_PX and rejects_chance:
        # the identifier's residual limit was that of the FOV tried, not of the one fitted
        message = f"not identified: residual RMS {rms_px:.2f} px is above {MAX_RMS_PX:g} px"
    elif chance is not None and chance > alpha and rejects_chance:
        message = (f"not identified: {n_labelled} matches at {rms_px:.2f} px RMS among {n_cat} catalog stars "
                   f"in the frame could be chance (false-alarm probability {chance:.1e} > {alpha:.2g})")
    elif chance is not None:
        ok = True
        ra, dec = unit_to_radec(rays)
        resid = np.where(labels >= 0, np.asarray(att.residual_arcsec[:n], np.float64), np.nan)
        message = f"identified {n_labelled} of {n} points"
    else:
        message = _unidentified_message(n, n_labelled, one.reason, rejects_chance)
    if not ok:
        labels = np.full(n, -1, np.int64)
        att = None
    plausible = attitude = wcs_args = None
    if ok:
        att = att._replace(residual_arcsec=np.asarray(att.residual_arcsec[:n]))
        rms_px = float(att.rms_arcsec) / float(att.plate_scale_arcsec)
        fov_dev = float(att.fov_deg) / float(camera.horizontal_fov_deg) - 1.0
        plausible = (rms_px <= WARN_RMS_PX and (abs(fov_dev) <= WARN_FOV_DEVIATION or not fov_known)
                     and chance <= alpha)
        if chance > alpha:
            notes.append(f"{n_labelled} matches at {rms_px:.2f} px RMS could be chance (false-alarm "
                         f"probability {chance:.1e}): the labels are probably wrong")
        if rms_px > WARN_RMS_PX:
            notes.append(f"residual RMS {rms_px:.1f} px is large: some labels are probably wrong")
        if fov_known and abs(fov_dev) > WARN_FOV_DEVIATION:
            notes.append(f"the fitted FOV {float(att.fov_deg):.3f} deg differs from the given "
                         f"{camera.horizontal_fov_deg:g} by {100 * fov_dev:+.1f} %: the labels are probably "
                         "wrong (or the frame width is)")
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
            "mirrored": bool(mirrored),
            "distortion": None if not hasattr(att, "k1") else {
                "k1": round(float(att.k1), 6), "k2": round(float(att.k2), 6), "terms": int(att.n_terms),
                "scale_px": round(float(att.scale), 3), "model": "undistortion r_u = r_d (1 + k1 rho^2 + "
                "k2 rho^4), rho = r_d / scale (mvdt_jax.distortion)"},
        }
        wcs_args = (centre_in, camera, mirrored)
    summary = {
        "file": str(f.file),
        "catalog": catalog,
        "mag_limit": depth,
        "mag_limit_rule": depth_rule,
        "n_catalog_stars": int(len(cat)),
        "fov_deg": float(camera.horizontal_fov_deg) if fov_known else None,
        "width_px": int(camera.width_px),
        "height_px": int(camera.height),
        "parity": camera.parity,
        "mode": mode,
        "lam": lam,
        "n_points": n,
        "n_identified": int(np.sum(labels >= 0)),
        "identified": ok,
        "mirrored": bool(mirrored) if ok else None,
        "plausible": plausible,
        "false_alarm_probability": chance,
        "brightness_probability": p_brightness,
        "brightness_used": bool(use_brightness and p_brightness is not None),
        "message": message,
        "notes": notes,
        "time_s": round(time_s, 4),
        "reference": None,
        "attitude": attitude,
    }
    ref_index = int(one.ref_index)
    if ok and 0 <= ref_index < n:
        summary["reference"] = {"point_id": str(f.point_ids[ref_index]), "star_id": int(one.ref_star)}
    return FrameSolution(summary, labels, ra, dec, resid, att, cat, one, wcs_args)


def frame_wcs(att, centre_px, camera: Camera, mirrored: bool):
    """FITS WCS header of a solved frame: TAN, or TAN-SIP where the camera has radial distortion. A
    mirrored solution was fitted in the flipped frame ``(x, -y)``: its CD matrix's y column changes
    sign, so ``det CD < 0`` says the image is mirrored."""
    from .wcs import tan_wcs_header

    k1, k2 = float(getattr(att, "k1", 0.0)), float(getattr(att, "k2", 0.0))
    header = tan_wcs_header(np.asarray(att.rotation, np.float64), float(att.focal),
                            np.asarray(centre_px, np.float64), int(camera.width_px), int(camera.height),
                            k1=k1, k2=k2, distortion_scale_px=float(getattr(att, "scale", 0.0)) or None)
    if mirrored:
        for key in ("CD1_2", "CD2_2"):
            header[key] = -header[key]
    return header


def guess_frame_size(xy_px) -> tuple:
    """Frame size ``(width, height)`` guessed from the points: the width is the power of two nearest
    (in ratio) to the largest coordinate (489 -> 512, 513.7 -> 512, 1000 -> 1024; the boundary between
    512 and 1024 is 724) and the frame square. Pass the size when it is known: the optical centre is
    taken at the frame centre."""
    xy = np.asarray(xy_px, np.float64).reshape(-1, 2)
    m = float(np.max(xy)) if xy.size else 0.0
    if not m >= 1.0:
        raise FrameError("cannot guess the frame size from the coordinates (none is >= 1): pass the width")
    width = int(2 ** round(math.log2(m)))
    return width, width


def frame_camera(fov_deg, width_px, height_px, **fields) -> Camera:
    """A frame's :class:`~mvdt_jax.Camera` from user options, a bad value as a :class:`FrameError`."""
    try:
        return Camera(width_px=width_px, height_px=height_px, fov_deg=fov_deg, **fields)
    except CameraError as exc:
        raise FrameError(str(exc)) from None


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
            camera = Camera(width_px=int(summary["width_px"]), height_px=int(summary["height_px"]),
                            fov_deg=float(summary["fov_deg"]))
            lim = frame_max_rms_arcsec(camera)
            if a["rms_arcsec"] > lim:
                txt += f"; the default max_rms_arcsec = {lim:g}″ rejects that"
        parts.append(txt)
    return "; ".join(parts)


