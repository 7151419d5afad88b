"""Figures of one identified frame (matplotlib, Agg): the observed points with their labels beside the
catalog around the solved boresight, or -- with the image -- both drawn over the image itself.

Pixel axes are those of the frame (x = column to the right, y = row downwards, as the image is shown);
a mirrored data set (docs/ALGORITHM.md §3.1) is drawn as given, its catalog stars mirrored with it.
"""

from __future__ import annotations

import numpy as np


def _catalog_in_frame(att, cat, width_px, height_px, mirrored: bool):
    """Catalog stars inside the frame: ``(xy_px [K, 2], catalog indices [K])``."""
    from .attitude import project_catalog

    pxy, front = (np.asarray(a) for a in project_catalog(att, np.asarray(cat.unit_vectors, np.float32)))
    if mirrored:
        pxy = pxy * np.array([1.0, -1.0])
    inside = front & (pxy[:, 0] >= -0.5) & (pxy[:, 0] <= width_px - 0.5) & (pxy[:, 1] >= -0.5) \
        & (pxy[:, 1] <= height_px - 0.5)
    return pxy[inside], np.flatnonzero(inside)


def _star_sizes(mags):
    return 6.0 + 60.0 * np.clip((8.0 - np.asarray(mags)) / 8.0, 0.0, 1.0) ** 2


def plot_identification(path, point_ids, xy_px, labels, solution_summary, att, cat, image=None) -> None:
    """Write a PNG of one frame.

    ``xy_px [N, 2]`` and ``labels [N]`` (catalog ids, -1 none) as :class:`mvdt_jax.FrameSolution`
    gives them; ``solution_summary``: its ``summary``; ``att``: its attitude (``None`` when not
    identified); ``image [H, W]``: the frame's pixels, drawn underneath (square-root stretch) when
    given. Without an image the figure has two panels like the paper's Figs. 10-13.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = solution_summary
    w, h = int(s["width_px"]), int(s["height_px"])
    mirrored = bool(s.get("mirrored"))
    xy_px = np.asarray(xy_px, np.float64).reshape(-1, 2)
    labels = np.asarray(labels)
    ok = labels >= 0
    name = str(s.get("file", "")).split("/")[-1]
    catalog_xy, catalog_idx = (None, None) if att is None else _catalog_in_frame(att, cat, w, h, mirrored)
    matched = set(int(x) for x in labels[ok])
    a = s.get("attitude")
    title = (f"{name}: {int(ok.sum())}/{len(labels)} identified" if att is not None
             else f"{name}: not identified")
    if a is not None:
        title += (f" -- RA {a['ra_deg']:.3f}, Dec {a['dec_deg']:+.3f}, roll {a['roll_deg']:.2f} deg, "
                  f"FOV {a['fitted_fov_deg']:.3f} deg, rms {a['rms_arcsec']:.1f}\"")
        if mirrored:
            title += " (MIRRORED frame)"

    def frame_axes(ax):
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)  # rows grow downwards, as the image is shown
        ax.set_aspect("equal")
        ax.set_xlabel("x [px]")
        ax.set_ylabel("y [px] (rows, down)")

    def draw_catalog(ax, color_other="0.6"):
        if catalog_xy is None:
            return
        ax.scatter(catalog_xy[:, 0], catalog_xy[:, 1], s=_star_sizes(cat.magnitudes[catalog_idx]) * 2.5,
                   facecolors="none", edgecolors=color_other, linewidths=0.7, label="catalog star")

    if image is not None:
        img = np.asarray(image, np.float64)
        lo, hi = np.percentile(img, [1.0, 99.9])
        stretched = np.sqrt(np.clip((img - lo) / max(hi - lo, 1e-12), 0.0, 1.0))
        fig, ax = plt.subplots(figsize=(11, 11 * h / w + 0.8))
        ax.imshow(stretched, cmap="gray", origin="upper", extent=(-0.5, w - 0.5, h - 0.5, -0.5))
        frame_axes(ax)
        draw_catalog(ax, color_other="tab:cyan")
        ax.scatter(xy_px[~ok, 0], xy_px[~ok, 1], s=50, marker="s", facecolors="none", edgecolors="tab:orange",
                   linewidths=0.8, label="detected, not identified")
        ax.scatter(xy_px[ok, 0], xy_px[ok, 1], s=70, marker="o", facecolors="none", edgecolors="tab:red",
                   linewidths=1.0, label="identified")
        from matplotlib import patheffects

        outline = [patheffects.withStroke(linewidth=2.0, foreground="black")]
        for (x, y), lab in zip(xy_px[ok], labels[ok], strict=True):
            ax.annotate(str(int(lab)), (x, y), xytext=(6, 4), textcoords="offset points", fontsize=7.5,
                        color="yellow", path_effects=outline)
        ax.legend(loc="lower right", fontsize=7, framealpha=0.7)
        ax.set_title(title, fontsize=9)
    else:
        fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 6.2 * h / w + 0.6))
        for ax in (ax0, ax1):
            frame_axes(ax)
        ax0.scatter(xy_px[~ok, 0], xy_px[~ok, 1], s=18, c="0.55", marker="o", label="not identified")
        ax0.scatter(xy_px[ok, 0], xy_px[ok, 1], s=24, c="tab:blue", marker="o", label="identified")
        for pid, (x, y), lab in zip(point_ids, xy_px, labels, strict=True):
            ax0.annotate(f"{pid}" + (f" ({lab})" if lab >= 0 else ""), (x, y), xytext=(4, 3),
                         textcoords="offset points", fontsize=7)
        ax0.set_title(f"observed: {name} ({int(ok.sum())}/{len(labels)} identified)", fontsize=10)
        ax0.legend(loc="best", fontsize=7, framealpha=0.6)
        if catalog_xy is None:
            ax1.text(0.5 * w, 0.5 * h, "not identified", ha="center", va="center", fontsize=14)
        else:
            ax1.scatter(catalog_xy[:, 0], catalog_xy[:, 1], s=_star_sizes(cat.magnitudes[catalog_idx]), c="k",
                        marker="*", label="catalog")
            for (x, y), i in zip(catalog_xy, catalog_idx, strict=True):
                sid = int(cat.ids[i])
                ax1.annotate(str(sid), (x, y), xytext=(4, 3), textcoords="offset points", fontsize=7,
                             color="tab:blue" if sid in matched else "0.4")
            ax1.scatter(xy_px[:, 0], xy_px[:, 1], s=40, facecolors="none", edgecolors="tab:red",
                        linewidths=0.8, label="observed")
            ax1.legend(loc="best", fontsize=7, framealpha=0.6)
        ax1.set_title("catalog around the solved boresight", fontsize=10)
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
