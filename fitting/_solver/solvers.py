"""The fit's local solvers, behind one interface, with a ``RESULTS`` enum.

A solver is a frozen (hashable) dataclass with

- ``minimise(objective, z0, tol, max_steps, progress) -> Solution``: one start, traceable;
- ``minimise_starts(objective, Z0, tol, max_steps, progress) -> Solution``: every row of Z0
  (vmapped);
- ``few_steps``: it converges in a few (5-10) steps, so the globalisation explores with a shorter
  budget;
- ``polished``: its result is refined by Gauss-Newton steps (``LevenbergMarquardt``) where that is
  cheap;
- ``reports_progress``: it calls ``progress(step, loss)`` (a solver that does not gets None, so that
  a fit with and one without a progress callback share their compiled programs);
- ``presolver()``: the solver for the globalisation's normal-only presolve.

``Solution.result`` holds a ``RESULTS`` code per start; ``fitting._fit`` turns the best start's code
into a ``FitStatus``. ``LevenbergMarquardt`` (``fitting._solver.levenberg_marquardt``) is the
default; ``LBFGS`` and ``Optax`` run any optax optimiser in one while_loop.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import levenberg_marquardt as _lm


class RESULTS(enum.IntEnum):
    """How one local solve ended (an int32 per start inside jit)."""

    successful = 0  # |grad| of the mean loss below tol
    step_below_xtol = (
        1  # the Gauss-Newton step from the point is below xtol: the rounding floor of the problem
    )
    decrease_below_ftol = (
        2  # the Gauss-Newton model predicts a decrease below ftol: the model's noise floor
    )
    max_steps_reached = 3
    nonfinite = 4  # the loss is not finite at the end point
    # no step lowers the loss and no test passed (LBFGS: STALLS failed line searches below xtol)
    stalled = 5

    @classmethod
    def converged(cls, code):
        """Whether a code (or an array of codes) means converged."""
        return code <= cls.decrease_below_ftol


class Objective(NamedTuple):
    """What a solver minimises: ``residuals(z)`` (a tuple of weighted-residual arrays), ``loss(z)``
    = 0.5
    |r|^2 / n_residuals (its own jitted function, with the gradient mode the method needs),
    n_residuals, and
    step_limit: a traced cap on the steps, at most the static max_steps (None: max_steps), so that
        one compiled
    solve serves both the globalisation's short fits and the local fit."""

    residuals: Callable
    loss: Callable
    n_residuals: Any
    step_limit: Any = None
    # with_report: (z -> (r, aux), zeros shaped as (r, J^T, aux)); a solver that can returns them at
    # its end
    # point in Solution.at_end (fitting._solver.levenberg_marquardt.solve), None where it cannot
    with_report: Any = None

    def limit(self, max_steps):
        return max_steps if self.step_limit is None else jnp.minimum(self.step_limit, max_steps)


class Solution(NamedTuple):
    """A solver's output, per start: z, mean loss, |grad| of the mean loss, steps, loss history
    (max_steps,), and the ``RESULTS`` code."""

    z: Any
    loss: Any
    gnorm: Any
    steps: Any
    history: Any
    result: Any
    at_end: Any = (
        None  # (r, J^T, aux) at z where the objective asked for them and the solver provides them
    )


jax.export.register_namedtuple_serialization(
    Solution, serialized_name="viscoimpact.fitting.Solution"
)


def _code(loss, gnorm, tol, converged_by_step, converged_by_decrease=False, xp=jnp, stalled=False):
    """The RESULTS code from the end point's loss and gradient and the solver's own step and
    decrease tests."""
    return xp.where(
        ~xp.isfinite(loss),
        RESULTS.nonfinite,
        xp.where(
            gnorm < tol,
            RESULTS.successful,
            xp.where(
                converged_by_step,
                RESULTS.step_below_xtol,
                xp.where(
                    converged_by_decrease,
                    RESULTS.decrease_below_ftol,
                    xp.where(stalled, RESULTS.stalled, RESULTS.max_steps_reached),
                ),
            ),
        ),
    ).astype(xp.int32)


class _Vmapped:
    """``minimise_starts`` by vmap over the starts."""

    def minimise_starts(self, objective, Z0, tol, max_steps, progress=None) -> Solution:
        return jax.vmap(lambda z: self.minimise(objective, z, tol, max_steps, progress))(Z0)


class _LeastSquares(_Vmapped):
    """A least-squares solver on the residuals' Jacobian: few steps, no polish, no progress, its own
    presolver; one start runs unbatched (no start waits for the slowest one)."""

    few_steps = True
    polished = False
    reports_progress = False

    def presolver(self):
        return self

    def minimise_starts(self, objective, Z0, tol, max_steps, progress=None) -> Solution:
        if Z0.shape[0] == 1:
            out = self.minimise(objective, Z0[0], tol, max_steps, progress)
            return jax.tree_util.tree_map(lambda a: a[None], out)
        return _Vmapped.minimise_starts(self, objective, Z0, tol, max_steps, progress)


@dataclasses.dataclass(frozen=True)
class LevenbergMarquardt(_LeastSquares):
    """Trust-region Levenberg-Marquardt on the weighted residuals
    (``fitting._solver.levenberg_marquardt``), the default solver.

    initial_radius: trust radius of the first step, in the fit's z-space (log moduli, logit
        tangents): 1 lets
    the first step change a modulus by up to a factor e; it doubles after each step the model
    predicts well.
    None: |z0| (or 1 when z0 = 0), scipy's ``least_squares`` rule, which in these coordinates (|z0|
        ~ 25 for
    moduli of 1e7 Pa) lets the first step jump to a far valley (docs/architecture.md, "Measured
    design choices").
    xtol: stop when the trust radius falls below xtol (|z| + xtol): no step lowers the cost any
        more; at
    least 16 eps of the dtype (float32: 1.9e-6).
    ftol: a loop that stops without passing the tests below (the trust radius collapsed: no trial
        step lowered
    the cost) is converged when the Gauss-Newton model predicts at most ftol times the cost for its
    full step (``RESULTS.decrease_below_ftol``): the model's own noise then hides what is left.
    scipy's ``least_squares`` has the same test with ftol = 1e-8 on the actual and predicted
    decrease.
    Converged: |grad| < tol, or the Gauss-Newton step from the current point, -(J^T J)^+ J^T r, is
        at most xtol
    (relative), as scipy's ``least_squares`` xtol test (``RESULTS.step_below_xtol``). |grad| < tol
    alone is not enough (along weakly determined directions a small gradient can still leave z ~1e-6
    off) and not always
    reachable: on 1000 rows with 2 % noise, |grad| of the mean loss scatters over 4e-11-3e-10 at the
        optimum
    (steps of 1e-14 in z).
    """

    initial_radius: float | None = 1.0
    xtol: float = 1e-10
    ftol: float = 1e-12

    def minimise(self, objective, z0, tol, max_steps, progress=None) -> Solution:
        fn, end_init = objective.with_report or (objective.residuals, None)
        out = _lm.solve(
            fn,
            z0,
            objective.n_residuals,
            tol,
            max_steps,
            self,
            objective.limit(max_steps),
            end_init,
        )
        return _lm_solution(out, tol, jnp)

    def minimise_starts_on_host(
        self,
        evaluate_at,
        Z0,
        n_residuals,
        tol,
        max_steps,
        limit=None,
        end_init=None,
        with_evaluation=False,
    ):
        """``minimise_starts`` with the iterations run by the host
        (``fitting._solver.levenberg_marquardt.solve_on_host``): ``evaluate_at(Z) -> ((H, g, cost),
        end)`` at every row of Z, as host arrays. Returns host arrays: the Solution, and with
        ``with_evaluation`` (Solution, ``evaluate_at``'s output at its z)."""
        out = _lm.solve_on_host(
            evaluate_at, Z0, n_residuals, tol, max_steps, self, limit, end_init, with_evaluation
        )
        if with_evaluation:
            return _lm_solution(out[0], tol, np), out[1]
        return _lm_solution(out, tol, np)


def _lm_solution(out, tol, xp) -> Solution:
    """The Solution of ``fitting._solver.levenberg_marquardt.solve``'s (or ``solve_on_host``'s)
    outputs."""
    z, loss, gnorm, k, hist, conv, by_decrease, *at_end = out
    by_step = conv & ~(gnorm < tol) & ~by_decrease
    return Solution(
        z,
        loss,
        gnorm,
        k,
        hist,
        _code(loss, gnorm, tol, by_step, by_decrease, xp),
        at_end[0] if at_end else None,
    )


STALLS = (
    3  # consecutive stalled steps: one failed line search is often followed by steps that succeed
)


def _optax_loop(
    opt, vg, fun, z_init, tol, max_steps, progress, limit, xtol=None, line_search_failed=None
):
    """Minimise ``fun`` from z_init with the optax optimiser ``opt`` in one while_loop, until |grad|
    < tol or ``limit`` steps (at most max_steps, the history's length); ``vg(z, state)`` gives
    (value, grad). With ``line_search_failed(state)`` it also stops, as ``RESULTS.stalled``, after
    ``STALLS`` consecutive steps whose line search failed with a step below xtol (|z| + xtol): the
    loss is flat to its own rounding along the steps (float32, or a method's own noise). Under vmap
    the body runs for every start until the last one stops, so a start that has stopped gets a zero
    gradient, whose line search ends at its first trial; with its real gradient a stalled start made
    every step of the batch run the line search's 20 trials. Returns the point whose gradient passed
    where one did, else the latest iterate, with its loss, |grad|, steps and history."""

    def going(k, gnorm, stalls):
        return (k == 0) | ((k < limit) & (gnorm >= tol) & (stalls < STALLS))

    def step(carry):
        z, state, k, hist, _, gnorm_before, stalls = carry
        value, grad = vg(z, state)
        grad = jnp.where(going(k, gnorm_before, stalls), grad, jnp.zeros_like(grad))
        gnorm = jnp.linalg.norm(grad)
        updates, state = opt.update(grad, state, z, value=value, grad=grad, value_fn=fun)
        # filtered on the host: under vmap a lax.cond would run both branches
        if progress is not None:
            jax.debug.callback(
                lambda kk, vv: progress(kk, vv) if int(kk) % 25 == 0 else None, k, value
            )
        if line_search_failed is not None:
            small = jnp.linalg.norm(updates) <= xtol * (jnp.linalg.norm(z) + xtol)
            stalled = small & line_search_failed(state) & (gnorm >= tol)
            stalls = jnp.where(stalled, stalls + 1, 0)
        return (
            optax.apply_updates(z, updates),
            state,
            k + 1,
            hist.at[k].set(value),
            z,
            gnorm,
            stalls,
        )

    hist = jnp.full((max_steps,), jnp.nan, dtype=z_init.dtype)
    init = (
        z_init,
        opt.init(z_init),
        jnp.asarray(0, jnp.int32),
        hist,
        z_init,
        jnp.asarray(jnp.inf, z_init.dtype),
        jnp.asarray(0, jnp.int32),
    )
    z_last, _, k, hist, z_eval, gnorm_eval, stalls = jax.lax.while_loop(
        lambda c: going(c[2], c[5], c[6]), step, init
    )
    z = jnp.where(gnorm_eval < tol, z_eval, z_last)
    value, grad = jax.value_and_grad(fun)(z)
    gnorm = jnp.linalg.norm(grad)
    return Solution(
        z, value, gnorm, k, hist, _code(value, gnorm, tol, False, stalled=stalls >= STALLS)
    )


def _zoom_failed(state):
    """Whether optax's zoom line search (in ``state``) ended without meeting its sufficient-decrease
    and its curvature conditions."""
    info = optax.tree.get(state, "info")
    return (info.decrease_error > 0) | (info.curvature_error > 0)


@dataclasses.dataclass(frozen=True)
class Optax(_Vmapped):
    """Any optax optimiser (``optax.GradientTransformation``), e.g. ``Optax(optax.adam(1e-2))``:
    minimises the
    mean loss until |grad| < tol; with the closed form its result is polished by Gauss-Newton
    steps."""

    transformation: Any

    few_steps = False
    polished = True
    reports_progress = True

    def presolver(self):
        return LBFGS()

    def minimise(self, objective, z0, tol, max_steps, progress=None) -> Solution:

        opt = optax.with_extra_args_support(self.transformation)
        vg = jax.value_and_grad(objective.loss)
        return _optax_loop(
            opt,
            lambda z, state: vg(z),
            objective.loss,
            z0,
            tol,
            max_steps,
            progress,
            objective.limit(max_steps),
        )


@dataclasses.dataclass(frozen=True)
class LBFGS(_Vmapped):
    """optax.lbfgs() with its zoom line search, in the same jitted loop as ``Optax``; with the
    closed form its result is polished by Gauss-Newton steps. Slower end to end than
    ``LevenbergMarquardt`` (the default) with the nonlinear methods (README, "Fitting").

    xtol: stop, not converged (``RESULTS.stalled``), after 3 consecutive steps whose line search
        failed with a
    step below xtol (|z| + xtol); at least 16 eps of the dtype (float32: 1.9e-6), as
    ``LevenbergMarquardt``'s.
    """

    xtol: float = 1e-10

    few_steps = False
    polished = True
    reports_progress = True

    def presolver(self):
        return self

    def minimise(self, objective, z0, tol, max_steps, progress=None) -> Solution:

        vg = optax.value_and_grad_from_state(objective.loss)
        return _optax_loop(
            optax.lbfgs(),
            lambda z, state: vg(z, state=state),
            objective.loss,
            z0,
            tol,
            max_steps,
            progress,
            objective.limit(max_steps),
            _lm.xtol_of(self, z0.dtype),
            _zoom_failed,
        )


OPTIMISTIX_INSTALL = "pip install 'viscoimpact-jax[optimistix]'  (or: pip install optimistix)"


def _optimistix():
    try:
        # optimistix: the optional optimistix extra
        import optimistix
    except ImportError:
        raise ImportError(f"fitting.Optimistix needs optimistix: {OPTIMISTIX_INSTALL}") from None
    return optimistix


class _StepCapped:
    """An optimistix least-squares solver that also stops after ``limit`` steps (a traced cap:
    optimistix's own
    ``max_steps`` is static), so that one compiled solve serves the ranking's short fits and the
    local fit, as the hand-written solver's ``step_limit`` does. Built on first use: optimistix is
    an optional dependency."""

    _cls = None

    @classmethod
    def make(cls, inner, limit):
        if cls._cls is None:
            optx = _optimistix()

            class StepCapped(optx.AbstractLeastSquaresSolver):
                inner: Any
                limit: Any
                rtol: float
                atol: float
                norm: Callable

                def init(self, fn, y, args, options, f_struct, aux_struct, tags):
                    state = self.inner.init(fn, y, args, options, f_struct, aux_struct, tags)
                    return state, jnp.asarray(0, jnp.int32)

                def step(self, fn, y, args, options, state, tags):
                    y, inner_state, aux = self.inner.step(fn, y, args, options, state[0], tags)
                    return y, (inner_state, state[1] + 1), aux

                def terminate(self, fn, y, args, options, state, tags):
                    done, result = self.inner.terminate(fn, y, args, options, state[0], tags)
                    return done | (state[1] >= self.limit), result

                def postprocess(self, fn, y, aux, args, options, state, tags, result):
                    return self.inner.postprocess(fn, y, aux, args, options, state[0], tags, result)

            cls._cls = StepCapped
        return cls._cls(inner, limit, inner.rtol, inner.atol, inner.norm)


@dataclasses.dataclass(frozen=True)
class Optimistix(_LeastSquares):
    """optimistix's ``LevenbergMarquardt`` (``pip install optimistix``) behind the fit's solver
    interface: the maintained alternative to ``LevenbergMarquardt``, kept for the end-to-end
        comparison of the two
    (``benchmarks/bench_cli.py --optimizers lm,optimistix``; README, "Fitting"). It stops when
    optimistix's Cauchy test passes (the step below rtol |z| + atol and the cost's change below rtol
    |cost| + atol), or after the objective's step limit. The loss, |grad| and the report's residuals
    and J^T come from one forward-mode pass at its end point. Converged: |grad| < tol, or
    optimistix's test passed before the step limit (``RESULTS.step_below_xtol``). No loss history
    (NaN). rtol = 1e-8: at 1e-10 its test never passed on a closed-form fit of 30 impacts (500 steps
    at the optimum, where |grad| stayed at 1.2e-10 > tol = 1e-10), while 1e-8 stopped after 10 steps
    at the same loss to 12 digits (``tests/test_fit.py``)."""

    rtol: float = 1e-8
    atol: float = 1e-14

    def minimise(self, objective, z0, tol, max_steps, progress=None) -> Solution:
        optx = _optimistix()
        limit = objective.limit(max_steps)
        solver = _StepCapped.make(optx.LevenbergMarquardt(rtol=self.rtol, atol=self.atol), limit)
        sol = optx.least_squares(
            lambda z, _: objective.residuals(z), solver, z0, max_steps=max_steps, throw=False
        )
        fn, end_init = objective.with_report or (objective.residuals, None)
        (_, g, cost), end = _lm.evaluate(fn, sol.value, end_init is not None)
        n = jnp.maximum(jnp.asarray(objective.n_residuals, z0.dtype), 1.0)
        loss, gnorm = cost / n, jnp.linalg.norm(g) / n
        steps = sol.stats["num_steps"].astype(jnp.int32)
        by_step = (sol.result == optx.RESULTS.successful) & (steps < limit)
        hist = jnp.full((max_steps,), jnp.nan, dtype=z0.dtype)
        return Solution(
            sol.value,
            loss,
            gnorm,
            steps,
            hist,
            _code(loss, gnorm, tol, by_step),
            end if end_init is not None else None,
        )


def as_solver(optimizer):
    """The solver for ``fit(optimizer=...)``: None gives ``LevenbergMarquardt()``; a bare optax
    ``GradientTransformation`` is wrapped in ``Optax``."""
    if optimizer is None:
        return LevenbergMarquardt()
    if hasattr(optimizer, "minimise_starts"):
        return optimizer
    if hasattr(optimizer, "init") and hasattr(optimizer, "update"):
        return Optax(optimizer)
    raise TypeError(
        "optimizer must be fitting.LevenbergMarquardt(), fitting.LBFGS(), fitting.Optax(...) or "
        "an "
        f"optax GradientTransformation; got {type(optimizer).__name__}"
    )
