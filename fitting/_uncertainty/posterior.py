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

import functools
import math
import warnings
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from viscoimpact_jax._io import atomic_path

from .._compile.objective import _residuals_at
from .._compile.optimum import _parameters_jit
from .._compile.variants import for_derivatives
from .._fit import _Problem, fit
from .._problem.errors import FitInputError
from .._problem.transforms import PARAMETERS, TAN_MAX
from .bootstrap import fitted_friction_unsupported, summarize

PRIOR_BOUNDS = {
    "E_storage": (1e3, 1e12),
    "tan_E": (1e-4, 1.0 / 3.0),
    "G_storage": (1e3, 1e12),
    "tan_G": (1e-4, 1.0),
    "k_p": (0.1, 10.0),
    "noise_scale": (1e-3, 1e3),
}
SLOT_PRIOR = {
    "log_E": "E_storage",
    "logit_tan_E": "tan_E",
    "log_G": "G_storage",
    "logit_tan_G": "tan_G",
    "log_k_p": "k_p",
    "logit_k_p": "k_p",
}
INSTALL = "pip install 'viscoimpact-jax[bayes]'  (or: pip install numpyro)"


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


def _numpyro():
    try:
        # numpyro: the optional bayes extra
        import numpyro
    except ImportError:
        raise ImportError(f"the posterior sampler needs numpyro: {INSTALL}") from None
    return numpyro


def _slot_from_log(slot, u, k_p_bounds=None):
    """z of a slot from u = log(parameter) (log modulus, log tangent or log k_p; ``k_p_bounds``
    those of a "logit_k_p" slot)."""
    if slot.startswith("logit_tan_"):
        t = jnp.exp(u) / TAN_MAX[slot[-1]]
        return jnp.log(t) - jnp.log1p(-t)
    if slot == "logit_k_p":
        a, b = (math.log(v) for v in k_p_bounds)
        t = (u - a) / (b - a)
        return jnp.log(t) - jnp.log1p(-t)
    return u


def _model(base, data, observables, method, param, sigma_given, bounds):
    numpyro = _numpyro()
    # numpyro: the optional bayes extra
    import numpyro.distributions as dist

    z = []
    for slot in param.free:
        lo, hi = bounds[SLOT_PRIOR[slot]]
        if slot.startswith("logit_"):  # the bounds of a tangent and of a bounded k_p are open
            lo, hi = lo * (1 + 1e-9), hi * (1 - 1e-9)
        u = numpyro.sample(SLOT_PRIOR[slot], dist.Uniform(math.log(lo), math.log(hi)))
        z.append(_slot_from_log(slot, u, param.k_p_bounds))
    z = jnp.stack(z)
    r = _residuals_at(z, base, data, observables, method, param)
    # fitting.fit's priors (0 where none)
    numpyro.factor("log_normal_priors", -0.5 * jnp.sum(r[-1] ** 2))
    for j, o in enumerate(observables):
        if sigma_given[j]:
            numpyro.factor(f"loglik_{o}", -0.5 * jnp.sum(r[j] ** 2))
        else:
            lo, hi = bounds["noise_scale"]
            log_s = numpyro.sample(f"log_noise_{o}", dist.Uniform(math.log(lo), math.log(hi)))
            n_j = jnp.sum(data["mask"][j])
            numpyro.factor(
                f"loglik_{o}", -0.5 * jnp.sum(r[j] ** 2) * jnp.exp(-2 * log_s) - n_j * log_s
            )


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
    # numpyro: the optional bayes extra
    from numpyro.diagnostics import summary

    for name, value, low in (
        ("num_samples", num_samples, 2),
        ("num_warmup", num_warmup, 0),
        ("chains", chains, 1),
    ):
        if not (isinstance(value, int) and value >= low):
            raise FitInputError(f"{name} = {value!r} must be an integer >= {low}")

    res = result or fit(impacts, method=method, fix=fix, tie_poisson=tie_poisson)

    fitted_friction_unsupported(res, "sample_posterior")
    method = for_derivatives(res.method)
    if not method.reverse_mode:
        raise FitInputError(
            "NUTS needs reverse-mode gradients: use method=Similarity() or ClosedForm()"
        )
    bounds = {**PRIOR_BOUNDS, **(priors or {})}
    unknown = set(priors or {}) - set(PRIOR_BOUNDS)
    if unknown:
        raise FitInputError(f"unknown prior(s) {sorted(unknown)}; use {', '.join(PRIOR_BOUNDS)}")
    pr = _Problem.build(
        impacts, fix, tie_poisson, dict(res.parameters), constraints=res.constraints
    )
    pr = pr.holding({h["slot"]: h["z"] for h in res.held.values()})
    # within the fit's bounds of k_p
    if pr.param.k_p_bounds is not None and "k_p" not in (priors or {}):
        bounds["k_p"] = (
            max(bounds["k_p"][0], pr.param.k_p_bounds[0]),
            min(bounds["k_p"][1], pr.param.k_p_bounds[1]),
        )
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
    stats = summary({k: np.asarray(v) for k, v in grouped.items()}, group_by_chain=True)
    flat = {k: np.asarray(v).reshape(-1) for k, v in grouped.items()}
    Z = np.stack(
        [
            np.asarray(_slot_from_log(s, jnp.asarray(flat[SLOT_PRIOR[s]]), pr.param.k_p_bounds))
            for s in pr.param.free
        ],
        axis=-1,
    )
    params = jax.device_get(_parameters_jit(jnp.asarray(Z, pr.z0.dtype), pr.base, param=pr.param))
    samples = {
        k: np.asarray(params[k], dtype=np.float64) for k in PARAMETERS if k in res.parameters
    }
    diagnostics = {
        "r_hat": {k: float(v["r_hat"]) for k, v in stats.items()},
        "n_eff": {k: float(v["n_eff"]) for k, v in stats.items()},
        "divergences": int(np.sum(diverging)),
        "chains": chains,
        "num_warmup": num_warmup,
        "num_samples": num_samples,
        "adapt_mass_matrix": adapt_mass_matrix,
    }
    diagnostics["warnings"] = sampler_warnings(diagnostics)
    for w in diagnostics["warnings"]:
        warnings.warn(w, PosteriorWarning, stacklevel=2)
    return summarize(samples, "posterior-nuts", chains * num_samples, 1.0, diagnostics)


class _ChainSpec(NamedTuple):
    """What ``_run_chains`` compiles for (hashable): the model's static arguments, the prior bounds
    as sorted (name, (low, high)) items, the sites of the dense mass matrix, the chains' lengths and
    the adaptation."""

    observables: tuple
    method: Any
    param: Any
    sigma_given: tuple
    bounds: tuple
    sites: tuple
    num_warmup: int
    num_samples: int
    adapt_mass_matrix: bool


@functools.partial(jax.jit, static_argnames=("spec",))
def _run_chains(keys, init_values, inverse_mass, base, data, *, spec):
    """NUTS chains (numpyro's ``hmc`` kernel, vmapped over ``keys``) from ``init_values`` (the
    sites' values), with the dense ``inverse_mass`` over ``spec.sites`` in numpyro's unconstrained
    coordinates: the samples of every site, (chains, num_samples), and the divergent transitions
        (chains, num_samples).

    One compiled program per ``spec`` and data shape, reused by later calls: numpyro's ``MCMC``
    driver builds its kernel and loop afresh in each run, and the process kept every one compiled
    until it ran out of memory maps (measured in docs/fitting.md)."""
    # numpyro: the optional bayes extra
    from numpyro.infer.hmc import hmc
    from numpyro.infer.util import constrain_fn, potential_energy, unconstrain_fn

    def model(b, d):
        _model(b, d, spec.observables, spec.method, spec.param, spec.sigma_given, dict(spec.bounds))

    args = (base, data)
    init_kernel, sample_kernel = hmc(
        potential_fn_gen=lambda *a: functools.partial(potential_energy, model, a, {}), algo="NUTS"
    )
    y0 = unconstrain_fn(model, args, {}, init_values)

    def chain(key):
        state = init_kernel(
            y0,
            spec.num_warmup,
            inverse_mass_matrix={spec.sites: inverse_mass},
            dense_mass=[spec.sites],
            adapt_mass_matrix=spec.adapt_mass_matrix,
            model_args=args,
            rng_key=key,
        )

        def step(s, _):
            s = sample_kernel(s, model_args=args)
            return s, (s.z, s.diverging)

        state = jax.lax.fori_loop(
            0, spec.num_warmup, lambda _, s: sample_kernel(s, model_args=args), state
        )
        _, (y, diverging) = jax.lax.scan(step, state, None, length=spec.num_samples)
        return jax.vmap(lambda yy: constrain_fn(model, args, {}, yy))(y), diverging

    return jax.vmap(chain)(keys)


def _inside(u, bound):
    """u = log(value) moved 1 % inside the log-uniform prior's (low, high)."""
    lo, hi = math.log(bound[0]), math.log(bound[1])
    return min(max(u, lo + 0.01 * (hi - lo)), hi - 0.01 * (hi - lo))


def _linearized(pr, init, method):
    """The weighted residuals (a tuple, one array per observable) and their Jacobian (rows, slots)
    with respect to u = log(parameter) of the free slots, at ``init``: one forward-mode pass."""
    free = pr.param.free
    u0 = jnp.asarray([init[SLOT_PRIOR[s]] for s in free], pr.z0.dtype)

    def r_of_u(u):
        z = jnp.stack([_slot_from_log(s, u[i], pr.param.k_p_bounds) for i, s in enumerate(free)])
        r = _residuals_at(z, pr.base, pr.data, pr.observables, method, pr.param)[
            : len(pr.observables)
        ]
        return jnp.concatenate(r), r

    J, r = jax.jacfwd(r_of_u, has_aux=True)(u0)
    return tuple(np.asarray(x, np.float64) for x in r), np.asarray(J, np.float64)


def _noise_start(r, n_obs, pr, sigma_given, bounds):
    """log s_j of each observable without sigmas at the fit's optimum: the RMS of its scaled
    residuals."""
    return {
        f"log_noise_{o}": _inside(
            math.log(max(math.sqrt(float(np.sum(r[j] ** 2)) / max(n_obs[j], 1.0)), 1e-300)),
            bounds["noise_scale"],
        )
        for j, o in enumerate(pr.observables)
        if not sigma_given[j]
    }


def _initial_mass(pr, sigma_given, bounds, init, J, n_obs):
    """The sites and a dense inverse mass matrix for NUTS's unconstrained coordinates y (numpyro
    maps each log-uniform site u = log(value) in (a, b) as u = a + (b - a) sigmoid(y)): the
    Gauss-Newton covariance at the optimum, (J^T W J + prior precision)^-1 in u, moved to y by du/dy
    = (u - a)(b - u) / (b - a).

    The prior term, the inverse of the uniform prior's variance (b - a)^2 / 12, keeps a direction
    that the data do not determine at the prior's width, so that the chains can travel along it.
    Started from the identity instead, a short warm-up does not adapt to a ridge far longer than it
    is wide (measured in docs/fitting.md)."""
    names = [SLOT_PRIOR[s] for s in pr.param.free]
    n_rows = pr.data["mask"].shape[1]
    noise = [j for j in range(len(pr.observables)) if not sigma_given[j]]
    sites = names + [f"log_noise_{pr.observables[j]}" for j in noise]
    w = np.concatenate(
        [
            np.full(n_rows, 1.0 if sigma_given[j] else math.exp(-2 * init[f"log_noise_{o}"]))
            for j, o in enumerate(pr.observables)
        ]
    )
    precision = np.zeros((len(sites), len(sites)))
    precision[: len(names), : len(names)] = (J * w[:, None]).T @ J
    for i, j in enumerate(noise):
        precision[len(names) + i, len(names) + i] = 2.0 * n_obs[j]  # Fisher information of log s_j
    ab = [
        tuple(math.log(b) for b in bounds["noise_scale" if s.startswith("log_noise_") else s])
        for s in sites
    ]
    precision += np.diag([12.0 / (b - a) ** 2 for a, b in ab])
    du_dy = np.array([(init[s] - a) * (b - init[s]) / (b - a) for s, (a, b) in zip(sites, ab)])
    cov_y = np.linalg.inv(precision) / np.outer(du_dy, du_dy)
    return tuple(sites), jnp.asarray(0.5 * (cov_y + cov_y.T))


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
