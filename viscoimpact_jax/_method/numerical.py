"""Numerical mode: integrate the paper's nonlinear Eqs. (25) (docs/model.md A7) and (53).

    m x'' + 4 k_p (E''/omega_x) R^(1/2) x' x^(1/2) + (4/3) k_p E' R^(1/2) x^(3/2) = 0          (25)
    m y_s'' + (7 G''/(2 omega_s)) q_x y_s' + (7/2) G' q_x y_s = -u_x (7/2) (G' t + G''/omega_s) (53)

with q_x = P_x (1 - 5x/(7R)), P_x = k_h x + 2 k_p R^(1/2) x^(1/2), u_x = P_x (x/R)(5/7 V0y + R
omega_zi), x(0) = 0, x'(0) = V0x, y_s(0) = 0, y_s'(0) = V0y; omega_x (78) and omega_s (82) from the
closed form.
Scales: Hertz x_h = (5 m V0x^2 / (4 k))^(2/5), k = (4/3) k_p E' R^(1/2), and t_h = x_h / V0x, so one
tolerance means the same for rubber as for steel.

Why a transformed system.  In time, the right-hand side contains x^(1/2): its derivative x^(-1/2) is
singular where contact starts and ends, so the sensitivity (tangent) equations are singular there
and derivatives through an adaptive solver come out wrong (measured: 39 % off for d restitution / d
E''). We integrate instead in a Sundman time theta with dT = 2 S dtheta, S = X^(1/2) as a state:

    dS/dtheta = X',  dX'/dtheta = 2 S X'',  dT/dtheta = 2 S,  dY/dtheta = 2 S Y',  dY'/dtheta = 2 S
    Y''

with X'' = -(5/4) S (beta X' + S^2) (scaled Eq. 25).  Every right-hand side is a polynomial in S, so
the system and its tangents are smooth through both contact ends; contact ends where S crosses 0
with slope X' = -restitution (well conditioned).  Each event is located inside its last step by
Newton iteration under stop_gradient (_rk.locate); that step is then retaken differentiably to the
fixed location, and the parameter dependence of the event is added by implicit differentiation
(dtheta = -dg / (dg/dtheta)), which is exact to first order.

Rebounds use the vmap-friendly Tsit5 loop of _rk (measured 3.3x cheaper per step than diffrax under
vmap on CPU); trajectories at user times use diffrax (SaveAt(ts)) on the time-domain system.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import diffrax
import jax
import jax.numpy as jnp

from .. import _domain, _forces
from .._kinematics import (
    rolling_displacement,
    rolling_velocity,
    total_tangential_displacement,
    total_tangential_velocity,
)
from .._material import Material
from .._numerics import reverse_via_forward
from .._result import Rebound, Status, Trajectory
from .._scene import Scene
from .base import AbstractMethod
from .closed_form import _checked_inputs, _solutions
from .nonlinear import _args, _rhs, _scaled_observables, _start, per_impact_rebound
from .similarity import normal_curves, restitution_floor
from .stick_slip import friction_args, stick_slip_observables


@dataclasses.dataclass(frozen=True)
class Numerical(AbstractMethod):
    """Adaptive Runge-Kutta (Tsit5) integration of Eqs. (25) and (53).

    rtol, atol: tolerances on the Hertz-scaled state. contact_end: "overlap" (x returns to 0, the
    paper's criterion) or "force" (the normal force of Eq. (24) returns to 0: the body leaves while
    x > 0).
    max_steps: integrator step limit per phase (Status.MAX_STEPS_REACHED beyond). mode: "forward"
        (the
    default) supports jax.jvp/jacfwd; "reverse" supports jax.grad/vjp (by forward-mode Jacobians of
    each impact's ~20 inputs: cheap, but not jvp-able).

    Derivatives (jax.jacfwd in "forward" mode, jax.grad in "reverse") are those of the transformed,
    smooth system (module docstring) and agree with central differences to 1e-4 relative or better.

    A finite ``Material.friction`` integrates the stick-slip motion (``stick_slip``): G'' > 0 is
    needed there (Status.NONPOSITIVE_INPUT otherwise). slip_check: also compute
    ``Rebound.friction_required`` from the no-slip solution (a second integration when the friction
    is finite); False, the variant of programs that differentiate (``fitting._compile.variants``),
    reports it as inf. unroll_stages: True writes the Runge-Kutta stages out (fastest to run); False
    loops over them, the same values to rounding: under jacfwd the program compiles in about a third
    of the time and runs about 3.5x slower (docs/devdocs/design-log.md). The fit's derivative
    programs use False.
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
    expensive_to_compile: ClassVar[bool] = (
        True  # derivative programs through the adaptive loop take minutes
    )
    scene_factored: ClassVar[bool] = False  # see ClosedForm.scene_factored
    cache_blocked: ClassVar[bool] = False  # see ClosedForm.cache_blocked

    @property
    def relative_noise(self) -> float:
        """The relative error of its outputs from the adaptive step control: rtol [-]."""
        return float(self.rtol)

    @property
    def forward_mode(self) -> bool:
        """Whether jax.jvp and jacfwd work through it (mode="forward")."""
        return self.mode == "forward"

    @property
    def reverse_mode(self) -> bool:
        """Whether jax.grad works through it (mode="reverse")."""
        return self.mode == "reverse"

    def normal_curves(self, tan_E):
        """The restitution [-] and the scaled contact time tau [-] of Eq. (25) at tan_E [-], on the
        host, from ``Similarity``'s tables of the same equation (``similarity.normal_curves``)."""
        return normal_curves(tan_E, self.contact_end)

    def simulate(self, material: Material, scene: Scene, tangential: bool = True) -> Rebound:
        return numerical_rebound(self, material, scene, tangential)

    def trajectory(self, material: Material, scene: Scene, t) -> Trajectory:
        return numerical_trajectory(self, material, scene, t)

    def restitution_floor(self) -> float:
        """The smallest restitution [-] of Eq. (25) at any material and scene (the same equation as
        ``Similarity.restitution_floor``, read from its table)."""
        return restitution_floor(self.contact_end)


def _solve(method, rhs, args, y0, t0, t1, *, ts):
    """diffrax Tsit5 solve saved at ts (trajectories)."""
    controller = diffrax.PIDController(rtol=method.rtol, atol=method.atol)
    adjoint = (
        diffrax.ForwardMode() if method.mode == "forward" else diffrax.RecursiveCheckpointAdjoint()
    )
    return diffrax.diffeqsolve(
        diffrax.ODETerm(rhs),
        diffrax.Tsit5(),
        t0,
        t1,
        0.01,
        y0,
        args=args,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=controller,
        max_steps=method.max_steps,
        adjoint=adjoint,
        throw=False,
    )


def _observables(method, args, z0, friction):
    """The no-slip observables of ``_scaled_observables`` or, with ``friction`` (the Coulomb
    coefficient array, or None), the stick-slip ones with the no-slip friction_required:
    [restitution, T_end, T_1, X_m, Y'_end, status, friction_required, sliding]."""
    if friction is None or z0.shape[0] == 3:
        no_slip = _scaled_observables(method, args, z0)
        return jnp.concatenate([no_slip, jnp.zeros_like(no_slip[:1])])
    slipping = stick_slip_observables(method, friction_args(args, friction), z0)
    if method.slip_check:
        no_slip = _scaled_observables(method, args, z0)
    else:  # its status is the stick-slip one; friction_required unknown (inf)
        no_slip = jnp.concatenate(
            [
                jnp.zeros_like(slipping[:5]),
                jnp.zeros_like(slipping[:1]),
                jnp.full_like(slipping[:1], jnp.inf),
            ]
        )
    # G'' = 0 with a Coulomb limit (Numerical docstring)
    flagged = (args["c3"] <= 0) & jnp.isfinite(friction)
    status = jnp.where(
        flagged, int(Status.NONPOSITIVE_INPUT), jnp.where(no_slip[5] != 0, no_slip[5], slipping[5])
    )
    return jnp.concatenate(
        [slipping[:5], status[None].astype(z0.dtype), no_slip[6:7], slipping[6:7]]
    )


def _single(method, m, s, omega_x, omega_s, friction=False):
    """One impact (scalar fields): observables in SI units with implicit event derivatives. omega_s
    None: the normal motion only (Eq. 25), with v_tangential_exit and spin_exit left to the caller.
        friction:
    integrate the stick-slip motion of ``stick_slip`` (m.friction may be inf there, which never
    slips)."""
    args = _args(m, s, omega_x, omega_s)
    z0 = _start(s, args["x_h"].dtype, tangential=omega_s is not None)
    mu = m.friction if friction else None
    if method.mode == "forward":
        out = _observables(method, args, z0, mu)
    else:
        keys = sorted(args)
        vec = jnp.concatenate([jnp.stack([args[k] for k in keys]), z0])

        def unflat(v):
            return ({k: v[i] for i, k in enumerate(keys)}, v[len(keys) :])

        out = reverse_via_forward(lambda v: _observables(method, *unflat(v), mu))(vec)
    restitution, T_end, T1, X_m, Yd_end = out[0], out[1], out[2], out[3], out[4]
    status = jax.lax.stop_gradient(out[5]).astype(jnp.int32)
    t_h, x_h, V = args["t_h"], args["x_h"], s.v_normal
    out = dict(
        restitution=restitution,
        contact_time=t_h * T_end,
        compression_time=t_h * T1,
        max_compression=x_h * X_m,
        v_normal_exit=V * restitution,
        status=status,
        friction_required=_forces.uncapped(out[6]),
        sliding=jax.lax.stop_gradient(out[7]) > 0.5,
    )
    if omega_s is not None:
        ys_dot_end = V * Yd_end
        out["v_tangential_exit"] = total_tangential_velocity(
            ys_dot_end, s.v_contact, s.radius, s.spin
        )
        out["spin_exit"] = rolling_velocity(ys_dot_end, s.v_contact, s.radius, s.spin) / s.radius
    return out


def numerical_rebound(
    method: Numerical, material: Material, scene: Scene, tangential: bool = True
) -> Rebound:
    """Rebound from the numerical integration; closed-form constants fill the other fields.
    ``tangential=False`` integrates Eq. (25) alone (3 states) and fills the tangential fields with
    0."""
    friction = not _domain.concretely_inf(material.friction)

    def one(mm, ss, wx, ws):
        return _single(method, mm, ss, wx, ws, friction=friction and ws is not None)

    return per_impact_rebound(one, material, scene, tangential)


def numerical_trajectory(method: Numerical, material: Material, scene: Scene, t) -> Trajectory:
    """x, y_s and derived displacements at times t [s] (one scene, 1-D or scalar t), numerically."""
    m, s, status = _checked_inputs(material, scene)
    normal, tang, status = _solutions(m, s, status, True)
    if status.shape != ():
        raise ValueError(
            "numerical trajectory takes one scene (scalar fields); vmap it for batches"
        )
    args = _args(m, s, normal.omega_x, tang.omega_s)
    t = jnp.atleast_1d(jnp.asarray(t, dtype=normal.x_m.dtype))
    dtype = t.dtype
    y0 = jnp.stack(
        [jnp.zeros((), dtype), jnp.ones((), dtype), jnp.zeros((), dtype), s.v_contact / s.v_normal]
    )
    T = t / args["t_h"]
    sol = _solve(method, _rhs, args, y0, 0.0, jnp.maximum(T[-1], 1e-12), ts=T)
    X, Xd, Y, Yd = sol.ys.T
    x, xd, ys, ysd = args["x_h"] * X, s.v_normal * Xd, args["x_h"] * Y, s.v_normal * Yd
    y = total_tangential_displacement(t, ys, s.v_contact, s.radius, s.spin)
    yphi = rolling_displacement(t, ys, s.v_contact, s.radius, s.spin)
    st = jnp.broadcast_to(status, t.shape)
    return Trajectory(
        t=t,
        x=x,
        x_dot=xd,
        y=y,
        y_dot=total_tangential_velocity(ysd, s.v_contact, s.radius, s.spin),
        y_s=ys,
        y_s_dot=ysd,
        y_phi=yphi,
        y_phi_dot=rolling_velocity(ysd, s.v_contact, s.radius, s.spin),
        valid=st == 0,
        status=st,
    )
