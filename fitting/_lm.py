"""Trust-region Levenberg-Marquardt on the weighted residuals: the numerics behind ``fitting.LevenbergMarquardt``
(``fitting._solvers``).

The fit is a small nonlinear least-squares problem (<= 5 slots, thousands of residuals). Each accepted step
costs one forward-mode pass for the normal equations, H = J^T J and g = J^T r, with the k tangent
directions batched on the leading axis (no Jacobian of shape (N, k) is formed); a rejected step costs one
residual evaluation. The step minimises the Gauss-Newton model within a trust region |delta| <= Delta
(Levenberg 1944, Marquardt 1963, in the trust-region form of More 1978): delta(lambda) =
-(H + lambda I)^-1 g with lambda = 0 when the Gauss-Newton step fits, else lambda > 0 such that
|delta| = Delta, from Newton's method on 1/|delta(lambda)| (Hebden 1973) in H's eigenbasis. The radius
follows the gain ratio rho = actual / predicted decrease as in scipy's ``least_squares(method="trf")``:
Delta <- |delta| / 4 when rho < 1/4, Delta <- 2 Delta when rho > 3/4 on the boundary; a step is taken when
it lowers the cost.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

XTOL_EPS = 16.0  # the xtol test never asks for less than 16 eps: 1.9e-6 in float32 (float64 keeps xtol = 1e-10)
NEWTON_ITERATIONS = 12  # for lambda; the trust-region step need not meet |delta| = Delta exactly


def sum_of_squares(r):
    """|r|^2 over a pytree of residual arrays."""
    return sum(jnp.sum(x * x) for x in jax.tree_util.tree_leaves(r))


def value_and_tangents(fun, z):
    """``(fun(z), T)``: T holds fun's tangents along each coordinate of z (1-D), stacked on a leading axis
    (forward mode). Unlike ``jax.jacfwd`` (tangent axis last), the leading axis keeps each tangent a
    contiguous, vectorisable array."""
    eye = jnp.eye(z.shape[0], dtype=z.dtype)
    return jax.vmap(lambda v: jax.jvp(fun, (z,), (v,)), out_axes=(None, 0))(eye)


def normal_equations(residual_fn, z):
    """r(z), H = J^T J, g = J^T r and the cost 0.5 |r|^2 (inf where not finite), from one forward-mode pass.
    r may be a pytree of arrays (the fit's: one per observable); J^T is formed leaf by leaf, (k, N_leaf)."""
    r, T = value_and_tangents(residual_fn, z)
    return (r, *_normal_from_tangents(r, T, z))


def _normal_from_tangents(r, T, z):
    r_leaves = [x.reshape(-1) for x in jax.tree_util.tree_leaves(r)]
    T_leaves = [t.reshape(z.shape[0], -1) for t in jax.tree_util.tree_leaves(T)]
    H = sum(t @ t.T for t in T_leaves)
    g = sum(t @ x for t, x in zip(T_leaves, r_leaves))
    cost = 0.5 * sum_of_squares(r)
    ok = jnp.isfinite(cost) & jnp.all(jnp.isfinite(H)) & jnp.all(jnp.isfinite(g))
    return H, g, jnp.where(ok, cost, jnp.inf)


def _evaluate(residual_fn, z, has_aux):
    """H, g, cost at z, and with has_aux (residual_fn returns (r, aux)) also (r, J^T, aux) there, else ()."""
    if not has_aux:
        r, T = value_and_tangents(residual_fn, z)
        return _normal_from_tangents(r, T, z), ()
    (r, aux), (T, _) = value_and_tangents(residual_fn, z)
    return _normal_from_tangents(r, T, z), (r, T, aux)


def _gauss_newton(H, g):
    """H's eigenbasis and the Gauss-Newton step -H^+ g in it (eigenvalues below 1e-12 of the largest are
    treated as zero: those directions are left alone)."""
    lam_H, V = jnp.linalg.eigh(H)
    c = V.T @ g
    floor = 1e-12 * jnp.maximum(jnp.max(lam_H), jnp.finfo(H.dtype).tiny)
    lam_H = jnp.maximum(lam_H, 0.0)
    keep = lam_H > floor
    return lam_H, V, c, floor, jnp.where(keep, -c / jnp.where(keep, lam_H, 1.0), 0.0)


def predicted_decrease(decomposition):
    """The decrease of the cost 0.5 |r|^2 that the Gauss-Newton model predicts for its full step, g^T H^+ g / 2,
    from ``decomposition`` = ``_gauss_newton(H, g)`` (H's eigenvalues below 1e-12 of the largest treated as
    zero)."""
    _, _, c, _, gn = decomposition
    return -0.5 * c @ gn  # gn = -c / lambda in H's eigenbasis, where kept


def trust_region_step(H, g, radius, decomposition=None):
    """argmin g.d + d.H d / 2 subject to |d| <= radius, for symmetric H >= 0 (directions with H's eigenvalue
    below 1e-12 of the largest and no gradient are left alone). ``decomposition``: ``_gauss_newton(H, g)``
    where the caller has it. Returns the step and whether it is the Gauss-Newton step (inside the region)."""
    lam_H, V, c, floor, gn = _gauss_newton(H, g) if decomposition is None else decomposition
    gn_norm = jnp.linalg.norm(gn)

    def newton(_, lam):
        d2 = lam_H + lam
        norm = jnp.sqrt(jnp.sum((c / d2) ** 2))
        slope = jnp.sum(c**2 / d2**3)  # d(1/|d|)/dlam * |d|^3
        lam_new = lam - (1.0 / norm - 1.0 / radius) * norm**3 / slope
        return jnp.maximum(lam_new, floor)

    lam0 = floor  # below the root: Newton on 1/|d(lambda)| then increases monotonically towards it
    lam = jax.lax.fori_loop(0, NEWTON_ITERATIONS, newton, lam0)
    constrained = -c / (lam_H + lam)
    constrained = constrained * jnp.minimum(1.0, radius / jnp.maximum(jnp.linalg.norm(constrained), floor))
    inside = gn_norm <= radius
    step = V @ jnp.where(inside, gn, constrained)
    return jnp.where(jnp.all(jnp.isfinite(step)), step, 0.0), inside


def solve(residual_fn, z0, n_residuals, tol, max_steps: int, config, limit=None, end_init=None):
    """Minimise 0.5 |r(z)|^2 / n from z0 (1-D). Returns z, mean loss, |grad of the mean loss|, steps,
    loss history (max_steps,), like the L-BFGS loop of ``fit``, and whether it converged: the Gauss-Newton
    step from z is below xtol (scipy's ``xtol`` test), or |grad| < tol. It stops when the step is below
    xtol, after max_steps (or ``limit``, a traced cap below it), or when the trust radius collapses (no step
    lowers the cost). A loop that ends otherwise still counts as converged when the Gauss-Newton model predicts
    a decrease of at most ``config.ftol`` times the cost for its full step (``predicted_decrease``): the
    model's own noise (an adaptive integrator's tolerance) then hides any further decrease, and no trial step
    is accepted; a seventh output says which loops converged that way. ``residual_fn(z) -> r`` (an array or a
    pytree of arrays), traceable. With ``end_init`` (zeros shaped as (r, J^T leaf by leaf, aux), which the
    caller knows: tracing the model for them would cost as much as tracing the fit) it returns (r, aux), and an
    eighth output holds (r, J^T, aux) at the returned z:
    the fit's report reads them there instead of compiling another forward-mode pass of the model.

    Each iteration evaluates the normal equations once, at the trial point, and the first iteration evaluates
    them at z0: the program holds one copy of the forward-mode model. A copy for z0, a residual-only copy for
    the trial cost and a ``lax.cond``-guarded one for accepted steps made the fit's Similarity programs
    compile 2-3x slower (docs/architecture.md, "Measured design choices"); a rejected step now costs a
    forward-mode pass instead of a residual evaluation, which under ``vmap`` (the multi-start fits) the cond
    evaluated anyway."""
    n = jnp.maximum(jnp.asarray(n_residuals, z0.dtype), 1.0)
    eps = jnp.finfo(z0.dtype).eps
    has_aux = end_init is not None
    xtol = max(config.xtol, XTOL_EPS * float(eps))  # float32: a step below 1e-10 relative is not representable

    def step(carry):
        z, H, g, cost, radius, k, hist, _, _, end, dec = carry
        first = k < 0  # the evaluation at z0
        delta, _inside = trust_region_step(H, g, radius, dec)
        delta = jnp.where(first, 0.0, delta)
        step_norm = jnp.linalg.norm(delta)
        predicted = -(g @ delta + 0.5 * delta @ (H @ delta))
        z_t = z + delta
        (H_t, g_t, cost_t), end_t = _evaluate(residual_fn, z_t, has_aux)
        # Near the optimum the predicted decrease falls below the rounding noise of the cost (~1e-14 relative
        # for 4000 residuals): a step that leaves the cost equal within that noise is taken when it lowers the
        # gradient (and only then), or the loop stalls with |grad| ~ 1e-7 along the stiff directions.
        noise = 16.0 * jnp.sqrt(n) * eps * jnp.where(first, 0.0, cost)
        candidate = cost_t <= cost + noise
        accept = first | (cost_t < cost - noise) | (candidate & (jnp.linalg.norm(g_t) < jnp.linalg.norm(g)))
        rho = jnp.where(predicted > 0, (cost - cost_t) / jnp.where(predicted > 0, predicted, 1.0), -1.0)
        # below the noise the gain ratio is noise too: judge the model by the gradient test instead
        rho = jnp.where(predicted <= noise, jnp.where(accept, 1.0, 0.0), rho)
        radius = jnp.where(first, radius, jnp.where(rho < 0.25, 0.25 * step_norm, jnp.where(
            (rho > 0.75) & (step_norm > 0.95 * radius), 2.0 * radius, radius)))
        z, H, g, cost, end = jax.tree_util.tree_map(lambda new, old: jnp.where(accept, new, old),
                                                    (z_t, H_t, g_t, cost_t, end_t), (z, H, g, cost, end))
        gnorm = jnp.linalg.norm(g) / n
        hist = jnp.where(first, hist, hist.at[jnp.maximum(k, 0)].set(cost / n))
        # H's eigenbasis serves the xtol test here and the next trust-region step: one eigh per iteration
        dec = _gauss_newton(H, g)
        return z, H, g, cost, radius, k + 1, hist, gnorm, moving(z, dec), end, dec

    def moving(z, dec):
        # the next Gauss-Newton step would still move z by more than xtol: the gradient test passed early
        return jnp.linalg.norm(dec[-1]) > xtol * (jnp.linalg.norm(z) + xtol)

    def cond(carry):
        z, _, _, _, radius, k, _, _, still_moving, _, _ = carry
        alive = radius > xtol * (jnp.linalg.norm(z) + xtol)
        return (k <= 0) | ((k < (max_steps if limit is None else limit)) & still_moving & alive)

    if config.initial_radius is None:
        norm0 = jnp.linalg.norm(z0)
        radius0 = jnp.where(norm0 > 0, norm0, 1.0)
    else:
        radius0 = jnp.asarray(config.initial_radius, z0.dtype)
    k = z0.shape[0]
    zeros = jnp.zeros((k, k), z0.dtype), jnp.zeros((k,), z0.dtype)
    hist = jnp.full((max_steps,), jnp.nan, dtype=z0.dtype)
    # a strongly typed step count: a weak one made the stored programs fed by this one key apart from those
    # fed by its loaded copy (jax.export keeps no weak types), so a second CLI run exported them again
    init = (z0, *zeros, jnp.asarray(jnp.inf, z0.dtype), radius0, jnp.asarray(-1, jnp.int32), hist,
            jnp.asarray(jnp.inf, z0.dtype), jnp.asarray(True), end_init if has_aux else (), _gauss_newton(*zeros))
    z, H, g, cost, _, k, hist, gnorm, still_moving, end, dec = jax.lax.while_loop(cond, step, init)
    converged = jnp.isfinite(cost) & ((gnorm < tol) | ~still_moving)
    by_decrease = jnp.isfinite(cost) & ~converged & (predicted_decrease(dec) <= config.ftol * cost)
    out = z, cost / n, gnorm, k, hist, converged | by_decrease, by_decrease
    return out + (end,) if has_aux else out
