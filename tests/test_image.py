"""Image input (mvdt_jax.image) and centroid tables with brightness (mvdt_jax.io.read_centroid_table)."""

import time
import warnings
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import tifffile
from astropy.io import fits
from scipy.special import erf

from mvdt_jax import image as mimage
from mvdt_jax.image import Centroids, ImageError, extract_centroids, read_image, write_centroids_csv
from mvdt_jax.io import CentroidFileError, read_centroid_table, read_centroids

H, W = 240, 320  # not square: a transposed read would show
MARK_ROW, MARK_COL = 10, 200
REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real_frames"

# (x_px, y_px, relative flux), sub-pixel positions; brightest first
STARS = np.array([
    (60.3, 50.7, 1.00), (250.6, 180.2, 0.80), (150.45, 120.55, 0.62), (100.8, 200.1, 0.48),
    (280.2, 40.9, 0.37), (30.7, 150.3, 0.29), (200.1, 90.6, 0.22), (170.9, 30.35, 0.17),
])


def pixel_psf(xy_flux, sigma_px=1.2, shape=(H, W)):
    """Pixel-integrated Gaussian stars (pixel centres at integers, so the truth is in our convention)."""
    h, w = shape
    img = np.zeros(shape)
    cols, rows = np.arange(w), np.arange(h)
    s = sigma_px * np.sqrt(2.0)
    for x, y, f in xy_flux:
        px = 0.5 * (erf((cols + 0.5 - x) / s) - erf((cols - 0.5 - x) / s))
        py = 0.5 * (erf((rows + 0.5 - y) / s) - erf((rows - 0.5 - y) / s))
        img += f * np.outer(py, px)
    return img


def _frame(flux_scale, background, noise, seed=0, stars=STARS):
    rng = np.random.default_rng(seed)
    xyf = stars.copy()
    xyf[:, 2] *= flux_scale
    return background + pixel_psf(xyf) + rng.normal(0.0, noise, (H, W))


def _match(c: Centroids, truth_xy, tol_px):
    """Distance from each truth star to the nearest centroid, and that centroid's index."""
    d = np.hypot(c.xy_px[:, None, 0] - truth_xy[None, :, 0], c.xy_px[:, None, 1] - truth_xy[None, :, 1])
    return d.min(axis=0), d.argmin(axis=0)


def _write(fmt, path, frame):
    """Write a float frame as ``fmt``; returns the array as stored (what a reader must give back)."""
    if fmt == "tiff16":
        a = np.clip(np.round(frame), 0, 65535).astype(np.uint16)
        tifffile.imwrite(path, a)
        return a.astype(np.float32)
    if fmt in ("png_rgba", "jpeg"):
        a = np.clip(np.round(frame), 0, 255).astype(np.uint8)
        if fmt == "jpeg":
            iio.imwrite(path, a, quality=95)
            return a.astype(np.float32)
        rgba = np.stack([a, a, a, np.full_like(a, 255)], axis=-1)
        iio.imwrite(path, rgba)
        return a.astype(np.float32)
    if fmt == "fits_be_i2":
        a = np.clip(np.round(frame), 0, 32767).astype(">i2")
        fits.PrimaryHDU(a).writeto(path)
        return a.astype(np.float32)
    if fmt == "fits_native_f4":
        a = frame.astype("<f4")
        fits.HDUList([fits.PrimaryHDU(), fits.ImageHDU(a)]).writeto(path)  # image in the first extension
        return a.astype(np.float32)
    raise AssertionError(fmt)


# format -> (file suffix, flux scale, background, noise)
FORMATS = {
    "tiff16": (".tiff", 2.0e5, 1000.0, 10.0),
    "png_rgba": (".png", 1800.0, 10.0, 2.0),
    "jpeg": (".jpg", 1800.0, 10.0, 2.0),
    "fits_be_i2": (".fits", 2.0e5, 1000.0, 10.0),
    "fits_native_f4": (".fit", 2.0e5, 1000.0, 10.0),
}


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_read_orientation_every_format(tmp_path, fmt):
    suffix = FORMATS[fmt][0]
    frame = np.full((H, W), 20.0)
    frame[MARK_ROW - 1:MARK_ROW + 2, MARK_COL - 1:MARK_COL + 2] = 120.0  # a 3x3 block survives JPEG
    frame[MARK_ROW, MARK_COL] = 250.0
    path = tmp_path / f"mark{suffix}"
    _write(fmt, path, frame)
    img = read_image(path)
    assert img.shape == (H, W) and img.dtype == np.float32 and img.flags.c_contiguous
    assert img.dtype.byteorder in ("=", "|")
    assert np.unravel_index(np.argmax(img), img.shape) == (MARK_ROW, MARK_COL)
    if fmt != "jpeg":
        assert img[MARK_ROW, MARK_COL] == 250.0 and img[0, 0] == 20.0


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_centroids_every_format(tmp_path, fmt):
    suffix, scale, bg, noise = FORMATS[fmt]
    frame = _frame(scale, bg, noise)
    stored = _write(fmt, tmp_path / f"stars{suffix}", frame)
    img = read_image(tmp_path / f"stars{suffix}")
    if fmt != "jpeg":
        np.testing.assert_array_equal(img, stored)
    c = extract_centroids(img)
    assert len(c.flux) == len(STARS), c.rejected
    d, idx = _match(c, STARS[:, :2], 0.1)
    tol = {"jpeg": 0.15, "png_rgba": 0.1}.get(fmt, 0.05)  # 8-bit frames: fewer photons, quantised
    assert d.max() < tol, d
    np.testing.assert_array_equal(idx, np.arange(len(STARS)))  # brightest first, in the truth's order
    assert np.all(np.diff(c.flux) <= 0)
    assert (c.width_px, c.height_px) == (W, H)
    assert c.xy_px.dtype == np.float64 and c.xy_px.shape == (len(STARS), 2)
    assert c.npix.dtype.kind == "i" and c.flag.dtype.kind == "i"
    assert abs(c.background - bg) < 0.5 * noise + 1.0
    assert 0.5 * noise < c.background_rms < 2.0 * noise
    assert c.n_detected == len(c.flux) + sum(c.rejected.values())


def test_big_endian_and_integer_input_same_result():
    frame = _frame(2.0e5, 1000.0, 10.0, seed=3)
    native = extract_centroids(frame.astype(np.float32))
    for arr in (frame.astype(">f4"), frame.astype(">f8"), np.round(frame).astype(">i4"), frame.T.copy().T):
        other = extract_centroids(arr)
        np.testing.assert_allclose(other.xy_px, native.xy_px, atol=0.02)


def test_fits_gz_nan_and_cube(tmp_path):
    frame = _frame(2.0e5, 1000.0, 10.0).astype(np.float32)
    frame[5:8, 5:8] = np.nan  # FITS blank pixels
    fits.PrimaryHDU(frame[None]).writeto(tmp_path / "f.fits.gz")  # NAXIS3 = 1 is still one plane
    img = read_image(tmp_path / "f.fits.gz")
    assert img.shape == (H, W) and np.isfinite(img).all()
    assert abs(img[6, 6] - np.nanmedian(frame)) < 1e-3
    assert len(extract_centroids(img).flux) == len(STARS)


def test_hot_pixels_rejected():
    frame = _frame(2.0e5, 1000.0, 10.0, seed=1)
    hot = [(20, 30), (300, 220), (120, 10), (210, 150)]  # (col, row)
    for i, (col, row) in enumerate(hot):
        frame[row, col] += 4000.0 + 3000.0 * i  # brighter peaks than most stars
    frame[60, 160] += 3000.0  # a hot pixel that bleeds a little into one neighbour
    frame[60, 161] += 500.0
    c = extract_centroids(frame)
    assert len(c.flux) == len(STARS) and c.rejected["hot_pixel"] >= len(hot) + 1
    d, _ = _match(c, STARS[:, :2], 0.1)
    assert d.max() < 0.08
    hot_xy = np.array(hot + [(160, 60)], float)
    assert np.hypot(c.xy_px[:, None, 0] - hot_xy[:, 0], c.xy_px[:, None, 1] - hot_xy[:, 1]).min() > 5
    # switched off, they come back
    off = extract_centroids(frame, hot_pixel_max_npix=0, hot_pixel_peak_fraction=2.0, max_sources=None)
    assert len(off.flux) >= len(STARS) + len(hot)


def test_edge_max_sources_saturation():
    stars = np.vstack([STARS, [(1.2, 100.3, 0.9), (160.0, H - 2.0, 0.9)]])  # two stars on the border
    frame = _frame(2.0e5, 1000.0, 10.0, seed=2, stars=stars)
    c = extract_centroids(frame)
    assert len(c.flux) == len(STARS) and c.rejected["edge"] == 2
    assert c.xy_px[:, 0].min() >= 3 and c.xy_px[:, 1].max() <= H - 1 - 3
    top3 = extract_centroids(frame, max_sources=3)
    assert len(top3.flux) == 3 and top3.rejected["beyond_max_sources"] == len(STARS) - 3
    np.testing.assert_allclose(top3.xy_px, c.xy_px[:3])
    sat = extract_centroids(np.minimum(frame, 12000.0), saturation=12000.0)
    assert sat.rejected["saturated"] >= 1 and len(sat.flux) < len(STARS)
    assert extract_centroids(frame, edge_px=0).rejected["edge"] == 0


def test_empty_flat_and_saturated_frames():
    rng = np.random.default_rng(7)
    for frame in (1000.0 + rng.normal(0, 10.0, (H, W)), np.full((H, W), 255.0), np.zeros((H, W)),
                  np.full((H, W), np.nan), np.zeros((0, 0)), np.ones((2, 5))):
        c = extract_centroids(frame)
        assert len(c.flux) == 0 and c.xy_px.shape == (0, 2)
    rgba = np.full((H, W, 4), 255, np.uint8)  # a saturated 8-bit frame through the reader
    c = extract_centroids(rgba @ np.array([0.299, 0.587, 0.114, 0.0]))
    assert len(c.flux) == 0
    with pytest.raises(ValueError, match="2-D"):
        extract_centroids(np.zeros((4, 4, 3)))


def test_small_frame_background_box_adapts():
    stars = np.array([(20.3, 15.6, 1.0), (40.7, 30.2, 0.6)])
    rng = np.random.default_rng(4)
    frame = 100.0 + pixel_psf(stars * [1, 1, 5e4], shape=(48, 64)) + rng.normal(0, 3.0, (48, 64))
    c = extract_centroids(frame)
    d, idx = _match(c, stars[:, :2], 0.1)
    assert len(c.flux) == 2 and d.max() < 0.1 and list(idx) == [0, 1]


# ---------------------------------------------------------------- errors


def _one_line_error(path, fragment):
    with pytest.raises(ImageError) as exc:
        read_image(path)
    msg = str(exc.value)
    assert str(path) in msg and "\n" not in msg, msg
    assert fragment in msg, msg
    return msg


def test_read_errors(tmp_path, monkeypatch):
    _one_line_error(tmp_path / "missing.png", "no such file")
    _one_line_error(tmp_path, "directory")
    (tmp_path / "empty.tiff").write_bytes(b"")
    _one_line_error(tmp_path / "empty.tiff", "empty")
    rng = np.random.default_rng(0)
    for name in ("noise.tiff", "noise.fits"):
        (tmp_path / name).write_bytes(rng.integers(0, 256, 4096, dtype=np.uint8).tobytes())
        _one_line_error(tmp_path / name, "cannot read as")
    for name, kind in (("noise.png", "PNG"), ("noise.jpg", "JPG")):  # not what the name says
        (tmp_path / name).write_bytes(rng.integers(0, 256, 4096, dtype=np.uint8).tobytes())
        _one_line_error(tmp_path / name, f"not a {kind} file")
    (tmp_path / "text.png").write_text("point_id,x_px,y_px\n1,2,3\n")
    _one_line_error(tmp_path / "text.png", "not a PNG file")
    good = iio.imwrite("<bytes>", rng.integers(0, 256, (64, 64), dtype=np.uint8), extension=".png")
    (tmp_path / "truncated.png").write_bytes(good[:len(good) // 2])  # a PNG, cut short
    _one_line_error(tmp_path / "truncated.png", "cannot read as PNG (damaged or truncated?)")
    (tmp_path / "noise.xyz").write_bytes(rng.integers(0, 256, 4096, dtype=np.uint8).tobytes())
    _one_line_error(tmp_path / "noise.xyz", "unknown image format")
    # 3-D data that is not RGB(A)
    tifffile.imwrite(tmp_path / "stack.tiff", np.zeros((5, 20, 30), np.uint16))
    _one_line_error(tmp_path / "stack.tiff", "5x20x30")
    fits.PrimaryHDU(np.zeros((5, 20, 30), np.float32)).writeto(tmp_path / "cube.fits")
    _one_line_error(tmp_path / "cube.fits", "expected a 2-D image")
    fits.HDUList([fits.PrimaryHDU(), fits.BinTableHDU.from_columns(
        [fits.Column(name="a", format="E", array=np.zeros(3))])]).writeto(tmp_path / "table.fits")
    _one_line_error(tmp_path / "table.fits", "no image data")
    fits.PrimaryHDU(np.full((4, 5), np.nan, np.float32)).writeto(tmp_path / "allnan.fits")
    _one_line_error(tmp_path / "allnan.fits", "finite")
    iio.imwrite(tmp_path / "ok.png", np.zeros((40, 50), np.uint8))
    monkeypatch.setattr(mimage, "MAX_PIXELS", 1000)
    msg = _one_line_error(tmp_path / "ok.png", "too large")
    assert "40x50" in msg and "2,000" in msg
    tifffile.imwrite(tmp_path / "big.tiff", np.zeros((40, 50), np.uint16))
    _one_line_error(tmp_path / "big.tiff", "too large")
    fits.PrimaryHDU(np.zeros((40, 50), np.float32)).writeto(tmp_path / "big.fits")
    _one_line_error(tmp_path / "big.fits", "too large")


def test_unknown_extension_falls_back(tmp_path):
    a = np.zeros((30, 40), np.uint8)
    a[3, 7] = 99
    iio.imwrite(tmp_path / "frame.png", a)
    (tmp_path / "frame.raw1").write_bytes((tmp_path / "frame.png").read_bytes())
    assert read_image(tmp_path / "frame.raw1")[3, 7] == 99
    fits.PrimaryHDU(a.astype(np.int16)).writeto(tmp_path / "frame.fz1")
    assert read_image(tmp_path / "frame.fz1")[3, 7] == 99
    iio.imwrite(tmp_path / "la.png", np.stack([a, np.full_like(a, 255)], axis=-1))  # grey + alpha
    assert read_image(tmp_path / "la.png")[3, 7] == 99


# ---------------------------------------------------------------- CSV out, tables in


def test_write_centroids_csv_round_trip(tmp_path):
    c = extract_centroids(_frame(2.0e5, 1000.0, 10.0))
    write_centroids_csv(tmp_path / "c.csv", c)
    t = read_centroid_table(tmp_path / "c.csv")
    assert list(t.point_ids) == [str(i + 1) for i in range(len(c.flux))] and t.mag is None
    np.testing.assert_allclose(t.xy_px, c.xy_px, atol=1e-4)
    np.testing.assert_allclose(t.flux, c.flux, rtol=1e-5)
    ids, xy = read_centroids(tmp_path / "c.csv")
    np.testing.assert_array_equal(ids, t.point_ids)
    np.testing.assert_array_equal(xy, t.xy_px)
    names = [f"s{i}" for i in range(len(c.flux))]
    write_centroids_csv(tmp_path / "n.csv", c, point_ids=names)
    assert list(read_centroid_table(tmp_path / "n.csv").point_ids) == names
    with pytest.raises(ValueError, match="length"):
        write_centroids_csv(tmp_path / "bad.csv", c, point_ids=names[:2])


def _csv(tmp_path, text, name="t.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_read_centroid_table_flux_and_mag(tmp_path):
    body = "a,1,2,{}\nb,3,4,{}\nc,5,6,{}\nd,7,8,{}\n"
    t = read_centroid_table(_csv(tmp_path, "point_id,x_px,y_px,flux\n" + body.format(10, 5.5, 1e3, 2)))
    np.testing.assert_allclose(t.flux, [10, 5.5, 1e3, 2])
    assert t.mag is None and t.xy_px.shape == (4, 2) and list(t.point_ids) == ["a", "b", "c", "d"]
    for header in ("id x y mag", "name\tcol\trow\tMagnitude"):
        sep = "\t" if "\t" in header else " "
        text = header + "\n" + body.format(1.5, -0.3, 7, 2).replace(",", sep)
        t = read_centroid_table(_csv(tmp_path, text))
        np.testing.assert_allclose(t.mag, [1.5, -0.3, 7, 2])
        assert t.flux is None
    t = read_centroid_table(_csv(tmp_path, "mag,flux,y,x,id\n1,10,2,3,p\n2,9,4,5,q\n3,8,6,7,r\n4,7,8,9,s\n"))
    np.testing.assert_allclose(t.xy_px[0], [3, 2])
    np.testing.assert_allclose(t.flux, [10, 9, 8, 7])
    np.testing.assert_allclose(t.mag, [1, 2, 3, 4])
    t = read_centroid_table(_csv(tmp_path, "p,q,r,flux\n" + body.format(1, 2, 3, 4)))  # positional + flux
    np.testing.assert_allclose(t.flux, [1, 2, 3, 4])
    t = read_centroid_table(_csv(tmp_path, "a,1,2\nb,3,4\nc,5,6\nd,7,8\n"))  # no header: no brightness
    assert t.flux is None and t.mag is None


@pytest.mark.parametrize("value, fragment", [
    ("0", "not positive"), ("-3", "not positive"), ("nan", "not finite"), ("inf", "not finite"),
    ("bright", "not a number"), ("", "not a number"),
])
def test_read_centroid_table_bad_flux(tmp_path, value, fragment):
    p = _csv(tmp_path, f"point_id,x_px,y_px,flux\na,1,2,5\nb,3,4,{value}\nc,5,6,1\nd,7,8,1\n")
    with pytest.raises(CentroidFileError) as exc:
        read_centroid_table(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: line 3: flux") and fragment in msg and "\n" not in msg
    assert len(read_centroids(p)[0]) == 4  # read_centroids ignores the column, as before


def test_read_centroid_table_bad_mag_and_headerless_fourth_column(tmp_path):
    p = _csv(tmp_path, "id,x,y,mag\na,1,2,5\nb,3,4,nan\nc,5,6,1\nd,7,8,1\n")
    with pytest.raises(CentroidFileError, match="line 3: mag 'nan' is not finite"):
        read_centroid_table(p)
    p = _csv(tmp_path, "a,1,2,5\nb,3,4,6\nc,5,6,1\nd,7,8,1\n")  # a 4th column needs the header
    for reader in (read_centroid_table, read_centroids):
        with pytest.raises(CentroidFileError, match="line 1: extra column"):
            reader(p)


def test_read_centroids_unchanged(tmp_path):
    text = "# c\npoint_id,x_px,y_px,extra\n1,2.5,3,z\n2,4,5,z\n3,6,7,z\n4,8,9,z\n"
    ids, xy = read_centroids(_csv(tmp_path, text))
    assert list(ids) == ["1", "2", "3", "4"] and xy.dtype == np.float64
    np.testing.assert_allclose(xy[0], [2.5, 3])
    ids, xy = read_centroids(_csv(tmp_path, "a b c\np 1 2\nq 3 4\nr 5 6\ns 7 8\n"))
    assert list(ids) == ["p", "q", "r", "s"]
    for text, fragment in [("p,q,r,s\n1,2,3,4\n", "lacks column"), ("a,1,2\nb,3,4\n", "only 2 point"),
                           ("a,1,2\na,3,4\nb,5,6\nc,7,8\n", "duplicate point_id"),
                           ("a,1,x\nb,3,4\nc,5,6\nd,7,8\n", "y_px 'x' is not a number")]:
        with pytest.raises(CentroidFileError, match=fragment):
            read_centroids(_csv(tmp_path, text))
    with pytest.raises(CentroidFileError, match="lacks column"):  # 4 unknown names: still an error
        read_centroids(_csv(tmp_path, "p,q,r,flux\na,1,2,3\nb,1,2,3\nc,1,2,3\nd,1,2,3\n"))


# ---------------------------------------------------------------- real frames (../shared)


def _corr(path):
    """astrometry.net's matched field stars, converted from 1-based FITS pixels to our 0-based centres."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # its unit strings are not FITS units
        d = fits.getdata(path, 1)
    return np.c_[d["field_x"] - 1.0, d["field_y"] - 1.0], np.asarray(d["FLUX"], float)


@pytest.mark.skipif(not (REAL / "esa_tetra3").is_dir(), reason="no ../shared/data/real_frames")
def test_esa_tetra3_frames():
    files = sorted((REAL / "esa_tetra3").glob("*.tiff"))
    assert len(files) == 4
    for f in files:
        img = read_image(f)
        assert img.shape == (768, 1024)
        t0 = time.perf_counter()
        c = extract_centroids(img)
        ms = (time.perf_counter() - t0) * 1e3
        print(f"{f.name}: {len(c.flux)} sources (detected {c.n_detected}, rejected {c.rejected}), "
              f"{ms:.0f} ms")
        assert 15 <= len(c.flux) <= 60
        assert c.rejected["hot_pixel"] >= 1  # the sensor's hot pixels are in every frame


@pytest.mark.skipif(not (REAL / "openstartracker").is_dir(), reason="no ../shared/data/real_frames")
def test_openstartracker_frames_against_astrometry_net():
    n_corr = n_found = n_bright = n_bright_found = 0
    offsets = []
    for k in (0, 2, 3):
        img = read_image(REAL / "openstartracker" / f"img{k}.png")
        assert img.shape == (1040, 1392)
        t0 = time.perf_counter()
        c = extract_centroids(img)
        ms = (time.perf_counter() - t0) * 1e3
        corr_xy, corr_flux = _corr(REAL / "openstartracker" / f"img{k}.corr")
        d, idx = _match(c, corr_xy, 1.5)
        found = d < 1.5
        off = c.xy_px[idx[found]] - corr_xy[found]
        offsets.append(off)
        bright = corr_flux >= 20  # clearly above this camera's noise in astrometry.net's own measure
        print(f"img{k}: K={len(c.flux)} (detected {c.n_detected}, rejected {c.rejected}), {ms:.0f} ms; "
              f".corr found {found.sum()}/{len(found)}, bright {found[bright].sum()}/{bright.sum()}; "
              f"median distance {np.median(d[found]):.3f} px, median dx {np.median(off[:, 0]):+.3f} "
              f"dy {np.median(off[:, 1]):+.3f}")
        # the brightest extracted sources are stars astrometry.net matched: no hot pixel leads the list
        top = np.hypot(c.xy_px[:5, None, 0] - corr_xy[:, 0], c.xy_px[:5, None, 1] - corr_xy[:, 1]).min(1)
        assert np.all(top < 1.5), top
        # flipped rows would not match: the frame is read top row first, as astrometry.net read it
        flipped = np.c_[corr_xy[:, 0], img.shape[0] - 1 - corr_xy[:, 1]]
        assert (_match(c, flipped, 1.5)[0] < 1.5).sum() <= 1
        n_corr, n_found = n_corr + len(found), n_found + found.sum()
        n_bright, n_bright_found = n_bright + bright.sum(), n_bright_found + found[bright].sum()
        assert found.mean() >= 0.3 and found[bright].mean() >= 0.6
    off = np.concatenate(offsets)
    print(f"all: .corr found {n_found}/{n_corr}, bright {n_bright_found}/{n_bright}; median offset "
          f"dx {np.median(off[:, 0]):+.3f} dy {np.median(off[:, 1]):+.3f} px")
    assert n_bright_found / n_bright >= 0.8 and n_found / n_corr >= 0.55
    # 0-based pixel centres: a 1-based (or half-pixel) convention would show as a 0.5-1 px median offset
    assert np.all(np.abs(np.median(off, axis=0)) < 0.15)
