"""Independent scipy integration of Eqs. (25) (docs/model.md A7) and (53) in SI units, one impact at a time.

This is the code a user would write without the library, and the reference for the accuracy tables and
tests: solve_ivp with a terminal event at x = 0 on the way out (or at F_n = 0, Eq. 24, for "force").
omega_x and omega_s (Eqs. 78, 82) are inputs, as in the paper.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp


def integrate(mat, sc, omega_x, omega_s, *, method="DOP853", rtol=1e-12, atol_rel=1e-14, contact_end="overlap"):
    """restitution, contact_time [s], max_compression [m], v_tangential_exit [m/s], spin_exit [rad/s].

    mat, sc: objects with scalar Material / Scene fields (floats or 0-d arrays)."""
    E1, E2, G1, G2, kp, kh = (float(getattr(mat, f)) for f in ("E_storage", "E_loss", "G_storage", "G_loss", "k_p", "k_h"))
    R, m, V, Vy, w = (float(getattr(sc, f)) for f in ("radius", "mass", "v_normal", "v_tangential", "spin"))
    sR = math.sqrt(R)
    c_damp, c_el = 4 * kp * E2 / omega_x * sR, 4 / 3 * kp * E1 * sR

    def rhs(t, y):
        x, xd, ys, ysd = y
        xp = max(x, 0.0)
        xh = math.sqrt(xp)
        xdd = -(c_damp * xd * xh + c_el * xh * xp) / m
        P = kh * xp + 2 * kp * sR * xh
        q = P * (1 - 5 * x / (7 * R))
        u = P * x / R * (5 / 7 * Vy + R * w)
        ysdd = -(3.5 * G2 / omega_s * q * ysd + 3.5 * G1 * q * ys + u * 3.5 * (G1 * t + G2 / omega_s)) / m
        return [xd, xdd, ysd, ysdd]

    if contact_end == "overlap":
        end = lambda t, y: y[0] if y[1] < 0 else 1.0  # noqa: E731
    else:  # F_n = x^(1/2) (c_damp x' + c_el x) = 0 on the way out
        end = lambda t, y: (c_damp * y[1] + c_el * y[0]) if y[1] < 0 else 1.0  # noqa: E731
    end.terminal, end.direction = True, -1
    top = lambda t, y: y[1]  # noqa: E731
    xm = (5 * m * V**2 / (4 * c_el)) ** 0.4
    atol = np.array([xm, V, xm, max(V, abs(Vy))]) * atol_rel
    sol = solve_ivp(rhs, (0, 50 * xm / V), [0.0, V, 0.0, Vy], method=method, rtol=rtol, atol=atol, events=[end, top])
    if sol.status != 1:
        raise RuntimeError(f"scipy integration did not reach the end of contact: {sol.message}")
    t_end, y_end = sol.t_events[0][0], sol.y_events[0][0]
    vt = 5 / 7 * Vy + 2 / 7 * y_end[3] + R * w  # Eq. (14)
    spin = (5 / 7 * Vy - 5 / 7 * y_end[3] + R * w) / R  # Eq. (16) / R
    x_max = sol.y_events[1][0][0] if len(sol.y_events[1]) else float("nan")
    return dict(restitution=-y_end[1] / V, contact_time=t_end, max_compression=x_max,
                v_tangential_exit=vt, spin_exit=spin)
