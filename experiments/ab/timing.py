"""Interleaved A/B timing of two versions of the library, in one process.

    python experiments/ab/timing.py /path/to/old/checkout                # old against this checkout
    python experiments/ab/timing.py OLD NEW --fov 16 --mode faithful --mode "improved buckets=1"
    python -m experiments.ab.timing OLD                                  # the same, as a module

Each checkout's ``mvdt_jax`` is copied under a private name (``mvdt_ab0``, ``mvdt_ab1``; the package
uses relative imports only; no ``PYTHONPATH`` needed), both build their database and identify the same
512 sensor-protocol frames (1024 px, 0.5 px noise; ``--protocol paper``: paper-protocol maps; padded to
the largest frame rounded up to 8), compiled first, then timed in alternation; the speed ratio is the
median of the paired ratios. On a shared machine sequential runs moved by 15-30 % here, paired ratios
by a few %. Compare labels with ``experiments/ab/labels.py``. (This module is ``timing``, not ``time``:
as a script, its folder comes first on ``sys.path`` and would shadow the standard library's ``time``.)
"""

from __future__ import annotations

import argparse
import atexit
import importlib
import math
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def load_versions(checkouts):
    tmp = Path(tempfile.mkdtemp(prefix="mvdt_ab_"))
    atexit.register(shutil.rmtree, tmp, True)
    mods = []
    for i, c in enumerate(checkouts):
        src = Path(c) / "mvdt_jax"
        if not (src / "__init__.py").is_file():
            raise SystemExit(f"{c}: no mvdt_jax package there")
        shutil.copytree(src, tmp / f"mvdt_ab{i}", ignore=shutil.ignore_patterns("__pycache__"))
    sys.path.insert(0, str(tmp))
    for i in range(len(checkouts)):
        mods.append(importlib.import_module(f"mvdt_ab{i}"))
    return mods


def parse_variant(text: str):
    """``"improved buckets=1 lam=5"`` -> ("improved", {"buckets": 1, "lam": 5})."""
    mode, *rest = text.split()
    kw = {}
    for item in rest:
        if "=" not in item:
            raise SystemExit(f"--mode {text!r}: options are key=value (e.g. buckets=1), got {item!r}")
        k, v = item.split("=", 1)
        kw[k] = None if v == "N" else int(v) if v.lstrip("-").isdigit() else float(v)
    return mode, kw


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("old", type=Path)
    p.add_argument("new", type=Path, nargs="?", default=ROOT)
    p.add_argument("--fov", type=float, default=12.0)
    p.add_argument("--maps", type=int, default=512)
    p.add_argument("--protocol", choices=("sensor", "paper"), default="sensor",
                   help="sensor frames (1024 px, 0.5 px noise; default) or the paper's protocol")
    p.add_argument("--pairs", type=int, default=12)
    p.add_argument("--mode", action="append", help='"faithful" (default), "improved", "improved buckets=1"')
    args = p.parse_args(argv)
    import jax

    old, new = load_versions([args.old, args.new])
    cat = old.load_catalog()
    dbs = [m.build_database(cat, args.fov) for m in (old, new)]
    sensor = dict(width_px=1024, noise_px=0.5) if args.protocol == "sensor" else {}
    # B's frames: physical (docs/ALGORITHM.md §3.1), which every version takes as they are (older ones
    # with their default y_down=False, newer ones with their default parity)
    sim = new.simulate(dbs[1], 1000, args.maps, protocol=args.protocol, sigma=0, phi=0, **sensor)
    xy, valid = np.asarray(sim.xy), np.asarray(sim.valid)
    n = min(xy.shape[1], max(8, 8 * math.ceil(int(valid.sum(1).max()) / 8)))
    xy, valid = xy[:, :n], valid[:, :n]
    print(f"A = {args.old}, B = {args.new}; {args.maps} {args.protocol} maps at {args.fov:g} deg, N = {n}, "
          f"{jax.local_device_count()} device(s)")
    for text in args.mode or ["faithful"]:
        mode, kw = parse_variant(text)
        calls = [lambda m=m, db=db, mode=mode, kw=kw: m.identify(db, xy, valid, mode=mode, key=0, **kw)
                 for m, db in zip((old, new), dbs, strict=True)]
        for c in calls:
            jax.block_until_ready(c())
        times = [[], []]
        for _ in range(args.pairs):
            for i, c in enumerate(calls):
                t0 = time.perf_counter()
                jax.block_until_ready(c())
                times[i].append(time.perf_counter() - t0)
        ratio = [a / b for a, b in zip(times[0], times[1], strict=True)]
        q1, q3 = np.quantile(ratio, [0.25, 0.75])
        print(f"{text:32s} A {args.maps / statistics.median(times[0]):8.0f} maps/s   "
              f"B {args.maps / statistics.median(times[1]):8.0f} maps/s   "
              f"B/A speed {statistics.median(ratio):.3f} (quartiles {q1:.3f}-{q3:.3f}, {args.pairs} pairs)")


if __name__ == "__main__":
    main()
