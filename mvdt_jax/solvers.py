"""One interface for every identifier: ``make_solver(name, catalog, fov_deg).solve(maps, camera)``.

Every identifier of the project -- MVDT-SI (faithful, improved, improved through the cascade), SVST-SI,
the four baselines (GMV, Pyramid, STOD, SISS) and the two peers (tetra3rs, cedar-solve) -- is one entry
of :data:`SOLVERS`.
An entry builds a :class:`MapSolver` from a catalog and a FOV (its own database); the solver takes a
:class:`MapBatch` (the points) and a :class:`MapCamera` (what is known of the camera) and returns a
:class:`Solution` with the same fields for all, a per-map reason code (:mod:`mvdt_jax.reasons`) among
them, and the solver's own result in ``detail``.

What a solver is *told* (the focal length, the optical centre) is the caller's choice and lives in the
camera; what it *uses* is the solver's: the baselines need the focal length (or the paper's scale),
MVDT-SI uses the optical centre and, in improved mode, checks the plate scale against a given focal
length; the peers get the frame size and FOV.

Axis order at this boundary: ``xy [B, N, 2]`` is (x, y) in the frame's units (pixels from the top-left
corner for pixel frames, with rows growing downwards for a physical camera: SPEC "Parity").
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from . import reasons
from .config import SVST_SI, MVDTConfig, RunOptions, split_database_options
from .identify import identify
from .parity import PARITIES


class MapBatch(NamedTuple):
    """The points of ``B`` maps.

    xy ``[B, N, 2]`` float (see the module docstring for units and axes); valid ``[B, N]`` bool;
    flux ``[B, N]`` (brightness, larger = brighter) or ``None``; truth ``[B, N]`` catalog ids of the
    simulated points (``-1`` false star) or ``None`` -- only the peers' catalog-brightness order reads it,
    an oracle stated as such in their records; key: ``jax.random`` key (or int seed) of the solvers'
    random choices (default 0).
    """

    xy: Any
    valid: Any
    flux: Any = None
    truth: Any = None
    key: Any = None


@dataclass(frozen=True)
class MapCamera:
    """What is known of the camera of a batch (frozen; ``validate`` checks it).

    parity: ``"physical"`` or ``"mirrored"`` (SPEC "Parity"; MVDT-SI also takes ``"auto"``);
    width_px, height_px: the frame size of pixel frames (``None``: the paper protocol's tangent plane;
        ``height_px`` defaults to ``width_px``);
    centre_px: the optical centre ``(x, y)`` in the maps' units, or ``None`` (MVDT-SI fits it);
    focal_px: focal length in the maps' units per radian, scalar or ``[B]``, or ``None`` (unknown);
    scale: the paper protocol's per-map scale ``[B]`` (map units per tangent-plane unit; baselines only).
    """

    parity: str = "physical"
    width_px: int | None = None
    height_px: int | None = None
    centre_px: tuple | None = None
    focal_px: Any = None
    scale: Any = None

    def validate(self) -> MapCamera:
        if self.parity not in PARITIES:
            raise ValueError(f"parity must be one of {', '.join(PARITIES)}, got {self.parity!r}")
        for name in ("width_px", "height_px"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1):
                raise ValueError(f"{name} must be a positive integer or None, got {v!r}")
        if self.centre_px is not None:
            c = np.asarray(self.centre_px, np.float64)
            if c.shape != (2,) or not np.all(np.isfinite(c)):
                raise ValueError(f"centre_px must be two finite numbers, got {self.centre_px!r}")
        return self

    @property
    def frame(self) -> dict:
        """``width_px`` and ``height_px`` as keywords (empty for the paper protocol)."""
        if self.width_px is None:
            return {}
        return {"width_px": int(self.width_px),
                "height_px": int(self.width_px if self.height_px is None else self.height_px)}


class Solution(NamedTuple):
    """What every solver returns for ``B`` maps of ``N`` points.

    labels ``[B, N] int32``: catalog id per point, ``-1`` none (always -1 on invalid points);
    n_matched ``[B] int32``: points labelled; identified ``[B] bool``: the solver reported the map
    identified; reason ``[B] int32``: why (:data:`mvdt_jax.reasons.REASONS`); detail: the solver's own
    result (:class:`mvdt_jax.Identification`, ``BaselineResult`` or ``PeerResult``), for what only that
    solver reports (attitude, scores, status, solve times).
    """

    labels: np.ndarray
    n_matched: np.ndarray
    identified: np.ndarray
    reason: np.ndarray
    detail: Any = None


class MapSolver(Protocol):
    """The interface: ``name`` (the records' algorithm name), ``database_bytes`` and ``solve``."""

    name: str

    @property
    def database_bytes(self) -> int: ...

    def solve(self, maps: MapBatch, camera: MapCamera) -> Solution: ...


def _unsolved_reasons(identified) -> np.ndarray:
    """Reasons of a solver that says only whether it solved a map: identified or no hypothesis."""
    return np.where(np.asarray(identified), reasons.IDENTIFIED, reasons.NO_HYPOTHESIS).astype(np.int32)


# ---------------------------------------------------------------------------------------- MVDT-SI


@dataclass(frozen=True)
class MVDTSolver:
    """MVDT-SI (or SVST-SI) over :func:`mvdt_jax.identify` with one guide database.

    ``mode`` "faithful" / "improved" with ``lam`` (``None``: λ=N) and ``options`` (MVDTConfig fields),
    or a full ``config``; ``run``: :class:`mvdt_jax.config.RunOptions`; ``check``: validate the points on
    the host first (:func:`mvdt_jax.identify`'s ``check``; off for device arrays already checked)."""

    name: str
    database: Any
    mode: str = "faithful"
    lam: int | None = None
    config: MVDTConfig | None = None
    options: dict = field(default_factory=dict)
    run: RunOptions | None = None
    check: bool = False

    @property
    def database_bytes(self) -> int:
        return int(self.database.nbytes("matching"))

    def _told(self, maps: MapBatch, camera: MapCamera) -> dict:
        """identify's keywords for what the camera and the maps say: the optical centre, the focal
        length (improved mode checks the plate scale against it; faithful mode has no use for it) and
        the points' flux."""
        extra = {}
        if camera.centre_px is not None:
            extra["optical_centre"] = tuple(float(c) for c in camera.centre_px)
        if camera.focal_px is not None and self.mode == "improved":
            extra["focal"] = camera.focal_px
        if maps.flux is not None:
            extra["flux"] = maps.flux
        return extra

    def solve(self, maps: MapBatch, camera: MapCamera) -> Solution:
        camera.validate()
        extra = self._told(maps, camera)
        key = maps.key if maps.key is not None else 0
        kw = {"config": self.config} if self.config is not None else {"lam": self.lam, "mode": self.mode}
        res = identify(self.database, maps.xy, maps.valid, key=key, parity=camera.parity, check=self.check,
                       run=self.run, **kw, **extra, **self.options)
        res = jax.block_until_ready(res)
        return Solution(np.asarray(res.labels), np.asarray(res.n_matched), np.asarray(res.identified),
                        np.asarray(res.reason), res)


@dataclass(frozen=True)
class CascadeSolver(MVDTSolver):
    """Improved MVDT-SI λ=N through the two-stage cascade (:func:`mvdt_jax.cascade.identify_cascade`):
    the same labels as :class:`MVDTSolver` in improved mode where stage 1 certifies a map, the full
    path elsewhere. ``cascade``: its :class:`mvdt_jax.cascade.CascadeConfig` (``None``: defaults)."""

    cascade: Any = None

    def solve(self, maps: MapBatch, camera: MapCamera) -> Solution:
        from .cascade import identify_cascade

        camera.validate()
        extra = self._told(maps, camera)
        run = {} if self.run is None else {k: v for k, v in vars(self.run).items() if v is not None}
        res = identify_cascade(self.database, maps.xy, maps.valid, cascade=self.cascade,
                               key=maps.key if maps.key is not None else 0, parity=camera.parity,
                               check=self.check, **extra, **run, **self.options)
        res = jax.block_until_ready(res)
        return Solution(np.asarray(res.labels), np.asarray(res.n_matched), np.asarray(res.identified),
                        np.asarray(res.reason), res)


def _mvdt(mode, lam=None, config=None, name="MVDT-SI", cls=None):
    def build(catalog, fov_deg, *, database=None, run=None, check=False, cascade=None, **options):
        options, db_options = split_database_options(options)
        if database is not None and db_options:
            raise ValueError(f"database options {sorted(db_options)} given with a built database")
        if database is None:
            from .database import build_database

            database = build_database(catalog, fov_deg=fov_deg, **db_options)
        if cls is CascadeSolver:
            if options.pop("lam", None) is not None:
                raise ValueError("the cascade runs improved mode with lam=None (λ=N) only")
            return CascadeSolver(name, database, mode=mode, options=options, run=run, check=check,
                                 cascade=cascade)
        return MVDTSolver(name, database, mode=mode, lam=options.pop("lam", lam), config=config,
                          options=options, run=run, check=check)
    return build


# ------------------------------------------------------------------------------- baselines, peers


@dataclass(frozen=True)
class BaselineSolver:
    """A baseline of :mod:`mvdt_jax.baselines` (given the true camera geometry: ``camera.focal_px``
    with the frame size, or the paper protocol's ``camera.scale``); ``options`` go to its identify."""

    name: str
    module: Any
    database: Any
    options: dict = field(default_factory=dict)

    @property
    def database_bytes(self) -> int:
        return int(self.database.nbytes())

    def solve(self, maps: MapBatch, camera: MapCamera) -> Solution:
        camera.validate()
        if camera.scale is not None:
            geometry = {"scale": np.asarray(camera.scale)}
        elif camera.focal_px is not None and camera.width_px is not None:
            geometry = {"f_px": np.asarray(camera.focal_px), **camera.frame}
        else:
            raise ValueError(f"{self.name} needs the camera geometry: scale (paper maps) or focal_px with "
                             "width_px (pixel frames)")
        res = self.module.identify(self.database, np.asarray(maps.xy), np.asarray(maps.valid),
                                   parity=camera.parity, **geometry, **self.options)
        return Solution(np.asarray(res.labels), np.asarray(res.n_matched), np.asarray(res.identified),
                        _unsolved_reasons(res.identified), res)


@dataclass(frozen=True)
class PeerSolver:
    """A peer star identifier (:mod:`mvdt_jax.peers`) on pixel frames. ``order``: how the centroids are
    handed over ("random", "brightest" by the maps' flux, or by catalog magnitude when no flux is given;
    see :func:`mvdt_jax.peers.common.frame_orders`); ``options`` go to the adapter's solve."""

    name: str
    module: Any
    database: Any
    order: str = "random"
    options: dict = field(default_factory=dict)

    @property
    def database_bytes(self) -> int:
        return int(self.database.nbytes())

    def with_order(self, order: str) -> PeerSolver:
        """The same solver (and database) handing the centroids over in another order."""
        return replace(self, order=order)

    def solve(self, maps: MapBatch, camera: MapCamera) -> Solution:
        camera.validate()
        if camera.width_px is None:
            raise ValueError(f"{self.name} needs pixel frames (camera.width_px)")
        seed = maps.key if isinstance(maps.key, int | np.integer) else 0
        res = self.module.solve(
            self.database, np.asarray(maps.xy), np.asarray(maps.valid), **camera.frame, parity=camera.parity,
            order=self.order, truth=None if maps.truth is None else np.asarray(maps.truth),
            flux=None if maps.flux is None else np.asarray(maps.flux), seed=int(seed), **self.options)
        return Solution(np.asarray(res.labels), np.asarray(res.n_matched), np.asarray(res.identified),
                        _unsolved_reasons(res.identified), res)


def _module_builder(cls, name, module, builder, **fixed):
    def build(catalog, fov_deg, *, database=None, **options):
        mod = importlib.import_module(module)
        db = database if database is not None else getattr(mod, builder)(catalog, fov_deg)
        kw = {k: options.pop(k) for k in fixed if k in options}
        return cls(name, mod, db, **{**fixed, **kw}, options=options)
    return build


# ------------------------------------------------------------------------------------- the registry


@dataclass(frozen=True)
class SolverEntry:
    """One identifier: ``name`` (records' "algorithm"), ``family`` ("mvdt", "baseline", "peer"),
    ``mode`` (MVDT-SI's), ``build(catalog, fov_deg, *, database=None, **options) -> MapSolver`` and
    ``available()`` (an optional package installed)."""

    name: str
    family: str
    build: Callable
    mode: str | None = None
    available: Callable[[], bool] = lambda: True


def _peer_available(peer: str) -> Callable[[], bool]:
    def available() -> bool:
        from .peers.common import peer_available

        return peer_available(peer)
    return available


def _baseline(name, module):
    return SolverEntry(name, "baseline", _module_builder(BaselineSolver, name, f"mvdt_jax.baselines.{module}",
                                                         f"build_{module}_database"))


SOLVERS: dict[str, SolverEntry] = {
    "mvdt_faithful": SolverEntry("MVDT-SI", "mvdt", _mvdt("faithful"), mode="faithful"),
    "mvdt_improved": SolverEntry("MVDT-SI", "mvdt", _mvdt("improved"), mode="improved"),
    "mvdt_cascade": SolverEntry("MVDT-SI", "mvdt", _mvdt("improved", cls=CascadeSolver), mode="improved"),
    "svst_si": SolverEntry("SVST-SI", "mvdt", _mvdt("faithful", config=SVST_SI, name="SVST-SI")),
    "gmv": _baseline("GMV", "gmv"),
    "pyramid": _baseline("Pyramid", "pyramid"),
    "stod": _baseline("STOD (approx.)", "stod"),
    "siss": _baseline("SISS (approx.)", "siss"),
    "tetra3rs": SolverEntry("tetra3rs", "peer",
                            _module_builder(PeerSolver, "tetra3rs", "mvdt_jax.peers.tetra3rs_adapter",
                                            "build_tetra3rs_database", order="random"),
                            available=_peer_available("tetra3rs")),
    "cedar": SolverEntry("cedar-solve", "peer",
                         _module_builder(PeerSolver, "cedar-solve", "mvdt_jax.peers.cedar_adapter",
                                         "build_cedar_database", order="random"),
                         available=_peer_available("cedar-solve")),
}
"""Every identifier by id (the ids of ``experiments/compare.py``'s ``algorithms``)."""


def make_solver(solver_id: str, catalog, fov_deg: float, *, database=None, **options) -> MapSolver:
    """The solver ``solver_id`` (a key of :data:`SOLVERS`) for ``catalog`` at ``fov_deg`` degrees.

    ``database``: an already built database of that solver's kind (MVDT-SI: a
    :class:`mvdt_jax.GuideDatabase`), shared rather than rebuilt; ``options``: the entry's options
    (MVDT-SI: ``lam``, ``run`` and MVDTConfig fields; baselines and peers: their identify/solve keywords,
    peers also ``order``). Raises ``KeyError`` for an unknown id and ``RuntimeError`` when the solver's
    package is not installed."""
    if solver_id not in SOLVERS:
        raise KeyError(f"unknown solver {solver_id!r}: one of {', '.join(SOLVERS)}")
    entry = SOLVERS[solver_id]
    if not entry.available():
        raise RuntimeError(f"{entry.name} is not installed here (see docs/BASELINES.md)")
    return entry.build(catalog, fov_deg, database=database, **options)


def pad_to(maps: MapBatch, b: int) -> MapBatch:
    """``maps`` padded with empty maps (no valid point) to ``b`` maps, so that every batch of a run has
    one shape (one compilation). ``b`` must be at least the batch size."""
    n = np.shape(maps.xy)[0]
    if b < n:
        raise ValueError(f"cannot pad {n} maps to {b}")
    if b == n:
        return maps
    pad = b - n

    def p(a, value=0):
        if a is None:
            return None
        a = jnp.asarray(a)
        return jnp.pad(a, ((0, pad),) + ((0, 0),) * (a.ndim - 1), constant_values=value)
    return maps._replace(xy=p(maps.xy), valid=p(maps.valid, False), flux=p(maps.flux),
                         truth=p(maps.truth, -1))
