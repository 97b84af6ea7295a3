"""A numpy-vectorized closed form (the baseline a user would write instead of jit+vmap).

Same equations as viscoimpact_jax (the corrected plain reading of the paper), no validity handling.
"""

from __future__ import annotations

import numpy as np


def closed_form(E1, E2, G1, G2, k_p, k_h, R, m, V, v_t, w, tangential=True):
    """Returns restitution, contact_time, v_tangential_exit, spin_exit (arrays). v_t: the centre's
    tangential velocity and w the spin (topspin positive), as measured; the paper's equations take
    the contact point's V0y = v_t - R w."""
    Vy = v_t - R * w
    tE = E2 / E1
    kx = (np.pi - 3 * tE) / (np.pi + 3 * tE)  # (39)
    xm = (15 * m * V**2 * kx / (16 * k_p * E1 * np.sqrt(R))) ** 0.4  # (41)
    sRx = np.sqrt(R * xm)
    w0x = np.sqrt(16 / 15 * k_p * E1 * sRx / m)  # (31)
    wx = w0x * np.sqrt(0.5 * (1 + np.sqrt((1 - 3 * tE) * (1 + 3 * tE))))  # (78)
    dx = 16 * E2 * k_p * sRx / (5 * wx) / (2 * m)  # (32), (43)
    tau1 = np.arctan2(wx, dx) / wx  # (36)
    taux = np.pi / wx
    if not tangential:
        return kx, taux, None, None
    tG = G2 / G1
    Pxm = k_h * xm + 2 * k_p * np.sqrt(R) * np.sqrt(xm)
    qxm = Pxm * (1 - 5 * xm / (7 * R))
    w0s = np.sqrt(3.5 * G1 * qxm / m)  # (57)
    ws = w0s * np.sqrt(0.5 * (1 + np.sqrt((1 - tG) * (1 + tG))))  # (82)
    ds = 3.5 * G2 * qxm / ws / (2 * m)  # (60)
    uxm = Pxm * xm / R * (5 / 7 * Vy + R * w)
    # (62); sin(wx tau1) = wx / w0x, as in the library
    Fs = uxm * 3.5 / (wx / w0x) * (G1 * tau1 + G2 / ws)
    det = w0s**2 - wx**2
    D = m * (det**2 + 4 * ds**2 * wx**2)
    A = 2 * Fs * ds * wx / D  # (66)
    B = -Fs * det / D  # (67)
    C = (Vy - A * ds - B * wx) / ws
    t = taux  # sin(wx taux) = 0, cos(wx taux) = -1, as in the library
    e = np.exp(-ds * t)
    s, c = np.sin(ws * t), np.cos(ws * t)
    ysd = C * e * (ws * c - ds * s) + A * e * (ws * s + ds * c) - B * wx
    vt_exit = 5 / 7 * Vy + 2 / 7 * ysd + R * w  # (72)
    spin = (5 / 7 * Vy - 5 / 7 * ysd + R * w) / R  # (74)
    return kx, taux, vt_exit, spin


OBSERVABLES = ("restitution", "contact_time", "v_tangential_exit", "spin_exit")


def weighted_residuals(E1, tan_E, G1, tan_G, k_p, scenes, obs, sigma):
    """(prediction - observed) / sigma for the four OBSERVABLES, flattened; scenes = (R, m, V, v_t,
    w), obs and sigma dicts of arrays (the residuals fitting.fit minimizes, with k_h = 1)."""
    pred = np.stack(
        np.broadcast_arrays(*closed_form(E1, tan_E * E1, G1, tan_G * G1, k_p, 1.0, *scenes))
    )
    O = np.stack([obs[k] for k in OBSERVABLES])
    S = np.stack([sigma[k] for k in OBSERVABLES])
    return ((pred - O) / S).ravel()


def random_inputs(n, seed=0, dtype=np.float64):
    """n valid random impacts (soft to stiff, slow to fast, all angles) as a dict of arrays."""
    rng = np.random.default_rng(seed)
    E1 = 10 ** rng.uniform(6, 11, n)
    G1 = E1 / (2 * (1 + rng.uniform(0.0, 0.5, n)))
    R = 10 ** rng.uniform(-3, -1, n)
    speed = 10 ** rng.uniform(-2, 1, n)
    ang = np.deg2rad(rng.uniform(5, 85, n))
    d = dict(
        E1=E1,
        E2=E1 * rng.uniform(0, 0.33, n),
        G1=G1,
        G2=G1 * rng.uniform(0, 0.99, n),
        k_p=rng.uniform(1.0, 1.6, n),
        k_h=np.ones(n),
        R=R,
        m=4 / 3 * np.pi * R**3 * 7800.0,
        V=speed * np.sin(ang),
        vt=speed * np.cos(ang),
        w=rng.uniform(-50, 50, n),
    )
    return {k: v.astype(dtype) for k, v in d.items()}
