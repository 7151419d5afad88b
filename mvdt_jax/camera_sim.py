"""Camera-realistic star frames: ``simulate(db, key, n, protocol="camera", camera=, detector=, sky=)``.

The simulated instrument is a :class:`mvdt_jax.Camera` (frame size, FOV, radial distortion ``k1``) and
a :class:`Detector` (what it records of each star); a preset (``camera="esa_tetra3"``, package data in
``mvdt_jax/data/camera/``) names both. The SKY catalog (deep, e.g. Hipparcos to V <= 9) is what the
camera sees; the guide database ``db`` is what the identifier knows. Per frame, all frames of a batch
in one jit-compiled ``vmap`` (frame ``b`` keyed by ``split(key, B)[b]``):

1. boresight ``b`` uniform on the sphere, roll U(0, 2 pi); camera axes X = ``ex`` (columns), Y = ``ey``
   (rows, growing downwards), Z = ``b`` with ``ex = cos(roll) e1 + sin(roll) e2``,
   ``ey = -sin(roll) e1 + cos(roll) e2`` (``e1, e2`` east / north at ``b``): a right-handed frame, a
   physical camera image (parity ``"physical"``, docs/ALGORITHM.md §3.1), as the ``sensor`` protocol;
2. pinhole ``f_px = (W/2) / tan(fov_deg/2)`` about the optical axis at ``(W/2, H/2)`` (continuous
   coordinates from the frame's top-left corner), then radial distortion ``r_d = r (1 + k1 (r / (W/2))^2)``;
   a star is in the frame when its distorted position lies in ``[0, W) x [0, H)``; the ``n_sky_cand``
   brightest such stars (by V) are the candidates (more in the frame raises);
3. instrumental magnitude ``m = V + colour_coeff ((B-V) - 0.6) + N(0, mag_noise^2)`` (B-V = 0.6 where
   the sky has none), detected with probability ``1 / (1 + exp((m - detect_mag50) / detect_width_mag))``;
4. detected stars closer than ``merge_px`` (true positions) merge transitively (connected components,
   found exactly: :func:`_merge`): fluxes ``10^(-0.4 m)`` add, the centroid is flux-weighted, the truth
   is the brightest member's; undetected stars take no part (the detection is drawn per star first);
5. centroid noise ``N(0, s^2)`` per axis, ``s = centroid_noise_px 10^(0.2 (m - centroid_ref_mag))``
   clipped to ``[centroid_noise_min_px, centroid_noise_max_px]``; a centroid pushed out of the frame is
   lost (an extractor reports none there);
6. Poisson(``false_rate``) false detections uniform in the frame, magnitudes uniform in
   ``[brightest real detection, detect_mag50 + 2 detect_width_mag]``;
7. the ``max_detections`` brightest detections kept (an extractor's max_sources), shuffled, padded.

Truth is the GUIDE id (``db.ids``) of a detected guide star, ``-1`` otherwise; ``info["kind"]`` says
why: 0 padding, 1 guide star, 2 real star not in the guide catalog, 3 false detection, 4 merged blend
(its truth is its brightest member's guide id, or -1).
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from functools import partial
from importlib import resources

import jax
import jax.numpy as jnp
import numpy as np

from .camera import Camera, CameraError
from .catalog import Catalog
from .database import GuideDatabase, field_lists
from .database_cache import catalog_digest
from .geometry import sky_cell_jnp, tangent_basis
from .star_maps import StarMaps, as_key, check_count

REFERENCE_BV = 0.6  # the colour at which the instrumental magnitude equals V (and for stars without B-V)
FALSE_TAIL = 1e-12  # the false-detection slots hold a Poisson draw except with this probability
MERGE_WINDOW_MIN = 24  # x-sorted neighbours each detection is compared with (at least)
_SLOT_ROUND = 8  # false-detection slots and merge windows are rounded up to this: fewer distinct compiles
KIND_PAD, KIND_GUIDE, KIND_SKY, KIND_FALSE, KIND_BLEND = 0, 1, 2, 3, 4
_CHUNK_MAPS = 256  # frames vmapped at once (lax.map over chunks bounds memory on big batches)
SIM_CAMERA_FIELDS = ("width_px", "height_px", "fov_deg", "k1")  # what the simulator models of the camera


@dataclass(frozen=True)
class Detector:
    """What the simulated camera records of each star (module docstring: what each field does).

    Detection: ``detect_mag50`` (magnitude detected half the time), ``detect_width_mag`` (logistic
    width; 0 = a sharp cut), ``mag_noise`` (Gaussian sigma of the instrumental magnitude),
    ``colour_coeff`` (mag per mag of B-V - 0.6). Centroids: ``centroid_noise_px`` at
    ``centroid_ref_mag``, growing 10^(0.2 dm), clipped to ``[centroid_noise_min_px,
    centroid_noise_max_px]``. ``false_rate``: mean false detections per frame; ``merge_px``: merge
    distance; ``max_detections``: brightest detections kept. Construction validates (one-line
    :class:`ValueError`)."""

    detect_mag50: float = 6.5
    detect_width_mag: float = 0.25
    mag_noise: float = 0.1
    colour_coeff: float = 0.0
    centroid_noise_px: float = 0.1
    centroid_ref_mag: float = 5.0
    centroid_noise_min_px: float = 0.02
    centroid_noise_max_px: float = 1.0
    false_rate: float = 1.0
    merge_px: float = 2.0
    max_detections: int = 64

    def __post_init__(self):
        self.validate()

    def validate(self) -> Detector:
        v = self.max_detections
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise ValueError(f"max_detections must be a positive integer, got {v!r}")
        for f in (f.name for f in dataclasses.fields(self) if f.type == "float"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, int | float | np.number) or not np.isfinite(v):
                raise ValueError(f"{f} must be a finite number, got {v!r}")
        for f in ("detect_width_mag", "mag_noise", "centroid_noise_px", "centroid_noise_min_px",
                  "false_rate", "merge_px"):
            if getattr(self, f) < 0:
                raise ValueError(f"{f} must be >= 0, got {getattr(self, f)!r}")
        if self.centroid_noise_max_px < self.centroid_noise_min_px:
            raise ValueError(f"centroid_noise_max_px={self.centroid_noise_max_px!r} is below "
                             f"centroid_noise_min_px={self.centroid_noise_min_px!r}")
        if self.false_rate > 1e3:
            raise ValueError(f"false_rate must be <= 1000 per frame, got {self.false_rate!r}")
        return self


DETECTOR_FIELDS = tuple(f.name for f in dataclasses.fields(Detector))
GENERIC_CAMERA = Camera(width_px=1024, height_px=1024, fov_deg=12.0)  # with Detector(): preset "generic"


def corner_radius(cam: Camera) -> float:
    """Distance of the frame's corners from the optical axis, in half-widths."""
    return float(np.hypot(1.0, cam.height / cam.width_px))


def k1_fold_limit(cam: Camera) -> float:
    """The most negative k1 whose projection stays monotonic out to the corners: ``r (1 + k1 r^2)``
    peaks at ``r* = 1 / sqrt(-3 k1)`` with value ``2 r* / 3``, which must lie beyond the corner."""
    return -4.0 / (27.0 * corner_radius(cam) ** 2)


def check_simulated_camera(cam: Camera) -> Camera:
    """``cam`` if the simulator can take frames with it (a frame size, a FOV, the optical axis at the
    frame centre, ``k1`` only and not folding), else a one-line :class:`ValueError`."""
    if not isinstance(cam, Camera):
        raise ValueError(f"a simulated camera must be a mvdt_jax.Camera, got {type(cam).__name__}")
    if cam.width_px is None or cam.height_px is None or cam.fov_deg is None:
        raise ValueError("a simulated camera needs width_px, height_px and fov_deg")
    if cam.centre_px is not None or cam.fit_centre or cam.parity != "physical":
        raise ValueError("the simulator puts the optical axis at the frame centre (W/2, H/2) and takes "
                         "physical frames: leave centre_px, fit_centre and parity at their defaults")
    if cam.k2 != 0.0:
        raise ValueError("the simulator models radial distortion by k1 only (k2 must be 0)")
    if cam.k1 <= k1_fold_limit(cam):
        raise ValueError(f"k1={cam.k1!r} folds the projection inside the frame (needs k1 > "
                         f"{k1_fold_limit(cam):.4g})")
    return cam


def split_camera_fields(d: Mapping) -> tuple[Camera, Detector, str]:
    """A flat mapping of camera and detector fields (a preset file, a Hydra camera config, a record's
    ``camera``) as ``(Camera, Detector, name)``; missing fields keep their defaults (the generic
    camera's), unknown ones raise a one-line ``ValueError``."""
    if not isinstance(d, Mapping):
        raise ValueError(f"a camera must be a mapping of fields, got {type(d).__name__}")
    d = {str(k): v for k, v in d.items()}
    name = str(d.pop("name", "custom"))
    known = set(SIM_CAMERA_FIELDS) | set(DETECTOR_FIELDS)
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"camera {name!r}: unknown field(s) {', '.join(unknown)}; allowed: "
                         f"{', '.join(sorted(known | {'name'}))}")
    try:
        cam = dataclasses.replace(GENERIC_CAMERA, **{k: d[k] for k in SIM_CAMERA_FIELDS if k in d})
        det = Detector(**{k: d[k] for k in DETECTOR_FIELDS if k in d})
        check_simulated_camera(cam)
    except (CameraError, ValueError, TypeError) as exc:
        raise ValueError(f"camera {name!r}: {exc}") from None
    return cam, det, name


def camera_fields(camera: Camera, detector: Detector, name: str = "custom") -> dict:
    """The flat mapping :func:`split_camera_fields` reads: the simulated camera's fields, the
    detector's and the name (what records store and hash)."""
    return {"name": name, **{k: getattr(camera, k) for k in SIM_CAMERA_FIELDS},
            **dataclasses.asdict(detector)}


def camera_presets() -> tuple[str, ...]:
    """Names of the camera presets (package data ``mvdt_jax/data/camera/*.yaml``)."""
    folder = resources.files("mvdt_jax.data").joinpath("camera")
    return tuple(sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".yaml")))


def load_camera_preset(name: str) -> tuple[Camera, Detector, str]:
    """A preset (a name of :func:`camera_presets`, or a path to a YAML file of the same fields) as
    ``(Camera, Detector, name)``."""
    import yaml

    if str(name).endswith((".yaml", ".yml")):
        from pathlib import Path

        path = Path(name)
        if not path.is_file():
            raise ValueError(f"no camera file {name!r}")
        text, stem = path.read_text(), path.stem
    else:
        if name not in camera_presets():
            raise ValueError(f"no camera preset {name!r}; presets: {', '.join(camera_presets())}")
        text, stem = resources.files("mvdt_jax.data").joinpath("camera", f"{name}.yaml").read_text(), name
    d = yaml.safe_load(text) or {}
    return split_camera_fields({"name": stem} | dict(d))


def simulated_instrument(camera, detector=None) -> tuple[Camera, Detector, str]:
    """What ``simulate(..., camera=, detector=)`` was given, as ``(Camera, Detector, name)``: a preset
    name (its detector unless ``detector`` is given), a flat mapping of fields, or a
    :class:`~mvdt_jax.Camera` (with ``detector`` or the default :class:`Detector`)."""
    if isinstance(camera, str):
        cam, det, name = load_camera_preset(camera)
    elif isinstance(camera, Mapping):
        cam, det, name = split_camera_fields(camera)
    elif isinstance(camera, Camera):
        cam, det, name = check_simulated_camera(camera), Detector(), "custom"
    else:
        raise ValueError("protocol='camera' needs camera=mvdt_jax.Camera(...), a preset name or a mapping")
    if detector is not None:
        if not isinstance(detector, Detector):
            raise ValueError(f"detector must be a mvdt_jax.camera_sim.Detector, got "
                             f"{type(detector).__name__}")
        det = detector
    return cam, det, name


# ------------------------------------------------------------------------------------------- host side
_SKY_CACHE: dict = {}


def _undistorted_corner_tan(cam: Camera) -> float:
    """tan of the largest angle from the axis that the frame's corners see (undistorted radius)."""
    rc = corner_radius(cam)
    r = rc
    if cam.k1 < 0:  # barrel: the corner sees further out; bisect r (1 + k1 r^2) = rc below the fold
        lo, hi = rc, 1.0 / np.sqrt(-3.0 * cam.k1)
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if mid * (1 + cam.k1 * mid**2) < rc else (lo, mid)
        r = hi
    return r * float(np.tan(np.deg2rad(cam.fov_deg) / 2.0))


def _prepare_sky(sky: Catalog, db: GuideDatabase, cam: Camera) -> dict:
    """Device arrays of the sky (``[S]``/``[S, 3]`` float32, guide id or -1 per star) and its cube-map
    field lists (every sky star a frame with its boresight in a cell can hold); cached by content."""
    guide_ids = np.asarray(db.ids, dtype=np.int64)
    key = (catalog_digest(sky), hash(guide_ids.tobytes()), round(_undistorted_corner_tan(cam), 12))
    if key in _SKY_CACHE:
        return _SKY_CACHE[key]
    in_guide = np.isin(sky.ids, guide_ids)
    # the same id must name the same star (0.1 deg allows for proper motion between epochs)
    gi = np.searchsorted(guide_ids, sky.ids[in_guide], sorter=np.argsort(guide_ids))
    guide_uv = np.asarray(db.unit_vectors, np.float64)[np.argsort(guide_ids)[gi]]
    cos_sep = np.sum(guide_uv * np.asarray(sky.unit_vectors)[in_guide], axis=1)
    n_bad = int(np.sum(cos_sep < np.cos(np.deg2rad(0.1))))
    if not in_guide.any() or n_bad:
        raise ValueError(f"the ids of the sky catalog {sky.name!r} and the guide catalog {db.catalog_name!r} "
                         f"do not match ({int(in_guide.sum())} shared, {n_bad} of them at other positions)")
    missing = int(len(guide_ids) - np.isin(guide_ids, sky.ids).sum())
    if missing:
        warnings.warn(f"{missing} guide stars are not in the sky catalog {sky.name!r}: frames never show "
                      "them", stacklevel=3)
    bv = np.full(len(sky), REFERENCE_BV) if sky.colour_bv is None else np.asarray(sky.colour_bv, float)
    cells, index = field_lists(np.asarray(sky.unit_vectors, np.float64), _undistorted_corner_tan(cam))
    prep = {
        "uv": jnp.asarray(sky.unit_vectors, jnp.float32),
        "mag": jnp.asarray(sky.magnitudes, jnp.float32),
        "bv": jnp.asarray(np.where(np.isfinite(bv), bv, REFERENCE_BV), jnp.float32),
        "guide": jnp.asarray(np.where(in_guide, sky.ids, -1), jnp.int32),
        "field_index": jnp.asarray(index, jnp.int32),
        "cells": int(cells),
    }
    if len(_SKY_CACHE) >= 4:
        _SKY_CACHE.pop(next(iter(_SKY_CACHE)))
    _SKY_CACHE[key] = prep
    return prep


def _params(cam: Camera, det: Detector) -> dict:
    """The camera and detector as traced float32 scalars: changing a value does not recompile."""
    fold = 1.0 / np.sqrt(-3.0 * cam.k1) if cam.k1 < 0 else 1e18
    vals = dict(w=cam.width_px, h=cam.height_px, f=cam.focal, mag50=det.detect_mag50,
                width=det.detect_width_mag, mag_noise=det.mag_noise, cc=det.colour_coeff,
                c0=det.centroid_noise_px, c_ref=det.centroid_ref_mag, c_min=det.centroid_noise_min_px,
                c_max=det.centroid_noise_max_px, k1=cam.k1, false_rate=det.false_rate,
                merge=det.merge_px, rho_fold=fold)
    return {k: jnp.float32(v) for k, v in vals.items()}


# ----------------------------------------------------------------------------------------------- kernel
class _Draws:
    """A frame's random numbers, all cut from ONE ``jax.random.uniform`` call: each separate call
    inlines its own threefry rounds, and a handful of them dominated the kernel's compile time.
    Normals are ``ndtri`` of uniforms in the open interval (0, 1)."""

    def __init__(self, key, n: int):
        self.u = jax.random.uniform(key, (n,), minval=jnp.finfo(jnp.float32).tiny, maxval=1.0)
        self.at = 0

    def uniform(self, shape):
        size = int(np.prod(shape))
        if self.at + size > self.u.shape[0]:
            raise AssertionError("too few random numbers drawn for the frame")  # a bug, not an input error
        out = self.u[self.at:self.at + size].reshape(shape)
        self.at += size
        return out

    def normal(self, shape):
        return jax.scipy.special.ndtri(self.uniform(shape))


def _poisson(u, rate, n_slots: int):
    """Poisson(``rate``) by inverting its CDF over ``0..n_slots`` at ``u`` (``n_slots + 1`` when ``u``
    lies beyond: the caller's overflow)."""
    k = jnp.arange(n_slots + 1, dtype=jnp.float32)
    log_pmf = -rate + k * jnp.log(jnp.maximum(rate, 1e-30)) - jax.lax.lgamma(k + 1.0)
    cdf = jnp.cumsum(jnp.where(rate > 0, jnp.exp(log_pmf), (k == 0).astype(jnp.float32)))
    return jnp.sum(u > cdf).astype(jnp.int32)


def _dot3(a, v):
    """``a [..., 3] . v [3]`` written out: the same rounding whatever the batch shape."""
    return a[..., 0] * v[0] + a[..., 1] * v[1] + a[..., 2] * v[2]


def _merge(pos, flux, det, merge_px, window: int):
    """Connected components of the detected stars under ``|p_i - p_j| < merge_px``.

    Stars are sorted by x; each is compared with its ``window`` successors (an edge spans less than
    ``merge_px`` in x, so a window whose next star is still closer than that in x may miss one: that is
    reported as overflow, never dropped). Labels are found by min-label propagation with pointer jumping
    in a ``lax.while_loop`` run to its fixed point (exact: the label becomes the component's first slot).
    Args: ``pos [C, 2]`` px, ``flux [C]``, ``det [C] bool``. Returns, in x-sorted slot order:
    ``(order [C], rep [C] bool (one slot per component), centroid [C, 2] px (flux-weighted), flux_sum [C],
    size [C] int32, brightest [C] int32 (sorted slot of the brightest member), overflow [] bool)``.
    """
    c = pos.shape[0]
    xs_key = jnp.where(det, pos[:, 0], jnp.inf)
    order = jnp.argsort(xs_key)
    p, fl, d, xs = pos[order], flux[order], det[order], xs_key[order]
    slot = jnp.arange(c)
    nb = slot[:, None] + jnp.arange(1, window + 1)[None, :]  # [C, w] right-hand neighbours
    nbc = jnp.minimum(nb, c - 1)
    d2 = jnp.sum((p[:, None, :] - p[nbc]) ** 2, axis=-1)
    adj = (nb < c) & d[:, None] & d[nbc] & (d2 < merge_px**2)
    far = slot + window + 1
    farc = jnp.minimum(far, c - 1)
    overflow = jnp.any(d & (far < c) & d[farc] & (xs[farc] - xs < merge_px))
    lb = slot[:, None] - jnp.arange(1, window + 1)[None, :]  # left-hand neighbours: the same edges
    lbc = jnp.maximum(lb, 0)
    adj_left = (lb >= 0) & adj[lbc, jnp.arange(window)[None, :]]

    def step(state):
        lab, _, it = state
        right = jnp.min(jnp.where(adj, lab[nbc], c), axis=1)
        left = jnp.min(jnp.where(adj_left, lab[lbc], c), axis=1)
        new = jnp.minimum(lab, jnp.minimum(right, left))
        new = jnp.where(d, jnp.minimum(new, new[jnp.minimum(new, c - 1)]), c)  # jump to the label's label
        return new, jnp.any(new != lab), it + 1

    lab0 = jnp.where(d, slot, c)
    lab, _, _ = jax.lax.while_loop(lambda s: s[1] & (s[2] <= c), step, (lab0, jnp.any(d), jnp.int32(0)))
    seg = partial(jax.ops.segment_sum, segment_ids=lab, num_segments=c + 1)
    flux_sum = seg(fl)[:c]
    centroid = seg(fl[:, None] * p)[:c] / jnp.maximum(flux_sum, 1e-30)[:, None]
    size = seg(d.astype(jnp.int32))[:c]
    fmax = jax.ops.segment_max(jnp.where(d, fl, -1.0), lab, num_segments=c + 1)[:c]
    is_max = d & (fl == fmax[jnp.minimum(lab, c - 1)])
    brightest = jax.ops.segment_max(jnp.where(is_max, slot, -1), lab, num_segments=c + 1)[:c]
    return order, d & (lab == slot), centroid, flux_sum, size, brightest, overflow


def _camera_one(key, prm, sky, *, cells: int, n_cand: int, n_false_slots: int, n_keep: int, n_max: int,
                window: int):
    """One frame. Returns ``(xy [n_max, 2] px, valid, truth int32, kind int8, mag_inst, flux,
    overflow [] int32 (bit 0: n_max, 1: n_cand, 2: false slots, 3: merge window), info)``."""
    n_out = max(n_keep, n_max)
    draw = _Draws(key, 6 + 4 * n_cand + 3 * n_false_slots + n_out)
    b = draw.normal((3,))
    b = b / jnp.linalg.norm(b)
    roll = 2.0 * jnp.pi * draw.uniform(())
    e1, e2 = tangent_basis(b, jnp)
    cr, sr = jnp.cos(roll), jnp.sin(roll)
    ex, ey = cr * e1 + sr * e2, -sr * e1 + cr * e2
    w_px, h_px = prm["w"], prm["h"]

    idx = sky["field_index"][sky_cell_jnp(b, cells)]
    j = jnp.maximum(idx, 0)
    uv = sky["uv"][j]
    z = _dot3(uv, b)
    zs = jnp.where(z > 0, z, 1.0)
    u, w = prm["f"] * _dot3(uv, ex) / zs, prm["f"] * _dot3(uv, ey) / zs  # undistorted offsets, px
    rho2 = (u * u + w * w) / (0.5 * w_px) ** 2
    dist = 1.0 + prm["k1"] * rho2
    x, y = 0.5 * w_px + u * dist, 0.5 * h_px + w * dist
    inframe = (idx >= 0) & (z > 0) & (rho2 < prm["rho_fold"] ** 2) & (x >= 0) & (x < w_px) \
        & (y >= 0) & (y < h_px)
    vals, ci = jax.lax.top_k(jnp.where(inframe, -sky["mag"][j], -jnp.inf), n_cand)  # brightest first
    cand = jnp.isfinite(vals)
    ovf_cand = jnp.sum(inframe) > n_cand
    s = j[ci]
    pos = jnp.stack([x[ci], y[ci]], axis=-1)
    m = sky["mag"][s] + prm["cc"] * (sky["bv"][s] - REFERENCE_BV) \
        + prm["mag_noise"] * draw.normal((n_cand,))
    p_det = jax.nn.sigmoid((prm["mag50"] - m) / jnp.maximum(prm["width"], 1e-6))
    det = cand & (draw.uniform((n_cand,)) < p_det)
    flux = jnp.where(det, 10.0 ** (-0.4 * m), 0.0)

    order, rep, cpos, cflux, size, bright, ovf_merge = _merge(pos, flux, det, prm["merge"], window)
    cm = -2.5 * jnp.log10(jnp.maximum(cflux, 1e-30))
    sig = jnp.clip(prm["c0"] * 10.0 ** (0.2 * (cm - prm["c_ref"])), prm["c_min"], prm["c_max"])
    cpos = cpos + sig[:, None] * draw.normal(cpos.shape)
    rep = rep & (cpos[:, 0] >= 0) & (cpos[:, 0] < w_px) & (cpos[:, 1] >= 0) & (cpos[:, 1] < h_px)
    ctruth = sky["guide"][s][order][bright]
    ckind = jnp.where(size > 1, KIND_BLEND, jnp.where(ctruth >= 0, KIND_GUIDE, KIND_SKY))

    n_false = _poisson(draw.uniform(()), prm["false_rate"], n_false_slots)
    fvalid = jnp.arange(n_false_slots) < n_false
    fxy = draw.uniform((n_false_slots, 2)) * jnp.stack([w_px, h_px])
    hi = prm["mag50"] + 2.0 * prm["width"]
    lo = jnp.where(jnp.any(rep), jnp.minimum(jnp.min(jnp.where(rep, cm, jnp.inf)), hi),
                   prm["mag50"] - 2.0 * prm["width"])
    fm = lo + (hi - lo) * draw.uniform((n_false_slots,))

    xy = jnp.concatenate([cpos, fxy])
    valid = jnp.concatenate([rep, fvalid])
    mag = jnp.concatenate([cm, fm])
    truth = jnp.concatenate([jnp.where(rep, ctruth, -1), jnp.full((n_false_slots,), -1, jnp.int32)])
    kind = jnp.concatenate([ckind, jnp.full((n_false_slots,), KIND_FALSE, ckind.dtype)])
    kv, keep = jax.lax.top_k(jnp.where(valid, -mag, -jnp.inf), n_keep)  # the extractor's K brightest
    kept = jnp.pad(jnp.isfinite(kv), (0, n_out - n_keep))  # padding when n_max exceeds what can be kept
    keep = jnp.pad(keep, (0, n_out - n_keep))
    u_order = draw.uniform((n_out,))
    sel = jnp.argsort(jnp.where(kept, u_order, 2.0 + u_order))[:n_max]
    keep, ok = keep[sel], kept[sel]
    out_mag = jnp.where(ok, mag[keep], 0.0)
    out = (jnp.where(ok[:, None], xy[keep], 0.0), ok, jnp.where(ok, truth[keep], -1),
           jnp.where(ok, kind[keep], KIND_PAD).astype(jnp.int8), out_mag,
           jnp.where(ok, 10.0 ** (-0.4 * out_mag), 0.0))
    overflow = sum(jnp.where(flag, 1 << i, 0) for i, flag in enumerate(
        (jnp.sum(kept) > n_max, ovf_cand, n_false > n_false_slots, ovf_merge)))
    info = {"boresight": b, "roll_rad": roll, "f_px": prm["f"], "n_in_frame": jnp.sum(inframe),
            "n_detected": jnp.sum(rep), "n_false": jnp.minimum(n_false, n_false_slots)}
    return out + (overflow, info)


@partial(jax.jit, static_argnames=("cells", "n_cand", "n_false_slots", "n_keep", "n_max", "window",
                                   "chunk"))
def _camera_batch(keys, prm, sky, *, cells, n_cand, n_false_slots, n_keep, n_max, window, chunk):
    fn = partial(_camera_one, prm=prm, sky=sky, cells=cells, n_cand=n_cand, n_false_slots=n_false_slots,
                 n_keep=n_keep, n_max=n_max, window=window)
    return jax.lax.map(fn, keys, batch_size=chunk)


def simulate_camera(db: GuideDatabase, key, n_maps: int, *, camera, sky: Catalog, detector=None,
                    n_max: int | None = None, n_sky_cand: int | None = None) -> StarMaps:
    """``n_maps`` camera frames (module docstring) of ``sky`` labelled with ``db``'s guide ids.

    Args:
        db: guide database (its ``ids`` are the truth; its ``unit_vectors`` check that a shared id
            names the same star in both catalogs).
        key: ``jax.random`` key or int seed; frame ``b`` uses ``split(key, n_maps)[b]``.
        camera: a :class:`~mvdt_jax.Camera` (frame size, FOV, ``k1``), a preset name
            (:func:`camera_presets`) or a flat mapping of camera and detector fields.
        detector: the :class:`Detector` (default: the preset's, or ``Detector()`` for a Camera).
        sky: the catalog the camera sees (unit vectors, V, optional ``colour_bv``).
        n_max: point capacity (default ``detector.max_detections``, which never overflows).
        n_sky_cand: candidate sky stars per frame (default: the most any frame can hold, from the sky's
            field lists; a smaller value is faster and raises when a frame holds more).
    Returns:
        :class:`~mvdt_jax.StarMaps`: ``xy [B, N, 2]`` px (x right, y down, frame ``[0, W) x [0, H)``),
        ``valid [B, N]``, ``truth [B, N]`` guide ids; ``camera``: the camera with its optical axis at
        ``(W/2, H/2)`` said explicitly; ``info``: ``kind [B, N] int8``, ``mag_inst [B, N]``, ``flux
        [B, N]`` (``10^(-0.4 mag_inst)``; 0 on padding), ``boresight [B, 3]``, ``roll_rad [B]``,
        ``f_px [B]``, ``n_in_frame [B]`` (sky stars in the frame), ``n_detected [B]`` (real detections
        after merging, before the brightest are kept), ``n_false [B]`` (false detections drawn),
        ``camera_name``.
    """
    cam, det, name = simulated_instrument(camera, detector)
    if not isinstance(sky, Catalog):
        raise ValueError("protocol='camera' needs sky=Catalog (the stars the camera sees, e.g. Hipparcos "
                         "to V <= 9)")
    if det.detect_mag50 < float(np.min(sky.magnitudes)):
        raise ValueError(f"camera {name!r}: detect_mag50={det.detect_mag50} is brighter than every star "
                         f"of the sky catalog (brightest V={float(np.min(sky.magnitudes)):.2f})")
    if float(np.max(sky.magnitudes)) < det.detect_mag50 + 2.0 * det.detect_width_mag:
        warnings.warn(f"the sky catalog {sky.name!r} ends at V={float(np.max(sky.magnitudes)):.2f}, brighter "
                      f"than detect_mag50 + 2 widths: frames miss the faint detections", stacklevel=3)
    n_maps = check_count("n_maps", n_maps)
    if n_maps == 0:
        raise ValueError("n_maps must be >= 1")
    n_max = det.max_detections if n_max is None else check_count("n_max", n_max)
    if n_max < 1:
        raise ValueError("n_max must be >= 1")
    prep = _prepare_sky(sky, db, cam)
    width = int(prep["field_index"].shape[1])
    n_cand = width if n_sky_cand is None else check_count("n_sky_cand", n_sky_cand)
    if not 1 <= n_cand <= width:
        raise ValueError(f"n_sky_cand must lie in 1..{width} (the most sky stars a frame can hold), "
                         f"got {n_cand}")
    from scipy.stats import poisson

    n_false = int(poisson.isf(FALSE_TAIL, det.false_rate)) + 1 if det.false_rate > 0 else 1
    n_false_slots = -(-n_false // _SLOT_ROUND) * _SLOT_ROUND
    # an upper bound on the detections in an x-strip of width merge_px, with a Poisson tail margin
    lam = n_cand * min(1.0, det.merge_px / cam.width_px)
    window = max(MERGE_WINDOW_MIN, int(np.ceil((lam + 10.0 * np.sqrt(lam) + 8) / _SLOT_ROUND)) * _SLOT_ROUND)
    window = min(max(n_cand - 1, 1), window)
    n_keep = min(det.max_detections, n_cand + n_false_slots)
    sky_arrays = {k: v for k, v in prep.items() if k != "cells"}
    keys = jax.random.split(as_key(key), n_maps)
    xy, valid, truth, kind, mag, flux, overflow, info = _camera_batch(
        keys, _params(cam, det), sky_arrays, cells=prep["cells"], n_cand=n_cand, n_false_slots=n_false_slots,
        n_keep=n_keep, n_max=n_max, window=window, chunk=min(n_maps, _CHUNK_MAPS))
    overflow = np.asarray(overflow)
    if overflow.any():
        what = (f"more than n_max={n_max} kept detections (raise n_max)",
                f"more than n_sky_cand={n_cand} sky stars in the frame (raise n_sky_cand / n_candidates)",
                f"more than {n_false_slots} false detections (a 1 in {1 / FALSE_TAIL:.0e} draw: rerun)",
                f"more than {window} detections within merge_px in x (a merge window: lower n_sky_cand)")
        hit = "; ".join(f"{int(np.sum(overflow & (1 << i) > 0))} with {w}" for i, w in enumerate(what)
                        if np.any(overflow & (1 << i)))
        raise ValueError(f"{int(np.sum(overflow > 0))} of {n_maps} camera frames overflow a capacity: {hit}")
    info = dict(info, kind=kind, mag_inst=mag, flux=flux, camera_name=name)
    frame_camera = dataclasses.replace(cam, centre_px=(cam.width_px / 2.0, cam.height_px / 2.0))
    return StarMaps(xy=xy, valid=valid, truth=truth, camera=frame_camera, info=info)
