import jax
import numpy as np
import pytest

import mvdt_jax as mj


def test_same_key_same_maps(db12):
    a = mj.simulate(db12, jax.random.PRNGKey(3), n_maps=8, sigma=2, phi=1)
    b = mj.simulate(db12, jax.random.PRNGKey(3), n_maps=8, sigma=2, phi=1)
    c = mj.simulate(db12, jax.random.PRNGKey(4), n_maps=8, sigma=2, phi=1)
    np.testing.assert_array_equal(np.asarray(a.xy), np.asarray(b.xy))
    np.testing.assert_array_equal(np.asarray(a.truth), np.asarray(b.truth))
    assert not np.array_equal(np.asarray(a.xy), np.asarray(c.xy))


def test_paper_maps_are_guide_neighbourhoods(db12):
    maps = mj.simulate(db12, 0, n_maps=16, sigma=3, phi=2)
    xy, valid, truth = (np.asarray(a) for a in (maps.xy, maps.valid, maps.truth))
    assert xy.shape == (16, db12.capacity + 3, 2) and maps.parity == "physical"
    idx = np.asarray(db12.nbr_index)
    ids = np.asarray(db12.ids)
    for b in range(16):
        centre = int(maps.info["centre_id"][b]) - 1
        n_true = int((idx[centre] >= 0).sum())
        assert (valid[b] & (truth[b] == -1)).sum() == 3  # sigma false stars
        assert (valid[b] & (truth[b] >= 0)).sum() == n_true - 2  # phi dropped
        real = set(truth[b][valid[b] & (truth[b] >= 0)])
        assert real <= set(ids[idx[centre][idx[centre] >= 0]])
        assert np.all(valid[b][: valid[b].sum()])  # valid points first
        assert np.all(truth[b][~valid[b]] == -1) and np.all(xy[b][~valid[b]] == 0)
        # distances scale by the map's scale factor: compare with the catalog neighbourhood
        pts = xy[b][valid[b] & (truth[b] >= 0)]
        r = np.hypot(*(pts.T - pts[np.argmax(truth[b][valid[b] & (truth[b] >= 0)] == centre + 1)][:, None]))
        assert r.max() <= float(maps.info["scale"][b]) * db12.r_max * (1 + 1e-5) or centre + 1 not in real


def test_scale_and_rotation_ranges(db12):
    maps = mj.simulate(db12, 1, n_maps=256)
    s = np.asarray(maps.info["scale"])
    a = np.asarray(maps.info["rotation_rad"])
    assert s.min() >= 1 and s.max() <= 5 and a.min() >= 0 and a.max() <= 2 * np.pi


def test_phi_larger_than_map_drops_all(small_db):
    maps = mj.simulate(small_db, 0, n_maps=4, sigma=0, phi=10_000)
    assert not np.asarray(maps.valid).any()


def test_sensor_protocol(db12):
    maps = mj.simulate(db12, 2, n_maps=32, protocol="sensor", sigma=1, phi=0, width_px=512, noise_px=0.0)
    xy, valid, truth = (np.asarray(a) for a in (maps.xy, maps.valid, maps.truth))
    assert maps.parity == "physical"
    assert np.all((xy[valid] >= 0) & (xy[valid] < 512))
    assert np.all((valid & (truth == -1)).sum(1) == 1)
    # no two stars closer than the merge distance (before noise)
    for b in range(32):
        p = xy[b][valid[b] & (truth[b] >= 0)]
        d = np.hypot(*(p[:, None] - p[None]).transpose(2, 0, 1)) + np.eye(len(p)) * 1e9
        assert d.min() >= 2.0 - 1e-3
    # reprojection: a true star's pixel position follows from the boresight and roll
    b = 0
    bore = np.asarray(maps.info["boresight"][b], dtype=np.float64)
    sel = np.where(valid[b] & (truth[b] >= 0))[0]
    v = np.asarray(db12.unit_vectors, dtype=np.float64)[truth[b][sel] - 1]
    # distance from the frame centre is f * tan(angle to the boresight)
    f = float(maps.info["f_px"][b])
    ang = np.arccos(np.clip(v @ bore, -1, 1))
    r_px = np.hypot(xy[b][sel, 0] - 256, xy[b][sel, 1] - 256)
    np.testing.assert_allclose(r_px, f * np.tan(ang), atol=0.05 + 2.0)  # merges move a few


def test_overflow_is_an_error(db12):
    with pytest.raises(ValueError, match="n_max=5"):
        mj.simulate(db12, 0, n_maps=4, n_max=5)


@pytest.mark.parametrize("kw", [dict(sigma=-1), dict(phi=1.5), dict(n_maps=0), dict(protocol="x"),
                                dict(sigma=True)])
def test_bad_arguments(db12, kw):
    args = dict(n_maps=2) | kw
    with pytest.raises(ValueError):
        mj.simulate(db12, 0, **args)
