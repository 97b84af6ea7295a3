"""Generate data/impacts.csv: synthetic rebounds of steel balls on a rubber-like half-space.

Known truth, made with the nonlinear Eqs. (25) and (53) themselves (``Numerical(rtol=1e-10)``, the
physics a measurement sees, not the closed-form approximation): E' = 30 MPa, tan_E = 0.15 (E'' = 4.5
MPa), G' = 12 MPa (0.4 E', away from the fit's default guess E'/3), tan_G = 0.25 (G'' = 3 MPa), k_p
= sqrt(2), k_h = 1. 60 impacts: radius 2-10 mm, density 7800 kg/m^3, spin -50..50 rad/s, and a
contact-point velocity (the paper's V0x, V0y) of 0.3-2.5 m/s at 15-75 degrees to the surface; the
file gives the centre's tangential velocity, V0y + R omega (docs/csv.md). Each observed value gets
Gaussian noise of a relative level drawn per row in 1-5 %, recorded in the *_sigma columns.

Run: python data/make_impacts.py  (writes data/impacts.csv and data/paper_example.csv; seed
    20261214)
"""

from __future__ import annotations

import math
import os

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

import viscoimpact_jax as vi  # noqa: E402

TRUTH = dict(E_storage=30e6, E_loss=4.5e6, G_storage=12e6, G_loss=3e6, k_p=math.sqrt(2.0))
METHOD = vi.Numerical(rtol=1e-10, atol=1e-12)
HERE = os.path.dirname(os.path.abspath(__file__))


def r_scene_center(R, V0y, spin):
    """The centre's tangential velocity [m/s] of the paper's V0y [m/s] and spin [rad/s]."""
    return V0y + R * spin


def make(n=60, seed=20261214):
    rng = np.random.default_rng(seed)
    R = rng.uniform(0.002, 0.010, n)
    rho = np.full(n, 7800.0)
    speed = rng.uniform(0.3, 2.5, n)
    angle = np.deg2rad(rng.uniform(15, 75, n))
    V, Vy = speed * np.sin(angle), speed * np.cos(angle)
    spin = rng.uniform(-50, 50, n)
    mass = 4 / 3 * math.pi * R**3 * rho
    r = vi.simulate(vi.Material(**TRUTH), vi.Scene.paper(R, mass, V, Vy, spin), method=METHOD)
    frame = pd.DataFrame(
        {
            "radius_m": R,
            "density_kgm3": rho,
            "v_normal_mps": V,
            "v_tangential_center_mps": np.asarray(r_scene_center(R, Vy, spin)),
            "spin_radps": spin,
        }
    )
    for col, field in (
        ("restitution", "restitution"),
        ("contact_time_s", "contact_time"),
        ("v_tangential_exit_mps", "v_tangential_exit"),
        ("spin_exit_radps", "spin_exit"),
    ):
        true = np.asarray(getattr(r, field))
        level = rng.uniform(0.01, 0.05, n)
        sigma = level * np.abs(true)
        frame[col] = true + sigma * rng.standard_normal(n)
        frame[col + "_sigma"] = sigma
    frame["restitution"] = frame["restitution"].clip(upper=1.0)
    return frame


def paper_example_frame():
    from viscoimpact_jax._example import paper_example

    material, scene = paper_example()
    r = vi.simulate(material, scene, throw=False)  # x_m / R = 0.14: computed, flagged
    return pd.DataFrame(
        {
            "radius_m": [0.01],
            "density_kgm3": [7800.0],
            "v_normal_mps": [1.0],
            "v_tangential_mps": [1.0],
            "spin_radps": [0.0],
            "restitution": [float(r.restitution)],
            "contact_time_s": [float(r.contact_time)],
            "v_tangential_exit_mps": [float(r.v_tangential_exit)],
            "spin_exit_radps": [float(r.spin_exit)],
        }
    )


if __name__ == "__main__":
    make().to_csv(os.path.join(HERE, "impacts.csv"), index=False, float_format="%.10g")
    paper_example_frame().to_csv(
        os.path.join(HERE, "paper_example.csv"), index=False, float_format="%.10g"
    )
    print("wrote data/impacts.csv and data/paper_example.csv")
