"""Posterior sampling of the constant-modulus fit with NUTS (numpyro, the optional ``[bayes]`` extra).

numpyro was picked over blackjax: it ships the warm-up (step size and mass matrix adaptation), several chains,
and the diagnostics (split r_hat, effective sample size, divergences) that a user needs to judge the samples;
with blackjax those would be hand-written here.

Likelihood: Gaussian in the weighted residuals of the fit (``fitting._loss``): with sigma columns,
-0.5 sum r^2; for an observable without, its residuals (scaled by the column's RMS) get a noise scale s_j of
their own, sampled with the rest: -0.5 sum (r / s_j)^2 - n_j log s_j. Priors (the default, ``PRIOR_BOUNDS``):
log-uniform over the validity domain, E', G' over 1e3-1e12 Pa, tan_E over 1e-4-1/3, tan_G over 1e-4-1,
k_p over 0.1-10, each s_j over 1e-3-1e3; ``priors`` replaces any of them by (low, high) bounds.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from ._bootstrap import summarise
from ._programs import _parameters_jit, _residuals_at
from ._transforms import PARAMETERS, TAN_MAX

PRIOR_BOUNDS = {"E_storage": (1e3, 1e12), "tan_E": (1e-4, 1.0 / 3.0), "G_storage": (1e3, 1e12),
                "tan_G": (1e-4, 1.0), "k_p": (0.1, 10.0), "noise_scale": (1e-3, 1e3)}
SLOT_PRIOR = {"log_E": "E_storage", "logit_tan_E": "tan_E", "log_G": "G_storage", "logit_tan_G": "tan_G",
              "log_k_p": "k_p"}
INSTALL = "pip install 'viscoimpact-jax[bayes]'  (or: pip install numpyro)"


def _numpyro():
    try:
        import numpyro
    except ImportError:
        raise ImportError(f"the posterior sampler needs numpyro: {INSTALL}") from None
    return numpyro


def _slot_from_log(slot, u):
    """z of a slot from u = log(parameter) (log modulus, log tangent or log k_p)."""
    if slot.startswith("logit_tan_"):
        t = jnp.exp(u) / TAN_MAX[slot[-1]]
        return jnp.log(t) - jnp.log1p(-t)
    return u


def _model(base, data, observables, method, param, sigma_given, bounds):
    numpyro = _numpyro()
    import numpyro.distributions as dist

    z = []
    for slot in param.free:
        lo, hi = bounds[SLOT_PRIOR[slot]]
        hi = hi * (1 - 1e-9) if slot.startswith("logit_tan_") else hi  # the tangent's bound is open
        u = numpyro.sample(SLOT_PRIOR[slot], dist.Uniform(math.log(lo), math.log(hi)))
        z.append(_slot_from_log(slot, u))
    z = jnp.stack(z)
    r = _residuals_at(z, base, data, observables, method, param)
    for j, o in enumerate(observables):
        if sigma_given[j]:
            numpyro.factor(f"loglik_{o}", -0.5 * jnp.sum(r[j] ** 2))
        else:
            lo, hi = bounds["noise_scale"]
            log_s = numpyro.sample(f"log_noise_{o}", dist.Uniform(math.log(lo), math.log(hi)))
            n_j = jnp.sum(data["mask"][j])
            numpyro.factor(f"loglik_{o}", -0.5 * jnp.sum(r[j] ** 2) * jnp.exp(-2 * log_s) - n_j * log_s)


def sample_posterior(impacts, *, num_samples: int = 1000, num_warmup: int = 500, chains: int = 2, seed: int = 0,
                     method=None, fix=None, tie_poisson=None, priors=None, result=None):
    """NUTS samples of the fit's posterior (numpyro, ``[bayes]`` extra); the module docstring gives the
    likelihood and the default priors.

    Args:
        impacts: ``fitting.Impacts``. num_samples, num_warmup: per chain. chains: run vectorized on one device.
        seed: the sampler's seed. method: as ``fitting.fit`` (default Similarity; it must support reverse mode).
        fix: as ``fitting.fit``.
        tie_poisson: as ``fitting.fit``.
        priors: name -> (low, high) of a log-uniform prior, for E_storage, tan_E, G_storage, tan_G, k_p,
            noise_scale.
        result: the ``FitResult`` whose optimum starts the chains.
    Returns ``Intervals`` (method "posterior-nuts") with diagnostics: r_hat and n_eff per sampled parameter,
    the number of divergent transitions.
    """
    _numpyro()  # a clear ImportError with the pip command when the extra is missing
    from numpyro.diagnostics import summary
    from numpyro.infer import MCMC, NUTS, init_to_value

    from ._fit import _Problem, fit

    res = result or fit(impacts, method=method, fix=fix, tie_poisson=tie_poisson)
    from ._bootstrap import fitted_friction_unsupported

    fitted_friction_unsupported(res, "sample_posterior")
    method = res.method.for_derivatives()
    if not method.reverse_mode:
        raise ValueError("NUTS needs reverse-mode gradients: use method=Similarity() or ClosedForm()")
    bounds = {**PRIOR_BOUNDS, **(priors or {})}
    unknown = set(priors or {}) - set(PRIOR_BOUNDS)
    if unknown:
        raise ValueError(f"unknown prior(s) {sorted(unknown)}; use {', '.join(PRIOR_BOUNDS)}")
    pr = _Problem.build(impacts, fix, tie_poisson, dict(res.parameters))
    sigma_given = tuple(impacts.sigma.get(o) is not None for o in pr.observables)
    p = res.parameters
    start = {"E_storage": p["E_storage"], "tan_E": p["E_loss"] / p["E_storage"], "G_storage": p["G_storage"],
             "tan_G": p["G_loss"] / p["G_storage"], "k_p": p["k_p"]}
    init = {SLOT_PRIOR[s]: math.log(min(max(start[SLOT_PRIOR[s]], bounds[SLOT_PRIOR[s]][0] * 1.01),
                                        bounds[SLOT_PRIOR[s]][1] * 0.99)) for s in pr.param.free}
    mcmc = MCMC(NUTS(_model, init_strategy=init_to_value(values=init), dense_mass=True), num_warmup=num_warmup,
                num_samples=num_samples, num_chains=chains, chain_method="vectorized", progress_bar=False)
    mcmc.run(jax.random.PRNGKey(seed), pr.base, pr.data, pr.observables, method, pr.param, sigma_given, bounds,
             extra_fields=("diverging",))
    grouped = mcmc.get_samples(group_by_chain=True)
    stats = summary({k: np.asarray(v) for k, v in grouped.items()}, group_by_chain=True)
    flat = {k: np.asarray(v).reshape(-1) for k, v in grouped.items()}
    Z = np.stack([np.asarray(_slot_from_log(s, jnp.asarray(flat[SLOT_PRIOR[s]]))) for s in pr.param.free], axis=-1)
    params = jax.device_get(_parameters_jit(jnp.asarray(Z, pr.z0.dtype), pr.base, param=pr.param))
    samples = {k: np.asarray(params[k], dtype=np.float64) for k in PARAMETERS if k in res.parameters}
    diagnostics = {"r_hat": {k: float(v["r_hat"]) for k, v in stats.items()},
                   "n_eff": {k: float(v["n_eff"]) for k, v in stats.items()},
                   "divergences": int(np.sum(mcmc.get_extra_fields()["diverging"])),
                   "chains": chains, "num_warmup": num_warmup, "num_samples": num_samples}
    return summarise(samples, "posterior-nuts", chains * num_samples, 1.0, diagnostics)


def corner_plot(intervals, path) -> None:
    """Histograms and pairwise scatter of the log-parameters that vary in the samples; written atomically."""
    from matplotlib.figure import Figure

    from viscoimpact_jax._io import atomic_path

    names = [k for k in PARAMETERS if k in intervals.samples
             and np.ptp(intervals.samples[k]) > 1e-12 * abs(np.median(intervals.samples[k]))]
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
