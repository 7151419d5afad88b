"""Command line: ``python -m mvdt_jax demo | identify`` (see docs/CLI.md).

- ``demo``: simulate maps, identify them, print accuracy and time.
- ``identify FILE [FILE ...] --fov 11.4``: identify camera frames -- images (TIFF, PNG, JPEG, FITS; stars
  found with ``sep``) or centroid lists (``point_id,x_px,y_px[,flux]``) -- fit the camera to the
  identified stars and report the attitude, the fitted FOV and plate scale, and per point the catalog
  id, the J2000 direction of its observed ray and the residual to its catalog star; optionally a FITS
  WCS, the centroids and a figure per frame. Many files (or a glob) are identified in one batch.

Parsing and printing only: the pipeline is :class:`mvdt_jax.Solver` (:mod:`mvdt_jax.frames`, and
:mod:`mvdt_jax.image` for images).

Exit status: 0 on success -- also when a frame cannot be identified (all ids -1, and a message); 2 for
a malformed input file, a bad option or an output that cannot be written (one ``error: ...`` line on
stderr per problem, no traceback; with several files the others are still identified).
"""

from __future__ import annotations

import argparse
import glob
import importlib.util
import json
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

from . import __version__, compile_cache, host_memory
from .frames import (
    DEFAULT_FOV_RANGE_DEG,
    Frame,
    FrameError,
    Solver,
    check_fov_range,
    frame_camera,
    guess_frame_size,
)
from .io import CentroidFileError, identification_rows, read_centroid_table

IMAGE_SUFFIXES = (".tif", ".tiff", ".png", ".jpg", ".jpeg", ".bmp", ".gif", ".fits", ".fit", ".fts",
                  ".fits.gz", ".fit.gz", ".fts.gz")
FRAME_COMMENT = "# frame_px:"  # first line of a saved centroid file: "# frame_px: W H" (the image size)


class CliError(Exception):
    """A user error: printed as one ``error: ...`` line, exit status 2."""


def guess_width_px(xy_px) -> int:
    """Default frame width of a centroid list (:func:`mvdt_jax.frames.guess_frame_size`)."""
    try:
        return guess_frame_size(xy_px)[0]
    except FrameError as exc:
        raise CliError(str(exc)) from None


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
    res = mj.identify(db, maps.xy, maps.valid, lam=lam, key=key_refs, camera=maps.camera.told(focal=False))
    jax.block_until_ready(res.labels)
    t_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = mj.identify(db, maps.xy, maps.valid, lam=lam, key=key_refs, camera=maps.camera.told(focal=False))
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


# --------------------------------------------------------------------------- inputs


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


def _expand(patterns) -> list:
    """Input paths in the order given; a pattern with wildcards expands to its sorted matches."""
    out = []
    for p in patterns:
        if any(c in p for c in "*?[") and not Path(p).exists():
            hits = sorted(glob.glob(p))
            if not hits:
                raise CliError(f"{p}: no file matches")
            out += hits
        else:
            out.append(p)
    return out


def is_image(path) -> bool:
    name = str(path).lower()
    return any(name.endswith(s) for s in IMAGE_SUFFIXES)


def _frame_size_comment(path):
    """``(W, H)`` from a saved centroid file's ``# frame_px: W H`` first line, else ``None``."""
    try:
        with open(path, encoding="utf-8-sig", errors="replace") as fh:
            first = fh.readline()
    except OSError:
        return None
    m = re.match(r"#\s*frame_px:\s*(\d+)\s+(\d+)", first)
    return (int(m.group(1)), int(m.group(2))) if m else None


class Loaded:
    """One input made ready: its frame, the camera size and where it came from."""

    def __init__(self, path, frame, width_px, height_px, size_source, image=None, centroids=None,
                 extract_s=0.0, contest=None):
        self.path, self.frame, self.width_px, self.height_px = path, frame, width_px, height_px
        self.size_source, self.image, self.centroids = size_source, image, centroids
        self.extract_s = extract_s
        self.contest = contest


def _load(path, args) -> Loaded:
    """Read one input: an image (stars extracted) or a centroid list."""
    from .contest import match_contest_map

    if is_image(path):
        from .image import extract_centroids, read_image

        img = read_image(path)
        t0 = time.perf_counter()
        cen = extract_centroids(img, threshold_sigma=args.threshold_sigma, min_area_px=args.min_area_px,
                                max_sources=args.max_sources, method=args.extractor)
        dt = time.perf_counter() - t0
        ids = np.array([str(i + 1) for i in range(len(cen.flux))])
        frame = Frame(ids, cen.xy_px, cen.flux, str(path))
        h, w = img.shape
        return Loaded(path, frame, w, h, "image", img if args.plot else None, cen, dt)
    table = read_centroid_table(path)
    flux = table.flux
    if flux is None and table.mag is not None:
        flux = 10.0 ** (-0.4 * np.asarray(table.mag, np.float64))
    frame = Frame(table.point_ids, table.xy_px, flux, str(path))
    contest = match_contest_map(path)
    size = _frame_size_comment(path)
    if size is not None:
        return Loaded(path, frame, size[0], size[1], "file", contest=contest)
    if contest is not None:
        return Loaded(path, frame, contest.width_px, contest.height_px, "contest2019", contest=contest)
    return Loaded(path, frame, None, None, "guessed", contest=contest)


def _camera_for(item: Loaded, args) -> tuple:
    """``(Camera, notes)`` of one input from the options and what the input says about itself."""
    notes = []
    w = args.width_px if args.width_px is not None else item.width_px
    h = args.height_px if args.height_px is not None else item.height_px
    if w is None or h is None:
        try:
            gw, _ = guess_frame_size(item.frame.xy_px)
        except FrameError as exc:
            raise CliError(str(exc)) from None
        w = gw if w is None else w
        h = w if h is None else h
        notes.append(f"frame size not given: taken as {w} x {h} px from the points (pass --width-px and "
                     "--height-px)")
    parity = args.parity
    centre = tuple(args.centre_px) if args.centre_px else None
    if item.contest is not None:
        if parity is None:
            parity = item.contest.parity
            notes.append(f"{item.contest.name} of the contest2019 data set: a mirrored data set, solved "
                         "with --parity mirrored (docs/ALGORITHM.md §3.1)")
        if centre is None and (w, h) == (item.contest.width_px, item.contest.height_px):
            centre = item.contest.centre_px
    try:
        fov = args.fov if isinstance(args.fov, float) else None  # None: searched over a range
        if fov is None and item.contest is not None:
            fov = item.contest.fov_deg
        cam = frame_camera(fov, int(w), int(h), centre_px=centre, parity=parity or "physical",
                           fit_centre=bool(args.fit_centre))
    except FrameError as exc:
        raise CliError(str(exc)) from None
    return cam, notes


# --------------------------------------------------------------------------- outputs


def _target(option, path, many: bool, suffix: str) -> Path | None:
    """Where an optional per-frame output goes: the given file for one frame, ``DIR/<stem><suffix>``
    for several (the option is then a folder)."""
    if not option:
        return None
    if not many:
        return Path(option)
    stem = Path(path).name
    for s in IMAGE_SUFFIXES + (".csv", ".txt"):
        if stem.lower().endswith(s):
            stem = stem[:-len(s)]
            break
    return Path(option) / f"{stem}{suffix}"


def _check_writable(option, many: bool, what: str) -> None:
    """Fail before the work when an output cannot be written (its folder missing or not writable)."""
    if not option:
        return
    p = Path(option)
    if many:
        try:
            p.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise CliError(f"cannot write {what} to {p}/: {exc.strerror or exc}") from None
        folder = p
    else:
        folder = p.parent if str(p.parent) else Path(".")
        if p.is_dir():
            raise CliError(f"cannot write {what} to {p}: it is a directory")
    if not folder.is_dir() or not os.access(folder, os.W_OK):
        raise CliError(f"cannot write {what} to {p}: the folder {folder} does not exist or is not writable")


def _rows(sol, item, with_file: bool, with_flux: bool) -> list:
    f = item.frame
    rows = identification_rows(f.point_ids, f.xy_px, sol.labels, sol.ra_deg, sol.dec_deg, sol.residual_arcsec)
    head, body = rows[0], rows[1:]
    if with_flux:
        head = head + ["flux"]
        flux = f.flux if f.flux is not None else np.full(len(body), np.nan)
        body = [r + ["" if not np.isfinite(x) else f"{x:.6g}"] for r, x in zip(body, flux, strict=True)]
    if with_file:
        head = ["file"] + head
        body = [[str(item.path)] + r for r in body]
    return [head] + body


def _summary_lines(s, many: bool) -> list[str]:
    depth = "" if s["mag_limit"] is None else f" V<={s['mag_limit']:g} ({s['mag_limit_rule']})"
    fov = (f"FOV {s['fov_deg']:g} deg" if s["fov_deg"] is not None else
           "FOV searched over {:g}:{:g} deg".format(*s["fov_searched_deg"]))
    lines = [f"{s['file']}: {s['n_points']} points, catalog {s['catalog']}{depth}, {fov}, "
             f"frame {s['width_px']} x {s['height_px']} px, parity {s['parity']}, mode {s['mode']}, "
             f"lambda {s['lam']}", s["message"]]
    a = s["attitude"]
    if a is not None:
        if s["reference"]:
            lines[-1] += f" (reference {s['reference']['point_id']} = star {s['reference']['star_id']})"
        q = ", ".join(f"{x:.8f}" for x in a["quaternion_xyzw"])
        lines += [
            f"boresight RA {a['ra_deg']:.6f} deg, Dec {a['dec_deg']:+.6f} deg, roll {a['roll_deg']:.4f} deg"
            + (" (of the MIRROR image)" if a["mirrored"] else ""),
            f"quaternion camera->J2000 (x, y, z, w): {q}",
            f"fitted FOV {a['fitted_fov_deg']:.4f} deg across {s['width_px']} px "
            f"(plate scale {a['plate_scale_arcsec_per_px']:.3f} arcsec/px, focal {a['focal_px']:.1f} px, "
            f"centre {'fitted' if a['centre_fitted'] else 'assumed'} at ({a['centre_px'][0]:.1f}, "
            f"{a['centre_px'][1]:.1f}) px)",
            f"residual RMS {a['rms_arcsec']:.2f} arcsec = {a['rms_px']:.3f} px over {a['n_used']} stars",
        ]
    lines += [f"note: {x}" for x in s["notes"]]
    if many:  # one line per frame
        return [lines[0].split(":")[0] + ": " + lines[1] + ("" if a is None else
                f"; RA {a['ra_deg']:.4f}, Dec {a['dec_deg']:+.4f}, roll {a['roll_deg']:.2f} deg, "
                f"FOV {a['fitted_fov_deg']:.3f} deg, rms {a['rms_px']:.2f} px")
                + "".join(f"; note: {x}" for x in s["notes"])]
    return lines


def _json_frame(sol, item) -> dict:
    summary = dict(sol.summary)
    rows = identification_rows(item.frame.point_ids, item.frame.xy_px, sol.labels, sol.ra_deg, sol.dec_deg,
                               sol.residual_arcsec)
    stars = [dict(zip(rows[0], r, strict=True)) for r in rows[1:]]
    flux = item.frame.flux
    for i, s in enumerate(stars):
        for k in ("x_px", "y_px", "ra_deg", "dec_deg", "residual_arcsec"):
            s[k] = float(s[k]) if s[k] != "" else None
        s["star_id"] = int(s["star_id"])
        if flux is not None:
            s["flux"] = float(flux[i])
    summary["stars"] = stars
    if item.centroids is not None:
        c = item.centroids
        summary["extraction"] = {"n_detected": int(c.n_detected), "n_kept": int(len(c.flux)),
                                 "rejected": {k: int(v) for k, v in c.rejected.items()},
                                 "background": float(c.background), "background_rms": float(c.background_rms),
                                 "time_s": round(item.extract_s, 4)}
    return summary


# --------------------------------------------------------------------------- identify


def _progress(iterable, total, enabled, desc):
    if not enabled:
        return iterable
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - a dependency
        return iterable
    return tqdm(iterable, total=total, desc=desc, file=sys.stderr, leave=False)


def _identify(args) -> int:
    lam = _parse_lam(args.lam)
    paths = _expand(args.inputs)
    many = len(paths) > 1
    # --out is one file whatever the number of inputs; the per-frame outputs name a folder for several
    outputs = ((args.out, False, "the table"), (args.plot, True, "the figure"), (args.wcs, True, "the WCS"),
               (args.save_centroids, True, "the centroids"))
    for option, per_frame, what in outputs:
        _check_writable(option, many and per_frame, what)
    if args.save_centroids and not all(is_image(p) for p in paths):
        raise CliError("--save-centroids needs image inputs (a centroid list is already one)")
    if args.plot and importlib.util.find_spec("matplotlib") is None:
        raise CliError("--plot needs matplotlib: pip install 'mvdt-jax[plot]'")
    failed = 0
    items = []
    show = many and sys.stderr.isatty()
    for p in _progress(paths, len(paths), show, "reading"):
        try:
            items.append(_load(p, args))
        except (CentroidFileError, ValueError) as exc:
            if not many:
                raise
            print(f"error: {exc}", file=sys.stderr)
            failed += 1
    groups = {}
    for it in items:
        cam, notes = _camera_for(it, args)
        catalog = args.catalog or ("contest2019" if it.contest is not None else "hipparcos")
        groups.setdefault((cam, catalog), []).append((it, notes))
    solved = []
    t0 = time.perf_counter()
    for (cam, catalog), members in _progress(groups.items(), len(groups), show and len(groups) > 1,
                                             "solving"):
        try:
            fov_range = args.fov if isinstance(args.fov, tuple) else None
            solver = Solver(cam, mode=args.mode, lam=lam, catalog=catalog, mag_limit=args.mag_limit,
                            seed=args.seed, database_cache=None if args.no_cache else "auto",
                            fov_range_deg=fov_range if cam.fov_deg is None else None,
                            use_brightness=not args.no_brightness)
            sols = solver.solve_many([it.frame for it, _ in members])
        except FrameError as exc:
            raise CliError(str(exc)) from None
        for (it, notes), sol in zip(members, sols, strict=True):
            sol.summary["notes"] = notes + sol.summary["notes"]
            if it.centroids is not None:
                sol.summary["extract_time_s"] = round(it.extract_s, 4)
            solved.append((it, sol))
    t_solve = time.perf_counter() - t0
    order = {str(p): i for i, p in enumerate(paths)}
    solved.sort(key=lambda t: order[str(t[0].path)])
    _write_outputs(solved, args, many)
    with_flux = any(it.frame.flux is not None for it, _ in solved)
    if args.json:
        docs = [_json_frame(sol, it) for it, sol in solved]
        json.dump(docs if many else (docs[0] if docs else {}), sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        for _, sol in solved:
            for line in _summary_lines(sol.summary, many):
                print(f"# {line}")
        if many and solved:
            n_ok = sum(bool(s.summary["identified"]) for _, s in solved)
            ext = [it.extract_s for it, _ in solved if it.centroids is not None]
            print(f"# {n_ok} of {len(solved)} frames identified; identification {t_solve:.2f} s for the "
                  f"{len(solved)} (guide database and compilation included)"
                  + (f"; extraction {1e3 * np.mean(ext):.1f} ms per image" if ext else ""))
        if not args.out and solved:
            import csv

            w = csv.writer(sys.stdout, lineterminator="\n")
            for k, (it, sol) in enumerate(solved):
                rows = _rows(sol, it, many, with_flux)
                w.writerows(rows if k == 0 else rows[1:])
    return 2 if failed else 0


def _write_outputs(solved, args, many: bool) -> None:
    import csv

    from .plot import plot_identification
    from .wcs import write_wcs

    def written(p):
        print(f"wrote {p}", file=sys.stderr)

    if args.out:
        try:
            with open(args.out, "w", newline="", encoding="utf-8") as fh:
                w = csv.writer(fh, lineterminator="\n")
                with_flux = any(it.frame.flux is not None for it, _ in solved)
                for k, (it, sol) in enumerate(solved):
                    rows = _rows(sol, it, many, with_flux)
                    w.writerows(rows if k == 0 else rows[1:])
        except OSError as exc:
            raise CliError(f"cannot write {args.out}: {exc.strerror or exc}") from None
        written(args.out)
    for it, sol in solved:
        try:
            t = _target(args.wcs, it.path, many, ".wcs")
            if t is not None and sol.wcs is not None:
                write_wcs(t, sol.wcs)
                written(t)
            t = _target(args.save_centroids, it.path, many, ".csv")
            if t is not None and it.centroids is not None:
                from .image import write_centroids_csv

                with open(t, "w", newline="", encoding="utf-8") as fh:
                    fh.write(f"{FRAME_COMMENT} {it.width_px} {it.height_px}\n")
                    write_centroids_csv(fh, it.centroids, it.frame.point_ids)
                written(t)
            t = _target(args.plot, it.path, many, ".png")
            if t is not None:
                plot_identification(t, it.frame.point_ids, it.frame.xy_px, sol.labels, sol.summary, sol.att,
                                    sol.cat, image=it.image)
                written(t)
        except OSError as exc:
            raise CliError(f"cannot write an output of {it.path}: {exc.strerror or exc}") from None


# --------------------------------------------------------------------------- entry point


def _fov(text):
    """``--fov``: degrees, or ``LO:HI`` (a range to search)."""
    try:
        if ":" in str(text):
            lo, hi = (float(x) for x in str(text).split(":"))
            return check_fov_range((lo, hi))
        return float(text)
    except (ValueError, FrameError) as exc:
        raise argparse.ArgumentTypeError(f"must be degrees or a range LO:HI, got {text!r} ({exc})") from None


def _mag_limit(text):
    if str(text).lower() == "auto":
        return "auto"
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a V magnitude or auto, got {text!r}") from None


HELP_DESCRIPTION = """\
MVDT-SI star identification.

  demo       simulate maps, identify them, print accuracy and time
  identify   identify camera frames (images or centroid lists), fit the camera
             and report the attitude and per point the catalog id

See docs/CLI.md, and python -m mvdt_jax COMMAND --help for a command's options."""

HELP_EPILOG = """\
exit status: 0 on success (also when a frame cannot be identified: all ids -1,
and a message); 2 for a malformed input file, a bad option or an output that
cannot be written (one "error: ..." line on stderr per problem)."""


def build_parser() -> argparse.ArgumentParser:
    # the --help text is plain text: the module docstring (reStructuredText) is not shown
    p = argparse.ArgumentParser(prog="python -m mvdt_jax", description=HELP_DESCRIPTION, epilog=HELP_EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"mvdt-jax {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="simulate maps and identify them",
                       description="Simulate star maps, identify them (faithful mode) and print the star "
                                   "accuracy, map success and wrong-ID rate with their 95 % intervals, and "
                                   "the time per map.")
    d.add_argument("--catalog", default="contest2019", choices=["contest2019", "hipparcos"],
                   help="guide catalog (default contest2019)")
    d.add_argument("--fov", type=float, default=12.0, help="field of view in degrees (default 12)")
    d.add_argument("--lam", default=None, help="reference stars (integer, or N for all)")
    d.add_argument("--n-maps", type=int, default=200, help="number of simulated maps (default 200)")
    d.add_argument("--sigma", type=int, default=0, help="false stars per map (default 0)")
    d.add_argument("--phi", type=int, default=0, help="missing stars per map (default 0)")
    d.add_argument("--protocol", default="paper", choices=["paper", "sensor"],
                   help="map simulation protocol (default paper)")
    d.add_argument("--seed", type=int, default=0, help="random seed (default 0)")

    i = sub.add_parser("identify", help="identify camera frames: images or centroid lists",
                       description="Identify the stars of camera frames (images or centroid lists) and fit "
                                   "the camera attitude. Several files (or a quoted glob) run as one batch.")
    i.add_argument("inputs", nargs="+", metavar="FILE",
                   help="image (TIFF, PNG, JPEG, FITS) or centroid list point_id,x_px,y_px[,flux|mag] "
                        "(x = column, y = row growing downwards, 0-based pixel centres)")
    i.add_argument("--catalog", default=None, choices=["contest2019", "hipparcos", "gaia"],
                   help="guide catalog (default: hipparcos, and the bundled Gaia DR3 + Hipparcos catalog "
                        "for depths beyond V = 8; contest2019 for the bundled contest maps)")
    i.add_argument("--mag-limit", type=_mag_limit, default="auto",
                   help="catalog depth, V (hipparcos only; default auto: for a camera preset's frame size "
                        "and FOV the depth measured best for it, else the depth whose star density matches "
                        "the frames' number of points)")
    i.add_argument("--fov", type=_fov, default=None, help="horizontal field of view in degrees across the "
                   "frame width, or a range LO:HI to search (default: searched over "
                   f"{DEFAULT_FOV_RANGE_DEG[0]:g}:{DEFAULT_FOV_RANGE_DEG[1]:g}; the fitted FOV is reported)")
    i.add_argument("--width-px", type=int, default=None, help="frame width in pixels (default: the image's, "
                   "a saved centroid file's, or guessed from the points)")
    i.add_argument("--height-px", type=int, default=None, help="frame height in pixels (as --width-px; a "
                   "guess is square)")
    i.add_argument("--centre-px", type=float, nargs=2, default=None, metavar=("X", "Y"),
                   help="optical centre in pixels (default: the frame centre)")
    i.add_argument("--fit-centre", action="store_true",
                   help="fit the optical centre instead of assuming it (needs many stars)")
    i.add_argument("--parity", default=None, choices=["physical", "mirrored", "auto"],
                   help="physical (default): a camera image; mirrored: its mirror image (the contest2019 "
                        "maps, recognised by their content); auto: try both")
    i.add_argument("--lam", default=None, help="reference stars λ (integer, or N = all; default N)")
    i.add_argument("--mode", default="improved", choices=["improved", "faithful"],
                   help="identification mode (default improved)")
    i.add_argument("--seed", type=int, default=0, help="seed of the random reference choice when N > λ")
    i.add_argument("--no-brightness", action="store_true",
                   help="judge a solution by its geometry alone, not also by whether the points' measured "
                        "brightness orders as their stars' magnitudes")
    i.add_argument("--threshold-sigma", type=float, default=5.0, help="images: detection threshold in "
                   "background sigma (default 5)")
    i.add_argument("--min-area-px", type=int, default=5, help="images: minimum source area (default 5 px)")
    i.add_argument("--max-sources", type=int, default=60, help="images: keep the brightest K (default 60)")
    i.add_argument("--extractor", default="fast", choices=["fast", "sep"],
                   help="images: fast (one compiled program per image size, the default) or sep (the "
                        "reference it is checked against)")
    i.add_argument("--out", default=None, help="write the table to this CSV file (default: stdout)")
    i.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    i.add_argument("--wcs", default=None, help="write a FITS TAN WCS of the solved frame (several "
                   "frames: a folder)")
    i.add_argument("--plot", default=None, help="write a PNG of the frame with its labels (over the "
                   "image for an image input; several frames: a folder)")
    i.add_argument("--save-centroids", default=None, help="images: write the extracted centroids as "
                   "point_id,x_px,y_px,flux (several frames: a folder)")
    for sp in (d, i):
        sp.add_argument("--no-cache", action="store_true",
                        help="do not keep compiled kernels and guide databases between runs (default: "
                             "kept in $MVDT_JAX_CACHE_DIR or ~/.cache/mvdt_jax/{xla,databases}; "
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
    host_memory.keep_freed_memory()  # the image extractor's temporaries reused between calls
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
