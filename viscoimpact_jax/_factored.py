"""The closed form for one material and many scenes, with the scene-only factors computed once.

A fit evaluates the closed form (Eqs. 31-74) for the same scenes at hundreds of materials. Eq. (41)
factors into a material part and a scene part, and so does everything downstream of it:

    x_m = a s_1,    a = (k_x / (k_p E'))^(2/5),    s_1 = (15 m V0x^2 / (16 R^(1/2)))^(2/5)
    (41) omega_x = b_x s_2,    b_x = c_x k_x^(1/2) / a,    s_2 = V0x / s_1             (31 with 41,
    78) tau_x = (pi / s_2) / b_x (docs/model.md A20)

The tangential motion depends on the scene through x_m / R = a s_1 / R, through the frequency ratio
r = omega_s / omega_x, with r^2 = c_s^2 3.5 G' q_xm / (m omega_x^2) (Eqs. 57, 82, docs/model.md
A14), and

    q_xm / (m s_2^2) = (k_h a j + 2 k_p a^(1/2) h) (1 - 5 x_m / (7 R)),   j = s_1 / (m s_2^2),
    h = (R s_1)^(1/2) / (m s_2^2)                                                     (46, 52, 57)

and through the forcing speed v_t = 5/7 V0y + R omega_zi (after Eq. 62). In units of omega_x, Eqs.
(62), (66), (67) and (70) (docs/model.md A13, A16) become, with g = delta_s / omega_s = tan_G / (2
c_s^2) (60), d = (r / c_s)^2 - 1 and D = d^2 + 4 g^2 r^2:

    f = F_s / (m omega_x D) = v_t (x_m / R) / (1 - 5 x_m / (7 R)) (r / c_s)^2 (phi_1 + tan_G / r) /
    (c_x D) A omega_x = 2 g r f,   B omega_x = -d f,   C omega_s = V0y - 2 g^2 r^2 f + d f
    y_s'(tau_x) = e^(-pi g r) [C omega_s (cos pi r - g sin pi r) + 2 g r^2 f (sin pi r + g cos pi
    r)] + d f

where phi_1 = omega_x tau_1 = pi/2 - atan(delta_x / omega_x) (36) and sin(omega_x tau_1) = c_x. The
material-only quantities are scalars; per scene there remain a few products, one square root, one
``sincospi`` and one exponential. The results equal ``ClosedForm`` to rounding
(tests/test_factored.py).

No domain checks: the material must lie in the domain (Eqs. 79, 83; E', G', k_p > 0), and the scenes
must have R, m, V0x > 0, as the fit's data validation and bounded parameterization guarantee. The
returned ``valid`` flags the two conditions that ``ClosedForm`` detects after the inputs:
deformation too large (q_xm <= 0, Eq. 57; the tangential outputs are then finite fillers) and exact
resonance without damping.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ._kinematics import rolling_velocity, total_tangential_velocity
from ._normal import frequency_ratio, restitution_coefficient
from ._numerics import arctan, sincospi
from ._result import TANGENTIAL_FIELDS, Status
from ._tangential import rolling_factor

NORMAL_OUTPUTS = ("restitution", "contact_time")
OUTPUTS = NORMAL_OUTPUTS + ("v_tangential_exit", "spin_exit")
AUXILIARY = ("deformation_ratio",)  # x_m / R (Eq. 41): the fit's deformation limit


class SceneFactors(NamedTuple):
    """Scene-only factors of the closed form (see the module docstring), one entry per scene.

    With a = (k_x / (k_p E'))^(2/5) [Pa^(-2/5)] and x_m = a s_1: s1_over_R = s_1 / R [Pa^(2/5)]; j =
    s_1 / (m s_2^2) [m Pa^(6/5) s^2/kg]; h = (R s_1)^(1/2) / (m s_2^2) [m Pa s^2/kg]; time_scale =
    pi / s_2 [Pa^(2/5) s], so that tau_x = time_scale / b_x; v_forcing = 5/7 V0y + R omega_zi [m/s];
    v_tangential = V0y [m/s]; spin omega_zi [rad/s]; radius R [m].
    """

    s1_over_R: jnp.ndarray
    j: jnp.ndarray
    h: jnp.ndarray
    time_scale: jnp.ndarray
    v_forcing: jnp.ndarray
    v_tangential: jnp.ndarray
    spin: jnp.ndarray
    radius: jnp.ndarray


def scene_factors(radius, mass, v_normal, v_tangential=0.0, spin=0.0, xp=jnp) -> SceneFactors:
    """The scene part of Eqs. (41), (31), (57), (62): computed once per data set.

    Args: radius R [m], mass m [kg], v_normal V0x [m/s] (all > 0), v_tangential V0y [m/s], spin
        omega_zi
    [rad/s]; arrays that broadcast together. Follows the inputs' dtype. xp: the array module; numpy
    computes the factors on the host, without compiling a program
    (``fitting._problem.loss.pack_data``).
    """
    radius, mass, v_normal, v_tangential, spin = xp.broadcast_arrays(
        *(xp.asarray(v) for v in (radius, mass, v_normal, v_tangential, spin))
    )
    s1 = xp.exp(0.4 * xp.log(15.0 * mass * v_normal**2 / (16.0 * xp.sqrt(radius))))  # Eq. (41)
    s2 = v_normal / s1
    m_s2sq = mass * s2**2
    return SceneFactors(
        s1_over_R=s1 / radius,
        j=s1 / m_s2sq,
        h=xp.sqrt(radius * s1) / m_s2sq,
        time_scale=xp.pi / s2,
        v_forcing=(5.0 / 7.0) * v_tangential + radius * spin,
        v_tangential=v_tangential,
        spin=spin,
        radius=radius,
    )


def factored_observables(
    E_storage,
    E_loss,
    G_storage,
    G_loss,
    k_p,
    k_h,
    factors: SceneFactors,
    outputs=OUTPUTS,
    return_status=False,
):
    """The closed form's ``outputs`` (a subset of restitution [-], contact_time [s],
    deformation_ratio x_m / R [-], v_tangential_exit [m/s], spin_exit [rad/s]) for one material and
    the scenes of ``factors``; Eqs. (36), (39), (41), (57)-(74).

    Args: E_storage E', E_loss E'', G_storage G', G_loss G'' [Pa], k_p, k_h [-] (scalars, or arrays
        that
    broadcast with the factors). Returns (dict output -> array, valid); only the outputs asked for
    are computed. ``return_status=True`` returns the ``Status`` codes (int32) in place of valid.
    """
    unknown = set(outputs) - set(OUTPUTS + AUXILIARY)
    if unknown:
        raise ValueError(
            f"unknown outputs {sorted(unknown)}; choose from {', '.join(OUTPUTS + AUXILIARY)}"
        )
    f = factors
    shape = f.time_scale.shape
    tan_E = E_loss / E_storage
    k_x = restitution_coefficient(tan_E)  # Eq. (39)
    c_x = frequency_ratio(tan_E, 3.0)  # omega_x / omega_0x, Eq. (78)
    a = jnp.exp(0.4 * jnp.log(k_x / (k_p * E_storage)))  # x_m = a s_1, Eq. (41)
    b_x = c_x * jnp.sqrt(k_x) / a  # omega_x = b_x s_2
    out = {}
    if "restitution" in outputs:
        out["restitution"] = jnp.broadcast_to(k_x, shape)
    if "contact_time" in outputs:
        out["contact_time"] = f.time_scale / b_x  # tau_x = pi / omega_x, docs/model.md A20
    if "deformation_ratio" in outputs:
        out["deformation_ratio"] = a * f.s1_over_R  # x_m / R, Eq. (41)
    if not any(o in TANGENTIAL_FIELDS for o in outputs):
        return out, (jnp.zeros(shape, jnp.int32) if return_status else jnp.ones(shape, dtype=bool))
    phi_1 = 0.5 * jnp.pi - arctan(1.5 * tan_E / c_x**2)  # omega_x tau_1, Eq. (36)
    tan_G = G_loss / G_storage
    c_s = frequency_ratio(tan_G, 1.0)  # omega_s / omega_0s, Eq. (82)
    g = 0.5 * tan_G / c_s**2  # delta_s / omega_s, Eq. (60)
    depth = a * f.s1_over_R  # x_m / R
    too_deep = rolling_factor(depth, 1.0) <= 0.0  # q_xm <= 0, Eq. (57): finite fillers, flagged
    depth = jnp.where(too_deep, 0.1, depth)
    roll = rolling_factor(depth, 1.0)  # q_x / P_x, Eq. (52), with x / R = depth
    q = (k_h * a * f.j + 2.0 * k_p * jnp.sqrt(a) * f.h) * roll  # q_xm / (m s_2^2), Eqs. (46), (57)
    # (omega_s / omega_x)^2, Eqs. (57), (82), docs/model.md A14
    r2 = (3.5 * G_storage * c_s**2 / b_x**2) * q
    r = jnp.sqrt(r2)
    rs2 = r2 / c_s**2  # (omega_0s / omega_x)^2
    detuning = rs2 - 1.0
    den = detuning**2 + 4.0 * g**2 * r2  # Eqs. (66), (67) / omega_x^4
    resonant = den <= jnp.finfo(den.dtype).eps ** 2
    den = jnp.where(resonant, jnp.ones_like(den), den)
    # Eq. (62), docs/model.md A13
    force = f.v_forcing * depth / roll * rs2 * (phi_1 + tan_G / r) / (c_x * den)
    s, c = sincospi(r)  # omega_s tau_x = pi r
    C_ws = f.v_tangential - 2.0 * g**2 * r2 * force + detuning * force  # after Eq. (68)
    y_s_dot = (
        jnp.exp(-jnp.pi * g * r) * (C_ws * (c - g * s) + 2.0 * g * r2 * force * (s + g * c))
        + detuning * force
    )
    if "v_tangential_exit" in outputs:
        # Eq. (72)
        out["v_tangential_exit"] = total_tangential_velocity(
            y_s_dot, f.v_tangential, f.radius, f.spin
        )
    if "spin_exit" in outputs:
        # Eq. (74)
        out["spin_exit"] = rolling_velocity(y_s_dot, f.v_tangential, f.radius, f.spin) / f.radius
    if return_status:
        status = jnp.where(
            too_deep,
            int(Status.DEFORMATION_TOO_LARGE),
            jnp.where(resonant, int(Status.RESONANCE), int(Status.SUCCESSFUL)),
        )
        return out, status.astype(jnp.int32)
    return out, ~too_deep & ~resonant
