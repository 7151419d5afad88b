"""The library stands on its own: built as a wheel and installed in a fresh virtual environment whose
dependencies are this environment's minus the experiments' (Hydra, pandas, matplotlib), run from another
folder, it simulates camera-preset frames and its CLI solves a real frame (and the bundled contest map)."""

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import textwrap
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real_frames"
ESA_FRAME = REAL / "esa_tetra3" / "2019-07-29T204726_Alt40_Azi-45_Try1.tiff"

# what the fresh environment does not get from this one: the experiments' packages and this checkout
LEFT_OUT = ("hydra", "omegaconf", "antlr4", "pandas", "matplotlib", "mpl_toolkits", "pylab", "mvdt_jax",
            "mvdt_jax-", "mvdt_jax_", "experiments", "__editable__")

SIMULATE = textwrap.dedent("""
    import numpy as np, mvdt_jax as mj
    from mvdt_jax.camera_sim import camera_presets
    assert {"esa_tetra3", "openstartracker", "generic"} <= set(camera_presets())
    cat = mj.load_catalog("hipparcos", mag_limit=6.5)
    db = mj.build_database(cat, fov_deg=11.4)
    sky = mj.load_catalog("hipparcos", mag_limit=8.0)
    maps = mj.simulate(db, 0, 4, protocol="camera", camera="esa_tetra3", sky=sky)
    assert maps.xy.shape[0] == 4 and maps.camera.width_px == 1024 and np.asarray(maps.valid).sum() > 40
    print("simulated", mj.__file__)
""")


def _run(python, code_or_args, cwd, env, timeout=600):
    args = [python, "-c", code_or_args] if isinstance(code_or_args, str) else [python, *code_or_args]
    r = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    return r.stdout


@pytest.mark.slow
def test_wheel_installs_and_runs_outside_the_repository(tmp_path):
    src, dist = tmp_path / "src", tmp_path / "dist"  # built from a copy: no build/ left in the checkout
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "mvdt_jax", "experiments"):
        copy = shutil.copytree if (ROOT / name).is_dir() else shutil.copy
        copy(ROOT / name, src / name, **({"ignore": shutil.ignore_patterns("__pycache__")}
                                         if (ROOT / name).is_dir() else {}))
    _run(sys.executable, ["-m", "pip", "wheel", str(src), "--no-deps", "-q", "-w", str(dist)], tmp_path,
         os.environ.copy())
    wheel = next(dist.glob("mvdt_jax-*.whl"))
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    python = str(env_dir / "bin" / "python")
    _run(python, ["-m", "pip", "install", "--no-deps", "-q", str(wheel)], tmp_path, os.environ.copy())
    # the dependencies (jax, sep, astropy, ...) linked from this environment, without LEFT_OUT: as if
    # only the library's own dependencies were installed
    deps = tmp_path / "deps"
    deps.mkdir()
    for entry in Path(sysconfig.get_paths()["purelib"]).iterdir():
        if not entry.name.lower().startswith(LEFT_OUT):
            (deps / entry.name).symlink_to(entry)
    site = Path(_run(python, "import sysconfig; print(sysconfig.get_paths()['purelib'])", tmp_path,
                     os.environ.copy()).strip())
    (site / "deps.pth").write_text(f"{deps}\n")
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "MVDT_JAX_CACHE_DIR")}
    # the test run's compilation cache (conftest.py): what the suite compiled, the wheel's copy loads
    # (XLA's cache keys are the programs, not the files they came from)
    env["MVDT_JAX_CACHE_DIR"] = os.environ.get("MVDT_JAX_TEST_XLA_CACHE", str(tmp_path / "cache"))
    for name in ("hydra", "pandas", "matplotlib"):
        found = _run(python, f"import importlib.util as u; print(u.find_spec({name!r}))", work, env)
        assert found.strip() == "None", name
    out = _run(python, SIMULATE, work, env)
    assert str(site) in out  # the wheel's copy ran

    cli = "import sys; from mvdt_jax.cli import main; raise SystemExit(main(sys.argv[1:]))"
    xingtu01 = site / "mvdt_jax" / "data" / "contest2019" / "star_maps" / "xingtu01.csv"
    contest = _run(python, ["-c", cli, "identify", "--json", str(xingtu01), "--fov", "12"], work, env)
    doc = json.loads(contest)
    assert doc["identified"] and doc["catalog"] == "contest2019" and doc["parity"] == "mirrored"
    if not ESA_FRAME.is_file():
        pytest.skip("../shared/data/real_frames is not here: the real frame was not run")
    frame = _run(python, ["-c", cli, "identify", "--json", str(ESA_FRAME), "--fov", "11.4"], work, env)
    doc = json.loads(frame)
    assert doc["identified"] and doc["n_identified"] >= 30 and doc["catalog"] == "hipparcos"
