"""Look-alike measurements: data shaped as published impact experiments, made by laws independent of
the model.

Oblique impacts follow Walton's rigid-body law for a solid sphere on a flat (Walton 1993; Foerster,
Louge, Chang and Allia 1994): the normal restitution e, a Coulomb friction mu and a tangential
restitution beta_0 of the contact point while it sticks. With u = v_t - R omega the contact point's
tangential velocity (the centre's tangential velocity v_t, the spin omega positive where R omega
points along v_t), the impulse laws of a sphere with J = 2 m R^2 / 5 give

    u_out = -beta u_in,  beta = min(beta_0, -1 + (7/2) mu (1 + e) v_n / |u_in|),
    v_t,out = v_t,in - (2/7) (1 + beta) u_in,  R omega_out = R omega_in + (5/7) (1 + beta) u_in,

so that v_t + (2/5) R omega (the angular momentum about the contact point, over m R) is conserved.

The CSV's columns are in the lab's convention (docs/csv.md): the centre's velocities, topspin
positive.
"""

from __future__ import annotations

import math

import numpy as np

import fitting


def walton_rebound(v_n, v_t, spin, radius, e, mu, beta0):
    """Walton's law (module docstring): the centre's exit tangential velocity [m/s], the exit spin
    [rad/s] and beta [-], for incoming v_n, v_t [m/s], spin [rad/s], radius [m]."""
    v_n, v_t, spin = (np.asarray(a, float) for a in (v_n, v_t, spin))
    u = v_t - radius * spin
    with np.errstate(divide="ignore"):
        sliding = -1.0 + 3.5 * mu * (1.0 + e) * v_n / np.abs(u)
    beta = np.minimum(beta0, sliding)
    v_t_out = v_t - (2.0 / 7.0) * (1.0 + beta) * u
    spin_out = spin + (5.0 / 7.0) * (1.0 + beta) * u / radius
    return v_t_out, spin_out, beta


def oblique_chart(
    speed, angles_deg, radius, density, e, mu, beta0, *, spin=False, noise=0.0, sigma=None, seed=0
) -> fitting.Impacts:
    """Impacts of a sphere at one speed over ``angles_deg`` (from the normal), without incoming
    spin, observed by Walton's law: restitution and the exit tangential velocity, with ``spin`` the
    exit spin too. ``noise``: relative Gaussian noise of each value; ``sigma``: relative sigma
    columns (None: none)."""
    theta = np.deg2rad(np.asarray(angles_deg, float))
    n = theta.size
    v_n, v_t = speed * np.cos(theta), speed * np.sin(theta)
    v_out, w_out, _ = walton_rebound(v_n, v_t, 0.0, radius, e, mu, beta0)
    rng = np.random.default_rng(seed)
    scale = {
        "restitution": np.full(n, e),
        "v_tangential_exit": np.abs(v_out),
        "spin_exit": np.abs(w_out),
    }
    observed = {"restitution": np.full(n, e), "v_tangential_exit": v_out}
    if spin:
        observed["spin_exit"] = w_out
    observed = {k: v + noise * scale[k] * rng.standard_normal(n) for k, v in observed.items()}
    sig = None if sigma is None else {k: sigma * scale[k] for k in observed}
    mass = 4.0 / 3.0 * math.pi * radius**3 * density
    return fitting.Impacts.from_arrays(
        np.full(n, radius), np.full(n, mass), v_n, v_t, 0.0, sigma=sig, **observed
    )


# Aluminium oxide spheres (5 mm) on a glass anvil at 3.9 m/s, as Kharaz, Gorham and Salman (2001)
# measured them: e about 0.98, mu = 0.092; the pair's Hertz modulus (alumina 380 GPa, nu 0.23; glass
# 70 GPa, nu 0.25) is 63 GPa
ALUMINA_ON_GLASS = dict(speed=3.9, radius=2.5e-3, density=3950.0, e=0.98, mu=0.092, beta0=0.4)
ALUMINA_HERTZ_MODULUS = 1.0 / ((1 - 0.23**2) / 380e9 + (1 - 0.25**2) / 70e9)

# Cellulose acetate spheres (Foerster et al. 1994): e = 0.87, mu = 0.25, beta_0 = 0.43; E = 2.2 GPa
CELLULOSE_ACETATE = dict(speed=3.0, radius=3.175e-3, density=1280.0, e=0.87, mu=0.25, beta0=0.43)


CSV_COLUMNS = {
    "restitution": "restitution",
    "contact_time": "contact_time_s",
    "v_tangential_exit": "v_tangential_exit_mps",
    "spin_exit": "spin_exit_radps",
}


def write_csv(path, impacts: fitting.Impacts) -> None:
    """The impacts as a CSV of the schema (docs/csv.md); unobserved values as empty cells."""
    cols = {
        "radius_m": impacts.radius,
        "mass_kg": impacts.mass,
        "v_normal_mps": impacts.v_normal,
        "v_tangential_center_mps": impacts.v_tangential,
        "spin_radps": impacts.spin,
    }
    for k, v in impacts.observed.items():
        cols[CSV_COLUMNS[k]] = v
        if impacts.sigma.get(k) is not None:
            cols[CSV_COLUMNS[k] + "_sigma"] = impacts.sigma[k]
    lines = [",".join(cols)]
    for i in range(impacts.n_rows):
        lines.append(",".join("" if np.isnan(c[i]) else repr(float(c[i])) for c in cols.values()))
    path.write_text("\n".join(lines) + "\n")


# Drop tests of a hard polymer ball (a Zener material: E_r = 0.48 GPa, E_u = 0.57 GPa, tau = 0.1 ms,
# k_p = 1.5): restitution at 10 speeds, contact time at 2 of them
HARD_POLYMER = dict(radius=0.0127, density=1150.0, speeds=np.geomspace(0.5, 5.0, 10), timed=(0, 9))


def hard_polymer_drops(seed=4) -> fitting.Impacts:
    """Restitution (sigma 0.004) at 10 drop speeds and contact time (sigma 2 %) at two, of the Zener
    material of HARD_POLYMER, by the numerical method at each row's impact frequency."""
    import viscoimpact_jax as vi

    hp = HARD_POLYMER
    v = hp["speeds"]
    n = v.size
    mass = 4.0 / 3.0 * math.pi * hp["radius"] ** 3 * hp["density"]
    truth = vi.Zener(0.48e9, 0.57e9, 1e-4, 1.5, tie_poisson=0.5)
    r = vi.simulate(
        truth,
        vi.Scene(np.full(n, hp["radius"]), np.full(n, mass), v),
        method=vi.Numerical(rtol=1e-10, atol=1e-12),
        tangential=False,
    )
    rng = np.random.default_rng(seed)
    e = np.asarray(r.restitution) + 0.004 * rng.standard_normal(n)
    tau = np.full(n, np.nan)
    t = np.asarray(r.contact_time)[list(hp["timed"])]
    tau[list(hp["timed"])] = t * (1 + 0.02 * rng.standard_normal(t.size))
    return fitting.Impacts.from_arrays(
        np.full(n, hp["radius"]),
        np.full(n, mass),
        v,
        restitution=e,
        contact_time=tau,
        sigma={"restitution": np.full(n, 0.004), "contact_time": 0.02 * tau},
    )
