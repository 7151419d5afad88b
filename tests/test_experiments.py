"""The experiment layer: every config composes, the sweep command writes records, tables and figures,
bad values stop with one line, a resumed sweep recomputes nothing, the report picks up any record."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from hydra import compose, initialize_config_dir

from experiments import records, report, sweep

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
SWEEP = ROOT / "experiments" / "sweep.py"

TINY = ["fov=12", "n_maps=8", "batch_size=8", "sigma=[0,1]", "phi=[0,2]", "progress=false"]


def run_sweep_cli(args, out: Path, timeout=300):
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    cmd = [sys.executable, str(SWEEP), *args, f"results_dir={out}", f"hydra.run.dir={out}/hydra"]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env)


def compose_cfg(overrides):
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF), job_name="test"):
        return compose("config", overrides=list(overrides))


# ---------------------------------------------------------------------------------------------- configs

def test_every_config_composes():
    primaries = sorted(p.stem for p in CONF.glob("*.yaml"))
    assert "config" in primaries
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF), job_name="test"):
        for name in primaries:
            cfg = compose(name, return_hydra_config=True)
            assert cfg.hydra.launcher is not None
        options = [(g, o) for g in sweep.GROUPS for o in sweep.group_options(g)]
        assert len(options) >= 2 + 2 + 5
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
    assert (s.fov_deg, s.lambda_label, s.mode, s.protocol, s.n_maps) == (12.0, "N", "faithful", "paper", 1000)
    assert s.cells == tuple((a, b) for a in range(3) for b in range(3))  # Table 3's block
    fig9 = sweep.validate(compose_cfg(["grid=fig9", "fov=16"])).cells
    assert len(fig9) == 11 and all(a == 0 or b == 0 for a, b in fig9) and (5, 0) in fig9 and (0, 5) in fig9
    svst = sweep.validate(compose_cfg(["algorithm=svst"]))
    assert svst.lambda_label == 1 and svst.mode_label is None and svst.algorithm == "SVST-SI"
    assert sweep.validate(compose_cfg(["lambda=10", "sigma=3", "phi=[1,0]"])).cells == ((3, 0), (3, 1))


@pytest.mark.parametrize("override, key", [
    ("fov=-1", "fov"), ("lambda=0", "lambda"), ("lambda=foo", "lambda"), ("catalog=foo", "catalog"),
    ("mode=fast", "mode"), ("fov=12,-3", "fov"), ("lambda=N algorithm=svst", "lambda"),
    ("compilation_cache=[1]", "compilation_cache"),
])
def test_bad_values_stop_with_one_line(tmp_path, override, key):
    r = run_sweep_cli(override.split(), tmp_path, timeout=60)
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert key in lines[0] and "allowed" in lines[0] and "Traceback" not in r.stderr
    assert not (tmp_path / "records").exists()


def test_bad_database_option_stops_with_one_line(tmp_path):
    r = run_sweep_cli(["+algorithm.options.skip_ranks=99", "n_maps=4", "batch_size=4"], tmp_path, timeout=120)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "skip_ranks" in lines[0], r.stderr
    assert not list(tmp_path.rglob("*.json"))


def test_validate_in_process():
    with pytest.raises(sweep.ConfigError, match="lambda"):
        sweep.validate(compose_cfg(["lambda=0"]))
    with pytest.raises(sweep.ConfigError, match="batch_size"):
        sweep.validate(compose_cfg(["batch_size=0"]))
    assert sweep.check_value("lambda", "n") == "N" and sweep.check_value("fov", 16) == 16.0


# ---------------------------------------------------------------------------------------------- sweep

@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    r = run_sweep_cli([*TINY, f"compilation_cache={out}/xla"], out)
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
        assert r["compilation_cache"] is True
        for k in ("jax_version", "numpy_version", "device", "git_commit", "seed", "library_sha1"):
            assert k in r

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


def test_resumed_sweep_recomputes_nothing(tiny):
    before = {p: p.stat().st_mtime_ns for p in (tiny / "records" / "sweep").glob("*.json")}
    r = run_sweep_cli(TINY, tiny, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "4 already done, 0 to run" in r.stdout + r.stderr
    assert {p: p.stat().st_mtime_ns for p in (tiny / "records" / "sweep").glob("*.json")} == before


def _fake_cell(calls):
    def fake(s, db, n_max, sigma, phi, warm, on_batch=None):
        calls.append((sigma, phi))
        m = {k: 0.5 for k in sweep.METRIC_KEYS}
        m.update(time_per_map_s=1e-3, latency_s=None, compile_s=0.0, n_max=n_max)
        return m
    return fake


def test_interrupted_sweep_resumes_only_missing_cells(tiny, tmp_path, monkeypatch):
    out = tmp_path / "copy"
    shutil.copytree(tiny / "records", out / "records")
    files = sorted((out / "records" / "sweep").glob("*.json"))
    files[0].unlink()  # as if the run had stopped before this cell
    kept = {p: p.stat().st_mtime_ns for p in files[1:]}
    calls = []
    monkeypatch.setattr(sweep, "_evaluate_cell", _fake_cell(calls))
    cfg = compose_cfg([*TINY, f"results_dir={out}", "report=false"])
    recs = sweep.run_sweep(cfg)
    assert len(calls) == 1 and len(recs) == 4
    assert {p: p.stat().st_mtime_ns for p in files[1:]} == kept

    calls.clear()
    sweep.run_sweep(compose_cfg([*TINY, f"results_dir={out}", "report=false", "force=true"]))
    assert sorted(calls) == [(0, 0), (0, 2), (1, 0), (1, 2)]


def _fake_identify(calls):
    """Stands in for mj.identify (no compilation): records the call, labels nothing."""
    from types import SimpleNamespace

    import numpy as np

    def fake(db, xy, valid=None, lam=None, mode="faithful", key=None, **kw):
        calls.append(dict(lam=lam, mode=mode, **kw))
        b, n = xy.shape[:2]
        return SimpleNamespace(labels=np.full((b, n), -1, np.int32), window_certified=np.ones(b, np.float32),
                               n_matched=np.zeros(b, np.int32), identified=np.zeros(b, bool),
                               reason=np.ones(b, np.int32))
    return fake


def _fake_simulate(db, key, n_maps, protocol="paper", sigma=0, phi=0, n_max=None, **kw):
    """Stands in for mj.simulate (no compilation): 30 random points per map, truth = their index."""
    import numpy as np

    import mvdt_jax as mj

    rng = np.random.default_rng(0)
    n = n_max or 40
    valid = np.arange(n)[None, :].repeat(n_maps, 0) < 30
    truth = np.where(valid, np.arange(n)[None, :] + 1, -1).astype(np.int32)
    return mj.StarMaps(xy=rng.uniform(-1, 1, (n_maps, n, 2)).astype(np.float32), valid=valid, truth=truth,
                       parity="physical", info={})


@pytest.fixture
def fake_library(monkeypatch):
    """mj.identify (as the solver registry calls it) and mj.simulate replaced by fakes; the identify calls
    are returned."""
    import mvdt_jax as mj

    calls = []
    monkeypatch.setattr(mj.solvers, "identify", _fake_identify(calls))
    monkeypatch.setattr(mj, "simulate", _fake_simulate)
    return calls


CLEAN_TINY = ["grid=clean", "n_maps=8", "batch_size=8", "progress=false", "report=false"]


def test_svst_cell(tmp_path, fake_library, db12):
    import mvdt_jax as mj

    (rec,) = sweep.run_sweep(compose_cfg(["algorithm=svst", *CLEAN_TINY, f"results_dir={tmp_path}"]))
    assert fake_library and all(c["config"] == mj.SVST_SI for c in fake_library)
    assert rec["algorithm"] == "SVST-SI" and rec["lambda"] == 1 and rec["mode"] is None
    assert rec["star_accuracy"] == 0.0 and rec["n_points"] == 8 * 30
    assert 0 < rec["db_bytes"] < db12.nbytes("matching")  # the single-triangle half of the matching arrays
    assert len(list((tmp_path / "records" / "sweep").glob("*.json"))) == 1


def test_improved_mode_goes_through(tmp_path, fake_library):
    cfg = compose_cfg(["mode=improved", "lambda=10", *CLEAN_TINY, f"results_dir={tmp_path}"])
    (rec,) = sweep.run_sweep(cfg)
    assert fake_library and all(c["mode"] == "improved" and c["lam"] == 10 for c in fake_library)
    assert rec["mode"] == "improved"
    assert "improved" in next((tmp_path / "records" / "sweep").glob("*.json")).name


def test_identify_refusal_is_one_line(tmp_path, fake_library, monkeypatch):
    import mvdt_jax as mj

    def refuse(*a, **k):
        raise ValueError("mode='improved' is not available yet in this version")
    monkeypatch.setattr(mj.solvers, "identify", refuse)
    with pytest.raises(sweep.SweepError, match="not available yet"):
        sweep.run_sweep(compose_cfg(["mode=improved", *CLEAN_TINY, f"results_dir={tmp_path}"]))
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
    """Rows of one table come from records of different runs: no table shows their times (issue 15); the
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


@pytest.mark.parametrize("bad", [["catalog=contest2019"], ["sigma=[1]"], ["camera.centroid_noise_px=-1"],
                                 ["depths=[40]"], ["camera.width_px=0"]])
def test_camera_bad_configs_one_line(tmp_path, bad):
    proc = run_sweep_cli([*CAMERA_TINY, *bad], tmp_path)
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in proc.stderr
