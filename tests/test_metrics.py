import dataclasses
import subprocess
import sys
from collections.abc import Mapping

import numpy as np
import pytest

from mvdt_jax.metrics import Evaluation, evaluate, wilson_interval


def test_wilson_known_values():
    lo, hi = wilson_interval(0, 10)
    assert lo == 0 and abs(hi - 0.2775) < 1e-4
    lo, hi = wilson_interval(50, 100)
    assert abs(lo - 0.4038) < 1e-4 and abs(hi - 0.5962) < 1e-4
    assert np.isnan(wilson_interval(0, 0)[0])


def test_evaluate_masks_padding_and_counts_false_stars():
    truth = np.array([[5, 6, -1, -1], [7, 8, 9, -1]])
    valid = np.array([[True, True, True, False], [True, True, True, False]])
    labels = np.array([[5, 6, -1, 99], [7, 3, 4, 99]])  # padding labels ignored
    m = evaluate(labels, truth, valid)
    assert m["n_points"] == 6 and m["n_correct"] == 4
    assert m["star_accuracy"] == pytest.approx(4 / 6)
    assert m["map_success"] == 0.5 and m["n_wrong"] == 2
    assert m["star_accuracy_lo"] < 4 / 6 < m["star_accuracy_hi"]


def test_false_star_labelled_is_wrong():
    m = evaluate(np.array([[3]]), np.array([[-1]]), np.array([[True]]))
    assert m["star_accuracy"] == 0 and m["wrong_id_rate"] == 1


def test_shape_mismatch():
    with pytest.raises(ValueError):
        evaluate(np.zeros((2, 3)), np.zeros((2, 4)), np.zeros((2, 3), bool))


# ------------------------------------------------------------------------------ the Evaluation result

def _example():
    truth = np.array([[5, 6, -1, -1], [7, 8, 9, -1]])
    valid = np.array([[True, True, True, False], [True, True, True, False]])
    labels = np.array([[5, 6, -1, 99], [7, 3, 4, 99]])
    return evaluate(labels, truth, valid)


KEYS = ("n_maps", "n_points", "n_correct", "n_wrong", "n_map_success",
        "star_accuracy", "star_accuracy_lo", "star_accuracy_hi", "map_success", "map_success_lo",
        "map_success_hi", "wrong_id_rate", "wrong_id_rate_lo", "wrong_id_rate_hi")


def test_evaluation_reads_as_a_mapping():
    m = _example()
    assert isinstance(m, Evaluation) and isinstance(m, Mapping)
    assert tuple(m.keys()) == KEYS and tuple(m) == KEYS and len(m) == len(KEYS)
    assert m["star_accuracy"] == m.star_accuracy == 4 / 6
    assert m["n_maps"] == 2 and m["n_map_success"] == 1 and m["n_wrong"] == 2
    assert {k: m[k] for k in ("map_success", "n_points")} == {"map_success": 0.5, "n_points": 6}
    d = dict(m)
    assert type(d) is dict and tuple(d) == KEYS and d == m.to_dict() == dict(m.items())
    assert "map_success" in m and "nope" not in m and m.get("nope") is None
    with pytest.raises(KeyError):
        m["nope"]
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.n_maps = 3
    assert m == d  # the mapping's equality
    # the same numbers as the counts and the Wilson interval give
    assert (m["star_accuracy_lo"], m["star_accuracy_hi"]) == wilson_interval(4, 6)
    assert (m["map_success_lo"], m["map_success_hi"]) == wilson_interval(1, 2)
    assert (m["wrong_id_rate_lo"], m["wrong_id_rate_hi"]) == wilson_interval(2, 6)
    assert all(type(m[k]) is int for k in KEYS[:5]) and all(type(m[k]) is float for k in KEYS[5:])


def test_evaluation_prints_in_percent():
    m = _example()
    text = repr(m)
    assert str(m) == text
    assert text.startswith("Evaluation(maps=2, points=6, star accuracy 66.67 % [30.00, 90.32]")
    assert "map success 50.0 % [9.5, 90.5]" in text and "wrong-ID 33.333 % [9.677, 70.001])" in text
    empty = evaluate(np.zeros((0, 3), int), np.zeros((0, 3), int), np.zeros((0, 3), bool))
    assert "maps=0" in repr(empty) and "nan %" in repr(empty)


def test_evaluation_to_frame():
    pd = pytest.importorskip("pandas")
    m = _example()
    df = m.to_frame()
    assert isinstance(df, pd.DataFrame) and df.shape == (1, len(KEYS)) and tuple(df.columns) == KEYS
    assert df.loc[0, "star_accuracy"] == m["star_accuracy"] and df.loc[0, "n_points"] == 6


def test_metrics_module_does_not_import_pandas():
    code = "import sys, mvdt_jax.metrics; print('pandas' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
