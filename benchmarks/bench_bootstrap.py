"""Bootstrap and posterior cost on 1000 impacts (closed form, 4 observables, k_p fixed: 4
parameters).

- fitting.bootstrap(n=1000, kind="cases"): all refits in one compiled, vmapped Levenberg-Marquardt
  program, from the Taylor starts (fitting._sampling.taylor_start), and without them (every refit
  one Gauss-Newton step from the point estimate: ``fitting._sampling.bootstrap.TAYLOR_STARTS =
  False``), and with numpy's BLAS threads left as they are
  (``fitting._sampling.bootstrap.BLAS_THREADS = None``; the default runs it on one thread), each
  the median of --repeat seeds;
- the baseline, in the same run: a loop of scipy.optimize.least_squares refits (trf, 2-point finite
  differences) on the numpy closed form (benchmarks/numpy_model.py), each from the same point
  estimate and with the same convergence test (--xtol on the relative step, default 1e-10; ftol and
  gtol off), on the same resampled rows; timed on the first --scipy-refits resamples and scaled to
  n;
- fitting.sample_posterior on the same 1000 rows (NUTS, 2 chains). Compile time is reported apart:
  the bootstrap's first call less a second call with another seed.

Run: python benchmarks/bench_bootstrap.py [--n-rows 1000] [--n 1000] [--scipy-refits 100] [--samples
500] [--repeat 5]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
import warnings

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
import numpy_model  # noqa: E402

import fitting  # noqa: E402
import fitting._sampling.bootstrap as fb
import viscoimpact_jax as vi  # noqa: E402

TRUTH = dict(E_storage=30e6, E_loss=1.5e6, G_storage=12e6, G_loss=1.2e6, k_p=1.2)
CF = vi.ClosedForm()


def data(n, seed=0):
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
    r = vi.simulate(vi.Material(**TRUTH), vi.Scene(*sc), method=CF, throw=False)
    obs = {k: np.asarray(getattr(r, k)) for k in numpy_model.OBSERVABLES}
    sig = {k: 0.01 * np.abs(v) for k, v in obs.items()}
    return sc, {k: v + sig[k] * rng.standard_normal(n) for k, v in obs.items()}, sig


def scipy_refits(sc, obs, sig, p, m, seed, xtol):
    """m least_squares refits of resampled rows from the point estimate p: seconds and their
    parameters."""
    rng = np.random.default_rng(seed)
    n = sc[0].size
    z0 = np.array(
        [
            math.log(p["E_storage"]),
            math.log(3 * p["E_loss"] / p["E_storage"] / (1 - 3 * p["E_loss"] / p["E_storage"])),
            math.log(p["G_storage"]),
            math.log(p["G_loss"] / p["G_storage"] / (1 - p["G_loss"] / p["G_storage"])),
        ]
    )
    out = []
    t0 = time.perf_counter()
    for _ in range(m):
        rows = rng.integers(0, n, n)
        s = tuple(a[rows] for a in sc)
        o, g = ({k: v[rows] for k, v in d.items()} for d in (obs, sig))

        def resid(z):
            sigm = 1 / (1 + np.exp(-z[[1, 3]]))
            return numpy_model.weighted_residuals(
                np.exp(z[0]), sigm[0] / 3, np.exp(z[2]), sigm[1], 1.2, s, o, g
            )

        ls = least_squares(
            resid, z0, method="trf", jac="2-point", xtol=xtol, ftol=None, gtol=None, max_nfev=300
        )
        out.append(math.exp(ls.x[0]))
    return time.perf_counter() - t0, np.array(out)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--n-rows", type=int, default=1000)
    ap.add_argument("--n", type=int, default=1000, help="bootstrap refits")
    ap.add_argument("--scipy-refits", type=int, default=100)
    ap.add_argument(
        "--samples", type=int, default=500, help="posterior samples per chain (warm-up: half)"
    )
    ap.add_argument(
        "--xtol", type=float, default=1e-10, help="relative step test of every refit, both sides"
    )
    ap.add_argument(
        "--repeat", type=int, default=5, help="timed bootstraps (seeds 1..repeat) of each kind"
    )
    ap.add_argument("--no-posterior", action="store_true")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore", fitting.ClosedFormBiasWarning)
    sc, obs, sig = data(args.n_rows)
    imp = fitting.Impacts.from_arrays(*sc, sigma=sig, **obs)
    res = fitting.fit(imp, method=CF, fix={"k_p": 1.2})
    runs = {}
    variants = {"default": (True, 1), "gauss-newton": (False, 1), "blas": (True, None)}
    for name, (taylor, blas_threads) in variants.items():
        fb.TAYLOR_STARTS, fb.BLAS_THREADS = taylor, blas_threads
        t0 = time.perf_counter()
        fitting.bootstrap(imp, n=args.n, result=res, fix={"k_p": 1.2}, seed=0, xtol=args.xtol)
        first = time.perf_counter() - t0
        times = []
        for seed in range(1, args.repeat + 1):
            t0 = time.perf_counter()
            b = fitting.bootstrap(
                imp, n=args.n, result=res, fix={"k_p": 1.2}, seed=seed, xtol=args.xtol
            )
            times.append(time.perf_counter() - t0)
        runs[name] = (first, times, b, b.diagnostics["refits_in_second_round"])
    fb.TAYLOR_STARTS, fb.BLAS_THREADS = variants["default"]
    sp_s, sp_E = scipy_refits(
        sc, obs, sig, res.parameters, args.scipy_refits, seed=1, xtol=args.xtol
    )
    sp_total = sp_s * args.n / args.scipy_refits
    print(
        f"{args.n_rows} rows, 4 observables, 4 free parameters (k_p fixed), closed form, float64, "
        f"{os.cpu_count()} cores, xtol = {args.xtol:g} for every refit; run: median of "
        f"{args.repeat} seeds\n"
    )
    print("| job | compile [s] | run [s], median (range) | note |")
    print("|---|---|---|---|")
    labels = {
        "default": "Taylor starts (default)",
        "gauss-newton": "one Gauss-Newton step, no Taylor model",
        "blas": "Taylor starts, numpy's BLAS threads left as they are",
    }
    for name, label in labels.items():
        first, times, b, left = runs[name]
        run = float(np.median(times))
        # every variant runs the programs the first one compiled: its first call is timed as a run
        compile_s = f"{first - run:.2f}" if name == "default" else "- (compiled above)"
        print(
            f"| fitting.bootstrap(n={args.n}, cases), {label} | {compile_s} | {run:.3f} "
            f"({min(times):.3f}-{max(times):.3f}) | converged {100 * b.converged_fraction:.1f} %, "
            "std E' = "
            f"{b.std_errors['E_storage']:.4g} Pa, {left} refits unfinished after round 1, "
            f"{b.diagnostics['rounds']} rounds |"
        )
    print(
        f"| scipy least_squares loop, {args.scipy_refits} refits timed, scaled to {args.n} | - | "
        f"{sp_total:.2f} | "
        f"std E' = {np.std(sp_E, ddof=1):.4g} Pa |"
    )
    first, times, _, _ = runs["default"]
    run = float(np.median(times))
    print(
        f"\nbootstrap speed-up over the scipy loop: {sp_total / run:.1f}x after compilation "
        "(median; "
        f"{sp_total / min(times):.1f}x-{sp_total / max(times):.1f}x over the seeds), "
        f"{sp_total / first:.1f}x "
        f"including it; {float(np.median(runs['gauss-newton'][1])) / run:.2f}x over the "
        "Gauss-Newton starts, "
        f"{float(np.median(runs['blas'][1])) / run:.2f}x over numpy's BLAS threads left as they are"
    )
    if args.no_posterior:
        return
    t0 = time.perf_counter()
    post = fitting.sample_posterior(
        imp,
        num_samples=args.samples,
        num_warmup=args.samples // 2,
        chains=2,
        result=res,
        fix={"k_p": 1.2},
    )
    wall = time.perf_counter() - t0
    d = post.diagnostics
    print(
        f"\nposterior (NUTS, 2 chains x {args.samples} samples after {args.samples // 2} warm-up, "
        f"{args.n_rows} rows): {wall:.1f} s wall including compilation; divergences "
        f"{d['divergences']}, "
        f"r_hat max {max(d['r_hat'].values()):.3f}, n_eff min {min(d['n_eff'].values()):.0f}; "
        f"std E' = {post.std_errors['E_storage']:.4g} Pa against Gauss-Newton "
        f"{res.std_errors['E_storage']:.4g} Pa"
    )


if __name__ == "__main__":
    main()
