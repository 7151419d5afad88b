"""The frame pipeline's refinement (mvdt_jax/refine.py): the camera with radial distortion recovered
from a distorted frame, edge stars labelled where a pinhole misses them, a possible blend and a far point
left unlabelled, a catalog star taken by one point only."""

import numpy as np
import pytest

from mvdt_jax.catalog import Catalog
from mvdt_jax.distortion import distort_offsets
from mvdt_jax.geometry import tangent_basis
from mvdt_jax.refine import refine_frames

W_PX, H_PX, FOV_DEG = 800, 600, 22.0
F_PX = (W_PX / 2) / np.tan(np.radians(FOV_DEG / 2))
CENTRE = np.array([(W_PX - 1) / 2, (H_PX - 1) / 2])
K1 = 0.02  # undistortion coefficient (barrel): several pixels at the corners of a 22 deg frame


def _sky_and_frame(rng, n=40):
    """A catalog around the +z axis and the distorted pixel positions of its stars in the frame."""
    bore = np.array([0.0, 0.0, 1.0])
    e1, e2 = tangent_basis(bore)
    uv = rng.uniform([-0.45 * W_PX, -0.45 * H_PX], [0.45 * W_PX, 0.45 * H_PX], (n, 2))  # undistorted px
    v = bore + (uv[:, :1] * e1 + uv[:, 1:] * e2) / F_PX
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    dd, ok = (np.asarray(a) for a in distort_offsets(uv.astype(np.float32), K1, 0.0, W_PX / 2))
    assert ok.all()
    cat = Catalog("sky", np.arange(1, n + 1), v, rng.uniform(3.0, 6.0, n))
    return cat, CENTRE + dd


def test_distorted_frame_refined():
    rng = np.random.default_rng(4)
    cat, xy = _sky_and_frame(rng)
    n = len(xy)
    xy_obs = xy + rng.normal(0, 0.1, xy.shape)
    labels = np.arange(1, n + 1)
    # the identifier labelled the central stars only (a pinhole misses the edges) ...
    r = np.hypot(*(xy - CENTRE).T)
    labels_in = np.where(r < np.percentile(r, 60), labels, -1)
    # ... and one wrong: point 0 given star 2's id
    far = int(np.argmax(r))
    labels_in[np.argmin(r)] = labels[far]
    att, new, rays = refine_frames(xy_obs[None].astype(np.float32), np.ones((1, n), bool), labels_in[None],
                                   cat, width=W_PX, height=H_PX, centre=CENTRE[None].astype(np.float32),
                                   fit_centre=False)
    assert int(att.n_terms[0]) >= 1 and abs(float(att.k1[0]) - K1) < 0.004
    assert float(att.rms_arcsec[0] / att.plate_scale_arcsec[0]) < 0.3  # px: at the noise, not the lens's
    got = new[0]
    assert np.all((got == labels) | (got == -1)) and (got == labels).sum() >= n - 2  # the edges and the
    # wrong one put right
    # every ray points at its star to within the centroid noise (0.1 px): |r x c| is the angle apart
    ray = rays[0] / np.linalg.norm(rays[0], axis=1, keepdims=True)
    apart_px = (np.linalg.norm(np.cross(ray, cat.unit_vectors), axis=1) * 206264.806
                / float(att.plate_scale_arcsec[0]))
    assert apart_px.max() < 0.6, apart_px.max()


def test_blend_and_far_points_left_unlabelled():
    rng = np.random.default_rng(5)
    cat, xy = _sky_and_frame(rng, 30)
    n = len(xy)
    # a second star 1.5 px from star 1, as bright: a point there may be either, or both
    v1 = cat.unit_vectors[0]
    e1, _ = tangent_basis(v1)
    twin = v1 + 1.5 * e1 / F_PX
    uv = np.vstack([cat.unit_vectors, twin / np.linalg.norm(twin)])
    cat2 = Catalog("sky2", np.arange(1, n + 2), uv, np.append(cat.magnitudes, cat.magnitudes[0] + 0.2))
    xy_obs = xy.copy()
    xy_obs[1] += [8.0, 0.0]  # star 2's point 8 px off: not star 2
    att, new, _ = refine_frames(xy_obs[None].astype(np.float32), np.ones((1, n), bool),
                                np.arange(1, n + 1)[None], cat2, width=W_PX, height=H_PX,
                                centre=CENTRE[None].astype(np.float32), fit_centre=False)
    got = new[0]
    assert got[0] == -1  # the possible blend
    assert got[1] == -1  # the far point
    assert np.all(got[2:] == np.arange(3, n + 1))
    assert len(set(got[got >= 0])) == int((got >= 0).sum())  # one point per star


@pytest.mark.parametrize("n_labelled", [0, 2])
def test_too_few_labels_give_no_camera_and_no_labels(n_labelled):
    rng = np.random.default_rng(6)
    cat, xy = _sky_and_frame(rng, 12)
    labels = np.full(len(xy), -1)
    labels[:n_labelled] = np.arange(1, n_labelled + 1)
    att, new, _ = refine_frames(xy[None].astype(np.float32), np.ones((1, len(xy)), bool), labels[None], cat,
                                width=W_PX, height=H_PX, centre=CENTRE[None].astype(np.float32),
                                fit_centre=False)
    assert not bool(att.ok[0]) and np.all(new == -1)
