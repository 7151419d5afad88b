"""Tidy result records shared by every experiment (sweep, compare, bench, real maps).

One record = one evaluated cell = one JSON file under a records folder, written atomically
(temporary file + ``os.replace``), so an interrupted run loses nothing and a re-run can skip
finished cells. Schema (keys every writer sets; ``None`` where not applicable):

    experiment      "sweep" | "compare" | ...
    algorithm       "MVDT-SI", "SVST-SI", "GMV", "Pyramid", "STOD (approx.)", "SISS (approx.)",
                    "tetra3rs", "cedar-solve", ...
    mode            "faithful" | "improved" | None
    protocol        "paper" | "sensor"
    catalog, fov_deg, lambda ("N" or int, or None), sigma, phi, n_maps, seed
    scale_given     True when the algorithm was given the true plate scale
    star_accuracy, star_accuracy_lo, star_accuracy_hi,
    map_success, map_success_lo, map_success_hi,
    wrong_id_rate, wrong_id_rate_lo, wrong_id_rate_hi, n_points
    time_per_map_s  batched throughput time per map, after compilation (median of repeats)
    latency_s       single-map latency (None if not measured)
    compile_s       first-call time minus steady time (None if not applicable)
    db_bytes        bytes of what matching needs
    jax_version, numpy_version, device, git_commit, timestamp
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import subprocess
import time
from pathlib import Path

from experiments.tables import atomic_write

REPO_ROOT = Path(__file__).resolve().parents[1]


def cell_id(**fields) -> str:
    """A stable file name for a cell from its defining fields."""
    text = json.dumps(fields, sort_keys=True, default=str)
    parts = [f"{k}={v}" for k, v in sorted(fields.items())]
    slug = "_".join(parts).replace("/", "-").replace(" ", "")
    return (slug[:120] + "-" + hashlib.sha1(text.encode()).hexdigest()[:8]).replace("(", "").replace(")", "")


def environment() -> dict:
    """Versions, device and commit to stamp on every record."""
    import jax
    import numpy as np

    try:
        commit = (
            subprocess.run(
                ["git", "rev-parse", "--short", "HEAD"],
                cwd=REPO_ROOT,
                capture_output=True,
                text=True,
                timeout=5,
            ).stdout.strip()
            or None
        )
    except (OSError, subprocess.SubprocessError):
        commit = None
    dev = jax.devices()[0]
    return {
        "jax_version": jax.__version__,
        "numpy_version": np.__version__,
        "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')} x{jax.device_count()} "
        f"({platform.machine()}, {os.cpu_count()} cpu)",
        "git_commit": commit,
        "timestamp": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def write_record(folder, name: str, record: dict) -> Path:
    """Write ``record`` as ``folder/name.json`` atomically."""
    def dump(tmp):
        with open(tmp, "w") as f:
            json.dump(record, f, indent=1, sort_keys=True, default=_jsonable)

    return atomic_write(Path(folder) / f"{name}.json", dump)


def read_record(path) -> dict | None:
    """The record at ``path`` or None if missing or unreadable (a torn write never happens, but a
    hand-edited file might be broken)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        return None


def load_records(folder) -> list[dict]:
    """Every record under ``folder`` (recursively), sorted by file name."""
    folder = Path(folder)
    if not folder.exists():
        return []
    out = []
    for p in sorted(folder.rglob("*.json")):
        if p.name.startswith(".tmp-"):
            continue
        r = read_record(p)
        if r is not None:
            out.append(r)
    return out


def _jsonable(x):
    try:
        import numpy as np

        if isinstance(x, np.generic):
            return x.item()
        if isinstance(x, np.ndarray):
            return x.tolist()
    except ImportError:  # pragma: no cover
        pass
    return str(x)


def library_source(module) -> dict:
    """Where the imported ``mvdt_jax`` lives and a SHA-1 of its ``*.py`` files: pins the code that ran
    even when the working tree differs from ``git_commit``."""
    pkg = Path(module.__file__).resolve().parent
    h = hashlib.sha1()
    for f in sorted(pkg.rglob("*.py")):
        h.update(f.relative_to(pkg).as_posix().encode())
        h.update(f.read_bytes())
    return {"library_path": str(pkg), "library_sha1": h.hexdigest()[:12]}
