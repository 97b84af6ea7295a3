"""Fitting rate-dependent material models (``viscoimpact_jax._rate``) to impacts, and comparing
them.

``fit_rate_model`` composes: a constant-modulus fit (``fitting.fit``) for the start and the
frequencies the impacts probe; starts of the model that reproduce that fit's moduli at the median
frequency, over a grid of omega tau; one vmapped Levenberg-Marquardt solve from all starts
(``fitting._solver.solvers``); and the report: Gauss-Newton errors in the model's own parameters,
identifiability against the probed frequency range, the goodness of fit
(``fitting._report.text.goodness``) and AIC/BIC. ``compare_models`` fits several and picks one.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

import viscoimpact_jax as vi

from .._compile.programs import solve_on_host
from .._compile.stored import serialised
from .._problem.loss import TANGENTIAL_OBSERVABLES, host_data, simulated, weighted
from .._problem.priors import Constraints
from .._problem.reach import row_issues as _row_issues
from .._report import advice as _advice
from .._report import goodness as _goodness
from .._report.advice import Context
from .._report.goodness import GoodnessOfFit
from .._report.result import _finite_or_none, describe
from .._solver.levenberg_marquardt import evaluate
from .._solver.solvers import RESULTS, LevenbergMarquardt
from .._uncertainty import covariance as _covariance
from .._uncertainty.identifiability import NULL_RTOL
from .params import MODELS, RateParameterisation, model_name

OMEGA_TAU_STARTS = (0.1, 0.3, 1.0, 3.0, 10.0)  # omega_med * tau of the Zener-type starts
ALPHA_START = 0.6  # the fractional order of the FractionalZener starts


@dataclasses.dataclass(frozen=True)
class RateFitResult:
    """Outcome of ``fit_rate_model``. model: the fitted model instance; parameters / std_errors:
    free parameter
    -> value / 1-sigma [SI units] (NaN: not determined); omega: per-row impact frequency omega*
    [rad/s];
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
    # what a refit of resampled rows needs: the programs' parameterisation, the data, observables,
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


# --- the jitted solve
# ---------------------------------------------------------------------------------


def _rate_residuals(z, data, *, param, method, observables):
    """Weighted residuals, predictions, statuses and omega* of the model at z; a row whose
    max_compression / radius exceeds data["max_deformation"] is invalid
    (``Status.LARGE_DEFORMATION``)."""
    r = simulated(param.model_at(z, data["fixed"]), data, observables, method)
    pred = tuple(getattr(r, o) for o in observables)
    status = jnp.where(
        (r.status == 0) & (r.deformation_ratio > data["max_deformation"]),
        int(vi.Status.LARGE_DEFORMATION),
        r.status,
    )
    return weighted(pred, status == 0, data), pred, status, r.omega_eval


def _residuals_and_report(z, data, *, param, method, observables):
    """The weighted residuals at z and, as aux, what the report needs besides them: predictions,
    statuses (as floats) and omega* per row."""
    r, pred, status, omega = _rate_residuals(
        z, data, param=param, method=method, observables=observables
    )
    return r, (pred, status.astype(z.dtype), omega)


@functools.partial(jax.jit, static_argnames=("param", "method", "observables"))
def _evaluate_starts(Z, data, *, param, method, observables):
    """One Levenberg-Marquardt evaluation at every row of Z (S, k), for ``_solve``'s host loop: ((H,
    g, cost), (r, J^T, (predictions, status, omega*))) per row
    (``fitting._solver.levenberg_marquardt.evaluate``)."""

    def fn(z):
        return _residuals_and_report(z, data, param=param, method=method, observables=observables)

    return jax.vmap(lambda z: evaluate(fn, z, True))(Z)


def _solve(Z0, data, tol, *, param, method, observables, optimizer, max_steps):
    """The LM fit from every row of Z0 (S, k), its iterations on the host around one compiled
    evaluation of the model at every start (``LevenbergMarquardt.minimise_starts_on_host``, as the
    constant-moduli fit). The Solution's at_end holds each start's last evaluation, which the report
    reads (``_at_optimum``)."""

    def evaluate_at(Z):
        return jax.device_get(
            _evaluate_starts(Z, data, param=param, method=method, observables=observables)
        )

    return solve_on_host(
        evaluate_at,
        Z0,
        data,
        tol,
        observables=observables,
        optimizer=optimizer,
        max_steps=max_steps,
        per_row=2,
        n_priors=0,
    )


@functools.partial(jax.jit, static_argnames=("param",))
def _parameter_map(z, fixed, *, param):
    """The free parameters' values at z and their Jacobian d values / dz (k, k)."""

    def flat(zz):
        return param.flat_values(zz, fixed)

    return flat(z), jax.jacfwd(flat)(z)


def _at_optimum(z, end, data, param):
    """What the report needs at z from the solver's last evaluation there, ``end`` = (r, J^T,
    (predictions, status, omega*)): residuals (n_obs * n_rows,), predictions (n_obs, n_rows),
    statuses, omega*, the Jacobian of the residuals (n_obs * n_rows, k), d(parameter values)/dz (k,
    k) and the values. No forward pass of its own: the report's pass compiled in about 13 s for a
    zener fit."""
    r, T, (pred, status, omega) = end
    values, D = jax.device_get(_parameter_map(np.asarray(z), data["fixed"], param=param))
    return {
        "r": np.concatenate(r),
        "pred": np.stack(pred),
        "status": np.rint(status).astype(int),
        "omega": omega,
        "J": np.concatenate(T, axis=1).T,
        "D": D,
        "values": values,
    }


# stored and reloaded across processes where the CLI enables it (fitting._compile.stored): a warm
# rate-model fit traced its solve again otherwise
_evaluate_starts = serialised(_evaluate_starts, ("param", "method", "observables"))
_parameter_map = serialised(_parameter_map, ("param",))


# called eagerly, impact_frequency's fixed-point loop was traced and compiled again in every fit
impact_frequencies = jax.jit(vi.impact_frequency)


# --- starts
# -------------------------------------------------------------------------------------------


def _starts(param, material, omega_med) -> np.ndarray:
    """z of every start: the constant fit's moduli at omega_med, over OMEGA_TAU_STARTS for the Zener
    types."""
    cls = param.model
    fixed = dict(param.fixed)
    taus = fixed.get("taus")
    xs = OMEGA_TAU_STARTS if cls.relaxation_time else (1.0,)
    pairs = ("E",) if param.tie_poisson is not None else ("E", "G")
    out = []
    for x in xs:
        p = {"k_p": float(material.k_p)}
        for pair in pairs:
            S = float(getattr(material, f"{pair}_storage"))
            L = max(float(getattr(material, f"{pair}_loss")), 1e-3 * S)
            p.update(
                {
                    k.format(pair): v
                    for k, v in cls.matching(
                        S, L, omega_med, omega_tau=x, alpha=ALPHA_START, taus=taus
                    ).items()
                }
            )
        p.update({k: v for k, v in fixed.items() if k != "taus"})
        out.append(param.z_from(p))
    return np.stack(out)


# --- the fit
# ------------------------------------------------------------------------------------------


def constant_fix(fix) -> dict:
    """The part of a rate model's fix that a constant-modulus fit shares: k_p and k_h."""
    return {k: v for k, v in dict(fix or {}).items() if k in ("k_p", "k_h")}


def fit_from_constant(
    impacts,
    model,
    base,
    *,
    method=None,
    fix=None,
    tie_poisson=None,
    init=None,
    n_taus=None,
    max_steps=200,
    tol=1e-10,
    constraints=None,
) -> RateFitResult:
    """Fit a rate model (``fitting.fit_rate_model`` documents the arguments) from the
    constant-modulus fit ``base`` (a ``FitResult`` with the same method, ``constant_fix(fix)`` and
    tie_poisson), within the k_p bounds and the deformation limit of ``constraints``
    (``fitting.Constraints``; the defaults where None)."""
    method = vi.Similarity() if method is None else method
    constraints = Constraints() if constraints is None else constraints
    fix = dict(fix or {})
    material = base.material
    scenes = vi.Scene(
        impacts.radius, impacts.mass, impacts.v_normal, impacts.v_tangential, impacts.spin
    )
    omega_c = np.asarray(impact_frequencies(material, scenes))
    omega_med = float(np.median(omega_c))
    if model is vi.Prony and "taus" not in fix:
        n = int(n_taus or 3)
        fix["taus"] = np.geomspace(0.1 / omega_c.max(), 10.0 / omega_c.min(), n)
    observables = tuple(o for o in impacts.observables if np.any(~np.isnan(impacts.observed[o])))
    unused = _unused_shear(model, material, omega_med, fix, tie_poisson, observables)
    param = RateParameterisation.build(
        model, {**fix, **unused}, tie_poisson, constraints.k_p_bounds
    )
    # fixed values as data: other values run the same compiled programs
    programs, fixed = param.split()
    host = host_data(impacts, observables)
    dtype = host["obs"].dtype
    data = jax.device_put(
        {
            **host,
            "fixed": {n: np.asarray(v, dtype) for n, v in fixed.items()},
            "max_deformation": np.asarray(constraints.deformation_limit, dtype),
        }
    )
    Z0 = _starts(param, material, omega_med)
    if init:
        Z0 = np.concatenate([param.z_from({**_start_params(param, Z0[0]), **init})[None], Z0])
    Z0 = np.asarray(Z0, data["obs"].dtype)
    sol = _solve(
        Z0,
        data,
        tol,
        param=programs,
        method=method,
        observables=observables,
        optimizer=LevenbergMarquardt(),
        max_steps=max_steps,
    )
    loss = np.where(np.isfinite(np.asarray(sol.loss)), np.asarray(sol.loss), np.inf)
    best = int(np.argmin(loss))
    at = _at_optimum(
        sol.z[best], jax.tree_util.tree_map(lambda a: a[best], sol.at_end), data, programs
    )
    code = RESULTS(int(sol.result[best]))
    if code == RESULTS.max_steps_reached and int(sol.steps[best]) < max_steps:
        # stopped early: no trial step lowered the cost (``fitting._fit._status_text``)
        code = RESULTS.stalled
    res = _report(
        impacts,
        param,
        method,
        observables,
        data,
        at,
        code,
        int(sol.steps[best]),
        sol.z[best],
        constraints,
    )
    res = dataclasses.replace(
        res,
        refit={
            "param": programs,
            "data": data,
            "observables": observables,
            "z": np.asarray(sol.z[best]),
        },
    )
    if unused:
        res = dataclasses.replace(
            res,
            notes=res.notes
            + (
                f"{', '.join(unused)}: no observed column depends on them (no tangential "
                "observations); held at "
                "values matching the constant fit",
            ),
        )
    return res


def _unused_shear(model, material, omega_med, fix, tie_poisson, observables) -> dict:
    """Values for the shear parameters when no observed column depends on them (no tangential
    observable and no Poisson tie): those that give the constant fit's G', G'' at omega_med, to be
    held fixed."""
    if tie_poisson is not None or any(o in TANGENTIAL_OBSERVABLES for o in observables):
        return {}
    S = float(material.G_storage)
    L = max(float(material.G_loss), 1e-3 * S)
    pair = model.matching(S, L, omega_med, alpha=ALPHA_START, taus=fix.get("taus"))
    return {k.format("G"): v for k, v in pair.items() if k.format("G") not in fix}


def determined_directions(lam) -> np.ndarray:
    """Which eigenvalues of J^T W J lie above NULL_RTOL of the largest: the directions the data
    determine."""
    lam = np.asarray(lam)
    return lam > NULL_RTOL * lam.max() if lam.size and lam.max() > 0 else np.zeros(lam.shape, bool)


def effective_parameters(lam) -> int:
    """The number of parameter combinations the data determine (the numerical rank of J^T W J, from
    its eigenvalues lam): the parameter count of the information criteria."""
    return int(np.sum(determined_directions(lam)))


def _gauss_newton(JTJ):
    """From one eigendecomposition of J^T W J: the covariance of z (the pseudo-inverse over the
    determined directions), the rank, and per slot whether an undetermined direction moves it (its
    parameter is then not determined, whatever the pseudo-inverse says)."""
    lam, vec = np.linalg.eigh(JTJ)
    keep = determined_directions(lam)
    cov = (vec[:, keep] / lam[keep]) @ vec[:, keep].T
    return cov, int(keep.sum()), np.any(np.abs(vec[:, ~keep]) > 1e-4, axis=1)


def _start_params(param, z) -> dict:
    v = param.values(jnp.asarray(z))
    return {k: np.asarray(x) for k, x in v.items()}


def _report(
    impacts, param, method, observables, data, at, code, steps, z, constraints=None
) -> RateFitResult:
    n_obs = len(observables)
    ok = np.asarray(at["status"]) == 0
    invalid = _row_issues(impacts, np.arange(impacts.n_rows), np.asarray(at["status"]))
    cells = np.asarray(data["mask"]) & ok[None, :]
    r = np.where(cells, at["r"].reshape(n_obs, -1), np.nan)
    sigma_given = np.array([impacts.sigma.get(o) is not None for o in observables])
    k = len(param.slots)
    s2 = _covariance.observable_variances(r, cells, sigma_given, k)
    weights = np.repeat(1.0 / s2, r.shape[1]) * cells.reshape(-1)
    J = np.asarray(at["J"])
    cov_z, rank, lost = _gauss_newton(J.T @ (weights[:, None] * J))
    D = np.asarray(at["D"])
    sd = np.sqrt(np.clip(np.diag(D @ cov_z @ D.T), 0, None))
    values = dict(zip(param.free, np.asarray(at["values"], dtype=np.float64)))
    omega = np.where(ok, np.asarray(at["omega"]), np.nan)
    std = {
        n: float(s) if np.isfinite(s) and not u else math.nan
        for n, s, u in zip(param.free, sd, lost)
    }
    residuals = {o: r[j] for j, o in enumerate(observables)}
    fixed = dict(param.fixed)
    ctx = Context(
        observables,
        tuple(n for n in fixed if n != "k_h" or fixed[n] != 1.0),
        (),
        method.approximate,
        method.stick_slip,
        "no-slip",
        rate_dependent=True,
        shear_free=any(n.startswith(("G_", "eta_G", "tau_G", "alpha_G")) for n in param.free),
    )
    goodness = _goodness.assess(
        residuals,
        dict(zip(observables, sigma_given)),
        rank,
        _goodness.covariates(impacts),
        approximate_method=method.approximate,
        invalid_rows=invalid,
        noise=method.relative_noise,
        context=ctx,
    )
    aic, bic = information_criteria(residuals, dict(zip(observables, sigma_given)), rank)
    at_bound = {}
    if "k_p" in values and param.k_p_bounds is not None:
        at_bound = {
            "k_p": f"its bound {b:g}"
            for b in param.k_p_bounds
            if abs(values["k_p"] - b) <= 1e-3 * b
        }
    converged = bool(RESULTS.converged(code)) and not invalid
    status = (
        f"not a fit: {len(invalid)} of {impacts.n_rows} rows invalid at the end point "
        f"({', '.join(sorted({i.status for i in invalid}))}) after {steps} steps"
        if invalid
        else f"{code.name} after {steps} steps"
    )
    return RateFitResult(
        model=param.model_at(z),
        model_name=model_name(param.model),
        parameters=values,
        std_errors=std,
        fixed=fixed,
        omega=omega,
        goodness=goodness,
        aic=aic,
        bic=bic,
        n_params=rank,
        notes=_notes(values, std, omega, rank, ctx, at_bound),
        converged=converged,
        status=status,
        residuals=residuals,
        predictions={o: np.asarray(at["pred"][j]) for j, o in enumerate(observables)},
        method=method,
        tie_poisson=param.tie_poisson,
        invalid_rows=invalid,
        at_bound=at_bound,
        constraints=constraints,
    )


def _notes(values, std, omega, rank, ctx, at_bound) -> tuple:
    """Identifiability in words: how many combinations are determined, what would determine the rest
    (checked against the data and the fixed parameters: ``fitting._report.advice``), a parameter at
    its bound, and each parameter whose error bar is as large as itself (or undefined)."""
    w = omega[np.isfinite(omega)]
    span = f"{w.min() / 1e3:.3g}-{w.max() / 1e3:.3g} krad/s" if w.size else "no valid row"
    out = [
        f"{n} = {values[n]:.4g} sits at {b}: not a result; the fit is at that bound"
        for n, b in at_bound.items()
    ]
    if rank < len(values):
        out.append(
            f"the data determine only {rank} combination(s) of the {len(values)} free parameters; "
            "to "
            f"determine the rest, {_advice.add_or_fix(ctx, [n for n in values if n != 'k_h'])}"
        )
    for n, s in std.items():
        if not s < abs(values[n]):
            why = (
                f"the data span omega = {span} only"
                if n.startswith(("tau", "alpha", "eta")) or "weights" in n
                else "the data do not fix it"
            )
            out.append(f"{n} is not determined: {why}")
    return tuple(out)


def information_criteria(residuals: dict, sigma_given: dict, k: int) -> tuple[float, float]:
    """AIC = -2 ln L + 2 k', BIC = -2 ln L + k' ln n, with -2 ln L = chi^2 for an observable with
    sigmas and n_j ln(RSS_j / n_j) (its noise variance at its maximum-likelihood value, which adds
    one parameter to k') for one without; constants that do not depend on the model are left out, so
    only differences between models fitted to the same data mean anything."""
    m2lnL, k_total, n = 0.0, k, 0
    for o, r in residuals.items():
        rr = r[~np.isnan(r)]
        n += rr.size
        if sigma_given[o]:
            m2lnL += float(np.sum(rr**2))
        else:
            m2lnL += rr.size * math.log(max(float(np.mean(rr**2)), 1e-300))
            k_total += 1
    return m2lnL + 2 * k_total, m2lnL + k_total * math.log(max(n, 1))
