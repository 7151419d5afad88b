"""Section 5: maps/s against batch size, n_max and lambda (sensor protocol, first FOV, faithful)."""

from __future__ import annotations

import math

import numpy as np

from .config import _fmt, _lam_str, _table
from .figures import _scaling_figures
from .machine import Bench


def section_scaling(bench: Bench):
    cfg, res = bench.cfg, bench.res
    fov = cfg.fovs[0]
    db = bench.db(fov)
    pts = []  # (sweep, x, maps/s, compile, repeats, note)
    rate0 = bench.main_rate.get(float(fov))

    def point(sweep, x, xy, valid, lam, est_rate=None):
        b = xy.shape[0]
        reps = cfg.repeats
        if est_rate:  # fewer repeats for a slow point; skip it only when 1 repeat would not fit
            per_call = b / est_rate
            reps = min(cfg.repeats, int(cfg.max_point_s / per_call) - 1)
            if reps < 1:
                note = f"skipped: projected {2 * per_call:.0f} s > max_point_s={cfg.max_point_s:g}"
                res.note(f"scaling {sweep}={x}: {note}")
                pts.append((sweep, x, None, None, 0, note))
                return None
        m = bench.time_identify(fov, xy, valid, lam, label=f"scaling {sweep}", repeats=reps)
        common = dict(fov=fov, protocol="sensor", mode="faithful", lam=lam, batch=b, n_max=xy.shape[1])
        res.add(
            "scaling",
            sweep,
            "maps_per_s",
            m["maps_per_s"],
            "1/s",
            repeats=len(m["times"]),
            **common,
            note=f"x={x}",
        )
        pts.append(
            (
                sweep,
                x,
                m["maps_per_s"],
                m["compile_s"] if m["fresh"] else None,
                len(m["times"]),
                f"cores {_fmt(m['cores'])}",
            )
        )
        return m["maps_per_s"]

    big = max(max(cfg.scaling_batches), cfg.scaling_batch)
    xy_all, valid_all, _ = bench.sensor_maps(fov, big, seed_offset=7)
    est = rate0
    for b in cfg.scaling_batches:
        r = point("batch", b, xy_all[:b], valid_all[:b], None, est_rate=est if b > 64 else None)
        if r:
            est = r
    nv = int(valid_all.sum(1).max())
    n_cap = xy_all.shape[1]
    for spec in cfg.scaling_n_max:
        nm = {"tight": int(8 * math.ceil(nv / 8)), "capacity": db.capacity}.get(spec, spec)
        nm = int(nm)
        if nm < nv:
            res.note(f"scaling n_max={nm} < the largest frame ({nv} points): skipped")
            continue
        xy = (
            xy_all[: cfg.scaling_batch, :nm]
            if nm <= n_cap
            else np.pad(xy_all[: cfg.scaling_batch], ((0, 0), (0, nm - n_cap), (0, 0)))
        )
        valid = (
            valid_all[: cfg.scaling_batch, :nm]
            if nm <= n_cap
            else np.pad(valid_all[: cfg.scaling_batch], ((0, 0), (0, nm - n_cap)))
        )
        e = rate0 * (n_cap / nm) ** 2 if rate0 else None
        point("n_max", f"{nm} ({spec})" if isinstance(spec, str) else nm, xy, valid, None, est_rate=e)
    for lam in cfg.scaling_lams:
        point(
            "lambda",
            _lam_str(lam),
            xy_all[: cfg.scaling_batch],
            valid_all[: cfg.scaling_batch],
            lam,
            est_rate=rate0,
        )
    md = (
        f"## 5. Scaling (sensor protocol {fov:g}°, faithful; λ=N and n_max = the tight padding "
        f"({int(8 * math.ceil(nv / 8))}: the largest frame rounded up to 8; capacity {db.capacity}) "
        "unless swept; "
        f"n_max and λ sweeps at batch {cfg.scaling_batch}; the largest frame holds {nv} points)\n\n"
        + _table(
            ["sweep", "value", "maps/s", "compile s", "repeats", "note"],
            [[s, str(x), r, c, n, note] for s, x, r, c, n, note in pts],
        )
    )
    if cfg.figures:
        md += "\n" + "\n".join(f"![{p}](../figures/{p})" for p in _scaling_figures(bench, pts, fov)) + "\n"
    res.section(md)
