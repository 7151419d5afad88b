"""Check of a proposed change to the improved mode's rejection test (see results/real/summary.md).

    python experiments/rejection_check.py [n_maps] > results/real/rejection_check.md

xingtu03 (7 points, ~1.5 px centroid noise) is rejected by the improved mode because its right labels
have a residual RMS of 125 arcsec > ``max_rms_arcsec`` = 120. Raising the limit alone admits wrong
labels (on xingtu04 a 4-star hypothesis with a fitted FOV of 5.6 deg instead of 12). This script
measures, on simulated sensor frames (12 deg, 512 px, 2 false + 2 missing stars, centroid noise 0.5
and 1.5 px, optical centre given), the rule "RMS <= limit" against "RMS <= limit and the fitted FOV
within 5 % of the database FOV" (the FOV test is applied here after ``identify``, from its ``focal``).
"""

import sys
from pathlib import Path

import jax
import numpy as np

import mvdt_jax as mj
from experiments.records import library_source

ROOT = Path(__file__).resolve().parents[1]


def main(n_maps: int = 256) -> None:
    from experiments.records import environment

    fov_deg, width = 12.0, 512
    db = mj.build_database(mj.load_catalog("contest2019"), fov_deg=fov_deg)
    env = {**environment(), **library_source(mj)}
    print(
        f"# Rejection rule check ({n_maps} sensor maps per row, {fov_deg:g} deg, {width} px, "
        "sigma=2, phi=2)\n"
    )
    print(f"library {env['library_sha1']} at {env['library_path']}, commit {env['git_commit']}\n")
    print(
        "| noise px | max_rms_arcsec | rule | accepted | accepted, no wrong id | maps with a wrong id "
        "| wrong ids / labelled |"
    )
    print("|---|---|---|---|---|---|---|")
    for noise in (0.5, 1.5):
        maps = mj.simulate(
            db,
            jax.random.PRNGKey(1),
            n_maps=n_maps,
            protocol="sensor",
            sigma=2,
            phi=2,
            width_px=width,
            noise_px=noise,
        )
        truth, valid = np.asarray(maps.truth), np.asarray(maps.valid)
        for max_rms in (120.0, 254.0):
            r = mj.solve(mj.MVDT.improved(max_rms_arcsec=max_rms), db, maps.xy, maps.valid,
                         camera=maps.camera.told(focal=False), key=0)
            lab, ok = np.asarray(r.labels), np.asarray(r.identified)
            fov = np.degrees(2 * np.arctan(width / 2 / np.asarray(r.focal)))
            for rule, keep in (
                ("RMS", ok),
                ("RMS and FOV within 5 %", ok & (np.abs(fov / fov_deg - 1) <= 0.05)),
            ):
                lab_k = np.where(keep[:, None], lab, -1)
                wrong = (lab_k >= 0) & (lab_k != truth) & valid
                print(
                    f"| {noise} | {max_rms:g} | {rule} | {keep.mean():.3f} | "
                    f"{(keep & ~wrong.any(1)).mean():.3f} | "
                    f"{int(wrong.any(1).sum())} | {int(wrong.sum())} / {int(((lab_k >= 0) & valid).sum())} |"
                )


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 256)
