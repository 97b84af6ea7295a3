"""The seeded grid of scenes on which Similarity is checked against Numerical:
tests/test_similarity.py and benchmarks/bench_similarity_steps.py draw the same scenes from it. Call
it with x64 enabled (both do)."""

from __future__ import annotations

import math

import numpy as np

import viscoimpact_jax as vi


def unpack(p):
    """(Material, Scene) of the 11 fields E', E'', G', G'', k_p, k_h [Pa, Pa, Pa, Pa, -, -], R [m],
    m [kg], V0x, V0y [m/s], omega_zi [1/s] along the last axis of p."""
    return vi.Material(*(p[..., i] for i in range(6))), vi.Scene(*(p[..., 6 + i] for i in range(5)))


def grid(n, seed):
    """n seeded scenes (n, 11) inside the validity domain: tan_E in [0, 1/3), tan_G in [0, 0.99),
    G'/E' in [0.05, 5] (an isotropic material's Poisson ratio down to -0.9: the stiff shear needs
    the most steps), E' 1e5-1e10 Pa, R 0.1-100 mm, densities 500-8000 kg/m^3, k_p 0.5-4, k_h 0-2,
    V0x 0.01-10 m/s, V0y and R omega up to +-3 m/s; x_m / R < 0.5."""
    rng = np.random.default_rng(seed)
    rows = []
    while len(rows) < n:
        E = math.exp(rng.uniform(math.log(1e5), math.log(1e10)))
        tan_E, tan_G = rng.uniform(0, 1 / 3), rng.uniform(0, 0.99)
        G = E * math.exp(rng.uniform(math.log(0.05), math.log(5.0)))
        R = math.exp(rng.uniform(math.log(1e-4), math.log(0.1)))
        m = 4 / 3 * math.pi * R**3 * rng.uniform(500, 8000)
        V = math.exp(rng.uniform(math.log(0.01), math.log(10)))
        row = [
            E,
            tan_E * E,
            G,
            tan_G * G,
            rng.uniform(0.5, 4),
            rng.uniform(0, 2),
            R,
            m,
            V,
            rng.uniform(-3, 3),
            rng.uniform(-3, 3) / R,
        ]
        r = vi.simulate(*unpack(np.asarray(row)), throw=False)
        if bool(r.valid) and float(r.deformation_ratio) < 0.5:
            rows.append(row)
    return np.asarray(rows)
