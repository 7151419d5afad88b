"""The camera protocol beyond MVDT-SI: brightest-first references, the baselines' and peers' non-square
frames and measured fluxes, and ``experiments/compare.py protocols=[camera]`` end to end."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

import mvdt_jax as mj
from experiments import camera_cells, camera_report, compare, records
from mvdt_jax.baselines.common import observed_geometry
from mvdt_jax.camera_sim import load_camera_preset
from mvdt_jax.database_cache import load_or_build_database
from mvdt_jax.peers.common import frame_orders

W_PX, H_PX = 1024, 768
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def frames():
    """12 generic-camera frames (1024 x 768, 11.4 deg), limit 6.5, guide catalog V <= 6; the camera an
    identifier is told (the optical centre and the focal length)."""
    cam, det, name = load_camera_preset("generic")
    cam = dataclasses.replace(cam, width_px=W_PX, height_px=H_PX, fov_deg=11.4)
    cat = mj.load_catalog("hipparcos", mag_limit=6.0)
    db = load_or_build_database(cat, cam.fov_deg)
    sky = mj.load_catalog("hipparcos", mag_limit=8.0)
    maps, _ = camera_cells.camera_frames(db, (cam, det, name), 6.5, 0, 12, sky)
    return maps.camera, cat, db, maps


@pytest.mark.slow
def test_brightest_references_are_the_brightest(frames):
    camera, _, db, maps = frames
    assert camera.centre == (W_PX / 2, H_PX / 2) and camera.focal is not None
    flux = np.asarray(maps.info["flux"])
    lam = 6
    by_flux = mj.MVDT.of(lam, "improved", reference="brightest")
    res = mj.solve(by_flux, db, maps.xy, maps.valid, camera=camera, flux=flux)
    valid = np.asarray(maps.valid)
    ref = np.asarray(res.ref_index)
    assert (ref >= 0).sum() >= 8  # most frames solve from their 6 brightest points
    for b in np.nonzero(ref >= 0)[0]:
        brightest = np.argsort(-np.where(valid[b], flux[b], -np.inf), kind="stable")[:lam]
        assert ref[b] in brightest
    # the flux decides: reversing it makes the faintest points the references
    inverse = np.divide(1.0, flux, out=np.zeros_like(flux), where=valid)
    rev = mj.solve(by_flux, db, maps.xy, maps.valid, camera=camera, flux=inverse)
    for b in np.nonzero(np.asarray(rev.ref_index) >= 0)[0]:
        faintest = np.argsort(np.where(valid[b], flux[b], np.inf), kind="stable")[:lam]
        assert int(rev.ref_index[b]) in faintest
    # other reference rules ignore the flux
    plain = mj.MVDT.of(lam, "improved")
    a = mj.solve(plain, db, maps.xy, maps.valid, camera=camera)
    c = mj.solve(plain, db, maps.xy, maps.valid, camera=camera, flux=np.zeros_like(flux))
    np.testing.assert_array_equal(np.asarray(a.labels), np.asarray(c.labels))


def test_brightest_references_need_a_flux(frames):
    _, _, db, maps = frames
    with pytest.raises(ValueError, match="needs flux"):
        mj.solve(mj.MVDT.of(4, mode="improved", reference="brightest"), db, maps.xy, maps.valid)
    with pytest.raises(ValueError, match="flux must be finite"):
        mj.solve(mj.MVDT.improved(4, reference="brightest"), db, maps.xy, maps.valid, flux=np.ones((3, 3)))
    with pytest.raises(ValueError, match="reference must be"):
        mj.solve(mj.MVDT.of(4, reference="faintest"), db, maps.xy, maps.valid)
    empty = mj.solve(mj.MVDT.improved(4, reference="brightest"), db, np.zeros((2, 0, 2)),
                     np.zeros((2, 0), bool), flux=np.zeros((2, 0)))
    assert empty.labels.shape == (2, 0)


def test_non_square_geometry_is_the_pinhole():
    """A point at (x, y) px of a W x H frame is at tangent ((x - W/2) / f, (y - H/2) / f); the frame edge
    is W/2 across and H/2 down."""
    f = 900.0
    xy = np.array([[[W_PX / 2, H_PX / 2], [W_PX - 1.0, 10.0], [100.0, H_PX - 4.0]]])
    geo = observed_geometry(xy, f_px=f, width_px=W_PX, height_px=H_PX)
    np.testing.assert_allclose(geo.tan_xy[0], (xy[0] - [W_PX / 2, H_PX / 2]) / f, rtol=1e-6)
    np.testing.assert_allclose(geo.edge_tan[0], [H_PX / 2 / f, 1.0 / f, 4.0 / f], rtol=1e-4)
    square = observed_geometry(xy, f_px=f, width_px=W_PX)  # the old square default is unchanged
    np.testing.assert_allclose(square.tan_xy[0], (xy[0] - W_PX / 2) / f, rtol=1e-6)


def test_peer_order_from_measured_flux():
    valid = np.array([[True, True, False, True]])
    flux = np.array([[1.0, 8.0, 99.0, 2.0]])
    orders, mags = frame_orders(valid, "brightest", None, {}, 0, flux=flux)
    np.testing.assert_array_equal(orders[0], [1, 3, 0])
    np.testing.assert_allclose(mags[0], -2.5 * np.log10([8.0, 2.0, 1.0]))
    with pytest.raises(ValueError, match="shape"):
        frame_orders(valid, "brightest", None, {}, 0, flux=flux[:, :3])
    assert frame_orders(valid, "random", None, {}, 0, flux=flux)[1] == [None]


@pytest.mark.slow
def test_compare_camera_protocol_tiny_run(tmp_path):
    cfg = compare_cfg(["protocols=[camera]", "algorithms=[pyramid,mvdt_improved]", "depths=[6.0]",
                       "limits=[6.5]", "n_maps=6", "report=false", f"results_dir={tmp_path}"])
    s = compare.validate(cfg)
    assert s.depths == (6.0,) and s.limits == (6.5,) and s.camera["name"] == "generic"
    assert [j.id for j in s.jobs] == ["pyramid", "mvdt_improved"]
    out = compare.run_compare(cfg)
    assert len(out) == 2
    recs = {r["algorithm"]: r for r in records.load_records(s.records_dir)}
    pyr = recs["Pyramid"]
    assert pyr["protocol"] == "camera" and pyr["scale_given"] and pyr["catalog_mag_limit"] == 6.0
    assert pyr["detect_limit"] == 6.5 and pyr["camera"]["width_px"] == 1024 and pyr["n_maps"] == 6
    assert pyr["n_guide"] > 0 and pyr["n_points"] == pyr["n_guide"] + pyr["n_not_in_catalog"] + pyr[
        "n_false"] + pyr["n_blend"]
    committed = records.read_record(next((ROOT / "results" / "records" / "compare").glob("pyramid_camera-*")))
    assert set(pyr) == set(committed)  # the comparison's camera record fields
    # the camera report takes the baselines from the comparison, MVDT-SI from the sweep only
    df = camera_report.camera_frame(tmp_path)
    assert set(df["label"]) == {"Pyramid †"}
    assert camera_report.build_camera_report(tmp_path)
    assert "Pyramid †" in (tmp_path / "tables" / "camera_depth.md").read_text()
    # nothing in the sensor/paper tables
    from experiments import compare_tables

    assert compare_tables.load_compare(tmp_path).empty
    again = compare.run_compare(cfg)  # resumed: nothing recomputed
    assert sorted(r["timestamp"] for r in again) == sorted(r["timestamp"] for r in out)


@pytest.mark.parametrize("bad, match", [
    (["camera.width_px=0"], "invalid camera"),
    (["camera.centroid_noise_px=-1"], "invalid camera"),
    (["depths=[]"], "depths"),
    (["limits=[40]"], "limits"),
])
def test_compare_camera_bad_values(bad, match):
    with pytest.raises(compare.CompareError, match=match):
        compare.validate(compare_cfg(["protocols=[camera]"] + bad))


def compare_cfg(overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(version_base="1.3", config_dir=str(compare.CONF_DIR), job_name="test"):
        return compose("compare", overrides=list(overrides))


def test_preset_recommendation_is_the_best_depth_at_the_preset_limit():
    import pandas as pd

    limit = load_camera_preset("esa_tetra3")[1].detect_mag50
    rows = [dict(camera_key="esa_tetra3", label="MVDT-SI improved", detect_limit=limit, catalog_mag_limit=d,
                 map_success=ms, map_success_lo=ms - 0.02, wrong_id_rate=0.0, n_maps=1000, git_commit="x")
            for d, ms in ((6.5, 0.7), (7.0, 0.9), (7.5, 0.9), (8.0, 0.85))]
    rows.append(dict(rows[0], detect_limit=limit + 0.5, catalog_mag_limit=6.0, map_success=1.0))  # elsewhere
    rows.append(dict(rows[0], label="Pyramid †", catalog_mag_limit=6.0, map_success=1.0))  # other algorithm
    rec = camera_report.preset_recommendations(pd.DataFrame(rows))
    assert set(rec) == {"esa_tetra3"}
    r = rec["esa_tetra3"]
    assert r["mag_limit"] == 7.0 and r["map_success"] == 0.9 and not r["meets_target"]  # tie: shallower
    assert r["depths_tried"] == [6.5, 7.0, 7.5, 8.0] and (r["width_px"], r["height_px"]) == (1024, 768)
