"""Section 7: the improved-mode cascade (:class:`mvdt_jax.Cascade`) against un-cascaded improved mode λ=N
(:meth:`mvdt_jax.MVDT.improved`) on the same sensor-protocol frames, side by side in one run.

Per FOV and (σ, φ): label agreement with the un-cascaded path (every differing map listed), map success
and wrong-ID rate of both, throughput (repeats interleaved, medians), the fraction of maps stage 1
decides and a stage profile. Both are told the frames' camera (frame size, FOV -- hence the focal
length -- and optical centre), as tetra3rs is given the FOV. Writes ``tables/cascade.md`` (the command
at its top) besides its part of ``perf.md``; a run of this section alone (``--only cascade``) writes
only ``cascade.md``.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np

from .config import ROOT, _fmt, _pct, _table
from .machine import Bench


def _frames(bench: Bench, fov, n, sigma, phi, seed):
    """:func:`sensor_frames` of the bench's database, frame size and noise."""
    return sensor_frames(bench.mj, bench.db(fov), n, sigma, phi, seed, bench.cfg.width_px, bench.cfg.noise_px)


def sensor_frames(mj, db, n, sigma, phi, seed, width_px: int = 1024, noise_px: float = 0.5):
    """``n`` sensor frames of ``db`` (``width_px`` px, ``noise_px`` px noise), padding trimmed to the
    largest frame (multiple of 8, valid points first) -> ``(xy, valid, truth, camera)``; ``camera``: the
    frames' :class:`~mvdt_jax.Camera` (``maps.camera``: frame size, FOV, so the focal length
    ``(width / 2) / tan(FOV / 2)``, optical centre ``(W/2, H/2)``, physical parity)."""
    m = mj.simulate(db, seed, n_maps=n, protocol="sensor", sigma=sigma, phi=phi, width_px=width_px,
                    noise_px=noise_px)
    xy, valid, truth = np.asarray(m.xy), np.asarray(m.valid), np.asarray(m.truth)
    order = np.argsort(~valid, axis=1, kind="stable")
    xy = np.take_along_axis(xy, order[..., None], axis=1)
    valid, truth = np.take_along_axis(valid, order, axis=1), np.take_along_axis(truth, order, axis=1)
    nm = min(xy.shape[1], max(8, 8 * -(-int(valid.sum(1).max()) // 8)))
    return xy[:, :nm], valid[:, :nm], truth[:, :nm], m.camera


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


def _peer(bench: Bench, fov):
    """tetra3rs as :class:`mvdt_jax.Peer` (brightest first) and its database for ``fov`` (built once),
    or ``None`` when tetra3rs is not installed."""
    peer = bench.mj.Peer("tetra3rs", order="brightest")
    if not peer.available():
        return None
    if fov not in bench.cascade_peers:
        bench.cascade_peers[fov] = (peer, peer.build_database(bench.cat, fov))
    return bench.cascade_peers[fov]


def _tetra3rs_row(bench: Bench, fov, xy, valid, truth, camera, rate0, setting, note) -> list | None:
    """tetra3rs on the same frames through ``mj.solve(mj.Peer("tetra3rs", order="brightest"), ...)`` (one
    process, brightest first with the true magnitudes, as perf.md's "with brightness"): its own solve time
    summed over the frames (our conversion excluded), best of ``repeats`` runs. ``None`` when tetra3rs is
    not installed. ``note``: the results rows' note, the cascade rows' of the same frames (the summary
    pairs them)."""
    mj = bench.mj
    got = _peer(bench, fov)
    if got is None:
        return None
    peer, pdb = got
    runs = [mj.solve(peer, pdb, xy, valid, camera=camera, truth=truth, key=bench.cfg.seed)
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


def _no_focal_row(bench: Bench, db, xy, valid, truth, camera, setting) -> list:
    """Map success and wrong-ID rate of improved λ=N on the same frames told the camera without its focal
    length (one call, not timed: the same kernel, the focal length is data): what the focal length's
    plate-scale test rejects."""
    mj = bench.mj
    r = mj.solve(mj.MVDT.improved(), db, xy, valid, camera=camera.told(focal=False))
    ev = bench.mj.evaluate(np.asarray(r.labels), truth, valid)
    bench.res.add("cascade", "improved λ=N, no focal", "wrong_id_rate", ev["wrong_id_rate"], "",
                  protocol="sensor", note=setting)
    return [setting, "improved λ=N, focal length not given (not timed)", "–", "–", "–", "–", "–", "–",
            f"{100 * ev['map_success']:.2f} %", f"{100 * ev['wrong_id_rate']:.4f} %"]


def _latency_rows(bench: Bench, fov, xy, valid, truth, camera, setting, repeats=30) -> list:
    """Single-frame latency after compilation: the public call of improved λ=N and of the default cascade
    on one frame at a time (``devices=1``, the frames of the batch in turn), median of ``repeats`` calls;
    and tetra3rs's own median solve time per frame on the batch (no row when it is not installed)."""
    import jax

    mj = bench.mj
    db = bench.db(fov)
    improved = mj.MVDT.improved(devices=1)
    cascade = mj.Cascade(improved)
    calls = {"improved λ=N, identify": lambda i: mj.solve(improved, db, xy[i], valid[i], camera=camera),
             "cascade default": lambda i: mj.solve(cascade, db, xy[i], valid[i], camera=camera)}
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
    got = bench.cascade_peers.get(fov)
    if got is not None:
        peer, pdb = got
        r = mj.solve(peer, pdb, xy, valid, camera=camera, truth=truth, key=bench.cfg.seed)
        ms = float(np.median(r.detail.solve_ms))
        bench.res.add("cascade", "tetra3rs brightest (1 process)", "latency_ms", ms, "ms", fov=fov,
                      protocol="sensor", note=setting)
        rows.append([setting, "tetra3rs, brightest first (its own solve time, median)", ms])
    return rows


def section_cascade(bench: Bench):
    from mvdt_jax.cascade import CascadeConfig

    cfg, res, mj = bench.cfg, bench.res, bench.mj
    bench.cascade_peers = getattr(bench, "cascade_peers", {})
    rows, diff_rows, profile_rows, latency_rows = [], [], [], []
    for fov in cfg.fovs:
        db = bench.db(fov)
        for k, (sigma, phi) in enumerate(cfg.cascade_noise):
            # told the frames' camera: its optical centre and focal length, as tetra3rs gets the FOV
            xy, valid, truth, camera = _frames(bench, fov, cfg.cascade_batch, sigma, phi, cfg.seed + 3000 + k)
            b, n = xy.shape[:2]
            variants = {"λ=N": None, **{_name(v): CascadeConfig(**v) for v in cfg.cascade_variants}}
            flux = _flux(bench, valid, truth)
            fns = _callers(mj, db, xy, valid, camera, variants, flux)
            first, times, outs = _interleaved(fns, cfg.repeats)
            full = outs["λ=N"]
            flab = np.asarray(full.labels)
            setting = f"{fov:g}°, σ={sigma}, φ={phi}"
            common = dict(fov=fov, protocol="sensor", mode="improved", lam=None, batch=b, n_max=n)
            for name in fns:
                r = outs[name]
                st = None if name == "λ=N" else r.detail  # the cascade's CascadeStats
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
            rows.append(_no_focal_row(bench, db, xy, valid, truth, camera, setting))
            peer = _tetra3rs_row(bench, fov, xy, valid, truth, camera, b / statistics.median(times["λ=N"]),
                                 setting, f"sigma={sigma} phi={phi}")
            if peer is not None:
                rows.append(peer)
            if (sigma, phi) == (0, 0):
                latency_rows += _latency_rows(bench, fov, xy, valid, truth, camera, setting)
            # the stage profile of each cascade: one more call per variant that waits for every stage
            for name, cc in variants.items():
                if cc is None:
                    continue
                profiled = mj.Cascade(mj.MVDT.improved(), config=cc, profile=True)
                f = flux if cc.stage1_reference == "brightest" else None
                prof = [mj.solve(profiled, db, xy, valid, camera=camera, flux=f).detail
                        for _ in range(cfg.repeats)]
                s1, sc, s2 = (statistics.median(p.stage_s[j] for p in prof) for j in range(3))
                total = s1 + sc + s2
                profile_rows.append([setting, name, s1 * 1e3, sc * 1e3, s2 * 1e3,
                                     f"{_pct(100 * s1 / total)} / {_pct(100 * sc / total)} / "
                                     f"{_pct(100 * s2 / total)} %"])
    head = (f"Frames: `mj.simulate(db, key, {cfg.cascade_batch}, protocol=\"sensor\", sigma=σ, phi=φ, "
            f"width_px={cfg.width_px}, noise_px={cfg.noise_px})`, padding trimmed to the largest frame; "
            "both paths called as `mj.solve(identifier, db, xy, valid, camera=maps.camera)` on host "
            "arrays, improved λ=N as `mj.MVDT.improved()` and the cascade as `mj.Cascade(mj.MVDT.improved(), "
            "config=CascadeConfig(...))`; the frames' camera gives the optical centre (512, 512) and the "
            "focal length f_px = 512 / tan(FOV/2), as tetra3rs is given the FOV (the row \"focal length not "
            "given\" is improved λ=N told `maps.camera.told(focal=False)`). Each row's time is the median of "
            f"{cfg.repeats} calls after the first (compile) call, the variants called in turn in every "
            "round (same load); speed-up against improved λ=N of the same frames in this run. "
            "\"stage 1 decides\": maps certified by stage 1; \"stage 2\": undecided maps → the padded "
            "stage-2 batch. Agreement: maps whose labels equal improved λ=N's exactly. tetra3rs: the same "
            "frames through `mj.solve(mj.Peer(\"tetra3rs\", order=\"brightest\"), ...)` (brightness from "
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
           "over the batch's frames in turn; the public call, host checks and transfers included; the "
           "target is 0.2 ms):\n\n" + _table(["setting", "path", "ms per frame"], latency_rows))
    body = head + table + "\n" + diffs + "\n" + prof + "\n" + lat
    res.section("## 7. Improved-mode cascade against improved λ=N\n\n" + body)
    bench.cascade_md = body


def _callers(mj, db, xy, valid, camera, variants, flux) -> dict:
    """The calls timed: improved λ=N, then each cascade variant (its ``detail``: the CascadeStats; a
    brightest-first stage 1 gets ``flux``)."""
    improved = mj.MVDT.improved()
    fns = {"λ=N": lambda: mj.solve(improved, db, xy, valid, camera=camera)}
    for name, cc in variants.items():
        if cc is not None:
            cascade = mj.Cascade(improved, config=cc)
            f = flux if cc.stage1_reference == "brightest" else None
            fns[name] = lambda cascade=cascade, f=f: mj.solve(cascade, db, xy, valid, camera=camera, flux=f)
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
    text = ("# Improved-mode cascade (experiments/perf/cascade.py)\n\n"
            f"Generated by `{command}` on {env['timestamp']}: {env['cpu_model']}, "
            f"{env['cpu_count']} logical CPUs, devices "
            f"{', '.join(env['devices'])}, mvdt_jax at {env['mvdt_jax_tree']}; load average at start "
            f"{env['loadavg_start']}, at end {env.get('loadavg_end')} (the machine is shared: compare the "
            f"ratios of one run). Run wall time {env.get('wall_s', 0):.0f} s.\n\n" + body)
    path.write_text(text)
    print(f"wrote {path}", flush=True)
    return path
