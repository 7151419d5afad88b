"""The A/B tools for performance work (experiments/ab/): label comparison on saved files, the library
check of labels.py run, variant parsing, and both ways of starting them."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments.ab import labels as ab_labels
from experiments.ab import timing as ab_time

ROOT = Path(__file__).resolve().parents[1]


def _save(path, labels, truth, lib):
    np.savez(path, **{"12deg_paper_faithful_lamN.labels": labels, "12deg_paper_faithful_lamN.truth": truth,
                      "12deg_paper_faithful_lamN.rms": np.zeros(len(labels)), "library": np.array(lib)})


def test_compare_counts_changed_maps_correct_and_wrong(tmp_path, capsys):
    truth = np.array([[5, 6, -1], [7, 8, 9]])
    a = np.array([[5, 6, -1], [7, 8, 9]])  # all right
    b = np.array([[5, 1, -1], [7, -1, 9]])  # one wrong label, one lost
    _save(tmp_path / "a.npz", a, truth, "A")
    _save(tmp_path / "b.npz", b, truth, "B")
    ab_labels.compare(tmp_path / "a.npz", tmp_path / "b.npz")
    row = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("12deg_paper_faithful_lamN")][0]
    assert row.split()[1:] == ["2", "5", "3", "0", "1"]  # maps differ, correct A/B, wrong A/B


def test_compare_refuses_different_maps(tmp_path, capsys):
    truth = np.array([[5, 6]])
    _save(tmp_path / "a.npz", truth, truth, "A")
    _save(tmp_path / "b.npz", truth, truth + 1, "B")
    ab_labels.compare(tmp_path / "a.npz", tmp_path / "b.npz")
    assert "not comparable" in capsys.readouterr().out


def test_variant_parsing():
    assert ab_time.parse_variant("faithful") == ("faithful", {})
    assert ab_time.parse_variant("improved buckets=1 lam=N box=0.2") == (
        "improved", {"buckets": 1, "lam": None, "box": 0.2})


def test_check_library_refuses_a_shadowed_pythonpath_checkout(tmp_path):
    old = tmp_path / "old"
    (old / "mvdt_jax").mkdir(parents=True)
    (old / "mvdt_jax" / "__init__.py").write_text("")
    ab_labels.check_library(old / "mvdt_jax", str(old))  # the PYTHONPATH copy was imported: fine
    ab_labels.check_library(ROOT / "mvdt_jax", "")  # no PYTHONPATH: fine
    ab_labels.check_library(ROOT / "mvdt_jax", str(tmp_path))  # PYTHONPATH without a library: fine
    with pytest.raises(SystemExit, match="PYTHONPATH names"):
        ab_labels.check_library(ROOT / "mvdt_jax", os.pathsep.join([str(tmp_path), str(old)]))


@pytest.mark.parametrize("tool", ["labels", "timing"])
@pytest.mark.parametrize("form", ["script", "module"])
def test_tools_start_as_script_and_module(tool, form):
    cmd = [sys.executable, f"experiments/ab/{tool}.py"] if form == "script" else [
        sys.executable, "-m", f"experiments.ab.{tool}"]
    r = subprocess.run([*cmd, "--help"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert ("compare" in r.stdout) if tool == "labels" else ("--pairs" in r.stdout)
