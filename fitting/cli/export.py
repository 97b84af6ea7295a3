"""``viscoimpact export`` (a fitted material's coefficients for a DEM engine's Hertz-Mindlin law)
and ``viscoimpact walton`` (its parameters of Walton's oblique-impact law)."""

from __future__ import annotations

import math

import numpy as np

from viscoimpact_jax._io import atomic_write_json

from .._dem.export import ENGINES, export_dem
from .._dem.lines import export_json, input_lines
from .._dem.walton import chart_text, walton_chart
from .common import EXIT_OK, UsageError, strict_float
from .scenes import parse_material, read_json


def parse_range(text: str, name: str, points: int) -> tuple:
    """LO:HI[:N] (or one value) -> N values from LO to HI; UsageError naming the option."""
    parts = text.split(":")
    try:
        values = [strict_float(v) for v in parts[:2]]
        n = int(parts[2]) if len(parts) > 2 else (points if len(parts) == 2 else 1)
    except ValueError:
        raise UsageError(f"{name} expects LO:HI[:N] or one number, got {text!r}") from None
    if len(parts) > 3 or n < 1 or (len(values) == 2 and not values[0] <= values[1]):
        raise UsageError(f"{name} {text!r}: needs LO <= HI and N >= 1")
    return tuple(np.linspace(values[0], values[-1], n))


def _defaults(args, data, speeds_text) -> tuple:
    """radius, mass, speeds, angles from the options (speeds from ``speeds_text``, LO:HI[:N]), else
    from the fit JSON's data ranges."""
    ranges = data.get("data_ranges") or {}

    def need(option, key, index=1):
        if key not in ranges:
            raise UsageError(f"{args.fit} has no data ranges (an older fit JSON): give {option}")
        return ranges[key][index]

    radius = args.radius if args.radius is not None else need("--radius", "radius_m")
    if args.mass is not None:
        mass = args.mass
    elif args.density is not None:
        mass = 4.0 / 3.0 * math.pi * radius**3 * args.density
    else:
        mass = need("--mass or --density", "mass_kg")
    if speeds_text:
        speeds = parse_range(speeds_text, "--speeds", 3)
    else:
        speeds = tuple(np.linspace(need("--speeds", "speed_mps", 0), ranges["speed_mps"][2], 3))
    if args.angles:
        angles = parse_range(args.angles, "--angles", 6)
    else:
        lo, hi = need("--angles", "angle_from_normal_deg", 0), ranges["angle_from_normal_deg"][2]
        angles = tuple(np.linspace(lo, min(hi, 85.0), 6))
    return radius, mass, speeds, angles


def cmd_export(args) -> int:
    material, method = parse_material(args.fit)
    radius, mass, speeds, angles = _defaults(args, read_json(args.fit, "export"), args.speeds)
    try:
        x = export_dem(
            material,
            to=args.to,
            radius=radius,
            mass=mass,
            speeds=speeds,
            angles_deg=angles,
            method=method,
        )
    except ValueError as e:
        raise UsageError(str(e)) from None
    print(input_lines(x), end="")
    if args.json:
        atomic_write_json(args.json, export_json(x))
        print(f"wrote {args.json}")
    return EXIT_OK


def cmd_walton(args) -> int:
    material, method = parse_material(args.fit)
    speed_text = None if args.speed is None else repr(args.speed)
    radius, mass, speeds, angles = _defaults(args, read_json(args.fit, "walton"), speed_text)
    speed = float(np.median(speeds))
    try:
        chart = walton_chart(
            material, radius=radius, mass=mass, speed=speed, angles_deg=angles, method=method
        )
    except ValueError as e:
        raise UsageError(str(e)) from None
    print(chart_text(chart, radius, mass, speed), end="")
    return EXIT_OK


def _sphere_options(p) -> None:
    p.add_argument("--radius", type=float, help="[m] (default: the fitted data's median)")
    p.add_argument("--mass", type=float, help="[kg] (default: the fitted data's median)")
    p.add_argument("--density", type=float, help="[kg/m^3] of a solid sphere (instead of --mass)")


def register(sub) -> None:
    p = sub.add_parser(
        "export",
        help="coefficients of a DEM engine's Hertz-Mindlin law (LAMMPS, LIGGGHTS) for a fit",
    )
    p.add_argument("fit", help="the JSON of viscoimpact fit --json (constant moduli)")
    p.add_argument("--to", choices=ENGINES, default="lammps", help="the engine (default lammps)")
    p.add_argument(
        "--speeds", help="LO:HI[:N] [m/s], the centre's speed (default: the fitted data's, N = 3)"
    )
    p.add_argument(
        "--angles",
        help="LO:HI[:N] [deg from the normal] (default: the fitted data's, at most 85, N = 6)",
    )
    _sphere_options(p)
    p.add_argument("--json", metavar="FILE", help="write the export as JSON")
    p.set_defaults(func=cmd_export)
    w = sub.add_parser(
        "walton", help="Walton's e_n, mu and beta_0 of a fit, and his beta(psi) against the model's"
    )
    w.add_argument("fit", help="the JSON of viscoimpact fit --json")
    w.add_argument("--speed", type=float, help="[m/s] (default: the fitted data's median)")
    w.add_argument(
        "--angles", help="A0:A1[:N] [deg from the normal] (default: the fitted data's, N = 6)"
    )
    _sphere_options(w)
    w.set_defaults(func=cmd_walton)
