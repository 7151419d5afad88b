"""The ``gaia`` catalog's numbers: load time, cross-match counts, star counts per depth, and the guide
databases it gives (build time, capacity, bytes, peak memory), written to ``results/tables/gaia_catalog.md``.

    python experiments/gaia_depths.py                      # every FOV x depth of the table
    python experiments/gaia_depths.py --fov 6 --depth 7.5  # some of them
    python experiments/gaia_depths.py --max-slots-gb 3     # skip builds whose neighbour table is larger

Each database is built in its own process (``--one FOV DEPTH``), so its time and peak memory (``ru_maxrss``)
are its own; the default ``skip_ranks=4`` is used and nothing is cached on disk.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
FOVS = (6.0, 11.4)
DEPTHS = (7.5, 8.0, 8.5, 9.0)
COUNT_DEPTHS = (6.0, 7.0, 7.5, 8.0, 8.5, 9.0, 9.5, 10.0)


def _estimated_capacity(cat, fov_deg: float) -> int:
    """Largest neighbourhood (the star included) on a cone of the database's radius: close to the
    database's capacity (its test is on the tangent plane), to skip builds too large for the machine."""
    from scipy.spatial import cKDTree

    from mvdt_jax.geometry import fov_radius_tan

    ang = np.arctan(fov_radius_tan(fov_deg))
    n = cKDTree(cat.unit_vectors).query_ball_point(cat.unit_vectors, 2 * np.sin(ang / 2), return_length=True)
    return int(n.max())


def one(fov: float, depth: float) -> dict:
    import mvdt_jax as mj

    t0 = time.perf_counter()
    cat = mj.load_catalog("gaia", mag_limit=depth)
    t_load = time.perf_counter() - t0
    t0 = time.perf_counter()
    db = mj.build_database(cat, fov_deg=fov)
    t_build = time.perf_counter() - t0
    return {"fov": fov, "depth": depth, "stars": len(cat), "load_s": t_load, "build_s": t_build,
            "capacity": int(db.capacity), "mb_all": db.nbytes("all") / 1e6,
            "mb_matching": db.nbytes("matching") / 1e6, "mb_verification": db.nbytes("verification") / 1e6,
            "mb_skip": db.nbytes("skip") / 1e6,
            "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6}


def counts() -> dict:
    from scipy.spatial.transform import Rotation

    import mvdt_jax as mj
    from mvdt_jax import gaia
    from mvdt_jax.geometry import radec_to_unit, tangent_basis

    t0 = time.perf_counter()
    full = mj.load_catalog("gaia", mag_limit=99.0)
    t_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    mj.load_catalog("gaia", mag_limit=9.0)
    t_again = time.perf_counter() - t0
    out = {"load_first_s": t_first, "load_cached_s": t_again, "crossmatch": full.info["crossmatch"],
           "rows_in_file": int(len(gaia.read_gaia_file())), "depths": {}}
    for d in COUNT_DEPTHS:
        g = mj.load_catalog("gaia", mag_limit=d)
        h = mj.load_catalog("hipparcos", mag_limit=d)
        out["depths"][d] = {"gaia": len(g), "hip_ids": int(np.sum(g.ids < gaia.GAIA_ID_OFFSET)),
                            "hipparcos": len(h)}
    # chance pairs of the 1" and 3" passes: Hipparcos positions moved 60" in a random direction each
    rec = gaia.read_gaia_file()
    vg = radec_to_unit(np.asarray(rec["ra"], float), np.asarray(rec["dec"], float))
    h = mj.load_catalog("hipparcos", mag_limit=99.0, epoch_yr=gaia.GAIA_EPOCH_YR)
    rng = np.random.default_rng(0)
    e1, e2 = tangent_basis(h.unit_vectors)
    th = rng.uniform(0, 2 * np.pi, len(h))
    axis = np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2  # rotate each star about this axis
    moved = Rotation.from_rotvec(axis * np.deg2rad(60 / 3600)).apply(h.unit_vectors)
    for r in (gaia.MATCH_RADIUS_ARCSEC, gaia.BINARY_RADIUS_ARCSEC):
        ia, _, _ = gaia._mutual_nearest(moved, vg, r)
        out[f"chance_pairs_{r:g}arcsec"] = int(len(ia))
    return out


def write_table(c: dict, builds: list, path: Path, cmd: str) -> None:
    lines = ["# The `gaia` catalog: counts and guide databases\n", f"Command: `{cmd}`\n",
             f"Rows in the bundled file: {c['rows_in_file']}. Load (read + cross-match, first call in a "
             f"process): {c['load_first_s']:.2f} s; a later depth in the same process: "
             f"{c['load_cached_s'] * 1e3:.0f} ms.\n",
             "Cross-match (`mvdt_jax/gaia.py`): " + ", ".join(f"{k} {v}" for k, v in c["crossmatch"].items())
             + f"; chance pairs with the Hipparcos positions moved 60\" in random directions: "
             f"{c['chance_pairs_1arcsec']} at 1\", {c['chance_pairs_3arcsec']} at 3\" (before the 3\" "
             f"pass's magnitude test).\n",
             "| V <= | gaia stars | of them with HIP ids | hipparcos (V <=) |", "|---|---|---|---|"]
    for d, r in c["depths"].items():
        lines.append(f"| {d:g} | {r['gaia']} | {r['hip_ids']} | {r['hipparcos']} |")
    lines += ["", "Guide databases (`build_database(cat, fov_deg)`, default `skip_ranks=4`; one process "
              "each; bytes = `db.nbytes(part)`):", "",
              "| FOV (deg) | V <= | stars K | capacity M | build (s) | all (MB) | matching (MB) | "
              "verification (MB) | skip (MB) | peak RSS (GB) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for b in builds:
        if "skipped" in b:
            lines.append(f"| {b['fov']:g} | {b['depth']:g} | {b['stars']} | ~{b['capacity_est']} (est.) | "
                         f"not built: {b['skipped']} | | | | | |")
        else:
            lines.append(f"| {b['fov']:g} | {b['depth']:g} | {b['stars']} | {b['capacity']} | "
                         f"{b['build_s']:.1f} | {b['mb_all']:.0f} | {b['mb_matching']:.1f} | "
                         f"{b['mb_verification']:.0f} | {b['mb_skip']:.1f} | {b['peak_rss_gb']:.1f} |")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fov", type=float, nargs="*", default=list(FOVS))
    p.add_argument("--depth", type=float, nargs="*", default=list(DEPTHS))
    p.add_argument("--max-slots-gb", type=float, default=6.0,
                   help="skip a build whose neighbour table (K x M x 16 B, estimated) exceeds this")
    p.add_argument("--one", type=float, nargs=2, metavar=("FOV", "DEPTH"), help=argparse.SUPPRESS)
    p.add_argument("--out", type=Path, default=ROOT / "results" / "tables" / "gaia_catalog.md")
    a = p.parse_args(argv)
    if a.one:
        print(json.dumps(one(*a.one)))
        return
    import mvdt_jax as mj

    c = counts()
    print(json.dumps(c, indent=1), flush=True)
    builds = []
    for fov in a.fov:
        for depth in a.depth:
            cat = mj.load_catalog("gaia", mag_limit=depth)
            m_est = _estimated_capacity(cat, fov)
            gb = len(cat) * m_est * 16 / 1e9
            if gb > a.max_slots_gb:
                builds.append({"fov": fov, "depth": depth, "stars": len(cat), "capacity_est": m_est,
                               "skipped": f"neighbour table ~{gb:.1f} GB > --max-slots-gb "
                                          f"{a.max_slots_gb:g}"})
            else:
                r = subprocess.run([sys.executable, __file__, "--one", str(fov), str(depth)],
                                   capture_output=True, text=True, check=True)
                builds.append(json.loads(r.stdout.strip().splitlines()[-1]))
            print(json.dumps(builds[-1]), flush=True)
    cmd = "python experiments/gaia_depths.py " + " ".join(sys.argv[1:] if argv is None else argv)
    write_table(c, builds, a.out, cmd.strip())
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
