"""The improved-mode cascade (mvdt_jax/cascade.py): its labels are the full lam=N path's, undecided maps
run the full path, edge cases, and no recompilation on a same-shape second call.

Compile time dominates: every cascade call here uses one batch shape (16 maps) and ``min_bucket=16``,
so stage 2 always runs at the batch shape of the un-cascaded reference call and reuses its kernel. The
shared fixture compiles three kernels (full lam=N, stage 1, certification): 15-30 s on 2 busy cores, so
the tests that use it are marked slow."""

from dataclasses import replace

import jax
import numpy as np
import pytest

import mvdt_jax as mj
from mvdt_jax import reasons
from mvdt_jax.batching import trace_count
from mvdt_jax.cascade import (
    CascadeConfig,
    _stage1_batch,
    certify,
    stage1_sizes,
    stage2_bucket,
)

B, N = 16, 40
CENTRE = (512.0, 512.0)
CC = CascadeConfig(min_bucket=B)
FULL = mj.MVDT.improved()


def _with_stats(res):
    return res, res.detail


def _maps(db, seed):
    """``B`` sensor frames, the last three cut to 0, 1 and 3 valid points (and one left all padding)."""
    m = mj.simulate(db, seed, n_maps=3 * B, protocol="sensor", width_px=1024)
    xy, valid, truth = np.array(m.xy), np.array(m.valid), np.array(m.truth)
    order = np.argsort(~valid, axis=1, kind="stable")  # valid points first, then cut to N points
    xy, valid, truth = (np.take_along_axis(a, order.reshape(order.shape + (1,) * (a.ndim - 2)), axis=1)
                        for a in (xy, valid, truth))
    small = np.nonzero(valid.sum(1) <= N)[0][:B]
    assert small.size == B
    xy, valid, truth = xy[small, :N], valid[small, :N], truth[small, :N]
    for row, keep in ((B - 3, 0), (B - 2, 1), (B - 1, 3)):
        idx = np.nonzero(valid[row])[0]
        valid[row, idx[keep:]] = False
        xy[row, idx[keep:]] = 0.0
    return xy, valid, truth, m.camera


@pytest.fixture(scope="module")
def runs(db12):
    xy, valid, truth, camera = _maps(db12, 31)
    kw = dict(camera=camera.told(focal=False))  # the optical centre, CENTRE
    full = jax.device_get(mj.solve(FULL, db12, xy, valid, **kw))
    res, stats = _with_stats(mj.solve(mj.Cascade(config=CC), db12, xy, valid, **kw))
    return dict(xy=xy, valid=valid, truth=truth, kw=kw, full=full, res=jax.device_get(res), stats=stats)


@pytest.mark.slow
def test_certified_maps_equal_full_path(runs):
    full, res, st = runs["full"], runs["res"], runs["stats"]
    assert st.certified.sum() >= B // 2  # most clean frames are decided by stage 1
    np.testing.assert_array_equal(res.labels[st.certified], full.labels[st.certified])
    for f in ("n_matched", "identified", "reason", "attitude_ok"):
        np.testing.assert_array_equal(getattr(res, f)[st.certified], getattr(full, f)[st.certified])
    # stage 1's camera is the LAPACK-free fit to the same labels (fast_final_fit): the full path's
    # default fit to float32 rounding, not bit for bit (the measured spread: docs/CASCADE.md)
    c = st.certified
    q1, qf = res.quaternion[c], full.quaternion[c]
    q1 = q1 * np.sign(np.sum(q1 * qf, axis=1, keepdims=True))
    np.testing.assert_allclose(q1, qf, atol=1e-6)
    np.testing.assert_allclose(res.focal[c], full.focal[c], rtol=2e-6)
    np.testing.assert_allclose(res.rms_arcsec[c], full.rms_arcsec[c], rtol=1e-3, atol=1e-3)


@pytest.mark.slow
def test_undecided_maps_run_the_full_path(runs):
    full, res, st = runs["full"], runs["res"], runs["stats"]
    und = ~st.certified
    assert st.n_stage2 == und.sum() and st.stage2_batch == B
    # the edge maps (0, 1, 3 valid points) cannot be certified: the full path says "no hypothesis"
    assert und[-3:].all()
    assert np.all(res.labels[-3:] == -1) and np.all(res.reason[-3:] == reasons.NO_HYPOTHESIS)
    for f in ("labels", "n_matched", "identified", "reason", "ref_index", "ref_star", "score"):
        np.testing.assert_array_equal(getattr(res, f)[und], getattr(full, f)[und])
    np.testing.assert_array_equal(res.labels, full.labels)  # so: every map as the full path labels it


@pytest.mark.slow
def test_nothing_certified_is_the_full_path(db12, runs):
    """With every map undecided, stage 2 with the default fit (fast_stage2=False) is identify field by
    field; with the fast fit (the default) the labels, reasons and flags are, and the cameras to
    float32 rounding."""
    none = CascadeConfig(min_bucket=B, min_matches=999, fast_stage2=False)
    res, st = _with_stats(mj.solve(mj.Cascade(config=none), db12, runs["xy"], runs["valid"], **runs["kw"]))
    assert not st.certified.any() and st.n_stage2 == B
    full = runs["full"]
    for f in full._fields[:-1]:  # all but detail (the cascade's stats)
        np.testing.assert_array_equal(np.asarray(getattr(res, f)), np.asarray(getattr(full, f)), err_msg=f)
    fast = jax.device_get(mj.solve(mj.Cascade(config=replace(none, fast_stage2=True)), db12, runs["xy"],
                                   runs["valid"], **runs["kw"]))
    for f in ("labels", "n_matched", "identified", "attitude_ok", "reason", "ref_index", "score"):
        np.testing.assert_array_equal(getattr(fast, f), getattr(full, f), err_msg=f)
    ok = full.attitude_ok
    assert ok.sum() >= B // 2
    qa, qf = fast.quaternion[ok], full.quaternion[ok]
    np.testing.assert_allclose(qa * np.sign(np.sum(qa * qf, axis=1, keepdims=True)), qf, atol=1e-6)
    np.testing.assert_allclose(fast.focal[ok], full.focal[ok], rtol=2e-6)


@pytest.mark.slow
def test_same_shape_second_call_does_not_recompile(db12, runs):
    xy, valid, _, _ = _maps(db12, 32)
    before, stage1_before = trace_count(), _stage1_batch._cache_size()
    res, st = _with_stats(mj.solve(mj.Cascade(config=CC), db12, xy, valid, **runs["kw"]))
    jax.block_until_ready(res)
    assert trace_count() == before and _stage1_batch._cache_size() == stage1_before
    assert st.stage2_batch == B


@pytest.mark.slow
def test_all_padding_batch(db12, runs):
    xy = np.zeros((B, N, 2), np.float32)
    res, st = _with_stats(mj.solve(mj.Cascade(config=CC), db12, xy, np.zeros((B, N), bool), **runs["kw"]))
    assert not st.certified.any()
    assert np.all(np.asarray(res.labels) == -1) and not np.asarray(res.identified).any()


@pytest.mark.slow
def test_certify_rejects_wrong_plate_scale(db12, runs):
    """A certified map whose given focal length is off by 10 % is no longer certified."""
    st = runs["stats"]
    stage1 = mj.MVDT.improved(CC.stage1_lam, verify_top=CC.stage1_verify_top, refine_rounds=1, buckets=1)
    res1 = mj.solve(stage1,
                    db12, runs["xy"], runs["valid"], **runs["kw"])
    ok = certify(db12, runs["xy"], runs["valid"], res1, CC, optical_centre=CENTRE)
    np.testing.assert_array_equal(ok, st.certified)
    f = np.asarray(res1.focal)
    off = certify(db12, runs["xy"], runs["valid"], res1, CC, optical_centre=CENTRE,
                  focal=np.where(np.isfinite(f), 1.1 * f, 1.0))
    assert not off.any()


def test_stage2_bucket():
    assert stage2_bucket(0, 64, 1000) == 0
    assert stage2_bucket(1, 64, 1000) == 64
    assert stage2_bucket(65, 64, 1000) == 128
    assert stage2_bucket(300, 64, 2048) == 384  # 1.5 x 256
    assert stage2_bucket(400, 64, 2048) == 512
    assert stage2_bucket(600, 64, 2048) == 768
    assert stage2_bucket(600, 64, 1000) == 768
    assert stage2_bucket(900, 64, 900) == 960  # capped at the batch rounded up to min_bucket
    assert stage2_bucket(5, 64, 10) == 10  # a batch below min_bucket: stage 2 at its own size
    assert stage2_bucket(1, 64, 1) == 1


def test_stage1_sizes():
    assert stage1_sizes(56, 4) == (16, 32, 48, 56)
    assert stage1_sizes(56, 1) == (56,)
    assert stage1_sizes(40, 4) == (16, 24, 32, 40)
    assert stage1_sizes(12, 4) == (8, 12)
    assert stage1_sizes(5, 3) == (5,)


@pytest.mark.slow
def test_stage1_buckets_do_not_change_labels(db12, runs):
    """Chunks of 4 maps, so that stage 1 sorts the maps and runs its chunks at several paddings (16, 24,
    32, 40): the same certification and labels as one padding for every chunk and as the one-chunk
    default, and the full path's labels on every certified map."""
    sizes = np.asarray(runs["valid"]).sum(1)
    assert len({int(np.searchsorted(stage1_sizes(N, 4), k)) for k in sizes}) >= 2  # several paddings
    cc4 = CascadeConfig(min_bucket=B, stage1_chunk=4)
    xy, valid, kw = runs["xy"], runs["valid"], runs["kw"]
    ladder, st = _with_stats(mj.solve(mj.Cascade(config=cc4), db12, xy, valid, **kw))
    one = mj.solve(mj.Cascade(config=replace(cc4, stage1_buckets=1)), db12, xy, valid, **kw)
    np.testing.assert_array_equal(st.certified, runs["stats"].certified)
    np.testing.assert_array_equal(np.asarray(ladder.labels), np.asarray(one.labels))
    np.testing.assert_array_equal(np.asarray(ladder.labels), runs["res"].labels)
    np.testing.assert_array_equal(np.asarray(ladder.labels)[st.certified], runs["full"].labels[st.certified])
    hit = np.asarray(ladder.ref_index) >= 0  # reference indices back in input order
    assert np.all(runs["valid"][np.flatnonzero(hit), np.asarray(ladder.ref_index)[hit]])


@pytest.mark.slow
def test_auto_parity_matches_the_full_path(db12, runs):
    """parity="auto": stage 1 runs both parities and keeps the better, as identify does; every map's labels
    equal the full path's with auto, and these physical frames are not reported mirrored."""
    kw = dict(camera=replace(runs["kw"]["camera"], parity="auto"))
    res = mj.solve(mj.Cascade(config=CC), db12, runs["xy"], runs["valid"], **kw)
    full = mj.solve(FULL, db12, runs["xy"], runs["valid"], **kw)
    np.testing.assert_array_equal(np.asarray(res.labels), np.asarray(full.labels))
    assert not np.asarray(res.mirrored)[np.asarray(res.identified)].any()


def test_config_validation():
    with pytest.raises(ValueError):
        CascadeConfig(stage1_lam=0).validate()
    with pytest.raises(ValueError):
        CascadeConfig(stage1_reference="random").validate()
    with pytest.raises(ValueError):
        CascadeConfig(min_fraction=1.5).validate()
    with pytest.raises(ValueError):
        CascadeConfig(stage1_buckets=0).validate()


@pytest.mark.slow
def test_zero_maps_and_single_map(db12, runs):
    with pytest.raises(ValueError, match="improved"):
        mj.Cascade(mj.MVDT.faithful())
    empty = mj.solve(mj.Cascade(), db12, np.zeros((0, N, 2), np.float32), np.zeros((0, N), bool),
                     **runs["kw"])
    assert empty.labels.shape == (0, N)
    one = mj.solve(mj.Cascade(), db12, runs["xy"][0], runs["valid"][0], **runs["kw"])
    assert one.labels.shape == (N,)
    np.testing.assert_array_equal(np.asarray(one.labels), runs["full"].labels[0])


@pytest.mark.slow
def test_one_frame_calls(db12, runs):
    """One frame per call (stage 1 unbatched; an undecided frame runs identify on itself): a certified
    and an undecided frame as the batch labels them, with their stats; a one-map batch keeps its axis."""
    st, full = runs["stats"], runs["full"]
    cert_i = int(np.flatnonzero(st.certified)[0])
    none = replace(CC, min_matches=999)  # nothing certified: the frame runs the full path on itself
    # a certified frame; the same frame undecided (identified by the full path); a 3-point frame
    for i, cc, certified in ((cert_i, CC, True), (cert_i, none, False), (B - 1, CC, False)):
        one, s1 = _with_stats(mj.solve(mj.Cascade(config=cc), db12, runs["xy"][i], runs["valid"][i],
                                       **runs["kw"]))
        assert s1.certified.tolist() == [certified] and s1.n_stage2 == int(not certified)
        assert one.labels.shape == (N,) and np.ndim(one.identified) == 0
        for f in ("labels", "n_matched", "identified", "reason"):
            np.testing.assert_array_equal(np.asarray(getattr(one, f)), getattr(full, f)[i], err_msg=f)
    batch1 = mj.solve(mj.Cascade(config=CC), db12, runs["xy"][cert_i:cert_i + 1],
                      runs["valid"][cert_i:cert_i + 1], **runs["kw"])
    assert batch1.labels.shape == (1, N) and np.asarray(batch1.identified).shape == (1,)
    np.testing.assert_array_equal(np.asarray(batch1.labels[0]), full.labels[cert_i])


def _relabel_argmin(xy, valid, att, db, cfg):
    """The mutual-nearest relabel written with argmin over ``[N, F]`` (an independent form of
    :func:`mvdt_jax.mvdt.relabel`)."""
    import jax.numpy as jnp

    from mvdt_jax.attitude import project_catalog
    from mvdt_jax.geometry import sky_cell_jnp

    cand = db.field_index[sky_cell_jnp(att.rotation[:, 2], db.field_cells)]
    pxy, front = project_catalog(att, db.unit_vectors[jnp.maximum(cand, 0)])
    front = front & (cand >= 0)
    d = jnp.sqrt(jnp.sum((xy[:, None, :] - pxy[None, :, :]) ** 2, axis=-1))
    d = jnp.where(valid[:, None] & front[None, :], d, jnp.inf)
    j = jnp.argmin(d, axis=1)
    dmin = jnp.take_along_axis(d, j[:, None], axis=1)[:, 0]
    mutual = jnp.argmin(d, axis=0)[j] == jnp.arange(xy.shape[0])
    tol = jnp.clip(cfg.match_k * att.rms_arcsec, cfg.match_floor_arcsec, cfg.match_cap_arcsec)
    ok = valid & mutual & (dmin * att.plate_scale_arcsec <= tol) & att.ok
    return jnp.where(ok, cand[j], -1)


@pytest.mark.slow
def test_relabel_near_is_the_argmin_relabel(db12, runs):
    """mvdt.relabel (per-coordinate distances, min-based argmins) labels as the argmin form does,
    and relabel_near's first output is relabel."""
    from mvdt_jax import mvdt
    from mvdt_jax.cascade import _id_lookup

    cfg = replace(FULL.config, known_centre=True)
    lut = np.asarray(_id_lookup(db12))
    xy, valid, truth = runs["xy"][:8], runs["valid"][:8], runs["truth"][:8]
    lab = np.where(truth >= 0, lut[np.maximum(truth, 0)], -1)
    centre = np.asarray(CENTRE, np.float32)

    def both(x, v, lb):
        att = mvdt.fit_camera(x, lb, centre, db12, cfg)
        return (_relabel_argmin(x, v, att, db12, cfg), mvdt.relabel(x, v, att, db12, cfg),
                mvdt.relabel_near(x, v, att, db12, cfg)[0])

    a, b, c = jax.jit(jax.vmap(both))(xy, valid, lab)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(b), np.asarray(c))
    assert (np.asarray(b) >= 0).sum() > 0.5 * np.asarray(valid).sum()  # most points are labelled
