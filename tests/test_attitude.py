"""Attitude / plate-scale fit: truth recovery, noise, outliers, degenerate inputs, NumPy/SciPy references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

import mvdt_jax as mj
from mvdt_jax import attitude as att_mod
from mvdt_jax.attitude import fit_attitude, fit_attitude_one, pixels_to_rays, project_catalog
from mvdt_jax.geometry import radec_to_unit, tangent_basis

W_PX = 512
ARCSEC = att_mod.ARCSEC_PER_RAD


def angle_arcsec(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, -1))) * 3600.0


def rotation_angle_arcsec(r1, r2):
    """Angle of the rotation r1^T r2 ``[..., 3, 3]`` in arcsec."""
    r = np.einsum("...ji,...jk->...ik", np.asarray(r1, np.float64), np.asarray(r2, np.float64))
    return np.degrees(Rotation.from_matrix(r.reshape(-1, 3, 3)).magnitude()) * 3600.0


def sensor_case(db, cat, seed, n_maps):
    """Noise-free sensor-protocol maps as fit inputs: (xy right-handed px [B,N,2], v [B,N,3], w [B,N],
    truth dict)."""
    maps = mj.simulate(db, seed, n_maps=n_maps, protocol="sensor", noise_px=0.0, width_px=W_PX)
    xy = np.array(maps.xy, np.float64)  # a physical frame: (x right, y down) is right-handed as it is
    truth = np.asarray(maps.truth)
    w = (truth >= 0) & np.asarray(maps.valid)
    v = np.where(w[..., None], cat.unit_vectors[cat.index_of(np.maximum(truth, 0))], 0.0)
    b = np.asarray(maps.info["boresight"], np.float64)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    roll = np.asarray(maps.info["roll_rad"], np.float64)
    e1, e2 = tangent_basis(b)
    ex = np.cos(roll)[:, None] * e1 + np.sin(roll)[:, None] * e2
    ey = -np.sin(roll)[:, None] * e1 + np.cos(roll)[:, None] * e2
    rot = np.stack([ex, ey, b], axis=-1)  # camera -> sky, columns = camera axes
    info = dict(rotation=rot, boresight=b, roll_deg=np.degrees(roll) % 360.0,
                f_px=np.asarray(maps.info["f_px"], np.float64), centre=np.array([W_PX / 2, W_PX / 2]))
    return xy, v, w.astype(np.float64), info


N_MAPS = 48
NOISE_PX = 0.5


@pytest.fixture(scope="module")
def clean(db12, contest):
    return sensor_case(db12, contest, 11, N_MAPS)


@pytest.fixture(scope="module")
def noisy(clean):
    """The same maps with Gaussian centroid noise (as the simulator adds it: after merging)."""
    xy, v, w, tr = clean
    rng = np.random.default_rng(12)
    return xy + np.where(w[..., None] > 0, rng.normal(0.0, NOISE_PX, xy.shape), 0.0), v, w, tr


# ------------------------------------------------------------------------ NumPy / SciPy reference


def reference_fit(xy, v, w, centre=None, fit_centre=False, n_iter=att_mod.N_ITER):
    """Plain float64 NumPy version of the same algorithm; Wahba by SciPy's ``align_vectors``."""
    use = w > 0
    q, vv, ww = xy[use], v[use] / np.linalg.norm(v[use], axis=1, keepdims=True), w[use]
    m = (ww[:, None] * vv).sum(0)
    m /= np.linalg.norm(m)
    e1, e2 = tangent_basis(m)
    t = np.stack([vv @ e1, vv @ e2], -1) / (vv @ m)[:, None]
    zq, zt = q[:, 0] + 1j * q[:, 1], t[:, 0] + 1j * t[:, 1]
    zqm, ztm = np.average(zq, weights=ww), np.average(zt, weights=ww)
    a = np.sum(ww * (zq - zqm) * np.conj(zt - ztm)) / np.sum(ww * np.abs(zt - ztm) ** 2)
    b = zqm - a * ztm
    f0 = abs(a)
    c0 = np.array([b.real, b.imag]) if centre is None else np.asarray(centre, np.float64)
    qn = (q - c0) / f0
    cn, fn = np.zeros(2), 1.0

    def rays(cn, fn):
        n = np.concatenate([qn - cn, np.full((len(qn), 1), fn)], 1)
        return n / np.linalg.norm(n, axis=1, keepdims=True), np.linalg.norm(n, axis=1)

    def wahba(d):
        return Rotation.align_vectors(vv, d, weights=ww)[0].as_matrix()  # vv ~ R d

    for _ in range(n_iter):
        d, nn = rays(cn, fn)
        rot = wahba(d)
        u = vv @ rot
        e = u - d
        proj = (np.eye(3)[None] - d[:, :, None] * d[:, None, :]) / nn[:, None, None]
        skew = np.zeros((len(u), 3, 3))
        skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -u[:, 2], u[:, 1], -u[:, 0]
        skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = u[:, 2], -u[:, 1], u[:, 0]
        jac = np.concatenate([skew, -proj[:, :, 2:3], proj[:, :, :2]], -1)
        free = np.array([1, 1, 1, 1, fit_centre, fit_centre], bool)
        jf = jac[:, :, free]
        h = np.einsum("n,nki,nkj->ij", ww, jf, jf)
        g = np.einsum("n,nki,nk->i", ww, jf, e)
        delta = -np.linalg.solve(h, g)
        fn += delta[3]
        if fit_centre:
            cn = cn + delta[4:6]
    d, _ = rays(cn, fn)
    rot = wahba(d)
    resid = angle_arcsec(d @ rot.T, vv)
    return dict(rotation=rot, focal=fn * f0, centre=c0 + cn * f0, residual=resid,
                rms=np.sqrt(np.average(resid**2, weights=ww)))


# ------------------------------------------------------------------------ truth recovery


def test_recovers_sensor_truth_noise_free(clean):
    xy, v, w, tr = clean
    att = fit_attitude(xy, v, w, width=W_PX, centre_xy=tr["centre"])
    assert np.all(np.asarray(att.ok))
    rot_err = rotation_angle_arcsec(att.rotation, tr["rotation"])
    # roll is the weak axis (a 1" roll moves a star 3 deg off axis by 0.05"): a few arcsec at most
    assert np.median(rot_err) < 3.0 and rot_err.max() < 20.0
    assert np.abs(np.asarray(att.focal) / tr["f_px"] - 1).max() < 1e-5
    assert np.abs(np.asarray(att.fov_deg) - 12.0).max() < 1e-3
    np.testing.assert_allclose(np.asarray(att.centre_xy), np.broadcast_to(tr["centre"], (len(xy), 2)))
    bore_err = angle_arcsec(np.asarray(att.rotation)[:, :, 2], tr["boresight"])
    assert np.median(bore_err) < 0.2 and bore_err.max() < 2.0
    bore = radec_to_unit(np.asarray(att.ra_deg), np.asarray(att.dec_deg))  # float32 degrees: ~0.1"
    assert angle_arcsec(bore, tr["boresight"]).max() < 3.0
    droll = (np.asarray(att.roll_deg) - tr["roll_deg"] + 180.0) % 360.0 - 180.0
    assert np.abs(droll).max() < 0.01
    q_true = Rotation.from_matrix(tr["rotation"]).as_quat()  # scalar-last, like ours
    q = np.asarray(att.quaternion, np.float64)
    assert np.all(q[:, 3] >= 0)
    assert np.abs(np.abs(np.sum(q * q_true, -1)) - 1).max() < 1e-6
    # noise-free: residuals are float32 rounding plus the simulator's 2 px merging of close stars
    assert np.median(np.asarray(att.rms_arcsec)) < 0.3
    assert np.asarray(att.n_used).tolist() == w.sum(1).astype(int).tolist()


def test_fit_centre_recovers_sensor_centre_noise_free(clean):
    xy, v, w, tr = clean
    att = fit_attitude(xy, v, w, width=W_PX, fit_centre=True)  # starts at the similarity origin
    assert np.all(np.asarray(att.ok))
    centre_err = np.abs(np.asarray(att.centre_xy) - tr["centre"]).max(-1)
    assert np.median(centre_err) < 0.05 and centre_err.max() < 1.0
    assert np.abs(np.asarray(att.fov_deg) - 12.0).max() < 1e-3
    assert np.median(rotation_angle_arcsec(att.rotation, tr["rotation"])) < 2.0


def test_paper_protocol_scale_and_centre(db12, contest):
    maps = mj.simulate(db12, 5, n_maps=N_MAPS, protocol="paper")  # same [B, N] as the sensor maps
    truth = np.asarray(maps.truth)
    w = ((truth >= 0) & np.asarray(maps.valid)).astype(np.float64)
    v = contest.unit_vectors[contest.index_of(np.maximum(truth, 0))]
    att = fit_attitude(maps.xy, v, w, width=W_PX, fit_centre=True)
    assert np.all(np.asarray(att.ok))
    scale = np.asarray(maps.info["scale"], np.float64)
    assert np.abs(np.asarray(att.focal) / scale - 1).max() < 1e-4  # paper maps: tangent units x scale
    assert np.abs(np.asarray(att.centre_xy)).max() / scale.min() < 1e-4  # projection centre = origin
    centre_star = contest.unit_vectors[contest.index_of(np.asarray(maps.info["centre_id"]))]
    bore = radec_to_unit(np.asarray(att.ra_deg), np.asarray(att.dec_deg))
    assert angle_arcsec(bore, centre_star).max() < 2.0
    assert np.asarray(att.rms_arcsec).max() < 0.5


def test_noise_gives_noise_sized_residuals(noisy):
    xy, v, w, tr = noisy
    sigma_px = NOISE_PX
    att = fit_attitude(xy, v, w, width=W_PX, centre_xy=tr["centre"])
    assert np.all(np.asarray(att.ok))
    resid = np.asarray(att.residual_arcsec)
    px_arcsec = np.asarray(att.plate_scale_arcsec)[:, None]
    # per-star residual = |2-D noise| in angle: RMS sqrt(2) sigma, less the 4 fitted parameters' share
    pooled = np.sqrt(np.sum(w * (resid / px_arcsec) ** 2) / np.sum(w))
    dof = np.sqrt(1 - 4 / (2 * np.sum(w, 1))).mean()
    assert 0.85 < pooled / (np.sqrt(2) * sigma_px * dof) < 1.15
    # 0.5 px = 42": the boresight to a few arcsec, roll (the weak axis) to a few arcmin
    bore_err = angle_arcsec(np.asarray(att.rotation)[:, :, 2], tr["boresight"])
    assert np.median(bore_err) < 20.0
    assert np.median(rotation_angle_arcsec(att.rotation, tr["rotation"])) < 300.0
    assert np.abs(np.asarray(att.fov_deg) - 12.0).max() < 0.05
    # the unused (padding) rows carry the no-vector sentinel, never NaN
    assert np.all(resid[w == 0] == att_mod.NO_VECTOR_RESIDUAL_ARCSEC)


def test_zero_weight_outliers_do_not_matter(noisy, contest):
    xy, v, w, tr = noisy
    rng = np.random.default_rng(3)
    v_bad, w_bad, xy_bad = v.copy(), w.copy(), xy.copy()
    for b in range(len(xy)):
        idx = np.flatnonzero(w[b])[:2]
        v_bad[b, idx] = contest.unit_vectors[rng.integers(0, len(contest), len(idx))]  # wrong stars
        w_bad[b, idx] = 0.0
        pad = np.flatnonzero(w[b] == 0)[:1]
        xy_bad[b, pad] = 1e6  # garbage on a padding row
        v_bad[b, pad] = np.nan
    good = w_bad.copy()
    a = fit_attitude(xy_bad, v_bad, w_bad, width=W_PX, centre_xy=tr["centre"])
    vv = np.where(good[..., None] > 0, v, 0.0)
    b_ = fit_attitude(np.where(good[..., None] > 0, xy, 0.0), vv, good, width=W_PX, centre_xy=tr["centre"])
    assert np.array_equal(np.asarray(a.ok), np.asarray(b_.ok))
    assert rotation_angle_arcsec(a.rotation, b_.rotation).max() < 0.05
    np.testing.assert_allclose(np.asarray(a.focal), np.asarray(b_.focal), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(a.rms_arcsec), np.asarray(b_.rms_arcsec), rtol=1e-4, atol=1e-3)
    for x in a:
        assert np.all(np.isfinite(np.asarray(x)))
    # the wrong candidates (weight 0) still get their residual: far larger than a real match
    wrong = (w > 0) & (w_bad == 0)
    assert np.asarray(a.residual_arcsec)[wrong].min() > 100 * np.asarray(a.rms_arcsec).max()


# ------------------------------------------------------------------------ degenerate inputs


def _degenerate_cases():
    rng = np.random.default_rng(0)
    c = radec_to_unit(40.0, 20.0)
    e1, e2 = tangent_basis(c)
    t = rng.uniform(-0.08, 0.08, (8, 2))
    v = c + t[:, :1] * e1 + t[:, 1:] * e2
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    xy = 3000.0 * t @ np.array([[0.6, -0.8], [0.8, 0.6]]).T + 17.0
    cases = {}
    for n in (0, 1, 2):
        w = np.zeros(8)
        w[:n] = 1
        cases[f"{n} matches"] = (xy, v, w)
    s = np.linspace(-0.07, 0.07, 5)
    t_line = np.zeros((8, 2))
    t_line[:5] = np.stack([s, 0.5 * s + 0.01], -1)
    v_line = c + t_line[:, :1] * e1 + t_line[:, 1:] * e2
    v_line /= np.linalg.norm(v_line, axis=1, keepdims=True)
    cases["collinear"] = (3000.0 * t_line, v_line, (np.arange(8) < 5).astype(float))
    xy_dup, v_dup = xy.copy(), v.copy()
    xy_dup[1:3], v_dup[1:3] = xy_dup[0], v_dup[0]
    cases["duplicates"] = (xy_dup, v_dup, (np.arange(8) < 4).astype(float))  # 4 rows, 2 distinct
    cases["all zero"] = (np.zeros((8, 2)), np.zeros((8, 3)), np.ones(8))
    xy_nan, v_nan = xy.copy(), v.copy()
    xy_nan[:] = np.nan
    cases["nan points"] = (xy_nan, v_nan, np.ones(8))
    return cases


@pytest.mark.parametrize("fit_centre", [False, True])
def test_degenerate_inputs_not_ok_and_finite(clean, fit_centre):
    cases = _degenerate_cases()
    n = clean[0].shape[1]  # pad to the shape of the other tests: no extra compilation
    xy = np.zeros((N_MAPS, n, 2))
    v = np.zeros((N_MAPS, n, 3))
    w = np.zeros((N_MAPS, n))
    for b, (cx, cv, cw) in enumerate(cases.values()):
        xy[b, :8], v[b, :8], w[b, :8] = cx, cv, cw
    good = len(cases)  # the same geometry with all 8 stars is fine
    xy[good, :8], v[good, :8], w[good, :8] = cases["0 matches"][0], cases["0 matches"][1], 1.0
    centre = None if fit_centre else np.array([17.0, 17.0])  # the true centre of the 8-star geometry
    att = fit_attitude(xy, v, w, width=W_PX, centre_xy=centre, fit_centre=fit_centre)
    ok = np.asarray(att.ok)
    for b, name in enumerate(cases):
        assert not ok[b], name
    for field, x in zip(att._fields, att, strict=True):
        assert np.all(np.isfinite(np.asarray(x))), field
    assert ok[good] and float(att.rms_arcsec[good]) < 0.5
    np.testing.assert_allclose(float(att.focal[good]), 3000.0, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(att.centre_xy[good]), [17.0, 17.0], atol=0.5)


def test_mirrored_map_gives_large_residuals(clean):
    xy, v, w, tr = clean
    flip = np.array([1.0, -1.0])  # the mirror image (wrong parity), its centre mirrored with it
    att = fit_attitude(xy * flip, v, w, width=W_PX, centre_xy=tr["centre"] * flip)
    px = np.asarray(att.plate_scale_arcsec)
    assert np.median(np.asarray(att.rms_arcsec) / px) > 20  # tens of pixels: unmistakable


# ------------------------------------------------------------------------ references


@pytest.mark.parametrize("fit_centre", [False, True])
def test_matches_numpy_reference(noisy, clean, fit_centre):
    xy, v, w, tr = clean if fit_centre else noisy  # a fitted centre is only well posed without noise
    centre = None if fit_centre else tr["centre"]
    n_iter = att_mod.N_ITER
    att = fit_attitude(xy, v, w, width=W_PX, centre_xy=centre, fit_centre=fit_centre)
    # a fitted centre trades against the rotation: 0.01 px of centre = 0.8" of rotation at 84"/px
    rot_tol = 5.0 if fit_centre else 0.5
    for b in range(12):
        ref = reference_fit(xy[b], v[b], w[b], centre=centre, fit_centre=fit_centre, n_iter=n_iter)
        assert rotation_angle_arcsec(att.rotation[b], ref["rotation"])[0] < rot_tol
        np.testing.assert_allclose(float(att.focal[b]), ref["focal"], rtol=2e-5)
        np.testing.assert_allclose(np.asarray(att.centre_xy[b]), ref["centre"], atol=0.05)
        use = w[b] > 0
        np.testing.assert_allclose(np.asarray(att.residual_arcsec[b])[use], ref["residual"], atol=0.3)
        np.testing.assert_allclose(float(att.rms_arcsec[b]), ref["rms"], rtol=1e-2, atol=0.1)


def test_fixed_point_is_the_angular_least_squares_optimum(noisy):
    xy, v, w, tr = noisy
    att = fit_attitude(xy, v, w, width=W_PX, centre_xy=tr["centre"])
    for b in range(4):
        use = w[b] > 0
        q, vv = xy[b, use] - tr["centre"], v[b, use]

        def resid(p, q=q, vv=vv):
            rays = np.concatenate([q, np.full((len(q), 1), p[3])], 1)
            rays /= np.linalg.norm(rays, axis=1, keepdims=True)
            s = Rotation.from_rotvec(p[:3]).apply(rays)
            return np.cross(s, vv).ravel()  # |s x v| = sin(angle)

        p0 = np.r_[Rotation.from_matrix(tr["rotation"][b]).as_rotvec(), tr["f_px"][b] * 1.01]
        sol = least_squares(resid, p0, x_scale=np.r_[1e-3, 1e-3, 1e-3, 10.0], xtol=1e-14, ftol=1e-14)
        r_ls = Rotation.from_rotvec(sol.x[:3]).as_matrix()
        assert rotation_angle_arcsec(att.rotation[b], r_ls)[0] < 0.5
        np.testing.assert_allclose(float(att.focal[b]), sol.x[3], rtol=2e-5)


def test_wahba_and_quaternion_match_scipy():
    rng = np.random.default_rng(1)
    rots = Rotation.random(64, random_state=2)
    mats = rots.as_matrix()
    # include rotations near 180 deg about each axis (the quaternion's other branches)
    extra = Rotation.from_rotvec(np.deg2rad(179.9) * np.eye(3)).as_matrix()
    mats = np.concatenate([mats, extra, np.eye(3)[None]])
    q = np.asarray(jax.vmap(att_mod.matrix_to_quaternion)(jnp.asarray(mats, jnp.float32)), np.float64)
    q_ref = Rotation.from_matrix(mats).as_quat()
    assert np.abs(np.abs(np.sum(q * q_ref, -1)) - 1).max() < 1e-6
    assert np.all(q[:, 3] >= 0)
    r = rng.normal(size=(64, 6, 3))
    r /= np.linalg.norm(r, axis=-1, keepdims=True)
    vv = np.einsum("bij,bnj->bni", mats[:64], r) + 0.01 * rng.normal(size=r.shape)
    wt = rng.uniform(0.5, 2.0, (64, 6))
    got = np.asarray(jax.vmap(att_mod.wahba_svd)(jnp.asarray(vv, jnp.float32), jnp.asarray(r, jnp.float32),
                                                 jnp.asarray(wt, jnp.float32)))
    for b in range(64):
        ref = Rotation.align_vectors(vv[b], r[b], weights=wt[b])[0].as_matrix()
        assert rotation_angle_arcsec(got[b], ref)[0] < 1.0
        assert abs(np.linalg.det(got[b]) - 1) < 1e-5


# ------------------------------------------------------------------------ helpers, jit, vmap


def test_project_catalog_and_pixels_to_rays(noisy, contest):
    xy, v, w, tr = noisy
    att = fit_attitude(xy, v, w, width=W_PX, centre_xy=tr["centre"])
    # batched attitude against the shared catalog [K, 3] -> [B, K, 2]
    cat_xy, front = project_catalog(att, contest.unit_vectors)
    assert cat_xy.shape == (len(xy), len(contest), 2) and front.shape == (len(xy), len(contest))
    assert np.all(np.isfinite(np.asarray(cat_xy)))
    assert 0.3 < float(np.mean(front)) < 0.7  # about half the sky is in front of the camera
    # matched stars reproject onto their centroids (noise 0.5 px)
    pxy, pfront = project_catalog(att, v)
    d = np.linalg.norm(np.asarray(pxy) - xy, axis=-1)[w > 0]
    assert np.all(np.asarray(pfront)[w > 0]) and np.sqrt(np.mean(d**2)) < 1.0
    # observed rays agree with the catalog to the residual
    rays = np.asarray(pixels_to_rays(att, xy))
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(angle_arcsec(rays, v)[w > 0], np.asarray(att.residual_arcsec)[w > 0], atol=0.5)
    # a single map's attitude works too, and the round trip sky -> map -> sky is exact
    one = jax.tree_util.tree_map(lambda a: a[0], att)
    use = w[0] > 0
    back = pixels_to_rays(one, project_catalog(one, v[0, use])[0])
    assert angle_arcsec(back, v[0, use]).max() < 0.2
    # behind the camera
    _, behind = project_catalog(one, -np.asarray(one.rotation)[:, 2][None])
    assert not bool(behind[0])


def test_one_map_inside_user_jit_vmap_equals_batched(noisy):
    xy, v, w, tr = noisy
    xy32, v32, w32 = (jnp.asarray(a, jnp.float32) for a in (xy, v, w))

    @jax.jit
    def user_kernel(xy, v, w):
        return jax.vmap(lambda a, b, c: fit_attitude_one(a, b, c, width=512.0,
                                                         centre_xy=jnp.array([256.0, 256.0])))(xy, v, w)

    a = user_kernel(xy32, v32, w32)
    b = fit_attitude(xy, v, w, width=W_PX, centre_xy=tr["centre"])
    assert a.rotation.dtype == jnp.float32 and a.n_used.dtype == jnp.int32 and a.ok.dtype == jnp.bool_
    np.testing.assert_allclose(np.asarray(a.rotation), np.asarray(b.rotation), atol=1e-6)
    np.testing.assert_allclose(np.asarray(a.fov_deg), np.asarray(b.fov_deg), rtol=1e-6)
    assert b.rotation.shape == (len(xy), 3, 3) and b.residual_arcsec.shape == w.shape
    assert b.quaternion.shape == (len(xy), 4) and b.centre_xy.shape == (len(xy), 2)


def _fit_fast(xy, v, w, centre):
    one = jax.jit(jax.vmap(lambda x, vv, ww: fit_attitude_one(x, vv, ww, centre_xy=centre, fast=True)))
    return one(jnp.asarray(xy, jnp.float32), jnp.asarray(v, jnp.float32), jnp.asarray(w, jnp.float32))


def test_fast_fit_reaches_the_default_fits_optimum(noisy):
    """The LAPACK-free fit (the cascade's first fit) from the similarity's rotation: with a known centre
    the optimum of the default fit (Wahba's SVD, then Gauss-Newton), to float32 rounding."""
    xy, v, w, tr = noisy
    ref = fit_attitude(xy, v, w, width=W_PX, centre_xy=tr["centre"])
    fast = _fit_fast(xy, v, w, tr["centre"])
    np.testing.assert_array_equal(np.asarray(fast.ok), np.asarray(ref.ok))
    assert np.asarray(ref.ok).all()
    assert np.max(rotation_angle_arcsec(fast.rotation, ref.rotation)) < 0.05
    np.testing.assert_allclose(np.asarray(fast.focal), np.asarray(ref.focal), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(fast.rms_arcsec), np.asarray(ref.rms_arcsec), atol=0.01)


def test_fast_fit_degenerate_inputs_not_ok_and_finite():
    cases = _degenerate_cases()
    xy, v, w = (np.stack([c[i] for c in cases.values()]) for i in range(3))
    att = _fit_fast(xy, v, w, np.array([17.0, 17.0]))
    assert not np.asarray(att.ok).any()
    for field, x in zip(att._fields, att, strict=True):
        assert np.all(np.isfinite(np.asarray(x))), field


def test_gauss_newton_step_without_the_frozen_centre_equals_the_full_system():
    """The fast fit with a known centre solves a 4 x 4 system (rotation, focal): the step of the 6 x 6
    system whose centre rows and columns are frozen (the identity), for both solvers."""
    rng = np.random.default_rng(3)
    n = 12
    vn = rng.normal(size=(n, 3)) * [0.05, 0.05, 0] + [0, 0, 1]
    vn = jnp.asarray(vn / np.linalg.norm(vn, axis=1, keepdims=True), jnp.float32)
    qn = jnp.asarray(vn[:, :2] / vn[:, 2:] + rng.normal(size=(n, 2)) * 1e-3, jnp.float32)
    w = jnp.asarray(rng.uniform(0.5, 1.0, n), jnp.float32).at[3].set(0.0)
    rot = jnp.asarray(Rotation.from_rotvec([1e-3, -2e-3, 5e-3]).as_matrix(), jnp.float32)
    cn, fn = jnp.zeros(2, jnp.float32), jnp.float32(1.01)
    free = jnp.array([1, 1, 1, 1, 0, 0], jnp.float32)
    for unrolled in (True, False):
        full = att_mod._gn_step(rot, qn, vn, w, cn, fn, free, unrolled=unrolled, n_par=6)
        small = att_mod._gn_step(rot, qn, vn, w, cn, fn, free, unrolled=unrolled, n_par=4)
        assert small.shape == (6,) and np.all(np.asarray(small[4:]) == 0) and np.abs(full[:4]).max() > 1e-5
        np.testing.assert_allclose(np.asarray(small), np.asarray(full), rtol=1e-5, atol=1e-9)
