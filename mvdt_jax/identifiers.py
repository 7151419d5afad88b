"""One way in: ``mj.solve(identifier, database, xy, valid, camera=..., flux=..., key=...) -> Solution``.

Every identifier of the project is a small frozen object with the same three methods -- MVDT-SI
(:class:`MVDT`: faithful, improved, SVST-SI are its configurations), the cascade (:class:`Cascade`, a
wrapper of improved MVDT-SI), the four baselines (:class:`Baseline`: GMV, Pyramid, STOD, SISS) and the two
peers (:class:`Peer`: tetra3rs, cedar-solve):

- ``build_database(catalog, fov_deg, cache_dir=None)``: its own database for a catalog and FOV;
- ``database_bytes(database)``: what its matching reads;
- ``solve(database, xy, valid, *, camera, flux, key, truth)``: the :class:`~mvdt_jax.Solution` of a batch
  (what :func:`solve` calls).

:data:`IDENTIFIERS` holds one of each by id (the ids the experiments name), :func:`identifier` makes one
with options, :func:`solve` runs one, and :func:`identify` is the short form of the common case
(MVDT-SI by ``lam`` and ``mode``). What an identifier is *told* of the camera (the focal length, the
optical centre) is the caller's choice and lives in the :class:`~mvdt_jax.Camera`; what it *uses* is its
own: the baselines need the focal length (the paper protocol's per-map scale), MVDT-SI takes the optical
centre and, in improved mode, checks the plate scale against a given focal length; the peers get the
frame size and FOV through their database.

Axis order at this boundary: ``xy [B, N, 2]`` (or one map ``[N, 2]``) is (x, y) in the frame's units
(pixels for pixel frames, with rows growing downwards for a physical camera; docs/ALGORITHM.md §3.1).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field, fields, replace
from typing import Any, ClassVar, Protocol

import numpy as np

from .batching import identify_maps
from .camera import Camera
from .config import SVST_SI_CONFIG, MVDTConfig, RunOptions, config_mode, make_config
from .parity import check_parity
from .result import Solution, host_solution


class Identifier(Protocol):
    """What every identifier provides (module docstring)."""

    name: str
    family: str

    def build_database(self, catalog, fov_deg: float, cache_dir=None): ...

    def database_bytes(self, database) -> int: ...

    def solve(self, database, xy, valid=None, *, camera: Camera | None = None, flux=None, key=None,
              truth=None) -> Solution: ...


# ---------------------------------------------------------------------------------------- MVDT-SI

RUN_FIELDS = tuple(f.name for f in fields(RunOptions))
CONFIG_FIELDS = tuple(f.name for f in fields(MVDTConfig))


def _split_mvdt_options(options: dict) -> tuple[dict, dict, dict]:
    """``options`` as (MVDTConfig fields, RunOptions fields, the identifier's own: skip_ranks, check,
    name); an unknown key raises a one-line ``ValueError``."""
    own = {k: options[k] for k in ("skip_ranks", "check", "name") if k in options}
    run = {k: options[k] for k in RUN_FIELDS if k in options}
    cfg = {k: v for k, v in options.items() if k not in own and k not in run}
    unknown = sorted(set(cfg) - set(CONFIG_FIELDS))
    if unknown:
        allowed = sorted(set(CONFIG_FIELDS) | set(RUN_FIELDS) | {"skip_ranks", "check"})
        raise ValueError(f"unknown MVDT-SI option(s) {', '.join(unknown)}; allowed: {', '.join(allowed)}")
    return cfg, run, own


@dataclass(frozen=True)
class MVDT:
    """MVDT-SI with one configuration (:class:`~mvdt_jax.MVDTConfig`, the algorithm) run one way
    (:class:`~mvdt_jax.RunOptions`, which changes no label; its unset fields take the defaults of the
    configuration's mode, :func:`~mvdt_jax.config.config_mode`).

    ``MVDT.faithful(lam)`` is the paper as written, ``MVDT.improved()`` our improved mode, ``SVST`` the
    paper's single-view baseline; keyword options are MVDTConfig or RunOptions fields. ``skip_ranks``:
    the guide database's one-missing-neighbour views (:func:`mvdt_jax.build_database`); ``check``:
    validate the points on the host first (shape, mask, finiteness; off for device arrays already
    checked)."""

    config: MVDTConfig = MVDTConfig()
    run: RunOptions = RunOptions()
    skip_ranks: int = 4
    check: bool = True
    name: str = "MVDT-SI"
    family: ClassVar[str] = "mvdt"

    def __post_init__(self):
        if not isinstance(self.config, MVDTConfig) or not isinstance(self.run, RunOptions):
            raise ValueError("MVDT(config, run) takes an MVDTConfig and a RunOptions")
        self.config.validate()
        self.run.validate()

    @classmethod
    def of(cls, lam=None, mode: str = "faithful", **options) -> MVDT:
        """MVDT-SI in ``mode`` with ``lam`` references (``None`` = all) and ``options`` (module docstring)."""
        cfg, run, own = _split_mvdt_options(options)
        return cls(make_config(lam, mode, **cfg), RunOptions(**run), **own)

    @classmethod
    def faithful(cls, lam=None, **options) -> MVDT:
        """The paper as written (random references when ``N > lam``)."""
        return cls.of(lam, "faithful", **options)

    @classmethod
    def improved(cls, lam=None, **options) -> MVDT:
        """Improved mode: centre-first references, top-k candidates, one-to-one labels, camera fit,
        relabelling and rejection (docs/ALGORITHM.md §7)."""
        return cls.of(lam, "improved", **options)

    def with_options(self, **options) -> MVDT:
        """This identifier with MVDTConfig / RunOptions fields (or skip_ranks, check, name) replaced."""
        cfg, run, own = _split_mvdt_options(options)
        return replace(self, config=replace(self.config, **cfg).validate(), run=replace(self.run, **run),
                       **own)

    @property
    def mode(self) -> str:
        """``"improved"`` or ``"faithful"``: the mode whose switches the configuration has."""
        return config_mode(self.config)

    @property
    def resolved_run(self) -> RunOptions:
        """The run options with the mode's defaults filled in."""
        return self.run.resolved(self.mode)

    def build_database(self, catalog, fov_deg: float, cache_dir=None):
        """The guide database (:func:`mvdt_jax.build_database`; ``cache_dir``: kept on disk there,
        ``"auto"`` for the default folder, :mod:`mvdt_jax.database_cache`)."""
        if cache_dir is None:
            from .database import build_database

            return build_database(catalog, fov_deg=fov_deg, skip_ranks=self.skip_ranks)
        from .database_cache import load_or_build_database

        return load_or_build_database(catalog, fov_deg, skip_ranks=self.skip_ranks, cache_dir=cache_dir)

    def database_bytes(self, database) -> int:
        return int(database.nbytes("matching"))

    def solve(self, database, xy, valid=None, *, camera: Camera | None = None, flux=None, key=None,
              truth=None) -> Solution:
        """MVDT-SI on ``xy [N, 2]`` or ``[B, N, 2]`` (any unit; scale invariant), ``valid [N]`` /
        ``[B, N]`` (default all). ``camera``: its parity; its optical centre (:attr:`Camera.centre`:
        given or the frame centre, unless unknown or ``fit_centre``, when the fit estimates it -- a small
        field determines it weakly); its focal length (:attr:`Camera.focal`, scalar or ``[B]``), against
        which improved mode rejects a solution whose fitted focal length is off by more than
        ``max_focal_error`` (a wrong match rarely has the right plate scale). ``flux [N]`` / ``[B, N]``
        (larger = brighter) ranks the references of ``reference="brightest"`` (required there).
        ``key``: ``jax.random`` key or int seed of the random reference choice when ``N > lam``
        (default 0; map ``b`` uses ``split(key, B)[b]``). Fewer than 4 valid points give all -1."""
        camera = Camera() if camera is None else camera
        parity = check_parity(camera.parity)
        cfg = self.config.validate()
        if cfg.known_centre and camera.centre is None:  # the fit would hold the centre at (0, 0)
            raise ValueError("known_centre=True needs a camera with a known optical centre; it is set when "
                             "one is given")
        return identify_maps(database, xy, valid, cfg, self.resolved_run, parity=parity, key=key,
                             check=self.check, optical_centre=camera.centre, focal=camera.focal, flux=flux)


SVST = MVDT(SVST_SI_CONFIG, name="SVST-SI")
"""The paper's single-view single-triangle baseline: triangle {M0, M1, M2} of one random reference."""


@dataclass(frozen=True)
class Cascade:
    """Improved MVDT-SI λ=N through the two-stage cascade (:mod:`mvdt_jax.cascade`): a cheap first stage
    finishes the maps it can certify, the rest run ``improved`` in full; the same labels as ``improved``
    (docs/CASCADE.md). ``config``: the :class:`~mvdt_jax.cascade.CascadeConfig`; ``profile``: wait for
    each stage and time it (``Solution.detail.stage_s``; time throughput without it). The result's
    ``detail`` is the :class:`~mvdt_jax.cascade.CascadeStats` (which stage decided each map)."""

    improved: MVDT = MVDT.improved()
    config: Any = None
    profile: bool = False
    name: str = "MVDT-SI"
    family: ClassVar[str] = "mvdt"

    def __post_init__(self):
        from .cascade import CascadeConfig

        if self.config is None:
            object.__setattr__(self, "config", CascadeConfig())
        self.config.validate()
        if self.improved.mode != "improved" or self.improved.config.lam is not None:
            raise ValueError("the cascade runs improved mode with lam=None (λ=N) only: faithful mode "
                             "reports the best hypothesis of all references, with no relabel that makes "
                             "another start converge to the same labels")

    @property
    def mode(self) -> str:
        return "improved"

    def with_options(self, **options) -> Cascade:
        """This cascade with the improved identifier's options replaced (:meth:`MVDT.with_options`)."""
        return replace(self, improved=self.improved.with_options(**options))

    def build_database(self, catalog, fov_deg: float, cache_dir=None):
        return self.improved.build_database(catalog, fov_deg, cache_dir)

    def database_bytes(self, database) -> int:
        return self.improved.database_bytes(database)

    def solve(self, database, xy, valid=None, *, camera: Camera | None = None, flux=None, key=None,
              truth=None) -> Solution:
        """:meth:`MVDT.solve`'s inputs and output (``detail``: the stages' :class:`CascadeStats`)."""
        from .cascade import run_cascade

        camera = Camera() if camera is None else camera
        check_parity(camera.parity)
        return run_cascade(database, xy, valid, self.improved, self.config, key=key, parity=camera.parity,
                           optical_centre=camera.centre, focal=camera.focal, flux=flux, profile=self.profile)


# ------------------------------------------------------------------------------- baselines, peers

BASELINE_NAMES = {"gmv": "GMV", "pyramid": "Pyramid", "stod": "STOD (approx.)", "siss": "SISS (approx.)"}


@dataclass(frozen=True)
class Baseline:
    """A baseline of :mod:`mvdt_jax.baselines` (``kind``: ``"gmv"``, ``"pyramid"``, ``"stod"``,
    ``"siss"``), given the true camera geometry: the focal length with the frame size, or, without a
    frame, the paper protocol's per-map scale (the camera's ``focal_px``); ``options`` go to its identify."""

    kind: str
    options: dict = field(default_factory=dict, hash=False)
    family: ClassVar[str] = "baseline"

    def __post_init__(self):
        if self.kind not in BASELINE_NAMES:
            raise ValueError(f"unknown baseline {self.kind!r}; one of {', '.join(BASELINE_NAMES)}")

    @property
    def name(self) -> str:
        return BASELINE_NAMES[self.kind]

    @property
    def module(self):
        return importlib.import_module(f"mvdt_jax.baselines.{self.kind}")

    def build_database(self, catalog, fov_deg: float, cache_dir=None):
        return getattr(self.module, f"build_{self.kind}_database")(catalog, fov_deg)

    def database_bytes(self, database) -> int:
        return int(database.nbytes())

    def solve(self, database, xy, valid=None, *, camera: Camera | None = None, flux=None, key=None,
              truth=None) -> Solution:
        camera = Camera() if camera is None else camera
        focal = camera.focal
        if focal is None:
            raise ValueError(f"{self.name} needs the camera geometry: the focal length (with the frame size "
                             "for pixel frames; the paper protocol's per-map scale otherwise)")
        geometry = ({"f_px": np.asarray(focal), **camera.frame} if camera.has_frame
                    else {"scale": np.asarray(focal)})
        xy, valid = _host_points(xy, valid)
        res = self.module.identify(database, xy, valid, parity=camera.parity, **geometry, **self.options)
        return host_solution(res.labels, res.identified, detail=res)


PEER_NAMES = {"tetra3rs": ("tetra3rs", "tetra3rs_adapter", "build_tetra3rs_database"),
              "cedar": ("cedar-solve", "cedar_adapter", "build_cedar_database")}


@dataclass(frozen=True)
class Peer:
    """A peer star identifier (:mod:`mvdt_jax.peers`: ``"tetra3rs"``, ``"cedar"``) on pixel frames.
    ``order``: how the centroids are handed over (``"random"``, ``"brightest"`` by the flux, or by the
    catalog magnitude of ``truth`` when no flux is given -- an oracle the records state; see
    :func:`mvdt_jax.peers.common.frame_orders`); ``options`` go to the adapter's solve. The solution's
    RA/Dec are the peer's; its other attitude fields are left unset (``detail.attitude`` has the peer's
    own RA, Dec, roll and FOV in its conventions)."""

    kind: str
    order: str = "random"
    options: dict = field(default_factory=dict, hash=False)
    family: ClassVar[str] = "peer"

    def __post_init__(self):
        if self.kind not in PEER_NAMES:
            raise ValueError(f"unknown peer {self.kind!r}; one of {', '.join(PEER_NAMES)}")

    @property
    def name(self) -> str:
        return PEER_NAMES[self.kind][0]

    def available(self) -> bool:
        from .peers.common import peer_available

        return peer_available(self.name)

    @property
    def module(self):
        if not self.available():
            raise RuntimeError(f"{self.name} is not installed here (see docs/BASELINES.md)")
        return importlib.import_module(f"mvdt_jax.peers.{PEER_NAMES[self.kind][1]}")

    def build_database(self, catalog, fov_deg: float, cache_dir=None):
        return getattr(self.module, PEER_NAMES[self.kind][2])(catalog, fov_deg)

    def database_bytes(self, database) -> int:
        return int(database.nbytes())

    def solve(self, database, xy, valid=None, *, camera: Camera | None = None, flux=None, key=None,
              truth=None) -> Solution:
        camera = Camera() if camera is None else camera
        if not camera.has_frame:
            raise ValueError(f"{self.name} needs pixel frames (a camera with width_px)")
        xy, valid = _host_points(xy, valid)
        seed = int(key) if isinstance(key, int | np.integer) else 0
        res = self.module.solve(database, xy, valid, **camera.frame, parity=camera.parity, order=self.order,
                                truth=None if truth is None else np.asarray(truth),
                                flux=None if flux is None else np.asarray(flux), seed=seed, **self.options)
        att = res.attitude
        ra, dec = (None, None) if att is None else (att[:, 0], att[:, 1])
        return host_solution(res.labels, res.identified, detail=res, ra_deg=ra, dec_deg=dec)


def _host_points(xy, valid):
    xy = np.asarray(xy)
    valid = np.ones(xy.shape[:-1], bool) if valid is None else np.asarray(valid, bool)
    if xy.ndim == 2:
        raise ValueError("baselines and peers take a batch: xy [B, N, 2]")
    return xy, valid


# ------------------------------------------------------------------------------------- the registry

IDENTIFIERS: dict[str, Identifier] = {
    "mvdt_faithful": MVDT.faithful(),
    "mvdt_improved": MVDT.improved(),
    "mvdt_cascade": Cascade(),
    "svst_si": SVST,
    **{k: Baseline(k) for k in BASELINE_NAMES},
    **{k: Peer(k) for k in PEER_NAMES},
}
"""One identifier of each kind by id (the ids the experiments and the CLI name)."""


def identifier(name: str, **options) -> Identifier:
    """The identifier ``name`` (a key of :data:`IDENTIFIERS`) with ``options``: MVDT-SI and the cascade
    take ``lam`` (MVDT-SI only), MVDTConfig and RunOptions fields, ``skip_ranks`` and ``check`` (the
    cascade also ``cascade=CascadeConfig(...)`` and ``profile``); a baseline its identify's keywords; a
    peer ``order`` and its solve's keywords. Raises ``KeyError`` for an unknown name, ``RuntimeError``
    when a peer is not installed and ``ValueError`` for a bad option."""
    if name not in IDENTIFIERS:
        raise KeyError(f"unknown identifier {name!r}: one of {', '.join(IDENTIFIERS)}")
    base = IDENTIFIERS[name]
    if isinstance(base, MVDT):
        lam = options.pop("lam", base.config.lam)
        return base.with_options(lam=lam, **options)
    if isinstance(base, Cascade):
        if options.pop("lam", None) is not None:
            raise ValueError("the cascade runs improved mode with lam=None (λ=N) only")
        cc = options.pop("cascade", None)
        profile = options.pop("profile", False)
        return Cascade(base.improved.with_options(**options), cc, profile)
    if isinstance(base, Peer):
        if not base.available():
            raise RuntimeError(f"{base.name} is not installed here (see docs/BASELINES.md)")
        return Peer(base.kind, options.pop("order", base.order), options)
    return Baseline(base.kind, options)


def solve(identifier: Identifier, database, xy, valid=None, *, camera: Camera | None = None, flux=None,
          key=None, truth=None) -> Solution:
    """Identify star maps: ``identifier`` (:class:`MVDT`, :class:`Cascade`, :class:`Baseline`,
    :class:`Peer`) on ``xy [B, N, 2]`` (or one map ``[N, 2]``; baselines and peers take a batch) with
    ``valid [B, N]`` (default all), using ``database`` (``identifier.build_database(catalog, fov_deg)``).

    ``camera``: what is known of the camera (:class:`~mvdt_jax.Camera`; default: nothing, physical
    parity); ``flux [B, N]``: each point's brightness (larger = brighter) where measured; ``key``:
    ``jax.random`` key or int seed of the identifier's random choices (default 0); ``truth [B, N]``:
    simulated catalog ids, read only by a peer's catalog-brightness order (an oracle).

    Returns the :class:`~mvdt_jax.Solution` (its ``labels [B, N]`` are catalog ids, -1 none)."""
    if camera is not None and not isinstance(camera, Camera):
        raise ValueError(f"camera must be a mvdt_jax.Camera, got {type(camera).__name__}")
    return identifier.solve(database, xy, valid, camera=camera, flux=flux, key=key, truth=truth)


def identify(db, xy, valid=None, lam: int | None = None, mode: str = "faithful", key=None, *,
             camera: Camera | None = None, flux=None) -> Solution:
    """The common case: MVDT-SI in ``mode`` (``"faithful"``: the paper as written, or ``"improved"``)
    with ``lam`` references (``None`` = λ=N) on ``xy [N, 2]`` / ``[B, N, 2]`` with ``valid``; the same
    as ``solve(MVDT.of(lam, mode), db, xy, valid, camera=camera, flux=flux, key=key)``."""
    return solve(MVDT.of(lam, mode), db, xy, valid, camera=camera, flux=flux, key=key)
