"""On-disk cache of guide databases: :func:`load_or_build_database`.

A deep catalog's database takes seconds to build and every process builds it anew; with the cache, a
later process with the same catalog and settings loads the arrays instead.

Where (``cache_dir="auto"``): ``$MVDT_JAX_CACHE_DIR/databases`` when that variable is set (``0`` or
empty: no cache), else ``$XDG_CACHE_HOME/mvdt_jax/databases`` (``~/.cache/mvdt_jax/databases``), the
rule of :mod:`mvdt_jax.compile_cache`, whose XLA folder it sits beside.

An entry is keyed on the catalog (name and a SHA-256 of its ids, unit vectors and magnitudes), the
build settings (``fov_deg``, ``capacity``, ``skip_ranks``), the library version, :data:`FORMAT_VERSION`,
a digest of the source of the modules that compute the database and the NumPy and SciPy versions (the
last two because a build is bit-exact only for the same floating-point code). It is one uncompressed
``.npz`` (the arrays of :meth:`GuideDatabase.to_arrays` and a JSON ``__meta__`` holding the key and the
static fields), written to a temporary file and renamed into place, so that a killed process never
leaves a partial entry. An entry that cannot be read, or that is not the database of its key, is
rebuilt with a warning; a folder that cannot be written costs only the speed-up, with a warning.
Writing an entry removes the entries of the same catalog and settings built by other code versions.
"""

from __future__ import annotations

import contextlib
import functools
import glob
import hashlib
import importlib
import json
import os
import re
import tempfile
import time
import warnings

import numpy as np

from . import compile_cache
from .catalog import Catalog
from .database import GuideDatabase, build_database, skip_patterns

# Bump when the stored layout changes: GuideDatabase's arrays or their meaning, or this file format.
FORMAT_VERSION = 1
BUILD_MODULES = ("database", "features", "geometry")  # the code a database's values depend on
STALE_TEMP_S = 3600.0  # a temporary file this old is a killed writer's, never one still being written


def default_dir() -> str | None:
    """The default cache folder (see the module docstring); ``None`` when turned off."""
    xla = compile_cache.default_dir()  # $MVDT_JAX_CACHE_DIR itself, or <base>/mvdt_jax/xla; None = off
    if xla is None:
        return None
    root = xla if os.environ.get("MVDT_JAX_CACHE_DIR") is not None else os.path.dirname(xla)
    return os.path.join(os.path.expanduser(root), "databases")


def resolve_dir(cache_dir) -> str | None:
    """A ``cache_dir`` setting -> a folder or ``None`` (no cache): ``"auto"`` (or ``True``) is
    :func:`default_dir`; ``None``, ``False`` and ``"off"``-like strings are off; any other string or
    path is a folder (``~`` expanded)."""
    if isinstance(cache_dir, os.PathLike):
        cache_dir = os.fspath(cache_dir)
    if cache_dir is True or (isinstance(cache_dir, str) and cache_dir.strip().lower() == "auto"):
        return default_dir()
    if cache_dir is None or cache_dir is False or isinstance(cache_dir, str):
        return compile_cache.resolve(cache_dir)
    raise ValueError(f"cache_dir={cache_dir!r}: allowed values are 'auto', a folder, or None (off)")


def catalog_digest(cat: Catalog) -> str:
    """SHA-256 (hex) of a catalog's content: its ids, unit vectors and magnitudes (shapes and bytes
    as int64 / float64 little-endian, so that equal catalogs hash equal whatever their dtypes)."""
    h = hashlib.sha256()
    for a, dtype in ((cat.ids, "<i8"), (cat.unit_vectors, "<f8"), (cat.magnitudes, "<f8")):
        a = np.ascontiguousarray(a, dtype=dtype)
        h.update(repr(a.shape).encode())
        h.update(a.data)
    return h.hexdigest()


@functools.lru_cache(maxsize=1)
def _code_digest() -> str:
    """SHA-256 (hex) of the source files of :data:`BUILD_MODULES`: a change to how a database is
    computed retires the entries built before it even when the library version stays the same."""
    h = hashlib.sha256()
    for name in BUILD_MODULES:
        module = importlib.import_module(f"{__package__}.{name}")
        try:
            with open(module.__file__, "rb") as f:
                h.update(f.read())
        except (OSError, TypeError):  # no source file (a frozen install): the version must do
            h.update(name.encode())
    return h.hexdigest()


def cache_key(cat: Catalog, fov_deg: float, *, capacity: int | None = None, skip_ranks: int = 4) -> dict:
    """The key of the entry for these arguments of :func:`mvdt_jax.build_database` (a JSON-able dict:
    the ``config`` part names the catalog and settings, the ``code`` part the software)."""
    import scipy

    from . import __version__

    skip_patterns(skip_ranks)  # a bad value raises here as it would in the build
    return {
        "config": {
            "catalog": cat.name, "catalog_sha256": catalog_digest(cat), "n_stars": len(cat),
            "fov_deg": float(fov_deg), "capacity": None if capacity is None else int(capacity),
            "skip_ranks": int(skip_ranks),
        },
        "code": {
            "format": FORMAT_VERSION, "mvdt_jax": __version__, "source_sha256": _code_digest(),
            "numpy": np.__version__, "scipy": scipy.__version__,
        },
    }


def _digest(part: dict) -> str:
    return hashlib.sha256(json.dumps(part, sort_keys=True).encode()).hexdigest()[:16]


def _prefix(key: dict) -> str:
    """File-name prefix shared by every code version of one catalog and settings."""
    cfg = key["config"]
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", cfg["catalog"])[:40] or "catalog"
    return f"{name}-{cfg['n_stars']}-fov{cfg['fov_deg']!r}-{_digest(cfg)}"


def entry_path(cat: Catalog, fov_deg: float, *, capacity: int | None = None, skip_ranks: int = 4,
               cache_dir="auto") -> str | None:
    """Where :func:`load_or_build_database` keeps this database (``None`` when the cache is off)."""
    folder = resolve_dir(cache_dir)
    if folder is None:
        return None
    key = cache_key(cat, fov_deg, capacity=capacity, skip_ranks=skip_ranks)
    return os.path.join(folder, f"{_prefix(key)}-{_digest(key['code'])}.npz")


def load_or_build_database(cat: Catalog, fov_deg: float, *, capacity: int | None = None,
                           skip_ranks: int = 4, cache_dir="auto", refresh: bool = False) -> GuideDatabase:
    """:func:`mvdt_jax.build_database` ``(cat, fov_deg, capacity, skip_ranks)``, kept on disk.

    ``cache_dir``: ``"auto"`` (the default folder, see the module docstring), a folder, or ``None``
    (build, write nothing). ``refresh``: build and overwrite the entry even when one exists. The
    result equals a fresh build array for array. Problems with the cache never fail the call: an
    unreadable entry is rebuilt and an unwritable folder skipped, each with a one-line warning.
    """
    folder = resolve_dir(cache_dir)
    if folder is None:
        return build_database(cat, fov_deg, capacity=capacity, skip_ranks=skip_ranks)
    key = cache_key(cat, fov_deg, capacity=capacity, skip_ranks=skip_ranks)
    prefix = _prefix(key)
    path = os.path.join(folder, f"{prefix}-{_digest(key['code'])}.npz")
    if not refresh and os.path.exists(path):
        try:
            return _read(path, key)
        except Exception as exc:  # any entry that does not load is rebuilt, whatever the reason
            warnings.warn(f"guide database cache entry {path} is unreadable ({_one_line(exc)}); "
                          "rebuilding it", stacklevel=2)
    db = build_database(cat, fov_deg, capacity=capacity, skip_ranks=skip_ranks)
    try:
        os.makedirs(folder, exist_ok=True)
        _write(path, db, key)
    except Exception as exc:  # an entry that cannot be written costs only the speed-up
        warnings.warn(f"guide database not cached ({folder}: {_one_line(exc)}); set MVDT_JAX_CACHE_DIR "
                      "to a writable folder, or 0 to turn the cache off", stacklevel=2)
        return db
    _tidy(folder, prefix, path)
    return db


def _read(path: str, key: dict) -> GuideDatabase:
    with open(path, "rb") as f, np.load(f, allow_pickle=False) as z:  # our handle: closed on any error
        meta = json.loads(str(z["__meta__"][()]))
        if meta.get("key") != key:
            raise ValueError("the entry holds another key")
        arrays = {n: z[n] for n in z.files if n != "__meta__"}
    return GuideDatabase.from_arrays(arrays, meta["static"])


def _write(path: str, db: GuideDatabase, key: dict) -> None:
    """Write the entry to a temporary file beside ``path`` and rename it into place (atomic)."""
    arrays, static = db.to_arrays()
    meta = np.array(json.dumps({"key": key, "static": static}, sort_keys=True))
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), prefix=".tmp-", suffix=".npz")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, __meta__=meta, **arrays)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _tidy(folder: str, prefix: str, keep: str) -> None:
    """Best effort: remove the entries of the same catalog and settings from other code versions, and
    temporary files that killed writers left."""
    now = time.time()
    stale = [p for p in glob.glob(os.path.join(glob.escape(folder), glob.escape(prefix) + "-*.npz"))
             if p != keep]
    for p in glob.glob(os.path.join(glob.escape(folder), ".tmp-*.npz")):
        with contextlib.suppress(OSError):
            if now - os.path.getmtime(p) > STALE_TEMP_S:
                stale.append(p)
    for p in stale:
        with contextlib.suppress(OSError):
            os.unlink(p)


def _one_line(exc: BaseException) -> str:
    return " ".join(f"{type(exc).__name__}: {exc}".split())
