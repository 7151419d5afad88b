"""Radial distortion in the camera fit (mvdt_jax/distortion.py) and its TAN-SIP WCS (mvdt_jax/wcs.py)."""

from __future__ import annotations

import warnings

import jax
import numpy as np
import pytest
from astropy.io import fits
from astropy.wcs import WCS, FITSFixedWarning
from scipy.spatial.transform import Rotation

import mvdt_jax as mj
from mvdt_jax.attitude import Attitude, fit_attitude, pixels_to_rays, project_catalog
from mvdt_jax.camera_sim import Detector
from mvdt_jax.distortion import (
    DIST_MIN_MATCHES,
    DistortedAttitude,
    distort_offsets,
    fit_attitude_distorted,
    fit_attitude_distorted_one,
    project_catalog_distorted,
    undistort_offsets,
)
from mvdt_jax.geometry import radec_to_unit, unit_to_radec
from mvdt_jax.wcs import (
    camera_from_wcs,
    project_radec,
    radial_distortion_from_wcs,
    tan_wcs_header,
    write_wcs,
)

W, H, FOV = 800, 600, 22.0  # a 22 deg frame like the skysolve ones
F = (W / 2) / np.tan(np.deg2rad(FOV / 2))
C = np.array([(W - 1) / 2, (H - 1) / 2])
S = W / 2


def _angle_arcsec(a, b):
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, -1))) * 3600


def frame(k1=0.0, k2=0.0, n=60, noise=0.0, seed=0, sim_k1=None, xy=None):
    """Observed points uniform in the frame and the sky vectors of their undistorted rays: our model
    (``k1, k2``) or the simulator's forward ``r_d = r_u (1 + sim_k1 rho_u^2)``. Returns ``(xy_noisy,
    v, rotation, xy_true)``."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform([0, 0], [W, H], (n, 2)) if xy is None else np.asarray(xy, float)
    d = xy - C
    rho_d = np.hypot(*d.T) / S
    if sim_k1 is None:
        du = d * (1 + k1 * rho_d**2 + k2 * rho_d**4)[:, None]
    else:
        rho_u = rho_d.copy()
        for _ in range(40):
            rho_u -= (rho_u * (1 + sim_k1 * rho_u**2) - rho_d) / (1 + 3 * sim_k1 * rho_u**2)
        du = d * np.where(rho_d > 0, rho_u / np.where(rho_d > 0, rho_d, 1), 1.0)[:, None]
    ray = np.concatenate([du, np.full((len(d), 1), F)], 1)
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    rot = Rotation.random(random_state=seed).as_matrix()
    return xy + rng.normal(0, noise, xy.shape), ray @ rot.T, rot, xy


N_PAD = 64  # every synthetic map is padded to this: one compilation per option set


def pad(xy, v):
    """``(xy [64, 2], v [64, 3], w [64])``: a map padded with weight-0 rows (a fixed shape for jit)."""
    n = len(xy)
    w = np.zeros(N_PAD)
    w[:n] = 1.0
    return (np.concatenate([xy, np.zeros((N_PAD - n, 2))]), np.concatenate([v, np.zeros((N_PAD - n, 3))]), w)


def rms_px(att):
    return float(att.rms_arcsec) / float(att.plate_scale_arcsec)


# ----------------------------------------------------------------------------------- the fit


@pytest.mark.parametrize("k1, k2", [(0.03, -0.005), (0.08, 0.01), (-0.04, 0.0)])
def test_recovers_k1_k2_at_the_noise_level(k1, k2):
    noise = 0.2
    for seed in range(3):
        xy, v, rot, _ = frame(k1, k2, noise=noise, seed=seed)
        xyp, vp, w = pad(xy, v)
        plain = fit_attitude(xyp, vp, w, width=W, centre_xy=C)
        att = fit_attitude_distorted(xyp, vp, w, W, C, height=H, terms=2)
        assert bool(att.ok) and int(att.n_terms) == 2
        assert abs(float(att.k1) - k1) < 0.004 and abs(float(att.k2) - k2) < 0.004
        assert rms_px(att) < 1.25 * noise * np.sqrt(2)  # 2-d noise rms: 0.28 px
        assert abs(float(att.focal) / F - 1) < 1e-3  # correlated with k1: ~0.5 px at 0.2 px noise
        assert _angle_arcsec(np.asarray(att.rotation)[:, 2], rot[:, 2]) < 5.0
        # the pinhole fit is pixels off at the frame's edge
        edge = np.hypot(*(xy - C).T) / S > 0.9
        plain_px = np.asarray(plain.residual_arcsec)[: len(xy)] / float(plain.plate_scale_arcsec)
        assert np.max(plain_px[edge]) > max(2.0, 5 * rms_px(att))


def test_simulator_k1_is_minus_ours():
    """The simulator's forward r_d = r_u (1 + k1_sim rho_u^2) is our k1 = -k1_sim, k2 ~ 3 k1_sim^2."""
    for sim_k1 in (-0.03, 0.02):
        xy, v, _, _ = frame(sim_k1=sim_k1, noise=0.0, seed=4, n=N_PAD)
        att = fit_attitude_distorted(*pad(xy, v), W, C, height=H, terms=2)
        assert abs(float(att.k1) + sim_k1) < 0.1 * abs(sim_k1)
        assert abs(float(att.k2) - 3 * sim_k1**2) < 0.3 * 3 * sim_k1**2 + 2e-4
        assert rms_px(att) < 0.05  # the omitted rho^6 term: hundredths of a pixel


@pytest.mark.slow  # compile-bound (a batch shape of its own)
def test_camera_sim_frames_with_k1():
    """Frames of mvdt_jax.camera_sim with k1 = -0.03 (optical axis at (W/2, H/2)): k1 = +0.03 back."""
    cat = mj.load_catalog("hipparcos", mag_limit=6.0)
    db = mj.build_database(cat, fov_deg=24.0)
    cam = mj.Camera(width_px=W, height_px=H, fov_deg=FOV, k1=-0.03)
    det = Detector(detect_mag50=5.4, false_rate=0.0, centroid_noise_px=0.05, centroid_ref_mag=6.0,
                   max_detections=64, merge_px=0.0)
    maps = mj.simulate(db, 3, 4, protocol="camera", camera=cam, detector=det, sky=cat)
    xy, truth = np.asarray(maps.xy), np.asarray(maps.truth)
    idx = cat.index_of(np.maximum(truth, 0))
    use = np.asarray(maps.valid) & (truth >= 0) & (idx >= 0)
    v = np.where(use[..., None], cat.unit_vectors[np.maximum(idx, 0)], 0.0)
    att = fit_attitude_distorted(xy, v, use, W, (W / 2, H / 2), height=H, terms=2)
    plain = fit_attitude(xy, v, use, width=W, centre_xy=(W / 2, H / 2))
    good = np.asarray(att.n_terms) == 2
    assert good.sum() >= 3
    # one term alone would give ~0.034: it absorbs the inverse's 3 k1_sim^2 rho^4
    np.testing.assert_allclose(np.asarray(att.k1)[good], 0.03, atol=0.004)
    np.testing.assert_allclose(np.asarray(att.k2)[good], 3 * 0.03**2, atol=0.004)
    assert np.all(np.asarray(att.rms_arcsec)[good] < 0.5 * np.asarray(plain.rms_arcsec)[good])


@pytest.mark.slow
def test_zero_distortion_gives_the_plain_fit():
    xy, v, _, _ = frame(noise=0.2, seed=7)
    xy, v, w = pad(xy, v)
    for fit_centre in (False, True):
        plain = fit_attitude(xy, v, w, width=W, centre_xy=C, fit_centre=fit_centre)
        att = fit_attitude_distorted(xy, v, w, W, C, height=H, fit_centre=fit_centre, terms=1)
        assert abs(float(att.k1)) < 0.002 and float(att.k2) == 0.0
        assert np.degrees(np.arccos(np.clip((np.trace(np.asarray(att.rotation).T @ np.asarray(plain.rotation))
                                             - 1) / 2, -1, 1))) * 3600 < 3.0
        assert abs(float(att.focal) / float(plain.focal) - 1) < 2e-4
        assert abs(rms_px(att) - rms_px(plain)) < 0.01
        assert bool(att.ok) == bool(plain.ok)
        assert isinstance(att.pinhole, Attitude) and att.pinhole.focal == att.focal


def test_guard_leaves_undetermined_terms_at_zero():
    # too few stars: no term, and the fit is the pinhole fit
    xy, v, _, _ = frame(0.05, n=DIST_MIN_MATCHES - 1, noise=0.0, seed=1)
    att = fit_attitude_distorted(*pad(xy, v), W, C, height=H, terms=2)
    plain = fit_attitude(*pad(xy, v), width=W, centre_xy=C)
    assert int(att.n_terms) == 0 and float(att.k1) == 0.0 and float(att.k2) == 0.0
    assert abs(float(att.focal) / float(plain.focal) - 1) < 1e-5 and bool(att.ok)
    # enough stars but all near the centre (no radial lever arm)
    xy, v, _, _ = frame(0.05, n=40, xy=C + np.random.default_rng(0).uniform(-60, 60, (40, 2)))
    assert int(fit_attitude_distorted(*pad(xy, v), W, C, height=H, terms=2).n_terms) == 0
    # all at one radius: k1 would be a change of focal length
    ang = np.linspace(0, 2 * np.pi, 30, endpoint=False)
    xy, v, _, _ = frame(0.05, xy=C + 250 * np.stack([np.cos(ang), np.sin(ang)], -1))
    assert int(fit_attitude_distorted(*pad(xy, v), W, C, height=H, terms=1).n_terms) == 0
    # 10 spread stars determine k1 but not k2
    xy, v, _, _ = frame(0.05, n=10, seed=2)
    att = fit_attitude_distorted(*pad(xy, v), W, C, height=H, terms=2)
    assert int(att.n_terms) == 1 and float(att.k2) == 0.0 and abs(float(att.k1) - 0.05) < 1e-3


@pytest.mark.slow  # compile-bound (a batch shape of its own)
def test_edge_sigma_is_the_scatter_of_the_edge_and_drops_undetermined_terms():
    """edge_sigma against a Monte Carlo of the noise; a term the stars leave uncertain at the edge goes."""
    xy0, v, _, _ = frame(0.03, -0.005, n=40, seed=8)
    rr = max(np.hypot(*(xy0 - C).T).max() / S, np.hypot(W, H) / W)  # edge_sigma's radius: the corner
    v_edge = frame(0.03, -0.005, seed=8, xy=np.array([[C[0] + S * rr, C[1]]]))[1]
    b = 128
    xy = xy0[None] + np.random.default_rng(1).normal(0, 0.25, (b, 40, 2))
    xyp, vp, w = (np.stack(a) for a in zip(*(pad(x, v) for x in xy), strict=True))
    att = fit_attitude_distorted(xyp, vp, w, W, C, height=H, terms=2)
    assert np.all(np.asarray(att.n_terms) == 2)
    x = np.asarray(project_catalog_distorted(att, np.broadcast_to(v_edge, (b, 1, 3)))[0])[:, 0, 0]
    assert 0.7 < np.mean(np.asarray(att.edge_sigma)) / np.std(x) < 1.4
    # 14 stars with 2 px of noise: k2 would swing the edge by more than a pixel, so it is not kept
    xy, v, _, _ = frame(0.03, -0.005, n=14, noise=2.0, seed=9)
    att = fit_attitude_distorted(*pad(xy, v), W, C, height=H, terms=2)
    assert int(att.n_terms) < 2 and float(att.k2) == 0.0
    assert float(att.edge_sigma) <= 1.0 or int(att.n_terms) == 0


def test_degenerate_inputs_are_finite_and_not_ok():
    z = np.zeros((N_PAD, 2))
    att = fit_attitude_distorted(z, np.zeros((N_PAD, 3)), np.zeros(N_PAD), W, C, height=H, terms=2,
                                 fit_centre=True)
    leaves = jax.tree_util.tree_leaves(att)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in leaves) and not bool(att.ok)
    with pytest.raises(ValueError, match="terms must be 1 or 2"):
        fit_attitude_distorted(z, np.zeros((20, 3)), np.zeros(20), W, C, height=H, terms=3)
    with pytest.raises(ValueError, match="width"):
        fit_attitude_distorted(z, np.zeros((N_PAD, 3)), np.zeros(N_PAD), None, C)
    with pytest.raises(ValueError, match="v and w must be"):
        fit_attitude_distorted(z, np.zeros((20, 3)), np.zeros(20), W, C)


@pytest.mark.slow
def test_batched_equals_one_map_in_user_jit_vmap():
    maps = [pad(*frame(0.03, -0.005, noise=0.2, seed=s)[:2]) for s in range(3)]
    xy, v, w = (np.stack([m[i] for m in maps]) for i in range(3))
    batch = fit_attitude_distorted(xy, v, w, W, C, height=H, terms=2)

    @jax.jit
    def user(xy, v, w):
        def one(a, b, c):
            return fit_attitude_distorted_one(a, b, c, width=W, height=H, centre_xy=C, terms=2)

        return jax.vmap(one)(xy, v, w)

    mine = user(xy, v, w)
    assert mine.k1.shape == (3,) and mine.rotation.shape == (3, 3, 3) and mine.n_terms.dtype == np.int32
    # constants folded into the user's kernel round differently from traced ones: float32 rounding apart
    np.testing.assert_allclose(np.asarray(mine.rotation), np.asarray(batch.rotation), atol=1e-5)
    np.testing.assert_allclose(np.asarray(mine.k1), np.asarray(batch.k1), atol=1e-5)
    np.testing.assert_allclose(np.asarray(mine.k2), np.asarray(batch.k2), atol=1e-5)
    np.testing.assert_allclose(np.asarray(mine.focal), np.asarray(batch.focal), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(mine.residual_arcsec), np.asarray(batch.residual_arcsec), atol=0.05)
    np.testing.assert_array_equal(np.asarray(mine.n_terms), np.asarray(batch.n_terms))


# ----------------------------------------------------------------------------------- companions


def test_forward_and_inverse_projection():
    xy, v, _, _ = frame(0.06, 0.008, n=50, noise=0.0, seed=3)
    att = fit_attitude_distorted(*pad(xy, v), W, C, height=H, terms=2)
    assert isinstance(att, DistortedAttitude)
    pxy, ok = project_catalog_distorted(att, v)
    assert np.all(np.asarray(ok))
    np.testing.assert_allclose(np.asarray(pxy), xy, atol=2e-3)
    # the attitude module's companions apply the distortion to a DistortedAttitude
    pxy2, ok2 = project_catalog(att, v)
    np.testing.assert_array_equal(np.asarray(pxy2), np.asarray(pxy))
    rays = np.asarray(pixels_to_rays(att, xy))
    assert _angle_arcsec(rays, v).max() < 0.1
    # undistort(distort(x)) = x, and the fold is flagged (k1 = -0.3 folds at rho = 1.05)
    du = np.random.default_rng(0).uniform(-500, 500, (100, 2)).astype(np.float32)
    dd, ok = distort_offsets(du, 0.05, -0.01, S)
    np.testing.assert_allclose(np.asarray(undistort_offsets(dd, 0.05, -0.01, S)), du, atol=2e-3)
    assert np.all(np.asarray(ok))
    big = np.array([[100.0, 0.0], [900.0, 0.0]], np.float32)
    _, ok = distort_offsets(big, -0.3, 0.0, S)
    assert np.asarray(ok).tolist() == [True, False]


def test_tetra3rs_radial_distortion_relation():
    """tetra3rs's forward Brown-Conrady K1 (pixels) is k1 = -K1 s^2, k2 = (3 K1^2 - K2) s^4."""
    tetra3rs = pytest.importorskip("tetra3rs")
    kk1, kk2 = -1.5e-7, 2e-14
    d = tetra3rs.RadialDistortion(k1=kk1, k2=kk2)
    pts = np.random.default_rng(1).uniform(-400, 400, (60, 2))
    und = np.array([d.undistort(float(x), float(y)) for x, y in pts])  # distorted -> ideal
    rho2 = np.sum(pts**2, 1) / S**2
    cols = np.stack([np.concatenate([pts[:, 0], pts[:, 1]]) * np.tile(rho2, 2) ** j for j in (1, 2)], -1)
    k, *_ = np.linalg.lstsq(cols, (und - pts).T.ravel(), rcond=None)
    assert abs(k[0] - (-kk1 * S**2)) < 0.02 * abs(kk1) * S**2
    assert abs(k[1] - (3 * kk1**2 - kk2) * S**4) < 0.2 * abs((3 * kk1**2 - kk2) * S**4)


# ----------------------------------------------------------------------------------- TAN-SIP WCS


def _grid():
    gx, gy = np.meshgrid(np.linspace(0, W - 1, 21), np.linspace(0, H - 1, 16))
    return np.stack([gx.ravel(), gy.ravel()], -1)


@pytest.mark.parametrize("terms", [1, 2])
def test_sip_header_reproduces_the_distorted_camera(tmp_path, terms):
    xy, v, _, _ = frame(0.05, -0.008 if terms == 2 else 0.0, noise=0.1, seed=5)
    att = fit_attitude_distorted(*pad(xy, v), W, C, height=H, terms=terms, fit_centre=True)
    h = tan_wcs_header(np.asarray(att.rotation, np.float64), float(att.focal),
                       np.asarray(att.centre_xy, np.float64), W, H, k1=float(att.k1), k2=float(att.k2))
    assert h["CTYPE1"] == "RA---TAN-SIP" and h["CTYPE2"] == "DEC--TAN-SIP"
    assert h["A_ORDER"] == h["B_ORDER"] == (3 if terms == 1 else 5)
    assert h["A_3_0"] == h["A_1_2"] == h["B_2_1"] == h["B_0_3"] == pytest.approx(float(att.k1) / S**2)
    write_wcs(tmp_path / "f.wcs", h)
    h = fits.getheader(tmp_path / "f.wcs")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FITSFixedWarning)  # a header-only file (NAXIS = 0)
        w = WCS(h)
    pix = _grid()
    # pixel -> sky: astropy's all_pix2world of the header against our rays, in pixels at the focal length
    sky = w.all_pix2world(pix, 0)
    ours = np.asarray(pixels_to_rays(att, pix.astype(np.float32)), np.float64)
    err_px = np.radians(_angle_arcsec(radec_to_unit(sky[:, 0], sky[:, 1]), ours) / 3600) * float(att.focal)
    assert err_px.max() < 0.01
    # sky -> pixel: project_radec (astropy's all_world2pix) against our Newton inverse
    ra, dec = unit_to_radec(ours)
    np.testing.assert_allclose(project_radec(h, ra, dec), pix, atol=0.01)
    pxy, ok = project_catalog_distorted(att, ours.astype(np.float32))
    assert np.all(np.asarray(ok)) and np.abs(np.asarray(pxy) - pix).max() < 0.01
    # the inverse polynomials AP/BP by themselves (what other readers use) to 1e-3 px
    cam = camera_from_wcs(h)
    du = np.asarray(undistort_offsets((pix - cam.centre_px).astype(np.float32), float(att.k1),
                                      float(att.k2), S), np.float64)

    def poly(prefix):
        return sum(h[k] * du[:, 0] ** int(k.split("_")[1]) * du[:, 1] ** int(k.split("_")[2])
                   for k in h if k.startswith(prefix + "_") and not k.endswith("ORDER"))

    back = du + np.stack([poly("AP"), poly("BP")], -1)
    assert np.abs(back - (pix - cam.centre_px)).max() < 2e-3
    # read back: the pinhole part by camera_from_wcs, the distortion by radial_distortion_from_wcs
    np.testing.assert_allclose(cam.centre_px, np.asarray(att.centre_xy), atol=1e-9)
    assert cam.focal_px == pytest.approx(float(att.focal), rel=1e-9) and cam.skew < 1e-9
    rd = radial_distortion_from_wcs(h)
    assert rd.k1 == pytest.approx(float(att.k1), rel=1e-9) and rd.scale_px == S and rd.max_px < 1e-9
    assert rd.k2 == pytest.approx(float(att.k2), rel=1e-9, abs=1e-15)


def test_sip_header_defaults_and_errors():
    rot = Rotation.random(random_state=0).as_matrix()
    plain = tan_wcs_header(rot, F, C, W, H)
    zero = tan_wcs_header(rot, F, C, W, H, k1=0.0, k2=0.0)
    assert plain.tostring() == zero.tostring() and "A_ORDER" not in plain and plain["CTYPE1"] == "RA---TAN"
    assert radial_distortion_from_wcs(plain).k1 == 0.0
    with pytest.raises(ValueError, match="fold"):
        tan_wcs_header(rot, F, C, W, H, k1=-0.5)
    with pytest.raises(ValueError, match="finite"):
        tan_wcs_header(rot, F, C, W, H, k1=np.nan)
    with pytest.raises(ValueError, match="distortion_scale_px"):
        tan_wcs_header(rot, F, C, W, H, k1=0.01, distortion_scale_px=0.0)
