"""JAX's persistent compilation cache for the tools (CLI, sweep, comparison, real maps).

Compiling the identifier takes seconds per shape and every process compiles it anew; with the cache on,
a later run with the same shapes and configuration loads the compiled kernels instead (measured in
docs/CLI.md and docs/EXPERIMENTS.md). The library itself never turns it on: it is process-wide JAX
state, switched on by the programs' entry points.

Where: ``$MVDT_JAX_CACHE_DIR``, else ``$XDG_CACHE_HOME/mvdt_jax/xla`` (``~/.cache/mvdt_jax/xla``);
``MVDT_JAX_CACHE_DIR=0`` (or empty) turns the default off.
"""

from __future__ import annotations

import os
import sys

OFF = ("", "0", "off", "false", "none", "null")


def default_dir() -> str | None:
    """The default cache folder (see the module docstring); ``None`` when turned off."""
    env = os.environ.get("MVDT_JAX_CACHE_DIR")
    if env is not None:
        return None if env.strip().lower() in OFF else env
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "mvdt_jax", "xla")


def resolve(setting) -> str | None:
    """A config value -> a folder or ``None`` (off): ``"auto"`` is :func:`default_dir`; ``None``,
    ``False`` and ``"off"``-like strings are off; any other string is a folder (``~`` expanded)."""
    if setting is None or setting is False:
        return None
    if setting is True:
        return default_dir()
    if not isinstance(setting, str):
        raise ValueError(f"compilation_cache={setting!r}: allowed values are auto, a folder, or null (off)")
    if setting.strip().lower() == "auto":
        return default_dir()
    if setting.strip().lower() in OFF:
        return None
    return os.path.expanduser(setting)


def enable(path: str | None) -> bool:
    """Turn JAX's persistent compilation cache on at ``path`` (every compilation is kept). Returns
    whether it is on; a folder that cannot be made costs only the speed-up and says so in one line on
    stderr."""
    if path is None:
        return False
    try:
        os.makedirs(path, exist_ok=True)
        import jax

        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    except (OSError, AttributeError, ValueError) as exc:
        print(f"warning: compiled kernels will not be kept ({path}: {exc}); set MVDT_JAX_CACHE_DIR "
              "to a writable folder, or 0 to turn this off", file=sys.stderr)
        return False
    return True
