"""Public entry points for rate-dependent material models: ``fit_rate_model`` and ``compare_models``.

Both start from a constant-modulus fit (``fitting._fit.fit``) and hand it to ``fitting._rate_fit``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

import viscoimpact_jax as vi

from ._fit import fit
from ._rate_fit import (RateFitResult, constant_fix, effective_parameters, fit_from_constant, impact_frequencies,
                        information_criteria)
from ._rate_params import MODELS


def fit_rate_model(impacts, model, *, method=None, fix=None, tie_poisson=None, init=None, n_taus=None,
                   max_steps=200, tol=1e-10, constant_fit=None) -> RateFitResult:
    """Fit a rate-dependent material model to impacts (``fitting.fit(impacts, model=...)`` is the same).

    Args:
        impacts: ``fitting.Impacts``. model: ``vi.KelvinVoigt``, ``vi.Zener``, ``vi.FractionalZener`` or
            ``vi.Prony`` (the class). method: default ``vi.Similarity()``.
        fix: parameter -> value, by the model's field names (``model.parameter_names(tie_poisson)``); a
            Prony fit needs ``taus`` [s] or ``n_taus`` (log-spaced over 1/(10 omega_max)-10/omega_min).
        tie_poisson: nu, G*(omega) = E*(omega) / (2 (1 + nu)).
        init: parameter -> value for the first start (the others come from the constant fit).
        max_steps: steps of the Levenberg-Marquardt solve.
        tol: its gradient tolerance.
        constant_fit: a ``FitResult`` of constant moduli to start from (default: ``fitting.fit`` with the same
            method, the fix of k_p and k_h, and tie_poisson).
    Returns a ``RateFitResult``.
    """
    method = vi.Similarity() if method is None else method
    base = constant_fit or fit(impacts, method=method, fix=constant_fix(fix), tie_poisson=tie_poisson)
    return fit_from_constant(impacts, model, base, method=method, fix=fix, tie_poisson=tie_poisson, init=init,
                             n_taus=n_taus, max_steps=max_steps, tol=tol)


@dataclasses.dataclass(frozen=True)
class Comparison:
    """``compare_models``: the fits by model name, the recommended name (lowest BIC among the models not
    judged inadequate; None when every model is inadequate) and the reason in words."""

    fits: dict
    recommended: str | None
    reason: str


def compare_models(impacts, models=("constant", "kelvin-voigt", "zener", "fractional-zener"), *, method=None,
                   fix=None, tie_poisson=None) -> Comparison:
    """Fit every model in ``models`` (names of ``MODELS``; "prony:N" for N relaxation times) and recommend the
    lowest BIC among those whose fit is not inadequate (``adequate`` True, or None where it cannot be judged)."""
    method = vi.Similarity() if method is None else method
    fix = dict(fix or {})
    constant = fit(impacts, method=method, fix=constant_fix(fix), tie_poisson=tie_poisson)
    fits = {}
    for name in models:
        if name == "constant":
            fits[name] = constant_as_rate_result(constant, impacts)
            continue
        base, _, n = name.partition(":")
        fits[name] = fit_rate_model(impacts, MODELS[base], method=method, fix=fix, tie_poisson=tie_poisson,
                                    n_taus=int(n) if n else None, constant_fit=constant)
    usable = {k: f for k, f in fits.items() if f.converged and f.adequate is not False}
    if not usable:
        return Comparison(fits, None, "no model describes the data (every fit is inadequate or not converged)")
    best = min(usable, key=lambda k: usable[k].bic)
    others = sorted((f.bic - usable[best].bic, k) for k, f in usable.items() if k != best)
    why = f"lowest BIC among the models that describe the data ({len(usable)} of {len(fits)})"
    if others:
        why += f"; next: {others[0][1]} at delta BIC = {others[0][0]:.3g}"
    return Comparison(fits, best, why)


def constant_as_rate_result(res, impacts) -> RateFitResult:
    """A constant-modulus ``FitResult`` in the form of a ``RateFitResult`` (for the comparison table)."""
    k = effective_parameters(res.identifiability.eigenvalues)
    sigma_given = {o: impacts.sigma.get(o) is not None for o in res.observables}
    aic, bic = information_criteria(res.residuals, sigma_given, k)
    scenes = vi.Scene(impacts.radius, impacts.mass, impacts.v_normal, impacts.v_tangential, impacts.spin)
    omega = np.asarray(impact_frequencies(res.material, scenes))
    return RateFitResult(
        model=res.material, model_name="constant", parameters=dict(res.parameters), std_errors=dict(res.std_errors),
        fixed={n: res.parameters.get(n) for n in res.fixed}, omega=omega, goodness=res.goodness, aic=aic, bic=bic,
        n_params=k, notes=tuple(res.identifiability.warnings), converged=res.converged, status=res.status,
        residuals=res.residuals, predictions=res.predictions, method=res.method)
