"""Hydra sweep: evaluate an identifier over a grid of (sigma false stars, phi missing stars) cells.

    python experiments/sweep.py fov=16 lambda=N              # Table 3 block (sigma, phi in 0..2) at 16 deg
    python experiments/sweep.py -m fov=12,16 lambda=N,10     # four runs through the joblib launcher
    python experiments/sweep.py fov=16 grid=fig9             # Fig. 9 curves: sigma 0..5 | phi 0..5
    python experiments/sweep.py algorithm=svst grid=clean    # SVST-SI row of Table 1

One run = one (fov, lambda, mode, algorithm, catalog, protocol). Every cell writes one tidy record
(:mod:`experiments.records`) atomically; a re-run skips cells whose record exists unless
``force=true``, so an interrupted sweep resumes. The run ends by regenerating the tables and figures
from every saved record (:mod:`experiments.report`). ``@hydra.main`` is a thin wrapper around the
pure function :func:`run_sweep`; values are validated before any compute, and a bad value stops the
program with one line on stderr naming the key and the allowed values.
"""

from __future__ import annotations

import logging
import math
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import hydra
import jax
import jax.numpy as jnp
import numpy as np
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

import mvdt_jax
import mvdt_jax as mj
from experiments import records
from experiments.records import library_source
from mvdt_jax import compile_cache
from mvdt_jax.identifiers import CONFIG_FIELDS, RUN_FIELDS

ROOT = Path(__file__).resolve().parents[1]

CONF_DIR = ROOT / "conf"
EXPERIMENT = "sweep"
MODES = ("faithful", "improved")
PROTOCOLS = ("paper", "sensor", "camera")
SENSOR_WIDTH_PX = 1024  # simulate()'s sensor frame side (its default, with 0.5 px centroid noise)
CELL_SHAPES = ("product", "axes")
GROUPS = ("catalog", "algorithm", "grid", "camera")
# keys of mj.evaluate copied into every record
METRIC_KEYS = ("star_accuracy", "star_accuracy_lo", "star_accuracy_hi", "map_success", "map_success_lo",
               "map_success_hi", "wrong_id_rate", "wrong_id_rate_lo", "wrong_id_rate_hi", "n_points",
               "n_correct", "n_wrong", "n_map_success")

log = logging.getLogger("sweep")


class SweepError(Exception):
    """An error reported to the user as one line (no traceback)."""


class ConfigError(SweepError, ValueError):
    """A configuration value outside its allowed set."""


def group_options(group: str) -> tuple[str, ...]:
    """The option names of a config group (``conf/<group>/*.yaml``)."""
    return tuple(sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml")))


# ----------------------------------------------------------------------------------------------
# validation (shared by the command-line pre-check and run_sweep)

def _bad(key, value, allowed) -> ConfigError:
    return ConfigError(f"invalid {key}={value!r}: allowed values are {allowed}")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def check_value(key: str, value):
    """Normalise one top-level value, or raise :class:`ConfigError` naming the key and allowed values."""
    if key == "fov":
        number = isinstance(value, int | float) and not isinstance(value, bool)
        if not number or not math.isfinite(value) or value <= 0:
            raise _bad(key, value, "a number of degrees > 0 (the paper uses 12 and 16)")
        return float(value)
    if key == "lambda":
        if isinstance(value, str) and value.strip().upper() == "N":
            return "N"
        if isinstance(value, str) and value.strip().isdigit():
            value = int(value)
        if not _is_int(value) or value < 1:
            raise _bad(key, value, "an integer >= 1 or N (every star)")
        return int(value)
    if key in ("sigma", "phi"):
        vals = list(value) if isinstance(value, list | tuple) or OmegaConf.is_list(value) else [value]
        if not vals or not all(_is_int(v) and v >= 0 for v in vals):
            raise _bad(key, _plain(value), "an integer >= 0 or a non-empty list of them, e.g. [0,1,2]")
        return tuple(sorted(set(int(v) for v in vals)))
    if key in ("depths", "limits"):
        vals = list(value) if isinstance(value, list | tuple) or OmegaConf.is_list(value) else [value]
        ok = bool(vals) and all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                                and 2.0 <= v <= 12.0 for v in vals)
        if not ok:
            raise _bad(key, _plain(value), "a V magnitude in [2, 12] or a non-empty list of them")
        return tuple(sorted(set(float(v) for v in vals)))
    if key == "sky_mag":
        if not (isinstance(value, int | float) and not isinstance(value, bool) and 2.0 <= value <= 12.0):
            raise _bad(key, value, "a V magnitude in [2, 12]")
        return float(value)
    if key in ("n_maps", "batch_size"):
        if not _is_int(value) or value < 1:
            raise _bad(key, value, "an integer >= 1")
        return int(value)
    if key == "seed":
        if not _is_int(value) or value < 0:
            raise _bad(key, value, "an integer >= 0")
        return int(value)
    if key == "n_max":
        if value is not None and (not _is_int(value) or value < 1):
            raise _bad(key, value, "null (automatic) or an integer >= 1")
        return value
    if key == "mode":
        if value not in MODES:
            raise _bad(key, value, " | ".join(MODES))
        return value
    if key == "protocol":
        if value not in PROTOCOLS:
            raise _bad(key, value, " | ".join(PROTOCOLS))
        return value
    if key == "cells":
        if value not in CELL_SHAPES:
            raise _bad(key, value, " | ".join(CELL_SHAPES) + " (axes: only sigma=0 or phi=0)")
        return value
    if key in ("force", "report", "progress"):
        if not isinstance(value, bool):
            raise _bad(key, value, "true | false")
        return value
    if key == "compilation_cache":
        try:
            return compile_cache.resolve(value)
        except ValueError as exc:
            raise ConfigError(f"invalid {exc}") from exc
    if key in GROUPS:
        options = group_options(key)
        if value not in options:
            raise _bad(key, value, ", ".join(options))
        return value
    return value


def _plain(v):
    return OmegaConf.to_container(v) if OmegaConf.is_config(v) else v


def precheck_overrides(argv: list[str]) -> None:
    """Validate ``key=value`` command-line overrides (sweeps included) before Hydra composes anything,
    so that a bad value (or an unknown group option, which Hydra would report over many lines) stops
    with one line. Raises :class:`ConfigError`."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    args = [a for a in argv if "=" in a and not a.startswith("-")]
    try:
        overrides = OverridesParser.create().parse_overrides(args)
    except Exception:  # noqa: BLE001 - a grammar error: Hydra reports it itself
        return
    for o in overrides:
        key = o.key_or_group.lstrip("+~")
        if o.is_delete() or key.startswith("hydra") or "." in key or "/" in key:
            continue
        if o.is_sweep_override():
            if o.is_interval_sweep():
                continue
            values = list(o.sweep_iterator())
        else:
            values = [o.value()]
        for v in values:
            if isinstance(v, str) and "${" in v:
                continue  # an interpolation: checked after composition
            check_value(key, v)


@dataclass(frozen=True)
class SweepSettings:
    """A validated sweep configuration (plain Python values)."""

    fov_deg: float
    lambda_label: str | int  # "N" or an int (as in records)
    cells: tuple[tuple[int, int], ...]
    mode: str
    protocol: str
    n_maps: int
    batch_size: int
    seed: int
    n_max: int | None
    catalog: str
    catalog_options: dict
    algorithm_id: str
    algorithm: str
    options: dict
    force: bool
    report: bool
    progress: bool
    results_dir: Path
    records_dir: Path
    compilation_cache: str | None = None  # folder of JAX's persistent compilation cache (None: off)
    extra: dict = field(default_factory=dict)

    @property
    def lam(self) -> int | None:
        return None if self.lambda_label == "N" else int(self.lambda_label)

    @property
    def mode_label(self) -> str | None:
        """The mode written to records (None for a fixed baseline configuration such as SVST-SI)."""
        return self.mode if self.algorithm_id == "mvdt" else None


def grid_cells(sigmas, phis, shape: str = "product") -> tuple[tuple[int, int], ...]:
    """(sigma, phi) cells of a grid; ``axes`` keeps only the cells with sigma == 0 or phi == 0."""
    cells = [(s, p) for s in sigmas for p in phis]
    if shape == "axes":
        cells = [(s, p) for s, p in cells if s == 0 or p == 0]
    return tuple(cells)


def _path(p) -> Path:
    p = Path(str(p)).expanduser()
    return p if p.is_absolute() else ROOT / p


def validate(cfg: DictConfig) -> SweepSettings:
    """Check every value of a composed config; raise :class:`ConfigError` (one line) on the first bad one."""
    def get(key):
        if key not in cfg:
            raise ConfigError(f"missing config key {key!r}")
        return cfg[key]

    fov = check_value("fov", get("fov"))
    lam = check_value("lambda", get("lambda"))
    sigmas = check_value("sigma", get("sigma"))
    phis = check_value("phi", get("phi"))
    shape = check_value("cells", cfg.get("cells", "product"))
    mode = check_value("mode", get("mode"))
    protocol = check_value("protocol", get("protocol"))
    n_maps = check_value("n_maps", get("n_maps"))
    batch_size = check_value("batch_size", get("batch_size"))
    seed = check_value("seed", get("seed"))
    n_max = check_value("n_max", cfg.get("n_max"))
    for key in ("force", "report", "progress"):
        check_value(key, cfg.get(key, key != "force"))
    cache = check_value("compilation_cache", _plain(cfg.get("compilation_cache", "auto")))

    cat = get("catalog")
    cat_name = cat.get("name") if OmegaConf.is_dict(cat) else cat
    check_value("catalog", cat_name)
    cat_opts = {k: v for k, v in _plain(cat).items() if k != "name"} if OmegaConf.is_dict(cat) else {}

    alg = get("algorithm")
    if not OmegaConf.is_dict(alg) or alg.get("id") not in ("mvdt", "svst"):
        allowed = ", ".join(group_options("algorithm"))
        raise ConfigError(f"invalid algorithm={_plain(alg)!r}: allowed values are {allowed}")
    options = dict(_plain(alg.get("options")) or {})
    if alg.id == "svst":
        if lam != 1:
            raise ConfigError(f"invalid lambda={lam!r} for algorithm=svst: allowed value is 1 "
                              "(SVST-SI uses one reference star)")
        if mode != "faithful":
            raise ConfigError(f"invalid mode={mode!r} for algorithm=svst: allowed value is faithful "
                              "(SVST-SI is a fixed baseline)")
    extra = {}
    if protocol == "camera":
        if sigmas != (0,) or phis != (0,):
            raise ConfigError("invalid sigma/phi for protocol=camera: the camera model makes its own false "
                              "and missing stars (use grid=depth)")
        if "depths" not in cfg or "limits" not in cfg:
            raise ConfigError("protocol=camera needs depths and limits (grid=depth)")
        if not OmegaConf.is_dict(cfg.get("camera")):
            raise ConfigError("protocol=camera needs a camera (camera=generic | esa_tetra3 | "
                              "openstartracker)")
        extra = dict(camera=_plain(cfg["camera"]), depths=check_value("depths", cfg["depths"]),
                     limits=check_value("limits", cfg["limits"]),
                     sky_mag=check_value("sky_mag", cfg.get("sky_mag", 9.0)))
    return SweepSettings(
        fov_deg=fov, lambda_label=lam, cells=grid_cells(sigmas, phis, shape), mode=mode, protocol=protocol,
        n_maps=n_maps, batch_size=batch_size, seed=seed, n_max=n_max, catalog=cat_name,
        catalog_options=cat_opts,
        algorithm_id=alg.id, algorithm=str(alg.get("name", alg.id)), options=options,
        force=bool(cfg.get("force", False)), report=bool(cfg.get("report", True)),
        progress=bool(cfg.get("progress", True)), results_dir=_path(get("results_dir")),
        records_dir=_path(get("records_dir")), compilation_cache=cache, extra=extra,
    )


# ----------------------------------------------------------------------------------------------
# the sweep

def record_name(s: SweepSettings, sigma: int, phi: int) -> str:
    """The record file name of a cell (what defines the cell; not batch size, n_max or the device)."""
    fields = dict(experiment=EXPERIMENT, algorithm=s.algorithm, mode=s.mode_label, protocol=s.protocol,
                  catalog=s.catalog, fov_deg=s.fov_deg, sigma=sigma, phi=phi, n_maps=s.n_maps, seed=s.seed)
    fields["lambda"] = s.lambda_label
    if s.catalog_options:
        fields["catalog_options"] = s.catalog_options
    if s.options:
        fields["options"] = s.options
    digest = records.cell_id(**fields).rsplit("-", 1)[1]  # hash of every defining field
    readable = (f"{s.algorithm}_{s.mode_label or 'fixed'}_{s.protocol}_{s.catalog}_fov{s.fov_deg:g}_"
                f"lam{s.lambda_label}_sigma{sigma}_phi{phi}_n{s.n_maps}_seed{s.seed}")
    return f"{readable}-{digest}".replace("/", "-").replace(" ", "").replace("(", "").replace(")", "")


def _finished(rec) -> bool:
    return (isinstance(rec, dict) and rec.get("experiment") == EXPERIMENT
            and rec.get("star_accuracy") is not None)


def matching_bytes(s: SweepSettings, db) -> int:
    """Bytes of the guide arrays the algorithm's matching reads: all of ``db.nbytes("matching")`` for
    MVDT-SI; for SVST-SI (one triangle) the ids, the 6 first-triangle feature columns and the
    first-triangle row of the sorted sums and their order."""
    if s.algorithm_id != "svst":
        return db.nbytes("matching")
    feats = db.features.nbytes * 6 // db.features.shape[1]
    return int(db.ids.nbytes + feats + db.sum_sorted[1].nbytes + db.sum_order[1].nbytes)


def sweep_identifier(s: SweepSettings):
    """The configured algorithm's identifier (MVDT-SI in the run's mode with its options, or SVST-SI);
    ``check=False``: the maps come from the simulator, on the device."""
    name = "svst_si" if s.algorithm_id == "svst" else f"mvdt_{s.mode}"
    return mj.identifier(name, lam=s.lam, check=False, **s.options)


def _identify_fn(s: SweepSettings, db, maps_camera):
    """``fn(xy, valid, key) -> mvdt_jax.Solution`` for the configured algorithm, sharing ``db``."""
    ident = sweep_identifier(s)
    # MVDT-SI is not told the focal length (the paper's assumption); on sensor frames it is told the
    # optical axis, the frame centre that any real camera knows (the paper's maps carry no such point:
    # the centre is fitted, or not needed, there); SVST-SI as the paper's, with neither
    camera = maps_camera.told(focal=False, centre=s.protocol == "sensor" and s.algorithm_id != "svst")
    return lambda xy, valid, key: mj.solve(ident, db, xy, valid, camera=camera, key=key)


def _evaluate_cell(s: SweepSettings, db, n_max, sigma, phi, warm: dict, on_batch=None) -> dict:
    """Simulate and identify one cell; the metrics and timings of its record."""

    t_cell = time.perf_counter()
    key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(s.seed), sigma), phi)
    key_maps, key_refs = jax.random.split(key)
    try:
        sensor = {"width_px": SENSOR_WIDTH_PX} if s.protocol == "sensor" else {}
        maps = mj.simulate(db, key_maps, n_maps=s.n_maps, protocol=s.protocol, sigma=sigma, phi=phi,
                           n_max=n_max, **sensor)
    except ValueError as exc:  # e.g. a sensor frame with more points than n_max
        raise SweepError(f"simulate refused sigma={sigma} phi={phi}: {exc}") from exc
    bs = min(s.batch_size, s.n_maps)
    n_batches = -(-s.n_maps // bs)
    pad = n_batches * bs - s.n_maps  # padding maps have no valid point: all -1, not evaluated
    xy = jnp.pad(maps.xy, ((0, pad), (0, 0), (0, 0)))
    valid = jnp.pad(maps.valid, ((0, pad), (0, 0)))
    fn = _identify_fn(s, db, maps.camera)

    def call(b):
        k = jax.random.fold_in(key_refs, b)
        t0 = time.perf_counter()
        try:
            res = fn(xy[b * bs:(b + 1) * bs], valid[b * bs:(b + 1) * bs], k)
        except ValueError as exc:  # e.g. mode=improved before it exists
            raise SweepError(f"identify refused mode={s.mode!r}: {exc}") from exc
        except TypeError as exc:  # an unknown key in algorithm.options
            raise SweepError(f"invalid algorithm.options={s.options!r}: {exc}") from exc
        return res, time.perf_counter() - t0

    if "first_s" not in warm:  # the run's first call compiles identify for (batch, n_max, config)
        _, warm["first_s"] = call(0)
    labels, certified, times = [], [], []
    for b in range(n_batches):
        res, dt = call(b)
        labels.append(np.asarray(res.labels))
        certified.append(np.asarray(res.window_certified))
        times.append(dt)
        if on_batch:
            on_batch(b + 1, n_batches)
    labels = np.concatenate(labels)[: s.n_maps]
    m = mj.evaluate(labels, np.asarray(maps.truth), np.asarray(maps.valid))
    steady = statistics.median(times)
    if "compile_s" not in warm:
        warm["compile_s"] = max(warm["first_s"] - steady, 0.0)
    out = {k: m[k] for k in METRIC_KEYS}
    out.update(
        time_per_map_s=steady / bs, latency_s=None, compile_s=warm["compile_s"], batch_size=bs,
        n_batches=n_batches, batch_times_s=times, n_max=n_max,
        window_certified_mean=float(np.concatenate(certified)[: s.n_maps].mean()),
        wall_s=time.perf_counter() - t_cell,
    )
    return out


def run_sweep(cfg: DictConfig) -> list[dict]:
    """Evaluate every (sigma, phi) cell of ``cfg`` (skipping finished ones unless ``force``) and
    regenerate the report. Returns the records of all the run's cells, in grid order."""
    s = validate(cfg)
    if s.protocol == "camera":
        from experiments import camera_cells, camera_report

        try:
            out = camera_cells.run_camera_sweep(s, s.extra["camera"], s.extra["depths"], s.extra["limits"],
                                                METRIC_KEYS, library_source(mvdt_jax))
        except ValueError as exc:
            raise ConfigError(str(exc)) from exc
        if s.report:
            written = camera_report.build_camera_report(s.results_dir)
            log.info("camera report: %d files under %s", len(written), s.results_dir)
        return out
    names = {c: record_name(s, *c) for c in s.cells}
    done = {}
    for c, name in names.items():
        rec = None if s.force else records.read_record(s.records_dir / f"{name}.json")
        if _finished(rec):
            done[c] = rec
    todo = [c for c in s.cells if c not in done]
    label = f"{s.algorithm} {s.mode_label or ''} fov={s.fov_deg:g} lambda={s.lambda_label}".replace("  ", " ")
    log.info("%s: %d cells, %d already done, %d to run -> %s", label, len(s.cells), len(done), len(todo),
             s.records_dir)

    if todo:
        # a re-run with the same shapes then loads the compiled kernels (its compile_s is the load)

        compile_cache.enable(s.compilation_cache)
        done.update(_run_cells(s, todo, names, label))
    out = [done[c] for c in s.cells]
    if s.report:
        from experiments import report

        written = report.build_report(s.results_dir)
        log.info("report: %d files under %s", len(written), s.results_dir)
    return out


def _run_cells(s: SweepSettings, todo, names, label) -> dict:
    # MVDTConfig and RunOptions fields, and the guide database's skip_ranks (the identifier's)
    allowed = sorted((set(CONFIG_FIELDS) - {"lam"}) | {"skip_ranks"} | set(RUN_FIELDS))
    unknown = sorted(set(s.options) - set(allowed))
    if unknown:
        raise ConfigError(f"invalid algorithm.options key(s) {', '.join(unknown)}: allowed keys are "
                          f"{', '.join(allowed)}")
    t0 = time.perf_counter()
    cat = mj.load_catalog(s.catalog, **s.catalog_options)
    try:
        db = sweep_identifier(s).build_database(cat, s.fov_deg)
    except ValueError as exc:  # e.g. algorithm.options.skip_ranks out of range
        raise ConfigError(f"invalid algorithm.options={s.options!r}: {exc}") from exc
    db_build_s = time.perf_counter() - t0
    # fixed over the whole grid (not only the cells left to run): one compilation, and a resumed run
    # draws exactly what an uninterrupted one would
    n_max = s.n_max or db.capacity + max(sig for sig, _ in s.cells)
    env = records.environment()
    env.update(library_source(mj))
    desc = db.describe()
    warm: dict = {}
    out = {}
    redirect = logging_redirect_tqdm()  # log lines print above the bar, not through it
    redirect.__enter__()
    bar = tqdm(total=len(s.cells), initial=len(s.cells) - len(todo), desc=label, unit="cell",
               disable=not s.progress, file=sys.stderr, dynamic_ncols=True)
    try:
        for sigma, phi in todo:
            def on_batch(b, n, sigma=sigma, phi=phi):
                bar.set_postfix_str(f"sigma={sigma} phi={phi} batch {b}/{n}")

            metrics = _evaluate_cell(s, db, n_max, sigma, phi, warm, on_batch)
            rec = dict(
                experiment=EXPERIMENT, algorithm=s.algorithm, mode=s.mode_label, protocol=s.protocol,
                catalog=s.catalog, fov_deg=s.fov_deg, sigma=sigma, phi=phi, n_maps=s.n_maps, seed=s.seed,
                scale_given=False, db_bytes=matching_bytes(s, db), **metrics, **env,
                options=s.options, catalog_options=s.catalog_options, db_bytes_all=desc["bytes_all"],
                db_capacity=desc["capacity"], db_build_s=db_build_s,
                compilation_cache=s.compilation_cache is not None,
            )
            rec["lambda"] = s.lambda_label
            rec["timestamp"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
            records.write_record(s.records_dir, names[(sigma, phi)], rec)
            out[(sigma, phi)] = rec
            bar.update(1)
            log.info("  sigma=%d phi=%d: star accuracy %.2f %% [%.2f, %.2f], %.3g ms/map", sigma, phi,
                     100 * rec["star_accuracy"], 100 * rec["star_accuracy_lo"], 100 * rec["star_accuracy_hi"],
                     1e3 * rec["time_per_map_s"])
    finally:
        bar.close()
        redirect.__exit__(None, None, None)
    return out


# ----------------------------------------------------------------------------------------------
# command line

@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def main(cfg: DictConfig) -> None:
    """Hydra entry point: run the sweep; a :class:`SweepError` becomes one line on stderr, exit 2."""
    try:
        run_sweep(cfg)
    except SweepError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)


def cli() -> None:
    try:
        precheck_overrides(sys.argv[1:])
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    main()


if __name__ == "__main__":
    cli()
