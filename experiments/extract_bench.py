"""Star extraction on the real frames: the fast extractor against sep and tetra3rs, side by side.

    python experiments/extract_bench.py                        # -> results/real_frames/extract_bench.md
    python experiments/extract_bench.py --repeats 3 --no-solve --out /tmp/extract_bench.md

Every image under ``--data-dir`` (default ``../shared/data/real_frames``, ORIGIN.md there) is decoded
once (:func:`mvdt_jax.image.read_image`, timed apart) and handed, in one process, to each extractor:

- ``fast``: :func:`mvdt_jax.image.extract_centroids` with ``method="fast"`` (:mod:`mvdt_jax.extract`),
  one image per call, and ``fast batch``: :func:`mvdt_jax.image.extract_centroids_batch` on all the
  frames of one camera folder and size in one call (time per image = call time / frames);
- ``sep``: the same function with ``method="sep"`` (the reference);
- ``tetra3rs`` and ``tetra3rs fast``: ``tetra3rs.extract_centroids`` and
  ``tetra3rs.extract_centroids_fast`` with their defaults (threads: all cores) and the same
  ``max_centroids``; their coordinates (origin at the image centre, pixel corners) are moved to ours.

Times are medians of ``--repeats`` calls after a warm-up call (which compiles the fast extractor for
each frame size); the extractors take turns image by image, so that a load change on the machine
hits them alike. Per frame: the number of centroids; against astrometry.net's ``.corr`` matched field
positions (FITS 1-based, converted): the share found within ``--match-px`` and the median distance
and signed offset; the solve of each extractor's centroids through today's pipeline
(:class:`mvdt_jax.Solver`, one frame per call, ``Camera(width_px=W, height_px=H, fov_deg=fov)``,
catalog hipparcos, automatic depth), the FOV from the frame's ``.wcs`` (astropy, SIP included: the
angle between the middles of the left and right columns) or ``--fov FOLDER=DEG`` (default
``esa_tetra3=11.4``, from ORIGIN.md: no ``.wcs`` comes with those frames).
"""

from __future__ import annotations

import argparse
import math
import platform
import shlex
import statistics
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mvdt_jax.image import extract_centroids, extract_centroids_batch, read_image  # noqa: E402

IMAGE_SUFFIXES = (".tif", ".tiff", ".png", ".jpg", ".jpeg", ".fits", ".fit", ".fts")
EXTRACTORS = ("fast", "fast batch", "sep", "tetra3rs", "tetra3rs fast")


def fov_from_wcs(path: Path, width_px: int, height_px: int) -> float | None:
    """Horizontal FOV (deg) of a frame from its astrometry.net ``.wcs`` header, or None without one."""
    if not path.is_file():
        return None
    from astropy.io import fits
    from astropy.wcs import WCS

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # astrometry.net's headers make astropy chatty
        wcs = WCS(fits.getheader(path))
        ra, dec = wcs.all_pix2world([0.0, width_px - 1.0], [(height_px - 1) / 2.0] * 2, 0)
    ra, dec = np.radians(ra), np.radians(dec)
    cos = math.sin(dec[0]) * math.sin(dec[1]) + math.cos(dec[0]) * math.cos(dec[1]) * math.cos(ra[1] - ra[0])
    return math.degrees(math.acos(min(1.0, max(-1.0, cos)))) * width_px / (width_px - 1.0)


def read_corr(path: Path) -> np.ndarray | None:
    """astrometry.net's matched field positions ``[M, 2]`` in our 0-based pixel centres, or None."""
    if not path.is_file():
        return None
    from astropy.io import fits

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        d = fits.getdata(path, 1)
    return np.c_[d["field_x"] - 1.0, d["field_y"] - 1.0].astype(np.float64)


def load_frames(data_dir: Path, fov_defaults: dict) -> list[dict]:
    frames = []
    for path in sorted(p for p in data_dir.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES):
        decode = []
        for _ in range(3):  # the first read also loads the format's library
            t0 = time.perf_counter()
            img = read_image(path)
            decode.append((time.perf_counter() - t0) * 1e3)
        decode_ms = statistics.median(decode)
        h, w = img.shape
        camera = path.parent.name
        fov = fov_from_wcs(path.with_suffix(".wcs"), w, h) or fov_defaults.get(camera)
        frames.append(dict(path=path, name=path.name, camera=camera, img=img, decode_ms=decode_ms, fov=fov,
                           corr=read_corr(path.with_suffix(".corr"))))
    return frames


def _tetra3rs_xy(result, width_px: int, height_px: int) -> tuple:
    """tetra3rs centroids (origin at the image centre, pixel corners) -> our ``xy_px [K, 2]``, flux."""
    c = result.centroids
    xy = np.array([[q.x + width_px / 2.0 - 0.5, q.y + height_px / 2.0 - 0.5] for q in c], np.float64)
    return xy.reshape(-1, 2), np.array([q.brightness for q in c], np.float64)


def single_extractors(max_sources: int) -> dict:
    """name -> img -> (xy_px [K, 2], flux [K]) for the one-image-per-call extractors."""
    out = {
        "fast": lambda img: _xyf(extract_centroids(img, method="fast", max_sources=max_sources)),
        "sep": lambda img: _xyf(extract_centroids(img, method="sep", max_sources=max_sources)),
    }
    try:
        import tetra3rs
    except ImportError:
        print("tetra3rs is not installed: its columns stay empty", file=sys.stderr)
        return out
    out["tetra3rs"] = lambda img: _tetra3rs_xy(tetra3rs.extract_centroids(img, max_centroids=max_sources),
                                               img.shape[1], img.shape[0])
    out["tetra3rs fast"] = lambda img: _tetra3rs_xy(
        tetra3rs.extract_centroids_fast(img, max_centroids=max_sources), img.shape[1], img.shape[0])
    return out


def _xyf(c) -> tuple:
    return np.asarray(c.xy_px, np.float64).reshape(-1, 2), np.asarray(c.flux, np.float64)


def corr_agreement(xy: np.ndarray, corr: np.ndarray, match_px: float) -> dict:
    """Share of the ``.corr`` stars with a centroid within ``match_px``; median distance and dx, dy."""
    if corr is None or len(corr) == 0:
        return {}
    if len(xy) == 0:
        return dict(found=0, total=len(corr), offsets=np.zeros((0, 2)))
    d = np.hypot(xy[:, None, 0] - corr[None, :, 0], xy[:, None, 1] - corr[None, :, 1])
    near, j = d.min(axis=0), d.argmin(axis=0)
    ok = near < match_px
    return dict(found=int(ok.sum()), total=len(corr), offsets=xy[j[ok]] - corr[ok])


def time_all(frames: list, singles: dict, repeats: int, max_sources: int) -> dict:
    """Median ms per image of each extractor (``[frame][name]``) and its last output, taking turns."""
    times = [{name: [] for name in singles} for _ in frames]
    outputs = [{} for _ in frames]
    for f, out in zip(frames, outputs, strict=True):  # warm-up: compiles the fast extractor per size
        for name, fn in singles.items():
            out[name] = fn(f["img"])
    for _ in range(repeats):
        for f, t in zip(frames, times, strict=True):
            for name, fn in singles.items():
                t0 = time.perf_counter()
                fn(f["img"])
                t[name].append((time.perf_counter() - t0) * 1e3)
    groups = {}
    for i, f in enumerate(frames):
        groups.setdefault((f["camera"], f["img"].shape), []).append(i)
    for idx in groups.values():
        imgs = np.stack([frames[i]["img"] for i in idx])
        res = extract_centroids_batch(imgs, method="fast", max_sources=max_sources)  # warm-up: compiles
        per = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            extract_centroids_batch(imgs, method="fast", max_sources=max_sources)
            per.append((time.perf_counter() - t0) * 1e3 / len(idx))
        for k, i in enumerate(idx):
            times[i]["fast batch"] = per
            outputs[i]["fast batch"] = _xyf(res[k])
    return dict(ms=[{k: statistics.median(v) for k, v in t.items()} for t in times], outputs=outputs)


def solve_all(frames: list, outputs: list, names: list) -> dict:
    """``[frame][name]`` -> (identified, n_identified, n_points) through :class:`mvdt_jax.Solver`, one
    frame per call."""
    from mvdt_jax import Camera, Solver

    res = [{} for _ in frames]
    for f, out, r in zip(frames, outputs, res, strict=True):
        if f["fov"] is None:
            continue
        h, w = f["img"].shape
        for name in names:
            if name not in out:
                continue
            xy, flux = out[name]
            if len(xy) < 3:
                r[name] = (False, 0, len(xy))
                continue
            ids = np.array([str(i + 1) for i in range(len(xy))])
            flux = np.where(np.isfinite(flux) & (flux > 0), flux, 1e-6)
            solver = Solver(Camera(width_px=w, height_px=h, fov_deg=float(f["fov"])))
            s = solver.solve(xy, point_ids=ids, flux=flux).summary
            r[name] = (bool(s["identified"]), int(s["n_identified"]), len(xy))
    return res


def _fmt(v, digits=1):
    return "" if v is None else f"{v:.{digits}f}"


def write_report(path: Path, command: str, commit: str, frames: list, timing: dict, solves: list,
                 match_px: float, names: list) -> str:
    ms, outputs = timing["ms"], timing["outputs"]
    lines = ["# Star extraction on the real frames: fast vs sep vs tetra3rs", "",
             f"Made by: `{command}`", "", _environment(commit), ""]
    lines += ["## Time per image (ms, median of the repeats; decode not included)", "",
              "| camera | frame | size | decode | " + " | ".join(names) + " |",
              "|---|---|---|---|" + "---|" * len(names)]
    for f, m in zip(frames, ms, strict=True):
        h, w = f["img"].shape
        lines.append(f"| {f['camera']} | {f['name']} | {w}x{h} | {f['decode_ms']:.1f} | "
                     + " | ".join(_fmt(m.get(n), 2) for n in names) + " |")
    med = {n: statistics.median([m[n] for m in ms if n in m]) for n in names if any(n in m for m in ms)}
    lines.append("| **median** | | | " + _fmt(statistics.median(f["decode_ms"] for f in frames)) + " | "
                 + " | ".join(_fmt(med.get(n), 2) for n in names) + " |")
    lines += ["", "## Centroids and agreement with astrometry.net's `.corr` positions", "",
              f"K: centroids returned; `.corr`: matched field stars with a centroid within {match_px:g} px "
              "(found / all) and the median distance (px).", "",
              "| frame | " + " | ".join(f"K {n}" for n in names) + " | "
              + " | ".join(f".corr {n}" for n in names) + " |",
              "|---|" + "---|" * (2 * len(names))]
    pooled = {}
    for f, out in zip(frames, outputs, strict=True):
        cells_k = [str(len(out[n][0])) if n in out else "" for n in names]
        cells_c = []
        for n in names:
            a = corr_agreement(out[n][0], f["corr"], match_px) if n in out else {}
            if not a:
                cells_c.append("")
                continue
            pooled.setdefault((f["camera"], n), []).append(a)
            dist = np.hypot(*a["offsets"].T) if len(a["offsets"]) else np.zeros(0)
            cells_c.append(f"{a['found']}/{a['total']}, {np.median(dist):.3f}" if len(dist) else
                           f"0/{a['total']}")
        lines.append(f"| {f['name']} | " + " | ".join(cells_k) + " | " + " | ".join(cells_c) + " |")
    lines += ["", "Pooled per camera: found / all; median distance; median signed offset dx, dy (px).", "",
              "| camera | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for cam in sorted({c for c, _ in pooled}):
        cells = []
        for n in names:
            agg = pooled.get((cam, n))
            if not agg:
                cells.append("")
                continue
            off = np.concatenate([a["offsets"] for a in agg])
            found, total = sum(a["found"] for a in agg), sum(a["total"] for a in agg)
            if len(off) == 0:
                cells.append(f"0/{total}")
                continue
            cells.append(f"{found}/{total}; {np.median(np.hypot(*off.T)):.3f}; "
                         f"{np.median(off[:, 0]):+.3f}, {np.median(off[:, 1]):+.3f}")
        lines.append(f"| {cam} | " + " | ".join(cells) + " |")
    if solves is not None:
        lines += ["", "## Solved through today's pipeline (mj.Solver, hipparcos, automatic depth)", "",
                  "identified: yes/no (labelled points / points).", "",
                  "| frame | FOV (deg) | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
        total = dict.fromkeys(names, 0)
        for f, r in zip(frames, solves, strict=True):
            cells = []
            for n in names:
                if n not in r:
                    cells.append("")
                    continue
                ok, lab, npts = r[n]
                total[n] += ok
                cells.append(f"{'yes' if ok else 'no'} ({lab}/{npts})")
            lines.append(f"| {f['name']} | {_fmt(f['fov'], 2)} | " + " | ".join(cells) + " |")
        n_solvable = sum(f["fov"] is not None for f in frames)
        lines.append("| **solved** | | " + " | ".join(f"**{total[n]}/{n_solvable}**" for n in names) + " |")
    text = "\n".join(lines) + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return text


def _commit() -> str:
    """The checkout's commit (``+dirty`` with uncommitted changes to tracked files), read at the start."""
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "diff", "--quiet", "HEAD"], cwd=ROOT).returncode != 0
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return commit + ("+dirty" if dirty else "")


def _environment(commit: str) -> str:
    import jax

    from mvdt_jax import host_memory
    try:
        import tetra3rs

        t3 = getattr(tetra3rs, "__version__", None) or tetra3rs.version()
    except Exception:  # not installed, or no version function
        t3 = "not installed"
    import sep

    cores = len(__import__("os").sched_getaffinity(0))
    malloc = "kept between calls" if host_memory.keep_freed_memory() else "glibc defaults"
    return (f"Machine: {platform.machine()}, {cores} cores usable, load average {_load()}, jax "
            f"{jax.__version__} ({jax.default_backend()}), sep {sep.__version__}, tetra3rs {t3}, commit "
            f"{commit}; freed malloc memory: {malloc} (mvdt_jax.host_memory.keep_freed_memory, process-wide, "
            "so for every extractor here).")


def _load() -> str:
    try:
        return " / ".join(f"{v:.1f}" for v in __import__("os").getloadavg()) + " (1 / 5 / 15 min, at the end)"
    except OSError:
        return "unknown"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-dir", type=Path, default=ROOT.parent / "shared" / "data" / "real_frames")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "real_frames" / "extract_bench.md")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--max-sources", type=int, default=60)
    ap.add_argument("--match-px", type=float, default=1.5)
    ap.add_argument("--fov", action="append", default=[], metavar="FOLDER=DEG",
                    help="FOV of the frames of a folder without .wcs (default esa_tetra3=11.4)")
    ap.add_argument("--no-solve", action="store_true", help="skip the solve counts (minutes)")
    args = ap.parse_args(argv)
    fov_defaults = {"esa_tetra3": 11.4}
    for item in args.fov:
        folder, _, deg = item.partition("=")
        fov_defaults[folder] = float(deg)
    if not args.data_dir.is_dir():
        print(f"{args.data_dir}: no such folder", file=sys.stderr)
        return 2
    commit = _commit()
    frames = load_frames(args.data_dir, fov_defaults)
    if not frames:
        print(f"{args.data_dir}: no images", file=sys.stderr)
        return 2
    singles = single_extractors(args.max_sources)
    names = [n for n in EXTRACTORS if n in singles or n == "fast batch"]
    timing = time_all(frames, singles, args.repeats, args.max_sources)
    solves = None if args.no_solve else solve_all(frames, timing["outputs"], names)
    given = argv if argv is not None else sys.argv[1:]
    command = "python experiments/extract_bench.py" + "".join(f" {shlex.quote(a)}" for a in given)
    print(write_report(args.out, command, commit, frames, timing, solves, args.match_px, names))
    return 0


if __name__ == "__main__":
    sys.exit(main())
