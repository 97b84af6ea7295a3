"""The bootstrap's Taylor starts (fitting._sampling.taylor_start): the stencil's derivatives against
jax's nested forward mode, the squared polynomial against the square of the cubic evaluated
directly, Newton's minimum against scipy's least_squares on the same cubic residuals."""

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import least_squares

from fitting._sampling import taylor_start as ts

K = 4
# a smooth, non-polynomial residual function of 4 slots
A = np.random.default_rng(0).standard_normal((30, K))


def residuals(z):
    """30 cells: r_c(z) = exp(A_c . z / 4) + sin(A_c . z) - 1.5 (float64 through jax)."""
    u = jnp.asarray(A) @ z
    return jnp.exp(u / 4) + jnp.sin(u) - 1.5


Z0 = np.array([0.3, -0.2, 0.1, 0.4])


def test_monomials_are_all_exponents_up_to_the_degree_ordered_by_degree():
    for k in range(1, 6):
        for d in range(7):
            e = ts.monomials(k, d)
            assert e.shape == (math.comb(k + d, d), k)
            assert len({tuple(a) for a in e}) == e.shape[0]
            assert np.all(np.diff(e.sum(axis=1)) >= 0)
            if d:  # degree by degree: the monomials of lower degree come first, in the same order
                np.testing.assert_array_equal(
                    e[: math.comb(k + d - 1, d - 1)], ts.monomials(k, d - 1)
                )


def test_stencil_derivatives_match_nested_forward_mode():
    """Second and third derivatives from central differences of J at the stencil, against jax.jacfwd
    nested twice and three times: within O(h^2) (h = eps^(1/4) = 1.2e-4 in float64)."""
    h = float(np.finfo(float).eps) ** 0.25
    Z = ts.stencil(Z0, h)
    assert Z.shape == (1 + 2 * K + 2 * len(ts.mixed_pairs(K)), K) == (13, K)
    JT = np.stack([np.asarray(jax.jacfwd(residuals)(jnp.asarray(z))).T for z in Z])  # (P, k, cells)
    Kd, Td = ts.derivatives(JT, h)
    K_ref = np.asarray(jax.jacfwd(jax.jacfwd(residuals))(jnp.asarray(Z0)))
    T_ref = np.asarray(jax.jacfwd(jax.jacfwd(jax.jacfwd(residuals)))(jnp.asarray(Z0)))
    np.testing.assert_allclose(Kd, K_ref, atol=1e-7 * np.abs(K_ref).max())
    np.testing.assert_allclose(Td, T_ref, atol=1e-6 * np.abs(T_ref).max())


def test_mixed_pairs_reach_every_third_derivative_with_distinct_indices():
    for k in range(1, 7):
        pairs = set(ts.mixed_pairs(k))
        assert all(
            {(a, b), (a, c), (b, c)} & pairs for a, b, c in itertools.combinations(range(k), 3)
        )


def test_stencil_derivatives_for_other_slot_counts():
    """As above for k = 2, 3 and 5 free slots (the stencil's halves differ in size)."""
    h = float(np.finfo(float).eps) ** 0.25
    for k in (2, 3, 5):
        A_k = np.random.default_rng(k).standard_normal((20, k))

        def res_k(z):
            u = jnp.asarray(A_k) @ z
            return jnp.exp(u / 4) + jnp.sin(u) - 1.5

        z0 = np.linspace(-0.3, 0.4, k)
        JT = np.asarray(jax.vmap(jax.jacfwd(res_k))(jnp.asarray(ts.stencil(z0, h)))).transpose(
            0, 2, 1
        )
        Kd, Td = ts.derivatives(JT, h)
        K_ref = np.asarray(jax.jit(jax.jacfwd(jax.jacfwd(res_k)))(jnp.asarray(z0)))
        T_ref = np.asarray(jax.jit(jax.jacfwd(jax.jacfwd(jax.jacfwd(res_k))))(jnp.asarray(z0)))
        np.testing.assert_allclose(Kd, K_ref, atol=1e-7 * np.abs(K_ref).max())
        np.testing.assert_allclose(Td, T_ref, atol=1e-6 * np.abs(T_ref).max())


def cubic_model():
    z0 = jnp.asarray(Z0)
    r = np.asarray(residuals(z0))
    J = np.asarray(jax.jacfwd(residuals)(z0))
    Kr = np.asarray(jax.jacfwd(jax.jacfwd(residuals))(z0))
    Tr = np.asarray(jax.jacfwd(jax.jacfwd(jax.jacfwd(residuals)))(z0))
    return ts.taylor_coefficients(r, J.T, Kr, Tr, ts.monomials(K, 3)), r, J, Kr, Tr


def test_taylor_coefficients_give_the_cubic_taylor_polynomial_and_its_square():
    """p . d^a equals r + J d + d.K.d / 2 + T[d, d, d] / 6 (einsum of jax's tensors), and
    ``squared`` its square, at random d."""
    p, r, J, Kr, Tr = cubic_model()
    phi = ts.squared(p, K)
    e3, e6 = ts.monomials(K, 3), ts.monomials(K, 6)
    for d in np.random.default_rng(1).normal(0, 0.3, (5, K)):
        direct = (
            r
            + J @ d
            + 0.5 * np.einsum("ckl,k,l->c", Kr, d, d)
            + np.einsum("cklm,k,l,m->c", Tr, d, d, d) / 6
        )
        np.testing.assert_allclose(p @ np.prod(d**e3, axis=1), direct, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(phi @ np.prod(d**e6, axis=1), direct**2, rtol=1e-11, atol=1e-11)


def test_newton_minimum_is_scipys_least_squares_on_the_cubic():
    """The minimum of sum_c w_c (cubic_c(d))^2 for three weightings, by Newton's method from one
    Gauss-Newton step, against scipy.optimize.least_squares on the cubic residuals sqrt(w) *
    cubic(d) (tight tolerances). These residuals are O(1) at the minimum, far more than a fit's, so
    Newton gets 8 iterations here instead of the bootstrap's 2; ``refined_starts`` is ``minimize``
    on offset + moments @ matrix."""
    p, r, J, _, _ = cubic_model()
    phi = ts.squared(p, K)
    e3 = ts.monomials(K, 3)
    w = np.random.default_rng(2).integers(0, 3, (3, p.shape[0])).astype(float)
    gn = np.stack(
        [Z0 - np.linalg.lstsq(np.sqrt(wi)[:, None] * J, np.sqrt(wi) * r, rcond=None)[0] for wi in w]
    )
    got = Z0 + ts.minimize(w @ phi, gn - Z0, K, 10.0, iterations=8)
    wired = ts.refined_starts(
        {"z0": Z0, "offset": np.zeros(phi.shape[1]), "matrix": phi}, w, gn, 10.0
    )
    np.testing.assert_allclose(wired, Z0 + ts.minimize(w @ phi, gn - Z0, K, 10.0), rtol=1e-12)
    for i, wi in enumerate(w):
        ref = (
            least_squares(
                lambda d: np.sqrt(wi) * (p @ np.prod(d**e3, axis=1)),
                gn[i] - Z0,
                xtol=1e-15,
                ftol=1e-15,
                gtol=1e-15,
            ).x
            + Z0
        )
        np.testing.assert_allclose(got[i], ref, atol=1e-9)
        assert np.linalg.norm(got[i] - ref) < 1e-3 * np.linalg.norm(gn[i] - ref)  # Newton moved it


def test_a_failed_newton_keeps_its_start():
    """A start whose Newton point lies beyond the radius keeps its start, not a NaN or a far
    point."""
    p, *_ = cubic_model()
    phi = ts.squared(p, K)
    d0 = np.full((1, K), 0.01)
    np.testing.assert_array_equal(ts.minimize(phi[:1], d0, K, radius=1e-9), d0)
