"""The NUTS chains of the posterior (numpyro): the likelihood and priors as a numpyro model, the
chains' start and dense mass matrix from the Gauss-Newton linearization, and one compiled program
that runs every chain."""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._compile.objective import _residuals_at
from .._problem.transforms import TAN_MAX

SLOT_PRIOR = {
    "log_E": "E_storage",
    "logit_tan_E": "tan_E",
    "log_G": "G_storage",
    "logit_tan_G": "tan_G",
    "log_k_p": "k_p",
    "logit_k_p": "k_p",
}


INSTALL = "pip install 'viscoimpact-jax[bayes]'  (or: pip install numpyro)"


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
