"""Centroid lists in, identification tables out.

Input (:func:`read_centroid_table`, and :func:`read_centroids` for ids and positions only): one star per
line, ``point_id, x_px, y_px``, separated by commas or by whitespace (spaces / tabs), with or without a
header line. Blank lines and lines starting with ``#`` are skipped. A header is a first line none of
whose fields is a number; its column names may be ``point_id``/``id``/``name``/``point``/``label``,
``x_px``/``x``/``col``, ``y_px``/``y``/``row`` (any case; extra columns are ignored), or three unknown
names read as (id, x, y). Without a header every line has exactly three fields. Pixel coordinates are
read as written (y growing downwards in the image convention is the caller's business).
:func:`read_centroid_table` also reads an optional brightness column, which needs the header: ``flux``
(positive, any linear unit) and/or ``mag``/``magnitude`` (a magnitude; smaller is brighter); a header
of three unknown names plus such columns is read as (id, x, y) too. :func:`read_centroids` ignores
them, as any extra column.

Any problem raises :class:`CentroidFileError` (a ``ValueError``) with one message naming the file,
the line and the problem: unreadable path, empty file, missing column, a non-number or a non-finite
coordinate, a non-finite or non-positive flux, a non-finite magnitude, an empty or duplicate point id,
fewer than :data:`MIN_POINTS` points.

Output (:func:`write_identification_csv`): ``point_id,x_px,y_px,star_id,ra_deg,dec_deg,residual_arcsec``;
``star_id`` is -1 for an unidentified point; a NaN ``ra_deg``/``dec_deg``/``residual_arcsec`` is written
as an empty field. (:func:`mvdt_jax.image.write_centroids_csv` writes centroid lists with flux.)
"""

from __future__ import annotations

import csv
import io as _io
import math
import os
import re
from pathlib import Path
from typing import NamedTuple

import numpy as np

MIN_POINTS = 4  # MVDT-SI needs a reference and three neighbours
ID_NAMES = ("point_id", "id", "name", "point", "label", "star", "pointid")
X_NAMES = ("x_px", "x", "col", "column", "x_pixel", "xpx", "px_x")
Y_NAMES = ("y_px", "y", "row", "y_pixel", "ypx", "px_y")
FLUX_NAMES = ("flux",)
MAG_NAMES = ("mag", "magnitude")
OUTPUT_COLUMNS = ("point_id", "x_px", "y_px", "star_id", "ra_deg", "dec_deg", "residual_arcsec")


class CentroidFileError(ValueError):
    """A centroid file that cannot be read; the message names the file, the line and the problem."""


class CentroidTable(NamedTuple):
    """A centroid list as read by :func:`read_centroid_table` (N points, in file order)."""

    point_ids: np.ndarray  # [N] str
    xy_px: np.ndarray  # [N, 2] float64: (x, y) pixel coordinates as written
    flux: np.ndarray | None  # [N] float64 > 0, or None without a flux column
    mag: np.ndarray | None  # [N] float64, or None without a mag/magnitude column


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _split(line: str, comma: bool) -> list[str]:
    if comma:
        return [f.strip() for f in next(csv.reader([line], skipinitialspace=True))]
    return line.split()


def _find(names, aliases):
    for i, n in enumerate(names):
        if n in aliases:
            return i
    return None


def _header_columns(fields, where, brightness: bool):
    """Header fields -> ``([id, x, y], flux, mag)`` column indices (``flux``/``mag`` None if absent or
    not asked for with ``brightness``)."""
    names = [re.sub(r"\s+", "_", f.strip().lower()) for f in fields]
    extra = {"flux": _find(names, FLUX_NAMES), "mag": _find(names, MAG_NAMES)} if brightness else {}
    extra = {k: c for k, c in extra.items() if c is not None}
    cols = [_find(names, ID_NAMES), _find(names, X_NAMES), _find(names, Y_NAMES)]
    if all(c is not None for c in cols) and len(set(cols)) == 3:
        return cols, extra.get("flux"), extra.get("mag")
    known = [c for c in cols if c is not None]
    rest = [i for i in range(len(fields)) if i not in extra.values()]
    if len(rest) == 3 and not known:
        return rest, extra.get("flux"), extra.get("mag")  # three unknown names: positional (id, x, y)
    missing = [label for label, c in zip(("point_id", "x_px", "y_px"), cols, strict=True) if c is None]
    raise CentroidFileError(
        f"{where}: header {','.join(fields)!r} lacks column(s) {', '.join(missing)} "
        "(expected point_id,x_px,y_px)")


def read_centroids(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a centroid list (ids and positions; any brightness column is ignored).

    Args:
        path: a file path (str or ``os.PathLike``).
    Returns:
        ``(point_ids [N] str, xy_px [N, 2] float64)`` in file order.
    Raises:
        CentroidFileError: with one message ``"<file>: line <n>: <problem>"`` (or ``"<file>: <problem>"``
        for whole-file problems).
    """
    table = _read_table(path, brightness=False)
    return table.point_ids, table.xy_px


def read_centroid_table(path) -> CentroidTable:
    """Read a centroid list with its optional ``flux`` and ``mag``/``magnitude`` columns (header needed).

    Args:
        path: a file path (str or ``os.PathLike``).
    Returns:
        :class:`CentroidTable` in file order; ``flux`` / ``mag`` are None where the file has no such column.
    Raises:
        CentroidFileError: as :func:`read_centroids`, and for a flux that is not a finite positive number
        or a magnitude that is not a finite number.
    """
    return _read_table(path, brightness=True)


def _number(text, label, where) -> float:
    try:
        val = float(text)
    except ValueError:
        raise CentroidFileError(f"{where}: {label} {text!r} is not a number") from None
    if not math.isfinite(val):
        raise CentroidFileError(f"{where}: {label} {text!r} is not finite")
    return val


def _read_table(path, brightness: bool) -> CentroidTable:
    name = os.fspath(path)
    try:
        raw = Path(name).read_bytes()
    except IsADirectoryError:
        raise CentroidFileError(f"{name}: cannot read: it is a directory") from None
    except FileNotFoundError:
        raise CentroidFileError(f"{name}: cannot read: no such file") from None
    except PermissionError:
        raise CentroidFileError(f"{name}: cannot read: permission denied") from None
    except OSError as exc:
        raise CentroidFileError(f"{name}: cannot read: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise CentroidFileError(f"{name}: not a text file (byte {exc.start} is not UTF-8)") from None
    if "\x00" in text:
        raise CentroidFileError(f"{name}: not a text file (it holds NUL bytes)")

    lines = [(i + 1, ln.strip()) for i, ln in enumerate(text.splitlines())]
    lines = [(n, ln) for n, ln in lines if ln and not ln.startswith("#")]
    if not lines:
        raise CentroidFileError(f"{name}: the file is empty (expected lines 'point_id,x_px,y_px')")

    comma = "," in lines[0][1]
    first_no, first = lines[0]
    fields = _split(first, comma)
    flux_col = mag_col = None
    if not any(_is_number(f) for f in fields):
        cols, flux_col, mag_col = _header_columns(fields, f"{name}: line {first_no}", brightness)
        n_fields = len(fields)
        rows = lines[1:]
    else:
        cols, n_fields, rows = [0, 1, 2], 3, lines

    ids, xy, flux, mag, seen = [], [], [], [], {}
    for no, line in rows:
        where = f"{name}: line {no}"
        if (comma and "," not in line and len(line.split()) > 1) or (not comma and "," in line):
            sep = "commas" if comma else "whitespace"
            raise CentroidFileError(f"{where}: mixed separators (the file uses {sep}): {line!r}")
        f = _split(line, comma)
        if len(f) != n_fields:
            expect = "point_id,x_px,y_px" if n_fields == 3 else f"{n_fields} (as the header)"
            kind = "missing column" if len(f) < n_fields else "extra column"
            raise CentroidFileError(f"{where}: {kind}: expected {expect} fields, found {len(f)}: {line!r}")
        pid = f[cols[0]]
        if not pid:
            raise CentroidFileError(f"{where}: empty point_id")
        vals = [_number(f[c], label, where) for label, c in (("x_px", cols[1]), ("y_px", cols[2]))]
        if flux_col is not None:
            val = _number(f[flux_col], "flux", where)
            if val <= 0.0:
                raise CentroidFileError(f"{where}: flux {f[flux_col]!r} is not positive")
            flux.append(val)
        if mag_col is not None:
            mag.append(_number(f[mag_col], "mag", where))
        if pid in seen:
            raise CentroidFileError(f"{where}: duplicate point_id {pid!r} (first on line {seen[pid]})")
        seen[pid] = no
        ids.append(pid)
        xy.append(vals)
    if len(ids) < MIN_POINTS:
        raise CentroidFileError(
            f"{name}: only {len(ids)} point(s); star identification needs at least {MIN_POINTS}")
    return CentroidTable(np.array(ids, dtype=str), np.array(xy, dtype=np.float64).reshape(-1, 2),
                         None if flux_col is None else np.array(flux, dtype=np.float64),
                         None if mag_col is None else np.array(mag, dtype=np.float64))


def _fmt(x, digits):
    x = float(x)
    return "" if not math.isfinite(x) else f"{x:.{digits}f}"


def identification_rows(point_ids, xy_px, star_id, ra_deg, dec_deg, residual_arcsec) -> list[list[str]]:
    """The output table as rows of strings (header first); see :func:`write_identification_csv`."""
    xy_px = np.asarray(xy_px, np.float64).reshape(-1, 2)
    n = len(xy_px)
    cols = [np.asarray(a).reshape(-1) for a in (point_ids, star_id, ra_deg, dec_deg, residual_arcsec)]
    if any(len(c) != n for c in cols):
        raise ValueError(f"every column must have {n} rows, got {[len(c) for c in cols]}")
    pid, sid, ra, dec, res = cols
    rows = [list(OUTPUT_COLUMNS)]
    for i in range(n):
        s = int(sid[i])
        rows.append([str(pid[i]), _fmt(xy_px[i, 0], 3), _fmt(xy_px[i, 1], 3), str(s if s >= 0 else -1),
                     _fmt(ra[i], 6), _fmt(dec[i], 6), _fmt(res[i], 2)])
    return rows


def write_identification_csv(path, point_ids, xy_px, star_id, ra_deg, dec_deg, residual_arcsec) -> None:
    """Write ``point_id,x_px,y_px,star_id,ra_deg,dec_deg,residual_arcsec``.

    Args:
        path: file path, or an open text stream (e.g. ``sys.stdout``).
        point_ids ``[N]``, xy_px ``[N, 2]``: as read; star_id ``[N]`` int: catalog id or -1;
        ra_deg, dec_deg ``[N]``: J2000 direction of each point's observed ray (NaN -> empty);
        residual_arcsec ``[N]``: angle to the identified catalog star (NaN -> empty, e.g. unidentified).
    """
    rows = identification_rows(point_ids, xy_px, star_id, ra_deg, dec_deg, residual_arcsec)
    if isinstance(path, _io.TextIOBase) or hasattr(path, "write"):
        csv.writer(path, lineterminator="\n").writerows(rows)
        return
    with open(path, "w", newline="", encoding="utf-8") as fh:
        csv.writer(fh, lineterminator="\n").writerows(rows)
