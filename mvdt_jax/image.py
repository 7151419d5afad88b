"""Camera frames in, star centroids out.

:func:`read_image` reads one frame into a float32 ``[H, W]`` array in the file's own row order: row 0
is the first row stored in the file, which every image library (and every viewer of PNG, JPEG and
TIFF) shows at the top, so ``y`` grows downwards. Nothing is ever flipped. FITS is read the same way:
row 0 is the first row of the stored array (FITS pixel ``(1, 1)``), which FITS viewers such as ds9
draw at the *bottom*; a FITS frame written by a camera that stores its top row first therefore comes
back top row first, as it should. Colour frames become the luminance of their RGB channels (alpha
is dropped); integer samples become float32 values without scaling. NaN/inf pixels (the FITS way to
mark blank or bad pixels) are replaced by the median of the finite pixels, so that they neither
trigger detections nor break the background estimate.

:func:`extract_centroids` finds the stars of a frame with ``sep`` (Source Extractor as a library) and
returns :class:`Centroids`, brightest first. Pixel coordinates are 0-based pixel centres: the centre
of the top-left pixel is ``(x, y) = (0, 0)``, ``x`` = column, ``y`` = row; add 1 for FITS/WCS
(1-based) coordinates. A frame without stars (flat, noisy, saturated) gives an empty table, never an
exception: only unreadable input is an error (:class:`ImageError`).

:func:`write_centroids_csv` writes ``point_id,x_px,y_px,flux``, which :func:`mvdt_jax.io.read_centroids`
and :func:`mvdt_jax.io.read_centroid_table` read back.
"""

from __future__ import annotations

import csv
import math
import os
import warnings
from pathlib import Path

import numpy as np

from .centroids import REJECT_REASONS, Centroids  # noqa: F401 (public here too: mj.Centroids)

MAX_PIXELS = 100_000_000  # larger frames are refused before decoding (memory: 4 bytes per pixel)
FITS_SUFFIXES = (".fits", ".fit", ".fts")
TIFF_SUFFIXES = (".tif", ".tiff")
LUMA_RGB = (0.299, 0.587, 0.114)  # ITU-R BT.601 weights, as Pillow's convert("L")
# the first bytes of each format: a file that does not start so is another kind, not a damaged one
MAGIC = {".png": b"\x89PNG\r\n\x1a\n", ".jpg": b"\xff\xd8\xff", ".jpeg": b"\xff\xd8\xff", ".gif": b"GIF8",
         ".bmp": b"BM"}
# sep's default 3x3 detection filter; normalised so that a filtered frame keeps the data's units
_KERNEL = np.outer([1.0, 2.0, 1.0], [1.0, 2.0, 1.0]).astype(np.float32) / 16.0
_KERNEL_NOISE_GAIN = float(np.sqrt(np.sum(_KERNEL.astype(np.float64) ** 2)))  # filtered sigma / pixel sigma
_NOISE_SAMPLE_PX = 1_000_000  # the robust noise statistics use at most about this many pixels
_CORE_LEVEL = 0.25  # hot-pixel rule: a neighbour at this fraction of the peak counts as lit by the source
_PIXSTACK_MAX = 4_000_000  # sep's buffer for pixels of the objects being built (bytes per pixel: dozens)


class ImageError(ValueError):
    """An image file that cannot be read; the one-line message names the file and the problem."""


def _reason(exc: BaseException) -> str:
    """An exception as one short line (library messages may span lines)."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 160 else text[:157] + "..."


def _check_size(name: str, shape) -> None:
    shape = tuple(int(s) for s in shape)
    planar = shape[:-1] if len(shape) == 3 and shape[-1] in (2, 3, 4) else shape  # colour: one pixel
    n = math.prod(planar)
    if n > MAX_PIXELS:
        raise ImageError(f"{name}: image too large: {'x'.join(map(str, planar))} = {n:,} pixels "
                         f"(the limit is {MAX_PIXELS:,})")


def _read_tiff(name: str) -> np.ndarray:
    import tifffile

    with tifffile.TiffFile(name) as tif:
        if not tif.series:
            raise ImageError(f"{name}: the TIFF file holds no image")
        _check_size(name, tif.series[0].shape)
        return tif.series[0].asarray()


def _read_raster(name: str) -> np.ndarray:
    import imageio.v3 as iio

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # imageio's plugin probing warns about deprecated legacy plugins
        try:
            props = iio.improps(name)
        except Exception:  # some plugins cannot report properties; the read below will tell
            props = None
        if props is not None and props.shape:
            _check_size(name, props.shape)
        return np.asarray(iio.imread(name))


def _read_fits(name: str) -> np.ndarray:
    from astropy.io import fits

    with fits.open(name, memmap=False) as hdus:
        with_data = [h for h in hdus if h.is_image and (getattr(h, "shape", ()) or ())]
        if not with_data:
            raise ImageError(f"{name}: the FITS file holds no image data")
        planes = [h for h in with_data if len([s for s in h.shape if s != 1]) == 2]
        hdu = (planes or with_data)[0]  # not 2-D: _to_frame names the shape
        _check_size(name, hdu.shape)
        return np.asarray(hdu.data)


def _to_frame(name: str, data: np.ndarray) -> np.ndarray:
    """Any decoded array -> float32 ``[H, W]`` (luminance for RGB(A), alpha dropped)."""
    if data.dtype.kind not in "biuf":
        raise ImageError(f"{name}: pixel type {data.dtype} is not a number")
    while data.ndim > 2 and data.shape[0] == 1:  # FITS often has NAXIS3 = 1
        data = data[0]
    if data.ndim == 3 and data.shape[-1] in (2, 3, 4):
        if data.shape[-1] == 2:  # grey + alpha
            data = data[..., 0]
        else:
            rgb = data[..., :3].astype(np.float64)
            data = rgb @ np.asarray(LUMA_RGB)
    if data.ndim != 2:
        raise ImageError(f"{name}: expected a 2-D image (or RGB/RGBA), found data of shape "
                         f"{'x'.join(map(str, data.shape))}")
    if data.size == 0:
        raise ImageError(f"{name}: the image is empty ({data.shape[0]}x{data.shape[1]} pixels)")
    _check_size(name, data.shape)
    frame = np.ascontiguousarray(data, dtype=np.float32)  # native byte order, whatever the file's
    bad = ~np.isfinite(frame)
    if bad.any():
        if bad.all():
            raise ImageError(f"{name}: no pixel has a finite value")
        frame[bad] = np.median(frame[~bad])
    return frame


def read_image(path) -> np.ndarray:
    """Read a camera frame.

    TIFF (``.tif``/``.tiff``) is read with ``tifffile``, FITS (``.fits``/``.fit``/``.fts``, optionally
    ``.gz``) with ``astropy.io.fits`` (the first HDU holding 2-D image data), everything else (PNG,
    JPEG, BMP, ...) with ``imageio``; a file with an unknown extension is tried as FITS when it starts
    like one and with ``imageio`` otherwise.

    Args:
        path: a file path (str or ``os.PathLike``).
    Returns:
        ``[H, W]`` float32 pixel values, row 0 = the first row stored in the file (never flipped),
        column 0 = its first column. RGB(A) -> BT.601 luminance of RGB; integers keep their values.
        Non-finite pixels are replaced by the median of the finite ones.
    Raises:
        ImageError: one line ``"<file>: <problem>"``: missing file, directory, empty or corrupt file,
        unknown format, not 2-D, 0-size, more than :data:`MAX_PIXELS` pixels, no finite pixel.
    """
    name = os.fspath(path)
    p = Path(name)
    if p.is_dir():
        raise ImageError(f"{name}: cannot read: it is a directory")
    try:
        with open(p, "rb") as fh:
            head = fh.read(16)
    except FileNotFoundError:
        raise ImageError(f"{name}: cannot read: no such file") from None
    except PermissionError:
        raise ImageError(f"{name}: cannot read: permission denied") from None
    except OSError as exc:
        raise ImageError(f"{name}: cannot read: {exc.strerror or exc}") from None
    if not head:
        raise ImageError(f"{name}: the file is empty")

    suffixes = [s.lower() for s in p.suffixes]
    last = suffixes[-1] if suffixes else ""
    if last == ".gz" and len(suffixes) >= 2 and suffixes[-2] in FITS_SUFFIXES:
        last = suffixes[-2]  # astropy reads gzip-compressed FITS
    if last in FITS_SUFFIXES or (last not in TIFF_SUFFIXES and head.startswith(b"SIMPLE  =")):
        kind, reader = "FITS", _read_fits
    elif last in TIFF_SUFFIXES:
        kind, reader = "TIFF", _read_tiff
    else:
        kind, reader = (last[1:].upper() or "image"), _read_raster
    try:
        data = reader(name)
    except ImageError:
        raise
    except MemoryError:
        raise ImageError(f"{name}: not enough memory to decode the image") from None
    except Exception as exc:  # each library has its own exceptions for a bad file
        if reader is _read_raster and not _known_raster(last):
            raise ImageError(f"{name}: unknown image format (expected TIFF, PNG, JPEG or FITS): "
                             f"{_reason(exc)}") from None
        magic = MAGIC.get(last)
        if magic is not None and not head.startswith(magic):
            raise ImageError(f"{name}: not a {kind} file (its content does not start as one does)") from None
        raise ImageError(f"{name}: cannot read as {kind} (damaged or truncated?): {_reason(exc)}") from None
    return _to_frame(name, np.asarray(data))


def _known_raster(suffix: str) -> bool:
    return suffix in (".png", ".jpg", ".jpeg", ".bmp", ".gif", ".webp", ".pgm", ".ppm", ".pnm", ".jp2")


def _empty(width_px, height_px, background=0.0, rms=0.0, n_detected=0, rejected=None) -> Centroids:
    rej = dict.fromkeys(REJECT_REASONS, 0) if rejected is None else rejected
    return Centroids(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0, int), np.zeros(0, int),
                     int(width_px), int(height_px), float(background), float(rms), int(n_detected), rej)


def _filter3(a: np.ndarray) -> np.ndarray:
    """``a`` convolved with :data:`_KERNEL` (edges replicated), same shape."""
    p = np.pad(a, 1, mode="edge")
    rows = p[:-2] + 2.0 * p[1:-1] + p[2:]
    return (rows[:, :-2] + 2.0 * rows[:, 1:-1] + rows[:, 2:]) / 16.0


def _sample(a: np.ndarray) -> np.ndarray:
    step = max(1, int(math.ceil(math.sqrt(a.size / _NOISE_SAMPLE_PX))))
    return a[::step, ::step]


def _box3x3(a: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``[K, 9]`` values of ``a`` in the 3x3 boxes centred on integer pixels ``(x, y)``; 0 off the frame."""
    h, w = a.shape
    out = np.zeros((len(x), 9), np.float64)
    for i, (dy, dx) in enumerate((dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)):
        yy, xx = y + dy, x + dx
        ok = (yy >= 0) & (yy < h) & (xx >= 0) & (xx < w)
        out[ok, i] = a[yy[ok], xx[ok]]
    return out


METHODS = ("sep", "fast")


def extract_centroids(image, *, threshold_sigma: float = 5.0, min_area_px: int = 5, deblend: bool = True,
                      max_sources: int | None = 60, edge_px: float = 3.0, hot_pixel_max_npix: int = 1,
                      hot_pixel_peak_fraction: float = 0.6, saturation: float | None = None,
                      background_box_px: int = 64, method: str = "sep") -> Centroids:
    """Find the stars of a frame.

    ``method="sep"`` (the default and the reference) is described below; ``method="fast"`` runs the
    jitted array program of :mod:`mvdt_jax.extract` with the same options and the same output (its
    stages and reasons are in that module's docstring; many frames of one size go faster through
    :func:`extract_centroids_batch`).

    Steps: (1) ``sep.Background`` (boxes of ``background_box_px``, shrunk to a quarter of a small
    frame's side) gives a background and noise map; (2) the frame is smoothed with the detection filter
    (sep's 3x3 kernel) and its median and MAD checked: the median is taken off as a residual background
    and the noise is raised to the MAD where that is larger than sep's estimate. sep's estimate misses
    noise that is correlated between neighbouring pixels (debayered colour sensors) and is biased when
    the noise is clipped at 0 (dark 8-bit frames); on clean frames both agree. The noise map is never
    below the frame's median noise: sep's local rms is itself noisy, and where it dips noise peaks would
    pass as stars. (3) ``sep.extract`` keeps footprints of at least ``min_area_px`` pixels whose
    matched-filter S/N exceeds ``threshold_sigma``, deblended (32 levels, contrast 0.005) when
    ``deblend``; (4) positions are refined with ``sep.winpos`` (windowed centroid, Gaussian sigma from
    the footprint's second moments), keeping sep's isophotal centroid where the window fails or moves
    by more than that sigma; (5) rejections, each source counted under the first that applies:
    ``faint`` (flux <= 0), ``hot_pixel``, ``saturated`` (raw peak pixel >= ``saturation``), ``edge``;
    then the ``max_sources`` largest fluxes are kept (``beyond_max_sources``).

    Hot-pixel rule (also catches cosmic-ray hits): look at the 3x3 box around the source's brightest
    pixel (background subtracted). The source is a hot pixel when at most ``hot_pixel_max_npix`` of
    the 9 pixels reach a quarter of the peak (the peak stands alone), or when the peak holds at least
    ``hot_pixel_peak_fraction`` of the box's sum. The footprint size cannot tell: the detection filter
    smears one bright pixel into a 3x3 blob that passes ``min_area_px``. A star's light, spread by the
    optics, leaves much less in one pixel (a Gaussian PSF of sigma 0.8 px: about 25 %, with its four
    side neighbours near half the peak); only stars sharper than about 0.5 px sigma, whose centroids
    are poor anyway, look like hot pixels. A hot pixel whose colour filter makes the demosaicing spread
    it over 3x3 pixels (one channel only) is not caught: it looks like a star.

    Args:
        image: ``[H, W]`` pixel values (any real dtype or byte order), row 0 at the top. Non-finite
            pixels are replaced by the median.
        threshold_sigma: detection threshold, in units of the noise of the filtered frame (S/N).
        min_area_px: fewest pixels of a detection footprint (on the filtered frame).
        deblend: split touching sources (sep's multi-threshold deblending).
        max_sources: keep at most this many, the brightest (None: all).
        edge_px: reject centroids with ``x < edge_px``, ``y < edge_px``, ``x > W - 1 - edge_px`` or
            ``y > H - 1 - edge_px`` (pixel-centre coordinates: their light may be cut by the border).
        hot_pixel_max_npix, hot_pixel_peak_fraction: the hot-pixel rule above (0 and a value > 1
            switch it off).
        saturation: raw pixel value at or above which a source is rejected as saturated (None: none).
        background_box_px: side of sep's background boxes (pixels).
    Returns:
        :class:`Centroids` (K = 0 for a frame without usable stars: flat, noise only, saturated).
    Raises:
        ValueError: ``image`` is not 2-D.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    data = np.asarray(image)
    if data.ndim != 2:
        raise ValueError(f"image must be 2-D [H, W], got shape {data.shape}")
    if method == "fast":
        return extract_centroids_batch(
            data[None], threshold_sigma=threshold_sigma, min_area_px=min_area_px, deblend=deblend,
            max_sources=max_sources, edge_px=edge_px, hot_pixel_max_npix=hot_pixel_max_npix,
            hot_pixel_peak_fraction=hot_pixel_peak_fraction, saturation=saturation,
            background_box_px=background_box_px, method="fast")[0]
    import sep

    data = np.ascontiguousarray(data, dtype=np.float32)
    height_px, width_px = data.shape
    if data.size == 0 or min(height_px, width_px) < 3:
        return _empty(width_px, height_px)
    bad = ~np.isfinite(data)
    if bad.any():
        if bad.all():
            return _empty(width_px, height_px)
        data = data.copy()
        data[bad] = np.median(data[~bad])

    box_w = int(max(4, min(background_box_px, width_px // 4 or 1)))
    box_h = int(max(4, min(background_box_px, height_px // 4 or 1)))
    bkg = sep.Background(data, bw=box_w, bh=box_h, fw=3, fh=3)
    back, rms = bkg.back(), bkg.rms()
    sub = data - back
    smooth = _sample(_filter3(sub))
    offset = float(np.median(smooth))
    noise_f = 1.4826 * float(np.median(np.abs(smooth - offset)))  # MAD of the filtered frame
    rms_med, back_med = float(np.median(_sample(rms))), float(np.median(_sample(back)))  # smooth maps
    noise_px = max(rms_med, noise_f / _KERNEL_NOISE_GAIN)  # per-pixel noise, white-equivalent
    if noise_px <= 0.0:  # a constant frame (flat, blank, fully saturated)
        return _empty(width_px, height_px, back_med)
    sub -= offset
    scale = noise_px / rms_med if rms_med > 0.0 else 1.0
    # never below the frame's median noise: sep's local rms is itself noisy, and where it dips (clipped
    # dark areas, constant saturated patches) noise peaks would pass as stars
    err = np.maximum(rms * scale, noise_px).astype(np.float32)
    background, background_rms = back_med + offset, noise_px

    kwargs = dict(err=err, minarea=int(min_area_px), filter_kernel=_KERNEL, filter_type="matched",
                  deblend_nthresh=32, deblend_cont=0.005 if deblend else 1.0, clean=True)
    if sep.get_extract_pixstack() < min(data.size, _PIXSTACK_MAX):
        sep.set_extract_pixstack(int(min(data.size, _PIXSTACK_MAX)))  # noisy frames overflow the default
    try:
        obj = sep.extract(sub, float(threshold_sigma), **kwargs)
    except Exception as exc:  # sep raises a bare Exception when one of its buffers overflows
        text = str(exc).lower()
        if "deblend" in text:
            sep.set_sub_object_limit(max(sep.get_sub_object_limit(), 4096))
        elif "pixel buffer" in text or "pixstack" in text:
            sep.set_extract_pixstack(int(max(sep.get_extract_pixstack(), data.size)))
        else:
            raise
        obj = sep.extract(sub, float(threshold_sigma), **kwargs)
    n_detected = len(obj)
    rejected = dict.fromkeys(REJECT_REASONS, 0)
    if n_detected == 0:
        return _empty(width_px, height_px, background, background_rms, 0, rejected)

    flux = obj["flux"].astype(np.float64)
    peak = obj["peak"].astype(np.float64)
    xpk, ypk = obj["xpeak"].astype(np.intp), obj["ypeak"].astype(np.intp)
    box = _box3x3(sub, xpk, ypk)
    peak_px, box_sum = box[:, 4], box.sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        peak_fraction = np.where(box_sum > 0, peak_px / box_sum, 1.0)
    n_core = np.sum(box >= _CORE_LEVEL * peak_px[:, None], axis=1)  # the peak pixel and its bright neighbours

    x, y = obj["x"].astype(np.float64), obj["y"].astype(np.float64)
    sig = np.clip(np.sqrt(np.maximum(obj["a"] * obj["b"], 0.0)), 0.5, 10.0).astype(np.float64)
    xw, yw, wflag = sep.winpos(sub, x, y, sig)
    moved_px = np.hypot(xw - x, yw - y)
    good = (wflag == 0) & np.isfinite(moved_px) & (moved_px < np.maximum(1.0, sig))
    x, y = np.where(good, xw, x), np.where(good, yw, y)

    reasons = [
        ("faint", ~(np.isfinite(flux) & (flux > 0.0))),
        ("hot_pixel", (n_core <= hot_pixel_max_npix) | (peak_fraction >= hot_pixel_peak_fraction)),
        ("saturated", np.zeros(n_detected, bool) if saturation is None else data[ypk, xpk] >= saturation),
        ("edge", (np.minimum(x, y) < edge_px) | (x > width_px - 1 - edge_px) | (y > height_px - 1 - edge_px)),
    ]
    keep = np.ones(n_detected, bool)
    for reason, bad_src in reasons:
        hit = keep & bad_src
        rejected[reason] = int(hit.sum())
        keep &= ~hit
    idx = np.flatnonzero(keep)
    idx = idx[np.argsort(-flux[idx], kind="stable")]
    if max_sources is not None and len(idx) > max_sources:
        rejected["beyond_max_sources"] = int(len(idx) - max_sources)
        idx = idx[:max(0, int(max_sources))]
    return Centroids(np.stack([x[idx], y[idx]], axis=1), flux[idx], peak[idx],
                     obj["npix"][idx].astype(int), obj["flag"][idx].astype(int),
                     int(width_px), int(height_px), background, background_rms, n_detected, rejected)


def extract_centroids_batch(images, *, threshold_sigma: float = 5.0, min_area_px: int = 5,
                            deblend: bool = True,
                            max_sources: int | None = 60, edge_px: float = 3.0, hot_pixel_max_npix: int = 1,
                            hot_pixel_peak_fraction: float = 0.6, saturation: float | None = None,
                            background_box_px: int = 64, method: str = "fast") -> list[Centroids]:
    """Find the stars of many frames of one size: one :class:`Centroids` per frame, in order.

    ``method="fast"`` (default) runs them through one compiled program (:mod:`mvdt_jax.extract`: one
    compilation per frame size and options, batches of up to 8 frames per call); ``method="sep"`` runs
    :func:`extract_centroids` on each (the reference). The options are those of
    :func:`extract_centroids`.

    Args:
        images: ``[B, H, W]`` array, or a sequence of ``[H, W]`` arrays of one size (any real dtype).
    Raises:
        ValueError: the frames are not 2-D, differ in size, are not numbers, or an option is bad.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    options = dict(threshold_sigma=threshold_sigma, min_area_px=min_area_px, deblend=deblend,
                   max_sources=max_sources, edge_px=edge_px, hot_pixel_max_npix=hot_pixel_max_npix,
                   hot_pixel_peak_fraction=hot_pixel_peak_fraction, saturation=saturation,
                   background_box_px=background_box_px)
    if isinstance(images, np.ndarray) and images.ndim == 3:
        frames = images
    else:
        frames = [np.asarray(f) for f in images]
        for i, f in enumerate(frames):
            if f.ndim != 2:
                raise ValueError(f"image {i} must be 2-D [H, W], got shape {f.shape}")
        shapes = sorted({f.shape for f in frames})
        if len(shapes) > 1:
            sizes = ", ".join("x".join(map(str, s)) for s in shapes)
            raise ValueError(f"the images differ in size ({sizes}): a batch holds frames of one size")
    if method == "sep":
        return [extract_centroids(f, method="sep", **options) for f in frames]
    if len(frames) == 0:
        return []
    height_px, width_px = frames[0].shape
    if min(height_px, width_px) < 3:
        return [_empty(width_px, height_px) for _ in range(len(frames))]
    from . import extract

    plan = extract.make_plan(height_px, width_px, **options)
    result = extract.extract_batch(np.asarray(frames), plan)
    return [extract.to_centroids(result, i, plan) for i in range(len(frames))]


def write_centroids_csv(path, centroids: Centroids, point_ids=None) -> None:
    """Write ``point_id,x_px,y_px,flux`` (one row per source, in the table's order).

    Args:
        path: file path, or an open text stream.
        centroids: from :func:`extract_centroids`.
        point_ids: ``[K]`` ids to write (default ``1..K``).
    """
    xy = np.asarray(centroids.xy_px, np.float64).reshape(-1, 2)
    flux = np.asarray(centroids.flux, np.float64).reshape(-1)
    ids = [str(i + 1) for i in range(len(xy))] if point_ids is None else [str(p) for p in point_ids]
    if len(ids) != len(xy) or len(flux) != len(xy):
        raise ValueError(f"point_ids ({len(ids)}), xy_px ({len(xy)}) and flux ({len(flux)}) differ in length")
    rows = [["point_id", "x_px", "y_px", "flux"]]
    rows += [[pid, f"{px:.4f}", f"{py:.4f}", f"{f:.6g}"]
             for pid, (px, py), f in zip(ids, xy, flux, strict=True)]
    if hasattr(path, "write"):
        csv.writer(path, lineterminator="\n").writerows(rows)
        return
    with open(path, "w", newline="", encoding="utf-8") as fh:
        csv.writer(fh, lineterminator="\n").writerows(rows)
