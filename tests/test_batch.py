"""simulate_batch: chunking and padding, sharding over 4 host devices (subprocess), numerical
method."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from helpers import simulate_jit

import viscoimpact_jax as vi

ROOT = Path(__file__).resolve().parents[1]


def _scenes(n, seed=0):
    rng = np.random.default_rng(seed)
    R = rng.uniform(0.002, 0.02, n)
    return vi.Scene(
        R,
        4 / 3 * np.pi * R**3 * 7800,
        rng.uniform(0.05, 3, n),
        rng.uniform(0, 3, n),
        rng.uniform(-40, 40, n),
    )


MATERIAL = vi.Material(2e7, 3e6, 7e6, 1.5e6, 1.4)


@pytest.mark.parametrize("block_size", [None, 64])  # 64: 4 cache blocks per chunk in a fori_loop
def test_chunked_equals_one_call(block_size):
    sc = _scenes(1003)
    out = vi.simulate_batch(
        MATERIAL,
        sc,
        outputs=("restitution", "contact_time", "spin_exit"),
        chunk_size=256,
        block_size=block_size,
    )
    ref = simulate_jit(MATERIAL, sc, throw=False)
    assert set(out) == {"restitution", "contact_time", "spin_exit", "valid", "status"}
    for k in ("valid", "status"):
        np.testing.assert_array_equal(out[k], np.asarray(getattr(ref, k)), err_msg=k)
    for k in ("restitution", "contact_time", "spin_exit"):  # equal up to XLA's SIMD/tail-loop ulps
        want = np.asarray(getattr(ref, k))
        np.testing.assert_allclose(
            out[k], want, rtol=1e-13, atol=1e-13 * np.abs(want).max(), err_msg=k
        )
    assert out["restitution"].shape == (1003,)


def test_per_scene_materials_invalid_entries_and_progress():
    sc = _scenes(50, seed=1)
    E = np.full(50, 2e7)
    E_loss = np.full(50, 3e6)
    E_loss[7] = 1e7  # tan_E = 0.5 > 1/3: flagged, finite filler
    mat = vi.Material(E, E_loss, 7e6, 1.5e6, 1.4)
    seen = []
    out = vi.simulate_batch(
        mat, sc, outputs=("restitution",), chunk_size=16, progress=lambda d, t: seen.append((d, t))
    )
    assert not out["valid"][7] and vi.Status(int(out["status"][7])) == vi.Status.TAN_E_OUT_OF_DOMAIN
    assert np.all(np.isfinite(out["restitution"])) and out["valid"].sum() == 49
    assert seen[-1] == (50, 50) and len(seen) == 4


@pytest.mark.slow
def test_numerical_method_in_batches(example):
    sc = _scenes(20, seed=2)
    method = vi.Numerical()
    out = vi.simulate_batch(
        MATERIAL, sc, outputs=("restitution", "v_tangential_exit"), method=method, chunk_size=8
    )
    ref = simulate_jit(MATERIAL, sc, method=method, throw=False)
    np.testing.assert_allclose(out["restitution"], np.asarray(ref.restitution), rtol=1e-12)
    np.testing.assert_allclose(
        out["v_tangential_exit"], np.asarray(ref.v_tangential_exit), rtol=1e-12, atol=1e-15
    )


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown output"):
        vi.simulate_batch(MATERIAL, _scenes(3), outputs=("bounce",))
    with pytest.raises(ValueError, match="chunk_size"):
        vi.simulate_batch(MATERIAL, _scenes(3), chunk_size=-1)


SHARDED = textwrap.dedent("""
    import jax, numpy as np
    jax.config.update("jax_enable_x64", True)
    import viscoimpact_jax as vi
    from viscoimpact_jax import _batch
    assert jax.device_count() == 4, jax.devices()
    seen = []
    kernel = _batch._kernel
    def spy(*a, **k):
        out = kernel(*a, **k)
        seen.append(len(out["valid"].sharding.device_set))
        return out
    _batch._kernel = spy
    rng = np.random.default_rng(0)
    n = 1001
    R = rng.uniform(0.002, 0.02, n)
    sc = vi.Scene(R, 4 / 3 * np.pi * R**3 * 7800, rng.uniform(0.05, 3, n), rng.uniform(0, 3, n),
                  rng.uniform(-40, 40, n))
    m = vi.Material(2e7, 3e6, 7e6, 1.5e6, 1.4)
    outs = ("restitution", "contact_time", "v_tangential_exit", "spin_exit")
    sharded = vi.simulate_batch(m, sc, outputs=outs, chunk_size=250)
    single = vi.simulate_batch(m, sc, outputs=outs, chunk_size=250, devices=jax.devices()[:1])
    # 4 blocks per device
    blocked = vi.simulate_batch(m, sc, outputs=outs, chunk_size=256, block_size=16)
    plain = vi.simulate(m, sc, throw=False)
    assert seen == [4] * 4 + [1] * 5 + [4] * 4, seen
    for k in ("valid", "status"):
        np.testing.assert_array_equal(sharded[k], single[k], err_msg=k)
        np.testing.assert_array_equal(blocked[k], single[k], err_msg=k)
    # per-device shapes differ (63 vs 250 scenes), so XLA's SIMD tails differ: equal to a few ulps
    for k in outs:
        tol = 1e-13 * np.abs(single[k]).max()
        np.testing.assert_allclose(sharded[k], single[k], rtol=1e-13, atol=tol, err_msg=k)
        np.testing.assert_allclose(sharded[k], np.asarray(getattr(plain, k)), rtol=1e-13, atol=tol,
                                   err_msg=k)
        np.testing.assert_allclose(blocked[k], single[k], rtol=1e-13, atol=tol, err_msg=k)
    print("SHARDED-OK", seen)
""")


@pytest.mark.slow
def test_sharded_over_four_host_devices_equals_single_device():
    env = dict(
        os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu"
    )
    p = subprocess.run(
        [sys.executable, "-c", SHARDED],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    assert "SHARDED-OK" in p.stdout


@pytest.mark.slow
def test_ten_million_scenes_within_two_gib():
    """benchmarks/bench_batch.py in its own process: 10^7 scenes, peak RSS (getrusage) <= 2 GiB."""
    p = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_batch.py"), "--n", "10000000"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        env=dict(os.environ, JAX_PLATFORMS="cpu"),
    )
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    assert "within the 2 GiB budget" in p.stdout
