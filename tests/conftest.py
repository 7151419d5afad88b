import os

import jax
import numpy as np
import pytest

import mvdt_jax as mj
from mvdt_jax.catalog import Catalog

jax.config.update("jax_numpy_dtype_promotion", "strict")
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
