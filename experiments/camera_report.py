"""Tables and heat maps of the camera-protocol records: map success and wrong-ID rate over catalog depth x
detection limit, one per (camera, algorithm, mode), and the recommended catalog depth per camera.

    python experiments/camera_report.py             # from results/records/sweep (the sweep runs it too)

Writes ``tables/camera_depth.md`` / ``.csv`` and ``figures/camera_depth_<camera>.png``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from experiments import compare_tables, records
from experiments.tables import write_text

ROOT = Path(__file__).resolve().parents[1]

TARGET_SUCCESS = 0.99  # the recommended depth: the shallowest with at least this map success at the limit


def _presets() -> dict:
    """The camera presets' fields by name (package data ``mvdt_jax/data/camera/*.yaml``, the Hydra group
    ``camera``)."""
    from importlib import resources

    import yaml

    folder = resources.files("mvdt_jax.data").joinpath("camera")
    return {p.name[:-5]: yaml.safe_load(p.read_text()) or {}
            for p in sorted(folder.iterdir(), key=lambda p: p.name) if p.name.endswith(".yaml")}


def _preset_fovs() -> dict:
    return {name: float(preset.get("fov_deg", 0.0)) for name, preset in _presets().items()}


def camera_label(r: dict) -> str:
    """The row name of a camera record: the algorithm, MVDT-SI's mode, λ and options, a peer's order
    (``compare_tables.row_label``), † where the true plate scale was given."""
    if str(r.get("algorithm", "")).startswith("MVDT"):
        label = f"{r['algorithm']} {r.get('mode') or ''}".strip()
        if str(r.get("lambda", "N")) != "N":
            label += f" λ={r['lambda']}"
        opts = {k: v for k, v in (r.get("options") or {}).items() if k != "skip_ranks"}
        if opts.get("reference") == "brightest":
            label += " (brightest references)"
            opts.pop("reference")
        if opts:
            label += " " + ",".join(f"{k}={v}" for k, v in sorted(opts.items()))
        return label
    return compare_tables.row_label(r)


def camera_frame(results_dir) -> pd.DataFrame:
    """Every camera-protocol record: MVDT-SI from the sweep, the baselines and peers from the
    comparison (``experiments/compare.py protocols=[camera]``) on the same frames."""
    results_dir = Path(results_dir)
    rows = [r for r in records.load_records(results_dir / "records" / "sweep")
            if r.get("protocol") == "camera"]
    rows += [r for r in records.load_records(results_dir / "records" / "compare")
             if r.get("protocol") == "camera" and compare_tables.finished(r)
             and not str(r.get("algorithm", "")).startswith("MVDT")]
    preset_fov = _preset_fovs()
    if not rows:
        return pd.DataFrame()
    df = pd.DataFrame(rows)
    df["label"] = [camera_label(r) for r in rows]
    # a preset run with its FOV or distortion changed is a camera of its own
    k1 = df["camera"].map(lambda c: float(c.get("k1", 0.0)))
    df["camera_key"] = [n + ("" if f == preset_fov.get(n, f) else f"_fov{f:g}")
                        + ("" if k == 0 else f"_k1{k:g}")
                        for n, f, k in zip(df["camera_name"], df["fov_deg"], k1, strict=True)]
    return df


def frames_per_cell(sub: pd.DataFrame) -> str:
    """``"1000"``, or ``"50–200"`` where cells of one algorithm ran on different numbers of frames."""
    ns = sorted(int(v) for v in sub["n_maps"].unique())
    return str(ns[0]) if len(ns) == 1 else f"{ns[0]}–{ns[-1]}"


def _grid(sub: pd.DataFrame, col: str) -> pd.DataFrame:
    return sub.pivot_table(index="catalog_mag_limit", columns="detect_limit", values=col, aggfunc="first")


def recommended_depth(sub: pd.DataFrame, limit: float):
    """The shallowest catalog depth with map success >= TARGET_SUCCESS and no wrong id at ``limit``."""
    at = sub[(sub["detect_limit"] == limit) & (sub["map_success"] >= TARGET_SUCCESS)
             & (sub["wrong_id_rate"] == 0)]
    return None if at.empty else float(at["catalog_mag_limit"].min())


RECOMMENDED_LABEL = "MVDT-SI improved"  # the identifier the CLI runs (λ = N)


def preset_recommendations(df: pd.DataFrame) -> dict:
    """Per camera preset run as it is (its own FOV, no distortion): the catalog depth with the best
    improved-mode map success at the preset's own detection limit (ties: the shallower depth), with
    that cell's numbers. Presets without records at their limit are left out."""
    out = {}
    for name, preset in _presets().items():
        limit = float(preset.get("detect_mag50", float("nan")))
        sub = df[(df["camera_key"] == name) & (df["label"] == RECOMMENDED_LABEL)
                 & (df["detect_limit"] == limit)]
        if sub.empty:
            continue
        best = sub.sort_values(["map_success", "catalog_mag_limit"], ascending=[False, True]).iloc[0]
        out[name] = {
            "width_px": int(preset["width_px"]), "height_px": int(preset["height_px"]),
            "fov_deg": float(preset["fov_deg"]), "detect_limit": limit,
            "mag_limit": float(best["catalog_mag_limit"]),
            "map_success": round(float(best["map_success"]), 4),
            "map_success_lo": round(float(best["map_success_lo"]), 4),
            "wrong_id_rate": round(float(best["wrong_id_rate"]), 6), "n_maps": int(best["n_maps"]),
            "meets_target": bool(best["map_success"] >= TARGET_SUCCESS),
            "depths_tried": sorted(float(d) for d in sub["catalog_mag_limit"].unique()),
            "git_commit": str(best.get("git_commit")),
        }
    return out


def write_recommendations(df: pd.DataFrame, path: Path) -> Path | None:
    """``mvdt_jax/data/recommended_depth.json``: what ``mvdt_jax.depth.recommended_mag_limit`` (the CLI's
    ``--mag-limit auto``) reads for a frame of a preset camera's size and FOV."""
    import json

    recs = preset_recommendations(df)
    if not recs:
        return None
    doc = {"about": "Catalog depth per camera preset: the Hipparcos V limit with the best MVDT-SI improved "
                    "map success at the preset's own detection limit (camera protocol). Generated by "
                    "`python experiments/camera_report.py` from results/records/sweep; do not edit.",
           "target_map_success": TARGET_SUCCESS, "cameras": recs}
    write_text(path, json.dumps(doc, indent=1, sort_keys=True) + "\n")
    return path


def plot_camera(df: pd.DataFrame, camera: str, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = sorted(df["label"].unique(), key=compare_tables.row_order)
    # one row per algorithm: map success | wrong-ID rate
    fig, axes = plt.subplots(len(labels), 2, figsize=(9.6, 3.5 * len(labels)), squeeze=False)
    for j, lab in enumerate(labels):
        sub = df[df["label"] == lab]
        for i, (col, title, cmap, vmax) in enumerate((("map_success", "map success %", "viridis", 100.0),
                                                      ("wrong_id_rate", "wrong-ID rate %", "magma_r", None))):
            g = _grid(sub, col) * 100.0
            ax = axes[j, i]
            top = vmax or max(float(np.nanmax(g.values)), 0.1)
            im = ax.imshow(g.values, origin="lower", cmap=cmap, vmin=0.0, vmax=top, aspect="auto")
            ax.set_xticks(range(len(g.columns)), [f"{v:g}" for v in g.columns])
            ax.set_yticks(range(len(g.index)), [f"{v:g}" for v in g.index])
            for (yy, xx), v in np.ndenumerate(g.values):
                if np.isfinite(v):
                    dark = v < 60 if col == "map_success" else v > 0.6 * top  # where the colour map is dark
                    ax.text(xx, yy, f"{v:.1f}" if col == "map_success" else f"{v:.2f}", ha="center",
                            va="center", fontsize=7, color="w" if dark else "k")
            ax.set_xlabel("detection limit (50 %, V)")
            ax.set_ylabel("catalog depth (V)")
            fig.colorbar(im, ax=ax, shrink=0.8)
            ax.set_title(f"{lab}\n({frames_per_cell(sub)} frames per cell): {title}", fontsize=9)
    fig.suptitle(f"camera {camera}: camera protocol, catalog depth x detection limit\n"
                 "(† = given the true plate scale)", fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.5 / len(labels) / 3.3))  # room for the two-line title
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _why(sub: pd.DataFrame) -> list[str]:
    """Why frames fail, per limit at the depth with the best map success: frames not identified, guide
    stars left unlabelled in identified ones, wrong labels by kind."""
    out = ["Why frames fail, at each limit's best depth (per 1000 frames: not identified / guide stars "
           "unlabelled / wrong labels on guide stars, on stars the catalog lacks, on false detections, "
           "on merged blends):", ""]
    for limit, g in sub.groupby("detect_limit"):
        r = g.loc[g["map_success"].idxmax()]
        k = 1000.0 / float(r["n_maps"])
        out.append(f"- limit {limit:g}, V ≤ {r['catalog_mag_limit']:g} ({100 * r['map_success']:.1f} %): "
                   f"{k * r['n_frames_unidentified']:.0f} / {k * r['n_unlabelled_guide']:.0f} / "
                   f"{k * r['n_wrong_guide']:.0f}, {k * r['n_wrong_not_in_catalog']:.0f}, "
                   f"{k * r['n_wrong_false']:.0f}, {k * r['n_wrong_blend']:.0f}")
    return out + [""]


def build_camera_report(results_dir="results") -> list[Path]:
    results_dir = Path(results_dir)
    df = camera_frame(results_dir)
    if df.empty:
        return []
    (results_dir / "tables").mkdir(parents=True, exist_ok=True)
    (results_dir / "figures").mkdir(parents=True, exist_ok=True)
    written = []
    lines = ["# Camera protocol: map success over catalog depth x detection limit", "",
             "Regenerate: MVDT-SI `python experiments/sweep.py -m protocol=camera catalog=hipparcos "
             "grid=depth mode=faithful,improved [camera=...]` (mvdt_jax/data/camera/, conf/grid/depth.yaml); "
             "the baselines and peers on the same frames `python experiments/compare.py protocols=[camera] "
             "algorithms=[gmv,pyramid,tetra3rs]` and `... algorithms=[cedar] peer_orders=[brightest]` "
             "(† = given the true plate scale; the peers get the FOV and, brightest first, the frames' "
             "fluxes). Then `python experiments/camera_report.py`. Rows: the guide "
             "catalog (Hipparcos) to V <= depth; columns: the camera's 50 % detection magnitude. Cells: map "
             "success % / wrong-ID rate % (a frame is a success when every point is right: its catalog id, "
             "or -1 for a false detection and for a real star the catalog does not hold).", ""]
    keep = ["camera_key", "camera_name", "label", "catalog_mag_limit", "detect_limit", "n_maps",
            "map_success", "map_success_lo", "map_success_hi", "wrong_id_rate", "star_accuracy",
            "detections_per_frame",
            "n_guide", "n_not_in_catalog", "n_false", "n_wrong_guide", "n_wrong_not_in_catalog",
            "n_wrong_false", "git_commit"]
    order = ["camera_key", "label", "catalog_mag_limit", "detect_limit"]
    df[[c for c in keep if c in df]].sort_values(order).to_csv(results_dir / "tables" / "camera_depth.csv",
                                                                index=False)
    written.append(results_dir / "tables" / "camera_depth.csv")
    for camera, cdf in df.groupby("camera_key"):
        for lab in sorted(cdf["label"].unique(), key=compare_tables.row_order):
            sub = cdf[cdf["label"] == lab]
            ms, wr = _grid(sub, "map_success"), _grid(sub, "wrong_id_rate")
            lines += [f"## {camera}: {lab} ({frames_per_cell(sub)} frames per cell)", "",
                      "| depth \\ limit | " + " | ".join(f"{v:g}" for v in ms.columns) + " |",
                      "|---" * (len(ms.columns) + 1) + "|"]
            for d in ms.index:
                cells = [f"{100 * ms.loc[d, v]:.1f} / {100 * wr.loc[d, v]:.2f}" if np.isfinite(ms.loc[d, v])
                         else "–" for v in ms.columns]
                lines.append(f"| V ≤ {d:g} | " + " | ".join(cells) + " |")
            recs = {v: recommended_depth(sub, v) for v in ms.columns}
            best = ", ".join(f"{v:g} → {'none' if r is None else f'V ≤ {r:g}'}" for v, r in recs.items())
            lines += ["", f"Shallowest depth with map success ≥ 99 % and no wrong id, per limit: {best}", ""]
            if "n_frames_unidentified" in sub:
                lines += _why(sub)
        written.append(plot_camera(cdf, camera, results_dir / "figures" / f"camera_depth_{camera}.png"))
    recs = preset_recommendations(df)
    if recs:
        lines += ["## Recommended catalog depth per camera preset", "",
                  f"At each preset's own detection limit, the depth with the best {RECOMMENDED_LABEL} map "
                  f"success (written to `mvdt_jax/data/recommended_depth.json`, which the CLI's "
                  "`--mag-limit auto` uses for a frame of the preset's size and FOV):", "",
                  "| camera | limit | depths tried | recommended | map success % | wrong-ID % | ≥ 99 % |",
                  "|---|---|---|---|---|---|---|"]
        for name, r in recs.items():
            tried = ", ".join(f"{d:g}" for d in r["depths_tried"])
            lines.append(f"| {name} | {r['detect_limit']:g} | {tried} "
                         f"| V ≤ {r['mag_limit']:g} | {100 * r['map_success']:.1f} | "
                         f"{100 * r['wrong_id_rate']:.3f} | {'yes' if r['meets_target'] else 'no'} |")
        lines.append("")
        if results_dir.resolve() == (ROOT / "results").resolve():  # the committed results only
            out = write_recommendations(df, ROOT / "mvdt_jax" / "data" / "recommended_depth.json")
            if out:
                written.append(out)
    commits = sorted(df["git_commit"].dropna().unique())
    lines.append(f"Records from commit(s) {', '.join(commits)}.")
    path = results_dir / "tables" / "camera_depth.md"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    written.append(path)
    return written


if __name__ == "__main__":
    out = build_camera_report(ROOT / "results")
    print("\n".join(f"wrote {p}" for p in out) or "no camera-protocol records")
