"""experiments/real_maps.py on two contest maps into a temporary folder: outputs parse, residuals are
small, and (where tetra3rs is installed) the independent solver gives the same ids and attitude."""

import csv
import importlib.util
import json
import math
from pathlib import Path

import pytest

from experiments import real_maps

ROOT = Path(__file__).resolve().parents[1]

HAVE_TETRA3RS = importlib.util.find_spec("tetra3rs") is not None


def base_config(tmp_path, **kw):
    from omegaconf import OmegaConf

    cfg = OmegaConf.to_container(OmegaConf.load(ROOT / "conf" / "real_maps.yaml"), resolve=False)
    cfg.pop("hydra")
    cfg.update(out_dir=str(tmp_path / "real"), results_dir=str(tmp_path), repeats=1, **kw)
    return cfg


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("real_maps")
    peer = "tetra3rs" if HAVE_TETRA3RS else "none"
    cfg = base_config(tmp, maps=["xingtu01", "xingtu02"], modes=["improved"], peer=peer)
    recs = real_maps.run_real_maps(cfg)
    return Path(cfg["out_dir"]), recs


def test_outputs_parse(run):
    out, recs = run
    assert [r["map"] for r in recs] == ["xingtu01", "xingtu02"]
    rows = list(csv.DictReader((out / "summary.csv").open()))
    assert [r["map"] for r in rows] == ["xingtu01", "xingtu02"]
    assert [r["improved"] for r in rows] == ["15/15", "16/16"]
    doc = json.loads((out / "summary.json").read_text())
    assert doc["experiment"] == "real_maps" and len(doc["maps"]) == 2
    md = (out / "summary.md").read_text()
    assert "| xingtu01 | 12° / 512 | 15 | 15/15 |" in md
    for name, n in (("xingtu01", 15), ("xingtu02", 16)):
        per = list(csv.DictReader((out / f"{name}.csv").open()))
        assert len(per) == n and all(int(r["star_id"]) > 0 for r in per)
        assert (out / f"{name}.png").stat().st_size > 10_000


def test_residuals_small(run):
    out, recs = run
    for rec in recs:
        s = rec["modes"]["improved"]
        a = s["attitude"]
        assert s["identified"] and s["plausible"]
        assert a["rms_arcsec"] < 2.0 and s["max_residual_arcsec"] < 5.0  # 1 px = 84.7 arcsec here
        assert s["max_reprojection_px"] < 0.05
        assert abs(a["fitted_fov_deg"] - 12.0) < 0.01
    per = list(csv.DictReader((out / "xingtu01.csv").open()))
    assert max(float(r["reproj_px"]) for r in per) < 0.05


@pytest.mark.skipif(not HAVE_TETRA3RS, reason="tetra3rs is not installed")
def test_agrees_with_tetra3rs(run):
    _, recs = run
    for rec in recs:
        p = rec["peer"]
        ag = p["agreement_improved"]
        assert p["solved"] and ag["different_id"] == 0 and ag["same_id"] == rec["n_points"]
        assert ag["boresight_sep_arcsec"] < 5.0 and ag["ray_sep_max_arcsec_corners"] < 5.0


def test_bad_config_is_one_line_error(tmp_path):
    with pytest.raises(real_maps.RealMapsError, match="invalid maps"):
        real_maps.run_real_maps(base_config(tmp_path, maps=["xingtu09"]))
    with pytest.raises(real_maps.RealMapsError, match="invalid modes"):
        real_maps.run_real_maps(base_config(tmp_path, modes=["fast"]))


def test_reason_for_a_rejected_map():
    # the summary must say why a map is not identified (here: a synthetic record as solve_map builds it)
    s = {"identified": False, "n_points": 9, "n_identified": 0, "plausible": None,
         "message": "map not identified: no hypothesis passed the improved mode's tests",
         "winning_reference": {"point_id": "E06", "view": 1, "star_id": 3294}, "score": 0.297, "notes": [],
         "attitude": None, "max_residual_arcsec": None, "max_reprojection_px": None, "time_s": 0.01,
         "time_first_s": 1.0}
    rec = {"map": "m", "fov_deg": 12.0, "width_px": 512, "n_points": 9, "modes": {"improved": s},
           "references": {"view1_or_view2_intact": 0,
                          "best_reference": {"point_id": "E06", "ranks": [3, 5, 6]}}}
    row = real_maps.summary_row(rec, ["improved"])
    assert row["improved"] == "no (0/9)"
    assert "no hypothesis passed" in row["reason"] and "[3, 5, 6]" in row["reason"]
    assert not math.isnan(float(row["time_s"]))
