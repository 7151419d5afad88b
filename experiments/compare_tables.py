"""The comparison's outputs, from its records only (``experiments/compare.py`` writes the records;
``experiments/report.py`` and ``compare.py`` call :func:`write_outputs`).

``tables/compare_fov<F>.md``, ``tables/compare.csv`` and ``figures/compare_false_missing.png`` cover the
paper and sensor protocols. They carry no times: each cell's record has its own wall times, but the cells
and algorithms ran at different times and machine loads; times measured in one run are in
``tables/perf.md`` (``experiments/bench.py``). Camera-protocol records are (depth, limit) cells and go to
``experiments/camera_report.py``.
"""

from __future__ import annotations

import math
from pathlib import Path

from experiments import records
from experiments.tables import markdown_table, write_csv, write_text

EXPERIMENT = "compare"
TABLE_PROTOCOLS = ("paper", "sensor")  # the (sigma, phi) protocols these tables show


def legend_entries(axes) -> tuple[list, list]:
    """Every labelled artist of a figure's ``axes`` once (first occurrence), for one shared legend."""
    handles, names = [], []
    for ax in axes.flat:
        for h, nm in zip(*ax.get_legend_handles_labels(), strict=True):
            if nm not in names:
                handles.append(h)
                names.append(nm)
    return handles, names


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


def row_order(label: str) -> tuple:
    """Sort key of a row label: the families of ``ROW_ORDER`` in that order, then the label."""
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


def _nan(x) -> bool:
    return x is None or (isinstance(x, float) and math.isnan(x))


def _pct(x, d=2):
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.{d}f}"


def _interval(r, key, d=2):
    return f"{_pct(r[key], d)} [{_pct(r[key + '_lo'], d)}, {_pct(r[key + '_hi'], d)}]"


def markdown_fov(df, fov: float) -> str:
    sub = df[df["fov_deg"] == fov]
    dev = ", ".join(sorted(set(sub["device"].dropna().astype(str))))
    commits = ", ".join(sorted(set(sub["git_commit"].dropna().astype(str))))
    text = (
        f"# Comparison at FOV {fov:g}° × {fov:g}°\n\n"
        "Every algorithm of a protocol and cell sees the same simulated maps (`experiments/compare.py`). "
        "† = given the true plate scale (paper protocol: each map's scale; sensor: the focal length); "
        "MVDT-SI is not, and the peers get the FOV only. Rates in %, Wilson 95 % interval in brackets "
        "(points counted as independent). Storage: bytes that matching needs (peers: their database file), "
        "MB = 10⁶ B. No time or latency column: each cell's record holds its own (`time_per_map_s`, "
        "`latency_s`), but the cells and algorithms ran at different times and machine loads, so they do not "
        "compare. Times measured in one run are in `perf.md` (`python experiments/bench.py`: MVDT-SI beside "
        "the paper's times per map and beside tetra3rs). Nothing is bold. "
        f"Device: {dev}; commit(s): {commits}.\n"
    )
    for protocol in TABLE_PROTOCOLS:
        p = sub[sub["protocol"] == protocol]
        if p.empty:
            continue
        text += f"\n## {protocol} protocol\n\n### Clean maps (σ = φ = 0)\n\n"
        clean = p[(p["sigma"] == 0) & (p["phi"] == 0)]
        rows = []
        for _, r in sorted(clean.iterrows(), key=lambda kv: row_order(kv[1]["label"])):
            rows.append(
                [
                    r["label"],
                    int(r["n_maps"]),
                    _interval(r, "star_accuracy"),
                    _interval(r, "map_success", 1),
                    _interval(r, "wrong_id_rate", 3),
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
        for label in sorted(p["label"].unique(), key=row_order):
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


ZOOM_FROM = 95.0  # the zoomed rows of the figures show the points at or above this (%)


def zoom_floor(values, start: float = ZOOM_FROM) -> float:
    """The lower y limit of a zoomed panel: the lowest of ``values`` (%) at or above ``start``, rounded
    down to a whole percent (at most 99, so that 100 % stays inside); ``start`` when none is."""
    v = [float(x) for x in values if x is not None and not _nan(x) and float(x) >= start]
    return float(min(math.floor(min(v)), 99)) if v else float(start)


def full_floor(values) -> float:
    """The lower y limit of a full-range panel: the lowest of ``values`` (%) rounded down to 10."""
    v = [float(x) for x in values if x is not None and not _nan(x)]
    return float(min(10 * math.floor(min(v) / 10), 90)) if v else 0.0


def dodge(n: int, width: float = 0.6) -> list[float]:
    """Horizontal offsets for ``n`` series, centred on 0 and ``width`` wide at most (steps of ≤ 0.075), so
    that markers of series with the same value sit side by side instead of on top of each other."""
    step = min(0.075, width / max(n - 1, 1))
    return [(i - (n - 1) / 2) * step for i in range(n)]


def gapped(g, xcol: str, cols: list[str], xs) -> object:
    """``g`` (one series) indexed by the panel's x values ``xs`` (those any series has) from the series'
    first to its last point, NaN where it has no point, so that a line drawn through it breaks there
    instead of joining the neighbours."""
    import pandas as pd

    gx = g[xcol].astype(int)
    full = pd.Index([int(x) for x in sorted(xs) if gx.min() <= x <= gx.max()], name=xcol)
    return g.assign(**{xcol: gx}).set_index(xcol)[cols].reindex(full)


COLOURS = (  # one per series (12 at most here), with a marker each
    "tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:gray",
    "tab:olive", "tab:cyan", "black", "darkgoldenrod",
)
MARKERS = "osv^DP*Xph<>"


def plot(df, path: Path) -> Path:
    """Star accuracy against false (σ, φ = 0) and missing (φ, σ = 0) stars: two rows per protocol (all
    algorithms, y from the data's minimum rounded down to 10; then zoomed on the points at or above 95 %,
    y from the lowest of them rounded down), one column per FOV and axis. Series are offset sideways a
    little so that equal values stay visible; a line breaks where a point is missing."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    fovs = sorted(df["fov_deg"].unique())
    prots = [p for p in TABLE_PROTOCOLS if p in set(df["protocol"])]
    ncols = 2 * len(fovs)
    fig, axes = plt.subplots(
        2 * len(prots), ncols, figsize=(4.4 * ncols, 3.3 * 2 * len(prots) + 1.6), squeeze=False,
        gridspec_kw={"height_ratios": [1, 1.15] * len(prots)},
    )
    labels = sorted(df["label"].unique(), key=row_order)
    colours = {lab: COLOURS[i % len(COLOURS)] for i, lab in enumerate(labels)}
    markers = {lab: MARKERS[i % len(MARKERS)] for i, lab in enumerate(labels)}
    cols = ["acc", "lo", "hi"]
    d = df.assign(
        acc=100 * df["star_accuracy"], lo=100 * df["star_accuracy_lo"], hi=100 * df["star_accuracy_hi"]
    )
    half = 0.0
    for i, protocol in enumerate(prots):
        prot = d[(d["protocol"] == protocol) & ((d["sigma"] == 0) | (d["phi"] == 0))]
        lo_full = full_floor(prot["lo"])
        here = [lab for lab in labels if lab in set(prot["label"])]
        offset = dict(zip(here, dodge(len(here)), strict=True))
        half = max([half] + [abs(v) for v in offset.values()])
        for j, fov in enumerate(fovs):
            for k, (xcol, other, name) in enumerate(
                (("sigma", "phi", "false stars σ (φ = 0)"), ("phi", "sigma", "missing stars φ (σ = 0)"))
            ):
                sub = prot[(prot["fov_deg"] == fov) & (prot[other] == 0)]
                zlo = zoom_floor(sub["acc"])
                xs = sorted(set(int(x) for x in sub[xcol])) or [0]
                for row in range(2):
                    ax = axes[2 * i + row, 2 * j + k]
                    for lab in here:
                        g = sub[sub["label"] == lab]
                        if len(g) < 2:
                            continue
                        g = gapped(g, xcol, cols, xs)
                        x = g.index.to_numpy() + offset[lab]
                        c = colours[lab]
                        ax.fill_between(x, g["lo"], g["hi"], color=c, alpha=0.15, linewidth=0)
                        ax.plot(x, g["acc"], "--" if "random order" in lab else "-", marker=markers[lab],
                                color=c, label=lab, markersize=4.5, linewidth=1.2)
                    ax.grid(alpha=0.3)
                    ax.set_xticks(xs)
                    ax.set_xlim(min(xs) - 0.5, max(xs) + 0.5)
                    ax.tick_params(labelsize=8)
                    if row == 0:
                        ax.set_ylim(lo_full, 101)
                        ax.axhspan(zlo, 101, color="0.85", alpha=0.5, zorder=0, linewidth=0)
                        ax.set_title(f"{protocol} protocol, {fov:g}°: {name.split(' (')[0]}", fontsize=9)
                    else:
                        ax.set_ylim(zlo, 100 + 0.04 * (100 - zlo))
                        ax.set_title(f"zoom: {zlo:g}–100 % (shaded above)", fontsize=8)
                        ax.set_xlabel(name, fontsize=8)
                    if 2 * j + k == 0:
                        ax.set_ylabel(f"{protocol}: star accuracy %" + (" (zoom)" if row else ""), fontsize=8)
    handles, names = legend_entries(axes)
    order = sorted(range(len(names)), key=lambda t: row_order(names[t]))
    handles, names = [handles[t] for t in order], [names[t] for t in order]
    ncol = 4
    fig.legend(handles, names, loc="lower center", ncol=ncol, fontsize=9, frameon=False)
    n = ", ".join(str(int(v)) for v in sorted(df["n_maps"].unique()))
    fig.suptitle(
        f"Star accuracy against false and missing stars, every algorithm ({n} maps per point; bands: Wilson "
        f"95 %; † = given the true plate scale)\nseries offset sideways by up to ±{half:.2f} so that equal "
        "values stay visible; a line breaks where a point is missing; peers: sensor protocol only",
        fontsize=10,
    )
    rows = math.ceil(len(names) / ncol)
    fig.tight_layout(rect=(0, (0.3 + 0.22 * rows) / fig.get_figheight(), 1, 1 - 0.6 / fig.get_figheight()))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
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
