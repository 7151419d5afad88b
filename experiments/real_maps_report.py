"""experiments/real_maps.py's outputs: the per-map CSV, the summary (CSV and Markdown, with the
reason a map is not identified), the figure of a map only tetra3rs solves, and JSON conversion.

Each function takes the records :func:`experiments.real_maps.solve_map` returns.
"""

from __future__ import annotations

import csv
import math

import numpy as np

MODES = ("improved", "faithful")  # the identification modes, in the summary's column order


def _f(x, fmt):
    return "" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def write_map_csv(path, rec, modes):
    a = rec["_arrays"]
    n = len(a["point_ids"])
    peer = a.get("peer")
    cols = ["point_id", "x_px", "y_px"]
    for m in modes:
        sfx = "" if m == modes[0] else f"_{m}"
        cols += [f"star_id{sfx}", f"ra_deg{sfx}", f"dec_deg{sfx}", f"residual_arcsec{sfx}", f"reproj_px{sfx}"]
    if peer is not None:
        cols += ["tetra3rs_catalog_id", "tetra3rs_star_id"]
    with open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(cols)
        for i in range(n):
            row = [a["point_ids"][i], f"{a['xy'][i, 0]:.3f}", f"{a['xy'][i, 1]:.3f}"]
            for m in modes:
                d = a[m]
                row += [
                    int(d["labels"][i]),
                    _f(float(d["ra"][i]), ".6f"),
                    _f(float(d["dec"][i]), ".6f"),
                    _f(float(d["resid"][i]), ".2f"),
                    _f(float(d["reproj_px"][i]), ".4f"),
                ]
            if peer is not None:
                row += [int(peer["ids"][i]), int(peer["contest_ids"][i])]
            w.writerow(row)


SUMMARY_COLS = [
    "map",
    "fov_deg",
    "width_px",
    "points",
    "improved",
    "faithful",
    "faithful_vs_tetra3rs",
    "rms_arcsec",
    "rms_px",
    "max_residual_arcsec",
    "max_reprojection_px",
    "ra_deg",
    "dec_deg",
    "roll_deg",
    "fitted_fov_deg",
    "time_s",
    "time_first_s",
    "tetra3rs",
    "tetra3rs_attempt",
    "ids_same",
    "ids_different",
    "only_mvdt",
    "only_tetra3rs",
    "boresight_sep_arcsec",
    "ray_sep_max_arcsec",
    "tetra3rs_fov_deg",
    "tetra3rs_rmse_arcsec",
    "contest_stars_in_frame",
    "contest_stars_in_frame_observed",
    "reason",
]


def _mode_cell(s):
    if s is None:
        return ""
    if not s["identified"]:
        return f"no (0/{s['n_points']})"
    cell = f"{s['n_identified']}/{s['n_points']}"
    return cell if s["plausible"] else cell + " (implausible)"


def _reason(rec, modes) -> str:
    """Why the first mode did not identify the map (:func:`mvdt_jax.frames.unidentified_reason`), with
    this experiment's evidence: tetra3rs's view of the frame and what the references see."""
    from mvdt_jax.frames import unidentified_reason

    s = rec["modes"][modes[0]]
    evidence = []
    p = rec.get("peer")
    if p and p.get("solved") and p.get("contest_stars_in_frame") is not None:
        false = rec["n_points"] - p["n_matched"]
        evidence.append(
            f"tetra3rs's attitude puts {p['contest_stars_in_frame']} contest stars in the frame, "
            f"{p['contest_stars_in_frame_observed']} of them observed"
            + (f", {false} point(s) unmatched" if false else "")
        )
    ref = rec.get("references") or {}
    if ref and ref["view1_or_view2_intact"] == 0:
        evidence.append(
            "no star of the map has its 3 nearest catalog neighbours (view 1) or the 2nd-4th "
            "(view 2) all in the map"
        )
    b = ref.get("best_reference")
    if b:
        evidence.append(
            f"best reference {b['point_id']}: its 3 nearest observed points are its catalog "
            f"neighbours of rank {b['ranks']}"
        )
    d = rec.get("diagnose")
    ag = (d or {}).get("agreement")
    note = f" ({ag['same_id']} of {ag['both_labelled']} ids as tetra3rs)" if ag else ""
    return unidentified_reason(s, {**s["winning_reference"], "score": s["score"]}, evidence, d, note)


def summary_row(rec, modes) -> dict:
    m0 = modes[0]
    s0 = rec["modes"][m0]
    a = s0["attitude"] or {}
    row = {
        "map": rec["map"],
        "fov_deg": rec["fov_deg"],
        "width_px": rec["width_px"],
        "points": rec["n_points"],
    }
    for m in MODES:
        row[m] = _mode_cell(rec["modes"].get(m))
    row.update(
        rms_arcsec=a.get("rms_arcsec"),
        rms_px=a.get("rms_px"),
        max_residual_arcsec=s0["max_residual_arcsec"],
        max_reprojection_px=s0["max_reprojection_px"],
        ra_deg=a.get("ra_deg"),
        dec_deg=a.get("dec_deg"),
        roll_deg=a.get("roll_deg"),
        fitted_fov_deg=a.get("fitted_fov_deg"),
        time_s=s0["time_s"],
        time_first_s=s0["time_first_s"],
    )
    p = rec.get("peer")
    if p is not None:
        ag = p.get(f"agreement_{m0}", {})
        t3 = f"{p['n_matched']}/{rec['n_points']}" if p["solved"] else p["status"]
        row.update(
            tetra3rs=t3,
            tetra3rs_attempt=p["attempt_kwargs"] if p["solved"] else "",
            ids_same=ag.get("same_id"),
            ids_different=ag.get("different_id"),
            only_mvdt=ag.get("only_mvdt"),
            only_tetra3rs=ag.get("only_peer"),
            boresight_sep_arcsec=ag.get("boresight_sep_arcsec"),
            ray_sep_max_arcsec=ag.get("ray_sep_max_arcsec_corners"),
            tetra3rs_fov_deg=p.get("fov_deg"),
            tetra3rs_rmse_arcsec=p.get("rmse_arcsec"),
            contest_stars_in_frame=p.get("contest_stars_in_frame"),
            contest_stars_in_frame_observed=p.get("contest_stars_in_frame_observed"),
        )
        af = p.get("agreement_faithful")
        if af is not None and rec["modes"].get("faithful", {}).get("identified"):
            row["faithful_vs_tetra3rs"] = f"{af['same_id']} same, {af['different_id']} different"
    row["reason"] = _reason(rec, modes)
    return row


def write_summary(out_dir, recs, modes, cfg, env) -> None:
    rows = [summary_row(r, modes) for r in recs]
    with open(out_dir / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=SUMMARY_COLS, lineterminator="\n", extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if v is None else v) for k, v in r.items()})

    def g(r, k, fmt):
        v = r.get(k)
        return "–" if v is None or v == "" else format(v, fmt)

    lam = "N" if cfg["lambda"] is None else cfg["lambda"]
    m0 = modes[0]
    lines = [
        "# Real star maps: the eight contest maps",
        "",
        f"Generated by `python experiments/real_maps.py` (conf/real_maps.yaml). MVDT-SI on the "
        f"{cfg['catalog']} catalog, λ = {lam}, optical centre "
        f"{'fitted' if cfg['fit_centre'] else 'at the frame centre (W/2, W/2)'}, y axis down, FOV and frame "
        "as the data set declares them (mvdt_jax/contest.py). "
        f'Columns `improved` / `faithful`: points labelled / points ("implausible": the CLI\'s own '
        f"warning -- residual RMS > 3 px or fitted FOV > 5 % off). RMS, max, attitude and fitted FOV: "
        f"the camera fitted to the {m0} labels (residual = angle between a point's ray and its catalog "
        f"star). tetra3rs {env.get('tetra3rs_version', '')}: an independent lost-in-space solver (4-star "
        f"pattern hashing, its own database built from the {cfg['peer_catalog']} catalog, not the contest "
        "list), given the same centroids in file order without brightness; its ids are mapped to contest ids "
        "through contest_id_to_hip.csv. same / diff: points both label, with the same / a different contest "
        "id. Boresight Δ: angle between the two boresights; ray Δ: the largest angle between the sky "
        "directions the two attitudes give to the frame corners. Time: one warm single-map call (CPU, "
        "compilation excluded; shared 2-core machine).",
        "",
        "| map | FOV / px | points | improved | faithful | faithful vs tetra3rs | RMS ″ (px) | max ″ | "
        "RA ° | Dec ° | roll ° | fitted FOV ° | time s | tetra3rs | same | diff | boresight Δ ″ | ray Δ ″ |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        t3 = r.get("tetra3rs") or "–"
        att = r.get("tetra3rs_attempt")
        if att and att != dict(cfg["peer_attempts"][0]):
            t3 += " (" + ", ".join(f"{k}={v:g}" for k, v in att.items()) + ")"
        lines.append(
            f"| {r['map']} | {r['fov_deg']:g}° / {r['width_px']} | {r['points']} | {r['improved'] or '–'} | "
            f"{r['faithful'] or '–'} | {r.get('faithful_vs_tetra3rs') or '–'} | {g(r, 'rms_arcsec', '.2f')} "
            f"({g(r, 'rms_px', '.3f')}) | {g(r, 'max_residual_arcsec', '.2f')} | {g(r, 'ra_deg', '.4f')} | "
            f"{g(r, 'dec_deg', '+.4f')} | {g(r, 'roll_deg', '.3f')} | {g(r, 'fitted_fov_deg', '.4f')} | "
            f"{g(r, 'time_s', '.3f')} | {t3} | {g(r, 'ids_same', 'd')} | {g(r, 'ids_different', 'd')} | "
            f"{g(r, 'boresight_sep_arcsec', '.2f')} | {g(r, 'ray_sep_max_arcsec', '.2f')} |"
        )
    reasons = [(r["map"], r["reason"]) for r in rows if r["reason"]]
    if reasons:
        lines += ["", f"Maps the {m0} mode does not identify, and why:", ""]
        lines += [f"- **{m}**: {t}." for m, t in reasons]
    refs = [(r["map"], r.get("references")) for r in recs if r.get("references")]
    if refs:
        lines += [
            "",
            "What the references see, under the accepted labels (the first mode's, else tetra3rs's): "
            "stars whose 3 nearest catalog neighbours within r_max are all in the map (view 1 intact) or "
            "whose 2nd-4th are (view 2 intact), and the best reference's catalog ranks of its 3 nearest "
            "observed points (view 1 needs [1, 2, 3]; 99 = an unmatched point). Absent neighbours: over "
            "the labelled stars, how many of their 3 nearest catalog neighbours are not in the map because "
            "they fall outside the frame / although they lie inside it (missing stars).",
            "",
            "| map | labelled | view 1 intact | view 2 intact | either | best reference ranks "
            "| absent neighbours: outside frame / inside | labels from |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for m, x in refs:
            b = x.get("best_reference") or {}
            lines.append(
                f"| {m} | {x['labelled']} | {x['view1_intact']} | {x['view2_intact']} | "
                f"{x['view1_or_view2_intact']} | {b.get('point_id', '–')} {b.get('ranks', '')} | "
                f"{x.get('missing_neighbours_outside_frame')} / "
                f"{x.get('missing_neighbours_in_frame_unobserved')} | "
                f"{x['labels_from']} |"
            )
    (out_dir / "summary.md").write_text("\n".join(lines) + "\n", encoding="utf-8")


def plot_with_peer(path, rec, mode) -> None:
    """Figure for a map MVDT-SI does not identify: the observed map with tetra3rs's labels (left) beside
    the contest catalog projected through tetra3rs's attitude (right), so the missing and false stars show."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a = rec["_arrays"]
    peer = a["peer"]
    w = rec["width_px"]
    xy, pids, lab = a["xy"], a["point_ids"], peer["contest_ids"]
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 6.2))
    for ax in (ax0, ax1):
        ax.set_xlim(0, w)
        ax.set_ylim(w, 0)
        ax.set_aspect("equal")
        ax.set_xlabel("x [px]")
        ax.set_ylabel("y [px] (down)")
    ok = lab >= 0
    ax0.scatter(xy[~ok, 0], xy[~ok, 1], s=22, c="tab:red", marker="x", label="no tetra3rs match")
    ax0.scatter(xy[ok, 0], xy[ok, 1], s=24, c="tab:orange", marker="o", label="tetra3rs match")
    for pid, (x, y), k in zip(pids, xy, lab, strict=True):
        ax0.annotate(
            f"{pid}" + (f" ({k})" if k >= 0 else ""),
            (x, y),
            xytext=(4, 3),
            textcoords="offset points",
            fontsize=7,
        )
    ax0.set_title(
        f"observed: {rec['map']} -- MVDT-SI ({mode}): not identified\n"
        f"labels in brackets: tetra3rs ({int(ok.sum())}/{len(lab)})",
        fontsize=10,
    )
    ax0.legend(loc="best", fontsize=7, framealpha=0.6)
    cxy, ids, mags = peer["census_xy"], peer["census_in_frame"], peer["census_mag"]
    seen = set(int(k) for k in lab[ok])
    obs = np.array([int(k) in seen for k in ids], bool)
    size = 6.0 + 60.0 * np.clip((6.5 - mags) / 6.5, 0.0, 1.0) ** 2
    ax1.scatter(cxy[obs, 0], cxy[obs, 1], s=size[obs], c="k", marker="*", label="catalog, observed")
    ax1.scatter(
        cxy[~obs, 0], cxy[~obs, 1], s=size[~obs], c="0.6", marker="*", label="catalog, not in the map"
    )
    for (x, y), k, m, o in zip(cxy, ids, mags, obs, strict=True):
        ax1.annotate(
            f"{k}" + ("" if o else f" ({m:.1f})"),
            (x, y),
            xytext=(4, 3),
            textcoords="offset points",
            fontsize=7,
            color="tab:orange" if o else "0.45",
        )
    ax1.scatter(
        xy[:, 0], xy[:, 1], s=40, facecolors="none", edgecolors="tab:red", linewidths=0.8, label="observed"
    )
    ax1.set_title(
        f"contest catalog through tetra3rs's attitude: RA {peer['ra_deg']:.3f}, Dec {peer['dec_deg']:+.3f}\n"
        f'FOV {peer["fov_deg"]:.3f} deg, rmse {peer["rmse_arcsec"]:.1f}"; {int(obs.sum())} of {len(ids)} '
        "catalog stars in the frame observed",
        fontsize=10,
    )
    ax1.legend(loc="best", fontsize=7, framealpha=0.6)
    fig.suptitle(f"{rec['map']}: {rec['n_points']} points, FOV {rec['fov_deg']:g} deg, {w} px", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def jsonable(x):
    """``x`` for JSON: NumPy to Python, non-finite floats to None, ``_``-prefixed keys dropped."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items() if not k.startswith("_")}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        return jsonable(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x
