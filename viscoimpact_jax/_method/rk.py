"""A small adaptive Tsitouras 5(4) integrator with event location, written for vmapped batches.

Why not diffrax here (measured, benchmarks/bench_accuracy.py and the issue-3 note): under jax.vmap
on CPU, a diffrax Tsit5 step of the 5-state contact system costs about 740 ns per impact against 227
ns for this loop (same tableau, same controller), and the solve is the whole cost of the numerical
method. diffrax remains the integrator for trajectories.

The loop stops *before* the step on which an event function changes sign; ``locate`` then finds the
crossing inside that step by Newton iteration on a single Runge-Kutta step (dense-free, exact to the
solver's local error). Forward-mode autodiff goes through the loop (step sizes are held fixed,
stop_gradient); reverse mode is provided by the caller (see nonlinear).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

# Tsitouras (2011) 5(4) coefficients, as in diffrax.Tsit5.
_C = (0.0, 0.161, 0.327, 0.9, 0.9800255409045097, 1.0, 1.0)
_A = (
    (),
    (0.161,),
    (-0.008480655492356989, 0.335480655492357),
    (2.897153057105493, -6.359448489975075, 4.3622954328695815),
    (5.325864828439257, -11.748883564062828, 7.4955393428898365, -0.09249506636175525),
    (
        5.86145544294642,
        -12.92096931784711,
        8.159367898576159,
        -0.071584973281401,
        -0.028269050394068383,
    ),
    (
        0.09646076681806523,
        0.01,
        0.4798896504144996,
        1.379008574103742,
        -3.290069515436081,
        2.324710524099774,
    ),
)
_B_ERR = (
    0.001780011052226,
    0.000816434459657,
    -0.007880878010262,
    0.144711007173263,
    -0.582357165452555,
    0.458082105929187,
    -1.0 / 66.0,
)

# stop reasons
EVENT, MAX_STEPS, WINDOW = 0, 1, 2


_A_MATRIX = tuple(row + (0.0,) * (len(_C) - len(row)) for row in _A)


def rk_step(f, t, z, h, args, k1, unroll=True):
    """One Tsit5 step of size h from (t, z) with k1 = f(t, z): (z_new, error estimate, f(t + h,
    z_new)).
    unroll: the stages written out (fastest to run); False loops over them (``_looped_step``)."""
    if not unroll:
        return _looped_step(f, t, z, h, args, k1)
    ks = [k1]
    for i in range(1, 7):
        zi = z + h * sum(a * k for a, k in zip(_A[i], ks))
        ks.append(f(t + _C[i] * h, zi, args))
    z_new = z + h * sum(a * k for a, k in zip(_A[6], ks))  # FSAL: stage 7 is at z_new
    err = h * sum(b * k for b, k in zip(_B_ERR, ks))
    return z_new, err, ks[6]


def _looped_step(f, t, z, h, args, k1):
    """``rk_step`` looping over the stages with the tableau as a matrix: the same values to
    rounding, a smaller program. Under the fit's forward-mode derivatives it compiles in about a
    third of the time of the unrolled step and runs about 3.5x slower
    (docs/devdocs/design-log.md)."""
    dtype = z.dtype
    A, c, b_err = (jnp.asarray(v, dtype) for v in (_A_MATRIX, _C, _B_ERR))
    K = jnp.zeros((len(_C),) + z.shape, dtype).at[0].set(k1)

    def stage(i, K):
        zi = z + h * jnp.tensordot(A[i], K, axes=1)
        return K.at[i].set(f(t + c[i] * h, zi, args))

    K = jax.lax.fori_loop(1, len(_C), stage, K)
    return z + h * jnp.tensordot(A[-1], K, axes=1), h * jnp.tensordot(b_err, K, axes=1), K[-1]


def integrate_to_event(
    f, t0, z0, args, event, *, rtol, atol, t_max, max_steps, h0, monitor=None, unroll=True
):
    """Adaptive steps from (t0, z0) until the step on which event(z) turns negative.

    Returns (t, z, h, reason, n_steps, peak): the state *before* that step and its size h (the
        crossing lies
    in (t, t + h]), with reason EVENT, MAX_STEPS or WINDOW (t_max reached without the event).
    ``monitor``: an optional smooth scalar function of z; ``peak`` is the largest |monitor| over the
    accepted steps, from the step ends and the extrema of each step's cubic Hermite interpolant
    (``hermite_peak``), so a peak between step ends is found to the interpolant's O(h^4) accuracy (0
    without a monitor). unroll: as ``rk_step``."""
    dtype = z0.dtype
    sg = jax.lax.stop_gradient
    use_monitor = monitor is not None
    if not use_monitor:

        def monitor(z):
            return jnp.zeros((), dtype)

    def rate(z, k):  # d monitor / dt along the flow, k = f(t, z)
        return jax.jvp(monitor, (z,), (k,))[1] if use_monitor else jnp.zeros((), dtype)

    def step(carry):
        carry, (w, dw, peak) = carry[:6], carry[6]
        t, z, h, k1, n, reason = carry
        h = jnp.minimum(h, t_max - t)
        z_new, err, k_new = rk_step(f, t, z, h, args, k1, unroll)
        scale = atol + rtol * jnp.maximum(jnp.abs(sg(z)), jnp.abs(sg(z_new)))
        en = jnp.sqrt(jnp.mean((sg(err) / scale) ** 2))
        accept = en <= 1.0
        crossed = accept & (sg(event(z_new)) < 0)
        move = accept & ~crossed
        factor = jnp.clip(0.9 * jnp.maximum(en, 1e-10) ** -0.2, 0.2, 10.0)
        n = n + 1
        t_n = jnp.where(move, t + h, t)
        reason = jnp.where(
            crossed,
            EVENT,
            jnp.where(n >= max_steps, MAX_STEPS, jnp.where(t_n >= t_max, WINDOW, -1)),
        )
        h_n = sg(jnp.where(crossed, h, h * factor))
        if use_monitor:
            w1, dw1 = monitor(z_new), rate(z_new, k_new)
            peak = jnp.where(move, jnp.maximum(peak, hermite_peak(w, w1, h * dw, h * dw1)), peak)
            w, dw = jnp.where(move, w1, w), jnp.where(move, dw1, dw)
        return (
            t_n,
            jnp.where(move, z_new, z),
            h_n,
            jnp.where(move, k_new, k1),
            n,
            reason,
            (w, dw, peak),
        )

    k0 = f(t0, z0, args)
    w0 = monitor(z0)
    init = (
        jnp.asarray(t0, dtype),
        z0,
        jnp.asarray(h0, dtype),
        k0,
        jnp.asarray(0),
        jnp.asarray(-1),
        (w0, rate(z0, k0), jnp.abs(w0)),
    )
    t, z, h, _, n, reason, (_, _, peak) = jax.lax.while_loop(lambda c: c[5] < 0, step, init)
    return t, z, h, reason, n, peak


def _hermite(p0, p1, m0, m1, s):
    """The cubic Hermite interpolant on [0, 1] with values p0, p1 and slopes m0, m1 (per unit s) at
    s."""
    s2, s3 = s * s, s * s * s
    return (
        (2 * s3 - 3 * s2 + 1) * p0
        + (s3 - 2 * s2 + s) * m0
        + (-2 * s3 + 3 * s2) * p1
        + (s3 - s2) * m1
    )


def hermite_peak(p0, p1, m0, m1, upto=1.0):
    """Largest |p(s)| for s in [0, upto] (upto <= 1) of the cubic Hermite interpolant with p(0) =
    p0, p(1) = p1, p'(0) = m0, p'(1) = m1 (slopes per unit s, i.e. h times the time derivatives):
    the ends and the real roots of p'(s) = a s^2 + b s + c in (0, upto). NaN-free: degenerate
    quadratics fall back to the linear root."""
    a = 6.0 * p0 + 3.0 * m0 - 6.0 * p1 + 3.0 * m1
    b = -6.0 * p0 - 4.0 * m0 + 6.0 * p1 - 2.0 * m1
    c = m0
    disc = jnp.maximum(b * b - 4.0 * a * c, 0.0)
    q = -0.5 * (b + jnp.where(b >= 0, 1.0, -1.0) * jnp.sqrt(disc))  # stable roots q / a and c / q
    roots = jnp.stack([q / jnp.where(a != 0, a, 1.0), c / jnp.where(q != 0, q, 1.0)])
    linear = -c / jnp.where(b != 0, b, 1.0)
    quadratic = (jnp.abs(a) > 1e-12 * (jnp.abs(b) + jnp.abs(c)))[None]
    roots = jnp.where(quadratic, roots, jnp.stack([linear, linear]))
    inside = (roots > 0) & (roots < jnp.asarray(upto)[None])
    interior = jnp.where(
        inside,
        jnp.abs(_hermite(p0[None], p1[None], m0[None], m1[None], jnp.clip(roots, 0.0, 1.0))),
        0.0,
    )
    end = jnp.abs(_hermite(p0, p1, m0, m1, upto))
    return jnp.maximum(jnp.maximum(jnp.abs(p0), end), jnp.max(interior, axis=0))


def hermite_root(p0, p1, m0, m1, iterations=4):
    """A root in [0, 1] of the cubic Hermite interpolant of a function with p0 > 0 >= p1 (secant
    start, then Newton, clipped to [0, 1])."""
    s = jnp.clip(p0 / jnp.where(p0 != p1, p0 - p1, 1.0), 0.0, 1.0)
    for _ in range(iterations):
        value, slope = jax.jvp(lambda u: _hermite(p0, p1, m0, m1, u), (s,), (jnp.ones_like(s),))
        s = jnp.clip(s - value / jnp.where(slope != 0, slope, 1.0), 0.0, 1.0)
    return s


def locate(f, t, z, h, args, g, dg, iterations=6, unroll=True):
    """Step size eta in (0, h] with g(z(t + eta)) = 0, by Newton on one Tsit5 step (under
    stop_gradient).

    g(z) is the event function, dg(z) its derivative along the flow d g / dt; unroll: as
    ``rk_step``."""
    t, z, h, args = jax.lax.stop_gradient((t, z, h, args))
    k1 = f(t, z, args)
    g0 = g(z)
    z_h = rk_step(f, t, z, h, args, k1, unroll)[0]
    g_h = g(z_h)
    eta = jnp.clip(h * g0 / jnp.where(g0 - g_h != 0, g0 - g_h, 1.0), 0.0, h)  # secant start

    def newton(_, eta):
        z_e = rk_step(f, t, z, eta, args, k1, unroll)[0]
        d = dg(z_e)
        return jnp.clip(eta - g(z_e) / jnp.where(d != 0, d, 1.0), 0.0, h)

    return jax.lax.fori_loop(0, iterations, newton, eta)
