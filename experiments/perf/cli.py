"""The run (every section in turn), the summary against the targets (:data:`~.config.TARGETS`), the
outputs and the command line of ``python experiments/bench.py``."""

from __future__ import annotations

import argparse
import csv
import gc
import json
import os
import platform
import shlex
import sys
import time
import traceback
from pathlib import Path

from .cascade import section_cascade, write_cascade_table
from .child import _child_main
from .config import CSV_FIELDS, PAPER_TIME_S, ROOT, TARGETS, BenchConfig, Results, _fmt, _pct, _table
from .devices import section_devices
from .limit import section_limit
from .machine import Bench, _loadavg, machine_info
from .paper import section_paper
from .peer import section_peer
from .resources import section_resources
from .scaling import section_scaling

SECTION_FUNCTIONS = {
    "peer": section_peer,
    "paper": section_paper,
    "resources": section_resources,
    "limit": section_limit,
    "scaling": section_scaling,
    "devices": section_devices,
    "cascade": section_cascade,
}
SECTIONS = tuple(SECTION_FUNCTIONS)  # in run order: peer, paper, resources, limit, scaling, devices, cascade


def _memory_maps() -> int | None:
    """This process's memory mappings (Linux: lines of ``/proc/self/maps``), ``None`` elsewhere."""
    try:
        with open("/proc/self/maps") as f:
            return sum(1 for _ in f)
    except OSError:
        return None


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
            SECTION_FUNCTIONS[name](bench)
        except Exception as e:  # noqa: BLE001 -- one failed section must not lose the others
            traceback.print_exc()
            res.note(f"section {name} failed: {e!r}")
            res.section(f"## {name}\n\nFailed: `{e!r}`\n")
        timings[name] = time.perf_counter() - t
        # every compiled kernel holds memory mappings: with all sections' kernels kept, XLA crashes past
        # Linux's per-process limit (vm.max_map_count; "LLVM compilation error: Cannot allocate memory",
        # docs/CASCADE.md). No section reuses another's kernels, so each starts from cleared caches.
        jax.clear_caches()
        gc.collect()
        maps = _memory_maps()
        after = "" if maps is None else f" ({maps:,} memory maps after)"
        print(f"   {name}: {timings[name]:.0f} s{after}", flush=True)
    env["loadavg_end"] = _loadavg()
    env["wall_s"] = time.perf_counter() - t_start
    for k, v in timings.items():
        res.add("run", "section wall time", k, v, "s")
    res.add("run", "total wall time", "wall_s", env["wall_s"], "s")
    if getattr(bench, "cascade_md", None):
        write_cascade_table(cfg, bench.cascade_md, env, command)
    if [s for s in SECTIONS if getattr(cfg, s)] != ["cascade"]:  # --only cascade keeps perf.md as it is
        write_outputs(cfg, res, env, command)
    return res


def _cascade_summary(sel) -> list:
    """The targets of the default cascade (section 7), per FOV and (σ, φ): its throughput against
    tetra3rs on the same frames (brightest first, one process), and its labels, map success and wrong-ID
    rate; and the single-frame latency."""
    rows = []
    peer = {(r["fov_deg"], r["note"]): r["value"] for r in sel("cascade", "frames_per_s",
                                                            "tetra3rs brightest (1 process)")}
    peer_ok = {(r["fov_deg"], r["note"]): r["value"] for r in sel("cascade", "map_success",
                                                               "tetra3rs brightest (1 process)")}
    mine = {(m, r["fov_deg"], r["note"]): r["value"] for m in ("label_agreement", "map_success",
                                                               "wrong_id_rate")
            for r in sel("cascade", m, "cascade default")}
    for r in sel("cascade", "maps_per_s", "cascade default"):
        key = (r["fov_deg"], r["note"])
        where = f"sensor {r['fov_deg']:g}°, {r['note'].replace('sigma', 'σ').replace('phi', 'φ')}"
        if key in peer:
            v = r["value"] / peer[key]
            rows.append([f"improved cascade throughput / tetra3rs (brightest, 1 process), {where}", "≥ 2",
                         f"{_fmt(v)}× ({_fmt(r['value'])} against {_fmt(peer[key])} /s)",
                         "yes" if v >= TARGETS["peer_ratio"] else "**no**"])
        agree, ok, wrong = (mine.get((m, *key)) for m in ("label_agreement", "map_success", "wrong_id_rate"))
        if None in (agree, ok, wrong):
            continue
        ok_peer = peer_ok.get(key)
        met = agree >= 0.999 and wrong <= 1e-4 and (ok_peer is None or ok >= ok_peer)
        vs = "" if ok_peer is None else f" (tetra3rs {100 * ok_peer:.2f} %)"
        rows.append([f"cascade labels = λ=N, map success, wrong-ID, {where}",
                     "≥ 99.9 %, ≥ tetra3rs's, ≤ 0.01 %",
                     f"{100 * agree:.3f} %, {100 * ok:.2f} %{vs}, {100 * wrong:.4f} %",
                     "yes" if met else "**no**"])
    for r in sel("cascade", "latency_ms", "cascade default"):
        rows.append([f"single-frame latency, cascade, sensor {r['fov_deg']:g}°", "≤ 0.2 ms",
                     f"{_fmt(r['value'])} ms", "yes" if r["value"] <= 0.2 else "**no**"])
    return rows


def summary(res: Results) -> str:
    """The targets against what this run measured (one row per target and FOV/mode)."""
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
    rows += _cascade_summary(sel)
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
    return "## Summary: the targets\n\n" + _table(["target", "goal", "measured", "met"], rows)


def write_outputs(cfg, res: Results, env: dict, command: str):
    """``perf.csv``, ``perf_env.csv`` and ``perf.md`` under ``--out`` (default: the repository's
    ``results/``): the rows, the environment, and the head, summary, sections and notes."""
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
        "# Performance benchmark (experiments/bench.py)\n",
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
    p = argparse.ArgumentParser(description="MVDT-SI performance benchmark")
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
    """Split the CPU into ``n`` XLA host devices (0 = one per core) so that MVDT-SI -- which shards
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
