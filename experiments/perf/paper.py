"""Section 2: time per map on the paper's protocol against the paper's reported times."""

from __future__ import annotations

import numpy as np

from .config import PAPER_TIME_S, _lam_str, _table
from .machine import Bench


def section_paper(bench: Bench):
    cfg, res, mj = bench.cfg, bench.res, bench.mj
    rows = []
    for fov in cfg.fovs:
        xy, valid, truth = bench.paper_maps(fov, cfg.paper_batch)
        for lam in cfg.paper_lams:
            m = bench.time_identify(fov, xy, valid, lam, label="paper")
            t = m["median_s"] / xy.shape[0]
            acc = mj.evaluate(np.asarray(m["out"].labels), truth, valid)["star_accuracy"]
            paper = PAPER_TIME_S.get((float(fov), lam))
            common = dict(
                fov=fov, protocol="paper", mode="faithful", lam=lam, batch=xy.shape[0], n_max=xy.shape[1]
            )
            res.add("paper", "MVDT-SI", "time_per_map_s", t, "s", repeats=len(m["times"]), **common)
            res.add("paper", "MVDT-SI", "star_accuracy", acc, "", **common)
            if paper:
                res.add(
                    "paper", "paper / ours", "ratio", paper / t, "", **common, note=f"paper {paper} s/map"
                )
            rows.append(
                [
                    f"{fov:g}°",
                    _lam_str(lam),
                    t * 1e3,
                    paper * 1e3 if paper else None,
                    paper / t if paper else None,
                    acc,
                    len(m["times"]),
                ]
            )
    res.section(
        "## 2. vs the paper: time per map, paper protocol (σ=0, φ=0)\n\n"
        f"Batch {cfg.paper_batch}; ratio = paper / ours (how many times faster than the paper's "
        "0.102 / 0.285 / 0.112 / 0.483 s on its own machine).\n\n"
        + _table(["FOV", "λ", "ours ms/map", "paper ms/map", "ratio", "star acc.", "repeats"], rows)
    )
