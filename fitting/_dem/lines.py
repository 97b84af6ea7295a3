"""Ready-to-paste input lines for a ``DemExport``: LAMMPS ``pair_style granular`` / ``fix
wall/gran granular`` (hertz/material, coeff_restitution damping, mindlin), and LIGGGHTS 3.8's
``pair_style gran model hertz tangential history`` with its ``fix property/global`` materials."""

from __future__ import annotations

import math

from .export import DemExport


def _g(x) -> str:
    return f"{float(x):.8g}"


def lammps_model(x: DemExport) -> str:
    """The granular model's words: hertz/material E e nu damping coeff_restitution tangential
    mindlin k_t x_gamma mu (k_t NULL where E and nu give it)."""
    p = x.parameters
    k_t = "NULL" if math.isnan(p.tangential_stiffness) else _g(p.tangential_stiffness)
    return (
        f"hertz/material {_g(p.youngs_modulus)} {_g(p.restitution)} {_g(p.poisson)} "
        f"damping coeff_restitution tangential mindlin {k_t} {_g(p.tangential_damping)} "
        f"{_g(p.friction)}"
    )


def _header(x: DemExport) -> list:
    s, a = x.speeds, x.angles
    lines = [
        f"# viscoimpact export for {x.engine}: chosen for a sphere of radius {_g(x.radius)} m and "
        f"mass {_g(x.mass)} kg on a wall of the material,",
        f"# at {_g(min(s))}-{_g(max(s))} m/s and {_g(min(a))}-{_g(max(a))} deg from the normal "
        "(SI units)",
        "# mismatch left against the viscoimpact model over that range: "
        + ", ".join(f"{k} {v:.3g}" for k, v in x.mismatch.items()),
    ]
    return lines + [f"# note: {n}" for n in x.limitations]


def input_lines(x: DemExport) -> str:
    """The engine's input lines for ``x`` (units si), with a header of comments: the range the
    values were chosen for, the mismatch left and the limitations."""
    out = _header(x)
    p = x.parameters
    if x.engine == "lammps":
        model = lammps_model(x)
        out += [
            "pair_style granular",
            f"pair_coeff * * {model}",
            f"fix wall all wall/gran granular {model} zplane 0.0 NULL",
        ]
    else:
        out += [
            "pair_style gran model hertz tangential history",
            "pair_coeff * *",
            f"fix m1 all property/global youngsModulus peratomtype {_g(p.youngs_modulus)}",
            f"fix m2 all property/global poissonsRatio peratomtype {_g(p.poisson)}",
            "fix m3 all property/global coefficientRestitution peratomtypepair 1 "
            f"{_g(p.restitution)}",
            f"fix m4 all property/global coefficientFriction peratomtypepair 1 {_g(p.friction)}",
            "fix wall all wall/gran model hertz tangential history primitive type 1 zplane 0.0",
        ]
    return "\n".join(out) + "\n"


def export_json(x: DemExport) -> dict:
    """The export as JSON: the engine, its parameters (SI), the range, the mismatch, the
    limitations and the input lines."""
    p = x.parameters._asdict()
    return {
        "engine": x.engine,
        "contact": x.contact,
        "parameters": {k: (None if math.isnan(v) else float(v)) for k, v in p.items()},
        "radius_m": x.radius,
        "mass_kg": x.mass,
        "speeds_mps": list(x.speeds),
        "angles_from_normal_deg": list(x.angles),
        "mismatch": x.mismatch,
        "limitations": list(x.limitations),
        "replica_time_step_s": x.dt,
        "input_lines": input_lines(x),
    }
