"""The A/B tools for performance work: label comparison on saved files, and variant parsing."""

import numpy as np

from experiments import ab_labels, ab_time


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
