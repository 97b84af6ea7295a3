"""The nonlinear Eqs. (25) and (53) in Hertz units and Sundman time: the system that ``Numerical``
integrates adaptively and ``Similarity`` reads from its tables and fixed steps, its events, and the
``Rebound`` of a one-impact solver of it (``per_impact_rebound``).

Scales: Hertz x_h = (5 m V0x^2 / (4 k))^(2/5), k = (4/3) k_p E' R^(1/2), and t_h = x_h / V0x. In the
    Sundman
time theta, dT = 2 S dtheta with S = X^(1/2) a state, every right-hand side is a polynomial in S, so
the system and its tangents are smooth through both contact ends
(``viscoimpact_jax._method.numerical``'s docstring).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import _domain, _forces
from .._material import Material
from .._numerics import safe_pow, safe_sqrt
from .._result import TANGENTIAL_CONSTANTS, Rebound, Status
from .._scene import Scene
from .._slip_check import sliding_status
from . import rk as _rk
from .closed_form import _checked_inputs, _solutions

THETA_WINDOW = 50.0  # Sundman-time window (the Hertz contact ends near theta = 2)


def _scales(m: Material, s: Scene):
    k = (4.0 / 3.0) * m.k_p * m.E_storage * jnp.sqrt(s.radius)
    x_h = (5.0 * s.mass * s.v_normal**2 / (4.0 * k)) ** 0.4
    return k, x_h, x_h / s.v_normal


def _shear_acceleration(T, X, S, Y, Yd, p):
    """Scaled Eq. (53): Y'' = (t_h / V0x) y_s'', with x = x_h X and x^(1/2) = x_h^(1/2) S."""
    x = p["x_h"] * X
    P_x = p["k_h"] * x + 2.0 * p["k_p"] * p["sqrtR"] * p["sqrt_xh"] * S
    q_x = P_x * (1.0 - 5.0 * x / (7.0 * p["R"]))
    u_x = P_x * x / p["R"] * p["u_vel"]
    t = p["t_h"] * T
    ys, ysd = p["x_h"] * Y, p["V"] * Yd
    force = p["c1"] * q_x * ysd + p["c2"] * q_x * ys + u_x * 3.5 * (p["G1"] * t + p["c3"])
    return -force / p["mass"] * p["t_h"] / p["V"]


def _normal_acceleration(X, S, Xd, beta):
    """Scaled Eq. (25): (4/5) X'' + beta X' X^(1/2) + X^(3/2) = 0, beta = 3 tan_E V0x / (omega_x
    x_h)."""
    return -1.25 * S * (beta * Xd + X)


def _rhs(T, state, args):
    """Hertz-scaled right-hand side in time (used for trajectories): state = (X, X', Y_s, Y_s')."""
    X, Xd, Y, Yd = state
    S = safe_pow(X, 0.5)
    return jnp.stack(
        [
            Xd,
            _normal_acceleration(X, S, Xd, args["beta"]),
            Yd,
            _shear_acceleration(T, X, S, Y, Yd, args),
        ]
    )


def _time_derivatives(z, p):
    """(X'', Y'') in Hertz time for the Sundman state z = (S, X', T, Y, Y'), or (X'', None) for the
    normal-only state z = (S, X', T) (no tangential output asked for: Eq. (53) is not
    integrated)."""
    S, Xd, T = z[0], z[1], z[2]
    X = S * S
    Xdd = _normal_acceleration(X, S, Xd, p["beta"])
    if z.shape[0] == 3:
        return Xdd, None
    return Xdd, _shear_acceleration(T, X, S, z[3], z[4], p)


def _rhs_sundman(theta, z, p):
    """d z / d theta with dT = 2 S dtheta: polynomial in S, smooth through x = 0 (module
    docstring)."""
    S, Xd = z[0], z[1]
    Xdd, Ydd = _time_derivatives(z, p)
    two_s = 2.0 * S
    if Ydd is None:
        return jnp.stack([Xd, two_s * Xdd, two_s])
    return jnp.stack([Xd, two_s * Xdd, two_s, two_s * z[4], two_s * Ydd])


def _args(m, s, omega_x, omega_s):
    """Constants of the scaled system; without omega_s (None) only those of Eq. (25)."""
    k, x_h, t_h = _scales(m, s)
    args = {
        "beta": 3.0 * (m.E_loss / m.E_storage) * s.v_normal / (omega_x * x_h),
        "x_h": x_h,
        "t_h": t_h,
    }
    if omega_s is None:
        return args
    return args | {
        "sqrt_xh": jnp.sqrt(x_h),
        "sqrtR": jnp.sqrt(s.radius),
        "R": s.radius,
        "k_h": m.k_h,
        "k_p": m.k_p,
        "u_vel": (5.0 / 7.0) * s.v_contact + s.radius * s.spin,
        "V": s.v_normal,
        "c1": 3.5 * m.G_loss / omega_s,
        "c2": 3.5 * m.G_storage,
        "c3": m.G_loss / omega_s,
        "G1": m.G_storage,
        "mass": s.mass,
    }


def _start(s, dtype, tangential=True):
    """Sundman start state z0 = (S, X', T, Y, Y') = (0, 1, 0, 0, V0y / V0x); (S, X', T) without
    tangential."""
    zero = jnp.zeros((), dtype)
    if not tangential:
        return jnp.stack([zero, jnp.ones((), dtype), zero])
    return jnp.stack(
        [zero, jnp.ones((), dtype), zero, zero, (s.v_contact / s.v_normal).astype(dtype)]
    )


def _phase(method, args, z0, t0, stop, g, dg, monitor=None):
    """Integrate from (t0, z0) to the zero of g (stop turns negative there); the state at the zero,
    and the peak of |monitor| on the way (``_rk.integrate_to_event``)."""
    f = _rhs_sundman
    u = method.unroll_stages
    t, z, h, reason, _, peak = _rk.integrate_to_event(
        f,
        t0,
        z0,
        args,
        stop,
        rtol=method.rtol,
        atol=method.atol,
        t_max=THETA_WINDOW,
        max_steps=method.max_steps,
        h0=0.01,
        monitor=monitor,
        unroll=u,
    )
    eta = _rk.locate(f, t, z, h, args, g, dg, unroll=u)
    # differentiable in z and args; eta fixed
    z_e = _rk.rk_step(f, t, z, eta, args, f(t, z, args), u)[0]
    return t + eta, z_e, reason, peak


def along_flow(g, z, args):
    """d g(z) / d theta along the Sundman flow."""
    return jax.jvp(g, (z,), (_rhs_sundman(0.0, z, args),))[1]


def implicit_shift(g, z, args):
    """z at a zero of g, moved along the flow by the implicit derivative of the event's location (d
    theta = -dg / (dg / d theta)); its value is unchanged, its tangents are first-order exact."""
    sg = jax.lax.stop_gradient
    val = g(z)
    return z + sg(_rhs_sundman(0.0, z, args)) * (-(val - sg(val)) / sg(along_flow(g, z, args)))


def _check_end(args, z1):
    """(g, dg) of the end of the part of the contact over which friction_required is taken: the
    instant in restitution where the normal force has fallen to _forces.CHECK_END_FORCE times its
    value at maximum compression."""
    level = _forces.CHECK_END_FORCE * _forces.normal_force(z1, args) * z1[0]

    def g(z):
        return _forces.normal_force(z, args) * z[0] - level

    return g, lambda z: along_flow(g, z, args)


def _compression(method, args, z0, monitor):
    """Phase 1, to maximum compression X' = 0 (where d X'/d theta = -(5/2) S^4 < 0)."""
    f = _rhs_sundman
    th1, z1, r1, peak = _phase(
        method, args, z0, 0.0, lambda z: z[1], lambda z: z[1], lambda z: f(0.0, z, args)[1], monitor
    )
    return th1, implicit_shift(lambda z: z[1], z1, args), r1, peak


def _end_functions(method, args):
    """(stop, g, dg) for the contact end: S = 0 ("overlap") or beta X' + S^2 = 0 ("force", Eq. 24),
    the latter located as S - (-beta X')^(1/2) = 0, which crosses with slope X' even when beta =
    0."""
    if method.contact_end == "overlap":

        def g(z):
            return z[0]
    else:

        def g(z):
            return z[0] - safe_sqrt(-args["beta"] * z[1])

    def stop(z):
        return jnp.where(z[1] > 0, jnp.ones_like(z[0]), g(z))

    return stop, g, lambda z: z[1]


def _scaled_observables(method, args, z0):
    """Hertz-scaled observables of one impact: [restitution, T_end, T_1, X_m, Y'_end, status,
    friction_required]. With the tangential state, the restitution phase is split at the end of the
    part of the contact over which |F_t| / F_n is monitored (``_check_end``)."""
    sg = jax.lax.stop_gradient
    tangential = z0.shape[0] == 5
    checked = tangential and method.slip_check
    monitor = (lambda z: _forces.force_ratio(z, args)) if checked else None
    th1, z1, r1, peak1 = _compression(method, args, z0, monitor)
    stop, g, dg = _end_functions(method, args)
    th_c, z_c, r_c, peak = th1, z1, _rk.EVENT, jnp.where(checked, peak1, jnp.inf)
    if tangential:  # split with or without the check, so that both variants take the same steps
        g_c, dg_c = _check_end(args, z1)
        th_c, z_c, r_c, peak2 = _phase(
            method, args, z1, th1, lambda z: jnp.minimum(g_c(z), stop(z)), g_c, dg_c, monitor
        )
        z_c = implicit_shift(g_c, z_c, args)
        peak = jnp.maximum(peak1, peak2) if checked else peak
    th_e, z_e, r2, _ = _phase(method, args, z_c, th_c, stop, g, dg)
    if method.contact_end == "overlap":
        # S = 0 with d S / d theta = X' = -restitution
        z_e = implicit_shift(lambda z: z[0], z_e, args)
    else:
        # g = beta X' + X = 0 with dg/dT = beta X'' + X' = X' at the root (X'' is proportional to g)
        gF = args["beta"] * z_e[1] + z_e[0] ** 2
        dT = -(gF - sg(gF)) / sg(z_e[1])
        Xdd, Ydd = _time_derivatives(z_e, args)
        flow = [jnp.zeros_like(Xdd), Xdd, jnp.ones_like(Xdd)] + (
            [] if Ydd is None else [z_e[4], Ydd]
        )
        z_e = z_e + sg(jnp.stack(flow)) * dT
    events = (r1 == _rk.EVENT) & (r_c == _rk.EVENT) & (r2 == _rk.EVENT)
    max_steps = (r1 == _rk.MAX_STEPS) | (r_c == _rk.MAX_STEPS) | (r2 == _rk.MAX_STEPS)
    status = jnp.where(
        events,
        int(Status.SUCCESSFUL),
        jnp.where(max_steps, int(Status.MAX_STEPS_REACHED), int(Status.NO_SEPARATION)),
    )
    Yd_end = z_e[4] if tangential else jnp.zeros_like(z_e[1])
    return jnp.stack([-z_e[1], z_e[2], z1[2], z1[0] ** 2, Yd_end, status.astype(z_e.dtype), peak])


def per_impact_rebound(
    one,
    material: Material,
    scene: Scene,
    tangential: bool,
    elementwise: bool = False,
    own_fillers: bool = False,
) -> Rebound:
    """A Rebound from ``one(material, scene, omega_x, omega_s)``, a one-impact solver of the
    nonlinear equations (scalar fields; omega_s is None when ``tangential`` is False) returning a
    dict with restitution, contact_time, compression_time, max_compression, v_normal_exit, status
    and, when tangential, v_tangential_exit and spin_exit. The closed-form constants fill the other
    fields; entries that are invalid (domain or solver status) keep finite closed-form fillers and
    are flagged. ``elementwise``: ``one`` also works on broadcast arrays, so it is called on the
    batch directly instead of vmapped over the flattened batch (for Similarity: the default fit of
    60 rows 21.5 s cold and 3.1 s compiled, against 28.1 s and 8.0 s through the vmap).
    ``own_fillers``, for a solver whose status is always 0: invalid entries keep ``one``'s own
    finite values (at the stand-in inputs of ``_domain.sanitize`` where an input is out of the
    domain) instead of the closed form's, so that a program that needs no closed-form field does not
    compute the closed-form normal solution (Similarity's normal-only program, docs/accuracy.md)."""
    m, s, status = _checked_inputs(material, scene)
    normal, tang, status = _solutions(m, s, status, tangential)
    shape = status.shape

    def b(v):
        return jnp.broadcast_to(v, shape)

    def flat(v):  # the solver is written for one impact: vmap over the flattened batch
        return b(v).reshape(-1)

    omega_s = tang.omega_s if tangential else None
    if elementwise:
        num = one(
            jax.tree_util.tree_map(b, m),
            jax.tree_util.tree_map(b, s),
            b(normal.omega_x),
            None if omega_s is None else b(omega_s),
        )
        num = {k: b(v) for k, v in num.items()}
    else:
        mf = jax.tree_util.tree_map(flat, m)
        sf = jax.tree_util.tree_map(flat, s)
        if tangential:
            num = jax.vmap(one)(mf, sf, flat(normal.omega_x), flat(omega_s))
        else:
            num = jax.vmap(lambda mm, ss, wx: one(mm, ss, wx, None))(mf, sf, flat(normal.omega_x))
        num = {k: v.reshape(shape) for k, v in num.items()}
    status = jnp.where(status == 0, num.pop("status"), status).astype(jnp.int32)
    ok = status == 0

    def fill(v, ref):
        return v if own_fillers else jnp.where(ok, v, b(ref))

    zeros = jnp.zeros(shape, normal.x_m.dtype)
    tf = {k: b(getattr(tang, k)) if tangential else zeros for k in TANGENTIAL_CONSTANTS}
    required = fill(num["friction_required"], zeros) if "friction_required" in num else zeros
    sliding, status = sliding_status(
        ok, num.get("sliding"), None if m.friction is None else b(m.friction), required, status
    )
    return Rebound(
        restitution=fill(num["restitution"], normal.k_x),
        max_compression=fill(num["max_compression"], normal.x_m),
        compression_time=fill(num["compression_time"], normal.tau_1),
        contact_time=fill(num["contact_time"], normal.tau_x),
        omega_x=b(normal.omega_x),
        delta_x=b(normal.delta_x),
        v_normal_exit=fill(num["v_normal_exit"], normal.k_x * s.v_normal),
        v_tangential_exit=fill(num["v_tangential_exit"], zeros) if tangential else zeros,
        spin_exit=fill(num["spin_exit"], zeros) if tangential else zeros,
        friction_required=required,
        sliding=sliding,
        C_x=b(normal.C_x),
        B_x=b(normal.B_x),
        omega_0x=b(normal.omega_0x),
        deformation_ratio=b(normal.x_m / s.radius),
        small_deformation=b(normal.x_m / s.radius <= _domain.SMALL_DEFORMATION_LIMIT),
        omega_eval=b(normal.omega_x),
        valid=status == 0,
        status=status,
        **tf,
    )
