"""Tangential motion: Eqs. (45)-(74) and (81)-(83) of Goloshchapov (2019), closed form.

All functions are elementwise and broadcast; they follow their inputs' dtype.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ._normal import NormalSolution, frequency_ratio
from ._numerics import safe_sqrt, sincospi


def contact_perimeter_term(x, radius, k_p, k_h):
    """Eq. (46): P_x = k_h x + 2 k_p R^(1/2) x^(1/2) [m], for x [m] >= 0 (NaN-safe at x = 0)."""
    return k_h * x + 2.0 * k_p * jnp.sqrt(radius) * safe_sqrt(x)


def rolling_factor(x, radius):
    """Eq. (52): q_x / P_x = 1 - 5 x / (7 R) [-]."""
    return 1.0 - 5.0 * x / (7.0 * radius)


class TangentialSolution(NamedTuple):
    """Closed-form constants of the tangential motion (SI units)."""

    P_xm: jnp.ndarray  # (57) [m]
    q_xm: jnp.ndarray  # (57) [m]
    C_s: jnp.ndarray  # (57), docs/model.md A14 [N/m]
    omega_0s: jnp.ndarray  # sqrt(C_s/m) [1/s]
    omega_s: jnp.ndarray  # (82) [1/s]
    B_s: jnp.ndarray  # (60) [N s/m]
    delta_s: jnp.ndarray  # B_s/(2m) [1/s]
    u_xm: jnp.ndarray  # (62) [m^2/s]
    F_s: jnp.ndarray  # (62) [N]
    A: jnp.ndarray  # (66) [m]
    B: jnp.ndarray  # (67) [m]
    C: jnp.ndarray  # (69) [m]
    # [(omega_0s^2 - omega_x^2)^2 + 4 delta_s^2 omega_x^2] / omega_x^4 of (66), (67) [-]
    denominator: jnp.ndarray


def tangential_solution(
    normal: NormalSolution, G_storage, G_loss, k_p, k_h, radius, mass, v_tangential, spin
) -> TangentialSolution:
    """Eqs. (57), (60), (62), (66), (67), (69), (82): the forced oscillator (63) of the direct shear
    y_s.

    Args: the normal solution; G_storage G' [Pa], G_loss G'' [Pa], k_p, k_h [-], radius R [m], mass
        m
    [kg], v_tangential V0y [m/s], spin omega_zi [rad/s]. omega_y = omega_s (plain reading).
    Domain: 0 <= G''/G' < 1 (Eq. 83), q_xm > 0.
    """
    x_m, omega_x, tau_1 = normal.x_m, normal.omega_x, normal.tau_1
    tan_G = G_loss / G_storage
    P_xm = contact_perimeter_term(x_m, radius, k_p, k_h)
    q_xm = P_xm * rolling_factor(x_m, radius)
    C_s = 3.5 * G_storage * q_xm  # Eq. (57), docs/model.md A14
    omega_0s = jnp.sqrt(C_s / mass)
    c_s = frequency_ratio(tan_G, 1.0)  # omega_s / omega_0s, Eq. (82)
    omega_s = c_s * omega_0s
    # Eq. (60): delta_s = B_s / (2m) = tan_G C_s / (2 m omega_s), so delta_s / omega_s = tan_G / (2
    # c_s^2).
    delta_s = 0.5 * tan_G / c_s**2 * omega_s
    B_s = 2.0 * mass * delta_s
    u_xm = P_xm * x_m / radius * ((5.0 / 7.0) * v_tangential + radius * spin)  # after Eq. (62)
    # Eq. (62), docs/model.md A13. sin(omega_x tau_1) = omega_x / omega_0x exactly, since
    # tan(omega_x tau_1) =
    # omega_x / delta_x (36) and omega_x^2 + delta_x^2 = omega_0x^2 (75, solved by 78).
    sin_wx_tau1 = omega_x / normal.omega_0x
    F_s = u_xm * 3.5 * G_storage / sin_wx_tau1 * (tau_1 + tan_G / omega_s)
    # (66), (67) in units of omega_x: without the scaling, the tangent of detuning^2 w.r.t. the mass
    # overflows float32 for micro-spheres (omega ~ 1e7 1/s, m ~ 1e-12 kg; found by the property
    # tests).
    detuning = (omega_0s / omega_x) ** 2 - 1.0  # (omega_0s^2 - omega_x^2) / omega_x^2
    damping = delta_s / omega_x
    denominator = detuning**2 + 4.0 * damping**2
    den_safe = jnp.where(denominator > 0, denominator, jnp.ones_like(denominator))
    force_scale = F_s / (mass * omega_x**2 * den_safe)  # [m]
    A = 2.0 * damping * force_scale  # Eq. (66)
    B = -detuning * force_scale  # Eq. (67)
    C = (v_tangential - A * delta_s - B * omega_x) / omega_s  # after Eq. (68)
    return TangentialSolution(
        P_xm, q_xm, C_s, omega_0s, omega_s, B_s, delta_s, u_xm, F_s, A, B, C, denominator
    )


def shear_displacement(t, sol: TangentialSolution, omega_x):
    """Eq. (69): y_s(t) = C e^(-d t) sin(w_s t) + A [cos(w_x t) - e^(-d t) cos(w_s t)] + B sin(w_x
    t) [m]."""
    decay = jnp.exp(-sol.delta_s * t)
    ws_t, wx_t = sol.omega_s * t, omega_x * t
    return (
        sol.C * decay * jnp.sin(ws_t)
        + sol.A * (jnp.cos(wx_t) - decay * jnp.cos(ws_t))
        + sol.B * jnp.sin(wx_t)
    )


def shear_velocity_at_contact_end(sol: TangentialSolution, omega_x):
    """Eq. (70) (docs/model.md A16) at t = tau_x = pi / omega_x, where sin(omega_x t) = 0,
    cos(omega_x t) = -1 [m/s].

    omega_s tau_x = pi omega_s / omega_x, so its sine and cosine come from ``sincospi`` (no rounding
    of pi).
    """
    d, ws = sol.delta_s, sol.omega_s
    decay = jnp.exp(-jnp.pi * d / omega_x)
    s, c = sincospi(ws / omega_x)
    return sol.C * decay * (ws * c - d * s) + sol.A * decay * (ws * s + d * c) - sol.B * omega_x


def shear_velocity(t, sol: TangentialSolution, omega_x):
    """Eq. (70) with docs/model.md A16 (the exact derivative of (69)) [m/s]: y_s' = C e^(-d t)[w_s
    cos(w_s t) - d sin(w_s t)] + A {e^(-d t)[w_s sin(w_s t) + d cos(w_s t)]
    - w_x sin(w_x t)} + B w_x cos(w_x t)."""
    d, ws, decay = sol.delta_s, sol.omega_s, jnp.exp(-sol.delta_s * t)
    ws_t, wx_t = ws * t, omega_x * t
    s, c = jnp.sin(ws_t), jnp.cos(ws_t)
    return (
        sol.C * decay * (ws * c - d * s)
        + sol.A * (decay * (ws * s + d * c) - omega_x * jnp.sin(wx_t))
        + sol.B * omega_x * jnp.cos(wx_t)
    )
