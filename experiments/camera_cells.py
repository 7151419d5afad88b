"""The sweep's camera protocol: catalog depth x detection limit cells (``protocol=camera grid=depth``).

    python experiments/sweep.py -m protocol=camera catalog=hipparcos grid=depth mode=faithful,improved
    python experiments/sweep.py protocol=camera catalog=hipparcos grid=depth camera=esa_tetra3 n_maps=200

A cell is a (guide catalog depth, detection limit) pair: the guide database is Hipparcos to V <= depth
(at the camera's FOV), and the frames come from :func:`mvdt_jax.simulate` with ``protocol="camera"``:
the camera preset (``mvdt_jax/data/camera/``) with its 50 % detection magnitude set to the limit, seeing the
Hipparcos sky to ``sky_mag``. MVDT-SI is given the optical centre and (improved mode) the focal length a
real camera knows. Truth: the guide id, or -1 for a false detection and for a real star the guide
catalog does not hold; the records count the two apart. One record per cell (resumable), as the sweep's.
"""

from __future__ import annotations

import dataclasses
import logging
import statistics
import sys
import time

import jax
import numpy as np
from tqdm import tqdm

import mvdt_jax as mj
from experiments import records
from mvdt_jax import compile_cache
from mvdt_jax.camera_sim import camera_fields, split_camera_fields

log = logging.getLogger("sweep")
KIND_GUIDE, KIND_NOT_IN_CATALOG, KIND_FALSE, KIND_BLEND = 1, 2, 3, 4


def camera_cells(depths, limits) -> tuple:
    """The (depth, limit) cells of a grid, depth-major."""
    return tuple((float(d), float(v)) for d in depths for v in limits)


def record_name(s, camera: dict, depth: float, limit: float) -> str:
    fields = dict(experiment="sweep", algorithm=s.algorithm, mode=s.mode_label, protocol="camera",
                  catalog=s.catalog, camera=camera, depth=depth, limit=limit, n_maps=s.n_maps, seed=s.seed,
                  sky_mag=s.extra["sky_mag"])
    fields["lambda"] = s.lambda_label
    if s.options:
        fields["options"] = s.options
    digest = records.cell_id(**fields).rsplit("-", 1)[1]
    return (f"{s.algorithm}_{s.mode_label or 'fixed'}_camera-{camera.get('name', 'custom')}_{s.catalog}"
            f"V{depth:g}_limit{limit:g}_fov{camera['fov_deg']:g}_lam{s.lambda_label}_n{s.n_maps}_seed{s.seed}"
            f"-{digest}")


def camera_model(cfg_camera):
    """The simulated instrument of a camera config (a flat mapping of camera and detector fields):
    ``(Camera, Detector, name)``; ``ValueError`` (one line) when it is impossible."""
    try:
        return split_camera_fields(dict(cfg_camera))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"invalid camera: {exc}") from None


def camera_frames(db, base, limit: float, seed: int, n_maps: int, sky):
    """The frames of a limit's cells and the key for the identifier's reference draws: ``n_maps`` frames
    of the instrument ``base`` (``(Camera, Detector, name)``, :func:`camera_model`) with its 50 %
    detection magnitude at ``limit``, labelled with ``db``'s guide ids. The frames depend on the limit
    only, so every depth (and every app) sees the same frames; frame ``b`` is the same for any
    ``n_maps > b``."""
    cam, det, _ = base
    det = dataclasses.replace(det, detect_mag50=limit)
    key = jax.random.fold_in(jax.random.PRNGKey(seed), round(100 * limit))
    key_maps, key_refs = jax.random.split(key)
    try:
        maps = mj.simulate(db, key_maps, n_maps=n_maps, protocol="camera", camera=cam, detector=det, sky=sky,
                           n_max=det.max_detections)
    except ValueError as exc:
        raise ValueError(f"simulate refused limit={limit:g}: {exc}") from None
    return maps, key_refs


def camera_counts(labels, truth, valid, kind) -> dict:
    """Points by kind, the wrong labels each kind got, the guide stars left unlabelled, and the frames
    with no label at all (reported not identified): why a frame is not a map success."""
    lab = labels >= 0
    out = {"n_frames_unidentified": int(np.sum(~np.any(lab & valid, axis=1))),
           "n_unlabelled_guide": int(np.sum(valid & (kind == KIND_GUIDE) & ~lab))}
    for name, k in (("guide", KIND_GUIDE), ("not_in_catalog", KIND_NOT_IN_CATALOG), ("false", KIND_FALSE),
                    ("blend", KIND_BLEND)):
        sel = valid & (kind == k)
        out[f"n_{name}"] = int(sel.sum())
        out[f"n_wrong_{name}"] = int(np.sum(sel & lab & (labels != truth)))
    return out


def run_camera_sweep(s, cfg_camera: dict, depths, limits, metric_keys, source: dict) -> list[dict]:
    """Every (depth, limit) cell of the run (finished ones skipped unless ``force``); returns the records.
    ``metric_keys``: the :func:`mvdt_jax.evaluate` keys a record keeps; ``source``: where the library
    lives and its hash (the sweep's ``library_source``)."""

    if s.catalog != "hipparcos":
        raise ValueError(f"protocol=camera needs catalog=hipparcos (a guide catalog of each depth), got "
                         f"{s.catalog}")
    base = camera_model(cfg_camera)
    cam, _, cam_name = base
    camera = camera_fields(*base)
    cells = camera_cells(depths, limits)
    names = {c: record_name(s, camera, *c) for c in cells}
    done = {}
    for c, name in names.items():
        rec = None if s.force else records.read_record(s.records_dir / f"{name}.json")
        if isinstance(rec, dict) and rec.get("star_accuracy") is not None:
            done[c] = rec
    todo = [c for c in cells if c not in done]
    log.info("camera %s, %s %s: %d cells, %d done, %d to run", cam_name, s.algorithm, s.mode_label or "",
             len(cells), len(done), len(todo))
    if not todo:
        return [done[c] for c in cells]

    compile_cache.enable(s.compilation_cache)
    sky = mj.load_catalog("hipparcos", mag_limit=float(s.extra["sky_mag"]))
    env = {**records.environment(), **source}
    fov = float(cam.fov_deg)
    ident = mj.identifier("svst_si" if s.algorithm_id == "svst" else f"mvdt_{s.mode}", lam=s.lam, **s.options)
    bar = tqdm(total=len(cells), initial=len(done), desc=f"camera {cam_name} {s.mode_label}", unit="cell",
               disable=not s.progress, file=sys.stderr, dynamic_ncols=True)
    try:
        for depth in sorted({d for d, _ in todo}):
            t0 = time.perf_counter()
            cat = mj.load_catalog("hipparcos", mag_limit=depth)
            db = ident.build_database(cat, fov, cache_dir="auto")
            db_s = time.perf_counter() - t0
            warm = {}
            for limit in [v for d, v in todo if d == depth]:
                maps, key_refs = camera_frames(db, base, limit, s.seed, s.n_maps, sky)
                bs = min(s.batch_size, s.n_maps)
                n_batches = -(-s.n_maps // bs)
                pad = n_batches * bs - s.n_maps
                xy = np.pad(np.asarray(maps.xy), ((0, pad), (0, 0), (0, 0)))
                valid = np.pad(np.asarray(maps.valid), ((0, pad), (0, 0)))
                # the measured fluxes: used by reference="brightest" only (algorithm.options)
                flux = np.pad(np.asarray(maps.info["flux"]), ((0, pad), (0, 0)))

                # what MVDT-SI is told: the frame's optical centre and (used by improved mode) focal length
                def call(b, xy=xy, valid=valid, flux=flux, key_refs=key_refs, camera=maps.camera, bs=bs,
                         db=db):
                    t = time.perf_counter()
                    sl = slice(b * bs, (b + 1) * bs)
                    res = mj.solve(ident, db, xy[sl], valid[sl], camera=camera, flux=flux[sl],
                                   key=jax.random.fold_in(key_refs, b))
                    return jax.block_until_ready(res), time.perf_counter() - t

                if "first_s" not in warm:
                    _, warm["first_s"] = call(0)
                labels, times = [], []
                for b in range(n_batches):
                    res, dt = call(b)
                    labels.append(np.asarray(res.labels))
                    times.append(dt)
                labels = np.concatenate(labels)[: s.n_maps]
                truth, valid_m = np.asarray(maps.truth), np.asarray(maps.valid)
                m = mj.evaluate(labels, truth, valid_m)
                steady = statistics.median(times)
                rec = dict(experiment="sweep", algorithm=s.algorithm, mode=s.mode_label, protocol="camera",
                           catalog=s.catalog, fov_deg=fov, sigma=0, phi=0, n_maps=s.n_maps, seed=s.seed,
                           camera=camera, camera_name=cam_name, catalog_mag_limit=depth, detect_limit=limit,
                           sky_mag=float(s.extra["sky_mag"]), scale_given=False,
                           **{k: m[k] for k in metric_keys},
                           **camera_counts(labels, truth, valid_m, np.asarray(maps.info["kind"])),
                           detections_per_frame=float(valid_m.sum(1).mean()),
                           time_per_map_s=steady / bs, compile_s=max(warm["first_s"] - steady, 0.0),
                           db_build_s=db_s, db_capacity=int(db.capacity), db_bytes=db.nbytes("matching"),
                           options=s.options, **env)
                rec["timestamp"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
                rec["lambda"] = s.lambda_label
                records.write_record(s.records_dir, names[(depth, limit)], rec)
                done[(depth, limit)] = rec
                bar.update(1)
                log.info("  V<=%g limit %g: map success %.1f %%, wrong-ID %.3f %%", depth, limit,
                         100 * rec["map_success"], 100 * rec["wrong_id_rate"])
            jax.clear_caches()  # each depth's kernels hold memory mappings (see compare.py)
    finally:
        bar.close()
    return [done[c] for c in cells]
