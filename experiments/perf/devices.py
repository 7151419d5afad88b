"""Section 6: the batch sharded over every device (on a CPU: forced host devices, in a child process)."""

from __future__ import annotations

import os

import numpy as np

from .child import run_child
from .config import _table
from .machine import Bench, measure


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
                bench.identify_fn(fov, xy, valid, None, devices=d),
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
