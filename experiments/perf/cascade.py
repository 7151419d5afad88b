"""Section 7: the improved-mode cascade (:func:`mvdt_jax.cascade.identify_cascade`, issue 14) against
un-cascaded improved mode λ=N on the same sensor-protocol frames, side by side in one run.

Per FOV and (σ, φ): label agreement with the un-cascaded path (every differing map listed), map success
and wrong-ID rate of both, throughput (repeats interleaved, medians), the fraction of maps stage 1
decides and a stage profile. Writes ``tables/cascade.md`` (the command at its top) besides its part of
``perf.md``; a run of this section alone (``--only cascade``) writes only ``cascade.md``.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np

from .config import ROOT, _fmt, _pct, _table
from .machine import Bench

CENTRE_PX = 512.0  # the optical centre of the 1024 px sensor frames (experiments/sweep.py)


def _frames(bench: Bench, fov, n, sigma, phi, seed):
    """:func:`sensor_frames` of the bench's database, frame size and noise."""
    return sensor_frames(bench.mj, bench.db(fov), n, sigma, phi, seed, bench.cfg.width_px, bench.cfg.noise_px)


def sensor_frames(mj, db, n, sigma, phi, seed, width_px: int = 1024, noise_px: float = 0.5):
    """``n`` sensor frames of ``db`` (``width_px`` px, ``noise_px`` px noise), padding trimmed to the
    largest frame (multiple of 8, valid points first) -> ``(xy, valid, truth, parity, focal_px)``;
    ``focal_px`` the frames' focal length in pixels (the same for every frame: ``(width / 2) /
    tan(FOV / 2)``)."""
    m = mj.simulate(db, seed, n_maps=n, protocol="sensor", sigma=sigma, phi=phi, width_px=width_px,
                    noise_px=noise_px)
    xy, valid, truth = np.asarray(m.xy), np.asarray(m.valid), np.asarray(m.truth)
    order = np.argsort(~valid, axis=1, kind="stable")
    xy = np.take_along_axis(xy, order[..., None], axis=1)
    valid, truth = np.take_along_axis(valid, order, axis=1), np.take_along_axis(truth, order, axis=1)
    nm = min(xy.shape[1], max(8, 8 * -(-int(valid.sum(1).max()) // 8)))
    focal_px = float(np.asarray(m.info["f_px"]).reshape(-1)[0])
    return xy[:, :nm], valid[:, :nm], truth[:, :nm], m.parity, focal_px


def _interleaved(fns: dict, repeats: int) -> tuple[dict, dict, dict]:
    """One first call of each (compile), then ``repeats`` rounds calling each in turn, so that every
    variant sees the same machine load. -> (first-call seconds, steady seconds lists, last outputs)."""
    import jax

    first, times, outs = {}, {k: [] for k in fns}, {}
    for k, f in fns.items():
        t = time.perf_counter()
        outs[k] = jax.block_until_ready(f())
        first[k] = time.perf_counter() - t
    for _ in range(repeats):
        for k, f in fns.items():
            t = time.perf_counter()
            outs[k] = jax.block_until_ready(f())
            times[k].append(time.perf_counter() - t)
    return first, times, outs


def _map_ok(labels, truth, valid):
    return np.all((labels == truth) | ~valid, axis=1) & valid.any(axis=1)


def _tetra3rs_row(bench: Bench, fov, xy, valid, truth, parity, rate0, setting, note) -> list | None:
    """tetra3rs on the same frames through the solver registry (one process, brightest first with the
    true magnitudes, as perf.md's "with brightness"): its own solve time summed over the frames (our
    conversion excluded), best of ``repeats`` runs. ``None`` when tetra3rs is not installed. ``note``: the
    results rows' note, the cascade rows' of the same frames (the summary pairs them)."""
    mj = bench.mj
    if not mj.SOLVERS["tetra3rs"].available():
        return None
    if fov not in bench.cascade_peers:
        bench.cascade_peers[fov] = mj.make_solver("tetra3rs", bench.cat, fov, order="brightest")
    solver = bench.cascade_peers[fov]
    w = bench.cfg.width_px
    camera = mj.MapCamera(parity=parity, width_px=w, height_px=w)
    runs = [solver.solve(mj.MapBatch(xy, valid, truth=truth, key=bench.cfg.seed), camera)
            for _ in range(bench.cfg.repeats)]
    own_s = min(float(np.sum(r.detail.solve_ms)) / 1e3 for r in runs)
    rate = xy.shape[0] / own_s
    ev = mj.evaluate(runs[-1].labels, truth, valid)
    solved = float(np.mean(runs[-1].identified))
    for metric, value, unit in (("frames_per_s", rate, "1/s"), ("map_success", ev["map_success"], ""),
                                ("wrong_id_rate", ev["wrong_id_rate"], "")):
        bench.res.add("cascade", "tetra3rs brightest (1 process)", metric, value, unit, fov=fov,
                      protocol="sensor", note=note)
    return [setting, f"tetra3rs, brightest first, 1 process ({100 * solved:.1f} % solved)", rate,
            f"{rate / rate0:.2f}×", "–", "–", "–", "–", f"{100 * ev['map_success']:.2f} %",
            f"{100 * ev['wrong_id_rate']:.4f} %"]


def _no_focal_row(bench: Bench, db, xy, valid, truth, kw, setting) -> list:
    """Map success and wrong-ID rate of improved λ=N on the same frames without the focal length (one
    call, not timed: the same kernel, the focal length is data): what the focal length's plate-scale
    test rejects."""
    kw = {k: v for k, v in kw.items() if k != "focal"}
    r = bench.mj.identify(db, xy, valid, lam=None, mode="improved", **kw)
    ev = bench.mj.evaluate(np.asarray(r.labels), truth, valid)
    bench.res.add("cascade", "improved λ=N, no focal", "wrong_id_rate", ev["wrong_id_rate"], "",
                  protocol="sensor", note=setting)
    return [setting, "improved λ=N, focal length not given (not timed)", "–", "–", "–", "–", "–", "–",
            f"{100 * ev['map_success']:.2f} %", f"{100 * ev['wrong_id_rate']:.4f} %"]


def _latency_rows(bench: Bench, fov, xy, valid, truth, parity, focal_px, setting, identify_cascade,
                  repeats=30) -> list:
    """Single-frame latency after compilation: the public ``identify`` (improved λ=N) and the cascade on
    one frame at a time (``devices=1``, the frames of the batch in turn), median of ``repeats`` calls; and
    tetra3rs's own median solve time per frame on the batch (``None`` rows dropped when not installed)."""
    import jax

    mj = bench.mj
    db = bench.db(fov)
    kw = dict(parity=parity, optical_centre=(CENTRE_PX, CENTRE_PX), focal=focal_px, devices=1)
    calls = {"improved λ=N, identify": lambda i: mj.identify(db, xy[i], valid[i], mode="improved", **kw),
             "cascade default": lambda i: identify_cascade(db, xy[i], valid[i], **kw)}
    rows = []
    for name, f in calls.items():
        jax.block_until_ready(f(0))
        ts = []
        for i in range(repeats):
            t = time.perf_counter()
            jax.block_until_ready(f(i % xy.shape[0]))
            ts.append(time.perf_counter() - t)
        ms = 1e3 * statistics.median(ts)
        bench.res.add("cascade", name, "latency_ms", ms, "ms", fov=fov, protocol="sensor", note=setting)
        rows.append([setting, name, ms])
    peer = bench.cascade_peers.get(fov)
    if peer is not None:
        w = bench.cfg.width_px
        r = peer.solve(mj.MapBatch(xy, valid, truth=truth, key=bench.cfg.seed),
                       mj.MapCamera(parity=parity, width_px=w, height_px=w))
        ms = float(np.median(r.detail.solve_ms))
        bench.res.add("cascade", "tetra3rs brightest (1 process)", "latency_ms", ms, "ms", fov=fov,
                      protocol="sensor", note=setting)
        rows.append([setting, "tetra3rs, brightest first (its own solve time, median)", ms])
    return rows


def section_cascade(bench: Bench):
    from mvdt_jax.cascade import CascadeConfig, identify_cascade

    cfg, res, mj = bench.cfg, bench.res, bench.mj
    bench.cascade_peers = getattr(bench, "cascade_peers", {})
    rows, diff_rows, profile_rows, latency_rows = [], [], [], []
    for fov in cfg.fovs:
        db = bench.db(fov)
        for k, (sigma, phi) in enumerate(cfg.cascade_noise):
            xy, valid, truth, parity, focal_px = _frames(bench, fov, cfg.cascade_batch, sigma, phi,
                                                         cfg.seed + 3000 + k)
            b, n = xy.shape[:2]
            # the optical centre and the focal length, as tetra3rs gets the FOV (fov_estimate_deg)
            kw = dict(parity=parity, optical_centre=(CENTRE_PX, CENTRE_PX), focal=focal_px)
            variants = {"λ=N": None, **{_name(v): CascadeConfig(**v) for v in cfg.cascade_variants}}
            flux = _flux(bench, valid, truth)
            fns = _callers(mj, identify_cascade, db, xy, valid, kw, variants, flux)
            first, times, outs = _interleaved(fns, cfg.repeats)
            full = outs["λ=N"]
            flab = np.asarray(full.labels)
            setting = f"{fov:g}°, σ={sigma}, φ={phi}"
            common = dict(fov=fov, protocol="sensor", mode="improved", lam=None, batch=b, n_max=n)
            for name in fns:
                out = outs[name]
                r, st = (out, None) if name == "λ=N" else out
                lab = np.asarray(r.labels)
                ev = mj.evaluate(lab, truth, valid)
                same = np.all(lab == flab, axis=1)
                med = statistics.median(times[name])
                rate = b / med
                cert = None if st is None else float(st.certified.mean())
                item = "improved λ=N" if st is None else f"cascade {name}"
                for metric, value, unit in (("maps_per_s", rate, "1/s"), ("first_call_s", first[name], "s"),
                                            ("map_success", ev["map_success"], ""),
                                            ("wrong_id_rate", ev["wrong_id_rate"], ""),
                                            ("label_agreement", float(same.mean()), ""),
                                            ("stage1_decided", cert, "")):
                    if value is not None:
                        res.add("cascade", item, metric, value, unit, repeats=len(times[name]), **common,
                                note=f"sigma={sigma} phi={phi}")
                rate0 = b / statistics.median(times["λ=N"])
                rows.append([setting, "improved λ=N" if st is None else f"cascade {name}", rate,
                             f"{rate / rate0:.2f}×", first[name],
                             "–" if cert is None else f"{100 * cert:.2f} %",
                             "–" if st is None else f"{st.n_stage2} → {st.stage2_batch}",
                             f"{100 * same.mean():.3f} %" if st is not None else "–",
                             f"{100 * ev['map_success']:.2f} %", f"{100 * ev['wrong_id_rate']:.4f} %"])
                if st is None:
                    continue
                ok_c, ok_f = _map_ok(lab, truth, valid), _map_ok(flab, truth, valid)
                for i in np.nonzero(~same)[0][: cfg.cascade_list]:
                    verdict = f"{'right' if ok_c[i] else 'wrong'} / {'right' if ok_f[i] else 'wrong'}"
                    diff_rows.append([setting, name, int(i), "stage 1" if st.certified[i] else "stage 2",
                                      int(valid[i].sum()),
                                      f"{int(r.n_matched[i])} / {int(full.n_matched[i])}",
                                      f"{_fmt(float(r.rms_arcsec[i]))} / {_fmt(float(full.rms_arcsec[i]))}",
                                      verdict, int((lab[i] != flab[i]).sum())])
            rows.append(_no_focal_row(bench, db, xy, valid, truth, kw, setting))
            peer = _tetra3rs_row(bench, fov, xy, valid, truth, parity, b / statistics.median(times["λ=N"]),
                                 setting, f"sigma={sigma} phi={phi}")
            if peer is not None:
                rows.append(peer)
            if (sigma, phi) == (0, 0):
                latency_rows += _latency_rows(bench, fov, xy, valid, truth, parity, focal_px, setting,
                                              identify_cascade)
            # the stage profile of each cascade: one more call per variant that waits for every stage
            for name, cc in variants.items():
                if cc is None:
                    continue
                extra = {"flux": flux} if cc.stage1_reference == "brightest" else {}
                prof = [identify_cascade(db, xy, valid, cascade=cc, return_stats=True, profile=True, **kw,
                                         **extra)[1] for _ in range(cfg.repeats)]
                s1, sc, s2 = (statistics.median(p.stage_s[j] for p in prof) for j in range(3))
                total = s1 + sc + s2
                profile_rows.append([setting, name, s1 * 1e3, sc * 1e3, s2 * 1e3,
                                     f"{_pct(100 * s1 / total)} / {_pct(100 * sc / total)} / "
                                     f"{_pct(100 * s2 / total)} %"])
    head = (f"Frames: `mj.simulate(db, key, {cfg.cascade_batch}, protocol=\"sensor\", sigma=σ, phi=φ, "
            f"width_px={cfg.width_px}, noise_px={cfg.noise_px})`, padding trimmed to the largest frame; "
            "both paths called as `identify(db, xy, valid, mode=\"improved\", parity=maps.parity, "
            "optical_centre=(512, 512), focal=f_px)` on host arrays (f_px = 512 / tan(FOV/2), the "
            "frames' focal length, as tetra3rs is given the FOV; the row \"focal length not given\" is "
            "improved λ=N without it), the cascade as `identify_cascade(db, xy, valid, "
            "cascade=CascadeConfig(...), ...)`. Each row's time is the median of "
            f"{cfg.repeats} calls after the first (compile) call, the variants called in turn in every "
            "round (same load); speed-up against improved λ=N of the same frames in this run. "
            "\"stage 1 decides\": maps certified by stage 1; \"stage 2\": undecided maps → the padded "
            "stage-2 batch. Agreement: maps whose labels equal improved λ=N's exactly. tetra3rs: the same "
            "frames through `mj.make_solver(\"tetra3rs\", cat, fov, order=\"brightest\")` (brightness from "
            "the true magnitudes; the variant `stage1_reference=brightest` gets the same brightness as "
            "`flux`), one process, its own solve time summed over the frames (best of "
            f"{cfg.repeats} runs); its map success counts a frame right only when every detection is "
            "labelled right, and tetra3rs labels only the stars it matched.\n\n")
    table = _table(["setting", "path", "maps/s", "speed-up", "first call s", "stage 1 decides",
                    "stage 2", "labels = λ=N", "map success", "wrong-ID rate"], rows)
    diffs = ("Every map whose labels differ from improved λ=N (at most "
             f"{cfg.cascade_list} per setting and variant): none.\n" if not diff_rows else
             _table(["setting", "cascade", "map", "decided by", "valid pts", "n matched (cascade / λ=N)",
                     "RMS arcsec (cascade / λ=N)", "map (cascade / λ=N)", "labels differing"], diff_rows))
    prof = ("Stage profile (`profile=True`: each stage waited for; median of "
            f"{cfg.repeats} calls; ms per batch of {cfg.cascade_batch}; stage 1 and its certification are "
            "one kernel, the middle column is the certification mask's transfer to the host):\n\n"
            + _table(["setting", "cascade", "stage 1 + certification ms", "mask to host ms", "stage 2 ms",
                      "share (1 / mask / 2)"], profile_rows))
    lat = ("Single-frame latency after compilation (one frame per call, `devices=1`, median of 30 calls "
           "over the batch's frames in turn; the public call, host checks and transfers included; issue "
           "14's target is 0.2 ms):\n\n" + _table(["setting", "path", "ms per frame"], latency_rows))
    body = head + table + "\n" + diffs + "\n" + prof + "\n" + lat
    res.section("## 7. Improved-mode cascade against improved λ=N (issue 14)\n\n" + body)
    bench.cascade_md = body


def _callers(mj, identify_cascade, db, xy, valid, kw, variants, flux) -> dict:
    """The calls timed: improved λ=N, then each cascade variant (``return_stats=True``; a brightest-first
    stage 1 gets ``flux``)."""
    fns = {"λ=N": lambda: mj.identify(db, xy, valid, lam=None, mode="improved", **kw)}
    for name, cc in variants.items():
        if cc is not None:
            extra = {"flux": flux} if cc.stage1_reference == "brightest" else {}
            fns[name] = lambda cc=cc, extra=extra: identify_cascade(db, xy, valid, cascade=cc,
                                                                    return_stats=True, **kw, **extra)
    return fns


def _flux(bench: Bench, valid, truth):
    """``[B, N]`` brightness of every point (``10**(-0.4 V)``) as tetra3rs's brightest-first order gets it
    (:func:`mvdt_jax.peers.common.brightness_order` with the bench seed): true stars their catalog V, false
    stars a V drawn between the frame's brightest and faintest true star."""
    from mvdt_jax.peers.common import brightness_order

    mag = dict(zip(bench.cat.ids.tolist(), bench.cat.magnitudes.tolist(), strict=True))
    orders, mags = brightness_order(valid, truth, np.vectorize(mag.get, otypes=[float]),
                                    np.random.default_rng(bench.cfg.seed))
    flux = np.zeros(valid.shape, np.float32)
    for b, (idx, m) in enumerate(zip(orders, mags, strict=True)):
        flux[b, idx] = 10.0 ** (-0.4 * np.asarray(m, np.float64))
    return flux


def _name(v: dict) -> str:
    return "default" if not v else ", ".join(f"{k}={v[k]}" for k in sorted(v))


def write_cascade_table(cfg, body: str, env: dict, command: str) -> Path:
    """``tables/cascade.md`` under ``--out`` (default: the repository's ``results/``)."""
    base = Path(cfg.out) if cfg.out else ROOT / "results"
    path = base / "tables" / "cascade.md"
    path.parent.mkdir(parents=True, exist_ok=True)
    text = ("# Improved-mode cascade (experiments/bench/cascade.py, issue 14)\n\n"
            f"Generated by `{command}` on {env['timestamp']}: {env['cpu_model']}, "
            f"{env['cpu_count']} logical CPUs, devices "
            f"{', '.join(env['devices'])}, mvdt_jax at {env['mvdt_jax_tree']}; load average at start "
            f"{env['loadavg_start']}, at end {env.get('loadavg_end')} (the machine is shared: compare the "
            f"ratios of one run). Run wall time {env.get('wall_s', 0):.0f} s.\n\n" + body)
    path.write_text(text)
    print(f"wrote {path}", flush=True)
    return path
