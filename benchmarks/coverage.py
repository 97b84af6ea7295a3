"""Calibration of the error bars: 1-sigma and 2-sigma coverage of Gauss-Newton and of the bootstrap
(cases and residuals) over noise draws, at two points:

  example: the paper's worked-example material (E' = 2 MPa, tan_E = tan_G = 0.2, nu = 0.5, k_p =
  sqrt(2)),
      k_p free; 60 impacts of steel balls (R 5-15 mm, 0.5-2 m/s at 15-75 degrees, spin);
  edge: a stiff material (E' = 10 GPa, tan_E = 0.05, G' = 0.4 E', tan_G = 0.2, k_p = 1.2), k_p free:
  the
      contact stays small (x_m / R ~ 1 %), so k_p trades against G' through P_x (Eq. 46).

Closed form for data and fits (so that only the noise differs between draws); 2 % noise with sigma
columns. Coverage: the fraction of (draw, parameter) pairs whose truth lies within +-1 (2) standard
errors (Gauss- Newton; an undetermined parameter, NaN, counts as not covered) or within the 68 % (95
%) percentile interval (bootstrap), or within the posterior's 68 % (95 %) interval (NUTS, with
--posterior N samples per chain, 2 chains, N/2 warm-up; the [bayes] extra). A second row per method
gives the coverage of the two combinations that the data determine at the stiff edge, E' k_p and
tan_E (COMBINATIONS): Gauss-Newton from ``FitResult.combination`` (the log-parameter covariance),
the others from the percentiles of the combination over the samples. Run: python
benchmarks/coverage.py [--draws 100] [--boot 200] [--posterior 0] [--points example,edge]
[--adapt-mass-matrix auto|on|off]
"""

from __future__ import annotations

import argparse
import math
import os
import time
import warnings

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import fitting  # noqa: E402
import viscoimpact_jax as vi  # noqa: E402

CF = vi.ClosedForm()


def points():
    ex = vi.Material.from_poisson(2e6, 0.2, 0.5, 0.2, math.sqrt(2.0))
    E = 10e9
    edge = vi.Material(E, 0.05 * E, 0.4 * E, 0.08 * E, 1.2)
    valley = vi.Material(30e6, 1.5e6, 18e6, 10.8e6, 0.9)
    return {
        "example": (ex, (0.005, 0.015), 7800.0),
        "valley": (valley, (0.002, 0.01), 7800.0),
        "edge": (edge, (0.002, 0.01), 7800.0),
    }


def design(material, radii, density, n=60, seed=7):
    rng = np.random.default_rng(seed)
    R = rng.uniform(*radii, n)
    speed, ang = rng.uniform(0.5, 2.0, n), np.deg2rad(rng.uniform(15, 75, n))
    sc = (
        R,
        4 / 3 * np.pi * R**3 * density,
        speed * np.sin(ang),
        speed * np.cos(ang),
        rng.uniform(-50, 50, n),
    )
    r = vi.simulate(material, vi.Scene(*sc), method=CF, throw=False)
    return sc, {
        k: np.asarray(getattr(r, k))
        for k in ("restitution", "contact_time", "v_tangential_exit", "spin_exit")
    }


# combinations of the parameters as log-linear forms: name -> {parameter: exponent}. At the stiff
# edge the data determine these two and little else (docs/fitting.md, "Calibration").
COMBINATIONS = {
    "E' k_p": {"E_storage": 1.0, "k_p": 1.0},
    "tan_E": {"E_loss": 1.0, "E_storage": -1.0},
}


def _combination(values, form):
    """prod_k values[k]^e_k, for floats or arrays of samples."""
    return math.prod(np.asarray(values[k], float) ** e for k, e in form.items())


def _gauss_newton_combination_se(res, form):
    """The Gauss-Newton standard error of log(combination) (``FitResult.combination``); NaN where
    the data do not determine the combination."""
    value, se = res.combination(form)
    return se / abs(value)


def coverage(material, radii, density, draws, n_boot, n_posterior=0, adapt_mass_matrix=None):
    sc, obs = design(material, radii, density)
    # no slip
    truth = {k: float(getattr(material, k)) for k in fitting.PARAMETERS if k != "friction"}
    kinds = ("cases", "residuals") if n_boot else ()
    names = (
        ("Gauss-Newton",)
        + tuple(f"bootstrap-{k}" for k in kinds)
        + (("posterior-nuts",) if n_posterior else ())
    )
    hits = {m: {1: [], 2: []} for m in names}
    combo_hits = {m: {1: [], 2: []} for m in names}  # the determined combinations (COMBINATIONS)
    flagged = adapted = 0
    for d in range(draws):
        rng = np.random.default_rng(1000 + d)
        sig = {k: 0.02 * np.abs(v) for k, v in obs.items()}
        imp = fitting.Impacts.from_arrays(
            *sc, sigma=sig, **{k: v + sig[k] * rng.standard_normal(v.size) for k, v in obs.items()}
        )
        res = fitting.fit(imp, method=CF)
        boots = {
            f"bootstrap-{kind}": fitting.bootstrap(imp, n=n_boot, kind=kind, result=res, seed=d)
            for kind in kinds
        }
        if n_posterior:
            boots["posterior-nuts"] = fitting.sample_posterior(
                imp,
                num_samples=n_posterior,
                num_warmup=n_posterior // 2,
                chains=2,
                seed=d,
                result=res,
                adapt_mass_matrix=adapt_mass_matrix,
            )
            flagged += bool(boots["posterior-nuts"].diagnostics["warnings"])
            adapted += boots["posterior-nuts"].diagnostics["adapt_mass_matrix"]
        for k, t in truth.items():
            s = res.std_errors[k]
            for z in (1, 2):
                hits["Gauss-Newton"][z].append(
                    bool(abs(res.parameters[k] - t) <= z * s) if math.isfinite(s) else False
                )
            for name, b in boots.items():
                q = b.intervals[k]
                hits[name][1].append(q["p16"] <= t <= q["p84"])
                hits[name][2].append(q["p2.5"] <= t <= q["p97.5"])
        for form in COMBINATIONS.values():
            t = _combination(truth, form)
            se = _gauss_newton_combination_se(res, form)
            off = abs(math.log(_combination(res.parameters, form) / t))
            for z in (1, 2):
                combo_hits["Gauss-Newton"][z].append(
                    bool(off <= z * se) if math.isfinite(se) else False
                )
            for name, b in boots.items():
                v = _combination(b.samples, form)
                combo_hits[name][1].append(bool(np.percentile(v, 16) <= t <= np.percentile(v, 84)))
                combo_hits[name][2].append(
                    bool(np.percentile(v, 2.5) <= t <= np.percentile(v, 97.5))
                )
    if n_posterior:
        print(
            f"<!-- posterior: {flagged} of {draws} draws warned (fitting.PosteriorWarning); the "
            "warm-up re-estimated "
            f"the mass matrix in {adapted} -->"
        )
    return (
        {m: (float(np.mean(h[1])), float(np.mean(h[2]))) for m, h in hits.items()},
        {m: (float(np.mean(h[1])), float(np.mean(h[2]))) for m, h in combo_hits.items()},
    )


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--draws", type=int, default=100)
    ap.add_argument("--boot", type=int, default=200)
    ap.add_argument(
        "--posterior", type=int, default=0, help="NUTS samples per chain (0: no posterior)"
    )
    ap.add_argument("--points", default="example,edge")
    ap.add_argument(
        "--adapt-mass-matrix",
        default="auto",
        choices=("auto", "on", "off"),
        help="sample_posterior's adapt_mass_matrix: None (auto, its default), True or False",
    )
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore", fitting.ClosedFormBiasWarning)
    warnings.simplefilter("ignore", fitting.PosteriorWarning)  # counted per point instead
    print(
        f"{args.draws} noise draws of 60 impacts, 2 % noise, closed form, {args.boot} bootstrap "
        "refits per draw, "
        f"{os.cpu_count()} cores; nominal coverage 0.683 (1 sigma) and 0.954 (2 sigma)\n"
    )
    print("| point | error bars | 1-sigma coverage | 2-sigma coverage |")
    print("|---|---|---|---|")
    for name, (material, radii, density) in points().items():
        if name not in args.points.split(","):
            continue
        t0 = time.perf_counter()
        params, combos = coverage(
            material,
            radii,
            density,
            args.draws,
            args.boot,
            args.posterior,
            {"auto": None, "on": True, "off": False}[args.adapt_mass_matrix],
        )
        for method, (c1, c2) in params.items():
            print(f"| {name} | {method} | {c1:.3f} | {c2:.3f} |")
        for method, (c1, c2) in combos.items():
            print(f"| {name}, {' and '.join(COMBINATIONS)} | {method} | {c1:.3f} | {c2:.3f} |")
        print(f"<!-- {name}: {time.perf_counter() - t0:.0f} s -->")


if __name__ == "__main__":
    main()
