"""The solver interface (mvdt_jax.solvers): every registry entry, reason codes, run options."""

import jax
import numpy as np
import pytest

import mvdt_jax as mj
from mvdt_jax import reasons
from mvdt_jax.solvers import SOLVERS, MapBatch, MapCamera, make_solver, pad_to

W_PX = 1024


@pytest.fixture(scope="module")
def sensor_maps(db12):
    return mj.simulate(db12, jax.random.PRNGKey(5), n_maps=6, protocol="sensor", sigma=1, phi=1,
                       width_px=W_PX)


def _camera(maps, **kw):
    return MapCamera(parity=maps.parity, width_px=W_PX, height_px=W_PX, **kw)


def _check_solution(sol, maps):
    b, n = maps.valid.shape
    assert sol.labels.shape == (b, n) and sol.labels.dtype == np.int32
    assert sol.n_matched.shape == sol.identified.shape == sol.reason.shape == (b,)
    assert np.all(sol.labels[~np.asarray(maps.valid)] == -1)
    assert np.all((sol.reason == reasons.IDENTIFIED) == sol.identified)
    assert np.all((sol.reason >= 0) & (sol.reason < len(reasons.REASONS)))
    np.testing.assert_array_equal(sol.n_matched, (sol.labels >= 0).sum(1))


# one entry per family in the fast tier (its kernels are tested on their own elsewhere); all in the slow one
FAST_ENTRIES = ("mvdt_improved", "gmv")


@pytest.mark.parametrize("solver_id", [
    k if k in FAST_ENTRIES else pytest.param(k, marks=pytest.mark.slow)
    for k, e in SOLVERS.items() if e.family != "peer"])
def test_every_entry_solves_sensor_maps(solver_id, contest, db12, sensor_maps):
    """Every MVDT-SI and baseline entry, on the same frames through the same call: labels of the right
    shape, a reason per map that agrees with ``identified``, and most stars right."""
    entry = SOLVERS[solver_id]
    solver = make_solver(solver_id, contest, 12.0, database=db12 if entry.family == "mvdt" else None)
    assert solver.name == entry.name and solver.database_bytes > 0
    camera = _camera(sensor_maps, centre_px=(W_PX / 2, W_PX / 2),
                     focal_px=np.asarray(sensor_maps.info["f_px"]))
    sol = solver.solve(MapBatch(sensor_maps.xy, sensor_maps.valid, key=1), camera)
    _check_solution(sol, sensor_maps)
    m = mj.evaluate(sol.labels, sensor_maps.truth, sensor_maps.valid)
    floor = 0.1 if solver_id == "svst_si" else 0.5  # SVST-SI: one random reference, one triangle
    assert m["star_accuracy"] >= floor, (solver_id, m)


@pytest.mark.parametrize("solver_id", [k for k, e in SOLVERS.items() if e.family == "peer"])
def test_peer_entries(solver_id, contest, sensor_maps):
    if not SOLVERS[solver_id].available():
        with pytest.raises(RuntimeError, match="not installed"):
            make_solver(solver_id, contest, 12.0)
        return
    solver = make_solver(solver_id, contest, 12.0)
    sol = solver.solve(MapBatch(sensor_maps.xy, sensor_maps.valid, truth=sensor_maps.truth, key=0),
                       _camera(sensor_maps))
    _check_solution(sol, sensor_maps)
    assert solver.with_order("brightest").order == "brightest"


def test_mvdt_entry_is_identify(db12, sensor_maps):
    """The registry adds nothing to identify: the same labels and reasons."""
    solver = make_solver("mvdt_improved", None, 12.0, database=db12)
    camera = _camera(sensor_maps, centre_px=(W_PX / 2, W_PX / 2))
    sol = solver.solve(MapBatch(sensor_maps.xy, sensor_maps.valid, key=3), camera)
    res = mj.identify(db12, sensor_maps.xy, sensor_maps.valid, mode="improved", key=3,
                      parity=sensor_maps.parity, optical_centre=(W_PX / 2, W_PX / 2))
    np.testing.assert_array_equal(sol.labels, np.asarray(res.labels))
    np.testing.assert_array_equal(sol.reason, np.asarray(res.reason))
    assert sol.detail.labels.shape == res.labels.shape


def test_reason_codes_say_which_test_failed(db12, sensor_maps):
    """A wrong plate scale gives its own code; too few points give 'no hypothesis' (one compiled
    configuration; the residual and match-count codes: the slow test below)."""
    xy, valid = sensor_maps.xy, np.asarray(sensor_maps.valid).copy()
    common = dict(mode="improved", parity=sensor_maps.parity, optical_centre=(W_PX / 2, W_PX / 2))
    f = np.asarray(sensor_maps.info["f_px"])
    ok = mj.identify(db12, xy, valid, focal=f, **common)
    assert np.asarray(ok.identified).all() and np.all(np.asarray(ok.reason) == reasons.IDENTIFIED)
    res = mj.identify(db12, xy, valid, focal=1.5 * f, **common)
    assert np.all(np.asarray(res.reason) == reasons.PLATE_SCALE) and not np.asarray(res.identified).any()
    few = valid & (np.cumsum(valid, axis=1) <= 3)  # 3 valid points: no double triangle
    res = mj.identify(db12, xy, few, focal=f, **common)
    assert np.all(np.asarray(res.reason) == reasons.NO_HYPOTHESIS)
    assert list(reasons.reason_names([0, 4])) == ["identified", "plate scale"]
    with pytest.raises(ValueError):
        reasons.reason_names([7])


@pytest.mark.slow
@pytest.mark.parametrize("code, option", [(reasons.RESIDUAL, dict(max_rms_arcsec=1e-3)),
                                          (reasons.TOO_FEW_MATCHES, dict(min_matches=10_000))])
def test_reason_codes_of_the_rejection_limits(db12, sensor_maps, code, option):
    res = mj.identify(db12, sensor_maps.xy, sensor_maps.valid, mode="improved", parity=sensor_maps.parity,
                      optical_centre=(W_PX / 2, W_PX / 2), **option)
    assert np.all(np.asarray(res.reason) == code), (reasons.REASONS[code], np.asarray(res.reason))
    assert not np.asarray(res.identified).any()


def test_bad_solver_requests(contest, sensor_maps):
    with pytest.raises(KeyError, match="unknown solver"):
        make_solver("tetra4", contest, 12.0)
    gmv = make_solver("gmv", contest, 12.0)
    with pytest.raises(ValueError, match="camera geometry"):
        gmv.solve(MapBatch(sensor_maps.xy, sensor_maps.valid), MapCamera(parity=sensor_maps.parity))
    with pytest.raises(ValueError, match="parity"):
        MapCamera(parity="upside-down").validate()
    with pytest.raises(ValueError, match="width_px"):
        MapCamera(width_px=0).validate()


def test_pad_to_adds_empty_maps(sensor_maps):
    maps = MapBatch(sensor_maps.xy, sensor_maps.valid, truth=sensor_maps.truth)
    padded = pad_to(maps, 8)
    assert padded.xy.shape[0] == 8 and not np.asarray(padded.valid)[6:].any()
    assert np.all(np.asarray(padded.truth)[6:] == -1) and padded.flux is None
    with pytest.raises(ValueError):
        pad_to(maps, 2)


def test_run_options_are_separate_and_checked(db12, sensor_maps):
    """Chunk width and buckets are run options (not MVDTConfig fields), validated, with the mode's
    defaults."""
    assert "chunk" not in {f for f in mj.MVDTConfig.__dataclass_fields__}
    assert mj.RunOptions().resolved("improved") == mj.RunOptions(chunk=64, buckets=2)
    assert mj.RunOptions().resolved("faithful") == mj.RunOptions(chunk=16, buckets=3)
    with pytest.raises(ValueError, match="chunk"):
        mj.RunOptions(chunk=0).validate()
    with pytest.raises(ValueError, match="buckets"):
        mj.identify(db12, sensor_maps.xy, sensor_maps.valid, buckets=True)
    with pytest.raises(ValueError, match="known_centre"):  # the fit would hold the centre at (0, 0)
        mj.identify(db12, sensor_maps.xy, sensor_maps.valid, known_centre=True)


@pytest.mark.slow
def test_chunk_changes_no_label(db12, sensor_maps):
    xy, valid, parity = sensor_maps.xy, sensor_maps.valid, sensor_maps.parity
    a = mj.identify(db12, xy, valid, parity=parity, run=mj.RunOptions(chunk=2))
    b = mj.identify(db12, xy, valid, parity=parity, chunk=16)
    np.testing.assert_array_equal(np.asarray(a.labels), np.asarray(b.labels))


@pytest.mark.slow
def test_cascade_entry_labels_as_improved(db12, sensor_maps):
    """The cascade entry reports improved mode's labels and reasons on these maps."""
    camera = _camera(sensor_maps, centre_px=(W_PX / 2, W_PX / 2))
    maps = MapBatch(sensor_maps.xy, sensor_maps.valid, key=0)
    full = make_solver("mvdt_improved", None, 12.0, database=db12).solve(maps, camera)
    cascade = make_solver("mvdt_cascade", None, 12.0, database=db12).solve(maps, camera)
    np.testing.assert_array_equal(cascade.labels, full.labels)
    np.testing.assert_array_equal(cascade.reason, full.reason)
    with pytest.raises(ValueError, match="lam=None"):
        make_solver("mvdt_cascade", None, 12.0, database=db12, lam=5)
