"""Parity checked against something we did not write: frames made with astropy's WCS.

A sky image with north up has east on the LEFT (docs/ALGORITHM.md §3.1). The frames here are catalog stars put
through an astropy TAN WCS with exactly that orientation (then rolled), in 0-based (column, row) pixel
coordinates with rows growing downwards, as an image library reads a camera image. No code of ours made
them, so a convention shared by our simulator and our identifier cannot make this test pass: the
identifier must solve them with its defaults, and must never present their mirror images as solved.
"""

from dataclasses import replace

import numpy as np
import pytest
from astropy.wcs import WCS

import mvdt_jax as mj
from mvdt_jax import Camera, Frame, Solver

W_PX, H_PX, FOV_DEG = 1024, 768, 14.0
CAMERA = Camera(width_px=W_PX, height_px=H_PX, fov_deg=FOV_DEG)  # the optical centre at the frame centre
F_PX = (W_PX / 2) / np.tan(np.radians(FOV_DEG / 2))


def astropy_frame(cat, ra0, dec0, roll_deg, rng, noise_px=0.2):
    """Catalog stars inside a W x H frame of a north-up/east-left TAN WCS rolled by ``roll_deg``:
    ``(xy_px [N, 2], truth ids [N], wcs)``, stars in random order."""
    s = np.degrees(1.0 / F_PX)  # deg per pixel at the centre
    t = np.radians(roll_deg)
    rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    w = WCS(naxis=2)
    w.wcs.ctype = ["RA---TAN", "DEC--TAN"]
    w.wcs.crval = [ra0, dec0]
    w.wcs.crpix = [(W_PX + 1) / 2, (H_PX + 1) / 2]  # 1-based: the frame centre
    # columns right = west (east on the left), rows down = south (north up), then a roll
    w.wcs.cd = rot @ np.array([[-s, 0.0], [0.0, -s]])
    ra, dec = cat.ra_deg, cat.dec_deg
    near = (np.sum(cat.unit_vectors * mj.geometry.radec_to_unit(ra0, dec0), axis=1)
            > np.cos(np.radians(FOV_DEG)))
    x, y = w.all_world2pix(ra[near], dec[near], 0)
    inside = (x >= 0) & (x <= W_PX - 1) & (y >= 0) & (y <= H_PX - 1)
    xy = np.stack([x[inside], y[inside]], axis=1) + rng.normal(0, noise_px, (int(inside.sum()), 2))
    ids = np.asarray(cat.ids)[near][inside]
    order = rng.permutation(len(ids))
    return xy[order], ids[order], w


@pytest.fixture(scope="module")
def frames():
    cat = mj.load_catalog("contest2019")
    rng = np.random.default_rng(2026)
    out = []
    while len(out) < 10:
        ra0, dec0 = rng.uniform(0, 360), np.degrees(np.arcsin(rng.uniform(-1, 1)))
        xy, ids, w = astropy_frame(cat, ra0, dec0, rng.uniform(0, 360), rng)
        if len(ids) >= 10:
            out.append((xy, ids, w))
    db = mj.build_database(cat, fov_deg=FOV_DEG)
    return cat, db, out


def _pad(frames):
    n = max(len(xy) for xy, _, _ in frames)
    xy = np.zeros((len(frames), n, 2), np.float32)
    valid = np.zeros((len(frames), n), bool)
    truth = np.full((len(frames), n), -1)
    for i, (p, ids, _) in enumerate(frames):
        xy[i, :len(p)], valid[i, :len(p)], truth[i, :len(p)] = p, True, ids
    return xy, valid, truth


@pytest.mark.slow
def test_astropy_frames_identify_with_defaults(frames):
    cat, db, fr = frames
    xy, valid, truth = _pad(fr)
    for mode in ("faithful", "improved"):
        res = mj.identify(db, xy, valid, mode=mode)
        m = mj.evaluate(res.labels, truth, valid)
        assert m["star_accuracy"] >= 0.9, mode
        if mode == "improved":
            assert np.asarray(res.identified).all() and m["n_wrong"] == 0
            assert not np.asarray(res.mirrored).any()


@pytest.mark.slow
def test_astropy_frames_attitude_and_wcs_agree_with_astropy(frames):
    cat, db, fr = frames
    sols = Solver(CAMERA, catalog="contest2019").solve_many(
        [Frame(np.arange(len(p)).astype(str), p) for p, _, _ in fr])
    corners = np.array([[0, 0], [W_PX - 1, 0], [0, H_PX - 1], [W_PX - 1, H_PX - 1]], float)
    for sol, (_, ids, w) in zip(sols, fr, strict=True):
        s = sol.summary
        assert s["identified"] and not s["mirrored"]
        lab = sol.labels >= 0
        assert lab.sum() >= 0.9 * len(ids) and np.all(sol.labels[lab] == ids[lab])
        a = s["attitude"]
        bore = mj.geometry.radec_to_unit(a["ra_deg"], a["dec_deg"])
        ref = mj.geometry.radec_to_unit(*w.wcs.crval)
        assert np.degrees(np.arccos(np.clip(bore @ ref, -1, 1))) * 3600 < 20.0
        assert abs(a["fitted_fov_deg"] / FOV_DEG - 1) < 2e-3
        ours = WCS(sol.wcs)
        assert np.linalg.det(ours.wcs.cd) > 0 and np.linalg.det(w.wcs.cd) > 0
        ra, dec = ours.all_pix2world(corners[:, 0], corners[:, 1], 0)
        x, y = w.all_world2pix(ra, dec, 0)
        assert np.max(np.hypot(x - corners[:, 0], y - corners[:, 1])) < 1.5


@pytest.mark.slow
def test_mirrored_astropy_frames_are_never_solved_as_physical(frames):
    cat, db, fr = frames
    mirrored = [(np.stack([W_PX - 1 - p[:, 0], p[:, 1]], axis=1), ids, w) for p, ids, w in fr]
    xy, valid, truth = _pad(mirrored)
    res = mj.identify(db, xy, valid, mode="improved", camera=CAMERA.told(focal=False))
    assert not np.asarray(res.identified).any()
    assert not (np.asarray(res.labels) >= 0).any()
    frames = [Frame(np.arange(len(p)).astype(str), p) for p, _, _ in mirrored]
    sols = Solver(CAMERA, catalog="contest2019").solve_many(frames)
    assert not any(s.summary["identified"] for s in sols)
    assert all(s.att is None and s.wcs is None for s in sols)
    # asked to, auto parity finds them -- and says they are mirror images, with det CD < 0
    sols = Solver(replace(CAMERA, parity="auto"), catalog="contest2019").solve_many(frames)
    for s, (_, ids, _) in zip(sols, mirrored, strict=True):
        assert s.summary["identified"] and s.summary["mirrored"] and s.summary["attitude"]["mirrored"]
        lab = s.labels >= 0
        assert np.all(s.labels[lab] == ids[lab])
        assert np.linalg.det(WCS(s.wcs).wcs.cd) < 0
