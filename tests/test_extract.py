"""The fast extractor (mvdt_jax.extract, image.extract_centroids(method="fast")): its kernels against
plain NumPy references, synthetic frames with known stars, edge cases, compilation reuse, and the real
frames against sep and astrometry.net's .corr positions."""

import warnings
from pathlib import Path

import imageio.v3 as iio
import jax.numpy as jnp
import numpy as np
import pytest
from test_image import pixel_psf  # tests/ is on sys.path (pytest's rootdir-based import)

from mvdt_jax import extract as ex
from mvdt_jax.extract_peaks import WINDOW_ITERATIONS
from mvdt_jax.image import (
    REJECT_REASONS,
    Centroids,
    extract_centroids,
    extract_centroids_batch,
    read_image,
)

H, W = 120, 160  # one frame size for the synthetic tests: one compilation
REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real_frames"
STARS = np.array([  # (x_px, y_px, relative flux), brightest first, sub-pixel positions
    (30.3, 25.7, 1.00), (125.6, 90.2, 0.80), (75.45, 60.55, 0.62), (50.8, 100.1, 0.48),
    (140.2, 20.9, 0.37), (15.7, 75.3, 0.29), (100.1, 45.6, 0.22), (85.9, 15.35, 0.17),
])


def psf(xy_flux, sigma_px=1.2, shape=(H, W)):
    """Pixel-integrated Gaussian stars (test_image's, at this file's frame size)."""
    return pixel_psf(xy_flux, sigma_px, shape)


def frame(flux_scale=2.0e4, background=1000.0, noise=10.0, seed=0, stars=STARS, shape=(H, W)):
    rng = np.random.default_rng(seed)
    xyf = np.array(stars, float).reshape(-1, 3).copy()
    xyf[:, 2] *= flux_scale
    return (background + psf(xyf, shape=shape) + rng.normal(0.0, noise, shape)).astype(np.float32)


def nearest(c: Centroids, truth_xy):
    d = np.hypot(c.xy_px[:, None, 0] - truth_xy[None, :, 0], c.xy_px[:, None, 1] - truth_xy[None, :, 1])
    return d.min(axis=0), d.argmin(axis=0)


def fast(img, **kw):
    return extract_centroids(img, method="fast", **kw)


def consistent(c: Centroids):
    assert c.n_detected == len(c.flux) + sum(c.rejected.values()), c
    assert set(c.rejected) == set(REJECT_REASONS)
    assert c.xy_px.shape == (len(c.flux), 2) and c.xy_px.dtype == np.float64
    assert np.all(np.isfinite(c.xy_px)) and np.all(np.diff(c.flux) <= 0)
    assert c.npix.dtype.kind == "i" and c.flag.dtype.kind == "i"


# ------------------------------------------------------------------- kernels against NumPy


def test_smooth_matches_numpy():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(23, 31)).astype(np.float32)
    taps = ex.make_plan(23, 31).filter_taps
    k = np.outer(taps, taps)
    r = len(taps) // 2
    ref = np.zeros_like(a, dtype=np.float64)
    norm = np.zeros_like(ref)
    for dy in range(-r, r + 1):  # convolution with the taps off the frame dropped and the rest renormalised
        for dx in range(-r, r + 1):
            ys, xs = np.arange(23) + dy, np.arange(31) + dx
            oky, okx = (ys >= 0) & (ys < 23), (xs >= 0) & (xs < 31)
            wgt = k[dy + r, dx + r]
            ref[np.ix_(oky, okx)] += wgt * a[np.ix_(ys[oky], xs[okx])]
            norm[np.ix_(oky, okx)] += wgt
    np.testing.assert_allclose(np.asarray(ex.smooth(jnp.asarray(a), taps)), ref / norm, atol=1e-5)
    assert abs(sum(taps) - 1.0) < 1e-6 and len(taps) == 5  # sigma 1 px, truncated at 2 sigma


@pytest.mark.parametrize("q", [0.25, 0.5, 0.9])
def test_masked_quantile_matches_sorting(q):
    rng = np.random.default_rng(1)
    v = rng.normal(size=(5, 37)).astype(np.float32) * np.array([1, 10, 100, 0.1, 1e3], np.float32)[:, None]
    mask = rng.random((5, 37)) > 0.3
    mask[4] = False  # an empty row: NaN
    got = np.asarray(ex.masked_quantile(jnp.asarray(v), jnp.asarray(mask), q, steps=30))
    for i in range(4):
        s = np.sort(v[i][mask[i]])
        ref = s[int(np.ceil(q * len(s))) - 1]  # the smallest value with at least q of them at or below
        assert abs(got[i] - ref) <= 1e-6 * np.ptp(s) + 1e-6, (i, got[i], ref)
    assert np.isnan(got[4])
    a = np.abs(v[:4])
    geo = np.asarray(ex.masked_quantile(jnp.asarray(a), np.ones(a.shape, bool), q, steps=14, geometric=True))
    ref = np.sort(a, axis=1)[:, int(np.ceil(q * a.shape[1])) - 1]
    np.testing.assert_allclose(geo, ref, rtol=0.01)
    zeros = np.zeros((1, 8), np.float32)
    zeros[0, 7] = 5.0
    assert float(ex.masked_quantile(jnp.asarray(zeros), np.ones((1, 8), bool), 0.5, geometric=True)[0]) == 0.0


def test_median_filter3_matches_numpy():
    rng = np.random.default_rng(2)
    m = rng.normal(size=(6, 7)).astype(np.float32)
    p = np.pad(m, 1, mode="edge")
    ref = np.array([[np.median(p[i:i + 3, j:j + 3]) for j in range(7)] for i in range(6)])
    np.testing.assert_allclose(np.asarray(ex.median_filter3(jnp.asarray(m))), ref, atol=1e-7)


def test_upsample_and_mesh_at_match_numpy():
    plan = ex.make_plan(100, 150, background_box_px=32)  # blocks of 32: a partial last block on each axis
    rng = np.random.default_rng(3)
    nby, nbx = -(-100 // plan.box_px), -(-150 // plan.box_px)
    mesh = rng.normal(size=(nby, nbx)).astype(np.float32)

    def centres(n):
        starts = np.arange(-(-n // plan.box_px)) * plan.box_px
        return (starts + np.minimum(starts + plan.box_px, n) - 1) / 2.0

    cy, cx = centres(100), centres(150)
    rows = np.array([[np.interp(y, cy, mesh[:, j]) for j in range(nbx)] for y in range(100)])
    ref = np.array([np.interp(np.arange(150), cx, rows[i]) for i in range(100)])
    np.testing.assert_allclose(np.asarray(ex.upsample(jnp.asarray(mesh), plan)), ref, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ex.upsample(jnp.asarray(mesh), plan, 2, 0.5)),
                               _bilinear(mesh, cy, cx, np.arange(50) * 2 + 0.5, np.arange(75) * 2 + 0.5),
                               atol=1e-5)
    y, x = rng.uniform(-3, 103, 40), rng.uniform(-3, 153, 40)
    got = np.asarray(ex.mesh_at(jnp.asarray(mesh), plan, jnp.asarray(y, jnp.float32),
                                jnp.asarray(x, jnp.float32)))
    want = [_bilinear(mesh, cy, cx, np.array([yy]), np.array([xx]))[0, 0]
            for yy, xx in zip(y, x, strict=True)]
    np.testing.assert_allclose(got, want, atol=1e-5)


def _bilinear(mesh, cy, cx, ys, xs):
    rows = np.array([[np.interp(y, cy, mesh[:, j]) for j in range(mesh.shape[1])] for y in ys])
    return np.array([np.interp(xs, cx, r) for r in rows])


def _numpy_peaks(f, snr, thr):
    """Every peak (the tie rule of extract._is_peak) with S/N >= thr: {(row, col): snr}."""
    h, w = f.shape
    p = np.pad(f, 1, constant_values=-np.inf)
    out = {}
    for i in range(h):
        for j in range(w):
            c = f[i, j]
            before = max(p[i, j], p[i, j + 1], p[i, j + 2], p[i + 1, j])
            after = max(p[i + 1, j + 2], p[i + 2, j], p[i + 2, j + 1], p[i + 2, j + 2])
            if c > before and c >= after and snr[i, j] >= thr:
                out[(i, j)] = snr[i, j]
    return out


def test_find_peaks_matches_numpy():
    rng = np.random.default_rng(4)
    h, w = 37, 53  # odd sizes: the 2 x 2 tiles are padded
    f = np.array(ex.smooth(jnp.asarray(rng.normal(size=(h, w)).astype(np.float32)), (0.25, 0.5, 0.25)))
    f[10:13, 20:24] = 3.0  # a flat top: one peak, at its first pixel
    f[0, 0], f[h - 1, w - 1] = 2.5, 2.6  # peaks in the corners
    bg = np.full((19, 27), 0.1, np.float32)
    sig = np.full((19, 27), 0.2, np.float32)
    plan = ex.make_plan(h, w, capacity=64, threshold_sigma=3.0)
    # in a border of -inf, with whole 2 x 2 tiles, as filter_frame hands it over
    framed = jnp.pad(jnp.asarray(f), ((1, 1 + h % 2), (1, 1 + w % 2)), constant_values=-np.inf)
    py, px, snr, n = ex.find_peaks(framed, 1, jnp.asarray(bg), jnp.asarray(sig), plan, ex.knobs_of(plan))
    ref = _numpy_peaks(f, (f - 0.1) / 0.2, 3.0)
    assert (10, 20) in ref and (10, 21) not in ref and (0, 0) in ref and (h - 1, w - 1) in ref
    assert int(n) == len(ref)
    got = {(int(a), int(b)): float(s) for a, b, s in zip(py, px, snr, strict=True) if s > -np.inf}
    order = sorted(ref, key=lambda k: -ref[k])[:64]
    assert set(got) == set(order)
    np.testing.assert_allclose([got[k] for k in order], [ref[k] for k in order], rtol=1e-5)
    assert np.all(np.diff(np.asarray(snr)[np.isfinite(np.asarray(snr))]) <= 0)


def test_windowed_centroid_matches_numpy_and_truth():
    rng = np.random.default_rng(5)
    r = 4
    off = np.arange(-r, r + 1, dtype=np.float32)
    gy, gx = np.meshgrid(off, off, indexing="ij")
    tx, ty = rng.uniform(-0.5, 0.5, 6), rng.uniform(-0.5, 0.5, 6)
    vals = np.stack([psf([(x + r, y + r, 1000.0)], 1.0, (2 * r + 1, 2 * r + 1))
                     for x, y in zip(tx, ty, strict=True)])
    vals = vals.astype(np.float32) + rng.normal(0, 0.5, vals.shape).astype(np.float32)
    sig = np.full(6, 1.0, np.float32)
    x, y, ok = ex.windowed_centroid(jnp.asarray(vals), jnp.ones(vals.shape, bool), jnp.zeros(6), jnp.zeros(6),
                                    jnp.asarray(sig), gx, gy)
    xr, yr = np.zeros(6), np.zeros(6)
    for _ in range(WINDOW_ITERATIONS):
        dx, dy = gx[None] - xr[:, None, None], gy[None] - yr[:, None, None]
        d2 = dx * dx + dy * dy
        wv = np.where(d2 < 16.0, np.exp(-0.5 * d2), 0.0) * vals
        xr = xr + 2 * (wv * dx).sum((1, 2)) / wv.sum((1, 2))
        yr = yr + 2 * (wv * dy).sum((1, 2)) / wv.sum((1, 2))
    np.testing.assert_allclose(np.asarray(x), xr, atol=1e-4)
    np.testing.assert_allclose(np.asarray(y), yr, atol=1e-4)
    assert np.all(np.asarray(ok)) and np.hypot(np.asarray(x) - tx, np.asarray(y) - ty).max() < 0.02


def test_background_and_noise_meshes_match_numpy():
    plan = ex.make_plan(H, W)
    img = frame(seed=6) + np.linspace(0, 60, W, dtype=np.float32)[None, :]  # a gentle slope
    f = np.asarray(ex.smooth(jnp.asarray(img), plan.filter_taps))
    st, b = plan.sample_stride_px, plan.box_px
    samples = f[::st, ::st]
    nby, nbx = -(-H // b), -(-W // b)
    raw = np.array([[np.median(samples[i * b // st:(i + 1) * b // st, j * b // st:(j + 1) * b // st])
                     for j in range(nbx)] for i in range(nby)])
    p = np.pad(raw, 1, mode="edge")
    ref = np.array([[np.median(p[i:i + 3, j:j + 3]) for j in range(nbx)] for i in range(nby)])
    mesh = np.asarray(ex.background_mesh(jnp.asarray(f), plan))
    assert np.abs(mesh - ref).max() < 0.05  # order statistics of an even count: one of the middle two
    sigma_mesh, floor = ex.noise_mesh(jnp.asarray(f), jnp.asarray(mesh), plan)
    assert abs(float(floor) / plan.noise_gain - 10.0) < 1.5  # the per-pixel noise of the frame, 10
    assert np.all(np.asarray(sigma_mesh) >= float(floor) - 1e-6)


# ---------------------------------------------------------------------------- synthetic frames


def test_known_stars_positions_and_flux_order():
    img = frame()
    c = fast(img)
    consistent(c)
    assert len(c.flux) == len(STARS), c.rejected
    d, idx = nearest(c, STARS[:, :2])
    assert d.max() < 0.05, d
    np.testing.assert_array_equal(idx, np.arange(len(STARS)))  # brightest first, in the truth's order
    assert abs(c.background - 1000.0) < 3.0 and 7.0 < c.background_rms < 13.0
    assert (c.width_px, c.height_px) == (W, H)
    ref = extract_centroids(img)  # sep agrees
    np.testing.assert_allclose(c.xy_px, ref.xy_px, atol=0.05)


def test_one_star_no_star_pure_noise_and_blank_frames():
    one = fast(frame(stars=STARS[:1], seed=8))
    assert len(one.flux) == 1 and nearest(one, STARS[:1, :2])[0][0] < 0.05
    for img in (frame(stars=np.zeros((0, 3)), seed=s) for s in range(3)):  # noise only
        c = fast(img)
        consistent(c)
        assert len(c.flux) <= 1 and c.n_detected <= 2
    for img in (np.zeros((H, W), np.float32), np.full((H, W), 1234.5, np.float32),
                np.full((H, W), 255.0, np.float32)):  # all black, flat, all saturated
        c = fast(img)
        consistent(c)
        assert len(c.flux) == 0 and c.n_detected == 0
    for shape in ((2, 2), (1, 40), (0, 5)):
        c = fast(np.ones(shape, np.float32))
        assert len(c.flux) == 0 and (c.height_px, c.width_px) == shape


def test_sky_glow_ramp_and_a_bright_extended_object():
    rng = np.random.default_rng(9)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    glow = 1000.0 + 400.0 * (xx / W) ** 2 + 150.0 * (yy / H)  # sky glow towards one corner
    ramp = (glow + rng.normal(0, 10.0, (H, W))).astype(np.float32)
    assert len(fast(ramp).flux) <= 1
    c = fast(ramp + psf(STARS * [1, 1, 2e4]).astype(np.float32))
    assert len(c.flux) == len(STARS) and nearest(c, STARS[:, :2])[0].max() < 0.1
    # a roof: a bright, textured region with a soft edge, lit from below (a gradient inside it)
    roof = 1.0 / (1.0 + np.exp(-(xx - 0.55 * W - 0.2 * yy) / 2.0))
    texture = psf([(x, y, f) for x, y, f in zip(rng.uniform(90, W, 40), rng.uniform(0, H, 40),
                                                  rng.uniform(50, 400, 40), strict=True)], 2.5)
    img = 1000.0 + roof * (3000.0 + 5.0 * yy) + roof * texture + rng.normal(0, 10.0, (H, W))
    c = fast(img.astype(np.float32))
    consistent(c)
    assert len(c.flux) <= 3, (c.xy_px, c.rejected)


def test_rgb_jpeg_noise_gives_no_stars(tmp_path):
    rng = np.random.default_rng(10)
    colour = rng.normal(30.0, 6.0, (H, W, 3))
    colour = np.stack([np.asarray(ex.smooth(jnp.asarray(colour[..., i], jnp.float32), (0.25, 0.5, 0.25)))
                       for i in range(3)], axis=-1)  # debayered noise: correlated between neighbours
    iio.imwrite(tmp_path / "noise.jpg", np.clip(np.round(colour), 0, 255).astype(np.uint8), quality=80)
    img = read_image(tmp_path / "noise.jpg")  # luminance
    assert img.shape == (H, W)
    c = fast(img)
    consistent(c)
    assert len(c.flux) <= 1 and c.n_detected <= 3


def test_hot_pixels_rejected():
    img = frame(seed=1)
    hot = [(20, 30), (150, 110), (60, 5), (110, 70)]  # (col, row)
    for i, (col, row) in enumerate(hot):
        img[row, col] += 4000.0 + 3000.0 * i  # brighter peaks than most stars
    c = fast(img)
    assert len(c.flux) == len(STARS) and c.rejected["hot_pixel"] >= len(hot), c.rejected
    assert nearest(c, STARS[:, :2])[0].max() < 0.05
    off = fast(img, hot_pixel_max_npix=0, hot_pixel_peak_fraction=2.0)  # switched off: they come back
    assert len(off.flux) >= len(STARS) + len(hot) - 1


def test_saturation_and_edge():
    stars = np.vstack([STARS, [(1.2, 60.3, 0.9), (80.0, H - 2.0, 0.9)]])  # two stars on the border
    img = frame(seed=2, stars=stars)
    c = fast(img)
    assert len(c.flux) == len(STARS) and c.rejected["edge"] == 2
    assert fast(img, edge_px=0).rejected["edge"] == 0
    sat = fast(np.minimum(img, 2500.0), saturation=2500.0)
    assert sat.rejected["saturated"] >= 1 and len(sat.flux) < len(STARS)


def test_close_pairs_kept_apart_or_merged():
    pair = np.array([(60.0, 60.0, 1.0), (66.5, 60.3, 0.6), (120.0, 60.0, 1.0), (122.0, 60.0, 0.6)])
    c = fast(frame(seed=11, stars=pair))
    d, _ = nearest(c, pair[:, :2])
    assert d[0] < 0.1 and d[1] < 0.1  # 6.5 px apart: a dip between them, both measured
    assert c.flag[np.argmin(np.hypot(*(c.xy_px - pair[1, :2]).T))] & ex.FLAG_NEIGHBOUR
    assert d[2] < 1.5 and d[3] > 1.0 and len(c.flux) == 3  # 2 px apart: one blob, one centroid
    merged = fast(frame(seed=11, stars=pair), deblend=False)  # every secondary peak merged
    assert len(merged.flux) == 2 and merged.rejected["blended"] == 1


def test_non_finite_pixels():
    img = frame(seed=12)
    img[5:9, 5:9] = np.nan
    img[100, 3] = np.inf
    c = fast(img)
    assert len(c.flux) == len(STARS) and np.all(np.isfinite(c.xy_px))
    assert len(fast(np.full((H, W), np.nan, np.float32)).flux) == 0


# ---------------------------------------------------------------- capacity, batches, compilation


def test_overflow_is_reported_not_silent_and_max_sources():
    rng = np.random.default_rng(13)
    gx, gy = np.meshgrid(np.arange(12, W - 10, 18.0), np.arange(12, H - 10, 18.0))  # 48 stars, 18 px apart
    many = np.c_[gx.ravel() + rng.uniform(-1, 1, gx.size), gy.ravel() + rng.uniform(-1, 1, gx.size),
                 rng.uniform(0.2, 1.0, gx.size)]
    img = frame(seed=13, stars=many)
    plan = ex.make_plan(H, W, capacity=16, max_sources=8)
    res = ex.extract_batch(img[None], plan)
    c = ex.to_centroids(res, 0, plan)
    assert bool(res.overflow[0]) and c.rejected["beyond_capacity"] > 0
    assert len(c.flux) == 8 and c.rejected["beyond_max_sources"] > 0
    assert c.n_detected == len(c.flux) + sum(c.rejected.values())
    full = fast(img)  # capacity 256: every peak measured
    assert full.rejected["beyond_capacity"] == 0 and len(full.flux) > 8
    np.testing.assert_allclose(c.xy_px, full.xy_px[:8], atol=1e-4)  # the same 8 brightest


def test_same_shape_batch_does_not_recompile():
    imgs = np.stack([frame(seed=s) for s in range(4)])
    first = extract_centroids_batch(imgs)
    n = ex.TRACE_COUNT[0]
    again = extract_centroids_batch(imgs)
    three = extract_centroids_batch(imgs[:3])  # padded to the same bucket of 4
    other_knobs = extract_centroids_batch(imgs, threshold_sigma=7.0, saturation=60000.0, edge_px=5.0)
    assert ex.TRACE_COUNT[0] == n  # runtime options are not part of the compilation
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a.xy_px, b.xy_px)
    for a, b in zip(first[:3], three, strict=True):
        np.testing.assert_array_equal(a.xy_px, b.xy_px)
    single = fast(imgs[2])  # a batch of one gives what the batch gave
    np.testing.assert_allclose(single.xy_px, first[2].xy_px, atol=1e-5)
    assert all(len(c.flux) <= len(a.flux) for c, a in zip(other_knobs, first, strict=True))


def test_bad_input_and_options():
    with pytest.raises(ValueError, match="method must be one of"):
        extract_centroids(np.zeros((8, 8)), method="quick")
    with pytest.raises(ValueError, match="2-D"):
        extract_centroids(np.zeros((2, 8, 8)), method="fast")
    with pytest.raises(ValueError, match="differ in size"):
        extract_centroids_batch([np.zeros((8, 8)), np.zeros((8, 9))])
    with pytest.raises(ValueError, match="threshold_sigma"):
        ex.make_plan(10, 10, threshold_sigma=-1)
    with pytest.raises(ValueError, match="max_sources"):
        ex.make_plan(10, 10, max_sources=2.5)
    with pytest.raises(ValueError, match="not a real number"):
        ex.extract_batch(np.array([[["a"]]]), ex.make_plan(1, 1))
    assert extract_centroids_batch([]) == []


# --------------------------------------------------------------------------------- real frames


def _corr(path):
    from astropy.io import fits

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        d = fits.getdata(path, 1)
    return np.c_[d["field_x"] - 1.0, d["field_y"] - 1.0]


@pytest.mark.slow
@pytest.mark.skipif(not (REAL / "openstartracker").is_dir(), reason="no ../shared/data/real_frames")
def test_real_frames_against_sep_and_astrometry_net():
    dist_corr, dist_sep = [], []
    for k in (0, 2, 3):
        img = read_image(REAL / "openstartracker" / f"img{k}.png")
        c, s = fast(img), extract_centroids(img)
        corr = _corr(REAL / "openstartracker" / f"img{k}.corr")
        d, _ = nearest(c, corr)
        assert (d < 1.5).mean() >= 0.4
        dist_corr.append(d[d < 1.5])
        top = s.xy_px[:8]  # sep's brightest: found by both, at the same place
        dd = np.hypot(c.xy_px[:, None, 0] - top[:, 0], c.xy_px[:, None, 1] - top[:, 1]).min(0)
        assert (dd < 1.0).mean() >= 0.75, dd
        dist_sep.append(dd[dd < 1.0])
    assert np.median(np.concatenate(dist_corr)) <= 0.05  # today's bar on these clean frames
    assert np.median(np.concatenate(dist_sep)) <= 0.1  # two estimators (sep: a wider window)


@pytest.mark.slow
@pytest.mark.skipif(not (REAL / "esa_tetra3").is_dir(), reason="no ../shared/data/real_frames")
def test_esa_frames_batched_like_single():
    files = sorted((REAL / "esa_tetra3").glob("*.tiff"))
    imgs = np.stack([read_image(f) for f in files])
    batch = extract_centroids_batch(imgs)
    for img, c in zip(imgs, batch, strict=True):
        consistent(c)
        assert 30 <= len(c.flux) <= 60 and c.rejected["hot_pixel"] >= 1
        s = extract_centroids(img)
        dd = np.hypot(c.xy_px[:, None, 0] - s.xy_px[:10, 0], c.xy_px[:, None, 1] - s.xy_px[:10, 1]).min(0)
        assert np.median(dd) < 0.1
