"""Centroid file reader/writer and the ``identify`` command line (in-process, plus one subprocess run)."""

import argparse
import csv
import io
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import mvdt_jax as mj
from mvdt_jax import cli
from mvdt_jax.catalog import contest_data_dir
from mvdt_jax.geometry import radec_to_unit
from mvdt_jax.io import CentroidFileError, read_centroids, write_identification_csv

XINGTU01 = contest_data_dir() / "star_maps" / "xingtu01.csv"
GOOD_ROWS = [("A1", 10.5, 20.25), ("A2", 100.0, 200.0), ("A3", 300.125, 40.0), ("A4", 250.0, 480.5),
             ("A5", 50.0, 350.0)]


def write(tmp_path, name, text, mode="w"):
    p = tmp_path / name
    if mode == "wb":
        p.write_bytes(text)
    else:
        p.write_text(text, encoding="utf-8")
    return p


def good_text(sep=",", header=True, newline="\n"):
    lines = [sep.join(("point_id", "x_px", "y_px"))] if header else []
    lines += [sep.join((pid, repr(x), repr(y))) for pid, x, y in GOOD_ROWS]
    return newline.join(lines) + newline


def run_cli(capsys, *args):
    rc = cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def parse_table(out):
    """The CSV table of a plain run: the lines that are not '# ' summary lines."""
    table = "".join(ln for ln in out.splitlines(True) if not ln.startswith("#"))
    return list(csv.DictReader(io.StringIO(table)))


# ------------------------------------------------------------------------ reader


@pytest.mark.parametrize("text", [
    good_text(","), good_text(" "), good_text("\t"), good_text(", "), good_text(",", header=False),
    good_text(" ", header=False), good_text(",", newline="\r\n"), "\ufeff" + good_text(","),
    "# centroids of frame 7\n\n" + good_text(",") + "\n# end\n",
    "id x y\n" + good_text(" ", header=False),
    "POINT_ID,X_PX,Y_PX,magnitude\n" + "".join(f"{p},{x},{y},5.0\n" for p, x, y in GOOD_ROWS),
    "p,u,v\n" + good_text(",", header=False),  # three unknown names: positional (id, x, y)
], ids=["comma", "space", "tab", "comma-space", "no-header", "no-header-space", "crlf", "bom", "comments",
        "short-names", "extra-column", "unknown-names"])
def test_read_good_variants(tmp_path, text):
    ids, xy = read_centroids(write(tmp_path, "m.csv", text))
    assert ids.tolist() == [r[0] for r in GOOD_ROWS]
    assert xy.dtype == np.float64 and xy.shape == (len(GOOD_ROWS), 2)
    np.testing.assert_array_equal(xy, [[r[1], r[2]] for r in GOOD_ROWS])


def test_read_bundled_contest_map():
    ids, xy = read_centroids(XINGTU01)
    assert len(ids) == 15 and ids[0] == "A01"
    np.testing.assert_allclose(xy[0], [22.64, 489.48])


BAD_FILES = {
    # name: (file content, fragments the one-line message must hold; "{f}" = the file path)
    "missing-column": (good_text() + "A9,12.0\n", ["{f}", "line 7", "missing column"]),
    "missing-column-space": (good_text(" ", header=False).replace("A3 300.125 40.0", "A3 300.125"),
                             ["{f}", "line 3", "missing column"]),
    "header-missing-column": ("point_id,x_px\nA1,1\nA2,2\nA3,3\nA4,4\n", ["{f}", "line 1", "y_px"]),
    "non-number": (good_text().replace("300.125", "3OO.125"), ["{f}", "line 4", "x_px", "'3OO.125'",
                                                                "not a number"]),
    "non-number-y": (good_text().replace("480.5", "480.5px"), ["{f}", "line 5", "y_px", "not a number"]),
    "nan": (good_text().replace("480.5", "nan"), ["{f}", "line 5", "y_px", "not finite"]),
    "inf": (good_text().replace("10.5", "-inf"), ["{f}", "line 2", "x_px", "not finite"]),
    "fewer-than-4": ("point_id,x_px,y_px\nA,1,2\nB,3,4\nC,5,6\n", ["{f}", "only 3 point", "at least 4"]),
    "header-only": ("point_id,x_px,y_px\n", ["{f}", "only 0 point"]),
    "duplicate-id": (good_text() + "A2,5,6\n", ["{f}", "line 7", "duplicate point_id 'A2'", "line 3"]),
    "empty": ("", ["{f}", "empty"]),
    "blank-lines-only": ("\n\n   \n# just a comment\n", ["{f}", "empty"]),
    "extra-column": (good_text() + "A9,1,2,3\n", ["{f}", "line 7", "extra column"]),
    "mixed-separators": (good_text() + "A9 1 2\n", ["{f}", "line 7", "mixed separators"]),
    "empty-id": (good_text() + ",1,2\n", ["{f}", "line 7", "empty point_id"]),
}


@pytest.mark.parametrize("name", list(BAD_FILES))
def test_bad_file_reader_message(tmp_path, name):
    text, fragments = BAD_FILES[name]
    p = write(tmp_path, f"{name}.csv", text)
    with pytest.raises(CentroidFileError) as exc:
        read_centroids(p)
    msg = str(exc.value)
    assert "\n" not in msg
    for frag in fragments:
        assert frag.format(f=p) in msg, (frag, msg)
    assert isinstance(exc.value, ValueError)


def test_unreadable_paths(tmp_path):
    binary = write(tmp_path, "bin.csv", b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe", "wb")
    for p, frag in [(tmp_path / "nope.csv", "no such file"), (tmp_path, "directory"),
                    (binary, "not a text file")]:
        with pytest.raises(CentroidFileError, match=frag) as exc:
            read_centroids(p)
        assert str(p) in str(exc.value)


@pytest.mark.parametrize("name", ["missing-column", "non-number", "fewer-than-4", "duplicate-id", "empty",
                                  "nan", "header-missing-column"])
def test_bad_file_cli_one_error_line_exit_2(tmp_path, capsys, name):
    p = write(tmp_path, f"{name}.csv", BAD_FILES[name][0])
    rc, out, err = run_cli(capsys, "identify", p, "--fov", 12)
    assert rc == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(p) in lines[0]
    assert "Traceback" not in err


def test_bad_path_and_options_cli(tmp_path, capsys):
    good = write(tmp_path, "good.csv", good_text())
    for args in (["identify", tmp_path / "missing.csv", "--fov", 12],
                 ["identify", good, "--fov", -3],
                 ["identify", good, "--fov", 12, "--lam", 0],
                 ["identify", good, "--fov", 12, "--lam", "ten"],
                 ["identify", good, "--fov", 12, "--width-px", 0],
                 ["identify", good, "--fov", 12, "--height-px", -5],
                 ["identify", good, "--fov", 12, "--mag-limit", 40],
                 ["identify", good, "--fov", 12, "--catalog", "contest2019", "--mag-limit", 7],
                 ["identify", good, "--fov", 12, "--centre-px", "nan", 3],
                 ["identify", tmp_path / "*.nothing", "--fov", 12]):
        rc, out, err = run_cli(capsys, *args)
        assert rc == 2 and len(err.strip().splitlines()) == 1 and err.startswith("error: "), (args, err)


# ------------------------------------------------------------------------ writer


def test_write_identification_csv_round_trip(tmp_path):
    p = tmp_path / "out.csv"
    ids = np.array(["a", "b", "c"])
    xy = np.array([[1.0, 2.0], [3.5, 4.25], [5.0, 6.0]])
    write_identification_csv(p, ids, xy, np.array([7, -1, 9]), np.array([10.0, 11.0, np.nan]),
                              np.array([-5.0, 1.0, np.nan]), np.array([0.5, np.nan, 2.25]))
    rows = list(csv.reader(p.open()))
    assert rows[0] == ["point_id", "x_px", "y_px", "star_id", "ra_deg", "dec_deg", "residual_arcsec"]
    assert rows[1] == ["a", "1.000", "2.000", "7", "10.000000", "-5.000000", "0.50"]
    assert rows[2] == ["b", "3.500", "4.250", "-1", "11.000000", "1.000000", ""]
    assert rows[3] == ["c", "5.000", "6.000", "9", "", "", "2.25"]
    # the output is itself a valid centroid file
    ids2, xy2 = read_centroids(write(tmp_path, "again.csv", p.read_text() + "d,1,1,-1,,,\n"))
    assert ids2.tolist() == ["a", "b", "c", "d"]
    buf = io.StringIO()
    write_identification_csv(buf, ids, xy, [-1, -1, -1], [np.nan] * 3, [np.nan] * 3, [np.nan] * 3)
    assert buf.getvalue().splitlines()[1] == "a,1.000,2.000,-1,,,"


# ------------------------------------------------------------------------ identify: good maps


@pytest.mark.slow
def test_cli_contest_map_json_out_plot(tmp_path, capsys):
    out_csv, png = tmp_path / "ids.csv", tmp_path / "map.png"
    rc, out, err = run_cli(capsys, "identify", XINGTU01, "--catalog", "contest2019", "--fov", 12,
                           "--width-px", 512, "--mode", "faithful", "--out", out_csv, "--plot", png, "--json")
    assert rc == 0, err
    res = json.loads(out)
    assert res["identified"] and res["plausible"] and res["mode"] == "faithful"
    assert res["n_points"] == 15 and res["n_identified"] >= 10
    a = res["attitude"]
    assert abs(a["fitted_fov_deg"] - 12.0) < 0.01
    assert a["rms_arcsec"] < 5.0 and a["n_used"] == res["n_identified"]
    assert abs(a["ra_deg"] - 109.6) < 0.01 and abs(a["dec_deg"] - 34.5) < 0.01  # the map's pointing
    assert abs(np.linalg.norm(a["quaternion_xyzw"]) - 1) < 1e-6
    rows = list(csv.DictReader(out_csv.open()))
    assert [r["point_id"] for r in rows] == [s["point_id"] for s in res["stars"]]
    assert [int(r["star_id"]) for r in rows] == [s["star_id"] for s in res["stars"]]
    for r in rows:  # every point gets its ray's RA/Dec; only identified ones a residual
        assert r["ra_deg"] != "" and r["dec_deg"] != ""
        assert (r["residual_arcsec"] != "") == (int(r["star_id"]) >= 0)
    # the identified points' rays point at their catalog stars
    cat = mj.load_catalog("contest2019")
    lab = np.array([int(r["star_id"]) for r in rows])
    ok = lab >= 0
    rays = radec_to_unit([float(r["ra_deg"]) for r in rows], [float(r["dec_deg"]) for r in rows])[ok]
    star = cat.unit_vectors[cat.index_of(lab[ok])]
    sep = np.degrees(np.arccos(np.clip(np.sum(rays * star, -1), -1, 1))) * 3600
    assert sep.max() < 10.0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_cli_plain_output_table_on_stdout(capsys):
    rc, out, err = run_cli(capsys, "identify", XINGTU01, "--fov", 12, "--mode", "faithful")
    assert rc == 0, err
    summary = [ln for ln in out.splitlines() if ln.startswith("# ")]
    assert any("boresight RA" in ln for ln in summary) and any("fitted FOV" in ln for ln in summary)
    assert any("frame 512 x 512 px" in ln for ln in summary)  # the contest data set's frame
    assert any("mirrored data set" in ln for ln in summary)  # recognised by its content
    rows = parse_table(out)
    assert len(rows) == 15 and list(rows[0]) == ["point_id", "x_px", "y_px", "star_id", "ra_deg", "dec_deg",
                                                 "residual_arcsec"]


def test_cli_parity_of_the_contest_map_and_its_mirror(tmp_path, capsys):
    """xingtu01 is a mirrored data set: its rows flipped (y -> 512 - y) make a physical frame, which the
    defaults identify with the same stars; the map itself, once it is not recognised as the contest
    file, is not identified as physical, and is with --parity mirrored or auto."""
    ids, xy = read_centroids(XINGTU01)
    flipped = write(tmp_path, "physical.csv", "point_id x_px y_px\n" + "".join(
        f"{i} {float(x)!r} {512.0 - float(y)!r}\n" for i, (x, y) in zip(ids, xy, strict=True)))
    renamed = write(tmp_path, "other.csv", "point_id x_px y_px\n" + "".join(  # other bytes: not recognised
        f"{i} {float(x)!r} {float(y)!r}\n" for i, (x, y) in zip(ids, xy, strict=True)))
    common = ["--catalog", "contest2019", "--fov", 12, "--width-px", 512, "--height-px", 512,
              "--centre-px", 256, 256, "--json"]
    _, out_contest, _ = run_cli(capsys, "identify", XINGTU01, *common)
    rc, out_phys, err = run_cli(capsys, "identify", flipped, *common)
    assert rc == 0, err
    contest, phys = json.loads(out_contest), json.loads(out_phys)
    assert contest["parity"] == "mirrored" and contest["mirrored"] and phys["parity"] == "physical"
    assert phys["identified"] and not phys["mirrored"] and not phys["attitude"]["mirrored"]
    assert [s["star_id"] for s in phys["stars"]] == [s["star_id"] for s in contest["stars"]]
    for k in ("ra_deg", "dec_deg", "fitted_fov_deg"):
        assert abs(phys["attitude"][k] - contest["attitude"][k]) < 1e-3, k
    _, out, _ = run_cli(capsys, "identify", renamed, *common)
    res = json.loads(out)
    assert not res["identified"] and all(s["star_id"] == -1 for s in res["stars"])
    for parity in ("mirrored", "auto"):
        _, out, _ = run_cli(capsys, "identify", renamed, *common, "--parity", parity)
        res = json.loads(out)
        assert res["identified"] and res["mirrored"] and res["attitude"]["mirrored"], parity
        assert [s["star_id"] for s in res["stars"]] == [s["star_id"] for s in contest["stars"]]


@pytest.fixture(scope="module")
def synthetic_map(db12):
    """A sensor-protocol frame (512 px, 12 deg, 0.3 px noise) with 8-16 stars and known truth."""
    maps = mj.simulate(db12, 7, n_maps=16, protocol="sensor", width_px=512, noise_px=0.3)
    n_valid = np.asarray(maps.valid).sum(1)
    b = int(np.flatnonzero((n_valid >= 8) & (n_valid <= 16))[0])
    n = int(n_valid[b])
    f_px = float(maps.info["f_px"][b])
    true_fov = float(np.degrees(2 * np.arctan(256.0 / f_px)))
    return (np.asarray(maps.xy[b, :n], np.float64), np.asarray(maps.truth[b, :n]),
            np.asarray(maps.info["boresight"][b], np.float64), true_fov)


def test_cli_synthetic_sensor_map_truth(tmp_path, capsys, synthetic_map):
    xy, truth, boresight, true_fov = synthetic_map
    p = write(tmp_path, "synthetic.csv", "point_id,x_px,y_px\n" + "".join(
        f"S{i:02d},{x:.3f},{y:.3f}\n" for i, (x, y) in enumerate(xy)))
    # the simulator's optical axis is at (W/2, H/2) of its coordinates (0 = the frame's edge)
    rc, out, err = run_cli(capsys, "identify", p, "--catalog", "contest2019", "--fov", 12, "--width-px", 512,
                           "--centre-px", 256, 256, "--mode", "faithful", "--json")
    assert rc == 0, err
    res = json.loads(out)
    labels = np.array([s["star_id"] for s in res["stars"]])
    assert res["identified"] and np.mean(labels == truth) >= 0.9
    assert np.all(labels[labels >= 0] == truth[labels >= 0])  # no wrong id
    a = res["attitude"]
    assert abs(a["fitted_fov_deg"] - true_fov) < 0.01  # 0.3 px noise over 512 px
    bore = radec_to_unit(a["ra_deg"], a["dec_deg"])
    assert np.degrees(np.arccos(np.clip(bore @ (boresight / np.linalg.norm(boresight)), -1, 1))) * 3600 < 30.0
    assert a["rms_px"] < 1.0


def test_cli_unidentifiable_map_exit_0_all_minus_one(tmp_path, capsys):
    # six collinear points: no attitude can be checked on them, whatever the matcher says
    xs, ys = np.linspace(50, 450, 6), np.linspace(60, 300, 6)
    p = write(tmp_path, "line.csv", "".join(f"L{i},{x},{y}\n" for i, (x, y) in enumerate(zip(xs, ys,
                                                                                               strict=True))))
    out_csv = tmp_path / "line_ids.csv"
    rc, out, err = run_cli(capsys, "identify", p, "--catalog", "contest2019", "--fov", 12, "--width-px", 512,
                           "--mode", "faithful", "--out", out_csv, "--plot", tmp_path / "line.png")
    assert rc == 0, err
    assert any("not identified" in ln for ln in out.splitlines())
    rows = list(csv.DictReader(out_csv.open()))
    assert [r["star_id"] for r in rows] == ["-1"] * 6
    assert all(r["ra_deg"] == "" and r["residual_arcsec"] == "" for r in rows)
    assert (tmp_path / "line.png").stat().st_size > 0


def test_cli_default_mode_is_improved(monkeypatch, tmp_path, capsys):
    """The CLI's default identifier is improved MVDT-SI through the cascade (its labels)."""
    from mvdt_jax import frames

    seen = []
    real = frames.solve

    def spy(identifier, *args, **kw):
        seen.append(identifier)
        return real(identifier, *args, **kw)

    monkeypatch.setattr(frames, "solve", spy)  # the frame pipeline's one call into the identifier
    rc, out, err = run_cli(capsys, "identify", XINGTU01, "--fov", 12, "--width-px", 512, "--json")
    assert rc == 0, err
    assert err.strip() == ""  # no notice: improved mode exists, nothing falls back
    res = json.loads(out)
    assert len(seen) == 1 and isinstance(seen[0], mj.Cascade) and seen[0].improved.mode == "improved"
    assert res["mode"] == "improved" and "mode_requested" not in res
    assert res["identified"] and res["n_identified"] == res["n_points"] == 15


def test_cli_unwritable_output(tmp_path, capsys):
    rc, out, err = run_cli(capsys, "identify", XINGTU01, "--fov", 12, "--mode", "faithful",
                           "--out", tmp_path / "no" / "such" / "dir.csv")
    assert rc == 2 and err.startswith("error: cannot write") and len(err.strip().splitlines()) == 1
    assert out == ""  # refused before the work


def test_guess_width():
    assert cli.guess_width_px(np.array([[22.6, 489.5]])) == 512
    assert cli.guess_width_px(np.array([[2.6, 513.7]])) == 512  # xingtu03 has a point just outside
    assert cli.guess_width_px(np.array([[1000.0, 20.0]])) == 1024


def test_cli_subprocess_exit_code_no_traceback(tmp_path):
    bad = write(tmp_path, "bad.csv", good_text().replace("100.0", "1OO"))
    proc = subprocess.run([sys.executable, "-m", "mvdt_jax", "identify", str(bad), "--fov", "12"],
                          capture_output=True, text=True, timeout=120, cwd=Path(__file__).parent.parent)
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert proc.stderr.strip().splitlines() == [
        f"error: {bad}: line 3: x_px '1OO' is not a number"]


def test_demo_subcommand_is_wired(monkeypatch):
    seen = {}
    monkeypatch.setattr(cli, "_demo", lambda args: seen.update(vars(args)) or 0)
    assert cli.main(["demo", "--n-maps", "3", "--protocol", "sensor", "--lam", "10"]) == 0
    assert seen["n_maps"] == 3 and seen["protocol"] == "sensor" and seen["lam"] == "10"
    assert seen["fov"] == 12.0 and seen["catalog"] == "contest2019" and seen["sigma"] == 0
    from mvdt_jax.__main__ import main as module_main

    assert module_main is cli.main


def _help_texts():
    """The --help text of the program and of each subcommand, as argparse prints them."""
    p = cli.build_parser()
    subs = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    return {"": p.format_help(), **{name: sp.format_help() for name, sp in subs.choices.items()}}


def test_help_is_plain_text():
    texts = _help_texts()
    assert set(texts) == {"", "demo", "identify"}
    for name, text in texts.items():
        assert "`" not in text, name  # ``literal`` / `role`
        assert not re.search(r":(func|class|mod|meth|attr|ref):", text), name
        assert "**" not in text, name
    assert "demo" in texts[""] and "identify" in texts[""] and "exit status" in texts[""]
    for name in ("demo", "identify"):  # every option says what it is
        p = cli.build_parser()
        subs = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
        missing = [a.dest for a in subs.choices[name]._actions if not a.help]
        assert missing == [], (name, missing)


def test_compilation_cache_dir(monkeypatch, tmp_path):
    monkeypatch.setenv("MVDT_JAX_CACHE_DIR", str(tmp_path / "c"))
    assert cli.compilation_cache_dir() == str(tmp_path / "c")
    for off in ("", "0"):
        monkeypatch.setenv("MVDT_JAX_CACHE_DIR", off)
        assert cli.compilation_cache_dir() is None
    monkeypatch.delenv("MVDT_JAX_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cli.compilation_cache_dir() == str(tmp_path / "xdg" / "mvdt_jax" / "xla")


@pytest.mark.slow
def test_cli_keeps_compiled_kernels_between_runs(tmp_path, monkeypatch, capsys):
    """A run writes XLA's compiled kernels to the cache folder (a second run loads them instead of
    compiling, docs/CLI.md); ``--no-cache`` writes nothing. The ``--no-cache`` run is in-process (its
    kernels come from the test run's cache; ``compile_cache.enable`` is recorded, not called, so this
    process keeps that cache); the other is a fresh process with an empty cache folder."""
    import os

    from mvdt_jax import compile_cache

    cache = tmp_path / "cache"
    cmd = ["identify", str(XINGTU01), "--fov", "12", "--out", str(tmp_path / "o.csv")]
    asked = []
    monkeypatch.setenv("MVDT_JAX_CACHE_DIR", str(cache))
    monkeypatch.setattr(compile_cache, "enable", asked.append)
    assert cli.main(cmd + ["--no-cache"]) == 0, capsys.readouterr()[1]
    assert asked == [None] and not cache.exists()  # neither kernels nor databases kept
    monkeypatch.undo()
    env = {**os.environ, "MVDT_JAX_CACHE_DIR": str(cache)}
    on = subprocess.run([sys.executable, "-m", "mvdt_jax", *cmd], env=env, capture_output=True, text=True,
                        timeout=300)
    assert on.returncode == 0, on.stderr
    assert len(list(cache.iterdir())) > 0
    assert (tmp_path / "o.csv").read_text().count("\n") > 5
