"""Shared parts of the peer adapters: result type, centroid ordering, availability checks."""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np

PEER_ORDERS = ("random", "brightest")
REPO_ROOT = Path(__file__).resolve().parents[2]


class PeerResult(NamedTuple):
    """labels ``[B, N] int32`` (catalog ids, -1 none), n_matched ``[B]``, identified ``[B] bool``,
    solve_ms ``[B] float64`` (the solver's own solve time), wall_s ``[B]`` (our wall clock per map,
    conversion included), status ``[B]`` strings; attitude ``[B, 4]`` (RA, Dec, roll, FOV in degrees in
    the solver's own conventions, NaN when not solved) where the adapter reports it, else ``None``;
    frames: the adapter's per-frame results (tetra3rs: ``Tetra3rsFrame``, with its attitude's
    pixel <-> sky mapping) where it keeps them, else ``None``."""

    labels: np.ndarray
    n_matched: np.ndarray
    identified: np.ndarray
    solve_ms: np.ndarray
    wall_s: np.ndarray
    status: np.ndarray
    attitude: np.ndarray | None = None
    frames: list | None = None


def check_parity(parity: str) -> None:
    """Raise ``ValueError`` unless ``parity`` is ``"physical"`` or ``"mirrored"`` (docs/ALGORITHM.md §3.1)."""
    if parity not in ("physical", "mirrored"):
        raise ValueError(f"parity must be 'physical' or 'mirrored', got {parity!r}")


def cedar_python() -> Path:
    """The interpreter of cedar-solve's own environment: ``$MVDT_CEDAR_PYTHON`` or ``.venv-cedar``."""
    env = os.environ.get("MVDT_CEDAR_PYTHON")
    if env:
        return Path(env)
    return REPO_ROOT / ".venv-cedar" / ("Scripts/python.exe" if sys.platform == "win32" else "bin/python")


def peer_available(name: str) -> bool:
    """Whether the peer ``"tetra3rs"`` or ``"cedar-solve"`` can run here."""
    if name == "tetra3rs":
        return importlib.util.find_spec("tetra3rs") is not None
    if name == "cedar-solve":
        py = cedar_python()
        if not py.exists():
            return False
        site = list((py.parent.parent / "lib").glob("python3*/site-packages/tetra3/tetra3.py"))
        return bool(site) or os.environ.get("MVDT_CEDAR_PYTHON") is not None
    raise ValueError(f"unknown peer {name!r}")


def frame_orders(valid, order: str, truth, mag_of: dict, seed: int, flux=None):
    """The centroid order each adapter hands its solver: per map the valid point indices and their
    magnitudes (``None`` for ``order="random"``, the frame's own order, no brightness).

    ``order="brightest"``: with ``flux [B, N]`` (a camera frame's measured fluxes) the points brightest
    first and magnitudes ``-2.5 log10(flux)``; without, the catalog magnitudes of ``truth``
    (:func:`brightness_order`). Raises ``ValueError`` for an unknown order, or ``"brightest"`` with
    neither ``flux`` nor ``truth``."""
    if order not in PEER_ORDERS:
        raise ValueError(f"order must be one of {PEER_ORDERS}, got {order!r}")
    if order == "random":
        return [np.nonzero(v)[0] for v in valid], [None] * valid.shape[0]
    if flux is not None:
        flux = np.asarray(flux, np.float64)
        if flux.shape != valid.shape:
            raise ValueError(f"flux must have the shape of valid {valid.shape}, got {flux.shape}")
        orders, mags = [], []
        for v, fl in zip(valid, flux, strict=True):
            idx = np.nonzero(v)[0]
            idx = idx[np.argsort(-fl[idx], kind="stable")]
            orders.append(idx)
            mags.append(-2.5 * np.log10(np.maximum(fl[idx], 1e-30)))
        return orders, mags
    if truth is None:
        raise ValueError("order='brightest' needs truth (to know the magnitudes) or flux")
    return brightness_order(valid, np.asarray(truth), np.vectorize(mag_of.get, otypes=[float]),
                            np.random.default_rng(seed))


def brightness_order(valid, truth, magnitudes_of_ids, rng):
    """Per map, the valid point indices brightest first and their magnitudes. True stars take their
    catalog magnitude; false stars (truth -1) a magnitude drawn uniformly between the brightest and
    the faintest true star of the frame (so they mingle with the real ones). Returns lists."""
    orders, mags = [], []
    for b in range(valid.shape[0]):
        idx = np.nonzero(valid[b])[0]
        t = truth[b, idx]
        m = np.full(len(idx), np.nan)
        real = t >= 0
        if real.any():
            m[real] = magnitudes_of_ids(t[real])
            lo, hi = float(np.min(m[real])), float(np.max(m[real]))
        else:
            lo, hi = 0.0, 6.0
        m[~real] = rng.uniform(lo, hi, size=int((~real).sum()))
        o = np.argsort(m, kind="stable")
        orders.append(idx[o])
        mags.append(m[o])
    return orders, mags
