"""Child processes of the bench (peak memory, forced host devices): ``python experiments/bench.py --child
KIND JSON`` prints one JSON line."""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from .config import ROOT
from .machine import measure

SCRIPT = ROOT / "experiments" / "bench.py"  # what a child runs: `python experiments/bench.py --child`


def run_child(kind: str, args: dict, env_extra: dict | None = None, timeout: int = 900) -> dict:
    env = dict(os.environ)
    env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    env.update(env_extra or {})
    cmd = [sys.executable, str(SCRIPT), "--child", kind, json.dumps(args)]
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

    db = mj.MVDT.faithful().build_database(mj.load_catalog(args["catalog"]), args["fov"])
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
        jax.block_until_ready(mj.solve(mj.MVDT.faithful(), db, xy, valid))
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
            ident = mj.MVDT.faithful(devices=d)
            m = measure(
                lambda ident=ident: mj.solve(ident, db, xy, valid),
                repeats=args["repeats"],
                target_s=args["target_s"],
                max_repeats=args["max_repeats"],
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
