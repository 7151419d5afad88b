"""Command line: ``python -m mvdt_jax demo | identify`` (see docs/CLI.md).

- ``demo``: simulate maps, identify them, print accuracy and time.
- ``identify MAP.csv --fov 12``: identify one centroid list (``point_id,x_px,y_px``), fit the camera to
  the identified stars and report the attitude, the fitted FOV, and per point the catalog id, the J2000
  direction of its observed ray and the residual to its catalog star.

Exit status: 0 on success -- also when the map cannot be identified (all ids -1, and a message); 2 for
a malformed input file, a bad option or an output that cannot be written (one ``error: ...`` line on
stderr, no traceback).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import sys
import time
from typing import NamedTuple

import numpy as np

from . import compile_cache
from .io import CentroidFileError, identification_rows, read_centroids, write_identification_csv

MIN_ATTITUDE_MATCHES = 3  # identified stars needed to fit (and so to check) an attitude
WARN_RMS_PX = 3.0  # residual RMS (in pixels) above which the labels are flagged as doubtful
# Improved mode for one real frame: views that miss up to four of a reference's seven nearest catalog
# neighbours (real frames lose stars inside the field too), searched more widely. Slower per map than
# the simulation default, which does not matter for one file.
SPARSE = {"skip_ranks": 7, "skip_window": 2048, "n_cand": 10}
MAX_RMS_PX = 3.0  # improved mode's residual limit for a centroid file (in pixels at the centre)
WARN_FOV_DEVIATION = 0.05  # |fitted FOV / --fov - 1| above which the labels are flagged as doubtful


class CliError(Exception):
    """A user error: printed as one ``error: ...`` line, exit status 2."""


# --------------------------------------------------------------------------- demo


def _demo(args) -> int:
    import jax

    import mvdt_jax as mj

    cat = mj.load_catalog(args.catalog)
    t0 = time.perf_counter()
    db = mj.build_database(cat, fov_deg=args.fov)
    print(f"database: {db.describe()} built in {time.perf_counter() - t0:.2f} s")
    key_maps, key_refs = jax.random.split(jax.random.PRNGKey(args.seed))
    maps = mj.simulate(db, key_maps, n_maps=args.n_maps, protocol=args.protocol, sigma=args.sigma,
                       phi=args.phi)
    lam = None if args.lam in (None, "N") else int(args.lam)
    t0 = time.perf_counter()
    res = mj.identify(db, maps.xy, maps.valid, lam=lam, key=key_refs, y_down=maps.y_down)
    jax.block_until_ready(res.labels)
    t_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = mj.identify(db, maps.xy, maps.valid, lam=lam, key=key_refs, y_down=maps.y_down)
    jax.block_until_ready(res.labels)
    t_run = time.perf_counter() - t0
    m = mj.evaluate(res.labels, maps.truth, maps.valid)
    print(f"{args.n_maps} {args.protocol} maps, FOV {args.fov} deg, sigma={args.sigma}, phi={args.phi}, "
          f"lambda={args.lam or 'N'}, mode=faithful")
    for name in ("star_accuracy", "map_success", "wrong_id_rate"):
        lo, hi = 100 * m[name + "_lo"], 100 * m[name + "_hi"]
        print(f"  {name:14s} {100 * m[name]:7.2f} %  [{lo:.2f}, {hi:.2f}]")
    print(f"  time/map       {1e3 * t_run / args.n_maps:7.3f} ms (compile + first run {t_first:.1f} s)")
    return 0


# --------------------------------------------------------------------------- identify


@functools.lru_cache(maxsize=4)
def _catalog_and_database(catalog: str, fov_deg: float, skip_ranks: int = 4):
    import mvdt_jax as mj

    cat = mj.load_catalog(catalog)
    return cat, mj.build_database(cat, fov_deg=fov_deg, skip_ranks=skip_ranks)


def _parse_lam(text):
    if text is None or str(text).upper() == "N":
        return None
    try:
        lam = int(text)
    except ValueError:
        raise CliError(f"--lam must be an integer >= 1 or N, got {text!r}") from None
    if lam < 1:
        raise CliError(f"--lam must be an integer >= 1 or N, got {text!r}")
    return lam


def guess_width_px(xy_px) -> int:
    """Default frame width: the power of two nearest (in ratio) to the largest x or y coordinate, for a
    square frame with the origin at a corner (489 -> 512, 513.7 -> 512, 1000 -> 1024; the boundary
    between 512 and 1024 is 724). Pass ``--width-px`` when the frame size is known."""
    m = float(np.max(xy_px))
    if not m >= 1.0:
        raise CliError("cannot guess the frame width from the coordinates (none is >= 1): pass --width-px")
    return int(2 ** round(math.log2(m)))


def _pad(n: int) -> int:
    """Static point capacity for ``n`` points (few distinct shapes -> few compilations)."""
    return max(16, 1 << (n - 1).bit_length())


def _identify_labels(db, xy_px, lam, mode, y_down, seed, centre_px=None, overrides=None):
    """Run :func:`mvdt_jax.identify` on one padded map.

    ``centre_px``: the optical centre in file pixels (``None``: the identifier estimates it);
    ``overrides``: :class:`mvdt_jax.identify.MVDTConfig` fields passed on (experiments only).
    Returns ``(labels [N] int64, result)``."""
    import mvdt_jax as mj

    n = len(xy_px)
    cap = _pad(n)
    xy = np.zeros((cap, 2), np.float32)
    xy[:n] = xy_px
    valid = np.arange(cap) < n
    centre = None if centre_px is None else np.asarray(centre_px, np.float32)
    res = mj.identify(db, xy, valid, lam=lam, mode=mode, key=seed, y_down=y_down, optical_centre=centre,
                      **(overrides or {}))
    labels = np.asarray(res.labels)[:n].astype(np.int64)
    return labels, res


def _solve_attitude(cat, xy_px, labels, width_px, y_down, fit_centre):
    """Fit the camera to the labelled points. Returns ``(attitude of one map, sky rays [N, 3])``."""
    import jax

    from .attitude import fit_attitude, pixels_to_rays

    n = len(xy_px)
    cap = _pad(n)
    flip = np.array([1.0, -1.0]) if y_down else np.array([1.0, 1.0])
    xy = np.zeros((1, cap, 2))
    xy[0, :n] = xy_px * flip
    idx = cat.index_of(np.maximum(labels, 0))
    use = (labels >= 0) & (idx >= 0)
    v = np.zeros((1, cap, 3))
    v[0, :n][use] = cat.unit_vectors[idx[use]]
    w = np.zeros((1, cap))
    w[0, :n] = use
    centre = np.array([width_px / 2.0, width_px / 2.0]) * flip
    att = fit_attitude(xy, v, w, width=float(width_px), centre_xy=centre, fit_centre=fit_centre)
    att = jax.tree_util.tree_map(lambda a: np.asarray(a[0]), att)
    rays = np.asarray(pixels_to_rays(att, np.asarray(xy[0], np.float32)), np.float64)[:n]
    att = att._replace(residual_arcsec=att.residual_arcsec[:n])
    return att, rays


def _finite_or_none(x, digits=None):
    x = float(x)
    if not math.isfinite(x):
        return None
    return round(x, digits) if digits is not None else x


class MapSolution(NamedTuple):
    """One identified (or not) centroid list: ``summary`` (the JSON summary without ``stars``), per point
    ``labels`` (catalog ids, -1 none), ``ra_deg``/``dec_deg`` (observed rays, NaN when not identified),
    ``residual_arcsec`` (NaN on unlabelled points), the fitted attitude ``att`` (``None`` when not
    identified), the catalog ``cat`` and the raw :class:`mvdt_jax.Identification` ``result``."""

    summary: dict
    labels: np.ndarray
    ra_deg: np.ndarray
    dec_deg: np.ndarray
    residual_arcsec: np.ndarray
    att: object
    cat: object
    result: object


def solve_centroids(point_ids, xy_px, *, fov_deg: float, catalog: str = "contest2019", width_px=None,
                    lam=None, mode: str = "improved", y_down: bool = True, seed: int = 0,
                    fit_centre: bool = False, file: str = "", overrides=None) -> MapSolution:
    """Identify one centroid list and fit the camera: what ``identify`` prints, as data.

    ``xy_px [N, 2]``: pixels from the top-left corner; ``width_px``: square frame width (default
    :func:`guess_width_px`); ``lam``: ``None`` (λ = N) or an integer; the optical centre is assumed at
    ``(W/2, W/2)`` unless ``fit_centre``; ``overrides``: identifier config fields (e.g.
    ``{"max_rms_arcsec": 250.0}``), for experiments. Raises :class:`CliError` for a bad option."""
    from .geometry import unit_to_radec

    if mode not in ("improved", "faithful"):
        raise CliError(f"--mode must be improved or faithful, got {mode!r}")
    if not (math.isfinite(fov_deg) and 0 < fov_deg < 90):
        raise CliError(f"--fov must be a field of view in degrees in (0, 90), got {fov_deg}")
    if width_px is not None and width_px < 1:
        raise CliError(f"--width-px must be a positive integer, got {width_px}")
    xy_px = np.asarray(xy_px, np.float64)
    width_px = int(width_px) if width_px is not None else guess_width_px(xy_px)
    n = len(point_ids)
    notes = []
    outside = np.sum(np.any((xy_px < 0) | (xy_px > width_px), axis=1))
    if outside:
        notes.append(f"{outside} point(s) lie outside the assumed {width_px} x {width_px} px frame")

    t0 = time.perf_counter()
    try:
        ranks = SPARSE["skip_ranks"] if mode == "improved" else 4
        cat, db = _catalog_and_database(catalog, float(fov_deg), ranks)
    except ImportError as exc:
        raise CliError(f"catalog {catalog!r} is not available: {exc}") from None
    centre_px = None if fit_centre else (width_px / 2.0, width_px / 2.0)
    ov = dict(overrides or {})
    if mode == "improved":
        # the user gave the FOV: a solution must have its plate scale (max_focal_error), and the
        # residual limit is set in pixels (centroids of real frames are often worse than 0.5 px)
        focal_px = (width_px / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
        ov.setdefault("max_rms_arcsec", MAX_RMS_PX * 3600.0 * math.degrees(math.atan(1.0 / focal_px)))
        ov.setdefault("focal", focal_px)
        for name, value in SPARSE.items():
            if name != "skip_ranks":
                ov.setdefault(name, value)
    labels, res = _identify_labels(db, xy_px, lam, mode, y_down, seed, centre_px, ov)

    n_labelled = int(np.sum(labels >= 0))
    att = None
    ra = np.full(n, np.nan)
    dec = np.full(n, np.nan)
    resid = np.full(n, np.nan)
    if n_labelled >= MIN_ATTITUDE_MATCHES:
        att, rays = _solve_attitude(cat, xy_px, labels, width_px, y_down, fit_centre)
        if bool(att.ok):
            ra, dec = unit_to_radec(rays)
            resid = np.where(labels >= 0, att.residual_arcsec.astype(np.float64), np.nan)
            message = f"identified {n_labelled} of {n} points"
        else:
            message = (f"map not identified: the {n_labelled} matched stars give no usable attitude "
                       "(degenerate geometry)")
            att = None
    elif n_labelled == 0 and mode == "improved":
        message = ("map not identified: no hypothesis passed the improved mode's match-count and "
                   "residual tests")
    else:
        message = (f"map not identified: {n_labelled} star(s) matched, at least {MIN_ATTITUDE_MATCHES} are "
                   "needed to fit and check an attitude")
    if att is None:
        labels = np.full(n, -1, np.int64)
    elapsed = time.perf_counter() - t0

    rms_px = None
    plausible = None
    if att is not None:
        rms_px = float(att.rms_arcsec) / float(att.plate_scale_arcsec)
        fov_dev = float(att.fov_deg) / float(fov_deg) - 1.0
        plausible = rms_px <= WARN_RMS_PX and abs(fov_dev) <= WARN_FOV_DEVIATION
        if rms_px > WARN_RMS_PX:
            notes.append(f"residual RMS {rms_px:.1f} px is large: some labels are probably wrong")
        if abs(fov_dev) > WARN_FOV_DEVIATION:
            notes.append(f"the fitted FOV {float(att.fov_deg):.3f} deg differs from --fov {fov_deg:g} by "
                         f"{100 * fov_dev:+.1f} %: the labels are probably wrong (or --width-px is)")

    summary = {
        "file": str(file),
        "catalog": catalog,
        "fov_deg": float(fov_deg),
        "width_px": width_px,
        "y_down": y_down,
        "mode": mode,
        "lam": "N" if lam is None else lam,
        "n_points": n,
        "n_identified": int(np.sum(labels >= 0)),
        "identified": att is not None,
        "plausible": plausible,
        "message": message,
        "notes": notes,
        "time_s": round(elapsed, 3),
        "reference": None,
        "attitude": None,
    }
    ref_index = int(np.asarray(res.ref_index))
    if att is not None and 0 <= ref_index < n:
        summary["reference"] = {"point_id": str(point_ids[ref_index]),
                                "star_id": int(np.asarray(res.ref_star))}
    if att is not None:
        summary["attitude"] = {
            "ra_deg": _finite_or_none(att.ra_deg, 6),
            "dec_deg": _finite_or_none(att.dec_deg, 6),
            "roll_deg": _finite_or_none(att.roll_deg, 4),
            "quaternion_xyzw": [round(float(q), 8) for q in att.quaternion],
            "fitted_fov_deg": _finite_or_none(att.fov_deg, 5),
            "plate_scale_arcsec_per_px": _finite_or_none(att.plate_scale_arcsec, 4),
            "focal_px": _finite_or_none(att.focal, 3),
            "centre_px": [round(float(att.centre_xy[0]), 3),
                          round(float(att.centre_xy[1]) * (-1.0 if y_down else 1.0), 3)],
            "centre_fitted": bool(fit_centre),
            "rms_arcsec": _finite_or_none(att.rms_arcsec, 3),
            "rms_px": round(rms_px, 4),
            "n_used": int(att.n_used),
        }
    return MapSolution(summary, labels, ra, dec, resid, att, cat, res)


def _identify(args) -> int:
    lam = _parse_lam(args.lam)
    point_ids, xy_px = read_centroids(args.map)
    sol = solve_centroids(point_ids, xy_px, fov_deg=args.fov, catalog=args.catalog, width_px=args.width_px,
                          lam=lam, mode=args.mode, y_down=not args.y_up, seed=args.seed,
                          fit_centre=args.fit_centre, file=str(args.map))
    summary, labels, ra, dec, resid = sol.summary, sol.labels, sol.ra_deg, sol.dec_deg, sol.residual_arcsec
    y_down, width_px = summary["y_down"], summary["width_px"]

    if args.out:
        try:
            write_identification_csv(args.out, point_ids, xy_px, labels, ra, dec, resid)
        except OSError as exc:
            raise CliError(f"cannot write {args.out}: {exc.strerror or exc}") from None
    if args.plot:
        try:
            plot_identification(args.plot, point_ids, xy_px, labels, sol.att, sol.cat, width_px, y_down,
                                summary)
        except OSError as exc:
            raise CliError(f"cannot write {args.plot}: {exc.strerror or exc}") from None

    if args.json:
        rows = identification_rows(point_ids, xy_px, labels, ra, dec, resid)
        stars = [dict(zip(rows[0], r, strict=True)) for r in rows[1:]]
        for s in stars:
            for k in ("x_px", "y_px", "ra_deg", "dec_deg", "residual_arcsec"):
                s[k] = float(s[k]) if s[k] != "" else None
            s["star_id"] = int(s["star_id"])
        summary["stars"] = stars
        json.dump(summary, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        for line in _summary_lines(summary):
            print(f"# {line}")
        if not args.out:
            write_identification_csv(sys.stdout, point_ids, xy_px, labels, ra, dec, resid)
    return 0


def _summary_lines(s) -> list[str]:
    lam = s["lam"]
    mode = s["mode"]
    lines = [f"{s['file']}: {s['n_points']} points, catalog {s['catalog']}, FOV {s['fov_deg']:g} deg, "
             f"frame {s['width_px']} px, y {'down' if s['y_down'] else 'up'}, mode {mode}, lambda {lam}",
             s["message"]]
    a = s["attitude"]
    if a is not None:
        if s["reference"]:
            lines[-1] += f" (reference {s['reference']['point_id']} = star {s['reference']['star_id']})"
        q = ", ".join(f"{x:.8f}" for x in a["quaternion_xyzw"])
        lines += [
            f"boresight RA {a['ra_deg']:.6f} deg, Dec {a['dec_deg']:+.6f} deg, roll {a['roll_deg']:.4f} deg",
            f"quaternion camera->J2000 (x, y, z, w): {q}",
            f"fitted FOV {a['fitted_fov_deg']:.4f} deg across {s['width_px']} px "
            f"(plate scale {a['plate_scale_arcsec_per_px']:.3f} arcsec/px, focal {a['focal_px']:.1f} px, "
            f"centre {'fitted' if a['centre_fitted'] else 'assumed'} at ({a['centre_px'][0]:.1f}, "
            f"{a['centre_px'][1]:.1f}) px)",
            f"residual RMS {a['rms_arcsec']:.2f} arcsec = {a['rms_px']:.3f} px over {a['n_used']} stars",
        ]
    lines += [f"note: {x}" for x in s["notes"]]
    return lines


def plot_identification(path, point_ids, xy_px, labels, att, cat, width_px, y_down, summary) -> None:
    """PNG like the paper's Figs. 10-13: the observed map with its labels (left) beside the catalog
    stars projected around the solved boresight (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .attitude import project_catalog

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 6.2))
    for ax in (ax0, ax1):
        ax.set_xlim(0, width_px)
        ax.set_ylim(width_px, 0) if y_down else ax.set_ylim(0, width_px)
        ax.set_aspect("equal")
        ax.set_xlabel("x [px]")
        ax.set_ylabel("y [px]" + (" (down)" if y_down else ""))
    ok = labels >= 0
    ax0.scatter(xy_px[~ok, 0], xy_px[~ok, 1], s=18, c="0.55", marker="o", label="not identified")
    ax0.scatter(xy_px[ok, 0], xy_px[ok, 1], s=24, c="tab:blue", marker="o", label="identified")
    for pid, (x, y), lab in zip(point_ids, xy_px, labels, strict=True):
        ax0.annotate(f"{pid}" + (f" ({lab})" if lab >= 0 else ""), (x, y), xytext=(4, 3),
                     textcoords="offset points", fontsize=7)
    ax0.set_title(f"observed: {summary['file'].split('/')[-1]} ({int(ok.sum())}/{len(labels)} identified)",
                  fontsize=10)
    ax0.legend(loc="best", fontsize=7, framealpha=0.6)
    if att is None:
        ax1.text(0.5 * width_px, 0.5 * width_px, "not identified", ha="center", va="center", fontsize=14)
        ax1.set_title("catalog", fontsize=10)
    else:
        pxy, front = (np.asarray(a) for a in project_catalog(att, np.asarray(cat.unit_vectors, np.float32)))
        if y_down:
            pxy = pxy * np.array([1.0, -1.0])
        inside = front & np.all((pxy >= 0) & (pxy <= width_px), axis=1)
        mags = cat.magnitudes[inside]
        size = 6.0 + 60.0 * np.clip((6.5 - mags) / 6.5, 0.0, 1.0) ** 2
        ax1.scatter(pxy[inside, 0], pxy[inside, 1], s=size, c="k", marker="*", label="catalog")
        matched = set(int(x) for x in labels[ok])
        for i in np.flatnonzero(inside):
            sid = int(cat.ids[i])
            ax1.annotate(str(sid), pxy[i], xytext=(4, 3), textcoords="offset points", fontsize=7,
                         color="tab:blue" if sid in matched else "0.4")
        ax1.scatter(xy_px[:, 0], xy_px[:, 1], s=40, facecolors="none", edgecolors="tab:red", linewidths=0.8,
                    label="observed")
        a = summary["attitude"]
        ax1.set_title(f"catalog around RA {a['ra_deg']:.3f}, Dec {a['dec_deg']:+.3f}, "
                      f"roll {a['roll_deg']:.2f} deg\nfitted FOV {a['fitted_fov_deg']:.3f} deg, "
                      f"rms {a['rms_arcsec']:.1f}\"", fontsize=10)
        ax1.legend(loc="best", fontsize=7, framealpha=0.6)
    fig.suptitle(f"mvdt-jax identify -- mode {summary['mode']}, catalog {summary['catalog']}, "
                 f"FOV {summary['fov_deg']:g} deg", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------- entry point


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m mvdt_jax", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="simulate maps and identify them")
    d.add_argument("--catalog", default="contest2019", choices=["contest2019", "hipparcos"])
    d.add_argument("--fov", type=float, default=12.0)
    d.add_argument("--lam", default=None, help="reference stars (integer, or N for all)")
    d.add_argument("--n-maps", type=int, default=200)
    d.add_argument("--sigma", type=int, default=0)
    d.add_argument("--phi", type=int, default=0)
    d.add_argument("--protocol", default="paper", choices=["paper", "sensor"])
    d.add_argument("--seed", type=int, default=0)

    i = sub.add_parser("identify", help="identify one centroid list (point_id,x_px,y_px)",
                       description="Identify the stars of one centroid list and fit the camera attitude.")
    i.add_argument("map", help="centroid file: point_id,x_px,y_px (comma or whitespace separated, "
                               "header optional)")
    i.add_argument("--catalog", default="contest2019", choices=["contest2019", "hipparcos"])
    i.add_argument("--fov", type=float, required=True, help="field of view (square side) in degrees")
    i.add_argument("--width-px", type=int, default=None,
                   help="frame width in pixels (square frame; default: the smallest power of two >= the "
                        "largest coordinate)")
    i.add_argument("--lam", default=None, help="reference stars λ (integer, or N = all; default N)")
    i.add_argument("--mode", default="improved", choices=["improved", "faithful"],
                   help="identification mode (default improved)")
    i.add_argument("--y-up", action="store_true",
                   help="the y axis points up (default: y grows downwards, image rows)")
    i.add_argument("--fit-centre", action="store_true",
                   help="fit the optical centre instead of assuming the frame centre (needs many stars)")
    i.add_argument("--seed", type=int, default=0, help="seed of the random reference choice when N > λ")
    i.add_argument("--out", default=None, help="write the table to this CSV file (default: stdout)")
    i.add_argument("--plot", default=None, help="write a PNG of the observed and the catalog map")
    i.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    for sp in (d, i):
        sp.add_argument("--no-cache", action="store_true",
                        help="do not keep compiled kernels between runs (default: kept in "
                             "$MVDT_JAX_CACHE_DIR or ~/.cache/mvdt_jax/xla; "
                             "MVDT_JAX_CACHE_DIR=0 turns it off)")
    return p


def compilation_cache_dir() -> str | None:
    """Where the CLI keeps XLA's compiled kernels between runs (:func:`mvdt_jax.compile_cache.default_dir`):
    ``$MVDT_JAX_CACHE_DIR``, else ``$XDG_CACHE_HOME/mvdt_jax/xla`` (``~/.cache/mvdt_jax/xla``); ``None``
    when ``MVDT_JAX_CACHE_DIR`` is empty or ``0`` (off)."""
    return compile_cache.default_dir()


def main(argv=None) -> int:
    """Entry point; returns the exit status (0 ok, 2 bad input / option / output)."""
    args = build_parser().parse_args(argv)
    compile_cache.enable(None if args.no_cache else compilation_cache_dir())
    try:
        if args.command == "demo":
            return _demo(args)
        return _identify(args)
    except (CentroidFileError, CliError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. `... | head`: stop quietly
        try:
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - keep the interpreter from failing at exit
        except OSError:
            pass
        return 1
