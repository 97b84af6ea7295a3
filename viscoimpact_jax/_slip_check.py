"""The no-slip check of the closed form: friction_required from its forces (docs/model.md,
"Sliding").

The closed form solves the equivalent linear equations m x'' + B_x x' + C_x x = 0 (Eq. 26) and m
y_s'' + B_s y_s' + C_s y_s = -F_s sin(omega_x t) (Eq. 63), so its contact forces are F_n = B_x x' +
C_x x and F_t = (2/7) (B_s y_s' + C_s y_s + F_s sin(omega_x t)) (Eqs. 1, 2, 8), on the motion of
Eqs. (34), (35), (69), (70). Both are finite and F_n = B_x V0x > 0 at t = 0, so |F_t| / F_n is
smooth on the checked part of the contact, [0, t_c], where t_c is the instant in restitution at
which F_n has fallen to CHECK_END_FORCE times F_n(tau_1) = C_x x(tau_1).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._forces import CHECK_END_FORCE
from ._normal import normal_displacement, normal_velocity
from ._result import Status
from ._tangential import shear_displacement, shear_velocity

GRID = 17  # samples of the ratio on [0, t_c] before the Newton refinement of its largest one
NEWTON = 3
BISECTIONS = 48


def _forces(t, s, normal, tang):
    """(F_n, F_t) [N] of the closed-form solution at times t [s]."""
    x = normal_displacement(t, s.v_normal, normal.omega_x, normal.delta_x)
    xd = normal_velocity(t, s.v_normal, normal.omega_x, normal.delta_x)
    ys, ysd = shear_displacement(t, tang, normal.omega_x), shear_velocity(t, tang, normal.omega_x)
    F_n = normal.B_x * xd + normal.C_x * x
    F_t = (2.0 / 7.0) * (tang.B_s * ysd + tang.C_s * ys + tang.F_s * jnp.sin(normal.omega_x * t))
    return F_n, F_t


def _d_dt(f, t):
    """f(t) and its elementwise derivative in t (f acts elementwise)."""
    return jax.jvp(f, (t,), (jnp.ones_like(t),))


def _check_end(s, normal, tang):
    """t_c [s]: F_n(t_c) = CHECK_END_FORCE C_x x_m in (tau_1, tau_x), by bisection (F_n decreases
    there), then one differentiable Newton step (the implicit derivative of t_c)."""
    # C_x x(tau_1): Eq. (34), not x_m of (41)
    level = CHECK_END_FORCE * _forces(normal.tau_1, s, normal, tang)[0]

    def excess(t):
        return _forces(t, s, normal, tang)[0] - level

    sg = jax.lax.stop_gradient
    lo, hi = sg(normal.tau_1), sg(normal.tau_x)

    def bisect(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        above = sg(excess(mid)) > 0
        return jnp.where(above, mid, lo), jnp.where(above, hi, mid)

    lo, hi = jax.lax.fori_loop(0, BISECTIONS, bisect, (lo, hi))
    t_c = 0.5 * (lo + hi)
    value, slope = _d_dt(excess, t_c)
    return t_c - (value - sg(value)) / jnp.where(sg(slope) != 0, sg(slope), 1.0)


def closed_form_friction_required(s, normal, tang):
    """Largest |F_t| / F_n of the closed form on [0, t_c] [-] (module docstring): the largest of
    GRID samples, refined by Newton's method on d ratio / dt = 0 between its neighbours; the value
    at the refined time is differentiable (the derivative of a maximum is the partial derivative at
    the argmax)."""
    t_c = _check_end(s, normal, tang)

    def ratio(t):
        return _forces_ratio(t, s, normal, tang)

    shape = jnp.broadcast_shapes(
        *(jnp.shape(v) for v in jax.tree_util.tree_leaves((t_c, s, normal, tang)))
    )
    step = jnp.broadcast_to(t_c / (GRID - 1), shape)
    grid = step[..., None] * jnp.arange(GRID, dtype=step.dtype).reshape((1,) * len(shape) + (GRID,))
    expand = jax.tree_util.tree_map(
        lambda v: jnp.broadcast_to(v, shape)[..., None], (s, normal, tang)
    )
    samples = jnp.abs(_forces_ratio(grid, *expand))
    best = jnp.argmax(samples, axis=-1)
    sg = jax.lax.stop_gradient
    t_best = sg(jnp.take_along_axis(grid, best[..., None], axis=-1)[..., 0])
    lo, hi = jnp.maximum(t_best - step, 0.0), jnp.minimum(t_best + step, t_c)

    def newton(_, t):
        d1 = lambda u: _d_dt(ratio, u)[1]  # noqa: E731
        slope, curvature = _d_dt(d1, t)
        return jnp.clip(t - slope / jnp.where(curvature != 0, curvature, 1.0), sg(lo), sg(hi))

    t_star = sg(jax.lax.fori_loop(0, NEWTON, newton, t_best))
    return jnp.maximum(jnp.abs(ratio(t_star)), jnp.max(samples, axis=-1))


def _forces_ratio(t, s, normal, tang):
    F_n, F_t = _forces(t, s, normal, tang)
    return F_t / jnp.where(F_n > 0, F_n, 1.0)


def sliding_status(ok, sliding, friction, required, status):
    """(sliding, status): a stick-slip solver's own ``sliding`` flag, or, for a no-slip solution
    (sliding None), friction < friction_required, flagged Status.SLIDING (its values stay the
    no-slip ones)."""
    if sliding is not None:
        return ok & sliding, status
    if friction is None:  # no slip
        return jnp.zeros_like(ok), status
    sliding = ok & (friction < required)
    return sliding, jnp.where(sliding, int(Status.SLIDING), status).astype(jnp.int32)
