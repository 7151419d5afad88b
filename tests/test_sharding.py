"""The batch axis split over two (forced host) devices gives the labels of one device."""

import os
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent("""
    import jax, numpy as np, mvdt_jax as mj
    assert jax.local_device_count() == 2, jax.devices()
    db = mj.build_database(mj.load_catalog("contest2019"), 12.0)
    maps = mj.simulate(db, 3, n_maps=15, sigma=1, phi=1, n_max=64)
    one = mj.solve(mj.MVDT.faithful(6, devices=1), db, maps.xy, maps.valid, key=2)
    two = mj.solve(mj.MVDT.faithful(6, devices=2), db, maps.xy, maps.valid, key=2)  # 15 maps: padded to 16
    assert np.array_equal(np.asarray(one.labels), np.asarray(two.labels))
    assert np.array_equal(np.asarray(one.ref_star), np.asarray(two.ref_star))
    # the per-point flux is split with the maps (reference="brightest")
    flux = np.random.default_rng(0).uniform(0.1, 1.0, np.shape(maps.valid))
    b1 = mj.solve(mj.MVDT.faithful(4, reference="brightest", devices=1), db, maps.xy, maps.valid, flux=flux)
    b2 = mj.solve(mj.MVDT.faithful(4, reference="brightest", devices=2), db, maps.xy, maps.valid, flux=flux)
    assert np.array_equal(np.asarray(b1.labels), np.asarray(b2.labels))
    assert np.array_equal(np.asarray(b1.ref_index), np.asarray(b2.ref_index))
    print("OK", (np.asarray(two.labels) >= 0).mean())
""")


@pytest.mark.slow
def test_two_devices_give_identical_labels():
    # added to the suite's own XLA flags (conftest.py), not in their place
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.startswith("OK")
