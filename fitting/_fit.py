"""The inverse problem: fit E', E'', G', G'', k_p to impacts. ``fit`` composes named stages: the problem
(``_Problem``: packed data, parameterisation, start), the globalisation (``fitting._globalization``), the local
fits (``fitting._programs``) and the report (``_report``: covariance, identifiability, goodness of fit)."""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings

import jax
import numpy as np

import viscoimpact_jax as vi
from viscoimpact_jax import _distributed
from viscoimpact_jax._factored import scene_factors
from viscoimpact_jax._scene import SCENE_FIELDS

from . import _covariance, _goodness
from ._data import Impacts
from ._globalization import Globalization, candidates, rank_candidates
from ._identifiability import identifiability
from ._loss import TANGENTIAL_OBSERVABLES, pack_data
from ._programs import _at_optimum, _local_fit, _loss_jit, _slot_dependence, evaluate_starts
from ._reach import row_number, unreachable_rows
from ._result import FitResult, FitStatus, RowIssue, _ahead
from ._solvers import RESULTS, LevenbergMarquardt, as_solver
from ._transforms import PARAMETERS, Parameterisation

DEPENDENCE_ROWS = 16  # rows of the first structural-dependence check (_dependent_slots)


class ClosedFormBiasWarning(UserWarning):
    """A fit with the closed form: the paper's approximation, biased on rebounds of the nonlinear equations."""


CLOSED_FORM_WARNING = (
    "the closed form is the paper's equal-work approximation of Eqs. (25), (53); fitted to rebounds of the "
    "nonlinear equations it misstates the moduli (E'' by +170 % at tan_E = 0.12, with error bars that do not "
    "show it; docs/verdicts.md). Use the default --method similarity for measured data.")


# --- initial values -----------------------------------------------------------------------------------

def default_initial(impacts: Impacts, fix: dict, tie_poisson) -> dict:
    """A data-driven start: tan_E from the mean restitution (Eq. 39'), k_p E' from the contact times
    (contact_time scales as (k_p E')^(-2/5) at fixed tan_E), G' = E'/3, tan_G = 0.2, k_p = sqrt(2)."""
    obs = impacts.observed
    k_p = fix.get("k_p", math.sqrt(2.0))
    tan_E = fix.get("tan_E", 0.1)
    if "restitution" in obs and np.any(~np.isnan(obs["restitution"])) and "tan_E" not in fix:
        kx = float(np.nanmean(obs["restitution"]))
        tan_E = min(max(math.pi / 3 * (1 - kx) / (1 + kx), 0.003), 0.3)  # Eq. (39')
    E1 = fix.get("E_storage", 1e7)
    if "contact_time" in obs and np.any(~np.isnan(obs["contact_time"])) and "E_storage" not in fix:
        K0 = 1e7 * k_p
        # the closed form's contact times at k_p E' = K0 (Eqs. 41, 78), on the host: no compiled program
        f = scene_factors(impacts.radius, impacts.mass, impacts.v_normal, impacts.v_tangential, impacts.spin, xp=np)
        tau0 = f.time_scale * vi.ClosedForm().normal_curves(tan_E)[1] * K0**-0.4
        ratio = np.nanmedian(tau0 / obs["contact_time"])
        E1 = K0 * ratio**2.5 / k_p
    params = {"E_storage": E1, "E_loss": tan_E * E1, "k_p": k_p}
    G1 = E1 / 3.0 if tie_poisson is None else E1 / (2 * (1 + tie_poisson))
    G1 = fix.get("G_storage", G1)
    params.update(G_storage=G1, G_loss=fix.get("tan_G", 0.2) * G1)
    if "E_loss" in fix:
        params["E_loss"] = fix["E_loss"]
        params["E_storage"] = max(params["E_storage"], fix["E_loss"] / 0.25)
    if "G_loss" in fix:
        params["G_loss"] = fix["G_loss"]
        params["G_storage"] = max(params["G_storage"], fix["G_loss"] / 0.5)
    return params


# --- the public entry point ---------------------------------------------------------------------------

def fit(impacts: Impacts, *, method=None, init=None, fix=None, tie_poisson=None, optimizer=None,
        max_steps: int = 500, tol: float = 1e-10, n_starts: int = 1, seed: int = 0, progress=None,
        globalize: bool | None = None, globalization: Globalization | None = None,
        drop_unreachable: bool = False, model=None, fit_friction: bool = False):
    """Fit the material to ``impacts``; see the module and README for the model of the data.

    Args:
        impacts: ``Impacts`` (from ``load_impacts`` or ``Impacts.from_arrays``).
        method: ``Similarity()`` (default: the nonlinear Eqs. 25 and 53), ``Numerical(...)`` (the same
            equations, adaptively integrated) or ``ClosedForm()`` (the paper's approximation; biased on
            measured data, see CLOSED_FORM_WARNING).
        init: starting values, a dict of parameter -> value or a ``Material``; default: data-driven.
        fix: parameter -> value to hold (E_storage, E_loss, G_storage, G_loss, k_p, tan_E, tan_G, k_h, friction).
        tie_poisson: nu, to tie G' = E' / (2 (1 + nu)).
        optimizer: a solver (``fitting._solvers``): ``fitting.LevenbergMarquardt()`` (default: a trust-region
            Gauss-Newton solver on the residuals' Jacobian), ``fitting.LBFGS()`` (optax L-BFGS; with the closed
            form its result is polished by at most 5 Gauss-Newton steps), ``fitting.Optax(transformation)``, or a
            bare optax GradientTransformation (wrapped in ``Optax``).
        max_steps: stop after max_steps optimiser steps.
        tol: stop when |grad| of the mean loss < tol (in z-space); the LM also stops, converged, when its
            Gauss-Newton step is below its xtol.
        n_starts: > 1 runs a vmapped multi-start around init (log-uniform over two decades) and keeps the best.
        progress: optional callable(step, loss), called every 25 steps from inside the jitted loop.
        globalize: before the local fit, move each start into the best basin (``fitting._globalization``).
            False: plain local fits. None (default): True for Similarity and the closed form, False for the
            numerical method.
        globalization: its grids and thresholds (``Globalization()`` by default).
        fit_friction: fit the Coulomb mu too (from init or 0.3; Numerical only; docs/fitting.md, "Friction").
        drop_unreachable: leave out the rows whose observations the method cannot produce at any parameter
            value (``FitResult.unreachable_rows``); by default they are fitted and make the fit inadequate.
        model: a rate-dependent material model class (``vi.KelvinVoigt``, ``vi.Zener``, ``vi.FractionalZener``,
            ``vi.Prony``): fitted as by ``fitting.fit_rate_model`` (fix and init by the model's field names),
            giving a ``RateFitResult``. None or ``vi.Material``: constant moduli, a ``FitResult``.

    The result says whether the model describes the data (``FitResult.adequate``, ``goodness``), which rows
    are outside the domain at the optimum (``invalid_rows``) and which the method cannot reach.
    """
    if model is not None and model.rate_dependent:  # from the constant fit (fitting._rate_fit)
        from ._rate_fit import constant_fix, fit_from_constant
        base = fit(impacts, method=method, fix=constant_fix(fix), tie_poisson=tie_poisson)
        return fit_from_constant(impacts, model, base, method=method, fix=fix, tie_poisson=tie_poisson, init=init)
    user_method = vi.Similarity() if method is None else method
    _check_friction(fix, user_method, fit_friction)
    optimizer = as_solver(optimizer)
    if user_method.approximate:
        warnings.warn(CLOSED_FORM_WARNING, ClosedFormBiasWarning, stacklevel=2)
    method = user_method.for_derivatives()
    unreachable = unreachable_rows(impacts, user_method)
    kept = _kept_rows(impacts, unreachable, drop_unreachable)
    fitted = impacts if kept.size == impacts.n_rows else impacts.subset(kept)
    if globalize is None:
        globalize = not method.expensive_to_compile
    g = Globalization() if globalization is None else globalization
    build = functools.partial(_Problem.build, fitted, fix, tie_poisson, init, fit_friction)
    kw = dict(max_steps=max_steps, tol=tol, n_starts=n_starts, seed=seed, progress=progress, globalize=globalize,
              compiled=functools.partial(_slip_check_ahead, user_method))
    problem, run = _build_and_run(build, method, optimizer, g, kw)
    return _report(problem, run, impacts, kept, unreachable, user_method, optimizer, drop_unreachable, g, tol,
                   max_steps)


def _kept_rows(impacts, unreachable, drop_unreachable) -> np.ndarray:
    """The indices of the rows to fit: all, or all but the unreachable ones with ``drop_unreachable``."""
    kept = np.arange(impacts.n_rows)
    if unreachable and drop_unreachable:
        kept = np.setdiff1d(kept, [u.index for u in unreachable])
        if kept.size == 0:
            raise ValueError("every row is unreachable by the method (see unreachable_rows); nothing to fit")
    return kept


def _build_and_run(build, method, optimizer, g, kw) -> tuple:
    """The problem (``build(check_dependence=...)``) and ``_run``'s output. Where the globalisation ranks its
    candidates through the host loop, that loop's first evaluation (the Jacobian at every start) shows which
    slots the data depend on, and the structural check compiles no program of its own; only where a slot moves
    no residual there is the problem built again with the check, and fitted again."""
    in_ranking = kw["globalize"] and isinstance(optimizer, LevenbergMarquardt)
    problem = build(check_dependence=not in_ranking)
    run = _run(problem, method, optimizer, g, **kw)
    if run is None:
        problem = build()
        run = _run(problem, method, optimizer, g, **kw)
    return problem, run


@dataclasses.dataclass(frozen=True)
class _Problem:
    """The packed data and the parameterisation of one fit: observables, device data, the slots' base values,
    the slots the data depend on (``param``; every free slot where ``dependence_checked`` is False), the start
    z0 and the parameters no column depends on."""

    impacts: Impacts
    observables: tuple
    data: dict
    base: dict
    param: Parameterisation
    z0: np.ndarray
    structural_zero: tuple
    dependence_checked: bool = True

    @classmethod
    def build(cls, impacts, fix, tie_poisson, init, fit_friction=False, check_dependence=True) -> "_Problem":
        """check_dependence False: every free slot is kept, and ``dependence_checked`` is False (the caller
        checks, ``_every_slot_moves``)."""
        fix = dict(fix or {})
        param = Parameterisation.build(fix, tie_poisson, fit_friction)
        observables = tuple(o for o in impacts.observables if np.any(~np.isnan(impacts.observed[o])))
        if not observables:
            raise ValueError("no observed values to fit")
        data = pack_data(impacts, observables)
        if isinstance(init, vi.Material):
            init = {n: float(getattr(init, n)) for n in PARAMETERS}
        unknown = set(init or {}) - set(PARAMETERS)
        if unknown:
            raise ValueError(f"unknown init keys {sorted(unknown)}; use {', '.join(PARAMETERS)}")
        start = {} if set(init or {}) >= set(PARAMETERS[:5]) else default_initial(impacts, param.fixed_dict, tie_poisson)
        start.update({k: float(v) for k, v in (init or {}).items()})
        slots = param.all_slots_from_parameters(start)
        param, fixed = param.split()  # fixed values as data: another value runs the same compiled programs
        base = jax.device_put({**{s: np.asarray(v) for s, v in slots.items()},
                               "fixed": {n: np.asarray(v) for n, v in fixed.items()}})
        used = (_dependent_slots(np.asarray([slots[s] for s in param.free], data["obs"].dtype), base, data,
                                 observables, param) if check_dependence else list(param.free))
        if not used:
            raise ValueError("no free parameter affects the observed columns")
        structural_zero = tuple(_covariance.SLOT_PARAMETER[s] for s in param.free if s not in used)
        param_used = param.with_free(used)
        z0 = np.asarray([slots[s] for s in param_used.free], data["obs"].dtype)
        return cls(impacts, observables, data, base, param_used, z0, structural_zero, check_dependence)


def _dependent_slots(z, base, data, observables, param) -> list:
    """The free slots whose Jacobian column is not exactly zero at z (structural dependence; the closed form
    has the same structure as the other methods and compiles in a fraction of their time)."""
    check = functools.partial(_slot_dependence, z, base, data, observables=observables, method=vi.ClosedForm(),
                              param=param)
    dependence = np.asarray(check(rows=DEPENDENCE_ROWS))  # the first rows settle it when every slot matters
    if not dependence.all():
        dependence = np.asarray(check())
    # the closed form has no Coulomb limit: a fitted friction is kept (fit() admits it with Numerical only)
    return [s for s, d in zip(param.free, dependence) if d or s == "log_friction"]


def _every_slot_moves(evaluation) -> bool:
    """Whether every free slot moves some weighted residual at some start: a nonzero diagonal of J^T J in
    ``evaluate_starts``' output (structural dependence, as ``_dependent_slots``)."""
    H = evaluation[0][0]
    return bool(np.all(np.any(np.diagonal(H, axis1=-2, axis2=-1) != 0, axis=0)))


def _starts(z0, free, n_starts, seed) -> np.ndarray:
    """The start z0 and n_starts - 1 random ones around it: log-slots over +-1 decade, logits over +-2."""
    if n_starts <= 1:
        return z0[None]
    spread = np.where([s.startswith("log_") for s in free], math.log(10.0), 2.0)
    offsets = np.random.default_rng(seed).uniform(-1.0, 1.0, (n_starts - 1, z0.size)) * spread
    return np.concatenate([z0[None], z0[None] + offsets], axis=0).astype(z0.dtype)


def _run(problem, method, optimizer, g, *, max_steps, tol, n_starts, seed, progress, globalize,
         compiled=None) -> dict | None:
    """Globalise (optionally), rank the candidates and fit locally: the host copy of ``_local_fit``'s output,
    plus "implausible" (a lower-loss candidate with an implausible k_p was passed over: its loss and k_p).
    None where the problem's structural check was left to the ranking and a slot moves no residual there.
    ``compiled(problem)``: called once, after the structural check's evaluation where the ranking does that
    check (its program then compiled), else before the ranking or the local fits."""
    pr = problem
    z0s = _starts(pr.z0, pr.param.free, n_starts, seed)
    data_x, impacts_x = pr.data, pr.impacts
    if globalize and pr.impacts.n_rows > g.explore_rows:
        rows = np.random.default_rng(seed).choice(pr.impacts.n_rows, g.explore_rows, replace=False)
        impacts_x = pr.impacts.subset(np.sort(rows))
        data_x = pack_data(impacts_x, pr.observables)
    tol_arr = np.asarray(tol, pr.z0.dtype)
    cands = (candidates(z0s, impacts_x, pr.base, data_x, pr.observables, method, pr.param, tol, optimizer, g)
             if globalize else z0s[:, None, :])
    local = functools.partial(_local_fit, base=pr.base, data=pr.data, tol=tol_arr, observables=pr.observables,
                              method=method, param=pr.param, optimizer=optimizer, max_steps=max_steps,
                              runaway=g.runaway, progress=progress)
    n_s = cands.shape[0]
    compiled = compiled or (lambda _: None)
    if cands.shape[1] == 1:  # one candidate per start: one device call fits, polishes and reports
        compiled(pr)
        out = _starts_over_devices(local, cands[:, 0], np.zeros(n_s, dtype=bool))
        implausible = None
    else:  # rank each start's candidates on the exploration rows, then refine its pick on all rows
        steps = min(max_steps, g.explore_steps_for(optimizer))
        first = None
        if not pr.dependence_checked:
            first = evaluate_starts(cands.reshape(-1, cands.shape[-1]), pr.base, data_x, observables=pr.observables,
                                    method=method, param=pr.param)
            if not _every_slot_moves(first):
                return None
        compiled(pr)
        z, loss, runaway, pick, implausible, last = rank_candidates(cands, pr, data_x, tol_arr, method, optimizer,
                                                                    steps, max_steps, g, first)
        sel = np.arange(n_s)
        if data_x is pr.data:  # the ranking's compiled solve, and its evaluation at the picks, on the same rows
            local = functools.partial(local, pad_to=cands.shape[0] * cands.shape[1], first_evaluation=last)
        out = _starts_over_devices(local, np.asarray(z[sel, pick]), np.asarray(runaway[sel, pick]))
    out.update(implausible=implausible, first_candidates=cands[:, 0])
    return out


def _starts_over_devices(local, Z0, flagged) -> dict:
    """``local(Z0, flagged)`` on the host: the starts split over the devices of every process when their number
    is a multiple of the device count (several processes: each runs its share, the results are gathered), else
    all on the default device."""
    mesh = _distributed.global_mesh()
    if mesh.devices.size == 1 or Z0.shape[0] % mesh.devices.size:
        return jax.device_get(local(Z0, flagged))
    rows = _distributed.sharded(mesh)
    return _distributed.fetch_full(local(_distributed.put_full(Z0, rows), _distributed.put_full(flagged, rows)))


def _status_text(run, best, tol, max_steps, runaway) -> tuple[FitStatus, str]:
    """How the start ``best`` ended, as a ``FitStatus`` and in words."""
    finite = math.isfinite(float(run["loss"][best]))
    steps, gnorm = int(run["steps"][best]), float(run["gnorm"][best])
    if not finite and run["runaway"][best]:
        return FitStatus.RAN_OFF, ("every candidate ran off along an undetermined direction (a log-parameter moved "
                                   f"by more than e^{runaway:g}); fix a parameter or add observations")
    if not finite:
        return FitStatus.NONFINITE_LOSS, "the loss is not finite at any start"
    code = RESULTS(int(run["result"][best]))
    if code == RESULTS.successful:
        return FitStatus.GRADIENT_BELOW_TOL, f"converged: |grad| = {gnorm:.2e} < tol = {tol:g} after {steps} steps"
    if code == RESULTS.step_below_xtol:
        return FitStatus.STEP_BELOW_XTOL, (f"converged: the Gauss-Newton step is below xtol (|grad| = {gnorm:.2e}, "
                                           f"at the rounding floor of this problem) after {steps} steps")
    if code == RESULTS.decrease_below_ftol:
        return FitStatus.DECREASE_BELOW_FTOL, (
            f"converged: no trial step lowered the cost and the Gauss-Newton model predicts less than ftol of it "
            f"(|grad| = {gnorm:.2e}, at the noise floor of the method) after {steps} steps")
    float32 = np.asarray(run["loss"]).dtype == np.float32
    if code == RESULTS.stalled:
        return FitStatus.STALLED, (
            f"not converged: the line search failed with a step below xtol after {steps} steps, at |grad| = "
            f"{gnorm:.2e} >= tol = {tol:g}: the loss is flat to its own rounding there ("
            + ("float32: use float64 data or " if float32 else "use ") + "the default LevenbergMarquardt solver)")
    if steps < max_steps:
        return FitStatus.STALLED, (
            f"not converged: no trial step lowered the cost after {steps} of max_steps = {max_steps} steps, and "
            f"no convergence test passed (|grad| = {gnorm:.2e} >= tol = {tol:g})"
            + ("; float32 data: use float64" if float32 else ""))
    return FitStatus.MAX_STEPS, (f"not converged: |grad| = {gnorm:.2e} >= tol = {tol:g} after {steps} steps "
                                 f"(max_steps = {max_steps})")


def _optimum(problem, run, method):
    """The report arrays at the best start (``_at_optimum``), recomputed at that start's initial candidate when
    no start reached a finite loss; and the index of the best start and its loss."""
    loss = np.array(run["loss"])
    best = int(np.argmin(loss))
    at = run["report"]
    if not np.isfinite(loss[best]):
        pr = problem
        z_best = run["first_candidates"][best]
        loss[best] = float(_loss_jit(z_best, pr.base, pr.data, observables=pr.observables, method=method,
                                     param=pr.param))
        at = jax.device_get(_at_optimum(z_best, run["z"], pr.base, pr.data, observables=pr.observables,
                                        method=method, param=pr.param))
    return at, best, loss


def _row_issues(impacts, kept, status) -> tuple:
    """``RowIssue``s of the rows whose Status at the optimum is not SUCCESSFUL (indices of ``impacts``)."""
    out = []
    for j in np.flatnonzero(status != 0):
        code = vi.Status(int(status[j]))
        i = int(kept[j])
        out.append(RowIssue(i, row_number(impacts, i), code.name, code.message))
    return tuple(out)


def _report(problem, run, impacts, kept, unreachable, user_method, optimizer, dropped, g, tol,
            max_steps) -> FitResult:
    """Covariance, identifiability and goodness of fit at the optimum, as a ``FitResult``."""
    pr = problem
    at, best, loss = _optimum(pr, run, user_method.for_derivatives())
    result, status = _status_text(run, best, tol, max_steps, g.runaway)
    n_obs = len(pr.observables)
    state = np.rint(at["status"]).astype(int)
    cells = np.asarray(pr.data["mask"]) & (state == 0)[None, :]
    r = np.where(cells, at["r"].reshape(n_obs, -1), np.nan)
    sigma_given = np.array([pr.impacts.sigma.get(o) is not None for o in pr.observables])
    k = len(pr.param.free)
    s2 = _covariance.observable_variances(r, cells, sigma_given, k)
    weights = np.repeat(1.0 / s2, r.shape[1]) * cells.reshape(-1)
    J_z, H = at["JT"].T, at["dlogp_dz"]
    free_idx = _covariance.slot_parameters(H, pr.param.free)
    names = [PARAMETERS[i] for i in free_idx]
    fixed = tuple(p for p in PARAMETERS if not np.any(H[PARAMETERS.index(p)] != 0) and p not in pr.structural_zero)
    J_theta = J_z @ np.linalg.pinv(H[free_idx])  # structure only: the noise weights do not change what is determined
    ident = identifiability(J_theta, names, pr.structural_zero, fixed)
    values = {n: float(v) for n, v in zip(PARAMETERS, at["parameters"])}
    ident.warnings.extend(_k_p_warnings(run, best, values, "k_p" in names, g))
    undetermined = {n for n in PARAMETERS if n in pr.structural_zero or (n not in fixed and not ident.determined[n])}
    cov_logp = _covariance.log_parameter_covariance(J_z, weights, H)
    std, corr = _covariance.standard_errors(cov_logp, values, undetermined, fixed)
    dtype = pr.data["obs"].dtype
    k_h = float(pr.param.fixed_values(pr.base).get("k_h", 1.0))
    friction = None if values["friction"] == math.inf else values["friction"]  # None: the no-slip path
    material = vi.Material(*(np.asarray(v, dtype) for v in at["parameters"][:5]), np.asarray(k_h, dtype), friction)
    residuals_ = {o: r[j] for j, o in enumerate(pr.observables)}
    invalid = _row_issues(impacts, kept, state)
    goodness = _goodness.assess(residuals_, dict(zip(pr.observables, sigma_given)), k,
                                _goodness.covariates(pr.impacts), approximate_method=user_method.approximate,
                                unreachable=() if dropped else unreachable, invalid_rows=invalid)
    h = run["hist"][best]
    # the default friction (inf, no slip) is fixed internally, but only a friction the user fixed is listed
    fixed_all = tuple(p for p in fixed if p != "friction") + tuple(k for k in ("k_h", "friction")
                                                                   if k in pr.param.fixed_dict)
    if "friction" not in fixed_all and "friction" not in names:  # the no-slip default: not a parameter of this fit
        values, std = _without_friction(values), _without_friction(std)
    return FitResult(
        material=material, parameters=values, std_errors=std, correlation=corr,
        residuals={o: _all_rows(v, kept, impacts.n_rows) for o, v in residuals_.items()},
        predictions={o: _all_rows(at["pred"][j], kept, impacts.n_rows) for j, o in enumerate(pr.observables)},
        loss_history=h[~np.isnan(h)],
        loss=float(loss[best]), converged=result.converged, status=status, identifiability=ident, fixed=fixed_all,
        n_rows=impacts.n_rows, n_steps=int(run["steps"][best]),
        starts={"loss": loss, "converged": RESULTS.converged(np.asarray(run["result"])) & np.isfinite(loss),
                "parameters": {n: v for n, v in zip(PARAMETERS, at["starts"]) if n in values}},
        goodness=goodness, result=result, invalid_rows=invalid, unreachable_rows=unreachable, dropped_unreachable=dropped,
        method=user_method, optimizer=optimizer, observables=pr.observables,
        scenes=_fitted_scenes(pr),
        linearization={"free": pr.param.free, "observables": pr.observables, "rows": kept,
                       "r": np.asarray(at["r"]).reshape(-1), "JT": np.asarray(at["JT"])},
        log_covariance=cov_logp)


def _slip_check_ahead(user_method, problem) -> None:
    """Start compiling the Coulomb check where the result will have one (``_SlipCheckAhead``; off unless the
    caller turned it on): the scenes, dtype and structure of the no-slip material it will be called with."""
    no_slip = "log_friction" not in problem.param.free and problem.param.fixed_dict.get("friction", math.inf) == math.inf
    if no_slip and any(o in TANGENTIAL_OBSERVABLES for o in problem.observables):
        _ahead.start(_fitted_scenes(problem), problem.data["obs"].dtype, user_method)


def _fitted_scenes(problem) -> vi.Scene:
    """The fitted rows' scenes, as ``FitResult.scenes`` holds them for its Coulomb check."""
    return vi.Scene(*(np.asarray(getattr(problem.impacts, f)) for f in SCENE_FIELDS))


def _without_friction(d: dict) -> dict:
    return {k: v for k, v in d.items() if k != "friction"}


def _check_friction(fix, method, fit_friction=False) -> None:
    """A finite fixed friction, or a fitted one, is a Coulomb limit, which only a stick-slip method integrates."""
    mu = dict(fix or {}).get("friction", math.inf)
    if fit_friction and not getattr(method, "stick_slip", False):
        raise ValueError(f"fit_friction needs method=Numerical() (--method numerical): {type(method).__name__} is a "
                         "no-slip method, on which friction has no effect")
    if mu != math.inf and not getattr(method, "stick_slip", False):
        raise ValueError(
            f"friction = {mu:g} is a Coulomb limit, which only Numerical() integrates: use method=Numerical() "
            f"(--method numerical). {type(method).__name__} is a no-slip method: it fits friction = inf and reports "
            "friction_required, the smallest mu at which its solution does not slide (FitResult.slip_check)")


def _all_rows(values, kept, n_rows) -> np.ndarray:
    """Per-row values of the fitted rows, at their places among all n_rows rows (NaN where a row was dropped)."""
    if kept.size == n_rows:
        return values
    out = np.full(n_rows, np.nan, dtype=np.result_type(values, np.float32))
    out[kept] = values
    return out


def _k_p_warnings(run, best, values, k_p_free, g) -> list:
    """The k_p plausibility rule (``Globalization.k_p_range``) on the final result, and a passed-over
    lower-loss candidate."""
    out = []
    lo, hi = g.k_p_range
    if k_p_free and not lo <= values["k_p"] <= hi:
        out.append(f"the fitted k_p = {values['k_p']:.3g} lies outside the plausible range {lo:g}-{hi:g}: the data "
                   "may trade k_p against G' (Eq. 46) rather than measure it. Fix k_p (--fix k_p=...) if it is known.")
    imp = run["implausible"]
    if imp is not None and np.isfinite(imp[best, 0]):
        alt, alt_kp, picked = imp[best]
        out.append(f"a lower loss ({alt:.6g} against {picked:.6g}, ranking the start candidates) exists at k_p = "
                   f"{alt_kp:.3g}, outside the plausible range {lo:g}-{hi:g}; it trades k_p against G' (Eq. 46) "
                   "and was not chosen. Fix k_p (--fix k_p=...) if it is known.")
    return out