"""Oblique impacts at one speed: the no-slip model of the paper against the Coulomb stick-slip law.

    python benchmarks/oblique.py [--friction 0.3] [--speed 1.4142] [--plot docs/img/oblique.png]

Sweeps the incidence angle theta from the normal (tan theta = V0y / V0x) for the paper's example
material (docs/model.md) and prints, against psi = tan(theta) / mu (the normalized incidence of Maw,
Barber and Fawcett 1976), the tangential restitution of the centre e_t = y'(end) / V0y, that of the
contact point beta = -v_c(end) / v_c(0) (v_c = y_s', the contact-point velocity), and the
friction-scaled rebound spin omega R / (mu V0x), with mu = inf (no slip) and the given mu side by
side. Timings: the sweep's compile and run, each method's batch once compiled.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import viscoimpact_jax as vi  # noqa: E402
from viscoimpact_jax._example import paper_example


def sweep(friction: float, speed: float, angles_deg: np.ndarray) -> dict:
    """Rebounds of the no-slip and Coulomb versions at each angle: dict name -> (n,) arrays."""
    material, scene = paper_example()
    theta = np.deg2rad(angles_deg)
    scenes = dataclasses.replace(
        scene,
        v_normal=jnp.asarray(speed * np.cos(theta)),
        v_tangential=jnp.asarray(speed * np.sin(theta)),
    )
    method = vi.Numerical(contact_end="force")
    out = {"psi": np.tan(theta) / friction, "theta_deg": angles_deg}
    for label, mu in (("no_slip", math.inf), ("coulomb", friction)):
        run = jax.jit(lambda m, s: vi.simulate(m, s, method, throw=False))
        m = dataclasses.replace(
            material, friction=None if math.isinf(mu) else jnp.full(theta.shape, mu)
        )
        t0 = time.perf_counter()
        r = jax.block_until_ready(run(m, scenes))
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        r = jax.block_until_ready(run(m, scenes))
        out[f"{label}_seconds"] = (first, time.perf_counter() - t0)
        V, Vy, R = np.asarray(scenes.v_normal), np.asarray(scenes.v_tangential), float(scene.radius)
        vt, spin = np.asarray(r.v_tangential_exit), np.asarray(r.spin_exit)
        out[f"{label}_e_t"] = vt / Vy
        out[f"{label}_beta"] = -(vt - R * spin) / Vy  # y_s' = y' - y_phi', y_phi' = R spin
        out[f"{label}_spin"] = spin * R / (friction * V)
        out[f"{label}_sliding"] = np.asarray(r.sliding)
        out[f"{label}_status"] = np.asarray(r.status)
    out["friction_required"] = np.asarray(r.friction_required)
    return out


def table(out: dict) -> str:
    lines = [
        f"{'theta':>6} {'psi':>7} | {'e_t no-slip':>11} {'e_t mu':>8} | {'beta no-slip':>12} "
        f"{'beta mu':>8} | "
        f"{'spin no-slip':>12} {'spin mu':>8} | {'slid':>4} {'mu_req':>7}"
    ]
    for i in range(out["psi"].size):
        lines.append(
            f"{out['theta_deg'][i]:6.1f} {out['psi'][i]:7.3f} | {out['no_slip_e_t'][i]:11.4f} "
            f"{out['coulomb_e_t'][i]:8.4f} | "
            f"{out['no_slip_beta'][i]:12.4f} {out['coulomb_beta'][i]:8.4f} | "
            f"{out['no_slip_spin'][i]:12.4f} "
            f"{out['coulomb_spin'][i]:8.4f} | {'yes' if out['coulomb_sliding'][i] else 'no':>4} "
            f"{out['friction_required'][i]:7.4f}"
        )
    return "\n".join(lines)


def plot(out: dict, friction: float, path: str) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(13, 4))
    panels = (
        ("e_t", "tangential restitution of the centre, y'(end) / V0y"),
        ("beta", "tangential restitution of the contact point, -v_c(end) / v_c(0)"),
        ("spin", "rebound spin, omega R / (mu V0x)"),
    )
    for k, (key, title) in enumerate(panels):
        ax = fig.add_subplot(1, 3, k + 1)
        ax.plot(out["psi"], out[f"no_slip_{key}"], "k--", label="no slip (mu = inf, the paper)")
        ax.plot(out["psi"], out[f"coulomb_{key}"], "C0-", label=f"Coulomb, mu = {friction:g}")
        slid = out["coulomb_sliding"]
        ax.plot(
            out["psi"][slid],
            out[f"coulomb_{key}"][slid],
            "C0o",
            ms=3,
            label="slid before the last phase",
        )
        ax.set_xlabel("psi = tan(theta) / mu")
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
    fig.axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--friction", type=float, default=0.3)
    ap.add_argument("--speed", type=float, default=math.sqrt(2.0), help="impact speed V0 [m/s]")
    ap.add_argument("--angles", type=int, default=24, help="angles from 2 to 80 degrees")
    ap.add_argument("--plot", metavar="PNG")
    args = ap.parse_args()
    out = sweep(args.friction, args.speed, np.linspace(2.0, 80.0, args.angles))
    print(
        f"paper's example material, V0 = {args.speed:g} m/s, Numerical(contact_end='force'), "
        "float64, "
        f"{jax.devices()[0].platform}"
    )
    print(table(out))
    for label in ("no_slip", "coulomb"):
        first, again = out[f"{label}_seconds"]
        print(
            f"{label:8s}: {args.angles} impacts, first call (compile + run) {first:.1f} s, "
            f"compiled {again * 1e3:.1f} ms"
        )
    if args.plot:
        plot(out, args.friction, args.plot)
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
