"""Coulomb friction: the stick-slip motion of Numerical and the no-slip check of every method.

References: the rigid-body impulse laws of gross sliding, the no-slip path itself at mu = inf, an
independent scipy event integration of the same stick-slip law (benchmarks/scipy_model.py), central
differences, and a dense scipy evaluation of |F_t| / F_n on the no-slip solution.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import viscoimpact_jax as vi
from viscoimpact_jax._example import paper_example
from viscoimpact_jax._numerics import value_and_jacfwd

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import scipy_model  # noqa: E402

TIGHT = dict(rtol=1e-10, atol=1e-12)
FORCE_END = vi.Numerical(contact_end="force", **TIGHT)
OVERLAP_END = vi.Numerical(contact_end="overlap", **TIGHT)


def _arrays(material, scene):
    """Every field as a float64 0-d array, so one compiled program serves every call (friction
    traced: the stick-slip path, also at mu = inf)."""

    def cast(tree):
        return jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float64), tree)

    return cast(material), cast(scene)


_force_end = jax.jit(lambda m, s: vi.simulate(m, s, FORCE_END, throw=False))
_overlap_end = jax.jit(lambda m, s: vi.simulate(m, s, OVERLAP_END, throw=False))


def _case(friction, v_tangential=1.0, spin=0.0, **material):
    """The paper's example with ``friction``; v_tangential is the paper's V0y (the contact point's
    velocity, in which the reference integrations are written)."""
    m, s = paper_example()
    m = dataclasses.replace(m, friction=friction, **material)
    return _arrays(m, vi.Scene.paper(s.radius, s.mass, s.v_normal, v_tangential, spin))


def _float(r, name):
    return float(getattr(r, name))


@pytest.mark.slow
def test_zero_friction_keeps_tangential_velocity_and_spin():
    m, s = _case(0.0, v_tangential=1.3, spin=40.0)
    r = _force_end(m, s)
    assert int(r.status) == 0 and bool(r.sliding)
    # mu = 0: no tangential force, so y' and the spin keep their initial values V0y + R omega and
    # omega
    np.testing.assert_allclose(_float(r, "v_tangential_exit"), 1.3 + 0.01 * 40.0, rtol=1e-12)
    np.testing.assert_allclose(_float(r, "spin_exit"), 40.0, rtol=1e-12)


@pytest.mark.slow
def test_gross_sliding_follows_the_impulse_laws():
    """Sliding from the first instant to the end: Delta v_t = -mu J_n / m, Delta omega = (5/2) mu
    J_n / (m R) with J_n = m (1 + e) V0x. At x -> 0 the slip test compares the viscous parts of both
    forces:
    |F_t| / F_n -> (G''/omega_s) V0y / (2 (E''/omega_x) V0x) = 0.106 for the example, above mu =
    0.01."""
    mu = 0.01
    m, s = _case(mu)
    r = _force_end(m, s)
    start_ratio = (float(m.G_loss) / _float(r, "omega_s")) / (
        2 * float(m.E_loss) / _float(r, "omega_x")
    )
    assert start_ratio > 10 * mu and bool(r.sliding) and int(r.status) == 0
    impulse = (1.0 + _float(r, "restitution")) * float(s.v_normal)  # J_n / m
    np.testing.assert_allclose(_float(r, "v_tangential_exit") - 1.0, -mu * impulse, rtol=1e-8)
    np.testing.assert_allclose(
        _float(r, "spin_exit"), 2.5 * mu * impulse / float(s.radius), rtol=1e-8
    )


def test_initial_stick_bounds_the_deviation_from_the_impulse_laws():
    """mu = 0.15 is above the ratio at first contact (0.106): the contact sticks, then slides to the
    end. While it sticks |F_t| <= mu F_n, so the deviation from the gross-sliding law is at most 2
    mu J_stick / m, J_stick the normal impulse of the sticking phase (from the scipy reference: 0.7
    % of J_n here)."""
    mu = 0.15
    m, s = _case(mu)
    r = _force_end(m, s)
    ref = scipy_model.integrate_stick_slip(
        m, s, _float(r, "omega_x"), _float(r, "omega_s"), mu, contact_end="force"
    )
    assert len(ref["switches"]) == 1  # stick, then slip to the end
    j_stick = float(s.v_normal) - ref["switch_states"][0][1]  # J_stick / m = V0x - x'(t_switch)
    impulse = (1.0 + _float(r, "restitution")) * float(s.v_normal)
    deviation = abs(_float(r, "v_tangential_exit") - 1.0 + mu * impulse)
    assert 0.003 < j_stick / impulse < 0.02
    assert 0 < deviation <= 2 * mu * j_stick


@pytest.mark.slow
def test_infinite_friction_is_the_no_slip_solution():
    m, s = _case(math.inf, v_tangential=0.7, spin=-30.0)
    r = _force_end(m, s)  # through the stick-slip program, which never slides at mu = inf
    m0, s0 = paper_example()
    plain = vi.simulate(
        m0, vi.Scene.paper(s0.radius, s0.mass, s0.v_normal, 0.7, -30.0), FORCE_END, throw=False
    )
    for name in (
        "restitution",
        "contact_time",
        "v_tangential_exit",
        "spin_exit",
        "friction_required",
    ):
        np.testing.assert_allclose(_float(r, name), _float(plain, name), rtol=1e-10, err_msg=name)
    assert not bool(r.sliding)


@pytest.mark.parametrize("end", ["force", "overlap"])
def test_matches_an_independent_scipy_event_integration(end):
    rng = np.random.default_rng(15)
    simulate = _force_end if end == "force" else _overlap_end
    for _ in range(3):
        mu, vy, spin = rng.uniform(0.05, 0.8), rng.uniform(0.3, 3.0), rng.uniform(-60, 60)
        m, s = _case(mu, v_tangential=vy, spin=spin)
        r = simulate(m, s)
        ref = scipy_model.integrate_stick_slip(
            m, s, _float(r, "omega_x"), _float(r, "omega_s"), mu, contact_end=end
        )
        scale = vy + 0.01 * abs(spin) + 1.0
        assert abs(_float(r, "v_tangential_exit") - ref["v_tangential_exit"]) <= 1e-7 * scale
        assert abs(_float(r, "spin_exit") - ref["spin_exit"]) * 0.01 <= 1e-7 * scale
        assert abs(_float(r, "restitution") - ref["restitution"]) <= 1e-7


@pytest.mark.slow
def test_jacobian_matches_central_differences_through_switches():
    """mu = 0.3: stick, slip, stick again, and a last slip (4 switches), each with its implicit
    derivative; with the looped Runge-Kutta stages of the fit's derivative programs
    (``for_derivatives``; both variants' values are checked against scipy in tests/test_ode.py),
    which compile in a third of the time."""
    m, s = _case(0.3)
    method = dataclasses.replace(FORCE_END, unroll_stages=False)
    names = ("friction", "G_storage", "v_tangential")

    def f(p):
        mm = dataclasses.replace(m, friction=p[0], G_storage=p[1])
        r = vi.simulate(mm, dataclasses.replace(s, v_tangential=p[2]), method, throw=False)
        return jnp.stack([r.v_tangential_exit, r.spin_exit])

    p0 = np.array(
        [float(getattr(m, n)) if n != "v_tangential" else float(s.v_tangential) for n in names]
    )
    h = 1e-5 * np.abs(p0)
    points = np.concatenate([p0[None], p0 + np.diag(h), p0 - np.diag(h)])
    # one compiled program: the values at every point and the Jacobian (used at p0 only)
    values, J = jax.jit(jax.vmap(lambda p: value_and_jacfwd(f, p)))(jnp.asarray(points))
    values, J = np.asarray(values), np.asarray(J[0])
    k = len(p0)
    for j in range(k):
        fd = (values[1 + j] - values[1 + k + j]) / (2 * h[j])
        np.testing.assert_allclose(J[:, j], fd, rtol=1e-5, err_msg=names[j])


@pytest.mark.slow
def test_friction_required_is_where_the_no_slip_solution_starts_to_slide():
    m, s = _case(math.inf)
    required = _float(_force_end(m, s), "friction_required")
    m0, s0 = paper_example()
    r0 = vi.simulate(m0, s0, FORCE_END, throw=False)
    dense = scipy_model.force_ratio_peak(m0, s0, _float(r0, "omega_x"), _float(r0, "omega_s"))
    # |F_t| / F_n of the no-slip solution, densely
    np.testing.assert_allclose(required, dense, rtol=1e-7)
    above = _force_end(dataclasses.replace(m, friction=jnp.asarray(required * (1 + 1e-6))), s)
    below = _force_end(dataclasses.replace(m, friction=jnp.asarray(required * (1 - 1e-3))), s)
    assert not bool(above.sliding) and bool(below.sliding)


def test_closed_form_friction_required_from_its_own_forces():
    """The closed form's forces are those of its linear equations: F_n = -m x'', F_t = -(2/7) m
    y_s'', here by central differences of its velocities on a dense grid of the public
    trajectory."""
    m, s = paper_example()
    r = vi.simulate(m, s, vi.ClosedForm(), throw=False)
    t = np.linspace(0.0, _float(r, "contact_time"), 200001)
    tr = vi.trajectory(m, s, t, vi.ClosedForm(), throw=False)
    F_n = -float(s.mass) * np.gradient(np.asarray(tr.x_dot), t)
    F_t = -(2.0 / 7.0) * float(s.mass) * np.gradient(np.asarray(tr.y_s_dot), t)
    t1 = _float(r, "compression_time")
    level = 0.25 * np.interp(t1, t, F_n)
    # the first sample past t_c; t_c by linear interpolation
    k = np.argmax((t > t1) & (F_n < level))
    w = (F_n[k - 1] - level) / (F_n[k - 1] - F_n[k])
    ratio = np.abs(F_t / F_n)
    at_t_c = ratio[k - 1] + w * (ratio[k] - ratio[k - 1])
    np.testing.assert_allclose(
        _float(r, "friction_required"), max(ratio[:k].max(), at_t_c), rtol=1e-6
    )


@pytest.mark.slow
def test_similarity_friction_required_matches_the_numerical_method():
    m, s = paper_example()
    tight = vi.simulate(m, s, OVERLAP_END, throw=False)
    sim = vi.simulate(m, s, vi.Similarity(), throw=False)
    np.testing.assert_allclose(
        _float(sim, "friction_required"), _float(tight, "friction_required"), rtol=1e-4
    )


@pytest.mark.parametrize(
    "method", [vi.ClosedForm(), vi.Similarity()], ids=["closed_form", "similarity"]
)
def test_no_slip_methods_flag_sliding(method):
    m, s = paper_example()
    below = dataclasses.replace(m, friction=0.2)
    with pytest.raises(
        vi.SolverError,
        match=r"friction = 0.2 is below friction_required = [0-9.]+: .*Numerical\(\)",
    ):
        vi.simulate(below, s, method)
    r = jax.jit(
        lambda mu: vi.simulate(dataclasses.replace(m, friction=mu), s, method, throw=False)
    )(jnp.array([0.2, 5.0]))
    assert np.asarray(r.status).tolist() == [int(vi.Status.SLIDING), 0]
    assert np.asarray(r.valid).tolist() == [False, True] and np.asarray(r.sliding).tolist() == [
        True,
        False,
    ]


def test_friction_domain():
    m, s = paper_example()
    with pytest.raises(vi.DomainError, match=r"friction = -0.1 must be >= 0"):
        vi.simulate(dataclasses.replace(m, friction=-0.1), s)
    with pytest.raises(vi.DomainError, match=r"friction = nan must be finite"):
        vi.simulate(dataclasses.replace(m, friction=math.nan), s)
    elastic_shear = dataclasses.replace(m, G_loss=0.0, friction=0.3)
    assert int(_force_end(*_arrays(elastic_shear, s)).status) == int(vi.Status.NONPOSITIVE_INPUT)


@pytest.mark.slow
def test_fit_recovers_friction_and_shear_modulus_from_oblique_impacts():
    """Synthetic oblique impacts over 5-75 degrees at 1.5 m/s, made with the tight numerical method
    at mu = 0.3; fitted at rtol 1e-8 from mu = 0.42 and 1.3 G' (E', E'', k_p and tan_G held)."""
    import fitting

    m, s = paper_example()
    truth = dataclasses.replace(m, friction=0.3)
    theta = np.deg2rad(np.linspace(5.0, 75.0, 8))
    n = theta.size
    scenes = dataclasses.replace(
        s, v_normal=jnp.asarray(1.5 * np.cos(theta)), v_tangential=jnp.asarray(1.5 * np.sin(theta))
    )
    r = _force_end(*_arrays(dataclasses.replace(truth, friction=jnp.full(n, 0.3)), scenes))
    # sticking and sliding rows
    assert np.all(np.asarray(r.status) == 0) and 0 < np.asarray(r.sliding).sum() < n
    impacts = fitting.Impacts.from_arrays(
        np.full(n, float(s.radius)),
        np.full(n, float(s.mass)),
        np.asarray(scenes.v_normal),
        np.asarray(scenes.v_tangential),
        np.zeros(n),
        v_tangential_exit=np.asarray(r.v_tangential_exit),
        spin_exit=np.asarray(r.spin_exit),
    )
    fix = {
        "E_storage": float(m.E_storage),
        "E_loss": float(m.E_loss),
        "k_p": float(m.k_p),
        "tan_G": 0.2,
    }
    init = {
        "G_storage": 1.3 * float(m.G_storage),
        "G_loss": 0.26 * float(m.G_storage),
        "friction": 0.42,
        "E_storage": float(m.E_storage),
        "E_loss": float(m.E_loss),
        "k_p": float(m.k_p),
    }
    # the paper's example at 1.5 m/s: max_compression / radius = 0.14-0.17, beyond the default limit
    # 0.1
    res = fitting.fit(
        impacts,
        method=vi.Numerical(contact_end="force", rtol=1e-8, atol=1e-10),
        fix=fix,
        init=init,
        fit_friction=True,
        max_deformation=None,
    )
    assert res.converged, res.status
    np.testing.assert_allclose(res.parameters["friction"], 0.3, rtol=1e-4)
    np.testing.assert_allclose(res.parameters["G_storage"], float(m.G_storage), rtol=1e-4)
    assert res.determined["friction"] and res.determined["G_storage"]
    assert 0 < res.slip_check["sliding_rows"] < n


def test_material_option_and_fit_json_carry_friction(tmp_path):
    import json

    from fitting.cli.scenes import parse_material

    m, _ = parse_material(
        "E_storage=2e6,E_loss=4e5,G_storage=6.7e5,G_loss=1.3e5,k_p=1.414,friction=0.1"
    )
    assert float(m.friction) == 0.1
    path = tmp_path / "fit.json"
    path.write_text(
        json.dumps(
            {
                "parameters": {
                    "E_storage": 2e6,
                    "E_loss": 4e5,
                    "G_storage": 6.7e5,
                    "G_loss": 1.3e5,
                    "k_p": 1.414,
                    "k_h": 1.0,
                    "friction": None,
                }
            }
        )
    )
    m, _ = parse_material(str(path))
    assert m.friction is None  # null in a fit JSON: no slip


def test_no_slip_fit_refuses_a_coulomb_limit():
    import fitting

    impacts = fitting.Impacts.from_arrays([0.01], [0.03], [1.0], [1.0], restitution=[0.5])
    with pytest.raises(
        ValueError, match=r"friction = 0.09 is a Coulomb limit, which only Numerical\(\) integrates"
    ):
        fitting.fit(impacts, fix={"friction": 0.09})
    with pytest.raises(ValueError, match=r"fit_friction needs method=Numerical\(\)"):
        fitting.fit(impacts, fit_friction=True)
