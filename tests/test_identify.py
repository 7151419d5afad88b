import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mvdt_jax as mj
from mvdt_jax.batching import trace_count
from mvdt_jax.numpy_reference import identify_map_numpy


@pytest.fixture(scope="module")
def small_maps(small_db):
    return mj.simulate(small_db, 11, n_maps=6, sigma=1, phi=1)


@pytest.fixture(scope="module")
def maps12(db12):
    return mj.simulate(db12, 5, n_maps=48, sigma=1, phi=1, n_max=72)


def _np(res):
    return jax.tree_util.tree_map(np.asarray, res)


def test_jax_matches_numpy_loops(small_db, small_maps):
    res = _np(mj.solve(mj.MVDT.of(matcher="brute"), small_db, small_maps.xy, small_maps.valid))
    xy, valid = np.asarray(small_maps.xy), np.asarray(small_maps.valid)
    for b in range(small_maps.n_maps):
        ref = identify_map_numpy(small_db, xy[b], valid[b])
        np.testing.assert_array_equal(res.labels[b], ref["labels"])
        assert res.n_matched[b] == ref["n_matched"]
        assert (res.ref_index[b], res.ref_view[b], res.ref_star[b]) == (
            ref["ref_index"], ref["ref_view"], ref["ref_star"])
        np.testing.assert_allclose(res.score[b], ref["score"], atol=1e-4)


def test_svst_matches_numpy_loops(small_db, small_maps):
    xy, valid = np.asarray(small_maps.xy), np.asarray(small_maps.valid)
    res = _np(mj.solve(mj.SVST.with_options(matcher="brute"), small_db, xy, valid, key=7))
    for b in range(small_maps.n_maps):
        ref = identify_map_numpy(small_db, xy[b], valid[b], refs=[int(res.ref_index[b])], views=1,
                                 triangles=1)
        np.testing.assert_array_equal(res.labels[b], ref["labels"])


@pytest.mark.slow
def test_brute_force_equals_window(db12, maps12):
    a = _np(mj.solve(mj.MVDT.of(matcher="brute"), db12, maps12.xy, maps12.valid))
    b = _np(mj.solve(mj.MVDT.of(matcher="window", window=128), db12, maps12.xy, maps12.valid))
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_array_equal(a.ref_star, b.ref_star)
    assert np.all(a.window_certified == 1.0)


@pytest.mark.slow
def test_paper_protocol_clean_maps_are_identified(db12):
    maps = mj.simulate(db12, 8, n_maps=64)
    m = mj.evaluate(mj.identify(db12, maps.xy, maps.valid).labels, maps.truth, maps.valid)
    assert m["star_accuracy"] > 0.98 and m["map_success"] > 0.8


def test_invariance_rotation_scale_order(db12, maps12):
    base = _np(mj.identify(db12, maps12.xy, maps12.valid))
    xy = np.asarray(maps12.xy, dtype=np.float64)
    th = 0.77
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    moved = (4.3 * xy @ rot.T + np.array([100.0, -50.0])).astype(np.float32)
    res = _np(mj.identify(db12, moved, maps12.valid))
    agree = np.mean(np.all(res.labels == base.labels, axis=1))
    assert agree >= 0.95  # float32 rounding may flip a near-tie in rare maps
    perm = np.random.default_rng(0).permutation(xy.shape[1])
    res = _np(mj.identify(db12, xy[:, perm].astype(np.float32), np.asarray(maps12.valid)[:, perm]))
    assert np.mean(np.all(res.labels == base.labels[:, perm], axis=1)) >= 0.95


def test_mirrored_input_with_parity(db12, maps12):
    base = _np(mj.identify(db12, maps12.xy, maps12.valid))
    assert not base.mirrored.any()
    mirrored = np.asarray(maps12.xy) * np.array([1, -1], np.float32)
    res = _np(mj.identify(db12, mirrored, maps12.valid, camera=mj.Camera(parity="mirrored")))
    np.testing.assert_array_equal(res.labels, base.labels)
    assert res.mirrored.all()
    bad = mj.evaluate(mj.identify(db12, mirrored, maps12.valid).labels, maps12.truth, maps12.valid)
    assert bad["star_accuracy"] < 0.5  # the parity trap: a mirror image labels almost nothing
    with pytest.raises(ValueError, match="parity"):
        mj.identify(db12, mirrored, maps12.valid, camera=mj.Camera(parity="flipped"))


@pytest.mark.slow
def test_auto_parity_keeps_the_verified_one(db12):
    maps = mj.simulate(db12, 8, n_maps=8, protocol="sensor", noise_px=0.2)
    xy = np.asarray(maps.xy)
    mirrored = xy * np.array([1, -1], np.float32) + np.array([0, 1024], np.float32)
    both = np.concatenate([xy, mirrored])
    valid = np.concatenate([np.asarray(maps.valid)] * 2)
    truth = np.concatenate([np.asarray(maps.truth)] * 2)
    res = _np(mj.identify(db12, both, valid, mode="improved",
                          camera=mj.Camera(parity="auto", centre_px=(512, 512))))
    ok = res.identified
    assert ok.mean() >= 0.9
    np.testing.assert_array_equal(res.mirrored[ok], np.repeat([False, True], 8)[ok])
    assert mj.evaluate(res.labels, truth, valid)["n_wrong"] == 0
    # the boresight of the mirrored copy is given in its own pixel frame: the centre maps back
    np.testing.assert_allclose(res.centre_xy[ok], 512.0, atol=1e-3)


@pytest.mark.slow
def test_padding_never_changes_a_result(db12, maps12):
    base = _np(mj.identify(db12, maps12.xy, maps12.valid))
    xy = np.asarray(maps12.xy)
    pad = np.full((xy.shape[0], 9, 2), 123.0, np.float32)  # junk coordinates in padding
    res = _np(mj.identify(db12, np.concatenate([xy, pad], 1),
                          np.concatenate([np.asarray(maps12.valid), np.zeros((xy.shape[0], 9), bool)], 1)))
    np.testing.assert_array_equal(res.labels[:, : xy.shape[1]], base.labels)
    assert np.all(res.labels[:, xy.shape[1]:] == -1)


def test_single_map_equals_batch_row(db12, maps12):
    one = _np(mj.identify(db12, maps12.xy[3], maps12.valid[3]))
    batch = _np(mj.identify(db12, maps12.xy, maps12.valid))
    assert one.labels.shape == (maps12.xy.shape[1],)
    np.testing.assert_array_equal(one.labels, batch.labels[3])


@pytest.mark.slow
def test_second_call_same_shape_does_not_retrace(db12):
    a = mj.simulate(db12, 20, n_maps=16, n_max=70)
    b = mj.simulate(db12, 21, n_maps=16, n_max=70)
    mj.identify(db12, a.xy, a.valid)
    before = trace_count()
    mj.identify(db12, b.xy, b.valid)
    assert trace_count() == before
    mj.identify(db12, b.xy[:8], b.valid[:8])  # a new shape compiles once more
    assert trace_count() == before + 1


def test_lambda_subset_is_keyed(db12, maps12):
    a = _np(mj.identify(db12, maps12.xy, maps12.valid, lam=5, key=1))
    b = _np(mj.identify(db12, maps12.xy, maps12.valid, lam=5, key=1))
    np.testing.assert_array_equal(a.labels, b.labels)
    assert np.all(a.ref_index < maps12.xy.shape[1])


@pytest.mark.slow
@pytest.mark.parametrize("n_points", [0, 1, 3])
def test_too_few_points_gives_all_minus_one(db12, n_points):
    xy = np.random.default_rng(0).normal(size=(n_points, 2)).astype(np.float32)
    res = mj.identify(db12, xy)
    assert res.labels.shape == (n_points,) and np.all(np.asarray(res.labels) == -1)
    padded = np.zeros((2, 10, 2), np.float32)
    valid = np.zeros((2, 10), bool)
    valid[:, :n_points] = True
    padded[:, :n_points] = xy
    assert np.all(np.asarray(mj.identify(db12, padded, valid).labels) == -1)


def test_all_false_stars_give_no_confident_ids(db12):
    xy = np.random.default_rng(0).uniform(-0.15, 0.15, size=(32, 25, 2)).astype(np.float32)
    res = _np(mj.identify(db12, xy))
    assert res.labels.shape == (32, 25)
    # every label is a guess; nothing may be NaN and most points stay -1 or few are claimed
    assert np.all(res.n_matched < 25)


@pytest.mark.slow
def test_duplicate_and_collinear_points(db12, maps12):
    xy = np.asarray(maps12.xy[0]).copy()
    n = int(np.asarray(maps12.valid[0]).sum())
    xy[1] = xy[0]  # a duplicate
    res = mj.identify(db12, xy[:n])
    assert np.all(np.isfinite(np.asarray(res.score)) | (np.asarray(res.n_matched) == 0))
    line = np.stack([np.arange(12.0), np.zeros(12)], 1).astype(np.float32)
    res = mj.identify(db12, line)
    assert np.asarray(res.labels).dtype == np.int32 and np.asarray(res.labels).shape == (12,)
    dup = np.zeros((6, 2), np.float32)
    assert np.all(np.asarray(mj.identify(db12, dup).labels) == -1)


@pytest.mark.parametrize(
    "xy, valid, match",
    [
        (np.zeros((5, 3)), None, "shape"),
        (np.zeros((2, 5, 2, 1)), None, "shape"),
        (np.array([[0.0, 0.0], [np.nan, 1.0], [1, 1], [2, 2]]), None, "non-finite"),
        (np.array([[0.0, 0.0], [np.inf, 1.0], [1, 1], [2, 2]]), None, "non-finite"),
        (np.zeros((4, 2)), np.zeros(3, bool), "valid must have shape"),
        (np.zeros((4, 2)), np.array([0.5, 1, 1, 1]), "boolean"),
        (np.array([["a", "b"]] * 4), None, "numeric"),
    ],
)
def test_bad_inputs(db12, xy, valid, match):
    with pytest.raises(ValueError, match=match):
        mj.identify(db12, xy, valid)


def test_nan_in_padding_is_fine(db12, maps12):
    xy = np.asarray(maps12.xy[:2]).copy()
    valid = np.asarray(maps12.valid[:2])
    xy[~valid] = np.nan
    base = _np(mj.identify(db12, maps12.xy[:2], maps12.valid[:2]))
    np.testing.assert_array_equal(_np(mj.identify(db12, xy, valid)).labels, base.labels)


@pytest.mark.parametrize("kw", [dict(lam=0), dict(lam=2.5), dict(lam="N"), dict(mode="fast"),
                                dict(matcher="kd"), dict(window=0), dict(views=3)])
def test_bad_options(db12, kw):
    with pytest.raises(ValueError):
        mj.solve(mj.MVDT.of(**kw), db12, np.zeros((5, 2), np.float32))


def test_labels_dtype_and_jax_input(db12, maps12):
    res = mj.identify(db12, jnp.asarray(maps12.xy[:4]), jnp.asarray(maps12.valid[:4]))
    assert res.labels.dtype == jnp.int32 and res.score.dtype == jnp.float32


@pytest.mark.slow
def test_strip_verification_equals_full(db12):
    maps = mj.simulate(db12, 9, n_maps=32, sigma=2, phi=1, n_max=72)
    a = _np(mj.solve(mj.MVDT.of(strip=0), db12, maps.xy, maps.valid))
    b = _np(mj.solve(mj.MVDT.of(strip=8), db12, maps.xy, maps.valid))
    assert np.all(b.strip_certified) and np.all(a.strip_certified)
    np.testing.assert_array_equal(a.labels, b.labels)


@pytest.mark.parametrize("n", [1, 3, 4, 7])
def test_top_smallest_picks_what_top_k_picks(n):
    """The successive-minima picks of the window searches equal ``lax.top_k`` of the negated distances,
    ties (lower column first) and +inf entries (invalid guide stars, too few finite ones) included."""
    from mvdt_jax.mvdt import top_smallest

    rng = np.random.default_rng(n)
    d = rng.integers(0, 6, size=(64, 40)).astype(np.float32) / 4  # many ties
    d[rng.random(d.shape) < 0.3] = np.inf
    d[0] = np.inf  # a row with no finite entry
    d[1, 2:] = np.inf  # fewer finite entries than picks
    d = jnp.asarray(d)
    s, j = jax.jit(top_smallest, static_argnums=1)(d, n)
    neg, j_ref = jax.lax.top_k(-d, n)
    np.testing.assert_array_equal(np.asarray(j), np.asarray(j_ref))
    np.testing.assert_array_equal(np.asarray(s), -np.asarray(neg))
    assert j.dtype == jnp.int32


@pytest.mark.parametrize("rule", ["centre", "random"])
def test_few_references_are_the_stable_argsort_picks(rule):
    """select_references picks fewer than TOP_K_FROM references by successive minima: the first n of
    a stable argsort of the score (ties by index; invalid points last), for either rule."""
    from mvdt_jax.mvdt import select_references

    rng = np.random.default_rng(11)
    xy = rng.integers(-3, 4, size=(16, 2)).astype(np.float32)  # integer grid: tied distances
    valid = rng.random(16) < 0.7
    draws = np.round(rng.random(16), 1).astype(np.float32)  # tied draws
    for n_refs in (1, 4, 7):
        ref, ok = select_references(jnp.asarray(xy), jnp.asarray(valid), None, n_refs, rule,
                                    draws=jnp.asarray(draws))
        if rule == "centre":
            c = xy[valid].mean(0)
            score = np.where(valid, ((xy - c) ** 2).sum(1), np.inf)
        else:
            score = np.where(valid, draws, 2.0)
        want = np.argsort(score.astype(np.float32), kind="stable")[:n_refs]
        np.testing.assert_array_equal(np.asarray(ref), want)
        np.testing.assert_array_equal(np.asarray(ok), valid[want])
