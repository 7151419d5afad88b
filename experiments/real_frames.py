"""Real camera frames: images in, identities, attitude and WCS out, checked against other solvers.

    python experiments/real_frames.py                         # -> results/real_frames/
    python experiments/real_frames.py peer=none out_dir=/tmp/rf false_positive.random_sets=20

The development frames (``../shared/data/real_frames``, ORIGIN.md there): 4 ESA tetra3 TIFFs (1024 x 768,
about 11.4 deg) and 3 openstartracker PNGs (1392 x 1040, about 6.1 deg) with astrometry.net's solutions.
Each image goes through the library's own path -- :func:`mvdt_jax.image.extract_centroids` (sep), then
:class:`mvdt_jax.Solver` (improved MVDT-SI, physical parity, the catalog depth chosen from the
number of detections) -- and is checked against what we did not write:

- **astrometry.net** (openstartracker): its ``.corr`` matches (field position -> index star RA/Dec): a
  centroid within ``match_px`` of a matched field star whose label lies more than ``same_star_arcsec``
  from that index star contradicts it; the sky direction of the frame centre and of a point 50 px to its
  right under its WCS (SIP included, through astropy) against ours give the boresight and roll
  differences;
- **cedar-solve** (both cameras, ``peer=cedar``): solves the same centroids (with our catalog at the same
  depth) through :mod:`mvdt_jax.peers.cedar_adapter`; labels compared point by point, boresight by angle;
- **false positives**: random point sets with the frames' numbers of points, and every frame mirrored
  (a physical camera cannot take it): each one that comes back identified is a false positive;
- **robustness**: each camera solved again with its FOV off by ``fov_errors``, and from its centroids
  written to CSV and read back.

Times (this machine, medians of ``repeats``): extraction per image; identification per frame in the
batch (one call for the camera's frames) and through a :class:`mvdt_jax.Solver` (one frame per call),
after compilation.
"""

from __future__ import annotations

import glob
import json
import logging
import math
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

import mvdt_jax as mj
from experiments.records import _jsonable, environment
from mvdt_jax import Camera, Frame, Solver, compile_cache
from mvdt_jax.frames import frame_identifier
from mvdt_jax.geometry import radec_to_unit, tangent_basis
from mvdt_jax.image import extract_centroids, read_image, write_centroids_csv
from mvdt_jax.io import read_centroid_table
from mvdt_jax.metrics import wilson_interval

ROOT = Path(__file__).resolve().parents[1]

log = logging.getLogger("real_frames")
PEERS = ("cedar", "none")
ROLL_PROBE_PX = 50.0  # the roll is read from the sky direction of a point this far right of the centre


class RealFramesError(ValueError):
    """A configuration error, reported as one line."""


# ------------------------------------------------------------------------------------------- geometry


def _angle_arcsec(u, v) -> float:
    u, v = np.asarray(u, np.float64), np.asarray(v, np.float64)
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(u, v)), np.dot(u, v))) * 3600.0)


def _centre_and_roll(wcs, centre_px) -> tuple:
    """Sky direction ``[3]`` of the pixel ``centre_px`` under ``wcs`` (astropy, distortion included) and
    the position angle (deg, from east towards north) of the +x image direction there."""
    cx, cy = centre_px
    ra, dec = wcs.all_pix2world([cx, cx + ROLL_PROBE_PX], [cy, cy], 0)
    p = radec_to_unit(np.asarray(ra), np.asarray(dec))
    e, n = tangent_basis(p[0])
    d = p[1] - p[0]
    return p[0], math.degrees(math.atan2(float(d @ n), float(d @ e)))


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


# ------------------------------------------------------------------------------------------- the checks


def astrometry_net_check(sol, frame: Frame, cam: Camera, wcs_path, corr_path, cfg) -> dict:
    """Our labels and attitude against astrometry.net's solution of the same image."""
    from astropy.wcs import WCS

    from mvdt_jax.wcs import read_astrometry_net

    an = read_astrometry_net(wcs_path, corr_path)
    out = {"n_matched_by_astrometry_net": int(len(an.field_xy_px))}
    xy = np.asarray(frame.xy_px)
    d = np.hypot(*(xy[:, None, :] - an.field_xy_px[None, :, :]).transpose(2, 0, 1))  # [N, M]
    nearest = np.argmin(d, axis=0) if len(xy) else np.zeros(0, int)
    close = d[nearest, np.arange(len(an.field_xy_px))] <= float(cfg["match_px"]) if len(xy) else []
    agree = contradict = ours_missing = 0
    cat = sol.cat
    for m in np.flatnonzero(close):
        i = nearest[m]
        if sol.labels[i] < 0:
            ours_missing += 1
            continue
        k = int(cat.index_of(np.array([sol.labels[i]]))[0])
        ref = radec_to_unit(*an.index_radec_deg[m])
        if _angle_arcsec(cat.unit_vectors[k], ref) <= float(cfg["same_star_arcsec"]):
            agree += 1
        else:
            contradict += 1
    out.update(detected_by_both=int(np.sum(close)), same_star=agree, contradictions=contradict,
               astrometry_net_only=ours_missing,
               ours_only=int(np.sum(sol.labels >= 0)) - agree - contradict)
    if sol.wcs is not None:
        ref_b, ref_pa = _centre_and_roll(WCS(an.header), cam.centre)
        our_b, our_pa = _centre_and_roll(WCS(sol.wcs), cam.centre)
        out["boresight_diff_arcsec"] = _angle_arcsec(ref_b, our_b)
        out["roll_diff_arcsec"] = abs(_wrap_deg(our_pa - ref_pa)) * 3600.0
        out["plate_scale_ratio"] = float(sol.summary["attitude"]["plate_scale_arcsec_per_px"]
                                         / an.camera.plate_scale_arcsec_per_px)
    return out


def cedar_check(cat, fov_deg, frames, cam: Camera, sols) -> list[dict]:
    """cedar-solve on the same centroids (brightest first, as it expects), with our catalog: labels
    and boresight against ours, per frame."""
    from mvdt_jax.peers import cedar_adapter

    cdb = cedar_adapter.build_cedar_database(cat, fov_deg)
    n = max(len(f.xy_px) for f in frames)
    xy = np.zeros((len(frames), n, 2))
    valid = np.zeros((len(frames), n), bool)
    for i, f in enumerate(frames):
        # cedar-solve puts the centre of the top-left pixel at (0.5, 0.5); ours is at (0, 0)
        xy[i, :len(f.xy_px)] = np.asarray(f.xy_px) + 0.5
        valid[i, :len(f.xy_px)] = True
    t0 = time.perf_counter()
    r = cedar_adapter.solve(cdb, xy, valid, width_px=cam.width_px, height_px=cam.height_px)
    wall = time.perf_counter() - t0
    out = []
    for i, (f, sol) in enumerate(zip(frames, sols, strict=True)):
        theirs = np.asarray(r.labels[i, :len(f.xy_px)])
        ours = sol.labels
        both = (theirs >= 0) & (ours >= 0)
        rec = {"solved": bool(r.identified[i]), "status": str(r.status[i]),
               "n_labelled": int(np.sum(theirs >= 0)),
               "both_labelled": int(both.sum()), "same_id": int(np.sum(both & (theirs == ours))),
               "contradictions": int(np.sum(both & (theirs != ours))),
               "cedar_only": int(np.sum((theirs >= 0) & (ours < 0))),
               "ours_only": int(np.sum((ours >= 0) & (theirs < 0))),
               "solve_ms": float(r.solve_ms[i]), "batch_wall_s": round(wall, 3)}
        if r.attitude is not None and np.isfinite(r.attitude[i, 0]) and sol.summary["attitude"] is not None:
            a = sol.summary["attitude"]
            rec["boresight_diff_arcsec"] = _angle_arcsec(radec_to_unit(a["ra_deg"], a["dec_deg"]),
                                                         radec_to_unit(r.attitude[i, 0], r.attitude[i, 1]))
            rec["cedar_fov_deg"] = float(r.attitude[i, 3])
        out.append(rec)
    return out


def false_positives(cam: Camera, frames, depth, cfg) -> dict:
    """Random point sets (as many points as the frames) and the frames mirrored, solved as the real
    ones: how many come back identified (each one is a false positive)."""
    fp = cfg["false_positive"]
    rng = np.random.default_rng(int(fp["seed"]))
    counts = [len(f.xy_px) for f in frames]
    rand = []
    for k in range(int(fp["random_sets"])):
        n = counts[k % len(counts)]
        xy = rng.uniform([0, 0], [cam.width_px - 1, cam.height_px - 1], (n, 2))
        rand.append(Frame(np.arange(1, n + 1).astype(str), xy, None, f"random{k}"))
    mirrored = [Frame(f.point_ids, np.stack([cam.width_px - 1 - f.xy_px[:, 0], f.xy_px[:, 1]], 1), f.flux,
                      f.file + " (mirrored)") for f in frames]
    out = {}
    for name, fr in (("random_point_sets", rand), ("mirrored_frames", mirrored)):
        sols = solve_frames(fr, cam, catalog=cfg["catalog"], mag_limit=depth, mode=cfg["mode"])
        k = int(sum(bool(s.summary["identified"]) for s in sols))
        lo, hi = wilson_interval(k, len(fr))
        out[name] = {"n": len(fr), "accepted": k, "rate": k / len(fr), "rate_lo": float(lo),
                     "rate_hi": float(hi)}
    return out


# ------------------------------------------------------------------------------------------- one camera


def solve_frames(frames, cam: Camera, *, catalog, mag_limit, mode, capacity=None):
    """Frames of one camera through the library's frame pipeline (:class:`mvdt_jax.Solver`)."""
    solver = Solver(cam, identifier=frame_identifier(cam, mode), catalog=catalog, mag_limit=mag_limit,
                    capacity=capacity)
    return solver.solve_many(frames)


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def run_camera(name, spec, data_dir: Path, cfg, out_dir: Path) -> dict:
    from mvdt_jax.plot import plot_identification

    paths = sorted(glob.glob(str(data_dir / spec["pattern"])))
    if not paths:
        raise RealFramesError(f"camera {name}: no file matches {data_dir / spec['pattern']}")
    ex = cfg["extraction"]
    images, frames, extract_s, cents = [], [], [], []
    for p in paths:
        img = read_image(p)
        t0 = time.perf_counter()
        c = extract_centroids(img, threshold_sigma=float(ex["threshold_sigma"]),
                              min_area_px=int(ex["min_area_px"]), max_sources=int(ex["max_sources"]))
        extract_s.append(time.perf_counter() - t0)
        images.append(img)
        cents.append(c)
        frames.append(Frame(np.arange(1, len(c.flux) + 1).astype(str), c.xy_px, c.flux, p))
    shapes = {im.shape for im in images}
    if len(shapes) != 1:
        raise RealFramesError(f"camera {name}: frames of different sizes {sorted(shapes)}")
    h, w = shapes.pop()
    cam = Camera(width_px=int(w), height_px=int(h), fov_deg=float(spec["fov_deg"]), parity=cfg["parity"])
    kw = dict(catalog=cfg["catalog"], mag_limit=cfg["mag_limit"], mode=cfg["mode"])
    t0 = time.perf_counter()
    sols = solve_frames(frames, cam, **kw)
    first_s = time.perf_counter() - t0
    depth = sols[0].summary["mag_limit"]
    kw["mag_limit"] = depth
    batch_s = _median_time(lambda: solve_frames(frames, cam, **kw), int(cfg["repeats"]))
    capacity = max(16, 1 << (max(len(f.xy_px) for f in frames) - 1).bit_length())
    solver = Solver(cam, identifier=frame_identifier(cam, cfg["mode"]), catalog=cfg["catalog"],
                    mag_limit=depth, capacity=capacity)
    solver.solve_many(frames[:1])  # compile
    solver_s = _median_time(lambda: [solver.solve_many([f]) for f in frames], int(cfg["repeats"]))
    solver_s /= len(frames)

    robust = {}
    for err in cfg["fov_errors"]:
        c2 = replace(cam, fov_deg=cam.fov_deg * (1 + float(err)))
        s2 = solve_frames(frames, c2, **kw)
        robust[f"{float(err):+.0%}"] = [bool(s.summary["identified"]) and bool(np.all(
            (s.labels == o.labels) | (s.labels < 0) | (o.labels < 0))) for s, o in zip(s2, sols, strict=True)]
    for factor in cfg["wrong_fovs"]:
        c3 = replace(cam, fov_deg=cam.fov_deg * float(factor))
        robust[f"wrong FOV x{float(factor):g} identified"] = [bool(s.summary["identified"]) for s in
                                                             solve_frames(frames, c3, **kw)]
    with tempfile.TemporaryDirectory() as tmp:
        back = []
        for f, c in zip(frames, cents, strict=True):
            p = Path(tmp) / (Path(f.file).stem + ".csv")
            write_centroids_csv(p, c)
            t = read_centroid_table(p)
            back.append(Frame(t.point_ids, t.xy_px, t.flux, f.file))
        s_csv = solve_frames(back, cam, **kw)
        robust["from_csv_same_labels"] = [bool(np.array_equal(a.labels, b.labels)) for a, b in
                                          zip(s_csv, sols, strict=True)]

    peer = None
    if cfg["peer"] == "cedar":
        from mvdt_jax.peers.common import peer_available

        if peer_available("cedar-solve"):
            peer = cedar_check(sols[0].cat, cam.fov_deg, frames, cam, sols)
        else:
            log.warning("cedar-solve is not set up (.venv-cedar or $MVDT_CEDAR_PYTHON): no cedar check")
    fp = false_positives(cam, frames, depth, cfg)

    rows = []
    for i, (p, f, sol, c) in enumerate(zip(paths, frames, sols, cents, strict=True)):
        s = sol.summary
        a = s["attitude"]
        row = {"camera": name, "frame": Path(p).name, "n_detected": int(c.n_detected),
               "n_points": len(f.xy_px),
               "extract_ms": round(1e3 * extract_s[i], 1), "mag_limit": depth, "identified": s["identified"],
               "n_labelled": s["n_identified"], "message": s["message"], "attitude": a,
               "fov_robust": {k: v[i] for k, v in robust.items()}}
        if spec.get("astrometry_net"):
            stem = Path(p).with_suffix("")
            row["astrometry_net"] = astrometry_net_check(sol, f, cam, f"{stem}.wcs", f"{stem}.corr", cfg)
        if peer is not None:
            row["cedar"] = peer[i]
        rows.append(row)
        if cfg["figures"]:
            plot_identification(out_dir / f"{Path(p).stem}.png", f.point_ids, f.xy_px, sol.labels, s, sol.att,
                                sol.cat, image=images[i])
        log.info("%s %s: %s", name, Path(p).name, s["message"])
    return {"camera": name, "fov_deg": cam.fov_deg, "width_px": w, "height_px": h, "mag_limit": depth,
            "n_catalog_stars": sols[0].summary["n_catalog_stars"], "frames": rows,
            "time": {"extract_ms_per_image": round(1e3 * statistics.median(extract_s), 2),
                     "first_call_s": round(first_s, 2),
                     "batch_ms_per_frame": round(1e3 * batch_s / len(frames), 2),
                     "solver_ms_per_frame": round(1e3 * solver_s, 2), "repeats": int(cfg["repeats"])},
            "false_positives": fp}


# ------------------------------------------------------------------------------------------- report


def _fmt(x, digits=1):
    return "–" if x is None else f"{x:.{digits}f}"


def write_summary(out_dir: Path, cams: list, cfg, env) -> None:
    lines = ["# Real camera frames", "",
             "Regenerate: `python experiments/real_frames.py` (config `conf/real_frames.yaml`). Images from "
             "`../shared/data/real_frames` (ORIGIN.md there); stars found with `sep` "
             "(`mvdt_jax.image.extract_centroids`), identified by improved MVDT-SI with physical parity and "
             "the catalog depth chosen from the number of detections (`mvdt_jax.depth.choose_mag_limit`), "
             f"catalog {cfg['catalog']}. Machine: {env.get('device', '?')}, "
             f"jax {env.get('jax_version', '?')}, "
             f"commit {env.get('git_commit', '?')}.", "",
             "## Frames", "",
             "| camera | frame | detected / used | depth V | identified | labelled | boresight RA, Dec (deg) "
             "| roll (deg) | fitted FOV (deg) | rms (px) | FOV -2 % / +2 %: same labels | FOV x0.8 / x1.25 "
             "| from CSV |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in cams:
        for r in c["frames"]:
            a = r["attitude"]
            rb = r["fov_robust"]
            fov = " / ".join("yes" if rb[k] else "no" for k in rb if k[0] in "+-")
            wrong = " / ".join("accepted" if rb[k] else "no" for k in rb if k.startswith("wrong"))
            lines.append(
                f"| {c['camera']} | {r['frame']} | {r['n_detected']} / {r['n_points']} | "
                f"{r['mag_limit']:g} | "
                f"{'yes' if r['identified'] else 'no'} | {r['n_labelled']} | "
                + ("– | – | – | –" if a is None else
                   f"{a['ra_deg']:.4f}, {a['dec_deg']:+.4f} | {a['roll_deg']:.3f} | "
                   f"{a['fitted_fov_deg']:.4f} | "
                   f"{a['rms_px']:.3f}")
                + f" | {fov} | {wrong} | {'same labels' if rb['from_csv_same_labels'] else 'differ'} |")
    lines += ["", "## Against astrometry.net (openstartracker)", "",
              "Its `.corr` matches: a detection of ours within "
              f"{cfg['match_px']:g} px of one of its matched field stars, labelled with a catalog star more "
              f"than {cfg['same_star_arcsec']:g}\" from its index star, is a contradiction. Boresight and "
              "roll: the "
              "sky direction of the frame centre and of a point 50 px to its right under its WCS (SIP "
              "included) and ours.", "",
              "| frame | its matches | detected by both | same star | contradictions | only it labelled "
              "| only we labelled | boresight diff (\") | roll diff (\") | plate-scale ratio |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for c in cams:
        for r in c["frames"]:
            an = r.get("astrometry_net")
            if an is None:
                continue
            lines.append(f"| {r['frame']} | {an['n_matched_by_astrometry_net']} | {an['detected_by_both']} | "
                         f"{an['same_star']} | {an['contradictions']} | {an['astrometry_net_only']} | "
                         f"{an['ours_only']} | {_fmt(an.get('boresight_diff_arcsec'))} | "
                         f"{_fmt(an.get('roll_diff_arcsec'))} | {_fmt(an.get('plate_scale_ratio'), 5)} |")
    if any("cedar" in r for c in cams for r in c["frames"]):
        lines += ["", "## Against cedar-solve (same centroids, our catalog at the same depth)", "",
                  "| camera | frame | solved | its labels | both labelled | same id | contradictions | only "
                  "cedar | only ours | boresight diff (\") |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for c in cams:
            for r in c["frames"]:
                p = r.get("cedar")
                if p is None:
                    continue
                lines.append(f"| {c['camera']} | {r['frame']} | {'yes' if p['solved'] else 'no'} | "
                             f"{p['n_labelled']} | {p['both_labelled']} | {p['same_id']} | "
                             f"{p['contradictions']} | {p['cedar_only']} | {p['ours_only']} | "
                             f"{_fmt(p.get('boresight_diff_arcsec'))} |")
    lines += ["", "## False positives (solved exactly as the real frames)", "",
              "| camera | random point sets accepted | mirrored frames accepted |", "|---|---|---|"]
    for c in cams:
        fp = c["false_positives"]
        cells = [f"{v['accepted']} of {v['n']} (95 % ≤ {100 * v['rate_hi']:.1f} %)"
                 for v in (fp["random_point_sets"], fp["mirrored_frames"])]
        lines.append(f"| {c['camera']} | {cells[0]} | {cells[1]} |")
    lines += ["", "## Time per frame (this run, medians)", "",
              "| camera | extraction (ms/image) | batch identification (ms/frame) | Solver, one frame per "
              "call "
              "(ms/frame) | first call, compile included (s) |", "|---|---|---|---|---|"]
    for c in cams:
        t = c["time"]
        lines.append(f"| {c['camera']} | {t['extract_ms_per_image']:.1f} | {t['batch_ms_per_frame']:.1f} | "
                     f"{t['solver_ms_per_frame']:.1f} | {t['first_call_s']:.1f} |")
    (out_dir / "summary.md").write_text("\n".join(lines) + "\n", encoding="utf-8")


def run_real_frames(cfg: dict) -> list:
    if cfg["peer"] not in PEERS:
        raise RealFramesError(f"peer must be one of {PEERS}, got {cfg['peer']!r}")
    default_dir = ROOT.parent / "shared" / "data" / "real_frames"
    data_dir = Path(cfg["data_dir"]) if cfg.get("data_dir") else default_dir
    if not data_dir.is_dir():
        raise RealFramesError(f"no real frames at {data_dir} (set data_dir=...)")
    compile_cache.enable(compile_cache.resolve(cfg.get("compilation_cache")))
    out_dir = Path(cfg["out_dir"])
    if not out_dir.is_absolute():
        out_dir = ROOT / out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    env = environment()
    cams = [run_camera(name, spec, data_dir, cfg, out_dir) for name, spec in cfg["cameras"].items()]
    write_summary(out_dir, cams, cfg, env)
    doc = {"experiment": "real_frames", "config": _jsonable(cfg), "environment": env,
           "library": mj.__version__,
           "cameras": _jsonable(cams)}
    (out_dir / "summary.json").write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {out_dir / 'summary.md'}")
    return cams


def _main():
    import hydra
    from omegaconf import OmegaConf

    @hydra.main(version_base=None, config_path=str(ROOT / "conf"), config_name="real_frames")
    def main(cfg):
        try:
            run_real_frames(OmegaConf.to_container(cfg, resolve=True))
        except (RealFramesError, ValueError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            sys.exit(2)

    main()


if __name__ == "__main__":
    _main()
