"""Posterior sampling of the constant-modulus fit with NUTS (numpyro, the optional ``[bayes]``
extra).

numpyro was picked over blackjax: it ships the warm-up (step size and mass matrix adaptation) in its
NUTS kernel, the model's transforms to unconstrained coordinates, and the diagnostics (split r_hat,
effective sample size) that a user needs to judge the samples; with blackjax those would be
hand-written here. The chains run in one jitted program of numpyro's functional kernel
(``_run_chains``) rather than its ``MCMC`` driver, which compiles afresh in every call
(docs/fitting.md).

Likelihood: Gaussian in the weighted residuals of the fit (``fitting._problem.loss``): with sigma
    columns,
-0.5 sum r^2; for an observable without, its residuals (scaled by the column's RMS) get a noise
scale s_j of their own, sampled with the rest: -0.5 sum (r / s_j)^2 - n_j log s_j. Priors (the
default, ``PRIOR_BOUNDS``): log-uniform over the validity domain, E', G' over 1e3-1e12 Pa, tan_E
over 1e-4-1/3, tan_G over 1e-4-1, k_p over 0.1-10, each s_j over 1e-3-1e3; ``priors`` replaces any
of them by (low, high) bounds.
"""

from __future__ import annotations

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from viscoimpact_jax._io import atomic_path

from .._compile.optimum import _parameters_jit
from .._compile.variants import for_derivatives
from .._fit import _Problem, fit
from .._problem.errors import FitInputError
from .._problem.transforms import PARAMETERS
from .._uncertainty import covariance as _covariance
from .chains import (
    SLOT_PRIOR,
    _ChainSpec,
    _initial_mass,
    _inside,
    _linearized,
    _noise_start,
    _numpyro,
    _run_chains,
    _slot_from_log,
)
from .intervals import fitted_friction_unsupported, summarize

PRIOR_BOUNDS = {
    "E_storage": (1e3, 1e12),
    "tan_E": (1e-4, 1.0 / 3.0),
    "G_storage": (1e3, 1e12),
    "tan_G": (1e-4, 1.0),
    "k_p": (0.1, 10.0),
    "noise_scale": (1e-3, 1e3),
}


# Vehtari et al. (2021), "Rank-normalization, folding, and localization", Bayesian Analysis
R_HAT_MAX = 1.01
N_EFF_MIN = 100


class PosteriorWarning(UserWarning):
    """NUTS samples that do not describe the posterior: chains that have not mixed, too few
    effective samples, or divergent transitions."""


def sampler_warnings(d) -> list:
    """What makes the posterior's intervals untrustworthy, from the diagnostics of
    ``sample_posterior``."""
    out = []
    bad = {k: v for k, v in d["r_hat"].items() if not v <= R_HAT_MAX}
    if bad:
        worst = max(bad, key=bad.get)
        out.append(
            f"the chains have not mixed: r_hat {bad[worst]:.3f} > {R_HAT_MAX} for {worst} "
            f"({', '.join(sorted(bad))}); the posterior may have several modes or a ridge the "
            "chains did "
            "not cross. Run more warm-up and samples, or fix a parameter the data do not determine"
        )
    low = {k: v for k, v in d["n_eff"].items() if not v >= N_EFF_MIN}
    if low:
        worst = min(low, key=low.get)
        out.append(
            f"too few effective samples: n_eff {low[worst]:.0f} < {N_EFF_MIN} for {worst}; "
            "the intervals' tails are noise. Take more samples"
        )
    if d["divergences"]:
        out.append(
            f"{d['divergences']} divergent transitions: the sampler skipped regions of high "
            "curvature, "
            "so the intervals may miss them"
        )
    return out


def sample_posterior(
    impacts,
    *,
    num_samples: int = 1000,
    num_warmup: int = 500,
    chains: int = 2,
    seed: int = 0,
    method=None,
    fix=None,
    tie_poisson=None,
    priors=None,
    result=None,
    adapt_mass_matrix: bool | None = None,
):
    """NUTS samples of the fit's posterior (numpyro, ``[bayes]`` extra); the module docstring gives
    the likelihood and the default priors.

    Args:
        impacts: ``fitting.Impacts``. num_samples, num_warmup: per chain. chains: run vectorized on
            one device.
        seed: the sampler's seed. method: as ``fitting.fit`` (default Similarity; it must support
            reverse mode).
        fix: as ``fitting.fit``.
        tie_poisson: as ``fitting.fit``.
        priors: name -> (low, high) of a log-uniform prior, for E_storage, tan_E, G_storage, tan_G,
            k_p, noise_scale.
        result: the ``FitResult`` whose optimum starts the chains.
        adapt_mass_matrix: re-estimate the mass matrix from the warm-up draws (numpyro's windowed
            adaptation).
            False: the chains keep the prior-regularized Gauss–Newton one and adapt the step size
                only. None
            (default): True where the fit's identifiability report names a combination the data do
            not determine, else False. Where the data determine every parameter the Gauss–Newton
            matrix describes the posterior, and the re-estimate from a short warm-up only adds noise
            (on 200 such rows, 2 chains of 500 after 250 warm-up, it lowered n_eff of tan_E from 750
            to 23). Along an undetermined ridge it does not, and the re-estimate reaches further
            (``benchmarks/coverage.py``'s stiff edge: 1-sigma coverage 0.280 against 0.093;
            docs/fitting.md).
    Returns ``Intervals`` (method "posterior-nuts") with diagnostics: r_hat and n_eff per sampled
    parameter, the number of divergent transitions.
    """
    _numpyro()  # a clear ImportError with the pip command when the extra is missing
    for name, value, low in (
        ("num_samples", num_samples, 2),
        ("num_warmup", num_warmup, 0),
        ("chains", chains, 1),
    ):
        if not (isinstance(value, int) and value >= low):
            raise FitInputError(f"{name} = {value!r} must be an integer >= {low}")

    res = result or fit(impacts, method=method, fix=fix, tie_poisson=tie_poisson)

    fitted_friction_unsupported(res, "sample_posterior")
    method = for_derivatives(res.method, impacts.n_rows)
    if not method.reverse_mode:
        raise FitInputError(
            "NUTS needs reverse-mode gradients: use method=Similarity() or ClosedForm()"
        )
    pr = _Problem.build(
        impacts, fix, tie_poisson, dict(res.parameters), constraints=res.constraints
    )
    pr = pr.holding({h["slot"]: h["z"] for h in res.held.values()})
    bounds = _prior_bounds(priors, pr.param.k_p_bounds)
    sigma_given = tuple(impacts.sigma.get(o) is not None for o in pr.observables)
    p = res.parameters
    start = {
        "E_storage": p["E_storage"],
        "tan_E": p["E_loss"] / p["E_storage"],
        "G_storage": p["G_storage"],
        "tan_G": p["G_loss"] / p["G_storage"],
        "k_p": p["k_p"],
    }
    init = {
        SLOT_PRIOR[s]: _inside(math.log(start[SLOT_PRIOR[s]]), bounds[SLOT_PRIOR[s]])
        for s in pr.param.free
    }
    r, J = _linearized(pr, init, method)
    n_obs = np.sum(np.asarray(pr.data["mask"]), axis=1).astype(np.float64)
    init.update(_noise_start(r, n_obs, pr, sigma_given, bounds))
    sites, inverse_mass = _initial_mass(pr, sigma_given, bounds, init, J, n_obs)
    if adapt_mass_matrix is None:
        adapt_mass_matrix = bool(res.identifiability.undetermined_combinations)
    spec = _ChainSpec(
        pr.observables,
        method,
        pr.param,
        sigma_given,
        tuple(sorted(bounds.items())),
        sites,
        num_warmup,
        num_samples,
        adapt_mass_matrix,
    )
    keys = jax.random.split(jax.random.PRNGKey(seed), chains)
    init_values = {k: jnp.asarray(v, pr.z0.dtype) for k, v in init.items()}
    grouped, diverging = jax.device_get(
        _run_chains(keys, init_values, inverse_mass, pr.base, pr.data, spec=spec)
    )
    samples = _samples(grouped, pr, res)
    diagnostics = _diagnostics(grouped, diverging, chains, num_warmup, num_samples)
    diagnostics["adapt_mass_matrix"] = adapt_mass_matrix
    diagnostics["warnings"] = sampler_warnings(diagnostics) + _noise_from_prior(
        pr, sigma_given, n_obs, res
    )
    for w in diagnostics["warnings"]:
        warnings.warn(w, PosteriorWarning, stacklevel=2)
    return summarize(samples, "posterior-nuts", chains * num_samples, 1.0, diagnostics)


def _noise_from_prior(pr, sigma_given, n_obs, res) -> list:
    """The warning that the noise scales, and so the intervals, follow their prior where the data
    leave no degree of freedom to estimate them (``_covariance.unknown_noise``)."""
    n_fitted = len(pr.param.free) - len(res.held)
    why = _covariance.unknown_noise(pr.observables, sigma_given, int(n_obs.sum()), n_fitted)
    return [f"the noise scales follow their prior, and so do the intervals: {why}"] if why else []


def _prior_bounds(priors, k_p_bounds) -> dict:
    """The log-uniform priors' (low, high): the defaults, the user's, and k_p within the fit's
    bounds of k_p unless the user gave its prior."""
    bounds = {**PRIOR_BOUNDS, **(priors or {})}
    unknown = set(priors or {}) - set(PRIOR_BOUNDS)
    if unknown:
        raise FitInputError(f"unknown prior(s) {sorted(unknown)}; use {', '.join(PRIOR_BOUNDS)}")
    if k_p_bounds is not None and "k_p" not in (priors or {}):
        low, high = bounds["k_p"]
        bounds["k_p"] = (max(low, k_p_bounds[0]), min(high, k_p_bounds[1]))
    return bounds


def _samples(grouped, pr, res) -> dict:
    """The chains' draws of the sampled sites as parameter samples (float64), through the fit's
    parameterization."""
    flat = {k: np.asarray(v).reshape(-1) for k, v in grouped.items()}
    Z = np.stack(
        [
            np.asarray(_slot_from_log(s, jnp.asarray(flat[SLOT_PRIOR[s]]), pr.param.k_p_bounds))
            for s in pr.param.free
        ],
        axis=-1,
    )
    params = jax.device_get(_parameters_jit(jnp.asarray(Z, pr.z0.dtype), pr.base, param=pr.param))
    return {k: np.asarray(params[k], dtype=np.float64) for k in PARAMETERS if k in res.parameters}


def _diagnostics(grouped, diverging, chains, num_warmup, num_samples) -> dict:
    """r_hat and n_eff per sampled site (numpyro's summary), the divergences and the run's sizes."""
    # numpyro: the optional bayes extra
    from numpyro.diagnostics import summary

    stats = summary({k: np.asarray(v) for k, v in grouped.items()}, group_by_chain=True)
    return {
        "r_hat": {k: float(v["r_hat"]) for k, v in stats.items()},
        "n_eff": {k: float(v["n_eff"]) for k, v in stats.items()},
        "divergences": int(np.sum(diverging)),
        "chains": chains,
        "num_warmup": num_warmup,
        "num_samples": num_samples,
    }


def corner_plot(intervals, path) -> None:
    """Histograms and pairwise scatter of the log-parameters that vary in the samples; written
    atomically."""
    # matplotlib when a figure is drawn: its import would cost every run
    from matplotlib.figure import Figure

    names = [
        k
        for k in PARAMETERS
        if k in intervals.samples
        and np.ptp(intervals.samples[k]) > 1e-12 * abs(np.median(intervals.samples[k]))
    ]
    k = len(names)
    fig = Figure(figsize=(2.2 * k, 2.2 * k), layout="constrained")
    axes = np.atleast_2d(fig.subplots(k, k, squeeze=False))
    logs = {n: np.log10(intervals.samples[n]) for n in names}
    for i, a in enumerate(names):
        for j, b in enumerate(names):
            ax = axes[i, j]
            if j > i:
                ax.set_axis_off()
            elif i == j:
                ax.hist(logs[a], bins=40, color="0.3")
            else:
                ax.plot(logs[b], logs[a], ",", color="0.2", alpha=0.5)
            if i == k - 1:
                ax.set_xlabel(f"log10 {b}")
            if j == 0 and i > 0:
                ax.set_ylabel(f"log10 {a}")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
