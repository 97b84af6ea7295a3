"""Independent scipy integration of Eqs. (25) (docs/model.md A7) and (53) in SI units, one impact at
a time.

This is the code a user would write without the library, and the reference for the accuracy tables
and tests: solve_ivp with a terminal event at x = 0 on the way out (or at F_n = 0, Eq. 24, for
"force"). omega_x and omega_s (Eqs. 78, 82) are inputs, as in the paper.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp


def integrate(
    mat, sc, omega_x, omega_s, *, method="DOP853", rtol=1e-12, atol_rel=1e-14, contact_end="overlap"
):
    """restitution, contact_time [s], max_compression [m], v_tangential_exit [m/s], spin_exit
    [rad/s].

    mat, sc: objects with scalar Material / Scene fields (floats or 0-d arrays)."""
    E1, E2, G1, G2, kp, kh = (
        float(getattr(mat, f)) for f in ("E_storage", "E_loss", "G_storage", "G_loss", "k_p", "k_h")
    )
    R, m, V, v_t, w = (
        float(getattr(sc, f)) for f in ("radius", "mass", "v_normal", "v_tangential", "spin")
    )
    Vy = v_t - R * w  # the paper's V0y, the contact point's velocity; the scene gives the centre's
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
        ysdd = (
            -(3.5 * G2 / omega_s * q * ysd + 3.5 * G1 * q * ys + u * 3.5 * (G1 * t + G2 / omega_s))
            / m
        )
        return [xd, xdd, ysd, ysdd]

    if contact_end == "overlap":
        end = lambda t, y: y[0] if y[1] < 0 else 1.0  # noqa: E731
    else:  # F_n = x^(1/2) (c_damp x' + c_el x) = 0 on the way out
        end = lambda t, y: (c_damp * y[1] + c_el * y[0]) if y[1] < 0 else 1.0  # noqa: E731
    end.terminal, end.direction = True, -1
    top = lambda t, y: y[1]  # noqa: E731
    xm = (5 * m * V**2 / (4 * c_el)) ** 0.4
    atol = np.array([xm, V, xm, max(V, abs(Vy))]) * atol_rel
    sol = solve_ivp(
        rhs,
        (0, 50 * xm / V),
        [0.0, V, 0.0, Vy],
        method=method,
        rtol=rtol,
        atol=atol,
        events=[end, top],
    )
    if sol.status != 1:
        raise RuntimeError(f"scipy integration did not reach the end of contact: {sol.message}")
    t_end, y_end = sol.t_events[0][0], sol.y_events[0][0]
    vt = 5 / 7 * Vy + 2 / 7 * y_end[3] + R * w  # Eq. (14)
    spin = (5 / 7 * Vy - 5 / 7 * y_end[3] + R * w) / R  # Eq. (16) / R
    x_max = sol.y_events[1][0][0] if len(sol.y_events[1]) else float("nan")
    return dict(
        restitution=-y_end[1] / V,
        contact_time=t_end,
        max_compression=x_max,
        v_tangential_exit=vt,
        spin_exit=spin,
    )


def integrate_stick_slip(
    mat,
    sc,
    omega_x,
    omega_s,
    friction,
    *,
    rtol=1e-12,
    atol_rel=1e-14,
    contact_end="force",
    max_segments=40,
):
    """The stick-slip law of docs/model.md ("Sliding") integrated in SI time with scipy events,
    segment by segment: v_tangential_exit [m/s], spin_exit [rad/s], restitution, slid (a slip
    segment before the end of contact) and the list of switch times [s].

    State (x, x', y_s, y_s', delta). Forces divided by x^(1/2), which vanishes at first contact: Fn
    = c_damp x' + c_el x, Ft = G' P delta + (G''/omega_s) P delta' + P (x/R) (G' y_phi +
    (G''/omega_s) y_phi'), P = k_h x^(1/2) + 2 k_p R^(1/2), y_phi = (5/7 V0y + R w) t - (5/7) y_s.
    Stick: delta' = y_s'. Slip in direction s: Ft = s mu max(Fn, 0), from which delta'. m y_s'' =
    -(7/2) x^(1/2) Ft. switch_states: the state at each switch."""
    E1, E2, G1, G2, kp, kh = (
        float(getattr(mat, f)) for f in ("E_storage", "E_loss", "G_storage", "G_loss", "k_p", "k_h")
    )
    R, m, V, v_t, w = (
        float(getattr(sc, f)) for f in ("radius", "mass", "v_normal", "v_tangential", "spin")
    )
    Vy = v_t - R * w  # the paper's V0y, the contact point's velocity; the scene gives the centre's
    mu, sR, eta = float(friction), math.sqrt(R), G2 / omega_s
    c_damp, c_el = 4 * kp * E2 / omega_x * sR, 4 / 3 * kp * E1 * sR
    u = 5 / 7 * Vy + R * w

    def parts(t, y):
        x, xd, ys, ysd, d = y
        xp = max(x, 0.0)
        P = kh * math.sqrt(xp) + 2 * kp * sR
        roll = P * (xp / R) * (G1 * (u * t - 5 / 7 * ys) + eta * (u - 5 / 7 * ysd))
        return xp, P, roll, c_damp * xd + c_el * xp

    def slip_rate(t, y, s):
        xp, P, roll, Fn = parts(t, y)
        return (s * mu * max(Fn, 0.0) - G1 * P * y[4] - roll) / (eta * P)

    def stick_force(t, y):
        xp, P, roll, Fn = parts(t, y)
        return G1 * P * y[4] + eta * P * y[3] + roll

    def rhs(t, y, mode, s):
        xp = max(y[0], 0.0)
        Fn = parts(t, y)[3]
        Ft = s * mu * max(Fn, 0.0) if mode == "slip" else stick_force(t, y)
        dd = slip_rate(t, y, s) if mode == "slip" else y[3]
        return [y[1], -math.sqrt(xp) * Fn / m, y[3], -3.5 * math.sqrt(xp) * Ft / m, dd]

    def switch(mode, s):
        if mode == "slip":
            # no friction once F_n <= 0 (the end of an "overlap" contact), so no sticking either
            return lambda t, y, *_: s * (y[3] - slip_rate(t, y, s)) if parts(t, y)[3] > 0 else 1.0
        return lambda t, y, *_: mu * max(parts(t, y)[3], 0.0) - abs(stick_force(t, y))

    if contact_end == "overlap":
        end = lambda t, y, *_: y[0] if y[1] < 0 else 1.0  # noqa: E731
    else:
        end = lambda t, y, *_: parts(t, y)[3] if y[1] < 0 else 1.0  # noqa: E731
    end.terminal, end.direction = True, -1
    xm = (5 * m * V**2 / (4 * c_el)) ** 0.4
    atol = np.array([xm, V, xm, max(V, abs(Vy)), xm]) * atol_rel
    t, y = 0.0, np.array([0.0, V, 0.0, Vy, 0.0])
    s = -1.0 if stick_force(t, y) < 0 else 1.0
    mode = "slip" if switch("stick", s)(t, y) < 0 else "stick"
    slid, switches, states = mode == "slip", [], []
    for _ in range(max_segments):
        g = switch(mode, s)
        g.terminal, g.direction = True, -1
        sol = solve_ivp(
            rhs,
            (t, 50 * xm / V),
            y,
            method="DOP853",
            rtol=rtol,
            atol=atol,
            events=[end, g],
            args=(mode, s),
        )
        if sol.status != 1:
            raise RuntimeError(f"scipy integration did not reach the end of contact: {sol.message}")
        if len(sol.t_events[0]):
            y = sol.y_events[0][0]
            return dict(
                v_tangential_exit=5 / 7 * Vy + 2 / 7 * y[3] + R * w,
                spin_exit=(5 / 7 * Vy - 5 / 7 * y[3] + R * w) / R,
                restitution=-y[1] / V,
                slid=slid,
                switches=switches,
                switch_states=states,
            )
        t, y = sol.t_events[1][0], sol.y_events[1][0]
        switches.append(t)
        states.append(y)
        if mode == "stick":
            s = -1.0 if stick_force(t, y) < 0 else 1.0
            mode, slid = "slip", True
        else:
            mode = "stick"
    raise RuntimeError("more stick-slip switches than max_segments")


def force_ratio_peak(
    mat, sc, omega_x, omega_s, *, check_end_force=0.25, rtol=1e-12, atol_rel=1e-14, samples=20001
):
    """Largest |F_t| / F_n of the no-slip solution (Eqs. 24, 52 on the motion of Eqs. 25, 53) from
    the start of contact to the instant in restitution where F_n has fallen to check_end_force
    F_n(tau_1), from a dense-output scipy integration sampled at ``samples`` times and refined by a
    bounded scalar search."""
    from scipy.optimize import minimize_scalar

    E1, E2, G1, G2, kp, kh = (
        float(getattr(mat, f)) for f in ("E_storage", "E_loss", "G_storage", "G_loss", "k_p", "k_h")
    )
    R, m, V, v_t, w = (
        float(getattr(sc, f)) for f in ("radius", "mass", "v_normal", "v_tangential", "spin")
    )
    Vy = v_t - R * w  # the paper's V0y, the contact point's velocity; the scene gives the centre's
    sR, eta = math.sqrt(R), G2 / omega_s
    c_damp, c_el = 4 * kp * E2 / omega_x * sR, 4 / 3 * kp * E1 * sR
    u = 5 / 7 * Vy + R * w

    def forces(t, y):  # both divided by x^(1/2)
        x, xd, ys, ysd = y
        xp = max(x, 0.0)
        P = kh * math.sqrt(xp) + 2 * kp * sR
        Ft = (
            G1 * P * (1 - 5 * xp / (7 * R)) * ys
            + eta * P * (1 - 5 * xp / (7 * R)) * ysd
            + P * xp / R * u * (G1 * t + eta)
        )
        return c_damp * xd + c_el * xp, Ft

    def rhs(t, y):
        Fn, Ft = forces(t, y)
        h = math.sqrt(max(y[0], 0.0))
        return [y[1], -h * Fn / m, y[3], -3.5 * h * Ft / m]

    xm = (5 * m * V**2 / (4 * c_el)) ** 0.4
    top = lambda t, y: y[1]  # noqa: E731
    top.terminal = True
    atol = np.array([xm, V, xm, max(V, abs(Vy))]) * atol_rel
    first = solve_ivp(
        rhs,
        (0, 50 * xm / V),
        [0.0, V, 0.0, Vy],
        method="DOP853",
        rtol=rtol,
        atol=atol,
        events=[top],
        dense_output=True,
    )
    t1, y1 = first.t_events[0][0], first.y_events[0][0]
    level = check_end_force * c_el * y1[0] ** 1.5
    cut = lambda t, y: math.sqrt(max(y[0], 0.0)) * forces(t, y)[0] - level  # noqa: E731
    cut.terminal, cut.direction = True, -1
    second = solve_ivp(
        rhs,
        (t1, 50 * xm / V),
        y1,
        method="DOP853",
        rtol=rtol,
        atol=atol,
        events=[cut],
        dense_output=True,
    )
    t_c = second.t_events[0][0]

    def ratio(t):
        y = first.sol(t) if t <= t1 else second.sol(t)
        Fn, Ft = forces(t, y)
        return abs(Ft / Fn)

    ts = np.linspace(0.0, t_c, samples)
    vals = np.array([ratio(t) for t in ts])
    i = int(np.argmax(vals))
    lo, hi = ts[max(i - 1, 0)], ts[min(i + 1, samples - 1)]
    best = minimize_scalar(
        lambda t: -ratio(t), bounds=(lo, hi), method="bounded", options={"xatol": 1e-14 * t_c}
    )
    return max(vals.max(), -best.fun)
