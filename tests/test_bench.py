"""Smoke test of experiments/bench.py: the smallest configuration runs and its outputs parse.

No timing is asserted anywhere (the machine is shared and noisy): only that every section ran and
wrote well-formed rows and tables.
"""

import math
from pathlib import Path

import pandas as pd
import pytest

from experiments import perf

ROOT = Path(__file__).resolve().parents[1]


def _md_tables(text):
    """Every markdown table as a list of rows (lists of cells); checks each row has the header's width."""
    tables, cur = [], None
    for line in text.splitlines():
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if cur is None:
                cur = [cells]
            elif not set("".join(cells)) <= set("-"):
                assert len(cells) == len(cur[0]), (line, cur[0])
                cur.append(cells)
        elif cur is not None:
            tables.append(cur)
            cur = None
    if cur is not None:
        tables.append(cur)
    return tables


@pytest.mark.slow
def test_smoke_run_writes_parsable_tables(tmp_path):
    perf.main(["--preset", "smoke", "--out", str(tmp_path)])
    df = pd.read_csv(tmp_path / "tables" / "perf.csv")
    assert list(df.columns) == list(perf.CSV_FIELDS)
    assert set(df.section) >= {"paper", "resources", "limit", "scaling", "run"}
    vals = pd.to_numeric(df.value, errors="coerce")
    assert vals.notna().all(), df[vals.isna()]

    def one(section, metric, **kw):
        sel = (df.section == section) & (df.metric == metric)
        for k, v in kw.items():
            sel &= df[k] == v
        assert sel.any(), (section, metric, kw)
        return float(df[sel].value.iloc[0])

    assert one("paper", "time_per_map_s", lam="N") > 0
    assert one("resources", "bytes_matching") > 0
    assert one("resources", "compile_s") >= 0
    assert one("scaling", "maps_per_s") > 0
    try:
        import tetra3rs  # noqa: F401
    except ImportError:
        assert "tetra3rs is not installed" in (tmp_path / "tables" / "perf.md").read_text()
    else:
        assert one("peer", "maps_per_s") > 0
        assert one("peer", "frames_per_s", item="tetra3rs +brightness") > 0
        assert one("peer", "ratio") > 0
    # the stage profile ran, or says why not (the kernels are being changed concurrently)
    md = (tmp_path / "tables" / "perf.md").read_text()
    assert ((df.section == "limit") & (df.item == "dominant stage")).any() or "stage profile failed" in md
    assert "## Summary" in md and "per CPU-second" in md
    for head in ("# Performance benchmark", "## 1.", "## 2.", "## 3.", "## 4.", "## 5.", "Machine:", "JAX"):
        assert head in md, head
    tables = _md_tables(md)
    assert len(tables) >= 5
    env = pd.read_csv(tmp_path / "tables" / "perf_env.csv")
    assert {"jax_version", "cpu_model", "device"} <= set(env.key)
    assert (tmp_path / "figures" / "perf_batch.png").stat().st_size > 0


def test_helpers():
    assert perf._fmt(None) == "–" and perf._fmt(1234) == "1,234" and perf._fmt(0.012345) == "0.0123"
    assert perf._fmt(float("inf")) == "inf" and perf._fmt("x") == "x" and perf._fmt(True) == "yes"
    c = perf.analytic_counts(n=20, r=20, v=2, w=16, m=30, t=8, k=100)
    assert set(c) == {"nearest neighbours", "features", "window search", "verification", "attitude"}
    assert all(x["flops"] > 0 and x["bytes"] > 0 and math.isfinite(x["flops"]) for x in c.values())
    # strip 0 = every guide neighbour: more work than a strip of 8
    assert (
        perf.analytic_counts(20, 20, 2, 16, 30, 0, 100)["verification"]["flops"] > c["verification"]["flops"]
    )
    # improved mode: 3 candidates per query and relabel rounds cost more
    ci = perf.analytic_counts(20, 20, 2, 16, 30, 8, 100, cand=3, refine_rounds=2, one_to_one=True)
    assert ci["verification"]["flops"] > 3 * c["verification"]["flops"] - 1
    assert ci["attitude"]["flops"] > c["attitude"]["flops"]
    import jax.numpy as jnp

    m = perf.measure(lambda: jnp.ones(3) + 1, repeats=3, max_repeats=3)
    assert len(m["times"]) == 3 and m["compile_s"] >= 0 and m["median_s"] > 0
    with pytest.raises(ValueError):
        perf.BenchConfig.preset("nope")
    cfg = perf.config_from_args(perf.parse_args(["--quick", "--skip", "peer", "--fovs", "16"]))
    assert cfg.name == "quick" and not cfg.peer and cfg.fovs == (16.0,)


def test_summary_has_the_cascade_targets():
    """perf.md's summary pairs the default cascade with tetra3rs on the same frames (same FOV and note)
    and judges issue 14's targets from the rows, not from constants: a ratio under 2 and a map success
    under tetra3rs's are "no", the latency is judged against 0.2 ms."""
    res = perf.Results()
    note = "sigma=2 phi=2"
    kw = dict(fov=12.0, protocol="sensor", note=note)
    res.add("cascade", "cascade default", "maps_per_s", 1500.0, "1/s", mode="improved", **kw)
    res.add("cascade", "tetra3rs brightest (1 process)", "frames_per_s", 1000.0, "1/s", **kw)
    res.add("cascade", "tetra3rs brightest (1 process)", "frames_per_s", 10.0, "1/s", fov=16.0,
            protocol="sensor", note=note)  # another FOV: not paired with the 12° cascade
    res.add("cascade", "cascade default", "label_agreement", 1.0, **kw)
    res.add("cascade", "cascade default", "map_success", 0.80, **kw)
    res.add("cascade", "cascade default", "wrong_id_rate", 0.0, **kw)
    res.add("cascade", "tetra3rs brightest (1 process)", "map_success", 0.85, **kw)
    res.add("cascade", "cascade default", "latency_ms", 0.15, "ms", fov=12.0, protocol="sensor")
    rows = {r[0]: r for r in _md_tables(perf.summary(res))[0][1:]}
    ratio = rows["improved cascade throughput / tetra3rs (brightest, 1 process), sensor 12°, σ=2 φ=2"]
    assert ratio[2].startswith("1.50× (1,500 against 1,000") and ratio[3] == "**no**"
    quality = rows["cascade labels = λ=N, map success, wrong-ID, sensor 12°, σ=2 φ=2"]
    assert "80.00 % (tetra3rs 85.00 %)" in quality[2] and quality[3] == "**no**"
    assert rows["single-frame latency, cascade, sensor 12°"][3] == "yes"
    assert len([k for k in rows if k.startswith("improved cascade throughput")]) == 1


@pytest.mark.slow
def test_cascade_buckets_table(tmp_path):
    """experiments/cascade_buckets.py writes one row per ladder; every ladder gives the default's labels
    and the stage-1 kernel's compile time was recorded (JAX's compile events reached the listener)."""
    from experiments import cascade_buckets

    out = tmp_path / "cb.md"
    cascade_buckets.main(["--fovs", "12", "--noise", "0,0", "--ladders", "1", "4", "--batch", "64",
                          "--repeats", "1", "--out", str(out)])
    (table,) = _md_tables(out.read_text())
    head, rows = table[0], table[1:]
    assert [r[head.index("stage1_buckets")] for r in rows] == ["1", "4"]
    assert all(r[head.index("labels = default")] == "100.00 %" for r in rows)
    assert all(float(r[head.index("stage-1 compile s")]) > 0 for r in rows)
