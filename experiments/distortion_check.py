"""Radial distortion on real frames: astrometry.net's matched pairs fitted by the pinhole camera and by the
distorted one, and both compared with astrometry.net's own TAN-SIP solution. Writes
``results/real_frames/distortion_check.md``.

    python experiments/distortion_check.py [--frames skysolve cedar_solve openstartracker]

Per frame (``../shared/data/real_frames/<set>/<stem>.wcs`` and ``.corr``): the ``.corr`` pairs (field x/y,
FITS 1-based, minus 1 -> index RA/Dec) are fitted, every pair with weight 1, by

- ``pin``: the pinhole (:func:`mvdt_jax.attitude.fit_attitude`), centre fixed at the frame centre;
- ``pin+c``: the pinhole with the centre fitted;
- ``k1``, ``k1k2``: :func:`mvdt_jax.distortion.fit_attitude_distorted` with 1 or 2 terms, centre fixed;
- ``k1+c``: one term with the centre fitted.

Columns: RMS of the pair residuals (px, angle x focal), the largest residual of the pairs at
``rho >= 0.7`` half-widths from the frame centre ("edge"; ``a.net``: the same for astrometry.net's own
TAN-SIP solution, through astropy's ``all_world2pix``), the terms fitted (``n_terms``: the guard may
refuse them) and ``k1``/``k2``; then each camera against astrometry.net's TAN-SIP solution on a
33 x 25 pixel grid over the frame (each grid pixel's sky direction by ``all_pix2world`` against our ray,
px), inside the convex hull of the pairs (where the pairs constrain both) and over the whole frame
(where both extrapolate from 10-85 stars). astrometry.net's solutions here are order-2 SIP
polynomials about a ``CRPIX`` away from the frame centre, not radial models: the table also gives how
far its mapping is from the best pinhole and the best radial model fitted to it.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
FRAMES = ROOT.parent / "shared" / "data" / "real_frames"
SETS = ("skysolve", "cedar_solve", "openstartracker")
EDGE_RHO = 0.7
GRID = (33, 25)
CAPACITY = 128  # pairs per frame (the most in these .corr files: 85)
FITS_ = ("pin", "pin+c", "k1", "k1k2", "k1+c")


def _px(att, resid_arcsec):
    return np.asarray(resid_arcsec, np.float64) / float(att.plate_scale_arcsec)


def check_frame(wcs_path: Path) -> dict:
    from astropy.wcs import WCS, FITSFixedWarning
    from scipy.spatial import Delaunay

    from mvdt_jax.attitude import fit_attitude, pixels_to_rays
    from mvdt_jax.distortion import fit_attitude_distorted
    from mvdt_jax.geometry import radec_to_unit
    from mvdt_jax.wcs import project_radec, read_astrometry_net

    sol = read_astrometry_net(wcs_path, wcs_path.with_suffix(".corr"))
    wpx, hpx = sol.width_px, sol.height_px
    flip = np.array([1.0, float(sol.camera.parity)])  # a mirrored solution: fit (x, -y)
    n = len(sol.field_xy_px)
    if n > CAPACITY:
        raise ValueError(f"{wcs_path}: {n} pairs, more than the capacity {CAPACITY}")
    # padded to one capacity (weight 0 rows): one compilation per fit for every frame
    xy = np.zeros((CAPACITY, 2))
    xy[:n] = sol.field_xy_px * flip
    v = np.zeros((CAPACITY, 3))
    v[:n] = radec_to_unit(sol.index_radec_deg[:, 0], sol.index_radec_deg[:, 1])
    w = (np.arange(CAPACITY) < n).astype(float)
    centre = np.array([(wpx - 1) / 2, (hpx - 1) / 2]) * flip
    rho = np.hypot(*((sol.field_xy_px - np.array([(wpx - 1) / 2, (hpx - 1) / 2])).T)) / (wpx / 2)
    edge = rho >= EDGE_RHO  # [n]
    fits = {
        "pin": fit_attitude(xy, v, w, width=wpx, centre_xy=centre),
        "pin+c": fit_attitude(xy, v, w, width=wpx, centre_xy=centre, fit_centre=True),
        "k1": fit_attitude_distorted(xy, v, w, wpx, centre, height=hpx, terms=1),
        "k1k2": fit_attitude_distorted(xy, v, w, wpx, centre, height=hpx, terms=2),
        "k1+c": fit_attitude_distorted(xy, v, w, wpx, centre, height=hpx, terms=1, fit_centre=True),
    }
    # astrometry.net's TAN-SIP mapping on a grid over the frame; "hull": the grid points inside the
    # convex hull of the pairs, where the pairs constrain both solutions (outside, each extrapolates)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FITSFixedWarning)
        anet = WCS(sol.header)
    gx, gy = np.meshgrid(np.linspace(0, wpx - 1, GRID[0]), np.linspace(0, hpx - 1, GRID[1]))
    grid = np.stack([gx.ravel(), gy.ravel()], -1)
    border = (gx.ravel() == 0) | (gx.ravel() == wpx - 1) | (gy.ravel() == 0) | (gy.ravel() == hpx - 1)
    hull = Delaunay(sol.field_xy_px).find_simplex(grid) >= 0
    sky = anet.all_pix2world(grid, 0)
    v_anet = radec_to_unit(sky[:, 0], sky[:, 1])
    own = project_radec(sol, sol.index_radec_deg[:, 0], sol.index_radec_deg[:, 1]) - sol.field_xy_px
    own = np.hypot(*own.T)  # astrometry.net's own residual of its pairs under its TAN-SIP solution, px
    g_xy, g_w = (grid * flip).astype(np.float32), np.ones(len(grid))
    anet_pin = fit_attitude(g_xy, v_anet, g_w, width=wpx, centre_xy=centre, fit_centre=True)
    anet_rad = fit_attitude_distorted(g_xy, v_anet, g_w, wpx, centre, height=hpx, terms=2, fit_centre=True)

    def against_anet(att):
        rays = np.asarray(pixels_to_rays(att, g_xy), np.float64)
        return np.degrees(np.arctan2(np.linalg.norm(np.cross(rays, v_anet), axis=1),
                                     np.sum(rays * v_anet, 1))) * 3600 / float(att.plate_scale_arcsec)

    def stats(d_px):
        return {"hull_rms_px": float(np.sqrt(np.mean(d_px[hull] ** 2))) if hull.any() else None,
                "grid_rms_px": float(np.sqrt(np.mean(d_px**2))), "border_max_px": float(d_px[border].max())}

    out = {"frame": f"{wcs_path.parent.name}/{wcs_path.stem}", "size": f"{wpx}x{hpx}",
           "fov": float(sol.camera.fov_deg), "n": n, "n_edge": int(edge.sum()),
           "hull_points": int(hull.sum()),
           "anet_rms_px": float(np.sqrt(np.mean(own**2))),
           "anet_edge_max_px": float(own[edge].max()) if edge.any() else None,
           "anet_vs_pinhole": stats(against_anet(anet_pin)), "anet_vs_radial": stats(against_anet(anet_rad)),
           "anet_radial_k": (float(anet_rad.k1), float(anet_rad.k2)), "fits": {}}
    for name, att in fits.items():
        r = _px(att, att.residual_arcsec)[:n]
        out["fits"][name] = {
            "rms_px": float(np.sqrt(np.mean(r**2))),
            "edge_max_px": float(r[edge].max()) if edge.any() else None,
            "n_terms": int(getattr(att, "n_terms", 0)), "k1": float(getattr(att, "k1", 0.0)),
            "k2": float(getattr(att, "k2", 0.0)), "ok": bool(att.ok), "f_px": float(att.focal),
            **stats(against_anet(att)),
        }
    return out


def write(results: list, path: Path, cmd: str) -> None:
    def num(x, fmt="{:.2f}"):
        return "—" if x is None else fmt.format(x)

    lines = ["# Radial distortion on the real frames: astrometry.net's pairs, pinhole against distorted", "",
             f"Command: `{cmd}`", "", (__doc__ or "").split("\n\n", 2)[2].strip(), "",
             "Pair residuals (px): RMS / largest at the edge; the guard's `n_terms`; the coefficients:", "",
             "| frame | size | FOV | pairs (edge) | a.net | " + " | ".join(FITS_)
             + " | k1 (n_terms) | k1k2: k1, k2 (n_terms) | k1+c: k1 (n_terms) |",
             "|---|---|---|---|---|" + "---|" * len(FITS_) + "---|---|---|"]
    for r in results:
        f = r["fits"]
        cells = [f"{num(f[n]['rms_px'])} / {num(f[n]['edge_max_px'])}" for n in FITS_]
        lines.append(f"| {r['frame']} | {r['size']} | {r['fov']:.1f} | {r['n']} ({r['n_edge']}) | "
                     f"{num(r['anet_rms_px'])} / {num(r['anet_edge_max_px'])} | " + " | ".join(cells)
                     + f" | {f['k1']['k1']:+.4f} ({f['k1']['n_terms']}) | {f['k1k2']['k1']:+.4f}, "
                     f"{f['k1k2']['k2']:+.4f} ({f['k1k2']['n_terms']}) | {f['k1+c']['k1']:+.4f} "
                     f"({f['k1+c']['n_terms']}) |")
    lines += ["", "Against astrometry.net's TAN-SIP solution on the grid (px): RMS inside the pairs' convex "
              "hull / RMS over the frame / largest on the frame's border. `a.net - pinhole`, "
              "`a.net - radial`: "
              "astrometry.net's mapping against the best pinhole and the best k1, k2 model (both with the "
              "centre fitted) fitted to that mapping itself on the grid: how far its solution is from either "
              "model (its k1, k2 in the last column).", "",
              "| frame | hull points | a.net - pinhole | a.net - radial | " + " | ".join(FITS_)
              + " | a.net radial k1, k2 |", "|---|---|---|---|" + "---|" * len(FITS_) + "---|"]

    def three(d):
        return f"{num(d['hull_rms_px'])} / {num(d['grid_rms_px'])} / {num(d['border_max_px'])}"

    for r in results:
        cells = [three(r["fits"][n]) for n in FITS_]
        lines.append(f"| {r['frame']} | {r['hull_points']} | {three(r['anet_vs_pinhole'])} | "
                     f"{three(r['anet_vs_radial'])} | " + " | ".join(cells)
                     + f" | {r['anet_radial_k'][0]:+.4f}, {r['anet_radial_k'][1]:+.4f} |")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    p.add_argument("--frames", nargs="*", default=list(SETS),
                   help="frame sets under ../shared/data/real_frames")
    p.add_argument("--out", type=Path, default=ROOT / "results" / "real_frames" / "distortion_check.md")
    a = p.parse_args(argv)
    results = []
    for s in a.frames:
        for wcs_path in sorted((FRAMES / s).glob("*.wcs")):
            if wcs_path.with_suffix(".corr").exists():
                results.append(check_frame(wcs_path))
                r = results[-1]
                print(r["frame"], {k: (round(v["rms_px"], 2), v["n_terms"], round(v["k1"], 4))
                                   for k, v in r["fits"].items()}, flush=True)
    cmd = "python experiments/distortion_check.py" + ("" if argv is None and len(sys.argv) == 1 else
                                                      " " + " ".join(sys.argv[1:] if argv is None else argv))
    write(results, a.out, cmd)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
