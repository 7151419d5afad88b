"""The one grid runner of the simulated experiments: identifiers x cells -> one record per (job, cell).

Both commands are this runner: ``experiments/sweep.py`` runs one identifier (a :class:`Run` with one
:class:`Job`), ``experiments/compare.py`` several on the same maps; their configs become a :class:`Run`
in :mod:`experiments.schema`. A run's cells come in blocks that share their maps and databases
(:func:`blocks`):

- a (sigma false, phi missing) block per (FOV, protocol) of ``paper`` / ``sensor``: the maps of cell
  (sigma, phi) are drawn from ``fold_in(fold_in(PRNGKey(seed), sigma), phi)`` (split: maps, reference
  draws), from the guide database of the block's first MVDT-SI job (the default one when it has none:
  the simulator reads the neighbourhoods only, the same for every MVDT-SI database option);
- one ``camera`` block of (guide catalog depth, detection limit) cells: the frames of a limit come from
  :func:`experiments.camera_cells.camera_frames`, the same for every depth and every job.

Every job of a cell sees the same maps (a job with fewer ``n_maps`` the first ones). What a job is told
of the camera is :func:`told`. MVDT-SI runs in batches of ``batch_size`` maps (one shape, one
compilation), batch ``b`` drawing its random references from ``fold_in(reference key, b)``; a baseline or
peer takes the cell in one call. Each (job, database) is warmed up once before the clock
(:func:`_warm_maps`), and ``compile_s`` is that warm-up minus its steady share.

A record is written atomically when its cell is done (:mod:`experiments.records`) and named by
:func:`record_name`; a re-run skips every cell whose record is there (``force=true`` recomputes), so an
interrupted run resumes. The records' fields are the two experiments' own (:func:`make_record`):
``results/records/sweep`` and ``results/records/compare`` hold them, and the report reads both.
"""

from __future__ import annotations

import logging
import statistics
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import mvdt_jax as mj
from experiments import camera_cells, records
from mvdt_jax import compile_cache
from mvdt_jax.camera_sim import camera_fields

log = logging.getLogger("grid")

EXPERIMENTS = ("sweep", "compare")  # the records folder and the record fields of a run
PROTOCOLS = ("paper", "sensor", "camera")
SENSOR_WIDTH_PX = 1024  # the sensor protocol's frame side (simulate()'s default, 0.5 px centroid noise)
CAMERA_CATALOG = "hipparcos"  # the camera protocol's guide catalog, to V <= each depth
# keys of mj.evaluate copied into every record
METRIC_KEYS = ("star_accuracy", "star_accuracy_lo", "star_accuracy_hi", "map_success", "map_success_lo",
               "map_success_hi", "wrong_id_rate", "wrong_id_rate_lo", "wrong_id_rate_hi", "n_points",
               "n_correct", "n_wrong", "n_map_success")
MODES = {"mvdt_faithful": "faithful", "mvdt_improved": "improved"}  # the records' mode of an MVDT-SI id
CAMERA_WARM_FRAMES = 20  # a baseline's warm-up on camera frames (a deep catalog costs seconds per frame)


class GridError(Exception):
    """An error reported to the user as one line (no traceback)."""


class ConfigError(GridError, ValueError):
    """A configuration value outside its allowed set."""


# ----------------------------------------------------------------------------------------------
# what a run is

@dataclass(frozen=True)
class Job:
    """One identifier of a run: ``id`` a key of :data:`mvdt_jax.IDENTIFIERS`, ``name`` the records'
    ``algorithm``, ``lam`` MVDT-SI's reference stars (``None``: every star), ``options`` the identifier's
    (MVDT-SI: MVDTConfig and RunOptions fields, ``skip_ranks``), ``order`` a peer's centroid order and
    ``n_maps`` its maps per cell (the first ones of the cell's)."""

    id: str
    name: str
    n_maps: int
    lam: int | None = None
    options: dict = field(default_factory=dict, hash=False)
    order: str | None = None

    @property
    def family(self) -> str:
        return mj.IDENTIFIERS[self.id].family

    @property
    def mode(self) -> str | None:
        """The records' mode: MVDT-SI's, ``None`` for a fixed configuration (SVST-SI) or another family."""
        return MODES.get(self.id)

    @property
    def lambda_label(self):
        """The records' ``lambda``: ``"N"`` or an int for MVDT-SI and SVST-SI, ``None`` otherwise."""
        if self.family != "mvdt":
            return None
        return "N" if self.lam is None else int(self.lam)

    @property
    def record_options(self) -> dict:
        return {**self.options, **({"order": self.order} if self.order else {})}

    def identifier(self):
        """The identifier (``check=False`` for MVDT-SI: the maps come from the simulator, checked)."""
        if self.family == "mvdt":
            return mj.identifier(self.id, lam=self.lam, check=False, **self.options)
        if self.family == "peer":
            return mj.identifier(self.id, order=self.order or "random", **self.options)
        return mj.identifier(self.id, **self.options)

    def database_key(self) -> tuple:
        """Jobs with the same key share one guide database in a block."""
        if self.family == "mvdt":
            return ("mvdt", int(self.options.get("skip_ranks", 4)))
        return (self.id,)


@dataclass(frozen=True)
class Run:
    """A validated run (:mod:`experiments.schema` makes one from a config): its jobs over the cells of
    every protocol, FOV and (sigma, phi), or of the camera's (depth, limit) grid."""

    experiment: str
    jobs: tuple[Job, ...]
    protocols: tuple[str, ...]
    fovs: tuple[float, ...]
    cells: tuple[tuple[int, int], ...]
    n_maps: int
    batch_size: int
    seed: int
    catalog: str
    results_dir: Path
    records_dir: Path
    catalog_options: dict = field(default_factory=dict)
    n_max: int | None = None
    camera: dict | None = None  # the camera config (mvdt_jax/data/camera/): protocol camera
    depths: tuple[float, ...] = ()
    limits: tuple[float, ...] = ()
    sky_mag: float = 9.0
    latency_repeats: int = 0
    force: bool = False
    report: bool = True
    progress: bool = True
    compilation_cache: str | None = None


@dataclass(frozen=True)
class Cell:
    """One cell of a block: (sigma, phi) of the paper/sensor protocols, (depth, limit) of the camera's."""

    protocol: str
    fov_deg: float
    sigma: int = 0
    phi: int = 0
    depth: float | None = None
    limit: float | None = None

    def __str__(self) -> str:
        if self.protocol == "camera":
            return f"V<={self.depth:g} limit {self.limit:g}"
        return f"{self.protocol} fov={self.fov_deg:g} sigma={self.sigma} phi={self.phi}"


def grid_cells(sigmas, phis, shape: str = "product") -> tuple[tuple[int, int], ...]:
    """(sigma, phi) cells of a grid; ``axes`` keeps only the cells with sigma == 0 or phi == 0."""
    cells = [(s, p) for s in sigmas for p in phis]
    if shape == "axes":
        cells = [(s, p) for s, p in cells if s == 0 or p == 0]
    return tuple(cells)


def camera_instrument(run: Run):
    """``(Camera, Detector, name)`` of the run's camera and the flat fields records store and hash."""
    base = camera_cells.camera_model(run.camera)
    return base, camera_fields(*base)


def blocks(run: Run) -> list[tuple[Cell, ...]]:
    """The run's cells in blocks that share maps and databases: the camera's first, then per FOV the
    (sigma, phi) cells of each protocol."""
    out = []
    if "camera" in run.protocols:
        fov = float(camera_cells.camera_model(run.camera)[0].fov_deg)
        out.append(tuple(Cell("camera", fov, depth=d, limit=v)
                         for d, v in camera_cells.camera_cells(run.depths, run.limits)))
    for fov in run.fovs:
        for protocol in run.protocols:
            if protocol != "camera":
                out.append(tuple(Cell(protocol, fov, s, p) for s, p in run.cells))
    return out


def runs_on(job: Job, protocol: str) -> bool:
    """Whether ``job`` takes ``protocol``'s maps: the peers need pixel frames with a known FOV."""
    return not (job.family == "peer" and protocol == "paper")


# ----------------------------------------------------------------------------------------------
# records

def record_name(run: Run, job: Job, cell: Cell, camera: dict | None = None) -> str:
    """The record file name (without ``.json``) of ``job`` on ``cell``: what defines the cell, readable,
    and a hash of the defining fields (not batch size, ``n_max`` or the device). ``camera``: the camera
    protocol's flat fields (:func:`camera_instrument`).

    Two spellings, the committed records' (a re-run finds each by name): a sweep's name starts with the
    algorithm and mode and carries lambda (and any options in its hash), a comparison's starts with the
    identifier id and the peer order."""
    fields = dict(experiment=run.experiment, algorithm=job.name, mode=job.mode, protocol=cell.protocol,
                  catalog=CAMERA_CATALOG if cell.protocol == "camera" else run.catalog,
                  n_maps=job.n_maps, seed=run.seed)
    if cell.protocol == "camera":
        fields.update(camera=camera, depth=cell.depth, limit=cell.limit, sky_mag=run.sky_mag)
    else:
        fields.update(fov_deg=cell.fov_deg, sigma=cell.sigma, phi=cell.phi)
    if run.experiment == "sweep":
        fields["lambda"] = job.lambda_label
        if run.catalog_options and cell.protocol != "camera":
            fields["catalog_options"] = run.catalog_options
        if job.options:
            fields["options"] = job.options
        head, lam = f"{job.name}_{job.mode or 'fixed'}", f"_lam{job.lambda_label}"
    else:
        fields["order"] = job.order
        head, lam = job.id + (f"_{job.order}" if job.order else ""), ""
    digest = records.cell_id(**fields).rsplit("-", 1)[1]  # hash of every defining field
    if cell.protocol == "camera":
        where = (f"camera-{camera.get('name', 'custom')}_{fields['catalog']}V{cell.depth:g}"
                 f"_limit{cell.limit:g}_fov{camera['fov_deg']:g}{lam}")
    else:
        where = f"{cell.protocol}_{run.catalog}_fov{cell.fov_deg:g}{lam}_sigma{cell.sigma}_phi{cell.phi}"
    name = f"{head}_{where}_n{job.n_maps}_seed{run.seed}-{digest}"
    return name.replace("/", "-").replace(" ", "").replace("(", "").replace(")", "")


def finished(rec, experiment: str) -> bool:
    """Whether ``rec`` is a finished record of ``experiment``."""
    return (isinstance(rec, dict) and rec.get("experiment") == experiment
            and rec.get("star_accuracy") is not None)


@dataclass
class Measured:
    """One job on one cell's maps: its labels and what was timed."""

    labels: np.ndarray
    wall_s: float  # the cell's identify calls
    time_per_map_s: float  # MVDT-SI: the median batch / batch size; others: wall_s / maps
    batch_size: int
    batch_times_s: list
    certified: float | None = None  # MVDT-SI: the maps' mean window_certified
    latency_s: float | None = None
    peer: dict = field(default_factory=dict)  # a peer's status counts and mean solve time


def make_record(run: Run, job: Job, cell: Cell, maps: CellMaps, solver: Solver, m: Measured,
                env: dict, camera: dict | None = None) -> dict:
    """The record of ``job`` on ``cell``: the cell's definition, the metrics of :func:`mvdt_jax.evaluate`,
    the times and the environment. Fields beyond the common ones are each experiment's (what its
    committed records hold): a sweep keeps the batch times, certification and database sizes, a
    comparison the identified maps, the peer order and a peer's own status counts."""
    n, is_camera = job.n_maps, cell.protocol == "camera"
    truth, valid = maps.truth[:n], np.asarray(maps.valid)[:n]
    ev = mj.evaluate(m.labels, truth, valid)
    rec = dict(experiment=run.experiment, algorithm=job.name, mode=job.mode, protocol=cell.protocol,
               catalog=CAMERA_CATALOG if is_camera else run.catalog, fov_deg=cell.fov_deg, sigma=cell.sigma,
               phi=cell.phi, n_maps=n, seed=run.seed, scale_given=job.family == "baseline",
               **{k: ev[k] for k in METRIC_KEYS}, time_per_map_s=m.time_per_map_s, db_bytes=solver.db_bytes,
               db_build_s=solver.build_s, options=job.record_options, **env)
    if is_camera:
        cam, _, cam_name = maps.instrument
        rec.update(camera=camera, camera_name=cam_name, catalog_mag_limit=cell.depth,
                   detect_limit=cell.limit, sky_mag=run.sky_mag,
                   **camera_cells.camera_counts(m.labels, truth, valid, maps.kind[:n]),
                   detections_per_frame=float(valid.sum(1).mean()))
    if run.experiment == "sweep":
        rec.update(compile_s=solver.compile_s, db_capacity=int(solver.db.capacity))
        if not is_camera:
            rec.update(latency_s=m.latency_s, batch_size=m.batch_size, n_batches=len(m.batch_times_s),
                       batch_times_s=m.batch_times_s, n_max=maps.n_max, window_certified_mean=m.certified,
                       wall_s=maps.simulate_s + m.wall_s, catalog_options=run.catalog_options,
                       db_bytes_all=int(solver.db.nbytes()),
                       compilation_cache=run.compilation_cache is not None)
    else:
        rec.update(n_identified=int((m.labels >= 0).any(axis=1).sum()), wall_s=m.wall_s,
                   peer_order=job.order, batch_size=run.batch_size, **m.peer)
        if not is_camera:
            rec.update(latency_s=m.latency_s, compile_s=solver.compile_s, n_max=maps.n_max)
    rec["lambda"] = job.lambda_label
    rec["timestamp"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    return rec


_LIBRARY: dict = {}


def environment() -> dict:
    """:func:`experiments.records.environment` and the hash of the ``mvdt_jax`` sources, taken once per
    process (the code imported at its start; files edited on disk later do not run)."""
    if not _LIBRARY:
        _LIBRARY.update(records.library_source(mj))
    return {**records.environment(), **_LIBRARY}


# ----------------------------------------------------------------------------------------------
# identifying a cell's maps

def told(job: Job, protocol: str, camera: mj.Camera) -> mj.Camera:
    """What ``job`` is told of the camera of its maps (``camera``: the simulator's): the baselines the
    true geometry (the paper protocol's per-map scale, the focal length of pixel frames), the peers the
    frame (their database has the FOV). MVDT-SI is not told the focal length on the paper's maps and
    sensor frames (the paper's assumption), and is told the optical axis of a sensor frame, the frame
    centre any real camera knows (the paper's maps have no such point; SVST-SI, as the paper's, neither);
    on camera frames it is told what a real camera knows, the centre and the focal length (which only
    improved mode's rejection reads)."""
    if job.family != "mvdt" or protocol == "camera":
        return camera
    return camera.told(focal=False, centre=protocol == "sensor" and job.id != "svst_si")


@dataclass
class CellMaps:
    """A cell's maps (the first ``n`` are a job's with ``n_maps=n``), host arrays except ``xy``/``valid``,
    which stay where the simulator made them."""

    xy: object
    valid: object
    truth: np.ndarray
    camera: mj.Camera
    key_refs: object  # MVDT-SI's reference draws: batch b uses fold_in(key_refs, b)
    flux: np.ndarray | None = None  # camera frames: measured brightness
    kind: np.ndarray | None = None  # camera frames: guide / not in catalog / false / blend
    n_max: int | None = None
    simulate_s: float = 0.0
    instrument: tuple | None = None  # camera frames: (Camera, Detector, name)

    def first(self, n: int):
        """``(xy, valid, truth, flux, camera)`` of the first ``n`` maps (a per-map focal length cut too)."""
        cam = self.camera
        if cam.focal_px is not None and np.ndim(cam.focal_px) > 0:
            cam = replace(cam, focal_px=np.asarray(cam.focal_px)[:n])
        flux = None if self.flux is None else self.flux[:n]
        return self.xy[:n], self.valid[:n], self.truth[:n], flux, cam


class Solver:
    """One job in one block: its identifier and database (shared by the jobs of the same
    :meth:`Job.database_key`), the database's build time, and its warm-up."""

    def __init__(self, job: Job, ident, db, build_s: float):
        self.job, self.ident, self.db, self.build_s = job, ident, db, build_s
        if job.id == "svst_si":  # one triangle: the first-triangle half of the matching arrays
            feats = db.features.nbytes * 6 // db.features.shape[1]
            self.db_bytes = int(db.ids.nbytes + feats + db.sum_sorted[1].nbytes + db.sum_order[1].nbytes)
        else:
            self.db_bytes = int(ident.database_bytes(db))
        self.warm: tuple[float, int] | None = None  # (seconds, maps) of the warm-up call
        self.compile_s: float | None = None  # the warm-up minus its steady share (None: a peer)

    def solve(self, xy, valid, truth, flux, camera, key, batch_size: int):
        """Labels ``[n, N]`` of ``n`` maps, the seconds of each call, the last solution and (MVDT-SI) each
        map's window certification. ``key``: MVDT-SI's reference key (batch ``b`` draws from
        ``fold_in(key, b)``), a baseline's or peer's int seed."""
        job = self.job
        if job.family != "mvdt":
            t0 = time.perf_counter()
            sol = mj.solve(self.ident, self.db, np.asarray(xy), np.asarray(valid), camera=camera, flux=flux,
                           truth=np.asarray(truth), key=key)
            return np.asarray(sol.labels), [time.perf_counter() - t0], sol, None
        n = xy.shape[0]
        bs = min(batch_size, n)
        n_batches = -(-n // bs)
        pad = n_batches * bs - n  # padding maps have no valid point: all -1, not evaluated

        def padded(a):
            return None if a is None else jnp.pad(jnp.asarray(a), ((0, pad),) + ((0, 0),) * (a.ndim - 1))

        xy, valid, flux = padded(xy), padded(valid), padded(flux)
        labels, certified, times = [], [], []
        for b in range(n_batches):
            sl = slice(b * bs, (b + 1) * bs)
            t0 = time.perf_counter()
            sol = mj.solve(self.ident, self.db, xy[sl], valid[sl], camera=camera,
                           flux=None if flux is None else flux[sl], key=jax.random.fold_in(key, b))
            sol = jax.block_until_ready(sol)
            times.append(time.perf_counter() - t0)
            labels.append(np.asarray(sol.labels))
            certified.append(np.asarray(sol.window_certified))
        return np.concatenate(labels)[:n], times, sol, np.concatenate(certified)[:n]


def _warm_maps(job: Job, protocol: str, n: int, batch_size: int) -> int:
    """The maps of a (job, database)'s warm-up call, made once before the clock on its first cell:
    MVDT-SI one batch (its one shape); a baseline the whole cell on (sigma, phi) maps (the bucket and
    chunk shapes its later cells reuse), a few frames on camera frames (seconds each with a deep
    catalog); a peer the whole cell on (sigma, phi) maps, nothing on camera frames."""
    if job.family == "mvdt":
        return min(n, batch_size)
    if protocol == "camera":
        return 0 if job.family == "peer" else min(n, CAMERA_WARM_FRAMES)
    return n


def measure(run: Run, solver: Solver, cell: Cell, maps: CellMaps) -> Measured:
    """``solver``'s job on ``cell``'s maps: its labels and times (the warm-up first on its first cell,
    a single-map latency on the clean cell when ``latency_repeats``)."""
    job = solver.job
    n = job.n_maps
    xy, valid, truth, flux, camera = maps.first(n)
    camera = told(job, cell.protocol, camera)
    key = maps.key_refs if job.family == "mvdt" else run.seed

    def call(k):
        c = camera if camera.focal_px is None or np.ndim(camera.focal_px) == 0 else \
            replace(camera, focal_px=np.asarray(camera.focal_px)[:k])
        try:
            return solver.solve(xy[:k], valid[:k], truth[:k], None if flux is None else flux[:k], c, key,
                                run.batch_size)
        except TypeError as exc:  # an unknown identifier option
            raise ConfigError(f"invalid algorithm.options={job.options!r}: {exc}") from exc
        except ValueError as exc:  # e.g. brightest references without a flux
            raise GridError(f"{job.name} {job.mode or ''} refused {cell}: {exc}") from exc

    if solver.warm is None:
        w = _warm_maps(job, cell.protocol, n, run.batch_size)
        t0 = time.perf_counter()
        if w:
            call(w)
        solver.warm = (time.perf_counter() - t0, w)
    labels, times, sol, certified = call(n)
    wall = float(sum(times))
    bs = min(run.batch_size, n) if job.family == "mvdt" else n
    per_map = statistics.median(times) / bs if job.family == "mvdt" else wall / n
    if solver.compile_s is None and job.family != "peer":
        t_w, w = solver.warm
        solver.compile_s = max(t_w - per_map * w, 0.0)
    out = Measured(labels=labels, wall_s=wall, time_per_map_s=per_map, batch_size=bs, batch_times_s=times,
                   certified=None if certified is None else float(certified.mean()))
    if job.family == "peer":
        pr = sol.detail
        out.peer = {"peer_status_counts": {str(k): int(v) for k, v in
                                           zip(*np.unique(pr.status.astype(str), return_counts=True),
                                               strict=True)},
                    "peer_solve_ms_mean": float(np.mean(pr.solve_ms))}
        out.latency_s = float(np.median(pr.solve_ms)) / 1e3
    elif run.latency_repeats > 0 and cell.protocol != "camera" and cell.sigma == 0 and cell.phi == 0:
        call(1)  # compile the single-map shape
        out.latency_s = statistics.median(sum(call(1)[1]) for _ in range(run.latency_repeats))
    return out


# ----------------------------------------------------------------------------------------------
# the run

def run_grid(run: Run) -> list[dict]:
    """Evaluate every (job, cell) of ``run`` (skipping finished ones unless ``force``), then regenerate
    the report. Returns the records of every (job, cell), in grid order (blocks, jobs, cells)."""
    out = []
    for cells in blocks(run):
        out += _run_block(run, cells)
        # every compiled kernel holds a few memory mappings: a whole grid's kernels in one process passed
        # Linux's 65,530 per process (vm.max_map_count) and XLA failed with "LLVM compilation error:
        # Cannot allocate memory". A block's kernels are not needed by the next one (other FOV or sizes);
        # the persistent compilation cache still has them.
        jax.clear_caches()
    if run.report:
        protocols = {c.protocol for cells in blocks(run) for c in cells}
        if protocols - {"camera"}:
            from experiments import report

            written = report.build_report(run.results_dir)
            log.info("report: %d files under %s", len(written), run.results_dir)
        if "camera" in protocols:
            from experiments import camera_report

            written = camera_report.build_camera_report(run.results_dir)
            log.info("camera report: %d files under %s", len(written), run.results_dir)
    return out


def _available(job: Job) -> bool:
    if job.family == "peer" and not mj.IDENTIFIERS[job.id].available():
        log.warning("%s is not installed here: skipped (see docs/BASELINES.md)", job.name)
        return False
    return True


def _block_label(run: Run, cells: tuple[Cell, ...], camera: dict | None) -> str:
    c = cells[0]
    what = (f"camera {camera.get('name', 'custom')}" if c.protocol == "camera"
            else f"{c.protocol} fov={c.fov_deg:g}")
    if len(run.jobs) == 1:
        j = run.jobs[0]
        lam = "" if j.lambda_label is None else f" lambda={j.lambda_label}"
        return f"{j.name} {j.order or j.mode or ''} {what}{lam}".replace("  ", " ")
    return what


def _run_block(run: Run, cells: tuple[Cell, ...]) -> list[dict]:
    camera = camera_instrument(run)[1] if cells[0].protocol == "camera" else None
    jobs = [j for j in run.jobs if runs_on(j, cells[0].protocol) and _available(j)]
    names = {(j, c): record_name(run, j, c, camera) for j in jobs for c in cells}
    done = {}
    for k, name in names.items():
        rec = None if run.force else records.read_record(run.records_dir / f"{name}.json")
        if finished(rec, run.experiment):
            done[k] = rec
    todo = [k for k in names if k not in done]
    label = _block_label(run, cells, camera)
    log.info("%s: %d cells, %d already done, %d to run -> %s", label, len(names), len(done), len(todo),
             run.records_dir)
    if todo:
        # a re-run with the same shapes then loads the compiled kernels (its compile_s is the load)
        compile_cache.enable(run.compilation_cache)
        _compute(run, cells, todo, names, done, camera, label)
    return [done[k] for k in names]


def _compute(run: Run, cells, todo, names, done: dict, camera, label: str) -> None:
    from tqdm import tqdm
    from tqdm.contrib.logging import logging_redirect_tqdm

    env = environment()
    bar = tqdm(total=len(names), initial=len(done), desc=label, unit="cell", disable=not run.progress,
               file=sys.stderr, dynamic_ncols=True)
    with logging_redirect_tqdm():  # log lines print above the bar, not through it
        try:
            for cell, maps, solvers in _cell_maps(run, cells, {k[1] for k in todo}):
                for job in [j for j, c in todo if c == cell]:
                    bar.set_postfix_str(f"{job.name} {job.order or job.mode or ''} {cell}")
                    m = measure(run, solvers(job), cell, maps)
                    rec = make_record(run, job, cell, maps, solvers(job), m, env, camera)
                    records.write_record(run.records_dir, names[(job, cell)], rec)
                    done[(job, cell)] = rec
                    bar.update(1)
                    log.info("  %s %s %s n=%d: star accuracy %.2f %% [%.2f, %.2f], map success %.1f %%, "
                             "wrong-ID %.3f %%, %.3g ms/map", job.name, job.order or job.mode or "", cell,
                             job.n_maps, 100 * rec["star_accuracy"], 100 * rec["star_accuracy_lo"],
                             100 * rec["star_accuracy_hi"], 100 * rec["map_success"],
                             100 * rec["wrong_id_rate"], 1e3 * rec["time_per_map_s"])
        finally:
            bar.close()


def _solvers(cat, fov: float, cache_dir):
    """``solvers(job)``: the :class:`Solver` of each job on ``cat`` at ``fov``, made on first use, the
    databases shared by :meth:`Job.database_key`; ``solvers.database(job)`` the database alone."""
    dbs: dict = {}
    made: dict = {}

    def database(job: Job):
        key = job.database_key()
        if key not in dbs:
            t0 = time.perf_counter()
            try:
                db = job.identifier().build_database(cat, fov, cache_dir=cache_dir) if job.family == "mvdt" \
                    else job.identifier().build_database(cat, fov)
            except ValueError as exc:  # e.g. algorithm.options.skip_ranks out of range
                raise ConfigError(f"invalid algorithm.options={job.options!r}: {exc}") from exc
            dbs[key] = (db, time.perf_counter() - t0)
        return dbs[key]

    def solvers(job: Job) -> Solver:
        if job not in made:
            t0 = time.perf_counter()
            ident = job.identifier()
            db, build_s = database(job)
            made[job] = Solver(job, ident, db, build_s + time.perf_counter() - t0)
        return made[job]

    solvers.database = database
    return solvers


def _simulation_job(run: Run) -> Job:
    """The job whose guide database the maps are drawn from: the first MVDT-SI job (any of its database
    options draws the same maps), or a default MVDT-SI."""
    return next((j for j in run.jobs if j.family == "mvdt"), Job("mvdt_faithful", "MVDT-SI", run.n_maps))


def _cell_maps(run: Run, cells, wanted):
    """``(cell, maps, solvers)`` for each cell of a block in ``wanted``: the maps made once for all jobs."""
    if cells[0].protocol == "camera":
        yield from _camera_maps(run, cells, wanted)
        return
    fov, protocol = cells[0].fov_deg, cells[0].protocol
    t0 = time.perf_counter()
    cat = mj.load_catalog(run.catalog, **run.catalog_options)
    solvers = _solvers(cat, fov, None)
    sim_db, _ = solvers.database(_simulation_job(run))
    log.debug("catalog and database: %.1f s", time.perf_counter() - t0)
    # fixed over the whole grid (not only the cells left to run): one compilation, and a resumed run
    # draws exactly what an uninterrupted one would
    n_max = run.n_max or sim_db.capacity + max(s for s, _ in run.cells)
    for cell in cells:
        if cell not in wanted:
            continue
        t0 = time.perf_counter()
        key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(run.seed), cell.sigma), cell.phi)
        key_maps, key_refs = jax.random.split(key)
        sensor = {"width_px": SENSOR_WIDTH_PX} if protocol == "sensor" else {}
        try:
            maps = mj.simulate(sim_db, key_maps, n_maps=run.n_maps, protocol=protocol, sigma=cell.sigma,
                               phi=cell.phi, n_max=n_max, **sensor)
        except ValueError as exc:  # e.g. a sensor frame with more points than n_max
            raise GridError(f"simulate refused sigma={cell.sigma} phi={cell.phi}: {exc}") from exc
        yield cell, CellMaps(xy=maps.xy, valid=maps.valid, truth=np.asarray(maps.truth), camera=maps.camera,
                             key_refs=key_refs, n_max=n_max, simulate_s=time.perf_counter() - t0), solvers


def _camera_maps(run: Run, cells, wanted):
    """The camera block's cells, depth by depth (each depth's catalog and databases, its kernels
    dropped after it), the frames of a limit made once per depth."""
    base, _ = camera_instrument(run)
    fov = float(base[0].fov_deg)
    sky = mj.load_catalog(CAMERA_CATALOG, mag_limit=run.sky_mag)
    for depth in sorted({c.depth for c in cells if c in wanted}):
        cat = mj.load_catalog(CAMERA_CATALOG, mag_limit=depth)
        solvers = _solvers(cat, fov, "auto")
        sim_db, _ = solvers.database(_simulation_job(run))
        for cell in [c for c in cells if c.depth == depth and c in wanted]:
            t0 = time.perf_counter()
            try:
                maps, key_refs = camera_cells.camera_frames(sim_db, base, cell.limit, run.seed, run.n_maps,
                                                            sky)
            except ValueError as exc:
                raise ConfigError(str(exc)) from exc
            info = maps.info
            yield cell, CellMaps(xy=maps.xy, valid=maps.valid, truth=np.asarray(maps.truth),
                                 camera=maps.camera, key_refs=key_refs, flux=np.asarray(info["flux"]),
                                 kind=np.asarray(info["kind"]), simulate_s=time.perf_counter() - t0,
                                 instrument=base), solvers
        jax.clear_caches()  # each depth's kernels hold memory mappings (see run_grid)
