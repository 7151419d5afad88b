"""Section 4, know the limit: this machine's ceiling, FLOPs and bytes per map of every stage (analytic
and XLA's), the time of every stage and the achieved fraction.

The stages timed are the library's own per-map stages (:func:`stage_functions`: the public
:func:`mvdt_jax.mvdt.hypotheses` and :func:`mvdt_jax.mvdt.finish`, called, not copied), so a change to
MVDT-SI shows in the profile. They are coarser than the analytic counts (:func:`analytic_counts`: nearest
neighbours, features, window search, verification, attitude): the first four are all inside
``hypotheses``, whose time the profile reports as one and whose analytic split it tabulates.
"""

from __future__ import annotations

import math
import traceback

import numpy as np

from .config import _fmt, _pct, _table
from .figures import _bar
from .machine import Bench, measure

# which analytic steps (analytic_counts) each timed stage (stage_functions) runs
STAGE_STEPS = {
    "hypotheses": ("nearest neighbours", "features", "window search", "verification"),
    "camera fit": ("attitude",),
}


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
        "repeats_mm": len(r_mm["times"]),
        "repeats_cp": len(r_cp["times"]),
    }


def analytic_counts(
    n, r, v, w, m, t, k, c=12, cand=1, refine_rounds=0, n_iter=6, one_to_one=False, skip_w=0, verify_top=0
) -> dict:
    """FLOPs and bytes per map of each step of MVDT-SI, counted from the shapes.

    n = n_max points, r = references, v = views, q = r*v queries, w = window, m = guide capacity,
    t = strip (0 -> m), k = guide stars, c = feature columns, cand = candidates per query (so q*cand
    hypotheses are verified), refine_rounds = relabel+refit rounds (improved mode), n_iter = camera-fit
    iterations. Bytes = data each step must read or write (inputs, outputs, database rows it gathers),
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


def stage_functions(cfg_m) -> dict:
    """MVDT-SI's per-map stages for the configuration ``cfg_m`` (an :class:`~mvdt_jax.MVDTConfig`), each
    ``f(db, *per_map_args)`` calling the library's public stage as :func:`mvdt_jax.mvdt.identify_one`
    chains them:

    - ``"hypotheses"`` (steps 1-6, :func:`mvdt_jax.mvdt.hypotheses`): ``(xy [N, 2], valid [N], draws [N])``
      -> the winning hypothesis (a dict with its labels): the references, their nearest neighbours, the
      view features, the window (and, improved, skip-table) search, the box verification of every
      hypothesis (improved: the ``verify_top`` best) and the winner (improved: one-to-one labels);
    - ``"camera fit"`` (step 7, :func:`mvdt_jax.mvdt.finish`): ``(xy, valid, camera [3], hypothesis)`` ->
      the map's :class:`~mvdt_jax.Solution`: the camera fitted to the winner's labels and, improved, the
      relabel rounds and the rejection tests.

    The library exposes no finer stage that runs without its glue (the hypotheses' ordering, the
    ``verify_top`` choice, the winner), so neighbours, features, window search and verification are timed
    together rather than re-implemented here."""
    from mvdt_jax import mvdt

    def hypotheses(db, xy, valid, draws):
        return mvdt.hypotheses(xy, valid, draws, db, cfg_m)

    def camera_fit(db, xy, valid, camera, hyp):
        return mvdt.finish(xy, valid, camera, hyp, db, cfg_m)

    return {"hypotheses": hypotheses, "camera fit": camera_fit}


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
        try:
            md += _profile_mode(bench, ceil, fov, mode)
        except Exception as e:  # noqa: BLE001 -- one mode's failure must not lose the other's profile
            res.note(f"stage profile failed for {mode} mode: {e!r}")
            traceback.print_exc()
            md += f"Stage profile ({mode}) failed: `{e!r}` (see notes).\n\n"
    res.section(md)


def _stage_inputs(bench: Bench, ident, xy, valid):
    """The kernel's inputs of a host batch, as the public call prepares them
    (:func:`mvdt_jax.batching.prepare_batch`: keys, the camera's known parts -- nothing told here -- and
    the flux slot; then :func:`mvdt_jax.batching.reference_draws`), on the device: ``(xy, valid, draws,
    cameras)`` for the ``B`` maps, the configuration the kernel runs and the maps per device (the call
    splits the batch over every local device)."""
    import jax.numpy as jnp

    from mvdt_jax import batching

    b = xy.shape[0]
    prep = batching.prepare_batch(xy, valid, ident.config, ident.resolved_run, key=bench.cfg.seed,
                                  check=False)
    xy_d, valid_d = jnp.asarray(prep.xy[:b]), jnp.asarray(prep.valid[:b])
    keys, flux = jnp.asarray(prep.keys[:b]), jnp.asarray(prep.flux[:b])
    draws = batching.reference_draws(xy_d, valid_d, keys, flux, prep.cfg)
    return (xy_d, valid_d, draws, jnp.asarray(prep.cameras[:b])), prep.cfg, -(-b // prep.n_devices)


def _batched_stages(fns: dict, n: int, chunk: int, cfg_m) -> tuple[dict, int]:
    """Each stage jitted over a batch in the groups the driver (:func:`mvdt_jax.batching.map_chunks`,
    one size bucket) vectorises it in: the hypotheses in sub-chunks of
    :func:`~mvdt_jax.batching.hypothesis_sub_chunk` maps (``chunk`` when a reference subset keeps the
    intermediates small), the camera fit in chunks of ``chunk``. -> (jitted stages, the sub-chunk)."""
    import jax

    from mvdt_jax import batching

    every_ref = cfg_m.lam is None or cfg_m.lam >= n
    sub = min(batching.hypothesis_sub_chunk(n, chunk) if every_ref else chunk, chunk)
    width = {"hypotheses": sub, "camera fit": chunk}

    def batched(f, k):
        return jax.jit(lambda db, *args: jax.lax.map(lambda a: f(db, *a), args, batch_size=k))

    return {name: batched(f, width[name]) for name, f in fns.items()}, sub


def _profile_mode(bench: Bench, ceil: dict, fov: float, mode: str) -> str:
    import jax

    cfg, res, mj = bench.cfg, bench.res, bench.mj
    db = bench.db(fov)
    b = cfg.profile_batch
    xy, valid, _ = bench.sensor_maps(fov, b)  # physical frames, host arrays
    n = xy.shape[1]
    # buckets=1: one kernel at the padded size N, the shapes the stage functions and counts describe
    ident = mj.MVDT.of(None, mode, buckets=1)
    run_m = ident.resolved_run
    (xy_d, valid_d, draws, cameras), cfg_m, per_device = _stage_inputs(bench, ident, xy, valid)
    n_refs = n
    v_ = cfg_m.views
    k = db.n_stars
    w_ = min(cfg_m.window, k)
    skip = cfg_m.skip and cfg_m.triangles == 2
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
        skip_w=cfg_m.skip_window if skip else 0,
        verify_top=cfg_m.verify_top,
    )
    chunk = min(run_m.chunk, per_device)  # the chunk width of the whole call's kernel on each device
    fns = stage_functions(cfg_m)
    j, sub = _batched_stages(fns, n, chunk, cfg_m)
    shape_txt = (
        f"N = n_max = {n}, R = {n_refs} (λ=N), V = {v_}, Q = R·V = {n_refs * v_} queries, candidates "
        f"{cfg_m.n_cand}"
        + (f" + {cfg_m.n_cand} from the skip table (window {cfg_m.skip_window})" if skip else "")
        + (f", the {cfg_m.verify_top} best verified" if cfg_m.verify_top else "")
        + f", W = {cfg_m.window}, M = {db.capacity}, T = {cfg_m.strip}, K = {k}, chunk = {chunk}"
        + (f" (hypotheses in sub-chunks of {sub})" if sub < chunk else "")
        + ", `buckets=1` (every map at the padded size; the default size buckets run the same kernels on "
        "smaller paddings)" + (f", relabel rounds {cfg_m.refine_rounds}" if cfg_m.refine else "")
    )
    # the whole identification: the public call on host arrays (checks, transfer) and on the device
    # arrays the stages get, check=False (the kernel only)
    m_pub = bench.time_identify(fov, xy, valid, None, mode=mode, label="sensor buckets=1", buckets=1)
    m_dev = measure(
        bench.identify_fn(fov, xy_d, valid_d, None, mode, check=False, buckets=1),
        repeats=cfg.repeats,
        target_s=cfg.target_s,
        max_repeats=cfg.max_repeats,
    )
    hyp = jax.block_until_ready(j["hypotheses"](db, xy_d, valid_d, draws))
    sol = jax.block_until_ready(j["camera fit"](db, xy_d, valid_d, cameras, hyp))
    # the stages chained must give the whole identification's labels (else they are not its stages)
    agree = float(np.mean(np.all(np.asarray(sol.labels) == np.asarray(m_dev["out"].labels), axis=1)))
    args = {"hypotheses": (xy_d, valid_d, draws), "camera fit": (xy_d, valid_d, cameras, hyp)}
    stage_t, stage_n, costs = {}, {}, {}
    common = dict(fov=fov, protocol="sensor", mode=mode, lam=None, batch=b, n_max=n)
    for name, a in args.items():
        mt = measure(
            lambda name=name, a=a: j[name](db, *a),
            repeats=cfg.repeats,
            target_s=cfg.target_s / 2,
            max_repeats=cfg.max_repeats,
        )
        stage_t[name], stage_n[name] = mt["median_s"] / b, len(mt["times"])
        one_map = jax.tree_util.tree_map(lambda x: x[0], a)
        costs[name] = (
            _cost(fns[name], db, *one_map) if cfg.xla_cost else {"flops": float("nan"), "bytes": float("nan")}
        )
        if "error" in costs[name]:
            res.note(f"XLA cost analysis unavailable for {name}: {costs[name]['error']}")
    res.add("limit", "stages vs whole identify", "label_agreement", agree, "", **common,
            note="maps whose chained stages' labels equal the whole identification's")
    if agree < 1.0:
        res.note(f"stage profile ({mode}): the chained stages' labels equal the whole identification's in "
                 f"{100 * agree:.2f} % of the maps only")
    stage_counts = {
        name: {m: sum(counts[s][m] for s in steps) for m in ("flops", "bytes")}
        for name, steps in STAGE_STEPS.items()
    }
    pf, pb = ceil["flops_per_s"], ceil["bytes_per_s"]
    total = sum(stage_t.values())
    whole, pub = m_dev["median_s"] / b, m_pub["median_s"] / b
    tot = {
        "fa": sum(c["flops"] for c in counts.values()),
        "ba": sum(c["bytes"] for c in counts.values()),
        "fx": sum(c["flops"] for c in costs.values()),
        "bx": sum(c["bytes"] for c in costs.values()),
    }
    for step, an in counts.items():  # the analytic steps: counts only (their times are the stages')
        res.add("limit", step, "flops_per_map_analytic", an["flops"], "FLOP", **common, note=an["formula"])
        res.add("limit", step, "bytes_per_map_analytic", an["bytes"], "B", **common)
    rows = []
    for name, t in stage_t.items():
        an, xla = stage_counts[name], costs[name]
        steps = " + ".join(STAGE_STEPS[name])
        res.add("limit", name, "time_per_map_s", t, "s", repeats=stage_n[name], **common)
        res.add("limit", name, "flops_per_map_analytic", an["flops"], "FLOP", **common, note=steps)
        res.add("limit", name, "bytes_per_map_analytic", an["bytes"], "B", **common, note=steps)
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
        ("public call (host arrays: checks, transfer)", pub),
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
    hyp_flops = stage_counts["hypotheses"]["flops"]
    split = [
        [s, counts[s]["flops"], 100 * counts[s]["flops"] / hyp_flops, counts[s]["bytes"]]
        for s in STAGE_STEPS["hypotheses"]
    ]
    md = (
        f"**Stages, {mode} mode** (sensor protocol {fov:g}°, λ=N, batch {b}; {shape_txt}). Each stage is "
        "the library's public per-map stage (`mvdt_jax.mvdt.hypotheses`: steps 1-6, references to the "
        "winning hypothesis; `mvdt_jax.mvdt.finish`: step 7, the camera fit"
        + (", relabel rounds and rejection" if cfg_m.refine else "")
        + "), jitted under `lax.map` in the groups the batch driver vectorises it in, on the outputs of "
        f"the previous stage; chained, they give the whole identification's labels in {100 * agree:.2f} % "
        "of the maps. Analytic counts come from the shapes (formulas in `perf.csv`); XLA counts from "
        "`jit(f).lower(...).compile().cost_analysis()` of the per-map function (XLA's \"bytes accessed\" "
        "sums the operands of every op, cache-resident ones included, so it can exceed what DRAM could "
        "deliver). Fractions: analytic FLOP/s over the matmul ceiling, bytes/s over the copy ceiling.\n\n"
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
        + ").\n\n"
        + f"The hypotheses stage's analytic work by step ({mode}; one timed stage in the library):\n\n"
        + _table(["step", "FLOPs (analytic)", "% of the stage's FLOPs", "bytes (analytic)"], split)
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
