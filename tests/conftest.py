import os

import jax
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


jax.config.update("jax_numpy_dtype_promotion", "strict")
# XLA's optimisation passes change how fast a program runs, not what it computes; off, the suite's
# kernels compile in about a third less time (most of the suite is compilation). The bench and the
# experiments run optimised, and experiments/ab/labels.py compares labels across versions that way.
jax.config.update("jax_disable_most_optimizations", True)
# in-process CLI calls would switch on JAX's persistent compilation cache for the whole test session
os.environ["MVDT_JAX_CACHE_DIR"] = "0"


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
