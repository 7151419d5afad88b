"""Section 4, know the limit: this machine's ceiling, FLOPs and bytes per map of every stage (analytic
and XLA's), the time of every stage and the achieved fraction."""

from __future__ import annotations

import importlib
import math
import traceback

from .config import _fmt, _pct, _table
from .figures import _bar
from .machine import Bench, measure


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
    run_m = idm.RunOptions().resolved(mode)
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
        + f", W = {cfg_m.window}, M = {db.capacity}, T = {cfg_m.strip}, K = {k}, chunk = {run_m.chunk}"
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
    chunk = min(run_m.chunk, b)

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
