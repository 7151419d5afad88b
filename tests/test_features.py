import jax.numpy as jnp
import numpy as np
import pytest

from mvdt_jax.features import double_triangle, double_triangle_np, nearest_neighbours


def _rand_pts(seed, n=4):
    return np.random.default_rng(seed).normal(size=(n, 2))


def test_jax_matches_numpy():
    for seed in range(20):
        p = _rand_pts(seed)
        a = double_triangle_np(*p)
        b = np.asarray(double_triangle(*[jnp.asarray(q, jnp.float32) for q in p]))
        np.testing.assert_allclose(a, b, atol=2e-4, rtol=2e-4)


def test_invariant_under_similarity_and_mirror():
    p = _rand_pts(3)
    f = double_triangle_np(*p)
    th = 1.234
    r = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    q = 3.7 * p @ r.T + np.array([5.0, -2.0])
    np.testing.assert_allclose(double_triangle_np(*q), f, atol=1e-12)
    np.testing.assert_allclose(double_triangle_np(*(p * [1, -1])), f, atol=1e-12)


def test_angles_sum_to_pi():
    f = double_triangle_np(*_rand_pts(5))
    assert np.isclose(f[:3].sum(), np.pi) and np.isclose(f[3:6].sum(), np.pi)


def test_degenerate_points_never_nan():
    dup = [jnp.zeros(2), jnp.zeros(2), jnp.ones(2), jnp.ones(2)]
    col = [jnp.array([0.0, 0.0]), jnp.array([1.0, 0.0]), jnp.array([2.0, 0.0]), jnp.array([3.0, 0.0])]
    for pts in (dup, col):
        assert np.isfinite(np.asarray(double_triangle(*pts))).all()


def test_nearest_neighbours_masks_padding():
    xy = jnp.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0], [9.0, 9.0], [0.1, 0.0]])
    valid = jnp.array([True, True, True, True, False])
    idx, ok, d2 = nearest_neighbours(xy, valid, 4)
    np.testing.assert_array_equal(np.asarray(idx[0, :3]), [1, 2, 3])
    np.testing.assert_array_equal(np.asarray(ok[0]), [True, True, True, False])
    assert np.asarray(d2[0, 0]) == 1.0


def test_nearest_neighbours_fewer_points_than_k():
    idx, ok, _ = nearest_neighbours(jnp.zeros((2, 2)), jnp.array([True, True]), 4)
    assert idx.shape == (2, 4) and np.asarray(ok).sum() == 2


def _neighbours_np(xy, valid, k):
    """NumPy reference: for each point, the k nearest other valid points by a stable sort (ties: lower
    index), ok False / index 0 / inf beyond the valid ones."""
    n = len(xy)
    idx, ok, d2 = np.zeros((n, k), np.int64), np.zeros((n, k), bool), np.full((n, k), np.inf)
    for i in range(n):
        d = np.sum((xy - xy[i]) ** 2, axis=1).astype(np.float32)
        d[~valid | (np.arange(n) == i) | ~valid[i]] = np.inf
        order = np.argsort(d, kind="stable")[:k]
        m = np.isfinite(d[order])
        idx[i, : m.sum()], ok[i, : m.sum()], d2[i, : m.sum()] = order[m], True, d[order][m]
    return idx, ok, d2


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nearest_neighbours_match_numpy_with_ties_and_rows(seed):
    rng = np.random.default_rng(seed)
    n = 12
    xy = rng.integers(0, 4, (n, 2)).astype(np.float32)  # a 4 x 4 grid: many equal distances
    valid = rng.uniform(size=n) < 0.8
    ref_idx, ref_ok, ref_d2 = _neighbours_np(xy, valid, 4)
    idx, ok, d2 = (np.asarray(a) for a in nearest_neighbours(jnp.asarray(xy), jnp.asarray(valid), 4))
    np.testing.assert_array_equal(ok, ref_ok)
    np.testing.assert_array_equal(np.where(ok, idx, -1), np.where(ref_ok, ref_idx, -1))
    np.testing.assert_array_equal(idx[~ok], 0)
    np.testing.assert_array_equal(d2, ref_d2.astype(np.float32))
    rows = np.array([5, 0, 11])
    r_idx, r_ok, r_d2 = (np.asarray(a) for a in nearest_neighbours(jnp.asarray(xy), jnp.asarray(valid), 4,
                                                                   rows=jnp.asarray(rows)))
    np.testing.assert_array_equal(r_idx, idx[rows])
    np.testing.assert_array_equal(r_ok, ok[rows])
    np.testing.assert_array_equal(r_d2, d2[rows])


def test_min_first_index_is_argmin():
    """min_first_index gives the minimum and argmin's pick (the first of tied minima; a row of +inf:
    index 0) along either axis."""
    from mvdt_jax.features import min_first_index

    rng = np.random.default_rng(2)
    d = rng.integers(0, 4, size=(9, 13)).astype(np.float32)  # many ties
    d[2] = np.inf
    d[:, 5] = np.inf
    for axis in (0, 1):
        v, j = min_first_index(jnp.asarray(d), axis=axis)
        np.testing.assert_array_equal(np.asarray(j), np.argmin(d, axis=axis))
        np.testing.assert_array_equal(np.asarray(v), np.min(d, axis=axis))


def test_min_first_index_nan_first_is_argmin_with_nan():
    """With ``nan_first`` a row holding a NaN gives its first NaN and a NaN minimum, as ``np.argmin`` /
    ``np.min`` do (the faithful window search's pick, ``n_cand = 1``); rows without NaN are unchanged."""
    from mvdt_jax.features import min_first_index

    rng = np.random.default_rng(3)
    d = rng.integers(0, 4, size=(11, 13)).astype(np.float32)
    d[rng.random(d.shape) < 0.15] = np.inf
    d[rng.random(d.shape) < 0.1] = np.nan
    d[0] = np.inf
    d[1] = np.nan
    d[2, 7:] = np.nan  # a NaN after the minimum: still the NaN
    assert np.isnan(d).any(axis=1).sum() >= 3 and (~np.isnan(d).any(axis=1)).sum() >= 2
    for axis in (0, 1):
        v, j = min_first_index(jnp.asarray(d), axis=axis, nan_first=True)
        np.testing.assert_array_equal(np.asarray(j), np.argmin(d, axis=axis))
        np.testing.assert_array_equal(np.asarray(v), np.min(d, axis=axis))  # NaN where argmin took one
