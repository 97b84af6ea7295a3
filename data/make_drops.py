"""Generate data/drops.csv: synthetic drop tests of a polymer ball whose moduli depend on the
loading rate.

Known truth: a standard linear solid (``viscoimpact_jax.Zener``) with E_r = 200 MPa, E_u = 320 MPa,
tau_E = 120 us, shear tied by nu = 0.5 (G* = E*/3), k_p = sqrt(2), k_h = 1. 40 vertical drops of a
ball of radius 10 mm and density 1200 kg/m^3 at 0.1-10 m/s (log-spaced). The rebounds come from the
nonlinear Eq. (25) itself (``Numerical(rtol=1e-10)``) with each row's moduli at its own impact
frequency omega* (Eq. 78). Restitution and contact time get 1 % Gaussian noise, recorded in the
*_sigma columns.

Run: python data/make_drops.py  (writes data/drops.csv; seed 20261216)
"""

from __future__ import annotations

import math
import os

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

import viscoimpact_jax as vi  # noqa: E402

TRUTH = vi.Zener(
    E_relaxed=200e6, E_unrelaxed=320e6, tau_E=1.2e-4, k_p=math.sqrt(2.0), tie_poisson=0.5
)
HERE = os.path.dirname(os.path.abspath(__file__))


def make(n=40, seed=20261216, noise=0.01) -> pd.DataFrame:
    v = np.geomspace(0.1, 10.0, n)
    radius, density = 0.01, 1200.0
    scene = vi.Scene.sphere(radius, density, v)
    r = vi.simulate(TRUTH, scene, method=vi.Numerical(rtol=1e-10, atol=1e-12), tangential=False)
    rng = np.random.default_rng(seed)
    e, t = np.asarray(r.restitution), np.asarray(r.contact_time)
    return pd.DataFrame(
        {
            "radius_m": radius,
            "density_kgm3": density,
            "v_normal_mps": v,
            "restitution": e * (1 + noise * rng.standard_normal(n)),
            "restitution_sigma": noise * e,
            "contact_time_s": t * (1 + noise * rng.standard_normal(n)),
            "contact_time_s_sigma": noise * t,
        }
    )


if __name__ == "__main__":
    make().to_csv(os.path.join(HERE, "drops.csv"), index=False, float_format="%.10g")
