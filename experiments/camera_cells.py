"""The camera protocol's cells: catalog depth x detection limit (``protocol=camera grid=depth``).

    python experiments/sweep.py -m protocol=camera catalog=hipparcos grid=depth mode=faithful,improved
    python experiments/sweep.py protocol=camera catalog=hipparcos grid=depth camera=esa_tetra3 n_maps=200
    python experiments/compare.py protocols=[camera] algorithms=[gmv,pyramid,tetra3rs]

A cell is a (guide catalog depth, detection limit) pair: the guide database is Hipparcos to V <= depth
(at the camera's FOV), and the frames come from :func:`mvdt_jax.simulate` with ``protocol="camera"``:
the camera preset (``mvdt_jax/data/camera/``) with its 50 % detection magnitude set to the limit, seeing the
Hipparcos sky to ``sky_mag``. Truth: the guide id, or -1 for a false detection and for a real star the
guide catalog does not hold; the records count the two apart (:func:`camera_counts`). The cells run
through the grid runner (:mod:`experiments.grid`) as any other; this module holds what is the camera's.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

import mvdt_jax as mj
from mvdt_jax.camera_sim import split_camera_fields

KIND_GUIDE, KIND_NOT_IN_CATALOG, KIND_FALSE, KIND_BLEND = 1, 2, 3, 4


def camera_cells(depths, limits) -> tuple:
    """The (depth, limit) cells of a grid, depth-major."""
    return tuple((float(d), float(v)) for d in depths for v in limits)


def camera_model(cfg_camera):
    """The simulated instrument of a camera config (a flat mapping of camera and detector fields):
    ``(Camera, Detector, name)``; ``ValueError`` (one line) when it is impossible."""
    try:
        return split_camera_fields(dict(cfg_camera))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"invalid camera: {exc}") from None


def camera_frames(db, base, limit: float, seed: int, n_maps: int, sky):
    """The frames of a limit's cells and the key for the identifier's reference draws: ``n_maps`` frames
    of the instrument ``base`` (``(Camera, Detector, name)``, :func:`camera_model`) with its 50 %
    detection magnitude at ``limit``, labelled with ``db``'s guide ids. The frames depend on the limit
    only, so every depth (and every app) sees the same frames; frame ``b`` is the same for any
    ``n_maps > b``."""
    cam, det, _ = base
    det = dataclasses.replace(det, detect_mag50=limit)
    key = jax.random.fold_in(jax.random.PRNGKey(seed), round(100 * limit))
    key_maps, key_refs = jax.random.split(key)
    try:
        maps = mj.simulate(db, key_maps, n_maps=n_maps, protocol="camera", camera=cam, detector=det, sky=sky,
                           n_max=det.max_detections)
    except ValueError as exc:
        raise ValueError(f"simulate refused limit={limit:g}: {exc}") from None
    return maps, key_refs


def camera_counts(labels, truth, valid, kind) -> dict:
    """Points by kind, the wrong labels each kind got, the guide stars left unlabelled, and the frames
    with no label at all (reported not identified): why a frame is not a map success."""
    lab = labels >= 0
    out = {"n_frames_unidentified": int(np.sum(~np.any(lab & valid, axis=1))),
           "n_unlabelled_guide": int(np.sum(valid & (kind == KIND_GUIDE) & ~lab))}
    for name, k in (("guide", KIND_GUIDE), ("not_in_catalog", KIND_NOT_IN_CATALOG), ("false", KIND_FALSE),
                    ("blend", KIND_BLEND)):
        sel = valid & (kind == k)
        out[f"n_{name}"] = int(sel.sum())
        out[f"n_wrong_{name}"] = int(np.sum(sel & lab & (labels != truth)))
    return out
