"""Fit of 1000 impacts (5 parameters, closed form): fitting.fit (jitted optax L-BFGS, and the jitted
fitting.LevenbergMarquardt) against scipy.optimize.least_squares on the numpy model with
finite-difference Jacobians, same data, same process.

Run: python benchmarks/bench_fit.py [--n 1000] python benchmarks/bench_fit.py --models [--n 60]: one
    row per rate-dependent material model (fitting.fit_rate_model on Zener rebounds over 0.1-10 m/s,
    Similarity), the constant fit as baseline.
Compile and run times are reported separately (run: the best of 10 calls after the first; scipy: the
best of 10; this 2-core machine's timings scatter by up to 1.5x between runs); the scipy fit is
stopped at (or below) the same cost.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
import numpy_model  # noqa: E402

import fitting  # noqa: E402
import viscoimpact_jax as vi  # noqa: E402

TRUTH = dict(E_storage=30e6, E_loss=4.5e6, G_storage=10e6, G_loss=2.5e6, k_p=math.sqrt(2.0))


def data(n, seed=0, method=None):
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
    obs = {
        k: np.asarray(getattr(r, k))
        for k in ("restitution", "contact_time", "v_tangential_exit", "spin_exit")
    }
    sig = {k: 0.02 * np.abs(v) for k, v in obs.items()}
    noisy = {k: v + sig[k] * rng.standard_normal(n) for k, v in obs.items()}
    return sc, noisy, sig


def _timed(fn, repeat):
    """(compile [s] = first call - best later call, best run [s], result)."""
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        res = fn()
        runs.append(time.perf_counter() - t0)
    return first - min(runs), min(runs), res


def rate_models(n, repeat):
    """Compile and run time of a fit of each material model to the same n Zener rebounds (2 % noise,
    k_p fixed, tie_poisson 0.5, restitution and contact time), with the constant-modulus fit as the
    baseline."""
    truth = vi.Zener(20e6, 32e6, 3e-4, 1.2, tie_poisson=0.5)
    v = np.geomspace(0.1, 10.0, n)
    R = 0.01
    mass = 4 / 3 * np.pi * R**3 * 1200.0
    r = vi.simulate(truth, vi.Scene(R, mass, v), method=vi.Similarity(), tangential=False)
    rng = np.random.default_rng(0)
    e, t = np.asarray(r.restitution), np.asarray(r.contact_time)
    imp = fitting.Impacts.from_arrays(
        np.full(n, R),
        np.full(n, mass),
        v,
        restitution=e * (1 + 0.02 * rng.standard_normal(n)),
        contact_time=t * (1 + 0.02 * rng.standard_normal(n)),
        sigma={"restitution": 0.02 * e, "contact_time": 0.02 * t},
    )
    kw = dict(fix={"k_p": 1.2}, tie_poisson=0.5)
    print(
        f"n = {n} Zener rebounds (Similarity data and fits, float64, {os.cpu_count()} cores); run: "
        "the best "
        f"of {repeat} after the first call; compile = first - run\n"
    )
    print("| model | compile [s] | run [s] | chi^2/dof | BIC |")
    print("|---|---|---|---|---|")
    c, run_s, res = _timed(lambda: fitting.fit(imp, **kw), repeat)
    print(
        f"| constant (fitting.fit, the baseline) | {c:.2f} | {run_s:.3f} | "
        f"{res.goodness.chi2_per_dof:.3g} | - |"
    )
    base = res
    for name, cls in (
        ("kelvin-voigt", vi.KelvinVoigt),
        ("zener", vi.Zener),
        ("fractional-zener", vi.FractionalZener),
        ("prony:3", vi.Prony),
    ):
        extra = {"n_taus": 3} if cls is vi.Prony else {}
        c, run_s, res = _timed(
            lambda: fitting.fit_rate_model(imp, cls, constant_fit=base, **kw, **extra), repeat
        )
        print(
            f"| {name} (fit_rate_model from the constant fit) | {c:.2f} | {run_s:.3f} | "
            f"{res.goodness.chi2_per_dof:.3g} | {res.bic:.5g} |"
        )


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=None, help="rows (default 1000; 60 with --models)")
    ap.add_argument(
        "--models", action="store_true", help="the rate-dependent material models instead"
    )
    ap.add_argument(
        "--method",
        default="closed-form",
        choices=("closed-form", "similarity"),
        help="the model of the data and of every jax fit (scipy always fits the numpy closed form, "
        "so "
        "its row is a baseline of speed, not of cost, for similarity)",
    )
    ap.add_argument("--repeat", type=int, default=10)
    args = ap.parse_args(argv)
    if args.models:
        return rate_models(args.n or 60, min(args.repeat, 5))
    args.n = args.n or 1000
    method = vi.ClosedForm() if args.method == "closed-form" else vi.Similarity()
    sc, obs, sig = data(args.n, method=method)
    impacts = fitting.Impacts.from_arrays(*sc, sigma=sig, **obs)
    init = dict(E_storage=20e6, E_loss=2e6, G_storage=7e6, G_loss=1e6, k_p=1.2)

    timings = {}
    lm = fitting.LevenbergMarquardt()
    lbfgs = fitting.LBFGS()
    variants = (
        ("local", dict(globalize=False, optimizer=lbfgs)),
        ("default", dict(optimizer=lbfgs)),
        ("local LM", dict(globalize=False, optimizer=lm)),
        ("default LM", dict(optimizer=lm)),
    )
    if args.method == "similarity":  # L-BFGS through Similarity takes minutes per fit (README)
        variants = variants[2:]
    for label, kw in variants:
        t0 = time.perf_counter()
        fitting.fit(impacts, init=init, method=method, **kw)
        first_s = time.perf_counter() - t0
        runs = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            res = fitting.fit(impacts, init=init, method=method, **kw)
            runs.append(time.perf_counter() - t0)
        timings[label] = (first_s - min(runs), min(runs), res)
    res = timings[next(iter(timings))][2]
    n_res = 4 * args.n  # cost = 0.5 * sum r^2 = loss * n_res

    # scipy: same residuals (r = (pred - obs) / sigma), same parameterization (log moduli, logit
    # tangents)
    sigm = lambda u: 1 / (1 + np.exp(-u))  # noqa: E731

    def resid(z):
        return numpy_model.weighted_residuals(
            np.exp(z[0]), sigm(z[1]) / 3, np.exp(z[2]), sigm(z[3]), np.exp(z[4]), sc, obs, sig
        )

    logit = lambda u: math.log(u / (1 - u))  # noqa: E731
    z0 = np.array(
        [
            math.log(init["E_storage"]),
            logit(3 * init["E_loss"] / init["E_storage"]),
            math.log(init["G_storage"]),
            logit(init["G_loss"] / init["G_storage"]),
            math.log(init["k_p"]),
        ]
    )
    scipy_runs = []
    for _ in range(10):  # the best of 10, as for the jax variants after their compiling call
        t0 = time.perf_counter()
        ls = least_squares(
            resid,
            z0,
            method="trf",
            jac="2-point",
            xtol=1e-15,
            ftol=1e-15,
            gtol=1e-15,
            max_nfev=2000,
        )
        scipy_runs.append(time.perf_counter() - t0)
    scipy_s = min(scipy_runs)
    scipy_cost = ls.cost
    print(
        f"n = {args.n} impacts, 4 observables, 5 parameters, {args.method}, float64, "
        f"{os.cpu_count()} cores\n"
    )
    print("| solver | compile [s] | run [s] | final cost 0.5*sum r^2 | steps / nfev |")
    print("|---|---|---|---|---|")
    labels = {
        "local": "fitting.fit(globalize=False, optimizer=LBFGS()): one local L-BFGS fit, jitted",
        "default": "fitting.fit(optimizer=LBFGS()) (globalized start, ~15 local L-BFGS fits)",
        "local LM": "fitting.fit(globalize=False) (LevenbergMarquardt), jitted",
        "default LM": "fitting.fit() (default: LevenbergMarquardt, globalized start)",
    }
    labels = {k: v for k, v in labels.items() if k in timings}
    for key, text in labels.items():
        c, r_s, rr = timings[key]
        print(f"| {text} | {c:.2f} | {r_s:.4f} | {rr.loss * n_res:.10g} | {rr.n_steps} |")
    print(
        f"| scipy least_squares (trf, 2-point FD) | - | {scipy_s:.4f} | {scipy_cost:.10g} | "
        f"{ls.nfev} (+{ls.nfev * 5} FD evals) |"
    )
    print()
    for key in labels:
        c, r_s, rr = timings[key]
        print(
            f"{key:>10}: scipy / jax run time = {scipy_s / r_s:.2f}x after compilation, "
            f"{scipy_s / (r_s + c):.3f}x "
            "including it; cost difference (jax - scipy) / scipy = "
            f"{(rr.loss * n_res - scipy_cost) / scipy_cost:.2e}"
        )
    print("parameters:", {k: f"{v:.6g}" for k, v in res.parameters.items()})


if __name__ == "__main__":
    main()
