"""The camera: what is known of the instrument that took a batch of star maps.

One :class:`Camera` serves every part of the library: an identifier is told the camera of its maps
(:func:`mvdt_jax.solve`), the frame pipeline (:class:`mvdt_jax.Solver`) reads a frame's pixels through it,
and the camera-realistic simulator is a camera plus a detector (:mod:`mvdt_jax.camera_sim`). Every field
may be unknown (``None``): the paper's maps have no pixels, no focal length and no optical centre, and
MVDT-SI needs none of them.

Geometry (pinhole, then radial distortion):

- ``width_px x height_px``: the frame size; ``None`` for a tangent-plane map (the paper protocol);
- ``fov_deg``: the horizontal field of view across ``width_px`` of the pinhole, or ``focal_px``: the
  focal length in map units per radian (give one of the two). ``focal_px`` may also be one value per
  map (a sequence), as the paper protocol's per-map scale is;
- ``centre_px``: the optical centre ``(x, y)`` in the maps' coordinates. ``None`` means the frame
  centre of an image, ``((W - 1) / 2, (H - 1) / 2)`` in 0-based pixel-centre coordinates (the centre of
  the top-left pixel is ``(0, 0)``: what image libraries and :func:`mvdt_jax.extract_centroids` give),
  and unknown where the frame size is. The simulators use continuous coordinates from the top-left
  corner of the frame (``[0, W) x [0, H)``), so their maps carry a camera with ``centre_px=(W/2, H/2)``
  said explicitly (:attr:`mvdt_jax.StarMaps.camera`);
- ``fit_centre``: fit the optical centre to the matched stars instead of taking it;
- ``parity``: ``"physical"`` (a camera image as an image library reads it: x to the right, rows growing
  downwards, looking out along the boresight), ``"mirrored"`` (its mirror image, e.g. the contest2019
  maps) or ``"auto"`` (try both, keep the one that verifies; docs/ALGORITHM.md §3.1);
- ``k1``, ``k2``: radial distortion, ``r_d = r (1 + k1 rho^2 + k2 rho^4)`` with ``r`` the pinhole
  offset from the optical centre and ``rho = r / (W / 2)`` (the simulator's model).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

PARITIES = ("physical", "mirrored", "auto")


class CameraError(ValueError):
    """An impossible camera; the message is one line."""


def _positive_int(name, v):
    if v is not None and (isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1):
        raise CameraError(f"{name} must be a positive integer, got {v!r}")


def _finite(name, v, *, positive=False):
    ok = isinstance(v, int | float | np.number) and not isinstance(v, bool) and math.isfinite(float(v))
    if not ok or (positive and float(v) <= 0):
        raise CameraError(f"{name} must be a {'positive ' if positive else ''}finite number, got {v!r}")


@dataclass(frozen=True)
class Camera:
    """What is known of a camera (module docstring). Frozen and hashable; :meth:`validate` checks it
    (construction does), raising :class:`CameraError` with one line."""

    width_px: int | None = None
    height_px: int | None = None
    fov_deg: float | None = None
    focal_px: float | tuple | None = None
    centre_px: tuple | None = None
    fit_centre: bool = False
    parity: str = "physical"
    k1: float = 0.0
    k2: float = 0.0

    def __post_init__(self):
        # per-map focal lengths (an array) become a tuple: the camera stays hashable
        if self.focal_px is not None and np.ndim(self.focal_px) > 0:
            object.__setattr__(self, "focal_px", tuple(float(f) for f in np.ravel(self.focal_px)))
        if self.centre_px is not None:
            c = np.asarray(self.centre_px, np.float64).ravel()
            object.__setattr__(self, "centre_px", tuple(float(x) for x in c))
        self.validate()

    def validate(self) -> Camera:
        _positive_int("width_px", self.width_px)
        _positive_int("height_px", self.height_px)
        if self.height_px is not None and self.width_px is None:
            raise CameraError("height_px needs width_px")
        if self.fov_deg is not None:
            _finite("fov_deg", self.fov_deg, positive=True)
            if not 0 < self.fov_deg < 90:
                raise CameraError(f"the field of view must be in (0, 90) degrees, got {self.fov_deg!r}")
            if self.width_px is None:
                raise CameraError("fov_deg needs width_px (the FOV spans the frame width)")
            if self.focal_px is not None:
                raise CameraError("give fov_deg or focal_px, not both")
        if self.focal_px is not None:
            for f in np.ravel(self.focal_px):
                _finite("focal_px", f, positive=True)
        if self.centre_px is not None:
            if len(self.centre_px) != 2 or not all(math.isfinite(c) for c in self.centre_px):
                raise CameraError(f"the optical centre must be two finite coordinates, got "
                                  f"{self.centre_px!r}")
        if self.parity not in PARITIES:
            raise CameraError(f"parity must be one of {', '.join(PARITIES)}, got {self.parity!r}")
        for name in ("k1", "k2"):
            _finite(name, getattr(self, name))
        if not isinstance(self.fit_centre, bool | np.bool_):
            raise CameraError(f"fit_centre must be true or false, got {self.fit_centre!r}")
        return self

    # ------------------------------------------------------------------------------ derived values

    @property
    def height(self) -> int | None:
        """``height_px``, or ``width_px`` for a square frame given by its width alone."""
        return self.width_px if self.height_px is None else self.height_px

    @property
    def has_frame(self) -> bool:
        """The frame size is known (a pixel frame, not a tangent-plane map)."""
        return self.width_px is not None

    @property
    def frame(self) -> dict:
        """``width_px`` and ``height_px`` as keywords (empty without a frame size)."""
        if self.width_px is None:
            return {}
        return {"width_px": int(self.width_px), "height_px": int(self.height)}

    @property
    def focal(self):
        """The focal length in map units per radian: ``focal_px`` (a float, or a ``[B]`` array for
        per-map values), else from ``fov_deg`` across the width, else ``None`` (unknown)."""
        if self.focal_px is not None:
            return float(self.focal_px) if np.ndim(self.focal_px) == 0 else np.asarray(self.focal_px)
        if self.fov_deg is not None:
            return (self.width_px / 2.0) / math.tan(math.radians(self.fov_deg) / 2.0)
        return None

    @property
    def horizontal_fov_deg(self) -> float | None:
        """The horizontal field of view of the pinhole across ``width_px`` (degrees; ``None`` when the
        width or a single focal length is unknown)."""
        if self.fov_deg is not None:
            return float(self.fov_deg)
        f = self.focal
        if f is None or self.width_px is None or np.ndim(f) > 0:
            return None
        return math.degrees(2.0 * math.atan(self.width_px / (2.0 * f)))

    @property
    def centre(self) -> tuple | None:
        """The optical centre ``(x, y)`` to take as known: ``centre_px``, else the frame centre of an
        image (0-based pixel centres), else ``None`` (unknown: an identifier that needs it fits it).
        ``None`` too when :attr:`fit_centre` is set."""
        if self.fit_centre:
            return None
        if self.centre_px is not None:
            return self.centre_px
        if self.width_px is not None:
            return ((self.width_px - 1) / 2.0, (self.height - 1) / 2.0)
        return None

    @property
    def solid_angle_sr(self) -> float:
        """Solid angle of the frame (a pinhole rectangle about its centre); needs size and FOV."""
        f = self.focal
        if self.width_px is None or f is None or np.ndim(f) > 0:
            raise CameraError("the solid angle needs the frame size and one focal length or FOV")
        a = math.atan(self.width_px / (2.0 * f))
        b = math.atan(self.height / (2.0 * f))
        return 4.0 * math.asin(math.sin(a) * math.sin(b))

    def told(self, *, focal: bool = True, centre: bool = True) -> Camera:
        """This camera with the focal length (and FOV) and/or the optical centre withheld: what an
        experiment tells an identifier that must not know them (the paper assumes an unknown focal
        length). A withheld centre is fitted."""
        cam = self
        if not focal:
            cam = replace(cam, fov_deg=None, focal_px=None)
        if not centre:
            cam = replace(cam, centre_px=None, fit_centre=True)
        return cam

    def to_dict(self) -> dict:
        """The fields as plain values (records, JSON)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}

