import numpy as np
import pytest

import mvdt_jax as mj
from mvdt_jax.database import SKIP_PATTERNS
from mvdt_jax.features import double_triangle_np
from mvdt_jax.geometry import gnomonic


def test_shapes_and_frame(db12):
    k, m = db12.n_stars, db12.capacity
    assert db12.features.shape == (k, 12) and db12.nbr_xy.shape == (k, m, 2)
    idx = np.asarray(db12.nbr_index)
    xy = np.asarray(db12.nbr_xy)
    real = idx >= 0
    assert np.all(real[:, :-1] >= real[:, 1:])  # padding last
    x = np.where(real, xy[..., 0], np.inf)
    assert np.all(np.diff(x, axis=1)[real[:, 1:]] >= 0)  # sorted by standardised X
    self_pos = np.argmax(idx == np.arange(k)[:, None], axis=1)
    assert np.all(idx[np.arange(k), self_pos] == np.arange(k))  # the star itself is a neighbour ...
    np.testing.assert_allclose(xy[np.arange(k), self_pos], 0.0, atol=1e-7)  # ... at the origin
    d = np.where(real, np.hypot(xy[..., 0], xy[..., 1]), np.inf)
    d[np.arange(k), self_pos] = np.inf
    c1 = np.argmin(d, axis=1)
    np.testing.assert_allclose(xy[np.arange(k), c1], np.tile([1.0, 0.0], (k, 1)), atol=1e-5)  # C1 on X
    assert np.asarray(db12.feature_valid).all()
    f = np.asarray(db12.features)
    np.testing.assert_allclose(f[:, 6], 1.0, atol=1e-6)
    np.testing.assert_allclose(f[:, 7], f[:, 9])  # l0b appears twice


def test_neighbourhood_is_the_tangent_circle(contest, db12):
    s = 1234
    xy, z = gnomonic(contest.unit_vectors, contest.unit_vectors[s])
    inside = (z > 0) & (np.hypot(xy[:, 0], xy[:, 1]) <= db12.r_max)
    idx = np.asarray(db12.nbr_index[s])
    assert set(idx[idx >= 0]) == set(np.where(inside)[0])


def test_feature_is_view1_of_neighbourhood(db12):
    idx = np.asarray(db12.nbr_index[77])
    xy = np.asarray(db12.nbr_xy[77], dtype=np.float64)[idx >= 0]
    by_distance = xy[np.argsort(np.hypot(xy[:, 0], xy[:, 1]), kind="stable")]
    np.testing.assert_allclose(double_triangle_np(*by_distance[:4]), np.asarray(db12.features[77]), atol=1e-5)


def test_sorted_sums(db12):
    for row in range(2):
        s = np.asarray(db12.sum_sorted[row])
        assert np.all(np.diff(s) >= 0)
        f = np.asarray(db12.features)[np.asarray(db12.sum_order[row])]
        edges = [6, 7, 8, 9, 10, 11] if row == 0 else [6, 7, 8]
        np.testing.assert_allclose(f[:, edges].sum(1), s, rtol=1e-5)


def test_bytes_reported(db12):
    d = db12.describe()
    assert d["bytes_matching"] == db12.nbytes("matching") > 4908 * 12 * 4
    assert d["bytes_all"] > d["bytes_matching"]
    with pytest.raises(ValueError):
        db12.nbytes("nope")


def test_capacity_overflow_is_an_error(contest):
    with pytest.raises(ValueError, match="capacity=10 is too small"):
        mj.build_database(contest, 12.0, capacity=10)


@pytest.mark.parametrize("fov", [0.0, -1.0, float("nan"), 200.0])
def test_bad_fov(contest, fov):
    with pytest.raises(ValueError, match="fov_deg"):
        mj.build_database(contest, fov)


def test_larger_fov_holds_more(small_cat):
    a = mj.build_database(small_cat, 12.0)
    b = mj.build_database(small_cat, 20.0)
    assert b.capacity > a.capacity


def test_skip_table_holds_the_one_missing_neighbour_views(db12):
    k = db12.n_stars
    feats = np.asarray(db12.skip_features).reshape(len(SKIP_PATTERNS), k, 12)
    aux = np.asarray(db12.skip_aux_xy).reshape(len(SKIP_PATTERNS), k, 2)
    for s in (5, 77, 2500):
        idx = np.asarray(db12.nbr_index[s])
        xy = np.asarray(db12.nbr_xy[s], dtype=np.float64)[idx >= 0]
        by_distance = xy[np.argsort(np.hypot(xy[:, 0], xy[:, 1]), kind="stable")]
        for p, (a, b, c) in enumerate(SKIP_PATTERNS):
            want = double_triangle_np(by_distance[0], by_distance[a], by_distance[b], by_distance[c])
            np.testing.assert_allclose(feats[p, s], want, atol=1e-5)
            np.testing.assert_allclose(aux[p, s], by_distance[a], atol=1e-6)
    sums = np.asarray(db12.skip_sum_sorted)
    assert np.all(np.diff(sums) >= 0) and sums.shape == (len(SKIP_PATTERNS) * k,)
    rows = np.asarray(db12.skip_sum_order)
    ok = np.asarray(db12.skip_valid)[rows]
    np.testing.assert_allclose(np.asarray(db12.skip_features)[rows][ok][:, 6:].sum(1), sums[ok], rtol=1e-5)
    assert db12.nbytes("skip") == db12.describe()["bytes_skip"] > 0


def test_neighbour_table_holds_coordinates_and_magnitudes(contest, db12):
    tab = np.asarray(db12.nbr_table)
    idx = np.asarray(db12.nbr_index)
    assert tab.shape == (db12.n_stars, db12.capacity, 3) and tab.dtype == np.float32
    np.testing.assert_array_equal(tab[..., :2], np.asarray(db12.nbr_xy))
    real = idx >= 0
    np.testing.assert_allclose(tab[..., 2][real], contest.magnitudes[idx[real]].astype(np.float32))
    assert np.all(np.isposinf(tab[..., 2][~real]))
    assert db12.nbytes("verification") == tab.nbytes + idx.nbytes


def test_field_lists_hold_every_star_a_frame_can_see(contest, db12):
    """Any boresight: the list of the cell the device puts it in holds every catalog star within
    FIELD_MARGIN x the FOV's half-diagonal angle (what relabelling needs), in ascending order."""
    import jax
    import jax.numpy as jnp

    from mvdt_jax.database import FIELD_MARGIN
    from mvdt_jax.geometry import sky_cell_jnp

    rng = np.random.default_rng(5)
    dirs = rng.normal(size=(400, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    dirs[:6] = np.vstack([np.eye(3), -np.eye(3)])  # face centres; and cube edges / corners:
    dirs[6:10] = np.array([[1, 1, 0], [1, -1, 1], [-1, -1, -1], [0, 1, -1]]) / np.sqrt([2, 3, 3, 2])[:, None]
    cells = np.asarray(jax.vmap(lambda v: sky_cell_jnp(v, db12.field_cells))(jnp.asarray(dirs, jnp.float32)))
    lists = np.asarray(db12.field_index)
    assert cells.min() >= 0 and cells.max() < lists.shape[0] == 6 * db12.field_cells ** 2
    rho = FIELD_MARGIN * np.arctan(db12.r_max)
    ang = np.arccos(np.clip(dirs @ contest.unit_vectors.T, -1, 1))  # [400, K]
    for d, c in zip(ang, cells, strict=True):
        row = lists[c]
        held = row[row >= 0]
        assert np.all(np.diff(held) > 0)
        assert set(np.where(d <= rho)[0]) <= set(held)
        assert np.all(d[held] <= rho + 2.5 * np.pi / 2 / db12.field_cells)  # and not the whole sky
