"""Contact forces on the Sundman state of the numerical method, for the Coulomb limit
(docs/model.md, "Sliding").

State z = (S, X', T, Y, Y'[, D]) in Hertz units (``_method.nonlinear``): S = (x / x_h)^(1/2), X' =
x' / V0x, T = t / t_h, Y = y_s / x_h, Y' = y_s' / V0x and, with friction, D = delta / x_h, the
direct-shear deformation of the half-space (equal to y_s while the contact sticks). Forces are in
units of m V0x / t_h and divided by S: both vanish like x^(1/2) where the contact starts, and their
quotient, the ratio the Coulomb law limits, stays finite there.

Normal force, Eq. (24) with its damping term (the force whose reaction decelerates the sphere, Eq.
1):

    F_n = (4/3) k_p E' R^(1/2) x^(3/2) + 4 k_p (E''/omega_x) R^(1/2) x' x^(1/2),   F_n / S = (5/4)
    (beta X' + S^2).

It is negative in the last part of an "overlap" contact (x > 0, x' < 0, damping larger than
elasticity): the half-space then pulls on the sphere, and the Coulomb limit mu max(F_n, 0) is zero
there.

Tangential force, Eq. (51) with the direct shear y_s replaced by the deformation delta and the
rolling displacement y_phi = (5/7 V0y + R omega_zi) t - (5/7) y_s of Eq. (20), exact rigid-body
kinematics for any force at the contact point:

    F_t = G' P_x delta + (G''/omega_s) P_x delta' + (x/R) P_x (G' y_phi + (G''/omega_s) y_phi'),

which is Eq. (52) when delta = y_s; the sphere obeys m y_s'' = -(7/2) F_t (Eqs. 2, 8) in stick and
slip.
"""

from __future__ import annotations

import jax.numpy as jnp

# friction_required is taken until F_n falls to this fraction of F_n(tau_1) (docs/model.md)
CHECK_END_FORCE = 0.25
RATIO_CAP = 1e12  # |F_t| / F_n above this is reported as inf (the limit where F_n vanishes first)


def contact_width(z, p):
    """P_x / S [m^(1/2) m^(1/2) = m]: P_x = k_h x + 2 k_p R^(1/2) x^(1/2) of Eq. (45), divided by
    S."""
    return p["k_h"] * p["x_h"] * z[0] + 2.0 * p["k_p"] * p["sqrtR"] * p["sqrt_xh"]


def normal_force(z, p):
    """F_n / S in units of m V0x / t_h: (5/4) (beta X' + S^2), Eq. (24) scaled."""
    return 1.25 * (p["beta"] * z[1] + z[0] * z[0])


def _rolling_force(z, p, P):
    """(x/R) P_x (G' y_phi + (G''/omega_s) y_phi') / S [N], the rolling-shear part of Eq. (51)."""
    x, t = p["x_h"] * z[0] * z[0], p["t_h"] * z[2]
    ys, ysd = p["x_h"] * z[3], p["V"] * z[4]
    y_phi = p["u_vel"] * t - (5.0 / 7.0) * ys
    y_phi_dot = p["u_vel"] - (5.0 / 7.0) * ysd
    return P * (x / p["R"]) * (p["G1"] * y_phi + p["c3"] * y_phi_dot)


def _to_scaled(force, p):
    return force * p["t_h"] / (p["mass"] * p["V"])


def tangential_force(z, p, deformation=None, deformation_rate=None):
    """F_t / S in units of m V0x / t_h, Eq. (51) as in the module docstring. Without ``deformation``
    it is the no-slip force of Eq. (52) (delta = y_s); ``deformation_rate`` defaults to y_s'
    (stick)."""
    P = contact_width(z, p)
    delta = p["x_h"] * (z[3] if deformation is None else deformation)
    rate = p["V"] * (z[4] if deformation_rate is None else deformation_rate)
    force = p["G1"] * P * delta + p["c3"] * P * rate + _rolling_force(z, p, P)
    return _to_scaled(force, p)


def slip_deformation_rate(z, p, direction, limit):
    """D' = delta' / V0x while the contact slides in ``direction`` (+1 or -1): the deformation rate
    at which F_t of Eq. (51) equals direction * limit, limit = mu max(F_n, 0) / S in units of m V0x
    / t_h (a Kelvin-Voigt element in series with a Coulomb slider). Needs G'' > 0: with G'' = 0 the
    deformation would follow the limit instantaneously."""
    P = contact_width(z, p)
    limit = direction * limit * p["mass"] * p["V"] / p["t_h"]
    elastic = p["G1"] * P * p["x_h"] * z[5] + _rolling_force(z, p, P)
    return (limit - elastic) / (p["c3"] * P * p["V"])


def force_ratio(z, p):
    """F_t / F_n of the no-slip solution, signed [-], capped at +-RATIO_CAP where F_n / S -> 0."""
    Fn, Ft = normal_force(z, p), tangential_force(z, p)
    big = jnp.abs(Ft) >= RATIO_CAP * jnp.abs(Fn)
    ratio = Ft / jnp.where(big, 1.0, Fn)
    return jnp.where(big, jnp.where(Ft >= 0, RATIO_CAP, -RATIO_CAP) * (Ft != 0), ratio)


def uncapped(ratio):
    """A capped ratio back to +inf where it reached the cap."""
    return jnp.where(ratio >= RATIO_CAP, jnp.inf, ratio)
