"""FITS TAN WCS of solved frames (mvdt_jax.wcs), checked against astropy and astrometry.net's solutions."""

import warnings
from pathlib import Path

import numpy as np
import pytest
from astropy.io import fits
from astropy.wcs import WCS, FITSFixedWarning

from mvdt_jax import wcs as mw

ARCSEC_PER_RAD = 180.0 / np.pi * 3600.0
SHARED = Path(__file__).resolve().parents[2] / "shared"
OST = SHARED / "data" / "real_frames" / "openstartracker"
OST_FRAMES = ("img0", "img2", "img3")
needs_ost = pytest.mark.skipif(not (OST / "img0.wcs").exists(), reason="shared openstartracker frames absent")


def _wcs(header):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FITSFixedWarning)  # header-only files have NAXIS = 0
        return WCS(header)


def _random_rotation(rng, proper=True):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    if not proper:
        q[:, 1] = -q[:, 1]  # a mirrored camera: Y axis flipped
    return q


def _rays(xy, focal, centre):
    """Pixel ``[K, 2]`` (0-based, y down) -> camera rays ``[K, 3]`` of the project's pinhole model."""
    d = np.concatenate([np.asarray(xy) - centre, np.full((len(xy), 1), focal)], axis=1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _pinhole(rotation, focal, centre, ra_deg, dec_deg):
    """Sky -> 0-based pixels with the convention, independent of the module: d = R^T s."""
    ra, dec = np.deg2rad(ra_deg), np.deg2rad(dec_deg)
    s = np.stack([np.cos(ra) * np.cos(dec), np.sin(ra) * np.cos(dec), np.sin(dec)], axis=-1)
    d = s @ rotation
    return centre + focal * d[:, :2] / d[:, 2:3]


def _radec(v):
    return np.rad2deg(np.arctan2(v[:, 1], v[:, 0])) % 360.0, np.rad2deg(np.arcsin(np.clip(v[:, 2], -1, 1)))


def _cameras(rng, n, proper=True):
    for i in range(n):
        rot = _random_rotation(rng, proper)
        if i == 0:  # boresight exactly on a pole: FITS's east follows the meridian CRVAL1 there
            rot = np.diag([1.0, -1.0, -1.0]) if proper else np.diag([1.0, 1.0, -1.0])
        width, height = int(rng.integers(320, 4000)), int(rng.integers(240, 3000))
        focal = float(rng.uniform(0.8, 8.0)) * max(width, height)
        centre = np.array([width, height]) / 2.0 - 0.5 + rng.normal(scale=20.0, size=2)
        yield rot, focal, centre, width, height


def test_round_trip_against_astropy(tmp_path):
    rng = np.random.default_rng(7)
    for k, (rot, focal, centre, width, height) in enumerate(_cameras(rng, 12)):
        header = mw.tan_wcs_header(rot, focal, centre, width, height, date_obs="2024-05-01T22:00:00")
        w = _wcs(header)
        assert header["CTYPE1"] == "RA---TAN" and header["CTYPE2"] == "DEC--TAN"
        assert header["IMAGEW"] == width and header["IMAGEH"] == height
        assert header["MJD-OBS"] == pytest.approx(60431.916667, abs=1e-6)
        cd = np.array([[header["CD1_1"], header["CD1_2"]], [header["CD2_1"], header["CD2_2"]]])
        assert np.linalg.det(cd) > 0
        np.testing.assert_allclose([header["CRPIX1"], header["CRPIX2"]], centre + 1.0, atol=1e-12)

        # random sky points inside the field: astropy's pixels = the convention's pinhole pixels
        xy = rng.uniform([-0.5, -0.5], [width - 0.5, height - 0.5], size=(200, 2))
        ra, dec = _radec(_rays(xy, focal, centre) @ rot.T)
        ours = _pinhole(rot, focal, centre, ra, dec)
        theirs = np.stack(w.all_world2pix(ra, dec, 0), axis=-1)
        np.testing.assert_allclose(theirs, ours, atol=1e-6, rtol=0)
        np.testing.assert_allclose(ours, xy, atol=1e-6, rtol=0)
        np.testing.assert_allclose(mw.project_radec(header, ra, dec), ours, atol=1e-6, rtol=0)

        # the frame's corners back to the same sky directions
        corners = np.array([[-0.5, -0.5], [width - 0.5, -0.5], [-0.5, height - 0.5],
                            [width - 0.5, height - 0.5]])
        cra, cdec = w.all_pix2world(corners[:, 0], corners[:, 1], 0)
        v = np.stack([np.cos(np.deg2rad(cra)) * np.cos(np.deg2rad(cdec)),
                      np.sin(np.deg2rad(cra)) * np.cos(np.deg2rad(cdec)), np.sin(np.deg2rad(cdec))], axis=-1)
        chord = np.linalg.norm(v - _rays(corners, focal, centre) @ rot.T, axis=1)  # = angle when small
        assert np.all(chord * ARCSEC_PER_RAD < 1e-6)

        # the camera read back from the header
        cam = mw.camera_from_wcs(header)
        np.testing.assert_allclose(cam.rotation, rot, atol=1e-12)
        assert cam.focal_px == pytest.approx(focal, rel=1e-12)
        np.testing.assert_allclose(cam.centre_px, centre, atol=1e-12)
        assert cam.parity == 1 and cam.skew < 1e-12
        assert cam.plate_scale_arcsec_per_px == pytest.approx(ARCSEC_PER_RAD / focal, rel=1e-12)
        assert cam.fov_deg == pytest.approx(np.rad2deg(2 * np.arctan(width / (2 * focal))), rel=1e-12)
        assert (cam.width_px, cam.height_px) == (width, height)
        np.testing.assert_allclose(mw.project_radec(cam, ra, dec), ours, atol=1e-6, rtol=0)
        assert 0.0 <= cam.roll_deg < 360.0
        if k > 0:  # roll as mvdt_jax.attitude defines it: angle from east to X, towards north
            b = rot[:, 2]
            east = np.cross([0.0, 0.0, 1.0], b)
            east /= np.linalg.norm(east)
            north = np.cross(b, east)
            roll = np.rad2deg(np.arctan2(rot[:, 0] @ north, rot[:, 0] @ east)) % 360.0
            assert abs((cam.roll_deg - roll + 180.0) % 360.0 - 180.0) < 1e-9

        # written and read back: the same WCS
        path = tmp_path / f"frame{k}.wcs"
        mw.write_wcs(path, header)
        back = fits.getheader(path)
        assert back["NAXIS"] == 0 and "mvdt-jax" in str(back["COMMENT"])
        w2 = _wcs(back)
        np.testing.assert_allclose(np.stack(w2.all_world2pix(ra, dec, 0), axis=-1), ours, atol=1e-6, rtol=0)
        np.testing.assert_allclose(mw.camera_from_wcs(path).rotation, rot, atol=1e-12)


def test_mirrored_camera_has_negative_parity():
    rng = np.random.default_rng(3)
    for rot, focal, centre, width, height in _cameras(rng, 5, proper=False):
        assert np.linalg.det(rot) < 0
        header = mw.tan_wcs_header(rot, focal, centre, width, height)
        cd = np.array([[header["CD1_1"], header["CD1_2"]], [header["CD2_1"], header["CD2_2"]]])
        assert np.linalg.det(cd) < 0
        cam = mw.camera_from_wcs(header)
        assert cam.parity == -1
        assert cam.plate_scale_arcsec_per_px == pytest.approx(ARCSEC_PER_RAD / focal, rel=1e-12)
        np.testing.assert_allclose(cam.rotation, rot, atol=1e-12)
        xy = rng.uniform([0, 0], [width - 1, height - 1], size=(50, 2))
        ra, dec = _radec(_rays(xy, focal, centre) @ rot.T)
        theirs = np.stack(_wcs(header).all_world2pix(ra, dec, 0), axis=-1)
        np.testing.assert_allclose(theirs, xy, atol=1e-6, rtol=0)
        np.testing.assert_allclose(mw.project_radec(cam, ra, dec), xy, atol=1e-6, rtol=0)


def _linear_header(**cards):
    h = fits.Header()
    base = dict(CTYPE1="RA---TAN", CTYPE2="DEC--TAN", CUNIT1="deg", CUNIT2="deg", CRVAL1=250.0, CRVAL2=-35.0,
                CRPIX1=400.5, CRPIX2=300.5, IMAGEW=800, IMAGEH=600)
    for key, value in {**base, **cards}.items():
        h[key] = value
    return h


C, S = np.cos(np.deg2rad(20.0)), np.sin(np.deg2rad(20.0))


@pytest.mark.parametrize("cards, parity", [
    (dict(CDELT1=-0.01, CDELT2=0.01, PC1_1=C, PC1_2=S, PC2_1=-S, PC2_2=C), -1),
    (dict(CDELT1=0.01, CDELT2=0.01, CROTA2=33.0), 1),
    (dict(CD1_1=-0.01, CD1_2=0.002, CD2_1=-0.002, CD2_2=-0.01, LONPOLE=150.0), 1),
    (dict(CD1_1=0.003, CD1_2=-0.01, CD2_1=0.01, CD2_2=0.003, CRVAL2=90.0, CRVAL1=40.0), 1),
    (dict(CTYPE1="DEC--TAN", CTYPE2="RA---TAN", CRVAL1=-35.0, CRVAL2=250.0, CD1_1=0.0, CD1_2=-0.01,
          CD2_1=-0.01, CD2_2=0.0), 1),
])
def test_other_linear_forms_match_astropy(cards, parity):
    """PC + CDELT, CROTA, LONPOLE, a polar CRVAL and Dec-first axes: camera_from_wcs + the pinhole
    model reproduce astropy's pixels."""
    header = _linear_header(**cards)
    w = _wcs(header)
    cam = mw.camera_from_wcs(header)
    assert cam.parity == parity and cam.skew < 1e-12
    scale = np.sqrt(abs(np.linalg.det(w.pixel_scale_matrix))) * 3600.0
    assert cam.plate_scale_arcsec_per_px == pytest.approx(scale, rel=1e-9)
    xy = np.random.default_rng(1).uniform([0, 0], [799, 599], size=(100, 2))
    world = w.all_pix2world(xy, 0)
    ra, dec = (world[:, 1], world[:, 0]) if cards.get("CTYPE1") == "DEC--TAN" else (world[:, 0], world[:, 1])
    np.testing.assert_allclose(mw.project_radec(cam, ra, dec), xy, atol=1e-6, rtol=0)
    np.testing.assert_allclose(mw.project_radec(header, ra, dec), xy, atol=1e-6, rtol=0)


def test_skewed_cd_is_reported():
    header = _linear_header(CDELT1=-0.01, CDELT2=0.012, PC1_1=0.9, PC1_2=0.3, PC2_1=-0.2, PC2_2=0.95)
    cam = mw.camera_from_wcs(header)
    sv = np.linalg.svd(_wcs(header).pixel_scale_matrix, compute_uv=False)
    assert cam.skew == pytest.approx(1.0 - sv[1] / sv[0], rel=1e-9)
    assert cam.plate_scale_arcsec_per_px == pytest.approx(np.sqrt(sv[0] * sv[1]) * 3600.0, rel=1e-9)


def test_boresight_roll_difference_known_rotations():
    rng = np.random.default_rng(11)
    rot = _random_rotation(rng)
    x, y, z = rot.T
    tilt, roll = np.deg2rad(10.0 / 3600.0), np.deg2rad(30.0 / 3600.0)

    def about(axis, angle):
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)

    bore, dr = mw.boresight_roll_difference_arcsec(rot, about(z, roll) @ rot)
    assert bore == pytest.approx(0.0, abs=1e-6) and dr == pytest.approx(30.0, abs=1e-6)
    bore, dr = mw.boresight_roll_difference_arcsec(rot, about(x, tilt) @ rot)
    assert bore == pytest.approx(10.0, abs=1e-6) and dr == pytest.approx(0.0, abs=1e-6)
    bore, dr = mw.boresight_roll_difference_arcsec(rot, about(y, tilt) @ about(z, -roll) @ rot)
    assert bore == pytest.approx(10.0, abs=1e-6) and dr == pytest.approx(-30.0, abs=1e-4)
    bore, dr = mw.boresight_roll_difference_arcsec(rot, about(z, np.deg2rad(190.0)) @ rot)
    assert dr == pytest.approx(-170.0 * 3600.0, abs=1e-6)
    # the roll difference has roll_deg's sense
    cam_a = mw.camera_from_wcs(mw.tan_wcs_header(rot, 1000.0, [320, 240], 640, 480))
    cam_b = mw.camera_from_wcs(mw.tan_wcs_header(about(z, roll) @ rot, 1000.0, [320, 240], 640, 480))
    assert (cam_b.roll_deg - cam_a.roll_deg) * 3600.0 == pytest.approx(30.0, abs=1e-6)


def test_errors(tmp_path):
    header = mw.tan_wcs_header(np.eye(3), 1000.0, [320, 240], 640, 480)
    with pytest.raises(OSError, match="cannot write WCS file"):
        mw.write_wcs(tmp_path / "no" / "such" / "dir" / "x.wcs", header)
    mw.write_wcs(tmp_path / "x.wcs", header)
    with pytest.raises(OSError, match="cannot write WCS file"):
        mw.write_wcs(tmp_path / "x.wcs", header, overwrite=False)
    with pytest.raises(ValueError, match="expected an astropy Header"):
        mw.write_wcs(tmp_path / "y.wcs", {"CTYPE1": "RA---TAN"})
    with pytest.raises(ValueError, match="not orthonormal"):
        mw.tan_wcs_header(np.eye(3) * 2.0, 1000.0, [320, 240], 640, 480)
    with pytest.raises(ValueError, match="not an ISO time"):
        mw.tan_wcs_header(np.eye(3), 1000.0, [320, 240], 640, 480, date_obs="yesterday")
    with pytest.raises(ValueError, match="TAN"):
        mw.camera_from_wcs(_linear_header(CTYPE1="RA---SIN", CTYPE2="DEC--SIN", CD1_1=0.01, CD2_2=0.01))
    with pytest.raises(OSError, match="cannot read"):
        mw.read_astrometry_net(tmp_path / "missing.wcs")
    table = fits.BinTableHDU.from_columns([fits.Column(name="field_x", format="D", array=[1.0])])
    fits.HDUList([fits.PrimaryHDU(), table]).writeto(tmp_path / "bad.corr")
    with pytest.raises(ValueError, match="field_y, index_ra, index_dec"):
        mw.read_astrometry_net(tmp_path / "x.wcs", tmp_path / "bad.corr")


@needs_ost
@pytest.mark.parametrize("frame", OST_FRAMES)
def test_openstartracker_astrometry_net_solutions(frame):
    """astrometry.net's own solutions of real frames: the external check of the pixel convention."""
    sol = mw.read_astrometry_net(OST / f"{frame}.wcs", OST / f"{frame}.corr")
    cam = sol.camera
    assert (sol.width_px, sol.height_px) == (1392, 1040)
    w = _wcs(sol.header)
    assert np.linalg.det(w.pixel_scale_matrix) > 0  # physical camera in (column, row) pixels
    assert cam.parity == 1 and cam.skew < 0.01
    assert 15.7 < cam.plate_scale_arcsec_per_px < 15.8
    assert cam.fov_deg == pytest.approx(6.1, abs=0.05)
    assert len(sol.field_xy_px) >= 10 and sol.index_radec_deg.shape == sol.field_xy_px.shape

    # the .corr's index_x/index_y are astropy's 1-based projections (SIP included) of index_ra/dec
    corr = fits.getdata(OST / f"{frame}.corr", 1)
    sip = mw.project_radec(sol, *sol.index_radec_deg.T)
    np.testing.assert_allclose(sip + 1.0, np.stack([corr["index_x"], corr["index_y"]], -1), atol=0.02)

    # our pinhole model (the linear TAN part, SIP ignored) lands the index stars on the field stars
    ours = mw.project_radec(cam, *sol.index_radec_deg.T)
    miss = np.linalg.norm(ours - sol.field_xy_px, axis=1)
    good = sol.match_weight > 0.9  # astrometry.net's loose matches near its tolerance excluded
    assert np.median(miss) < 2.0 and np.max(miss[good]) < 8.0
    assert np.median(np.linalg.norm(sip - sol.field_xy_px, axis=1)) < 1.0


@needs_ost
def test_openstartracker_field_positions_are_image_pixels():
    """The .corr field positions minus 1 sit on stars of the PNG read as (column, row from the top)."""
    import imageio.v3 as iio

    for frame in OST_FRAMES:
        sol = mw.read_astrometry_net(OST / f"{frame}.wcs", OST / f"{frame}.corr")
        img = np.asarray(iio.imread(OST / f"{frame}.png"))[..., :3].astype(np.float64).sum(-1)
        height, width = img.shape
        assert (width, height) == (sol.width_px, sol.height_px)
        background = np.median(img)

        def centroid_offsets(xy, img=img, width=width, height=height, background=background):
            offsets, peaks = [], []
            yy, xx = np.mgrid[-3:4, -3:4]
            for x, y in xy:
                i, j = int(round(y)), int(round(x))
                if 3 <= i < height - 3 and 3 <= j < width - 3:
                    box = np.clip(img[i - 3:i + 4, j - 3:j + 4] - background, 0, None)
                    peaks.append(box.max())
                    if box.sum() > 0:
                        total = box.sum()
                        offsets.append([(box * xx).sum() / total + j - x, (box * yy).sum() / total + i - y])
            return np.array(offsets), np.array(peaks)

        offsets, peaks = centroid_offsets(sol.field_xy_px)
        flipped = np.stack([sol.field_xy_px[:, 0], height - 1 - sol.field_xy_px[:, 1]], -1)
        _, flipped_peaks = centroid_offsets(flipped)
        assert np.all(np.abs(np.median(offsets, axis=0)) < 0.3)  # a 1-based slip would show as ~1 px
        assert np.median(peaks) > 2.0 * np.median(flipped_peaks)
