"""cedar-solve adapter: drives :mod:`mvdt_jax.peers.cedar_worker` in cedar-solve's own environment.

Set-up (once; cedar-solve 0.5.1 pins numpy<2 and Pillow<9, so it cannot live in the JAX env)::

    python -m venv .venv-cedar && .venv-cedar/bin/pip install cedar-solve==0.5.1

or point ``$MVDT_CEDAR_PYTHON`` at an interpreter that has it. The database is built from our
catalog (written in the ``hip_main.dat`` layout with our ids) by cedar-solve's own
``generate_database`` and cached; frames go over as ``.npz`` files, centroids as (row, col) pixels
from the top-left corner as cedar-solve expects; matched ids come back as our ids.
"""

from __future__ import annotations

import hashlib
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from ..catalog import Catalog
from .common import PeerResult, cedar_python, check_parity, frame_orders
from .tetra3rs_adapter import _cache_dir

NAME = "cedar-solve"
WORKER = Path(__file__).with_name("cedar_worker.py")


class CedarDatabase:
    def __init__(self, cat: Catalog, fov_deg: float, python=None, timeout_s: float = 3600):
        self.python = Path(python) if python else cedar_python()
        self.fov_deg = float(fov_deg)
        tag = hashlib.sha1(
            np.asarray(cat.ids).tobytes()
            + np.asarray(cat.unit_vectors).tobytes()
            + repr(self.fov_deg).encode()
        ).hexdigest()[:12]
        d = _cache_dir()
        self.path = d / f"cedar_{cat.name}_{self.fov_deg:g}_{tag}.npz"
        t0 = time.perf_counter()
        if not self.path.exists():
            cnpz = d / f"cedar_catalog_{tag}.npz"
            np.savez(
                cnpz, ids=np.asarray(cat.ids), ra_deg=cat.ra_deg, dec_deg=cat.dec_deg, mag=cat.magnitudes
            )
            subprocess.run(
                [str(self.python), str(WORKER), "build", str(cnpz), str(self.fov_deg), str(self.path)],
                check=True,
                capture_output=True,
                text=True,
                timeout=timeout_s,
            )
        self.build_s = time.perf_counter() - t0
        ids, mags = np.asarray(cat.ids).tolist(), np.asarray(cat.magnitudes).tolist()
        self.mag_of = dict(zip(ids, mags, strict=True))

    def nbytes(self) -> int:
        return int(self.path.stat().st_size)


def build_cedar_database(cat: Catalog, fov_deg: float, **kwargs) -> CedarDatabase:
    return CedarDatabase(cat, fov_deg, **kwargs)


def solve(
    db: CedarDatabase,
    xy,
    valid,
    *,
    width_px: int,
    height_px: int | None = None,
    parity: str = "physical",
    order: str = "random",
    truth=None,
    flux=None,
    seed: int = 0,
    solve_timeout_ms: int = 5000,
    timeout_s: float = 3600,
) -> PeerResult:
    """Solve frames with cedar-solve (one subprocess for the whole batch); see
    :func:`mvdt_jax.peers.tetra3rs_adapter.solve` for ``order``. cedar-solve reads centroids brightest
    first and takes no brightness values, so ``"brightest"`` is the order alone. ``wall_s`` is the
    batch's wall time (interpreter start and database load included) divided by the maps.
    ``parity`` as there: a mirrored frame is flipped into a camera image before cedar-solve sees it.
    ``height_px`` defaults to ``width_px`` (a square frame); ``flux`` as there."""
    xy = np.asarray(xy, np.float64)
    valid = np.asarray(valid, bool)
    b, n = valid.shape
    orders, _ = frame_orders(valid, order, truth, db.mag_of, seed, flux=flux)
    check_parity(parity)
    height_px = width_px if height_px is None else int(height_px)
    pts = []
    for i in range(b):
        p = xy[i, orders[i]]
        row = (height_px - p[:, 1]) if parity == "mirrored" else p[:, 1]
        pts.append(np.stack([row, p[:, 0]], axis=1))
    offs = np.concatenate([[0], np.cumsum([len(p) for p in pts])]).astype(np.int64)
    with tempfile.TemporaryDirectory() as tmp:
        fin, fout = Path(tmp) / "frames.npz", Path(tmp) / "results.npz"
        np.savez(
            fin,
            offsets=offs,
            yx=np.concatenate(pts) if pts else np.zeros((0, 2)),
            size=np.array([height_px, width_px]),
            fov=np.float64(db.fov_deg),
            timeout_ms=np.int64(solve_timeout_ms),
        )
        t0 = time.perf_counter()
        subprocess.run(
            [str(db.python), str(WORKER), "solve", str(db.path), str(fin), str(fout)],
            check=True,
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
        total = time.perf_counter() - t0
        r = np.load(fout, allow_pickle=False)
        status, tsolve = r["status"], r["t_solve"]
        attitude = np.asarray(r["attitude"], np.float64) if "attitude" in r else None
        mo, mi, mid = r["match_offsets"], r["match_index"], r["match_id"]
    labels = np.full((b, n), -1, np.int32)
    for i in range(b):
        rows = mi[mo[i] : mo[i + 1]]
        labels[i, orders[i][rows]] = mid[mo[i] : mo[i + 1]]
    nm = (labels >= 0).sum(axis=1).astype(np.int32)
    return PeerResult(
        labels,
        nm,
        nm > 0,
        np.asarray(tsolve, np.float64),
        np.full(b, total / max(b, 1)),
        np.asarray(status).astype(object),
        attitude,
    )
