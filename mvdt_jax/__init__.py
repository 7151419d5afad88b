"""mvdt-jax: a JAX implementation and batch evaluator of MVDT-SI star identification (Sun & Zhou 2020).

    import mvdt_jax as mj
    cat = mj.load_catalog("contest2019")
    db = mj.build_database(cat, fov_deg=12.0)
    maps = mj.simulate(db, key, n_maps=1024, protocol="paper", sigma=2, phi=2)
    res = mj.identify(db, maps.xy, maps.valid, lam=None, mode="faithful", key=key)
    res.labels  # [B, N] catalog ids, -1 = none

One way in for every identifier -- MVDT-SI (``mj.MVDT.faithful(lam)``, ``mj.MVDT.improved()``,
``mj.SVST``), the cascade (``mj.Cascade()``), the baselines (``mj.Baseline("pyramid")``) and the peers
(``mj.Peer("tetra3rs")``): ``mj.solve(identifier, database, xy, valid, camera=mj.Camera(...))`` -> a
:class:`Solution` with labels, a reason code per map and, where the identifier fits one, the camera.
``mj.identify`` is its short form for MVDT-SI.

Camera frames (images or centroid lists): ``mj.extract_centroids(mj.read_image(path))`` finds the stars
of an image; ``mj.Solver(mj.Camera(width_px=W, height_px=H, fov_deg=F)).solve(xy_px)`` identifies frames
and returns attitude and a FITS WCS.
"""

from . import reasons
from .camera import Camera, CameraError
from .catalog import Catalog, load_catalog
from .config import MVDTConfig, RunOptions
from .database import GuideDatabase, build_database
from .database_cache import load_or_build_database
from .frames import Frame, FrameError, FrameSolution, Solver
from .identifiers import (
    IDENTIFIERS,
    MVDT,
    SVST,
    Baseline,
    Cascade,
    Identifier,
    Peer,
    identifier,
    identify,
    solve,
)
from .metrics import Evaluation, evaluate, map_success, star_accuracy, wilson_interval, wrong_id_rate
from .result import Solution
from .simulate import simulate
from .star_maps import StarMaps

__version__ = "0.2.0"

__all__ = [
    "Baseline", "Camera", "CameraError", "Cascade", "Catalog", "Centroids", "Evaluation", "Frame",
    "FrameError", "FrameSolution", "GuideDatabase", "IDENTIFIERS", "Identifier", "ImageError", "MVDT",
    "MVDTConfig", "Peer", "RunOptions", "SVST", "Solution", "Solver", "StarMaps", "build_database",
    "evaluate", "extract_centroids", "identifier", "identify", "load_catalog", "load_or_build_database",
    "map_success", "read_image", "reasons", "simulate", "solve", "star_accuracy", "tan_wcs_header",
    "wilson_interval", "write_centroids_csv", "wrong_id_rate",
]

# image and WCS input/output pull in sep and astropy: imported on first use
_LAZY = {"extract_centroids": "image", "read_image": "image", "Centroids": "image", "ImageError": "image",
         "write_centroids_csv": "image", "tan_wcs_header": "wcs"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'mvdt_jax' has no attribute {name!r}")
