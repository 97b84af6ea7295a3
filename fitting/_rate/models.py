"""Public entry points for rate-dependent material models: ``fit_rate_model`` and
``compare_models``.

Both start from a constant-modulus fit (``fitting._fit.fit``) and hand it to ``fitting._rate.fit``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

import viscoimpact_jax as vi

from .._fit import _constraints, fit
from .._problem.priors import MAX_DEFORMATION
from .fit import constant_fix, fit_from_constant, impact_frequencies
from .params import MODELS
from .report import effective_parameters, information_criteria
from .result import RateFitResult


def fit_rate_model(
    impacts,
    model,
    *,
    method=None,
    fix=None,
    tie_poisson=None,
    init=None,
    n_taus=None,
    max_steps=200,
    tol=1e-10,
    constant_fit=None,
    bounds=None,
    max_deformation=MAX_DEFORMATION,
) -> RateFitResult:
    """Fit a rate-dependent material model to impacts: a ``RateFitResult`` (``fitting.fit`` fits
    constant moduli, a ``FitResult``).

    Args:
        impacts: ``fitting.Impacts``. model: ``vi.KelvinVoigt``, ``vi.Zener``,
            ``vi.FractionalZener`` or ``vi.Prony`` (the class). method: default ``vi.Similarity()``.
        fix: parameter -> value, by the model's field names
            (``model.parameter_names(tie_poisson)``); a Prony fit needs ``taus`` [s] or ``n_taus``
            (log-spaced over 1/(10 omega_max)-10/omega_min).
        tie_poisson: nu, G*(omega) = E*(omega) / (2 (1 + nu)).
        init: parameter -> value for the first start (the others come from the constant fit).
        max_steps: steps of the Levenberg-Marquardt solve.
        tol: its gradient tolerance.
        constant_fit: a ``FitResult`` of constant moduli to start from (default: ``fitting.fit``
            with the same method, the fix of k_p and k_h, and tie_poisson).
        bounds: as ``fitting.fit``: {"k_p": (low, high)} (default (0.5, 4)).
        max_deformation: as ``fitting.fit``: the largest max_compression / radius of a valid row
            (default 0.1).
    Returns a ``RateFitResult``.
    """
    method = vi.Similarity() if method is None else method
    constraints = _constraints(bounds, max_deformation, None, False)
    base = constant_fit or fit(
        impacts,
        method=method,
        fix=constant_fix(fix),
        tie_poisson=tie_poisson,
        bounds=bounds,
        max_deformation=max_deformation,
    )
    return fit_from_constant(
        impacts,
        model,
        base,
        method=method,
        fix=fix,
        tie_poisson=tie_poisson,
        init=init,
        n_taus=n_taus,
        max_steps=max_steps,
        tol=tol,
        constraints=constraints,
    )


INDISTINGUISHABLE_BIC = (
    2.0  # models within this of the lowest BIC are not told apart by the data (Kass & Raftery)
)


@dataclasses.dataclass(frozen=True)
class Comparison:
    """``compare_models``: the fits by model name, the recommended name (None when every model is
    inadequate), the reason in words, and the models indistinguishable from the lowest BIC (delta
    BIC < 2), the recommended one among them."""

    fits: dict
    recommended: str | None
    reason: str
    indistinguishable: tuple = ()

    def to_json(self) -> dict:
        return {
            "recommended": self.recommended,
            "reason": self.reason,
            "indistinguishable": list(self.indistinguishable),
            "fits": {k: f.to_json() for k, f in self.fits.items() if k != "constant"},
        }


def compare_models(
    impacts,
    models=("constant", "kelvin-voigt", "zener", "fractional-zener"),
    *,
    method=None,
    fix=None,
    tie_poisson=None,
    bounds=None,
    max_deformation=MAX_DEFORMATION,
    max_steps=200,
) -> Comparison:
    """Fit every model in ``models`` (names of ``MODELS``; "prony:N" for N relaxation times) and
    recommend one (``recommend``)."""
    method = vi.Similarity() if method is None else method
    fix = dict(fix or {})
    constant = fit(
        impacts,
        method=method,
        fix=constant_fix(fix),
        tie_poisson=tie_poisson,
        bounds=bounds,
        max_deformation=max_deformation,
    )
    fits = {}
    for name in models:
        if name == "constant":
            fits[name] = constant_as_rate_result(constant, impacts)
            continue
        base, _, n = name.partition(":")
        fits[name] = fit_rate_model(
            impacts,
            MODELS[base],
            method=method,
            fix=fix,
            tie_poisson=tie_poisson,
            n_taus=int(n) if n else None,
            constant_fit=constant,
            bounds=bounds,
            max_deformation=max_deformation,
            max_steps=max_steps,
        )
    return recommend(fits)


def _caveat(f) -> str:
    """Why a model is not a clean answer: a parameter at a bound or held; empty otherwise."""
    flagged = list(f.at_bound) + list(f.held)
    return f"{', '.join(flagged)} at a bound or held" if flagged else ""


def recommend(fits: dict) -> Comparison:
    """The recommendation among ``fits`` (name -> RateFitResult): of the models that converged, with
    every row valid and not judged inadequate, those within INDISTINGUISHABLE_BIC of the lowest BIC
    are indistinguishable; among them the one with no parameter at a bound or held, then the fewest
    determined combinations (``n_params``), then the lowest BIC."""
    usable = {
        k: f
        for k, f in fits.items()
        if f.converged and f.adequate is not False and not f.invalid_rows
    }
    if not usable:
        return Comparison(
            fits, None, "no model describes the data (every fit is inadequate or not converged)"
        )
    lowest = min(f.bic for f in usable.values())
    close = {k: f for k, f in usable.items() if f.bic - lowest < INDISTINGUISHABLE_BIC}
    best = min(close, key=lambda k: (bool(_caveat(close[k])), close[k].n_params, close[k].bic))
    why = f"of the {len(usable)} of {len(fits)} models that describe the data"
    others = [k for k in close if k != best]
    if others:
        parts = []
        for k in sorted(others, key=lambda k: close[k].bic):
            f = close[k]
            reason = _caveat(f) or (
                f"more determined combinations ({f.n_params} against {close[best].n_params})"
                if f.n_params > close[best].n_params
                else "a higher BIC"
            )
            parts.append(f"{k} (delta BIC = {f.bic - close[best].bic:+.3g}: {reason})")
        why += (
            f", {len(close)} are indistinguishable (delta BIC < {INDISTINGUISHABLE_BIC:g}); {best} "
            "is the "
            f"simplest without a parameter at a bound: "
            + "; ".join(parts)
            + " are not told apart from it by "
            "the data"
        )
    else:
        nxt = sorted((f.bic - lowest, k) for k, f in usable.items() if k != best)
        why += ": the lowest BIC" + (
            f"; next: {nxt[0][1]} at delta BIC = {nxt[0][0]:.3g}" if nxt else ""
        )
    if _caveat(usable[best]):
        why += f"; note: {_caveat(usable[best])}"
    return Comparison(fits, best, why, tuple(sorted(close, key=lambda k: close[k].bic)))


def constant_as_rate_result(res, impacts) -> RateFitResult:
    """A constant-modulus ``FitResult`` in the form of a ``RateFitResult`` (for the comparison
    table)."""
    k = effective_parameters(res.identifiability.eigenvalues)
    sigma_given = {o: impacts.sigma.get(o) is not None for o in res.observables}
    aic, bic = information_criteria(res.residuals, sigma_given, k)
    scenes = vi.Scene(
        impacts.radius, impacts.mass, impacts.v_normal, impacts.v_tangential, impacts.spin
    )
    omega = np.asarray(impact_frequencies(res.material, scenes))
    return RateFitResult(
        model=res.material,
        model_name="constant",
        parameters=dict(res.parameters),
        std_errors=dict(res.std_errors),
        fixed={n: res.parameters.get(n) for n in res.fixed},
        omega=omega,
        goodness=res.goodness,
        aic=aic,
        bic=bic,
        n_params=k,
        notes=tuple(res.identifiability.warnings),
        converged=res.converged,
        status=res.status,
        residuals=res.residuals,
        predictions=res.predictions,
        method=res.method,
        invalid_rows=res.invalid_rows,
        at_bound=dict(res.at_bound),
        constraints=res.constraints,
        held=dict(res.held),
    )
