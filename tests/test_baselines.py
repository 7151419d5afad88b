"""In-project baselines (GMV, Pyramid, STOD, SISS) and the peer adapters (tetra3rs, cedar-solve).

Small cases only: a handful of maps cut to at most 14 stars, so that every jitted kernel compiles
for one bucket size. Known answers on clean maps; NumPy references for the GMV votes and the
Pyramid geometry; robustness / failure properties the descriptions state; the batched interface
(single map, padding, errors). Peer adapters run only when the extra is installed.
"""

from __future__ import annotations

import numpy as np
import pytest

import mvdt_jax as mj
from mvdt_jax.baselines import common, gmv, pyramid, siss, stod
from mvdt_jax.peers import common as peer_common

N_KEEP = 14  # stars kept per map: one bucket (16) for every kernel


def _cut(maps, n_keep=N_KEEP):
    """Keep the ``n_keep`` valid points nearest the frame centre: a clean map of a smaller circle
    (no star missing inside it), so every kernel compiles for one bucket size."""
    xy = np.asarray(maps.xy, np.float64)
    centre = 512.0 if maps.info.get("f_px") is not None else 0.0  # sensor frames: 1024 px, centre (512, 512)
    r = np.where(np.asarray(maps.valid), np.hypot(xy[..., 0] - centre, xy[..., 1] - centre), np.inf)
    rank = np.argsort(np.argsort(r, axis=1, kind="stable"), axis=1)
    valid = np.asarray(maps.valid) & (rank < n_keep)
    truth = np.where(valid, np.asarray(maps.truth), -1)
    return np.asarray(maps.xy), valid, truth


@pytest.fixture(scope="module")
def paper_clean(db12):
    maps = mj.simulate(db12, 11, n_maps=6, protocol="paper", sigma=0, phi=0)
    xy, valid, truth = _cut(maps)
    return xy, valid, truth, np.asarray(maps.info["scale"])


@pytest.fixture(scope="module")
def paper_noisy(db12):
    maps = mj.simulate(db12, 12, n_maps=6, protocol="paper", sigma=2, phi=0)
    xy, valid, truth = _cut(maps)
    return xy, valid, truth, np.asarray(maps.info["scale"])


@pytest.fixture(scope="module")
def sensor_clean(db12):
    maps = mj.simulate(db12, 13, n_maps=4, protocol="sensor", sigma=0, phi=0)
    xy, valid, truth = _cut(maps)
    return xy, valid, truth, np.asarray(maps.info["f_px"])


@pytest.fixture(scope="module")
def dbs(contest):
    return {
        "gmv": gmv.build_gmv_database(contest, 12.0),
        "pyramid": pyramid.build_pyramid_database(contest, 12.0),
        "stod": stod.build_stod_database(contest, 12.0),
        "siss": siss.build_siss_database(contest, 12.0),
    }


MODULES = {"gmv": gmv, "pyramid": pyramid, "stod": stod, "siss": siss}


def _eval(res, truth, valid):
    return mj.evaluate(res.labels, truth, valid)


# ---------------------------------------------------------------------------------------------- tables


def test_tables_match_brute_force(small_cat):
    t = common.build_tables(small_cat, 12.0)
    uv = np.asarray(small_cat.unit_vectors, np.float64)
    d = common.angle_np(uv[:, None], uv[None, :])
    iu, ju = np.triu_indices(len(uv), 1)
    close = d[iu, ju] <= t.max_pair_rad
    assert t.n_pairs == int(close.sum())
    assert np.all(np.diff(np.asarray(t.pair_dist)) >= 0)
    np.testing.assert_allclose(np.asarray(t.pair_dist), np.sort(d[iu, ju][close]), atol=1e-7)
    # neighbour lists: the star first, then its neighbours nearest first
    nbr = np.asarray(t.nbr_index)
    assert np.all(nbr[:, 0] == np.arange(len(uv)))
    k = 7
    row = nbr[k][nbr[k] >= 0][1:]
    want = np.argsort(d[k])[1 : 1 + len(row)]
    assert set(row) == set(want[d[k, want] <= t.max_pair_rad])
    assert t.pair_table_bytes() == t.n_pairs * 8


def test_window_size_covers_every_query(small_cat):
    t = common.build_tables(small_cat, 12.0)
    tol = 1e-3
    w = common.window_size(t, tol)
    dist = np.asarray(t.pair_dist, np.float64)
    q = np.random.default_rng(0).uniform(0, t.max_pair_rad, 200)
    n = np.searchsorted(dist, q + tol, side="right") - np.searchsorted(dist, q - tol, side="left")
    assert n.max() <= w and w % 16 == 0


def test_wahba_recovers_rotation():
    rng = np.random.default_rng(1)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    cat = rng.normal(size=(6, 3))
    cat /= np.linalg.norm(cat, axis=1, keepdims=True)
    obs = cat @ q.T
    import jax.numpy as jnp

    r = common.wahba(jnp.asarray(obs, jnp.float32), jnp.asarray(cat, jnp.float32), jnp.ones(6, jnp.float32))
    np.testing.assert_allclose(np.asarray(r), q, atol=1e-5)
    np.testing.assert_allclose(pyramid.wahba_np(obs, cat), q, atol=1e-10)


def test_observed_geometry_paper_and_sensor(db12, contest):
    maps = mj.simulate(db12, 5, n_maps=2, protocol="sensor", sigma=0, phi=0)
    f = np.asarray(maps.info["f_px"])
    g = common.observed_geometry(
        np.asarray(maps.xy), np.asarray(maps.valid), f_px=f, width_px=1024
    )
    # angles between observed vectors equal the catalog angles of the true stars (0.5 px noise)
    v, ok, truth = g.vectors[0], g.valid[0], np.asarray(maps.truth)[0]
    idx = np.nonzero(ok & (truth >= 0))[0][:6]
    uv = np.asarray(contest.unit_vectors, np.float64)
    pos = {int(i): k for k, i in enumerate(np.asarray(contest.ids))}
    c = uv[[pos[int(t)] for t in truth[idx]]]
    obs = common.angle_np(v[idx][:, None], v[idx][None, :])
    cat = common.angle_np(c[:, None], c[None, :])
    assert np.abs(obs - cat).max() < 4.0 / f[0]
    assert np.all(g.edge_tan[0][ok] >= -1e-6)
    with pytest.raises(ValueError, match="exactly one"):
        common.observed_geometry(np.asarray(maps.xy), np.asarray(maps.valid))
    with pytest.raises(ValueError, match="width_px"):
        common.observed_geometry(np.asarray(maps.xy), np.asarray(maps.valid), f_px=f)


# ---------------------------------------------------------------------------------------------- known answers


@pytest.mark.parametrize("name", ["gmv", "pyramid", "stod", "siss"])
def test_clean_paper_maps_known_answer(name, dbs, paper_clean):
    xy, valid, truth, scale = paper_clean
    res = MODULES[name].identify(dbs[name], xy, valid, scale=scale)
    assert res.labels.shape == valid.shape and res.labels.dtype == np.int32
    assert np.all(res.labels[~valid] == -1)  # padding never labelled
    e = _eval(res, truth, valid)
    assert e["n_wrong"] == 0
    if name == "stod":  # needs a reference whose whole pattern circle is inside the frame
        assert e["map_success"] >= 0.5
        ok = res.identified
        assert np.all((res.labels == truth)[ok] | ~valid[ok])
    else:
        assert e["star_accuracy"] == 1.0


@pytest.mark.parametrize("name", ["gmv", "pyramid", "siss"])
def test_false_stars_are_rejected(name, dbs, paper_noisy):
    xy, valid, truth, scale = paper_noisy
    res = MODULES[name].identify(dbs[name], xy, valid, scale=scale)
    e = _eval(res, truth, valid)
    assert e["n_wrong"] == 0 and e["star_accuracy"] >= 0.95
    assert np.all(res.labels[valid & (truth < 0)] == -1)


@pytest.mark.parametrize("name", ["gmv", "pyramid", "siss", "stod"])
def test_sensor_frames_with_true_focal_length(name, dbs, sensor_clean):
    xy, valid, truth, f = sensor_clean
    res = MODULES[name].identify(dbs[name], xy, valid, f_px=f, width_px=1024)
    e = _eval(res, truth, valid)
    assert e["n_wrong"] == 0
    if name == "pyramid":
        assert e["star_accuracy"] == 1.0
    # the mirror image (wrong parity) cannot give the true identities
    res2 = MODULES[name].identify(dbs[name], xy, valid, f_px=f, width_px=1024, parity="mirrored")
    assert _eval(res2, truth, valid)["n_correct"] <= int((valid & (truth < 0)).sum()) + int(
        (res2.labels < 0).sum()
    )


def test_single_map_interface(dbs, paper_clean):
    xy, valid, truth, scale = paper_clean
    for name in ("pyramid", "gmv"):
        res = MODULES[name].identify(dbs[name], xy[0], valid[0], scale=scale[0])
        assert res.labels.shape == valid[0].shape and np.ndim(res.identified) == 0
        batch = MODULES[name].identify(dbs[name], xy[:2], valid[:2], scale=scale[:2])
        np.testing.assert_array_equal(res.labels, batch.labels[0])


def test_storage_bytes(dbs):
    for db in dbs.values():
        assert db.nbytes() > 0
    assert dbs["gmv"].nbytes() == dbs["gmv"].tables.n_pairs * 8
    assert dbs["stod"].nbytes() < dbs["gmv"].nbytes()


# ---------------------------------------------------------------------------------------------- references


def test_gmv_votes_match_numpy(dbs, paper_clean):
    import jax.numpy as jnp

    xy, valid, truth, scale = paper_clean
    g = common.observed_geometry(xy[:1], valid[:1], scale=scale[:1], fov_deg=12.0)
    n = int(valid[0].sum())
    v = g.vectors[0][valid[0]][:n]
    db = dbs["gmv"]
    assign, vmax, vv = gmv.votes_numpy(db, v, np.ones(n, bool), g.tol)
    iu, ju = np.triu_indices(n, 1)
    d = common.angle_jnp(jnp.asarray(v[iu]), jnp.asarray(v[ju]))
    pok = d <= db.tables.max_pair_rad + g.tol
    w = common.window_size(db.tables, g.tol)
    votes = np.asarray(
        gmv._votes_scatter(d, pok, jnp.asarray(iu), jnp.asarray(ju), n, db.tables, jnp.float32(g.tol), w)
    )
    np.testing.assert_array_equal(votes.max(axis=1), vmax)
    np.testing.assert_array_equal(votes.argmax(axis=1), assign)
    # the quantised dense count agrees on the winners (at a pixel-sized tolerance, where it is used:
    # its table has max_pair / step rows)
    tol = 4e-4
    step = 0.25 * tol
    dense = np.asarray(
        gmv._votes_dense(
            d,
            pok,
            jnp.asarray(iu),
            jnp.asarray(ju),
            n,
            db.cumulative_counts(step),
            jnp.float32(tol),
            jnp.float32(step),
        )
    )
    wide = np.asarray(
        gmv._votes_scatter(
            d,
            pok,
            jnp.asarray(iu),
            jnp.asarray(ju),
            n,
            db.tables,
            jnp.float32(tol),
            common.window_size(db.tables, tol),
        )
    )
    np.testing.assert_array_equal(dense.argmax(axis=1), wide.argmax(axis=1))
    assert np.abs(dense - wide).max() <= 4  # edges move by <= step / 2: a few pairs per star
    # on a clean map every star's top vote is its true identity
    ids = np.asarray(db.tables.ids)
    np.testing.assert_array_equal(ids[assign], truth[0][valid[0]][:n])
    assert np.all(vv >= 2)


def test_gmv_dense_method_agrees_with_scatter(dbs, paper_noisy):
    xy, valid, truth, scale = paper_noisy
    kw = dict(scale=scale[:3], tol=4e-4)  # a pixel-sized tolerance (dense is meant for it)
    a = gmv.identify(dbs["gmv"], xy[:3], valid[:3], method="scatter", **kw)
    b = gmv.identify(dbs["gmv"], xy[:3], valid[:3], method="dense", **kw)
    ea, eb = _eval(a, truth[:3], valid[:3]), _eval(b, truth[:3], valid[:3])
    assert ea["n_wrong"] == eb["n_wrong"] == 0
    # (the votes agree to a few per star, see above; a near-tie can still flip a whole map)
    assert common.window_size(dbs["gmv"].tables, 4e-4) > 256  # "auto" takes dense at this tolerance
    with pytest.raises(ValueError, match="method"):
        gmv.identify(dbs["gmv"], xy[:1], valid[:1], scale=scale[:1], method="fast")


def test_pyramid_triples_and_candidates(dbs, paper_clean):
    assert pyramid.mortari_triples(5, 100)[:4] == [(0, 1, 2), (1, 2, 3), (2, 3, 4), (0, 1, 3)]
    n = 9
    t = pyramid.mortari_triples(n, 10_000)
    assert len(t) == n * (n - 1) * (n - 2) // 6 and len(set(t)) == len(t)
    xy, valid, truth, scale = paper_clean
    g = common.observed_geometry(xy[:1], valid[:1], scale=scale[:1], fov_deg=12.0)
    idx = np.nonzero(valid[0])[0][:3]
    v = g.vectors[0][idx].astype(np.float64)
    a, b, c = pyramid.candidate_triangles(dbs["pyramid"].host, v[0], v[1], v[2], g.tol)
    ids = dbs["pyramid"].host["ids"]
    want = tuple(truth[0][idx])
    found = list(zip(ids[a], ids[b], ids[c], strict=True))
    assert want in found
    # handedness: the mirrored triangle is not a candidate
    vm = v * np.array([1.0, -1.0, 1.0])
    a2, b2, c2 = pyramid.candidate_triangles(dbs["pyramid"].host, vm[0], vm[1], vm[2], g.tol)
    assert want not in list(zip(ids[a2], ids[b2], ids[c2], strict=True))


def test_stod_fails_on_a_missing_neighbour_as_described(dbs, db12):
    """STOD keys its database by the neighbour count: removing one true neighbour of every
    reference candidate inside its pattern circle breaks the match (Sun & Zhou Sec. 5.2.2)."""
    maps = mj.simulate(db12, 21, n_maps=4, protocol="paper", sigma=0, phi=0)
    xy, valid, truth = _cut(maps, 16)
    scale = np.asarray(maps.info["scale"])
    db = dbs["stod"]
    base = stod.identify(db, xy, valid, scale=scale, n_refs=1)
    g = common.observed_geometry(xy, valid, scale=scale, fov_deg=12.0)
    valid2 = valid.copy()
    for m in range(len(valid)):  # drop the nearest neighbour of the centre-most star
        ok = np.nonzero(valid[m])[0]
        r = ok[np.argmin((g.tan_xy[m, ok] ** 2).sum(-1))]
        d = common.angle_np(g.vectors[m, r], g.vectors[m, ok])
        d[ok == r] = np.inf
        valid2[m, ok[np.argmin(d)]] = False
    cut = stod.identify(db, xy, valid2, scale=scale, n_refs=1)
    assert base.identified.sum() >= 1
    assert cut.identified.sum() < base.identified.sum() or cut.identified.sum() == 0


# ---------------------------------------------------------------------------------------------- peers


def test_brightness_order():
    valid = np.array([[True, True, True, False]])
    truth = np.array([[5, -1, 7, -1]])
    mags = {5: 3.0, 7: 1.0}
    orders, m = peer_common.brightness_order(
        valid, truth, np.vectorize(mags.get, otypes=[float]), np.random.default_rng(0)
    )
    assert orders[0][0] == 2 and set(orders[0]) == {0, 1, 2}
    assert 1.0 <= m[0][list(orders[0]).index(1)] <= 3.0
    with pytest.raises(ValueError):
        peer_common.peer_available("astrometry.net")


@pytest.mark.skipif(not peer_common.peer_available("tetra3rs"), reason="tetra3rs not installed (peers extra)")
@pytest.mark.parametrize("order", ["random", "brightest"])
def test_tetra3rs_adapter(contest, db12, order, tmp_path, monkeypatch):
    from mvdt_jax.peers import tetra3rs_adapter as ta

    monkeypatch.setenv("MVDT_PEER_CACHE", str(tmp_path))
    tdb = ta.build_tetra3rs_database(contest, 12.0)
    assert tdb.nbytes() > 0
    maps = mj.simulate(db12, 31, n_maps=4, protocol="sensor", sigma=1, phi=0)
    r = ta.solve(
        tdb,
        np.asarray(maps.xy),
        np.asarray(maps.valid),
        width_px=1024,
        order=order,
        truth=np.asarray(maps.truth),
    )
    e = mj.evaluate(r.labels, np.asarray(maps.truth), np.asarray(maps.valid))
    assert e["n_wrong"] == 0 and r.identified.sum() >= 3
    assert np.all(r.labels[~np.asarray(maps.valid)] == -1)
    with pytest.raises(ValueError, match="order"):
        ta.solve(tdb, np.asarray(maps.xy), np.asarray(maps.valid), width_px=1024, order="faintest")


@pytest.mark.skipif(
    not peer_common.peer_available("cedar-solve"),
    reason="cedar-solve environment not set up (.venv-cedar or $MVDT_CEDAR_PYTHON)",
)
def test_cedar_adapter(contest, db12):
    from mvdt_jax.peers import cedar_adapter as ca

    cdb = ca.build_cedar_database(contest, 12.0)
    maps = mj.simulate(db12, 32, n_maps=3, protocol="sensor", sigma=0, phi=0)
    r = ca.solve(
        cdb,
        np.asarray(maps.xy),
        np.asarray(maps.valid),
        width_px=1024,
        order="brightest",
        truth=np.asarray(maps.truth),
    )
    e = mj.evaluate(r.labels, np.asarray(maps.truth), np.asarray(maps.valid))
    assert e["n_wrong"] == 0 and r.identified.sum() >= 2


# ---------------------------------------------------------------------------------------------- compare.py


def _compare_cfg(overrides):
    from hydra import compose, initialize_config_dir

    from experiments.compare import CONF_DIR

    with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR), job_name="test"):
        return compose("compare", overrides=list(overrides))


@pytest.mark.slow
def test_compare_tiny_run_writes_records_tables_and_figure(tmp_path):
    from experiments import compare, records

    algs = "[pyramid,tetra3rs]" if peer_common.peer_available("tetra3rs") else "[pyramid]"
    cfg = _compare_cfg(
        [
            f"algorithms={algs}",
            "fovs=[12]",
            "n_maps=4",
            "cells=[[0,0],[1,0]]",
            "latency_repeats=1",
            "report=false",
            f"results_dir={tmp_path}",
            "peer_orders=[brightest]",
        ]
    )
    s = compare.validate(cfg)
    assert s.records_dir == tmp_path / "records" / "compare" and s.cells == ((0, 0), (1, 0))
    out = compare.run_compare(cfg)
    n_peer = 2 if "tetra3rs" in algs else 0  # sensor protocol only
    assert len(out) == 2 * 2 + n_peer
    recs = records.load_records(s.records_dir)
    assert len(recs) == len(out)
    pyr = [r for r in recs if r["algorithm"] == "Pyramid"]
    assert all(r["scale_given"] and r["star_accuracy"] > 0.9 and r["db_bytes"] > 0 for r in pyr)
    assert any(r["latency_s"] is not None for r in pyr)
    written = compare.write_outputs(tmp_path)
    md = (tmp_path / "tables" / "compare_fov12.md").read_text()
    assert "Pyramid †" in md and "paper protocol" in md and "sensor protocol" in md
    # no times: the cells and algorithms ran at different times, so their times do not compare (perf.md
    # has times measured in one run)
    heads = [ln for ln in md.splitlines() if ln.startswith("| algorithm")]
    assert heads and not any("time" in h or "latency" in h for h in heads)
    assert "No time or latency column" in md and "`perf.md`" in md
    import pandas as pd

    csv = pd.read_csv(tmp_path / "tables" / "compare.csv")
    assert len(csv) == len(recs) and "star_accuracy" in csv.columns and "timestamp" in csv.columns
    assert not {"time_per_map_s", "latency_s", "compile_s"} & set(csv.columns)
    assert (tmp_path / "figures" / "compare_false_missing.png").stat().st_size > 1000
    assert len(written) == 3
    again = compare.run_compare(cfg)  # resumed: nothing recomputed
    assert sorted(r["timestamp"] for r in again) == sorted(r["timestamp"] for r in out)


def test_compare_rejects_bad_values():
    from experiments import compare

    for bad, match in (
        (["algorithms=[gmv,astrometry]"], "algorithms"),
        (["protocols=[lab]"], "protocols"),
        (["cells=[[0]]"], "cells"),
        (["+n_maps_for.foo=3"], "n_maps_for"),
        (["peer_orders=[faintest]"], "peer_orders"),
    ):
        with pytest.raises(compare.CompareError, match=match):
            compare.validate(_compare_cfg(bad))
