"""MVDT-SI over a batch of maps: the host-side preparation (:func:`prepare_batch`: checks, mirror flip,
the camera's known parts, padding to whole chunks per device), the arrangement for size buckets
(:func:`sort_into_chunks` / :func:`unsort_chunks`), the split over devices (:func:`on_devices`) and the
batched kernel (:func:`identify_batch`: :func:`mvdt_jax.mvdt.identify_one` under ``vmap`` inside
``lax.map`` chunks, compiled once per ``(B, N)`` and configuration; with size buckets each chunk runs
the copy compiled for the smallest padding that holds its maps' valid points). Shared by the MVDT-SI
identifier (:class:`mvdt_jax.MVDT`) and the cascade's stage 1 (:mod:`mvdt_jax.cascade`)."""

from __future__ import annotations

import math
from dataclasses import replace
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from .config import MVDTConfig, RunOptions
from .mvdt import finish, hypotheses, identify_one, reference_draws, uses_keys
from .parity import MIRROR_FLIP, choose_parity, mark_mirrored
from .points import as_batch, check_points, pad_batch, trim_batch

BUCKET_MIN_CHUNKS = 2  # size buckets are used when a device's batch has this many chunks per bucket,
BUCKET_MIN_MAPS = 128  # or this many maps and a chunk per bucket (improved mode's 64-map chunks: the
# sweep's 250-map batches on 2 devices; the chunk rule alone bucketed them only from 512 maps)

SUB_CHUNK_FROM = 32  # size buckets above this padding run their hypotheses in sub-chunks
SUB_CHUNK_AREA = 4 * 64 * 64  # of this many maps * padding^2 (hypothesis_sub_chunk)

_trace_count = 0  # traces of identify_batch (tests: a same-shape batch must not recompile)


def trace_count() -> int:
    """How many times the batched identification kernel has been traced (compiled) so far."""
    return _trace_count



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
    """Chunked :class:`~mvdt_jax.Solution` results ``[B // chunk, chunk, ...]`` of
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


def size_buckets(n: int, buckets: int) -> tuple:
    """The point capacities (ascending, the last is ``n``) a batch of ``n``-point maps is cut into:
    ``n`` halved ``buckets - 1`` times, each rounded up to a multiple of 8 (duplicates dropped), e.g.
    ``size_buckets(56, 3) == (16, 32, 56)``. The cost of a map grows about as the square of its
    capacity, and a compiled kernel per bucket adds about its compile time to the first call."""
    sizes = {n}
    for j in range(1, buckets):
        sizes.add(min(n, max(8, 8 * -(-(n >> j) // 8))))
    return tuple(sorted(sizes))


def hypothesis_sub_chunk(s: int, chunk: int) -> int:
    """Maps vectorised at once by the hypothesis kernel of a size bucket at padding ``s``: ``chunk`` up
    to ``SUB_CHUNK_FROM`` points, then the largest power of two <= ``SUB_CHUNK_AREA / s**2`` that divides
    ``chunk`` (at least 1). The kernel's intermediates grow as ``s**2`` per map (``2s`` hypotheses, each
    verified against ``s`` points); once they outgrow the cache, fewer maps at once run faster. The
    area was chosen by interleaved A/B timings (experiments/ab/timing.py; docs/ALGORITHM.md §11); labels
    are identical (experiments/ab/labels.py).
    """
    if s <= SUB_CHUNK_FROM:
        return chunk
    m = max(1, SUB_CHUNK_AREA // (s * s))
    return math.gcd(chunk, 1 << (m.bit_length() - 1))  # a divisor of chunk


def map_chunks(db, xy, valid, keys, centres, cfg: MVDTConfig, run: RunOptions, flux=None):
    """Identify ``[B, N]`` maps in chunks of ``run.chunk`` (``B`` a multiple of it, or below it);
    ``flux [B, N]`` (brightness, larger = brighter) ranks the references of ``reference="brightest"``.

    Every cost of a map grows with its padded size ``N`` (``N`` references, each verified against
    ``N`` points), so the maps are sorted by their number of valid points, each map's valid points are
    moved to the front (order kept), and each chunk runs the kernel compiled for the smallest of
    :func:`size_buckets` that holds all its valid points (``lax.switch``: one branch runs) to find
    its winning hypothesis (a large bucket's chunk in sub-chunks: :func:`hypothesis_sub_chunk`); the
    camera fit that follows runs at the full padding. Every step
    masks invalid points and breaks ties by index, so the labels equal the unbucketed ones (the camera
    fit's float32 sums can round differently over a shorter padding, which moves an ill-conditioned
    fit and, in improved mode, rarely a label); points and maps are put back in input order at the
    end. Batches with fewer than ``BUCKET_MIN_CHUNKS * buckets`` chunks per device use one kernel,
    unless they hold ``BUCKET_MIN_MAPS`` maps and at least ``buckets`` chunks."""
    b, n = xy.shape[:2]
    chunk = min(run.chunk, b)
    one = partial(identify_one, db=db, cfg=cfg)
    hyp_one = partial(hypotheses, db=db, cfg=cfg)
    finish_v = jax.vmap(partial(finish, db=db, cfg=cfg))
    draws = reference_draws(xy, valid, keys, flux, cfg)
    # each bucket's kernel costs a compile; it pays only with several chunks per bucket to run
    n_chunks = b // chunk
    use = n_chunks >= BUCKET_MIN_CHUNKS * run.buckets or (b >= BUCKET_MIN_MAPS and n_chunks >= run.buckets)
    sizes = size_buckets(n, run.buckets) if use else (n,)
    if len(sizes) == 1:
        # every point a reference: 2 N hypotheses per map, the intermediates that outgrow the cache
        sub = hypothesis_sub_chunk(n, chunk) if cfg.lam is None or cfg.lam >= n else chunk
        if sub >= chunk:
            return jax.lax.map(lambda a: one(*a), (xy, valid, draws, centres), batch_size=chunk)
        # a large padding: the hypotheses in sub-chunks (their intermediates in cache), as a large size
        # bucket runs them (a small batch of big maps, e.g. the cascade's stage 2; docs/ALGORITHM.md §11)
        def big_chunk(a):  # [chunk, ...] maps
            hyp = jax.lax.map(lambda t: hyp_one(*t), a[:3], batch_size=sub)
            return finish_v(a[0], a[1], a[3], hyp)
        chunks = jax.tree_util.tree_map(lambda a: a.reshape((b // chunk, chunk) + a.shape[1:]),
                                        (xy, valid, draws, centres))
        res = jax.lax.map(big_chunk, chunks)
        return jax.tree_util.tree_map(lambda a: a.reshape((b,) + a.shape[2:]), res)
    args, perm, map_order = sort_into_chunks((xy, valid, draws), centres, valid, chunk)
    size_arr = jnp.array(sizes)
    hyp_fn = jax.vmap(hyp_one)

    def branch(s):  # the hypotheses at padding s; their labels padded back to n
        sub = hypothesis_sub_chunk(s, chunk)

        def run(a):
            pts = (a[0][:, :s], a[1][:, :s], a[2][:, :s])
            hyp = hyp_fn(*pts) if sub >= chunk else jax.lax.map(lambda t: hyp_one(*t), pts, batch_size=sub)
            return {**hyp, "labels": jnp.pad(hyp["labels"], ((0, 0), (0, n - s)), constant_values=-1)}
        return run

    def one_chunk(a):
        need = jnp.max(jnp.sum(a[1], axis=1))
        hyp = jax.lax.switch(jnp.searchsorted(size_arr, need), [branch(s) for s in sizes], a)
        # the camera fit once, at the full padding: it is the largest kernel to compile, and a copy per
        # bucket ran faster but added its compile time to every bucket (docs/ALGORITHM.md §11)
        return finish_v(a[0], a[1], a[3], hyp)

    return unsort_chunks(jax.lax.map(one_chunk, args), perm, map_order)


@partial(jax.jit, static_argnames=("cfg", "run", "n_devices"))
def identify_batch(db, xy, valid, keys, centres, flux, cfg: MVDTConfig, run: RunOptions, n_devices: int = 1):
    global _trace_count
    _trace_count += 1

    def per_device(db, xy, valid, keys, centres, flux):
        return map_chunks(db, xy, valid, keys, centres, cfg, run, flux)

    return on_devices(per_device, n_devices, db, xy, valid, keys, centres, flux)


def identify_maps(db, xy, valid, cfg: MVDTConfig, run: RunOptions, *, parity: str = "physical", key=None,
                  check: bool = True, optical_centre=None, focal=None, flux=None):
    """MVDT-SI with configuration ``cfg`` on a batch (``xy [B, N, 2]`` or one map ``[N, 2]``), ``run``
    resolved: the host preparation (:func:`prepare_batch`), :func:`identify_batch`, and the result as
    the input was given. ``parity="auto"`` runs both parities and keeps, per map, what
    :func:`~mvdt_jax.parity.choose_parity` keeps; an empty batch (``B`` or ``N`` 0) gets the empty
    result of one padded map's structure."""
    if parity == "auto":
        both = [identify_maps(db, xy, valid, cfg, run, parity=p, key=key, check=check,
                              optical_centre=optical_centre, focal=focal, flux=flux)
                for p in ("physical", "mirrored")]
        return choose_parity(*both)
    prep = prepare_batch(xy, valid, cfg, run, parity=parity, key=key, check=check,
                         optical_centre=optical_centre, focal=focal, flux=flux)
    cfg, b, n = prep.cfg, prep.b, prep.n
    if n == 0 or b == 0:  # nothing to identify: run one empty padded map for the output structure
        res = identify_maps(db, np.zeros((1, 1, 2), np.float32), np.zeros((1, 1), bool), cfg,
                            replace(run, devices=1), parity=parity, check=False,
                            flux=np.zeros((1, 1), np.float32),
                            optical_centre=np.zeros(2, np.float32) if cfg.known_centre else None)
        res = jax.tree_util.tree_map(lambda a: jnp.repeat(a, b, axis=0), res)
        res = res._replace(labels=res.labels[:, :n], residual_arcsec=res.residual_arcsec[:, :n])
        return jax.tree_util.tree_map(lambda a: a[0], res) if prep.single else res
    res = identify_batch(db, prep.xy, prep.valid, prep.keys, prep.cameras, prep.flux, cfg,
                         replace(run, devices=None), n_devices=prep.n_devices)
    return prep.finish(res)
