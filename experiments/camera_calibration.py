"""What real cameras see, measured on the development frames: the numbers a camera preset is fitted to.

    python experiments/camera_calibration.py        # -> results/tables/camera_calibration.{md,json}

For each camera of ``conf/camera_calibration.yaml`` the frames are solved as ``experiments/real_frames.py``
solves them (sep centroids, improved MVDT-SI, automatic depth), and the Hipparcos stars to V <= 9
(``SKY_MAG``) are projected through each frame's fitted camera. A catalog star "is detected" when a
centroid lies within ``MATCH_PX`` of it. Measured per camera:

- detections per frame (every one sep finds, before the CLI keeps the 60 brightest); the fraction of
  detections within ``MATCH_PX`` of a catalog star of V <= 6, 6.5, 7, 7.5, 8 (how much of what the
  camera sees a catalog of that depth holds);
- detection probability against V (0.25 mag bins) and a logistic fit ``1 / (1 + exp((V - m50) / w))``
  (maximum likelihood over the stars in the frames, ``edge_px`` from the border);
- centroid residuals of the labelled stars after the fit (RMS, px), and their growth with V;
- detections within ``MATCH_PX`` of no Hipparcos star (an upper bound on false detections: the stars
  fainter than Hipparcos's completeness are in it too).

Hipparcos is complete to about V = 8; the detection probability beyond it is that of the stars
Hipparcos has, and the unmatched fraction is an upper bound.
"""

from __future__ import annotations

import dataclasses
import glob
import json
import sys
from pathlib import Path

import numpy as np

import mvdt_jax as mj
from experiments.records import environment
from mvdt_jax import Camera, Frame, Solver
from mvdt_jax.attitude import project_catalog
from mvdt_jax.database_cache import load_or_build_database
from mvdt_jax.image import extract_centroids, read_image

ROOT = Path(__file__).resolve().parents[1]

SKY_MAG = 9.0
MATCH_PX = 2.0
EDGE_PX = 5.0
DEPTHS = (6.0, 6.5, 7.0, 7.5, 8.0)
BIN_MAG = 0.25
MAX_SOURCES = 60  # the CLI's default: the brightest kept for the identification
CENSUS_DETECTIONS = 400  # the simulated census keeps every detection up to this many


def fit_logistic(mags, detected) -> tuple:
    """Maximum-likelihood ``(m50, width)`` of ``P(detected | V) = 1 / (1 + exp((V - m50) / width))``."""
    from scipy.optimize import minimize

    m = np.asarray(mags, np.float64)
    d = np.asarray(detected, bool)

    def nll(p):
        z = (m - p[0]) / max(p[1], 1e-3)
        return float(np.sum(np.where(d, np.logaddexp(0.0, z), np.logaddexp(0.0, -z))))

    res = minimize(nll, x0=[float(np.median(m)), 0.3], method="Nelder-Mead")
    return float(res.x[0]), float(abs(res.x[1]))


def frame_census(sol, frame: Frame, sky, cam: Camera) -> dict:
    """The sky stars the fitted camera puts in the frame and which of them a centroid lies on."""
    mirrored = bool(sol.summary["mirrored"])
    pxy, front = project_catalog(sol.att, np.asarray(sky.unit_vectors, np.float32))
    pxy, front = np.asarray(pxy, np.float64), np.asarray(front, bool)
    if mirrored:
        pxy = pxy * np.array([1.0, -1.0])
    inside = (front & (pxy[:, 0] >= EDGE_PX) & (pxy[:, 0] <= cam.width_px - 1 - EDGE_PX)
              & (pxy[:, 1] >= EDGE_PX) & (pxy[:, 1] <= cam.height_px - 1 - EDGE_PX))
    sxy, smag = pxy[inside], sky.magnitudes[inside]
    xy = np.asarray(frame.xy_px)
    d = (np.hypot(*(xy[:, None, :] - sxy[None, :, :]).transpose(2, 0, 1)) if len(sxy)
         else np.zeros((len(xy), 0)))
    star_detected = (d.min(axis=0) <= MATCH_PX) if len(xy) else np.zeros(len(sxy), bool)
    det_near = d <= MATCH_PX
    # each detection's brightest catalog star within the radius (inf: none)
    det_mag = np.where(det_near, smag[None, :], np.inf).min(axis=1) if len(sxy) else np.full(len(xy), np.inf)
    return {"star_mag": smag, "star_detected": star_detected, "det_mag": det_mag}


def measure_camera(name, spec, data_dir: Path) -> dict:
    paths = sorted(glob.glob(str(data_dir / spec["pattern"])))
    frames, everything, shapes = [], [], set()
    for p in paths:
        img = read_image(p)
        shapes.add(img.shape)
        c = extract_centroids(img, max_sources=None)  # every detection for the census ...
        everything.append(Frame(np.arange(1, len(c.flux) + 1).astype(str), c.xy_px, c.flux, p))
        k = min(len(c.flux), MAX_SOURCES)  # ... the brightest, as the CLI keeps them, for the solution
        frames.append(Frame(everything[-1].point_ids[:k], c.xy_px[:k], c.flux[:k], p))
    (h, w), = shapes
    cam = Camera(width_px=int(w), height_px=int(h), fov_deg=float(spec["fov_deg"]))
    sols = Solver(cam, catalog="hipparcos").solve_many(frames)
    sky = mj.load_catalog("hipparcos", mag_limit=SKY_MAG)
    star_mag, star_det, det_mag, resid, n_det = [], [], [], [], []
    for sol, fa in zip(sols, everything, strict=True):
        if sol.att is None:
            continue
        c = frame_census(sol, fa, sky, cam)
        star_mag.append(c["star_mag"])
        star_det.append(c["star_detected"])
        det_mag.append(c["det_mag"])
        n_det.append(len(fa.xy_px))
        r = sol.residual_arcsec[sol.labels >= 0] / sol.summary["attitude"]["plate_scale_arcsec_per_px"]
        resid.append(r)
    star_mag, star_det = np.concatenate(star_mag), np.concatenate(star_det)
    det_mag, resid = np.concatenate(det_mag), np.concatenate(resid)
    m50, width = fit_logistic(star_mag, star_det)
    edges = np.arange(4.0, SKY_MAG + 1e-9, BIN_MAG)
    idx = np.digitize(star_mag, edges) - 1
    curve = [{"mag_lo": float(edges[i]), "mag_hi": float(edges[i] + BIN_MAG), "n": int(np.sum(idx == i)),
              "detected": float(np.mean(star_det[idx == i])) if np.any(idx == i) else None}
             for i in range(len(edges) - 1)]
    return {
        "camera": name, "width_px": int(w), "height_px": int(h), "fov_deg": cam.fov_deg,
        "n_frames": len(frames), "n_solved": len(n_det),
        "detections_per_frame": n_det,
        "fraction_in_catalog": {f"{d:g}": float(np.mean(det_mag <= d)) for d in DEPTHS},
        "fraction_near_no_hipparcos_star": float(np.mean(~np.isfinite(det_mag))),
        "detect_mag50": m50, "detect_width_mag": width,
        "centroid_rms_px": float(np.sqrt(np.mean(resid**2))) if len(resid) else None,
        "detection_curve": curve,
    }


def simulate_preset(name: str, n_frames: int = 500, seed: int = 0) -> dict:
    """The same statistics from ``n_frames`` frames of the camera preset ``name`` (protocol="camera"):
    detections per frame and the fraction of detections whose star a catalog of each depth holds (a
    guide catalog to V <= 8 gives each detection's star and magnitude; blends count their brightest
    star; false detections and stars beyond V = 8 are in no catalog)."""
    from mvdt_jax.camera_sim import load_camera_preset

    # every detection (no brightest-K cut), as the census of the real frames counts them
    cam, det, _ = load_camera_preset(name)
    det = dataclasses.replace(det, max_detections=CENSUS_DETECTIONS)
    sky = mj.load_catalog("hipparcos", mag_limit=SKY_MAG)
    guide = mj.load_catalog("hipparcos", mag_limit=max(DEPTHS))
    db = load_or_build_database(guide, float(cam.fov_deg), cache_dir=None)
    maps = mj.simulate(db, seed, n_maps=n_frames, protocol="camera", camera=cam, detector=det, sky=sky,
                       n_max=CENSUS_DETECTIONS)
    valid, truth = np.asarray(maps.valid), np.asarray(maps.truth)
    kind = np.asarray(maps.info["kind"])
    mag = np.full(truth.shape, np.inf)
    has = valid & (truth >= 0)
    mag[has] = guide.magnitudes[guide.index_of(truth[has])]
    n_det = valid.sum(axis=1)
    return {
        "camera": name, "n_frames": n_frames, "detections_per_frame": n_det.tolist(),
        "fraction_in_catalog": {f"{d:g}": float(np.sum(valid & (mag <= d)) / valid.sum()) for d in DEPTHS},
        "fraction_false": float(np.sum(valid & (kind == 3)) / valid.sum()),
        "detect_mag50": det.detect_mag50, "detect_width_mag": det.detect_width_mag,
        "centroid_noise_px": det.centroid_noise_px, "centroid_ref_mag": det.centroid_ref_mag,
    }


def solve_rate_simulated(name: str, n_frames: int = 200, seed: int = 1) -> dict:
    """Frames of the preset (its brightest ``max_detections`` kept, as the CLI keeps them) solved exactly as
    the real ones (:class:`mvdt_jax.Solver`, automatic depth), the optical centre at the
    simulator's (W/2, H/2): the fraction identified and the wrong labels, beside the real frames'."""
    from mvdt_jax.camera_sim import load_camera_preset
    from mvdt_jax.metrics import wilson_interval

    cam, det, _ = load_camera_preset(name)
    sky = mj.load_catalog("hipparcos", mag_limit=SKY_MAG)
    guide = mj.load_catalog("hipparcos", mag_limit=max(DEPTHS))
    db = load_or_build_database(guide, float(cam.fov_deg), cache_dir=None)
    maps = mj.simulate(db, seed, n_maps=n_frames, protocol="camera", camera=cam, detector=det, sky=sky)
    valid, xy = np.asarray(maps.valid), np.asarray(maps.xy, np.float64)
    frames = [Frame(np.arange(int(v.sum())).astype(str), p[v]) for p, v in zip(xy, valid, strict=True)]
    sols = Solver(maps.camera, catalog="hipparcos").solve_many(frames)  # optical axis (W/2, H/2)
    depth = sols[0].summary["mag_limit"]
    cat = mj.load_catalog("hipparcos", mag_limit=depth)
    truth, kind = np.asarray(maps.truth), np.asarray(maps.info["kind"])
    ok = wrong = wrong_blend = labelled = 0
    for sol, t, v, k in zip(sols, truth, valid, kind, strict=True):
        tt = t[v]
        # truth against the guide catalog at the solution's depth: stars beyond it are truth -1
        in_depth = (tt >= 0) & (cat.index_of(np.maximum(tt, 0)) >= 0)
        tt = np.where(in_depth, tt, -1)
        ok += bool(sol.summary["identified"])
        lab = sol.labels >= 0
        labelled += int(lab.sum())
        bad = lab & (sol.labels != tt)
        wrong += int(bad.sum())
        wrong_blend += int(np.sum(bad & (k[v] == 4)))  # a blend labelled with another of its stars
    lo, hi = wilson_interval(ok, n_frames)
    return {"camera": name, "n_frames": n_frames, "mag_limit": depth, "identified": ok,
            "identified_rate": ok / n_frames, "identified_lo": float(lo), "identified_hi": float(hi),
            "labelled": labelled, "wrong_labels": wrong, "wrong_labels_on_blends": wrong_blend}


def write_table(out: Path, cams: list, env: dict, sims: list | None = None,
                rates: list | None = None) -> None:
    lines = ["# Camera calibration: what the development frames show", "",
             "Regenerate: `python experiments/camera_calibration.py`. Frames of "
             "`../shared/data/real_frames`, solved as in `experiments/real_frames.py`; Hipparcos to V <= "
             f"{SKY_MAG:g} projected through each fitted camera; a star is detected when a centroid lies "
             f"within {MATCH_PX:g} px. Commit {env.get('git_commit', '?')}.", "",
             "| camera | frames solved | detections / frame | in catalog at V <= "
             + " / ".join(f"{d:g}" for d in DEPTHS)
             + " | near no Hipparcos star | detection m50, width (V) | centroid RMS (px) |",
             "|---|---|---|---|---|---|---|"]
    for c in cams:
        fr = " / ".join(f"{100 * c['fraction_in_catalog'][f'{d:g}']:.0f} %" for d in DEPTHS)
        lines.append(f"| {c['camera']} | {c['n_solved']} of {c['n_frames']} | "
                     f"{min(c['detections_per_frame'])}–{max(c['detections_per_frame'])} | {fr} | "
                     f"{100 * c['fraction_near_no_hipparcos_star']:.0f} % | {c['detect_mag50']:.2f}, "
                     f"{c['detect_width_mag']:.2f} | {c['centroid_rms_px']:.3f} |")
    if sims:
        lines += ["", "Simulated beside measured (`protocol=camera`, the presets of `mvdt_jax/data/camera/`, "
                  f"{sims[0]['n_frames']} frames each, every detection kept; detections per frame as "
                  "median (5th–95th percentile)):", "",
                  "| camera | | detections / frame | in catalog at V <= "
                  + " / ".join(f"{d:g}" for d in DEPTHS) + " | false / near no star |",
                  "|---|---|---|---|---|"]
        by_name = {c["camera"]: c for c in cams}
        for sm in sims:
            for who, c, false in (("real", by_name.get(sm["camera"]), "fraction_near_no_hipparcos_star"),
                                  ("simulated", sm, "fraction_false")):
                if c is None:
                    continue
                d = np.asarray(c["detections_per_frame"])
                lo, med, hi = np.percentile(d, [5, 50, 95])
                fr = " / ".join(f"{100 * c['fraction_in_catalog'][f'{x:g}']:.0f} %" for x in DEPTHS)
                lines.append(f"| {sm['camera']} | {who} | {med:.0f} ({lo:.0f}–{hi:.0f}) | {fr} | "
                             f"{100 * c[false]:.0f} % |")
    if rates:
        from mvdt_jax.metrics import wilson_interval

        lines += ["", "Solve rate, real beside simulated (the simulated frames solved exactly as the real "
                  "ones: `mvdt_jax.Solver`, automatic depth; 95 % Wilson intervals):", "",
                  "| camera | real frames identified | simulated frames identified | simulated labels "
                  "wrong |",
                  "|---|---|---|---|"]
        by_name = {c["camera"]: c for c in cams}
        for r in rates:
            c = by_name[r["camera"]]
            lo, hi = wilson_interval(c["n_solved"], c["n_frames"])
            lines.append(f"| {r['camera']} | {c['n_solved']} of {c['n_frames']} [{100 * lo:.0f}, "
                         f"{100 * hi:.0f}] % | "
                         f"{r['identified']} of {r['n_frames']} [{100 * r['identified_lo']:.0f}, "
                         f"{100 * r['identified_hi']:.0f}] % (V ≤ {r['mag_limit']:g}) | "
                         f"{r['wrong_labels']} of {r['labelled']} ({r['wrong_labels_on_blends']} on merged "
                         "blends) |")
    out.with_suffix(".md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    out.with_suffix(".json").write_text(json.dumps({"environment": env, "cameras": cams, "simulated": sims,
                                                    "solve_rates": rates},
                                                   indent=1) + "\n", encoding="utf-8")


def main() -> list:
    from omegaconf import OmegaConf

    cfg = OmegaConf.to_container(OmegaConf.load(ROOT / "conf" / "camera_calibration.yaml"), resolve=False)
    data_dir = ROOT.parent / "shared" / "data" / "real_frames"
    if not data_dir.is_dir():
        print(f"error: no real frames at {data_dir}", file=sys.stderr)
        sys.exit(2)
    cams = [measure_camera(n, s, data_dir) for n, s in cfg["cameras"].items()]
    sims = [simulate_preset(n) for n in cfg["cameras"]]
    rates = [solve_rate_simulated(n) for n in cfg["cameras"]]
    out = ROOT / "results" / "tables" / "camera_calibration"
    write_table(out, cams, environment(), sims, rates)
    print(f"wrote {out.with_suffix('.md')}")
    for c in cams:
        print(c["camera"], {k: c[k] for k in ("detect_mag50", "detect_width_mag", "centroid_rms_px",
                                            "fraction_in_catalog", "fraction_near_no_hipparcos_star")})
    return cams


if __name__ == "__main__":
    main()
