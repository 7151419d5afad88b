"""The on-disk cache of guide databases (mvdt_jax.database_cache). Every test uses its own folder."""

import os
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

import mvdt_jax as mj
from mvdt_jax import database_cache as dc
from mvdt_jax.catalog import Catalog


def _same(a, b):
    (xa, sa), (xb, sb) = a.to_arrays(), b.to_arrays()
    assert sa == sb and sorted(xa) == sorted(xb)
    for name in xa:
        assert xa[name].dtype == xb[name].dtype and xa[name].shape == xb[name].shape, name
        assert xa[name].tobytes() == xb[name].tobytes(), name


def _files(folder):
    return sorted(p for _, _, names in os.walk(folder) for p in names)


def test_a_hit_equals_a_fresh_build_and_is_faster(contest, tmp_path):
    t0 = time.perf_counter()
    built = dc.load_or_build_database(contest, 12.0, cache_dir=tmp_path)
    t_build = time.perf_counter() - t0
    path = dc.entry_path(contest, 12.0, cache_dir=tmp_path)
    assert _files(tmp_path) == [os.path.basename(path)] and path.endswith(".npz")
    loads = []
    for _ in range(2):
        t0 = time.perf_counter()
        loaded = dc.load_or_build_database(contest, 12.0, cache_dir=tmp_path)
        loads.append(time.perf_counter() - t0)
    _same(loaded, built)
    _same(loaded, mj.build_database(contest, 12.0))
    assert isinstance(loaded, mj.GuideDatabase) and loaded.describe() == built.describe()
    assert min(loads) < t_build


def test_a_hit_does_not_build(small_cat, tmp_path, monkeypatch):
    want = dc.load_or_build_database(small_cat, 12.0, skip_ranks=7, cache_dir=str(tmp_path))

    def no_build(*args, **kwargs):
        raise AssertionError("built although the entry exists")

    monkeypatch.setattr(dc, "build_database", no_build)
    _same(dc.load_or_build_database(small_cat, 12.0, skip_ranks=7, cache_dir=str(tmp_path)), want)
    with pytest.raises(AssertionError, match="built although"):
        dc.load_or_build_database(small_cat, 12.0, skip_ranks=7, cache_dir=tmp_path, refresh=True)


def test_the_key_follows_catalog_settings_and_version(small_cat, tmp_path, monkeypatch):
    def path(cat=small_cat, fov=12.0, **kw):
        return dc.entry_path(cat, fov, cache_dir=tmp_path, **kw)

    base = path()
    same = Catalog(small_cat.name, small_cat.ids.astype(np.int32), small_cat.unit_vectors.copy(),
                   small_cat.magnitudes.copy())
    assert path(same) == base == path(fov=12, skip_ranks=4, capacity=None)
    mags = small_cat.magnitudes.copy()
    mags[7] += 0.01
    uv = small_cat.unit_vectors.copy()
    uv[3] = -uv[3]
    others = [
        path(fov=12.5), path(fov=16.0), path(skip_ranks=5), path(skip_ranks=7), path(capacity=200),
        path(Catalog("renamed", small_cat.ids, small_cat.unit_vectors, small_cat.magnitudes)),
        path(Catalog(small_cat.name, small_cat.ids, small_cat.unit_vectors, mags)),
        path(Catalog(small_cat.name, small_cat.ids, uv, small_cat.magnitudes)),
        path(Catalog(small_cat.name, small_cat.ids + 1, small_cat.unit_vectors, small_cat.magnitudes)),
    ]
    monkeypatch.setattr(mj, "__version__", mj.__version__ + ".post1")
    others.append(path())
    monkeypatch.undo()
    monkeypatch.setattr(dc, "FORMAT_VERSION", dc.FORMAT_VERSION + 1)
    others.append(path())
    assert len(set(others)) == len(others) and base not in others
    with pytest.raises(ValueError, match="skip_ranks"):
        path(skip_ranks=3)


def test_a_new_version_replaces_its_old_entry(small_cat, tmp_path, monkeypatch):
    dc.load_or_build_database(small_cat, 12.0, cache_dir=tmp_path)
    other = dc.load_or_build_database(small_cat, 16.0, cache_dir=tmp_path)
    old_temp, new_temp = tmp_path / ".tmp-killed.npz", tmp_path / ".tmp-writing.npz"
    old_temp.write_bytes(b"partial")
    new_temp.write_bytes(b"partial")
    os.utime(old_temp, (time.time() - 2 * dc.STALE_TEMP_S,) * 2)
    kept = os.path.basename(dc.entry_path(small_cat, 16.0, cache_dir=tmp_path))  # another setting
    monkeypatch.setattr(mj, "__version__", mj.__version__ + ".post1")
    dc.load_or_build_database(small_cat, 12.0, cache_dir=tmp_path)
    new = os.path.basename(dc.entry_path(small_cat, 12.0, cache_dir=tmp_path))
    assert set(_files(tmp_path)) == {new, kept, new_temp.name}
    monkeypatch.undo()
    _same(dc.load_or_build_database(small_cat, 16.0, cache_dir=tmp_path), other)


@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty", "other_key", "bad_array"])
def test_a_corrupt_entry_is_rebuilt_with_a_warning(small_cat, tmp_path, damage):
    want = dc.load_or_build_database(small_cat, 12.0, cache_dir=tmp_path)
    path = dc.entry_path(small_cat, 12.0, cache_dir=tmp_path)
    data = Path(path).read_bytes()
    if damage == "garbage":
        data = b"not a zip file" * 100
    elif damage == "truncated":
        data = data[: len(data) // 2]
    elif damage == "empty":
        data = b""
    elif damage == "other_key":
        dc.load_or_build_database(small_cat, 16.0, cache_dir=tmp_path)
        data = Path(dc.entry_path(small_cat, 16.0, cache_dir=tmp_path)).read_bytes()
    else:
        import json

        with np.load(path) as z:
            arrays = {n: z[n] for n in z.files}
        arrays["nbr_index"] = arrays["nbr_index"].astype(np.int64)
        meta = json.loads(str(arrays["__meta__"][()]))
        assert meta["static"]["capacity"] == want.capacity
        with open(path, "wb") as f:
            np.savez(f, **arrays)
        data = Path(path).read_bytes()
    Path(path).write_bytes(data)
    with pytest.warns(UserWarning, match="unreadable.*rebuilding") as record:
        got = dc.load_or_build_database(small_cat, 12.0, cache_dir=tmp_path)
    assert len(record) == 1 and "\n" not in str(record[0].message)
    _same(got, want)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _same(dc.load_or_build_database(small_cat, 12.0, cache_dir=tmp_path), want)  # rewritten


def test_an_unwritable_folder_builds_anyway_with_a_warning(small_cat, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.warns(UserWarning, match="not cached") as record:
        db = dc.load_or_build_database(small_cat, 12.0, cache_dir=blocker / "sub")
    assert len(record) == 1 and "\n" not in str(record[0].message)
    _same(db, mj.build_database(small_cat, 12.0))
    assert _files(tmp_path) == ["file"]


def test_a_failed_write_leaves_no_entry_and_no_temporary_file(small_cat, tmp_path, monkeypatch):
    def fail(f, **arrays):
        f.write(b"half an entry")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez", fail)
    with pytest.warns(UserWarning, match="not cached.*No space left"):
        dc.load_or_build_database(small_cat, 12.0, cache_dir=tmp_path)
    assert _files(tmp_path) == []

    def interrupted(f, **arrays):
        f.write(b"half an entry")
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez", interrupted)
    with pytest.raises(KeyboardInterrupt):
        dc.load_or_build_database(small_cat, 12.0, cache_dir=tmp_path)
    assert _files(tmp_path) == []


def test_no_cache_writes_nothing(small_cat, tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.delenv("MVDT_JAX_CACHE_DIR", raising=False)
    want = mj.build_database(small_cat, 12.0)
    for off in (None, False, "off", "0"):
        _same(dc.load_or_build_database(small_cat, 12.0, cache_dir=off), want)
        assert dc.entry_path(small_cat, 12.0, cache_dir=off) is None
    for env in ("0", "", "off"):
        monkeypatch.setenv("MVDT_JAX_CACHE_DIR", env)
        _same(dc.load_or_build_database(small_cat, 12.0), want)
    assert _files(tmp_path) == []


def test_the_default_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("MVDT_JAX_CACHE_DIR", str(tmp_path / "env"))
    want = str(tmp_path / "env" / "databases")
    assert dc.default_dir() == dc.resolve_dir("auto") == dc.resolve_dir(True) == want
    monkeypatch.setenv("MVDT_JAX_CACHE_DIR", "0")
    assert dc.default_dir() is None and dc.resolve_dir("auto") is None
    monkeypatch.delenv("MVDT_JAX_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert dc.default_dir() == str(tmp_path / "xdg" / "mvdt_jax" / "databases")
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert dc.default_dir() == str(tmp_path / "home" / ".cache" / "mvdt_jax" / "databases")
    assert dc.resolve_dir(tmp_path / "x") == dc.resolve_dir(str(tmp_path / "x")) == str(tmp_path / "x")
    assert dc.resolve_dir("~/c") == str(tmp_path / "home" / "c")
    for bad in (1, 2.5, ["x"]):
        with pytest.raises(ValueError, match="cache_dir.*allowed"):
            dc.resolve_dir(bad)


def test_build_errors_pass_through_and_write_nothing(contest, tmp_path):
    with pytest.raises(ValueError, match="fov_deg"):
        dc.load_or_build_database(contest, float("nan"), cache_dir=tmp_path)
    with pytest.raises(ValueError, match="capacity=10 is too small"):
        dc.load_or_build_database(contest, 12.0, capacity=10, cache_dir=tmp_path)
    assert _files(tmp_path) == []


def test_arrays_round_trip_and_are_checked(small_db):
    arrays, static = small_db.to_arrays()
    _same(mj.GuideDatabase.from_arrays(arrays, static), small_db)
    with pytest.raises(ValueError, match="not a guide database"):
        mj.GuideDatabase.from_arrays({k: v for k, v in arrays.items() if k != "ids"}, static)
    with pytest.raises(ValueError, match="'nbr_table'"):
        mj.GuideDatabase.from_arrays({**arrays, "nbr_table": arrays["nbr_table"][:, :-1]}, static)
    with pytest.raises(ValueError, match="'features'"):
        mj.GuideDatabase.from_arrays({**arrays, "features": arrays["features"].astype(np.float64)}, static)
    with pytest.raises(ValueError, match="'field_index'"):
        mj.GuideDatabase.from_arrays(arrays, {**static, "field_cells": static["field_cells"] + 1})
