"""Hydra comparison: MVDT-SI (faithful, improved), the in-project baselines and the external peers
on the same simulated maps.

    python experiments/compare.py                                     # conf/compare.yaml defaults
    python experiments/compare.py algorithms=[gmv,pyramid] fovs=[12] protocols=[paper] n_maps=100
    python experiments/compare.py report_only=true                    # tables/figure from records

Grid: algorithms x protocol (paper, sensor) x FOV x (sigma, phi) cells. Every algorithm of a
(protocol, FOV, cell) sees the same maps (the sweep's seeds: ``fold_in(fold_in(PRNGKey(seed), sigma),
phi)``). The baselines (GMV, Pyramid, STOD, SISS) work on angular distances and are given the true
plate scale (paper protocol: each map's scale; sensor: the focal length in pixels); MVDT-SI is not
(``scale_given`` in every record). The peers (tetra3rs, cedar-solve) need pixel frames with a known
FOV and run on the sensor protocol only, once with the centroids in the frame's random order and no
brightness, once brightest first; a peer that is not installed is skipped with a log line.

One record per cell (:mod:`experiments.records`, ``experiment="compare"``) under ``records_dir``;
a re-run skips finished cells unless ``force=true``. Timings: ``time_per_map_s`` = wall time of the
whole cell's batched calls / maps, after a warm-up call that compiles (``compile_s``: warm-up time
minus its steady share); ``latency_s`` = median of ``latency_repeats`` single-map calls on the clean
cell. Peers: ``time_per_map_s`` = our wall clock per map (cedar-solve: its subprocess start and
database load amortised over the batch), ``latency_s`` = the solver's own median solve time.

Outputs (:func:`write_outputs`; also run by ``experiments/report.py``):
``tables/compare_fov<F>.md``, ``tables/compare.csv`` and ``figures/compare_false_missing.png``.
"""

from __future__ import annotations

import logging
import statistics
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import hydra
import jax
import jax.numpy as jnp
import numpy as np
from omegaconf import DictConfig, OmegaConf

import mvdt_jax as mj
from experiments import compare_tables, records, sweep
from experiments.compare_tables import write_outputs  # noqa: F401  (the app's outputs)
from experiments.records import library_source
from mvdt_jax import compile_cache
from mvdt_jax.camera_sim import camera_fields
from mvdt_jax.database_cache import load_or_build_database

ROOT = Path(__file__).resolve().parents[1]

CONF_DIR = ROOT / "conf"
EXPERIMENT = "compare"
SENSOR_WIDTH_PX = 1024
PROTOCOLS = ("paper", "sensor", "camera")
METRIC_KEYS = (
    "star_accuracy",
    "star_accuracy_lo",
    "star_accuracy_hi",
    "map_success",
    "map_success_lo",
    "map_success_hi",
    "wrong_id_rate",
    "wrong_id_rate_lo",
    "wrong_id_rate_hi",
    "n_points",
    "n_correct",
    "n_wrong",
    "n_map_success",
)
log = logging.getLogger("compare")


@dataclass(frozen=True)
class Algo:
    id: str  # the key of mvdt_jax.IDENTIFIERS
    name: str  # the record's "algorithm"
    kind: str  # mvdt | baseline | peer: what the protocol tells it (Runner.camera_for)
    mode: str | None = None


# the identifiers compared (mvdt_jax.IDENTIFIERS; SVST-SI is the sweep's; the cascade has the same labels
# as mvdt_improved where it certifies a map, and records named as improved mode's would collide)
ALGORITHMS = {k: Algo(k, e.name, e.family, getattr(e, "mode", None)) for k, e in mj.IDENTIFIERS.items()
              if k not in ("svst_si", "mvdt_cascade")}


class CompareError(ValueError):
    """A configuration value outside its allowed set (reported as one line)."""


@dataclass(frozen=True)
class Settings:
    algorithms: tuple[str, ...]
    protocols: tuple[str, ...]
    fovs: tuple[float, ...]
    cells: tuple[tuple[int, int], ...]
    n_maps: int
    n_maps_for: dict
    batch_size: int
    latency_repeats: int
    peer_orders: tuple[str, ...]
    catalog: str
    seed: int
    force: bool
    report: bool
    progress: bool
    results_dir: Path
    records_dir: Path
    camera: dict | None = None  # protocol=camera: the camera config (conf/camera/)
    depths: tuple[float, ...] = ()  # protocol=camera: guide catalog depths (Hipparcos V)
    limits: tuple[float, ...] = ()  # protocol=camera: 50 % detection limits (V)
    sky_mag: float = 9.0  # protocol=camera: the sky the camera sees, Hipparcos to this V

    def maps_for(self, algo_id: str) -> int:
        return min(self.n_maps, int(self.n_maps_for.get(algo_id, self.n_maps)))


def _plain(v):
    return OmegaConf.to_container(v, resolve=True) if OmegaConf.is_config(v) else v


def _path(p) -> Path:
    p = Path(str(p)).expanduser()
    return p if p.is_absolute() else ROOT / p


def _int(v, key, lo=0):
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise CompareError(f"invalid {key}={v!r}: allowed values are integers >= {lo}")
    return int(v)


def validate(cfg: DictConfig) -> Settings:
    algs = _plain(cfg.algorithms)
    algs = [algs] if isinstance(algs, str) else list(algs)
    for a in algs:
        if a not in ALGORITHMS:
            raise CompareError(f"invalid algorithms entry {a!r}: allowed values are {', '.join(ALGORITHMS)}")
    prots = _plain(cfg.protocols)
    prots = [prots] if isinstance(prots, str) else list(prots)
    for p in prots:
        if p not in PROTOCOLS:
            raise CompareError(f"invalid protocols entry {p!r}: allowed values are {' | '.join(PROTOCOLS)}")
    fovs = _plain(cfg.fovs)
    fovs = [fovs] if isinstance(fovs, int | float) else list(fovs)
    for f in fovs:
        if isinstance(f, bool) or not isinstance(f, int | float) or not 0 < f < 90:
            raise CompareError(f"invalid fovs entry {f!r}: allowed values are degrees in (0, 90)")
    cells = []
    for c in _plain(cfg.cells):
        if not isinstance(c, list | tuple) or len(c) != 2:
            raise CompareError(f"invalid cells entry {c!r}: allowed values are [sigma, phi] pairs")
        cells.append((_int(c[0], "sigma"), _int(c[1], "phi")))
    orders = tuple(_plain(cfg.peer_orders))
    for o in orders:
        if o not in ("random", "brightest"):
            raise CompareError(f"invalid peer_orders entry {o!r}: allowed values are random | brightest")
    n_for = dict(_plain(cfg.get("n_maps_for")) or {})
    for k, v in n_for.items():
        if k not in ALGORITHMS:
            raise CompareError(f"invalid n_maps_for key {k!r}: allowed keys are {', '.join(ALGORITHMS)}")
        _int(v, f"n_maps_for.{k}", 1)
    camera = {}
    if "camera" in prots:
        camera = _camera_settings(cfg)
    return Settings(
        **camera,
        algorithms=tuple(dict.fromkeys(algs)),
        protocols=tuple(dict.fromkeys(prots)),
        fovs=tuple(float(f) for f in dict.fromkeys(fovs)),
        cells=tuple(dict.fromkeys(cells)),
        n_maps=_int(cfg.n_maps, "n_maps", 1),
        n_maps_for=n_for,
        batch_size=_int(cfg.batch_size, "batch_size", 1),
        latency_repeats=_int(cfg.latency_repeats, "latency_repeats"),
        peer_orders=orders,
        catalog=str(cfg.catalog),
        seed=_int(cfg.seed, "seed"),
        force=bool(cfg.force),
        report=bool(cfg.report),
        progress=bool(cfg.get("progress", True)),
        results_dir=_path(cfg.results_dir),
        records_dir=_path(cfg.records_dir),
    )


def _mags(v, key) -> tuple[float, ...]:
    """``depths``, ``limits`` or ``sky_mag`` checked as the sweep checks them (V magnitudes in [2, 12])."""
    try:
        out = sweep.check_value(key, v)
    except sweep.ConfigError as exc:
        raise CompareError(str(exc)) from exc
    return out if isinstance(out, tuple) else (out,)


def _camera_settings(cfg) -> dict:
    """The camera protocol's settings; a camera that cannot exist is one :class:`CompareError` line."""
    from experiments import camera_cells

    if not OmegaConf.is_dict(cfg.get("camera")):
        raise CompareError("invalid camera: protocols=[camera] needs camera=generic | esa_tetra3 | "
                           "openstartracker (conf/camera/)")
    try:
        camera_cells.camera_model(_plain(cfg.camera))
    except ValueError as exc:
        raise CompareError(str(exc)) from None
    sky = _mags(cfg.get("sky_mag", 9.0), "sky_mag")
    return dict(camera=dict(_plain(cfg.camera)), depths=_mags(cfg.depths, "depths"),
                limits=_mags(cfg.limits, "limits"), sky_mag=sky[0])


def camera_record_name(algo: Algo, camera: dict, depth, limit, n_maps, seed, sky_mag, order=None) -> str:
    fields = dict(experiment=EXPERIMENT, algorithm=algo.name, mode=algo.mode, protocol="camera",
                  catalog="hipparcos", camera=camera, depth=depth, limit=limit, n_maps=n_maps, seed=seed,
                  sky_mag=sky_mag, order=order)
    digest = records.cell_id(**fields).rsplit("-", 1)[1]
    readable = (f"{algo.id}{'_' + order if order else ''}_camera-{camera.get('name', 'custom')}_hipparcosV"
                f"{depth:g}_limit{limit:g}_fov{camera['fov_deg']:g}_n{n_maps}_seed{seed}")
    return f"{readable}-{digest}"


def record_name(algo: Algo, protocol, catalog, fov, sigma, phi, n_maps, seed, order=None) -> str:
    fields = dict(
        experiment=EXPERIMENT,
        algorithm=algo.name,
        mode=algo.mode,
        protocol=protocol,
        catalog=catalog,
        fov_deg=fov,
        sigma=sigma,
        phi=phi,
        n_maps=n_maps,
        seed=seed,
        order=order,
    )
    digest = records.cell_id(**fields).rsplit("-", 1)[1]
    readable = (
        f"{algo.id}{'_' + order if order else ''}_{protocol}_{catalog}_fov{fov:g}_sigma{sigma}_phi{phi}"
        f"_n{n_maps}_seed{seed}"
    )
    return f"{readable}-{digest}"


# ----------------------------------------------------------------------------------------------
# runners: fn(xy, valid, truth, info, parity) -> labels [B, N]


class Runner:
    """One algorithm on one (protocol, FOV): its identifier (``mvdt_jax.IDENTIFIERS``), with its database,
    and what the protocol tells it of the camera."""

    def __init__(self, algo: Algo, cat, mdb, protocol: str, fov: float, batch_size: int, seed: int,
                 camera=None):
        self.algo, self.protocol, self.fov, self.bs, self.seed = algo, protocol, fov, batch_size, seed
        self.camera = camera  # protocol="camera": the frames' camera
        t0 = time.perf_counter()
        options = {"check": False} if algo.kind == "mvdt" else {}
        self.ident = mj.identifier(algo.id, **options)
        self.db = mdb if algo.kind == "mvdt" else self.ident.build_database(cat, fov)
        self.db_bytes = self.ident.database_bytes(self.db)
        self.build_s = time.perf_counter() - t0

    def camera_for(self, maps_camera, sl) -> mj.Camera:
        """What the protocol tells this algorithm of the maps ``sl`` (their camera ``maps_camera``):
        baselines the true geometry (the paper's per-map scale or the focal length); MVDT-SI the optical
        centre of pixel frames, as the sweep does, and on camera frames improved mode also the focal
        length (camera_cells.py); peers the frame size (their database has the FOV)."""
        cam = maps_camera
        if self.protocol == "paper":
            if self.algo.kind == "baseline":
                return replace(cam, focal_px=np.asarray(cam.focal_px)[sl])
            return cam.told(focal=False)
        if self.algo.kind != "mvdt":
            return cam
        return cam.told(focal=self.protocol == "camera" and self.algo.mode == "improved")

    def __call__(self, xy, valid, truth, info, camera, order=None):
        """Labels ``[B, N]`` for the maps of ``camera`` (the first ``B`` of its per-map focal lengths, for
        paper-protocol maps); returns (labels, seconds)."""
        b = xy.shape[0]
        if camera.focal_px is not None and np.ndim(camera.focal_px) > 0:
            camera = replace(camera, focal_px=camera.focal_px[:b])
        t0 = time.perf_counter()
        # camera frames carry measured fluxes: brightness comes from them, not the catalog
        flux = info.get("flux") if (self.algo.kind == "mvdt" or self.camera is not None) else None
        if self.algo.kind != "mvdt":
            ident = replace(self.ident, order=order) if order else self.ident
            self.last = mj.solve(ident, self.db, np.asarray(xy), np.asarray(valid),
                                 camera=self.camera_for(camera, slice(None)), flux=flux,
                                 truth=np.asarray(truth), key=self.seed)
            return self.last.labels, time.perf_counter() - t0
        # MVDT-SI in batches of one shape (one compilation), map q's random choices from fold_in(key, q)
        bs = min(self.bs, b) if b > 1 else 1
        out = []
        key = jax.random.PRNGKey(self.seed)
        for q in range(-(-b // bs)):
            sl = slice(q * bs, (q + 1) * bs)
            part = [xy[sl], valid[sl], None if flux is None else flux[sl]]
            n_part = part[0].shape[0]
            xy_b, valid_b, flux_b = _pad_maps(part, bs)
            sol = mj.solve(self.ident, self.db, xy_b, valid_b, camera=self.camera_for(camera, sl),
                           flux=flux_b, key=jax.random.fold_in(key, q))
            out.append(np.asarray(jax.block_until_ready(sol).labels)[:n_part])
        return np.concatenate(out), time.perf_counter() - t0


def _pad_maps(arrays, b: int):
    """``[xy, valid, flux]`` of a batch padded with empty maps to ``b`` maps (one shape: one compilation);
    ``flux`` may be ``None``."""
    def pad(a, value=0):
        if a is None:
            return None
        a = jnp.asarray(a)
        return jnp.pad(a, ((0, b - a.shape[0]),) + ((0, 0),) * (a.ndim - 1), constant_values=value)
    xy, valid, flux = arrays
    return pad(xy), pad(valid, False), pad(flux)


# ----------------------------------------------------------------------------------------------
# the run


_finished = compare_tables.finished


def run_compare(cfg: DictConfig) -> list[dict]:
    s = validate(cfg)

    # a persistent compilation cache: a re-run (or a resumed run) skips most compilations
    try:
        compile_cache.enable(compile_cache.resolve(cfg.get("compilation_cache", "auto")))
    except ValueError as exc:
        raise CompareError(f"invalid {exc}") from exc
    out = []
    if "camera" in s.protocols:  # the camera's own FOV and (depth, limit) cells
        out += _run_camera_block(s)
        jax.clear_caches()
    for fov in s.fovs:
        for protocol in s.protocols:
            if protocol == "camera":
                continue
            out += _run_block(s, fov, protocol)
            # every compiled kernel holds a few memory mappings; the whole grid's kernels in one process
            # passed Linux's 65,530 per process (vm.max_map_count) and XLA crashed with "LLVM compilation
            # error: Cannot allocate memory" in the 4th block (session 5). A block's kernels are not
            # needed by the next one (other FOV or sizes); the persistent cache still has them.
            jax.clear_caches()
    if s.report:  # the report writes the comparison's outputs too (write_outputs)
        from experiments import report

        report.build_report(s.results_dir)
    return out


def _jobs(s: Settings, protocol):
    """(algo, order) pairs of a protocol, peers expanded by order and filtered by availability."""
    jobs = []
    for a in s.algorithms:
        algo = ALGORITHMS[a]
        if algo.kind != "peer":
            jobs.append((algo, None))
            continue
        if protocol == "paper":  # the peers need pixel frames with a known FOV
            continue
        if not mj.IDENTIFIERS[algo.id].available():
            log.warning("%s is not installed here: skipped (see docs/BASELINES.md)", algo.name)
            continue
        jobs += [(algo, o) for o in s.peer_orders]
    return jobs


_LIBRARY: dict = {}


def _library(mj, library_source) -> dict:
    """The hash of the ``mvdt_jax`` sources, taken once per process (the code imported at its start;
    files edited on disk later do not run)."""
    if not _LIBRARY:
        _LIBRARY.update(library_source(mj))
    return dict(_LIBRARY)


def _run_camera_block(s: Settings) -> list[dict]:
    """Every (algorithm, depth, limit) cell of the camera protocol: the sweep's camera frames
    (:func:`experiments.camera_cells.camera_frames`, the same frames for every depth and algorithm), the
    guide catalog Hipparcos to V <= depth for every algorithm's database. One record per cell."""

    from experiments import camera_cells

    base = camera_cells.camera_model(s.camera)
    cam, _, cam_name = base
    camera = camera_fields(*base)
    fov = float(cam.fov_deg)
    jobs = _jobs(s, "camera")
    names, done = {}, {}
    for algo, order in jobs:
        for depth, limit in camera_cells.camera_cells(s.depths, s.limits):
            k = (algo.id, order, depth, limit)
            names[k] = camera_record_name(algo, camera, depth, limit, s.maps_for(algo.id), s.seed, s.sky_mag,
                                          order)
            rec = None if s.force else records.read_record(s.records_dir / f"{names[k]}.json")
            if _finished(rec):
                done[k] = rec
    todo = [k for k in names if k not in done]
    log.info("camera %s: %d cells, %d done, %d to run", cam_name, len(names), len(done), len(todo))
    if not todo:
        return list(done.values())
    env = {**records.environment(), **_library(mj, library_source)}
    sky = mj.load_catalog("hipparcos", mag_limit=s.sky_mag)
    for depth in sorted({k[2] for k in todo}):
        cat = mj.load_catalog("hipparcos", mag_limit=depth)
        mdb = load_or_build_database(cat, fov)
        runners = {}
        for limit in sorted({k[3] for k in todo if k[2] == depth}):
            need = [(a, o) for a, o in jobs if (a.id, o, depth, limit) in todo]
            maps, _ = camera_cells.camera_frames(mdb, base, limit, s.seed, s.n_maps, sky)
            xy, valid, truth = np.asarray(maps.xy), np.asarray(maps.valid), np.asarray(maps.truth)
            info = {k: np.asarray(v) for k, v in maps.info.items() if np.ndim(v) >= 1}
            for algo, order in need:
                first = algo.id not in runners
                if first:
                    runners[algo.id] = Runner(algo, cat, mdb, "camera", fov, s.batch_size, s.seed,
                                              camera=cam)
                run, n = runners[algo.id], s.maps_for(algo.id)
                sub = (xy[:n], valid[:n], truth[:n], {k: v[:n] for k, v in info.items()}, maps.camera)
                if first and algo.kind != "peer":  # compile before the clock (a few frames)
                    w = min(n, s.batch_size) if algo.kind == "mvdt" else min(n, 20)
                    run(xy[:w], valid[:w], truth[:w], {k: v[:w] for k, v in info.items()}, maps.camera, order)
                labels, dt = run(*sub, order=order)
                m = mj.evaluate(labels, sub[2], sub[1])
                extra = camera_cells.camera_counts(labels, sub[2], sub[1], sub[3]["kind"])
                if algo.kind == "peer":
                    pr = run.last.detail
                    extra["peer_status_counts"] = {
                        str(k): int(v) for k, v in zip(*np.unique(pr.status.astype(str), return_counts=True),
                                                       strict=True)}
                    extra["peer_solve_ms_mean"] = float(np.mean(pr.solve_ms))
                rec = dict(experiment=EXPERIMENT, algorithm=algo.name, mode=algo.mode, protocol="camera",
                           catalog="hipparcos", fov_deg=fov, sigma=0, phi=0, n_maps=n, seed=s.seed,
                           camera=camera, camera_name=cam_name, catalog_mag_limit=depth, detect_limit=limit,
                           sky_mag=s.sky_mag, scale_given=algo.kind == "baseline",
                           **{k: m[k] for k in METRIC_KEYS}, **extra,
                           detections_per_frame=float(sub[1].sum(1).mean()), time_per_map_s=dt / n,
                           db_bytes=run.db_bytes, db_build_s=run.build_s,
                           n_identified=int((labels >= 0).any(axis=1).sum()), wall_s=dt,
                           options={"order": order} if order else {}, peer_order=order,
                           batch_size=s.batch_size, **env)
                rec["lambda"] = "N" if algo.kind == "mvdt" else None
                rec["timestamp"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
                key = (algo.id, order, depth, limit)
                records.write_record(s.records_dir, names[key], rec)
                done[key] = rec
                log.info("  %-16s %-9s camera %s V<=%g limit %g n=%d: success %.1f %%, wrong %.3f %%, "
                         "%.3g ms/map",
                         algo.name, order or algo.mode or "", cam_name, depth, limit, n,
                         100 * m["map_success"], 100 * m["wrong_id_rate"], 1e3 * dt / n)
        jax.clear_caches()  # each depth's kernels hold memory mappings (see run_compare)
    return list(done.values())


def _run_block(s: Settings, fov: float, protocol: str) -> list[dict]:
    jobs = _jobs(s, protocol)
    names = {}
    done = {}
    for algo, order in jobs:
        for sigma, phi in s.cells:
            n = s.maps_for(algo.id)
            name = record_name(algo, protocol, s.catalog, fov, sigma, phi, n, s.seed, order)
            names[(algo.id, order, sigma, phi)] = name
            rec = None if s.force else records.read_record(s.records_dir / f"{name}.json")
            if _finished(rec):
                done[(algo.id, order, sigma, phi)] = rec
    todo = [k for k in names if k not in done]
    log.info(
        "fov=%g protocol=%s: %d cells, %d done, %d to run", fov, protocol, len(names), len(done), len(todo)
    )
    if not todo:
        return list(done.values())
    cat = mj.load_catalog(s.catalog)
    mdb = mj.build_database(cat, fov_deg=fov)
    n_max = mdb.capacity + max(sig for sig, _ in s.cells)
    env = records.environment()
    env.update(_library(mj, library_source))
    runners: dict = {}
    warm: dict = {}
    for sigma, phi in s.cells:
        need = [(algo, order) for algo, order in jobs if (algo.id, order, sigma, phi) in todo]
        if not need:
            continue
        key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(s.seed), sigma), phi)
        key_maps, _ = jax.random.split(key)
        sensor = {"width_px": SENSOR_WIDTH_PX} if protocol == "sensor" else {}
        maps = mj.simulate(
            mdb, key_maps, n_maps=s.n_maps, protocol=protocol, sigma=sigma, phi=phi, n_max=n_max, **sensor
        )
        xy, valid, truth = np.asarray(maps.xy), np.asarray(maps.valid), np.asarray(maps.truth)
        info = {k: np.asarray(v) for k, v in maps.info.items()}
        for algo, order in need:
            if algo.id not in runners:
                runners[algo.id] = Runner(algo, cat, mdb, protocol, fov, s.batch_size, s.seed)
            run = runners[algo.id]
            n = s.maps_for(algo.id)
            sub = (xy[:n], valid[:n], truth[:n], {k: v[:n] for k, v in info.items()}, maps.camera)
            wkey = (algo.id, order)
            if wkey not in warm:  # compile (MVDT: the batch shape; baselines: the whole first cell, so
                # that its bucket and chunk shapes are compiled; later cells add few new shapes)
                w = min(n, s.batch_size) if algo.kind == "mvdt" else n
                _, t_w = run(
                    xy[:w], valid[:w], truth[:w], {k: v[:w] for k, v in info.items()}, maps.camera, order
                )
                warm[wkey] = (t_w, w)
            labels, dt = run(*sub, order=order)
            m = mj.evaluate(labels, sub[2], sub[1])
            t_map = dt / n
            t_w, w = warm[wkey]
            compile_s = max(t_w - t_map * w, 0.0) if algo.kind != "peer" else None
            latency = None
            extra = {}
            if algo.kind == "peer":
                pr = run.last.detail
                latency = float(np.median(pr.solve_ms)) / 1e3
                extra["peer_status_counts"] = {
                    str(k): int(v)
                    for k, v in zip(*np.unique(pr.status.astype(str), return_counts=True), strict=True)
                }
                extra["peer_solve_ms_mean"] = float(np.mean(pr.solve_ms))
            elif sigma == 0 and phi == 0 and s.latency_repeats > 0:
                one = (xy[:1], valid[:1], truth[:1], {k: v[:1] for k, v in info.items()}, maps.camera)
                run(*one, order=order)  # compile the single-map shape
                latency = statistics.median(run(*one, order=order)[1] for _ in range(s.latency_repeats))
            identified = (labels >= 0).any(axis=1)
            rec = dict(
                experiment=EXPERIMENT,
                algorithm=algo.name,
                mode=algo.mode,
                protocol=protocol,
                catalog=s.catalog,
                fov_deg=fov,
                sigma=sigma,
                phi=phi,
                n_maps=n,
                seed=s.seed,
                scale_given=algo.kind == "baseline",
                **{k: m[k] for k in METRIC_KEYS},
                time_per_map_s=t_map,
                latency_s=latency,
                compile_s=compile_s,
                db_bytes=run.db_bytes,
                db_build_s=run.build_s,
                n_identified=int(identified.sum()),
                wall_s=dt,
                n_max=n_max,
                options={"order": order} if order else {},
                peer_order=order,
                batch_size=s.batch_size,
                **extra,
                **env,
            )
            rec["lambda"] = "N" if algo.kind == "mvdt" else None
            rec["timestamp"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
            records.write_record(s.records_dir, names[(algo.id, order, sigma, phi)], rec)
            done[(algo.id, order, sigma, phi)] = rec
            log.info(
                "  %-16s %-9s %s fov=%g sigma=%d phi=%d n=%d: star acc %.2f %%, success %.1f %%, "
                "wrong %.3f %%, %.3g ms/map",
                algo.name,
                order or algo.mode or "",
                protocol,
                fov,
                sigma,
                phi,
                n,
                100 * m["star_accuracy"],
                100 * m["map_success"],
                100 * m["wrong_id_rate"],
                1e3 * t_map,
            )
    return list(done.values())


# ----------------------------------------------------------------------------------------------
# command line


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="compare")
def main(cfg: DictConfig) -> None:
    try:
        if cfg.get("report_only", False):
            for p in write_outputs(_path(cfg.results_dir)):
                print(p)
            return
        run_compare(cfg)
    except CompareError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
