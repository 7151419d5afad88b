"""Worker run by cedar-solve's own interpreter (see :mod:`mvdt_jax.peers.cedar_adapter`).

Standalone on purpose: it imports only numpy and cedar-solve's ``tetra3`` (never ``mvdt_jax``, whose
JAX needs numpy 2). Usage::

    <cedar python> cedar_worker.py build CATALOG.npz FOV_DEG DB_OUT.npz
    <cedar python> cedar_worker.py solve DB.npz FRAMES.npz RESULTS.npz

``CATALOG.npz``: ``ids, ra_deg, dec_deg, mag``; written as a Hipparcos ``hip_main.dat``-style file
(the pipe-separated format cedar-solve reads; only the id, magnitude and position fields are filled)
and turned into a database with ``generate_database(max_fov=FOV)``.
``FRAMES.npz``: ``offsets [B+1]`` into ``yx [M, 2]`` (pixels from the top-left corner, (row, col), in
the order to pass), ``size`` (height, width), ``fov``. ``RESULTS.npz``: per frame ``status``, ``t_solve``
(ms), ``attitude [B, 4]`` (RA, Dec, roll, FOV in degrees as cedar-solve reports them; NaN when not
solved) and ``match_offsets [B+1]`` into ``match_index`` (row in the frame) / ``match_id``.
"""

import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def build(catalog_npz, fov, out):
    import tetra3

    c = np.load(catalog_npz)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "hip_main.dat"
        with open(path, "w") as f:
            for i, ra, dec, m in zip(c["ids"], c["ra_deg"], c["dec_deg"], c["mag"], strict=True):
                fields = [""] * 14
                fields[0] = "H"
                fields[1] = str(int(i))
                fields[5] = f"{float(m):.3f}"
                fields[8] = f"{float(ra):.10f}"
                fields[9] = f"{float(dec):.10f}"
                fields[12] = "0"
                fields[13] = "0"
                f.write("|".join(fields) + "\n")
        t3 = tetra3.Tetra3(load_database=None)
        t0 = time.time()
        t3.generate_database(
            max_fov=float(fov), star_catalog=str(path), epoch_proper_motion=None, save_as=str(out)
        )
        print(f"built in {time.time() - t0:.1f} s", flush=True)


def solve(db_npz, frames_npz, out):
    import tetra3

    t3 = tetra3.Tetra3(load_database=str(db_npz))
    fr = np.load(frames_npz)
    offs, yx, size, fov = fr["offsets"], fr["yx"], tuple(int(s) for s in fr["size"]), float(fr["fov"])
    timeout = int(fr["timeout_ms"]) if "timeout_ms" in fr else 5000
    status, tsolve, m_off, m_idx, m_id, att = [], [], [0], [], [], []
    for b in range(len(offs) - 1):
        p = yx[offs[b] : offs[b + 1]]
        if len(p) < 4:
            status.append("too_few")
            tsolve.append(0.0)
            att.append([np.nan] * 4)
            m_off.append(m_off[-1])
            continue
        r = t3.solve_from_centroids(p, size, fov_estimate=fov, solve_timeout=timeout, return_matches=True)
        ok = r.get("RA") is not None
        status.append(str(r.get("status", "MATCH_FOUND" if ok else "NO_MATCH")))
        tsolve.append(float(r.get("T_solve", 0.0)))
        keys = ("RA", "Dec", "Roll", "FOV")
        att.append([float(r[k]) if ok and r.get(k) is not None else np.nan for k in keys])
        if ok:
            mc = np.asarray(r["matched_centroids"], np.float64).reshape(-1, 2)
            ids = np.asarray(r["matched_catID"]).reshape(-1)
            d = np.abs(p[None, :, :] - mc[:, None, :]).sum(-1)
            rows = d.argmin(axis=1)
            good = d[np.arange(len(mc)), rows] < 1e-3
            m_idx.extend(rows[good].tolist())
            m_id.extend(ids[good].astype(np.int64).tolist())
        m_off.append(len(m_idx))
    np.savez(
        out,
        status=np.array(status),
        t_solve=np.array(tsolve),
        attitude=np.array(att, np.float64).reshape(-1, 4),
        match_offsets=np.array(m_off, np.int64),
        match_index=np.array(m_idx, np.int64),
        match_id=np.array(m_id, np.int64),
    )


if __name__ == "__main__":
    if sys.argv[1] == "build":
        build(sys.argv[2], float(sys.argv[3]), sys.argv[4])
    elif sys.argv[1] == "solve":
        solve(sys.argv[2], sys.argv[3], sys.argv[4])
    else:
        raise SystemExit(f"unknown command {sys.argv[1]!r}")
