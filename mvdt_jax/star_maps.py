"""Simulated star maps (:class:`StarMaps`), shared by the simulators (:mod:`mvdt_jax.simulate`,
:mod:`mvdt_jax.camera_sim`), and the host-side checks of their arguments."""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

from .camera import Camera


class StarMaps(NamedTuple):
    """A batch of simulated maps.

    xy ``[B, N, 2] float32``: centroids (paper: tangent units x scale; sensor and camera: pixels from the
    frame's top-left corner, x right, y down); valid ``[B, N] bool``; truth ``[B, N] int32``: catalog id,
    ``-1`` false star (also on padding);
    camera: the :class:`~mvdt_jax.Camera` the maps were taken with, as far as the protocol defines one:
    the paper protocol's per-map scale as ``focal_px`` (no frame), the sensor and camera protocols' frame
    size, FOV and optical axis ``(W/2, H/2)``; parity ``"physical"`` for every protocol. An experiment
    tells an identifier what it may know of it (:meth:`~mvdt_jax.Camera.told`);
    info: per-map ground truth, ``[B]`` / ``[B, 3]`` arrays (paper: ``centre_id``, ``scale``,
    ``rotation_rad``; sensor: ``boresight``, ``roll_rad``, ``f_px``; camera: those of sensor plus the
    per-point ``kind [B, N] int8`` (0 padding, 1 guide star, 2 real star not in the guide catalog,
    3 false detection, 4 merged blend), ``mag_inst [B, N]``, ``flux [B, N]`` and the per-map counts
    ``n_in_frame``, ``n_detected``, ``n_false``: see :func:`mvdt_jax.camera_sim.simulate_camera`).
    """

    xy: jax.Array
    valid: jax.Array
    truth: jax.Array
    camera: Camera
    info: dict

    @property
    def n_maps(self) -> int:
        return int(self.xy.shape[0])

    @property
    def parity(self) -> str:
        """The maps' parity (their camera's)."""
        return self.camera.parity


def as_key(key):
    """A ``jax.random`` key from a key or an int seed."""
    if isinstance(key, int | np.integer):
        return jax.random.PRNGKey(int(key))
    return key


def check_count(name, value) -> int:
    """``value`` as an int if it is an integer >= 0, else a one-line ``ValueError`` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
    return int(value)
