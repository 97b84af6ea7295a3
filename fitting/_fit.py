"""The inverse problem: fit E', E'', G', G'', k_p to impacts. ``fit`` composes named stages: the problem
(``_Problem``: packed data, parameterisation, start), the globalisation (``fitting._solver.globalization``), the local
fits (``fitting._compile.programs``) and the report (``_report``: covariance, identifiability, goodness of fit)."""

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

from ._problem.errors import FitInputError
from ._uncertainty import covariance as _covariance
from ._report import goodness as _goodness
from ._problem.data import Impacts
from ._solver.globalization import Globalization, candidates, rank_candidates
from ._uncertainty.determined import determined
from ._problem.loss import TANGENTIAL_OBSERVABLES, pack_data
from ._problem import hold as _hold
from ._report.advice import Context
from ._problem.priors import MAX_DEFORMATION, Constraints, as_priors, prior_arrays
from ._compile.programs import _at_optimum, _local_fit, _loss_jit, _parameters_jit, _slot_dependence, evaluate_starts
from ._problem.reach import row_issues as _row_issues
from ._problem.reach import unreachable_rows
from ._report.result import FitResult, FitStatus, _ahead
from ._solver.solvers import RESULTS, LevenbergMarquardt, as_solver
from ._problem.transforms import K_P_BOUNDS, PARAMETERS, SLOTS, Parameterisation

DEPENDENCE_ROWS = 16  # rows of the first structural-dependence check (_dependent_slots)


class ClosedFormBiasWarning(UserWarning):
    """A fit with the closed form: the paper's approximation, biased on rebounds of the nonlinear equations."""


CLOSED_FORM_WARNING = (
    "the closed form is the paper's equal-work approximation of Eqs. (25), (53); fitted to rebounds of the "
    "nonlinear equations it misstates the moduli (E'' by +170 % at tan_E = 0.12, with error bars that do not "
    "show it; docs/verdicts.md). Use the default --method similarity for measured data.")


# --- initial values -----------------------------------------------------------------------------------

START_DEFORMATION = 0.5  # without contact times, the start keeps every row within half the deformation limit


def default_initial(impacts: Impacts, fix: dict, tie_poisson, max_deformation=math.inf) -> dict:
    """A data-driven start: tan_E from the mean restitution (Eq. 39'), k_p E' from the contact times
    (contact_time scales as (k_p E')^(-2/5) at fixed tan_E), G' = E'/3, tan_G = 0.2, k_p = sqrt(2). Without
    contact times E' = 1e7 Pa, or the softest E' that keeps every row's elastic (Hertz) compression within
    START_DEFORMATION of ``max_deformation`` (x_m / R)."""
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
    elif "E_storage" not in fix and math.isfinite(max_deformation):
        f = scene_factors(impacts.radius, impacts.mass, impacts.v_normal, xp=np)
        # x_H / R = s_1 / R (k_p E')^(-2/5) (Eq. 41 with k_x = 1)
        E1 = max(E1, (float(np.max(f.s1_over_R)) / (START_DEFORMATION * max_deformation)) ** 2.5 / k_p)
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
        drop_unreachable: bool = False, model=None, fit_friction: bool = False, bounds=None,
        max_deformation: float | None = MAX_DEFORMATION, priors=None, hold: bool = True):
    """Fit the material to ``impacts``; see the module and README for the model of the data.

    Args:
        impacts: ``Impacts`` (from ``load_impacts`` or ``Impacts.from_arrays``).
        method: ``Similarity()`` (default: the nonlinear Eqs. 25 and 53), ``Numerical(...)`` (the same, adaptively
            integrated) or ``ClosedForm()`` (the paper's approximation; biased on measured data).
        init: starting values, a dict of parameter -> value or a ``Material``; default: data-driven.
        fix: parameter -> value to hold (E_storage, E_loss, G_storage, G_loss, k_p, tan_E, tan_G, k_h, friction).
        tie_poisson: nu, to tie G' = E' / (2 (1 + nu)).
        optimizer: ``fitting.LevenbergMarquardt()`` (default), ``fitting.LBFGS()``, ``fitting.Optax(...)`` or a
            bare optax GradientTransformation.
        max_steps: stop after max_steps optimiser steps.
        tol: stop when |grad| of the mean loss < tol (in z-space); the LM also stops when its step is below xtol.
        n_starts: > 1 runs a vmapped multi-start around init (log-uniform over two decades).
        progress: optional callable(step, loss), called every 25 steps from inside the jitted loop.
        globalize: move each start into the best basin first (None: True but for the numerical method).
        globalization: the globalisation's grids and thresholds (``Globalization()`` by default).
        fit_friction: fit the Coulomb mu too (Numerical only; docs/fitting.md, "Friction").
        drop_unreachable: leave out the rows the model cannot produce (``FitResult.unreachable_rows``).
        model: a rate-dependent model class (``vi.Zener``, ...): a ``RateFitResult``, as ``fit_rate_model``.
        bounds: {"k_p": (low, high)}, the range of a fitted k_p through the parameterisation (default (0.5, 4));
            {"k_p": None}: unbounded.
        max_deformation: the largest max_compression / radius of a valid row (default 0.1, the paper's
            small-deformation premise); None: no limit.
        priors: name -> (value, rel) or ``fitting.Prior``: log-normal priors (median, relative standard deviation)
            on E_storage, E_loss, G_storage, G_loss, k_p or friction, in the fit and its covariance.
        hold: hold each parameter that the data and priors do not determine (``fitting._problem.hold``).

    The result says whether the model describes the data (``adequate``), and what is held (``held``).
    """
    constraints = _constraints(bounds, max_deformation, priors, hold)
    if model is not None and model.rate_dependent:  # from the constant fit (fitting._rate.fit)
        return _rate_fit(impacts, model, method, fix, tie_poisson, init, constraints)
    user_method = vi.Similarity() if method is None else method
    _check_friction(fix, user_method, fit_friction)
    optimizer = as_solver(optimizer)
    if user_method.approximate:
        warnings.warn(CLOSED_FORM_WARNING, ClosedFormBiasWarning, stacklevel=2)
    method = user_method.for_derivatives()
    unreachable = unreachable_rows(impacts, user_method)
    kept = _kept_rows(impacts, unreachable, drop_unreachable)
    fitted = impacts if kept.size == impacts.n_rows else impacts.subset(kept)
    globalize = not method.expensive_to_compile if globalize is None else globalize
    g = Globalization() if globalization is None else globalization
    build = functools.partial(_Problem.build, fitted, fix, tie_poisson, init, fit_friction,
                              constraints=constraints)
    kw = dict(max_steps=max_steps, tol=tol, n_starts=n_starts, seed=seed, progress=progress, globalize=globalize,
              compiled=functools.partial(_slip_check_ahead, user_method))
    problem, run = _build_and_run(build, method, optimizer, g, kw)
    held = {}
    if constraints.hold:
        problem, run, held = _hold_undetermined(problem, run, method, optimizer, g, kw)
    return _report(problem, run, impacts, kept, unreachable, user_method, optimizer, drop_unreachable, g, tol,
                   max_steps, held)


def _rate_fit(impacts, model, method, fix, tie_poisson, init, constraints):
    """``fit(model=...)`` of a rate-dependent model: from the constant fit, as ``fitting.fit_rate_model``."""
    from ._rate.fit import constant_fix, fit_from_constant

    if constraints.priors:
        raise FitInputError("priors apply to the constant-moduli fit; a rate model's parameters take fix=")
    base = fit(impacts, method=method, fix=constant_fix(fix), tie_poisson=tie_poisson,
               bounds={"k_p": constraints.k_p_bounds}, max_deformation=constraints.max_deformation)
    return fit_from_constant(impacts, model, base, method=method, fix=fix, tie_poisson=tie_poisson, init=init,
                             constraints=constraints)


def _constraints(bounds, max_deformation, priors, hold) -> Constraints:
    """The ``Constraints`` of fit's arguments (bounds: {"k_p": (low, high) or None}, None: the default)."""
    bounds = dict(bounds or {})
    unknown = set(bounds) - {"k_p"}
    if unknown:
        raise FitInputError(f"bounds apply to k_p only, got {sorted(unknown)}; a modulus known from elsewhere takes "
                         "a prior (priors=) or a fix (fix=)")
    return Constraints(bounds.get("k_p", K_P_BOUNDS), max_deformation, priors or {}, hold)


def _hold_undetermined(problem, run, method, optimizer, g, kw) -> tuple:
    """Hold what the data and priors do not determine (``fitting._problem.hold``), one parameter at a time: move the
    optimum along the loose direction to the held value, hold the slot there and fit on, with the same
    compiled programs. Returns the problem (its base holding the held slots), the run, and parameter -> (value,
    where the value comes from, the direction's 1-sigma spread in log before it was held). Nothing is held at an
    end point where rows are invalid, and a hold that leaves rows invalid is undone."""
    held, slots = {}, {}
    for _ in range(_hold.MAX_HOLDS):
        at, best, loss = _optimum(problem, run, method)
        if not np.isfinite(loss[best]) or np.any(np.rint(at["status"]) != 0):
            break
        values = dict(zip(PARAMETERS, np.asarray(at["parameters"], float)))
        free = problem.param.free
        left_out = [free.index(s) for s in slots]
        left_out += [free.index(problem.param.k_p_slot)] if _k_p_at_bound(values, problem.param) else []
        I = _hold.information(at, _cell_weights(problem, at), prior_arrays(problem.priors)["weight"])
        v, move, spread = _hold.loose_direction(I, at["dlogp_dz"], left_out)
        name, slot = (None, None) if v is None else _hold.parameter_to_hold(move, free, slots)
        if name is None:
            break
        start = dict(zip(PARAMETERS, np.asarray(jax.device_get(_parameters_at(run["first_candidates"][best],
                                                                               problem)), float)))
        value, source = _hold.hold_value(name, problem.priors, start, problem.param.k_p_bounds)
        moved = problem.param.all_slots_from_parameters(
            _hold.held_tangent(_hold.along(values, move, name, value), name, start))
        z = np.array([slots.get(s, moved[s]) for s in free])
        trial = problem.holding({**slots, slot: moved[slot]})
        refit = _refit(trial, run, method, optimizer, g, kw, z)
        if not _all_valid(trial, refit, method):
            break
        slots[slot] = moved[slot]
        problem, run, held[name] = trial, refit, {"source": source, "spread_1sigma": spread, "slot": slot,
                                                  "z": float(slots[slot])}
    return problem, run, held


def _all_valid(problem, run, method) -> bool:
    at, best, loss = _optimum(problem, run, method)
    return bool(np.isfinite(loss[best]) and not np.any(np.rint(at["status"]) != 0))


def _k_p_at_bound(values, param) -> bool:
    return param.k_p_bounds is not None and any(abs(values["k_p"] - b) <= AT_BOUND_RTOL * b
                                                for b in param.k_p_bounds)


def _parameters_at(z, problem):
    p = _parameters_jit(np.asarray(z), problem.base, param=problem.param)
    return [p[n] for n in PARAMETERS]


def _refit(problem, run, method, optimizer, g, kw, z) -> dict:
    """The local fit again from z (k,), for ``problem``'s holds, at the shapes of ``run`` (``_run``'s output:
    as many starts, padded alike), so that it runs the programs compiled for the first."""
    tol = np.asarray(kw["tol"], problem.z0.dtype)
    local = functools.partial(_local_fit, base=problem.base, data=problem.data, tol=tol,
                              observables=problem.observables, method=method, param=problem.param,
                              optimizer=optimizer, max_steps=kw["max_steps"], runaway=g.runaway,
                              progress=kw["progress"], pad_to=run.get("pad_to"))
    Z0 = np.broadcast_to(np.asarray(z, problem.z0.dtype), np.shape(run["z"])).copy()
    out = _starts_over_devices(local, Z0, np.zeros(Z0.shape[0], bool))
    out.update(implausible=run["implausible"], first_candidates=run["first_candidates"], pad_to=run.get("pad_to"))
    return out


def _cell_weights(problem, at) -> np.ndarray:
    """The inverse noise variance of every cell (n_obs * n_rows,), 0 where not observed or invalid at the
    optimum: 1 with sigma columns, else the observable's own residual variance (``_covariance``)."""
    n_obs = len(problem.observables)
    state = np.rint(at["status"]).astype(int)
    cells = np.asarray(problem.data["mask"]) & (state == 0)[None, :]
    r = np.where(cells, np.asarray(at["r"]).reshape(n_obs, -1), np.nan)
    sigma_given = np.array([problem.impacts.sigma.get(o) is not None for o in problem.observables])
    s2 = _covariance.observable_variances(r, cells, sigma_given, len(problem.param.free))
    return np.repeat(1.0 / s2, r.shape[1]) * cells.reshape(-1)


def _kept_rows(impacts, unreachable, drop_unreachable) -> np.ndarray:
    """The indices of the rows to fit: all, or all but the unreachable ones with ``drop_unreachable``; never the
    rows beyond the arithmetic's range (status OUT_OF_RANGE: the model gives them no value)."""
    kept = np.arange(impacts.n_rows)
    dropped = [u.index for u in unreachable if drop_unreachable or u.status == "OUT_OF_RANGE"]
    if dropped:
        kept = np.setdiff1d(kept, dropped)
        if kept.size == 0:
            raise FitInputError("every row is unreachable by the method (see unreachable_rows); nothing to fit")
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
    priors: dict = dataclasses.field(default_factory=dict)  # name -> Prior (``fitting._problem.priors``)
    constraints: Constraints = Constraints()

    def holding(self, slots: dict) -> "_Problem":
        """This problem with the free slots of ``slots`` (slot -> value) held (``fitting._problem.hold``): new values
        in base, the same programs."""
        return dataclasses.replace(self, base=dict(self.base, hold=_hold_arrays(slots, self.z0.dtype)))

    @classmethod
    def build(cls, impacts, fix, tie_poisson, init, fit_friction=False, check_dependence=True,
              constraints=None) -> "_Problem":
        """check_dependence False: every free slot is kept, and ``dependence_checked`` is False (the caller
        checks, ``_every_slot_moves``). constraints: the bounds, deformation limit and priors (``Constraints``;
        the defaults where None)."""
        fix = dict(fix or {})
        c = Constraints() if constraints is None else constraints
        param = Parameterisation.build(fix, tie_poisson, fit_friction, c.k_p_bounds)
        priors = as_priors(c.priors, fix, c.k_p_bounds)
        observables = tuple(o for o in impacts.observables if np.any(~np.isnan(impacts.observed[o])))
        if not observables:
            raise FitInputError("no observed values to fit")
        data = pack_data(impacts, observables)
        if isinstance(init, vi.Material):
            init = {n: float(getattr(init, n)) for n in PARAMETERS}
        unknown = set(init or {}) - set(PARAMETERS)
        if unknown:
            raise FitInputError(f"unknown init keys {sorted(unknown)}; use {', '.join(PARAMETERS)}")
        start = ({} if set(init or {}) >= set(PARAMETERS[:5])
                 else default_initial(impacts, {**{n: p.value for n, p in priors.items()}, **param.fixed_dict},
                                      tie_poisson, c.deformation_limit))
        start.update({k: float(v) for k, v in (init or {}).items()})
        slots = param.all_slots_from_parameters(start)
        param, fixed = param.split()  # fixed values as data: another value runs the same compiled programs
        dtype = data["obs"].dtype
        base = jax.device_put({**{s: np.asarray(v) for s, v in slots.items()},
                               "fixed": {n: np.asarray(v) for n, v in fixed.items()},
                               "prior": prior_arrays(priors, dtype=dtype),
                               "max_deformation": np.asarray(c.deformation_limit, dtype)})
        used = (_dependent_slots(np.asarray([slots[s] for s in param.free], data["obs"].dtype), base, data,
                                 observables, param) if check_dependence else list(param.free))
        if not used:
            raise FitInputError("no free parameter affects the observed columns")
        structural_zero = tuple(_covariance.SLOT_PARAMETER[s] for s in param.free if s not in used)
        param_used = param.with_free(used)
        z0 = np.asarray([slots[s] for s in param_used.free], data["obs"].dtype)
        base = dict(base, hold=_hold_arrays({}, z0.dtype))
        return cls(impacts, observables, data, base, param_used, z0, structural_zero, check_dependence, priors, c)


def _hold_arrays(slots, dtype) -> dict:
    """base["hold"]: for every slot of SLOTS, whether it is held (``slots``: slot -> value) and at what value."""
    return jax.device_put({s: {"held": np.asarray(s in slots), "z": np.asarray(slots.get(s, 0.0), dtype)}
                           for s in SLOTS})


def _dependent_slots(z, base, data, observables, param) -> list:
    """The free slots whose Jacobian column is not exactly zero at z (structural dependence; the closed form
    has the same structure as the other methods and compiles in a fraction of their time)."""
    # without the deformation limit: its wall moves no residual but through k_p E'
    unlimited = dict(base, max_deformation=np.asarray(math.inf, z.dtype))
    check = functools.partial(_slot_dependence, z, unlimited, data, observables=observables, method=vi.ClosedForm(),
                              param=param)
    dependence, _ = (np.asarray(a) for a in check(rows=DEPENDENCE_ROWS))  # the first rows settle it when
    if not dependence.all():  # every slot matters
        dependence, any_valid = (np.asarray(a) for a in check())
        if not dependence.any() and not any_valid:  # every row invalid at the start: the fit says so at its end
            return list(param.free)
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
        pad_to = None
        if data_x is pr.data:  # the ranking's compiled solve, and its evaluation at the picks, on the same rows
            pad_to = cands.shape[0] * cands.shape[1]
            local = functools.partial(local, pad_to=pad_to, first_evaluation=last)
        out = _starts_over_devices(local, np.asarray(z[sel, pick]), np.asarray(runaway[sel, pick]))
        out["pad_to"] = pad_to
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


def _status_text(run, best, tol, max_steps, runaway, invalid=(), n_rows=0, at_noise_floor=False
                 ) -> tuple[FitStatus, str]:
    """How the start ``best`` ended, as a ``FitStatus`` and in words. An end point where rows are invalid
    (``invalid``, of ``n_rows``) is never converged. A solver that stopped because no trial step lowered the
    cost is converged where ``at_noise_floor`` (``_at_noise_floor``): one rule for the status and the exit
    code."""
    finite = math.isfinite(float(run["loss"][best]))
    steps, gnorm = int(run["steps"][best]), float(run["gnorm"][best])
    if finite and invalid:
        return FitStatus.INVALID_ROWS, _invalid_text(invalid, n_rows, gnorm, steps)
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
    if at_noise_floor and (code == RESULTS.stalled or steps < max_steps):
        return FitStatus.DECREASE_BELOW_FTOL, (
            f"converged: no trial step lowered the cost, and the Gauss-Newton model predicts a decrease within the "
            f"method's own noise (|grad| = {gnorm:.2e}) after {steps} steps")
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


def _invalid_text(invalid, n_rows, gnorm, steps) -> str:
    """The status of an end point where rows are invalid: how many, why, and a plateau of the wall."""
    reasons = sorted({r.status for r in invalid})
    every = len(invalid) >= n_rows
    where = "every row" if every else f"{len(invalid)} of {n_rows} rows"
    plateau = (" (a plateau of the validity wall: |grad| = 0, no direction leads back into the domain)"
               if every and gnorm == 0 else "")
    return (f"not a fit: {where} invalid at the end point ({', '.join(reasons)}) after {steps} steps{plateau}; "
            "the model's values there are not compared with the data")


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


def _report(problem, run, impacts, kept, unreachable, user_method, optimizer, dropped, g, tol, max_steps,
            held=None) -> FitResult:
    """Covariance, identifiability and goodness of fit at the optimum, as a ``FitResult``."""
    pr, held = problem, dict(held or {})
    at, best, loss = _optimum(pr, run, user_method.for_derivatives())
    state = np.rint(at["status"]).astype(int)
    invalid = _row_issues(impacts, kept, state)
    weights = _cell_weights(pr, at)
    result, status = _status_text(run, best, tol, max_steps, g.runaway, invalid, len(kept),
                                  _at_noise_floor(pr, at, weights, user_method))
    n_obs = len(pr.observables)
    cells = np.asarray(pr.data["mask"]) & (state == 0)[None, :]
    r = np.where(cells, at["r"].reshape(n_obs, -1), np.nan)
    sigma_given = np.array([pr.impacts.sigma.get(o) is not None for o in pr.observables])
    H = at["dlogp_dz"]
    names = [PARAMETERS[i] for i in _covariance.slot_parameters(H, pr.param.free)]
    values = {n: float(v) for n, v in zip(PARAMETERS, at["parameters"])}
    moved = pr.param.moved(pr.base)
    fixed = tuple(p for p in PARAMETERS if p not in moved and p not in pr.structural_zero and p not in held)
    at_bound = _at_bound(values, pr.param, names, at["deformation_ratio"], state == 0,
                         pr.constraints.deformation_limit)
    free = pr.param.free
    left_out = [i for i, s in enumerate(free) if bool(pr.base["hold"][s]["held"])]
    left_out += [free.index(pr.param.k_p_slot)] if "k_p" in at_bound and "k_p" in names else []
    det = determined(at, free, weights, prior_arrays(pr.priors)["weight"], left_out,
                     fixed + tuple(held) + tuple(n for n in at_bound if n == "k_p"), pr.structural_zero)
    ident = det.identifiability
    ident.warnings.extend(_k_p_warnings(run, best, values, "k_p" in names, g, pr.param.k_p_bounds))
    undetermined = {n for n in PARAMETERS if n in pr.structural_zero or
                    (n not in fixed and n not in held and not ident.determined[n])}
    std, corr = _covariance.standard_errors(det.log_covariance, values, undetermined | set(held), fixed)
    residuals_ = {o: r[j] for j, o in enumerate(pr.observables)}
    goodness = _goodness.assess(residuals_, dict(zip(pr.observables, sigma_given)), len(pr.param.free) - len(held),
                                _goodness.covariates(pr.impacts), approximate_method=user_method.approximate,
                                unreachable=() if dropped else unreachable, invalid_rows=invalid,
                                noise=user_method.relative_noise, context=_context(pr, user_method, held))
    # the default friction (inf, no slip) is fixed internally, but only a friction the user fixed is listed
    fixed_all = tuple(p for p in fixed if p != "friction") + tuple(k for k in ("k_h", "friction")
                                                                   if k in pr.param.fixed_dict)
    if "friction" not in fixed_all and "friction" not in names:  # the no-slip default: not a parameter of this fit
        values, std = _without_friction(values), _without_friction(std)
    h = run["hist"][best]
    return FitResult(
        material=_material(pr, at), parameters=values, std_errors=std, correlation=corr,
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
        log_covariance=det.log_covariance, constraints=pr.constraints,
        held={n: dict(h, value=values[n]) for n, h in held.items()},
        sources=det.sources, at_bound=at_bound)


def _context(problem, method, held) -> Context:
    """What the fit had, for the advice (``fitting._report.advice``)."""
    fixed = problem.param.fixed_dict
    friction = ("fitted" if "log_friction" in problem.param.free
                else "fixed" if fixed.get("friction", math.inf) != math.inf else "no-slip")
    return Context(problem.observables, tuple(fixed), tuple(held), method.approximate,
                   method.stick_slip, friction)


def _material(problem, at) -> vi.Material:
    """The fitted ``Material`` at the optimum, in the data's dtype (friction None: the no-slip path)."""
    dtype = problem.data["obs"].dtype
    k_h = float(problem.param.fixed_values(problem.base).get("k_h", 1.0))
    mu = float(at["parameters"][5])
    return vi.Material(*(np.asarray(v, dtype) for v in at["parameters"][:5]), np.asarray(k_h, dtype),
                       None if mu == math.inf else mu)


AT_BOUND_RTOL = 1e-3  # a fitted k_p within this of a bound is reported at that bound


def _at_bound(values, param, names, ratio, valid, limit) -> dict:
    """name -> the bound, in words, of a free parameter that sits at one (within AT_BOUND_RTOL): k_p at one of
    its bounds; E' (the stiffness k_p E') where the deepest valid row's max_compression / radius (``ratio``)
    is at the deformation limit, which then sets the stiffness instead of the data."""
    out = {}
    if "k_p" in names and param.k_p_bounds is not None:
        v = values["k_p"]
        out.update({"k_p": f"its bound {b:g}" for b in param.k_p_bounds if abs(v - b) <= AT_BOUND_RTOL * b})
    ratio = np.asarray(ratio, float)[np.asarray(valid)]
    stiff = next((n for n in ("E_storage", "k_p") if n in names and n not in out), None)
    if stiff and math.isfinite(limit) and ratio.size and float(ratio.max()) >= (1 - AT_BOUND_RTOL) * limit:
        out[stiff] = f"the deformation limit (max_compression / radius = {limit:g})"
    return out


def _at_noise_floor(problem, at, weights, method) -> bool:
    """Whether the Gauss-Newton model's predicted decrease at the optimum, g^T H^+ g / 2 (H = J^T W J, g = J^T W
    r, the priors' rows included), lies within the method's own noise in the cost: the sum over the valid cells
    of |r_i| |p_i| / s_i times the method's relative noise (``relative_noise``), plus the cost's rounding.
    No trial step can then lower the cost, and none is needed."""
    J = np.asarray(at["JT"], float).T
    r = np.nan_to_num(np.asarray(at["r"], float))
    pred = np.asarray(at["pred"], float).reshape(-1)
    scale = np.asarray(problem.data["scale"], float).reshape(-1)
    J_p, r_p = np.asarray(at["JT_prior"], float).T, np.asarray(at["r_prior"], float)
    g = J.T @ (weights * r) + J_p.T @ r_p
    H = J.T @ (weights[:, None] * J) + J_p.T @ J_p
    predicted = 0.5 * float(g @ np.linalg.pinv(H, rcond=1e-12, hermitian=True) @ g)
    cost = 0.5 * float(np.sum(weights * r**2) + np.sum(r_p**2))
    eps = float(np.finfo(problem.z0.dtype).eps)
    noise = float(np.sum(weights * np.abs(r) * np.abs(pred) / scale)) * max(method.relative_noise, eps)
    return predicted <= noise + 16.0 * eps * cost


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
    if fit_friction and not method.stick_slip:
        raise FitInputError(f"fit_friction needs method=Numerical() (--method numerical): {type(method).__name__} is a "
                         "no-slip method, on which friction has no effect")
    if mu != math.inf and not method.stick_slip:
        raise FitInputError(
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


def _k_p_warnings(run, best, values, k_p_free, g, k_p_bounds=None) -> list:
    """The k_p plausibility rule (``Globalization.k_p_range``) on the final result, a passed-over lower-loss
    candidate, and a k_p at one of its bounds."""
    out = []
    lo, hi = g.k_p_range
    for b in (k_p_bounds or ()) if k_p_free else ():
        if abs(values["k_p"] - b) <= AT_BOUND_RTOL * b:
            out.append(f"k_p = {values['k_p']:.4g} sits at its bound {b:g}: the data would push it further, "
                       "which a plausible contact does not do; the other parameters are fitted at that bound. "
                       "Widen the bounds (--bounds k_p=LOW:HIGH) only with a reason.")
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