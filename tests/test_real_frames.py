"""experiments/real_frames.py: the scoring rules on constructed WCS and solutions (0/1-based pixels,
SIP), frame discovery and camera grouping, missing peers as columns, bad frames and config as one-line
reports; and one slow smoke run on a real frame (where ../shared is present)."""

import json
from pathlib import Path

import numpy as np
import pytest

from experiments import real_frames
from experiments.real_frames_data import Truth, discover_frames, group_cameras, read_truth
from experiments.real_frames_scoring import (
    agreement,
    project_truth,
    score,
    solver_record,
    wcs_boresight,
    wcs_pix2radec,
)
from mvdt_jax.geometry import radec_to_unit, tangent_basis

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real_frames"
W, H = 800, 600


def header(fov_deg=10.0, ra=150.0, dec=20.0, width=W, height=H, sip=None):
    """A TAN (or TAN-SIP) header of a pinhole camera pointing at (ra, dec), as astrometry.net writes
    one: CRPIX 1-based at the frame centre, IMAGEW/IMAGEH."""
    from mvdt_jax.wcs import tan_wcs_header

    b = radec_to_unit(ra, dec)
    e, n = tangent_basis(b)
    focal = (width / 2) / np.tan(np.radians(fov_deg) / 2)
    h = tan_wcs_header(np.stack([e, n, b], axis=1), focal, ((width - 1) / 2, (height - 1) / 2), width, height)
    if sip:
        h["CTYPE1"], h["CTYPE2"] = "RA---TAN-SIP", "DEC--TAN-SIP"
        h["A_ORDER"], h["B_ORDER"] = 2, 2
        for k, v in sip.items():
            h[k] = v
        for k in ("A", "B"):
            for p in range(3):
                for q in range(3 - p):
                    h.setdefault(f"{k}_{p}_{q}", 0.0)
    return h


def truth_of(h, tmp_path, name="t.wcs") -> Truth:
    from mvdt_jax.wcs import write_wcs

    write_wcs(tmp_path / name, h)
    return read_truth(tmp_path / name)


# ---------------------------------------------------------------------------------------- scoring


def test_one_based_fits_pixels(tmp_path):
    """CRPIX is 1-based: the truth's boresight (read at the 0-based centre) is CRVAL exactly, and a star
    at CRVAL projects to the 0-based centre, not half or one pixel off."""
    t = truth_of(header(ra=150.0, dec=20.0), tmp_path)
    ra, dec = wcs_boresight(t.wcs, W, H)
    assert abs(ra - 150.0) < 1e-9 and abs(dec - 20.0) < 1e-9
    xy = project_truth(t, [[150.0, 20.0]])[0]
    np.testing.assert_allclose(xy, [(W - 1) / 2, (H - 1) / 2], atol=1e-6)
    assert not t.sip and abs(t.fov_deg - 10.0) < 1e-9


def test_wrong_solution_rule(tmp_path):
    t = truth_of(header(), tmp_path)
    c = np.array([(W - 1) / 2, (H - 1) / 2])
    for shift_px, wrong in ((4.0, False), (6.0, True), (300.0, True)):
        rd = wcs_pix2radec(t.wcs, c + [shift_px, 0.0])[0]
        s = score(solver_record("solved", boresight_radec=rd), t, wrong_solution_px=5.0, wrong_label_px=3.0)
        assert s["wrong_solution"] is wrong
        assert abs(s["boresight_error_arcsec"] / t.plate_scale_arcsec - shift_px) < 0.05 * shift_px
    assert score(solver_record("not solved"), t, 5.0, 3.0)["wrong_solution"] is None
    assert score(solver_record("solved", boresight_radec=(1, 2)), None, 5.0, 3.0)["wrong_solution"] is None


def test_wrong_label_rule_with_sip(tmp_path):
    """Labels are checked against the truth WCS with its SIP terms: a centroid where the distorted
    projection puts its star is right, one where only the linear part would put it is wrong."""
    t = truth_of(header(sip={"A_2_0": 5e-5, "B_0_2": -5e-5}), tmp_path)
    assert t.sip
    stars = wcs_pix2radec(t.wcs, [[50.0, 40.0], [700.0, 500.0], [400.0, 300.0]])
    proj = project_truth(t, stars)
    np.testing.assert_allclose(proj, [[50.0, 40.0], [700.0, 500.0], [400.0, 300.0]], atol=1e-3)
    lin = t.wcs.wcs_world2pix(stars, 0)  # the linear TAN part alone: several pixels off in the corners
    assert np.hypot(*(lin[0] - proj[0])) > 4.0
    bore = wcs_boresight(t.wcs, W, H)
    xy = proj + [[2.0, 0.0], [0.0, 0.0], [0.0, 3.5]]  # 2 px: right; 3.5 px: wrong
    rec = solver_record("solved", boresight_radec=bore, label_xy_px=xy, label_radec_deg=stars)
    s = score(rec, t, 5.0, 3.0)
    assert (s["wrong_labels"], s["labels_checked"]) == (1, 3)
    back = np.array([[(bore[0] + 180.0) % 360.0, -bore[1]]])  # behind the camera: wrong, not folded in
    s = score(solver_record("solved", boresight_radec=bore, label_xy_px=[[400, 300]], label_radec_deg=back),
              t, 5.0, 3.0)
    assert s["wrong_labels"] == 1
    s = score(solver_record("solved", boresight_radec=bore, label_xy_px=lin[:1], label_radec_deg=stars[:1]),
              t, 5.0, 3.0)
    assert s["wrong_labels"] == 1


def test_agreement():
    rec = lambda rd: solver_record("solved", boresight_radec=rd)  # noqa: E731
    recs = {"a": rec((10.0, 5.0)), "b": rec((10.0, 5.001)), "c": rec((40.0, 5.0))}
    recs["d"] = solver_record("not solved")
    assert agreement(recs, tol_arcsec=10.0) == {"a": True, "b": True, "c": False}
    assert agreement({"a": recs["a"], "c": recs["c"]}, 10.0) == {"a": None, "c": None}
    assert agreement({"a": recs["a"]}, 10.0) == {"a": None}


# ---------------------------------------------------------------------------------------- inputs


def write_png(path, width=W, height=H, stars=(), seed=0):
    import imageio.v3 as iio

    rng = np.random.default_rng(seed)
    img = rng.normal(20.0, 2.0, (height, width))
    yy, xx = np.mgrid[0:height, 0:width]
    for x, y in stars:
        img += 200.0 * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 1.2**2))
    iio.imwrite(path, np.clip(img, 0, 255).astype(np.uint8))


def test_discovery_and_cameras(tmp_path):
    """Frames are found by scanning; the FOV comes from the .wcs, else the folder's config; one folder
    and size with two FOVs is two cameras; a frame without a FOV or unreadable is kept with its error."""
    from mvdt_jax.wcs import write_wcs

    a, b = tmp_path / "camA", tmp_path / "camB"
    a.mkdir()
    b.mkdir()
    for name, fov in (("f1", 10.0), ("f2", 10.1), ("f3", 14.0)):
        write_png(a / f"{name}.png")
        write_wcs(a / f"{name}.wcs", header(fov_deg=fov))
    write_png(b / "x.png", 320, 240)
    (b / "broken.jpg").write_bytes(b"not a jpeg")
    (b / "notes.txt").write_text("ignored")
    frames = discover_frames(tmp_path, {"camB": {"fov_deg": 8.0}})
    by = {f.name: f for f in frames}
    assert sorted(by) == ["broken.jpg", "f1.png", "f2.png", "f3.png", "x.png"]
    assert by["x.png"].fov_source == "config" and by["x.png"].fov_deg == 8.0 and by["x.png"].truth is None
    assert by["f1.png"].fov_source == ".wcs" and by["f1.png"].truth is not None
    assert "broken.jpg" in by["broken.jpg"].error
    cams = group_cameras(frames, 0.03)
    assert [(c.folder, len(c.frames)) for c in cams] == [("camA", 2), ("camA", 1), ("camB", 1)]
    assert abs(cams[0].fov_deg - 10.05) < 1e-6
    none = discover_frames(tmp_path, {})
    assert "no field of view" in {f.name: f for f in none}["x.png"].error
    assert len(discover_frames(tmp_path, {"camC": {"fov_deg": 5}})) == 5  # another data set: a warning


def base_config(tmp_path, **kw):
    from omegaconf import OmegaConf

    cfg = OmegaConf.to_container(OmegaConf.load(ROOT / "conf" / "real_frames.yaml"), resolve=False)
    cfg.pop("hydra")
    cfg.update(out_dir=str(tmp_path / "rf"), results_dir=str(tmp_path), repeats=1, figures=False, **kw)
    return cfg


def test_missing_peers_are_columns(tmp_path):
    """Peers that are not installed, or left out of ``solvers``, are columns that say so; an unreadable
    frame is a row that says so; the run finishes and writes both files."""
    d = tmp_path / "data" / "cam"
    d.mkdir(parents=True)
    write_png(d / "a.png", 160, 120, stars=[(40, 30), (100, 80), (120, 20)])
    (d / "bad.png").write_bytes(b"\x89PNG broken")
    cfg = base_config(tmp_path, data_dir=str(tmp_path / "data"), folders={"cam": {"fov_deg": 8.0}},
                      solvers=["tetra3rs", "cedar-ours", "astrometry.net"])
    missing = {"tetra3rs": "tetra3rs is not installed", "cedar-solve": "cedar-solve is not set up",
               "astrometry.net": "astrometry.net is not installed"}
    doc = real_frames.run_real_frames(cfg, avail=missing)
    out = Path(cfg["out_dir"])
    md = (out / "summary.md").read_text()
    assert "not installed: tetra3rs is not installed" in md and "not run" in md
    assert "frame error: " in md and "bad.png" in md
    saved = json.loads((out / "summary.json").read_text())
    row = next(r for r in saved["frames"] if r["frame"] == "a.png")
    assert row["solvers"]["mvdt-jax"]["status"] == "not run"
    assert row["solvers"]["cedar-tetra3rs"]["status"] == "not run"
    peers = ("tetra3rs", "cedar-ours", "astrometry.net")
    assert {row["solvers"][k]["status"] for k in peers} == {"not installed"}
    assert doc["summary"]["tetra3rs"]["status"] == "not installed"


def test_config_errors(tmp_path):
    with pytest.raises(real_frames.RealFramesError, match="solvers"):
        real_frames.run_real_frames(base_config(tmp_path, solvers=["tetra9"]))
    with pytest.raises(real_frames.RealFramesError, match="no real frames"):
        real_frames.run_real_frames(base_config(tmp_path, data_dir=str(tmp_path / "nothing")))
    cfg = base_config(tmp_path)
    cfg["scoring"]["wrong_label_px"] = -1
    with pytest.raises(real_frames.RealFramesError, match="wrong_label_px"):
        real_frames.run_real_frames(cfg)


def test_tetra3rs_pixel_convention():
    """tetra3rs's extractor puts the origin at the image centre with the top-left corner at (-W/2, -H/2):
    converted back, a synthetic star comes out at its 0-based pixel-centre position."""
    pytest.importorskip("tetra3rs")
    from experiments.real_frames_peers import Tetra3rs

    h, w = 120, 160
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.random.default_rng(1).normal(100.0, 2.0, (h, w))
    img += 3000.0 * np.exp(-((xx - 60.3) ** 2 + (yy - 40.0) ** 2) / (2 * 1.3**2))
    xy, _, _ = Tetra3rs({"extractor": "full", "extract": {"threads": 1}}).extract(img, 1)
    np.testing.assert_allclose(xy[0], [60.3, 40.0], atol=0.05)


# ---------------------------------------------------------------------------------------- one real frame


@pytest.mark.slow
@pytest.mark.skipif(not (REAL / "openstartracker" / "img0.png").is_file(), reason="../shared is not here")
def test_real_frame_smoke(tmp_path):
    """One real frame with a truth file, through ours and whichever peers are here: ours solves it with
    no wrong label and the boresight within a few pixels of astrometry.net's."""
    d = tmp_path / "data" / "openstartracker"
    d.mkdir(parents=True)
    for suffix in (".png", ".wcs", ".corr"):
        (d / f"img0{suffix}").symlink_to(REAL / "openstartracker" / f"img0{suffix}")
    # one random set: a batch of one frame, as the frame and its mirror (one compiled shape for all three)
    cfg = base_config(tmp_path, data_dir=str(tmp_path / "data"), folders={}, fov_errors=[], wrong_fovs=[],
                      solvers=["mvdt-jax", "tetra3rs-ours"], false_positive={"random_sets": 1, "seed": 0})
    cfg["ours"]["mag_limit"] = 7.25  # the automatic depth of this camera: no retries (each compiles)
    doc = real_frames.run_real_frames(cfg)
    (row,) = doc["frames"]
    ours = row["solvers"]["mvdt-jax"]
    assert ours["status"] == "solved" and ours["wrong_solution"] is False and ours["wrong_labels"] == 0
    assert ours["n_labelled"] >= 5 and ours["boresight_error_arcsec"] < 3 * 15.7
    assert ours["extract_ms"] > 0 and ours["solve_ms"] > 0
    assert row["solvers"]["tetra3rs-ours"]["status"] in ("solved", "not solved", "not installed")
    assert doc["cameras"][0]["false_positives"]["random_point_sets"]["accepted"] == 0
    assert "| openstartracker | img0.png |" in (Path(cfg["out_dir"]) / "summary.md").read_text()
