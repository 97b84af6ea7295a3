"""Rate-dependent material models (viscoimpact_jax._rate) against independent references:
Brilliantov's viscoelastic Hertz law integrated by scipy, the Ramirez series, the Zener limits, the
Prony/Zener identity, the fixed point of Eq. (78) and central differences of its implicit
derivative."""

import dataclasses
from math import gamma, pi, sqrt

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import viscoimpact_jax as vi
from viscoimpact_jax._rate import frequency_residual, loading_frequency

R, RHO = 0.01, 1200.0  # a 20 mm polymer ball [m, kg/m^3]
SPEEDS = np.array([0.1, 1.0, 10.0])
KV = vi.KelvinVoigt(E=50e6, eta_E=1.5e3, k_p=1.2, G=20e6, eta_G=1e3)
ZENER = vi.Zener(E_relaxed=20e6, E_unrelaxed=26e6, tau_E=2e-4, k_p=1.2, tie_poisson=0.45)


def brilliantov_rebound(k, A, m, V):
    """scipy DOP853 of m x'' = -k (x^(3/2) + (3/2) A x^(1/2) x'), x(0) = 0, x'(0) = V, to the return
    to x = 0: restitution [-] and contact time [s]."""
    rho = k / m

    def rhs(t, y):
        x = max(y[0], 0.0)
        return [y[1], -rho * (x**1.5 + 1.5 * A * sqrt(x) * y[1])]

    def end(t, y):
        return y[0]

    end.terminal, end.direction = True, -1
    T = 10.0 * V**-0.2 * rho**-0.4
    sol = solve_ivp(
        rhs,
        (0.0, T),
        [0.0, V],
        method="DOP853",
        rtol=1e-12,
        atol=1e-15 * V,
        events=end,
        first_step=1e-8 * T,
    )
    return -sol.y_events[0][0][1] / V, sol.t_events[0][0]


def test_kelvin_voigt_numerical_is_brilliantov_law():
    """KV through Eq. (25) at omega* is F = k (x^(3/2) + (3/2) A x^(1/2) x'), A = 2 eta_E / E, k =
    (4/3) k_p E R^(1/2): restitution and contact time against scipy to 1e-7."""
    sc = vi.Scene.sphere(R, RHO, jnp.asarray(SPEEDS))
    r = vi.simulate(KV, sc, method=vi.Numerical(rtol=1e-10, atol=1e-13), tangential=False)
    k = 4.0 / 3.0 * KV.k_p * KV.E * sqrt(R)
    A = 2.0 * KV.eta_E / KV.E
    m = float(sc.mass)
    for i, V in enumerate(SPEEDS):
        e, t_c = brilliantov_rebound(k, A, m, V)
        assert float(r.restitution[i]) == pytest.approx(e, rel=1e-7)
        assert float(r.contact_time[i]) == pytest.approx(t_c, rel=1e-7)
    assert np.all(np.asarray(r.status) == 0)


def test_kelvin_voigt_follows_ramirez_series_over_three_decades():
    """1 - e = C1 beta - C2 beta^2 + O(beta^3), beta = (3/2) A (k/m)^(2/5) V0x^(1/5) (Ramirez et al.
    1999, C1 = Gamma(3/5) sqrt(pi) / (2^(1/5) 5^(2/5) Gamma(21/10)), C2 = 3/5 C1^2), V0x = 0.01-10
    m/s."""
    C1 = gamma(0.6) * sqrt(pi) / (2**0.2 * 5**0.4 * gamma(2.1))
    C2 = 0.6 * C1**2
    kv = vi.KelvinVoigt(E=50e6, eta_E=100.0, k_p=1.2, tie_poisson=0.5)
    V = np.geomspace(0.01, 10.0, 7)
    sc = vi.Scene.sphere(R, RHO, jnp.asarray(V))
    e = np.asarray(vi.simulate(kv, sc, method=vi.Similarity(), tangential=False).restitution)
    rho = 4.0 / 3.0 * kv.k_p * kv.E * sqrt(R) / float(sc.mass)
    beta = 1.5 * (2.0 * kv.eta_E / kv.E) * rho**0.4 * V**0.2
    assert beta.min() > 1e-3 and beta.max() < 0.1
    residual = (1.0 - e) - (C1 * beta - C2 * beta**2)
    assert np.all(np.abs(residual) <= beta**3)
    assert np.all(np.diff(e) < 0)  # the speed trend constant moduli cannot make


def test_kelvin_voigt_moduli():
    m = KV.at(2000.0)
    assert float(m.E_storage) == KV.E and float(m.E_loss) == pytest.approx(
        2000.0 * KV.eta_E, rel=1e-15
    )
    assert float(m.G_loss) == pytest.approx(2000.0 * KV.eta_G, rel=1e-15)


@pytest.mark.parametrize("tau, limit", [(1e-12, "E_relaxed"), (1e6, "E_unrelaxed")])
def test_zener_limits_are_elastic_materials(tau, limit):
    """tau -> 0 gives the relaxed elastic material, tau -> inf the unrelaxed one (ClosedForm and
    Similarity)."""
    z = vi.Zener(
        E_relaxed=20e6,
        E_unrelaxed=26e6,
        tau_E=tau,
        k_p=1.2,
        G_relaxed=8e6,
        G_unrelaxed=9e6,
        tau_G=tau,
    )
    E = getattr(z, limit)
    G = z.G_relaxed if limit == "E_relaxed" else z.G_unrelaxed
    elastic = vi.Material(E, 0.0, G, 0.0, 1.2)
    sc = vi.Scene.sphere(R, RHO, jnp.asarray(SPEEDS), v_tangential=0.5)
    for method in (vi.ClosedForm(), vi.Similarity()):
        a, b = vi.simulate(z, sc, method=method), vi.simulate(elastic, sc, method=method)
        for f in (
            "restitution",
            "contact_time",
            "max_compression",
            "v_tangential_exit",
            "spin_exit",
        ):
            np.testing.assert_allclose(
                getattr(a, f), getattr(b, f), rtol=1e-5, atol=1e-9, err_msg=f
            )


def test_fractional_zener_at_alpha_one_is_zener_and_prony_one_term_is_zener():
    fz = vi.FractionalZener(20e6, 26e6, 2e-4, 1.0, 1.2, tie_poisson=0.45)
    pr = vi.Prony(20e6, jnp.array([6e6]), jnp.array([2e-4]), 1.2, tie_poisson=0.45)
    w = jnp.geomspace(1.0, 1e7, 15)
    for other in (fz, pr):
        for pair in ("E", "G"):
            np.testing.assert_allclose(other.modulus(pair, w), ZENER.modulus(pair, w), rtol=1e-13)
    # the textbook Zener at omega tau = 1: E' = (E_r + E_u) / 2, E'' = (E_u - E_r) / 2
    S, L = ZENER.modulus("E", 1.0 / ZENER.tau_E)
    assert float(S) == pytest.approx(23e6, rel=1e-14) and float(L) == pytest.approx(3e6, rel=1e-14)
    # tie_poisson: G* = E* / (2 (1 + nu))
    np.testing.assert_allclose(
        ZENER.modulus("G", w), np.asarray(ZENER.modulus("E", w)) / 2.9, rtol=1e-15
    )


MODELS = {
    "kelvin-voigt": KV,
    "zener": ZENER,
    "fractional-zener": vi.FractionalZener(20e6, 60e6, 1e-5, 0.3, 1.2, tie_poisson=0.45),
    "prony": vi.Prony(
        20e6,
        jnp.array([2e6, 4e6, 2e6]),
        jnp.geomspace(1e-6, 1e-3, 3),
        1.2,
        G_inf=8e6,
        G_weights=jnp.array([1e6, 2e6, 1e6]),
    ),
}


@pytest.mark.parametrize("name", list(MODELS))
def test_fixed_point_and_its_implicit_derivative(name):
    """|omega* - omega_x(model.at(omega*))| <= 1e-12 relative; d omega* / d(parameter) and d/dV0x
    equal central differences to 1e-6; omega_eval reports omega* and the closed form's omega_x
    agrees with it."""
    model = MODELS[name]
    sc = vi.Scene.sphere(R, RHO, jnp.asarray(SPEEDS))
    w = vi.impact_frequency(model, sc)
    assert np.all(np.asarray(frequency_residual(model, sc, w)) <= 1e-12)
    r = vi.simulate(model, sc)
    np.testing.assert_allclose(r.omega_eval, w, rtol=1e-15)
    np.testing.assert_allclose(r.omega_x, w, rtol=1e-12)
    leaf = {
        "kelvin-voigt": "eta_E",
        "zener": "tau_E",
        "fractional-zener": "alpha_E",
        "prony": "E_inf",
    }[name]
    x0 = float(getattr(model, leaf))

    def omega_of(x, v):
        m = dataclasses.replace(model, **{leaf: x})
        return vi.impact_frequency(m, vi.Scene.sphere(R, RHO, v))

    for arg, x in ((0, x0), (1, 1.0)):
        g = jax.grad(omega_of, argnums=arg)(x0, 1.0)
        h = 1e-5 * x
        args_p, args_m = [x0, 1.0], [x0, 1.0]
        args_p[arg] += h
        args_m[arg] -= h
        fd = (omega_of(*args_p) - omega_of(*args_m)) / (2 * h)
        assert float(g) == pytest.approx(float(fd), rel=1e-6)


def test_domain_checked_at_the_impact_frequency():
    """A Zener whose loss tangent at omega* exceeds 1/3 (but not at low frequency): eager
    DomainError naming tan_E; under jit the status flags it, never a silent value."""
    z = vi.Zener(E_relaxed=10e6, E_unrelaxed=40e6, tau_E=1e-4, k_p=1.2, tie_poisson=0.45)
    assert float(z.at(1.0).tan_E) < 1e-3
    sc = vi.Scene.sphere(R, RHO, 1.0)
    with pytest.raises(vi.DomainError, match="tan_E"):
        vi.simulate(z, sc)
    r = jax.jit(lambda m, s: vi.simulate(m, s, throw=False))(z, sc)
    assert int(r.status) == vi.Status.TAN_E_OUT_OF_DOMAIN and not bool(r.valid)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_edge_grid_finite(dtype):
    """omega*, the rebound and the gradient stay finite over extreme models (tan at its bound, taus
    from 1e-12 to 1e6 s, alpha -> 0, no loss) and speeds 1e-3-100 m/s, in float32 and float64."""
    V = jnp.asarray(np.geomspace(1e-3, 100.0, 6), dtype)
    taus = jnp.asarray(np.geomspace(1e-12, 1e6, 7), dtype)
    f = dtype

    def run(tau, alpha, eta):
        models = (
            vi.Zener(f(2e7), f(2.6e7), tau, f(1.2), tie_poisson=0.45),
            vi.FractionalZener(f(2e7), f(2e9), tau, alpha, f(1.2), tie_poisson=0.45),
            vi.KelvinVoigt(f(5e7), eta, f(1.2), tie_poisson=0.45),
        )
        out = []
        for m in models:
            sc = vi.Scene.sphere(f(R), f(RHO), V[:, None])
            r = vi.simulate(m, sc, throw=False)
            out += [r.omega_eval, r.restitution, r.contact_time]
        return out

    run_jit = jax.jit(run)
    for alpha in (1e-3, 0.5, 1.0):
        for eta in (0.0, 1e5):
            outs = run_jit(taus[None, :], f(alpha), f(eta))
            assert all(np.all(np.isfinite(np.asarray(o))) for o in outs)
            assert all(o.dtype == dtype for o in outs)
    g = jax.jit(jax.grad(lambda t: jnp.sum(run(t, f(0.5), f(1e3))[0])))(taus[None, :])
    assert np.all(np.isfinite(np.asarray(g)))


def test_loading_frequency_is_the_closed_form_omega_x():
    m = vi.Material(20e6, 2e6, 8e6, 1e6, 1.2)
    sc = vi.Scene.sphere(R, RHO, jnp.asarray(SPEEDS))
    np.testing.assert_allclose(
        loading_frequency(m, sc.radius, sc.mass, sc.v_normal),
        vi.simulate(m, sc).omega_x,
        rtol=1e-14,
    )
    np.testing.assert_allclose(vi.impact_frequency(m, sc), vi.simulate(m, sc).omega_x, rtol=1e-12)


@pytest.mark.slow
def test_vmap_over_models_and_scenes_equals_broadcasting():
    """simulate of a rate model under jax.vmap (over the model's parameters and the scenes) equals
    one broadcast call, with ClosedForm and Similarity."""
    taus = jnp.array([1e-4, 2e-4, 4e-4])
    sc = vi.Scene.sphere(R, RHO, jnp.asarray(SPEEDS), v_tangential=0.3)
    for method in (vi.ClosedForm(), vi.Similarity()):

        def one(tau, v):
            z = vi.Zener(20e6, 26e6, tau, 1.2, tie_poisson=0.45)
            return vi.simulate(
                z, vi.Scene.sphere(R, RHO, v, v_tangential=0.3), method=method, throw=False
            )

        mapped = jax.vmap(one)(taus, sc.v_normal)
        whole = vi.simulate(
            vi.Zener(20e6, 26e6, taus, 1.2, tie_poisson=0.45), sc, method=method, throw=False
        )
        for f in ("restitution", "omega_eval", "v_tangential_exit"):
            np.testing.assert_allclose(getattr(mapped, f), getattr(whole, f), rtol=1e-12, err_msg=f)
