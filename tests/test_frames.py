"""The frame pipeline (mvdt_jax.frames) and the CLI on images: synthetic star images with known truth,
many files at once, WCS and centroid outputs, bad input, the chance test, the catalog depth rule; and,
where ../shared is present, the real development frames."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import tifffile
from astropy.io import fits
from astropy.wcs import WCS

import mvdt_jax as mj
from mvdt_jax import Camera, CameraError, Frame, FrameError, Solver, cli
from mvdt_jax.batching import trace_count
from mvdt_jax.depth import (
    DepthError,
    auto_mag_limit,
    check_mag_limit,
    choose_mag_limit,
    recommended_mag_limit,
)
from mvdt_jax.frames import coincidence_probability

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real_frames"
W_PX, H_PX = 512, 384


def render(xy_px, mags, rng, sigma_px=1.1, shape=(H_PX, W_PX)):
    """A 16-bit star image: Gaussian PSFs at ``xy_px`` (0-based pixel centres), flux from ``mags``."""
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    img = 200.0 + rng.normal(0, 3.0, shape)
    for (x, y), m in zip(xy_px, mags, strict=True):
        flux = 4e4 * 10 ** (-0.4 * (m - 3.0))
        img += flux / (2 * np.pi * sigma_px**2) * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma_px**2))
    return np.clip(img, 0, 65535).astype(np.uint16)


@pytest.fixture(scope="module")
def star_images(tmp_path_factory, db12):
    """Three physical 512 x 384 frames of the sensor simulator (12 deg across the width), drawn as images,
    with their truth; written as TIFFs."""
    maps = mj.simulate(db12, 21, n_maps=24, protocol="sensor", width_px=W_PX, height_px=H_PX, noise_px=0.0)
    xy, valid, truth = (np.asarray(a) for a in (maps.xy, maps.valid, maps.truth))
    mag_of = dict(zip(np.asarray(db12.ids).tolist(), np.asarray(db12.magnitudes).tolist(), strict=True))
    rng = np.random.default_rng(5)
    folder = tmp_path_factory.mktemp("images")
    out = []
    for b in np.flatnonzero((valid.sum(1) >= 10) & (valid.sum(1) <= 30))[:3]:
        p, t = xy[b][valid[b]], truth[b][valid[b]]
        edge = (p[:, 0] > 4) & (p[:, 0] < W_PX - 5) & (p[:, 1] > 4) & (p[:, 1] < H_PX - 5)
        p, t = p[edge], t[edge]
        path = folder / f"frame{b}.tiff"
        tifffile.imwrite(path, render(p, [mag_of[int(i)] for i in t], rng))
        out.append((path, p, t))
    return out


def _labels_by_position(sol, frame_xy, truth_xy, truth_ids):
    """Our labels moved onto the truth stars (nearest detection within 1 px)."""
    d = np.hypot(*(frame_xy[:, None] - truth_xy[None]).transpose(2, 0, 1))
    j = np.argmin(d, axis=1)
    near = d[np.arange(len(frame_xy)), j] < 1.0
    return sol.labels[near], truth_ids[j[near]]


@pytest.mark.slow
def test_cli_images_many_files_wcs_centroids(tmp_path, capsys, star_images):
    paths = [str(p) for p, _, _ in star_images]
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n not an image")
    out_csv, wcs_dir, cen_dir = tmp_path / "ids.csv", tmp_path / "wcs", tmp_path / "cen"
    # sep: the first frame holds a tight group of six stars (within 8 px) that the fast extractor rejects
    # as clutter (docs/FRAMES.md section 1); this test is about many files and their outputs
    rc = cli.main(["identify", *paths, str(bad), "--catalog", "contest2019", "--fov", "12", "--out",
                   str(out_csv), "--wcs", str(wcs_dir), "--save-centroids", str(cen_dir),
                   "--extractor", "sep"])
    out, err = capsys.readouterr()
    assert rc == 2  # the broken file: one error line, the others identified
    errors = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "broken.png" in errors[0]
    frame_lines = [ln for ln in out.splitlines() if ln.startswith("# ") and ".tiff:" in ln]
    assert len(frame_lines) == 3 and not any("not identified" in ln for ln in frame_lines)
    assert out.splitlines()[-1].startswith("# 3 of 3 frames identified")
    rows = list(csv.DictReader(out_csv.open()))
    assert list(rows[0])[:2] == ["file", "point_id"] and "flux" in rows[0]
    for path, truth_xy, truth_ids in star_images:
        mine = [r for r in rows if r["file"] == str(path)]
        xy = np.array([[float(r["x_px"]), float(r["y_px"])] for r in mine])
        lab = np.array([int(r["star_id"]) for r in mine])
        d = np.hypot(*(xy[:, None] - truth_xy[None]).transpose(2, 0, 1))
        j, near = np.argmin(d, axis=1), d.min(axis=1) < 0.5
        assert near.mean() >= 0.9  # the detections are the stars, at their 0-based pixel positions
        ok = near & (lab >= 0)
        assert ok.sum() >= 0.8 * len(truth_ids) and np.all(lab[ok] == truth_ids[j[ok]])
        # the WCS: astropy reads it, det CD > 0 (physical), and it puts the stars on their pixels
        w = WCS(fits.getheader(wcs_dir / (path.stem + ".wcs")))
        assert np.linalg.det(w.wcs.cd) > 0
        cat = mj.load_catalog("contest2019")
        k = cat.index_of(lab[ok])
        px, py = w.all_world2pix(cat.ra_deg[k], cat.dec_deg[k], 0)
        assert np.max(np.hypot(px - xy[ok, 0], py - xy[ok, 1])) < 0.5
        # the saved centroids identify again from the CSV alone (its frame size travels with it)
        saved = cen_dir / (path.stem + ".csv")
        assert saved.read_text().startswith(f"{cli.FRAME_COMMENT} {W_PX} {H_PX}")
        assert cli.main(["identify", str(saved), "--catalog", "contest2019", "--fov", "12", "--json"]) == 0
        res = json.loads(capsys.readouterr()[0])
        assert res["width_px"] == W_PX and res["height_px"] == H_PX and res["identified"]
        assert [s["star_id"] for s in res["stars"]] == lab.tolist()


@pytest.mark.slow
def test_cli_image_plot_blank_and_mirrored_images(tmp_path, capsys, star_images):
    path, truth_xy, _ = star_images[0]
    png = tmp_path / "over.png"
    assert cli.main(["identify", str(path), "--catalog", "contest2019", "--fov", "12", "--plot", str(png),
                     "--json"]) == 0
    res = json.loads(capsys.readouterr()[0])
    assert res["identified"] and res["extraction"]["n_kept"] == res["n_points"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    fast = res
    # --extractor sep: the reference extractor finds the same stars, and the frame is identified the same
    assert cli.main(["identify", str(path), "--fov", "12", "--catalog", "contest2019", "--extractor", "sep",
                     "--json"]) == 0
    ref = json.loads(capsys.readouterr()[0])
    assert fast["identified"] and ref["identified"]
    xy_fast = np.array([[s["x_px"], s["y_px"]] for s in fast["stars"]])
    xy_ref = np.array([[s["x_px"], s["y_px"]] for s in ref["stars"]])
    dist = np.hypot(*(xy_ref[:, None] - xy_fast[None]).transpose(2, 0, 1))
    d, j = dist.min(axis=1), dist.argmin(axis=1)
    # the same positions where both found a star: most of sep's (this frame's tight group of six stars
    # is clutter to the fast extractor, docs/FRAMES.md section 1)
    assert np.median(d) < 0.1 and (d < 0.5).mean() >= 2 / 3
    lab_fast = np.array([s["star_id"] for s in fast["stars"]])
    lab_ref = np.array([s["star_id"] for s in ref["stars"]])
    both = (d < 0.5) & (lab_ref >= 0) & (lab_fast[j] >= 0)
    same = lab_ref[both] == lab_fast[j[both]]
    assert len(same) >= 5 and all(same)
    blank = tmp_path / "blank.tiff"
    tifffile.imwrite(blank, np.full((H_PX, W_PX), 300, np.uint16))
    assert cli.main(["identify", str(blank), "--catalog", "contest2019", "--fov", "12"]) == 0
    assert "not identified" in capsys.readouterr()[0]
    mirrored = tmp_path / "mirrored.tiff"
    tifffile.imwrite(mirrored, tifffile.imread(path)[:, ::-1])
    assert cli.main(["identify", str(mirrored), "--catalog", "contest2019", "--fov", "12", "--json"]) == 0
    res = json.loads(capsys.readouterr()[0])
    assert not res["identified"] and res["attitude"] is None
    assert all(s["star_id"] == -1 for s in res["stars"])


@pytest.mark.slow
def test_cli_bad_images_one_line_each_and_the_batch_goes_on(tmp_path, capsys, star_images):
    """Every kind of bad image in one batch beside a good one: an unreadable file is one error line (exit
    status 2 at the end), a readable image without stars says "no stars found", and the good frame is
    still identified."""
    import imageio.v3 as iio

    rng = np.random.default_rng(9)
    good = star_images[0][0]
    png = iio.imwrite("<bytes>", rng.integers(0, 256, (64, 64), dtype=np.uint8), extension=".png")
    files = {"empty.png": b"", "text.png": b"this is not an image\n", "truncated.png": png[:len(png) // 2]}
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    readable = {"black.png": np.zeros((H_PX, W_PX), np.uint8),
                "saturated.png": np.full((H_PX, W_PX), 255, np.uint8),
                "tiny.png": np.full((2, 2), 7, np.uint8),
                "noise.png": rng.integers(0, 256, (H_PX, W_PX), dtype=np.uint8),
                "rgb_noise.png": rng.integers(0, 256, (H_PX, W_PX, 3), dtype=np.uint8)}
    for name, img in readable.items():
        iio.imwrite(tmp_path / name, img)
    paths = [str(tmp_path / n) for n in (*files, *readable)] + [str(good)]
    rc = cli.main(["identify", *paths, "--catalog", "contest2019", "--fov", "12", "--json"])
    out, err = capsys.readouterr()
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == len(files) and all(line.startswith("error: ") for line in lines)
    for name in files:
        assert sum(name in line for line in lines) == 1
    docs = {Path(d["file"]).name: d for d in json.loads(out)}
    assert set(docs) == set(readable) | {good.name}
    for name in ("black.png", "saturated.png", "tiny.png"):
        assert not docs[name]["identified"] and "no stars found" in docs[name]["message"]
    assert not docs["noise.png"]["identified"] and not docs["rgb_noise.png"]["identified"]
    assert docs[good.name]["identified"]


def test_cli_version_and_output_checked_first(tmp_path, capsys, star_images):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr()[0].strip() == f"mvdt-jax {mj.__version__}"
    path = str(star_images[0][0])
    rc = cli.main(["identify", path, "--fov", "12", "--wcs", str(tmp_path / "no" / "dir" / "x.wcs")])
    out, err = capsys.readouterr()
    assert rc == 2 and out == "" and err.startswith("error: cannot write the WCS")
    rc = cli.main(["identify", path, "--fov", "12", "--save-centroids", str(tmp_path / "c.csv"), "--catalog",
                   "contest2019", "--json"])
    assert rc == 0


# ------------------------------------------------------------------------------- the library's pipeline


@pytest.mark.slow
def test_solver_compiles_once_and_equals_the_batch(db12, star_images):
    from mvdt_jax.image import extract_centroids, read_image

    frames = []
    for path, _, _ in star_images:
        c = extract_centroids(read_image(path))
        frames.append(Frame(np.arange(len(c.flux)).astype(str), c.xy_px, c.flux, str(path)))
    cam = Camera(width_px=W_PX, height_px=H_PX, fov_deg=12.0)
    batch = Solver(cam, catalog="contest2019", capacity=32).solve_many(frames)
    solver = Solver(cam, catalog="contest2019", capacity=32)
    first = solver.solve(frames[0].xy_px, flux=frames[0].flux)
    n = trace_count()
    again = [solver.solve(f.xy_px, flux=f.flux) for f in frames]
    assert trace_count() == n  # one compilation for every frame of up to `capacity` points
    for a, b in zip(again, batch, strict=True):
        np.testing.assert_array_equal(a.labels, b.labels)
        assert a.summary["identified"] and b.summary["identified"]
    np.testing.assert_array_equal(first.labels, again[0].labels)
    # more points than the capacity: the brightest kept when fluxes are given, an error otherwise
    many = np.concatenate([frames[0].xy_px] * 3)
    with pytest.raises(FrameError, match="capacity"):
        Solver(cam, catalog="contest2019", capacity=8).solve(many)
    small = Solver(cam, catalog="contest2019", capacity=8).solve(many, flux=np.arange(len(many)) + 1.0)
    assert small.summary["n_points"] == 8


@pytest.mark.slow
def test_too_few_points_and_empty_frames(db12):
    cam = Camera(width_px=W_PX, height_px=H_PX, fov_deg=12.0)
    sols = Solver(cam, catalog="contest2019").solve_many(
        [Frame(np.array(["a", "b", "c"]), np.array([[10.0, 10], [100, 50], [300, 200]])),
         Frame(np.array([], str), np.zeros((0, 2)))])
    for s in sols:
        assert not s.summary["identified"] and s.att is None and s.wcs is None
        assert "not identified" in s.summary["message"]
    assert "at least 4" in sols[0].summary["message"] and "no stars found" in sols[1].summary["message"]


def test_camera_and_depth_options():
    for bad in (dict(fov_deg=-1, width_px=10, height_px=10), dict(fov_deg=12, width_px=0, height_px=10),
                dict(fov_deg=12, width_px=10, height_px=10, parity="flipped"),
                dict(fov_deg=12, width_px=10, height_px=10, centre_px=(1.0, np.nan))):
        with pytest.raises(CameraError):
            Camera(**bad)
    cam = Camera(width_px=1024, height_px=768, fov_deg=11.4)
    assert cam.centre == (511.5, 383.5)
    assert abs(cam.focal - 512 / np.tan(np.radians(5.7))) < 1e-9
    depths = [auto_mag_limit(n, cam) for n in (1, 15, 40, 60, 5000)]
    assert depths == sorted(depths) and depths[0] == 6.0 and depths[-1] == 8.0
    assert auto_mag_limit(59, cam) == 7.5  # the ESA frames: the depth that solves them
    with pytest.raises(DepthError, match="fixed depth"):
        check_mag_limit("contest2019", 7.0)
    with pytest.raises(DepthError):
        check_mag_limit("hipparcos", 40)
    assert check_mag_limit("hipparcos", "auto") is None


def test_preset_depth_is_taken_for_a_preset_camera(tmp_path):
    """``--mag-limit auto`` takes a preset's measured depth for a frame of its size and FOV (within 2 %),
    and the density rule for any other camera."""
    import json

    doc = {"cameras": {"cam_a": {"width_px": 1024, "height_px": 768, "fov_deg": 11.4, "mag_limit": 6.75}}}
    path = tmp_path / "rec.json"
    path.write_text(json.dumps(doc))
    def cam(fov, h=768):
        return Camera(width_px=1024, height_px=h, fov_deg=fov)

    assert recommended_mag_limit(cam(11.4), path) == (6.75, "cam_a")
    assert recommended_mag_limit(cam(11.6), path) == (6.75, "cam_a")  # 1.75 % off
    assert recommended_mag_limit(cam(11.7), path) is None
    assert recommended_mag_limit(cam(11.4, h=1024), path) is None
    assert recommended_mag_limit(cam(11.4), tmp_path / "missing.json") is None
    # the package's file: every preset it names is a camera preset, and is found again
    from importlib import resources

    from mvdt_jax.camera_sim import camera_presets, load_camera_preset

    text = resources.files("mvdt_jax.data").joinpath("recommended_depth.json").read_text()
    for name, r in json.loads(text)["cameras"].items():
        assert name in camera_presets()
        cam, _, _ = load_camera_preset(name)
        assert (r["width_px"], r["height_px"], r["fov_deg"]) == (cam.width_px, cam.height_px, cam.fov_deg)
        assert choose_mag_limit(10, cam) == (r["mag_limit"], f"preset {name}")
    odd = Camera(width_px=800, height_px=600, fov_deg=9.3)
    assert choose_mag_limit(30, odd) == (auto_mag_limit(30, odd), "auto")


def test_coincidence_probability():
    area = 1024 * 768
    # a true solution: many stars within a pixel
    assert coincidence_probability(60, 38, 50, 1.0, area) < 1e-100
    # a chance one: a few matches at a few pixels among dense stars and points
    assert coincidence_probability(59, 7, 48, 6.6, area) > 1e-4
    assert coincidence_probability(60, 5, 48, 3.8, area) > 1e-4
    assert coincidence_probability(10, 0, 10, 1.0, area) == 1.0


@pytest.mark.slow
def test_random_point_sets_are_not_identified():
    """Random points in a frame, solved as real frames are (deep catalog, improved mode): none accepted."""
    rng = np.random.default_rng(3)
    cam = Camera(width_px=1024, height_px=768, fov_deg=11.4)
    frames = [Frame(np.arange(n).astype(str), rng.uniform([0, 0], [1023, 767], (n, 2)))
              for n in (20, 40, 60) * 4]
    sols = Solver(cam, catalog="hipparcos", mag_limit=7.5, capacity=64).solve_many(frames)
    assert not any(s.summary["identified"] for s in sols)
    assert all((s.labels == -1).all() for s in sols)


# ------------------------------------------------------------------------------- the real frames


@pytest.mark.slow
@pytest.mark.skipif(not REAL.is_dir(), reason="../shared/data/real_frames is not here")
def test_real_frames_with_only_catalog_and_fov(tmp_path, capsys):
    """The development frames, with only --catalog hipparcos and a FOV 2 % off: every ESA frame and
    every openstartracker frame solved; the openstartracker labels agree with astrometry.net's."""
    from mvdt_jax.wcs import read_astrometry_net

    esa = sorted(str(p) for p in (REAL / "esa_tetra3").glob("*.tiff"))
    assert cli.main(["identify", *esa, "--catalog", "hipparcos", "--fov", str(11.4 * 1.02), "--json"]) == 0
    docs = json.loads(capsys.readouterr()[0])
    assert len(docs) == 4 and all(d["identified"] and d["n_identified"] >= 30 for d in docs)
    ost = sorted(str(p) for p in (REAL / "openstartracker").glob("img*.png"))
    assert cli.main(["identify", *ost, "--catalog", "hipparcos", "--fov", str(6.1 * 0.98), "--json"]) == 0
    docs = json.loads(capsys.readouterr()[0])
    cat = mj.load_catalog("hipparcos", mag_limit=8.0)
    for d, path in zip(docs, ost, strict=True):
        assert d["identified"] and not d["mirrored"]
        an = read_astrometry_net(path.replace(".png", ".wcs"), path.replace(".png", ".corr"))
        xy = np.array([[s["x_px"], s["y_px"]] for s in d["stars"]])
        lab = np.array([s["star_id"] for s in d["stars"]])
        for (fx, fy), (ra, dec) in zip(an.field_xy_px, an.index_radec_deg, strict=True):
            i = int(np.argmin(np.hypot(xy[:, 0] - fx, xy[:, 1] - fy)))
            if np.hypot(*(xy[i] - (fx, fy))) < 2 and lab[i] >= 0:
                v = cat.unit_vectors[cat.index_of(np.array([lab[i]]))[0]]
                sep = np.degrees(np.arccos(np.clip(v @ mj.geometry.radec_to_unit(ra, dec), -1, 1))) * 3600
                assert sep < 10.0  # the same star as astrometry.net's
