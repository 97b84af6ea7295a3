"""The hand-written trust-region LM (fitting.LevenbergMarquardt) against optimistix's
LevenbergMarquardt on the fit's own residuals: same data, same start, same parameterization, compile
and run timed separately.

Run: python benchmarks/bench_optimistix.py [--rows 60,1000] [--methods similarity,closed-form]
Needs optimistix (pip install optimistix). Both solvers stop on a relative step below 1e-10.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optimistix as optx  # noqa: E402

import fitting  # noqa: E402
import viscoimpact_jax as vi  # noqa: E402
from fitting._compile.objective import _residuals_at
from fitting._problem.loss import pack_data
from fitting._problem.transforms import Parameterization
from fitting._solver.base import Objective

TRUTH = dict(E_storage=30e6, E_loss=4.5e6, G_storage=12e6, G_loss=3e6, k_p=math.sqrt(2.0))
START = dict(E_storage=20e6, E_loss=2e6, G_storage=7e6, G_loss=1e6, k_p=1.2)
OBSERVABLES = ("restitution", "contact_time", "v_tangential_exit", "spin_exit")


def problem(n, method, seed=0):
    rng = np.random.default_rng(seed)
    R = rng.uniform(0.002, 0.01, n)
    speed, ang = rng.uniform(0.3, 2.5, n), np.deg2rad(rng.uniform(15, 75, n))
    sc = (
        R,
        4 / 3 * np.pi * R**3 * 7800,
        speed * np.sin(ang),
        speed * np.cos(ang),
        rng.uniform(-50, 50, n),
    )
    r = vi.simulate(vi.Material(**TRUTH), vi.Scene(*sc), method=method, throw=False)
    obs = {k: np.asarray(getattr(r, k)) for k in OBSERVABLES}
    sig = {k: 0.02 * np.abs(v) for k, v in obs.items()}
    noisy = {k: v + sig[k] * rng.standard_normal(n) for k, v in obs.items()}
    impacts = fitting.Impacts.from_arrays(*sc, sigma=sig, **noisy)
    param = Parameterization.build({}, None)
    slots = param.all_slots_from_parameters(START)
    base = {s: jnp.asarray(v) for s, v in slots.items()}
    z0 = jnp.asarray([slots[s] for s in param.free])
    return pack_data(impacts, OBSERVABLES), base, z0, param


def timed(fn, *args):
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(*args))
    runs = []
    for _ in range(5):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - t0)
    return compile_s, min(runs), out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--rows", default="60,1000")
    ap.add_argument("--methods", default="similarity,closed-form")
    args = ap.parse_args(argv)
    methods = {
        "similarity": dataclasses.replace(vi.Similarity(), unroll_stages=False),
        "closed-form": vi.ClosedForm(),
    }
    print(
        f"jax {jax.__version__}, optimistix, {os.cpu_count()} CPU cores, float64, 5 free "
        "parameters, 4 observables\n"
    )
    print(
        "| method | rows | solver | compile [s] | run [s] | compile + run [s] | final cost 0.5 sum "
        "r^2 | steps |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for mname in args.methods.split(","):
        method = methods[mname]
        for n in (int(v) for v in args.rows.split(",")):
            data, base, z0, param = problem(n, method)

            def rfun(z, data=data, base=base):
                return jnp.concatenate(_residuals_at(z, base, data, OBSERVABLES, method, param))

            def ours(z):
                objective = Objective(rfun, None, 4 * n)
                out = fitting.LevenbergMarquardt().minimize(objective, z, 1e-10, 500)
                return out.z, out.steps

            def theirs(z):
                sol = optx.least_squares(
                    lambda zz, _: rfun(zz),
                    optx.LevenbergMarquardt(rtol=1e-10, atol=1e-14),
                    z,
                    max_steps=500,
                    throw=False,
                )
                return sol.value, sol.stats["num_steps"]

            for label, fn in (
                ("fitting.LevenbergMarquardt", ours),
                ("optimistix.LevenbergMarquardt", theirs),
            ):
                c, r, (z, steps) = timed(fn, z0)
                cost = 0.5 * float(jnp.sum(rfun(z) ** 2))
                print(
                    f"| {mname} | {n} | {label} | {c:.2f} | {r:.4f} | {c + r:.2f} | {cost:.10g} | "
                    f"{int(steps)} |"
                )


if __name__ == "__main__":
    main()
