"""The inverse problem: fit E', E'', G', G'', k_p to impacts with an optax loop (jitted end to end)."""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import optax

import viscoimpact_jax as vi
from viscoimpact_jax._numerics import reverse_via_forward

from . import _covariance, _goodness, _lm
from ._data import Impacts
from ._identifiability import identifiability
from ._lm import LevenbergMarquardt, sum_of_squares, value_and_tangents
from ._loss import pack_data, residuals, statuses, weighted
from ._reach import row_number, unreachable_rows
from ._result import FitResult, RowIssue
from ._transforms import PARAMETERS, Parameterisation

DEPENDENCE_ROWS = 16  # rows of the first structural-dependence check (fit)
POLISH_STEPS = 5  # Gauss-Newton steps after an optax optimiser (see _solve)


@dataclasses.dataclass(frozen=True)
class LBFGS:
    """optax.lbfgs() with its zoom line search, in the same jitted loop as any optax optimiser; with the closed
    form its result is polished by at most POLISH_STEPS Gauss-Newton steps. Slower end to end than
    ``LevenbergMarquardt`` (the default) with the nonlinear methods: the default fit of data/impacts.csv took
    361 s against 30 s (README, "Fitting")."""


class ClosedFormBiasWarning(UserWarning):
    """A fit with the closed form: the paper's approximation, biased on rebounds of the nonlinear equations."""


CLOSED_FORM_WARNING = (
    "the closed form is the paper's equal-work approximation of Eqs. (25), (53); fitted to rebounds of the "
    "nonlinear equations it misstates the moduli (E'' by +170 % at tan_E = 0.12, with error bars that do not "
    "show it; tests/test_fit_accuracy.py). Use the default --method similarity for measured data.")


# --- the jitted solver --------------------------------------------------------------------------------

def _residuals_at(z, base, data, observables, method, param):
    """Weighted residuals at the free slots z (a tuple, one array per observable)."""
    return residuals(param.material(z, base, dtype=data["obs"].dtype), data, observables, method)


def _loss_fn(z, base, data, observables, method, param):
    r = _residuals_at(z, base, data, observables, method, param)
    n = jnp.maximum(jnp.sum(data["mask"]), 1)
    return 0.5 * sum_of_squares(r) / n


@functools.partial(jax.jit, static_argnames=("observables", "method", "param"))
def _loss_jit(z, base, data, *, observables, method, param):
    """The loss as its own jitted function: traced once however often the optimiser calls it."""
    if isinstance(method, vi.Numerical):
        # the integrator's while_loop differentiates in forward mode: gradient = J^T r over the <= 5 slots
        def f(zz, b, d):
            return _loss_fn(zz, b, d, observables, method, param)[None]
        return reverse_via_forward(f)(z, base, data)[0]
    return _loss_fn(z, base, data, observables, method, param)


@functools.partial(jax.jit, static_argnames=("observables", "method", "param", "optimizer", "max_steps", "progress"))
def _solve(z0, base, data, tol, *, observables, method, param, optimizer, max_steps, progress=None):
    """Minimise from each row of z0 (vmapped multi-start); returns z, loss, grad norm, steps, history,
    converged (|grad| < tol for an optax optimiser; see ``_lm.solve`` for the LM)."""
    if isinstance(optimizer, LevenbergMarquardt):
        rfun = functools.partial(_residuals_at, base=base, data=data, observables=observables, method=method,
                                 param=param)
        def one(z):
            return _lm.solve(rfun, z, jnp.sum(data["mask"]), tol, max_steps, optimizer)
        if z0.shape[0] == 1:  # unbatched: the solver's lax.cond then skips the Jacobian on rejected steps
            return jax.tree_util.tree_map(lambda a: a[None], one(z0[0]))
        return jax.vmap(one)(z0)
    fun = functools.partial(_loss_jit, base=base, data=data, observables=observables, method=method, param=param)
    lbfgs = isinstance(optimizer, LBFGS)
    opt = optax.lbfgs() if lbfgs else optax.with_extra_args_support(optimizer)
    vg = optax.value_and_grad_from_state(fun) if lbfgs else jax.value_and_grad(fun)

    def one(z_init):
        # carry: (z, optimiser state, step, loss history, last evaluated point, its |grad|)
        def step(carry):
            z, state, k, hist, _, _ = carry
            value, grad = vg(z, state=state) if lbfgs else vg(z)
            gnorm = jnp.linalg.norm(grad)
            updates, state = opt.update(grad, state, z, value=value, grad=grad, value_fn=fun)
            z_new = optax.apply_updates(z, updates)
            if progress is not None:  # filtered on the host: under vmap a lax.cond would run both branches
                jax.debug.callback(lambda kk, vv: progress(kk, vv) if int(kk) % 25 == 0 else None, k, value)
            return z_new, state, k + 1, hist.at[k].set(value), z, gnorm

        def cond(carry):
            _, _, k, _, _, gnorm = carry
            return (k == 0) | ((k < max_steps) & (gnorm >= tol))

        hist = jnp.full((max_steps,), jnp.nan, dtype=z_init.dtype)
        init = (z_init, opt.init(z_init), jnp.asarray(0), hist, z_init, jnp.asarray(jnp.inf, z_init.dtype))
        z_last, _, k, hist, z_eval, gnorm_eval = jax.lax.while_loop(cond, step, init)
        # Stopped on tolerance: return the point whose gradient passed; else the latest iterate.
        z = jnp.where(gnorm_eval < tol, z_eval, z_last)
        value, grad = jax.value_and_grad(fun)(z)
        gnorm = jnp.linalg.norm(grad)
        return z, value, gnorm, k, hist, jnp.isfinite(value) & (gnorm < tol)

    return jax.vmap(one)(z0)


@functools.partial(jax.jit, static_argnames=("observables", "method", "param"))
def _jacobian_parts(z, base, data, *, observables, method, param):
    """J^T of the weighted residuals w.r.t. the free slots, observable by observable (a tuple of (k, n_rows)
    arrays; forward mode, the k tangents batched on the leading axis), with the residuals and the
    predictions at z (tuples of (n_rows,) arrays)."""
    def f(zz):
        pred, status = statuses(param.material(zz, base, dtype=data["obs"].dtype), data, observables, method)
        return weighted(pred, status == 0, data), pred, status.astype(zz.dtype)
    (r, pred, status), (T, _, _) = value_and_tangents(f, z)
    return T, r, pred, status


def _log_params(z, base, param):
    """log of the five parameters at z; a loss modulus fixed at 0 (an elastic pair) gives log 1 = 0, a constant."""
    p = jnp.stack([jnp.asarray(v, dtype=z.dtype) for v in (param.parameters(z, base)[n] for n in PARAMETERS)])
    return jnp.log(jnp.where(p > 0, p, 1.0))


@functools.partial(jax.jit, static_argnames=("observables", "method", "param", "rows"))
def _slot_dependence(z, base, data, *, observables, method, param, rows=None):
    """Whether each free slot moves any weighted residual at z, (k,) bool (structural dependence); on the
    first ``rows`` rows only when given (a slot that moves those moves the whole set)."""
    if rows is not None:
        data = jax.tree_util.tree_map(lambda a: a[..., :rows], data)
    T = _jacobian_parts(z, base, data, observables=observables, method=method, param=param)[0]
    return jnp.any(jnp.stack([jnp.any(t != 0, axis=1) for t in T]), axis=0)


@functools.partial(jax.jit, static_argnames=("observables", "method", "param"))
def _at_optimum(z, Z, base, data, *, observables, method, param):
    """Everything the report needs at the optimum z, in one call and few arrays (each transferred array
    costs ~20 us): J^T (k, n_obs * n_rows), the residuals (n_obs * n_rows,) and predictions (n_obs, n_rows),
    observable by observable; the rows' Status codes (n_rows,, as floats); d log(parameter) / d z (5, k); the parameters in PARAMETERS order at z (5,)
    and at every point of Z (5, ...)."""
    T, r, pred, status = _jacobian_parts(z, base, data, observables=observables, method=method, param=param)
    at_z, starts = (_parameters_jit(zz, base, param=param) for zz in (z, Z))
    return {"JT": jnp.concatenate(T, axis=1), "r": jnp.concatenate(r), "pred": jnp.stack(pred), "status": status,
            "dlogp_dz": jax.jacfwd(_log_params)(z, base, param),
            "parameters": jnp.stack([at_z[n] for n in PARAMETERS]),
            "starts": jnp.stack([starts[n] for n in PARAMETERS])}


@functools.partial(jax.jit, static_argnames=("param",))
def _parameters_jit(Z, base, *, param):
    """The five parameters at every point of Z (..., k), each an array (...) of Z's dtype."""
    flat = Z.reshape(-1, Z.shape[-1])
    out = jax.vmap(lambda zz: {n: jnp.asarray(v, zz.dtype) for n, v in param.parameters(zz, base).items()})(flat)
    return {n: v.reshape(Z.shape[:-1]) for n, v in out.items()}


def _parameters_batch(Z, base, *, param):
    """The five parameters at every point of Z (..., k): dict name -> array (...), in PARAMETERS order
    (a jitted function returns its dict keys sorted)."""
    out = _parameters_jit(Z, base, param=param)
    return {n: out[n] for n in PARAMETERS if n in out}


@jax.jit
def _contact_times(material, scene):
    return vi.simulate(material, scene, tangential=False, throw=False).contact_time


@functools.partial(jax.jit, static_argnames=("observables", "method", "param"))
def _grid_losses(Z, base, data, *, observables, method, param):
    """Loss at every point of Z (starts x grid points x slots), NaN-free: non-finite losses become inf."""
    def f(z):
        return _loss_fn(z, base, data, observables, method, param)
    L = jax.vmap(jax.vmap(f))(Z)
    return jnp.where(jnp.isfinite(L), L, jnp.inf)


def _for_values(method):
    """The method for a program of loss values only (no derivatives): Similarity with its stages unrolled, which
    compiles about as fast as the looped variant without derivatives and runs 6x faster (docs/accuracy.md)."""
    return dataclasses.replace(method, unroll_stages=True) if isinstance(method, vi.Similarity) else method


def _ran_off(z, z0, param):
    """A start whose log-slot moved by more than e^RUNAWAY from z0 went off along a flat direction (bool, ...).
    Works on host arrays and on traced ones."""
    log_slots = np.array([s.startswith("log_") for s in param.free])
    return (abs(z - z0)[..., log_slots] > RUNAWAY).any(axis=-1)


@functools.partial(jax.jit, static_argnames=("observables", "method", "param", "optimizer", "max_steps", "progress"))
def _local_fit(Z0, ran_off, base, data, tol, *, observables, method, param, optimizer, max_steps, progress=None):
    """The local fit from each row of Z0 in one device call: ``_solve``; a start whose log-slot moved by more
    than RUNAWAY (or flagged in ``ran_off``) gets an infinite loss; an optax result that passed its test is
    polished (the polished point is kept only where it passes too), for the closed form only
    (through the numerical method the polish doubled the compile time: 44 -> 73 s in the test suite; pass
    ``optimizer=LevenbergMarquardt()`` there for the same test); the report (``_at_optimum``) at the start
    with the lowest loss."""
    z, loss, gnorm, steps, hist, conv = _solve(Z0, base, data, tol, observables=observables, method=method,
                                               param=param, optimizer=optimizer, max_steps=max_steps,
                                               progress=progress)
    runaway = _ran_off(z, Z0, param) | ran_off
    loss = jnp.where(runaway | ~jnp.isfinite(loss), jnp.inf, loss)
    if not isinstance(optimizer, LevenbergMarquardt) and not isinstance(method, vi.Numerical):
        # at most POLISH_STEPS trust-region Gauss-Newton steps, with the LM's xtol test: with J^T J's condition
        # number ~1e9 (stiff materials, where k_p and G' trade, Eq. 46) L-BFGS can pass |grad| < tol ~1e-6
        # away from the optimum
        zp, lp, gp, kp, _, cp = _solve(z, base, data, tol, observables=observables, method=method, param=param,
                                       optimizer=LevenbergMarquardt(), max_steps=POLISH_STEPS)
        use = jnp.isfinite(loss) & conv & cp
        z = jnp.where(use[:, None], zp, z)
        loss, gnorm, steps = jnp.where(use, lp, loss), jnp.where(use, gp, gnorm), steps + jnp.where(use, kp, 0)
    report = _at_optimum(z[jnp.argmin(loss)], z, base, data, observables=observables, method=method, param=param)
    return {"z": z, "loss": loss, "gnorm": gnorm, "steps": steps, "hist": hist, "converged": conv,
            "runaway": runaway, "report": report}


# grid of the tangential slots around each start: (half-width, points); tan_G over its whole range
GRID = {"log_G": (2.0 * math.log(10.0), 33)}
K_P_GRID = np.geomspace(0.5, 4.0, 10)  # the plausible range of k_p (Hertz: 1; the paper's example: sqrt(2))
TAN_G_GRID = (0.02, 0.1, 0.3, 0.6, 0.9)
GRID_CANDIDATES = 3
EXPLORE_ROWS = 200  # rows used to rank the candidates (a random subset of larger data sets)
EXPLORE_STEPS = 150  # optimiser steps per candidate while ranking (L-BFGS and optax optimisers)
EXPLORE_STEPS_LM = 30  # the same for Levenberg-Marquardt, which converges in 5-10 steps where L-BFGS needs ~100
RUNAWAY = 20.0  # a log-slot that moved by more than e^20 from its start went off along a flat direction
NORMAL_OBSERVABLES = ("restitution", "contact_time")


def _globalize(z0s, impacts, base, data, observables, method, param, tol, optimizer):
    """Move each start into the right basin before the local fit (the tangential observables oscillate with
    omega_s / omega_x, Eq. 70, so the loss has many local minima in G' and k_p):

    1. fit the normal slots (E', tan_E; with k_p E' fixed by the contact times) to the normal observables,
       which determine them uniquely (Eqs. 39, 41, 78);
    2. evaluate the full loss on a grid of the tangential slots (G' over +-2 decades around each start, k_p over
       its plausible range 0.5-4 at fixed k_p E', tan_G over (0, 1)) and start from the best grid points.
    Returns candidates (n_starts, c, k): the start itself, the start after step 1, then the best grid points.
    Each candidate is fitted locally and each start keeps its best, so the result is never worse than
    the plain local fit from the start."""
    free = list(param.free)
    raw = np.asarray(z0s)[:, None, :]  # the plain start stays a candidate: never worse than a local fit
    normal_obs = tuple(o for o in observables if o in NORMAL_OBSERVABLES)
    normal_slots = [s for s in ("log_E", "logit_tan_E") if s in free]
    if normal_obs and normal_slots:
        # k_p held at the base value here (the normal data fix only k_p E'); each start's own k_p is restored
        # below at the same k_p E'. The tangential slots do not enter the normal observables.
        data_n = pack_data(impacts, normal_obs)
        idx = [free.index(s) for s in normal_slots]
        zn = _solve(z0s[:, idx], base, data_n, jnp.asarray(tol), observables=normal_obs, method=method,
                    param=param.with_free(normal_slots),
                    optimizer=optimizer if isinstance(optimizer, LevenbergMarquardt) else LBFGS(), max_steps=300)[0]
        z0s = np.array(z0s)
        z0s[:, idx] = np.asarray(zn)
        if "log_E" in normal_slots and "log_k_p" in free:
            z0s[:, free.index("log_E")] += float(base["log_k_p"]) - z0s[:, free.index("log_k_p")]
        z0s = jnp.asarray(z0s)
    axes = []
    for slot in free:
        if slot in GRID:
            half, n = GRID[slot]
            axes.append((slot, np.linspace(-half, half, n), "offset"))
        elif slot == "logit_tan_G":
            axes.append((slot, np.log(np.asarray(TAN_G_GRID) / (1 - np.asarray(TAN_G_GRID))), "absolute"))
        elif slot == "log_k_p":
            axes.append((slot, np.log(K_P_GRID), "absolute"))
    if len(axes) == 0 or len(normal_obs) == len(observables):
        return jnp.asarray(np.concatenate([raw, np.asarray(z0s)[:, None, :]], axis=1))
    mesh = np.meshgrid(*[a[1] for a in axes], indexing="ij")
    pts = np.stack([m.ravel() for m in mesh], axis=1)  # (P, n_axes)
    Z = np.repeat(np.asarray(z0s)[:, None, :], len(pts), axis=1)  # (S, P, k)
    for j, (slot, _, kind) in enumerate(axes):
        i = free.index(slot)
        old = Z[:, :, i].copy()
        Z[:, :, i] = pts[None, :, j] + (old if kind == "offset" else 0.0)
        if slot == "log_k_p" and "log_E" in free:  # keep k_p E' (set by the contact times) fixed
            Z[:, :, free.index("log_E")] -= Z[:, :, i] - old
    L = np.asarray(_grid_losses(jnp.asarray(Z), base, data, observables=observables, method=_for_values(method),
                                param=param))
    # candidates: the best grid point for each grid value of the first axis (k_p when free, else G'), so that
    # near-degenerate basins along it are all tried; then the overall best ones
    lead = next((j for j, a in enumerate(axes) if a[0] == "log_k_p"), 0)
    groups = [np.flatnonzero(pts[:, lead] == v) for v in np.unique(pts[:, lead])]
    per_group = np.stack([g[np.argmin(L[:, g], axis=1)] for g in groups], axis=1)  # (S, n_groups)
    overall = np.argsort(L, axis=1)[:, :GRID_CANDIDATES]
    order = np.concatenate([per_group, overall], axis=1)
    cand = Z[np.arange(Z.shape[0])[:, None], order]  # (S, n_groups + GRID_CANDIDATES, k)
    return jnp.asarray(np.concatenate([raw, np.asarray(z0s)[:, None, :], cand], axis=1))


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
        m0 = vi.Material(K0 / k_p, tan_E * K0 / k_p, K0 / k_p / 3, 0.0, k_p)
        sc = vi.Scene(impacts.radius, impacts.mass, impacts.v_normal)
        tau0 = np.asarray(_contact_times(m0, sc))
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
        globalize: bool | None = None, drop_unreachable: bool = False) -> FitResult:
    """Fit the material to ``impacts``; see the module and README for the model of the data.

    Args:
        impacts: ``Impacts`` (from ``load_impacts`` or ``Impacts.from_arrays``).
        method: ``Similarity()`` (default: the nonlinear Eqs. 25 and 53), ``Numerical(...)`` (the same
            equations, adaptively integrated) or ``ClosedForm()`` (the paper's approximation; biased on
            measured data, see CLOSED_FORM_WARNING).
        init: starting values, a dict of parameter -> value or a ``Material``; default: data-driven.
        fix: parameter -> value to hold (E_storage, E_loss, G_storage, G_loss, k_p, tan_E, tan_G, k_h).
        tie_poisson: nu, to tie G' = E' / (2 (1 + nu)).
        optimizer: ``fitting.LevenbergMarquardt()`` (default: a trust-region Gauss-Newton solver on the
            residuals' Jacobian), ``fitting.LBFGS()`` (optax L-BFGS; with the closed form its result is
            polished by at most 5 Gauss-Newton steps), or any optax GradientTransformation.
        max_steps: stop after max_steps optimiser steps.
        tol: stop when |grad| of the mean loss < tol (in z-space); the LM also stops, converged, when its
            Gauss-Newton step is below its xtol.
        n_starts: > 1 runs a vmapped multi-start around init (log-uniform over two decades) and keeps the best.
        progress: optional callable(step, loss), called every 25 steps from inside the jitted loop.
        globalize: before the local fit, move each start into the best basin (``_globalize``). False: plain
            local fits. None (default): True for Similarity and the closed form, False for the numerical method.
        drop_unreachable: leave out the rows whose observations the method cannot produce at any parameter
            value (``FitResult.unreachable_rows``); by default they are fitted and make the fit inadequate.

    The result says whether the model describes the data (``FitResult.adequate``, ``goodness``), which rows
    are outside the domain at the optimum (``invalid_rows``) and which the method cannot reach.
    """
    user_method = vi.Similarity() if method is None else method
    optimizer = LevenbergMarquardt() if optimizer is None else optimizer
    if isinstance(user_method, vi.ClosedForm):
        warnings.warn(CLOSED_FORM_WARNING, ClosedFormBiasWarning, stacklevel=2)
    method = _for_derivatives(user_method)
    unreachable = unreachable_rows(impacts, user_method)
    kept = np.arange(impacts.n_rows)
    if unreachable and drop_unreachable:
        kept = np.setdiff1d(kept, [u.index for u in unreachable])
        if kept.size == 0:
            raise ValueError("every row is unreachable by the method (see unreachable_rows); nothing to fit")
    fitted = impacts if kept.size == impacts.n_rows else impacts.subset(kept)
    problem = _Problem.build(fitted, fix, tie_poisson, init)
    run = _run(problem, method, optimizer, max_steps=max_steps, tol=tol, n_starts=n_starts, seed=seed,
               progress=progress, globalize=globalize)
    return _report(problem, run, impacts, kept, unreachable, user_method, optimizer, drop_unreachable)


def _for_derivatives(method):
    """The method as the fit's derivative programs run it: Numerical in forward mode (see ``_solve``), Similarity
    with looped stages (a fit's time goes into compiling, Similarity.unroll_stages)."""
    if isinstance(method, vi.Numerical):
        return dataclasses.replace(method, mode="forward")
    if isinstance(method, vi.Similarity):
        return dataclasses.replace(method, unroll_stages=False)
    return method


@dataclasses.dataclass(frozen=True)
class _Problem:
    """The packed data and the parameterisation of one fit: observables, device data, the slots' base values,
    the slots the data depend on (``param``), the start z0 and the parameters no column depends on."""

    impacts: Impacts
    observables: tuple
    data: dict
    base: dict
    param: Parameterisation
    z0: np.ndarray
    structural_zero: tuple

    @classmethod
    def build(cls, impacts, fix, tie_poisson, init) -> "_Problem":
        fix = dict(fix or {})
        param = Parameterisation.build(fix, tie_poisson)
        observables = tuple(o for o in impacts.observables if np.any(~np.isnan(impacts.observed[o])))
        if not observables:
            raise ValueError("no observed values to fit")
        data = pack_data(impacts, observables)
        if isinstance(init, vi.Material):
            init = {n: float(getattr(init, n)) for n in PARAMETERS}
        unknown = set(init or {}) - set(PARAMETERS)
        if unknown:
            raise ValueError(f"unknown init keys {sorted(unknown)}; use {', '.join(PARAMETERS)}")
        start = {} if set(init or {}) >= set(PARAMETERS) else default_initial(impacts, param.fixed_dict, tie_poisson)
        start.update({k: float(v) for k, v in (init or {}).items()})
        slots = param.all_slots_from_parameters(start)
        base = jax.device_put({s: np.asarray(v) for s, v in slots.items()})
        used = _dependent_slots(np.asarray([slots[s] for s in param.free], data["obs"].dtype), base, data,
                                observables, param)
        if not used:
            raise ValueError("no free parameter affects the observed columns")
        structural_zero = tuple(_covariance.SLOT_PARAMETER[s] for s in param.free if s not in used)
        param_used = param.with_free(used)
        z0 = np.asarray([slots[s] for s in param_used.free], data["obs"].dtype)
        return cls(impacts, observables, data, base, param_used, z0, structural_zero)


def _dependent_slots(z, base, data, observables, param) -> list:
    """The free slots whose Jacobian column is not exactly zero at z (structural dependence; the closed form
    has the same structure as the other methods and compiles in a fraction of their time)."""
    check = functools.partial(_slot_dependence, z, base, data, observables=observables, method=vi.ClosedForm(),
                              param=param)
    dependence = np.asarray(check(rows=DEPENDENCE_ROWS))  # the first rows settle it when every slot matters
    if not dependence.all():
        dependence = np.asarray(check())
    return [s for s, d in zip(param.free, dependence) if d]


def _starts(z0, free, n_starts, seed) -> np.ndarray:
    """The start z0 and n_starts - 1 random ones around it: log-slots over +-1 decade, logits over +-2."""
    if n_starts <= 1:
        return z0[None]
    spread = np.where([s.startswith("log_") for s in free], math.log(10.0), 2.0)
    offsets = np.random.default_rng(seed).uniform(-1.0, 1.0, (n_starts - 1, z0.size)) * spread
    return np.concatenate([z0[None], z0[None] + offsets], axis=0).astype(z0.dtype)


def _run(problem, method, optimizer, *, max_steps, tol, n_starts, seed, progress, globalize) -> dict:
    """Globalise (optionally), rank the candidates and fit locally: the host copy of ``_local_fit``'s output,
    plus "implausible" (a lower-loss candidate with k_p outside K_P_GRID was passed over: its loss and k_p)."""
    pr = problem
    z0s = _starts(pr.z0, pr.param.free, n_starts, seed)
    if globalize is None:
        globalize = not isinstance(method, vi.Numerical)
    data_x, impacts_x = pr.data, pr.impacts
    if globalize and pr.impacts.n_rows > EXPLORE_ROWS:
        rows = np.random.default_rng(seed).choice(pr.impacts.n_rows, EXPLORE_ROWS, replace=False)
        impacts_x = pr.impacts.subset(np.sort(rows))
        data_x = pack_data(impacts_x, pr.observables)
    tol_arr = np.asarray(tol, pr.z0.dtype)
    cands = (np.asarray(_globalize(z0s, impacts_x, pr.base, data_x, pr.observables, method, pr.param, tol,
                                   optimizer)) if globalize else z0s[:, None, :])
    local = functools.partial(_local_fit, base=pr.base, data=pr.data, tol=tol_arr, observables=pr.observables,
                              method=method, param=pr.param, optimizer=optimizer, max_steps=max_steps,
                              progress=progress)
    n_s = cands.shape[0]
    if cands.shape[1] == 1:  # one candidate per start: one device call fits, polishes and reports
        out = jax.device_get(local(cands[:, 0], np.zeros(n_s, dtype=bool)))
        implausible = None
    else:  # rank each start's candidates on the exploration rows, then refine its pick on all rows
        explore_steps = EXPLORE_STEPS_LM if isinstance(optimizer, LevenbergMarquardt) else EXPLORE_STEPS
        z, loss, runaway, pick, implausible = _rank_candidates(cands, pr, data_x, tol_arr, method, optimizer,
                                                               min(max_steps, explore_steps))
        sel = np.arange(n_s)
        out = jax.device_get(local(z[sel, pick], runaway[sel, pick]))
    out.update(implausible=implausible, first_candidates=cands[:, 0], tol=tol, max_steps=max_steps)
    return out


def _rank_candidates(cands, pr, data_x, tol_arr, method, optimizer, steps):
    """Short local fits of every candidate on the exploration rows; each start picks its best candidate with
    k_p inside K_P_GRID (outside it only when none is inside: the data often cannot tell k_p from G', P_x of
    Eq. 46, and such optima are a trade, not a measurement). Returns the candidates' z and loss, runaway
    flags, the pick per start, and (loss, k_p, picked loss) per start of the lowest, implausible, candidate
    where it beat the pick (else None)."""
    n_s, n_c, k = cands.shape
    z, loss = _solve(cands.reshape(n_s * n_c, k), pr.base, data_x, tol_arr, observables=pr.observables,
                     method=method, param=pr.param, optimizer=optimizer, max_steps=steps)[:2]
    z, loss = (np.asarray(a).reshape((n_s, n_c) + np.shape(a)[1:]) for a in (z, loss))
    runaway = _ran_off(z, cands, pr.param)
    loss = np.where(runaway | ~np.isfinite(loss), np.inf, loss)  # a fit that ran off is no candidate
    kp = np.broadcast_to(np.asarray(_parameters_batch(jnp.asarray(z), pr.base, param=pr.param)["k_p"]), loss.shape)
    plausible = _plausible_k_p(kp)
    any_plausible = np.any(plausible & np.isfinite(loss), axis=1, keepdims=True)
    pick = np.argmin(np.where(plausible | ~any_plausible, loss, np.inf), axis=1)
    sel, lowest = np.arange(n_s), np.argmin(loss, axis=1)
    better = loss[sel, lowest] < loss[sel, pick] * (1 - 1e-9)
    implausible = np.stack([loss[sel, lowest], kp[sel, lowest], loss[sel, pick]], axis=1)
    return z, loss, runaway, pick, np.where(better[:, None], implausible, np.nan)


def _plausible_k_p(k_p):
    return (k_p >= K_P_GRID[0]) & (k_p <= K_P_GRID[-1])


def _status_text(run, best, tol, max_steps) -> tuple[bool, str]:
    """(converged, the status in words) of the start ``best``."""
    finite = math.isfinite(float(run["loss"][best]))
    steps, gnorm = int(run["steps"][best]), float(run["gnorm"][best])
    if not finite and run["runaway"][best]:
        return False, ("every candidate ran off along an undetermined direction (a log-parameter moved by more "
                       f"than e^{RUNAWAY:g}); fix a parameter or add observations")
    if not finite:
        return False, "the loss is not finite at any start"
    if run["converged"][best] and gnorm < tol:
        return True, f"converged: |grad| = {gnorm:.2e} < tol = {tol:g} after {steps} steps"
    if run["converged"][best]:
        return True, (f"converged: the Gauss-Newton step is below xtol (|grad| = {gnorm:.2e}, at the rounding "
                      f"floor of this problem) after {steps} steps")
    return False, f"not converged: |grad| = {gnorm:.2e} >= tol = {tol:g} after {steps} steps (max_steps = {max_steps})"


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


def _report(problem, run, impacts, kept, unreachable, user_method, optimizer, dropped) -> FitResult:
    """Covariance, identifiability and goodness of fit at the optimum, as a ``FitResult``."""
    pr = problem
    at, best, loss = _optimum(pr, run, _for_derivatives(user_method))
    converged, status = _status_text(run, best, run["tol"], run["max_steps"])
    n_obs = len(pr.observables)
    state = np.rint(at["status"]).astype(int)
    cells = np.asarray(pr.data["mask"]) & (state == 0)[None, :]
    r = np.where(cells, at["r"].reshape(n_obs, -1), np.nan)
    sigma_given = np.array([pr.impacts.sigma.get(o) is not None for o in pr.observables])
    k = len(pr.param.free)
    s2 = _covariance.observable_variances(np.nan_to_num(r), cells, sigma_given, k)
    weights = np.repeat(1.0 / s2, r.shape[1]) * cells.reshape(-1)
    J_z, H = at["JT"].T, at["dlogp_dz"]
    free_idx = _covariance.slot_parameters(H, pr.param.free)
    names = [PARAMETERS[i] for i in free_idx]
    fixed = tuple(p for p in PARAMETERS if not np.any(H[PARAMETERS.index(p)] != 0) and p not in pr.structural_zero)
    J_theta = J_z @ np.linalg.pinv(H[free_idx])  # structure only: the noise weights do not change what is determined
    ident = identifiability(J_theta, names, pr.structural_zero, fixed)
    values = {n: float(v) for n, v in zip(PARAMETERS, at["parameters"])}
    ident.warnings.extend(_k_p_warnings(run, best, values, "k_p" in names))
    undetermined = {n for n in PARAMETERS if n in pr.structural_zero or (n not in fixed and not ident.determined[n])}
    std, corr = _covariance.standard_errors(_covariance.log_parameter_covariance(J_z, weights, H), values,
                                            undetermined, fixed)
    dtype = pr.data["obs"].dtype
    k_h = pr.param.fixed_dict.get("k_h", 1.0)
    material = vi.Material(*(np.asarray(v, dtype) for v in at["parameters"]), np.asarray(k_h, dtype))
    residuals_ = {o: r[j] for j, o in enumerate(pr.observables)}
    invalid = _row_issues(impacts, kept, state)
    goodness = _goodness.assess(residuals_, dict(zip(pr.observables, sigma_given)), k,
                                _goodness.covariates(pr.impacts), closed_form=isinstance(user_method, vi.ClosedForm),
                                unreachable=() if dropped else unreachable, invalid_rows=invalid)
    h = run["hist"][best]
    fixed_all = fixed + (("k_h",) if "k_h" in pr.param.fixed_dict else ())
    return FitResult(
        material=material, parameters=values, std_errors=std, correlation=corr, residuals=residuals_,
        predictions={o: at["pred"][j] for j, o in enumerate(pr.observables)}, loss_history=h[~np.isnan(h)],
        loss=float(loss[best]), converged=converged, status=status, identifiability=ident, fixed=fixed_all,
        n_rows=impacts.n_rows, n_steps=int(run["steps"][best]),
        starts={"loss": loss, "converged": np.asarray(run["converged"]) & np.isfinite(loss),
                "parameters": {n: v for n, v in zip(PARAMETERS, at["starts"])}},
        goodness=goodness, invalid_rows=invalid, unreachable_rows=unreachable, dropped_unreachable=dropped,
        method=user_method, optimizer=optimizer, observables=pr.observables)


def _k_p_warnings(run, best, values, k_p_free) -> list:
    """The k_p plausibility rule (K_P_GRID) on the final result, and a passed-over lower-loss candidate."""
    out = []
    lo, hi = K_P_GRID[0], K_P_GRID[-1]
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
