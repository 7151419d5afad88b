"""Configuration, result rows and the markdown/number formatting shared by every section."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]  # the repository (experiments/perf/config.py)

PAPER_TIME_S = {(12.0, 10): 0.102, (12.0, None): 0.285, (16.0, 10): 0.112, (16.0, None): 0.483}
PAPER_DB_BYTES = 0.44e6  # "0.44 MB" (read as 10^6 bytes; 0.44 MiB would be 461,373 bytes)
TARGETS = {
    "peer_ratio": 2.0,
    "compile_s": 10.0,
    "peak_rss_bytes": 4e9,
    "db_build_s": 10.0,
    "db_bytes_matching": PAPER_DB_BYTES,
}
CSV_FIELDS = (
    "section",
    "item",
    "fov_deg",
    "protocol",
    "mode",
    "lam",
    "batch",
    "n_max",
    "metric",
    "value",
    "unit",
    "repeats",
    "note",
)


# ----------------------------------------------------------------------------------------------
# configuration


@dataclass
class BenchConfig:
    """Everything a run measures. ``preset(name)`` gives the full, quick and smoke configurations."""

    name: str = "full"
    fovs: tuple = (12.0, 16.0)
    catalog: str = "contest2019"
    seed: int = 0
    repeats: int = 3  # timed calls per throughput number (after the compile call)
    target_s: float = 1.0  # ... and at least this long in total (small batches repeat more)
    max_repeats: int = 30
    # 1. peer
    peer: bool = True
    peer_batch: int = 512
    peer_workers: int = 0  # tetra3rs processes; 0 = one per core (os.cpu_count())
    width_px: int = 1024
    noise_px: float = 0.5
    improved: bool = True
    # MVDT-SI with other options (mj.MVDT.of(..., **override)): the unbucketed kernel beside the default
    peer_overrides: tuple = ({"buckets": 1}, {"mode": "improved", "buckets": 1})
    latency: bool = True
    latency_frames: int = 1000  # frames whose single-frame tetra3rs time is measured
    # 2. paper
    paper: bool = True
    paper_batch: int = 256
    paper_lams: tuple = (10, None)
    # 3. resources
    resources: bool = True
    memory: bool = True
    memory_batch: int = 4096
    memory_fovs: tuple = (12.0, 16.0)
    db_repeats: int = 3
    # 4. limit
    limit: bool = True
    profile_batch: int = 512
    profile_modes: tuple = ("faithful", "improved")
    xla_cost: bool = True  # XLA cost analysis of every stage (one more compile each)
    ceiling_matmul_n: int = 0  # 0 = by platform (2048 CPU, 8192 GPU)
    ceiling_copy_floats: int = 0  # 0 = by platform (2**26 CPU, 2**28 GPU)
    # 5. scaling (sensor protocol, first fov, lambda=N, faithful unless swept)
    scaling: bool = True
    scaling_batches: tuple = (1, 4, 16, 64, 256, 1024, 4096, 8192)
    scaling_batch: int = 256  # batch of the n_max and lambda sweeps
    scaling_n_max: tuple = ("tight", "capacity", 128)
    scaling_lams: tuple = (1, 5, 10, None)
    max_point_s: float = 75.0  # skip a scaling point projected to take longer (noted)
    # 6. devices
    devices: bool = True
    # 7. cascade (improved mode, sensor frames, every fov): mj.Cascade against improved lambda=N
    cascade: bool = True
    cascade_batch: int = 2048
    cascade_noise: tuple = ((0, 0), (2, 2))  # (sigma, phi): false and missing stars per frame
    # CascadeConfig overrides; stage1_reference="brightest" gets the brightness tetra3rs gets as its flux
    cascade_variants: tuple = ({}, {"stage1_lam": 6, "stage1_verify_top": 16},
                               {"stage1_reference": "brightest"})
    # ({} = the defaults: stage1_lam=4, stage1_verify_top=8)
    cascade_list: int = 10  # differing maps listed per setting and variant
    # output
    out: str = ""  # '' = the repository (results/tables, results/figures)
    cache_dir: str = ""  # '' = outputs/bench_cache (gitignored): tetra3rs databases
    figures: bool = True

    @staticmethod
    def preset(name: str) -> BenchConfig:
        if name == "full":
            return BenchConfig()
        if name == "quick":
            return BenchConfig(
                name="quick",
                fovs=(12.0,),
                peer_batch=256,
                paper_batch=256,
                memory_batch=1024,
                memory_fovs=(12.0,),
                profile_batch=256,
                scaling_batches=(1, 16, 256),
                scaling_batch=256,
                scaling_n_max=("tight", "capacity"),
                scaling_lams=(10, None),
                target_s=1.0,
                max_point_s=30.0,
                latency_frames=256,
                db_repeats=1,
                devices=False,
                cascade_batch=512,
                cascade_variants=({},),
            )
        if name == "smoke":  # the test: one compiled shape, tiny batches, no child processes
            return BenchConfig(
                name="smoke",
                fovs=(12.0,),
                repeats=2,
                target_s=0.0,
                max_repeats=2,
                peer_batch=4,
                peer_workers=1,
                paper_batch=4,
                paper_lams=(None,),
                memory=False,
                profile_batch=4,
                profile_modes=("faithful",),
                ceiling_matmul_n=128,
                ceiling_copy_floats=1 << 16,
                scaling_batches=(4,),
                scaling_batch=4,
                scaling_n_max=("capacity",),
                scaling_lams=(None,),
                latency=False,
                peer_overrides=(),
                latency_frames=4,
                db_repeats=1,
                devices=False,
                improved=False,
                xla_cost=False,
                cascade=False,
            )
        raise ValueError(f"unknown preset {name!r}: full | quick | smoke")


# ----------------------------------------------------------------------------------------------
# results


class Results:
    """Tidy rows (-> CSV) plus markdown sections (-> perf.md)."""

    def __init__(self):
        self.rows: list[dict] = []
        self.md: list[str] = []
        self.notes: list[str] = []

    def add(
        self,
        section,
        item,
        metric,
        value,
        unit="",
        *,
        fov=None,
        protocol=None,
        mode=None,
        lam="",
        batch=None,
        n_max=None,
        repeats=None,
        note="",
    ):
        if isinstance(value, float | np.floating) and not math.isfinite(float(value)):
            value = float(value)
        self.rows.append(
            {
                "section": section,
                "item": item,
                "fov_deg": fov,
                "protocol": protocol,
                "mode": mode,
                "lam": _lam_str(lam) if lam != "" else "",
                "batch": batch,
                "n_max": n_max,
                "metric": metric,
                "value": _num(value),
                "unit": unit,
                "repeats": repeats,
                "note": note,
            }
        )

    def note(self, text):
        print("NOTE:", text, flush=True)
        self.notes.append(text)

    def section(self, text):
        self.md.append(text.rstrip() + "\n")


def _num(v):
    if v is None:
        return None
    if isinstance(v, bool | np.bool_):
        return bool(v)
    if isinstance(v, int | np.integer):
        return int(v)
    if isinstance(v, float | np.floating):
        return float(v)
    return v


def _lam_str(lam):
    return "N" if lam is None else str(lam)


def _fmt(v, digits=3):
    """A number for a markdown table (3 significant digits, thousands separators)."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    if isinstance(v, str):
        return v
    if isinstance(v, bool | np.bool_):
        return "yes" if v else "no"
    if isinstance(v, int | np.integer):
        return f"{int(v):,}"
    v = float(v)
    if v == 0:
        return "0"
    if math.isinf(v):
        return "inf"
    mag = math.floor(math.log10(abs(v)))
    if mag >= digits - 1:
        return f"{v:,.0f}"
    return f"{v:.{max(0, digits - 1 - mag)}f}"


def _pct(x) -> str:
    """A percentage for prose: two significant digits below 10, whole numbers above (not 2.2e+02)."""
    return f"{x:.2g}" if abs(x) < 10 else f"{x:,.0f}"


def _table(header, rows) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for r in rows:
        out.append("| " + " | ".join(_fmt(c) if not isinstance(c, str) else c for c in r) + " |")
    return "\n".join(out) + "\n"
