"""mvdt-jax: a JAX implementation and batch evaluator of MVDT-SI star identification (Sun & Zhou 2020).

    import mvdt_jax as mj
    cat = mj.load_catalog("contest2019")
    db = mj.build_database(cat, fov_deg=12.0)
    maps = mj.simulate(db, key, n_maps=1024, protocol="paper", sigma=2, phi=2)
    res = mj.identify(db, maps.xy, maps.valid, lam=None, mode="faithful", key=key)
    res.labels  # [B, N] catalog ids, -1 = none

Camera frames (physical parity, SPEC "Parity"): ``mj.extract_centroids(mj.read_image(path))`` finds the
stars of an image; ``mj.Solver(mj.Camera(fov_deg, width_px, height_px), catalog="hipparcos")`` (or
:func:`mvdt_jax.solve.solve_frames`) identifies frames and returns attitude and a FITS WCS.

Every identifier (MVDT-SI, SVST-SI, the baselines, the peers) behind one interface:
``mj.make_solver("pyramid", cat, fov_deg).solve(mj.MapBatch(xy, valid), mj.MapCamera(...))`` -> a
:class:`mvdt_jax.solvers.Solution` with labels and a reason code per map (:mod:`mvdt_jax.solvers`).
"""

from . import reasons, solvers
from .catalog import Catalog, load_catalog
from .config import RunOptions
from .database import GuideDatabase, build_database
from .database_cache import load_or_build_database
from .identify import SVST_SI, Identification, MVDTConfig, identify
from .metrics import Evaluation, evaluate, map_success, star_accuracy, wilson_interval, wrong_id_rate
from .simulate import StarMaps, simulate
from .solve import Camera, Frame, FrameSolution, Solver, solve_frames
from .solvers import SOLVERS, MapBatch, MapCamera, Solution, make_solver

__version__ = "0.1.0"

__all__ = [
    "Camera", "Catalog", "Centroids", "Evaluation", "Frame", "FrameSolution", "GuideDatabase",
    "Identification", "MVDTConfig", "MapBatch", "MapCamera", "RunOptions", "SOLVERS", "SVST_SI",
    "Solution", "Solver", "make_solver", "StarMaps", "build_database", "evaluate",
    "extract_centroids", "identify", "load_catalog", "load_or_build_database", "map_success", "read_image",
    "reasons", "simulate", "solve_frames", "solvers", "star_accuracy", "tan_wcs_header", "wilson_interval",
    "write_centroids_csv", "wrong_id_rate", "ImageError",
]

# image and WCS input/output pull in sep and astropy: imported on first use
_LAZY = {"extract_centroids": "image", "read_image": "image", "Centroids": "image", "ImageError": "image",
         "write_centroids_csv": "image", "tan_wcs_header": "wcs"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'mvdt_jax' has no attribute {name!r}")
