"""Trust-region Levenberg-Marquardt on the weighted residuals: the numerics behind
``fitting.LevenbergMarquardt`` (``fitting._solver.levenberg_marquardt``).

The fit is a small nonlinear least-squares problem (<= 5 slots, thousands of residuals). Each
iteration costs one forward-mode pass for the normal equations at its trial point, H = J^T J and g =
J^T r, with the k tangent directions batched on the leading axis (no Jacobian of shape (N, k) is
formed). The step minimizes the Gauss-Newton model within a trust region |delta| <= Delta (Levenberg
1944, Marquardt 1963, in the trust-region form of More 1978): delta(lambda) = -(H + lambda I)^-1 g
with lambda = 0 when the Gauss-Newton step fits, else lambda > 0 such that |delta| = Delta, from
Newton's method on 1/|delta(lambda)| (Hebden 1973) in H's eigenbasis. The radius follows the gain
ratio rho = actual / predicted decrease as in scipy's ``least_squares(method="trf")``: Delta <-
|delta| / 4 when rho < 1/4, Delta <- 2 Delta when rho > 3/4 on the boundary; a step is taken when it
lowers the cost.

The iteration is written once, for any leading axes and array module (``initial_state``,
``trial_point``, ``advance``, ``running``, ``outcome``); ``fitting._solver.levenberg_marquardt``
makes it an optax transformation, run in a ``lax.while_loop`` inside a compiled program (vmapped
over starts, or over bootstrap refits) or in numpy by the host, over all starts at once, around one
compiled evaluation of the model.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

# the xtol test never asks for less than 16 eps: 1.9e-6 in float32 (float64 keeps xtol = 1e-10)
XTOL_EPS = 16.0
# the ftol test never asks for less than 16 eps: 1.9e-6 in float32 (float64 keeps ftol = 1e-12)
FTOL_EPS = 16.0
NEWTON_ITERATIONS = 12  # for lambda; the trust-region step need not meet |delta| = Delta exactly


def sum_of_squares(r):
    """|r|^2 over a pytree of residual arrays."""
    return sum(jnp.sum(x * x) for x in jax.tree_util.tree_leaves(r))


def value_and_tangents(fun, z):
    """``(fun(z), T)``: T holds fun's tangents along each coordinate of z (1-D), stacked on a
    leading axis (forward mode). Unlike ``jax.jacfwd`` (tangent axis last), the leading axis keeps
    each tangent a contiguous, vectorizable array."""
    eye = jnp.eye(z.shape[0], dtype=z.dtype)
    return jax.vmap(lambda v: jax.jvp(fun, (z,), (v,)), out_axes=(None, 0))(eye)


def normal_equations(residual_fn, z):
    """r(z), H = J^T J, g = J^T r and the cost 0.5 |r|^2 (inf where not finite), from one
    forward-mode pass. r may be a pytree of arrays (the fit's: one per observable); J^T is formed
    leaf by leaf, (k, N_leaf)."""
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


def evaluate(residual_fn, z, has_aux):
    """H, g, cost at z, and with has_aux (residual_fn returns (r, aux)) also (r, J^T, aux) there,
    else ()."""
    if not has_aux:
        r, T = value_and_tangents(residual_fn, z)
        return _normal_from_tangents(r, T, z), ()
    (r, aux), (T, _) = value_and_tangents(residual_fn, z)
    return _normal_from_tangents(r, T, z), (r, T, aux)


def _gauss_newton(H, g, xp=jnp):
    """H's eigenbasis and the Gauss-Newton step -H^+ g in it (eigenvalues below 1e-12 of the largest
    are treated as zero: those directions are left alone). H (..., k, k), g (..., k); xp: the array
    module. A non-finite H or g (an evaluation that overflowed: its cost is inf, and no step is
    taken from it) counts as
    zero: numpy's eigh raises on NaN."""
    ok = xp.all(xp.isfinite(H), axis=(-2, -1)) & xp.all(xp.isfinite(g), axis=-1)
    H = xp.where(ok[..., None, None], H, 0.0)
    g = xp.where(ok[..., None], g, 0.0)
    lam_H, V = xp.linalg.eigh(H)
    c = xp.einsum("...ji,...j->...i", V, g)
    floor = 1e-12 * xp.maximum(xp.max(lam_H, axis=-1), xp.finfo(H.dtype).tiny)
    lam_H = xp.maximum(lam_H, 0.0)
    keep = lam_H > floor[..., None]
    return lam_H, V, c, floor, xp.where(keep, -c / xp.where(keep, lam_H, 1.0), 0.0)


def predicted_decrease(decomposition, xp=jnp):
    """The decrease of the cost 0.5 |r|^2 that the Gauss-Newton model predicts for its full step,
    g^T H^+ g / 2, from ``decomposition`` = ``_gauss_newton(H, g)`` (H's eigenvalues below 1e-12 of
    the largest treated as zero)."""
    _, _, c, _, gn = decomposition
    return -0.5 * xp.sum(c * gn, axis=-1)  # gn = -c / lambda in H's eigenbasis, where kept


def trust_region_step(H, g, radius, decomposition=None, xp=jnp):
    """argmin g.d + d.H d / 2 subject to |d| <= radius, for symmetric H >= 0 (directions with H's
    eigenvalue below 1e-12 of the largest and no gradient are left alone). ``decomposition``:
    ``_gauss_newton(H, g)`` where the caller has it. Returns the step and whether it is the
    Gauss-Newton step (inside the region). H (..., k, k), g (..., k), radius (...); xp: the array
    module (numpy: on the host)."""
    lam_H, V, c, floor, gn = _gauss_newton(H, g, xp) if decomposition is None else decomposition
    gn_norm = xp.linalg.norm(gn, axis=-1)

    def newton(_, lam):
        d2 = lam_H + lam[..., None]
        norm = xp.sqrt(xp.sum((c / d2) ** 2, axis=-1))
        slope = xp.sum(c**2 / d2**3, axis=-1)  # d(1/|d|)/dlam * |d|^3
        lam_new = lam - (1.0 / norm - 1.0 / radius) * norm**3 / slope
        return xp.maximum(lam_new, floor)

    lam = floor  # below the root: Newton on 1/|d(lambda)| then increases monotonically towards it
    if xp is jnp:
        lam = jax.lax.fori_loop(0, NEWTON_ITERATIONS, newton, lam)
    else:
        for i in range(NEWTON_ITERATIONS):
            lam = newton(i, lam)
    constrained = -c / (lam_H + lam[..., None])
    # Newton stops a little below the root, where |d| is a little above the radius: scale it back
    # (floor is an eigenvalue, not a length: a norm of d never meets it)
    norm = xp.linalg.norm(constrained, axis=-1)
    tiny = xp.finfo(H.dtype).tiny
    shrink = xp.minimum(1.0, radius / xp.maximum(norm, tiny))
    inside = gn_norm <= radius
    step = xp.einsum(
        "...ij,...j->...i", V, xp.where(inside[..., None], gn, constrained * shrink[..., None])
    )
    return xp.where(xp.all(xp.isfinite(step), axis=-1, keepdims=True), step, 0.0), inside


class State(NamedTuple):
    """The Levenberg-Marquardt loop's state, per start (leading axes: the starts on the host, none
    in jit): z, H = J^T J, g = J^T r and cost 0.5 |r|^2 at z, the trust radius, the step count k (-1
    before the evaluation at z0), the history of the mean loss, |grad| of the mean loss, whether the
    next Gauss-Newton step still moves z by more than xtol, the solver's last evaluation at z
    (``end``: (r, J^T, aux) or ()), and H's eigen-decomposition (``_gauss_newton``)."""

    z: Any
    H: Any
    g: Any
    cost: Any
    radius: Any
    k: Any
    hist: Any
    gnorm: Any
    moving: Any
    end: Any
    dec: Any


def _where(accept, new, old, xp):
    """``where(accept, new, old)`` leaf by leaf, accept (...) broadcast over each leaf's trailing
    axes."""

    def pick(a, b):
        return xp.where(
            xp.reshape(accept, xp.shape(accept) + (1,) * (xp.ndim(a) - xp.ndim(accept))), a, b
        )

    return jax.tree_util.tree_map(pick, new, old)


def initial_state(z0, max_steps: int, config, end_init=(), xp=jnp) -> State:
    """The state before the evaluation at z0 (..., k); end_init: zeros shaped as the evaluation's
    end."""
    batch, k = z0.shape[:-1], z0.shape[-1]
    if config.initial_radius is None:
        norm0 = xp.linalg.norm(z0, axis=-1)
        radius0 = xp.where(norm0 > 0, norm0, 1.0)
    else:
        radius0 = xp.full(batch, config.initial_radius, z0.dtype)
    H0, g0 = xp.zeros(batch + (k, k), z0.dtype), xp.zeros(batch + (k,), z0.dtype)
    # a strongly typed step count: a weak one made the stored programs fed by this one key apart
    # from those fed by its loaded copy (jax.export keeps no weak types), so a second CLI run
    # exported them again
    return State(
        z0,
        H0,
        g0,
        xp.full(batch, xp.inf, z0.dtype),
        xp.asarray(radius0, z0.dtype),
        xp.full(batch, -1, xp.int32),
        xp.full(batch + (max_steps,), xp.nan, z0.dtype),
        xp.full(batch, xp.inf, z0.dtype),
        xp.full(batch, True),
        end_init,
        _gauss_newton(H0, g0, xp),
    )


def packed(s: State, xp=jnp):
    """The state's leaves, each flattened over its trailing axes, side by side in one array (..., W)
    of z's dtype (the step count and the flag exactly, both far below 2^24): one array to move
    between the host and a device."""
    lead = s.z.ndim - 1
    return xp.concatenate(
        [
            xp.reshape(xp.asarray(a, s.z.dtype), xp.shape(a)[:lead] + (-1,))
            for a in jax.tree_util.tree_leaves(s)
        ],
        axis=-1,
    )


def unpacked(a, like: State) -> State:
    """The state packed (``packed``) in a (W,), with the structure, shapes and dtypes of
    ``like``."""
    leaves, tree = jax.tree_util.tree_flatten(like)
    out, i = [], 0
    for leaf in leaves:
        size = int(np.prod(jnp.shape(leaf)))
        out.append(jnp.reshape(a[i : i + size], jnp.shape(leaf)).astype(jnp.result_type(leaf)))
        i += size
    return jax.tree_util.tree_unflatten(tree, out)


def trial_point(s: State, xp=jnp):
    """The trust-region step from s (0 before the first evaluation, which is at z0): (z + delta,
    delta)."""
    delta, _inside = trust_region_step(s.H, s.g, s.radius, s.dec, xp)
    delta = xp.where((s.k < 0)[..., None], 0.0, delta)
    return s.z + delta, delta


def advance(s: State, delta, evaluated, n, xtol, xp=jnp) -> State:
    """The state after the evaluation ``evaluated`` = ((H, g, cost), end) at the trial point z +
    delta: the step is taken when it lowers the cost, and the trust radius follows the gain ratio
        (module docstring)."""
    (H_t, g_t, cost_t), end_t = evaluated
    eps = xp.finfo(s.z.dtype).eps
    first = s.k < 0  # the evaluation at z0
    step_norm = xp.linalg.norm(delta, axis=-1)
    predicted = -(
        xp.sum(s.g * delta, axis=-1) + 0.5 * xp.einsum("...i,...ij,...j->...", delta, s.H, delta)
    )
    # Near the optimum the predicted decrease falls below the rounding noise of the cost (~1e-14
    # relative for 4000 residuals): a step that leaves the cost equal within that noise is taken
    # when it lowers the gradient (and only then), or the loop stalls with |grad| ~ 1e-7 along the
    # stiff directions.
    noise = 16.0 * xp.sqrt(n) * eps * xp.where(first, 0.0, s.cost)
    candidate = cost_t <= s.cost + noise
    accept = (
        first
        | (cost_t < s.cost - noise)
        | (candidate & (xp.linalg.norm(g_t, axis=-1) < xp.linalg.norm(s.g, axis=-1)))
    )
    rho = xp.where(predicted > 0, (s.cost - cost_t) / xp.where(predicted > 0, predicted, 1.0), -1.0)
    # below the noise the gain ratio is noise too: judge the model by the gradient test instead
    rho = xp.where(predicted <= noise, xp.where(accept, 1.0, 0.0), rho)
    radius = xp.where(
        first,
        s.radius,
        xp.where(
            rho < 0.25,
            0.25 * step_norm,
            xp.where((rho > 0.75) & (step_norm > 0.95 * s.radius), 2.0 * s.radius, s.radius),
        ),
    )
    z, H, g, cost, end = _where(
        accept, (s.z + delta, H_t, g_t, cost_t, end_t), (s.z, s.H, s.g, s.cost, s.end), xp
    )
    steps = xp.arange(s.hist.shape[-1])
    hist = xp.where(~first[..., None] & (steps == s.k[..., None]), (cost / n)[..., None], s.hist)
    # H's eigenbasis serves the xtol test here and the next trust-region step: one eigh per
    # iteration
    dec = _gauss_newton(H, g, xp)
    moving = xp.linalg.norm(dec[-1], axis=-1) > xtol * (xp.linalg.norm(z, axis=-1) + xtol)
    return State(
        z,
        H,
        g,
        cost,
        xp.asarray(radius, s.z.dtype),
        s.k + 1,
        hist,
        xp.linalg.norm(g, axis=-1) / n,
        moving,
        end,
        dec,
    )


def running(s: State, limit, xtol, xp=jnp):
    """Whether the loop goes on from s: before the evaluation at z0, and then while fewer than
    ``limit`` steps are done, the next Gauss-Newton step still moves z by more than xtol and the
    trust radius has not collapsed (no step lowers the cost)."""
    return (s.k <= 0) | unfinished(s, limit, xtol, xp)


def unfinished(s: State, limit, xtol, xp=jnp):
    """Whether an evaluated loop has more to do: fewer than ``limit`` steps are done, the next
    Gauss-Newton step still moves z by more than xtol and the trust radius has not collapsed."""
    alive = s.radius > xtol * (xp.linalg.norm(s.z, axis=-1) + xtol)
    return (s.k < limit) & s.moving & alive


def outcome(s: State, n, tol, config, xp=jnp):
    """(z, mean loss, |grad| of the mean loss, steps, history, converged, converged by the decrease
    test) at the end of the loop (``levenberg_marquardt.lm_solution`` reads it)."""
    converged = xp.isfinite(s.cost) & ((s.gnorm < tol) | ~s.moving)
    ftol = ftol_of(config, s.cost.dtype)
    by_decrease = (
        xp.isfinite(s.cost) & ~converged & (predicted_decrease(s.dec, xp) <= ftol * s.cost)
    )
    return s.z, s.cost / n, s.gnorm, s.k, s.hist, converged | by_decrease, by_decrease


def xtol_of(config, dtype) -> float:
    """The xtol of ``config`` for dtype: at least XTOL_EPS eps (a relative step below it is not
    representable)."""
    return max(config.xtol, XTOL_EPS * float(jnp.finfo(dtype).eps))


def ftol_of(config, dtype) -> float:
    """The ftol of ``config`` for dtype: at least FTOL_EPS eps (a relative decrease below it is lost
    in the cost's rounding)."""
    return max(config.ftol, FTOL_EPS * float(jnp.finfo(dtype).eps))
