"""Label drift between two versions of the library (for performance work: "labels unchanged?").

    python experiments/ab/labels.py run base.npz                      # this checkout's library
    PYTHONPATH=/path/to/old/checkout python experiments/ab/labels.py run old.npz
    python experiments/ab/labels.py compare old.npz base.npz
    python -m experiments.ab.labels compare old.npz base.npz          # the same, as a module

``run`` identifies 1024 simulated maps (seed 7, σ = φ = 2) in each of 16 configurations -- FOV 12/16°,
sensor (1024 px, 0.5 px noise) and paper protocol, faithful and improved, λ = N and 5 (key 3) -- and
saves labels, truth and fit RMS, with the path of the ``mvdt_jax`` it used. ``compare`` prints, per
configuration, the maps whose labels differ, correct and wrong labels of each file, and totals. Nothing
here is timed.

Which library ``run`` measures is Python's import order: as a script, the ``PYTHONPATH`` checkout comes
before this (installed) one. ``python -m`` from a checkout's root puts that folder first instead, so an
old checkout on ``PYTHONPATH`` would be shadowed: ``run`` refuses when ``PYTHONPATH`` names a checkout
whose ``mvdt_jax`` is not the one imported (use the script form for an old checkout).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

FOVS = (12.0, 16.0)
PROTOCOLS = ("sensor", "paper")
MODES = ("faithful", "improved")
LAMS = (None, 5)


def check_library(lib_dir: Path, pythonpath: str | None = None) -> None:
    """Refuse (``SystemExit``) when ``$PYTHONPATH`` names a folder holding an ``mvdt_jax`` package that
    is not ``lib_dir``, the one imported (see the module docstring)."""
    pythonpath = os.environ.get("PYTHONPATH", "") if pythonpath is None else pythonpath
    for entry in filter(None, pythonpath.split(os.pathsep)):
        cand = Path(entry).resolve() / "mvdt_jax"
        if (cand / "__init__.py").is_file():
            if cand != Path(lib_dir).resolve():
                raise SystemExit(f"PYTHONPATH names {cand}, but {lib_dir} was imported (python -m from a "
                                 "checkout's root puts that first): run python experiments/ab/labels.py")
            return


def run(out: Path, n_maps: int = 1024):
    import mvdt_jax as mj

    check_library(Path(mj.__file__).parent)
    saved = {}
    cat = mj.load_catalog()
    for fov in FOVS:
        db = mj.build_database(cat, fov)
        for proto in PROTOCOLS:
            kw = dict(width_px=1024, noise_px=0.5) if proto == "sensor" else {}
            maps = mj.simulate(db, 7, n_maps, protocol=proto, sigma=2, phi=2, **kw)
            xy, valid = np.asarray(maps.xy), np.asarray(maps.valid)
            for mode in MODES:
                for lam in LAMS:
                    res = mj.identify(db, xy, valid, lam=lam, mode=mode, key=3)
                    name = f"{fov:g}deg_{proto}_{mode}_lam{'N' if lam is None else lam}"
                    saved[name + ".labels"] = np.asarray(res.labels)
                    saved[name + ".rms"] = np.asarray(res.rms_arcsec)
                    saved[name + ".truth"] = np.asarray(maps.truth)
                    print(name, flush=True)
    saved["library"] = np.array(str(Path(mj.__file__).parent))
    np.savez_compressed(out, **saved)
    print(f"wrote {out} (library {saved['library']})")


def compare(a_path: Path, b_path: Path):
    for path in (a_path, b_path):
        if not Path(path).is_file():
            raise SystemExit(f"{path}: no such file (make it: python experiments/ab/labels.py run {path})")
    a, b = np.load(a_path), np.load(b_path)
    names = sorted({k.rsplit(".", 1)[0] for k in a.files if k.endswith(".labels")})
    tot = np.zeros(4, dtype=np.int64)
    print(f"A = {a_path} ({a['library']}), B = {b_path} ({b['library']})")
    print(f"{'configuration':36s} {'maps differ':>11s} {'correct A':>10s} {'correct B':>10s} "
          f"{'wrong A':>8s} {'wrong B':>8s}")
    for n in names:
        la, lb, t = a[n + ".labels"], b[n + ".labels"], a[n + ".truth"]
        if la.shape != lb.shape or not np.array_equal(t, b[n + ".truth"]):
            print(f"{n:36s} different maps: not comparable")
            continue
        row = [((la == t) & (t >= 0)).sum(), ((lb == t) & (t >= 0)).sum(),
               ((la != t) & (la >= 0)).sum(), ((lb != t) & (lb >= 0)).sum()]
        tot += row
        print(f"{n:36s} {int((la != lb).any(1).sum()):11d} {row[0]:10d} {row[1]:10d} {row[2]:8d} {row[3]:8d}")
    print(f"{'total':36s} {'':11s} {tot[0]:10d} {tot[1]:10d} {tot[2]:8d} {tot[3]:8d}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("out", type=Path)
    r.add_argument("--maps", type=int, default=1024)
    c = sub.add_parser("compare")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    args = p.parse_args(argv)
    if args.cmd == "run":
        run(args.out, args.maps)
    else:
        compare(args.a, args.b)


if __name__ == "__main__":
    main()
