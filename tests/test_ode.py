"""Numerical mode against an independent scipy DOP853 integration (SI units), Hertz, and FD
gradients."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from helpers import simulate_jit

import viscoimpact_jax as vi

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_accuracy  # noqa: E402
import scipy_model  # noqa: E402

TIGHT = vi.Numerical(rtol=1e-10, atol=1e-13)


def scipy_reference(mat, sc, omega_x, omega_s, **kw):
    """Eqs. (25), (53) in SI with solve_ivp(DOP853, rtol=1e-12) (benchmarks/scipy_model.py)."""
    return scipy_model.integrate(mat, sc, omega_x, omega_s, **kw)


def random_scenes(n, seed):
    """n scenes of the benchmark grid (benchmarks/bench_accuracy.py): tan_E to 0.33, tan_G to 0.99,
    0.01-30 m/s at 5-85 degrees, E' from 1 MPa to 200 GPa, radius 1-30 mm, spin +-50 rad/s."""
    p = bench_accuracy.grid(n, seed)
    return bench_accuracy.split(p)


@pytest.mark.slow
def test_hertz_limit():
    m = vi.Material(2e6, 0.0, 2e6 / 3, 0.0, math.sqrt(2))
    s = vi.Scene.sphere(0.01, 7800.0, 1.0, 1.0)
    r = simulate_jit(m, s, method=vi.Numerical(rtol=1e-9, atol=1e-12), throw=False)
    k = 4 / 3 * math.sqrt(2) * 2e6 * math.sqrt(0.01)
    x_max = (5 * float(s.mass) * 1.0**2 / (4 * k)) ** 0.4
    assert bool(r.valid)
    assert float(r.restitution) == pytest.approx(1.0, rel=1e-6)
    assert float(r.max_compression) == pytest.approx(x_max, rel=1e-6)
    assert float(r.contact_time) == pytest.approx(2.9432752 * x_max / 1.0, rel=1e-6)
    assert float(r.compression_time) == pytest.approx(float(r.contact_time) / 2, rel=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("unroll", [True, False], ids=["unrolled", "looped"])
def test_agrees_with_scipy_on_random_scenes(unroll):
    """All 200 random grid scenes (those inside the validity domain) against DOP853 at rtol 1e-12,
    to 1e-6; with the Runge-Kutta stages written out (the default) and looped (``for_derivatives``,
    the fit's)."""
    mat, sc = random_scenes(200, seed=11)
    r = simulate_jit(
        mat, sc, method=vi.Numerical(rtol=1e-9, atol=1e-12, unroll_stages=unroll), throw=False
    )
    valid = np.asarray(r.valid)
    assert valid.mean() > 0.95
    cf = simulate_jit(mat, sc, throw=False)
    checked = 0
    for i in np.flatnonzero(valid):
        mi = jax.tree_util.tree_map(lambda a: a[i], mat)
        si = jax.tree_util.tree_map(lambda a: a[i], sc)
        ref = scipy_reference(mi, si, float(cf.omega_x[i]), float(cf.omega_s[i]))
        speed = math.hypot(float(si.v_normal), float(si.v_tangential))
        assert float(r.restitution[i]) == pytest.approx(ref["restitution"], rel=1e-6), i
        assert float(r.contact_time[i]) == pytest.approx(ref["contact_time"], rel=1e-6), i
        assert float(r.max_compression[i]) == pytest.approx(ref["max_compression"], rel=1e-6), i
        assert abs(float(r.v_tangential_exit[i]) - ref["v_tangential_exit"]) <= 1e-6 * max(
            abs(ref["v_tangential_exit"]), speed
        ), i
        checked += 1
    assert checked >= 190


def test_example_agrees_with_scipy_and_differs_from_closed_form(example):
    material, scene = example
    r = simulate_jit(material, scene, method=TIGHT)
    cf = simulate_jit(material, scene)
    ref = scipy_reference(material, scene, float(cf.omega_x), float(cf.omega_s))
    for k, v in ref.items():
        assert float(getattr(r, k)) == pytest.approx(v, rel=1e-7), k
    # docs/model.md C: the gap is real
    assert abs(float(r.restitution) - float(cf.restitution)) > 0.1


@pytest.mark.slow
def test_force_criterion_ends_no_later_than_overlap(example):
    material, scene = example
    a = simulate_jit(
        material, scene, method=vi.Numerical(contact_end="force", rtol=1e-10, atol=1e-13)
    )
    b = simulate_jit(material, scene, method=vi.Numerical())
    assert float(a.contact_time) < float(b.contact_time)
    assert 0 < float(a.restitution) <= 1
    cf = simulate_jit(material, scene)
    ref = scipy_reference(
        material, scene, float(cf.omega_x), float(cf.omega_s), contact_end="force"
    )
    for k, v in ref.items():
        assert float(getattr(a, k)) == pytest.approx(v, rel=1e-7), k


@pytest.mark.slow
def test_max_steps_is_flagged(example):
    r = simulate_jit(*example, method=vi.Numerical(max_steps=3))
    assert vi.Status(int(r.status)) == vi.Status.MAX_STEPS_REACHED and not bool(r.valid)
    assert np.isfinite(float(r.restitution))
    with pytest.raises(RuntimeError, match="MAX_STEPS_REACHED"):
        vi.simulate(*example, method=vi.Numerical(max_steps=3))


def test_bad_options():
    with pytest.raises(ValueError, match="contact_end"):
        vi.Numerical(contact_end="never")


@pytest.mark.slow
def test_normal_only_integrates_three_states_and_agrees_with_scipy(monkeypatch):
    """tangential=False integrates Eq. (25) alone: Eq. (53) is never traced, the tangential fields
    are 0, and the normal observables agree with DOP853 to 1e-6 on random grid scenes, for both
    contact ends."""
    from viscoimpact_jax._method import nonlinear as _ode

    def boom(*a, **k):
        raise AssertionError("Eq. (53) traced")

    monkeypatch.setattr(_ode, "_shear_acceleration", boom)
    mat, sc = random_scenes(12, seed=5)
    cf = simulate_jit(mat, sc, throw=False)
    for end in ("overlap", "force"):
        method = vi.Numerical(rtol=1e-9, atol=1e-12, contact_end=end)
        r = vi.simulate(mat, sc, method=method, tangential=False, throw=False)
        for k in ("v_tangential_exit", "spin_exit", "omega_s", "F_s"):
            np.testing.assert_array_equal(np.asarray(getattr(r, k)), 0.0, err_msg=k)
        for i in np.flatnonzero(np.asarray(r.valid)):
            mi = jax.tree_util.tree_map(lambda a: a[i], mat)  # friction None: not a leaf
            si = jax.tree_util.tree_map(lambda a: a[i], sc)
            ref = scipy_reference(
                mi, si, float(cf.omega_x[i]), float(cf.omega_s[i]), contact_end=end
            )
            for k in ("restitution", "contact_time", "max_compression"):
                assert float(getattr(r, k)[i]) == pytest.approx(ref[k], rel=1e-6), (end, k, i)
    with pytest.raises(AssertionError, match="traced"):
        vi.simulate(mat, sc, method=vi.Numerical(), tangential=True, throw=False)
