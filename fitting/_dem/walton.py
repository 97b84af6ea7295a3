"""Walton's parameters of a fitted material: the normal restitution e_n, the friction mu and the
sticking tangential restitution beta_0 of his oblique-impact law (Walton 1993; Foerster et al.
1994), with his curve beta(psi) against the viscoimpact model's.

For a solid sphere arriving without spin, psi = 2 |u_in| / (7 mu (1 + e_n) v_n) with u_in = v_t -
R omega the contact point's incoming velocity, and Walton's law is beta = min(beta_0, 1 / psi - 1):
the contact sticks (beta = beta_0) below psi = 1 / (1 + beta_0) and slides above it.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .export import model_bounces


@dataclasses.dataclass(frozen=True)
class WaltonChart:
    """e_n [-] (the model's mean over the angles, and its spread), friction mu [-] (inf: the model
    never slides), beta_0 [-], and per angle [deg from the normal]: psi [-] (0 where mu = inf), the
    model's beta and Walton's."""

    restitution: float
    restitution_spread: float
    friction: float
    beta_0: float
    angles: tuple
    psi: np.ndarray
    beta_model: np.ndarray
    beta_walton: np.ndarray


def walton_beta(psi, beta_0):
    """Walton's beta(psi) = min(beta_0, 1 / psi - 1) [-] (beta_0 at psi = 0)."""
    psi = np.asarray(psi, float)
    sliding = np.where(psi > 0, 1.0 / np.where(psi > 0, psi, 1.0) - 1.0, np.inf)
    return np.minimum(beta_0, sliding)


def walton_chart(material, *, radius, mass, speed, angles_deg, method=None) -> WaltonChart:
    """Walton's parameters of ``material`` for a sphere (radius [m], mass [kg]) at ``speed`` [m/s]
    over ``angles_deg`` [deg from the normal, > 0], without incoming spin: e_n from the model, mu
    the material's friction, beta_0 by least squares of Walton's curve to the model's beta."""
    angles = tuple(float(a) for a in angles_deg)
    if not angles or not all(0 < a < 90 for a in angles):
        raise ValueError("angles must lie in (0, 90) deg from the normal")
    m = model_bounces(material, radius, mass, [speed], angles, method)
    e, beta = m["restitution"][0], m["beta"][0]
    mu = math.inf if material.friction is None else float(material.friction)
    theta = np.radians(angles)
    u_in, v_n = speed * np.sin(theta), speed * np.cos(theta)
    psi = np.zeros_like(u_in) if math.isinf(mu) else 2 * u_in / (7 * mu * (1 + e) * v_n)
    candidates = np.linspace(-1.0, 1.0, 4001)
    cost = [np.sum((walton_beta(psi, b) - beta) ** 2) for b in candidates]
    beta_0 = float(candidates[int(np.argmin(cost))])
    return WaltonChart(
        restitution=float(np.mean(e)),
        restitution_spread=float(np.max(e) - np.min(e)),
        friction=mu,
        beta_0=beta_0,
        angles=angles,
        psi=psi,
        beta_model=beta,
        beta_walton=walton_beta(psi, beta_0),
    )


def chart_text(c: WaltonChart, radius, mass, speed) -> str:
    """The chart as text: the three parameters, then angle, psi and both betas per row."""
    mu = "inf (the fitted material never slides)" if math.isinf(c.friction) else f"{c.friction:.4g}"
    spread = c.restitution_spread
    varies = f" (it varies by {spread:.2g} over the angles)" if spread > 1e-4 else ""
    lines = [
        f"Walton's parameters (sphere of radius {radius:.4g} m, mass {mass:.4g} kg, at {speed:.4g} "
        "m/s, no incoming spin):",
        f"  e_n    = {c.restitution:.4f}{varies}",
        f"  mu     = {mu}",
        f"  beta_0 = {c.beta_0:.4f}",
        f"{'angle [deg]':>11} {'psi':>8} {'beta model':>11} {'beta Walton':>12}",
    ]
    for a, p, bm, bw in zip(c.angles, c.psi, c.beta_model, c.beta_walton):
        lines.append(f"{a:>11.4g} {p:>8.4g} {bm:>11.4f} {bw:>12.4f}")
    rms = float(np.sqrt(np.mean((c.beta_model - c.beta_walton) ** 2)))
    lines.append(f"RMS difference of beta between the model and Walton's law: {rms:.3g}")
    return "\n".join(lines) + "\n"
