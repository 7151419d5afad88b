"""Real camera frames, side by side: our path and the best open solvers on every development frame,
scored against astrometry.net's solutions, in one run and one table.

    python experiments/real_frames.py                                  # -> results/real_frames/
    python experiments/real_frames.py out_dir=/tmp/rf repeats=1 solvers=[mvdt-jax,tetra3rs]

Every image under ``data_dir`` (default ``../shared/data/real_frames``; ORIGIN.md there) is a frame;
folders, sizes and fields of view are found by scanning (:mod:`experiments.real_frames_data`). Per
frame, each solver of ``solvers`` runs:

- ``mvdt-jax``: :func:`mvdt_jax.image.extract_centroids` (the CLI's defaults: the fast extractor), then
  our solver (:func:`solve_ours`, the one place that calls the library's frame API); ``mvdt-jax-sep``:
  the same solver on sep's centroids (the reference extractor);
- ``tetra3rs``: its own extraction and solver; ``tetra3rs-ours``: its solver on our centroids;
- ``cedar-tetra3rs`` / ``cedar-ours``: cedar-solve on tetra3rs's / our centroids;
- ``astrometry.net``: ``solve-field`` with a +-20 % scale hint (:mod:`experiments.real_frames_peers`).

All get the camera's FOV (from the frames' ``.wcs``, else ``folders.<name>.fov_deg``). Each answer is
scored by :mod:`experiments.real_frames_scoring` (wrong solutions, wrong labels, boresight error
against the truth WCS, SIP included; agreement between solvers where there is no truth). Times are
this machine's, medians of ``repeats`` after compilation, measured in this run. Cheap checks of ours:
random point sets and mirrored frames (each one identified is a false positive) and the FOV off by a
few percent (same labels) or by a wrong factor (not identified).
Writes ``summary.md``, ``summary.json`` and an overlay per frame (ours, ``<folder>/<stem>.png``) to
``out_dir``.
"""

from __future__ import annotations

import json
import logging
import statistics
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: this checkout's root first, for `experiments` and `mvdt_jax`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from experiments.real_frames_data import FrameDataError, discover_frames, group_cameras
from experiments.real_frames_peers import Cedar, PeerError, Tetra3rs, availability, solve_field
from experiments.real_frames_report import SOLVERS, write_report
from experiments.real_frames_scoring import absent, agreement, nominal_scale_arcsec, score, solver_record
from experiments.records import _jsonable, environment

ROOT = Path(__file__).resolve().parents[1]
log = logging.getLogger("real_frames")
NEEDS = {
    "mvdt-jax": (),
    "mvdt-jax-nofov": (),
    "mvdt-jax-nobright": (),
    "mvdt-jax-sep": (),
    "tetra3rs": ("tetra3rs",),
    "tetra3rs-ours": ("tetra3rs",),
    "cedar-tetra3rs": ("tetra3rs", "cedar-solve"),
    "cedar-ours": ("cedar-solve",),
    "astrometry.net": ("astrometry.net",),
}


class RealFramesError(ValueError):
    """A configuration error, reported as one line."""


# ------------------------------------------------------------------------------ our library, in one place
# solve_ours is the one function here that calls the frame pipeline (mvdt_jax.Solver); extraction
# (image.py) and the overlay (plot.py) are the other two calls into the library.


def extract_ours(image, cfg: dict, method: str | None = None):
    """Our centroids of one image: ``(xy_px [K, 2] 0-based, flux [K])``, brightest first; ``method``:
    ``fast`` or ``sep`` (default ``ours.extraction.method``)."""
    from mvdt_jax.image import extract_centroids

    ex = cfg["ours"]["extraction"]
    c = extract_centroids(
        image,
        threshold_sigma=float(ex["threshold_sigma"]),
        min_area_px=int(ex["min_area_px"]),
        max_sources=int(ex["max_sources"]),
        method=method or ex["method"],
    )
    return np.asarray(c.xy_px, np.float64).reshape(-1, 2), np.asarray(c.flux, np.float64)


OURS_VARIANTS = {  # solver id -> what the variant changes in our path
    "mvdt-jax": {},
    "mvdt-jax-nofov": {"fov_known": False},  # the FOV not given: searched (the CLI without --fov)
    "mvdt-jax-nobright": {"use_brightness": False},  # the chance test on the geometry alone
    "mvdt-jax-sep": {"method": "sep"},  # the same solver on sep's centroids
}


def solve_ours(frames, camera: dict, cfg: dict, repeats: int = 0, *, fov_known: bool = True,
               use_brightness: bool = True, retry_budget_s: float | None = None) -> tuple[list[dict], dict]:
    """Our solver on frames of one camera: the solutions of one :class:`mvdt_jax.Solver` call for all of
    them (as the CLI solves the files of one camera), then each frame timed alone (one frame per call, as
    a tracker calls it).

    ``frames``: ``(xy_px [K, 2] 0-based, flux [K] or None, name)``; ``camera``: ``fov_deg``, ``width_px``,
    ``height_px``; ``cfg["ours"]``: catalog, mag_limit (``auto``: the Solver's depth rule and retries),
    mode, parity. ``repeats > 0``: every frame solved that many times more after the batch (which
    compiles) and ``solve_ms`` is their median. ``fov_known=False``: the camera without its FOV (the
    Solver searches it); ``use_brightness``, ``retry_budget_s``: the Solver's options of those names
    (``None``: its default).
    Returns one record per frame (:func:`experiments.real_frames_scoring.solver_record`, with the
    library's own solution under ``_solution`` for the overlay) and ``{"mag_limit", "first_call_s",
    "n_catalog_stars"}``."""
    from experiments.real_frames_scoring import wcs_boresight
    from mvdt_jax import Camera, Frame, Solver

    o = cfg["ours"]
    cam = Camera(width_px=int(camera["width_px"]), height_px=int(camera["height_px"]),
                 fov_deg=float(camera["fov_deg"]) if fov_known else None, parity=o["parity"])
    fr = [
        Frame(
            np.array([str(i + 1) for i in range(len(xy))]),
            np.asarray(xy, np.float64).reshape(-1, 2),
            None if flux is None else np.asarray(flux, np.float64),
            str(name),
        )
        for xy, flux, name in frames
    ]
    counts = [len(f.xy_px) for f in fr] or [1]
    cap = max(16, 1 << (max(max(counts), 1) - 1).bit_length())
    solver = Solver(cam, catalog=o["catalog"], mag_limit=None if o["mag_limit"] == "auto" else o["mag_limit"],
                    mode=o["mode"], capacity=cap, use_brightness=use_brightness,
                    **({} if retry_budget_s is None else {"retry_budget_s": float(retry_budget_s)}))
    t0 = time.perf_counter()
    sols = solver.solve_many(fr)  # the first call compiles
    first_s = time.perf_counter() - t0
    times = [[] for _ in fr]
    for _ in range(max(0, int(repeats))):
        for i, f in enumerate(fr):
            t1 = time.perf_counter()
            solver.solve_many([f])
            times[i].append(time.perf_counter() - t1)
    out = []
    for f, sol, t in zip(fr, sols, times, strict=True):
        s = sol.summary
        ms = round(1e3 * statistics.median(t), 3) if t else None
        lab = np.asarray(sol.labels)
        k = np.flatnonzero(lab >= 0)
        if not s["identified"]:
            out.append(
                solver_record(
                    "not solved",
                    s["message"],
                    n_centroids=len(f.xy_px),
                    solve_ms=ms,
                    label_ids=lab[k],
                    _solution=sol,
                )
            )
            continue
        idx = sol.cat.index_of(lab[k])
        out.append(
            solver_record(
                "solved",
                s["message"],
                boresight_radec=wcs_boresight(sol.wcs, cam.width_px, cam.height_px),
                fitted_fov_deg=s["attitude"]["fitted_fov_deg"],
                label_xy_px=f.xy_px[k],
                label_radec_deg=np.stack([sol.cat.ra_deg[idx], sol.cat.dec_deg[idx]], 1),
                label_ids=lab[k],
                n_centroids=len(f.xy_px),
                solve_ms=ms,
                labels_all=lab,
                _solution=sol,
            )
        )
    return out, {
        "mag_limit": sols[0].summary["mag_limit"],
        "first_call_s": round(first_s, 2),
        "n_catalog_stars": len(sols[0].cat),
    }


def plot_ours(path, xy_px, record: dict, image) -> None:
    """The overlay of one frame: our labels over the image (:func:`mvdt_jax.plot.plot_identification`)."""
    from mvdt_jax.plot import plot_identification

    sol = record["_solution"]
    ids = np.array([str(i + 1) for i in range(len(xy_px))])
    plot_identification(path, ids, xy_px, sol.labels, sol.summary, sol.att, sol.cat, image=image)


# ------------------------------------------------------------------------------ our cheap checks


def false_positives(camera: dict, counts, cfg: dict, frames) -> dict:
    """Random point sets (as many points as the frames) and the frames mirrored, solved as the real ones:
    each one identified is a false positive (a physical camera cannot take a mirrored frame)."""
    from mvdt_jax.metrics import wilson_interval

    fp = cfg["false_positive"]
    rng = np.random.default_rng(int(fp["seed"]))
    w, h = int(camera["width_px"]), int(camera["height_px"])
    rand = [
        (rng.uniform([0, 0], [w - 1, h - 1], (counts[k % len(counts)], 2)), None, f"random{k}")
        for k in range(int(fp["random_sets"]))
    ]
    mirrored = [
        (np.stack([w - 1 - xy[:, 0], xy[:, 1]], 1), flux, f"{name} (mirrored)") for xy, flux, name in frames
    ]
    out = {}
    for name, fr in (("random_point_sets", rand), ("mirrored_frames", mirrored)):
        if not fr:
            continue
        recs, _ = solve_ours(fr, camera, cfg, retry_budget_s=cfg["checks_retry_budget_s"])
        hits = [(f[2], r["message"]) for f, r in zip(fr, recs, strict=True) if r["status"] == "solved"]
        lo, hi = wilson_interval(len(hits), len(fr))
        out[name] = {"n": len(fr), "accepted": len(hits), "rate_hi": float(hi), "accepted_sets": hits}
    return out


def fov_robustness(camera: dict, frames, base: list[dict], cfg: dict) -> dict:
    """Per FOV change, per frame: with the FOV off by ``fov_errors`` the same labels (where both
    labelled) and identified; with a factor of ``wrong_fovs`` identified at all (it should not be)."""
    out = {}
    for err in cfg["fov_errors"]:
        recs, _ = solve_ours(frames, {**camera, "fov_deg": camera["fov_deg"] * (1 + float(err))}, cfg,
                             retry_budget_s=cfg["checks_retry_budget_s"])
        same = []  # True: identified, no label changed; False: lost or changed; None: neither identified
        for r, b in zip(recs, base, strict=True):
            if r["status"] != "solved" or b["status"] != "solved":
                same.append(None if r["status"] == b["status"] else False)
                continue
            a, c = r["labels_all"], b["labels_all"]
            same.append(bool(np.all((a == c) | (a < 0) | (c < 0))))
        out[f"{float(err):+.0%}"] = same
    for factor in cfg["wrong_fovs"]:
        recs, _ = solve_ours(frames, {**camera, "fov_deg": camera["fov_deg"] * float(factor)}, cfg,
                             retry_budget_s=cfg["checks_retry_budget_s"])
        out[f"x{float(factor):g}"] = [r["status"] == "solved" for r in recs]
    return out


# ------------------------------------------------------------------------------ one camera


def _timed(fn, repeats: int):
    """``(fn's first result, median ms of max(1, repeats) calls)``."""
    res, times = None, []
    for i in range(max(1, repeats)):
        t0 = time.perf_counter()
        r = fn()
        times.append(time.perf_counter() - t0)
        res = r if i == 0 else res
    return res, round(1e3 * statistics.median(times), 3)


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"


class _Stages:
    """Wall time per stage of one camera (seconds), for the log and the JSON: where a run's time goes."""

    def __init__(self, name: str):
        self.name, self.s, self.t = name, {}, time.perf_counter()

    def done(self, stage: str) -> None:
        now = time.perf_counter()
        self.s[stage] = round(self.s.get(stage, 0.0) + now - self.t, 1)
        self.t = now
        log.info("%s: %s took %.1f s", self.name, stage, self.s[stage])


def run_camera(group, cfg: dict, status: dict, peers: dict, out_dir: Path) -> tuple[list[dict], dict]:
    """Every solver on every frame of one camera; per-frame rows and the camera's summary."""
    from mvdt_jax.image import read_image

    st = _Stages(group.name)

    reps = int(cfg["repeats"])
    w, h, fov = group.width_px, group.height_px, group.fov_deg
    camera = {"fov_deg": fov, "width_px": w, "height_px": h}
    rows, images, t3_in = [], [], []
    for f in group.frames:
        row = {
            "camera": group.name,
            "folder": f.folder,
            "frame": f.name,
            "width_px": w,
            "height_px": h,
            "fov_deg": fov,
            "frame_fov_deg": f.fov_deg,
            "fov_source": f.fov_source,
            "truth": None
            if f.truth is None
            else {"sip": f.truth.sip, "plate_scale_arcsec": f.truth.plate_scale_arcsec},
            "solvers": {},
        }
        rows.append(row)
        images.append(read_image(f.path))
    run = {k: status[k] is None for k in SOLVERS}
    for k in SOLVERS:
        if status[k] is not None:
            for row in rows:
                row["solvers"][k] = absent(*status[k])
    cam_info = {
        "name": group.name,
        "folder": group.folder,
        "width_px": w,
        "height_px": h,
        "fov_deg": fov,
        "n_frames": len(rows),
        "fov_sources": sorted({f.fov_source for f in group.frames}),
        "stage_s": st.s,
    }
    st.done("reading images")

    # ours: each extraction method the variants need, once per image (xy, flux, ms); then the solver.
    # The default method's centroids are also what the peers get as "ours".
    default = cfg["ours"]["extraction"]["method"]
    methods = {default} | {v.get("method", default) for k, v in OURS_VARIANTS.items() if run.get(k)}
    extracted = {m: [] for m in sorted(methods)}
    for m, out in extracted.items():
        for img in images:
            (xy, flux), ms = _timed(lambda img=img, m=m: extract_ours(img, cfg, m), reps)
            out.append((xy, flux, ms))
    ours_in = extracted[default]
    for key, variant in OURS_VARIANTS.items():
        if not run.get(key):
            continue
        variant = dict(variant)
        inputs = extracted[variant.pop("method", default)]
        try:
            recs, info = solve_ours(
                [(xy, fl, r["frame"]) for (xy, fl, _), r in zip(inputs, rows, strict=True)],
                camera,
                cfg,
                repeats=reps if key == "mvdt-jax" else 0,  # the variants' labels; the times are ours'
                **variant,
            )
            if key == "mvdt-jax":
                cam_info["ours"] = info
            for rec, (_, _, ems), row in zip(recs, inputs, rows, strict=True):
                rec["extract_ms"] = ems
                rec["total_ms"] = None if rec["solve_ms"] is None else ems + rec["solve_ms"]
                row["solvers"][key] = rec
        except Exception as exc:  # a library failure on this camera is reported, the run goes on
            log.exception("%s on %s", key, group.name)
            for row in rows:
                row["solvers"][key] = absent("error", _one_line(exc))
        st.done(key)

    # tetra3rs: its extraction, its solver on its own and on our centroids
    t3 = peers.get("tetra3rs")
    if t3 is not None and (run["tetra3rs"] or run["tetra3rs-ours"] or run["cedar-tetra3rs"]):
        for img, row, (oxy, ofl, oms) in zip(images, rows, ours_in, strict=True):
            try:
                xy, b, ems = t3.extract(img, reps)
                t3_in.append((xy, b, ems))
                if run["tetra3rs"]:
                    row["solvers"]["tetra3rs"] = t3.solve(xy, b, w, h, fov, reps, extract_ms=ems)
                if run["tetra3rs-ours"]:
                    row["solvers"]["tetra3rs-ours"] = t3.solve(oxy, ofl, w, h, fov, reps, extract_ms=oms)
            except Exception as exc:  # tetra3rs raises plain exceptions for bad input
                t3_in.append(None)
                for k in ("tetra3rs", "tetra3rs-ours"):
                    if run[k] and k not in row["solvers"]:
                        row["solvers"][k] = absent("error", _one_line(exc))
        cam_info["tetra3rs_database_s"] = t3.build_s.get(round(float(fov), 4))
    st.done("tetra3rs")

    # cedar-solve: one worker call per camera (and repeat) for each centroid source
    cedar = peers.get("cedar-solve")
    for key, source in (("cedar-tetra3rs", t3_in), ("cedar-ours", ours_in)):
        if cedar is None or not run[key]:
            continue
        ok = [i for i, s in enumerate(source) if s is not None]
        try:
            recs = cedar.solve([source[i] for i in ok], w, h, fov, reps)
            for i, rec in zip(ok, recs, strict=True):
                rows[i]["solvers"][key] = rec
        except (PeerError, OSError, ValueError) as exc:
            for i in ok:
                rows[i]["solvers"][key] = absent("error", _one_line(exc))
        for row in rows:
            row["solvers"].setdefault(key, absent("error", "no tetra3rs centroids for this frame"))
        cam_info["cedar_database"] = cedar.database_used.get(round(float(fov), 4))
        st.done(key)

    # astrometry.net: one solve-field process per image
    if run["astrometry.net"]:
        for img, row in zip(images, rows, strict=True):
            try:
                row["solvers"]["astrometry.net"] = solve_field(img, fov, cfg["astrometry_net"], row["frame"])
            except (OSError, ValueError) as exc:
                row["solvers"]["astrometry.net"] = absent("error", _one_line(exc))
        st.done("astrometry.net")

    # the verdicts: truth where there is one, agreement between solvers where not
    sc = cfg["scoring"]
    for f, row in zip(group.frames, rows, strict=True):
        for rec in row["solvers"].values():
            rec.update(score(rec, f.truth, float(sc["wrong_solution_px"]), float(sc["wrong_label_px"])))
        if f.truth is None:
            tol = float(sc["wrong_solution_px"]) * nominal_scale_arcsec(fov, w)
            for k, v in agreement(row["solvers"], tol).items():
                row["solvers"][k]["agrees"] = v

    # our cheap checks and the overlays
    ours = [r["solvers"].get("mvdt-jax") for r in rows]
    if run["mvdt-jax"] and all(o is not None and o["status"] != "error" for o in ours):
        frames = [(xy, fl, r["frame"]) for (xy, fl, _), r in zip(ours_in, rows, strict=True)]
        try:
            cam_info["false_positives"] = false_positives(
                camera, [len(x) for x, _, _ in ours_in], cfg, frames
            )
            st.done("false positives")
            robust = fov_robustness(camera, frames, ours, cfg)
            st.done("FOV checks")
            for i, row in enumerate(rows):
                row["fov_robust"] = {k: v[i] for k, v in robust.items()}
        except Exception as exc:  # checks failing must not lose the frames' results
            log.exception("checks on %s", group.name)
            cam_info["checks_error"] = _one_line(exc)
        if cfg["figures"]:
            for img, row, (xy, _, _) in zip(images, rows, ours_in, strict=True):
                # one folder per camera folder: frames of other cameras may share a file name
                path = out_dir / row["folder"] / f"{Path(row['frame']).stem}.png"
                try:
                    path.parent.mkdir(parents=True, exist_ok=True)
                    plot_ours(path, xy, row["solvers"]["mvdt-jax"], img)
                    row["overlay"] = str(path.relative_to(out_dir))
                except Exception as exc:  # an overlay is a picture; its failure is noted, nothing more
                    row["overlay_error"] = _one_line(exc)
            st.done("overlays")
    for row in rows:
        log.info("%s: %s", row["frame"], ", ".join(f"{k} {v['status']}" for k, v in row["solvers"].items()))
    return rows, cam_info


# ------------------------------------------------------------------------------ the run


def check_config(cfg: dict) -> None:
    unknown = [s for s in cfg["solvers"] if s not in SOLVERS]
    if unknown:
        raise RealFramesError(
            f"solvers: unknown {', '.join(map(str, unknown))} (known: {', '.join(SOLVERS)})"
        )
    for key in ("wrong_solution_px", "wrong_label_px"):
        v = cfg["scoring"][key]
        if not (isinstance(v, int | float) and v > 0):
            raise RealFramesError(f"scoring.{key} must be a positive number of pixels, got {v!r}")
    if not (isinstance(cfg["repeats"], int) and cfg["repeats"] >= 1):
        raise RealFramesError(f"repeats must be an integer >= 1, got {cfg['repeats']!r}")
    if cfg["tetra3rs"]["database"] not in ("gaia", "hipparcos"):
        raise RealFramesError(
            f"tetra3rs.database must be gaia or hipparcos, got {cfg['tetra3rs']['database']!r}"
        )
    if cfg["tetra3rs"]["extractor"] not in ("full", "fast"):
        raise RealFramesError(
            f"tetra3rs.extractor must be full or fast, got {cfg['tetra3rs']['extractor']!r}"
        )
    if cfg["cedar"]["database"] not in ("auto", "bundled", "hipparcos"):
        raise RealFramesError(
            f"cedar.database must be auto, bundled or hipparcos, got {cfg['cedar']['database']!r}"
        )


def solver_status(cfg: dict, avail: dict) -> dict:
    """``{solver: None | (status, reason)}``: None where it runs; "not run" (left out of ``solvers``)
    or "not installed" (a peer it needs is missing) otherwise."""
    out = {}
    for k in SOLVERS:
        missing = [avail[p] for p in NEEDS[k] if avail.get(p)]
        if k not in cfg["solvers"]:
            out[k] = ("not run", f"{k} is not in solvers")
        elif missing:
            out[k] = ("not installed", "; ".join(missing))
        else:
            out[k] = None
    return out


def run_real_frames(cfg: dict, avail: dict | None = None) -> dict:
    """The whole experiment (a pure function of ``cfg``; ``avail`` overrides :func:`availability`, for
    tests). Returns the document written to ``summary.json``."""
    t_start = time.perf_counter()
    check_config(cfg)
    data_dir = (
        Path(cfg["data_dir"]) if cfg.get("data_dir") else ROOT.parent / "shared" / "data" / "real_frames"
    )
    try:
        found = discover_frames(data_dir, cfg.get("folders") or {})
    except FrameDataError as exc:
        raise RealFramesError(str(exc)) from None
    if not found:
        raise RealFramesError(f"no image files under {data_dir}/*/")
    import jax

    from mvdt_jax import compile_cache, host_memory

    compile_cache.enable(compile_cache.resolve(cfg.get("compilation_cache")))
    host_memory.keep_freed_memory()  # as the CLI: the fast extractor's temporaries reused between calls
    out_dir = Path(cfg["out_dir"])
    out_dir = out_dir if out_dir.is_absolute() else ROOT / out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    avail = availability(cfg) if avail is None else avail
    status = solver_status(cfg, avail)
    peers = {}
    if status["tetra3rs"] is None or status["tetra3rs-ours"] is None or status["cedar-tetra3rs"] is None:
        peers["tetra3rs"] = Tetra3rs(cfg["tetra3rs"])
    if status["cedar-tetra3rs"] is None or status["cedar-ours"] is None:
        peers["cedar-solve"] = Cedar(cfg["cedar"])
    rows, cams = [], []
    for f in found:
        if f.error is not None:
            log.warning("%s: %s", f.path, f.error)
            rows.append(
                {"camera": None, "folder": f.folder, "frame": f.name, "error": f.error, "solvers": {}}
            )
    for group in group_cameras(found, float(cfg["camera_fov_tolerance"])):
        log.info("camera %s: %d frames", group.name, len(group.frames))
        r, c = run_camera(group, cfg, status, peers, out_dir)
        rows += r
        cams.append(c)
        # every compiled kernel holds memory mappings: all cameras' kernels in one process passed Linux's
        # 65,530 per process (vm.max_map_count; "LLVM compilation error: Cannot allocate memory", as in
        # experiments/grid.py). The next camera has other sizes and databases: it compiles its own.
        jax.clear_caches()
    env = environment()
    doc = {
        "experiment": "real_frames",
        "config": cfg,
        "environment": env,
        "data_dir": str(data_dir),
        "availability": avail,
        "solver_status": status,
        "cameras": cams,
        "frames": sorted(rows, key=lambda r: (r["folder"], r["frame"])),
        "wall_s": round(time.perf_counter() - t_start, 1),
    }
    write_report(out_dir, doc)
    text = json.dumps(_strip_private(doc), default=_jsonable, indent=1)
    (out_dir / "summary.json").write_text(text + "\n", encoding="utf-8")
    print(f"wrote {out_dir / 'summary.md'} ({doc['wall_s']:.0f} s)")
    return doc


def _strip_private(x):
    """``x`` without the keys that start with ``_`` (live library objects, not results)."""
    if isinstance(x, dict):
        return {k: _strip_private(v) for k, v in x.items() if not str(k).startswith("_")}
    if isinstance(x, list | tuple):
        return [_strip_private(v) for v in x]
    return x


def _main():
    import hydra
    from omegaconf import OmegaConf

    @hydra.main(version_base=None, config_path=str(ROOT / "conf"), config_name="real_frames")
    def main(cfg):
        try:
            run_real_frames(OmegaConf.to_container(cfg, resolve=True))
        except (RealFramesError, ValueError, OSError) as exc:
            print(f"error: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}", file=sys.stderr)
            sys.exit(2)

    main()


if __name__ == "__main__":
    _main()
