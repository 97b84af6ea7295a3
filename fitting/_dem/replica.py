"""A JAX replica of a DEM engine's Hertz-Mindlin contact, for one bounce: the equations and the time
integration of LAMMPS (version 22 Jul 2025, the registry's ``lammps`` 2025.7.22) as
``pair_style granular`` / ``fix wall/gran granular`` evaluate them with

    hertz/material E e nu damping coeff_restitution tangential mindlin NULL x_gamma mu

(src/GRANULAR: gran_sub_mod_normal.cpp, gran_sub_mod_damping.cpp and its kernel,
gran_sub_mod_tangential.cpp, granular_model.cpp; fix_nve_sphere.cpp for the integrator).

In the contact's frame (normal n from the wall, or the other sphere, to the centre; t along the
surface), with overlap delta, contact radius a = sqrt(R* delta) and the effective radius R* and
mass m* of the contact:

- normal: F_n = k a delta + eta (d delta / dt), k = (4/3) E*, E* = E / (2 (1 - nu^2)) (the mixing
  of two equal materials, and of a wall), eta = damp sqrt(m* k a), damp = -sqrt(3/2) 2 sqrt(5/6)
  ln e / sqrt(pi^2 + ln^2 e): the ``coeff_restitution`` damping, whose restitution is e at every
  speed;
- tangential: the contact point's sliding velocity u = v_t - R omega (the lab's convention) adds
  to the spring history xi (xi += u dt), F_t = -k_t a xi - x_gamma eta u with k_t = 8 G*, G* = E /
  (4 (2 - nu) (1 + nu)) (or k_t as given); where |F_t| > mu |F_n| it is rescaled to mu |F_n| and
  xi set to the elastic part of the rescaled force;
- rigid bodies: m* dv_t/dt = F_t, I domega/dt = -R F_t (I = (2/5) m R^2 each sphere), integrated by
  velocity Verlet as ``fix nve/sphere`` does, the forces evaluated at the half-step velocities.

LIGGGHTS 3.8's ``model hertz tangential history`` is the same law with x_gamma = sqrt(2 (1 - nu) /
(2 - nu)) (its tangential damping uses the tangential stiffness S_t = 8 G* a in place of the normal
one), the Coulomb limit on the spring force alone, and the contact point at R - delta / 2 from the
centre (its wall/gran's cri); ``liggghts=True`` selects it.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from viscoimpact_jax._observables import beta as contact_restitution

ROOT_THREE_HALVES_TWO_ROOT_FIVE_SIXTHS = math.sqrt(1.5) * 2.0 * math.sqrt(5.0 / 6.0)


class EngineParameters(NamedTuple):
    """A Hertz-Mindlin law's coefficients: youngs_modulus E [Pa], poisson nu [-], restitution e
    [-], tangential_damping x_gamma [-] (LAMMPS's mindlin damping prefactor), friction mu [-], and
    tangential_stiffness k_t [Pa] (LAMMPS's mindlin k_t; NaN: NULL, 8 G* from E and nu)."""

    youngs_modulus: jax.Array | float
    poisson: jax.Array | float
    restitution: jax.Array | float
    tangential_damping: jax.Array | float
    friction: jax.Array | float
    tangential_stiffness: jax.Array | float = float("nan")


class Bounce(NamedTuple):
    """One bounce's observables: restitution e_n [-], contact_time [s], v_tangential_exit (the
    centre's) [m/s], spin_exit [rad/s], beta [-] (the contact point's tangential restitution)."""

    restitution: jax.Array
    contact_time: jax.Array
    v_tangential_exit: jax.Array
    spin_exit: jax.Array
    beta: jax.Array


def damping_factor(e):
    """``coeff_restitution``'s damp [-] for restitution e (gran_sub_mod_damping.cpp, Hertz)."""
    log_e = jnp.log(e)
    return -ROOT_THREE_HALVES_TWO_ROOT_FIVE_SIXTHS * log_e / jnp.sqrt(jnp.pi**2 + log_e**2)


def stiffnesses(p: EngineParameters):
    """k = (4/3) E* and k_t = 8 G* [Pa] of two equal materials, or of a material on a wall
    (mix_stiffnessE(_wall), mix_stiffnessG(_wall)); k_t as given where it is not NaN."""
    E, nu = p.youngs_modulus, p.poisson
    k_t = 8.0 * E / (4.0 * (2.0 - nu) * (1.0 + nu))
    k_t = jnp.where(jnp.isnan(p.tangential_stiffness), k_t, p.tangential_stiffness)
    return (4.0 / 3.0) * E / (2.0 * (1.0 - nu**2)), k_t


def contact_forces(p: EngineParameters, delta, d_delta, u, xi, R_eff, m_eff, dt, liggghts=False):
    """(F_n, F_t, xi') at overlap delta [m] (> 0), its rate [m/s], sliding velocity u [m/s] and
    spring history xi [m] (before this step's increment), per the module docstring."""
    k, k_t = stiffnesses(p)
    a = jnp.sqrt(R_eff * delta)
    eta = damping_factor(p.restitution) * jnp.sqrt(m_eff * k * a)
    F_n = k * a * delta + eta * d_delta
    x_gamma = jnp.sqrt(2.0 * (1.0 - p.poisson) / (2.0 - p.poisson)) if liggghts else None
    x_gamma = p.tangential_damping if x_gamma is None else x_gamma
    xi = xi + u * dt
    f_damp = -x_gamma * eta * u
    f_spring = -k_t * a * xi
    limit = p.friction * jnp.abs(F_n)
    trial = f_spring if liggghts else f_spring + f_damp
    sliding = jnp.abs(trial) > limit
    capped = jnp.sign(trial) * limit
    if liggghts:
        F_t = jnp.where(sliding, capped, f_spring + f_damp)
        xi = jnp.where(sliding, -capped / (k_t * a), xi)
    else:
        F_t = jnp.where(sliding, capped, trial)
        xi = jnp.where(sliding, -(capped - f_damp) / (k_t * a), xi)
    return F_n, F_t, xi


def bounce(
    p: EngineParameters,
    radius,
    mass,
    v_normal,
    v_tangential,
    spin,
    dt,
    max_steps,
    pair=False,
    liggghts=False,
) -> Bounce:
    """One bounce of a sphere (radius [m], mass [kg]) that touches at t = 0 arriving at v_normal
    [m/s] (> 0, towards the contact), v_tangential [m/s] and spin [rad/s] (the lab's convention), on
    a wall, or with ``pair`` on an equal sphere with the opposite velocity and the same spin (the
    centre of mass frame; R* = R / 2, m* = m / 2, the overlap and the sliding grow at twice one
    sphere's rates, and the torque arm is R - delta / 2 as in granular_model.cpp). Velocity Verlet
    with step dt [s] until the overlap ends (at most max_steps steps: a bounce that has not ended
    has contact_time inf). Follows the inputs' dtype."""
    R_eff, m_eff, twice = (radius / 2.0, mass / 2.0, 2.0) if pair else (radius, mass, 1.0)
    inertia = 0.4 * mass * radius**2
    half = 0.5 * dt

    def forces(delta, vn, vt, w, xi):
        # LIGGGHTS measures the contact point at R - delta / 2, in the sliding velocity and the
        # torque; LAMMPS at R in the sliding velocity, and in a pair's torque at R - delta / 2
        arm = radius - 0.5 * delta if (pair or liggghts) else radius
        u = twice * (vt - (arm if liggghts else radius) * w)
        F_n, F_t, xi = contact_forces(p, delta, twice * vn, u, xi, R_eff, m_eff, dt, liggghts)
        on = delta > 0
        return jnp.where(on, F_n, 0.0), jnp.where(on, F_t, 0.0), jnp.where(on, xi, 0.0), arm

    def kick(vn, vt, w, F_n, F_t, arm):
        return vn - half * F_n / mass, vt + half * F_t / mass, w - half * arm * F_t / inertia

    def step(c):
        n, delta, vn, vt, w, xi, F_n, F_t, arm = c
        vn, vt, w = kick(vn, vt, w, F_n, F_t, arm)
        delta = delta + dt * twice * vn
        F_n, F_t, xi, arm = forces(delta, vn, vt, w, xi)
        vn, vt, w = kick(vn, vt, w, F_n, F_t, arm)
        return n + 1, delta, vn, vt, w, xi, F_n, F_t, arm

    zero = jnp.zeros_like(v_normal * radius * mass)
    init = (0, zero, v_normal + zero, v_tangential + zero, spin + zero, zero, zero, zero, zero)
    n, delta, vn, vt, w, *_ = jax.lax.while_loop(
        lambda c: ((c[0] == 0) | (c[1] > 0)) & (c[0] < max_steps), step, init
    )
    # the overlap crossed zero within the last step: interpolate the end
    rate = twice * vn
    t_end = n * dt - jnp.clip(-delta / jnp.where(rate < 0, -rate, 1.0), 0.0, dt)
    return Bounce(
        restitution=-vn / v_normal,
        contact_time=jnp.where(delta <= 0, t_end, jnp.inf),
        v_tangential_exit=vt,
        spin_exit=w,
        beta=contact_restitution(vt, w, radius, v_tangential - radius * spin),
    )
