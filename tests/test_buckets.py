"""Size buckets (batching.map_chunks) and the sum-ordered feature tables of the window matcher."""

import importlib

import jax
import jax.extend.core
import numpy as np
import pytest

import mvdt_jax as mj

idm = importlib.import_module("mvdt_jax.batching")
cfgm = importlib.import_module("mvdt_jax.config")

EXACT_FIELDS = ("labels", "n_matched", "score", "ref_index", "ref_view", "ref_star", "window_certified",
                "strip_certified", "identified")


def _np(res):
    return jax.tree_util.tree_map(np.asarray, res)


@pytest.mark.parametrize("n, buckets, expected", [
    (56, 1, (56,)), (56, 3, (16, 32, 56)), (72, 3, (24, 40, 72)), (84, 3, (24, 48, 84)), (8, 4, (8,)),
    (16, 3, (8, 16)), (5, 2, (5,)), (130, 5, (8, 16, 32, 72, 130)),
])
def test_size_buckets(n, buckets, expected):
    sizes = idm.size_buckets(n, buckets)
    assert sizes == expected
    assert sizes[-1] == n and list(sizes) == sorted(set(sizes)) and len(sizes) <= buckets


@pytest.fixture(scope="module")
def ragged(db12):
    """48 paper-protocol maps thinned to 4-60 valid points each, valid and invalid points interleaved
    in a random order (so that bucketing has to move the valid points to the front and back)."""
    m = mj.simulate(db12, 33, n_maps=48, sigma=1, phi=1, n_max=72)
    xy, valid = np.array(m.xy), np.array(m.valid)
    rng = np.random.default_rng(7)
    for b in range(len(xy)):
        keep = rng.integers(4, 61)
        on = np.flatnonzero(valid[b])
        valid[b, on[keep:]] = False
        order = rng.permutation(xy.shape[1])
        xy[b], valid[b] = xy[b, order], valid[b, order]
    valid[5] = False  # an empty map
    valid[6, np.flatnonzero(valid[6])[3:]] = False  # three points: unidentifiable
    assert not np.all(np.diff(valid.astype(int), axis=1) <= 0)  # not valid-first
    return xy, valid


@pytest.mark.slow
@pytest.mark.parametrize("lam", [None, 5])
def test_buckets_give_the_unbucketed_labels(db12, ragged, lam):
    xy, valid = ragged
    assert idm.size_buckets(xy.shape[1], 3) == (24, 40, 72)
    # chunk=4: 12 chunks, enough to bucket (the default 16 would run one kernel); the 72-point bucket
    # runs its hypotheses in sub-chunks of 2
    assert idm.hypothesis_sub_chunk(72, 4) == 2 and idm.hypothesis_sub_chunk(40, 4) == 4
    one = _np(mj.solve(mj.MVDT.of(lam, buckets=1, chunk=4), db12, xy, valid, key=3))
    three = _np(mj.solve(mj.MVDT.of(lam, buckets=3, chunk=4), db12, xy, valid, key=3))
    for field in EXACT_FIELDS:
        np.testing.assert_array_equal(getattr(three, field), getattr(one, field), err_msg=field)
    assert np.all(three.labels[~valid] == -1)
    assert np.all(three.labels[5] == -1) and np.all(three.labels[6] == -1)
    assert three.identified.sum() > 30  # the comparison is not between two empty results
    hit = three.ref_index >= 0
    assert np.all(valid[np.flatnonzero(hit), three.ref_index[hit]])  # reference indices in input order


@pytest.mark.slow  # bucketed labels: also test_buckets_give_the_unbucketed_labels (slow)
def test_bucketed_batch_equals_single_maps(db12, ragged):
    xy, valid = ragged
    batch = _np(mj.solve(mj.MVDT.of(buckets=3, chunk=4), db12, xy, valid))
    for b in (0, 7, 20):
        one = _np(mj.identify(db12, xy[b], valid[b]))
        np.testing.assert_array_equal(one.labels, batch.labels[b])
        assert one.ref_index == batch.ref_index[b]


@pytest.mark.parametrize("s, chunk, expected", [(16, 16, 16), (32, 16, 16), (32, 64, 64), (40, 16, 8),
                                                 (64, 16, 4), (64, 64, 4), (96, 16, 1), (64, 12, 4),
                                                 (64, 6, 2), (200, 16, 1)])
def test_hypothesis_sub_chunk(s, chunk, expected):
    assert idm.hypothesis_sub_chunk(s, chunk) == expected
    assert chunk % expected == 0


def _cond_branch_counts(jaxpr) -> list:
    """The number of branches of every cond/switch in a (closed) jaxpr, sub-jaxprs included."""
    out = []
    for eqn in jaxpr.jaxpr.eqns if hasattr(jaxpr, "jaxpr") else jaxpr.eqns:
        if eqn.primitive.name == "cond":
            out.append(len(eqn.params["branches"]))
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            out += _cond_branch_counts(sub)
    return out


def test_small_batches_use_one_kernel(db12, ragged):
    """Below BUCKET_MIN_CHUNKS chunks per bucket the extra compiles would not pay: one branch."""
    xy, valid = ragged
    cfg = cfgm.make_config(None, "faithful")
    run = cfgm.RunOptions(chunk=4, buckets=3)
    n_chunks = idm.BUCKET_MIN_CHUNKS * run.buckets

    def counts(b):
        return _cond_branch_counts(jax.make_jaxpr(lambda x, v: idm.map_chunks(
            db12, x, v, jax.random.split(jax.random.PRNGKey(0), b), jax.numpy.zeros((b, 3)), cfg, run))(
            xy[:b], valid[:b]))

    assert 3 not in counts(run.chunk * (n_chunks - 1))
    assert 3 in counts(run.chunk * n_chunks)  # the switch over the three size buckets


def test_large_batches_of_few_big_chunks_use_buckets(db12, ragged):
    """BUCKET_MIN_MAPS maps in as few as ``buckets`` chunks (improved mode's 64-map chunks) bucket,
    far below ``BUCKET_MIN_CHUNKS * buckets`` chunks; fewer chunks than buckets do not."""
    cfg = cfgm.make_config(None, "improved")
    run = cfgm.RunOptions(buckets=3).resolved("improved")  # a 3-way switch: no other cond has 3 branches
    b = run.chunk * run.buckets
    assert idm.BUCKET_MIN_MAPS <= b < run.chunk * idm.BUCKET_MIN_CHUNKS * run.buckets
    xy, valid = (np.tile(a, (-(-b // len(a)),) + (1,) * (a.ndim - 1)) for a in ragged)

    def counts(m):
        return _cond_branch_counts(jax.make_jaxpr(lambda x, v: idm.map_chunks(
            db12, x, v, jax.random.split(jax.random.PRNGKey(0), m), jax.numpy.zeros((m, 3)), cfg, run))(
            xy[:m], valid[:m]))

    assert 3 in counts(b)
    assert 3 not in counts(b - run.chunk)


def test_sum_ordered_tables(db12):
    order = np.asarray(db12.sum_order[0])
    feats, ok = np.asarray(db12.features), np.asarray(db12.feature_valid)
    by_sum = np.asarray(db12.features_by_sum).T
    np.testing.assert_array_equal(by_sum[ok[order]], feats[order][ok[order]])
    assert np.all(np.isinf(by_sum[~ok[order]]))
    s = np.asarray(db12.sum_sorted[0])
    assert np.all(np.diff(s) >= 0)
    skip_order = np.asarray(db12.skip_sum_order)
    skip_ok = np.asarray(db12.skip_valid)[skip_order]
    skip_by_sum = np.asarray(db12.skip_features_by_sum).T
    np.testing.assert_array_equal(skip_by_sum[skip_ok], np.asarray(db12.skip_features)[skip_order][skip_ok])
    assert np.all(np.isinf(skip_by_sum[~skip_ok]))
    assert db12.nbytes("matching") == sum(a.nbytes for a in (db12.ids, db12.features_by_sum, db12.sum_sorted,
                                                              db12.sum_order))


def test_bucketed_second_batch_does_not_retrace(db12, ragged):
    """All buckets compile together (one lax.switch): a batch whose maps fall in other buckets reuses
    the compiled shape."""
    xy, valid = ragged
    small = valid.copy()
    small[:, 20:] = False  # every map in the smallest bucket
    mj.solve(mj.MVDT.of(chunk=4), db12, xy, small)
    before = idm.trace_count()
    res = _np(mj.solve(mj.MVDT.of(chunk=4), db12, xy[::-1], valid[::-1]))
    assert idm.trace_count() == before
    one = _np(mj.solve(mj.MVDT.of(chunk=4, buckets=1), db12, xy[::-1], valid[::-1]))
    np.testing.assert_array_equal(res.labels, one.labels)


def test_valid_first_order_is_the_stable_partition():
    """The counting permutation sort_into_chunks uses equals a stable argsort of ~valid (valid points
    first, each group in index order): rows of none, all and some valid points, and one point."""
    from mvdt_jax.batching import valid_first_order

    rng = np.random.default_rng(5)
    for b, n in ((7, 1), (9, 13), (64, 40)):
        valid = rng.random((b, n)) < rng.random((b, 1))
        valid[0], valid[-1] = False, True
        got = np.asarray(valid_first_order(jax.numpy.asarray(valid)))
        np.testing.assert_array_equal(got, np.argsort(~valid, axis=1, kind="stable"))
