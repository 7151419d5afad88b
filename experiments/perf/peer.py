"""Section 1: MVDT-SI against tetra3rs on identical sensor-protocol frames (tetra3rs in a pool of one
process per core, repeats interleaved with MVDT-SI's), plus single-frame latency."""

from __future__ import annotations

import hashlib
import os
import statistics
import time
from pathlib import Path

import numpy as np

from .config import ROOT, _table
from .machine import Bench, _cpu_s

# ----------------------------------------------------------------------------------------------
# tetra3rs (one process per core)

_T3_DB = None


def _t3_init(path):
    global _T3_DB
    import tetra3rs

    _T3_DB = tetra3rs.SolverDatabase.load_from_file(path)


def _t3_solve(frames, fov, width, db=None):
    """Solve ``frames`` (list of ``[n, 2|3]`` centred pixel arrays); returns (seconds, per-frame results)."""
    db = db if db is not None else _T3_DB
    out = []
    t0 = time.perf_counter()
    for c in frames:
        r = db.solve_from_centroids(c, fov_estimate_deg=fov, image_width=width, image_height=width)
        if r:
            out.append((np.asarray(r.matched_centroids, dtype=np.int64), np.asarray(r.matched_catalog_ids)))
        else:
            out.append(None)
    return time.perf_counter() - t0, out


def _t3_task(args):
    frames, fov, width = args
    c0 = time.process_time()
    s, out = _t3_solve(frames, fov, width)
    return s, out, time.process_time() - c0


class Tetra3:
    """tetra3rs on the guide catalog: database cached on disk, a pool of one process per core.

    The catalog file is the library's (:func:`mvdt_jax.peers.tetra3rs_adapter.write_gdr3`); the database
    is generated here rather than by ``Tetra3rsDatabase`` because the bench caches it under
    ``--cache-dir`` keyed by the tetra3rs version, times only a fresh build (not the load), and hands
    the file to the worker processes. The solve is the bare ``solve_from_centroids`` with default
    settings, so that only the solver is timed (the library's ``solve`` also orders frames and times
    each one)."""

    def __init__(self, bench: Bench, fov: float):
        import tetra3rs

        from mvdt_jax.peers.tetra3rs_adapter import write_gdr3  # (imports jax: not at module level)

        self.t3, self.fov, self.bench = tetra3rs, float(fov), bench
        cache = Path(bench.cfg.cache_dir) if bench.cfg.cache_dir else ROOT / "outputs" / "bench_cache"
        cache.mkdir(parents=True, exist_ok=True)
        cat = bench.cat
        digest = hashlib.sha1(
            np.ascontiguousarray(cat.unit_vectors).tobytes() + np.ascontiguousarray(cat.magnitudes).tobytes()
        ).hexdigest()[:8]
        stem = f"{cat.name}-{digest}"
        gdr3 = cache / f"{stem}.gdr3.bin"
        if not gdr3.exists():  # the library's writer (ids = our catalog ids, no proper motion), atomically
            tmp = gdr3.with_suffix(".tmp")
            write_gdr3(cat, tmp)
            os.replace(tmp, gdr3)
        self.path = cache / f"tetra3rs-{tetra3rs.__version__}-{stem}-fov{self.fov:g}.bin"
        self.build_s = None
        if not self.path.exists():
            t = time.perf_counter()
            db = tetra3rs.SolverDatabase.generate_from_gaia(
                str(gdr3), max_fov_deg=self.fov, epoch_proper_motion_year=None
            )
            self.build_s = time.perf_counter() - t
            tmp = self.path.with_name(self.path.name + ".tmp")
            db.save_to_file(str(tmp))
            os.replace(tmp, self.path)
        self.db = tetra3rs.SolverDatabase.load_from_file(str(self.path))
        self.file_bytes = self.path.stat().st_size
        n = bench.cfg.peer_workers or os.cpu_count() or 1
        self.workers = n
        import multiprocessing as mp

        self.pool = mp.get_context("spawn").Pool(n, initializer=_t3_init, initargs=(str(self.path),))

    def close(self):
        self.pool.close()
        self.pool.join()

    def frames(self, xy, valid, truth, brightness: bool):
        """Centred pixel centroids (tetra3rs: origin at the image centre, +y down), optionally with a
        brightness column from the true magnitudes (tetra3rs orders its pattern stars by it)."""
        half = self.bench.cfg.width_px / 2.0
        mag = dict(zip(self.bench.cat.ids.tolist(), self.bench.cat.magnitudes.tolist(), strict=True))
        out = []
        for b in range(xy.shape[0]):
            c = xy[b][valid[b]].astype(np.float64) - half
            if brightness:
                flux = np.array([10.0 ** (-0.4 * mag.get(int(i), 6.0)) for i in truth[b][valid[b]]])
                c = np.column_stack([c, flux])
            out.append(np.ascontiguousarray(c))
        return out

    def run_pool(self, frames):
        """Wall seconds to solve ``frames`` over the pool (contiguous shares), and the results in order."""
        chunks = [list(c) for c in np.array_split(np.arange(len(frames)), self.workers) if len(c)]
        t = time.perf_counter()
        parts = self.pool.map(
            _t3_task, [([frames[i] for i in idx], self.fov, self.bench.cfg.width_px) for idx in chunks]
        )
        wall = time.perf_counter() - t
        results = [r for _, rs, _ in parts for r in rs]
        cpu = sum(c for _, _, c in parts)
        self.last_cores = cpu / max(wall, 1e-12)
        return wall, len(frames) / max(cpu, 1e-12), results  # frames per CPU-second of the workers

    @staticmethod
    def labels(results, valid):
        lab = np.full(valid.shape, -1, np.int64)
        for b, r in enumerate(results):
            if r is None:
                continue
            idx = np.flatnonzero(valid[b])
            mc, ids = r
            lab[b, idx[mc]] = ids
        return lab


def section_peer(bench: Bench):
    cfg, res, mj = bench.cfg, bench.res, bench.mj
    try:
        import tetra3rs  # noqa: F401

        have_t3 = True
    except ImportError:
        have_t3 = False
        res.note("tetra3rs is not installed (pip install -e '.[peers]'): the peer rows are skipped")
    improved_ok = cfg.improved
    table, lat_rows = [], []
    for fov in cfg.fovs:
        b = cfg.peer_batch
        xy, valid, truth = bench.sensor_maps(fov, b)
        n_max = xy.shape[1]
        t3 = None
        if have_t3:
            t3 = Tetra3(bench, fov)
            res.add("peer", "tetra3rs database", "file_bytes", t3.file_bytes, "B", fov=fov)
            if t3.build_s is not None:
                res.add("peer", "tetra3rs database", "build_s", t3.build_s, "s", fov=fov)
            fr_given = t3.frames(xy, valid, truth, brightness=False)
            fr_bright = t3.frames(xy, valid, truth, brightness=True)
            t3.run_pool(fr_given[: 2 * t3.workers])  # warm the workers (database loaded, code paged in)
        # compile + accuracy of MVDT once, then interleave: MVDT, tetra3rs (given), tetra3rs (brightness)
        call = bench.identify_fn(fov, xy, valid, None)
        m = bench.time_identify(fov, xy, valid, None, label="sensor")
        acc = mj.evaluate(np.asarray(m["out"].labels), truth, valid)
        t_m, t_g, t_b, pc_g, pc_b = list(m["times"]), [], [], [], []
        co_g, co_b, cpu_m, wall_m = [], [], [], []
        res_g = res_b = None
        if t3 is not None:
            for _ in range(max(cfg.repeats, 1)):
                c0, t0 = _cpu_s(), time.perf_counter()
                bench.jax.block_until_ready(call())
                t_m.append(time.perf_counter() - t0)
                cpu_m.append(_cpu_s() - c0)
                wall_m.append(t_m[-1])
                w, pc, res_g = t3.run_pool(fr_given)
                t_g.append(w)
                pc_g.append(pc)
                co_g.append(t3.last_cores)
                w, pc, res_b = t3.run_pool(fr_bright)
                t_b.append(w)
                pc_b.append(pc)
                co_b.append(t3.last_cores)
        if wall_m:  # the interleaved calls' cores (the same load as tetra3rs saw)
            m["cores"] = sum(cpu_m) / sum(wall_m)
        rate = b / statistics.median(t_m)
        bench.main_rate[float(fov)] = rate
        common = dict(fov=fov, protocol="sensor", batch=b, n_max=n_max)
        res.add(
            "peer",
            "MVDT-SI",
            "maps_per_s",
            rate,
            "1/s",
            mode="faithful",
            lam=None,
            repeats=len(t_m),
            **common,
        )
        res.add(
            "peer",
            "MVDT-SI",
            "cores_used",
            m["cores"],
            "",
            mode="faithful",
            lam=None,
            **common,
            note="process CPU time / wall time",
        )
        res.add(
            "peer", "MVDT-SI", "star_accuracy", acc["star_accuracy"], "", mode="faithful", lam=None, **common
        )
        # rows: solver, maps/s, ratio vs fastest tetra3rs, per CPU-second, cores used, star acc, map success,
        # repeats
        rows = [
            {
                "name": f"MVDT-SI faithful λ=N ({bench.jax.local_device_count()} XLA devices)",
                "rate": rate,
                "ratio": None,
                "per_core": rate / m["cores"] if m["cores"] else None,
                "cores": m["cores"],
                "acc": acc["star_accuracy"],
                "succ": acc["map_success"],
                "n": len(t_m),
            }
        ]
        best_t3 = None
        if t3 is not None:
            for name, item, ts, pcs, rr, cos in (
                ("tetra3rs, centroids only (same input)", "tetra3rs", t_g, pc_g, res_g, co_g),
                (
                    "tetra3rs, with brightness (its intended input)",
                    "tetra3rs +brightness",
                    t_b,
                    pc_b,
                    res_b,
                    co_b,
                ),
            ):
                r3 = b / statistics.median(ts)
                a3 = mj.evaluate(Tetra3.labels(rr, valid), truth, valid)
                res.add(
                    "peer",
                    item,
                    "frames_per_s",
                    r3,
                    "1/s",
                    repeats=len(ts),
                    **common,
                    note=f"{t3.workers} processes",
                )
                res.add(
                    "peer",
                    item,
                    "frames_per_cpu_s",
                    statistics.median(pcs),
                    "1/s",
                    **common,
                    note="frames / CPU seconds of the worker processes",
                )
                res.add(
                    "peer",
                    item,
                    "cores_used",
                    statistics.median(cos),
                    "",
                    **common,
                    note="worker CPU time / wall time",
                )
                res.add("peer", item, "star_accuracy", a3["star_accuracy"], "", **common)
                res.add("peer", item, "solved_frames", sum(r is not None for r in rr) / b, "", **common)
                rows.append(
                    {
                        "name": f"{name}, {t3.workers} processes",
                        "rate": r3,
                        "per_core": statistics.median(pcs),
                        "cores": statistics.median(cos),
                        "acc": a3["star_accuracy"],
                        "succ": a3["map_success"],
                        "n": len(ts),
                    }
                )
                if best_t3 is None or r3 > best_t3[1]:
                    best_t3 = (item, r3, ts)
            # paired ratios (same repeat, same load) against the faster tetra3rs variant
            paired = t_m[-len(best_t3[2]) :]
            ratios = [tt / tm for tm, tt in zip(paired, best_t3[2], strict=True)]
            res.add(
                "peer",
                "MVDT-SI / fastest tetra3rs",
                "ratio",
                statistics.median(ratios),
                "",
                mode="faithful",
                lam=None,
                repeats=len(ratios),
                **common,
                note=f"vs {best_t3[0]}; median of paired repeats; target >= 2",
            )
            rows[0]["ratio"] = statistics.median(ratios)
            for r in rows[1:]:
                r["ratio"] = r["rate"] / best_t3[1]
            best_row = max(rows[1:], key=lambda r: r["rate"])
            if rows[0]["per_core"] and best_row["per_core"]:
                res.add(
                    "peer",
                    "MVDT-SI / fastest tetra3rs",
                    "ratio_per_cpu_s",
                    rows[0]["per_core"] / best_row["per_core"],
                    "",
                    mode="faithful",
                    lam=None,
                    **common,
                    note="maps per CPU-second / frames per CPU-second (robust to other jobs' load)",
                )
        if improved_ok:
            mi = bench.time_identify(
                fov, xy, valid, None, mode="improved", label="sensor improved"
            )
            ai = mj.evaluate(np.asarray(mi["out"].labels), truth, valid)
            ri = mi["maps_per_s"]
            res.add(
                "peer",
                "MVDT-SI",
                "maps_per_s",
                ri,
                "1/s",
                mode="improved",
                lam=None,
                repeats=len(mi["times"]),
                **common,
            )
            res.add(
                "peer",
                "MVDT-SI",
                "star_accuracy",
                ai["star_accuracy"],
                "",
                mode="improved",
                lam=None,
                **common,
            )
            rr = ri / best_t3[1] if best_t3 else None
            if rr is not None:
                res.add(
                    "peer",
                    "MVDT-SI improved / fastest tetra3rs",
                    "ratio",
                    rr,
                    "",
                    mode="improved",
                    lam=None,
                    **common,
                    note="improved median / fastest tetra3rs median (not interleaved)",
                )
            rows.insert(
                1,
                {
                    "name": f"MVDT-SI improved λ=N ({bench.jax.local_device_count()} XLA devices)",
                    "rate": ri,
                    "ratio": rr,
                    "per_core": ri / mi["cores"] if mi["cores"] else None,
                    "cores": mi["cores"],
                    "acc": ai["star_accuracy"],
                    "succ": ai["map_success"],
                    "n": len(mi["times"]),
                },
            )
        else:
            rows.insert(1, {"name": "MVDT-SI improved λ=N: skipped (see notes)"})
        # the same identifier with other options (MVDTConfig / RunOptions fields; no library change)
        for ov in cfg.peer_overrides:
            ov = dict(ov)
            ov_mode = ov.pop("mode", "faithful")
            if ov_mode != "faithful" and not improved_ok:
                continue
            tag = ", ".join(f"{k}={v}" for k, v in ov.items())
            mo = bench.time_identify(
                fov, xy, valid, None, mode=ov_mode, label=f"sensor {tag}", **ov
            )
            ao = mj.evaluate(np.asarray(mo["out"].labels), truth, valid)
            same = bool(
                np.array_equal(
                    np.asarray(mo["out"].labels),
                    np.asarray((m if ov_mode == "faithful" else mi)["out"].labels),
                )
            )
            ro = mo["maps_per_s"]
            res.add(
                "peer",
                f"MVDT-SI {tag}",
                "maps_per_s",
                ro,
                "1/s",
                mode=ov_mode,
                lam=None,
                repeats=len(mo["times"]),
                **common,
                note=f"override {tag}; labels identical: {same}",
            )
            if best_t3:
                res.add(
                    "peer",
                    f"MVDT-SI {tag} / fastest tetra3rs",
                    "ratio_override",
                    ro / best_t3[1],
                    "",
                    mode=ov_mode,
                    lam=None,
                    **common,
                    note="override median / fastest tetra3rs median",
                )
            rows.append(
                {
                    "name": f"MVDT-SI {ov_mode} λ=N with `{tag}` "
                    f"(override; labels {'identical' if same else 'DIFFER'})",
                    "rate": ro,
                    "ratio": ro / best_t3[1] if best_t3 else None,
                    "per_core": ro / mo["cores"] if mo["cores"] else None,
                    "cores": mo["cores"],
                    "acc": ao["star_accuracy"],
                    "succ": ao["map_success"],
                    "n": len(mo["times"]),
                }
            )
        for r in rows:
            table.append(
                [f"{fov:g}°", r["name"]]
                + [r.get(k) for k in ("rate", "ratio", "per_core", "cores", "acc", "succ")]
                + [r.get("n")]
            )
        # single-frame latency
        if cfg.latency:
            m1 = bench.time_identify(fov, xy[:1], valid[:1], None, label="latency")
            res.add(
                "peer",
                "MVDT-SI latency",
                "latency_s",
                m1["median_s"],
                "s",
                fov=fov,
                protocol="sensor",
                mode="faithful",
                lam=None,
                batch=1,
                n_max=n_max,
                repeats=len(m1["times"]),
            )
            lat = [["MVDT-SI faithful λ=N (batch 1)", m1["median_s"] * 1e3, None, len(m1["times"])]]
            if t3 is not None:
                nf = min(cfg.latency_frames, b)
                for name, fr in (
                    ("tetra3rs, centroids only", fr_given),
                    ("tetra3rs, with brightness", fr_bright),
                ):
                    per = []
                    for c in fr[:nf]:
                        s, _ = _t3_solve([c], fov, cfg.width_px, db=t3.db)
                        per.append(s)
                    item = "tetra3rs latency" + (" +brightness" if "brightness" in name else "")
                    res.add(
                        "peer",
                        item,
                        "latency_s",
                        statistics.median(per),
                        "s",
                        fov=fov,
                        protocol="sensor",
                        batch=1,
                        repeats=nf,
                        note="median over frames, one process",
                    )
                    res.add(
                        "peer",
                        item,
                        "latency_mean_s",
                        statistics.mean(per),
                        "s",
                        fov=fov,
                        protocol="sensor",
                        batch=1,
                        repeats=nf,
                    )
                    lat.append(
                        [name + " (1 process)", statistics.median(per) * 1e3, statistics.mean(per) * 1e3, nf]
                    )
            lat_rows += [[f"{fov:g}°"] + r for r in lat]
        if t3 is not None:
            t3.close()
    res.section(
        "## 1. vs the fastest peer: tetra3rs on identical sensor-protocol frames\n\n"
        f'Frames: `mj.simulate(db, key, {cfg.peer_batch}, protocol="sensor", sigma=0, phi=0, '
        f"width_px={cfg.width_px}, noise_px={cfg.noise_px})`, catalog {cfg.catalog}; MVDT-SI gets "
        "`mj.solve(mj.MVDT.faithful(), db, xy, valid)` (λ=N) on host arrays (the public call, host checks "
        "and transfer included; told nothing of the camera); tetra3rs gets the same centroids (centred, "
        "FOV given, default solve settings) on a database generated from the same guide catalog, one "
        "process per core. "
        "MVDT-SI and tetra3rs repeats are interleaved; the ratio is the median of paired ratios "
        "against the faster tetra3rs variant. Target: ratio ≥ 2.\n\n"
        + _table(
            [
                "FOV",
                "solver",
                "maps/s",
                "ratio vs fastest tetra3rs",
                "per CPU-second",
                "cores used",
                "star acc.",
                "map success",
                "repeats",
            ],
            table,
        )
    )
    if lat_rows:
        res.section(
            "**Single-frame latency** (MVDT-SI: batch 1 through the public call, median; tetra3rs: "
            "one frame per call in this process, median and mean over frames):\n\n"
            + _table(["FOV", "solver", "median ms", "mean ms", "n"], lat_rows)
        )
