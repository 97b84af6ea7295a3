"""The export of a fitted material to a DEM engine's Hertz-Mindlin law: the engine's coefficients
that reproduce the viscoimpact model's bounces over a range of speeds and angles, chosen by fitting
the engine's own equations (``fitting._dem.replica``) to the model's predictions, with the mismatch
left and what the engine's law cannot carry."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

import viscoimpact_jax as vi

from .._solver.levenberg_marquardt import LevenbergMarquardt
from .._solver.trust_region import normal_equations
from .replica import Bounce, EngineParameters, bounce

ENGINES = ("lammps", "liggghts")
OBSERVABLES = ("restitution", "contact_time", "v_tangential_exit", "spin_exit", "beta")
STEPS_PER_CONTACT = 4000  # the replica's time step: the shortest contact over this
NO_SLIP_FRICTION = 1e3  # mu for a material fitted without sliding: the engine never reaches it


@dataclasses.dataclass(frozen=True)
class DemExport:
    """Engine coefficients for a material, and how well the engine's law reproduces the model.

    engine: "lammps" or "liggghts"; parameters: ``EngineParameters`` (SI); contact: "wall" (a
    sphere on a wall of the material, as the model's sphere on its half-space); radius [m], mass
    [kg], speeds [m/s] and angles [deg from the normal]: the grid the values were chosen for;
    model, replica: observable -> (speeds, angles) array of the model's and the engine law's
    bounces; mismatch: observable -> the largest difference over the grid (relative for restitution
    and contact time, absolute for beta; for the exit velocity and spin, R omega, over the incoming
    speed); limitations: sentences on what the engine's law cannot carry; dt: the replica's time
    step [s].
    """

    engine: str
    parameters: EngineParameters
    contact: str
    radius: float
    mass: float
    speeds: tuple
    angles: tuple
    model: dict
    replica: dict
    mismatch: dict
    limitations: tuple
    dt: float


def grid_scenes(speeds, angles_deg):
    """(speed, angle) grid arrays [m/s, deg from the normal] and its v_n, v_t [m/s]."""
    V, A = np.meshgrid(np.asarray(speeds, float), np.asarray(angles_deg, float), indexing="ij")
    theta = np.deg2rad(A)
    return V, A, V * np.cos(theta), V * np.sin(theta)


def model_bounces(material, radius, mass, speeds, angles_deg, method=None) -> dict:
    """The viscoimpact model's observables (``OBSERVABLES``) over the grid, without incoming spin:
    beta = -(v_t - R omega)_out / v_t,in."""
    V, A, v_n, v_t = grid_scenes(speeds, angles_deg)
    if method is None:
        friction = material.friction
        method = vi.Similarity() if friction is None or math.isinf(friction) else vi.Numerical()
    r = vi.simulate(material, vi.Scene(radius, mass, v_n, v_t), method=method)
    out = {k: np.asarray(getattr(r, k)) for k in OBSERVABLES[:4]}
    out["beta"] = vi.lab_observable("beta", out, radius, v_n, v_t, 0.0, xp=np)
    return out


def replica_bounces(p, radius, mass, speeds, angles_deg, dt, engine="lammps"):
    """The engine law's ``Bounce`` over the grid (float64 arrays), for ``EngineParameters`` p."""
    _, _, v_n, v_t = grid_scenes(speeds, angles_deg)
    with jax.enable_x64(True):
        b = _replica_grid(
            EngineParameters(*(jnp.float64(x) for x in p)),
            jnp.asarray(v_n),
            jnp.asarray(v_t),
            radius,
            mass,
            dt,
            engine == "liggghts",
        )
        return {k: np.asarray(v) for k, v in b._asdict().items()}


def _replica_grid(p, v_n, v_t, radius, mass, dt, liggghts) -> Bounce:
    max_steps = 50 * STEPS_PER_CONTACT

    def one(vn, vt):
        return bounce(p, radius, mass, vn, vt, 0.0, dt, max_steps, liggghts=liggghts)

    return jax.jit(jax.vmap(jax.vmap(one)))(v_n, v_t)


# the export's coordinates z, unbounded: ln E*, e through a logistic onto (E_MIN, E_MAX), nu
# through tanh onto (NU_MIN, NU_MAX), x_gamma through softplus onto x_gamma > 0, ln k_t
E_MIN, E_MAX = 1e-3, 0.9999
NU_MIN, NU_MAX = -0.99, 0.49


def _natural(z):
    """(E*, e, nu, x_gamma, k_t) of z (module comment above)."""
    e = E_MIN + (E_MAX - E_MIN) * jax.nn.sigmoid(z[1])
    nu = 0.5 * (NU_MIN + NU_MAX) + 0.5 * (NU_MAX - NU_MIN) * jnp.tanh(z[2])
    return jnp.exp(z[0]), e, nu, jax.nn.softplus(z[3]), jnp.exp(z[4])


def _coordinates(E_star, e, nu, x_gamma, k_t) -> np.ndarray:
    """z of natural values (the inverse of ``_natural``; x_gamma = 0 maps to a large negative z)."""
    u = (e - E_MIN) / (E_MAX - E_MIN)
    t = (nu - 0.5 * (NU_MIN + NU_MAX)) / (0.5 * (NU_MAX - NU_MIN))
    x = np.log(np.expm1(np.maximum(x_gamma, 1e-12)))
    return np.array([np.log(E_star), np.log(u / (1 - u)), np.arctanh(t), x, np.log(k_t)])


def _initial_guess(model, radius, mass, speeds):
    """z0 of: E* from the elastic Hertz contact time t_c = 2.87 (m*^2 / (R* E*^2 v))^(1/5) at the
    median speed, e the model's mean restitution, nu = 0.3, x_gamma = 1, k_t = 8 G* at that nu."""
    i = len(speeds) // 2
    t_c, v = float(np.mean(model["contact_time"][i])), float(speeds[i])
    E_star = math.sqrt(2.87**5 * mass**2 / (radius * v * t_c**5))
    e = float(np.clip(np.mean(model["restitution"]), 0.01, 0.99))
    k_t = 8 * 2 * (1 - 0.3**2) * E_star / (4 * (2 - 0.3) * 1.3)
    return _coordinates(E_star, e, 0.3, 1.0, k_t)


def _parameters(z, mu, liggghts):
    """EngineParameters of z: E = 2 (1 - nu^2) E*. LAMMPS takes k_t itself (nu then only converts
    E* to E); LIGGGHTS derives k_t and x_gamma from nu."""
    E_star, e, nu, x_gamma, k_t = _natural(z)
    E = 2 * (1 - nu**2) * E_star
    if liggghts:
        return EngineParameters(E, nu, e, jnp.sqrt(2 * (1 - nu) / (2 - nu)), mu)
    return EngineParameters(E, nu, e, x_gamma, mu, k_t)


def _fit(model, radius, mass, speeds, angles, dt, engine, mu):
    """In two stages, so that the normal bounce is matched whatever the tangential one allows: E*
    and e to the restitution and contact time (which nu, k_t and x_gamma do not change), then k_t
    and x_gamma (LIGGGHTS: nu) to the exit velocity and spin at that E*."""
    V, _, v_n, v_t = grid_scenes(speeds, angles)
    liggghts = engine == "liggghts"
    target = {k: jnp.asarray(model[k]) for k in OBSERVABLES}
    scale = jnp.asarray(V)

    def residuals(z, stage):
        p = _parameters(z, mu, liggghts)
        b = _replica_grid(p, jnp.asarray(v_n), jnp.asarray(v_t), radius, mass, dt, liggghts)
        if stage == 0:
            parts = [
                b.restitution / target["restitution"] - 1.0,
                b.contact_time / target["contact_time"] - 1.0,
            ]
        else:
            parts = [
                (b.v_tangential_exit - target["v_tangential_exit"]) / scale,
                radius * (b.spin_exit - target["spin_exit"]) / scale,
            ]
        return jnp.concatenate([x.ravel() for x in parts])

    z = _initial_guess(model, radius, mass, speeds)
    stages = ([0, 1], [2] if liggghts else [3, 4])
    with jax.enable_x64(True):
        z = _least_squares(residuals, 0, z, stages[0])
        z = _grid_start(residuals, z, liggghts)
        z = _least_squares(residuals, 1, z, stages[1])
        p = _parameters(jnp.asarray(z), mu, liggghts)
        return EngineParameters(*(float(x) for x in p))


def _grid_start(residuals, z, liggghts):
    """The tangential stage's start: the best of a coarse grid of nu (LIGGGHTS), or of k_t and
    x_gamma (LAMMPS), whose residuals have more than one basin."""
    f = jax.jit(jax.vmap(lambda z: jnp.sum(residuals(z, 1) ** 2)))
    E_star, e, nu, _, k_t = (float(v) for v in _natural(jnp.asarray(z)))
    if liggghts:
        grid = [(E_star, e, n, 1.0, k_t) for n in np.linspace(-0.9, 0.45, 8)]
    else:
        grid = [
            (E_star, e, nu, g, k_t * math.exp(d))
            for d in np.linspace(-2.5, 1.0, 8)
            for g in (0.0, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
        ]
    Z = np.stack([_coordinates(*point) for point in grid])
    return Z[int(np.nanargmin(np.asarray(f(jnp.asarray(Z)))))]


def _least_squares(residuals, stage, z, free, max_steps=200):
    """The fit's Levenberg-Marquardt (``fitting.LevenbergMarquardt``, run by the host) over the
    coordinates ``free`` of z, with the replica's forward-mode normal equations (through its while
    loop)."""
    z = jnp.asarray(z)
    index = jnp.asarray(free)

    def part(x):
        return residuals(z.at[index].set(x), stage)

    n = int(part(z[index]).size)
    ev = jax.jit(jax.vmap(lambda x: normal_equations(part, x)[1:]))

    def evaluate_at(X):
        return tuple(np.asarray(a) for a in ev(jnp.asarray(X))), ()

    sol = LevenbergMarquardt().minimize_starts_on_host(
        evaluate_at, np.asarray(z[index])[None], n, 1e-14, max_steps
    )
    return np.asarray(z.at[index].set(jnp.asarray(sol.z[0])))


def _mismatch(model, replica, speeds, radius):
    V = np.asarray(speeds, float)[:, None]
    return {
        "restitution": float(np.max(np.abs(replica["restitution"] / model["restitution"] - 1))),
        "contact_time": float(np.max(np.abs(replica["contact_time"] / model["contact_time"] - 1))),
        "v_tangential_exit": float(
            np.max(np.abs(replica["v_tangential_exit"] - model["v_tangential_exit"]) / V)
        ),
        "spin_exit": float(np.max(radius * np.abs(replica["spin_exit"] - model["spin_exit"]) / V)),
        "beta": float(np.max(np.abs(replica["beta"] - model["beta"]))),
    }


def _limitations(material, model, friction_given) -> tuple:
    notes = []
    e = model["restitution"]
    if float(np.max(e) - np.min(e)) > 1e-3:
        notes.append(
            f"the model's restitution varies over these speeds ({np.min(e):.4g} to "
            f"{np.max(e):.4g}): coeff_restitution is one constant, so the engine keeps e fixed"
        )
    if getattr(material, "rate_dependent", False):
        notes.append(
            "the material's moduli depend on the loading rate: the engine's law has constant "
            "coefficients, chosen for these speeds only (LAMMPS's viscoelastic or tsuji damping "
            "makes e vary with speed, but not as the material's rate law does: export to the "
            "speeds of your run)"
        )
    notes.append(
        "the model's tangential loss (tan_G = G''/G') has no counterpart: the engine damps "
        "sliding in proportion to its normal damping (x_gamma), fitted to the exit velocity and "
        "spin"
    )
    if not friction_given:
        notes.append(
            f"the fit found no sliding (friction = inf): mu = {NO_SLIP_FRICTION:g} keeps the "
            "engine from sliding too"
        )
    return tuple(notes)


def export_dem(
    material, *, to: str = "lammps", radius: float, mass: float, speeds, angles_deg, method=None
) -> DemExport:
    """Engine coefficients (``EngineParameters``) that reproduce ``material``'s bounces of a sphere
    (radius [m], mass [kg]) over ``speeds`` [m/s] and ``angles_deg`` [deg from the normal], without
    incoming spin: the replica of the engine's law (``fitting._dem.replica``) fitted by least
    squares to the model's restitution, contact time, exit velocity and spin. to: "lammps" or
    "liggghts"; the engine's contact is a sphere on a wall of the material (``fix wall/gran``), as
    the model's is a sphere on a half-space; method: the viscoimpact method (default: Similarity,
    or Numerical with stick-slip where the material has a finite friction)."""
    if to not in ENGINES:
        raise ValueError(f"to={to!r}: choose from {', '.join(ENGINES)}")
    speeds, angles = tuple(float(v) for v in speeds), tuple(float(a) for a in angles_deg)
    if min(speeds) <= 0 or not all(0 <= a < 90 for a in angles):
        raise ValueError("speeds must be > 0 and angles in [0, 90) deg from the normal")
    model = model_bounces(material, radius, mass, speeds, angles, method)
    dt = float(np.min(model["contact_time"])) / STEPS_PER_CONTACT
    friction = material.friction
    given = friction is not None and math.isfinite(float(friction))
    mu = float(friction) if given else NO_SLIP_FRICTION
    p = _fit(model, radius, mass, speeds, angles, dt, to, mu)
    replica = replica_bounces(p, radius, mass, speeds, angles, dt, to)
    return DemExport(
        engine=to,
        parameters=p,
        contact="wall",
        radius=float(radius),
        mass=float(mass),
        speeds=speeds,
        angles=angles,
        model=model,
        replica=replica,
        mismatch=_mismatch(model, replica, speeds, radius),
        limitations=_limitations(material, model, given),
        dt=dt,
    )
