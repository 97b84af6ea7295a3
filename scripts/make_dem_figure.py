"""Draw docs/img/dem_beta.png: beta against the angle of incidence for the viscoimpact model fitted
to data/impacts.csv, the LAMMPS law exported for it (its JAX replica) and LAMMPS itself (the dem
extra).

Run: python scripts/make_dem_figure.py
"""

from __future__ import annotations

import math
import os

import jax

jax.config.update("jax_enable_x64", True)
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import fitting  # noqa: E402
from fitting._dem import engines  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
OUT = os.path.join(ROOT, "docs", "img", "dem_beta.png")
R, RHO, SPEED = 0.005, 7800.0, 1.0


def main():
    res = fitting.fit(fitting.load_impacts(os.path.join(ROOT, "data", "impacts.csv")))
    mass = 4.0 / 3.0 * math.pi * R**3 * RHO
    angles = np.arange(5.0, 81.0, 5.0)
    x = fitting.export_dem(res.material, radius=R, mass=mass, speeds=[SPEED], angles_deg=angles)
    print(fitting.dem_input_lines(x), end="")
    lammps = []
    for a in angles:
        v_n, v_t = SPEED * math.cos(math.radians(a)), SPEED * math.sin(math.radians(a))
        steps = int(3 * float(x.model["contact_time"].max()) / x.dt)
        lammps.append(engines.lammps_bounce(x.parameters, R, mass, v_n, v_t, 0.0, x.dt, steps))
    fig, ax = plt.subplots(figsize=(5.5, 3.6), dpi=130)
    ax.plot(angles, x.model["beta"][0], "k-", lw=2, label="viscoimpact model (fitted)")
    ax.plot(angles, x.replica["beta"][0], "C1--", label="LAMMPS law, JAX replica")
    ax.plot(angles, [b["beta"] for b in lammps], "C0o", ms=4, label="LAMMPS 22 Jul 2025")
    ax.set_xlabel("angle of incidence from the normal [deg]")
    ax.set_ylabel(r"$\beta = -(v_t - R\omega)_{out} / (v_t - R\omega)_{in}$")
    ax.set_title(f"steel sphere R = {R * 1e3:g} mm at {SPEED:g} m/s", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(OUT)
    print(f"wrote {os.path.relpath(OUT, ROOT)}")


if __name__ == "__main__":
    main()
