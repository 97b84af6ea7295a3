"""Single bounces in the real engines: LAMMPS through its Python module (the ``dem`` extra:
the registry's ``lammps`` with ``mpich``'s MPI runtime) and LIGGGHTS through its ``liggghts``
binary (Debian's package). Each returns the observables of ``fitting._dem.replica.Bounce`` for the
same start: the sphere touches at t = 0, in the lab's convention (normal +z, tangential +x, spin
about +y, so that topspin is positive)."""

from __future__ import annotations

import ctypes
import glob
import math
import os
import shutil
import subprocess
import sys
import tempfile

import numpy as np

from viscoimpact_jax._observables import beta

from .replica import EngineParameters

LAMMPS_INSTALL = "pip install 'viscoimpact-jax[dem]' (the registry's lammps and mpich)"


def _lammps():
    """A new LAMMPS instance (no log, no screen). ``import lammps`` needs libmpi.so.12 loaded
    first: mpich installs it in the environment's lib/, which the dynamic loader does not search.
    ImportError naming the extra where it is not installed."""
    for lib in glob.glob(os.path.join(sys.prefix, "lib", "libmpi.so.12*")):
        ctypes.CDLL(lib, mode=ctypes.RTLD_GLOBAL)
        break
    try:
        import lammps  # the optional dem extra
    except ImportError as e:
        raise ImportError(f"LAMMPS is not installed: {LAMMPS_INSTALL}") from e
    return lammps.lammps(cmdargs=["-log", "none", "-screen", "none"])


def _mindlin(p: EngineParameters) -> str:
    k_t = "NULL" if math.isnan(p.tangential_stiffness) else repr(float(p.tangential_stiffness))
    return (
        f"hertz/material {float(p.youngs_modulus)!r} {float(p.restitution)!r} "
        f"{float(p.poisson)!r} damping coeff_restitution tangential mindlin {k_t} "
        f"{float(p.tangential_damping)!r} {float(p.friction)!r}"
    )


def _lammps_script(p, radius, density, v_normal, v_tangential, spin, dt, pair) -> str:
    common = f"""units si
atom_style sphere
atom_modify map array
boundary p p f
comm_modify vel yes
region box block -1 1 -1 1 -1 1
create_box 1 box
timestep {dt!r}
fix 1 all nve/sphere
"""
    if not pair:
        return (
            common
            + f"""create_atoms 1 single 0 0 {radius!r}
set atom 1 diameter {2 * radius!r} density {density!r}
velocity all set {v_tangential!r} 0 {-v_normal!r}
set atom 1 omega 0 {spin!r} 0
fix 2 all wall/gran granular {_mindlin(p)} zplane 0.0 NULL
variable on equal "z[1] < {radius!r}"
"""
        )
    return (
        common
        + f"""create_atoms 1 single 0 0 {-radius!r}
create_atoms 1 single 0 0 {radius!r}
set atom * diameter {2 * radius!r} density {density!r}
velocity all set 0 0 0
set atom 1 vx {-v_tangential!r} vz {v_normal!r} omega 0 {spin!r} 0
set atom 2 vx {v_tangential!r} vz {-v_normal!r} omega 0 {spin!r} 0
pair_style granular
pair_coeff * * {_mindlin(p)}
neighbor {radius!r} bin
variable on equal "z[2] - z[1] < {2 * radius!r}"
"""
    )


def lammps_bounce(p, radius, mass, v_normal, v_tangential, spin, dt, steps, pair=False) -> dict:
    """One bounce in LAMMPS, run for ``steps`` steps of dt [s] (past the end of contact): the
    observables of ``Bounce`` (contact_time: the steps in contact times dt). ``pair``: two equal
    spheres with opposite velocities (the bounce of atom 2, the one coming down), through
    ``pair_style granular``; else ``fix wall/gran granular``."""
    radius, mass, v_normal, v_tangential, spin, dt = (
        float(x) for x in (radius, mass, v_normal, v_tangential, spin, dt)
    )
    density = mass / (4.0 / 3.0 * math.pi * radius**3)
    L = _lammps()
    try:
        L.commands_string(
            _lammps_script(p, radius, density, v_normal, v_tangential, spin, dt, pair)
        )
        L.command(f"fix count all ave/time 1 {steps} {steps} v_on ave one")
        L.command(f"run {steps}")
        i = 1 if pair else 0
        v, w = L.numpy.extract_atom("v")[i], L.numpy.extract_atom("omega")[i]
        in_contact = L.extract_fix("count", 0, 0) * steps
        return _observables(v[2], v[0], w[1], in_contact * dt, radius, v_normal, v_tangential, spin)
    finally:
        L.close()


def lammps_batch(p, radius, mass, v_normal, v_tangential, spin, dt, steps) -> dict:
    """Many independent bounces on a wall in one LAMMPS run (each sphere far from the others, all
    touching at t = 0): the observables of ``Bounce`` as arrays, one entry per sphere. The arrays
    (radius [m], mass [kg], v_normal, v_tangential [m/s], spin [rad/s]) have one entry per
    sphere."""
    R, m, vn, vt, w = (
        [float(x) for x in np.ravel(a)] for a in (radius, mass, v_normal, v_tangential, spin)
    )
    n, gap = len(R), 4.0 * max(R) + max(abs(v) for v in vt) * dt * steps
    side = int(math.ceil(math.sqrt(n)))
    L = _lammps()
    try:
        half = float(gap * side)
        lines = [
            "units si",
            "atom_style sphere",
            "atom_modify map array",
            "boundary f f f",
            f"region box block {-half!r} {half!r} {-half!r} {half!r} -1 {half!r}",
            "create_box 1 box",
            f"timestep {dt!r}",
        ]
        for i in range(n):
            x, y = float(gap * (i % side - side / 2)), float(gap * (i // side - side / 2))
            density = m[i] / (4.0 / 3.0 * math.pi * R[i] ** 3)
            lines += [
                f"create_atoms 1 single {x!r} {y!r} {R[i]!r}",
                f"set atom {i + 1} diameter {2 * R[i]!r} density {density!r} vx {vt[i]!r} "
                f"vz {-vn[i]!r} omega 0 {w[i]!r} 0",
            ]
        lines += [
            "fix 1 all nve/sphere",
            f"fix 2 all wall/gran granular {_mindlin(p)} zplane 0.0 NULL",
            'variable on atom "z < radius"',
            f"fix count all ave/atom 1 {steps} {steps} v_on",
            f"run {steps}",
        ]
        L.commands_string("\n".join(lines))
        v, om = L.numpy.extract_atom("v")[:n], L.numpy.extract_atom("omega")[:n]
        frac = np.asarray(L.numpy.extract_fix("count", 1, 1))[:n]
        R, vn, vt, w = (np.asarray(a) for a in (R, vn, vt, w))
        return {
            "restitution": v[:, 2] / vn,
            "contact_time": frac * steps * dt,
            "v_tangential_exit": v[:, 0].copy(),
            "spin_exit": om[:, 1].copy(),
            "beta": beta(v[:, 0], om[:, 1], R, vt - R * w, xp=np),
        }
    finally:
        L.close()


def _observables(vz, vx, wy, contact_time, radius, v_normal, v_tangential, spin) -> dict:
    return {
        "restitution": float(vz) / v_normal,
        "contact_time": float(contact_time),
        "v_tangential_exit": float(vx),
        "spin_exit": float(wy),
        "beta": float(beta(float(vx), float(wy), radius, v_tangential - radius * spin, xp=np)),
    }


def liggghts_available() -> bool:
    """Whether the ``liggghts`` binary is on the PATH (Debian's package)."""
    return shutil.which("liggghts") is not None


def _liggghts_script(p, radius, density, v_normal, v_tangential, spin, dt, steps) -> str:
    return f"""atom_style granular
atom_modify map array
boundary p p f
newton off
communicate single vel yes
units si
region box block -1 1 -1 1 0 1 units box
create_box 1 box
neighbor {radius!r} bin
neigh_modify delay 0
fix m1 all property/global youngsModulus peratomtype {float(p.youngs_modulus)!r}
fix m2 all property/global poissonsRatio peratomtype {float(p.poisson)!r}
fix m3 all property/global coefficientRestitution peratomtypepair 1 {float(p.restitution)!r}
fix m4 all property/global coefficientFriction peratomtypepair 1 {float(p.friction)!r}
pair_style gran model hertz tangential history
pair_coeff * *
timestep {dt!r}
fix wall all wall/gran model hertz tangential history primitive type 1 zplane 0.0
create_atoms 1 single 0 0 {radius!r} units box
set atom 1 diameter {2 * radius!r} density {density!r}
velocity all set {v_tangential!r} 0 {-v_normal!r} units box
fix integr all nve/sphere
variable on equal "z[1] < {radius!r}"
compute spin all property/atom omegay
variable vx equal vx[1]
variable vz equal vz[1]
variable wy equal c_spin[1]
fix count all ave/time 1 {steps} {steps} v_on
fix last all ave/time 1 1 {steps} v_vx v_vz v_wy
run {steps}
variable frac equal f_count
variable vx_end equal f_last[1]
variable vz_end equal f_last[2]
variable wy_end equal f_last[3]
print "RESULT ${{vx_end}} ${{vz_end}} ${{wy_end}} ${{frac}}"
"""


def liggghts_bounce(p, radius, mass, v_normal, v_tangential, spin, dt, steps) -> dict:
    """One bounce on a wall in LIGGGHTS (``liggghts`` binary), as ``lammps_bounce``, without
    incoming spin (its ``set`` command has no omega keyword)."""
    if spin != 0:
        raise ValueError("liggghts_bounce starts without spin (LIGGGHTS's set has no omega)")
    radius, mass, v_normal, v_tangential, dt = (
        float(x) for x in (radius, mass, v_normal, v_tangential, dt)
    )
    density = mass / (4.0 / 3.0 * math.pi * radius**3)
    script = _liggghts_script(p, radius, density, v_normal, v_tangential, spin, dt, steps)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "in.bounce")
        with open(path, "w") as f:
            f.write(script)
        out = subprocess.run(
            ["liggghts", "-in", path, "-log", "none", "-echo", "none"],
            cwd=tmp,
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    line = [x for x in out.splitlines() if x.startswith("RESULT")][-1].split()
    vx, vz, wy, frac = (float(v) for v in line[1:5])
    return _observables(vz, vx, wy, frac * steps * dt, radius, v_normal, v_tangential, spin)
