"""Regenerate ``results/tables`` and ``results/figures`` from saved records only (no recompute).

    python experiments/report.py [--results-dir results]

Reads every record under ``<results_dir>/records/`` (sweep, compare, ...), keeps one record per cell
(the most maps, then the newest), groups cells by algorithm + mode + lambda (+ catalog, options,
scale given) and writes, for the paper protocol:

- ``tables/table1_fov12.{md,csv}``, ``tables/table2_fov16.{md,csv}``: the ideal case (sigma = phi = 0),
  accuracy and storage per algorithm (no configuration variants: those are in ``ablation.md``), the
  paper's Tables 1 and 2 beside ours;
- ``tables/table3_sigma_phi.{md,csv}``: the sigma x phi in {0,1,2}^2 grid at 12 and 16 deg, ours beside
  the paper's Table 3 (lambda = N);
- ``tables/fig9_fov<F>.{md,csv}`` and ``figures/fig9_fov<F>.png``: accuracy against 0..5 false stars
  (phi = 0) and 0..5 missing stars (sigma = 0), one line per algorithm with Wilson 95 % bands, for
  every FOV with at least two points on a curve (the paper's Fig. 9 is at 16 deg), variants left out;
- when ``records/compare`` exists, the comparison's ``tables/compare_*`` and
  ``figures/compare_false_missing.png`` (:func:`experiments.compare_tables.write_outputs`); its baselines
  (given the true plate scale, so labelled "(scale given)") join Tables 1-2 and Fig. 9.

No table here has a time column: its rows come from records taken in different runs, under different
machine loads and library commits, so their times do not compare. Times measured in one run are in
``tables/perf.md`` (``python experiments/bench.py``: MVDT-SI beside the paper's times and tetra3rs);
each record still holds its own wall times.
Bold marks, in a cell or row, the better of our number and the paper's (both where they are equal to
the digits shown); where the paper gives no number nothing is bold.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from experiments import compare_tables, records
from experiments.compare_tables import dodge, full_floor, gapped, legend_entries, zoom_floor
from experiments.tables import atomic_write, markdown_table
from experiments.tables import write_csv as _write_csv
from experiments.tables import write_text as _write_text

ROOT = Path(__file__).resolve().parents[1]

# ----------------------------------------------------------------------------------------------
# The paper's published numbers (Sun & Zhou 2020, Sensors 20(4):1027; the same in docs/ALGORITHM.md §10.1).
# Tables 1 (12 deg) and 2 (16 deg): accuracy %, identification time s per map, storage MB.
PAPER_TABLES_1_2 = {
    12.0: {"GMV": (92.97, 0.758, 1.31), "STOD": (91.26, 0.415, 1.40), "SISS": (99.08, 0.420, 1.70),
           "SVST-SI": (27.72, 0.031, 0.23), "MVDT-SI λ=10": (99.51, 0.102, 0.44),
           "MVDT-SI λ=N": (99.75, 0.285, 0.44)},
    16.0: {"GMV": (94.73, 0.767, 1.31), "STOD": (91.88, 0.412, 1.40), "SISS": (99.57, 0.501, 1.70),
           "SVST-SI": (17.36, 0.034, 0.23), "MVDT-SI λ=10": (98.56, 0.112, 0.44),
           "MVDT-SI λ=N": (99.83, 0.483, 0.44)},
}
PAPER_ORDER = ("GMV", "STOD", "SISS", "SVST-SI", "MVDT-SI λ=10", "MVDT-SI λ=N")
# Table 3: MVDT-SI (lambda = N) accuracy %, rows sigma = 0, 1, 2, columns phi = 0, 1, 2.
PAPER_TABLE3 = {
    12.0: ((99.75, 99.67, 99.64), (99.88, 99.72, 99.52), (99.56, 98.54, 98.47)),
    16.0: ((99.83, 99.63, 99.62), (99.88, 99.69, 99.67), (99.70, 99.43, 99.44)),
}
PAPER_REF = "Sun & Zhou 2020"

GROUP = ["algorithm", "mode", "lambda", "catalog", "protocol", "scale_given", "options"]
CELL = GROUP + ["fov_deg", "sigma", "phi"]
COLUMNS = CELL + [
    "experiment", "n_maps", "seed", "n_points", "star_accuracy", "star_accuracy_lo", "star_accuracy_hi",
    "map_success", "map_success_lo", "map_success_hi", "wrong_id_rate", "wrong_id_rate_lo",
    "wrong_id_rate_hi", "time_per_map_s", "latency_s", "compile_s", "db_bytes", "device", "git_commit",
    "jax_version", "timestamp",
]
TABLE3_COLUMNS = ["algorithm", "mode", "lambda", "fov_deg", "sigma", "phi", "n_maps", "n_points",
                  "star_accuracy_pct", "star_accuracy_lo_pct", "star_accuracy_hi_pct",
                  "paper_star_accuracy_pct", "map_success_pct", "wrong_id_rate_pct"]
TIMING_NOTE = ("No time column: the rows come from records taken in different runs, under different "
               "machine loads and commits, so their times do not compare. Times measured in one run are "
               "in `perf.md` (`python experiments/bench.py`: MVDT-SI beside the paper's times per map and "
               "beside tetra3rs); each record keeps its own wall times (`time_per_map_s`).")
BOLD_NOTE = ("Bold: the higher of our star accuracy and the paper's (both when equal to two decimals); "
             "nothing is bold where the paper gives no number.")
FIG9_MAX = 5
MB = 1e6


# ----------------------------------------------------------------------------------------------
# loading

def load_frame(results_dir) -> pd.DataFrame:
    """Every record under ``<results_dir>/records`` as a frame, one row per cell (deduplicated)."""
    recs = records.load_records(Path(results_dir) / "records")
    # the comparison's own MVDT-SI rows repeat the sweep's set-up on fewer maps: they stay in its
    # tables (tables/compare_*), the baselines and peers it measured join these ones
    recs = [r for r in recs
            if not (r.get("experiment") == "compare" and str(r.get("algorithm", "")).startswith("MVDT"))]
    # camera-protocol cells are (depth, limit) cells with their own report (experiments/camera_report.py)
    recs = [r for r in recs if r.get("protocol") != "camera"]
    df = pd.DataFrame.from_records(recs) if recs else pd.DataFrame()
    df = df.reindex(columns=list(dict.fromkeys(COLUMNS + list(df.columns))))
    if df.empty:
        return df
    df["mode"] = df["mode"].map(lambda v: "" if _missing(v) else str(v))
    df["lambda"] = df["lambda"].map(_lambda_str)
    df["options"] = df["options"].map(_options_str)
    df["scale_given"] = df["scale_given"].map(lambda v: bool(v) if isinstance(v, bool | np.bool_) else False)
    for col in ("catalog", "protocol", "algorithm"):
        df[col] = df[col].fillna("").astype(str)
    for col in ("fov_deg", "sigma", "phi", "n_maps"):
        df[col] = pd.to_numeric(df[col], errors="coerce")
    df = df.dropna(subset=["fov_deg", "sigma", "phi", "star_accuracy"])
    df["fov_deg"] = df["fov_deg"].astype(float)
    df["sigma"] = df["sigma"].astype(int)
    df["phi"] = df["phi"].astype(int)
    df["timestamp"] = df["timestamp"].fillna("").astype(str)
    df = df.sort_values(["n_maps", "timestamp"]).drop_duplicates(subset=CELL, keep="last")
    df["label"] = df.apply(_label, axis=1)
    df["paper_key"] = df.apply(_paper_key, axis=1)
    return df.reset_index(drop=True)


def _missing(v) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v))


def _lambda_str(v) -> str:
    if _missing(v):
        return ""
    if isinstance(v, float) and v.is_integer():
        v = int(v)
    return str(v)


def _options_str(v) -> str:
    if _missing(v) or v == {}:
        return ""
    return v if isinstance(v, str) else json.dumps(v, sort_keys=True, separators=(",", ":"))


def _label(row) -> str:
    """Row name: algorithm, mode and lambda where they apply, then what differs from the paper's set-up."""
    parts = [row["algorithm"]]
    if row["mode"]:
        parts.append(row["mode"])
    if row["lambda"] and row["algorithm"].startswith("MVDT"):
        parts.append(f"λ={row['lambda']}")
    if row["options"]:
        parts.append(row["options"])
    if row["scale_given"]:
        parts.append("(scale given)")
    if row["catalog"] and row["catalog"] != "contest2019":
        parts.append(f"[{row['catalog']}]")
    return " ".join(parts)


def _paper_key(row) -> str:
    base = row["algorithm"].replace("(approx.)", "").strip()
    if base == "MVDT-SI":
        return f"MVDT-SI λ={row['lambda']}"
    return base


def _order_key(label: str, paper_key: str, mode: str):
    rank = PAPER_ORDER.index(paper_key) if paper_key in PAPER_ORDER else len(PAPER_ORDER)
    return f"{rank:02d}|{paper_key}|{ {'faithful': 0, '': 1, 'improved': 2}.get(mode, 3)}|{label}"


# ----------------------------------------------------------------------------------------------
# formatting and atomic writing

def _num(x, fmt="{:.3g}") -> str:
    return "—" if x is None or pd.isna(x) else fmt.format(x)


def _provenance(df: pd.DataFrame) -> str:
    if df.empty:
        return "no records yet"
    dev = ", ".join(sorted(set(df["device"].dropna().astype(str)))) or "unknown"
    commits = ", ".join(sorted(set(df["git_commit"].dropna().astype(str)))) or "unknown"
    return f"device: {dev}; commit(s): {commits}"


# ----------------------------------------------------------------------------------------------
# Tables 1 and 2

def table_clean(df: pd.DataFrame, fov_deg: float) -> pd.DataFrame:
    """The ideal case (sigma = phi = 0, paper protocol) at ``fov_deg``: our rows and the paper's."""
    paper = PAPER_TABLES_1_2.get(fov_deg, {})
    sub = df if df.empty else df[(df["fov_deg"] == fov_deg) & (df["sigma"] == 0) & (df["phi"] == 0)
                                 & (df["protocol"] == "paper")
                                 & (df["options"] == "")]  # variants (algorithm.options): ablation.md
    rows = []
    for _, r in sub.iterrows():
        p = paper.get(r["paper_key"])
        rows.append({
            "algorithm": r["label"], "paper_row": r["paper_key"] if p else "", "mode": r["mode"],
            "lambda": r["lambda"], "catalog": r["catalog"], "scale_given": r["scale_given"],
            "experiment": r["experiment"], "n_maps": r["n_maps"], "n_points": r["n_points"],
            "star_accuracy_pct": 100 * r["star_accuracy"],
            "star_accuracy_lo_pct": 100 * r["star_accuracy_lo"],
            "star_accuracy_hi_pct": 100 * r["star_accuracy_hi"],
            "paper_star_accuracy_pct": p[0] if p else np.nan,
            "map_success_pct": 100 * r["map_success"] if pd.notna(r["map_success"]) else np.nan,
            "wrong_id_rate_pct": 100 * r["wrong_id_rate"] if pd.notna(r["wrong_id_rate"]) else np.nan,
            "storage_mb": r["db_bytes"] / MB if pd.notna(r["db_bytes"]) else np.nan,
            "paper_storage_mb": p[2] if p else np.nan, "device": r["device"], "git_commit": r["git_commit"],
            "_order": _order_key(r["label"], r["paper_key"], r["mode"]),
        })
    have = {row["paper_row"] for row in rows}
    for key, (acc, _t, mb) in paper.items():  # the paper's rows we have not measured (yet)
        if key not in have:
            rows.append({"algorithm": f"{key} (paper only)", "paper_row": key, "paper_star_accuracy_pct": acc,
                         "paper_storage_mb": mb, "_order": _order_key(key, key, "zz")})
    out = pd.DataFrame(rows)
    if out.empty:
        return out
    out = out.sort_values("_order", kind="stable").drop(columns="_order")
    out.insert(0, "fov_deg", fov_deg)
    return out.reset_index(drop=True)


def _bold(text: str, on: bool) -> str:
    return f"**{text}**" if on else text


def _best(values) -> list[bool]:
    """For each of ``values`` (NaN = no number), whether it is the highest to two decimals; all False
    when fewer than two numbers are given (nothing to compare with)."""
    shown = [None if v is None or pd.isna(v) else float(f"{float(v):.2f}") for v in values]
    have = [v for v in shown if v is not None]
    if len(have) < 2:
        return [False] * len(shown)
    top = max(have)
    return [v is not None and v == top for v in shown]


def _acc_cell(r, bold: bool = False) -> str:
    acc = _bold(f"{r['star_accuracy_pct']:.2f}", bold)
    return f"{acc} [{r['star_accuracy_lo_pct']:.2f}, {r['star_accuracy_hi_pct']:.2f}]"


def _markdown_clean(t: pd.DataFrame, fov_deg: float, number: int, prov: str) -> str:
    head = (f"# Table {number}: ideal case (σ = φ = 0), FOV {fov_deg:g}° × {fov_deg:g}°\n\n"
            f"Ours: paper protocol (docs/ALGORITHM.md §5), one record per row; the paper's rows and our "
            f"faithful and improved rows (configuration variants are in `ablation.md`); accuracy = star "
            f"accuracy with its Wilson 95 % interval; storage = bytes that matching needs, MB = 10⁶ B. "
            f"Paper: {PAPER_REF}, Table {number}. {BOLD_NOTE} {TIMING_NOTE} {prov}.\n\n")
    header = ["algorithm", "maps", "accuracy % (ours)", "accuracy % (paper)", "storage MB (ours)",
              "storage MB (paper)", "map success %", "wrong-ID %"]
    rows = []
    for _, r in t.iterrows():
        ours = pd.notna(r.get("star_accuracy_pct"))
        b_ours, b_paper = _best([r.get("star_accuracy_pct"), r.get("paper_star_accuracy_pct")])
        rows.append([
            r["algorithm"], _num(r.get("n_maps"), "{:.0f}"),
            _acc_cell(r, b_ours) if ours else "—",
            _bold(_num(r.get("paper_star_accuracy_pct"), "{:.2f}"), b_paper),
            _num(r.get("storage_mb"), "{:.3f}"),
            _num(r.get("paper_storage_mb"), "{:.2f}"), _num(r.get("map_success_pct"), "{:.1f}"),
            _num(r.get("wrong_id_rate_pct"), "{:.3f}"),
        ])
    return head + markdown_table(header, rows)


# ----------------------------------------------------------------------------------------------
# Table 3

def table3(df: pd.DataFrame) -> pd.DataFrame:
    """sigma x phi in {0,1,2}^2 at 12 and 16 deg (paper protocol), for every group with a cell that has
    both false and missing stars (groups with only Fig. 9 axis cells are left to Fig. 9)."""
    if df.empty:
        return pd.DataFrame(columns=TABLE3_COLUMNS)
    sub = df[df["fov_deg"].isin(list(PAPER_TABLE3)) & (df["protocol"] == "paper") & (df["sigma"] <= 2)
             & (df["phi"] <= 2)]
    sub = sub[sub["options"] == ""]  # configuration variants (algorithm.options) go to ablation.md
    noisy = sub[(sub["sigma"] > 0) & (sub["phi"] > 0)]["label"].unique()  # off the Fig. 9 axes
    sub = sub[sub["label"].isin(noisy)]
    rows = []
    for _, r in sub.iterrows():
        lam_n = r["paper_key"] == "MVDT-SI λ=N"
        paper = PAPER_TABLE3[r["fov_deg"]][r["sigma"]][r["phi"]] if lam_n else np.nan
        rows.append({
            "algorithm": r["label"], "mode": r["mode"], "lambda": r["lambda"], "fov_deg": r["fov_deg"],
            "sigma": r["sigma"], "phi": r["phi"], "n_maps": r["n_maps"], "n_points": r["n_points"],
            "star_accuracy_pct": 100 * r["star_accuracy"],
            "star_accuracy_lo_pct": 100 * r["star_accuracy_lo"],
            "star_accuracy_hi_pct": 100 * r["star_accuracy_hi"], "paper_star_accuracy_pct": paper,
            "map_success_pct": 100 * r["map_success"], "wrong_id_rate_pct": 100 * r["wrong_id_rate"],
            "_order": _order_key(r["label"], r["paper_key"], r["mode"]),
        })
    out = pd.DataFrame(rows)
    if out.empty:
        return pd.DataFrame(columns=TABLE3_COLUMNS)
    out = out.sort_values(["_order", "fov_deg", "sigma", "phi"])
    return out.drop(columns="_order").reset_index(drop=True)


def _markdown_table3(t: pd.DataFrame, prov: str) -> str:
    text = (f"# Table 3: star accuracy % with σ false and φ missing stars\n\n"
            f"Ours: paper protocol, Wilson 95 % interval in brackets; the paper's value (MVDT-SI λ=N, "
            f"{PAPER_REF}, Table 3) in parentheses. {BOLD_NOTE} {TIMING_NOTE} {prov}.\n")
    if t.empty:
        return text + "\nNo records with false or missing stars yet.\n"
    for label in dict.fromkeys(t["algorithm"]):
        g = t[t["algorithm"] == label]
        text += f"\n## {label}\n"
        for fov in sorted(g["fov_deg"].unique()):
            f = g[g["fov_deg"] == fov]
            n = ", ".join(str(int(v)) for v in sorted(f["n_maps"].unique()))
            text += f"\n**FOV {fov:g}° × {fov:g}°** ({n} maps per cell)\n\n"
            rows = []
            for sigma in range(3):
                cells = []
                for phi in range(3):
                    c = f[(f["sigma"] == sigma) & (f["phi"] == phi)]
                    if c.empty:
                        cells.append("—")
                        continue
                    c = c.iloc[0]
                    b_ours, b_paper = _best([c["star_accuracy_pct"], c["paper_star_accuracy_pct"]])
                    cell = _acc_cell(c, b_ours)
                    if pd.notna(c["paper_star_accuracy_pct"]):
                        cell += f" ({_bold(_num(c['paper_star_accuracy_pct'], '{:.2f}'), b_paper)})"
                    cells.append(cell)
                rows.append([f"σ={sigma}"] + cells)
            text += markdown_table(["", "φ=0", "φ=1", "φ=2"], rows)
    return text


# ----------------------------------------------------------------------------------------------
# Fig. 9

def fig9_data(df: pd.DataFrame, fov_deg: float) -> pd.DataFrame:
    """Tidy curve data: one row per (group, axis, x) with x = sigma (phi = 0) or phi (sigma = 0) in 0..5;
    only curves with at least two points, and no configuration variants (those are in ablation.md)."""
    if df.empty:
        return pd.DataFrame()
    sub = df[(df["fov_deg"] == fov_deg) & (df["protocol"] == "paper") & (df["options"] == "")]
    rows = []
    for axis, xcol, other in (("false_stars", "sigma", "phi"), ("missing_stars", "phi", "sigma")):
        a = sub[(sub[other] == 0) & (sub[xcol] <= FIG9_MAX)]
        for label, g in a.groupby("label", sort=False):
            if g[xcol].nunique() < 2:
                continue
            for _, r in g.sort_values(xcol).iterrows():
                rows.append({"fov_deg": fov_deg, "axis": axis, "x": int(r[xcol]), "algorithm": label,
                             "paper_key": r["paper_key"], "mode": r["mode"], "lambda": r["lambda"],
                             "n_maps": r["n_maps"], "star_accuracy_pct": 100 * r["star_accuracy"],
                             "star_accuracy_lo_pct": 100 * r["star_accuracy_lo"],
                             "star_accuracy_hi_pct": 100 * r["star_accuracy_hi"],
                             "paper_star_accuracy_pct": _paper_point(r["paper_key"], fov_deg, axis,
                                                                     int(r[xcol])),
                             "_order": _order_key(label, r["paper_key"], r["mode"])})
    out = pd.DataFrame(rows)
    if out.empty:
        return out
    out = out.sort_values(["axis", "_order", "x"])
    return out.drop(columns="_order").reset_index(drop=True)


def _paper_point(paper_key: str, fov_deg: float, axis: str, x: int) -> float:
    """The paper's number at a Fig. 9 point where its tables give one (Table 3 for λ=N; Tables 1-2 at 0)."""
    if paper_key == "MVDT-SI λ=N" and fov_deg in PAPER_TABLE3 and x <= 2:
        t = PAPER_TABLE3[fov_deg]
        return t[x][0] if axis == "false_stars" else t[0][x]
    if x == 0 and paper_key in PAPER_TABLES_1_2.get(fov_deg, {}):
        return PAPER_TABLES_1_2[fov_deg][paper_key][0]
    return np.nan


def _markdown_fig9(d: pd.DataFrame, fov_deg: float, prov: str) -> str:
    text = (f"# Fig. 9 data: star accuracy % at FOV {fov_deg:g}° × {fov_deg:g}°\n\n"
            f"Paper protocol; (a) σ false stars with φ = 0, (b) φ missing stars with σ = 0. "
            f"The paper's Fig. 9 gives no numbers; its Tables 1–3 give the values in parentheses. {prov}.\n")
    for axis, title in (("false_stars", "(a) false stars σ"), ("missing_stars", "(b) missing stars φ")):
        a = d[d["axis"] == axis]
        if a.empty:
            continue
        text += f"\n## {title}\n\n"
        rows = []
        for label in dict.fromkeys(a["algorithm"]):
            g = a[a["algorithm"] == label].set_index("x")
            cells = []
            for x in range(FIG9_MAX + 1):
                if x not in g.index:
                    cells.append("—")
                    continue
                c = g.loc[x]
                cell = f"{c['star_accuracy_pct']:.2f}"
                if pd.notna(c["paper_star_accuracy_pct"]):
                    cell += f" ({c['paper_star_accuracy_pct']:.2f})"
                cells.append(cell)
            rows.append([label] + cells)
        text += markdown_table(["algorithm"] + [str(x) for x in range(FIG9_MAX + 1)], rows)
    return text


def plot_fig9(d: pd.DataFrame, fov_deg: float, path: Path) -> Path:
    """Fig. 9-style PNG: (a) false stars, (b) missing stars; top row the whole range, bottom row zoomed on
    the points at or above 95 %. Series are offset sideways a little so that equal values stay visible,
    and a curve breaks where it has no point at an x that another curve has."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(12, 9), sharex=True, gridspec_kw={"height_ratios": [1, 1.2]})
    labels = list(dict.fromkeys(d["algorithm"]))
    colours = {lab: plt.cm.tab10(i % 10) for i, lab in enumerate(labels)}
    markers = {lab: "osv^DP*Xph<>"[i % 12] for i, lab in enumerate(labels)}
    offset = dict(zip(labels, dodge(len(labels)), strict=True))
    keys = d.drop_duplicates("algorithm").set_index("algorithm")["paper_key"]
    paper_owner = {k: next(lab for lab in labels if keys[lab] == k) for k in dict.fromkeys(keys)}
    cols = ["star_accuracy_pct", "star_accuracy_lo_pct", "star_accuracy_hi_pct", "paper_star_accuracy_pct"]
    lo_full = full_floor(list(d["star_accuracy_lo_pct"]) + list(d["paper_star_accuracy_pct"]))
    n = ", ".join(str(int(v)) for v in sorted(d["n_maps"].unique()))
    for col, (axis, xlabel) in enumerate((("false_stars", "false stars σ (φ = 0)"),
                                          ("missing_stars", "missing stars φ (σ = 0)"))):
        a = d[d["axis"] == axis]
        zlo = zoom_floor(list(a["star_accuracy_pct"]) + list(a["paper_star_accuracy_pct"]))
        xs = sorted(set(a["x"].astype(int)))
        for row in range(2):
            ax = axes[row, col]
            for lab in labels:
                g = a[a["algorithm"] == lab]
                if g.empty:
                    continue
                g = gapped(g, "x", cols, xs)
                x = g.index.to_numpy() + offset[lab]
                c = colours[lab]
                ax.fill_between(x, g["star_accuracy_lo_pct"], g["star_accuracy_hi_pct"], color=c, alpha=0.15,
                                linewidth=0)
                ax.plot(x, g["star_accuracy_pct"], "-", marker=markers[lab], color=c, label=lab, markersize=5,
                        linewidth=1.3)
                if paper_owner[keys[lab]] == lab:  # the paper's value once per paper row (λ=N: faithful's)
                    ax.plot(x, g["paper_star_accuracy_pct"], "D", mfc="none", color=c, markersize=8, mew=1.3)
            ax.set_xticks(range(FIG9_MAX + 1))
            ax.set_xlim(-0.5, FIG9_MAX + 0.5)
            ax.grid(alpha=0.3)
            if row == 0:
                ax.set_ylim(lo_full, 101)
                ax.set_title(f"({'ab'[col]}) {xlabel.split(' (')[0]}")
                ax.axhspan(zlo, 101, color="0.85", alpha=0.5, zorder=0, linewidth=0)
            else:
                ax.set_ylim(zlo, 100 + 0.04 * (100 - zlo))
                ax.set_xlabel(xlabel)
                ax.set_title(f"zoom: {zlo:g}–100 % (shaded above)", fontsize=9)
            if col == 0:
                ax.set_ylabel("star accuracy %" + (" (zoom)" if row == 1 else ""))
    handles, names = legend_entries(axes)
    handles.append(plt.Line2D([], [], marker="D", mfc="none", color="k", linestyle="none"))
    names.append(f"paper's value ({PAPER_REF}, Tables 1–3), in its row's colour")
    ncol = 3
    fig.legend(handles, names, loc="lower center", ncol=ncol, fontsize=9, frameon=False)
    half = max(abs(v) for v in offset.values()) if offset else 0.0
    fig.suptitle(f"Star accuracy vs false / missing stars, FOV {fov_deg:g}° × {fov_deg:g}°, paper protocol\n"
                 f"({n} maps per point; bands: Wilson 95 %; series offset sideways by up to ±{half:.2f} so "
                 f"that equal values stay visible; a line breaks where a point is missing)", fontsize=10)
    fig.tight_layout(rect=(0, 0.035 * math.ceil(len(names) / ncol) + 0.01, 1, 0.95))
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------------------------

# ----------------------------------------------------------------------------------------------
# Improved mode: faithful beside improved, the ablation, the sensor protocol

WRONG_BAR = 0.001  # the improved mode's bar: wrong-ID rate <= 0.1 %
ABLATION_SWITCHES = {  # algorithm.options key -> what turning it off means (see MVDTConfig)
    "reference": "centre-first references off (random)",
    "n_cand": "top-k candidates off (k = 1)",
    "one_to_one": "one-to-one labels off",
    "refine": "camera fit + relabel off",
    "reject": "rejection off",
    "skip": "one-missing-neighbour views off",
    "verify_top": "verify every hypothesis (not the 64 best)",
}


def _paper_bar(fov_deg: float, lam: str, sigma: int, phi: int) -> tuple[float, str]:
    """The paper's number a cell is held to, and where it comes from: Table 3 (lambda = N) for
    lambda = N; Tables 1-2 for lambda = 10 clean; Table 3's lambda = N value for lambda = 10 with
    false or missing stars (the paper gives no lambda = 10 grid, so the stricter number is used)."""
    if fov_deg not in PAPER_TABLE3 or sigma > 2 or phi > 2:
        return np.nan, ""
    if lam == "10" and sigma == 0 and phi == 0:
        return PAPER_TABLES_1_2[fov_deg]["MVDT-SI λ=10"][0], "Table 1/2 λ=10"
    src = "Table 3" if lam == "N" else "Table 3 (λ=N)"
    return PAPER_TABLE3[fov_deg][sigma][phi], src


def table_improved(df: pd.DataFrame) -> pd.DataFrame:
    """Paper protocol, MVDT-SI without options: faithful and improved side by side per cell."""
    cols = ["fov_deg", "lambda", "sigma", "phi", "paper_pct", "paper_source", "faithful_pct",
            "faithful_n_maps", "improved_pct", "improved_lo_pct", "improved_hi_pct", "improved_n_maps",
            "improved_success_pct", "improved_wrong_pct", "improved_wrong_hi_pct", "meets_bar"]
    if df.empty:
        return pd.DataFrame(columns=cols)
    sub = df[(df["protocol"] == "paper") & (df["algorithm"] == "MVDT-SI") & (df["options"] == "")
             & (df["catalog"] == "contest2019")]
    imp = sub[sub["mode"] == "improved"]
    fai = sub[sub["mode"] == "faithful"].set_index(["fov_deg", "lambda", "sigma", "phi"])
    rows = []
    for _, r in imp.iterrows():
        paper, src = _paper_bar(r["fov_deg"], r["lambda"], r["sigma"], r["phi"])
        k = (r["fov_deg"], r["lambda"], r["sigma"], r["phi"])
        f = fai.loc[k] if k in fai.index else None
        acc = 100 * r["star_accuracy"]
        rows.append({
            "fov_deg": r["fov_deg"], "lambda": r["lambda"], "sigma": r["sigma"], "phi": r["phi"],
            "paper_pct": paper, "paper_source": src,
            "faithful_pct": 100 * f["star_accuracy"] if f is not None else np.nan,
            "faithful_n_maps": f["n_maps"] if f is not None else np.nan,
            "improved_pct": acc, "improved_lo_pct": 100 * r["star_accuracy_lo"],
            "improved_hi_pct": 100 * r["star_accuracy_hi"], "improved_n_maps": r["n_maps"],
            "improved_success_pct": 100 * r["map_success"], "improved_wrong_pct": 100 * r["wrong_id_rate"],
            "improved_wrong_hi_pct": 100 * r["wrong_id_rate_hi"],
            "meets_bar": bool(pd.notna(paper) and acc >= paper and r["wrong_id_rate"] <= WRONG_BAR),
        })
    out = pd.DataFrame(rows, columns=cols)
    if out.empty:
        return out
    out["_lam"] = out["lambda"].map(lambda v: 0 if v == "N" else 1)
    return out.sort_values(["fov_deg", "_lam", "sigma", "phi"]).drop(columns="_lam").reset_index(drop=True)


def _markdown_improved(t: pd.DataFrame, prov: str) -> str:
    text = ("# Faithful and improved MVDT-SI, σ false and φ missing stars\n\n"
            "Paper protocol, contest catalog, star accuracy % (improved: Wilson 95 % interval in brackets), "
            "map success % (every true star labelled correctly, no false star labelled) and wrong-ID rate % "
            "(labelled points whose label is wrong) of the improved mode. The bar it is held to: improved ≥ "
            f"the paper's number with wrong-ID ≤ {100 * WRONG_BAR:g} %. The paper's number: Table 3 for λ=N; "
            "for λ=10 its Tables 1/2 clean value, and, where it gives none (false or missing stars), Table "
            "3's λ=N value. Bold: the highest of the paper's, the faithful and the improved star accuracy in "
            "a row (all that are equal to two decimals); a cell that misses the bar says **no**. "
            f"{TIMING_NOTE} {prov}.\n")
    if t.empty:
        return text + "\nNo improved-mode records yet.\n"
    header = ["σ", "φ", "paper", "faithful", "improved", "Δ vs paper", "map success", "wrong-ID", "bar"]
    for (fov, lam), g in t.groupby(["fov_deg", "lambda"], sort=False):
        n = ", ".join(str(int(v)) for v in sorted(g["improved_n_maps"].unique()))
        text += f"\n## FOV {fov:g}°, λ={lam} ({n} maps per cell)\n\n"
        rows = []
        for _, r in g.iterrows():
            b_paper, b_faith, b_imp = _best([r["paper_pct"], r["faithful_pct"], r["improved_pct"]])
            acc = (f"{_bold(_num(r['improved_pct'], '{:.2f}'), b_imp)} "
                   f"[{r['improved_lo_pct']:.2f}, {r['improved_hi_pct']:.2f}]")
            rows.append([r["sigma"], r["phi"], _bold(_num(r["paper_pct"], "{:.2f}"), b_paper),
                         _bold(_num(r["faithful_pct"], "{:.2f}"), b_faith), acc,
                         _num(r["improved_pct"] - r["paper_pct"], "{:+.2f}"),
                         f"{r['improved_success_pct']:.1f}", f"{r['improved_wrong_pct']:.3f}",
                         "yes" if r["meets_bar"] else "**no**"])
        text += markdown_table(header, rows)
    met = int(t["meets_bar"].sum())
    text += f"\n{met} of {len(t)} cells meet the bar.\n"
    return text


def _ablation_variant(options: str) -> str | None:
    """The ablation name of an options string, or None when it is not a single switch turned off."""
    if options == "":
        return "improved (all switches on)"
    try:
        opts = json.loads(options)
    except (TypeError, ValueError):
        return None
    if len(opts) != 1:
        return f"options {options}"
    (k, v), = opts.items()
    off = {"reference": "random", "n_cand": 1, "one_to_one": False, "refine": False, "reject": False,
           "skip": False, "verify_top": 0}
    if k in off and v == off[k]:
        return ABLATION_SWITCHES[k]
    return f"options {options}"


def table_ablation(df: pd.DataFrame) -> pd.DataFrame:
    """Improved mode with one switch off (``algorithm.options``) beside the full improved mode, on the
    cells where a switch-off record exists (paper protocol)."""
    cols = ["variant", "options", "fov_deg", "lambda", "sigma", "phi", "n_maps", "star_accuracy_pct",
            "map_success_pct", "wrong_id_rate_pct"]
    if df.empty:
        return pd.DataFrame(columns=cols)
    sub = df[(df["protocol"] == "paper") & (df["algorithm"] == "MVDT-SI") & (df["mode"] == "improved")]
    varied = sub[sub["options"] != ""]
    if varied.empty:
        return pd.DataFrame(columns=cols)
    cells = set(zip(varied["fov_deg"], varied["lambda"], varied["sigma"], varied["phi"], strict=True))
    sub = sub[[c in cells for c in zip(sub["fov_deg"], sub["lambda"], sub["sigma"], sub["phi"], strict=True)]]
    rows = []
    for _, r in sub.iterrows():
        name = _ablation_variant(r["options"])
        rows.append({"variant": name, "options": r["options"], "fov_deg": r["fov_deg"], "lambda": r["lambda"],
                     "sigma": r["sigma"], "phi": r["phi"], "n_maps": r["n_maps"],
                     "star_accuracy_pct": 100 * r["star_accuracy"], "map_success_pct": 100 * r["map_success"],
                     "wrong_id_rate_pct": 100 * r["wrong_id_rate"], "_o": (r["options"] != "", r["options"])})
    out = pd.DataFrame(rows)
    out["_lam"] = out["lambda"].map(lambda v: 0 if v == "N" else 1)
    out = out.sort_values(["fov_deg", "_lam", "_o", "sigma", "phi"])
    return out.drop(columns=["_lam", "_o"]).reset_index(drop=True)[cols]


def _markdown_ablation(t: pd.DataFrame, prov: str) -> str:
    text = ("# Improved MVDT-SI: ablation (each switch off in turn)\n\n"
            "Paper protocol, contest catalog; per cell: star accuracy % / map success % / wrong-ID rate %. "
            "Each row turns one switch of the improved mode off (`+algorithm.options.<key>=<value>`); the "
            f"first row has every switch on. {TIMING_NOTE} {prov}.\n")
    if t.empty:
        return text + "\nNo ablation records yet.\n"
    for (fov, lam), g in t.groupby(["fov_deg", "lambda"], sort=False):
        cells = sorted(set(zip(g["sigma"], g["phi"], strict=True)))
        n = ", ".join(str(int(v)) for v in sorted(g["n_maps"].unique()))
        text += f"\n## FOV {fov:g}°, λ={lam} ({n} maps per cell)\n\n"
        header = ["variant"] + [f"σ={s}, φ={p}" for s, p in cells]
        rows = []
        for variant, v in g.groupby("variant", sort=False):
            row = [variant]
            for s, p in cells:
                c = v[(v["sigma"] == s) & (v["phi"] == p)]
                row.append("—" if c.empty else
                           f"{c.iloc[0]['star_accuracy_pct']:.2f} / {c.iloc[0]['map_success_pct']:.1f} / "
                           f"{c.iloc[0]['wrong_id_rate_pct']:.3f}")
            rows.append(row)
        text += markdown_table(header, rows)
    return text


def table_sensor(df: pd.DataFrame) -> pd.DataFrame:
    """Every sensor-protocol record: map success and wrong-ID rate first."""
    cols = ["algorithm", "fov_deg", "sigma", "phi", "n_maps", "map_success_pct", "map_success_lo_pct",
            "map_success_hi_pct", "wrong_id_rate_pct", "wrong_id_rate_hi_pct", "star_accuracy_pct"]
    if df.empty:
        return pd.DataFrame(columns=cols)
    sub = df[df["protocol"] == "sensor"]
    rows = [{"algorithm": r["label"], "fov_deg": r["fov_deg"], "sigma": r["sigma"], "phi": r["phi"],
             "n_maps": r["n_maps"], "map_success_pct": 100 * r["map_success"],
             "map_success_lo_pct": 100 * r["map_success_lo"],
             "map_success_hi_pct": 100 * r["map_success_hi"], "wrong_id_rate_pct": 100 * r["wrong_id_rate"],
             "wrong_id_rate_hi_pct": 100 * r["wrong_id_rate_hi"],
             "star_accuracy_pct": 100 * r["star_accuracy"],
             "_order": _order_key(r["label"], r["paper_key"], r["mode"])} for _, r in sub.iterrows()]
    out = pd.DataFrame(rows)
    if out.empty:
        return pd.DataFrame(columns=cols)
    out = out.sort_values(["_order", "fov_deg", "sigma", "phi"])
    return out.drop(columns="_order").reset_index(drop=True)


def _markdown_sensor(t: pd.DataFrame, prov: str) -> str:
    text = ("# Sensor protocol: map success and wrong-ID rate\n\n"
            "Sensor protocol (docs/ALGORITHM.md §5): random boresight and roll, square FOV on a 1024 × 1024 "
            "px grid, 0.5 px centroid noise, stars closer than 2 px merged, σ false stars, φ missing stars; "
            "the optical centre (frame centre) is given, the focal length is not. Map success % with its "
            "Wilson 95 % interval; wrong-ID rate % (upper bound of its interval in brackets); star accuracy "
            "%. The bar, a standard lost-in-space identifier's: LOST's pyramid identifies 98.5–100 % of such "
            "maps with no wrong answers. Nothing is "
            f"bold: the paper gives no sensor-protocol numbers. {TIMING_NOTE} {prov}.\n")
    if t.empty:
        return text + "\nNo sensor-protocol records yet.\n"
    header = ["σ", "φ", "maps", "map success %", "wrong-ID %", "star accuracy %"]
    for (alg, fov), g in t.groupby(["algorithm", "fov_deg"], sort=False):
        text += f"\n## {alg}, FOV {fov:g}°\n\n"
        rows = []
        for _, r in g.iterrows():
            lo, hi = r["map_success_lo_pct"], r["map_success_hi_pct"]
            ok = f"{r['map_success_pct']:.2f} [{lo:.2f}, {hi:.2f}]"
            rows.append([r["sigma"], r["phi"], int(r["n_maps"]), ok,
                         f"{r['wrong_id_rate_pct']:.3f} [≤ {r['wrong_id_rate_hi_pct']:.3f}]",
                         f"{r['star_accuracy_pct']:.2f}"])
        text += markdown_table(header, rows)
    return text


def build_report(results_dir="results") -> list[Path]:
    """Write every table and figure from the records under ``<results_dir>/records``; the paths written."""
    results_dir = Path(results_dir)
    tables, figures = results_dir / "tables", results_dir / "figures"
    df = load_frame(results_dir)
    written = []
    for number, fov in ((1, 12.0), (2, 16.0)):
        sub = df[df["fov_deg"] == fov] if not df.empty else df
        t = table_clean(df, fov)
        stem = tables / f"table{number}_fov{fov:g}"
        written.append(_write_csv(stem.with_suffix(".csv"), t))
        md = _markdown_clean(t, fov, number, _provenance(sub))
        written.append(_write_text(stem.with_suffix(".md"), md))
    t3 = table3(df)
    sub = df[df["fov_deg"].isin(list(PAPER_TABLE3))] if not df.empty else df
    written.append(_write_csv(tables / "table3_sigma_phi.csv", t3))
    written.append(_write_text(tables / "table3_sigma_phi.md", _markdown_table3(t3, _provenance(sub))))
    prov = _provenance(df)
    for stem, table, md in (("improved_sigma_phi", table_improved, _markdown_improved),
                            ("ablation", table_ablation, _markdown_ablation),
                            ("sensor", table_sensor, _markdown_sensor)):
        t = table(df)
        written.append(_write_csv(tables / f"{stem}.csv", t))
        written.append(_write_text(tables / f"{stem}.md", md(t, prov)))
    for fov in sorted(df["fov_deg"].unique()) if not df.empty else []:
        d = fig9_data(df, float(fov))
        if d.empty:
            continue
        stem = f"fig9_fov{fov:g}"
        written.append(_write_csv(tables / f"{stem}.csv", d))
        written.append(_write_text(tables / f"{stem}.md",
                                   _markdown_fig9(d, float(fov), _provenance(df[df["fov_deg"] == fov]))))
        written.append(plot_fig9(d, float(fov), figures / f"{stem}.png"))
    if (results_dir / "records" / "compare").exists():  # the comparison's tables and figure
        written += compare_tables.write_outputs(results_dir)
    return written


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python experiments/report.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--results-dir", default=str(ROOT / "results"),
                   help="folder holding records/ (read) and tables/, figures/ (written); "
                        "default: %(default)s")
    args = p.parse_args(argv)
    for path in build_report(args.results_dir):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
