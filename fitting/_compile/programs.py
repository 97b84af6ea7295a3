"""The fit's jitted programs: residuals, loss, the multi-start solvers and the report at the
optimum.

Each is traced once per (observables, method, parameterization, optimizer) and data shape;
``fitting._fit`` composes them. The solvers themselves are in ``fitting._solver.solvers``."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .._solver.solvers import RESULTS, LevenbergMarquardt, Objective, Solution
from .._solver.trust_region import evaluate
from . import chunks
from .objective import _loss_fn, _loss_jit, _residuals_at
from .optimum import _at_optimum, _report_arrays, _report_zeros, _residuals_and_report
from .quick import quick_compile_jit
from .stored import serialized

DEPENDENCE_ROWS = 16  # rows of the first structural-dependence check (fit)
POLISH_STEPS = 5  # Gauss-Newton steps after an optax optimizer (see _finish_local)


# --- the jitted solver
# --------------------------------------------------------------------------------


SOLVE_STATIC = ("observables", "method", "param", "optimizer", "max_steps", "progress")


def _minimize_starts(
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
    """Minimize from each row of z0 (vmapped multi-start) with the solver ``optimizer``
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
    return optimizer.minimize_starts(objective, z0, tol, max_steps, progress)


# the whole multi-start solve as one program (``solve_starts`` where the host does not run the
# loop), compiled for run time, and for compile time (a solve that runs once, and every solve
# through a method that is expensive to compile, whose run does not slow down:
# fitting._compile.quick)
_solve = jax.jit(_minimize_starts, static_argnames=SOLVE_STATIC)
_solve_quick_compile = quick_compile_jit(
    _minimize_starts, static_argnames=SOLVE_STATIC, name="_solve_quick_compile"
)


def _evaluate_starts(Z, base, data, *, observables, method, param):
    """One Levenberg-Marquardt evaluation at every row of Z (S, k): ((H, g, cost), (r, J^T,
    (predictions, status))) per row (``fitting._solver.trust_region.evaluate``), for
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
# model's evaluation is the whole program, and a cold fit waits for its compile more than a warm one
# for its runs (docs/devdocs/design-log.md)
_evaluate_starts_program = quick_compile_jit(
    _evaluate_starts, static_argnames=("observables", "method", "param")
)


def evaluate_starts(Z, base, data, *, observables, method, param):
    """``_evaluate_starts`` at every row of the host array Z (S, k), as host arrays: the program of
    ``solve_starts``' host loop."""
    return jax.device_get(
        _evaluate_starts_program(Z, base, data, observables=observables, method=method, param=param)
    )


def chunked_evaluation(base, data, *, observables, method, param, size=None):
    """``evaluate_starts`` as a function of Z alone, over the rows of ``data`` in chunks
    (``fitting._compile.chunks``; data of at most ``size`` rows, CHUNK_ROWS by default, in one
    piece)."""
    static = dict(observables=observables, method=method, param=param)
    pieces, n = chunks.row_chunks(data, chunks.CHUNK_ROWS if size is None else size)
    if len(pieces) == 1:
        return lambda Z: evaluate_starts(Z, base, data, **static)
    bases = chunks.priors_once(base, len(pieces))
    return chunks.summed(
        lambda Z, b, d: _evaluate_starts_program(Z, b, d, **static), pieces, n, bases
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
    """The multi-start solve from every row of Z0 (``_minimize_starts``' arguments and Solution).
    With ``LevenbergMarquardt`` and starts on the host, the host runs the iterations and one
    compiled program evaluates the model at every start (``evaluate_starts``;
    ``LevenbergMarquardt.minimize_starts_on_host``): that program, without the loop, compiles faster
    than the whole solve. ``first_evaluation``: its output at Z0 where the caller has it (the fit's
    structural-dependence check, or the ranking's end points), used for the first iteration.
    Otherwise (another solver, or starts split over devices) the whole solve is one compiled program
    (``_solve``). quick_compile: compile that program for a short compile
    (``fitting._compile.quick``); None: where the method is expensive to compile. with_evaluation:
    return (Solution, the evaluation at its z), the latter None where the solve was compiled
    whole."""
    if not (optimizer.host_loop and isinstance(Z0, np.ndarray)):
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

    evaluate = chunked_evaluation(base, data, observables=observables, method=method, param=param)

    def evaluate_at(Z):
        return pending.pop() if pending else evaluate(Z)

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
    """``optimizer.minimize_starts_on_host`` from every row of the host array Z0 around
    ``evaluate_at`` (one compiled evaluation at every row: ((H, g, cost), (r, J^T, aux))), over the
    observed cells of ``data``, with the report's zeros (``_report_zeros``, ``per_row``) as the
    evaluation's end before the first one."""
    n = int(np.sum(np.asarray(data["mask"])))
    return optimizer.minimize_starts_on_host(
        evaluate_at,
        np.asarray(Z0),
        n,
        float(tol),
        max_steps,
        step_limit,
        _report_zeros(Z0.shape[-1], data, observables, np, per_row, n_priors),
        with_evaluation,
    )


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
    globalization's compiled solve of as many candidates on the same rows instead of compiling one
    of its own. ``first_evaluation``: the host loop's evaluation at the rows of Z0 (the ranking's,
    on the same rows), padded alike and used for the first iteration."""
    n = Z0.shape[0]
    # host starts are padded on the host: no compiled program
    xp = np if isinstance(Z0, np.ndarray) else jnp

    def pad(a):
        return (
            a
            if pad_to is None or pad_to <= n
            else xp.concatenate([a, xp.repeat(a[-1:], pad_to - n, axis=0)])
        )

    # the host loop's only: starts split over devices solve in one program
    if first_evaluation is not None:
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
    (through the numerical method the polish doubled the compile time, docs/devdocs/design-log.md;
    pass ``optimizer=LevenbergMarquardt()`` there for the same test); the report (``_at_optimum``)
    at the start with the lowest loss. ``solution`` may hold more starts than Z0 (``_local_fit``'s
    padding): those beyond Z0's are dropped."""
    solution = jax.tree_util.tree_map(lambda a: a[: Z0.shape[0]], solution)
    z, loss, gnorm, steps, hist, code, at_end = solution
    off = ran_off(z, Z0, param, runaway) | flagged
    loss = jnp.where(off | ~jnp.isfinite(loss), jnp.inf, loss)
    if optimizer.polished and not method.expensive_to_compile:
        # at most POLISH_STEPS trust-region Gauss-Newton steps, with the LM's xtol test: with J^T
        # J's condition number ~1e9 (stiff materials, where k_p and G' trade, Eq. 46) L-BFGS can
        # pass |grad| < tol ~1e-6 away from the optimum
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
_solve = serialized(_solve, SOLVE_STATIC)
_solve_quick_compile = serialized(_solve_quick_compile, SOLVE_STATIC)
_evaluate_starts_program = serialized(_evaluate_starts_program, ("observables", "method", "param"))
_grid_losses = serialized(_grid_losses, ("observables", "method", "param"))
_finish_local = serialized(
    _finish_local, ("observables", "method", "param", "optimizer", "runaway")
)
