"""The outcome of a rate-dependent fit (``RateFitResult``) and the model read back from its JSON."""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

import viscoimpact_jax as vi

from .._problem.priors import Constraints
from .._report.goodness import GoodnessOfFit
from .._report.result import _finite_or_none, describe
from .params import MODELS


@dataclasses.dataclass(frozen=True)
class RateFitResult:
    """Outcome of ``fit_rate_model``. model: the fitted model instance; parameters / std_errors:
    free parameter -> value / 1-sigma [SI units] (NaN: not determined); omega: per-row impact
    frequency omega* [rad/s];
    omega_range: (min, max) [rad/s]; goodness: as ``FitResult.goodness``; aic, bic: information
        criteria;
    n_params: free parameters; notes: identifiability in words; converged, status: how the solve
        ended."""

    model: object
    model_name: str
    parameters: dict
    std_errors: dict
    fixed: dict
    omega: np.ndarray
    goodness: GoodnessOfFit
    aic: float
    bic: float
    n_params: int
    notes: tuple
    converged: bool
    status: str
    residuals: dict
    predictions: dict
    method: object = None
    tie_poisson: float | None = None
    # RowIssue of the rows invalid at the end point (then converged is False)
    invalid_rows: tuple = ()
    # {"k_p": "its bound b"} where k_p sits at one
    at_bound: dict = dataclasses.field(default_factory=dict)
    constraints: Constraints | None = None
    # a rate fit holds nothing; the constant one may
    held: dict = dataclasses.field(default_factory=dict)
    # what a refit of resampled rows needs: the programs' parameterization, the data, observables,
    # the optimum z
    refit: dict | None = dataclasses.field(default=None, repr=False, compare=False)

    @property
    def adequate(self):
        """As ``FitResult.adequate``: True, False, or None (cannot be judged)."""
        return self.goodness.adequate

    @property
    def material(self):
        """The fitted model (as ``FitResult.material``; ``.at(omega)`` gives its moduli)."""
        return self.model

    @property
    def omega_range(self) -> tuple:
        w = self.omega[np.isfinite(self.omega)]
        return (float(w.min()), float(w.max())) if w.size else (math.nan, math.nan)

    def to_json(self) -> dict:

        g = self.goodness
        return {
            "version": vi.__version__,
            "material_model": self.model_name,
            "method": describe(self.method),
            "tie_poisson": self.tie_poisson,
            "parameters": {k: _json_number(v) for k, v in _model_fields(self.model).items()},
            "std_errors": {k: _finite_or_none(v) for k, v in self.std_errors.items()},
            "fixed": {k: _json_number(v) for k, v in self.fixed.items()},
            "omega_range": list(self.omega_range),
            "converged": self.converged,
            "status": self.status,
            "adequate": g.adequate,
            "chi2": g.chi2,
            "dof": g.dof,
            "chi2_per_dof": g.chi2_per_dof,
            "p_value": g.p_value,
            "aic": _finite_or_none(self.aic),
            "bic": _finite_or_none(self.bic),
            "notes": list(self.notes),
            "goodness": g.to_json(),
            "invalid_rows": [r.to_json() for r in self.invalid_rows],
            "at_bound": dict(self.at_bound),
            "constraints": None if self.constraints is None else self.constraints.to_json(),
        }


def _json_number(v):
    a = np.asarray(v, dtype=np.float64)
    return a.tolist() if a.ndim else float(a)


def _model_fields(model) -> dict:
    return {
        f.name: getattr(model, f.name)
        for f in dataclasses.fields(model)
        if f.name != "tie_poisson" and getattr(model, f.name) is not None
    }


def model_from_json(data: dict):
    """The model instance of a rate-model fit JSON ("material_model", "parameters",
    "tie_poisson")."""
    cls = MODELS[data["material_model"]]
    params = {
        k: (jnp.asarray(v) if isinstance(v, list) else v) for k, v in data["parameters"].items()
    }
    return cls(**params, tie_poisson=data.get("tie_poisson"))
