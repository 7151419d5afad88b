"""The camera protocol (mvdt_jax.camera_sim), the catalog's B-V colours, and the paper / sensor protocols
against arrays saved from the code before the camera protocol existed (they must never change)."""

from pathlib import Path

import jax
import numpy as np
import pytest
from astropy.wcs import WCS

import mvdt_jax as mj
from mvdt_jax.camera_sim import (
    GENERIC_CAMERA,
    KIND_BLEND,
    KIND_FALSE,
    KIND_GUIDE,
    KIND_PAD,
    KIND_SKY,
    Detector,
    _merge,
    camera_fields,
    camera_presets,
    load_camera_preset,
    split_camera_fields,
)
from mvdt_jax.catalog import Catalog
from mvdt_jax.geometry import tangent_basis, unit_to_radec

REFERENCE = Path(__file__).parent / "data" / "simulate_reference.npz"
W_PX, H_PX, FOV_DEG = 1024, 768, 11.4
GUIDE_V = 6.5
# an ideal camera: every sky star in the frame detected, exactly where the pinhole puts it
IDEAL = dict(width_px=W_PX, height_px=H_PX, fov_deg=FOV_DEG, detect_mag50=12.0, detect_width_mag=0.0,
             mag_noise=0.0, colour_coeff=0.0, centroid_noise_px=0.0, centroid_noise_min_px=0.0,
             centroid_noise_max_px=0.0, k1=0.0, false_rate=0.0, merge_px=0.0, max_detections=400)


@pytest.fixture(scope="module")
def sky():
    return mj.load_catalog("hipparcos", mag_limit=8.0)


@pytest.fixture(scope="module")
def db():
    return mj.load_or_build_database(mj.load_catalog("hipparcos", mag_limit=GUIDE_V), FOV_DEG, cache_dir=None)


def _points(maps, m):
    """``{guide id: xy}`` of frame ``m``'s guide-star points."""
    xy = np.asarray(maps.xy[m], np.float64)
    return {int(t): p for t, p, v in zip(maps.truth[m], xy, maps.valid[m], strict=True) if v and t >= 0}


def _np(maps):
    return np.asarray(maps.xy, np.float64), np.asarray(maps.valid), np.asarray(maps.truth)


def _wcs(bore, roll, f_px):
    """astropy TAN WCS of a frame: 0-based (column, row) = our (x, y); intermediate (east, north) in
    degrees = R(roll) (dx, dy) / f, north up / east left at roll = pi (tests/test_parity.py)."""
    ra, dec = unit_to_radec(np.asarray(bore, np.float64))
    w = WCS(naxis=2)
    w.wcs.ctype = ["RA---TAN", "DEC--TAN"]
    w.wcs.crval = [float(ra), float(dec)]
    w.wcs.crpix = [W_PX / 2 + 1, H_PX / 2 + 1]  # 1-based: the optical axis at (W/2, H/2)
    c, s = np.cos(roll), np.sin(roll)
    w.wcs.cd = np.degrees(1.0 / f_px) * np.array([[c, -s], [s, c]])
    return w


@pytest.mark.slow
def test_paper_and_sensor_unchanged(db12):
    """The arrays were saved from the code before the camera protocol was added (on another CPU: XLA's
    float32 code differs between CPUs by a few ulp, 1.2e-4 px at x = 1009 px on a 2-core AMD EPYC against
    the Xeon that saved them, so the coordinates are compared to 1e-3 px, far below any noise here; which
    points are valid and which stars they are must be identical)."""
    ref = np.load(REFERENCE)
    runs = {
        "paper": mj.simulate(db12, jax.random.PRNGKey(11), n_maps=6, protocol="paper", sigma=2, phi=1),
        "sensor": mj.simulate(db12, jax.random.PRNGKey(12), n_maps=6, protocol="sensor", sigma=1, phi=1,
                              width_px=512, noise_px=0.5, merge_px=2.0),
        "sensor2": mj.simulate(db12, 13, n_maps=6, protocol="sensor", sigma=2, phi=0, width_px=1024,
                               height_px=768, noise_px=0.3, merge_px=20.0),
    }
    for name, m in runs.items():
        np.testing.assert_allclose(np.asarray(m.xy), ref[f"{name}_xy"], rtol=0, atol=1e-3)
        np.testing.assert_array_equal(np.asarray(m.valid), ref[f"{name}_valid"])
        np.testing.assert_array_equal(np.asarray(m.truth), ref[f"{name}_truth"])


def test_catalog_colour(contest, sky):
    assert contest.colour_bv is None
    assert sky.colour_bv.shape == (len(sky),) and np.isfinite(sky.colour_bv).mean() > 0.99
    assert -0.5 < np.nanmedian(sky.colour_bv) < 1.5
    with pytest.raises(ValueError, match="colour_bv"):
        Catalog("x", contest.ids, contest.unit_vectors, contest.magnitudes, colour_bv=np.zeros(3))


def test_presets():
    assert {"esa_tetra3", "openstartracker", "generic"} <= set(camera_presets())
    esa, esa_det, name = load_camera_preset("esa_tetra3")
    assert (esa.width_px, esa.height_px, esa.fov_deg, name) == (1024, 768, 11.4, "esa_tetra3")
    assert esa_det.detect_mag50 == 7.75 and esa_det.max_detections == 60
    ost, _, _ = load_camera_preset("openstartracker")
    assert (ost.width_px, ost.height_px, ost.fov_deg) == (1392, 1040, 6.1)
    assert load_camera_preset("generic") == (GENERIC_CAMERA, Detector(), "generic")  # the defaults
    flat = camera_fields(esa, esa_det, name)  # what records store: the same keys as the preset file
    assert split_camera_fields(flat) == (esa, esa_det, name)
    assert set(flat) == {"name", "width_px", "height_px", "fov_deg", "k1", *Detector.__dataclass_fields__}
    with pytest.raises(ValueError, match="no camera preset"):
        load_camera_preset("nonesuch")


@pytest.mark.parametrize("bad", [
    dict(width_px=0), dict(height_px=-3), dict(width_px=10.5), dict(fov_deg=0.0), dict(fov_deg=90.0),
    dict(mag_noise=-0.1), dict(detect_width_mag=-1.0), dict(centroid_noise_px=-0.1), dict(false_rate=-1.0),
    dict(merge_px=-1.0), dict(max_detections=0), dict(centroid_noise_min_px=0.5, centroid_noise_max_px=0.1),
    dict(k1=-0.2), dict(fov_deg=float("nan")), dict(colour="red"),
])
def test_bad_camera_is_one_line(bad):
    with pytest.raises(ValueError) as exc:
        split_camera_fields(bad)
    assert "\n" not in str(exc.value)


def test_bad_simulate_arguments(db, sky):
    cam = IDEAL
    for kw, match in ((dict(camera=cam, sky=sky, sigma=1), "sigma and phi"),
                      (dict(camera=None, sky=sky), "needs camera"),
                      (dict(camera=cam, sky=None), "needs sky"),
                      (dict(camera=IDEAL | dict(detect_mag50=-5.0), sky=sky), "brighter than"),
                      (dict(camera=cam, sky=mj.load_catalog("contest2019")), "do not match")):
        with pytest.raises(ValueError, match=match) as exc:
            mj.simulate(db, 0, 2, protocol="camera", **kw)
        assert "\n" not in str(exc.value)


def test_overflow_raises(db, sky):
    with pytest.raises(ValueError, match="16 of 16 camera frames.*n_max=4.*n_sky_cand=5") as exc:
        mj.simulate(db, 0, 16, protocol="camera", camera=IDEAL, sky=sky, n_candidates=5,
                    n_max=4)
    assert "\n" not in str(exc.value)


def test_same_key_same_frames(db, sky):
    a = mj.simulate(db, 3, 16, protocol="camera", camera="esa_tetra3", sky=sky)
    b = mj.simulate(db, 3, 16, protocol="camera", camera="esa_tetra3", sky=sky)
    c = mj.simulate(db, 4, 16, protocol="camera", camera="esa_tetra3", sky=sky)
    for x, y in zip(a[:3], b[:3], strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    for k in ("kind", "flux", "mag_inst", "boresight"):
        np.testing.assert_array_equal(np.asarray(a.info[k]), np.asarray(b.info[k]))
    assert not np.array_equal(np.asarray(a.xy), np.asarray(c.xy))
    xy, valid, truth = _np(a)
    kind = np.asarray(a.info["kind"])
    assert a.parity == "physical" and xy.shape == (16, 60, 2) and kind.dtype == np.int8
    assert np.all((xy[valid] >= 0) & (xy[valid] < [W_PX, H_PX]))
    assert np.all(kind[~valid] == KIND_PAD) and np.all(truth[~valid] == -1) and np.all(xy[~valid] == 0)
    assert np.all(valid[:, :-1] >= valid[:, 1:])  # valid first
    flux, mag = np.asarray(a.info["flux"]), np.asarray(a.info["mag_inst"])
    np.testing.assert_allclose(flux[valid], 10 ** (-0.4 * mag[valid]), rtol=1e-5)


def test_projection_agrees_with_astropy_wcs(db, sky):
    maps = mj.simulate(db, 5, 16, protocol="camera", camera=IDEAL, sky=sky, n_max=450)
    xy, valid, truth = _np(maps)
    assert xy.shape == (16, 450, 2) and valid[:, 400:].sum() == 0  # n_max may exceed max_detections
    kind = np.asarray(maps.info["kind"])
    assert set(np.unique(kind[valid])) <= {KIND_GUIDE, KIND_SKY}
    ra, dec = sky.ra_deg, sky.dec_deg
    worst = 0.0
    for b in range(len(xy)):
        bore = np.asarray(maps.info["boresight"][b], np.float64)
        w = _wcs(bore, float(maps.info["roll_rad"][b]), float(maps.info["f_px"][b]))
        near = sky.unit_vectors @ bore > np.cos(np.radians(12.0))
        x, y = w.all_world2pix(ra[near], dec[near], 0)
        inside = (x >= 0) & (x < W_PX) & (y >= 0) & (y < H_PX)
        assert abs(int(inside.sum()) - int(valid[b].sum())) <= 1  # every sky star of the frame (an edge)
        sel = valid[b] & (truth[b] >= 0)
        i = sky.index_of(truth[b][sel])
        px, py = w.all_world2pix(ra[i], dec[i], 0)
        worst = max(worst, float(np.max(np.hypot(px - xy[b, sel, 0], py - xy[b, sel, 1]))))
        # the frame is right-handed: north up leaves east on the left (docs/ALGORITHM.md §3.1)
        assert np.linalg.det(w.wcs.cd) > 0
    assert worst < 1e-3


def test_radial_distortion(db, sky):
    k1 = 0.05
    a = mj.simulate(db, 6, 16, protocol="camera", camera=IDEAL, sky=sky, n_max=450)
    b = mj.simulate(db, 6, 16, protocol="camera", camera=IDEAL | dict(k1=k1), sky=sky,
                    n_max=450)
    for m in range(16):
        pa, pb = _points(a, m), _points(b, m)
        common = sorted(set(pa) & set(pb))
        assert len(common) >= 3 and set(pb) <= set(pa)  # pincushion: the frame sees less sky
        c = np.array([W_PX / 2, H_PX / 2])
        d = np.array([pa[t] - c for t in common])
        rho2 = np.sum(d**2, 1) / (W_PX / 2) ** 2
        np.testing.assert_allclose(np.array([pb[t] - c for t in common]), d * (1 + k1 * rho2)[:, None],
                                   atol=2e-3)


def test_detection_follows_the_logistic(db, sky):
    mag50, width = 7.0, 0.3
    n = 64
    everything = mj.simulate(db, 7, n, protocol="camera", camera=IDEAL, sky=sky)
    soft = mj.simulate(db, 7, n, protocol="camera", sky=sky,
                       camera=IDEAL | dict(detect_mag50=mag50, detect_width_mag=width))
    np.testing.assert_array_equal(np.asarray(everything.info["boresight"]),
                                  np.asarray(soft.info["boresight"]))
    edges = np.arange(5.5, 8.01, 0.25)
    m_all = np.asarray(everything.info["mag_inst"])[np.asarray(everything.valid)]
    m_det = np.asarray(soft.info["mag_inst"])[np.asarray(soft.valid)]
    h_all, _ = np.histogram(m_all, edges)
    h_det, _ = np.histogram(m_det, edges)
    for lo, hi, na, nd in zip(edges[:-1], edges[1:], h_all, h_det, strict=True):
        grid = np.linspace(lo, hi, 101)
        expected = np.mean(1 / (1 + np.exp((grid - mag50) / width)))  # the bin's stars are near uniform
        sd = np.sqrt(expected * (1 - expected) / na)
        assert abs(nd / na - expected) < 4 * sd + 0.02, (lo, nd / na, expected)


def test_colour_and_centroid_noise(db, sky):
    base = IDEAL
    cc = -0.3
    noisy = IDEAL | dict(colour_coeff=cc, centroid_noise_px=0.2, centroid_ref_mag=5.0,
                                       centroid_noise_min_px=0.05, centroid_noise_max_px=0.8)
    a = mj.simulate(db, 8, 64, protocol="camera", camera=base, sky=sky)
    b = mj.simulate(db, 8, 64, protocol="camera", camera=noisy, sky=sky)
    res, mags = [], []
    for m in range(64):
        pa = _points(a, m)
        for t, p, v, mi in zip(b.truth[m], np.asarray(b.xy[m], float), b.valid[m], b.info["mag_inst"][m],
                               strict=True):
            if v and int(t) in pa:
                i = sky.index_of([int(t)])[0]
                assert abs(float(mi) - (sky.magnitudes[i] + cc * (sky.colour_bv[i] - 0.6))) < 1e-4
                res.append(p - pa[int(t)])
                mags.append(float(mi))
    res, mags = np.array(res), np.array(mags)
    sigma = np.clip(0.2 * 10 ** (0.2 * (mags - 5.0)), 0.05, 0.8)
    z = res / sigma[:, None]
    assert len(z) > 300 and abs(np.std(z) - 1) < 0.1 and abs(np.mean(z)) < 0.1


def test_merge_chains_and_adds_flux():
    merge = 2.0
    # a chain of three 0.75 merge apart (its ends 1.5 merge apart), a pair, a lone star, one undetected
    pos = np.array([[10.0, 10], [11.5, 10], [13.0, 10], [50, 50], [50.5, 51], [80, 20], [81, 20]], np.float32)
    flux = np.array([1.0, 2.0, 0.5, 0.3, 0.6, 1.0, 5.0], np.float32)
    det = np.array([True, True, True, True, True, True, False])
    merge_fn = jax.jit(_merge, static_argnames="window")
    order, rep, cen, fsum, size, bright, ovf = (np.asarray(a) for a in merge_fn(
        pos, flux, det, np.float32(merge), window=2))
    assert not ovf
    got = sorted((int(size[i]), round(float(fsum[i]), 5), int(order[bright[i]])) for i in np.where(rep)[0])
    assert got == [(1, 1.0, 5), (2, 0.9, 4), (3, 3.5, 1)]
    chain = np.where(rep & (size == 3))[0][0]
    np.testing.assert_allclose(cen[chain], (flux[:3, None] * pos[:3]).sum(0) / 3.5, rtol=1e-6)
    # a window too short to see every neighbour within merge_px in x is reported, not dropped
    crowd = np.stack([np.linspace(0, 1, 7), np.linspace(0, 30, 7)], 1).astype(np.float32)
    assert bool(merge_fn(crowd, flux, det, np.float32(merge), window=2)[-1])
    assert not bool(merge_fn(crowd, flux, det, np.float32(merge), window=5)[-1])


def test_sensor_merge_follows_chains():
    """The sensor protocol's merge: a chain A-B-C (C within merge_px of B only) is one blob at A's slot
    holding all three fluxes (C must not go to B's blob, which B's own absorption drops)."""
    from mvdt_jax.simulate import merge_into_brighter

    pos = np.array([[10.0, 10], [11.5, 10], [13.0, 10], [50, 50], [50.5, 51], [80, 20]], np.float32)
    mag = np.array([1.0, 2.0, 2.5, 3.0, 3.5, 4.0], np.float32)  # brightest first, as the slots are
    ok = np.array([True, True, True, True, True, False])
    merged, keep = (np.asarray(a) for a in jax.jit(merge_into_brighter, static_argnums=3)(pos, mag, ok, 2.0))
    np.testing.assert_array_equal(keep, [True, False, False, True, False, False])
    w = 10 ** (-0.4 * mag)
    np.testing.assert_allclose(merged[0], (w[:3, None] * pos[:3]).sum(0) / w[:3].sum(), rtol=1e-5)
    np.testing.assert_allclose(merged[3], (w[3:5, None] * pos[3:5]).sum(0) / w[3:5].sum(), rtol=1e-5)


def test_merge_matches_connected_components():
    """Crowded random points: the same components as scipy's, under the brute-force adjacency."""
    from scipy.sparse.csgraph import connected_components

    rng = np.random.default_rng(1)
    pos = rng.uniform(0, 120, (300, 2)).astype(np.float32)
    flux = rng.uniform(0.1, 1.0, 300).astype(np.float32)
    det = rng.uniform(size=300) < 0.9
    order, rep, cen, fsum, size, bright, ovf = (np.asarray(a) for a in jax.jit(
        _merge, static_argnames="window")(pos, flux, det, np.float32(4.0), window=64))
    assert not ovf
    d = np.hypot(*(pos[:, None] - pos[None]).transpose(2, 0, 1)) < 4.0
    n, lab = connected_components(d & det[:, None] & det[None], directed=False)
    comps = {}
    for i in np.where(det)[0]:
        comps.setdefault(lab[i], []).append(i)
    want = sorted((len(m), round(float(flux[m].sum()), 4)) for m in comps.values())
    got = sorted((int(size[i]), round(float(fsum[i]), 4)) for i in np.where(rep)[0])
    assert got == want and max(want)[0] >= 5  # long chains occur


def test_merged_blends_in_frames(db):
    """A synthetic sky of three-star chains: each frame shows each whole chain as one detection."""
    rng = np.random.default_rng(0)
    guide_ids = np.asarray(db.ids)
    n = 3000
    pick = rng.choice(len(guide_ids), n, replace=False)  # the middle stars are guide stars, where they are
    c = np.asarray(db.unit_vectors, np.float64)[pick]
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    e1, _ = tangent_basis(c)
    f_px = split_camera_fields(IDEAL)[0].focal
    step = 0.75 * 3.0 / f_px  # rad: neighbours 0.75 merge_px apart, the ends 1.5 merge_px
    uv = np.concatenate([c - step * e1, c, c + step * e1])
    uv /= np.linalg.norm(uv, axis=1, keepdims=True)
    mags = np.repeat([6.0, 5.0, 5.5], n)
    ids = np.concatenate([10_000_000 + np.arange(n), guide_ids[pick], 20_000_000 + np.arange(n)])
    chains = Catalog("chains", ids, uv, mags)
    cam = IDEAL | dict(merge_px=3.0, max_detections=64)
    with pytest.warns(UserWarning):  # the sky lacks most guide stars
        maps = mj.simulate(db, 9, 16, protocol="camera", camera=cam, sky=chains)
    xy, valid, truth = _np(maps)
    kind, flux = np.asarray(maps.info["kind"]), np.asarray(maps.info["flux"])
    full = 10 ** (-0.4 * 6.0) + 10 ** (-0.4 * 5.0) + 10 ** (-0.4 * 5.5)
    whole = valid & np.isclose(flux, full, rtol=1e-4)
    assert whole.sum() >= 0.8 * valid.sum() and valid.sum() > 30  # the rest: chains cut by an edge
    assert np.all(kind[whole] == KIND_BLEND)
    assert np.all(np.isin(truth[whole], guide_ids))  # the brightest member (the middle star) is a guide star


def test_false_detections_and_faint_stars(db, sky):
    cam = IDEAL | dict(detect_mag50=7.5, detect_width_mag=0.2, false_rate=6.0, merge_px=2.0)
    maps = mj.simulate(db, 10, 64, protocol="camera", camera=cam, sky=sky)
    xy, valid, truth = _np(maps)
    kind, mag = np.asarray(maps.info["kind"]), np.asarray(maps.info["mag_inst"])
    false = valid & (kind == KIND_FALSE)
    assert np.all(truth[false] == -1)
    assert abs(false.sum() / 64 - 6.0) < 1.5 and np.all(maps.info["n_false"] == false.sum(1))
    assert np.all(mag[false] <= 7.5 + 0.4 + 1e-5)
    real = valid & (kind != KIND_FALSE)
    for b in np.where(false.any(1))[0]:  # never brighter than the frame's brightest real detection
        assert mag[b][false[b]].min() >= mag[b][real[b]].min() - 1e-5
    faint = valid & np.isin(kind, [KIND_GUIDE, KIND_SKY]) & (mag > GUIDE_V + 1e-4)
    assert faint.sum() > 100 and np.all(truth[faint] == -1) and np.all(kind[faint] == KIND_SKY)
    guide = valid & (kind == KIND_GUIDE)
    assert np.all(np.isin(truth[guide], np.asarray(db.ids))) and np.all(mag[guide] <= GUIDE_V + 1e-4)
    blend = valid & (kind == KIND_BLEND)
    assert np.all((truth[blend] == -1) | np.isin(truth[blend], np.asarray(db.ids)))


@pytest.mark.slow
def test_identifier_solves_easy_frames(db, sky):
    cam = mj.Camera(width_px=W_PX, height_px=H_PX, fov_deg=FOV_DEG)
    det = Detector(detect_mag50=6.3, detect_width_mag=0.1, mag_noise=0.02, centroid_noise_px=0.05,
                   centroid_ref_mag=5.0, centroid_noise_min_px=0.02, centroid_noise_max_px=0.2,
                   false_rate=0.0, merge_px=2.0, max_detections=60)
    maps = mj.simulate(db, 11, 16, protocol="camera", camera=cam, detector=det, sky=sky)
    assert maps.camera.centre == (W_PX / 2, H_PX / 2) and maps.camera.focal == cam.focal
    res = mj.identify(db, maps.xy, maps.valid, mode="improved", camera=maps.camera)
    m = mj.evaluate(res.labels, maps.truth, maps.valid)
    assert m["n_wrong"] == 0
    assert np.asarray(res.identified).mean() >= 0.8
