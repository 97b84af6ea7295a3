"""The incoming velocity of a CSV row, in the lab's convention (docs/csv.md, "Signs"): the centre of
mass's normal and tangential velocity and the spin, from whichever columns a file gives.

- ``v_normal_mps`` with ``v_tangential_center_mps`` (the centre's tangential velocity), or
  ``speed_mps`` with ``angle_from_normal_deg`` or ``angle_from_surface_deg``.
- ``v_tangential_mps``, the older column, is the centre's velocity where the row has no incoming
  spin (then both conventions agree). With spin it meant the paper's V0y = v_t - R omega, the
  contact point's velocity: such a file is read only with ``convention="paper"`` (``--convention
  paper``), and refused otherwise, so that no file changes meaning silently.
"""

from __future__ import annotations

import numpy as np

from .csv import _fail

CONVENTIONS = ("lab", "paper")
VELOCITY_COLUMNS = {
    "v_normal_mps": "m/s",
    "v_tangential_center_mps": "m/s",
    "v_tangential_mps": "m/s",
    "speed_mps": "m/s",
    "angle_from_normal_deg": "deg",
    "angle_from_surface_deg": "deg",
    "spin_radps": "rad/s",
}
ANGLES = ("angle_from_normal_deg", "angle_from_surface_deg")


def check_velocity_header(path, header, line=1) -> list:
    """The missing or conflicting velocity columns of ``header`` as messages (empty when it is
    complete); DataError for two columns that give the same velocity."""
    have = set(header)
    clashes = [
        ("v_tangential_mps", "v_tangential_center_mps"),
        ("speed_mps", "v_normal_mps"),
        ("speed_mps", "v_tangential_mps"),
        ("speed_mps", "v_tangential_center_mps"),
        ANGLES,
    ]
    for a, b in clashes:
        if a in have and b in have:
            _fail(path, f'row {line}: columns "{a}" and "{b}" give the same velocity: keep one')
    if "speed_mps" in have:
        return [] if have & set(ANGLES) else ["angle_from_normal_deg or angle_from_surface_deg"]
    if have & set(ANGLES):
        _fail(path, f'row {line}: an angle column needs "speed_mps"')
    return [] if "v_normal_mps" in have else ["v_normal_mps (or speed_mps with an angle)"]


def _from_speed(path, col, rows):
    speed = col("speed_mps", positive=True)
    if "angle_from_normal_deg" in col.header:
        theta, name, lo, hi = col("angle_from_normal_deg"), "angle_from_normal_deg", -90.0, 90.0
        v_n, v_t = speed * np.cos(np.deg2rad(theta)), speed * np.sin(np.deg2rad(theta))
    else:
        theta, name, lo, hi = col("angle_from_surface_deg"), "angle_from_surface_deg", 0.0, 180.0
        v_n, v_t = speed * np.sin(np.deg2rad(theta)), speed * np.cos(np.deg2rad(theta))
    bad = ~((theta > lo) & (theta < hi))
    if bad.any():
        i = int(np.argmax(bad))
        _fail(
            path,
            f'row {int(rows[i])}, column "{name}": {theta[i]:g} must lie in ({lo:g}, {hi:g}) deg '
            "(the sphere must approach the surface)",
        )
    return v_n, v_t


def _paper_tangential(path, col, rows, radius, spin, convention):
    """The centre's tangential velocity from ``v_tangential_mps``: itself where the row has no spin
    or under the lab's convention, V0y + R omega under the paper's."""
    v = col("v_tangential_mps")
    if convention == "paper":
        return v + radius * spin
    spinning = spin != 0.0
    if spinning.any():
        i = int(np.argmax(spinning))
        _fail(
            path,
            f'row {int(rows[i])}, column "spin_radps": {spin[i]:g} with "v_tangential_mps", which '
            "means the centre's velocity in the lab's convention and the contact point's (the "
            "paper's V0y = v_t - R omega) in the paper's: give the centre's tangential velocity "
            'as "v_tangential_center_mps" (docs/csv.md), or pass --convention paper to read '
            '"v_tangential_mps" as V0y',
        )
    return v


def velocity_columns(path, col, rows, radius, convention="lab") -> dict:
    """v_normal, v_tangential (the centre's) [m/s] and spin [rad/s] of a frame, in the lab's
    convention. ``col(name, positive=False)``: the validated column (zeros where the header lacks an
    optional one), with ``col.header``; convention: "lab" or "paper" (module docstring)."""
    if convention not in CONVENTIONS:
        raise ValueError(f"convention {convention!r}: choose from {', '.join(CONVENTIONS)}")
    spin = col("spin_radps")
    if "speed_mps" in col.header:
        v_n, v_t = _from_speed(path, col, rows)
    else:
        v_n = col("v_normal_mps", positive=True)
        if "v_tangential_mps" in col.header:
            v_t = _paper_tangential(path, col, rows, radius, spin, convention)
        else:
            v_t = col("v_tangential_center_mps")
    return dict(v_normal=v_n, v_tangential=v_t, spin=spin)
