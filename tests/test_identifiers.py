"""One way in (mvdt_jax.identifiers): every registered identifier through mj.solve, reason codes, run
options, the short form mj.identify, and what an identifier is told of the camera."""

from dataclasses import replace

import jax
import numpy as np
import pytest

import mvdt_jax as mj
from mvdt_jax import reasons

W_PX = 1024


@pytest.fixture(scope="module")
def sensor_maps(db12):
    return mj.simulate(db12, jax.random.PRNGKey(5), n_maps=6, protocol="sensor", sigma=1, phi=1,
                       width_px=W_PX)


def _check_solution(sol, maps):
    b, n = maps.valid.shape
    labels = np.asarray(sol.labels)
    assert labels.shape == (b, n) and labels.dtype == np.int32
    assert np.shape(sol.n_matched) == np.shape(sol.identified) == np.shape(sol.reason) == (b,)
    assert np.all(labels[~np.asarray(maps.valid)] == -1)
    assert np.all((np.asarray(sol.reason) == reasons.IDENTIFIED) == np.asarray(sol.identified))
    assert np.all((np.asarray(sol.reason) >= 0) & (np.asarray(sol.reason) < len(reasons.REASONS)))
    np.testing.assert_array_equal(np.asarray(sol.n_matched), (labels >= 0).sum(1))


# one entry per family in the fast tier (its kernels are tested on their own elsewhere); all in the slow one
FAST_ENTRIES = ("mvdt_improved", "gmv")


@pytest.mark.parametrize("name", [
    k if k in FAST_ENTRIES else pytest.param(k, marks=pytest.mark.slow)
    for k, e in mj.IDENTIFIERS.items() if e.family != "peer"])
def test_every_identifier_solves_sensor_maps(name, contest, db12, sensor_maps):
    """Every MVDT-SI and baseline identifier, on the same frames through the same call: labels of the
    right shape, a reason per map that agrees with ``identified``, and most stars right. Each is told
    the true camera (the baselines need the focal length; MVDT-SI takes the centre and checks the plate
    scale)."""
    ident = mj.identifier(name)
    db = db12 if ident.family == "mvdt" else ident.build_database(contest, 12.0)
    assert ident.database_bytes(db) > 0
    sol = mj.solve(ident, db, sensor_maps.xy, sensor_maps.valid, camera=sensor_maps.camera, key=1)
    _check_solution(sol, sensor_maps)
    m = mj.evaluate(sol.labels, sensor_maps.truth, sensor_maps.valid)
    floor = 0.1 if name == "svst_si" else 0.5  # SVST-SI: one random reference, one triangle
    assert m["star_accuracy"] >= floor, (name, m)


@pytest.mark.parametrize("name", [k for k, e in mj.IDENTIFIERS.items() if e.family == "peer"])
def test_peer_identifiers(name, contest, sensor_maps):
    if not mj.IDENTIFIERS[name].available():
        with pytest.raises(RuntimeError, match="not installed"):
            mj.identifier(name)
        return
    peer = mj.identifier(name, order="brightest")
    assert peer.order == "brightest"
    sol = mj.solve(peer, peer.build_database(contest, 12.0), np.asarray(sensor_maps.xy),
                   np.asarray(sensor_maps.valid), camera=sensor_maps.camera, truth=sensor_maps.truth)
    _check_solution(sol, sensor_maps)
    assert sol.detail.status.shape == (sensor_maps.n_maps,)


def test_identify_is_solve_with_mvdt(db12, sensor_maps):
    """mj.identify adds nothing to mj.solve with MVDT-SI: the same labels and reasons."""
    camera = sensor_maps.camera.told(focal=False)
    sol = mj.solve(mj.identifier("mvdt_improved"), db12, sensor_maps.xy, sensor_maps.valid, camera=camera,
                   key=3)
    res = mj.identify(db12, sensor_maps.xy, sensor_maps.valid, mode="improved", key=3, camera=camera)
    np.testing.assert_array_equal(np.asarray(sol.labels), np.asarray(res.labels))
    np.testing.assert_array_equal(np.asarray(sol.reason), np.asarray(res.reason))
    assert sol.detail is None


def test_reason_codes_say_which_test_failed(db12, sensor_maps):
    """A wrong plate scale gives its own code; too few points give 'no hypothesis' (one compiled
    configuration; the residual and match-count codes: the slow test below)."""
    xy, valid = sensor_maps.xy, np.asarray(sensor_maps.valid).copy()
    cam = sensor_maps.camera  # the true focal length: improved mode checks the plate scale against it
    ok = mj.identify(db12, xy, valid, mode="improved", camera=cam)
    assert np.asarray(ok.identified).all() and np.all(np.asarray(ok.reason) == reasons.IDENTIFIED)
    wrong = replace(cam, fov_deg=None, focal_px=1.5 * cam.focal)
    res = mj.identify(db12, xy, valid, mode="improved", camera=wrong)
    assert np.all(np.asarray(res.reason) == reasons.PLATE_SCALE) and not np.asarray(res.identified).any()
    few = valid & (np.cumsum(valid, axis=1) <= 3)  # 3 valid points: no double triangle
    res = mj.identify(db12, xy, few, mode="improved", camera=cam)
    assert np.all(np.asarray(res.reason) == reasons.NO_HYPOTHESIS)
    assert list(reasons.reason_names([0, 4])) == ["identified", "plate scale"]
    with pytest.raises(ValueError):
        reasons.reason_names([7])


@pytest.mark.slow
@pytest.mark.parametrize("code, option", [(reasons.RESIDUAL, dict(max_rms_arcsec=1e-3)),
                                          (reasons.TOO_FEW_MATCHES, dict(min_matches=10_000))])
def test_reason_codes_of_the_rejection_limits(db12, sensor_maps, code, option):
    res = mj.solve(mj.MVDT.improved(**option), db12, sensor_maps.xy, sensor_maps.valid,
                   camera=sensor_maps.camera.told(focal=False))
    assert np.all(np.asarray(res.reason) == code), (reasons.REASONS[code], np.asarray(res.reason))
    assert not np.asarray(res.identified).any()


def test_bad_requests(contest, db12, sensor_maps):
    with pytest.raises(KeyError, match="unknown identifier"):
        mj.identifier("tetra4")
    gmv = mj.identifier("gmv")
    with pytest.raises(ValueError, match="camera geometry"):
        mj.solve(gmv, gmv.build_database(contest, 12.0), np.asarray(sensor_maps.xy),
                 np.asarray(sensor_maps.valid), camera=sensor_maps.camera.told(focal=False))
    with pytest.raises(ValueError, match="parity"):
        mj.Camera(parity="upside-down")
    with pytest.raises(ValueError, match="width_px"):
        mj.Camera(width_px=0)
    with pytest.raises(ValueError, match="camera must be"):
        mj.solve(mj.MVDT.faithful(), db12, sensor_maps.xy, sensor_maps.valid, camera="esa_tetra3")
    with pytest.raises(ValueError, match="unknown MVDT-SI option"):
        mj.MVDT.improved(windows=3)
    with pytest.raises(ValueError, match="lam=None"):
        mj.identifier("mvdt_cascade", lam=5)


def test_run_options_are_separate_and_checked(db12, sensor_maps):
    """Chunk width and buckets are run options (not MVDTConfig fields), validated, with the defaults
    of the configuration's mode -- also for a configuration given whole."""
    assert "chunk" not in {f for f in mj.MVDTConfig.__dataclass_fields__}
    assert mj.MVDT.improved().resolved_run == mj.RunOptions(chunk=64, buckets=2)
    assert mj.MVDT.faithful().resolved_run == mj.RunOptions(chunk=16, buckets=3)
    assert mj.MVDT(mj.MVDT.improved().config).resolved_run == mj.RunOptions(chunk=64, buckets=2)
    assert mj.MVDT.improved(refine=False).mode == "improved" and mj.SVST.mode == "faithful"
    with pytest.raises(ValueError, match="chunk"):
        mj.RunOptions(chunk=0).validate()
    with pytest.raises(ValueError, match="buckets"):
        mj.MVDT.faithful(buckets=True)
    with pytest.raises(ValueError, match="known_centre"):  # the fit would hold the centre at (0, 0)
        mj.solve(mj.MVDT.faithful(known_centre=True), db12, sensor_maps.xy, sensor_maps.valid)


def test_camera_told_and_derived_values():
    cam = mj.Camera(width_px=1024, height_px=768, fov_deg=11.4)
    assert cam.centre == (511.5, 383.5) and cam.focal == pytest.approx(512 / np.tan(np.radians(5.7)))
    assert cam.told(focal=False).focal is None and cam.told(focal=False).centre == cam.centre
    assert cam.told(centre=False).centre is None and cam.told(centre=False).fit_centre
    paper = mj.Camera(focal_px=np.array([1.5, 2.5]))
    assert paper.focal_px == (1.5, 2.5) and paper.centre is None and not paper.has_frame
    assert hash(paper) == hash(mj.Camera(focal_px=(1.5, 2.5)))
    with pytest.raises(ValueError, match="not both"):
        mj.Camera(width_px=10, fov_deg=10, focal_px=100)
    with pytest.raises(ValueError, match="needs width_px"):
        mj.Camera(fov_deg=10)


@pytest.mark.slow
def test_chunk_changes_no_label(db12, sensor_maps):
    xy, valid = sensor_maps.xy, sensor_maps.valid
    a = mj.solve(mj.MVDT.faithful(chunk=2), db12, xy, valid)
    b = mj.solve(mj.MVDT.faithful(chunk=16), db12, xy, valid)
    np.testing.assert_array_equal(np.asarray(a.labels), np.asarray(b.labels))


@pytest.mark.slow
def test_cascade_labels_as_improved(db12, sensor_maps):
    """The cascade reports improved mode's labels and reasons on these maps."""
    camera = sensor_maps.camera.told(focal=False)
    full = mj.solve(mj.MVDT.improved(), db12, sensor_maps.xy, sensor_maps.valid, camera=camera)
    cascade = mj.solve(mj.Cascade(), db12, sensor_maps.xy, sensor_maps.valid, camera=camera)
    np.testing.assert_array_equal(np.asarray(cascade.labels), np.asarray(full.labels))
    np.testing.assert_array_equal(np.asarray(cascade.reason), np.asarray(full.reason))
    assert cascade.detail.certified.shape == (sensor_maps.n_maps,)
