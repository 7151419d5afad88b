"""experiments/real_frames.py on the openstartracker frames into a temporary folder (where ../shared is
present): every frame solved, no contradiction with astrometry.net, no false positive, outputs parse;
and its configuration errors are one line."""

import json
from pathlib import Path

import pytest

from experiments import real_frames

ROOT = Path(__file__).resolve().parents[1]

REAL = ROOT.parent / "shared" / "data" / "real_frames"


def base_config(tmp_path, **kw):
    from omegaconf import OmegaConf

    cfg = OmegaConf.to_container(OmegaConf.load(ROOT / "conf" / "real_frames.yaml"), resolve=False)
    cfg.pop("hydra")
    cfg.update(out_dir=str(tmp_path / "rf"), results_dir=str(tmp_path), repeats=1, **kw)
    return cfg


@pytest.mark.slow
@pytest.mark.skipif(not REAL.is_dir(), reason="../shared/data/real_frames is not here")
def test_openstartracker_frames(tmp_path):
    cfg = base_config(tmp_path, peer="none", figures=False, fov_errors=[0.02], wrong_fovs=[1.25],
                      false_positive={"random_sets": 6, "seed": 1})
    cfg["cameras"] = {"openstartracker": cfg["cameras"]["openstartracker"]}
    (cam,) = real_frames.run_real_frames(cfg)
    assert cam["mag_limit"] == 7.25 and len(cam["frames"]) == 3
    for f in cam["frames"]:
        assert f["identified"] and f["n_labelled"] >= 7
        an = f["astrometry_net"]
        assert an["contradictions"] == 0 and an["same_star"] >= 7
        assert an["boresight_diff_arcsec"] < 30.0
        assert f["fov_robust"]["+2%"] and not f["fov_robust"]["wrong FOV x1.25 identified"]
        assert f["fov_robust"]["from_csv_same_labels"]
    assert cam["false_positives"]["random_point_sets"]["accepted"] == 0
    assert cam["false_positives"]["mirrored_frames"]["accepted"] == 0
    out = Path(cfg["out_dir"])
    assert json.loads((out / "summary.json").read_text())["experiment"] == "real_frames"
    assert "| img0.png |" in (out / "summary.md").read_text()


def test_config_errors(tmp_path):
    with pytest.raises(real_frames.RealFramesError, match="peer"):
        real_frames.run_real_frames(base_config(tmp_path, peer="tetra9"))
    with pytest.raises(real_frames.RealFramesError, match="no real frames"):
        real_frames.run_real_frames(base_config(tmp_path, data_dir=str(tmp_path / "nothing")))
