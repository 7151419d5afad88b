"""Configuration: the algorithm (:class:`MVDTConfig` and its presets) and how a batch is run
(:class:`RunOptions`). Both are frozen and validated; the camera is :class:`mvdt_jax.Camera`, and the
database's own options (depth, skip ranks) are :func:`mvdt_jax.build_database`'s (the identifier
:class:`mvdt_jax.MVDT` carries its ``skip_ranks``).

Run options change how many maps are vectorised at once and which compiled kernel runs them, not
what is computed for a map (improved mode's float32 camera fit can round differently at another chunk
width or bucket, which can move a label in a rare map: docs/ALGORITHM.md §11).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

MODES = ("faithful", "improved")
MATCHERS = ("window", "brute")
REFERENCE_RULES = ("random", "centre", "brightest")


@dataclass(frozen=True)
class MVDTConfig:
    """The algorithm's static configuration (hashable: one compilation per distinct value). How a batch
    is run (chunk width, size buckets, devices) is :class:`RunOptions`, not part of it.

    lam: reference stars per map (None = all N); views: 1 or 2; triangles: 1 or 2 per view;
    matcher: "window" or "brute"; window: candidates per window search; box: verification box side
    in standardised units; strip: guide neighbours tested per point in verification (0 = all M);
    reference: "random" (faithful), "centre" or "brightest" (needs ``flux``).
    Improved-mode switches: n_cand: guide candidates kept per view (top-k of eq. 6); verify_top: verify
    only the hypotheses with the smallest s (0 = all); one_to_one: one point per catalog star; refine:
    camera fit + relabel against the catalog stars in the field (refine_rounds times); fit_centre /
    known_centre: the camera's optical centre fitted or given; reject: report a map unidentified when
    fewer than min_matches stars or an RMS above max_rms_arcsec remain; match_k, match_floor_arcsec,
    match_cap_arcsec: the relabel radius clip(match_k * rms, floor, cap); skip: also match every view
    against the guide stars' one-missing-neighbour views (``database.SKIP_PATTERNS``), skip_window
    candidates per search, for references whose catalog neighbour lies outside the map or is missing;
    max_focal_error: with a camera whose focal length ``f`` is known (:attr:`mvdt_jax.Camera.focal`),
    reject a solution whose fitted focal length is off ``f`` by more than this fraction.
    fast_first_fit: with a known optical centre, the first camera fit (from the winning hypothesis' labels,
    before the first relabel) by ``fit_attitude_one(..., fast=True)`` -- the same optimum to float32 rounding
    at a third of the cost, not bit-identical (the cascade sets it; improved mode itself keeps the default
    fit).
    fast_refine_fit: ... and the same fast fit for the fits after each relabel (the reported camera).
    """

    lam: int | None = None
    views: int = 2
    triangles: int = 2
    matcher: str = "window"
    window: int = 128
    box: float = 0.1
    strip: int = 8
    reference: str = "random"
    n_cand: int = 1
    verify_top: int = 0
    one_to_one: bool = False
    refine: bool = False
    refine_rounds: int = 2
    fit_centre: bool = True
    reject: bool = False
    min_matches: int = 5  # a wrong hypothesis fits 4 points within max_rms_arcsec far too often
    max_rms_arcsec: float = 120.0
    match_k: float = 4.0
    match_floor_arcsec: float = 20.0
    match_cap_arcsec: float = 300.0
    skip: bool = False
    skip_window: int = 256
    max_focal_error: float = 0.05
    known_centre: bool = False  # set when the camera's optical centre is given (it needs one)
    fast_first_fit: bool = False
    fast_refine_fit: bool = False

    def validate(self):
        if self.lam is not None and (isinstance(self.lam, bool) or not isinstance(self.lam, int | np.integer)
                                     or self.lam < 1):
            raise ValueError(f"lam must be None (λ=N) or an integer >= 1, got {self.lam!r}")
        if self.views not in (1, 2):
            raise ValueError(f"views must be 1 or 2, got {self.views!r}")
        if self.triangles not in (1, 2):
            raise ValueError(f"triangles must be 1 or 2, got {self.triangles!r}")
        if self.matcher not in MATCHERS:
            raise ValueError(f"matcher must be one of {MATCHERS}, got {self.matcher!r}")
        if not isinstance(self.window, int | np.integer) or self.window < 1:
            raise ValueError(f"window must be an integer >= 1, got {self.window!r}")
        if not isinstance(self.strip, int | np.integer) or self.strip < 0:
            raise ValueError(f"strip must be an integer >= 0, got {self.strip!r}")
        if not (np.isfinite(self.box) and self.box > 0):
            raise ValueError(f"box must be > 0, got {self.box!r}")
        if self.reference not in REFERENCE_RULES:
            raise ValueError(f"reference must be one of {REFERENCE_RULES}, got {self.reference!r}")
        for name in ("n_cand", "refine_rounds", "min_matches", "skip_window"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if isinstance(self.verify_top, bool) or not isinstance(self.verify_top, int | np.integer) \
                or self.verify_top < 0:
            raise ValueError(f"verify_top must be an integer >= 0, got {self.verify_top!r}")
        for name in ("max_rms_arcsec", "match_k", "match_floor_arcsec", "match_cap_arcsec",
                     "max_focal_error"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a number > 0, got {v!r}")
        return self


IMPROVED = dict(reference="centre", n_cand=3, one_to_one=True, refine=True, reject=True, skip=True,
                verify_top=64)
"""The switches that make ``mode="improved"`` (each can be turned off for an ablation)."""


def config_mode(cfg: MVDTConfig) -> str:
    """``"improved"`` when ``cfg`` has any of :data:`IMPROVED`'s switches (an ablation that turns some
    off is still improved mode), else ``"faithful"``: which :data:`RUN_DEFAULTS` suit its kernel."""
    return "improved" if any(getattr(cfg, k) == v for k, v in IMPROVED.items()) else "faithful"


SVST_SI_CONFIG = MVDTConfig(lam=1, views=1, triangles=1)
"""The paper's single-view single-triangle baseline: triangle {M0, M1, M2} of one random reference."""


@dataclass(frozen=True)
class RunOptions:
    """How MVDT-SI (:class:`mvdt_jax.MVDT`) runs a batch (hashable; none of it is meant to change a label).

    chunk: maps vectorised at once (``None``: the mode's default, :data:`RUN_DEFAULTS`);
    buckets: hypothesis kernels by padded size (:func:`mvdt_jax.batching.size_buckets`; 1 = every map
    at the batch's padded size; each is one more kernel to compile; ``None``: the mode's default);
    devices: local devices that share the batch axis (``None``: all).
    """

    chunk: int | None = None
    buckets: int | None = None
    devices: int | None = None

    def validate(self) -> RunOptions:
        for name in ("chunk", "buckets", "devices"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1):
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        return self

    def resolved(self, mode: str) -> RunOptions:
        """These options with the mode's chunk and buckets filled in (``devices`` as given)."""
        self.validate()
        d = RUN_DEFAULTS["improved" if mode == "improved" else "faithful"]
        return replace(self, chunk=d.chunk if self.chunk is None else int(self.chunk),
                       buckets=d.buckets if self.buckets is None else int(self.buckets)).validate()


RUN_DEFAULTS = {"faithful": RunOptions(chunk=16, buckets=3), "improved": RunOptions(chunk=64, buckets=2)}
"""Per mode, the chunk width and size buckets the committed results were made with. Faithful: 16, the
fastest width with size buckets; improved: 64, and 2 buckets because its hypothesis kernel is the larger
to compile (a third gives the same labels a little faster but a markedly longer first call;
docs/ALGORITHM.md §11)."""


def make_config(lam=None, mode="faithful", **overrides) -> MVDTConfig:
    """The :class:`MVDTConfig` of a mode with overrides (``matcher``, ``window``, ``views`` ...)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    cfg = MVDTConfig(lam=None if lam is None else lam)
    if mode == "improved":
        cfg = replace(cfg, **IMPROVED)
    return replace(cfg, **overrides).validate()
