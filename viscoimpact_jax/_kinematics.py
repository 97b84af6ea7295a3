"""Rolling/shear kinematics of the sphere: Eqs. (1)-(21) with docs/model.md A1-A5.

y = y_s + y_phi (6); the rolling part follows from J = (2/5) m R^2 (5), (7).
"""

from __future__ import annotations


def total_tangential_displacement(t, y_s, v_tangential, radius, spin):
    """Eq. (18): y = (5/7) V0y t + (2/7) y_s + R omega_zi t [m]; t [s], y_s [m], V0y [m/s], R [m],
    omega_zi [rad/s]."""
    return (5.0 / 7.0) * v_tangential * t + (2.0 / 7.0) * y_s + radius * spin * t


def rolling_displacement(t, y_s, v_tangential, radius, spin):
    """Eq. (20): y_phi = (5/7) V0y t - (5/7) y_s + R omega_zi t [m]."""
    return (5.0 / 7.0) * v_tangential * t - (5.0 / 7.0) * y_s + radius * spin * t


def total_tangential_velocity(y_s_dot, v_tangential, radius, spin):
    """Eq. (14): y' = (5/7) V0y + (2/7) y_s' + R omega_zi [m/s]."""
    return (5.0 / 7.0) * v_tangential + (2.0 / 7.0) * y_s_dot + radius * spin


def rolling_velocity(y_s_dot, v_tangential, radius, spin):
    """Eq. (16): y_phi' = (5/7) V0y - (5/7) y_s' + R omega_zi [m/s]; the spin is y_phi' / R
    (docs/model.md A2)."""
    return (5.0 / 7.0) * v_tangential - (5.0 / 7.0) * y_s_dot + radius * spin
