"""A two-stage cascade for improved mode: verify few hypotheses first, the full λ=N path only where that
did not decide the map (the identifier :class:`mvdt_jax.Cascade`).

Improved mode with ``lam=None`` makes every point a reference (``2 N`` views, each with its window and
skip candidates) and verifies the ``verify_top`` hypotheses with the smallest feature distance. Most
maps are decided by the hypotheses of the few references nearest the frame centre, so
:func:`run_cascade` runs

1. **stage 1** -- improved mode with ``stage1_lam`` references (``reference="centre"``) and
   ``stage1_verify_top`` verified hypotheses, for the whole batch, in one kernel with step 2
   (:func:`_stage1_batch`): the maps sorted by size into chunks, each chunk at the smallest of
   :func:`stage1_sizes` that holds it (hypotheses, camera fits, relabel and certification all at that
   padding);
2. **certification** (:func:`_certified_one`; :func:`certify` for a result computed elsewhere) -- a map
   is finished when its stage-1 result is identified and
   safe: at least ``min_matches`` labelled stars and at least ``min_fraction`` of its valid points,
   fit RMS at most ``max_rms_arcsec``, the fitted focal length within ``max_focal_error`` of ``focal``
   (when given), and the labels a fixed point of one more relabel round (relabel with the camera fitted
   to the final labels: the labels must not change). The last test is what makes the stage-1 labels equal
   the full path's: both start the same camera-fit / relabel iteration from a different correct
   hypothesis, and where it has converged the start no longer matters; where it has not (a first fit
   from few labels), the full path's labels are the ones reported;
3. **stage 2** -- the undecided maps, gathered with host-side index arrays into a padded batch of one
   of a few sizes (:func:`stage2_bucket`, multiples of ``min_bucket``: few shapes compile, no per-map
   Python), run through full ``lam=None`` improved mode; the results are scattered back in input order.

The result is a :class:`~mvdt_jax.Solution` exactly as improved mode's :class:`~mvdt_jax.MVDT` returns it,
with :class:`CascadeStats` (which stage decided each map) as its ``detail``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from functools import lru_cache, partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .batching import identify_maps, on_devices, prepare_batch, sort_into_chunks, unsort_chunks
from .config import REFERENCE_RULES, MVDTConfig, RunOptions, make_config
from .mvdt import finish, fit_camera, hypotheses, reference_draws, relabel_near
from .parity import MIRROR_FLIP, choose_parity, mark_mirrored
from .points import as_batch, check_points, trim_batch
from .result import Solution, attitude_of


@dataclass(frozen=True)
class CascadeConfig:
    """The cascade's knobs (hashable; the algorithm itself is improved mode's :class:`MVDTConfig`).

    stage1_lam: references of stage 1 (``reference=stage1_reference``, nearest the centroid first);
    stage1_verify_top: hypotheses verified in stage 1 (those with the smallest feature distance s);
    stage1_reference: stage 1's reference rule (``"centre"``, or ``"brightest"`` with ``flux``);
    min_matches: a certified map has at least this many labelled stars (improved mode rejects below 5);
    min_fraction: ... and at least this fraction of its valid points labelled;
    max_rms_arcsec: ... and a camera fit RMS at most this (arcsec; improved mode rejects above 120);
    max_focal_error: ... and, where ``focal`` is given, a fitted focal length within this fraction of it;
    fixed_point: ... and labels unchanged by one more relabel round with the fitted camera (module
    docstring);
    clear_arcsec: ... and no unlabelled valid point within this many arcsec of a catalog star the fitted
    camera projects into the frame (0: no such test). The relabel radius ``clip(match_k * rms, floor,
    cap)`` scales with the fit's RMS, so a solution that left out a few stars can be a fixed point of
    its own smaller radius while the full path, from another hypothesis, labels them too; with no
    unlabelled point within the cap (300 arcsec) of a star, no radius the full path can use labels more;
    refit: the fixed-point test refits the camera to the labels (one more camera fit per map) instead of
    using the camera stage 1 reported (rebuilt from its quaternion, focal length and centre);
    stage1_refine_rounds: stage 1's fit + relabel rounds. Full improved mode runs ``refine_rounds`` (2):
    when stage 1 runs one round and its labels pass the fixed-point test, a second round would relabel
    with the same camera to the same labels, so one round gives the two-round result at less cost;
    stage1_chunk: stage 1's chunk width (``None``: the improved identifier's run options');
    stage1_buckets: the paddings stage 1 runs at (:func:`stage1_sizes`: this many steps up to the batch's
    padding). Each chunk of similar-sized maps runs the whole stage (hypotheses, fits, relabel,
    certification) at the smallest that holds it; each is one more branch to compile (the choice of 4:
    docs/CASCADE.md);
    fast_first_fit: with a known optical centre, stage 1's first camera fit (from the hypothesis' labels,
    before the relabel) is :func:`~mvdt_jax.attitude.fit_attitude_one`'s LAPACK-free ``fast`` fit. It
    only chooses the relabel's camera;
    fast_final_fit: ... and so is the fit to the final labels, the camera stage 1 reports and certifies
    with. It reaches the default fit's optimum to float32 rounding, so a certified map's labels are the
    full path's (the fixed-point test relabels with it) and its camera the full path's to rounding
    (about 1e-6 in rotation and focal length; tests/test_cascade.py), not bit for bit;
    fast_stage2: with a known optical centre, stage 2 (full λ=N improved mode) fits its cameras with the
    same fast fit (``MVDTConfig.fast_first_fit`` and ``fast_refine_fit``). Improved mode itself keeps
    the default fit, so an undecided map's camera is the un-cascaded path's to float32 rounding and its
    labels are too except where that rounding moves a point across the relabel radius (the bench counts
    such maps: ``results/tables/cascade.md``); ``False``: stage 2 is improved mode bit for bit;
    min_bucket: the smallest stage-2 batch (stage 2 pads the undecided maps to one of the sizes of
    :func:`stage2_bucket`, multiples of it);
    stage2_buckets: stage 2's size buckets (:class:`RunOptions`; ``None``: the improved identifier's run
    options'; they win where they set ``buckets``). The undecided maps are mostly the small ones, so they
    gain from a finer ladder than the whole batch does (docs/CASCADE.md).
    """

    stage1_lam: int = 4
    stage1_verify_top: int = 8
    stage1_reference: str = "centre"
    min_matches: int = 6
    min_fraction: float = 0.5
    max_rms_arcsec: float = 60.0
    max_focal_error: float = 0.01
    fixed_point: bool = True
    clear_arcsec: float = 300.0
    refit: bool = False
    stage1_refine_rounds: int = 1
    stage1_chunk: int | None = None
    stage1_buckets: int = 4
    fast_first_fit: bool = True
    fast_final_fit: bool = True
    fast_stage2: bool = True
    min_bucket: int = 64
    stage2_buckets: int | None = 3

    def validate(self) -> CascadeConfig:
        for name in ("stage1_lam", "stage1_verify_top", "min_matches", "min_bucket", "stage1_refine_rounds",
                     "stage1_buckets"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if self.stage1_reference not in REFERENCE_RULES or self.stage1_reference == "random":
            raise ValueError("stage1_reference must be 'centre' or 'brightest', "
                             f"got {self.stage1_reference!r}")
        if not (np.isfinite(self.clear_arcsec) and self.clear_arcsec >= 0):
            raise ValueError(f"clear_arcsec must be a number >= 0, got {self.clear_arcsec!r}")
        if not 0.0 <= self.min_fraction <= 1.0:
            raise ValueError(f"min_fraction must be in [0, 1], got {self.min_fraction!r}")
        for name in ("max_rms_arcsec", "max_focal_error"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a number > 0, got {v!r}")
        return self


class CascadeStats(NamedTuple):
    """Which stage decided each map (host numpy arrays, input order, ``B`` maps).

    certified ``[B] bool``: stage 1's result was kept (stage 2 did not run on the map);
    n_stage2 ``int``: maps that went to stage 2; stage2_batch ``int``: the padded stage-2 batch (0: none);
    stage_s ``(stage 1 with its certification, the certification mask's transfer to the host, stage 2)``
    wall seconds with ``profile=True`` (each waited for before the next starts; stage 1 and the
    certification are one kernel; stage 2 includes its gather and scatter), else ``None``.
"""

    certified: np.ndarray
    n_stage2: int
    stage2_batch: int
    stage_s: tuple | None = None


def stage2_bucket(m: int, min_bucket: int, b: int) -> int:
    """The padded stage-2 batch for ``m`` undecided maps of a ``b``-map batch (0 when ``m == 0``): the
    smallest of ``min_bucket * (1, 2, 4, 6, 8, 12, 16, 24, ...)`` (powers of two, and from ``6`` on
    1.5 times one: at most a third of the batch is padding, against half for powers of two alone, and
    every size from ``4 * min_bucket`` on stays a multiple of two 64-map chunks) that holds ``m``, but
    never more than ``b`` rounded up to ``min_bucket``, and ``b`` itself for a batch smaller than
    ``min_bucket`` (a few frames: its stage 1 compiled for ``b`` maps anyway, and every padding map
    costs as much as a real one)."""
    if m <= 0:
        return 0
    cap = b if b < min_bucket else -(-b // min_bucket) * min_bucket
    units = -(-int(m) // min_bucket)
    p = 1 << (units - 1).bit_length()  # the power of two >= units
    if p >= 8 and units <= 3 * p // 4:
        p = 3 * p // 4
    return max(int(m), min(p * min_bucket, cap))


CERTIFY_CHUNK = 64  # maps per vectorised step of the certification (its [N, F] distances stay in cache)


def _certified_one(pts, valid, focal0, res: Solution, lab, camera_of, db, cfg, cc: CascadeConfig):
    """Whether one map's stage-1 result is finished (:class:`CascadeConfig`'s tests), in the frame the
    kernel solved: ``pts [N, 2]``, ``valid [N]``, ``focal0`` the expected focal length (0 unknown),
    ``res`` its :class:`Solution` fields, ``lab [N]`` its labels as guide indices (-1 none) and
    ``camera_of()`` the camera to relabel with (called only when a test needs it)."""
    n_lab = jnp.sum(lab >= 0)
    n_valid = jnp.sum(valid)
    ok = (res.identified & res.attitude_ok & (n_lab >= cc.min_matches)
          & (n_lab.astype(jnp.float32) >= cc.min_fraction * n_valid.astype(jnp.float32))
          & (res.rms_arcsec <= cc.max_rms_arcsec)
          & ((focal0 <= 0) | (jnp.abs(res.focal - focal0) <= cc.max_focal_error * focal0)))
    if cc.fixed_point or cc.clear_arcsec > 0:
        again, near = relabel_near(pts, valid, camera_of(), db, cfg)
    if cc.fixed_point:
        ok = ok & jnp.all(again == lab)
    if cc.clear_arcsec > 0:  # no unlabelled point near a catalog star: no larger solution in reach
        ok = ok & jnp.all((lab >= 0) | ~valid | (near > cc.clear_arcsec))
    return ok


@partial(jax.jit, static_argnames=("cc", "cfg", "n_devices", "chunk"))
def _certify(db, xy, valid, centres, focal, lut, res: Solution, cc: CascadeConfig, cfg,
             n_devices: int = 1, chunk: int = CERTIFY_CHUNK):
    """The certification mask ``[B] bool`` of a stage-1 result (see :func:`certify`); ``B`` a multiple
    of ``n_devices * chunk`` (the batch is split over the devices as MVDT-SI splits it)."""

    def run(tables, xy, valid, centres, focal, res):
        db, lut = tables  # replicated on every device

        def one(a):
            xy, valid, centre, focal0, r = a
            flip = jnp.where(r.mirrored, jnp.asarray(MIRROR_FLIP), 1.0)
            pts = xy * flip
            lab = jnp.where(r.labels >= 0, lut[jnp.maximum(r.labels, 0)], -1)  # catalog ids -> guide indices

            def camera_of():
                return fit_camera(pts, lab, centre * flip, db, cfg) if cc.refit else attitude_of(r, flip)
            return _certified_one(pts, valid, focal0, r, lab, camera_of, db, cfg, cc)

        return jax.lax.map(one, (xy, valid, centres, focal, res), batch_size=chunk)

    return on_devices(run, n_devices, (db, lut), xy, valid, centres, focal, res)


def _stage1_one(xy, valid, draws, camera, db, cfg, cc: CascadeConfig):
    """Stage 1 of one map in the kernel's frame: its :class:`Solution` and whether it is certified
    (the camera of the certification is the fit stage 1 ends with, or a refit with ``cc.refit``)."""
    hyp = hypotheses(xy, valid, draws, db, cfg)
    res, lab, att = finish(xy, valid, camera, hyp, db, cfg, with_camera=True)

    def camera_of():
        return fit_camera(xy, lab, camera[:2], db, cfg) if cc.refit else att
    return res, _certified_one(xy, valid, camera[2], res, lab, camera_of, db, cfg, cc)


@partial(jax.jit, static_argnames=("cfg", "cc", "sizes", "chunk", "n_devices", "squeeze"))
def _stage1_batch(db, xy, valid, keys, cameras, flux, cfg, cc: CascadeConfig, sizes: tuple, chunk: int,
                  n_devices: int = 1, squeeze: bool = False):
    """Stage 1 and its certification in one kernel: (:class:`Solution` ``[B, ...]``, certified
    ``[B] bool``). ``B`` is a multiple of ``n_devices * chunk`` (or one chunk per device); ``sizes``:
    :func:`stage1_sizes` of the padding ``N`` (ascending, the last ``N``). Per device the
    maps are sorted by size and each chunk of ``chunk`` maps runs, at the smallest padding of ``sizes``
    that holds its valid points, the whole stage: hypotheses, camera fit, relabel and certification
    (one branch of a ``lax.switch`` per size). ``squeeze`` (``B == 1``): one map's fields, without the
    batch axis (for one frame, a separate trimming call is a sizeable part of the latency:
    docs/CASCADE.md)."""
    def per_device(db, xy, valid, keys, cameras, flux):
        b, n = xy.shape[:2]
        c = min(chunk, b)
        draws = reference_draws(xy, valid, keys, flux, cfg)
        one = partial(_stage1_one, db=db, cfg=cfg, cc=cc)
        if len(sizes) == 1 or b <= c:  # one chunk: sorting it costs more than its padding saves (§13)
            return jax.lax.map(lambda a: one(*a), (xy, valid, draws, cameras), batch_size=c)
        args, perm, map_order = sort_into_chunks((xy, valid, draws), cameras, valid, c)

        def branch(s):
            def run(a):
                res, ok = jax.vmap(one)(a[0][:, :s], a[1][:, :s], a[2][:, :s], a[3])
                pad = ((0, 0), (0, n - s))
                return res._replace(labels=jnp.pad(res.labels, pad, constant_values=-1),
                                    residual_arcsec=jnp.pad(res.residual_arcsec, pad,
                                                            constant_values=jnp.nan)), ok
            return run

        def one_chunk(a):
            need = jnp.max(jnp.sum(a[1], axis=1))
            return jax.lax.switch(jnp.searchsorted(jnp.array(sizes), need), [branch(s_) for s_ in sizes], a)

        res, ok = jax.lax.map(one_chunk, args)
        return unsort_chunks(res, perm, map_order), ok.reshape(b)[jnp.argsort(map_order)]

    out = on_devices(per_device, n_devices, db, xy, valid, keys, cameras, flux)
    return jax.tree_util.tree_map(lambda a: a[0], out) if squeeze else out


def certify(db, xy, valid, res: Solution, cascade: CascadeConfig | None = None, *,
            optical_centre=None, focal=None, config=None) -> np.ndarray:
    """Which maps of a stage-1 improved-mode result ``res`` (``[B]`` fields) are finished: ``[B] bool``.

    ``xy [B, N, 2]`` / ``valid [B, N]``: the points given to stage 1 (input coordinates; a mirrored
    solution is flipped here as MVDT-SI flipped it); ``optical_centre`` ``[2]`` or ``[B, 2]`` and
    ``focal`` (scalar or ``[B]``, input units per radian) as the camera told stage 1; ``config``: the
    improved-mode :class:`MVDTConfig` (its relabel radius and camera-fit options; default improved mode).
    The tests are :class:`CascadeConfig`'s."""
    cc = (cascade or CascadeConfig()).validate()
    res = res._replace(detail=None)
    xy = jnp.asarray(xy, jnp.float32)
    b = xy.shape[0]
    cfg = config or make_config(None, "improved")
    if optical_centre is not None:
        centres = np.broadcast_to(np.asarray(optical_centre, np.float32), (b, 2))
        cfg = replace(cfg, known_centre=True)
    else:
        centres = np.zeros((b, 2), np.float32)
    focals = np.zeros(b, np.float32) if focal is None else np.broadcast_to(
        np.asarray(focal, np.float32).reshape(-1), (b,))
    n_dev = max(1, min(jax.local_device_count(), b))
    chunk = min(CERTIFY_CHUNK, -(-b // n_dev))
    pad = -(-b // (n_dev * chunk)) * n_dev * chunk - b
    args = (xy, jnp.asarray(valid, bool), jnp.asarray(centres), jnp.asarray(focals), res)
    if pad:
        args = _pad_rows(args, pad)
    ok = _certify(db, *args[:4], _id_lookup(db), args[4], cc, cfg, n_devices=n_dev, chunk=chunk)
    return np.asarray(ok)[:b]


@partial(jax.jit, static_argnames=("pad",))
def _pad_rows(tree, pad: int):
    """Every ``[B, ...]`` leaf with ``pad`` zero rows appended (False / 0: never certified)."""
    return jax.tree_util.tree_map(lambda a: jnp.concatenate([a, jnp.zeros((pad,) + a.shape[1:], a.dtype)]),
                                  tree)


_LUT_CACHE: dict = {}


def _id_lookup(db) -> jax.Array:
    """``[max id + 1] int32``: the guide index of each catalog id (-1: not in the database)."""
    key = id(db.ids)
    if key not in _LUT_CACHE:
        ids = np.asarray(db.ids)
        lut = np.full(int(ids.max(initial=0)) + 1, -1, np.int32)
        lut[ids] = np.arange(ids.size, dtype=np.int32)
        _LUT_CACHE.clear()  # one database at a time
        _LUT_CACHE[key] = (db.ids, jnp.asarray(lut))
    return _LUT_CACHE[key][1]


@jax.jit
def _gather(idx, *arrays):
    """Rows ``idx [P]`` of every ``[B, ...]`` array; rows with ``idx < 0`` are zero (empty maps)."""
    keep = idx >= 0
    out = []
    for a in arrays:
        g = a[jnp.maximum(idx, 0)]
        out.append(jnp.where(keep.reshape((-1,) + (1,) * (a.ndim - 1)), g, jnp.zeros_like(g)))
    return tuple(out)


@jax.jit
def _scatter(res: Solution, sub: Solution, idx) -> Solution:
    """``res`` with rows ``idx [P]`` replaced by the rows of ``sub [P]`` (``idx < 0``: dropped)."""
    b = res.labels.shape[0]
    where = jnp.where(idx >= 0, idx, b)  # out of bounds: dropped
    return jax.tree_util.tree_map(lambda a, s: a.at[where].set(s.astype(a.dtype), mode="drop"), res, sub)


def run_cascade(db, xy, valid, improved, cc: CascadeConfig, *, key=None, parity: str = "physical",
                optical_centre=None, focal=None, flux=None, profile: bool = False) -> Solution:
    """Improved mode through the two-stage cascade (module docstring), for :class:`mvdt_jax.Cascade`.

    ``improved``: the improved-mode :class:`~mvdt_jax.MVDT` (λ=N) both stages run (stage 1 with
    :class:`CascadeConfig`'s fewer references and hypotheses); ``xy [N, 2]`` or ``[B, N, 2]`` (any unit),
    ``valid [N]`` / ``[B, N]``, ``parity``, ``optical_centre`` ``[2]`` / ``[B, 2]`` (input units),
    ``focal`` scalar / ``[B]`` (input units per radian), ``flux`` ``[N]`` / ``[B, N]`` (needed by
    ``stage1_reference="brightest"``). Returns the :class:`~mvdt_jax.Solution` (``[B, ...]``, or one
    map's fields for ``[N, 2]``) with :class:`CascadeStats` as its ``detail`` (``profile=True``: with
    each stage's wall time; it waits for every stage, so time throughput without it)."""
    cc = cc.validate()
    cfg, run = improved.config, improved.resolved_run
    check = improved.check
    xy, valid, single = check_points(xy, valid) if check else as_batch(xy, valid, np)
    b, n = xy.shape[:2]
    if flux is not None:
        flux = np.asarray(flux, np.float32).reshape(b, n)
    common = dict(parity=parity, key=key, check=False, optical_centre=optical_centre, focal=focal, flux=flux)
    if b == 0 or n == 0:  # nothing to identify: the full path's empty result
        res = identify_maps(db, xy, valid, cfg, run, **common)
        if b == 0:  # the empty result keeps its one-point dummy width: give it the input's
            res = res._replace(labels=jnp.full((0, n), -1, jnp.int32),
                               residual_arcsec=jnp.full((0, n), jnp.nan, jnp.float32))
        return _out(res, single, CascadeStats(np.zeros(b, bool), 0, 0))
    t0 = time.perf_counter()
    one_frame = single and parity != "auto"  # stage 1 returns its fields unbatched
    res1, cert = _stage1(db, xy, valid, cc, cfg, run, parity=parity, key=key, optical_centre=optical_centre,
                         focal=focal, flux=flux, squeeze=one_frame)
    if profile:
        jax.block_until_ready(res1)
    t1 = time.perf_counter()
    cert = np.asarray(cert).reshape(b)  # the one wait of stage 1: which maps go on
    t2 = time.perf_counter()
    cfg2, run2 = _stage2_setup(cc, cfg, improved.run, optical_centre is not None)
    if one_frame:  # that result when certified, else the full path on the map itself (no gather)
        res = res1
        if not cert[0]:
            res = identify_maps(db, xy[0], valid[0], cfg2, run2,
                                **{**common, "flux": None if flux is None else flux[0]})
        stage_s = _stage_times(profile, res, (t0, t1, t2))
        return res._replace(detail=CascadeStats(cert, int(not cert[0]), int(not cert[0]), stage_s))
    undecided = np.nonzero(~cert)[0]
    m = undecided.size
    p = stage2_bucket(m, cc.min_bucket, b)
    res = res1
    if m:
        idx = np.full(p, -1, np.int32)
        idx[:m] = undecided
        idx_j = jnp.asarray(idx)
        parts = [jnp.asarray(xy), jnp.asarray(valid)]
        if flux is not None:
            parts.append(jnp.asarray(flux))
        got = list(_gather(idx_j, *parts))
        sub = dict(common, flux=got[2] if flux is not None else None)
        # padding maps get a copy of a real map's centre and focal length (they have no valid point)
        if optical_centre is not None and np.ndim(optical_centre) == 2:
            sub["optical_centre"] = np.asarray(optical_centre, np.float32)[np.maximum(idx, 0)]
        if focal is not None and np.ndim(focal) == 1 and np.size(focal) == b and b > 1:
            sub["focal"] = np.asarray(focal, np.float32)[np.maximum(idx, 0)]
        res2 = identify_maps(db, got[0], got[1], cfg2, run2, **sub)
        res = _scatter(res1, res2, idx_j)
    stage_s = _stage_times(profile, res, (t0, t1, t2))
    return _out(res, single, CascadeStats(cert, int(m), int(p), stage_s))


def _stage_times(profile: bool, res, t) -> tuple | None:
    """Each stage's wall seconds (stage 1, the certification mask's transfer, stage 2) with ``profile``."""
    if not profile:
        return None
    jax.block_until_ready(res)
    return (t[1] - t[0], t[2] - t[1], time.perf_counter() - t[2])


def _stage2_setup(cc: CascadeConfig, cfg: MVDTConfig, run: RunOptions, known_centre: bool):
    """Stage 2's configuration and resolved run options (``run`` as the identifier holds it): the full
    path, with :class:`CascadeConfig`'s size buckets where ``run`` leaves them to the mode, and the fast
    camera fit with a known centre."""
    if cc.stage2_buckets is not None and run.buckets is None:
        run = replace(run, buckets=cc.stage2_buckets)
    if cc.fast_stage2 and known_centre:  # the fast fit needs the known centre
        cfg = replace(cfg, fast_first_fit=True, fast_refine_fit=True)
    return cfg, run.resolved("improved")


def stage1_sizes(n: int, buckets: int) -> tuple:
    """The paddings stage 1 runs its chunks at for ``n``-point maps: ``buckets`` sizes ``n * j / buckets``
    (``j = 1 .. buckets``) rounded up to multiples of 8, the last ``n`` (duplicates dropped), e.g.
    ``stage1_sizes(56, 4) == (16, 32, 48, 56)``."""
    return tuple(sorted({min(n, max(8, 8 * -(-(n * j) // (8 * buckets)))) for j in range(1, buckets + 1)}
                        | {n}))


@lru_cache(maxsize=64)
def _stage1_setup(cc: CascadeConfig, cfg: MVDTConfig, run: RunOptions) -> tuple[MVDTConfig, RunOptions]:
    """Stage 1's improved-mode :class:`MVDTConfig` and run options (cached: building and validating the
    dataclasses on every call is a visible part of one frame's latency, docs/CASCADE.md)."""
    stage1 = {"reference": cc.stage1_reference, "verify_top": cc.stage1_verify_top,
              "refine_rounds": min(cc.stage1_refine_rounds, cfg.refine_rounds),
              "fast_first_fit": cc.fast_first_fit, "fast_refine_fit": cc.fast_final_fit}
    cfg1 = replace(cfg, lam=cc.stage1_lam, **stage1).validate()
    if cc.stage1_chunk is not None:
        run = replace(run, chunk=cc.stage1_chunk)
    return cfg1, run


def _stage1(db, xy, valid, cc: CascadeConfig, cfg: MVDTConfig, run: RunOptions, *, parity, key,
            optical_centre, focal, flux, squeeze: bool = False):
    """Stage 1 and its certification for a ``[B, N]`` host batch -> (Solution ``[B, ...]``, certified
    ``[B]`` device array); ``parity="auto"`` runs both parities and keeps, per map, what
    :func:`~mvdt_jax.parity.choose_parity` keeps (and its certification). ``squeeze`` (``B == 1``, one
    parity): the one map's fields and a scalar flag."""
    cfg, run = _stage1_setup(cc, cfg, run)
    n = xy.shape[1]
    sizes = stage1_sizes(n, cc.stage1_buckets)
    out = []
    for p in (("physical", "mirrored") if parity == "auto" else (parity,)):
        prep = prepare_batch(xy, valid, cfg, run, parity=p, key=key, check=False,
                             optical_centre=optical_centre, focal=focal, flux=flux)
        squeeze_ = squeeze and prep.xy.shape[0] == 1
        res, ok = _stage1_batch(db, prep.xy, prep.valid, prep.keys, prep.cameras, prep.flux, prep.cfg, cc,
                                sizes, run.chunk, n_devices=prep.n_devices, squeeze=squeeze_)
        if squeeze_:
            out.append((mark_mirrored(res) if prep.mirrored else res, ok))
        else:
            whole = ok.shape[0] == prep.b  # no eager slice of a whole mask
            out.append((prep.finish(res), ok if whole else ok[: prep.b]))
    if len(out) == 1:
        return out[0]
    (res_p, ok_p), (res_m, ok_m) = out
    res = choose_parity(res_p, res_m)
    return res, jnp.where(res.mirrored, ok_m, ok_p)


def _out(res, single, stats):
    if single:  # one compiled program, not an eager slice per field
        res = trim_batch(res, 1, True)
    return res._replace(detail=stats)
