import jax
import numpy as np
import pytest

import mvdt_jax as mj
from mvdt_jax.config import IMPROVED


def _np(res):
    return jax.tree_util.tree_map(np.asarray, res)


@pytest.fixture(scope="module")
def noisy(db12):
    return mj.simulate(db12, 31, n_maps=64, sigma=2, phi=2, n_max=88)


@pytest.mark.slow
def test_improved_beats_faithful_with_false_and_missing_stars(db12, noisy):
    f = mj.evaluate(mj.identify(db12, noisy.xy, noisy.valid, lam=10).labels, noisy.truth, noisy.valid)
    i = mj.evaluate(mj.identify(db12, noisy.xy, noisy.valid, lam=10, mode="improved").labels,
                    noisy.truth, noisy.valid)
    assert i["star_accuracy"] > f["star_accuracy"] + 0.05
    assert i["map_success"] >= 0.9 and i["wrong_id_rate"] <= 0.005


def test_improved_labels_are_one_to_one(db12, noisy):
    lab = _np(mj.identify(db12, noisy.xy, noisy.valid, lam=10, mode="improved")).labels
    for row in lab:
        ids = row[row >= 0]
        assert len(ids) == len(set(ids))


# ------------------------------------------------------------------ each improved-mode switch turned off
#
# Eight small hand-made maps (built from the catalog, not simulated: the kind of map is what matters;
# each map's own seed fixes its rotation, noise and point order), on each of which a switch's effect is
# known. The time is the compilations (one per configuration, whatever the input's size; the maps run
# in milliseconds), so a switch whose effect is read from outputs that another switch cannot change
# shares that switch's configuration: 5 compilations instead of 8 (the default and 7 switches).
#   - verify_top is read from the winning hypothesis (score, ref_index), which refine, run after the
#     winner is chosen, cannot change; refine from the labels of maps whose winner verify_top=0 leaves
#     as it is (all but the random map 4, as its check asserts);
#   - reference="random" is read from which points the winners are (only the reference rule decides
#     which points are references); skip=False from maps 2, 3 and 6, which have <= λ points (all of
#     them references under any rule);
#   - reject decides only whether a map's winner is kept: with reject=False maps 2 and 6 (which the
#     default accepts) show n_cand=1's weaker winner, kept, and maps 4 and 5 show reject's effect under
#     either n_cand (4: random points, any winner labels some; 5: four exact stars).
SWITCH_LAM = 12  # below the size of the squares and the random map, so that the reference rule matters
SWITCH_N = 24
SWITCH_MAPS = (
    ("square", 300, 0.0),   # 0: the stars of a 12 deg square field, its centre star removed (15 points)
    ("square", 630, 0.0),   # 1: the same (23 points)
    ("six", 355, 0.02),     # 2: a guide star and its 5 nearest neighbours, 2 % position noise
    ("skip", 291, 0.0),     # 3: a guide star and its 2nd..6th neighbours: the nearest is missing
    ("random", 3, 0.0),     # 4: 20 uniformly random points: no star at all
    ("four", 0, 0.0),       # 5: a guide star and its 3 nearest neighbours: fewer than min_matches
    ("six", 2355, 0.05),    # 6: as 2, 5 % noise
    ("square", 2400, 0.0),  # 7: as 0 (21 points)
)
SQUARES = [0, 1, 7]
BIG = [0, 1, 4, 7]  # more than SWITCH_LAM points
SWITCH_KINDS = ("square", "six", "random", "skip", "four")  # the first word of a map's seed
SHARED = {  # switch -> the configuration it is read from
    "reference": {"reference": "random", "skip": False}, "skip": {"reference": "random", "skip": False},
    "n_cand": {"n_cand": 1, "reject": False}, "reject": {"n_cand": 1, "reject": False},
    "verify_top": {"verify_top": 0, "refine": False}, "refine": {"verify_top": 0, "refine": False},
    "one_to_one": {"one_to_one": False, "refine": False},
}


def _switch_map(contest, db, kind, star, noise):
    """``(xy [n, 2], truth [n])`` of one map of ``SWITCH_MAPS`` (tangent-plane units x 1000)."""
    rng = np.random.default_rng([SWITCH_KINDS.index(kind), star, round(noise * 1000)])
    h = np.tan(np.radians(6.0))
    if kind == "random":
        xy = rng.uniform(-h, h, (20, 2))
        return (1000 * xy[rng.permutation(20)]).astype(np.float32), np.full(20, -1)
    from mvdt_jax.database import neighbourhoods

    (idx,), (xy,) = neighbourhoods(np.asarray(contest.unit_vectors, np.float64), np.array([star]), db.r_max)
    th = rng.uniform(0, 2 * np.pi)
    xy = xy @ np.array([[np.cos(th), np.sin(th)], [-np.sin(th), np.cos(th)]])  # by distance, star first
    keep = {"square": np.flatnonzero(np.all(np.abs(xy) <= h, axis=1))[1:], "six": np.arange(6),
            "skip": np.array([0, 2, 3, 4, 5, 6]), "four": np.arange(4)}[kind]
    xy, idx = xy[keep], idx[keep]
    scale = noise * np.linalg.norm(xy[1] - xy[0]) if kind != "square" else noise  # relative to |M0 C1|
    xy = xy + rng.normal(0, scale, xy.shape)
    order = rng.permutation(len(xy))
    return (1000 * xy[order]).astype(np.float32), contest.ids[idx[order]]


@pytest.fixture(scope="module")
def switch_maps(contest, db12):
    xy = np.zeros((len(SWITCH_MAPS), SWITCH_N, 2), np.float32)
    valid = np.zeros((len(SWITCH_MAPS), SWITCH_N), bool)
    truth = np.full((len(SWITCH_MAPS), SWITCH_N), -1)
    for b, spec in enumerate(SWITCH_MAPS):
        p, t = _switch_map(contest, db12, *spec)
        xy[b, :len(p)], valid[b, :len(p)], truth[b, :len(p)] = p, True, t
    return xy, valid, truth


@pytest.fixture(scope="module")
def switched(db12, switch_maps):
    """``switched(**off)``: improved mode on ``SWITCH_MAPS`` with ``off`` (each configuration once)."""
    done = {}

    def run(**off):
        key = tuple(sorted(off.items()))
        if key not in done:
            ident = mj.MVDT.improved(SWITCH_LAM, **off)
            done[key] = _np(mj.solve(ident, db12, switch_maps[0], switch_maps[1]))
        return done[key]
    return run


@pytest.fixture(scope="module")
def switch_base(switched, switch_maps):
    """The default improved mode on ``SWITCH_MAPS``, which every switch is compared with."""
    res = switched()
    assert list(np.flatnonzero(_correct(res, switch_maps))) == [0, 1, 2, 3, 6, 7]
    assert np.all(res.labels[[4, 5]] == -1) and not res.identified[[4, 5]].any()
    assert not _duplicates(res.labels).any()
    return res


def _correct(res, maps):
    return np.all((res.labels == maps[2]) | ~maps[1], axis=1) & res.identified


def _wrong(res, maps):
    return np.sum((res.labels >= 0) & (res.labels != maps[2]) & maps[1], axis=1)


def _changed(res, base):
    return list(np.flatnonzero(np.any(res.labels != base.labels, axis=1)))


def _duplicates(labels):
    return np.array([len(set(row[row >= 0])) < np.sum(row >= 0) for row in labels])


def _central(maps, b):
    """The SWITCH_LAM valid points of map ``b`` nearest the centroid of its valid points (centre first)."""
    xy, valid = maps[0][b], maps[1][b]
    d = np.where(valid, np.sum((xy - xy[valid].mean(0)) ** 2, axis=1), np.inf)
    return set(np.argsort(d, kind="stable")[:SWITCH_LAM].tolist())


def _check_reference(res, maps, base, switched):
    assert [b for b in range(len(SWITCH_MAPS)) if maps[1][b].sum() > SWITCH_LAM] == BIG
    # centre first: every winning reference is one of the λ points nearest the centroid; random
    # references (keyed draws) let a winner be any point
    assert all(base.ref_index[b] in _central(maps, b) for b in BIG)
    assert any(res.ref_index[b] not in _central(maps, b) for b in BIG)
    assert _correct(res, maps)[SQUARES].all()


def _check_skip(res, maps, base, switched):
    # map 3's reference has lost its nearest neighbour: only the one-missing-neighbour views match it
    # (the noisy maps 2 and 6 need them too: the noise reorders their reference's neighbours)
    assert _changed(res, base) == [2, 3, 6]
    assert not res.identified[[2, 3, 6]].any() and np.all(res.labels[[2, 3, 6]] == -1)


def _check_n_cand(res, maps, base, switched):
    # the noise puts the true guide star second or third in feature distance in the views that verify
    # all 6 points of maps 2 and 6; with only the nearest candidate verified the best hypothesis labels
    # fewer points (kept: reject is off), wrong ones on map 2, and neither map is identified right
    n_res, n_base = np.sum(res.labels >= 0, axis=1), np.sum(base.labels >= 0, axis=1)
    assert np.all(n_res[[2, 6]] < n_base[[2, 6]]) and not _correct(res, maps)[[2, 6]].any()
    assert _wrong(res, maps)[2] > 0
    assert all(b in (2, 4, 5, 6) for b in _changed(res, base))


def _check_reject(res, maps, base, switched):
    assert set(_changed(res, base)) - {2, 6} == {4, 5} and res.identified[[4, 5]].all()  # 2, 6: n_cand's
    # random points: some hypothesis always verifies a few of them; rejection turns those wrong ids
    # (every id is wrong: the truth is all -1) into -1
    assert np.all(maps[2][4] == -1) and _wrong(res, maps)[4] >= 2
    # four true stars: correct, but fewer than min_matches (a wrong hypothesis fits 4 points too often)
    assert _correct(res, maps)[5] and np.sum(res.labels[5] >= 0) == 4 < mj.MVDTConfig().min_matches


def _check_verify_top(res, maps, base, switched):
    # verifying every hypothesis instead of the 64 with the smallest s can only find a winner with
    # more verified points and so a larger s, or the same winner
    assert np.all(res.score >= base.score - 1e-5 * np.abs(base.score))
    same = np.isclose(res.score, base.score, rtol=1e-5)
    assert np.all(res.ref_index[same] == base.ref_index[same])
    # on the random map the winner lies outside those 64 (it is refused either way)
    assert list(np.flatnonzero(~same)) == [4] and res.score[4] > base.score[4]


def _check_refine(res, maps, base, switched):
    # without the camera fit + relabel only the winning reference's neighbourhood (within r_max of it:
    # a disc that an off-centre winner does not cover) is labelled: a subset of the refined labels
    assert _changed(res, base) == [0, 1, 2, 6, 7]
    assert np.all((res.labels == base.labels) | (res.labels == -1))
    n_res, n_base = np.sum(res.labels >= 0, axis=1), np.sum(base.labels >= 0, axis=1)
    assert np.all(n_res[[0, 1, 2, 6, 7]] < n_base[[0, 1, 2, 6, 7]])


def _check_one_to_one(res, maps, base, switched):
    # refine's relabelling is one-to-one by itself (mutual nearest), so one_to_one shows on the
    # verification labels: without it two stars in one box both get the id of the brighter one
    one = switched(**SHARED["refine"])  # refine off, one_to_one on
    assert not _duplicates(one.labels).any() and not _wrong(one, maps).any()
    assert list(np.flatnonzero(_duplicates(res.labels))) == SQUARES
    assert list(np.flatnonzero(_wrong(res, maps))) == SQUARES


SWITCH_CHECKS = {"reference": _check_reference, "n_cand": _check_n_cand, "one_to_one": _check_one_to_one,
                 "refine": _check_refine, "reject": _check_reject, "skip": _check_skip,
                 "verify_top": _check_verify_top}


@pytest.mark.slow
@pytest.mark.parametrize("switch", sorted(set(IMPROVED) - {"chunk", "buckets"}))
def test_each_switch_can_be_turned_off(switch_maps, switch_base, switched, switch):
    """Each switch of IMPROVED (but chunk and buckets, which change no label) off changes what it is
    for, on the maps of ``SWITCH_MAPS`` where that is known (a switch added to IMPROVED needs a check)."""
    assert SHARED[switch][switch] != IMPROVED[switch]
    SWITCH_CHECKS[switch](switched(**SHARED[switch]), switch_maps, switch_base, switched)


@pytest.mark.slow
def test_sensor_attitude_and_scale_are_recovered(db12):
    maps = mj.simulate(db12, 4, n_maps=24, protocol="sensor", noise_px=0.3, width_px=1024)
    res = _np(mj.identify(db12, maps.xy, maps.valid, mode="improved", camera=mj.Camera(centre_px=(512, 512))))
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


@pytest.mark.slow
def test_all_false_stars_are_rejected(db12):
    rng = np.random.default_rng(1)
    xy = rng.uniform(-0.15, 0.15, size=(32, 25, 2)).astype(np.float32)
    res = _np(mj.identify(db12, xy, mode="improved"))
    assert res.identified.mean() <= 0.05
    assert (res.labels >= 0).mean() <= 0.01


@pytest.mark.slow
def test_improved_is_rotation_invariant(db12, noisy):
    base = _np(mj.identify(db12, noisy.xy, noisy.valid, mode="improved"))
    th = 2.1
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]], np.float32)
    res = _np(mj.identify(db12, 2.5 * np.asarray(noisy.xy) @ rot.T, noisy.valid, mode="improved"))
    assert np.mean(np.all(res.labels == base.labels, axis=1)) >= 0.95


@pytest.mark.slow
def test_faithful_also_reports_an_attitude(db12):
    maps = mj.simulate(db12, 6, n_maps=8, protocol="sensor", noise_px=0.0)
    res = _np(mj.identify(db12, maps.xy, maps.valid))
    assert res.attitude_ok.mean() >= 0.75
    assert np.all(np.isnan(res.ra_deg[~res.attitude_ok]))
    assert np.all(np.isfinite(res.quaternion[res.attitude_ok]))


@pytest.mark.slow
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
        lab = np.asarray(mj.solve(mj.MVDT.of(mode="improved", skip=skip), db12, pts).labels)
        solved[skip] = np.all(lab == truth, axis=1).mean()
    assert solved[True] >= 0.95 and solved[False] <= 0.6


@pytest.mark.parametrize("focal", [-1.0, 0.0, float("nan"), [1.0, 2.0, 3.0]])
def test_bad_focal_is_a_clear_error(db12, focal):
    xy = np.zeros((2, 8, 2), np.float32)
    with pytest.raises(ValueError, match="focal"):
        mj.identify(db12, xy, mode="improved", camera=mj.Camera(focal_px=focal))
