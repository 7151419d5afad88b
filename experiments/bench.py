"""Performance benchmark of MVDT-SI (project issue 6): everything measured side by side in ONE run.

    python experiments/bench.py --quick        # small config, ~1-3 minutes on a 2-core CPU
    python experiments/bench.py                # full run (<= ~15 minutes on a 2-core CPU)
    python experiments/bench.py --quick --out /tmp/bench   # tables/figures somewhere else

Sections (each writes rows of one tidy CSV, ``results/tables/perf.csv``, and a part of
``results/tables/perf.md``; figures go to ``results/figures/perf_*.png``):

1. **peer** -- identical sensor-protocol frames (1024 px, no false/missing stars, 0.5 px noise):
   MVDT-SI lambda=N maps/s against tetra3rs frames/s (one process per core, FOV given), repeats
   interleaved so that both see the same machine load; also improved mode (skipped with a note
   until ``identify(mode="improved")`` exists) and single-frame latency.
2. **paper** -- paper protocol, 12/16 deg, lambda=10 and N: time per map against the paper's.
3. **resources** -- compile time per shape (first call minus steady call), peak memory of a child
   process running one identify at batch 4096, database build time and bytes.
4. **limit** -- this machine's ceiling (float32 matmul FLOP/s, array-copy bytes/s), FLOPs and bytes
   per map for every stage (analytic, from the shapes, and from XLA's cost analysis), the time of
   every stage (small jitted stage functions built from the public kernels) and the achieved fraction.
5. **scaling** -- maps/s against batch size, n_max and lambda (+ figures).
6. **devices** -- the batch sharded over all devices (on a CPU: forced host devices, in a child).

Timing rules: every time is a median of repeats after compilation, with ``jax.block_until_ready``
before the clock is read; the machine may be shared and noisy, so comparisons are ratios measured in
the same run, and the load average is recorded. Nothing here asserts a timing.

The bench measures whatever :func:`mvdt_jax.identify` currently is (a ``PYTHONPATH`` copy of
``mvdt_jax`` wins over the checkout, as in ``experiments/sweep.py``). If the public stage kernels
change signature, the stage profile is skipped with the error in the notes; the rest still runs.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import importlib
import json
import math
import os
import platform
import resource
import shlex
import statistics
import struct
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

PAPER_TIME_S = {(12.0, 10): 0.102, (12.0, None): 0.285, (16.0, 10): 0.112, (16.0, None): 0.483}
PAPER_DB_BYTES = 0.44e6  # "0.44 MB" (read as 10^6 bytes; 0.44 MiB would be 461,373 bytes)
TARGETS = {
    "peer_ratio": 2.0,
    "compile_s": 10.0,
    "peak_rss_bytes": 4e9,
    "db_build_s": 10.0,
    "db_bytes_matching": PAPER_DB_BYTES,
}
CSV_FIELDS = (
    "section",
    "item",
    "fov_deg",
    "protocol",
    "mode",
    "lam",
    "batch",
    "n_max",
    "metric",
    "value",
    "unit",
    "repeats",
    "note",
)


# ----------------------------------------------------------------------------------------------
# configuration


@dataclass
class BenchConfig:
    """Everything a run measures. ``preset(name)`` gives the full, quick and smoke configurations."""

    name: str = "full"
    fovs: tuple = (12.0, 16.0)
    catalog: str = "contest2019"
    seed: int = 0
    repeats: int = 3  # timed calls per throughput number (after the compile call)
    target_s: float = 1.0  # ... and at least this long in total (small batches repeat more)
    max_repeats: int = 30
    # 1. peer
    peer: bool = True
    peer_batch: int = 512
    peer_workers: int = 0  # tetra3rs processes; 0 = one per core (os.cpu_count())
    width_px: int = 1024
    noise_px: float = 0.5
    improved: bool = True
    # identify(**override) rows: the unbucketed kernel beside the default, measured in the same run
    peer_overrides: tuple = ({"buckets": 1}, {"mode": "improved", "buckets": 1})
    latency: bool = True
    latency_frames: int = 1000  # frames whose single-frame tetra3rs time is measured
    # 2. paper
    paper: bool = True
    paper_batch: int = 256
    paper_lams: tuple = (10, None)
    # 3. resources
    resources: bool = True
    memory: bool = True
    memory_batch: int = 4096
    memory_fovs: tuple = (12.0, 16.0)
    db_repeats: int = 3
    # 4. limit
    limit: bool = True
    profile_batch: int = 512
    profile_modes: tuple = ("faithful", "improved")
    xla_cost: bool = True  # XLA cost analysis of every stage (one more compile each)
    ceiling_matmul_n: int = 0  # 0 = by platform (2048 CPU, 8192 GPU)
    ceiling_copy_floats: int = 0  # 0 = by platform (2**26 CPU, 2**28 GPU)
    # 5. scaling (sensor protocol, first fov, lambda=N, faithful unless swept)
    scaling: bool = True
    scaling_batches: tuple = (1, 4, 16, 64, 256, 1024, 4096, 8192)
    scaling_batch: int = 256  # batch of the n_max and lambda sweeps
    scaling_n_max: tuple = ("tight", "capacity", 128)
    scaling_lams: tuple = (1, 5, 10, None)
    max_point_s: float = 75.0  # skip a scaling point projected to take longer (noted)
    # 6. devices
    devices: bool = True
    # output
    out: str = ""  # '' = the repository (results/tables, results/figures)
    cache_dir: str = ""  # '' = outputs/bench_cache (gitignored): tetra3rs databases
    figures: bool = True

    @staticmethod
    def preset(name: str) -> BenchConfig:
        if name == "full":
            return BenchConfig()
        if name == "quick":
            return BenchConfig(
                name="quick",
                fovs=(12.0,),
                peer_batch=256,
                paper_batch=256,
                memory_batch=1024,
                memory_fovs=(12.0,),
                profile_batch=256,
                scaling_batches=(1, 16, 256),
                scaling_batch=256,
                scaling_n_max=("tight", "capacity"),
                scaling_lams=(10, None),
                target_s=1.0,
                max_point_s=30.0,
                latency_frames=256,
                db_repeats=1,
                devices=False,
            )
        if name == "smoke":  # the test: one compiled shape, tiny batches, no child processes
            return BenchConfig(
                name="smoke",
                fovs=(12.0,),
                repeats=2,
                target_s=0.0,
                max_repeats=2,
                peer_batch=4,
                peer_workers=1,
                paper_batch=4,
                paper_lams=(None,),
                memory=False,
                profile_batch=4,
                profile_modes=("faithful",),
                ceiling_matmul_n=128,
                ceiling_copy_floats=1 << 16,
                scaling_batches=(4,),
                scaling_batch=4,
                scaling_n_max=("capacity",),
                scaling_lams=(None,),
                latency=False,
                peer_overrides=(),
                latency_frames=4,
                db_repeats=1,
                devices=False,
                improved=False,
                xla_cost=False,
            )
        raise ValueError(f"unknown preset {name!r}: full | quick | smoke")


# ----------------------------------------------------------------------------------------------
# results


class Results:
    """Tidy rows (-> CSV) plus markdown sections (-> perf.md)."""

    def __init__(self):
        self.rows: list[dict] = []
        self.md: list[str] = []
        self.notes: list[str] = []

    def add(
        self,
        section,
        item,
        metric,
        value,
        unit="",
        *,
        fov=None,
        protocol=None,
        mode=None,
        lam="",
        batch=None,
        n_max=None,
        repeats=None,
        note="",
    ):
        if isinstance(value, float | np.floating) and not math.isfinite(float(value)):
            value = float(value)
        self.rows.append(
            {
                "section": section,
                "item": item,
                "fov_deg": fov,
                "protocol": protocol,
                "mode": mode,
                "lam": _lam_str(lam) if lam != "" else "",
                "batch": batch,
                "n_max": n_max,
                "metric": metric,
                "value": _num(value),
                "unit": unit,
                "repeats": repeats,
                "note": note,
            }
        )

    def note(self, text):
        print("NOTE:", text, flush=True)
        self.notes.append(text)

    def section(self, text):
        self.md.append(text.rstrip() + "\n")


def _num(v):
    if v is None:
        return None
    if isinstance(v, bool | np.bool_):
        return bool(v)
    if isinstance(v, int | np.integer):
        return int(v)
    if isinstance(v, float | np.floating):
        return float(v)
    return v


def _lam_str(lam):
    return "N" if lam is None else str(lam)


def _fmt(v, digits=3):
    """A number for a markdown table (3 significant digits, thousands separators)."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    if isinstance(v, str):
        return v
    if isinstance(v, bool | np.bool_):
        return "yes" if v else "no"
    if isinstance(v, int | np.integer):
        return f"{int(v):,}"
    v = float(v)
    if v == 0:
        return "0"
    if math.isinf(v):
        return "inf"
    mag = math.floor(math.log10(abs(v)))
    if mag >= digits - 1:
        return f"{v:,.0f}"
    return f"{v:.{max(0, digits - 1 - mag)}f}"


def _pct(x) -> str:
    """A percentage for prose: two significant digits below 10, whole numbers above (not 2.2e+02)."""
    return f"{x:.2g}" if abs(x) < 10 else f"{x:,.0f}"


def _table(header, rows) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for r in rows:
        out.append("| " + " | ".join(_fmt(c) if not isinstance(c, str) else c for c in r) + " |")
    return "\n".join(out) + "\n"


# ----------------------------------------------------------------------------------------------
# environment


def machine_info() -> dict:
    import jax

    from experiments import records

    env = records.environment()
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        cpu = platform.processor() or "unknown"
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover (not Linux)
        affinity = os.cpu_count()
    mem = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem = int(line.split()[1]) * 1024
    except OSError:
        pass
    devs = jax.devices()
    import mvdt_jax

    env.update(
        {
            "cpu_model": cpu,
            "cpu_count": os.cpu_count(),
            "cpu_affinity": affinity,
            "mem_total_bytes": mem,
            "backend": jax.default_backend(),
            "devices": [f"{d.platform}:{getattr(d, 'device_kind', '')}" for d in devs],
            "python": platform.python_version(),
            "mvdt_jax_path": str(Path(mvdt_jax.__file__).parent),
            "mvdt_jax_tree": _tree_state(Path(mvdt_jax.__file__).parent),
            "loadavg_start": _loadavg(),
            "n_devices": len(devs),
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
        }
    )
    try:
        import tetra3rs

        env["tetra3rs_version"] = tetra3rs.__version__
    except ImportError:
        env["tetra3rs_version"] = None
    return env


def _tree_state(pkg: Path) -> str:
    """The commit of the imported mvdt_jax and whether its files differ from it (the lead edits them)."""
    try:
        top = subprocess.run(
            ["git", "rev-parse", "--show-toplevel"], cwd=pkg, capture_output=True, text=True, timeout=5
        ).stdout.strip()
        if not top:
            snap = os.environ.get("MVDT_JAX_SNAPSHOT", "")
            return f"snapshot of commit {snap}" if snap else "not a git checkout"
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=top, capture_output=True, text=True, timeout=5
        ).stdout.strip()
        diff = subprocess.run(
            ["git", "diff", "HEAD", "--", str(pkg)], cwd=top, capture_output=True, timeout=10
        ).stdout
        if not diff:
            return f"{commit} (clean)"
        return f"{commit} + uncommitted changes (diff sha1 {hashlib.sha1(diff).hexdigest()[:10]})"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _loadavg():
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:  # pragma: no cover
        return None


# ----------------------------------------------------------------------------------------------
# timing


def _cpu_s():
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def measure(fn, *, repeats: int, target_s: float = 0.0, max_repeats: int = 50, first: bool = True) -> dict:
    """Time ``fn()`` (which must return a pytree of arrays): one first call (compile + run), then at least
    ``repeats`` calls and at least ``target_s`` seconds (at most ``max_repeats`` calls).

    Returns ``first_s`` (None if ``first`` is False), ``times`` (steady calls), ``median_s``,
    ``compile_s`` (first minus median), ``cores`` (process CPU time / wall time over the steady calls),
    and ``out`` (the last result)."""
    import jax

    first_s = first_cpu = None
    if first:
        c, t = _cpu_s(), time.perf_counter()
        out = jax.block_until_ready(fn())
        first_s = time.perf_counter() - t
        first_cpu = _cpu_s() - c
    times, cpu, wall, cpus = [], 0.0, 0.0, []
    start = time.perf_counter()
    while True:
        c0, t0 = _cpu_s(), time.perf_counter()
        out = jax.block_until_ready(fn())
        t1 = time.perf_counter()
        times.append(t1 - t0)
        cpus.append(_cpu_s() - c0)
        cpu += cpus[-1]
        wall += t1 - t0
        n = len(times)
        if n >= max(1, max_repeats) or (n >= repeats and t1 - start >= target_s):
            break
    med = statistics.median(times)
    return {
        "first_s": first_s,
        "times": times,
        "median_s": med,
        "compile_s": None if first_s is None else max(first_s - med, 0.0),
        "compile_cpu_s": None if first_cpu is None else max(first_cpu - statistics.median(cpus), 0.0),
        "cores": cpu / wall if wall > 0 else None,
        "out": out,
    }


# ----------------------------------------------------------------------------------------------
# MVDT-SI calls


class Bench:
    def __init__(self, cfg: BenchConfig, res: Results):
        import jax

        import mvdt_jax as mj

        self.cfg, self.res, self.mj, self.jax = cfg, res, mj, jax
        self.cat = mj.load_catalog(cfg.catalog)
        self._dbs: dict = {}
        self.compiled: dict = {}  # shape key -> compile seconds (first occurrence only)
        self.main_rate: dict = {}  # fov -> maps/s of sensor lambda=N faithful at the peer batch
        self.env = None
        self.scaling_rows: list[dict] = []

    # -- database and maps
    def db(self, fov):
        fov = float(fov)
        if fov not in self._dbs:
            self._dbs[fov] = self.mj.build_database(self.cat, fov)
        return self._dbs[fov]

    def sensor_maps(self, fov, n, seed_offset=0, n_max=None, tight=True):
        """Sensor-protocol frames; ``tight``: the padding trimmed to the batch's largest frame rounded up
        to a multiple of 8 (what a caller padding a list of frames does; valid points come first)."""
        xy, valid, truth = self._sensor_maps(fov, n, seed_offset, n_max)
        if tight and n_max is None:
            nm = min(xy.shape[1], max(8, int(8 * math.ceil(int(valid.sum(1).max()) / 8))))
            xy, valid, truth = xy[:, :nm], valid[:, :nm], truth[:, :nm]
        return xy, valid, truth

    def _sensor_maps(self, fov, n, seed_offset=0, n_max=None):
        m = self.mj.simulate(
            self.db(fov),
            self.cfg.seed + 1000 + seed_offset,
            n,
            protocol="sensor",
            sigma=0,
            phi=0,
            width_px=self.cfg.width_px,
            noise_px=self.cfg.noise_px,
            n_max=n_max,
        )
        return np.asarray(m.xy), np.asarray(m.valid), np.asarray(m.truth)

    def paper_maps(self, fov, n):
        m = self.mj.simulate(self.db(fov), self.cfg.seed + 2000, n, protocol="paper", sigma=0, phi=0)
        return np.asarray(m.xy), np.asarray(m.valid), np.asarray(m.truth)

    # -- identify
    def mode_available(self, mode) -> tuple[bool, str]:
        if mode == "faithful":
            return True, ""
        try:
            idm = importlib.import_module("mvdt_jax.identify")

            idm.make_config(None, mode)
            return True, ""
        except ValueError as e:
            return False, str(e)
        except AttributeError:  # make_config gone: try a call on the smallest input
            try:
                self.mj.identify(self.db(self.cfg.fovs[0]), np.zeros((1, 4, 2), np.float32), mode=mode)
                return True, ""
            except ValueError as e:
                return False, str(e)

    def identify_fn(self, fov, xy, valid, lam, mode="faithful", parity="physical", **kw):
        db = self.db(fov)
        mj = self.mj
        return lambda: mj.identify(db, xy, valid, lam=lam, mode=mode, key=self.cfg.seed, parity=parity, **kw)

    def time_identify(
        self, fov, xy, valid, lam, mode="faithful", parity="physical", label="", repeats=None, **kw
    ) -> dict:
        """Throughput of the public call on host arrays (what a user calls), compile recorded per shape."""
        key = (float(fov), xy.shape[0], xy.shape[1], _lam_str(lam), mode, tuple(sorted(kw.items())))
        fresh = key not in self.compiled
        m = measure(
            self.identify_fn(fov, xy, valid, lam, mode, parity, **kw),
            repeats=self.cfg.repeats if repeats is None else repeats,
            target_s=self.cfg.target_s,
            max_repeats=self.cfg.max_repeats,
        )
        if fresh:
            self.compiled[key] = m["compile_s"]
            for metric in ("compile_s", "compile_cpu_s"):
                self.res.add(
                    "resources",
                    "compile",
                    metric,
                    m[metric],
                    "s",
                    fov=fov,
                    mode=mode,
                    lam=lam,
                    batch=xy.shape[0],
                    n_max=xy.shape[1],
                    note=label,
                )
        m["fresh"] = fresh
        m["maps_per_s"] = xy.shape[0] / m["median_s"]
        return m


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


def _write_gdr3(cat, path: Path):
    """The guide catalog in the GDR3 binary layout tetra3rs reads (ids = our catalog ids, no proper
    motion)."""
    ra, dec = cat.ra_deg, cat.dec_deg
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as f:
        f.write(b"GDR3" + struct.pack("<I", 1) + struct.pack("<Q", len(cat)))
        for i, r, d, m in zip(cat.ids, ra, dec, cat.magnitudes, strict=True):
            f.write(struct.pack("<qddfff", int(i), float(r), float(d), float(m), 0.0, 0.0))
    os.replace(tmp, path)


class Tetra3:
    """tetra3rs on the guide catalog: database cached on disk, a pool of one process per core."""

    def __init__(self, bench: Bench, fov: float):
        import tetra3rs

        self.t3, self.fov, self.bench = tetra3rs, float(fov), bench
        cache = Path(bench.cfg.cache_dir) if bench.cfg.cache_dir else ROOT / "outputs" / "bench_cache"
        cache.mkdir(parents=True, exist_ok=True)
        cat = bench.cat
        digest = hashlib.sha1(
            np.ascontiguousarray(cat.unit_vectors).tobytes() + np.ascontiguousarray(cat.magnitudes).tobytes()
        ).hexdigest()[:8]
        stem = f"{cat.name}-{digest}"
        gdr3 = cache / f"{stem}.gdr3.bin"
        if not gdr3.exists():
            _write_gdr3(cat, gdr3)
        self.path = cache / f"tetra3rs-{tetra3rs.__version__}-{stem}-fov{self.fov:g}.bin"
        self.build_s, self.cached = None, self.path.exists()
        if not self.cached:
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


# ----------------------------------------------------------------------------------------------
# sections


def section_peer(bench: Bench):
    cfg, res, mj = bench.cfg, bench.res, bench.mj
    try:
        import tetra3rs  # noqa: F401

        have_t3 = True
    except ImportError:
        have_t3 = False
        res.note("tetra3rs is not installed (pip install -e '.[peers]'): the peer rows are skipped")
    improved_ok, improved_why = bench.mode_available("improved") if cfg.improved else (False, "disabled")
    if cfg.improved and not improved_ok:
        res.note(f"improved mode skipped: {improved_why}")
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
        # configuration overrides of the public call (no library change), e.g. a smaller chunk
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
        "`identify(..., lam=None)` on host arrays (the public call, host checks and "
        "transfer included); tetra3rs gets the same centroids (centred, FOV given, default solve "
        "settings) on a database generated from the same guide catalog, one process per core. "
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


def section_paper(bench: Bench):
    cfg, res, mj = bench.cfg, bench.res, bench.mj
    rows = []
    for fov in cfg.fovs:
        xy, valid, truth = bench.paper_maps(fov, cfg.paper_batch)
        for lam in cfg.paper_lams:
            m = bench.time_identify(fov, xy, valid, lam, label="paper")
            t = m["median_s"] / xy.shape[0]
            acc = mj.evaluate(np.asarray(m["out"].labels), truth, valid)["star_accuracy"]
            paper = PAPER_TIME_S.get((float(fov), lam))
            common = dict(
                fov=fov, protocol="paper", mode="faithful", lam=lam, batch=xy.shape[0], n_max=xy.shape[1]
            )
            res.add("paper", "MVDT-SI", "time_per_map_s", t, "s", repeats=len(m["times"]), **common)
            res.add("paper", "MVDT-SI", "star_accuracy", acc, "", **common)
            if paper:
                res.add(
                    "paper", "paper / ours", "ratio", paper / t, "", **common, note=f"paper {paper} s/map"
                )
            rows.append(
                [
                    f"{fov:g}°",
                    _lam_str(lam),
                    t * 1e3,
                    paper * 1e3 if paper else None,
                    paper / t if paper else None,
                    acc,
                    len(m["times"]),
                ]
            )
    res.section(
        "## 2. vs the paper: time per map, paper protocol (σ=0, φ=0)\n\n"
        f"Batch {cfg.paper_batch}; ratio = paper / ours (how many times faster than the paper's "
        "0.102 / 0.285 / 0.112 / 0.483 s on its own machine).\n\n"
        + _table(["FOV", "λ", "ours ms/map", "paper ms/map", "ratio", "star acc.", "repeats"], rows)
    )


def section_resources(bench: Bench):
    cfg, res, mj = bench.cfg, bench.res, bench.mj
    rows = []
    for fov in cfg.fovs:
        times = []
        for _ in range(max(1, cfg.db_repeats)):
            t = time.perf_counter()
            db = mj.build_database(bench.cat, fov)
            bench.jax.block_until_ready(db)
            times.append(time.perf_counter() - t)
        d = db.describe()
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
        '**Database** (build: `mj.build_database`, median of repeats; bytes: `db.nbytes("matching")` and '
        "`db.describe()`; targets: build < 10 s, matching ≤ 0.44 MB = 440,000 B):\n\n"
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
                "the database capacity, the simulator's default: the worst case) and runs one `identify` "
                "(faithful, λ=N) on them (`VmHWM` of the child; target < 4 GB):\n\n"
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


# ----------------------------------------------------------------------------------------------
# child processes (memory, forced host devices)


def run_child(kind: str, args: dict, env_extra: dict | None = None, timeout: int = 900) -> dict:
    env = dict(os.environ)
    env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    env.update(env_extra or {})
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", kind, json.dumps(args)]
    try:
        p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout} s"}
    for line in reversed(p.stdout.splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    return {"error": f"rc={p.returncode}: {p.stderr.strip()[-600:]}"}


def _vm_hwm() -> int:
    """Peak resident set of this process in bytes: ``VmHWM`` of /proc/self/status (reset by exec;
    ``ru_maxrss`` is not -- on Linux a child started by fork+exec inherits its parent's high-water mark)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # pragma: no cover (not Linux)


def _child_main(kind: str, args: dict):
    import jax

    import mvdt_jax as mj

    db = mj.build_database(mj.load_catalog(args["catalog"]), args["fov"])
    if args.get("frames"):
        with np.load(args["frames"]) as z:
            xy, valid = z["xy"], z["valid"]
    else:
        maps = mj.simulate(
            db,
            args["seed"] + 1000,
            args["batch"],
            protocol="sensor",
            sigma=0,
            phi=0,
            width_px=args["width_px"],
            noise_px=args["noise_px"],
        )
        xy, valid = np.asarray(maps.xy), np.asarray(maps.valid)
    if kind == "memory":
        before = _vm_hwm()
        t = time.perf_counter()
        jax.block_until_ready(mj.identify(db, xy, valid, lam=None))
        wall = time.perf_counter() - t
        peak = _vm_hwm()
        dev = None
        try:
            stats = jax.devices()[0].memory_stats()
            dev = stats.get("peak_bytes_in_use") if stats else None
        except Exception:  # noqa: BLE001 -- not every backend reports
            dev = None
        out = {
            "peak_rss": peak,
            "rss_before": before,
            "device_peak": dev,
            "wall_s": wall,
            "n_max": xy.shape[1],
        }
    elif kind == "devices":
        n_dev = jax.local_device_count()
        out = {"n_devices": n_dev, "devices": [str(d) for d in jax.devices()]}
        labels = {}
        for d in sorted({1, n_dev}):
            fn = lambda d=d: mj.identify(db, xy, valid, lam=None, devices=d)  # noqa: E731
            m = measure(
                fn, repeats=args["repeats"], target_s=args["target_s"], max_repeats=args["max_repeats"]
            )
            out[f"maps_per_s_{d}"] = xy.shape[0] / m["median_s"]
            out[f"compile_s_{d}"] = m["compile_s"]
            out[f"cores_{d}"] = m["cores"]
            out[f"repeats_{d}"] = len(m["times"])
            labels[d] = np.asarray(m["out"].labels)
        out["identical"] = bool(all(np.array_equal(labels[1], v) for v in labels.values()))
    else:
        raise ValueError(kind)
    print(json.dumps(out), flush=True)


# ----------------------------------------------------------------------------------------------
# 4. know the limit


def ceiling(bench: Bench) -> dict:
    import jax
    import jax.numpy as jnp

    gpu = jax.default_backend() != "cpu"
    n = bench.cfg.ceiling_matmul_n or (8192 if gpu else 2048)
    m_f = bench.cfg.ceiling_copy_floats or ((1 << 28) if gpu else (1 << 26))
    ka, kb = jax.random.split(jax.random.PRNGKey(0))
    a = jax.random.normal(ka, (n, n), jnp.float32)
    b = jax.random.normal(kb, (n, n), jnp.float32)
    mm = jax.jit(lambda a, b: jnp.dot(a, b, precision=jax.lax.Precision.HIGHEST))
    r_mm = measure(lambda: mm(a, b), repeats=5, target_s=1.0, max_repeats=20)
    x = jnp.ones((m_f,), jnp.float32)
    cp = jax.jit(lambda x: x + 1.0)
    r_cp = measure(lambda: cp(x), repeats=5, target_s=1.0, max_repeats=50)

    return {
        "matmul_n": n,
        "flops_per_s": 2.0 * n**3 / r_mm["median_s"],
        "matmul_cores": r_mm["cores"],
        "copy_bytes": 4 * m_f,
        "bytes_per_s": 2.0 * 4 * m_f / r_cp["median_s"],
        "copy_cores": r_cp["cores"],
        "repeats_mm": len(r_mm["times"]),
        "repeats_cp": len(r_cp["times"]),
    }


def analytic_counts(
    n, r, v, w, m, t, k, c=12, cand=1, refine_rounds=0, n_iter=6, one_to_one=False, skip_w=0, verify_top=0
) -> dict:
    """FLOPs and bytes per map of each stage, counted from the shapes.

    n = n_max points, r = references, v = views, q = r*v queries, w = window, m = guide capacity,
    t = strip (0 -> m), k = guide stars, c = feature columns, cand = candidates per query (so q*cand
    hypotheses are verified), refine_rounds = relabel+refit rounds (improved mode), n_iter = camera-fit
    iterations. Bytes = data each stage must read or write (inputs, outputs, database rows it gathers),
    not what an implementation materialises. The attitude counts are estimates (~170 FLOPs per point
    per Gauss-Newton iteration: rays, residuals, 7-parameter Jacobian, normal matrix)."""
    q = r * v
    h = q * cand * (2 if skip_w else 1)  # skip: as many candidates again from the skip table
    if 0 < verify_top < h:
        h = verify_top
    ws = w + skip_w  # window rows searched per query (main table + skip table)
    t = m if t <= 0 or t >= m else t
    lk, lm = math.log2(max(k, 2)), math.log2(max(m, 2))
    fit_flops = n * (30.0 + 170.0 * n_iter) + 2000.0
    nc = min(k, m + 32)
    relabel_flops = 6.0 * k + k * math.log2(max(nc, 2)) + 30.0 * nc + 5.0 * n * nc
    return {
        "nearest neighbours": {
            "flops": 5.0 * n * n,
            "bytes": n * 9 + n * 4 * 9,
            "formula": "5 N² (differences, squares, sums) + top-4 of N² (not counted)",
        },
        "features": {
            "flops": 103.0 * q,
            "bytes": q * (4 * 8 + c * 4 + 1),
            "formula": "~103 per query (6 angles, 5 norms, 6 ratios), Q = R·V queries",
        },
        "window search": {
            "flops": q * (3.0 * ws * c + ws + 5 + lk),
            "bytes": q * (ws * (c * 4 + 4 + 1) + lk * 4 + c * 4),
            "formula": "Q·W·C·3 (|Δ|, sum) + Q·W (argmin) + Q·log2 K; gathers Q·W rows of 12+1 floats",
        },
        "verification": {
            "flops": h * n * (10.0 + lm + 9.0 * t) + (3.0 * n * n if one_to_one else 0.0),
            "bytes": h * (n * t * 16 + n * lm * 4 + n * 8 + n * 4),
            "formula": "H·N·(10 standardise + log2 M search + 9·T box tests), H = Q·candidates hypotheses; "
            "gathers H·N·T (xy, id, mag)",
        },
        "attitude": {
            "flops": fit_flops * (1 + refine_rounds) + relabel_flops * refine_rounds,
            "bytes": n * 24.0 * (1 + refine_rounds) + refine_rounds * (k * 12.0 + nc * 12.0),
            "formula": "(1 + rounds)·(~170·N·iterations) camera fit + rounds·(6K boresight dot + N·(M+32)·5 "
            "relabel distances) (estimate)",
        },
    }


def _cost(fn, *args) -> dict:
    import jax

    try:
        ca = jax.jit(fn).lower(*args).compile().cost_analysis()
        if isinstance(ca, list | tuple):
            ca = ca[0] if ca else {}
        return {
            "flops": float(ca.get("flops", float("nan"))),
            "bytes": float(ca.get("bytes accessed", float("nan"))),
            "transcendentals": float(ca.get("transcendentals", float("nan"))),
        }
    except Exception as e:  # noqa: BLE001 -- a backend without cost analysis
        return {
            "flops": float("nan"),
            "bytes": float("nan"),
            "transcendentals": float("nan"),
            "error": repr(e),
        }


def _first_cand(a):
    """Best candidate of a matcher output: ``[Q]`` or ``[Q, n_cand]`` -> ``[Q]``."""
    return a[..., 0] if a.ndim == 2 else a


def stage_functions(db, cfg_m, n_refs: int):
    """Per-map stage functions that mirror ``identify._hypotheses`` / ``_identify_one`` (built from the
    kernels of identify.py / features.py / attitude.py), each ``f(db, *per_map_args)``:

    nearest neighbours -> features (references + double triangles) -> window search -> verification
    (box test of every hypothesis + the winner, one-to-one in improved mode) -> attitude (camera fit;
    improved mode: + relabel against the catalog field and refit, ``refine_rounds`` times)."""
    import jax
    import jax.numpy as jnp

    fm = importlib.import_module("mvdt_jax.features")
    idm = importlib.import_module("mvdt_jax.identify")

    views = cfg_m.views
    triangles = cfg_m.triangles

    def nn(db, x, v):
        return fm.nearest_neighbours(x, v, 4)

    def feats(db, x, v, key, nbr, ok, d2):
        ref, ref_ok = idm.select_references(x, v, key, n_refs, cfg_m.reference)
        f, f_ok = idm.view_features(x, nbr, ok, d2, ref, ref_ok, jnp.sum(v), views, triangles)
        return f.reshape(f.shape[0] * f.shape[1], -1), f_ok.reshape(-1), ref

    skip = getattr(cfg_m, "skip", False) and triangles == 2
    verify_top = getattr(cfg_m, "verify_top", 0)

    def match(db, f, f_ok):
        if cfg_m.matcher == "brute":
            kbest, s, _ = idm.match_brute(f, f_ok, db, triangles, cfg_m.n_cand)
        else:
            kbest, s, _ = idm.match_window(f, f_ok, db, triangles, cfg_m.window, cfg_m.n_cand)
        aux_xy = jnp.broadcast_to(jnp.array([1.0, 0.0], f.dtype), kbest.shape + (2,))
        if skip:  # improved mode: candidates among the one-missing-neighbour views too
            rows, s_skip, _ = idm.match_skip(f, f_ok, db, cfg_m.skip_window, cfg_m.n_cand)
            aux_xy = jnp.concatenate([aux_xy, db.skip_aux_xy[rows]], axis=1)
            kbest = jnp.concatenate([kbest, rows % db.n_stars], axis=1)
            s = jnp.concatenate([s, jnp.where(f_ok[:, None], s_skip, jnp.inf)], axis=1)
        return kbest, s, aux_xy

    def verify(db, x, v, ref, nbr, f_ok, kbest, s, aux_xy):
        c_ = kbest.shape[1]
        r_ = ref.shape[0]
        hyp_ref = jnp.repeat(ref, views * c_)
        hyp_view = jnp.tile(jnp.repeat(jnp.arange(views), c_), r_)
        hyp_ok = jnp.repeat(f_ok, c_) & jnp.isfinite(s.reshape(-1))
        kb, ss, axy = kbest.reshape(-1), s.reshape(-1), aux_xy.reshape(-1, 2)
        if 0 < verify_top < kb.shape[0]:  # verify only the hypotheses with the smallest s
            _, top = jax.lax.top_k(-jnp.where(hyp_ok, ss, jnp.inf), verify_top)
            hyp_ref, hyp_view, hyp_ok, kb, ss, axy = (
                a[top] for a in (hyp_ref, hyp_view, hyp_ok, kb, ss, axy)
            )
        hyp_aux = nbr[hyp_ref, hyp_view]
        if skip:
            out = jax.vmap(lambda o, a, g, q: idm.verify(x, v, o, a, g, db, cfg_m.box, cfg_m.strip, q))(
                hyp_ref, hyp_aux, kb, axy
            )
        else:
            out = jax.vmap(lambda o, a, g: idm.verify(x, v, o, a, g, db, cfg_m.box, cfg_m.strip))(
                hyp_ref, hyp_aux, kb
            )
        labels, r, offset = out[0], out[1], out[-1]
        r = jnp.where(hyp_ok, r, -1)
        q = jnp.argmin(jnp.where(hyp_ok & (r == jnp.max(r)), ss, jnp.inf))
        lab = jnp.where(jnp.any(hyp_ok) & v, labels[q], -1)
        if cfg_m.one_to_one:
            lab = idm.one_to_one(lab, offset[q], v)
        return lab

    def attitude(db, x, v, lab, centre):
        att = idm._fit(x, lab, centre, db, cfg_m)
        if cfg_m.refine:
            for _ in range(cfg_m.refine_rounds):
                lab = idm.relabel(x, v, att, db, cfg_m)
                att = idm._fit(x, lab, centre, db, cfg_m)
        return lab, att.rms_arcsec, att.quaternion

    return {
        "nearest neighbours": nn,
        "features": feats,
        "window search": match,
        "verification": verify,
        "attitude": attitude,
    }


def section_limit(bench: Bench):
    cfg, res = bench.cfg, bench.res
    ceil = ceiling(bench)
    res.add(
        "limit",
        "ceiling",
        "matmul_flops_per_s",
        ceil["flops_per_s"],
        "FLOP/s",
        repeats=ceil["repeats_mm"],
        note=f"float32 {ceil['matmul_n']}² matmul, precision HIGHEST; "
        f"cores used {_fmt(ceil['matmul_cores'])}",
    )
    res.add(
        "limit",
        "ceiling",
        "copy_bytes_per_s",
        ceil["bytes_per_s"],
        "B/s",
        repeats=ceil["repeats_cp"],
        note=f"x + 1 over {ceil['copy_bytes'] / 1e6:.0f} MB (read + write)",
    )
    md = (
        "## 4. Know the limit\n\n"
        f"**This machine's ceiling, measured in this run:** float32 matmul {ceil['matmul_n']}² → "
        f"{ceil['flops_per_s'] / 1e9:.1f} GFLOP/s (cores used {_fmt(ceil['matmul_cores'])}); array copy "
        f"(`x + 1`, {ceil['copy_bytes'] / 1e6:.0f} MB read + written) → "
        f"{ceil['bytes_per_s'] / 1e9:.1f} GB/s.\n\n"
    )
    fov = cfg.fovs[0]
    for mode in cfg.profile_modes:
        if mode != "faithful" and not bench.mode_available(mode)[0]:
            res.note(f"stage profile of {mode} mode skipped: mode unavailable")
            continue
        try:
            md += _profile_mode(bench, ceil, fov, mode)
        except Exception as e:  # noqa: BLE001 -- the kernels are being changed: report, do not stop
            res.note(f"stage profile failed for {mode} mode (the stage kernels may have changed): {e!r}")
            traceback.print_exc()
            md += f"Stage profile ({mode}) failed: `{e!r}` (see notes).\n\n"
    res.section(md)


def _profile_mode(bench: Bench, ceil: dict, fov: float, mode: str) -> str:
    import jax
    import jax.numpy as jnp

    cfg, res, mj = bench.cfg, bench.res, bench.mj
    db = bench.db(fov)
    b = cfg.profile_batch
    xy_pub, valid_pub, _ = bench.sensor_maps(fov, b)
    xy_np = xy_pub  # physical frames: identify takes them as they are
    valid_np = valid_pub
    n = xy_np.shape[1]
    idm = importlib.import_module("mvdt_jax.identify")
    cfg_m = idm.make_config(None, mode)
    n_refs = n
    v_ = cfg_m.views
    k = db.n_stars
    w_ = min(cfg_m.window, k)
    counts = analytic_counts(
        n,
        n_refs,
        v_,
        w_,
        db.capacity,
        cfg_m.strip,
        k,
        cand=cfg_m.n_cand,
        refine_rounds=cfg_m.refine_rounds if cfg_m.refine else 0,
        one_to_one=cfg_m.one_to_one,
        skip_w=cfg_m.skip_window if getattr(cfg_m, "skip", False) and cfg_m.triangles == 2 else 0,
        verify_top=getattr(cfg_m, "verify_top", 0),
    )
    shape_txt = (
        f"N = n_max = {n}, R = {n_refs} (λ=N), V = {v_}, Q = R·V = {n_refs * v_} queries, candidates "
        f"{cfg_m.n_cand}"
        + (
            f" + {cfg_m.n_cand} from the skip table (window {cfg_m.skip_window})"
            if getattr(cfg_m, "skip", False)
            else ""
        )
        + (f", the {cfg_m.verify_top} best verified" if getattr(cfg_m, "verify_top", 0) else "")
        + f", W = {cfg_m.window}, M = {db.capacity}, T = {cfg_m.strip}, K = {k}, chunk = {cfg_m.chunk}"
        + ", `buckets=1` (every map at the padded size; the default size buckets run the same kernels on "
        "smaller paddings)" + (f", relabel rounds {cfg_m.refine_rounds}" if cfg_m.refine else "")
    )
    # whole identify on device arrays, check=False (kernel only) and the public call (host checks + transfer)
    xy_d, valid_d = jnp.asarray(xy_np), jnp.asarray(valid_np)
    # buckets=1: one kernel at the padded size N, the shapes the stage functions and counts describe
    m_pub = bench.time_identify(
        fov, xy_pub, valid_pub, None, mode=mode, label="sensor buckets=1", buckets=1
    )
    m_dev = measure(
        lambda: mj.identify(db, xy_d, valid_d, lam=None, mode=mode, key=cfg.seed, check=False, buckets=1),
        repeats=cfg.repeats,
        target_s=cfg.target_s,
        max_repeats=cfg.max_repeats,
    )
    stage_t, stage_n, costs = {}, {}, {}
    common = dict(fov=fov, protocol="sensor", mode=mode, lam=None, batch=b, n_max=n)
    fns = stage_functions(db, cfg_m, n_refs)
    chunk = min(cfg_m.chunk, b)

    def batched(f):
        return jax.jit(lambda db, *args: jax.lax.map(lambda a: f(db, *a), args, batch_size=chunk))

    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), b)
    centres = jnp.zeros((b, 2), jnp.float32)
    j = {name: batched(f) for name, f in fns.items()}
    nbr, ok, d2 = jax.block_until_ready(j["nearest neighbours"](db, xy_d, valid_d))
    f, f_ok, ref = jax.block_until_ready(j["features"](db, xy_d, valid_d, keys, nbr, ok, d2))
    kbest, s, aux_xy = jax.block_until_ready(j["window search"](db, f, f_ok))
    lab = jax.block_until_ready(j["verification"](db, xy_d, valid_d, ref, nbr, f_ok, kbest, s, aux_xy))
    args = {
        "nearest neighbours": (xy_d, valid_d),
        "features": (xy_d, valid_d, keys, nbr, ok, d2),
        "window search": (f, f_ok),
        "verification": (xy_d, valid_d, ref, nbr, f_ok, kbest, s, aux_xy),
        "attitude": (xy_d, valid_d, lab, centres),
    }
    for name, a in args.items():
        mt = measure(
            lambda name=name, a=a: j[name](db, *a),
            repeats=cfg.repeats,
            target_s=cfg.target_s / 2,
            max_repeats=cfg.max_repeats,
        )
        stage_t[name], stage_n[name] = mt["median_s"] / b, len(mt["times"])
        costs[name] = (
            _cost(fns[name], db, *(x[0] for x in a))
            if cfg.xla_cost
            else {"flops": float("nan"), "bytes": float("nan")}
        )
        if "error" in costs[name]:
            res.note(f"XLA cost analysis unavailable for {name}: {costs[name]['error']}")
    pf, pb = ceil["flops_per_s"], ceil["bytes_per_s"]
    total = sum(stage_t.values())
    whole, pub = m_dev["median_s"] / b, m_pub["median_s"] / b
    tot = {
        "fa": sum(c["flops"] for c in counts.values()),
        "ba": sum(c["bytes"] for c in counts.values()),
        "fx": sum(c["flops"] for c in costs.values()),
        "bx": sum(c["bytes"] for c in costs.values()),
    }
    rows = []
    for name, t in stage_t.items():
        an, xla = counts[name], costs[name]
        res.add("limit", name, "time_per_map_s", t, "s", repeats=stage_n[name], **common)
        res.add("limit", name, "flops_per_map_analytic", an["flops"], "FLOP", **common, note=an["formula"])
        res.add("limit", name, "bytes_per_map_analytic", an["bytes"], "B", **common)
        if math.isfinite(xla["flops"]):
            res.add("limit", name, "flops_per_map_xla", xla["flops"], "FLOP", **common)
        if math.isfinite(xla["bytes"]):
            res.add("limit", name, "bytes_per_map_xla", xla["bytes"], "B", **common)
        res.add(
            "limit",
            name,
            "flop_fraction",
            an["flops"] / t / pf,
            "",
            **common,
            note="analytic FLOPs per second / matmul ceiling",
        )
        res.add(
            "limit",
            name,
            "byte_fraction",
            an["bytes"] / t / pb,
            "",
            **common,
            note="analytic bytes per second / copy ceiling",
        )
        if math.isfinite(xla["bytes"]):
            res.add(
                "limit",
                name,
                "byte_fraction_xla",
                xla["bytes"] / t / pb,
                "",
                **common,
                note="XLA bytes accessed per second / copy ceiling",
            )
        rows.append(
            [
                name,
                t * 1e6,
                100 * t / total,
                an["flops"],
                xla["flops"],
                an["bytes"],
                xla["bytes"],
                an["flops"] / t / 1e9,
                an["flops"] / t / pf,
                an["bytes"] / t / pb,
                xla["bytes"] / t / pb,
            ]
        )
    for name, t in (
        ("sum of stages", total),
        ("whole identify (device arrays, check=False)", whole),
        ("public call (host arrays: checks, y flip, transfer)", pub),
    ):
        rows.append(
            [
                name,
                t * 1e6,
                100 * t / total,
                tot["fa"],
                tot["fx"],
                tot["ba"],
                tot["bx"],
                tot["fa"] / t / 1e9,
                tot["fa"] / t / pf,
                tot["ba"] / t / pb,
                tot["bx"] / t / pb,
            ]
        )
    res.add("limit", "sum of stages", "time_per_map_s", total, "s", **common)
    res.add(
        "limit",
        "whole identify (check=False)",
        "time_per_map_s",
        whole,
        "s",
        repeats=len(m_dev["times"]),
        **common,
    )
    res.add("limit", "public identify", "time_per_map_s", pub, "s", repeats=len(m_pub["times"]), **common)
    res.add("limit", "whole identify (check=False)", "flop_fraction", tot["fa"] / whole / pf, "", **common)
    res.add("limit", "whole identify (check=False)", "byte_fraction", tot["ba"] / whole / pb, "", **common)
    dom = max(stage_t, key=stage_t.get)
    res.add("limit", "dominant stage", "share", stage_t[dom] / total, "", **common, note=dom)
    md = (
        f"**Stages, {mode} mode** (sensor protocol {fov:g}°, λ=N, batch {b}; {shape_txt}). Each stage is a "
        "jitted `lax.map` (chunks as identify) of a per-map function built from the library's kernels, "
        "run on the outputs of the previous stage. Analytic counts come from the shapes (formulas in "
        "`perf.csv`); XLA "
        "counts from `jit(f).lower(...).compile().cost_analysis()` of the per-map function (XLA's \"bytes "
        'accessed" sums the operands of every op, cache-resident ones included, so it can exceed what DRAM '
        "could deliver). Fractions: analytic FLOP/s over the matmul ceiling, bytes/s over the copy "
        "ceiling.\n\n"
        + _table(
            [
                "stage",
                "µs/map",
                "% of stages",
                "FLOPs (analytic)",
                "FLOPs (XLA)",
                "bytes (analytic)",
                "bytes (XLA)",
                "GFLOP/s",
                "FLOP fraction",
                "byte fraction",
                "byte fraction (XLA)",
            ],
            rows,
        )
        + f"\n**Dominant stage ({mode}): {dom}** ({100 * stage_t[dom] / total:.0f} % of the summed "
        "stage time; "
        f"the whole kernel runs at {100 * tot['fa'] / whole / pf:.2g} % of the matmul FLOP ceiling and "
        f"{_pct(100 * tot['ba'] / whole / pb)} % of the copy bandwidth by the analytic counts"
        + ("; above 100 %, the stage reads data that sits in cache -- the database tables are 13-17 MB,"
           " a chunk's arrays far less -- faster than a DRAM copy: memory bandwidth is not its limit"
           if tot["ba"] / whole / pb > 1 else "")
        + ").\n"
    )
    if cfg.figures:
        fname = f"perf_stages_{mode}.png"
        _bar(
            bench,
            list(stage_t),
            [stage_t[s] * 1e6 for s in stage_t],
            "µs per map",
            f"Stage time per map ({mode}, sensor {fov:g}°, λ=N, batch {b})",
            fname,
        )
        md += f"\n![stages {mode}](../figures/{fname})\n"
    return md + "\n"


# ----------------------------------------------------------------------------------------------
# 5. scaling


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
    for r in pts:
        bench.scaling_rows.append(r)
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


# ----------------------------------------------------------------------------------------------
# 6. devices


def section_devices(bench: Bench):
    import jax

    cfg, res = bench.cfg, bench.res
    fov = cfg.fovs[0]
    b = cfg.scaling_batch
    n_local = jax.local_device_count()
    if jax.default_backend() == "cpu":
        k = os.cpu_count() or 1
        if k < 2:
            res.section("## 6. Past one device\n\nOne CPU core: nothing to shard over.\n")
            return
        out = run_child(
            "devices",
            {
                "fov": fov,
                "batch": b,
                "catalog": cfg.catalog,
                "seed": cfg.seed,
                "width_px": cfg.width_px,
                "noise_px": cfg.noise_px,
                "repeats": cfg.repeats,
                "target_s": cfg.target_s,
                "max_repeats": cfg.max_repeats,
            },
            env_extra={
                "XLA_FLAGS": (
                    os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={k}"
                ).strip(),
                "JAX_PLATFORMS": "cpu",
            },
        )
        where = f"a child process with `XLA_FLAGS=--xla_force_host_platform_device_count={k}`"
    elif n_local > 1:
        xy, valid, _ = bench.sensor_maps(fov, b)
        out = {"n_devices": n_local}
        labels = {}
        for d in (1, n_local):
            m = measure(
                lambda d=d: bench.mj.identify(bench.db(fov), xy, valid, lam=None, devices=d),
                repeats=cfg.repeats,
                target_s=cfg.target_s,
                max_repeats=cfg.max_repeats,
            )
            out[f"maps_per_s_{d}"], out[f"cores_{d}"] = b / m["median_s"], m["cores"]
            out[f"repeats_{d}"] = len(m["times"])
            labels[d] = np.asarray(m["out"].labels)
        out["identical"] = bool(np.array_equal(labels[1], labels[n_local]))
        where = "this process"
    else:
        res.section(
            f"## 6. Past one device\n\nOne {jax.default_backend()} device: nothing to shard over; the "
            "single-device numbers above are the device's.\n"
        )
        return
    if "error" in out:
        res.note(f"devices child failed: {out['error']}")
        res.section(f"## 6. Past one device\n\nFailed: {out['error']}\n")
        return
    nd = out["n_devices"]
    rows = []
    for d in sorted({1, nd}):
        res.add(
            "devices",
            f"devices={d}",
            "maps_per_s",
            out[f"maps_per_s_{d}"],
            "1/s",
            fov=fov,
            protocol="sensor",
            mode="faithful",
            lam=None,
            batch=b,
            repeats=out.get(f"repeats_{d}"),
        )
        rows.append(
            [
                str(d),
                out[f"maps_per_s_{d}"],
                out[f"maps_per_s_{d}"] / out["maps_per_s_1"],
                out.get(f"cores_{d}"),
                out.get(f"repeats_{d}"),
            ]
        )
    res.add("devices", "sharded labels identical", "identical", out["identical"], "", fov=fov, batch=b)
    res.section(
        f"## 6. Past one device\n\nSensor {fov:g}°, λ=N, batch {b}, in {where}; labels identical across "
        f"device counts: {'yes' if out['identical'] else 'NO'}.\n\n"
        + _table(["devices", "maps/s", "speed-up", "cores used", "repeats"], rows)
    )


# ----------------------------------------------------------------------------------------------
# figures


def _fig_dir(bench: Bench) -> Path:
    base = Path(bench.cfg.out) if bench.cfg.out else ROOT / "results"
    d = base / "figures"
    d.mkdir(parents=True, exist_ok=True)
    return d


def _stamp(bench: Bench):
    e = bench.env or {}
    return f"{e.get('device', '')} · jax {e.get('jax_version', '')} · {e.get('timestamp', '')}"


def _bar(bench, names, values, ylabel, title, fname):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    ax.bar(names, values, color="#4c72b0")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    fig.text(0.01, 0.01, _stamp(bench), fontsize=6, color="grey")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(_fig_dir(bench) / fname, dpi=120)
    plt.close(fig)


def _scaling_figures(bench, pts, fov) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    peer = {
        r["item"]: r["value"]
        for r in bench.res.rows
        if r["section"] == "peer" and r["metric"] == "frames_per_s" and r["fov_deg"] == fov
    }
    names = []
    for sweep, xlabel, fname in (
        ("batch", "batch size (maps per call)", "perf_batch.png"),
        ("n_max", "n_max (padded points per map)", "perf_nmax.png"),
        ("lambda", "λ (reference stars per map)", "perf_lambda.png"),
    ):
        p = [(x, r) for s, x, r, *_ in pts if s == sweep and r]
        if not p:
            continue
        fig, ax = plt.subplots(figsize=(6.4, 4.0))
        if sweep == "batch":
            ax.plot([x for x, _ in p], [r for _, r in p], "o-", label="MVDT-SI faithful λ=N")
            ax.set_xscale("log", base=2)
            ax.set_yscale("log")
        else:
            labels = [str(x) for x, _ in p]
            ax.plot(range(len(p)), [r for _, r in p], "o-", label="MVDT-SI faithful")
            ax.set_xticks(range(len(p)), labels)
            ax.set_yscale("log")
        for item, v in peer.items():
            ax.axhline(
                v,
                ls="--",
                lw=1,
                color="grey" if "bright" not in item else "black",
                label=f"{item} (all processes, batch {bench.cfg.peer_batch})",
            )
        ax.set_xlabel(xlabel)
        ax.set_ylabel("maps / s")
        ax.set_title(f"Sensor protocol {fov:g}°: throughput vs {sweep}", fontsize=10)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
        fig.text(0.01, 0.01, _stamp(bench), fontsize=6, color="grey")
        fig.tight_layout(rect=(0, 0.03, 1, 1))
        fig.savefig(_fig_dir(bench) / fname, dpi=120)
        plt.close(fig)
        names.append(fname)
    return names


# ----------------------------------------------------------------------------------------------
# main

SECTIONS = ("peer", "paper", "resources", "limit", "scaling", "devices")


def run(cfg: BenchConfig, command: str = "") -> Results:
    import jax

    res = Results()
    t_start = time.perf_counter()
    bench = Bench(cfg, res)
    bench.env = env = machine_info()
    print(
        f"bench [{cfg.name}] on {env['cpu_model']} ({env['cpu_count']} cpu), {env['device']}, jax "
        f"{env['jax_version']}, load {env['loadavg_start']}",
        flush=True,
    )
    timings = {}
    for name in SECTIONS:
        if not getattr(cfg, name):
            continue
        t = time.perf_counter()
        print(f"== {name}", flush=True)
        try:
            globals()[f"section_{name}"](bench)
        except Exception as e:  # noqa: BLE001 -- one failed section must not lose the others
            traceback.print_exc()
            res.note(f"section {name} failed: {e!r}")
            res.section(f"## {name}\n\nFailed: `{e!r}`\n")
        timings[name] = time.perf_counter() - t
        print(f"   {name}: {timings[name]:.0f} s", flush=True)
    env["loadavg_end"] = _loadavg()
    env["wall_s"] = time.perf_counter() - t_start
    for k, v in timings.items():
        res.add("run", "section wall time", k, v, "s")
    res.add("run", "total wall time", "wall_s", env["wall_s"], "s")
    write_outputs(cfg, res, env, command, jax)
    return res


def summary(res: Results) -> str:
    """The issue's targets against what this run measured (one row per target and FOV/mode)."""
    rows = []

    def sel(section, metric, item=None):
        return [
            r
            for r in res.rows
            if r["section"] == section and r["metric"] == metric and (item is None or r["item"] == item)
        ]

    for r in sel("peer", "ratio"):
        v = r["value"]
        rows.append(
            [
                f"MVDT-SI {r['mode']} λ=N throughput / fastest tetra3rs, sensor {r['fov_deg']:g}°",
                "≥ 2",
                f"{_fmt(v)}×",
                "yes" if v >= TARGETS["peer_ratio"] else "**no**",
            ]
        )
    for r in sel("peer", "ratio_per_cpu_s"):
        v = r["value"]
        rows.append(
            [
                f"same, per CPU-second (load-independent), sensor {r['fov_deg']:g}°",
                "≥ 2",
                f"{_fmt(v)}×",
                "yes" if v >= TARGETS["peer_ratio"] else "**no**",
            ]
        )
    for r in sel("peer", "maps_per_s", "MVDT-SI"):
        rows.append(
            [
                f"MVDT-SI {r['mode']} λ=N maps/s, sensor {r['fov_deg']:g}°",
                "≥ 40,000 (2 cores)",
                _fmt(r["value"]),
                "yes" if r["value"] >= 4e4 else "**no**",
            ]
        )
    for r in sel("paper", "time_per_map_s"):
        paper = PAPER_TIME_S.get((float(r["fov_deg"]), None if r["lam"] == "N" else int(r["lam"])))
        if paper:
            rows.append(
                [
                    f"paper protocol {r['fov_deg']:g}° λ={r['lam']}: time per map",
                    f"paper {paper} s",
                    f"{r['value'] * 1e3:.3g} ms ({paper / r['value']:.3g}× faster)",
                    "yes" if r["value"] < paper else "**no**",
                ]
            )
    for metric, what in (("compile_s", "wall"), ("compile_cpu_s", "CPU")):
        comp = sel("resources", metric)
        if comp:
            worst = max(comp, key=lambda r: r["value"])
            rows.append(
                [
                    f"compile time per shape, {what} (worst of this run)",
                    "< 10 s",
                    f"{_fmt(worst['value'])} s ({worst['note']}, {worst['mode']}, {worst['fov_deg']:g}°, "
                    f"batch {worst['batch']}, n_max {worst['n_max']})",
                    "yes" if worst["value"] < TARGETS["compile_s"] else "**no**",
                ]
            )
    for r in sel("resources", "peak_rss_bytes"):
        rows.append(
            [
                f"peak memory, batch {r['batch']}, {r['fov_deg']:g}°, n_max {r['n_max']}",
                "< 4 GB",
                f"{r['value'] / 1e9:.3g} GB",
                "yes" if r["value"] < TARGETS["peak_rss_bytes"] else "**no**",
            ]
        )
    for r in sel("resources", "build_s", "database"):
        rows.append(
            [
                f"database build {r['fov_deg']:g}°",
                "< 10 s",
                f"{_fmt(r['value'])} s",
                "yes" if r["value"] < TARGETS["db_build_s"] else "**no**",
            ]
        )
    for r in sel("resources", "bytes_matching"):
        rows.append(
            [
                f"database bytes for matching {r['fov_deg']:g}°",
                "≤ 440,000 B",
                _fmt(r["value"]),
                "yes" if r["value"] <= TARGETS["db_bytes_matching"] else "**no**",
            ]
        )
    for r in sel("limit", "share", "dominant stage"):
        rows.append(
            [
                f"dominant stage ({r['mode']}, sensor {r['fov_deg']:g}°, batch {r['batch']})",
                "–",
                f"{r['note']} ({100 * r['value']:.0f} % of stage time)",
                "–",
            ]
        )
    for r in sel("limit", "flop_fraction", "whole identify (check=False)"):
        rows.append(
            [
                f"achieved fraction of the matmul FLOP ceiling ({r['mode']})",
                "–",
                f"{100 * r['value']:.2g} %",
                "–",
            ]
        )
    for r in sel("limit", "byte_fraction", "whole identify (check=False)"):
        rows.append(
            [
                f"achieved fraction of the copy bandwidth ({r['mode']}, analytic bytes; > 100 %: cache)",
                "–",
                f"{_pct(100 * r['value'])} %",
                "–",
            ]
        )
    for r in sel("devices", "identical"):
        rows.append(
            [
                "sharded labels identical to one device",
                "yes",
                "yes" if r["value"] else "NO",
                "yes" if r["value"] else "**no**",
            ]
        )
    if not rows:
        return ""
    return "## Summary: the issue's targets\n\n" + _table(["target", "goal", "measured", "met"], rows)


def write_outputs(cfg, res: Results, env: dict, command: str, jax):
    base = Path(cfg.out) if cfg.out else ROOT / "results"
    tables = base / "tables"
    tables.mkdir(parents=True, exist_ok=True)
    with open(tables / "perf.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        w.writeheader()
        for r in res.rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in CSV_FIELDS})
    with open(tables / "perf_env.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["key", "value"])
        for k, v in env.items():
            w.writerow([k, json.dumps(v) if not isinstance(v, str) else v])
    mem = env.get("mem_total_bytes")
    head = [
        "# Performance benchmark (experiments/bench.py, issue 6)\n",
        f"Generated by `{command}` ({cfg.name} configuration) on {env['timestamp']}; every number below was "
        f"measured in that run (raw rows: `perf.csv`, environment: `perf_env.csv`).\n",
        f"- Machine: {env['cpu_model']}, {env['cpu_count']} logical CPUs ({env['cpu_affinity']} usable)"
        + (f", {mem / 2**30:.0f} GiB RAM" if mem else "")
        + f"; {platform.machine()}, Python {env['python']}",
        f"- JAX {env['jax_version']} (numpy {env['numpy_version']}), backend `{env['backend']}`, devices "
        f"{', '.join(env['devices'])}",
        f"- mvdt_jax: `{env['mvdt_jax_path']}` at {env['mvdt_jax_tree']}; "
        f"tetra3rs {env.get('tetra3rs_version')}",
        f"- Load average (1/5/15 min) at start {env['loadavg_start']}, at end {env['loadavg_end']} — "
        "the machine is "
        f"shared: compare ratios measured in this run, not absolute numbers across runs; run wall time "
        f"{env['wall_s']:.0f} s",
        "- Timing: median of repeats after the compile call, `jax.block_until_ready` before reading the "
        "clock; "
        '"cores used" = process CPU time / wall time over the timed calls.\n',
    ]
    body = "\n".join(head) + "\n" + summary(res) + "\n" + "\n".join(res.md)
    if res.notes:
        body += "\n## Notes\n\n" + "\n".join(f"- {n}" for n in res.notes) + "\n"
    (tables / "perf.md").write_text(body)
    print(f"wrote {tables / 'perf.md'} and {tables / 'perf.csv'}", flush=True)


def parse_args(argv):
    p = argparse.ArgumentParser(description="MVDT-SI performance benchmark (issue 6)")
    p.add_argument("--quick", action="store_true", help="small configuration (~1-3 minutes on 2 CPU cores)")
    p.add_argument("--preset", choices=("full", "quick", "smoke"), default=None)
    p.add_argument(
        "--out", default="", help="folder for tables/ and figures/ (default: the repository's results/)"
    )
    p.add_argument("--fovs", type=float, nargs="+", help="fields of view in degrees")
    p.add_argument("--only", nargs="+", choices=SECTIONS, help="run only these sections")
    p.add_argument("--skip", nargs="+", choices=SECTIONS, default=(), help="skip these sections")
    p.add_argument("--peer-batch", type=int)
    p.add_argument("--peer-workers", type=int, help="tetra3rs processes (default: one per core)")
    p.add_argument("--repeats", type=int)
    p.add_argument("--max-point-s", type=float)
    p.add_argument("--cache-dir", default="")
    p.add_argument(
        "--host-devices",
        type=int,
        default=0,
        help="CPU only: XLA host devices in this process (0 = one per core, 1 = leave jax alone)",
    )
    p.add_argument("--child", nargs=2, metavar=("KIND", "JSON"), help=argparse.SUPPRESS)
    return p.parse_args(argv)


def config_from_args(a) -> BenchConfig:
    cfg = BenchConfig.preset(a.preset or ("quick" if a.quick else "full"))
    if a.fovs:
        cfg.fovs = tuple(float(f) for f in a.fovs)
        cfg.memory_fovs = tuple(f for f in cfg.memory_fovs if f in cfg.fovs) or cfg.fovs[:1]
    for name in ("peer_batch", "peer_workers", "repeats", "max_point_s"):
        if getattr(a, name) is not None:
            setattr(cfg, name, getattr(a, name))
    if a.only:
        for s in SECTIONS:
            setattr(cfg, s, s in a.only)
    for s in a.skip:
        setattr(cfg, s, False)
    cfg.out, cfg.cache_dir = a.out, a.cache_dir
    return cfg


def _force_host_devices(n: int) -> int | None:
    """Split the CPU into ``n`` XLA host devices (0 = one per core) so that ``identify`` -- which shards
    the batch over all local devices -- can use every core, as tetra3rs does with one process per core.
    Only possible before jax is imported; returns the count set, or None when it was not set."""
    if "jax" in sys.modules or "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return None
    if os.environ.get("JAX_PLATFORMS", "cpu") not in ("", "cpu"):
        return None
    n = n or os.cpu_count() or 1
    if n > 1:
        os.environ["XLA_FLAGS"] = (
            os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={n}"
        ).strip()
        return n
    return None


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    a = parse_args(argv)
    if a.child:
        _child_main(a.child[0], json.loads(a.child[1]))
        return None
    if a.host_devices != 1:
        _force_host_devices(a.host_devices)
    cfg = config_from_args(a)
    command = "python experiments/bench.py" + ("" if not argv else " " + shlex.join(argv))
    return run(cfg, command)


if __name__ == "__main__":
    main()
