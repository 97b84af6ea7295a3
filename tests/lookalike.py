"""Look-alike measurements: data shaped as published impact experiments, made by laws independent of the model.

Oblique impacts follow Walton's rigid-body law for a solid sphere on a flat (Walton 1993; Foerster, Louge, Chang
and Allia 1994): the normal restitution e, a Coulomb friction mu and a tangential restitution beta_0 of the
contact point while it sticks. With u = v_t - R omega the contact point's tangential velocity (the centre's
tangential velocity v_t, the spin omega positive where R omega points along v_t), the impulse laws of a sphere
with J = 2 m R^2 / 5 give

    u_out = -beta u_in,  beta = min(beta_0, -1 + (7/2) mu (1 + e) v_n / |u_in|),
    v_t,out = v_t,in - (2/7) (1 + beta) u_in,  R omega_out = R omega_in + (5/7) (1 + beta) u_in,

so that v_t + (2/5) R omega (the angular momentum about the contact point, over m R) is conserved.

The CSV's tangential columns are in the model's convention (docs/csv.md): v_tangential is the contact point's
velocity u_in, the exit velocity is the centre's.
"""

from __future__ import annotations

import math

import numpy as np

import fitting


def walton_rebound(v_n, v_t, spin, radius, e, mu, beta0):
    """Walton's law (module docstring): the centre's exit tangential velocity [m/s], the exit spin [rad/s] and
    beta [-], for incoming v_n, v_t [m/s], spin [rad/s], radius [m]."""
    v_n, v_t, spin = (np.asarray(a, float) for a in (v_n, v_t, spin))
    u = v_t - radius * spin
    with np.errstate(divide="ignore"):
        sliding = -1.0 + 3.5 * mu * (1.0 + e) * v_n / np.abs(u)
    beta = np.minimum(beta0, sliding)
    v_t_out = v_t - (2.0 / 7.0) * (1.0 + beta) * u
    spin_out = spin + (5.0 / 7.0) * (1.0 + beta) * u / radius
    return v_t_out, spin_out, beta


def oblique_chart(speed, angles_deg, radius, density, e, mu, beta0, *, spin=False, noise=0.0, sigma=None,
                  seed=0) -> fitting.Impacts:
    """Impacts of a sphere at one speed over ``angles_deg`` (from the normal), without incoming spin, observed
    by Walton's law: restitution and the exit tangential velocity, with ``spin`` the exit spin too.
    ``noise``: relative Gaussian noise of each value; ``sigma``: relative sigma columns (None: none)."""
    theta = np.deg2rad(np.asarray(angles_deg, float))
    n = theta.size
    v_n, v_t = speed * np.cos(theta), speed * np.sin(theta)
    v_out, w_out, _ = walton_rebound(v_n, v_t, 0.0, radius, e, mu, beta0)
    rng = np.random.default_rng(seed)
    scale = {"restitution": np.full(n, e), "v_tangential_exit": np.abs(v_out), "spin_exit": np.abs(w_out)}
    observed = {"restitution": np.full(n, e), "v_tangential_exit": v_out}
    if spin:
        observed["spin_exit"] = w_out
    observed = {k: v + noise * scale[k] * rng.standard_normal(n) for k, v in observed.items()}
    sig = None if sigma is None else {k: sigma * scale[k] for k in observed}
    mass = 4.0 / 3.0 * math.pi * radius**3 * density
    return fitting.Impacts.from_arrays(np.full(n, radius), np.full(n, mass), v_n, v_t, 0.0, sigma=sig, **observed)


# Aluminium oxide spheres (5 mm) on a glass anvil at 3.9 m/s, as Kharaz, Gorham and Salman (2001) measured them:
# e about 0.98, mu = 0.092; the pair's Hertz modulus (alumina 380 GPa, nu 0.23; glass 70 GPa, nu 0.25) is 63 GPa
ALUMINA_ON_GLASS = dict(speed=3.9, radius=2.5e-3, density=3950.0, e=0.98, mu=0.092, beta0=0.4)
ALUMINA_HERTZ_MODULUS = 1.0 / ((1 - 0.23**2) / 380e9 + (1 - 0.25**2) / 70e9)

# Cellulose acetate spheres (Foerster et al. 1994): e = 0.87, mu = 0.25, beta_0 = 0.43; E = 2.2 GPa
CELLULOSE_ACETATE = dict(speed=3.0, radius=3.175e-3, density=1280.0, e=0.87, mu=0.25, beta0=0.43)
