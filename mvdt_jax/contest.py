"""The contest2019 star maps as a data set: where they are, their frames, and their parity.

The eight maps (``xingtu01..08``, docs/ALGORITHM.md §2) are synthetic and **mirrored**: they are the mirror
image of what a camera records (docs/ALGORITHM.md §3.1), and are identified only with ``parity="mirrored"``.
This module is where that is declared: every loader of the maps (the CLI, ``experiments/real_maps.py``) takes
the parity from here, and the library's defaults stay those of physical camera frames. The optical centre the
committed contest results were made with is ``(W/2, W/2)``.
"""

from __future__ import annotations

import functools
import hashlib
import os
from pathlib import Path
from typing import NamedTuple

from .catalog import contest_data_dir

PARITY = "mirrored"
# map -> (square field of view in degrees, frame width in pixels): the contest's attachment 1
FRAMES = {
    "xingtu01": (12.0, 512), "xingtu02": (12.0, 512), "xingtu03": (12.0, 512), "xingtu04": (12.0, 512),
    "xingtu05": (12.0, 512), "xingtu06": (12.0, 512), "xingtu07": (20.0, 1024), "xingtu08": (20.0, 1024),
}


class ContestMap(NamedTuple):
    """What the data set declares about one map: name, file, FOV (deg), frame size (px), parity and
    the optical centre ``(x, y)`` in pixels."""

    name: str
    path: Path
    fov_deg: float
    width_px: int
    height_px: int
    parity: str
    centre_px: tuple


def maps_dir() -> Path:
    return contest_data_dir() / "star_maps"


def contest_map(name: str, folder=None) -> ContestMap:
    """The declaration of map ``name`` (``"xingtu01"`` ...), its file in ``folder`` (default: the
    bundled copy). Raises ``ValueError`` for an unknown name."""
    if name not in FRAMES:
        raise ValueError(f"unknown contest map {name!r}; allowed: {', '.join(FRAMES)}")
    fov, width = FRAMES[name]
    path = Path(folder or maps_dir()) / f"{name}.csv"
    return ContestMap(name, path, fov, width, width, PARITY, (width / 2.0, width / 2.0))


@functools.lru_cache(maxsize=1)
def _digests() -> dict:
    return {hashlib.sha1((maps_dir() / f"{n}.csv").read_bytes()).hexdigest(): n for n in FRAMES}


def match_contest_map(path) -> ContestMap | None:
    """The declaration of the contest map whose file has the same bytes as ``path`` (a copy anywhere
    counts), or ``None``."""
    try:
        digest = hashlib.sha1(Path(os.fspath(path)).read_bytes()).hexdigest()
    except OSError:
        return None
    name = _digests().get(digest)
    return None if name is None else contest_map(name)
