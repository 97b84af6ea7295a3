"""Numerical mode: integrate the paper's nonlinear Eqs. (25) (errata A7) and (53) with diffrax.

    m x'' + 4 k_p (E''/omega_x) R^(1/2) x' x^(1/2) + (4/3) k_p E' R^(1/2) x^(3/2) = 0          (25)
    m y_s'' + (7 G''/(2 omega_s)) q_x y_s' + (7/2) G' q_x y_s = -u_x (7/2) (G' t + G''/omega_s) (53)

with q_x = P_x (1 - 5x/(7R)), P_x = k_h x + 2 k_p R^(1/2) x^(1/2), u_x = P_x (x/R)(5/7 V0y + R omega_zi),
x(0) = 0, x'(0) = V0x, y_s(0) = 0, y_s'(0) = V0y; omega_x (78) and omega_s (82) from the closed form.
Scales: Hertz x_h = (5 m V0x^2 / (4 k))^(2/5), k = (4/3) k_p E' R^(1/2), and t_h = x_h / V0x, so one
tolerance means the same for rubber as for steel.

Why a transformed system.  In time, the right-hand side contains x^(1/2): its derivative x^(-1/2) is
singular where contact starts and ends, so the sensitivity (tangent) equations are singular there and
derivatives through an adaptive solver come out wrong (measured: 39 % off for d restitution / d E'').
We integrate instead in a Sundman time theta with dT = 2 S dtheta, S = X^(1/2) as a state:

    dS/dtheta = X',  dX'/dtheta = 2 S X'',  dT/dtheta = 2 S,  dY/dtheta = 2 S Y',  dY'/dtheta = 2 S Y''

with X'' = -(5/4) S (beta X' + S^2) (scaled Eq. 25).  Every right-hand side is a polynomial in S, so the
system and its tangents are smooth through both contact ends; contact ends where S crosses 0 with slope
X' = -restitution (well conditioned).  Event locations are found under stop_gradient, the system is
re-integrated to those fixed theta, and the parameter dependence of each event is added by implicit
differentiation (dtheta = -dg / (dg/dtheta)), which is exact to first order.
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

T_WINDOW = 50.0  # time window for trajectories, in Hertz times x_h / V0x (the Hertz contact lasts 2.94)
THETA_WINDOW = 50.0  # Sundman-time window (the Hertz contact ends near theta = 2)


@dataclasses.dataclass(frozen=True)
class Numerical:
    """Adaptive Runge-Kutta (Tsit5) integration of Eqs. (25) and (53).

    rtol, atol: tolerances on the Hertz-scaled state. contact_end: "overlap" (x returns to 0, the paper's
    criterion) or "force" (the normal force of Eq. (24) returns to 0: the body leaves while x > 0).
    max_steps: integrator step limit (Status.MAX_STEPS_REACHED beyond). mode: "forward" (jax.jvp/jacfwd;
    the default) or "reverse" (jax.grad) autodiff through the solver.

    Derivatives (jax.jacfwd in "forward" mode, jax.grad in "reverse") are those of the transformed,
    smooth system (module docstring) and agree with central differences to 1e-4 relative or better.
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


def _rhs(T, state, args):
    """Hertz-scaled right-hand side in time (used for trajectories): state = (X, X', Y_s, Y_s')."""
    X, Xd, Y, Yd = state
    S = safe_pow(X, 0.5)
    # (25): (4/5) X'' + beta X' X^(1/2) + X^(3/2) = 0, beta = 3 tan_E V0x / (omega_x x_h)
    Xdd = -1.25 * S * (args["beta"] * Xd + X)
    return jnp.stack([Xd, Xdd, Yd, _shear_acceleration(T, X, S, Y, Yd, args)])


def _time_derivatives(z, p):
    """(X'', Y'') in Hertz time for the Sundman state z = (S, X', T, Y, Y')."""
    S, Xd, T, Y, Yd = z
    X = S * S
    Xdd = -1.25 * S * (p["beta"] * Xd + X)
    return Xdd, _shear_acceleration(T, X, S, Y, Yd, p)


def _rhs_sundman(theta, z, p):
    """d z / d theta with dT = 2 S dtheta: polynomial in S, smooth through x = 0 (module docstring)."""
    S, Xd, T, Y, Yd = z
    Xdd, Ydd = _time_derivatives(z, p)
    two_s = 2.0 * S
    return jnp.stack([Xd, two_s * Xdd, two_s, two_s * Yd, two_s * Ydd])


def _args(m, s, omega_x, omega_s):
    k, x_h, t_h = _scales(m, s)
    return {
        "beta": 3.0 * (m.E_loss / m.E_storage) * s.v_normal / (omega_x * x_h),
        "x_h": x_h, "t_h": t_h, "sqrt_xh": jnp.sqrt(x_h), "sqrtR": jnp.sqrt(s.radius), "R": s.radius,
        "k_h": m.k_h, "k_p": m.k_p, "u_vel": (5.0 / 7.0) * s.v_tangential + s.radius * s.spin,
        "V": s.v_normal, "c1": 3.5 * m.G_loss / omega_s, "c2": 3.5 * m.G_storage, "c3": m.G_loss / omega_s,
        "G1": m.G_storage, "mass": s.mass,
    }


def _solve(method, rhs, args, y0, t0, t1, *, event=None, ts=None):
    controller = diffrax.PIDController(rtol=method.rtol, atol=method.atol)
    adjoint = diffrax.ForwardMode() if method.mode == "forward" else diffrax.RecursiveCheckpointAdjoint()
    saveat = diffrax.SaveAt(ts=ts) if ts is not None else diffrax.SaveAt(t1=True)
    ev = None
    if event is not None:
        ev = diffrax.Event(event, root_finder=optx.Newton(rtol=1e-12, atol=1e-14))
    return diffrax.diffeqsolve(diffrax.ODETerm(rhs), diffrax.Tsit5(), t0, t1, 0.01, y0, args=args,
                               saveat=saveat, stepsize_controller=controller, max_steps=method.max_steps,
                               event=ev, adjoint=adjoint, throw=False)


def _compression_end(t, y, args, **kw):
    return y[1]  # X' = 0 (y is the Sundman state z)


def _overlap_end(t, y, args, **kw):
    return jnp.where(y[1] > 0, 1.0, y[0])  # S = x^(1/2) crosses 0 on the way out, with slope X'


def _force_end(t, y, args, **kw):
    # F_n = k x_h^(3/2) S (beta X' + S^2) (Eq. 24) returns to 0 on the way out; S |S| keeps a sign change
    # when beta = 0 (then the force and the overlap criteria coincide).
    return jnp.where(y[1] > 0, 1.0, args["beta"] * y[1] + y[0] * jnp.abs(y[0]))


def _start(s, dtype):
    zero = jnp.zeros((), dtype)
    return jnp.stack([zero, jnp.ones((), dtype), zero, zero, (s.v_tangential / s.v_normal).astype(dtype)])


def _event_thetas(method, args, z0):
    """(theta_1, theta_end, status) of compression end and contact end, under stop_gradient."""
    args, z0 = jax.lax.stop_gradient((args, z0))
    s1 = _solve(method, _rhs_sundman, args, z0, 0.0, THETA_WINDOW, event=_compression_end)
    th1 = s1.ts[-1]
    end_fn = _overlap_end if method.contact_end == "overlap" else _force_end
    s2 = _solve(method, _rhs_sundman, args, s1.ys[-1], th1, THETA_WINDOW, event=end_fn)
    th_end = s2.ts[-1]
    ok = (s1.result == diffrax.RESULTS.event_occurred) & (s2.result == diffrax.RESULTS.event_occurred)
    steps_out = (s1.result == diffrax.RESULTS.max_steps_reached) | (s2.result == diffrax.RESULTS.max_steps_reached)
    status = jnp.where(ok, int(Status.SUCCESSFUL),
                       jnp.where(steps_out, int(Status.MAX_STEPS_REACHED), int(Status.NO_SEPARATION)))
    return th1, th_end, status.astype(jnp.int32)


def _single(method, m, s, omega_x, omega_s):
    """One impact (scalar fields): observables with implicit event derivatives."""
    sg = jax.lax.stop_gradient
    args = _args(m, s, omega_x, omega_s)
    z0 = _start(s, args["x_h"].dtype)
    th1, th_end, status = _event_thetas(method, args, z0)
    sol = _solve(method, _rhs_sundman, args, z0, 0.0, th_end, ts=jnp.stack([th1, th_end]))
    z1, z_end = sol.ys[0], sol.ys[1]
    # compression end X' = 0: d X'/d theta = -(5/2) S^4 < 0 there
    f1 = _rhs_sundman(th1, z1, args)
    z1 = z1 + sg(f1) * (-(z1[1] - sg(z1[1])) / sg(f1[1]))
    if method.contact_end == "overlap":
        # S = 0 with d S / d theta = X' = -restitution: theta shift, then first-order state shift
        f_end = _rhs_sundman(th_end, z_end, args)
        z_end = z_end + sg(f_end) * (-(z_end[0] - sg(z_end[0])) / sg(z_end[1]))
    else:
        # g = beta X' + X = 0 with dg/dT = beta X'' + X' = X' at the root (X'' is proportional to g)
        g = args["beta"] * z_end[1] + z_end[0] ** 2
        dT = -(g - sg(g)) / sg(z_end[1])
        Xdd, Ydd = _time_derivatives(z_end, args)
        z_end = z_end + sg(jnp.stack([jnp.zeros_like(Xdd), Xdd, jnp.ones_like(Xdd), z_end[4], Ydd])) * dT
    t_h, x_h, V = args["t_h"], args["x_h"], s.v_normal
    ys_dot_end = V * z_end[4]
    return dict(
        restitution=-z_end[1], contact_time=t_h * z_end[2], compression_time=t_h * z1[2],
        max_compression=x_h * z1[0] ** 2, v_normal_exit=-V * z_end[1],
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
    sol = _solve(method, _rhs, args, y0, 0.0, jnp.maximum(T[-1], 1e-12), ts=T)
    X, Xd, Y, Yd = sol.ys.T
    x, xd, ys, ysd = args["x_h"] * X, s.v_normal * Xd, args["x_h"] * Y, s.v_normal * Yd
    y = total_tangential_displacement(t, ys, s.v_tangential, s.radius, s.spin)
    yphi = rolling_displacement(t, ys, s.v_tangential, s.radius, s.spin)
    st = jnp.broadcast_to(status, t.shape)
    return Trajectory(t=t, x=x, x_dot=xd, y=y, y_dot=total_tangential_velocity(ysd, s.v_tangential, s.radius, s.spin),
                      y_s=ys, y_s_dot=ysd, y_phi=yphi, y_phi_dot=rolling_velocity(ysd, s.v_tangential, s.radius, s.spin),
                      valid=st == 0, status=st)
