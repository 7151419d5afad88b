"""Real star maps: identify the eight contest maps in both modes and check each one independently.

    python experiments/real_maps.py                                   # all eight -> results/real/
    python experiments/real_maps.py maps=[xingtu01,xingtu03] out_dir=/tmp/real peer=none

The contest maps (``xingtu01..08``, centroids only, no magnitudes, no answer key; FOV and frame size as
the data set declares them: 12 deg / 512 px for 01-06, 20 deg / 1024 px for 07-08; y grows downwards;
docs/ALGORITHM.md §2) go through the same
code as ``python -m mvdt_jax identify`` (:class:`mvdt_jax.Solver`), with the parity, frame
and optical centre the data set declares (:mod:`mvdt_jax.contest`: a mirrored data set,
docs/ALGORITHM.md §3.1).
With no answer key, every map is checked on its own evidence:

- **residuals**: the identified catalog stars, projected through the camera fitted to them (optical
  centre at the frame centre, focal length free), must land on the observed centroids; the RMS and the
  largest residual are reported in arcsec and pixels, with the fitted FOV against the nominal one;
- **an independent solver**: tetra3rs (4-star pattern hashing, its own database, built here from the
  Hipparcos-2 catalog rather than the contest list; :mod:`mvdt_jax.peers.tetra3rs_adapter`) solves the
  same centroids; its HIP ids are mapped to contest ids through ``contest_id_to_hip.csv`` and compared
  point by point, and its attitude is compared with ours by the sky direction each gives to every
  centroid and to the frame corners;
- **what the references see**: with the accepted labels, for each observed star whether the three
  nearest catalog stars around it (the paper's view 1) or the next three (view 2) are all in the map --
  a reference whose neighbours fall outside the frame cannot match its guide feature in faithful mode.

Outputs (``out_dir``, written by :mod:`experiments.real_maps_report`): ``summary.md`` / ``summary.csv``
(one row per map), ``summary.json`` (everything, both modes, environment), ``<map>.csv`` (per point: ids
of each mode and of tetra3rs, rays, residuals), ``<map>.png`` (observed map with labels beside the
catalog around the solved boresight, Figs. 10-13).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np

import mvdt_jax
import mvdt_jax as mj
from experiments.real_maps_report import (
    MODES,
    jsonable,
    plot_with_peer,
    summary_row,  # noqa: F401 (part of this module's interface)
    write_map_csv,
    write_summary,
)
from experiments.records import library_source
from mvdt_jax import compile_cache
from mvdt_jax.catalog import contest_data_dir
from mvdt_jax.geometry import radec_to_unit

ROOT = Path(__file__).resolve().parents[1]

log = logging.getLogger("real_maps")

PEERS = ("tetra3rs", "none")


class RealMapsError(ValueError):
    """A configuration error, reported as one line."""


# ----------------------------------------------------------------------------------------------- helpers


def _angle_arcsec(u, v):
    """Angle between unit vectors (rows), arcsec, robust for tiny angles."""
    u, v = np.asarray(u, np.float64), np.asarray(v, np.float64)
    s = np.linalg.norm(np.cross(u, v), axis=-1)
    c = np.sum(u * v, axis=-1)
    return np.degrees(np.arctan2(s, c)) * 3600.0


def _rays(att, xy_px, mirrored):
    """Sky unit vectors of pixel points through a fitted camera (``xy_px`` from the top-left corner)."""
    from mvdt_jax.attitude import pixels_to_rays

    flip = np.array([1.0, -1.0]) if mirrored else np.array([1.0, 1.0])
    return np.asarray(pixels_to_rays(att, np.asarray(xy_px * flip, np.float32)), np.float64)


def _reproject_px(att, cat, labels, xy_px, mirrored):
    """Pixel distance between each labelled point and its catalog star projected through ``att``."""
    from mvdt_jax.attitude import project_catalog

    d = np.full(len(labels), np.nan)
    use = labels >= 0
    if att is None or not use.any():
        return d
    idx = cat.index_of(labels[use])
    pxy, front = (
        np.asarray(a, np.float64) for a in project_catalog(att, np.asarray(cat.unit_vectors[idx], np.float32))
    )
    if mirrored:
        pxy = pxy * np.array([1.0, -1.0])
    d[use] = np.where(front, np.linalg.norm(pxy - xy_px[use], axis=1), np.inf)
    return d


def _field_census(att, cat, width_px, mirrored):
    """Catalog stars whose projection through ``att`` lies inside the frame (ids)."""
    from mvdt_jax.attitude import project_catalog

    pxy, front = (np.asarray(a) for a in project_catalog(att, np.asarray(cat.unit_vectors, np.float32)))
    if mirrored:
        pxy = pxy * np.array([1.0, -1.0])
    inside = front & np.all((pxy >= 0) & (pxy <= width_px), axis=1)
    return np.asarray(cat.ids)[inside]


def _views_intact(cat, labels, fov_deg, in_frame=None):
    """Per labelled point: is view 1 (its 3 nearest catalog stars within r_max) / view 2 (the 2nd-4th)
    fully present among the map's labels? Returns ``(view1 [N] bool, view2 [N] bool, missing [N] int,
    missing_outside int, missing_inside int)``: ``missing`` counts the 3 nearest catalog neighbours
    absent from the map (-1 for unlabelled points); with ``in_frame`` (catalog ids inside the frame) the
    absent ones are split, summed over the points, into outside the frame / inside but not observed."""
    present = set(int(x) for x in labels[labels >= 0])
    in_frame = None if in_frame is None else set(int(x) for x in in_frame)
    uv = np.asarray(cat.unit_vectors, np.float64)
    r_max = math.radians(fov_deg) / math.sqrt(2.0)
    v1 = np.zeros(len(labels), bool)
    v2 = np.zeros(len(labels), bool)
    missing = np.full(len(labels), -1)
    n_out = n_in = 0
    for i, lab in enumerate(labels):
        if lab < 0:
            continue
        k = int(cat.index_of(np.array([lab]))[0])
        ang = np.arccos(np.clip(uv @ uv[k], -1.0, 1.0))
        order = np.argsort(ang)
        order = order[(order != k) & (ang[order] <= r_max)][:4]
        nb = [int(cat.ids[j]) for j in order]
        v1[i] = len(nb) >= 3 and all(s in present for s in nb[:3])
        v2[i] = len(nb) >= 4 and all(s in present for s in nb[1:4])
        gone = [s for s in nb[:3] if s not in present]
        missing[i] = len(gone)
        if in_frame is not None:
            n_in += sum(s in in_frame for s in gone)
            n_out += sum(s not in in_frame for s in gone)
    return v1, v2, missing, n_out, n_in


def _best_reference_rank(cat, labels, xy_px):
    """How deep into the catalog neighbour lists the best reference's observed neighbours lie.

    For each labelled point: the catalog ranks (1 = nearest catalog star) of the stars at its three
    nearest observed points (an unlabelled -- false -- point has no rank: 99). MVDT-SI's view 1 needs
    ranks (1, 2, 3), view 2 (2, 3, 4). Returns ``(max rank of the best point, its ranks, its point index)``
    or ``None`` when fewer than 4 points are labelled."""
    lab_idx = np.flatnonzero(labels >= 0)
    if len(lab_idx) < 4:
        return None
    uv = np.asarray(cat.unit_vectors, np.float64)
    best = None
    for i in lab_idx:
        k = int(cat.index_of(np.array([labels[i]]))[0])
        order = np.argsort(-(uv @ uv[k]))
        order = order[order != k][:98]
        rank = {int(cat.ids[j]): n + 1 for n, j in enumerate(order)}
        others = np.array([j for j in range(len(labels)) if j != i])
        nn = others[np.argsort(np.linalg.norm(xy_px[others] - xy_px[i], axis=1))[:3]]
        rk = [rank.get(int(labels[j]), 99) if labels[j] >= 0 else 99 for j in nn]
        cand = (max(rk), rk, int(i))
        if best is None or cand[0] < best[0]:
            best = cand
    return best


def load_hip_map(path=None) -> dict[int, int]:
    """HIP -> contest id, for the contest stars with a Hipparcos-2 counterpart within 1 arcsec."""

    path = Path(path) if path else contest_data_dir() / "contest_id_to_hip.csv"
    out = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            vals = list(row.values())
            cid, hip, sep = int(vals[0]), int(vals[1]), float(vals[2])
            if sep <= 1.0:
                out[hip] = cid
    return out


# ----------------------------------------------------------------------------------------------- tetra3rs


def tetra3rs_solve(tdb, xy_px, width_px, attempts, hip_to_contest=None, census_cat=None):
    """Solve one centroid list with tetra3rs (:func:`mvdt_jax.peers.tetra3rs_adapter.solve_frame`; in
    file order: the maps carry no brightness).

    ``attempts``: keyword sets for ``solve_from_centroids``, tried in turn until one solves (the first
    is tetra3rs's defaults, later ones relax its tolerances). Returns a dict with ``status``, the
    ``attempt`` that solved (index and keywords), per point ``ids`` (the peer catalog's ids, -1 none)
    and ``contest_ids`` (mapped; -2 for a HIP star with no contest counterpart), the attitude, the
    ``pixel_to_world`` rays of the centroids and frame corners, and, with ``census_cat``, the stars of
    that catalog its attitude puts inside the frame (``census_in_frame`` ids)."""

    # a mirrored map goes over as it is (parity "physical": tetra3rs solves mirror images too, with
    # parity_flip set), so that the committed comparison stays the same
    peer = mj.identifier("tetra3rs", attempts=attempts)
    xy_px = np.asarray(xy_px, np.float64)
    sol = mj.solve(peer, tdb, xy_px[None], np.ones((1, len(xy_px)), bool),
                   camera=mj.Camera(width_px=int(width_px)))
    fr = sol.detail.frames[0]
    ids = fr.labels
    contest_ids = ids.copy()
    if hip_to_contest is not None:
        contest_ids[ids >= 0] = [hip_to_contest.get(int(h), -2) for h in ids[ids >= 0]]
    out = {
        "status": fr.status,
        "attempt": fr.attempt,
        "attempt_kwargs": fr.attempt_kwargs,
        "solve_ms": fr.solve_ms,
        "ids": ids,
        "contest_ids": contest_ids,
        "solved": fr.solved,
        "wall_s": fr.wall_s,
    }
    if not fr.solved:
        return out
    r = fr.solution
    c = width_px / 2.0
    corners = np.array([[0, 0], [width_px, 0], [0, width_px], [width_px, width_px], [c, c]], np.float64)
    ra, dec = fr.pixel_to_world(np.concatenate([xy_px, corners]))
    out.update(
        ra_deg=float(r.ra_deg),
        dec_deg=float(r.dec_deg),
        roll_deg=float(r.roll_deg),
        fov_deg=float(r.fov_deg),
        rmse_arcsec=float(r.rmse_arcsec),
        num_matches=int(r.num_matches),
        probability=float(r.probability),
        parity_flip=bool(r.parity_flip),
        rays=radec_to_unit(ra, dec),
        corners_px=corners,
    )
    if census_cat is not None:
        cxy = fr.world_to_pixel(census_cat.ra_deg, census_cat.dec_deg)
        inside = np.all(np.isfinite(cxy), axis=1) & np.all((cxy >= 0) & (cxy <= width_px), axis=1)
        out["census_in_frame"] = np.asarray(census_cat.ids)[inside]
        out["census_xy"] = cxy[inside]
        out["census_mag"] = np.asarray(census_cat.magnitudes)[inside]
    return out


# ----------------------------------------------------------------------------------------------- one map



def _solve_map(point_ids, xy, path, fov: float, width: int, centre, lam, mode: str, cfg, overrides=None):
    """One contest map through the frame pipeline as ``python -m mvdt_jax identify`` solves it (the data
    set's parity, its frame and optical centre, or a fitted centre), with identifier ``overrides``."""
    from mvdt_jax.contest import PARITY
    from mvdt_jax.frames import frame_identifier

    cam = mj.Camera(width_px=width, height_px=width, fov_deg=fov, centre_px=centre, parity=PARITY,
                    fit_centre=bool(cfg["fit_centre"]))
    ident = frame_identifier(cam, mode, lam)
    if overrides:
        ident = ident.with_options(**overrides)
    solver = mj.Solver(cam, identifier=ident, catalog=cfg["catalog"], seed=int(cfg["seed"]))
    return solver.solve(mj.Frame(np.asarray(point_ids), np.asarray(xy, np.float64), None, str(path)))

def solve_map(name, path, frame, cfg, tdb=None, hip_to_contest=None) -> dict:
    """Identify one map in every mode, check it, and return its record (NumPy arrays under ``_arrays``)."""
    from mvdt_jax.contest import PARITY
    from mvdt_jax.io import read_centroids

    point_ids, xy = read_centroids(path)
    fov, width = float(frame["fov"]), int(frame["width_px"])
    mirrored = PARITY == "mirrored"
    centre = None if cfg["fit_centre"] else (width / 2.0, width / 2.0)
    lam = cfg["lambda"]
    rec = {
        "map": name,
        "file": str(path),
        "fov_deg": fov,
        "width_px": width,
        "n_points": len(point_ids),
        "points_outside_frame": int(np.sum(np.any((xy < 0) | (xy > width), axis=1))),
        "modes": {},
    }
    arrays = {"point_ids": point_ids, "xy": xy}
    sols = {}
    for mode in cfg["modes"]:
        times = []
        for _ in range(max(1, int(cfg["repeats"]))):
            t0 = time.perf_counter()
            sol = _solve_map(point_ids, xy, path, fov, width, centre, lam, mode, cfg)
            times.append(time.perf_counter() - t0)
        sols[mode] = sol
        s = dict(sol.summary)
        res = sol.result
        s["time_first_s"] = round(times[0], 3)
        s["time_s"] = round(times[-1], 4)
        s["r_winning_hypothesis"] = int(np.asarray(res.n_matched))
        s["score"] = float(np.asarray(res.score))
        ri = int(np.asarray(res.ref_index))
        s["winning_reference"] = {
            "point_id": str(point_ids[ri]) if 0 <= ri < len(point_ids) else None,
            "view": int(np.asarray(res.ref_view)),
            "star_id": int(np.asarray(res.ref_star)),
        }
        s["identify_identified_flag"] = bool(np.asarray(res.identified))
        labels = sol.labels
        rp = _reproject_px(sol.att, sol.cat, labels, xy, mirrored)
        lab = labels >= 0
        s["max_residual_arcsec"] = float(np.nanmax(sol.residual_arcsec)) if lab.any() else None
        s["max_reprojection_px"] = float(np.nanmax(rp)) if lab.any() else None
        s["rms_reprojection_px"] = float(np.sqrt(np.nanmean(rp[lab] ** 2))) if lab.any() else None
        if sol.att is not None:
            in_field = _field_census(sol.att, sol.cat, width, mirrored)
            s["catalog_stars_in_frame"] = int(len(in_field))
            s["catalog_stars_in_frame_observed"] = len(set(in_field.tolist()) & set(labels[lab].tolist()))
        rec["modes"][mode] = s
        arrays[mode] = {
            "labels": labels,
            "ra": sol.ra_deg,
            "dec": sol.dec_deg,
            "resid": sol.residual_arcsec,
            "reproj_px": rp,
        }

    primary = cfg["modes"][0]
    psol = sols[primary]

    # a map the improved mode rejects: re-run it with the diagnostic overrides (e.g. a looser RMS test)
    diag = cfg.get("diagnose_overrides") or {}
    if diag and "improved" in sols and not sols["improved"].summary["identified"]:
        dsol = _solve_map(point_ids, xy, path, fov, width, centre, lam, "improved", cfg, overrides=dict(diag))
        d = {
            "overrides": dict(diag),
            "message": dsol.summary["message"],
            "identified": dsol.summary["identified"],
            "n_identified": dsol.summary["n_identified"],
            "attitude": dsol.summary["attitude"],
            "labels": dsol.labels,
        }
        rec["diagnose"] = d

    # independent solver
    peer = None
    if tdb is not None:
        attempts = [{k: float(v) for k, v in dict(kw).items()} for kw in cfg["peer_attempts"]]
        peer = tetra3rs_solve(tdb, xy, width, attempts, hip_to_contest, census_cat=psol.cat)
        pr = {
            k: v
            for k, v in peer.items()
            if k
            not in ("ids", "contest_ids", "rays", "corners_px", "census_in_frame", "census_xy", "census_mag")
        }
        pr["n_matched"] = int(np.sum(peer["ids"] >= 0))
        pr["n_not_in_contest_catalog"] = int(np.sum(peer["contest_ids"] == -2))
        if "census_in_frame" in peer:
            inf = set(peer["census_in_frame"].tolist())
            pr["contest_stars_in_frame"] = len(inf)
            pr["contest_stars_in_frame_observed"] = len(inf & set(peer["contest_ids"].tolist()))
        for mode, sol in sols.items():
            a, b = sol.labels, peer["contest_ids"]
            both = (a >= 0) & (b != -1)
            agree = {
                "both_labelled": int(both.sum()),
                "same_id": int(np.sum(both & (a == b))),
                "different_id": int(np.sum(both & (a != b))),
                "only_mvdt": int(np.sum((a >= 0) & (b == -1))),
                "only_peer": int(np.sum((a < 0) & (b != -1))),
            }
            if peer["solved"] and sol.att is not None:
                ours = _rays(sol.att, np.concatenate([xy, peer["corners_px"]]), mirrored)
                sep = _angle_arcsec(ours, peer["rays"])
                agree["ray_sep_max_arcsec_centroids"] = float(np.max(sep[: len(xy)]))
                agree["ray_sep_max_arcsec_corners"] = float(np.max(sep[len(xy) : -1]))
                agree["boresight_sep_arcsec"] = float(
                    _angle_arcsec(
                        radec_to_unit(sol.summary["attitude"]["ra_deg"], sol.summary["attitude"]["dec_deg"]),
                        radec_to_unit(peer["ra_deg"], peer["dec_deg"]),
                    )
                )
                agree["fov_diff_deg"] = float(sol.summary["attitude"]["fitted_fov_deg"] - peer["fov_deg"])
            pr[f"agreement_{mode}"] = agree
        if "diagnose" in rec:
            a, b = rec["diagnose"]["labels"], peer["contest_ids"]
            both = (a >= 0) & (b != -1)
            rec["diagnose"]["agreement"] = {
                "both_labelled": int(both.sum()),
                "same_id": int(np.sum(both & (a == b))),
                "different_id": int(np.sum(both & (a != b))),
            }
        rec["peer"] = pr
        arrays["peer"] = peer

    # what the references see, under the accepted labels (primary mode, else the peer's)
    labels_ref = psol.labels
    source = primary
    if not (labels_ref >= 0).any() and peer is not None and peer["solved"]:
        labels_ref, source = np.where(peer["contest_ids"] >= 0, peer["contest_ids"], -1), "tetra3rs"
    if (labels_ref >= 0).any():
        if psol.att is not None:
            in_frame = _field_census(psol.att, psol.cat, width, mirrored)
        elif peer is not None and "census_in_frame" in peer:
            in_frame = peer["census_in_frame"]
        else:
            in_frame = None
        v1, v2, outside, n_out, n_in = _views_intact(psol.cat, labels_ref, fov, in_frame)
        rec["references"] = {
            "labels_from": source,
            "labelled": int(np.sum(labels_ref >= 0)),
            "view1_intact": int(v1.sum()),
            "view2_intact": int(v2.sum()),
            "view1_or_view2_intact": int(np.sum(v1 | v2)),
            "missing_of_3_nearest_hist": {str(k): int(np.sum(outside == k)) for k in range(4)},
            "missing_neighbours_outside_frame": int(n_out) if in_frame is not None else None,
            "missing_neighbours_in_frame_unobserved": int(n_in) if in_frame is not None else None,
        }
        arrays["views"] = (v1, v2)
        best = _best_reference_rank(psol.cat, labels_ref, xy)
        if best is not None:
            rec["references"]["best_reference"] = {
                "point_id": str(point_ids[best[2]]),
                "max_rank": best[0],
                "ranks": best[1],
            }
    rec["_arrays"] = arrays
    rec["_primary_solution"] = psol
    return rec


# ----------------------------------------------------------------------------------------------- run


def check_config(cfg: dict) -> dict:
    cfg = dict(cfg)
    frames = dict(cfg["frames"])
    maps = cfg["maps"]
    if maps == "all":
        maps = list(frames)
    if isinstance(maps, str):
        maps = [maps]
    maps = list(maps)
    unknown = [m for m in maps if m not in frames]
    if unknown:
        raise RealMapsError(f"invalid maps={unknown}: allowed values are all or names from {list(frames)}")
    modes = list(cfg["modes"])
    if not modes or any(m not in MODES for m in modes):
        raise RealMapsError(f"invalid modes={modes}: allowed values are lists from {list(MODES)}")
    if cfg["peer"] not in PEERS:
        raise RealMapsError(f"invalid peer={cfg['peer']!r}: allowed values are {list(PEERS)}")
    lam = cfg["lambda"]
    if lam in ("N", None):
        lam = None
    elif not (isinstance(lam, int) and lam >= 1):
        raise RealMapsError(f"invalid lambda={lam!r}: allowed values are N or an integer >= 1")

    try:
        cache = compile_cache.resolve(cfg.get("compilation_cache", "auto"))
    except ValueError as exc:
        raise RealMapsError(f"invalid {exc}") from exc
    cfg.update(maps=maps, modes=modes, frames=frames, compilation_cache=cache, **{"lambda": lam})
    return cfg


def run_real_maps(cfg: dict) -> list[dict]:
    """Pure entry point (``cfg`` a plain dict as in ``conf/real_maps.yaml``); returns the map records."""
    from experiments.records import environment

    cfg = check_config(cfg)
    out_dir = Path(cfg["out_dir"])
    if not out_dir.is_absolute():
        out_dir = ROOT / out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    maps_dir = Path(cfg["maps_dir"]) if cfg.get("maps_dir") else contest_data_dir() / "star_maps"
    modes = cfg["modes"]

    compile_cache.enable(cfg["compilation_cache"])  # a re-run loads the compiled kernels

    peer_dbs, hip_map = {}, None
    env = {**environment(), **library_source(mvdt_jax)}
    if cfg["peer"] == "tetra3rs":
        import tetra3rs

        from mvdt_jax.peers.tetra3rs_adapter import Tetra3rsDatabase

        env["tetra3rs_version"] = getattr(tetra3rs, "__version__", "")
        pcat = mj.load_catalog(cfg["peer_catalog"])
        hip_map = load_hip_map() if cfg["peer_catalog"] == "hipparcos" else None
        for fov in sorted({float(cfg["frames"][m]["fov"]) for m in cfg["maps"]}):
            peer_dbs[fov] = Tetra3rsDatabase(pcat, fov)
            log.info(
                "tetra3rs database %s, %g deg: %.1f MB (%.1f s)",
                cfg["peer_catalog"],
                fov,
                peer_dbs[fov].nbytes() / 1e6,
                peer_dbs[fov].build_s,
            )

    recs = []
    for name in cfg["maps"]:
        frame = cfg["frames"][name]
        path = maps_dir / f"{name}.csv"
        t0 = time.perf_counter()
        rec = solve_map(name, path, frame, cfg, peer_dbs.get(float(frame["fov"])), hip_map)
        s0 = rec["modes"][modes[0]]
        log.info(
            "%s: %d points, %s %s (%.1f s)",
            name,
            rec["n_points"],
            modes[0],
            s0["message"],
            time.perf_counter() - t0,
        )
        write_map_csv(out_dir / f"{name}.csv", rec, modes)
        if cfg["figures"]:
            sol = rec["_primary_solution"]
            a = rec["_arrays"]
            peer = a.get("peer")
            if sol.att is None and peer is not None and peer.get("solved"):
                plot_with_peer(out_dir / f"{name}.png", rec, modes[0])
            else:
                from mvdt_jax.plot import plot_identification

                plot_identification(out_dir / f"{name}.png", a["point_ids"], a["xy"], sol.labels, sol.summary,
                                    sol.att, sol.cat)
        recs.append(rec)

    write_summary(out_dir, recs, modes, cfg, env)
    doc = {
        "experiment": "real_maps",
        "config": jsonable({k: v for k, v in cfg.items() if k != "compilation_cache"}),
        "environment": env,
        "maps": [jsonable(r) for r in recs],
    }
    (out_dir / "summary.json").write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    return recs


def _main():
    import hydra
    from omegaconf import OmegaConf

    @hydra.main(version_base=None, config_path=str(ROOT / "conf"), config_name="real_maps")
    def main(cfg):
        try:
            run_real_maps(OmegaConf.to_container(cfg, resolve=True))
        except RealMapsError as exc:
            print(f"error: {exc}", file=sys.stderr)
            sys.exit(2)

    main()


if __name__ == "__main__":
    _main()
