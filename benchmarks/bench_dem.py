"""From a CSV of impacts to a LAMMPS line: the time viscoimpact takes (`viscoimpact fit` then
`viscoimpact export`, whole processes, cold and warm program store) against a brute-force
calibration that runs LAMMPS for every trial (scipy's Nelder-Mead over the LAMMPS law's E*, e, k_t
and x_gamma, each trial one LAMMPS run of every row of the CSV), in the same run. Both results are
scored in LAMMPS against the CSV: chi^2 of the rows' restitution, contact time, exit velocity and
spin with their sigma columns.

Run: python benchmarks/bench_dem.py [--csv data/impacts.csv] [--max-trials 200]  (needs the dem
    extra: pip install '.[dem]')
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402
from scipy.optimize import minimize  # noqa: E402

import fitting  # noqa: E402
from fitting._dem.engines import lammps_batch  # noqa: E402
from fitting._dem.replica import EngineParameters  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OBSERVED = ("restitution", "contact_time", "v_tangential_exit", "spin_exit")


def whole_process(argv, env):
    t0 = time.perf_counter()
    p = subprocess.run(
        [sys.executable, "-m", "fitting.cli", *argv], cwd=ROOT, env=env, capture_output=True
    )
    if p.returncode not in (0, 4):
        raise RuntimeError(p.stderr.decode()[-2000:])
    return time.perf_counter() - t0


def chi2_in_lammps(p, imp, dt, steps):
    """chi^2 of LAMMPS's bounces (one batch run) against the CSV's observations."""
    b = lammps_batch(p, imp.radius, imp.mass, imp.v_normal, imp.v_tangential, imp.spin, dt, steps)
    total = 0.0
    for k in OBSERVED:
        if k in imp.observed:
            r = (b[k] - imp.observed[k]) / imp.sigma[k]
            total += float(np.nansum(r**2))
    return total if math.isfinite(total) else 1e30


def brute_force(imp, dt, steps, max_trials):
    """Nelder-Mead over (ln E*, e, ln k_t, x_gamma) from a generic start, LAMMPS every trial."""
    trace = []

    def objective(z):
        E_star, e, k_t, x_gamma = math.exp(z[0]), z[1], math.exp(z[2]), z[3]
        if not (0.01 < e < 0.999 and 0 <= x_gamma < 20):
            return 1e30
        p = EngineParameters(2 * (1 - 0.09) * E_star, 0.3, e, x_gamma, 1e3, k_t)
        value = chi2_in_lammps(p, imp, dt, steps)
        trace.append((time.perf_counter(), value))
        return value

    z0 = np.array([math.log(1e8), 0.5, math.log(4e7), 1.0])
    t0 = time.perf_counter()
    sol = minimize(objective, z0, method="Nelder-Mead", options={"maxfev": max_trials})
    return sol, time.perf_counter() - t0, [(t - t0, v) for t, v in trace]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--csv", default=os.path.join(ROOT, "data", "impacts.csv"))
    ap.add_argument("--max-trials", type=int, default=200)
    args = ap.parse_args(argv)
    imp = fitting.load_impacts(args.csv)
    tmp = tempfile.mkdtemp(prefix="viscoimpact-bench-dem-")
    env = dict(os.environ, VISCOIMPACT_CACHE_DIR=os.path.join(tmp, "cache"))
    fit_json, export_json = os.path.join(tmp, "fit.json"), os.path.join(tmp, "export.json")
    times = {}
    for state in ("cold", "warm"):
        t_fit = whole_process(["fit", args.csv, "--quiet", "--json", fit_json], env)
        t_export = whole_process(["export", fit_json, "--json", export_json], env)
        times[state] = (t_fit, t_export)
    with open(export_json) as f:
        exported = json.load(f)["parameters"]
    exported = EngineParameters(**{k: float(v) for k, v in exported.items()})
    dt = float(np.nanmin(imp.observed["contact_time"])) / 2000
    steps = int(3 * float(np.nanmax(imp.observed["contact_time"])) / dt)
    ours = chi2_in_lammps(exported, imp, dt, steps)
    sol, t_brute, trace = brute_force(imp, dt, steps, args.max_trials)
    reached = next((t for t, v in trace if v <= ours), None)
    n = imp.n_rows
    print(f"{n} impacts of {args.csv}; LAMMPS step {dt:.3g} s, {steps} steps a run")
    print(f"{'calibration':<58} {'wall [s]':>9} {'LAMMPS runs':>12} {'chi^2 in LAMMPS':>16}")
    for state, (t_fit, t_export) in times.items():
        label = f"viscoimpact fit + export ({state} store: {t_fit:.1f} + {t_export:.1f} s)"
        print(f"{label:<58} {t_fit + t_export:>9.1f} {0:>12d} {ours:>16.4g}")
    label = f"brute force: Nelder-Mead over LAMMPS runs ({sol.nfev} trials)"
    print(f"{label:<58} {t_brute:>9.1f} {sol.nfev:>12d} {sol.fun:>16.4g}")
    when = f"after {reached:.1f} s" if reached is not None else "not within the trials"
    print(f"brute force reached viscoimpact's chi^2 {when}; dof about {4 * n - 4}")


if __name__ == "__main__":
    main()
