"""Input points of :func:`mvdt_jax.identify` on the host and the batch padding around the kernel.

Shapes: ``xy [B, N, 2]`` (any unit), ``valid [B, N]`` bool; invalid points are zeroed.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np


def check_points(xy, valid=None):
    """Validate and normalise input points on the host.

    Returns ``(xy [B, N, 2] float32, valid [B, N] bool, single_map)``; raises ``ValueError`` for a
    wrong shape, a non-boolean mask, or a non-finite valid point (invalid points are zeroed)."""
    xy = np.asarray(xy)
    if xy.dtype == object or not (np.issubdtype(xy.dtype, np.number)):
        raise ValueError(f"xy must be a numeric array, got dtype {xy.dtype}")
    single = xy.ndim == 2
    if single:
        xy = xy[None]
    if xy.ndim != 3 or xy.shape[-1] != 2:
        raise ValueError(f"xy must have shape [N, 2] or [B, N, 2], got {tuple(np.shape(xy))}")
    if valid is None:
        valid = np.ones(xy.shape[:2], dtype=bool)
    else:
        valid = np.asarray(valid)
        if single and valid.ndim == 1:
            valid = valid[None]
        if valid.shape != xy.shape[:2]:
            raise ValueError(f"valid must have shape {xy.shape[:2]} to match xy, got {valid.shape}")
        if valid.dtype != bool:
            if not np.issubdtype(valid.dtype, np.integer) or not np.isin(valid, (0, 1)).all():
                raise ValueError(f"valid must be a boolean mask, got dtype {valid.dtype}")
            valid = valid.astype(bool)
    xy = xy.astype(np.float32)
    bad = valid & ~np.all(np.isfinite(xy), axis=-1)
    if bad.any():
        b, i = np.argwhere(bad)[0]
        raise ValueError(f"xy holds {int(bad.sum())} non-finite valid point(s), first at map {b}, point {i}")
    xy = np.where(valid[..., None], xy, 0.0).astype(np.float32)
    return xy, valid, single



def as_batch(xy, valid=None, xp=np):
    """``(xy [B, N, 2] float32, valid [B, N] bool, single_map)`` without :func:`check_points`' checks:
    a single map ``[N, 2]`` gains the batch axis, ``valid=None`` means all points. ``xp``: ``numpy``
    (host arrays) or ``jax.numpy`` (device arrays stay on the device)."""
    single = xp.ndim(xy) == 2
    xy = xp.asarray(xy, xp.float32)
    xy = xy[None] if single else xy
    valid = xp.ones(xy.shape[:2], bool) if valid is None else xp.asarray(valid, bool).reshape(xy.shape[:2])
    return xy, valid, single

# padding and trimming as one small compiled program each: done eagerly, each of their 3 + 18 array
# operations would be compiled anew for every new batch size (docs/ALGORITHM.md §11)
@partial(jax.jit, static_argnames=("pad",))
def pad_batch(xy, valid, keys, pad: int):
    """``pad`` empty maps appended: ``xy [B, N, 2]``, ``valid [B, N]``, ``keys [B, ...]`` (the first
    key repeated: empty maps draw nothing)."""
    return (jnp.concatenate([xy, jnp.zeros((pad,) + xy.shape[1:], xy.dtype)]),
            jnp.concatenate([valid, jnp.zeros((pad,) + valid.shape[1:], bool)]),
            jnp.concatenate([keys, jnp.broadcast_to(keys[:1], (pad,) + keys.shape[1:])]))


@partial(jax.jit, static_argnames=("b", "single"))
def trim_batch(res, b: int, single: bool):
    """The first ``b`` maps of every field (the padding dropped); ``single``: the one map's fields."""
    return jax.tree_util.tree_map(lambda a: a[0] if single else a[:b], res)
