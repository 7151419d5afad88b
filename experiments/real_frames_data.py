"""The real-frame experiment's inputs: frames found by scanning folders, their truth, their cameras.

Nothing here knows a file name: every image under ``data_dir/<folder>/`` is a frame (by suffix); its
truth is astrometry.net's ``<stem>.wcs`` (and ``<stem>.corr``) beside it when present; its size comes
from the image itself and its field of view from the ``.wcs`` (else from the folder's entry in the
config, e.g. ``folders.esa_tetra3.fov_deg``). Frames of one folder with the same size and nearly the
same field of view (``camera_fov_tolerance``) are one *camera*: one field-of-view hint (their median)
for every solver, one database per solver, one compilation -- what a user of one camera would do.
A frame that cannot be read or has no field of view is kept with its error, so the run reports it.
"""

from __future__ import annotations

import logging
import statistics
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

log = logging.getLogger("real_frames")
IMAGE_SUFFIXES = (".tif", ".tiff", ".png", ".jpg", ".jpeg", ".bmp", ".fits", ".fit", ".fts")


class FrameDataError(ValueError):
    """A configuration problem with the frame folders, reported as one line."""


@dataclass
class Truth:
    """astrometry.net's solution of one frame, read through astropy (TAN-SIP, distortion included).

    ``wcs``: the celestial :class:`astropy.wcs.WCS` of the ``.wcs`` file; every pixel handed to it
    here is 0-based (``origin=0``), the project's convention (FITS's own pixels are 1-based);
    ``plate_scale_arcsec``: at its reference pixel (linear part); ``fov_deg``: horizontal field of
    view of the linear part across the width; ``sip``: whether it carries SIP terms."""

    wcs: object
    width_px: int
    height_px: int
    plate_scale_arcsec: float
    fov_deg: float
    sip: bool
    path: str


@dataclass
class FrameInput:
    """One image file: where it is, its folder, its size, field of view and truth (or an error)."""

    path: Path
    folder: str
    width_px: int = 0
    height_px: int = 0
    fov_deg: float | None = None
    fov_source: str = ""
    truth: Truth | None = None
    error: str | None = None

    @property
    def name(self) -> str:
        return self.path.name


@dataclass
class CameraGroup:
    """Frames of one folder with one size and nearly one field of view."""

    name: str
    folder: str
    width_px: int
    height_px: int
    fov_deg: float
    frames: list = field(default_factory=list)


def read_truth(wcs_path) -> Truth:
    """astrometry.net's ``.wcs`` as a :class:`Truth` (one-line ``ValueError``/``OSError`` when bad)."""
    from astropy.wcs import WCS, FITSFixedWarning

    from mvdt_jax.wcs import camera_from_wcs, read_astrometry_net

    an = read_astrometry_net(wcs_path)
    with warnings.catch_warnings():
        # astrometry.net writes a header-only primary HDU with a 2-axis WCS: astropy warns about it
        warnings.simplefilter("ignore", FITSFixedWarning)
        w = WCS(an.header).celestial
    sip = w.sip is not None
    cam = camera_from_wcs(an.header, an.width_px, an.height_px)
    return Truth(
        w,
        an.width_px,
        an.height_px,
        float(cam.plate_scale_arcsec_per_px),
        float(cam.fov_deg),
        sip,
        str(wcs_path),
    )


def image_size(path) -> tuple[int, int]:
    """``(width, height)`` of an image, read with the library's reader (what every solver sees)."""
    from mvdt_jax.image import read_image

    h, w = read_image(path).shape
    return int(w), int(h)


def discover_frames(data_dir: Path, folders_cfg: dict, suffixes=IMAGE_SUFFIXES) -> list[FrameInput]:
    """Every image under ``data_dir/<folder>/`` (sorted), with its size, FOV and truth where present.

    A folder's config entry may give ``fov_deg`` (used for frames without a ``.wcs``); an entry for a
    folder that is not there is logged (a typo shows as that warning and as frames without a FOV)."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise FrameDataError(f"no real frames at {data_dir} (set data_dir=...)")
    folders = sorted(p for p in data_dir.iterdir() if p.is_dir() and not p.name.startswith("."))
    unknown = sorted(set(folders_cfg or {}) - {p.name for p in folders})
    if unknown:  # another data_dir (a held-back set) need not have every folder: said, not fatal
        log.warning("folders: %s not under %s (their settings are unused)", ", ".join(unknown), data_dir)
    out = []
    for folder in folders:
        spec = (folders_cfg or {}).get(folder.name) or {}
        for p in sorted(folder.iterdir()):
            if p.suffix.lower() not in suffixes or not p.is_file():
                continue
            fr = FrameInput(p, folder.name)
            out.append(fr)
            try:
                fr.width_px, fr.height_px = image_size(p)
            except (ValueError, OSError) as exc:
                fr.error = str(exc).splitlines()[0]
                continue
            wcs_path = p.with_suffix(".wcs")
            if wcs_path.exists():
                try:
                    fr.truth = read_truth(wcs_path)
                except (ValueError, OSError, KeyError) as exc:
                    fr.error = f"{wcs_path.name}: {str(exc).splitlines()[0]}"
                    continue
                if (fr.truth.width_px, fr.truth.height_px) != (fr.width_px, fr.height_px):
                    fr.error = (
                        f"{wcs_path.name} is of a {fr.truth.width_px} x {fr.truth.height_px} image, "
                        f"the image is {fr.width_px} x {fr.height_px}"
                    )
                    fr.truth = None
                    continue
                fr.fov_deg, fr.fov_source = fr.truth.fov_deg, ".wcs"
            elif spec.get("fov_deg") is not None:
                fr.fov_deg, fr.fov_source = float(spec["fov_deg"]), "config"
            else:
                fr.error = (
                    f"no field of view: no {wcs_path.name} and no folders.{folder.name}.fov_deg in the config"
                )
    return out


def group_cameras(frames: list[FrameInput], fov_tolerance: float) -> list[CameraGroup]:
    """Usable frames grouped by (folder, size), split where the FOV jumps by more than
    ``fov_tolerance`` (relative, from the group's smallest): two lenses on one sensor are two cameras."""
    keyed: dict = {}
    for f in frames:
        if f.error is None:
            keyed.setdefault((f.folder, f.width_px, f.height_px), []).append(f)
    groups = []
    for (folder, w, h), members in sorted(keyed.items()):
        members = sorted(members, key=lambda f: f.fov_deg)
        clusters = [[members[0]]]
        for f in members[1:]:
            if f.fov_deg > clusters[-1][0].fov_deg * (1.0 + fov_tolerance):
                clusters.append([f])
            else:
                clusters[-1].append(f)
        for c in clusters:
            fov = float(statistics.median(f.fov_deg for f in c))
            c = sorted(c, key=lambda f: f.name)
            groups.append(CameraGroup(f"{folder} {w}x{h} {fov:.1f}°", folder, w, h, round(fov, 4), c))
    return groups


def centre_px(width_px: int, height_px: int) -> np.ndarray:
    """The frame centre in 0-based pixel-centre coordinates: where every boresight is read."""
    return np.array([(width_px - 1) / 2.0, (height_px - 1) / 2.0])
