"""Section 3: database build time and bytes, compile time per shape (collected by every section so far),
and the peak memory of a child process running one MVDT-SI identification."""

from __future__ import annotations

import os
import statistics
import time
from pathlib import Path

import numpy as np

from .child import run_child
from .config import PAPER_DB_BYTES, ROOT, _table
from .machine import Bench


def section_resources(bench: Bench):
    cfg, res, mj = bench.cfg, bench.res, bench.mj
    ident = mj.MVDT.faithful()
    rows = []
    for fov in cfg.fovs:
        times = []
        for _ in range(max(1, cfg.db_repeats)):
            t = time.perf_counter()
            db = ident.build_database(bench.cat, fov)
            bench.jax.block_until_ready(db)
            times.append(time.perf_counter() - t)
        d = {**db.describe(), "bytes_matching": ident.database_bytes(db)}
        tb = statistics.median(times)
        res.add(
            "resources", "database", "build_s", tb, "s", fov=fov, repeats=len(times), note="target < 10 s"
        )
        for k in ("bytes_matching", "bytes_verification", "bytes_all"):
            res.add("resources", "database", k, d[k], "B", fov=fov)
        res.add("resources", "database", "capacity", d["capacity"], "", fov=fov)
        rows.append(
            [
                f"{fov:g}°",
                tb,
                d["bytes_matching"],
                d["bytes_matching"] / PAPER_DB_BYTES,
                d["bytes_verification"],
                d["bytes_all"],
                d["capacity"],
            ]
        )
    md = (
        "## 3. Compile time, memory, database\n\n"
        "**Database** (build: `mj.MVDT.faithful().build_database`, median of repeats; bytes: the "
        'identifier\'s `database_bytes(db)` (= `db.nbytes("matching")`) and `db.describe()`; targets: build '
        "< 10 s, matching ≤ 0.44 MB = 440,000 B):\n\n"
        + _table(
            ["FOV", "build s", "matching B", "matching / paper", "verification B", "all B", "capacity M"],
            rows,
        )
    )
    # compile times collected by every section so far
    comp = [r for r in res.rows if r["metric"] == "compile_s"]
    comp_cpu = [r for r in res.rows if r["metric"] == "compile_cpu_s"]
    if comp:
        md += (
            "\n**Compile time per shape** (first call minus the median steady call, wall clock and this "
            "process's CPU time -- XLA compiles on about one core, so the CPU time is what an unloaded core "
            "would take; shapes compiled once in this run; target < 10 s):\n\n"
            + _table(
                ["FOV", "protocol/use", "mode", "λ", "batch", "n_max", "compile s (wall)", "compile s (CPU)"],
                [
                    [
                        f"{r['fov_deg']:g}°",
                        r["note"],
                        r["mode"],
                        r["lam"],
                        r["batch"],
                        r["n_max"],
                        r["value"],
                        c["value"],
                    ]
                    for r, c in zip(comp, comp_cpu, strict=True)
                ],
            )
        )
    if cfg.memory:
        mrows = []
        cache = Path(cfg.cache_dir) if cfg.cache_dir else ROOT / "outputs" / "bench_cache"
        cache.mkdir(parents=True, exist_ok=True)
        for fov in cfg.memory_fovs:
            # frames made here (capacity padding, the simulator's default: the worst case), so that the
            # child's peak is the identify call's, not the simulator's
            xy_m, valid_m, _ = bench._sensor_maps(fov, cfg.memory_batch)
            frames = cache / f"memory_frames_{os.getpid()}_{fov:g}.npz"
            np.savez(frames, xy=xy_m, valid=valid_m)
            del xy_m, valid_m
            out = run_child(
                "memory",
                {
                    "frames": str(frames),
                    "fov": fov,
                    "batch": cfg.memory_batch,
                    "catalog": cfg.catalog,
                    "seed": cfg.seed,
                    "width_px": cfg.width_px,
                    "noise_px": cfg.noise_px,
                },
            )
            frames.unlink(missing_ok=True)
            if "error" in out:
                res.note(f"memory child at {fov:g}° failed: {out['error']}")
                continue
            common = dict(
                fov=fov,
                protocol="sensor",
                mode="faithful",
                lam=None,
                batch=cfg.memory_batch,
                n_max=out.get("n_max"),
            )
            res.add(
                "resources", "memory", "peak_rss_bytes", out["peak_rss"], "B", **common, note="target < 4 GB"
            )
            res.add("resources", "memory", "rss_before_identify_bytes", out["rss_before"], "B", **common)
            if out.get("device_peak") is not None:
                res.add("resources", "memory", "device_peak_bytes", out["device_peak"], "B", **common)
            mrows.append(
                [
                    f"{fov:g}°",
                    cfg.memory_batch,
                    out["n_max"],
                    out["peak_rss"] / 1e9,
                    out["rss_before"] / 1e9,
                    (out["peak_rss"] - out["rss_before"]) / 1e9,
                    None if out.get("device_peak") is None else out["device_peak"] / 1e9,
                ]
            )
        if mrows:
            md += (
                "\n**Peak memory** of a child process that builds the database, loads sensor frames "
                "(padded to "
                "the database capacity, the simulator's default: the worst case) and runs one "
                "`mj.solve(mj.MVDT.faithful(), ...)` (λ=N) on them (`VmHWM` of the child; target < 4 GB):\n\n"
                + _table(
                    [
                        "FOV",
                        "batch",
                        "n_max",
                        "peak RSS GB",
                        "before identify GB",
                        "identify adds GB",
                        "device peak GB",
                    ],
                    mrows,
                )
            )
    res.section(md)
