"""The machine (environment record, load average), the timing rule (:func:`measure`) and :class:`Bench`,
which holds the catalog, the databases, the frames and the timed public MVDT-SI calls (``mj.solve``)."""

from __future__ import annotations

import hashlib
import math
import os
import platform
import resource
import statistics
import subprocess
import time
from pathlib import Path

import numpy as np

from .config import BenchConfig, Results, _lam_str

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

    # -- database and maps
    def db(self, fov):
        fov = float(fov)
        if fov not in self._dbs:
            self._dbs[fov] = self.mj.MVDT.faithful().build_database(self.cat, fov)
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

    # -- MVDT-SI through the public call
    def identify_fn(self, fov, xy, valid, lam, mode="faithful", camera=None, **options):
        """``fn()``: ``mj.solve`` of MVDT-SI in ``mode`` with ``lam`` references (``None`` = all) and
        ``options`` (MVDTConfig / RunOptions fields, ``check``) on ``xy``, ``valid`` as given (host
        arrays: the call's checks and transfer are timed too). ``camera``: what MVDT-SI is told (default:
        nothing -- physical parity, no optical centre, no focal length, as the paper assumes)."""
        ident = self.mj.MVDT.of(lam, mode, **options)
        db, mj, key = self.db(fov), self.mj, self.cfg.seed
        return lambda: mj.solve(ident, db, xy, valid, camera=camera, key=key)

    def time_identify(self, fov, xy, valid, lam, mode="faithful", label="", repeats=None, **options) -> dict:
        """Throughput of the public call on host arrays (what a user calls), compile recorded per shape."""
        key = (float(fov), xy.shape[0], xy.shape[1], _lam_str(lam), mode, tuple(sorted(options.items())))
        fresh = key not in self.compiled
        m = measure(
            self.identify_fn(fov, xy, valid, lam, mode, **options),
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
