"""Numerical mode: integrate the paper's nonlinear Eqs. (25) (errata A7) and (53) with diffrax.

    m x'' + 4 k_p (E''/omega_x) R^(1/2) x' x^(1/2) + (4/3) k_p E' R^(1/2) x^(3/2) = 0          (25)
    m y_s'' + (7 G''/(2 omega_s)) q_x y_s' + (7/2) G' q_x y_s = -u_x (7/2) (G' t + G''/omega_s) (53)

with q_x = P_x (1 - 5x/(7R)), P_x = k_h x + 2 k_p R^(1/2) x^(1/2), u_x = P_x (x/R)(5/7 V0y + R omega_zi),
x(0) = 0, x'(0) = V0x, y_s(0) = 0, y_s'(0) = V0y; omega_x (78) and omega_s (82) from the closed form.
Scales: Hertz x_h = (5 m V0x^2 / (4 k))^(2/5), k = (4/3) k_p E' R^(1/2), and t_h = x_h / V0x, so one
tolerance means the same for rubber as for steel.

Event times are found with diffrax's event under stop_gradient; the observables are then re-integrated to
those fixed times and the dependence of each event time on the parameters is added by implicit
differentiation (dT/dp = -(dg/dp) / (dg/dT)), which is exact to first order.
"""

from __future__ import annotations

import dataclasses

import diffrax
import jax
import jax.numpy as jnp
import optimistix as optx

from . import _domain
from ._closed_form import _checked_inputs, _solutions
from ._kinematics import rolling_velocity, total_tangential_velocity
from ._material import Material
from ._numerics import safe_pow
from ._result import Rebound, Status, Trajectory
from ._scene import Scene

T_WINDOW = 50.0  # integration window in Hertz times x_h / V0x (the Hertz contact lasts 2.94)


@dataclasses.dataclass(frozen=True)
class Numerical:
    """Adaptive Runge-Kutta (Tsit5) integration of Eqs. (25) and (53).

    rtol, atol: tolerances on the Hertz-scaled state. contact_end: "overlap" (x returns to 0, the paper's
    criterion) or "force" (the normal force of Eq. (24) returns to 0: the body leaves while x > 0).
    max_steps: integrator step limit (Status.MAX_STEPS_REACHED beyond). mode: "forward" (jax.jvp/jacfwd;
    the default) or "reverse" (jax.grad) autodiff through the solver.

    Known defect: values agree with scipy DOP853 to 1e-6, but derivatives through this method are NOT yet
    reliable (measured: d restitution / d E'' off by 39 % against central differences at rtol 1e-10, in both
    modes). The tangent equation has d f / d x ~ x^(-1/2), singular where contact starts and ends, and
    the step controller resolves only the primal solution. Use the closed form for gradients until fixed.
    """

    rtol: float = 1e-6
    atol: float = 1e-9
    contact_end: str = "overlap"
    max_steps: int = 4096
    mode: str = "forward"

    def __post_init__(self):
        if self.contact_end not in ("overlap", "force"):
            raise ValueError(f"contact_end must be 'overlap' or 'force', got {self.contact_end!r}")
        if self.mode not in ("forward", "reverse"):
            raise ValueError(f"mode must be 'forward' or 'reverse', got {self.mode!r}")
        if not (self.rtol > 0 and self.atol > 0 and self.max_steps > 0):
            raise ValueError("rtol, atol and max_steps must be > 0")

    def simulate(self, material: Material, scene: Scene, tangential: bool = True) -> Rebound:
        return numerical_rebound(self, material, scene, tangential)

    def trajectory(self, material: Material, scene: Scene, t) -> Trajectory:
        return numerical_trajectory(self, material, scene, t)


def _scales(m: Material, s: Scene):
    k = (4.0 / 3.0) * m.k_p * m.E_storage * jnp.sqrt(s.radius)
    x_h = (5.0 * s.mass * s.v_normal**2 / (4.0 * k)) ** 0.4
    return k, x_h, x_h / s.v_normal


def _rhs(T, state, args):
    """Hertz-scaled right-hand side: state = (X, X', Y_s, Y_s'), x = x_h X, y_s = x_h Y_s, t = t_h T."""
    X, Xd, Y, Yd = state
    p = args
    X_half = safe_pow(X, 0.5)
    # (25): (4/5) X'' + beta X' X^(1/2) + X^(3/2) = 0, beta = 3 tan_E V0x / (omega_x x_h)
    Xdd = -1.25 * (p["beta"] * Xd * X_half + X * X_half)
    # (53) in SI, then scaled: y_s'' = (V0x / t_h) Y''
    x = p["x_h"] * X
    P_x = p["k_h"] * x + 2.0 * p["k_p"] * p["sqrtR"] * p["sqrt_xh"] * X_half
    q_x = P_x * (1.0 - 5.0 * x / (7.0 * p["R"]))
    u_x = P_x * x / p["R"] * p["u_vel"]
    t = p["t_h"] * T
    ys, ysd = p["x_h"] * Y, p["V"] * Yd
    force = p["c1"] * q_x * ysd + p["c2"] * q_x * ys + u_x * 3.5 * (p["G1"] * t + p["c3"])
    Ydd = -force / p["mass"] * p["t_h"] / p["V"]
    return jnp.stack([Xd, Xdd, Yd, Ydd])


def _args(m, s, omega_x, omega_s):
    k, x_h, t_h = _scales(m, s)
    return {
        "beta": 3.0 * (m.E_loss / m.E_storage) * s.v_normal / (omega_x * x_h),
        "x_h": x_h, "t_h": t_h, "sqrt_xh": jnp.sqrt(x_h), "sqrtR": jnp.sqrt(s.radius), "R": s.radius,
        "k_h": m.k_h, "k_p": m.k_p, "u_vel": (5.0 / 7.0) * s.v_tangential + s.radius * s.spin,
        "V": s.v_normal, "c1": 3.5 * m.G_loss / omega_s, "c2": 3.5 * m.G_storage, "c3": m.G_loss / omega_s,
        "G1": m.G_storage, "mass": s.mass,
    }


def _solve(method, args, y0, T0, T1, *, event=None, ts=None, differentiable=True):
    term = diffrax.ODETerm(_rhs)
    controller = diffrax.PIDController(rtol=method.rtol, atol=method.atol)
    adjoint = diffrax.ForwardMode() if method.mode == "forward" else diffrax.RecursiveCheckpointAdjoint()
    saveat = diffrax.SaveAt(ts=ts) if ts is not None else diffrax.SaveAt(t1=True)
    ev = None
    if event is not None:
        ev = diffrax.Event(event, root_finder=optx.Newton(rtol=1e-12, atol=1e-14))
    return diffrax.diffeqsolve(term, diffrax.Tsit5(), T0, T1, 0.01, y0, args=args, saveat=saveat,
                               stepsize_controller=controller, max_steps=method.max_steps, event=ev,
                               adjoint=adjoint, throw=False)


def _compression_end(t, y, args, **kw):
    return y[1]  # X' = 0


def _overlap_end(t, y, args, **kw):
    return jnp.where(y[1] > 0, 1.0, y[0])  # X = 0 on the way out


def _force_end(t, y, args, **kw):
    # F_n = k x_h^(3/2) X^(1/2) (beta X' + X) (Eq. 24): zero when beta X' + X = 0 on the way out
    return jnp.where(y[1] > 0, 1.0, args["beta"] * y[1] + y[0])


def _event_times(method, args):
    """(T1, T_end, status) under stop_gradient (the start state is rebuilt differentiably by the caller)."""
    args = jax.lax.stop_gradient(args)
    dtype = args["x_h"].dtype
    y0 = jnp.stack([jnp.zeros((), dtype), jnp.ones((), dtype), jnp.zeros((), dtype), args["vt_over_v"]])
    s1 = _solve(method, args, y0, 0.0, T_WINDOW, event=_compression_end)
    T1 = s1.ts[-1]
    end_fn = _overlap_end if method.contact_end == "overlap" else _force_end
    s2 = _solve(method, args, s1.ys[-1], T1, T_WINDOW, event=end_fn)
    T_end = s2.ts[-1]
    ok1 = s1.result == diffrax.RESULTS.event_occurred
    ok2 = s2.result == diffrax.RESULTS.event_occurred
    steps_out = (s1.result == diffrax.RESULTS.max_steps_reached) | (s2.result == diffrax.RESULTS.max_steps_reached)
    status = jnp.where(ok1 & ok2, int(Status.SUCCESSFUL),
                       jnp.where(steps_out, int(Status.MAX_STEPS_REACHED), int(Status.NO_SEPARATION)))
    return T1, T_end, status.astype(jnp.int32)


def _single(method, m, s, omega_x, omega_s):
    """One impact (scalar fields): observables with implicit event-time derivatives."""
    args = _args(m, s, omega_x, omega_s)
    args["vt_over_v"] = s.v_tangential / s.v_normal
    T1, T_end, status = _event_times(method, args)
    sg = jax.lax.stop_gradient
    dtype = args["x_h"].dtype
    y0 = jnp.stack([jnp.zeros((), dtype), jnp.ones((), dtype), jnp.zeros((), dtype), s.v_tangential / s.v_normal])
    sol = _solve(method, args, y0, 0.0, T_end, ts=jnp.stack([T1, T_end]))
    st1, st_end = sol.ys[0], sol.ys[1]
    f1 = _rhs(T1, st1, args)
    f_end = _rhs(T_end, st_end, args)
    # implicit differentiation of the event times
    T1_star = T1 - (st1[1] - sg(st1[1])) / sg(f1[1])
    if method.contact_end == "overlap":
        g, dg = st_end[0], f_end[0]
    else:
        g, dg = args["beta"] * st_end[1] + st_end[0], sg(args["beta"]) * f_end[1] + f_end[0]
    T_star = T_end - (g - sg(g)) / sg(dg)
    state_end = st_end + sg(f_end) * (T_star - T_end)
    state_1 = st1 + sg(f1) * (T1_star - T1)
    t_h, x_h, V = args["t_h"], args["x_h"], s.v_normal
    ys_dot_end = V * state_end[3]
    return dict(
        restitution=-state_end[1], contact_time=t_h * T_star, compression_time=t_h * T1_star,
        max_compression=x_h * state_1[0], v_normal_exit=-V * state_end[1],
        v_tangential_exit=total_tangential_velocity(ys_dot_end, s.v_tangential, s.radius, s.spin),
        spin_exit=rolling_velocity(ys_dot_end, s.v_tangential, s.radius, s.spin) / s.radius,
        status=status,
    )


def numerical_rebound(method: Numerical, material: Material, scene: Scene, tangential: bool = True) -> Rebound:
    """Rebound from the numerical integration; closed-form constants fill the other fields."""
    m, s, status = _checked_inputs(material, scene)
    normal, tang, status = _solutions(m, s, status, True)
    shape = status.shape
    b = lambda v: jnp.broadcast_to(v, shape)  # noqa: E731
    # the integration is written for one impact: vmap over the flattened batch
    flat = lambda v: b(v).reshape(-1)  # noqa: E731
    mf = jax.tree_util.tree_map(flat, m)
    sf = jax.tree_util.tree_map(flat, s)
    num = jax.vmap(lambda mm, ss, wx, ws: _single(method, mm, ss, wx, ws))(mf, sf, flat(normal.omega_x), flat(tang.omega_s))
    num = {k: v.reshape(shape) for k, v in num.items()}
    status = jnp.where(status == 0, num.pop("status"), status).astype(jnp.int32)
    ok = status == 0
    fill = lambda v, ref: jnp.where(ok, v, b(ref))  # noqa: E731
    zeros = jnp.zeros(shape, normal.x_m.dtype)
    return Rebound(
        restitution=fill(num["restitution"], normal.k_x), max_compression=fill(num["max_compression"], normal.x_m),
        compression_time=fill(num["compression_time"], normal.tau_1), contact_time=fill(num["contact_time"], normal.tau_x),
        omega_x=b(normal.omega_x), delta_x=b(normal.delta_x), omega_s=b(tang.omega_s), delta_s=b(tang.delta_s),
        v_normal_exit=fill(num["v_normal_exit"], normal.k_x * s.v_normal),
        v_tangential_exit=fill(num["v_tangential_exit"], zeros) if tangential else zeros,
        spin_exit=fill(num["spin_exit"], zeros) if tangential else zeros,
        C_x=b(normal.C_x), B_x=b(normal.B_x), C_s=b(tang.C_s), B_s=b(tang.B_s), F_s=b(tang.F_s), A=b(tang.A),
        B=b(tang.B), C=b(tang.C), omega_0x=b(normal.omega_0x), omega_0s=b(tang.omega_0s), P_xm=b(tang.P_xm),
        q_xm=b(tang.q_xm), u_xm=b(tang.u_xm), deformation_ratio=b(normal.x_m / s.radius),
        small_deformation=b(normal.x_m / s.radius <= _domain.SMALL_DEFORMATION_LIMIT), valid=ok, status=status,
    )


def numerical_trajectory(method: Numerical, material: Material, scene: Scene, t) -> Trajectory:
    """x, y_s and derived displacements at times t [s] (one scene, 1-D or scalar t), numerically."""
    from ._kinematics import rolling_displacement, total_tangential_displacement

    m, s, status = _checked_inputs(material, scene)
    normal, tang, status = _solutions(m, s, status, True)
    if status.shape != ():
        raise ValueError("numerical trajectory takes one scene (scalar fields); vmap it for batches")
    args = _args(m, s, normal.omega_x, tang.omega_s)
    t = jnp.atleast_1d(jnp.asarray(t, dtype=normal.x_m.dtype))
    dtype = t.dtype
    y0 = jnp.stack([jnp.zeros((), dtype), jnp.ones((), dtype), jnp.zeros((), dtype), s.v_tangential / s.v_normal])
    T = t / args["t_h"]
    sol = _solve(method, args, y0, 0.0, jnp.maximum(T[-1], 1e-12), ts=T)
    X, Xd, Y, Yd = sol.ys.T
    x, xd, ys, ysd = args["x_h"] * X, s.v_normal * Xd, args["x_h"] * Y, s.v_normal * Yd
    y = total_tangential_displacement(t, ys, s.v_tangential, s.radius, s.spin)
    yphi = rolling_displacement(t, ys, s.v_tangential, s.radius, s.spin)
    st = jnp.broadcast_to(status, t.shape)
    return Trajectory(t=t, x=x, x_dot=xd, y=y, y_dot=total_tangential_velocity(ysd, s.v_tangential, s.radius, s.spin),
                      y_s=ys, y_s_dot=ysd, y_phi=yphi, y_phi_dot=rolling_velocity(ysd, s.v_tangential, s.radius, s.spin),
                      valid=st == 0, status=st)
