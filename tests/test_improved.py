import jax
import numpy as np
import pytest

import mvdt_jax as mj
from mvdt_jax.identify import IMPROVED


def _np(res):
    return jax.tree_util.tree_map(np.asarray, res)


@pytest.fixture(scope="module")
def noisy(db12):
    return mj.simulate(db12, 31, n_maps=64, sigma=2, phi=2, n_max=88)


def test_improved_beats_faithful_with_false_and_missing_stars(db12, noisy):
    f = mj.evaluate(mj.identify(db12, noisy.xy, noisy.valid, lam=10).labels, noisy.truth, noisy.valid)
    i = mj.evaluate(mj.identify(db12, noisy.xy, noisy.valid, lam=10, mode="improved").labels,
                    noisy.truth, noisy.valid)
    assert i["star_accuracy"] > f["star_accuracy"] + 0.05
    assert i["map_success"] >= 0.9 and i["wrong_id_rate"] <= 0.005


def test_improved_labels_are_one_to_one(db12, noisy):
    lab = _np(mj.identify(db12, noisy.xy, noisy.valid, mode="improved", lam=10)).labels
    for row in lab:
        ids = row[row >= 0]
        assert len(ids) == len(set(ids))


@pytest.mark.parametrize("switch", sorted(set(IMPROVED) - {"chunk", "buckets"}))
def test_each_switch_can_be_turned_off(db12, noisy, switch):
    off = {"reference": "random", "n_cand": 1, "verify_top": 0}.get(switch, False)
    off = {switch: off}
    res = _np(mj.identify(db12, noisy.xy[:8], noisy.valid[:8], lam=10, mode="improved", **off))
    assert res.labels.shape == (8, noisy.xy.shape[1])


def test_sensor_attitude_and_scale_are_recovered(db12):
    maps = mj.simulate(db12, 4, n_maps=24, protocol="sensor", noise_px=0.3, width_px=1024)
    res = _np(mj.identify(db12, maps.xy, maps.valid, mode="improved", optical_centre=(512, 512)))
    ok = res.identified
    assert ok.mean() >= 0.9
    bore = np.asarray(maps.info["boresight"], dtype=np.float64)
    bore /= np.linalg.norm(bore, axis=1, keepdims=True)  # float32 -> exact unit vectors
    fit = mj.geometry.radec_to_unit(res.ra_deg.astype(np.float64), res.dec_deg.astype(np.float64))
    sep_rad = np.arctan2(np.linalg.norm(np.cross(fit, bore), axis=1), np.sum(fit * bore, 1))
    sep_arcsec = np.degrees(sep_rad) * 3600
    assert np.all(sep_arcsec[ok] < 60)
    f_px = np.asarray(maps.info["f_px"])
    np.testing.assert_allclose(res.focal[ok], f_px[ok], rtol=5e-3)
    assert np.all(res.rms_arcsec[ok] < 30)  # 0.3 px noise is ~6 arcsec per axis at 12 deg / 1024 px
    m = mj.evaluate(res.labels, maps.truth, maps.valid)
    assert m["wrong_id_rate"] == 0


def test_all_false_stars_are_rejected(db12):
    rng = np.random.default_rng(1)
    xy = rng.uniform(-0.15, 0.15, size=(32, 25, 2)).astype(np.float32)
    res = _np(mj.identify(db12, xy, mode="improved"))
    assert res.identified.mean() <= 0.05
    assert (res.labels >= 0).mean() <= 0.01


def test_improved_is_rotation_invariant(db12, noisy):
    base = _np(mj.identify(db12, noisy.xy, noisy.valid, mode="improved"))
    th = 2.1
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]], np.float32)
    res = _np(mj.identify(db12, 2.5 * np.asarray(noisy.xy) @ rot.T, noisy.valid, mode="improved"))
    assert np.mean(np.all(res.labels == base.labels, axis=1)) >= 0.95


def test_faithful_also_reports_an_attitude(db12):
    maps = mj.simulate(db12, 6, n_maps=8, protocol="sensor", noise_px=0.0)
    res = _np(mj.identify(db12, maps.xy, maps.valid))
    assert res.attitude_ok.mean() >= 0.75
    assert np.all(np.isnan(res.ra_deg[~res.attitude_ok]))
    assert np.all(np.isfinite(res.quaternion[res.attitude_ok]))


def test_skip_views_identify_a_reference_whose_nearest_neighbour_is_missing(contest, db12):
    """Maps of one guide star and its 2nd..6th nearest neighbours (the nearest is missing, as when it
    lies outside the frame): the one-missing-neighbour views find them; without them most fail."""
    from mvdt_jax.database import neighbourhoods

    stars = np.arange(0, 4908, 97)[:30]
    idx, xy = neighbourhoods(np.asarray(contest.unit_vectors, np.float64), stars, db12.r_max)
    keep = [0, 2, 3, 4, 5, 6]
    pts = np.stack([x[keep] for x in xy]).astype(np.float32) * 1000.0  # any scale
    truth = np.stack([contest.ids[i[keep]] for i in idx])
    solved = {}
    for skip in (False, True):
        lab = np.asarray(mj.identify(db12, pts, mode="improved", skip=skip).labels)
        solved[skip] = np.all(lab == truth, axis=1).mean()
    assert solved[True] >= 0.95 and solved[False] <= 0.6


@pytest.mark.parametrize("focal", [-1.0, 0.0, float("nan"), [1.0, 2.0, 3.0]])
def test_bad_focal_is_a_clear_error(db12, focal):
    xy = np.zeros((2, 8, 2), np.float32)
    with pytest.raises(ValueError, match="focal"):
        mj.identify(db12, xy, mode="improved", focal=focal)
