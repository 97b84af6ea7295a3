"""Stick-slip motion with a Coulomb limit: the numerical method for a finite ``Material.friction``.

The contact is a Kelvin-Voigt shear element (Eq. 51 on the deformation delta, ``_forces``) in series
with a Coulomb slider of strength mu max(F_n, 0), F_n of Eq. (24):

- stick: delta' = y_s', so delta - y_s is constant and the force is Eq. (52) shifted by the slip so
  far; it holds while |F_t| <= mu max(F_n, 0);
- slip: F_t = s mu max(F_n, 0), s = +-1 the direction of the slip velocity v_r = y_s' - delta' of
  the contact point relative to the deformed surface; delta follows from F_t(delta, delta') = s mu
  max(F_n, 0) (``_forces.slip_deformation_rate``), i.e. the shear state is held where its force
  equals the limit; the contact sticks again when v_r reverses.

The sphere obeys m y_s'' = -(7/2) F_t in both (Eqs. 2, 8), so Eqs. (14), (16) still give its exit
velocity and spin. The state (S, X', T, Y, Y', D) is integrated in the Sundman time of ``nonlinear``
phase by phase: each phase ends at the first of the events maximum compression (X' = 0), end of the
checked part (``nonlinear``), end of contact, F_n = 0 (an "overlap" contact, after which the limit
is 0), and stick -> slip (mu max(F_n, 0) - |F_t| = 0) or slip -> stick (s v_r = 0). Each event is
located by Newton iteration inside its step and carries its implicit derivative, as the contact end
of ``nonlinear`` does. Events are detected at step ends: a slip interval shorter than one step is
missed (steps are ~1/30 of the contact at rtol 1e-6).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import _forces
from .._result import Status
from . import rk as _rk
from .nonlinear import THETA_WINDOW, _end_functions

STICK, SLIP = 0, 1
MAX_PHASES = 24  # events per impact: 4 of the normal motion plus up to 20 stick/slip switches
_COMPRESSION, _CHECK_END, _CONTACT_END, _SWITCH, _PULL = 0, 1, 2, 3, 4


def friction_args(args, friction):
    """The scaled constants of ``nonlinear._args`` with the Coulomb coefficient: mu (1 where it is
    inf, never read there) and no_slip = (mu == inf)."""
    no_slip = jnp.isinf(friction)
    return args | {"mu": jnp.where(no_slip, 1.0, friction), "no_slip": no_slip}


def rhs(theta, z, p):
    """d z / d theta for z = (S, X', T, Y, Y', D) in stick (p["slip"] False) or slip in direction
    p["sgn"]."""
    S, Xd = z[0], z[1]
    Xdd = -1.25 * S * (p["beta"] * Xd + S * S)  # scaled Eq. (25)
    slip = p["slip"]
    Ydd_stick = -3.5 * S * _forces.tangential_force(z, p, deformation=z[5])
    Ydd_slip = -3.5 * p["sgn"] * _limit(z, p) * S
    Dd = jnp.where(slip, _safe_slip_rate(z, p), z[4])
    two_s = 2.0 * S
    return jnp.stack(
        [
            Xd,
            two_s * Xdd,
            two_s,
            two_s * z[4],
            two_s * jnp.where(slip, Ydd_slip, Ydd_stick),
            two_s * Dd,
        ]
    )


def _limit(z, p):
    """mu max(F_n, 0) / S in units of m V0x / t_h. The sign of F_n is the phase's (p["pulling"]:
    past the event F_n = 0 of an "overlap" contact), not tested at each stage: a max() inside the
    Runge-Kutta step would put a kink into it, which costs accuracy and first-order derivatives."""
    return jnp.where(p["pulling"], 0.0, p["mu"] * _forces.normal_force(z, p))


def _safe_slip_rate(z, p):
    """``_forces.slip_deformation_rate`` with G'' = 0 kept finite (such entries are flagged, not
    integrated)."""
    q = p | {"c3": jnp.where(p["c3"] > 0, p["c3"], 1.0)}
    return _forces.slip_deformation_rate(z, q, p["sgn"], _limit(z, p))


def _switch_margin(z, p):
    """Positive while the current mode holds: mu max(F_n, 0) - |F_t| in stick, s v_r / V0x in
    slip."""
    stick = jnp.where(
        p["no_slip"], 1.0, _limit(z, p) - jnp.abs(_forces.tangential_force(z, p, deformation=z[5]))
    )
    slip = p["sgn"] * (z[4] - _safe_slip_rate(z, p))
    return jnp.where(p["slip"], slip, stick)


def along_flow(g, z, p):
    """d g(z) / d theta along the stick-slip flow."""
    return jax.jvp(g, (z,), (rhs(0.0, z, p),))[1]


def _shift(g, z, p):
    """``nonlinear.implicit_shift`` for the stick-slip flow."""
    sg = jax.lax.stop_gradient
    val, slope = g(z), sg(along_flow(g, z, p))
    return z + sg(rhs(0.0, z, p)) * (-(val - sg(val)) / jnp.where(slope != 0, slope, 1.0))


def _events(method, p, c):
    """(stop, locate, correct) functions of the four events and whether each is armed, for phase
    carry c."""

    end_stop, end_g, _ = _end_functions(method, p)
    force_end = (lambda z: p["beta"] * z[1] + z[0] ** 2) if method.contact_end == "force" else end_g

    def check_end(z):
        return _forces.normal_force(z, p) * z[0] - c["level"]

    def margin(z):
        return _switch_margin(z, p)

    compression = lambda z: z[1]  # noqa: E731
    pull = lambda z: _forces.normal_force(z, p)  # noqa: E731
    return (
        (compression, compression, compression, ~c["compressed"]),
        (check_end, check_end, check_end, c["compressed"] & ~c["checked"]),
        (end_stop, end_g, force_end, jnp.asarray(True)),
        (
            margin,
            margin,
            margin,
            ~p["no_slip"] & ~c["pulling"],
        ),  # no friction, so no sticking, once F_n < 0
        (pull, pull, pull, c["compressed"] & ~c["pulling"] & (method.contact_end == "overlap")),
    )


def _next_event(method, p, c):
    """Integrate the phase of carry c to its first event: (event index, theta, z at the event,
    reason).

    The event is picked by the secant estimate of each crossing inside the last step, located by
    Newton's method (``_rk.locate``), and picked again if another event turns out to cross before
    it: two locations per phase instead of one per event."""

    events = _events(method, p, c)

    def stop(z):
        return jnp.min(jnp.stack([jnp.where(armed, s(z), 1.0) for s, _, _, armed in events]))

    u = method.unroll_stages
    t, z, h, reason, _, _ = _rk.integrate_to_event(
        rhs,
        c["theta"],
        c["z"],
        p,
        stop,
        rtol=method.rtol,
        atol=method.atol,
        t_max=THETA_WINDOW,
        max_steps=method.max_steps,
        h0=0.01,
        unroll=u,
    )
    k1 = rhs(t, z, p)
    z_full = _rk.rk_step(rhs, t, z, h, p, k1, u)[0]
    g0 = jnp.stack([g(z) for _, g, _, _ in events])
    crossed = jnp.stack([armed & (s(z_full) < 0) for s, _, _, armed in events])

    def first(span, z_end):
        """The crossed event with the earliest secant estimate in (0, span], located."""
        g1 = jnp.stack([g(z_end) for _, g, _, _ in events])
        est = jnp.where(crossed, span * g0 / jnp.where(g0 != g1, g0 - g1, 1.0), jnp.inf)
        which = jnp.argmin(est)
        g_sel = _selected([g for _, g, _, _ in events], which)
        return which, _rk.locate(
            rhs, t, z, span, p, g_sel, lambda y: along_flow(g_sel, y, p), unroll=u
        )

    which, eta = first(h, z_full)
    z_e = _rk.rk_step(rhs, t, z, eta, p, k1, u)[0]
    earlier = (
        crossed
        & (jnp.stack([s(z_e) for s, _, _, _ in events]) < 0)
        & (jnp.arange(len(events)) != which)
    )
    crossed = earlier
    which2, eta2 = first(eta, z_e)
    which, eta = jnp.where(jnp.any(earlier), which2, which), jnp.where(jnp.any(earlier), eta2, eta)
    z_e = _rk.rk_step(rhs, t, z, eta, p, k1, u)[0]  # differentiable in z and p
    return (
        which,
        t + eta,
        _shift(_selected([correct for _, _, correct, _ in events], which), z_e, p),
        reason,
    )


def _selected(functions, which):
    """The function of index ``which`` (traced) among ``functions`` (each evaluated: they are
    cheap)."""
    return lambda y: jnp.stack([f(y) for f in functions])[which]


def _initial_carry(p, z0):
    """Phase carry at first contact: slip from the start where mu < |F_t| / F_n at x -> 0 (both
    forces vanish like x^(1/2) there, their quotient does not)."""
    stick = p | {
        "slip": jnp.asarray(False),
        "sgn": jnp.ones_like(z0[0]),
        "pulling": jnp.asarray(False),
    }
    slip0 = _switch_margin(z0, stick) < 0
    F_t = _forces.tangential_force(z0, stick, deformation=z0[5])
    false = jnp.asarray(False)
    return dict(
        theta=jnp.zeros_like(z0[0]),
        z=z0,
        slip=slip0,
        sgn=jnp.where(F_t < 0, -1.0, 1.0).astype(z0.dtype),
        compressed=false,
        checked=false,
        pulling=false,
        done=false,
        slid=slip0,
        phases=jnp.asarray(0),
        status=jnp.asarray(int(Status.SUCCESSFUL)),
        level=jnp.zeros_like(z0[0]),
        T1=jnp.zeros_like(z0[0]),
        X_m=jnp.zeros_like(z0[0]),
    )


def _advance(method, p0, c):
    """One phase: integrate to the first event and update the carry (modes, flags, recorded
    values)."""
    p = p0 | {"slip": c["slip"], "sgn": c["sgn"], "pulling": c["pulling"]}
    which, theta, z, reason = _next_event(method, p, c)
    ok = reason == _rk.EVENT
    at = {i: ok & (which == i) for i in (_COMPRESSION, _CHECK_END, _CONTACT_END, _SWITCH, _PULL)}
    to_slip = at[_SWITCH] & ~c["slip"]
    F_t = _forces.tangential_force(z, p, deformation=z[5])
    status = jnp.where(
        ok,
        c["status"],
        jnp.where(
            reason == _rk.MAX_STEPS, int(Status.MAX_STEPS_REACHED), int(Status.NO_SEPARATION)
        ),
    )
    phases = c["phases"] + 1
    status = jnp.where(
        ~at[_CONTACT_END] & ok & (phases >= MAX_PHASES), int(Status.MAX_STEPS_REACHED), status
    )
    return dict(
        theta=theta,
        z=z,
        slip=(c["slip"] ^ at[_SWITCH]) | (at[_PULL] & ~p0["no_slip"]),
        sgn=jnp.where(to_slip, jnp.where(F_t < 0, -1.0, 1.0).astype(z.dtype), c["sgn"]),
        compressed=c["compressed"] | at[_COMPRESSION],
        checked=c["checked"] | at[_CHECK_END],
        pulling=c["pulling"] | at[_PULL],
        done=at[_CONTACT_END] | ~ok | (phases >= MAX_PHASES),
        slid=c["slid"] | (to_slip & ~c["checked"]),
        phases=phases,
        status=status,
        level=jnp.where(
            at[_COMPRESSION],
            _forces.CHECK_END_FORCE * _forces.normal_force(z, p) * z[0],
            c["level"],
        ),
        T1=jnp.where(at[_COMPRESSION], z[2], c["T1"]),
        X_m=jnp.where(at[_COMPRESSION], z[0] ** 2, c["X_m"]),
    )


def stick_slip_observables(method, args, z0):
    """Hertz-scaled observables of one impact with friction: [restitution, T_end, T_1, X_m, Y'_end,
    status, sliding], z0 = (S, X', T, Y, Y') at first contact (D = Y = 0 is appended)."""
    z0 = jnp.concatenate([z0, jnp.zeros_like(z0[:1])])
    c = jax.lax.while_loop(
        lambda c: ~c["done"], lambda c: _advance(method, args, c), _initial_carry(args, z0)
    )
    z = c["z"]
    return jnp.stack(
        [
            -z[1],
            z[2],
            c["T1"],
            c["X_m"],
            z[4],
            c["status"].astype(z.dtype),
            c["slid"].astype(z.dtype),
        ]
    )
