"""The cascade's stage-1 padding ladder against its compile time: one measured table.

    python experiments/cascade_buckets.py                       # -> results/tables/cascade_buckets.md
    python experiments/cascade_buckets.py --fovs 12 --batch 512 --out /tmp/cb.md   # a quick look

Stage 1 runs each chunk of size-sorted maps at the smallest of ``stage1_sizes(N, stage1_buckets)`` that
holds it; every size is one more branch of the stage-1 kernel to trace and compile. Per FOV and (σ, φ)
this runs the cascade (``mj.solve(mj.Cascade(config=CascadeConfig(stage1_buckets=j)), ...)``) on the same
sensor frames (those of ``experiments/bench.py``'s cascade section: 1024 px, 0.5 px noise, told the
frames' camera: optical centre and focal length given) with each ``stage1_buckets`` in turn and reports

- the stage-1 kernel's compile time (JAX's own trace, lowering and XLA compile events for
  ``_stage1_batch``) and the whole first call's, from cleared caches (``jax.clear_caches()``: stage 2's
  kernels compile in every row too);
- its steady time per batch: the whole cascade and stage 1 alone (``profile=True``), median of
  ``--repeats`` calls after the first, the rows called in turn in every round (same load);
- whether the labels equal the default ladder's (they must: the padding changes no label).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import os
import statistics
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: the repository root on the path for `experiments`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
                  "/jax/core/compile/backend_compile_duration")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--fovs", type=float, nargs="+", default=(12.0, 16.0))
    p.add_argument("--noise", nargs="+", default=("0,0", "2,2"), help="sigma,phi pairs")
    p.add_argument("--ladders", type=int, nargs="+", default=(1, 2, 3, 4), help="stage1_buckets values")
    p.add_argument("--batch", type=int, default=2048)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--seed", type=int, default=0, help="frames of the bench: seed + 3000 + setting index")
    p.add_argument("--out", default=str(ROOT / "results" / "tables" / "cascade_buckets.md"))
    return p.parse_args(argv)


def main(argv=None) -> Path:
    args = parse_args(argv)
    os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    import jax
    import jax.monitoring as monitoring

    import mvdt_jax as mj
    from experiments.perf.cascade import sensor_frames
    from experiments.perf.config import _table
    from experiments.perf.machine import machine_info
    from mvdt_jax.cascade import CascadeConfig, stage1_sizes

    compile_s = collections.Counter()

    def listen(event, duration, fun_name=None, **_):
        if event in COMPILE_EVENTS and fun_name in ("_stage1_batch", "jit(_stage1_batch)"):
            compile_s[event] += duration

    monitoring.register_event_duration_secs_listener(listen)
    env = machine_info()
    cat = mj.load_catalog()
    improved = mj.MVDT.improved()
    rows, t_start = [], time.perf_counter()
    for fov in args.fovs:
        db = improved.build_database(cat, fov)
        for k, pair in enumerate(args.noise):
            sigma, phi = (int(x) for x in pair.split(","))
            seed = args.seed + 3000 + k
            xy, valid, _, camera = sensor_frames(mj, db, args.batch, sigma, phi, seed)
            ladders = {j: mj.Cascade(improved, config=CascadeConfig(stage1_buckets=j)) for j in args.ladders}
            first, out = {}, {}
            for j, cascade in ladders.items():  # first calls from cold caches: each row compiles everything
                jax.clear_caches()
                compile_s.clear()
                t = time.perf_counter()
                out[j] = jax.block_until_ready(mj.solve(cascade, db, xy, valid, camera=camera))
                first[j] = (time.perf_counter() - t, sum(compile_s.values()))
            total, stage1 = {j: [] for j in ladders}, {j: [] for j in ladders}
            for _ in range(args.repeats):
                for j, cascade in ladders.items():
                    t = time.perf_counter()
                    jax.block_until_ready(mj.solve(cascade, db, xy, valid, camera=camera))
                    total[j].append(time.perf_counter() - t)
                    profiled = dataclasses.replace(cascade, profile=True)
                    stage1[j].append(mj.solve(profiled, db, xy, valid, camera=camera).detail.stage_s[0])
            default = CascadeConfig().stage1_buckets
            ref = np.asarray(out[default if default in out else args.ladders[-1]].labels)
            for j in ladders:
                res = out[j]
                st = res.detail  # the cascade's CascadeStats
                same = float(np.mean(np.all(np.asarray(res.labels) == ref, axis=1)))
                med = statistics.median(total[j])
                rows.append([f"{fov:g}°, σ={sigma}, φ={phi}", j, str(stage1_sizes(xy.shape[1], j)),
                             first[j][1], first[j][0], 1e3 * statistics.median(stage1[j]), 1e3 * med,
                             args.batch / med, f"{100 * st.certified.mean():.2f} %", f"{100 * same:.2f} %"])
                print(rows[-1], flush=True)
    text = ("# The cascade's stage-1 padding ladder and its compile time\n\n"
            f"Generated by `python experiments/cascade_buckets.py` on {env['timestamp']}: "
            f"{env['cpu_model']}, "
            f"{env['cpu_count']} logical CPUs, {env['n_devices']} devices, jax {jax.__version__}, mvdt_jax "
            f"at {env['mvdt_jax_tree']}; load average at start {env['loadavg_start']}, at end "
            f"{[round(x, 2) for x in os.getloadavg()]}; {time.perf_counter() - t_start:.0f} s. Sensor frames "
            "of the bench's cascade section "
            f"({args.batch} per setting, 1024 px, 0.5 px noise, optical centre and focal length given), "
            "`mj.solve(mj.Cascade(mj.MVDT.improved(), config=CascadeConfig(stage1_buckets=j)), db, xy, "
            "valid, camera=maps.camera)`. Compile: JAX's trace, "
            "lowering and XLA compile events of the stage-1 kernel (`_stage1_batch`); first call: the "
            "whole first call, with JAX's caches cleared before it (stage 2's kernels included). Times: "
            f"median of {args.repeats} calls after the first, the ladders called in turn in every round; "
            "stage 1 from `profile=True`. Labels: maps whose labels equal the default ladder's "
            f"({CascadeConfig().stage1_buckets}).\n\n"
            + _table(["setting", "stage1_buckets", "paddings", "stage-1 compile s", "first call s",
                      "stage 1 ms", "cascade ms", "maps/s", "stage 1 decides", "labels = default"], rows))
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    print(f"wrote {path}")
    return path


if __name__ == "__main__":
    main()
