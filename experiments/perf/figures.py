"""Figures of the bench (``perf_*.png``), stamped with the device, the jax version and the time."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from .config import ROOT

if TYPE_CHECKING:
    from .machine import Bench


def _fig_dir(bench: Bench) -> Path:
    base = Path(bench.cfg.out) if bench.cfg.out else ROOT / "results"
    d = base / "figures"
    d.mkdir(parents=True, exist_ok=True)
    return d


def _stamp(bench: Bench):
    e = bench.env or {}
    return f"{e.get('device', '')} · jax {e.get('jax_version', '')} · {e.get('timestamp', '')}"


def _bar(bench, names, values, ylabel, title, fname):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    ax.bar(names, values, color="#4c72b0")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    fig.text(0.01, 0.01, _stamp(bench), fontsize=6, color="grey")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(_fig_dir(bench) / fname, dpi=120)
    plt.close(fig)


def _scaling_figures(bench, pts, fov) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    peer = {
        r["item"]: r["value"]
        for r in bench.res.rows
        if r["section"] == "peer" and r["metric"] == "frames_per_s" and r["fov_deg"] == fov
    }
    names = []
    for sweep, xlabel, fname in (
        ("batch", "batch size (maps per call)", "perf_batch.png"),
        ("n_max", "n_max (padded points per map)", "perf_nmax.png"),
        ("lambda", "λ (reference stars per map)", "perf_lambda.png"),
    ):
        p = [(x, r) for s, x, r, *_ in pts if s == sweep and r]
        if not p:
            continue
        fig, ax = plt.subplots(figsize=(6.4, 4.0))
        if sweep == "batch":
            ax.plot([x for x, _ in p], [r for _, r in p], "o-", label="MVDT-SI faithful λ=N")
            ax.set_xscale("log", base=2)
            ax.set_yscale("log")
        else:
            labels = [str(x) for x, _ in p]
            ax.plot(range(len(p)), [r for _, r in p], "o-", label="MVDT-SI faithful")
            ax.set_xticks(range(len(p)), labels)
            ax.set_yscale("log")
        for item, v in peer.items():
            ax.axhline(
                v,
                ls="--",
                lw=1,
                color="grey" if "bright" not in item else "black",
                label=f"{item} (all processes, batch {bench.cfg.peer_batch})",
            )
        ax.set_xlabel(xlabel)
        ax.set_ylabel("maps / s")
        ax.set_title(f"Sensor protocol {fov:g}°: throughput vs {sweep}", fontsize=10)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
        fig.text(0.01, 0.01, _stamp(bench), fontsize=6, color="grey")
        fig.tight_layout(rect=(0, 0.03, 1, 1))
        fig.savefig(_fig_dir(bench) / fname, dpi=120)
        plt.close(fig)
        names.append(fname)
    return names
