"""The persistent compilation cache setting of the tools (mvdt_jax.compile_cache)."""

import pytest

from mvdt_jax import compile_cache


def test_resolve(monkeypatch, tmp_path):
    monkeypatch.setenv("MVDT_JAX_CACHE_DIR", str(tmp_path / "env"))
    assert compile_cache.resolve("auto") == str(tmp_path / "env")
    assert compile_cache.resolve(True) == str(tmp_path / "env")
    for off in (None, False, "null", "off", "0", ""):
        assert compile_cache.resolve(off) is None
    assert compile_cache.resolve(str(tmp_path / "x")) == str(tmp_path / "x")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert compile_cache.resolve("~/c") == str(tmp_path / "home" / "c")
    monkeypatch.setenv("MVDT_JAX_CACHE_DIR", "0")  # the default turned off
    assert compile_cache.resolve("auto") is None
    monkeypatch.delenv("MVDT_JAX_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compile_cache.default_dir() == str(tmp_path / "xdg" / "mvdt_jax" / "xla")
    for bad in (1, [1], 2.5):
        with pytest.raises(ValueError, match="compilation_cache.*allowed"):
            compile_cache.resolve(bad)


def test_enable_off_and_unwritable(tmp_path, capsys):
    assert compile_cache.enable(None) is False
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert compile_cache.enable(str(blocker / "sub")) is False  # a file where the folder should be
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "will not be kept" in err
