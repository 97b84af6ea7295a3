"""The fit's jitted programs: residuals, loss, the multi-start solvers and the report at the
optimum.

Each is traced once per (observables, method, parameterisation, optimiser) and data shape;
``fitting._fit`` composes them. The solvers themselves are in ``fitting._solver.solvers``."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from viscoimpact_jax._numerics import reverse_via_forward

from .._problem.loss import hertz_excess, prior_residuals, statuses, weighted
from .._problem.transforms import PARAMETERS
from .._solver.levenberg_marquardt import evaluate, sum_of_squares, value_and_tangents
from .._solver.solvers import RESULTS, LevenbergMarquardt, Objective, Solution
from .quick import quick_compile_jit
from .stored import serialised

DEPENDENCE_ROWS = 16  # rows of the first structural-dependence check (fit)
POLISH_STEPS = 5  # Gauss-Newton steps after an optax optimiser (see _finish_local)


# --- the jitted solver
# --------------------------------------------------------------------------------


def _residuals_at(z, base, data, observables, method, param):
    """Weighted residuals at the free slots z (a tuple: one array per observable, then the priors');
    only the residuals of ``_residuals_and_report``."""
    return _residuals_and_report(z, base, data, observables, method, param)[0]


def _loss_fn(z, base, data, observables, method, param):
    r = _residuals_at(z, base, data, observables, method, param)
    n = jnp.maximum(jnp.sum(data["mask"]), 1)
    return 0.5 * sum_of_squares(r) / n


@functools.partial(jax.jit, static_argnames=("observables", "method", "param"))
def _loss_jit(z, base, data, *, observables, method, param):
    """The loss as its own jitted function: traced once however often the optimiser calls it."""
    if not method.reverse_mode:
        # the integrator's while_loop differentiates in forward mode: gradient = J^T r over the <= 5
        # slots
        def f(zz, b, d):
            return _loss_fn(zz, b, d, observables, method, param)[None]

        return reverse_via_forward(f)(z, base, data)[0]
    return _loss_fn(z, base, data, observables, method, param)


SOLVE_STATIC = ("observables", "method", "param", "optimizer", "max_steps", "progress")


def _minimise_starts(
    z0,
    base,
    data,
    tol,
    step_limit=None,
    *,
    observables,
    method,
    param,
    optimizer,
    max_steps,
    progress,
) -> Solution:
    """Minimise from each row of z0 (vmapped multi-start) with the solver ``optimizer``
    (``fitting._solver.solvers``), for at most max_steps steps (static: the history's length) or
    step_limit (traced), whichever is smaller. ``progress`` has no default: jit keys its cache on
    which keywords a call names, so a call that left it out compiled apart from one that passed
    None."""
    kw = dict(base=base, data=data, observables=observables, method=method, param=param)
    objective = Objective(
        residuals=functools.partial(_residuals_at, **kw),
        loss=functools.partial(_loss_jit, **kw),
        n_residuals=jnp.sum(data["mask"]),
        step_limit=step_limit,
        with_report=(
            functools.partial(_residuals_and_report, **kw),
            _report_zeros(z0.shape[-1], data, observables),
        ),
    )
    return optimizer.minimise_starts(objective, z0, tol, max_steps, progress)


# the whole multi-start solve as one program (``solve_starts`` where the host does not run the
# loop), compiled
# for run time, and for compile time (a solve that runs once, and every solve through a method that
# is
# expensive to compile, whose run does not slow down: fitting._compile.quick)
_solve = jax.jit(_minimise_starts, static_argnames=SOLVE_STATIC)
_solve_quick_compile = quick_compile_jit(
    _minimise_starts, static_argnames=SOLVE_STATIC, name="_solve_quick_compile"
)


def _evaluate_starts(Z, base, data, *, observables, method, param):
    """One Levenberg-Marquardt evaluation at every row of Z (S, k): ((H, g, cost), (r, J^T,
    (predictions, status))) per row (``fitting._solver.levenberg_marquardt.evaluate``), for
    ``solve_starts``' host loop."""
    fn = functools.partial(
        _residuals_and_report,
        base=base,
        data=data,
        observables=observables,
        method=method,
        param=param,
    )
    return jax.vmap(lambda z: evaluate(fn, z, True))(Z)


# compiled for a short compile (fitting._compile.quick): with the iterations on the host, the
# model's evaluation
# is the whole program, and a cold fit waits for its compile more than a warm one for its runs
# (docs/architecture.md, "Measured design choices")
_evaluate_starts_program = quick_compile_jit(
    _evaluate_starts, static_argnames=("observables", "method", "param")
)


def evaluate_starts(Z, base, data, *, observables, method, param):
    """``_evaluate_starts`` at every row of the host array Z (S, k), as host arrays: the program of
    ``solve_starts``' host loop."""
    return jax.device_get(
        _evaluate_starts_program(Z, base, data, observables=observables, method=method, param=param)
    )


def evaluate_each(Z, base, data, *, observables, method, param):
    """``evaluate_starts`` at each row of Z (S, k) in a call of its own: the shape of the fit's
    local solve, one start, whose program is then compiled already. The calls are dispatched
    together and fetched at the end."""
    calls = [
        _evaluate_starts_program(
            Z[i : i + 1], base, data, observables=observables, method=method, param=param
        )
        for i in range(Z.shape[0])
    ]
    return jax.device_get(calls)


def solve_starts(
    Z0,
    base,
    data,
    tol,
    step_limit,
    *,
    observables,
    method,
    param,
    optimizer,
    max_steps,
    progress,
    quick_compile=None,
    first_evaluation=None,
    with_evaluation=False,
):
    """The multi-start solve from every row of Z0 (``_minimise_starts``' arguments and Solution).
    With ``LevenbergMarquardt`` and starts on the host, the host runs the iterations and one
    compiled program evaluates the model at every start (``evaluate_starts``;
    ``LevenbergMarquardt.minimise_starts_on_host``): that program, without the loop, compiles faster
    than the whole solve. ``first_evaluation``: its output at Z0 where the caller has it (the fit's
    structural-dependence check, or the ranking's end points), used for the first iteration.
    Otherwise (another solver, or starts split over devices) the whole solve is one compiled program
    (``_solve``). quick_compile: compile that program for a short compile
    (``fitting._compile.quick``); None: where the method is expensive to compile. with_evaluation:
    return (Solution, the evaluation at its z), the latter None where the solve was compiled
    whole."""
    if not (isinstance(optimizer, LevenbergMarquardt) and isinstance(Z0, np.ndarray)):
        quick = method.expensive_to_compile if quick_compile is None else quick_compile
        solve = _solve_quick_compile if quick else _solve
        solution = solve(
            Z0,
            base,
            data,
            tol,
            step_limit,
            observables=observables,
            method=method,
            param=param,
            optimizer=optimizer,
            max_steps=max_steps,
            progress=progress,
        )
        return (solution, None) if with_evaluation else solution
    pending = [first_evaluation] if first_evaluation is not None else []

    def evaluate_at(Z):
        if pending:
            return pending.pop()
        return evaluate_starts(Z, base, data, observables=observables, method=method, param=param)

    return solve_on_host(
        evaluate_at,
        Z0,
        data,
        tol,
        observables=observables,
        optimizer=optimizer,
        max_steps=max_steps,
        step_limit=step_limit,
        with_evaluation=with_evaluation,
    )


def solve_on_host(
    evaluate_at,
    Z0,
    data,
    tol,
    *,
    observables,
    optimizer,
    max_steps,
    step_limit=None,
    per_row=2,
    with_evaluation=False,
    n_priors=None,
):
    """``optimizer.minimise_starts_on_host`` from every row of the host array Z0 around
    ``evaluate_at`` (one compiled evaluation at every row: ((H, g, cost), (r, J^T, aux))), over the
    observed cells of ``data``, with the report's zeros (``_report_zeros``, ``per_row``) as the
    evaluation's end before the first one."""
    n = int(np.sum(np.asarray(data["mask"])))
    return optimizer.minimise_starts_on_host(
        evaluate_at,
        np.asarray(Z0),
        n,
        float(tol),
        max_steps,
        step_limit,
        _report_zeros(Z0.shape[-1], data, observables, np, per_row, n_priors),
        with_evaluation,
    )


def _residuals_and_report(z, base, data, observables, method, param):
    """The weighted residuals at z (one (n_rows,) array per observable, then the priors'
    (n_priors,): ``prior_residuals``) and, as aux, what the report needs besides them: the
    predictions (a tuple, one (n_rows,) array per observable) and the rows' Status codes (as
    floats). Rows beyond base["max_deformation"] (x_m / R; inf: no limit) are invalid, behind a
    graded wall (``fitting._problem.loss.weighted``)."""
    material = param.material(z, base, dtype=data["obs"].dtype)
    limit = base["max_deformation"]
    pred, status, ratio = statuses(material, data, observables, method, limit)
    r = weighted(pred, status == 0, data, hertz_excess(material, data, limit))
    return r + (prior_residuals(_log_params(z, base, param), base),), (
        pred,
        status.astype(z.dtype),
        ratio,
    )


def _report_zeros(k, data, observables, xp=jnp, per_row=2, n_priors=None):
    """Zeros shaped as (residuals, their tangents J^T, (predictions, status)) of
    ``_residuals_and_report`` (``n_priors``: the priors' residuals after the observables',
    PRIOR_NAMES by default; 0: none, the rate fit's); ``per_row`` > 1 adds more (n_rows,) arrays
    after the status (the rate fit's omega*)."""
    n, dt = data["obs"].shape[1], data["obs"].dtype
    n_p = len(PARAMETERS) if n_priors is None else n_priors
    rows = tuple(xp.zeros(n, dt) for _ in observables)
    r = rows + ((xp.zeros(n_p, dt),) if n_p else ())
    T = tuple(xp.zeros((k, n), dt) for _ in observables) + (
        (xp.zeros((k, n_p), dt),) if n_p else ()
    )
    return r, T, (rows, *(xp.zeros(n, dt) for _ in range(per_row)))


@functools.partial(jax.jit, static_argnames=("observables", "method", "param"))
def _jacobian_parts(z, base, data, *, observables, method, param):
    """J^T of the weighted residuals w.r.t. the free slots, observable by observable (a tuple of (k,
    n_rows) arrays; forward mode, the k tangents batched on the leading axis), with the residuals
    and the predictions at z (tuples of (n_rows,) arrays)."""

    def f(zz):
        return _residuals_and_report(zz, base, data, observables, method, param)

    (r, (pred, status, ratio)), (T, _) = value_and_tangents(f, z)
    return T, r, pred, status, ratio


def _log_params(z, base, param):
    """log of the five parameters at z; a loss modulus fixed at 0 (an elastic pair) gives log 1 = 0,
    a constant."""
    p = jnp.stack(
        [jnp.asarray(v, dtype=z.dtype) for v in (param.parameters(z, base)[n] for n in PARAMETERS)]
    )
    return jnp.log(jnp.where(p > 0, p, 1.0))


@quick_compile_jit(static_argnames=("observables", "method", "param", "rows"))
def _slot_dependence(z, base, data, *, observables, method, param, rows=None):
    """Whether each free slot moves any weighted residual at z, (k,) bool (structural dependence),
    and whether any row is valid there; on the first ``rows`` rows only when given (a slot that
    moves those moves the whole set)."""
    if rows is not None:
        data = jax.tree_util.tree_map(lambda a: a[..., :rows], data)
    T, _, _, status, _ = _jacobian_parts(
        z, base, data, observables=observables, method=method, param=param
    )
    return jnp.any(jnp.stack([jnp.any(t != 0, axis=1) for t in T]), axis=0), jnp.any(status == 0)


@functools.partial(jax.jit, static_argnames=("observables", "method", "param"))
def _at_optimum(z, Z, base, data, *, observables, method, param):
    """Everything the report needs at the optimum z, in one call and few arrays (each transferred
    array costs ~20 us): J^T (k, n_obs * n_rows), the residuals (n_obs * n_rows,) and predictions
    (n_obs, n_rows), observable by observable; the rows' Status codes (n_rows,, as floats); d
    log(parameter) / d z (5, k); the parameters in PARAMETERS order at z (5,) and at every point of
    Z (5, ...)."""
    T, r, pred, status, ratio = _jacobian_parts(
        z, base, data, observables=observables, method=method, param=param
    )
    return _report_arrays(z, Z, base, param, T, r, pred, status, ratio)


def _report_arrays(z, Z, base, param, T, r, pred, status, ratio):
    """``_at_optimum``'s dict from J^T, the residuals (the observables', then the priors'),
    predictions and Status codes at z: "JT" and "r" over the observed cells, "JT_prior" and
    "r_prior" of the priors."""
    at_z, starts = (_parameters_jit(zz, base, param=param) for zz in (z, Z))
    return {
        "JT": jnp.concatenate(T[:-1], axis=1),
        "r": jnp.concatenate(r[:-1]),
        "JT_prior": T[-1],
        "r_prior": r[-1],
        "pred": jnp.stack(pred),
        "status": status,
        "deformation_ratio": ratio,
        "dlogp_dz": jax.jacfwd(_log_params)(z, base, param),
        "parameters": jnp.stack([at_z[n] for n in PARAMETERS]),
        "starts": jnp.stack([starts[n] for n in PARAMETERS]),
    }


@quick_compile_jit(static_argnames=("param",))
def _parameters_jit(Z, base, *, param):
    """The five parameters at every point of Z (..., k), each an array (...) of Z's dtype."""
    flat = Z.reshape(-1, Z.shape[-1])
    out = jax.vmap(
        lambda zz: {n: jnp.asarray(v, zz.dtype) for n, v in param.parameters(zz, base).items()}
    )(flat)
    return {n: v.reshape(Z.shape[:-1]) for n, v in out.items()}


@quick_compile_jit(static_argnames=("observables", "method", "param"))
def _grid_losses(Z, base, data, *, observables, method, param):
    """Loss at every point of Z (starts x grid points x slots), NaN-free: non-finite losses become
    inf."""

    def f(z):
        return _loss_fn(z, base, data, observables, method, param)

    L = jax.vmap(jax.vmap(f))(Z)
    return jnp.where(jnp.isfinite(L), L, jnp.inf)


def ran_off(z, z0, param, runaway):
    """A start whose log-slot moved by more than e^runaway from z0 went off along a flat direction
    (bool, ...). Works on host arrays and on traced ones."""
    log_slots = np.array([s.startswith("log_") for s in param.free])
    return (abs(z - z0)[..., log_slots] > runaway).any(axis=-1)


def _local_fit(
    Z0,
    flagged,
    base,
    data,
    tol,
    *,
    observables,
    method,
    param,
    optimizer,
    max_steps,
    runaway,
    progress=None,
    pad_to=None,
    first_evaluation=None,
):
    """The local fit from each row of Z0: ``solve_starts``, then ``_finish_local``. With ``pad_to``,
    the starts are padded (with copies of the last) to that many rows, so that the fit reuses the
    globalisation's compiled solve of as many candidates on the same rows instead of compiling one
    of its own. ``first_evaluation``: the host loop's evaluation at the rows of Z0 (the ranking's,
    on the same rows), padded alike and used for the first iteration."""
    n = Z0.shape[0]
    xp = (
        np if isinstance(Z0, np.ndarray) else jnp
    )  # host starts are padded on the host: no compiled program

    def pad(a):
        return (
            a
            if pad_to is None or pad_to <= n
            else xp.concatenate([a, xp.repeat(a[-1:], pad_to - n, axis=0)])
        )

    if (
        first_evaluation is not None
    ):  # the host loop's only: starts split over devices solve in one program
        first_evaluation = jax.tree_util.tree_map(pad, first_evaluation) if xp is np else None
    solution = solve_starts(
        pad(Z0),
        base,
        data,
        tol,
        np.asarray(max_steps, np.int32),
        observables=observables,
        method=method,
        param=param,
        optimizer=optimizer,
        max_steps=max_steps,
        progress=progress if optimizer.reports_progress else None,
        first_evaluation=first_evaluation,
    )
    return _finish_local(
        solution,
        Z0,
        flagged,
        base,
        data,
        tol,
        observables=observables,
        method=method,
        param=param,
        optimizer=optimizer,
        runaway=runaway,
    )


@quick_compile_jit(static_argnames=("observables", "method", "param", "optimizer", "runaway"))
def _finish_local(
    solution, Z0, flagged, base, data, tol, *, observables, method, param, optimizer, runaway
):
    """The local fits' results in one device call: a start whose log-slot moved by more than
    e^runaway from Z0 (or ``flagged``) gets an infinite loss; an optax result that passed its test
    is polished (the polished point is kept only where it passes too), for the closed form only
    (through the numerical method the polish doubled the compile time, docs/architecture.md
    "Measured design choices"; pass ``optimizer=LevenbergMarquardt()`` there for the same test); the
    report (``_at_optimum``) at the start with the lowest loss. ``solution`` may hold more starts
    than Z0 (``_local_fit``'s padding): those beyond Z0's are dropped."""
    solution = jax.tree_util.tree_map(lambda a: a[: Z0.shape[0]], solution)
    z, loss, gnorm, steps, hist, code, at_end = solution
    off = ran_off(z, Z0, param, runaway) | flagged
    loss = jnp.where(off | ~jnp.isfinite(loss), jnp.inf, loss)
    if optimizer.polished and not method.expensive_to_compile:
        # at most POLISH_STEPS trust-region Gauss-Newton steps, with the LM's xtol test: with J^T
        # J's condition
        # number ~1e9 (stiff materials, where k_p and G' trade, Eq. 46) L-BFGS can pass |grad| < tol
        # ~1e-6
        # away from the optimum
        zp, lp, gp, kp, _, cp, _ = _solve(
            z,
            base,
            data,
            tol,
            observables=observables,
            method=method,
            param=param,
            optimizer=LevenbergMarquardt(),
            max_steps=POLISH_STEPS,
            progress=None,
        )
        use = jnp.isfinite(loss) & RESULTS.converged(code) & RESULTS.converged(cp)
        z = jnp.where(use[:, None], zp, z)
        loss, gnorm, steps = (
            jnp.where(use, lp, loss),
            jnp.where(use, gp, gnorm),
            steps + jnp.where(use, kp, 0),
        )
        code = jnp.where(use, cp, code)
        at_end = None  # the polished points moved
    best = jnp.argmin(loss)
    if at_end is None:
        report = _at_optimum(
            z[best], z, base, data, observables=observables, method=method, param=param
        )
    # the solver's own last evaluation at each start's end point: no model pass of its own here
    else:
        r, T, (pred, status, ratio) = jax.tree_util.tree_map(lambda a: a[best], at_end)
        report = _report_arrays(z[best], z, base, param, T, r, pred, status, ratio)
    return {
        "z": z,
        "loss": loss,
        "gnorm": gnorm,
        "steps": steps,
        "hist": hist,
        "result": code,
        "runaway": off,
        "report": report,
    }


# the programs a fit runs from the host: stored and reloaded across processes where the CLI enables
# it
_solve = serialised(_solve, SOLVE_STATIC)
_solve_quick_compile = serialised(_solve_quick_compile, SOLVE_STATIC)
_evaluate_starts_program = serialised(_evaluate_starts_program, ("observables", "method", "param"))
_slot_dependence = serialised(_slot_dependence, ("observables", "method", "param", "rows"))
_parameters_jit = serialised(_parameters_jit, ("param",))
_grid_losses = serialised(_grid_losses, ("observables", "method", "param"))
_finish_local = serialised(
    _finish_local, ("observables", "method", "param", "optimizer", "runaway")
)
