"""How a batch of maps is laid out for the kernels: the host-side preparation (:func:`prepare_batch`:
checks, mirror flip, the camera's known parts, padding to whole chunks per device), the arrangement for
size buckets (:func:`sort_into_chunks` / :func:`unsort_chunks`) and the split over devices
(:func:`on_devices`). Shared by :func:`mvdt_jax.identify` and the cascade's stage 1
(:mod:`mvdt_jax.cascade`)."""

from __future__ import annotations

from dataclasses import replace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from .config import MVDTConfig, RunOptions
from .parity import MIRROR_FLIP, mark_mirrored
from .points import as_batch, check_points, pad_batch, trim_batch


class PreparedBatch(NamedTuple):
    """A batch as the kernels take it (:func:`prepare_batch`): ``B`` maps padded to ``P`` rows (a whole
    number of chunks per device), in the kernel's right-handed frame.

    xy ``[P, N, 2]``, valid ``[P, N]``, keys ``[P]`` PRNG keys, cameras ``[P, 3]`` (optical centre x, y,
    expected focal length or 0; input units), flux ``[P, N]`` (host numpy arrays where the input was on the
    host -- the kernel's call transfers them -- device arrays where it was on a device); cfg: the
    configuration (``known_centre`` set when a centre was given); b, n: the input's maps and points;
    single: the input was one map; n_devices: the devices that share the batch axis; mirrored: the
    points were flipped (``parity="mirrored"``)."""

    xy: jax.Array
    valid: jax.Array
    keys: jax.Array
    cameras: jax.Array
    flux: jax.Array
    cfg: MVDTConfig
    b: int
    n: int
    single: bool
    n_devices: int
    mirrored: bool

    def finish(self, res):
        """A kernel's ``[P, ...]`` result back as the input was given: the mirror flip of the centre
        undone, the padding rows dropped, a single map's batch axis removed."""
        if self.mirrored:  # the kernel solved the flipped frame: its centre back in input coordinates
            res = mark_mirrored(res)
        if self.xy.shape[0] != self.b or self.single:
            res = trim_batch(res, self.b, self.single)
        return res


def uses_keys(cfg: MVDTConfig, n: int) -> bool:
    """Whether the kernels draw from the maps' PRNG keys: a random choice of ``lam < n`` references (the
    condition of :func:`mvdt_jax.identify.reference_draws`)."""
    return cfg.reference == "random" and cfg.lam is not None and cfg.lam < n


def prepare_batch(xy, valid, cfg: MVDTConfig, run: RunOptions, *, parity: str = "physical", key=None,
                  check: bool = True, optical_centre=None, focal=None, flux=None) -> PreparedBatch:
    """The host side of :func:`identify` for one parity (``"physical"`` or ``"mirrored"``): the checks,
    the mirror flip, the camera's known parts, the keys and the padding of the batch to a whole number of
    ``run.chunk`` chunks per device (``run`` resolved). An empty input (``B`` or ``N`` 0) comes back
    unpadded, for the caller to answer without a kernel."""
    # host inputs stay on the host (the kernel's call transfers them); device inputs stay on the device
    xy, valid, single = check_points(xy, valid) if check else as_batch(
        xy, valid, np if isinstance(xy, np.ndarray) else jnp)
    mirrored = parity == "mirrored"
    flip = MIRROR_FLIP if mirrored else np.ones(2, np.float32)
    if mirrored:
        xy = xy * flip
    b, n = xy.shape[0], xy.shape[1]
    if optical_centre is not None:
        centres = np.asarray(optical_centre, np.float32)
        if centres.shape not in ((2,), (b, 2)) or not np.all(np.isfinite(centres)):
            raise ValueError(f"optical_centre must be finite with shape [2] or [{b}, 2], got {centres.shape}")
        centres = np.broadcast_to(centres, (b, 2)) * flip
        cfg = replace(cfg, known_centre=True)
    else:
        centres = np.zeros((b, 2), np.float32)
    if focal is None:
        focals = np.zeros((b, 1), np.float32)
    else:
        focals = np.asarray(focal, np.float32).reshape(-1, 1)
        if focals.shape[0] not in (1, b) or not np.all(np.isfinite(focals) & (focals > 0)):
            raise ValueError(f"focal must be a positive finite scalar or [{b}] array, got {focal!r}")
        focals = np.broadcast_to(focals, (b, 1))
    centres = np.concatenate([centres, focals], axis=1)  # [B, 3]: the camera's known parts
    if cfg.reference == "brightest" and flux is None:
        raise ValueError("reference='brightest' needs flux= (the brightness of each point)")
    if n == 0 or b == 0:
        return PreparedBatch(xy, valid, None, centres, None, cfg, b, n, single, 1, mirrored)
    if cfg.reference == "brightest":
        flux = np.asarray(flux, np.float32)
        if flux.size != b * n or not np.all(np.isfinite(flux)):
            raise ValueError(f"flux must be finite with the shape of valid [{b}, {n}], got {flux.shape}")
        flux = flux.reshape(b, n)
    else:
        flux = np.zeros((b, n), np.float32)  # not used: one kernel signature either way
    if not uses_keys(cfg, n):  # no random choice: keys of the kernel's signature, never read
        keys = np.zeros((b, 2), np.uint32)
    else:
        if key is None:
            key = jax.random.PRNGKey(0)
        elif isinstance(key, int | np.integer):
            key = jax.random.PRNGKey(int(key))
        keys = jax.random.split(key, b)
    n_dev = jax.local_device_count() if run.devices is None else int(run.devices)
    if not 1 <= n_dev <= jax.local_device_count():
        raise ValueError(f"devices must be in 1..{jax.local_device_count()}, got {run.devices!r}")
    n_dev = min(n_dev, b)
    # pad the batch with empty maps so that it splits evenly over the devices and, per device, into
    # whole chunks: lax.map compiles a second copy of the kernel for a remainder chunk
    per_dev = -(-b // n_dev)
    if per_dev > run.chunk:
        per_dev = -(-per_dev // run.chunk) * run.chunk
    pad = per_dev * n_dev - b
    host = all(isinstance(a, np.ndarray) for a in (xy, valid, keys))
    if pad:
        if host:  # padded on the host: one transfer below, no device op
            xy = np.concatenate([xy, np.zeros((pad,) + xy.shape[1:], xy.dtype)])
            valid = np.concatenate([valid, np.zeros((pad,) + valid.shape[1:], bool)])
            keys = np.concatenate([keys, np.broadcast_to(keys[:1], (pad,) + keys.shape[1:])])
        else:
            xy, valid, keys = pad_batch(jnp.asarray(xy), jnp.asarray(valid), jnp.asarray(keys), pad)
        centres = np.concatenate([centres, np.zeros((pad, 3), np.float32)])
        flux = np.concatenate([flux, np.zeros((pad, n), np.float32)])
    # host arrays stay numpy: the jitted kernel's call transfers them (in its C++ dispatch; for a single
    # frame a jnp.asarray or device_put per array costs more than the data)
    return PreparedBatch(xy, valid, keys, centres, flux, cfg, b, n, single, n_dev, mirrored)


def valid_first_order(valid):
    """``[B, N] int32``: per row the point indices with the valid points first, each group in index
    order (``argsort(~valid, stable=True)``). Each point's place is counted by a cumulative sum and the
    permutation written by one scatter: XLA's CPU sort with its comparator took 5 times as long for
    ``[1024, 64]`` (docs/CASCADE.md)."""
    b, n = valid.shape
    v = valid.astype(jnp.int32)
    before = jnp.cumsum(v, axis=1) - v  # valid points before this one
    dest = jnp.where(valid, before, jnp.sum(v, axis=1, keepdims=True) + jnp.arange(n) - before)
    idx = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32), (b, n))
    return jnp.zeros((b, n), jnp.int32).at[jnp.arange(b)[:, None], dest].set(idx, unique_indices=True)


def sort_into_chunks(per_point: tuple, per_map, valid, chunk: int):
    """The batch arranged for size buckets: maps sorted by their number of valid points, each map's valid
    points moved to the front (order kept), cut into chunks of ``chunk`` maps.

    ``per_point``: ``[B, N, ...]`` arrays, ``per_map``: a pytree of ``[B, ...]`` arrays, ``valid [B, N]``.
    Returns (the chunked tuple ``per_point + (per_map,)``, each leaf ``[B // chunk, chunk, ...]``; the
    point permutation ``perm [B, N]`` in sorted map order; ``map_order [B]``) for :func:`unsort_chunks`."""
    b = valid.shape[0]
    point_order = valid_first_order(valid)  # [B, N]: valid points first, order kept
    map_order = jnp.argsort(jnp.sum(valid, axis=1), stable=True)  # [B]
    perm = point_order[map_order]
    take = jax.vmap(lambda a, i: a[i])
    args = tuple(take(a[map_order], perm) for a in per_point) + (
        jax.tree_util.tree_map(lambda a: a[map_order], per_map),)
    args = jax.tree_util.tree_map(lambda a: a.reshape((b // chunk, chunk) + a.shape[1:]), args)
    return args, perm, map_order


def unsort_chunks(res, perm, map_order):
    """Chunked :class:`~mvdt_jax.identify.Identification` results ``[B // chunk, chunk, ...]`` of
    :func:`sort_into_chunks`' arrangement back in input order, ``[B, ...]``: the chunk's point p is
    input point perm[p]; map i is input map map_order[i]."""
    b, n = perm.shape
    res = jax.tree_util.tree_map(lambda a: a.reshape((b,) + a.shape[2:]), res)
    labels = jnp.full((b, n), -1, jnp.int32).at[jnp.arange(b)[:, None], perm].set(res.labels)
    resid = jnp.full((b, n), jnp.nan, res.residual_arcsec.dtype).at[jnp.arange(b)[:, None], perm].set(
        res.residual_arcsec)
    ref_in = jnp.take_along_axis(perm, jnp.maximum(res.ref_index, 0)[:, None], axis=1)[:, 0]
    ref_index = jnp.where(res.ref_index >= 0, ref_in, -1)
    res = res._replace(labels=labels, residual_arcsec=resid, ref_index=ref_index.astype(jnp.int32))
    inverse = jnp.argsort(map_order)
    return jax.tree_util.tree_map(lambda a: a[inverse], res)


def on_devices(fn, n_devices: int, db, *batched):
    """``fn(db, *batched)`` with the batch axis of every ``batched`` array split over ``n_devices`` local
    devices (``shard_map``; the database replicated); ``n_devices <= 1`` calls it directly."""
    if n_devices <= 1:
        return fn(db, *batched)
    mesh = Mesh(np.array(jax.devices()[:n_devices]), ("maps",))
    spec = PartitionSpec("maps")
    sharded = jax.shard_map(fn, mesh=mesh, in_specs=(PartitionSpec(),) + (spec,) * len(batched),
                            out_specs=spec, check_vma=False)
    return sharded(db, *batched)
