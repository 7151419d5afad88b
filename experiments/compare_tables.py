"""The comparison's outputs, from its records only (``experiments/compare.py`` writes the records;
``experiments/report.py`` and ``compare.py`` call :func:`write_outputs`).

``tables/compare_fov<F>.md``, ``tables/compare.csv`` and ``figures/compare_false_missing.png`` cover the
paper and sensor protocols. Camera-protocol records are (depth, limit) cells and go to
``experiments/camera_report.py``.
"""

from __future__ import annotations

import math
from pathlib import Path

from experiments import records
from experiments.tables import markdown_table, write_csv, write_text

EXPERIMENT = "compare"
TABLE_PROTOCOLS = ("paper", "sensor")  # the (sigma, phi) protocols these tables show


def finished(rec) -> bool:
    """Whether ``rec`` is a finished comparison record."""
    return (
        isinstance(rec, dict) and rec.get("experiment") == EXPERIMENT and rec.get("star_accuracy") is not None
    )



def row_label(r) -> str:
    name = r["algorithm"]
    if name == "MVDT-SI":
        name += f" {r['mode']} λ=N"
    if isinstance(r.get("peer_order"), str):
        name += " (random order)" if r["peer_order"] == "random" else " (brightest first)"
    if r.get("scale_given") is True:
        name += " †"
    return name


ROW_ORDER = ("MVDT-SI faithful", "MVDT-SI improved", "GMV", "Pyramid", "STOD", "SISS", "tetra3rs", "cedar")


def _order(label: str) -> tuple:
    for i, p in enumerate(ROW_ORDER):
        if label.startswith(p):
            return (i, label)
    return (len(ROW_ORDER), label)


def load_compare(results_dir):
    import pandas as pd

    recs = [
        r
        for r in records.load_records(Path(results_dir) / "records" / EXPERIMENT)
        if finished(r) and r.get("protocol") in TABLE_PROTOCOLS
    ]
    if not recs:
        return pd.DataFrame()
    df = pd.DataFrame.from_records(recs)
    df["label"] = [row_label(r) for r in recs]
    df = df.sort_values(["n_maps", "timestamp"]).drop_duplicates(
        subset=["label", "protocol", "catalog", "fov_deg", "sigma", "phi"], keep="last"
    )
    return df.reset_index(drop=True)


def _pct(x, d=2):
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.{d}f}"


def _interval(r, key, d=2):
    return f"{_pct(r[key], d)} [{_pct(r[key + '_lo'], d)}, {_pct(r[key + '_hi'], d)}]"


def _t(x):
    import pandas as pd

    return "—" if x is None or pd.isna(x) else f"{1e3 * x:.3g}"


def markdown_fov(df, fov: float) -> str:
    sub = df[df["fov_deg"] == fov]
    dev = ", ".join(sorted(set(sub["device"].dropna().astype(str))))
    commits = ", ".join(sorted(set(sub["git_commit"].dropna().astype(str))))
    text = (
        f"# Comparison at FOV {fov:g}° × {fov:g}°\n\n"
        "Every algorithm of a protocol and cell sees the same simulated maps (`experiments/compare.py`). "
        "† = given the true plate scale (paper protocol: each map's scale; sensor: the focal length); "
        "MVDT-SI is not, and the peers get the FOV only. Rates in %, Wilson 95 % interval in brackets "
        "(points counted as independent). Time: batched wall time per map after compilation; latency: median "
        "single-map call (peers: the solver's own solve time); ms. Storage: bytes that matching needs "
        f"(peers: their database file), MB = 10⁶ B. Device: {dev}; commit(s): {commits}.\n"
    )
    for protocol in TABLE_PROTOCOLS:
        p = sub[sub["protocol"] == protocol]
        if p.empty:
            continue
        text += f"\n## {protocol} protocol\n\n### Clean maps (σ = φ = 0)\n\n"
        clean = p[(p["sigma"] == 0) & (p["phi"] == 0)]
        rows = []
        for _, r in sorted(clean.iterrows(), key=lambda kv: _order(kv[1]["label"])):
            rows.append(
                [
                    r["label"],
                    int(r["n_maps"]),
                    _interval(r, "star_accuracy"),
                    _interval(r, "map_success", 1),
                    _interval(r, "wrong_id_rate", 3),
                    _t(r["time_per_map_s"]),
                    _t(r.get("latency_s")),
                    f"{r['db_bytes'] / 1e6:.3f}",
                ]
            )
        text += markdown_table(
            [
                "algorithm",
                "maps",
                "star accuracy %",
                "map success %",
                "wrong-ID %",
                "time/map ms",
                "latency ms",
                "storage MB",
            ],
            rows,
        )
        cells = sorted(
            {(int(a), int(b)) for a, b in zip(p["sigma"], p["phi"], strict=True)},
            key=lambda c: (c[1] > 0 and c[0] == 0, c[0] + c[1], c),
        )
        text += (
            "\n### Star accuracy % against false (σ) and missing (φ) stars\n\n"
            "(map success % / wrong-ID % in the second table)\n\n"
        )
        header = ["algorithm", "maps"] + [f"σ={a} φ={b}" for a, b in cells]
        rows, rows2 = [], []
        for label in sorted(p["label"].unique(), key=_order):
            g = p[p["label"] == label]
            by = {(int(r["sigma"]), int(r["phi"])): r for _, r in g.iterrows()}
            nm = ", ".join(str(int(v)) for v in sorted(g["n_maps"].unique()))
            rows.append([label, nm] + [_pct(by[c]["star_accuracy"]) if c in by else "—" for c in cells])
            rows2.append(
                [label, nm]
                + [
                    f"{_pct(by[c]['map_success'], 1)} / {_pct(by[c]['wrong_id_rate'], 3)}" if c in by else "—"
                    for c in cells
                ]
            )
        text += markdown_table(header, rows) + "\n" + markdown_table(header, rows2)
    return text


def plot(df, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fovs = sorted(df["fov_deg"].unique())
    prots = [p for p in TABLE_PROTOCOLS if p in set(df["protocol"])]
    fig, axes = plt.subplots(
        len(prots), 2 * len(fovs), figsize=(4.2 * 2 * len(fovs), 3.6 * len(prots)), squeeze=False, sharey=True
    )
    labels = sorted(df["label"].unique(), key=_order)
    colours = {lab: plt.cm.tab10(i % 10) for i, lab in enumerate(labels)}
    for i, protocol in enumerate(prots):
        for j, fov in enumerate(fovs):
            for k, (xcol, other, name) in enumerate(
                (("sigma", "phi", "false stars σ (φ = 0)"), ("phi", "sigma", "missing stars φ (σ = 0)"))
            ):
                ax = axes[i, 2 * j + k]
                sub = df[(df["protocol"] == protocol) & (df["fov_deg"] == fov) & (df[other] == 0)]
                for lab in labels:
                    g = sub[sub["label"] == lab].sort_values(xcol)
                    if len(g) < 2:
                        continue
                    c = colours[lab]
                    ax.fill_between(
                        g[xcol],
                        100 * g["star_accuracy_lo"],
                        100 * g["star_accuracy_hi"],
                        color=c,
                        alpha=0.2,
                        linewidth=0,
                    )
                    ax.plot(g[xcol], 100 * g["star_accuracy"], "o-", color=c, label=lab, markersize=3.5)
                ax.set_title(f"{protocol}, {fov:g}°: {name.split(' (')[0]}", fontsize=9)
                ax.set_xlabel(name, fontsize=8)
                ax.grid(alpha=0.3)
                ax.set_xticks(sorted(set(int(x) for x in sub[xcol])) or [0])
                ax.set_ylim(30, 101)
                if 2 * j + k == 0:
                    ax.set_ylabel("star accuracy %")
    handles, names = [], []
    for ax in axes.flat:
        for h, nm in zip(*ax.get_legend_handles_labels(), strict=True):
            if nm not in names:
                handles.append(h)
                names.append(nm)
    fig.legend(handles, names, loc="lower center", ncol=min(5, len(names)), fontsize=8, frameon=False)
    n = ", ".join(str(int(v)) for v in sorted(df["n_maps"].unique()))
    fig.suptitle(
        f"Star accuracy against false and missing stars, every algorithm\n({n} maps per point; "
        "bands: Wilson 95 %; † = given the true plate scale)",
        fontsize=10,
    )
    rows = math.ceil(len(names) / 5)
    fig.tight_layout(rect=(0, 0.03 + 0.035 * rows, 1, 0.93))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


CSV_COLUMNS = [
    "label",
    "algorithm",
    "mode",
    "peer_order",
    "scale_given",
    "protocol",
    "catalog",
    "fov_deg",
    "sigma",
    "phi",
    "n_maps",
    "n_points",
    "star_accuracy",
    "star_accuracy_lo",
    "star_accuracy_hi",
    "map_success",
    "map_success_lo",
    "map_success_hi",
    "wrong_id_rate",
    "wrong_id_rate_lo",
    "wrong_id_rate_hi",
    "n_identified",
    "time_per_map_s",
    "latency_s",
    "compile_s",
    "db_bytes",
    "device",
    "git_commit",
    "library_sha1",
    "timestamp",
]


def write_outputs(results_dir) -> list[Path]:
    """``tables/compare_fov<F>.md``, ``tables/compare.csv``, ``figures/compare_false_missing.png``."""
    results_dir = Path(results_dir)
    df = load_compare(results_dir)
    if df.empty:
        return []
    written = []
    tables = results_dir / "tables"
    for fov in sorted(df["fov_deg"].unique()):
        written.append(write_text(tables / f"compare_fov{fov:g}.md", markdown_fov(df, float(fov))))
    d = df.reindex(columns=CSV_COLUMNS).sort_values(["fov_deg", "protocol", "sigma", "phi", "label"])
    written.append(write_csv(tables / "compare.csv", d))
    written.append(plot(df, results_dir / "figures" / "compare_false_missing.png"))
    return written
