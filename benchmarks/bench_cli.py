"""Whole-process wall time of `viscoimpact fit`, as a CLI user waits for it, against three baselines
run in the same session: the bare-JAX floor (`python -c "import jax, jax.numpy as jnp;
jnp.zeros(1).block_until_ready()"`), the package's import alone (`python -c "import fitting.cli"`:
the part of every CLI run that no fit setting changes) and a plain scipy script (the numpy closed
form of benchmarks/numpy_model.py plus scipy least_squares) fitting the same file. Each CLI row runs
cold (an empty persistent compilation cache) and then warm (the cache the cold run filled).

Run: python benchmarks/bench_cli.py [--csv data/impacts.csv] [--repeat 2] [--methods
similarity,closed-form,numerical]
    [--optimizers lm]  (lm,lbfgs,optimistix adds each method's fit through optax's L-BFGS and
    optimistix's LevenbergMarquardt: the end-to-end comparison of the solvers, with each row's
    ratio to the default lm in the same cache state)
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
FLOOR = "import jax, jax.numpy as jnp; jnp.zeros(1).block_until_ready()"
IMPORT = "import fitting.cli"
SCIPY_SCRIPT = """
import sys, math, numpy as np
sys.path.insert(0, {here!r}); sys.path.insert(0, {root!r})
from scipy.optimize import least_squares
import numpy_model
from fitting import load_impacts
imp = load_impacts({csv!r})
obs, sig = imp.observed, imp.sigma
scenes = (imp.radius, imp.mass, imp.v_normal, imp.v_tangential, imp.spin)
def resid(z):
    p = (math.exp(z[0]), 1 / 3 / (1 + math.exp(-z[1])), math.exp(z[2]), 1 / (1 + math.exp(-z[3])),
         math.exp(z[4]))
    return numpy_model.weighted_residuals(*p, scenes, obs, sig)
z0 = np.array([math.log(1e7), 0.0, math.log(3e6), -1.4, math.log(1.4)])
ls = least_squares(resid, z0, method="trf", jac="2-point")
print("cost", ls.cost, "status", ls.status)
"""


def wall(cmd, env=None):
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env)
    dt = time.perf_counter() - t0
    if p.returncode not in (0, 3, 4):
        raise RuntimeError(f"{' '.join(cmd)} failed ({p.returncode}): {p.stderr[-2000:]}")
    return dt


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--csv", default="data/impacts.csv")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--methods", default="similarity,closed-form,numerical")
    ap.add_argument("--optimizers", default="lm")
    args = ap.parse_args(argv)
    py = sys.executable
    cli = [py, "-m", "fitting.cli", "fit", args.csv, "--quiet"]
    floor = min(wall([py, "-c", FLOOR]) for _ in range(args.repeat))
    imports = min(wall([py, "-c", IMPORT]) for _ in range(args.repeat))
    scipy_s = min(
        wall([py, "-c", SCIPY_SCRIPT.format(here=HERE, root=ROOT, csv=args.csv)])
        for _ in range(args.repeat)
    )
    rows = [
        ("bare JAX process (floor)", floor, None),
        ("the package's import alone (import fitting.cli)", imports, None),
        ("plain scipy script (numpy closed form + least_squares)", scipy_s, None),
    ]
    times = {}  # (method, optimizer, cache state) -> wall time
    for method in args.methods.split(","):
        for optimizer in args.optimizers.split(","):
            cold, warm = [], []
            flags = ["--method", method] + ([] if optimizer == "lm" else ["--optimizer", optimizer])
            for _ in range(args.repeat):
                cache = tempfile.mkdtemp(prefix="viscoimpact-bench-cache-")
                env = dict(os.environ, VISCOIMPACT_CACHE_DIR=cache)
                try:
                    cold.append(wall(cli + flags, env))
                    warm.append(wall(cli + flags, env))
                finally:
                    shutil.rmtree(cache, ignore_errors=True)
            for state, t in (("cold", min(cold)), ("warm", min(warm))):
                times[(method, optimizer, state)] = t
                label = f"viscoimpact fit {' '.join(flags)}, {state} cache"
                rows.append((label, t, (method, "lm", state)))
    print(f"{args.csv}, best of {args.repeat}, {os.cpu_count()} CPU cores\n")
    print("| process | wall [s] | / bare JAX | / scipy script | / default optimizer (lm) |")
    print("|---|---|---|---|---|")
    for label, t, default in rows:
        ratio = f"{t / times[default]:.1f}x" if default in times else "-"
        print(f"| {label} | {t:.2f} | {t / floor:.1f}x | {t / scipy_s:.1f}x | {ratio} |")


if __name__ == "__main__":
    main()
