import os
import shutil
import tempfile

# The suite is mostly XLA compilation, and XLA's older CPU emitters (LLVM IR) compile its kernels in
# well under half the time its newer fusion emitters (MLIR) take, for the same HLO program (CHANGELOG
# has the measurement). Set before jax starts, in the environment, so the CLI and sweep subprocesses of
# the tests compile the same way.
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false").strip()

import jax  # noqa: E402
import numpy as np
import pytest

import mvdt_jax as mj
from mvdt_jax.catalog import Catalog

MAX_WORKERS = 4  # each worker holds its own JAX and compiled kernels: about 2.5-4.5 GB at its peak


@pytest.hookimpl(tryfirst=True)
def pytest_cmdline_main(config):
    """With pytest-xdist installed (the test extra), run on min(cores, MAX_WORKERS) worker processes,
    a whole test file per worker at a time (--dist loadfile: a file's module fixtures and compiled
    shapes are made once, and each file's tests run in their order, in one process, as without xdist).
    Most of the time is XLA compilation, one core per process. An explicit -n, --dist or --tx wins:
    ``-n 0`` or ``-p no:xdist`` runs everything in this one process (print debugging, a debugger)."""
    if not config.pluginmanager.hasplugin("xdist") or hasattr(config, "workerinput"):
        return
    opt = config.option
    if opt.numprocesses is None and not opt.tx and not opt.usepdb:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        workers = min(cores, MAX_WORKERS)
        if workers >= 2 and not opt.collectonly:
            opt.numprocesses = workers
    if opt.numprocesses and opt.dist == "no":
        opt.dist = "loadfile"


def pytest_unconfigure(config):
    if not hasattr(config, "workerinput") and os.environ.get(_OWNER) == str(os.getpid()):
        shutil.rmtree(os.environ[_CACHE], ignore_errors=True)


jax.config.update("jax_numpy_dtype_promotion", "strict")
# XLA's optimisation passes change how fast a program runs, not what it computes; off, the suite's
# kernels compile in about a third less time (most of the suite is compilation). The bench and the
# experiments run optimised, and experiments/ab/labels.py compares labels across versions that way.
# Set in the environment, so the CLI and sweep subprocesses of the tests compile the same way.
os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "1"
jax.config.update("jax_disable_most_optimizations", True)
# One compilation cache for the run, made empty by its first process (the controller, before its
# workers start: they inherit it) and removed at its end: a kernel one worker or a CLI subprocess has
# compiled, the others load. Never the user's ~/.cache: every run starts from nothing.
_CACHE, _OWNER = "MVDT_JAX_TEST_XLA_CACHE", "MVDT_JAX_TEST_XLA_CACHE_OWNER"
if _CACHE not in os.environ:
    os.environ[_CACHE] = tempfile.mkdtemp(prefix="mvdt-jax-tests-xla-")
    os.environ[_OWNER] = str(os.getpid())
os.environ["MVDT_JAX_CACHE_DIR"] = os.environ[_CACHE]  # in-process CLI calls and subprocesses
jax.config.update("jax_compilation_cache_dir", os.environ[_CACHE])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_kernels():
    """After each test file, the compiled kernels are dropped from memory (the persistent cache above
    still has them): every kernel holds memory mappings, and one worker running most of the suite's
    files passed Linux's 65,530 per process (vm.max_map_count), where XLA fails ("Cannot allocate
    memory") or crashes serialising an executable for the cache."""
    yield
    jax.clear_caches()


@pytest.fixture(scope="session")
def contest():
    return mj.load_catalog("contest2019")


@pytest.fixture(scope="session")
def db12(contest):
    return mj.build_database(contest, fov_deg=12.0)


@pytest.fixture(scope="session")
def small_cat(contest):
    """The contest stars north of +55 deg (about 500 stars): small enough for the NumPy loops."""
    keep = contest.unit_vectors[:, 2] > np.sin(np.deg2rad(55.0))
    return Catalog("north-cap", contest.ids[keep], contest.unit_vectors[keep], contest.magnitudes[keep])


@pytest.fixture(scope="session")
def small_db(small_cat):
    return mj.build_database(small_cat, fov_deg=12.0)
