"""Normal motion: Eqs. (22)-(44) and (75)-(80) of Goloshchapov (2019), closed form.

All functions are elementwise and broadcast; they follow their inputs' dtype.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ._numerics import arctan, safe_sqrt


def restitution_coefficient(tan_E):
    """Eq. (39): k_x = (pi - 3 tan_E) / (pi + 3 tan_E) [-], for tan_E = E''/E' in [0, 1/3) [-]."""
    return (jnp.pi - 3.0 * tan_E) / (jnp.pi + 3.0 * tan_E)


def max_compression(mass, v_normal, k_p, E_storage, radius, k_x):
    """Eq. (37)/(41): x_m = [15 m V0x^2 k_x / (16 k_p E' R^(1/2))]^(2/5) [m].

    Args: mass m [kg], v_normal V0x [m/s], k_p [-], E_storage E' [Pa], radius R [m], k_x [-].
    """
    z = 15.0 * mass * v_normal**2 * k_x / (16.0 * k_p * E_storage * jnp.sqrt(radius))
    # z**0.4 (z > 0 in the domain); exp/log is faster than pow on XLA:CPU
    return jnp.exp(0.4 * jnp.log(z))


def frequency_ratio(tan, factor, xp=jnp):
    """Eqs. (78), (82) as a ratio: omega / omega_0 = sqrt((1 + sqrt(1 - (factor tan)^2)) / 2) [-].

    factor = 3 for the normal motion (78, domain tan_E <= 1/3), 1 for the shear (82, tan_G <= 1).
    ``1 - (f t)^2`` is evaluated as ``(1 - f t)(1 + f t)`` to keep its relative accuracy near the
    bound.
    xp: the array module (numpy evaluates it on the host, without compiling a program).
    """
    ft = factor * tan
    return xp.sqrt(0.5 * (1.0 + safe_sqrt((1.0 - ft) * (1.0 + ft), xp)))


class NormalSolution(NamedTuple):
    """Closed-form constants of the normal motion (SI units)."""

    k_x: jnp.ndarray  # (39) [-]
    x_m: jnp.ndarray  # (41) [m]
    C_x: jnp.ndarray  # (31) [N/m]
    omega_0x: jnp.ndarray  # sqrt(C_x/m) [1/s]
    omega_x: jnp.ndarray  # (78) [1/s]
    B_x: jnp.ndarray  # (32) [N s/m]
    delta_x: jnp.ndarray  # B_x / (2 m) (43) [1/s]
    tau_1: jnp.ndarray  # (36) [s]
    tau_x: jnp.ndarray  # pi / omega_x, docs/model.md A20 [s]


def normal_solution(E_storage, E_loss, k_p, radius, mass, v_normal) -> NormalSolution:
    """Eqs. (31), (32), (36), (39), (41), (43), (78): the equivalent-work damped oscillator (33).

    Args: E_storage E' [Pa], E_loss E'' [Pa], k_p [-], radius R [m], mass m [kg], v_normal V0x
        [m/s].
    Domain: E' > 0, 0 <= E''/E' < 1/3 (Eq. 79), k_p, R, m, V0x > 0.
    """
    tan_E = E_loss / E_storage
    k_x = restitution_coefficient(tan_E)
    x_m = max_compression(mass, v_normal, k_p, E_storage, radius, k_x)
    # Eq. (31) with (41): C_x = 16/15 k_p E' (R x_m)^(1/2) = m V0x^2 k_x / x_m^2, so omega_0x = V0x
    # k_x^(1/2) / x_m.
    omega_0x = v_normal * jnp.sqrt(k_x) / x_m
    C_x = mass * omega_0x**2  # Eq. (31), docs/model.md A8
    c_x = frequency_ratio(tan_E, 3.0)  # omega_x / omega_0x, Eq. (78)
    omega_x = c_x * omega_0x
    # Eqs. (32), (43): delta_x = B_x / (2m) = 3/2 tan_E C_x / (m omega_x), so delta_x / omega_x =
    # 3/2 tan_E / c_x^2.
    rho_x = 1.5 * tan_E / c_x**2
    delta_x = rho_x * omega_x
    B_x = 2.0 * mass * delta_x
    # Eq. (36): tau_1 = atan2(omega_x, delta_x) / omega_x = (pi/2 - atan(delta_x / omega_x)) /
    # omega_x, as omega_x > 0; = pi/(2 omega_x) at E'' = 0. The polynomial arctan vectorizes
    # (XLA:CPU's atan2 does not).
    tau_1 = (0.5 * jnp.pi - arctan(rho_x)) / omega_x
    tau_x = jnp.pi / omega_x  # zero of Eq. (34), docs/model.md A20
    return NormalSolution(k_x, x_m, C_x, omega_0x, omega_x, B_x, delta_x, tau_1, tau_x)


def normal_displacement(t, v_normal, omega_x, delta_x):
    """Eq. (34): x(t) = V0x / omega_x e^(-delta_x t) sin(omega_x t) [m], for t [s] in [0, tau_x]."""
    return v_normal / omega_x * jnp.exp(-delta_x * t) * jnp.sin(omega_x * t)


def normal_velocity(t, v_normal, omega_x, delta_x):
    """Eq. (35): x'(t) = V0x / omega_x e^(-delta_x t) [omega_x cos(omega_x t) - delta_x sin(omega_x
    t)] [m/s]."""
    w_t = omega_x * t
    return (
        v_normal
        / omega_x
        * jnp.exp(-delta_x * t)
        * (omega_x * jnp.cos(w_t) - delta_x * jnp.sin(w_t))
    )
