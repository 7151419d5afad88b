"""The experiment layer: every config composes against its schema, bad values stop with one line, the
sweep command writes records, tables and figures, a resumed run recomputes nothing, the committed
records keep their names, the report picks up any record."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hydra import compose, initialize_config_dir

import mvdt_jax as mj
from experiments import compare, grid, records, report, schema, sweep

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
SWEEP = ROOT / "experiments" / "sweep.py"

TINY = ["fov=12", "n_maps=8", "batch_size=8", "sigma=[0,1]", "phi=[0,2]", "progress=false"]


def compose_cfg(overrides, name="config"):
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF), job_name="test"):
        return compose(name, overrides=list(overrides))


def one_line_error(capsys, app, argv) -> str:
    """The command ``app`` (sweep or compare) on ``argv`` in this process: exit status 2 and one line on
    stderr, returned."""
    with pytest.raises(SystemExit) as exit_:
        app.cli(list(argv))
    err = capsys.readouterr().err
    assert exit_.value.code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: invalid") and "Traceback" not in err, err
    return lines[0]


# ---------------------------------------------------------------------------------------------- configs

def test_every_config_composes():
    primaries = sorted(p.stem for p in CONF.glob("*.yaml"))
    assert {"config", "compare"} <= set(primaries)
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF), job_name="test"):
        for name in primaries:
            cfg = compose(name, return_hydra_config=True)
            assert cfg.hydra.launcher is not None
        groups = ("catalog", "algorithm", "grid", "camera")
        options = [(g, o) for g in groups for o in schema.group_options(g)]
        assert len(options) >= 2 + 2 + 5 + 3
        for group, option in options:  # every option of every group composes and validates
            s = sweep.validate(compose("config", overrides=[f"{group}={option}"]))
            assert s.cells and s.records_dir.is_absolute()
        s = sweep.validate(compose("config", overrides=["catalog=hipparcos", "algorithm=svst", "grid=fig9"]))
        assert s.catalog == "hipparcos" and s.catalog_options == {"mag_limit": 6.0} and len(s.cells) == 11
        cfg = compose("config", return_hydra_config=True)
        assert cfg.hydra.launcher._target_.endswith("JoblibLauncher") and cfg.hydra.launcher.n_jobs == 1
        assert "outputs" in cfg.hydra.run.dir and "multirun" in cfg.hydra.sweep.dir
        # another launcher (submitit_slurm on a cluster) replaces the whole launcher node
        cfg = compose("config", overrides=["hydra/launcher=basic"], return_hydra_config=True)
        assert cfg.hydra.launcher._target_.endswith("BasicLauncher")


def test_defaults_and_presets():
    s = sweep.validate(compose_cfg([]))
    (job,) = s.jobs
    assert (s.fovs, job.lambda_label, job.mode, s.protocols) == ((12.0,), "N", "faithful", ("paper",))
    assert s.n_maps == 1000 and job.n_maps == 1000
    assert (job.id, job.name, s.experiment) == ("mvdt_faithful", "MVDT-SI", "sweep")
    assert s.cells == tuple((a, b) for a in range(3) for b in range(3))  # Table 3's block
    fig9 = sweep.validate(compose_cfg(["grid=fig9", "fov=16"])).cells
    assert len(fig9) == 11 and all(a == 0 or b == 0 for a, b in fig9) and (5, 0) in fig9 and (0, 5) in fig9
    (svst,) = sweep.validate(compose_cfg(["algorithm=svst"])).jobs
    assert svst.lambda_label == 1 and svst.mode is None and svst.name == "SVST-SI" and svst.id == "svst_si"
    assert sweep.validate(compose_cfg(["lambda=10", "sigma=3", "phi=[1,0]"])).cells == ((3, 0), (3, 1))
    (imp,) = sweep.validate(compose_cfg(["mode=improved", "lambda=n"])).jobs
    assert imp.id == "mvdt_improved" and imp.lam is None and imp.lambda_label == "N"
    c = compare.validate(compose_cfg([], "compare"))
    peers = [(j.id, j.order, j.n_maps) for j in c.jobs if j.family == "peer"]
    assert ("cedar", "brightest", 100) in peers and ("tetra3rs", "random", 200) in peers
    assert c.experiment == "compare" and c.protocols == ("paper", "sensor") and c.fovs == (12.0, 16.0)


@pytest.mark.parametrize("argv, key", [
    ("fov=-1", "fov"), ("lambda=0", "lambda"), ("lambda=foo", "lambda"), ("catalog=foo", "catalog"),
    ("mode=fast", "mode"), ("-m fov=12,-3", "fov"), ("fov=12,-3", "fov"),
    ("lambda=N algorithm=svst", "lambda"),
    ("compilation_cache=[1]", "compilation_cache"), ("n_maps=abc", "n_maps"), ("batch_size=0", "batch_size"),
    ("+algorithm.options.foo=1", "algorithm.options"), ("+algorithm.options.skip_ranks=99", "skip_ranks"),
    ("foo=1", "foo"), ("catalog.foo=1", "catalog.foo"), ("fov=[", "fov"), ("camera=nope", "camera"),
    ("-m mode=faithful,improved fov=12,16 protocol=lab", "protocol"),
    # the camera protocol
    ("protocol=camera grid=depth", "catalog"),
    ("protocol=camera catalog=hipparcos grid=depth sigma=[1]", "sigma"),
    ("protocol=camera catalog=hipparcos grid=depth camera.centroid_noise_px=-1", "camera"),
    ("protocol=camera catalog=hipparcos grid=depth depths=[40]", "depths"),
    ("protocol=camera catalog=hipparcos grid=depth camera.width_px=0", "camera"),
    ("protocol=camera catalog=hipparcos sigma=0 phi=0", "depths"),
    ("protocol=camera catalog=hipparcos sigma=0 phi=[0]", "depths"),
])
def test_bad_values_stop_with_one_line(capsys, tmp_path, argv, key):
    line = one_line_error(capsys, sweep, [*argv.split(), f"results_dir={tmp_path}"])
    # a camera the simulator refuses and a grammar error keep the library's and Hydra's words
    assert key in line and ("allowed" in line or key == "camera" or argv == "fov=[")
    assert not list(tmp_path.rglob("*.json"))


@pytest.mark.parametrize("argv, key", [
    ("algorithms=[gmv,astrometry]", "algorithms"), ("protocols=[lab]", "protocols"), ("cells=[[0]]", "cells"),
    ("+n_maps_for.foo=3", "n_maps_for"), ("peer_orders=[faintest]", "peer_orders"), ("fovs=[95]", "fovs"),
    ("catalog=foo", "catalog"), ("latency_repeats=-1", "latency_repeats"),
    ("protocols=[camera] camera.width_px=0", "camera"), ("protocols=[camera] depths=[]", "depths"),
    ("protocols=[camera] limits=[40]", "limits"),
])
def test_compare_bad_values_stop_with_one_line(capsys, argv, key):
    assert key in one_line_error(capsys, compare, argv.split())


def test_validate_in_process():
    with pytest.raises(sweep.ConfigError, match="lambda"):
        sweep.validate(compose_cfg(["lambda=0"]))
    with pytest.raises(sweep.ConfigError, match="batch_size"):
        sweep.validate(compose_cfg(["batch_size=0"]))
    assert schema.lambda_value("n") is None and schema.lambda_value("10") == 10
    runs = schema.check_overrides("config", ["-m", "fov=12,16", "lambda=N,10", "hydra.launcher.n_jobs=2"])
    assert sorted((r.fovs[0], str(r.jobs[0].lambda_label)) for r in runs) == [
        (12.0, "10"), (12.0, "N"), (16.0, "10"), (16.0, "N")]


def test_what_each_identifier_is_told():
    """The camera rules of the runner: MVDT-SI never gets the focal length on paper maps and sensor
    frames, gets the sensor frame's centre (SVST-SI not); baselines and peers get the true camera; on
    camera frames MVDT-SI gets what a real camera knows."""
    sensor = mj.Camera(width_px=1024, fov_deg=12.0, centre_px=(512.0, 512.0))
    paper = mj.Camera(focal_px=np.array([3000.0, 3100.0]))
    mv, sv, gmv = (grid.Job(i, "x", 8) for i in ("mvdt_improved", "svst_si", "gmv"))
    assert grid.told(mv, "sensor", sensor).focal is None
    assert grid.told(mv, "sensor", sensor).centre == (512, 512)
    assert grid.told(sv, "sensor", sensor).centre is None
    assert grid.told(mv, "paper", paper).focal is None and grid.told(gmv, "paper", paper) == paper
    assert grid.told(gmv, "sensor", sensor) == sensor and grid.told(mv, "camera", sensor) == sensor


def test_committed_records_keep_their_names():
    """Every committed record's file name is what the runner names its cell (a re-run finds and skips
    it), rebuilt from the record's own fields."""
    n = 0
    for folder in ("sweep", "compare"):
        for p in sorted((ROOT / "results" / "records" / folder).glob("*.json")):
            r = json.loads(p.read_text())
            opts = dict(r.get("options") or {})
            order = opts.pop("order", None) if r["experiment"] == "compare" else None
            ident = next(k for k, v in mj.IDENTIFIERS.items() if k != "mvdt_cascade"
                         and v.name == r["algorithm"] and grid.MODES.get(k) == r["mode"])
            lam = None if r.get("lambda") in ("N", None) else int(r["lambda"])
            job = grid.Job(ident, r["algorithm"], r["n_maps"], lam=lam, options=opts, order=order)
            run = grid.Run(r["experiment"], (job,), (r["protocol"],), (r["fov_deg"],), (), r["n_maps"], 1,
                           r["seed"], r["catalog"], ROOT, ROOT, sky_mag=r.get("sky_mag", 9.0),
                           catalog_options=r.get("catalog_options") or {})
            if r["protocol"] == "camera":
                cell = grid.Cell("camera", r["fov_deg"], depth=r["catalog_mag_limit"],
                                 limit=r["detect_limit"])
            else:
                cell = grid.Cell(r["protocol"], r["fov_deg"], r["sigma"], r["phi"])
            assert grid.record_name(run, job, cell, r.get("camera")) == p.stem
            n += 1
    assert n >= 800


# ---------------------------------------------------------------------------------------------- sweep

@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The one real command line: a tiny multirun sweep (one job, through the joblib launcher) that
    writes records, tables and figures, with its own compilation cache (in this process the cache would
    stay on for the rest of the session)."""
    out = tmp_path_factory.mktemp("sweep")
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])  # this checkout's modules
    cmd = [sys.executable, str(SWEEP), "-m", *TINY, f"results_dir={out}", f"compilation_cache={out}/xla",
           f"hydra.sweep.dir={out}/multirun"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=ROOT, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    return out


@pytest.mark.slow
def test_sweep_writes_records_tables_figures(tiny):
    recs = records.load_records(tiny / "records" / "sweep")
    assert sorted((r["sigma"], r["phi"]) for r in recs) == [(0, 0), (0, 2), (1, 0), (1, 2)]
    for r in recs:
        assert r["experiment"] == "sweep" and r["n_maps"] == 8 and r["lambda"] == "N" and r["fov_deg"] == 12.0
        assert 0 <= r["star_accuracy_lo"] <= r["star_accuracy"] <= r["star_accuracy_hi"] <= 1
        assert r["time_per_map_s"] > 0 and r["compile_s"] >= 0 and r["db_bytes"] > 0
        assert r["compilation_cache"] is True and r["batch_size"] == 8 and r["n_batches"] == 1
        for k in ("jax_version", "numpy_version", "device", "git_commit", "seed", "library_sha1"):
            assert k in r
    committed = json.loads(next((ROOT / "results" / "records" / "sweep").glob("MVDT-SI_faithful_paper_*"))
                           .read_text())
    assert set(recs[0]) == set(committed) | {"compilation_cache"}  # the sweep's record fields

    assert len(list((tiny / "xla").iterdir())) > 0  # the compiled kernels were kept for a re-run
    t1 = pd.read_csv(tiny / "tables" / "table1_fov12.csv")
    ours = t1[t1["algorithm"] == "MVDT-SI faithful λ=N"].iloc[0]
    assert ours["n_maps"] == 8 and 0 <= ours["star_accuracy_pct"] <= 100
    assert ours["paper_star_accuracy_pct"] == 99.75
    assert "SVST-SI (paper only)" in set(t1["algorithm"])  # the paper's rows are always listed
    t3 = pd.read_csv(tiny / "tables" / "table3_sigma_phi.csv")
    assert len(t3) == 4
    assert t3.set_index(["sigma", "phi"]).loc[(1, 2), "paper_star_accuracy_pct"] == 99.52
    for name in ("table1_fov12.md", "table2_fov16.md", "table3_sigma_phi.md"):
        assert (tiny / "tables" / name).read_text().startswith("# Table")
    assert len(pd.read_csv(tiny / "tables" / "fig9_fov12.csv")) == 4

    import matplotlib.image

    img = matplotlib.image.imread(tiny / "figures" / "fig9_fov12.png")
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200


@pytest.mark.slow
def test_resumed_sweep_recomputes_nothing(tiny, caplog):
    before = {p: p.stat().st_mtime_ns for p in (tiny / "records" / "sweep").glob("*.json")}
    with caplog.at_level(logging.INFO, logger="grid"):
        recs = sweep.run_sweep(compose_cfg([*TINY, f"results_dir={tiny}", "report=false"]))
    assert "4 already done, 0 to run" in caplog.text and len(recs) == 4
    assert {p: p.stat().st_mtime_ns for p in (tiny / "records" / "sweep").glob("*.json")} == before


def _fake_measure(calls):
    def fake(run, solver, cell, maps):
        calls.append((cell.sigma, cell.phi))
        n = solver.job.n_maps
        return grid.Measured(labels=np.asarray(maps.truth)[:n], wall_s=1e-3, time_per_map_s=1e-3,
                             batch_size=n, batch_times_s=[1e-3], certified=1.0)
    return fake


def _fake_simulate(db, key, n_maps, protocol="paper", sigma=0, phi=0, n_max=None, **kw):
    """Stands in for mj.simulate (no compilation): 30 random points per map, truth = their index."""
    rng = np.random.default_rng(0)
    n = n_max or 40
    valid = np.arange(n)[None, :].repeat(n_maps, 0) < 30
    truth = np.where(valid, np.arange(n)[None, :] + 1, -1).astype(np.int32)
    camera = mj.Camera(focal_px=np.full(n_maps, 3000.0))
    return mj.StarMaps(xy=rng.uniform(-1, 1, (n_maps, n, 2)).astype(np.float32), valid=valid, truth=truth,
                       camera=camera, info={})


def test_interrupted_sweep_resumes_only_missing_cells(tmp_path, monkeypatch):
    out = tmp_path / "copy"
    calls = []
    monkeypatch.setattr(grid, "measure", _fake_measure(calls))
    monkeypatch.setattr(mj, "simulate", _fake_simulate)
    cfg = [*TINY, f"results_dir={out}", "report=false"]
    assert len(sweep.run_sweep(compose_cfg(cfg))) == 4 and len(calls) == 4
    files = sorted((out / "records" / "sweep").glob("*.json"))
    files[0].unlink()  # as if the run had stopped before this cell
    kept = {p: p.stat().st_mtime_ns for p in files[1:]}
    calls.clear()
    recs = sweep.run_sweep(compose_cfg(cfg))
    assert len(calls) == 1 and len(recs) == 4
    assert {p: p.stat().st_mtime_ns for p in files[1:]} == kept

    calls.clear()
    sweep.run_sweep(compose_cfg([*cfg, "force=true"]))
    assert sorted(calls) == [(0, 0), (0, 2), (1, 0), (1, 2)]


@pytest.fixture
def fake_library(monkeypatch):
    """mj.solve (as the runner calls it) and mj.simulate replaced by fakes that compile nothing: every
    solve labels nothing; the identifiers and cameras it was given are returned."""
    calls = []

    def fake_solve(ident, db, xy, valid=None, *, camera=None, flux=None, key=None, truth=None):
        calls.append(dict(ident=ident, camera=camera))
        b, n = xy.shape[:2]
        return mj.result.host_solution(np.full((b, n), -1, np.int32), np.zeros(b, bool))

    monkeypatch.setattr(mj, "solve", fake_solve)
    monkeypatch.setattr(mj, "simulate", _fake_simulate)
    return calls


CLEAN_TINY = ["grid=clean", "n_maps=8", "batch_size=8", "progress=false", "report=false"]


def test_svst_cell(tmp_path, fake_library, db12):
    (rec,) = sweep.run_sweep(compose_cfg(["algorithm=svst", *CLEAN_TINY, f"results_dir={tmp_path}"]))
    assert fake_library and all(c["ident"].config == mj.SVST.config for c in fake_library)
    assert all(c["camera"].centre is None and c["camera"].focal is None for c in fake_library)
    assert rec["algorithm"] == "SVST-SI" and rec["lambda"] == 1 and rec["mode"] is None
    assert rec["star_accuracy"] == 0.0 and rec["n_points"] == 8 * 30
    assert 0 < rec["db_bytes"] < db12.nbytes("matching")  # the single-triangle half of the matching arrays
    assert len(list((tmp_path / "records" / "sweep").glob("*.json"))) == 1


def test_improved_mode_goes_through(tmp_path, fake_library):
    cfg = compose_cfg(["mode=improved", "lambda=10", *CLEAN_TINY, f"results_dir={tmp_path}"])
    (rec,) = sweep.run_sweep(cfg)
    assert fake_library and all(c["ident"].mode == "improved" and c["ident"].config.lam == 10
                                for c in fake_library)
    assert rec["mode"] == "improved" and rec["lambda"] == 10
    assert "improved" in next((tmp_path / "records" / "sweep").glob("*.json")).name


def test_identify_refusal_is_one_line(tmp_path, fake_library, monkeypatch, capsys):
    def refuse(*a, **k):
        raise ValueError("mode='improved' is not available yet in this version")
    monkeypatch.setattr(mj, "solve", refuse)
    with pytest.raises(SystemExit) as exit_:  # after Hydra has started the job: the job's one line
        schema.run_job("config", compose_cfg(["mode=improved", *CLEAN_TINY, f"results_dir={tmp_path}"]))
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_.value.code == 2 and len(err) == 1 and "not available yet" in err[0]
    assert not list(tmp_path.rglob("*.json"))


# ---------------------------------------------------------------------------------------------- report

def _record(**kw):
    base = dict(experiment="compare", algorithm="GMV", mode=None, protocol="paper", catalog="contest2019",
                fov_deg=16.0, sigma=0, phi=0, n_maps=100, seed=0, scale_given=True, star_accuracy=0.9,
                star_accuracy_lo=0.88, star_accuracy_hi=0.92, map_success=0.5, map_success_lo=0.4,
                map_success_hi=0.6, wrong_id_rate=0.01, wrong_id_rate_lo=0.0, wrong_id_rate_hi=0.02,
                n_points=3000, time_per_map_s=0.01, latency_s=0.02, compile_s=1.0, db_bytes=10**6,
                device="cpu", git_commit="x", timestamp="2026-01-01T00:00:00")
    base["lambda"] = None
    base.update(kw)
    return base


def test_report_picks_up_other_experiments(tmp_path):
    folder = tmp_path / "records" / "compare"
    for x in range(4):
        records.write_record(folder, f"gmv-false-{x}", _record(sigma=x, star_accuracy=0.9 - 0.1 * x))
        records.write_record(folder, f"gmv-missing-{x}", _record(phi=x, star_accuracy=0.9 - 0.05 * x))
    records.write_record(folder, "gmv-small", _record(n_maps=10, star_accuracy=0.1))  # superseded: fewer maps
    report.build_report(tmp_path)
    t2 = pd.read_csv(tmp_path / "tables" / "table2_fov16.csv")
    row = t2[t2["algorithm"] == "GMV (scale given)"].iloc[0]
    assert row["star_accuracy_pct"] == pytest.approx(90.0) and row["paper_star_accuracy_pct"] == 94.73
    assert "GMV (paper only)" not in set(t2["algorithm"])
    f9 = pd.read_csv(tmp_path / "tables" / "fig9_fov16.csv")
    assert set(f9["axis"]) == {"false_stars", "missing_stars"} and len(f9) == 8
    assert (tmp_path / "figures" / "fig9_fov16.png").stat().st_size > 10_000
    md = (tmp_path / "tables" / "table2_fov16.md").read_text()
    # bold: the better of ours (90.00) and the paper's (94.73) in the row, and the rule is stated
    assert "| GMV (scale given) | 100 | 90.00 [88.00, 92.00] | **94.73** |" in md
    assert "Bold: the higher of our star accuracy and the paper's" in md


def _time_columns(columns) -> list[str]:
    return [c for c in columns if c != "timestamp" and any(w in c for w in ("time", "latency", "compile"))]


def _md_headers(text: str) -> list[str]:
    """The header line of every markdown table in ``text`` (the line above a ``|---`` line)."""
    lines = text.splitlines()
    return [a for a, b in zip(lines, lines[1:], strict=False) if b.startswith("|---")]


def test_report_tables_carry_no_time_columns(tmp_path):
    """Rows of one table come from records of different runs: no table shows their times; the
    header points to perf.md, where times measured in one run are."""
    folder = tmp_path / "records" / "compare"
    for x in range(3):
        records.write_record(folder, f"gmv-false-{x}", _record(sigma=x, fov_deg=12.0))
        records.write_record(folder, f"gmv-missing-{x}", _record(phi=x, fov_deg=12.0))
        records.write_record(folder, f"gmv-sensor-{x}", _record(sigma=x, fov_deg=12.0, protocol="sensor"))
    mv = {"experiment": "sweep", "algorithm": "MVDT-SI", "fov_deg": 12.0, "scale_given": False, "lambda": "N",
          "mode": "improved"}
    for s, p in ((0, 0), (1, 0), (0, 1), (1, 1)):
        records.write_record(tmp_path / "records" / "sweep", f"i{s}{p}", _record(**mv, sigma=s, phi=p))
        records.write_record(tmp_path / "records" / "sweep", f"a{s}{p}",
                             _record(**mv, sigma=s, phi=p, options={"refine": False}))
    report.build_report(tmp_path)
    tables = tmp_path / "tables"
    stems = ("table1_fov12", "table3_sigma_phi", "improved_sigma_phi", "ablation", "sensor", "fig9_fov12")
    for stem in stems:
        t = pd.read_csv(tables / f"{stem}.csv")
        assert len(t) > 0, stem
        assert _time_columns(t.columns) == [], stem
        md = (tables / f"{stem}.md").read_text()
        headers = _md_headers(md)
        assert headers and not any("time" in h or "latency" in h for h in headers), (stem, headers)
        if not stem.startswith("fig9"):
            assert "No time column" in md and "`perf.md`" in md, stem
    f9 = pd.read_csv(tables / "fig9_fov12.csv")  # variants stay out of Fig. 9 (and Tables 1-2)
    assert "MVDT-SI improved λ=N" in set(f9["algorithm"]) and not f9["algorithm"].str.contains("refine").any()
    assert not pd.read_csv(tables / "table1_fov12.csv")["algorithm"].str.contains("refine").any()
    assert (tmp_path / "figures" / "fig9_fov12.png").stat().st_size > 10_000


def test_report_bold_rule():
    """Bold marks the higher of the numbers compared (ties to two decimals both), nothing without a pair."""
    assert report._best([99.75, 99.75]) == [True, True]
    assert report._best([99.751, 99.749]) == [True, True]  # equal to the digits shown
    assert report._best([99.744, 99.746]) == [False, True]
    assert report._best([88.21, 99.51]) == [False, True]
    assert report._best([100.0, float("nan")]) == [False, False]  # the paper gives no number
    assert report._best([99.0, 97.5, 100.0]) == [False, False, True]
    assert report._bold("1.00", True) == "**1.00**" and report._bold("1.00", False) == "1.00"


def test_figure_helpers_gaps_offsets_zoom():
    from experiments import compare_tables as ct

    g = pd.DataFrame({"x": [0, 1, 2, 4], "y": [1.0, 2.0, 3.0, 5.0]})
    out = ct.gapped(g, "x", ["y"], range(6))
    assert list(out.index) == [0, 1, 2, 3, 4]
    assert out["y"].isna().tolist() == [False, False, False, True, False]
    assert list(ct.gapped(g, "x", ["y"], [0, 1, 2, 4]).index) == [0, 1, 2, 4]  # no gap where no one has x
    off = ct.dodge(9)
    assert len(set(off)) == 9 and abs(sum(off)) < 1e-12 and max(off) - min(off) <= 0.6 + 1e-12
    assert ct.dodge(1) == [0.0]
    assert ct.zoom_floor([100.0, 99.96, 96.23, 87.3]) == 96.0
    assert ct.zoom_floor([100.0, 100.0]) == 99.0 and ct.zoom_floor([50.0]) == 95.0
    assert ct.full_floor([100.0, 27.14, float("nan")]) == 20.0


def test_report_with_no_records(tmp_path):
    written = report.build_report(tmp_path)
    assert (tmp_path / "tables" / "table3_sigma_phi.md").exists() and written
    assert len(pd.read_csv(tmp_path / "tables" / "table1_fov12.csv")) == len(report.PAPER_TABLES_1_2[12.0])


def test_report_improved_ablation_sensor_tables(tmp_path):
    folder = tmp_path / "records" / "sweep"
    mv = {"experiment": "sweep", "algorithm": "MVDT-SI", "fov_deg": 12.0, "scale_given": False, "lambda": "N"}

    def write(name, **kw):
        records.write_record(folder, name, _record(**{**mv, **kw}))
    for s, p in ((0, 0), (2, 2)):
        write(f"f{s}{p}", mode="faithful", sigma=s, phi=p, star_accuracy=0.95)
        wrong = 0.0 if s == 0 else 0.01
        write(f"i{s}{p}", mode="improved", sigma=s, phi=p, star_accuracy=0.999, wrong_id_rate=wrong)
        write(f"a{s}{p}", mode="improved", sigma=s, phi=p, star_accuracy=0.97, options={"refine": False})
    write("sens", mode="improved", protocol="sensor", map_success=0.99)
    report.build_report(tmp_path)

    imp = pd.read_csv(tmp_path / "tables" / "improved_sigma_phi.csv")
    assert len(imp) == 2 and set(imp["faithful_pct"]) == {95.0}
    clean = imp[(imp["sigma"] == 0) & (imp["phi"] == 0)].iloc[0]
    assert clean["paper_pct"] == 99.75 and bool(clean["meets_bar"])
    noisy = imp[(imp["sigma"] == 2)].iloc[0]
    assert noisy["paper_pct"] == 98.47 and not bool(noisy["meets_bar"])  # wrong-ID 1 % > 0.1 %

    abl = pd.read_csv(tmp_path / "tables" / "ablation.csv")
    assert set(abl["variant"]) == {"improved (all switches on)", "camera fit + relabel off"} and len(abl) == 4
    assert "camera fit + relabel off" in (tmp_path / "tables" / "ablation.md").read_text()
    t3 = pd.read_csv(tmp_path / "tables" / "table3_sigma_phi.csv")
    assert not t3["algorithm"].str.contains("refine").any()  # variants stay out of Table 3
    t1 = pd.read_csv(tmp_path / "tables" / "table1_fov12.csv")  # ... and out of Tables 1-2 and Fig. 9
    assert {"MVDT-SI faithful λ=N", "MVDT-SI improved λ=N"} <= set(t1["algorithm"])
    assert not t1["algorithm"].str.contains("refine").any()
    assert "refine" not in (tmp_path / "tables" / "table1_fov12.md").read_text()
    md1 = (tmp_path / "tables" / "table1_fov12.md").read_text()
    assert "| MVDT-SI faithful λ=N | 100 | 95.00 [88.00, 92.00] | **99.75** |" in md1  # paper's is higher
    assert "| MVDT-SI improved λ=N | 100 | **99.90** [88.00, 92.00] | 99.75 |" in md1

    sens = pd.read_csv(tmp_path / "tables" / "sensor.csv")
    assert len(sens) == 1 and sens.iloc[0]["map_success_pct"] == pytest.approx(99.0)


# ------------------------------------------------------------------------------------------- camera protocol

CAMERA_TINY = ["protocol=camera", "catalog=hipparcos", "grid=depth", "depths=[6.0,6.5]", "limits=[6.5]",
               "n_maps=16", "batch_size=16", "progress=false", "mode=improved", "compilation_cache=null"]


@pytest.mark.slow
def test_camera_depth_grid_smoke(tmp_path):
    """protocol=camera grid=depth end to end on a tiny grid: one record per (depth, limit) cell with the
    kinds counted apart, a resumed run computes nothing, and the report writes its table and figure."""
    from experiments import camera_report

    recs = sweep.run_sweep(compose_cfg([*CAMERA_TINY, f"results_dir={tmp_path}"]))
    assert [(r["catalog_mag_limit"], r["detect_limit"]) for r in recs] == [(6.0, 6.5), (6.5, 6.5)]
    for r in recs:
        assert r["protocol"] == "camera" and r["camera_name"] == "generic" and r["n_maps"] == 16
        assert r["n_guide"] + r["n_not_in_catalog"] + r["n_false"] + r["n_blend"] == r["n_points"]
        assert 0.0 <= r["map_success"] <= 1.0 and r["wrong_id_rate"] <= 0.05
    committed = next((ROOT / "results" / "records" / "sweep").glob("*camera-generic*"))
    committed = json.loads(committed.read_text())
    assert set(recs[0]) == set(committed)  # the sweep's camera record fields
    # the same frames at every depth: a deeper catalog holds more of the same detections
    assert recs[1]["n_guide"] >= recs[0]["n_guide"] and recs[0]["n_points"] == recs[1]["n_points"]
    files = sorted((tmp_path / "records" / "sweep").glob("*camera*.json"))
    stamp = {p: p.stat().st_mtime_ns for p in files}
    sweep.run_sweep(compose_cfg([*CAMERA_TINY, f"results_dir={tmp_path}", "report=false"]))
    assert {p: p.stat().st_mtime_ns for p in files} == stamp
    table = (tmp_path / "tables" / "camera_depth.md").read_text()
    assert "| V ≤ 6 |" in table and "| V ≤ 6.5 |" in table
    assert (tmp_path / "figures" / "camera_depth_generic.png").stat().st_size > 0
    assert camera_report.recommended_depth(camera_report.camera_frame(tmp_path), 6.5) in (None, 6.0, 6.5)
