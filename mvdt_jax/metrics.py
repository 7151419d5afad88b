"""Accuracy metrics (docs/ALGORITHM.md §10), masked so that padding never counts, with Wilson intervals.

- star accuracy (the paper's "identification accuracy"): correct labels / observed points, a false
  star being correct only when labelled -1;
- map success: maps whose every point is correct;
- wrong-ID rate: points given a catalog id other than their truth (false stars given any id).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Mapping

import numpy as np


def wilson_interval(successes, n, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval (95 % by default) for ``successes`` out of ``n``; (nan, nan) if n == 0."""
    successes, n = float(successes), float(n)
    if n <= 0:
        return float("nan"), float("nan")
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def _arrays(labels, truth, valid):
    labels, truth, valid = np.asarray(labels), np.asarray(truth), np.asarray(valid, dtype=bool)
    if labels.shape != truth.shape or labels.shape != valid.shape:
        raise ValueError(f"labels {labels.shape}, truth {truth.shape} and valid {valid.shape} differ")
    return labels, truth, valid


@dataclasses.dataclass(frozen=True, eq=False)
class Evaluation(Mapping):
    """What :func:`evaluate` returns: counts, rates and their 95 % Wilson intervals.

    A read-only mapping as well as a dataclass, so ``m["star_accuracy"]``, ``m.star_accuracy``,
    ``dict(m)`` and ``{k: m[k] for k in keys}`` all work; the keys are the field names, in this order.
    Rates are fractions in [0, 1] (nan when their denominator is 0); ``str``/``repr`` show them in %.
    Equality is the mapping's (an ``Evaluation`` equals a dict with the same items).
    """

    n_maps: int
    n_points: int
    n_correct: int
    n_wrong: int
    n_map_success: int
    star_accuracy: float
    star_accuracy_lo: float
    star_accuracy_hi: float
    map_success: float
    map_success_lo: float
    map_success_hi: float
    wrong_id_rate: float
    wrong_id_rate_lo: float
    wrong_id_rate_hi: float

    # -- Mapping protocol (keys = field names)
    def __getitem__(self, key: str):
        if key not in _EVALUATION_KEYS:
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self) -> Iterator[str]:
        return iter(_EVALUATION_KEYS)

    def __len__(self) -> int:
        return len(_EVALUATION_KEYS)

    # -- conversions
    def to_dict(self) -> dict:
        """A plain ``dict`` of every field (the same values, in field order)."""
        return {k: getattr(self, k) for k in _EVALUATION_KEYS}

    def to_frame(self):
        """A one-row :class:`pandas.DataFrame` with one column per field (pandas imported here only)."""
        import pandas as pd

        return pd.DataFrame([self.to_dict()])

    # -- printing
    def _rate(self, name: str, digits: int) -> str:
        v, lo, hi = (100 * getattr(self, name + s) for s in ("", "_lo", "_hi"))
        return f"{v:.{digits}f} % [{lo:.{digits}f}, {hi:.{digits}f}]"

    def __repr__(self) -> str:
        return (f"Evaluation(maps={self.n_maps}, points={self.n_points}, "
                f"star accuracy {self._rate('star_accuracy', 2)}, "
                f"map success {self._rate('map_success', 1)}, "
                f"wrong-ID {self._rate('wrong_id_rate', 3)})")

    __str__ = __repr__


_EVALUATION_KEYS = tuple(f.name for f in dataclasses.fields(Evaluation))


def evaluate(labels, truth, valid) -> Evaluation:
    """All metrics for ``[B, N]`` labels/truth/valid: counts, rates and 95 % Wilson intervals.

    Returns an :class:`Evaluation`, which also reads as the mapping ``{"star_accuracy": ..., ...}``.
    """
    labels, truth, valid = _arrays(labels, truth, valid)
    if labels.ndim == 1:
        labels, truth, valid = labels[None], truth[None], valid[None]
    correct = (labels == truth) & valid
    wrong = (labels >= 0) & (labels != truth) & valid
    n_points = int(valid.sum())
    n_correct = int(correct.sum())
    n_wrong = int(wrong.sum())
    map_ok = np.all(correct | ~valid, axis=1) & valid.any(axis=1)
    n_maps = int(labels.shape[0])
    n_success = int(map_ok.sum())
    out = {"n_maps": n_maps, "n_points": n_points, "n_correct": n_correct, "n_wrong": n_wrong,
           "n_map_success": n_success}
    for name, k, n in (("star_accuracy", n_correct, n_points), ("map_success", n_success, n_maps),
                       ("wrong_id_rate", n_wrong, n_points)):
        out[name] = k / n if n else float("nan")
        out[name + "_lo"], out[name + "_hi"] = wilson_interval(k, n)
    return Evaluation(**out)


def star_accuracy(labels, truth, valid) -> float:
    return evaluate(labels, truth, valid)["star_accuracy"]


def map_success(labels, truth, valid) -> float:
    return evaluate(labels, truth, valid)["map_success"]


def wrong_id_rate(labels, truth, valid) -> float:
    return evaluate(labels, truth, valid)["wrong_id_rate"]
