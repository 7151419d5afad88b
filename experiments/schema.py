"""The configuration schema of the grid runner's two commands, and their one-line errors.

:class:`SweepConfig` (``conf/config.yaml``) and :class:`CompareConfig` (``conf/compare.yaml``) are
dataclasses registered in Hydra's ConfigStore as ``sweep_schema`` and ``compare_schema``, the first
entry of each yaml file's defaults list: as Hydra composes a config, OmegaConf checks every value
against its field's type (a number, an integer, a choice, a string or null), and each dataclass's
``__post_init__`` checks ranges and list entries when the composed config becomes the object
(``OmegaConf.to_object``). :func:`sweep_run` and :func:`compare_run` then check what involves several
keys (SVST-SI's lambda, the camera protocol's catalog and cells) and return the
:class:`experiments.grid.Run`.

A bad value stops a command with one line on stderr naming the key and the allowed values, exit status
2 (:func:`main`): the command line is composed here first, every combination of a multirun sweep,
before Hydra starts a job; Hydra's own multi-line errors (a type, a missing group option, an unknown
key) become that line. Keys accepting a number *or* a list (``sigma``, ``depths``, ``algorithms``
...) are typed ``Any`` and checked in ``__post_init__``: OmegaConf has no union of a value and a list.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import sys
import typing
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, OmegaConf

import mvdt_jax as mj
from experiments import grid
from experiments.grid import ConfigError, GridError, Job, Run
from mvdt_jax import compile_cache
from mvdt_jax.identifiers import CONFIG_FIELDS, RUN_FIELDS

ROOT = Path(__file__).resolve().parents[1]
CONF_DIR = ROOT / "conf"

Mode = Enum("Mode", {m: m for m in ("faithful", "improved")})
Protocol = Enum("Protocol", {p: p for p in grid.PROTOCOLS})
CellShape = Enum("CellShape", {c: c for c in ("product", "axes")})
PEER_ORDERS = ("random", "brightest")
# the comparison's identifiers (the cascade has improved mode's labels where it certifies a map, and its
# records would be named as improved mode's; SVST-SI is the sweep's algorithm=svst)
COMPARE_ALGORITHMS = tuple(k for k in mj.IDENTIFIERS if k not in ("svst_si", "mvdt_cascade"))
# MVDTConfig and RunOptions fields, and the guide database's skip_ranks: the sweep's algorithm.options
MVDT_OPTIONS = tuple(sorted((set(CONFIG_FIELDS) - {"lam"}) | {"skip_ranks"} | set(RUN_FIELDS)))


def group_options(group: str) -> tuple[str, ...]:
    """The option names of a config group (``conf/<group>/*.yaml``; ``camera``: the package's presets)."""
    if group == "camera":
        from mvdt_jax.camera_sim import camera_presets

        return camera_presets()
    return tuple(sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml")))


def _key(allowed: str, default=MISSING, factory=None):
    """A schema field with the text of its allowed values (the one-line errors)."""
    meta = {"allowed": allowed}
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


def _keyword_field(name: str, type_, default, allowed: str):
    """Add the field ``name``, a Python keyword (``lambda``), to a dataclass-to-be: not in the class body
    and not an ``__init__`` argument (OmegaConf sets it after construction), so it is checked by the
    run's cross-key checks rather than in ``__post_init__``."""
    def add(cls):
        cls.__annotations__[name] = type_
        # no __init__ argument, and out of the generated repr and comparison (code that names it)
        setattr(cls, name, field(default=default, init=False, repr=False, compare=False,
                                 metadata={"allowed": allowed}))
        return cls
    return add


def bad(key, value, allowed) -> ConfigError:
    return ConfigError(f"invalid {key}={_plain(value)!r}: allowed values are {allowed}")


def _plain(v):
    return OmegaConf.to_container(v, resolve=True) if OmegaConf.is_config(v) else v


def _number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _as_list(v) -> list:
    v = _plain(v)
    return list(v) if isinstance(v, list | tuple) else [v]


def _ints(key, value, allowed) -> tuple[int, ...]:
    vals = _as_list(value)
    if not vals or not all(_int(v) and v >= 0 for v in vals):
        raise bad(key, value, allowed)
    return tuple(sorted({int(v) for v in vals}))


def _mags(key, value, allowed) -> tuple[float, ...]:
    vals = _as_list(value)
    if not vals or not all(_number(v) and 2.0 <= v <= 12.0 for v in vals):
        raise bad(key, value, allowed)
    return tuple(sorted({float(v) for v in vals}))


def _at_least(cfg, lo: int, *keys):
    for k in keys:
        if not getattr(cfg, k) >= lo:
            raise bad(k, getattr(cfg, k), allowed_text(type(cfg), k))


def allowed_text(cls, key: str) -> str:
    """The allowed values of ``key`` (dotted) of schema ``cls``."""
    head, _, rest = key.partition(".")
    for f in dataclasses.fields(cls):
        if f.name == head:
            sub = typing.get_type_hints(cls).get(head)
            if rest and isinstance(sub, type) and dataclasses.is_dataclass(sub):
                return allowed_text(sub, rest)
            return f.metadata.get("allowed", "see docs/EXPERIMENTS.md")
    return "see docs/EXPERIMENTS.md"


MAGS = "a V magnitude in [2, 12] or a non-empty list of them"
BOOL = "true | false"
CACHE = "auto, a folder, or null (off)"


@dataclass
class CatalogConfig:
    """``catalog=`` (``conf/catalog/``): the guide catalog and its options."""

    name: str = _key("contest2019 | hipparcos (conf/catalog/)", "contest2019")
    mag_limit: float | None = _key("a V magnitude in [2, 12] (hipparcos only)", None)

    def __post_init__(self):
        if self.name not in group_options("catalog"):
            raise bad("catalog", self.name, ", ".join(group_options("catalog")))
        if self.mag_limit is not None and (self.name != "hipparcos" or not 2.0 <= self.mag_limit <= 12.0):
            raise bad("catalog.mag_limit", self.mag_limit, "a V magnitude in [2, 12], for hipparcos only")

    @property
    def options(self) -> dict:
        """The catalog's keyword options (records' ``catalog_options``)."""
        return {} if self.mag_limit is None else {"mag_limit": float(self.mag_limit)}


@dataclass
class AlgorithmConfig:
    """``algorithm=`` (``conf/algorithm/``): MVDT-SI (lambda and mode from the top level) or SVST-SI."""

    id: str = _key("mvdt | svst (conf/algorithm/)", "mvdt")
    name: str = _key("the records' algorithm name", "MVDT-SI")
    options: dict[str, Any] = _key("MVDTConfig and RunOptions fields, skip_ranks", factory=dict)

    def __post_init__(self):
        if self.id not in ("mvdt", "svst"):
            raise bad("algorithm", self.id, ", ".join(group_options("algorithm")))
        unknown = sorted(set(self.options) - set(MVDT_OPTIONS))
        if unknown:
            raise ConfigError(f"invalid algorithm.options key(s) {', '.join(unknown)}: allowed keys are "
                              f"{', '.join(MVDT_OPTIONS)}")


@dataclass
class RunConfig:
    """The keys both commands share."""

    n_maps: int = _key("an integer >= 1", 1000)
    batch_size: int = _key("an integer >= 1", 250)
    seed: int = _key("an integer >= 0", 0)
    sky_mag: float = _key("a V magnitude in [2, 12]", 9.0)
    depths: Any = _key(MAGS, None)
    limits: Any = _key(MAGS, None)
    camera: dict[str, Any] | None = _key("a preset of mvdt_jax/data/camera/ (camera=generic ...)", None)
    force: bool = _key(BOOL, False)
    report: bool = _key(BOOL, True)
    progress: bool = _key(BOOL, True)
    results_dir: str = _key("a folder (relative: from the repository root)", "results")
    records_dir: str = _key("a folder (relative: from the repository root)", MISSING)
    compilation_cache: str | None = _key(CACHE, "auto")

    def __post_init__(self):
        _at_least(self, 1, "n_maps", "batch_size")
        _at_least(self, 0, "seed")
        if not 2.0 <= self.sky_mag <= 12.0:
            raise bad("sky_mag", self.sky_mag, "a V magnitude in [2, 12]")
        for key in ("depths", "limits"):
            if getattr(self, key) is not None:
                setattr(self, key, _mags(key, getattr(self, key), MAGS))


@dataclass
@_keyword_field("lambda", int | str, "N", "an integer >= 1 or N (every star)")
class SweepConfig(RunConfig):
    """``conf/config.yaml``: one identifier over (sigma, phi) cells, or the camera's (depth, limit) ones."""

    fov: float = _key("a number of degrees > 0 (the paper uses 12 and 16)", 12.0)
    mode: Mode = _key("faithful | improved", Mode.faithful)
    protocol: Protocol = _key(" | ".join(grid.PROTOCOLS), Protocol.paper)
    sigma: Any = _key("an integer >= 0 or a non-empty list of them, e.g. [0,1,2]", factory=lambda: [0, 1, 2])
    phi: Any = _key("an integer >= 0 or a non-empty list of them, e.g. [0,1,2]", factory=lambda: [0, 1, 2])
    cells: CellShape = _key("product | axes (axes: only sigma=0 or phi=0)", CellShape.product)
    n_max: int | None = _key("null (automatic) or an integer >= 1", None)
    catalog: CatalogConfig = field(default_factory=CatalogConfig)
    algorithm: AlgorithmConfig = field(default_factory=AlgorithmConfig)
    records_dir: str = _key("a folder (relative: from the repository root)", "${results_dir}/records/sweep")

    def __post_init__(self):
        super().__post_init__()
        if not (_number(self.fov) and self.fov > 0):
            raise bad("fov", self.fov, allowed_text(SweepConfig, "fov"))
        self.sigma = _ints("sigma", self.sigma, allowed_text(SweepConfig, "sigma"))
        self.phi = _ints("phi", self.phi, allowed_text(SweepConfig, "phi"))
        if self.n_max is not None and self.n_max < 1:
            raise bad("n_max", self.n_max, allowed_text(SweepConfig, "n_max"))


@dataclass
class CompareConfig(RunConfig):
    """``conf/compare.yaml``: several identifiers on the same maps."""

    algorithms: Any = _key(", ".join(COMPARE_ALGORITHMS), factory=lambda: list(COMPARE_ALGORITHMS))
    protocols: Any = _key(" | ".join(grid.PROTOCOLS), factory=lambda: ["paper", "sensor"])
    fovs: Any = _key("degrees in (0, 90)", factory=lambda: [12, 16])
    cells: Any = _key("[sigma, phi] pairs", factory=lambda: [[0, 0]])
    n_maps: int = _key("an integer >= 1", 200)
    n_maps_for: dict[str, int] = _key("identifier: maps (an integer >= 1)", factory=dict)
    latency_repeats: int = _key("an integer >= 0", 5)
    peer_orders: Any = _key(" | ".join(PEER_ORDERS), factory=lambda: list(PEER_ORDERS))
    catalog: str = _key("contest2019 | hipparcos", "contest2019")
    report_only: bool = _key(BOOL, False)
    records_dir: str = _key("a folder (relative: from the repository root)", "${results_dir}/records/compare")

    def __post_init__(self):
        super().__post_init__()
        self.algorithms = _entries("algorithms", self.algorithms, COMPARE_ALGORITHMS, ", ")
        self.protocols = _entries("protocols", self.protocols, grid.PROTOCOLS, " | ")
        self.peer_orders = _entries("peer_orders", self.peer_orders, PEER_ORDERS, " | ")
        fovs = _as_list(self.fovs)
        for f in fovs:
            if not (_number(f) and 0 < f < 90):
                raise ConfigError(f"invalid fovs entry {f!r}: allowed values are degrees in (0, 90)")
        self.fovs = tuple(float(f) for f in dict.fromkeys(fovs))
        cells = []
        for c in _as_list(self.cells):
            if not (isinstance(c, list | tuple) and len(c) == 2 and all(_int(x) and x >= 0 for x in c)):
                raise ConfigError(f"invalid cells entry {c!r}: allowed values are [sigma, phi] pairs of "
                                  "integers >= 0")
            cells.append((int(c[0]), int(c[1])))
        self.cells = tuple(dict.fromkeys(cells))
        for k, v in self.n_maps_for.items():
            if k not in COMPARE_ALGORITHMS:
                raise ConfigError(f"invalid n_maps_for key {k!r}: allowed keys are "
                                  f"{', '.join(COMPARE_ALGORITHMS)}")
            if v < 1:
                raise bad(f"n_maps_for.{k}", v, "an integer >= 1")
        _at_least(self, 0, "latency_repeats")
        if self.catalog not in group_options("catalog"):
            raise bad("catalog", self.catalog, ", ".join(group_options("catalog")))


def _entries(key, value, allowed, sep) -> tuple[str, ...]:
    vals = _as_list(value)
    for v in vals:
        if v not in allowed:
            raise ConfigError(f"invalid {key} entry {v!r}: allowed values are {sep.join(allowed)}")
    return tuple(dict.fromkeys(vals))


SCHEMAS = {"config": SweepConfig, "compare": CompareConfig}
ConfigStore.instance().store(name="sweep_schema", node=SweepConfig)
ConfigStore.instance().store(name="compare_schema", node=CompareConfig)


# ----------------------------------------------------------------------------------------------
# config -> Run

def _path(p) -> Path:
    p = Path(str(p)).expanduser()
    return p if p.is_absolute() else ROOT / p


def _cache(value) -> str | None:
    try:
        return compile_cache.resolve(value)
    except ValueError as exc:
        raise ConfigError(f"invalid {exc}") from exc


def _camera(c: RunConfig, protocols) -> dict:
    """The camera protocol's keys of a run (``{}`` without it); a camera that cannot exist is one line."""
    if "camera" not in protocols:
        return {}
    for key in ("depths", "limits"):
        if getattr(c, key) is None:
            raise bad(key, None, f"{MAGS}, for the camera protocol (the sweep's grid=depth)")
    if not c.camera:
        raise bad("camera", None, " | ".join(group_options("camera")))
    try:
        from experiments import camera_cells

        camera_cells.camera_model(c.camera)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return dict(camera=dict(c.camera), depths=c.depths, limits=c.limits, sky_mag=float(c.sky_mag))


def _common(c: RunConfig) -> dict:
    return dict(n_maps=int(c.n_maps), batch_size=int(c.batch_size), seed=int(c.seed), force=bool(c.force),
                report=bool(c.report), progress=bool(c.progress), results_dir=_path(c.results_dir),
                records_dir=_path(c.records_dir), compilation_cache=_cache(c.compilation_cache))


def lambda_value(value) -> int | None:
    """``lambda`` as MVDT-SI takes it: ``None`` for N (every star), else an int >= 1."""
    if isinstance(value, str) and value.strip().upper() == "N":
        return None
    if isinstance(value, str) and value.strip().isdigit():
        value = int(value)
    if not _int(value) or value < 1:
        raise bad("lambda", value, allowed_text(SweepConfig, "lambda"))
    return int(value)


def _check_mvdt_options(job: Job) -> None:
    """Build the job's identifier and check its database option: a bad value is one line now, not
    after the maps are simulated."""
    if "skip_ranks" in job.options:
        from mvdt_jax.database import skip_patterns

        try:
            skip_patterns(job.options["skip_ranks"])
        except ValueError:
            raise bad("algorithm.options.skip_ranks", job.options["skip_ranks"], "an integer in 4..8 "
                      "(the neighbour ranks of the database's one-missing-neighbour views)") from None
    try:
        job.identifier()
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"invalid algorithm.options={job.options!r}: {exc}") from None


def sweep_run(c: SweepConfig) -> Run:
    """The :class:`~experiments.grid.Run` of a sweep config: one job."""
    lam = lambda_value(getattr(c, "lambda"))
    mode, protocol, alg = c.mode.name, c.protocol.name, c.algorithm
    if alg.id == "svst":
        if lam != 1:
            raise ConfigError(f"invalid lambda={'N' if lam is None else lam!r} for algorithm=svst: allowed "
                              "value is 1 (SVST-SI uses one reference star)")
        if mode != "faithful":
            raise ConfigError(f"invalid mode={mode!r} for algorithm=svst: allowed value is faithful "
                              "(SVST-SI is a fixed baseline)")
    job = Job(id="svst_si" if alg.id == "svst" else f"mvdt_{mode}", name=str(alg.name), n_maps=int(c.n_maps),
              lam=lam, options=dict(alg.options))
    _check_mvdt_options(job)
    if protocol == "camera":
        if c.sigma != (0,) or c.phi != (0,):
            raise ConfigError("invalid sigma/phi for protocol=camera: allowed value is 0 (the camera model "
                              "makes its own false and missing stars; use grid=depth)")
        if c.catalog.name != grid.CAMERA_CATALOG:
            raise ConfigError(f"invalid catalog={c.catalog.name!r} for protocol=camera: allowed value is "
                              "hipparcos (a guide catalog of each depth)")
    return Run(experiment="sweep", jobs=(job,), protocols=(protocol,), fovs=(float(c.fov),),
               cells=grid.grid_cells(c.sigma, c.phi, c.cells.name), catalog=c.catalog.name,
               catalog_options=c.catalog.options, n_max=c.n_max, **_camera(c, (protocol,)), **_common(c))


def compare_run(c: CompareConfig) -> Run:
    """The :class:`~experiments.grid.Run` of a comparison config: a job per identifier (a peer: per
    order), each on the first ``n_maps_for`` maps of a cell if given."""
    jobs = []
    for a in c.algorithms:
        ident = mj.IDENTIFIERS[a]
        n = min(int(c.n_maps), int(c.n_maps_for.get(a, c.n_maps)))
        orders = c.peer_orders if ident.family == "peer" else (None,)
        jobs += [Job(id=a, name=ident.name, n_maps=n, order=o) for o in orders]
    return Run(experiment="compare", jobs=tuple(jobs), protocols=c.protocols, fovs=c.fovs, cells=c.cells,
               catalog=c.catalog, latency_repeats=int(c.latency_repeats), **_camera(c, c.protocols),
               **_common(c))


RUNS = {"config": sweep_run, "compare": compare_run}


def to_run(config_name: str, cfg) -> Run:
    """The :class:`~experiments.grid.Run` of a composed config (``config_name``: ``config`` or
    ``compare``); raises :class:`~experiments.grid.ConfigError` (one line) on the first bad value."""
    try:
        obj = OmegaConf.to_object(cfg)
    except ConfigError:
        raise
    except Exception as exc:  # noqa: BLE001 - an OmegaConf error: its key and message, one line
        raise ConfigError(_one_line(exc, SCHEMAS[config_name])) from None
    return RUNS[config_name](obj)


# ----------------------------------------------------------------------------------------------
# the command line

def _one_line(exc: BaseException, schema, overrides=()) -> str:
    """A Hydra or OmegaConf composition error as one line naming the key and its allowed values."""
    from hydra.errors import MissingConfigException

    if isinstance(exc, MissingConfigException) and exc.missing_cfg_file and "/" in exc.missing_cfg_file:
        group, _, option = exc.missing_cfg_file.rpartition("/")
        options = exc.options or group_options(group)
        return f"invalid {group}={option!r}: allowed values are {', '.join(options)}"
    from omegaconf.errors import ConfigAttributeError, ConfigKeyError

    cause, key, unknown = exc, None, False
    while cause is not None and key is None:
        key = getattr(cause, "full_key", None) or None
        unknown = isinstance(cause, ConfigKeyError | ConfigAttributeError)
        cause = cause.__cause__ or cause.__context__
    if key and unknown:
        head, _, last = str(key).rpartition(".")
        node = schema
        for part in head.split(".") if head else ():
            node = typing.get_type_hints(node).get(part)
        keys = [f.name for f in dataclasses.fields(node)] if dataclasses.is_dataclass(node) else []
        return f"invalid key {key!r}: allowed keys are {', '.join(keys) or 'those of docs/EXPERIMENTS.md'}"
    if key:
        key = str(key)
        value = next((o.value() for o in overrides if o.key_or_group.lstrip("+~") == key), None)
        shown = f"={_plain(value)!r}" if value is not None else ""
        return f"invalid {key}{shown}: allowed values are {allowed_text(schema, key)}"
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return f"invalid configuration: {first}"


# flags of Hydra's command line that take a value
_VALUE_FLAGS = {"-c", "--cfg", "-p", "--package"}
# a command naming another config, or asking for help, is not checked here
_NOT_CHECKED = {"-cn", "--config-name", "-cp", "--config-path", "-cd", "--config-dir", "-h", "--help",
                "--hydra-help", "-i", "--info", "-sc", "--shell-completion"}
MAX_COMBINATIONS = 16


def _overrides(argv) -> list[str] | None:
    args, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        if a.split("=")[0] in _NOT_CHECKED:
            return None
        if a in _VALUE_FLAGS:
            skip = True
            continue
        if a.startswith("-") or "=" not in a:
            continue
        key = a.split("=", 1)[0].lstrip("+~")
        if key.startswith("hydra") or "${hydra" in a:  # Hydra's own keys (a job checks its config)
            continue
        args.append(a)
    return args


def combinations(args: list[str]):
    """The override lists of every job a (multi)run makes of ``args`` (a sweep ``key=a,b`` expands;
    above :data:`MAX_COMBINATIONS` each sweep varies alone)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser = OverridesParser.create()
    parsed = []
    for a in args:
        try:
            parsed += parser.parse_overrides([a])
        except Exception as exc:  # noqa: BLE001 - a grammar error, Hydra's message
            raise ConfigError(f"invalid override {a!r}: {str(exc).strip().splitlines()[0]}") from None
    fixed, sweeps = [], []
    for o in parsed:
        if o.is_sweep_override():
            if o.is_interval_sweep():
                continue  # an optimiser's interval: nothing to compose
            key = o.get_key_element()
            sweeps.append([f"{key}={v}" for v in o.sweep_string_iterator()])
        else:
            fixed.append(o.input_line)
    if math.prod(len(s) for s in sweeps) <= MAX_COMBINATIONS:
        for combo in itertools.product(*sweeps):
            yield fixed + list(combo)
        return
    for i, s in enumerate(sweeps):
        for v in s:
            yield fixed + [o[0] for o in sweeps[:i]] + [v] + [o[0] for o in sweeps[i + 1:]]


def compose(config_name: str, overrides=(), *more):
    """The composed config of ``config_name`` with ``overrides`` (Hydra's Compose API); with ``more``
    override lists, the list of their configs (one initialisation)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR), job_name="check"):
        if not more:
            return hydra_compose(config_name, overrides=list(overrides))
        return [hydra_compose(config_name, overrides=list(o)) for o in (overrides, *more)]


def check_overrides(config_name: str, argv) -> list[Run]:
    """Compose ``argv``'s overrides as every job of the (multi)run would and check each; raises
    :class:`~experiments.grid.ConfigError` (one line) on the first bad value. Returns the runs."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    args = _overrides(argv)
    if args is None:
        return []
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    schema = SCHEMAS[config_name]
    runs = []
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR), job_name="check"):
        for combo in combinations(args):
            try:
                cfg = hydra_compose(config_name, overrides=combo)
            except Exception as exc:  # noqa: BLE001 - Hydra's errors, made one line
                parsed = OverridesParser.create().parse_overrides(combo)
                raise ConfigError(_one_line(exc, schema, parsed)) from None
            runs.append(to_run(config_name, cfg))
    return runs


def run_job(config_name: str, cfg, run_fn=None) -> list[dict]:
    """One Hydra job: the config's run through the grid runner; a :class:`GridError` is one line on
    stderr and exit status 2."""
    try:
        run = to_run(config_name, cfg)
        return (run_fn or grid.run_grid)(run)
    except GridError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)


def main(config_name: str, hydra_main, argv=None) -> None:
    """A command: check ``argv`` (default ``sys.argv[1:]``) in this process, then hand over to Hydra
    (``hydra_main``, the app's ``@hydra.main`` function). A bad value: one line, exit status 2."""
    try:
        check_overrides(config_name, sys.argv[1:] if argv is None else argv)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    hydra_main()
