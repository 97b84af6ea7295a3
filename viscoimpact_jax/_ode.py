"""Numerical mode: integrate the paper's nonlinear Eqs. (25) (docs/model.md A7) and (53).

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
X' = -restitution (well conditioned).  Each event is located inside its last step by Newton iteration
under stop_gradient (_rk.locate); that step is then retaken differentiably to the fixed location, and the
parameter dependence of the event is added by implicit differentiation (dtheta = -dg / (dg/dtheta)),
which is exact to first order.

Rebounds use the vmap-friendly Tsit5 loop of _rk (measured 3.3x cheaper per step than diffrax under vmap
on CPU); trajectories at user times use diffrax (SaveAt(ts)) on the time-domain system.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp

from . import _domain
from ._closed_form import _checked_inputs, _solutions
from ._kinematics import rolling_velocity, total_tangential_velocity
from . import _forces, _rk
from ._material import Material
from ._numerics import reverse_via_forward, safe_pow, safe_sqrt
from ._result import TANGENTIAL_CONSTANTS, Rebound, Status, Trajectory
from ._scene import Scene
from ._slip_check import sliding_status

THETA_WINDOW = 50.0  # Sundman-time window (the Hertz contact ends near theta = 2)


@dataclasses.dataclass(frozen=True)
class Numerical:
    """Adaptive Runge-Kutta (Tsit5) integration of Eqs. (25) and (53).

    rtol, atol: tolerances on the Hertz-scaled state. contact_end: "overlap" (x returns to 0, the paper's
    criterion) or "force" (the normal force of Eq. (24) returns to 0: the body leaves while x > 0).
    max_steps: integrator step limit per phase (Status.MAX_STEPS_REACHED beyond). mode: "forward" (the
    default) supports jax.jvp/jacfwd; "reverse" supports jax.grad/vjp (by forward-mode Jacobians of each
    impact's ~20 inputs: cheap, but not jvp-able).

    Derivatives (jax.jacfwd in "forward" mode, jax.grad in "reverse") are those of the transformed,
    smooth system (module docstring) and agree with central differences to 1e-4 relative or better.

    A finite ``Material.friction`` integrates the stick-slip motion (``_stick_slip``): G'' > 0 is needed there
    (Status.NONPOSITIVE_INPUT otherwise). slip_check: also compute ``Rebound.friction_required`` from the
    no-slip solution (a second integration when the friction is finite); False, the variant of programs that
    differentiate (``for_derivatives``), reports it as inf. unroll_stages: True writes the Runge-Kutta
    stages out (fastest to run); False loops over them, the same values to rounding: under jacfwd the
    program compiles in about a third of the time and runs about 3.5x slower (docs/architecture.md).
    ``for_derivatives`` uses False.
    """

    rtol: float = 1e-6
    atol: float = 1e-9
    contact_end: str = "overlap"
    max_steps: int = 4096
    mode: str = "forward"
    slip_check: bool = True
    unroll_stages: bool = True

    def __post_init__(self):
        if self.contact_end not in ("overlap", "force"):
            raise ValueError(f"contact_end must be 'overlap' or 'force', got {self.contact_end!r}")
        if self.mode not in ("forward", "reverse"):
            raise ValueError(f"mode must be 'forward' or 'reverse', got {self.mode!r}")
        if not (self.rtol > 0 and self.atol > 0 and self.max_steps > 0):
            raise ValueError("rtol, atol and max_steps must be > 0")

    approximate: ClassVar[bool] = False
    stick_slip: ClassVar[bool] = True  # integrates the Coulomb limit of a finite Material.friction
    expensive_to_compile: ClassVar[bool] = True  # derivative programs through the adaptive loop take minutes
    scene_factored: ClassVar[bool] = False  # see ClosedForm.scene_factored
    cache_blocked: ClassVar[bool] = False  # see ClosedForm.cache_blocked

    @property
    def relative_noise(self) -> float:
        """The relative error of its outputs from the adaptive step control: rtol [-]."""
        return float(self.rtol)

    @property
    def reverse_mode(self) -> bool:
        """Whether jax.grad works through it (mode="reverse")."""
        return self.mode == "reverse"

    def for_derivatives(self) -> "Numerical":
        """The variant for programs that differentiate it: forward mode (jvp, jacfwd), no slip check, looped
        stages (the fit's programs compile in about a third of the time)."""
        return dataclasses.replace(self, mode="forward", slip_check=False, unroll_stages=False)

    def for_batched_derivatives(self) -> "Numerical":
        """The variant for programs that differentiate it over large batches (the bootstrap's refits): as
        ``for_derivatives``, whose derivative programs through the adaptive loop are the costly ones to compile
        (``expensive_to_compile``)."""
        return self.for_derivatives()

    def for_values(self) -> "Numerical":
        return self

    def normal_curves(self, tan_E):
        """The restitution [-] and the scaled contact time tau [-] of Eq. (25) at tan_E [-], on the host, from
        ``Similarity``'s tables of the same equation (``_similarity.normal_curves``)."""
        from ._similarity import normal_curves

        return normal_curves(tan_E, self.contact_end)

    def for_one_run(self) -> "Numerical":
        """The variant for a program compiled to run once on few rows (the fit's slip check): looped stages,
        which compile faster; the same values to rounding."""
        return dataclasses.replace(self, unroll_stages=False)

    def simulate(self, material: Material, scene: Scene, tangential: bool = True) -> Rebound:
        return numerical_rebound(self, material, scene, tangential)

    def trajectory(self, material: Material, scene: Scene, t) -> Trajectory:
        return numerical_trajectory(self, material, scene, t)

    def restitution_floor(self) -> float:
        """The smallest restitution [-] of Eq. (25) at any material and scene (the same equation as
        ``Similarity.restitution_floor``, read from its table)."""
        from ._similarity import restitution_floor

        return restitution_floor(self.contact_end)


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
    """Scaled Eq. (25): (4/5) X'' + beta X' X^(1/2) + X^(3/2) = 0, beta = 3 tan_E V0x / (omega_x x_h)."""
    return -1.25 * S * (beta * Xd + X)


def _rhs(T, state, args):
    """Hertz-scaled right-hand side in time (used for trajectories): state = (X, X', Y_s, Y_s')."""
    X, Xd, Y, Yd = state
    S = safe_pow(X, 0.5)
    return jnp.stack([Xd, _normal_acceleration(X, S, Xd, args["beta"]), Yd, _shear_acceleration(T, X, S, Y, Yd, args)])


def _time_derivatives(z, p):
    """(X'', Y'') in Hertz time for the Sundman state z = (S, X', T, Y, Y'), or (X'', None) for the
    normal-only state z = (S, X', T) (no tangential output asked for: Eq. (53) is not integrated)."""
    S, Xd, T = z[0], z[1], z[2]
    X = S * S
    Xdd = _normal_acceleration(X, S, Xd, p["beta"])
    if z.shape[0] == 3:
        return Xdd, None
    return Xdd, _shear_acceleration(T, X, S, z[3], z[4], p)


def _rhs_sundman(theta, z, p):
    """d z / d theta with dT = 2 S dtheta: polynomial in S, smooth through x = 0 (module docstring)."""
    S, Xd = z[0], z[1]
    Xdd, Ydd = _time_derivatives(z, p)
    two_s = 2.0 * S
    if Ydd is None:
        return jnp.stack([Xd, two_s * Xdd, two_s])
    return jnp.stack([Xd, two_s * Xdd, two_s, two_s * z[4], two_s * Ydd])


def _args(m, s, omega_x, omega_s):
    """Constants of the scaled system; without omega_s (None) only those of Eq. (25)."""
    k, x_h, t_h = _scales(m, s)
    args = {"beta": 3.0 * (m.E_loss / m.E_storage) * s.v_normal / (omega_x * x_h), "x_h": x_h, "t_h": t_h}
    if omega_s is None:
        return args
    return args | {
        "sqrt_xh": jnp.sqrt(x_h), "sqrtR": jnp.sqrt(s.radius), "R": s.radius,
        "k_h": m.k_h, "k_p": m.k_p, "u_vel": (5.0 / 7.0) * s.v_tangential + s.radius * s.spin,
        "V": s.v_normal, "c1": 3.5 * m.G_loss / omega_s, "c2": 3.5 * m.G_storage, "c3": m.G_loss / omega_s,
        "G1": m.G_storage, "mass": s.mass,
    }


def _solve(method, rhs, args, y0, t0, t1, *, ts):
    """diffrax Tsit5 solve saved at ts (trajectories). diffrax is imported here: with equinox it costs 0.5 s
    of a process's start, and only trajectories need it."""
    import diffrax

    controller = diffrax.PIDController(rtol=method.rtol, atol=method.atol)
    adjoint = diffrax.ForwardMode() if method.mode == "forward" else diffrax.RecursiveCheckpointAdjoint()
    return diffrax.diffeqsolve(diffrax.ODETerm(rhs), diffrax.Tsit5(), t0, t1, 0.01, y0, args=args,
                               saveat=diffrax.SaveAt(ts=ts), stepsize_controller=controller,
                               max_steps=method.max_steps, adjoint=adjoint, throw=False)


def _start(s, dtype, tangential=True):
    """Sundman start state z0 = (S, X', T, Y, Y') = (0, 1, 0, 0, V0y / V0x); (S, X', T) without tangential."""
    zero = jnp.zeros((), dtype)
    if not tangential:
        return jnp.stack([zero, jnp.ones((), dtype), zero])
    return jnp.stack([zero, jnp.ones((), dtype), zero, zero, (s.v_tangential / s.v_normal).astype(dtype)])


def _phase(method, args, z0, t0, stop, g, dg, monitor=None):
    """Integrate from (t0, z0) to the zero of g (stop turns negative there); the state at the zero, and the
    peak of |monitor| on the way (``_rk.integrate_to_event``)."""
    f = _rhs_sundman
    u = method.unroll_stages
    t, z, h, reason, _, peak = _rk.integrate_to_event(
        f, t0, z0, args, stop, rtol=method.rtol, atol=method.atol, t_max=THETA_WINDOW,
        max_steps=method.max_steps, h0=0.01, monitor=monitor, unroll=u)
    eta = _rk.locate(f, t, z, h, args, g, dg, unroll=u)
    z_e = _rk.rk_step(f, t, z, eta, args, f(t, z, args), u)[0]  # differentiable in z and args; eta fixed
    return t + eta, z_e, reason, peak


def along_flow(g, z, args):
    """d g(z) / d theta along the Sundman flow."""
    return jax.jvp(g, (z,), (_rhs_sundman(0.0, z, args),))[1]


def implicit_shift(g, z, args):
    """z at a zero of g, moved along the flow by the implicit derivative of the event's location
    (d theta = -dg / (dg / d theta)); its value is unchanged, its tangents are first-order exact."""
    sg = jax.lax.stop_gradient
    val = g(z)
    return z + sg(_rhs_sundman(0.0, z, args)) * (-(val - sg(val)) / sg(along_flow(g, z, args)))


def _check_end(args, z1):
    """(g, dg) of the end of the part of the contact over which friction_required is taken: the instant in
    restitution where the normal force has fallen to _forces.CHECK_END_FORCE times its value at maximum compression."""
    level = _forces.CHECK_END_FORCE * _forces.normal_force(z1, args) * z1[0]

    def g(z):
        return _forces.normal_force(z, args) * z[0] - level

    return g, lambda z: along_flow(g, z, args)


def _compression(method, args, z0, monitor):
    """Phase 1, to maximum compression X' = 0 (where d X'/d theta = -(5/2) S^4 < 0)."""
    f = _rhs_sundman
    th1, z1, r1, peak = _phase(method, args, z0, 0.0, lambda z: z[1], lambda z: z[1],
                               lambda z: f(0.0, z, args)[1], monitor)
    return th1, implicit_shift(lambda z: z[1], z1, args), r1, peak


def _end_functions(method, args):
    """(stop, g, dg) for the contact end: S = 0 ("overlap") or beta X' + S^2 = 0 ("force", Eq. 24),
    the latter located as S - (-beta X')^(1/2) = 0, which crosses with slope X' even when beta = 0."""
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
    friction_required]. With the tangential state, the restitution phase is split at the end of the part of
    the contact over which |F_t| / F_n is monitored (``_check_end``)."""
    sg = jax.lax.stop_gradient
    tangential = z0.shape[0] == 5
    checked = tangential and method.slip_check
    monitor = (lambda z: _forces.force_ratio(z, args)) if checked else None
    th1, z1, r1, peak1 = _compression(method, args, z0, monitor)
    stop, g, dg = _end_functions(method, args)
    th_c, z_c, r_c, peak = th1, z1, _rk.EVENT, jnp.where(checked, peak1, jnp.inf)
    if tangential:  # split with or without the check, so that both variants take the same steps
        g_c, dg_c = _check_end(args, z1)
        th_c, z_c, r_c, peak2 = _phase(method, args, z1, th1, lambda z: jnp.minimum(g_c(z), stop(z)), g_c, dg_c,
                                       monitor)
        z_c = implicit_shift(g_c, z_c, args)
        peak = jnp.maximum(peak1, peak2) if checked else peak
    th_e, z_e, r2, _ = _phase(method, args, z_c, th_c, stop, g, dg)
    if method.contact_end == "overlap":
        z_e = implicit_shift(lambda z: z[0], z_e, args)  # S = 0 with d S / d theta = X' = -restitution
    else:
        # g = beta X' + X = 0 with dg/dT = beta X'' + X' = X' at the root (X'' is proportional to g)
        gF = args["beta"] * z_e[1] + z_e[0] ** 2
        dT = -(gF - sg(gF)) / sg(z_e[1])
        Xdd, Ydd = _time_derivatives(z_e, args)
        flow = [jnp.zeros_like(Xdd), Xdd, jnp.ones_like(Xdd)] + ([] if Ydd is None else [z_e[4], Ydd])
        z_e = z_e + sg(jnp.stack(flow)) * dT
    events = (r1 == _rk.EVENT) & (r_c == _rk.EVENT) & (r2 == _rk.EVENT)
    max_steps = (r1 == _rk.MAX_STEPS) | (r_c == _rk.MAX_STEPS) | (r2 == _rk.MAX_STEPS)
    status = jnp.where(events, int(Status.SUCCESSFUL),
                       jnp.where(max_steps, int(Status.MAX_STEPS_REACHED), int(Status.NO_SEPARATION)))
    Yd_end = z_e[4] if tangential else jnp.zeros_like(z_e[1])
    return jnp.stack([-z_e[1], z_e[2], z1[2], z1[0] ** 2, Yd_end, status.astype(z_e.dtype), peak])


def _observables(method, args, z0, friction):
    """The no-slip observables of ``_scaled_observables`` or, with ``friction`` (the Coulomb coefficient
    array, or None), the stick-slip ones with the no-slip friction_required: [restitution, T_end, T_1, X_m,
    Y'_end, status, friction_required, sliding]."""
    if friction is None or z0.shape[0] == 3:
        no_slip = _scaled_observables(method, args, z0)
        return jnp.concatenate([no_slip, jnp.zeros_like(no_slip[:1])])
    from ._stick_slip import friction_args, stick_slip_observables

    slipping = stick_slip_observables(method, friction_args(args, friction), z0)
    if method.slip_check:
        no_slip = _scaled_observables(method, args, z0)
    else:  # its status is the stick-slip one; friction_required unknown (inf)
        no_slip = jnp.concatenate([jnp.zeros_like(slipping[:5]), jnp.zeros_like(slipping[:1]),
                                   jnp.full_like(slipping[:1], jnp.inf)])
    flagged = (args["c3"] <= 0) & jnp.isfinite(friction)  # G'' = 0 with a Coulomb limit (Numerical docstring)
    status = jnp.where(flagged, int(Status.NONPOSITIVE_INPUT), jnp.where(no_slip[5] != 0, no_slip[5], slipping[5]))
    return jnp.concatenate([slipping[:5], status[None].astype(z0.dtype), no_slip[6:7], slipping[6:7]])


def _single(method, m, s, omega_x, omega_s, friction=False):
    """One impact (scalar fields): observables in SI units with implicit event derivatives. omega_s None:
    the normal motion only (Eq. 25), with v_tangential_exit and spin_exit left to the caller. friction:
    integrate the stick-slip motion of ``_stick_slip`` (m.friction may be inf there, which never slips)."""
    args = _args(m, s, omega_x, omega_s)
    z0 = _start(s, args["x_h"].dtype, tangential=omega_s is not None)
    mu = m.friction if friction else None
    if method.mode == "forward":
        out = _observables(method, args, z0, mu)
    else:
        keys = sorted(args)
        vec = jnp.concatenate([jnp.stack([args[k] for k in keys]), z0])
        def unflat(v):
            return ({k: v[i] for i, k in enumerate(keys)}, v[len(keys):])
        out = reverse_via_forward(lambda v: _observables(method, *unflat(v), mu))(vec)
    restitution, T_end, T1, X_m, Yd_end = out[0], out[1], out[2], out[3], out[4]
    status = jax.lax.stop_gradient(out[5]).astype(jnp.int32)
    t_h, x_h, V = args["t_h"], args["x_h"], s.v_normal
    out = dict(
        restitution=restitution, contact_time=t_h * T_end, compression_time=t_h * T1,
        max_compression=x_h * X_m, v_normal_exit=V * restitution, status=status,
        friction_required=_forces.uncapped(out[6]), sliding=jax.lax.stop_gradient(out[7]) > 0.5,
    )
    if omega_s is not None:
        ys_dot_end = V * Yd_end
        out["v_tangential_exit"] = total_tangential_velocity(ys_dot_end, s.v_tangential, s.radius, s.spin)
        out["spin_exit"] = rolling_velocity(ys_dot_end, s.v_tangential, s.radius, s.spin) / s.radius
    return out


def numerical_rebound(method: Numerical, material: Material, scene: Scene, tangential: bool = True) -> Rebound:
    """Rebound from the numerical integration; closed-form constants fill the other fields.
    ``tangential=False`` integrates Eq. (25) alone (3 states) and fills the tangential fields with 0."""
    friction = not _domain.concretely_inf(material.friction)

    def one(mm, ss, wx, ws):
        return _single(method, mm, ss, wx, ws, friction=friction and ws is not None)

    return per_impact_rebound(one, material, scene, tangential)


def per_impact_rebound(one, material: Material, scene: Scene, tangential: bool, elementwise: bool = False,
                       own_fillers: bool = False) -> Rebound:
    """A Rebound from ``one(material, scene, omega_x, omega_s)``, a one-impact solver of the nonlinear
    equations (scalar fields; omega_s is None when ``tangential`` is False) returning a dict with
    restitution, contact_time, compression_time, max_compression, v_normal_exit, status and, when
    tangential, v_tangential_exit and spin_exit. The closed-form constants fill the other fields; entries
    that are invalid (domain or solver status) keep finite closed-form fillers and are flagged.
    ``elementwise``: ``one`` also works on broadcast arrays, so it is called on the batch directly instead of
    vmapped over the flattened batch (for Similarity: the default fit of 60 rows 21.5 s cold and 3.1 s
    compiled, against 28.1 s and 8.0 s through the vmap). ``own_fillers``, for a solver whose status is always 0:
    invalid entries keep ``one``'s own finite values (at the stand-in inputs of ``_domain.sanitize`` where an
    input is out of the domain) instead of the closed form's, so that a program that needs no closed-form field does
    not compute the closed-form normal solution (Similarity's normal-only program, docs/accuracy.md)."""
    m, s, status = _checked_inputs(material, scene)
    normal, tang, status = _solutions(m, s, status, tangential)
    shape = status.shape

    def b(v):
        return jnp.broadcast_to(v, shape)

    def flat(v):  # the solver is written for one impact: vmap over the flattened batch
        return b(v).reshape(-1)

    omega_s = tang.omega_s if tangential else None
    if elementwise:
        num = one(jax.tree_util.tree_map(b, m), jax.tree_util.tree_map(b, s), b(normal.omega_x),
                  None if omega_s is None else b(omega_s))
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
    sliding, status = sliding_status(ok, num.get("sliding"), None if m.friction is None else b(m.friction), required,
                                     status)
    return Rebound(
        restitution=fill(num["restitution"], normal.k_x), max_compression=fill(num["max_compression"], normal.x_m),
        compression_time=fill(num["compression_time"], normal.tau_1), contact_time=fill(num["contact_time"], normal.tau_x),
        omega_x=b(normal.omega_x), delta_x=b(normal.delta_x),
        v_normal_exit=fill(num["v_normal_exit"], normal.k_x * s.v_normal),
        v_tangential_exit=fill(num["v_tangential_exit"], zeros) if tangential else zeros,
        spin_exit=fill(num["spin_exit"], zeros) if tangential else zeros,
        friction_required=required, sliding=sliding,
        C_x=b(normal.C_x), B_x=b(normal.B_x), omega_0x=b(normal.omega_0x), deformation_ratio=b(normal.x_m / s.radius),
        small_deformation=b(normal.x_m / s.radius <= _domain.SMALL_DEFORMATION_LIMIT), omega_eval=b(normal.omega_x),
        valid=status == 0, status=status,
        **tf,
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
