"""Levenberg-Marquardt as an optax transformation, and the fit's default solver built on it.

``levenberg_marquardt(...)`` is an ``optax.GradientTransformationExtraArgs``: its state is the
trust-region loop's (``fitting._solver.trust_region.State``: the point, J^T J, J^T r and the cost
there, the radius), and ``update(updates, state, params, evaluate=...)`` takes one trust-region
step. It needs the model, not a gradient, so the extra argument ``evaluate`` maps trial points to
((H, g, cost), end): the forward-mode pass ``trust_region.evaluate`` in a compiled loop, or a
compiled evaluation at every start called from the host (``solve_on_host``). The gradient argument
is ignored (the state holds J^T r). ``LevenbergMarquardt`` runs it in ``AbstractSolver``'s loop.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import trust_region as _tr
from .base import AbstractSolver, Solution, result_code


def levenberg_marquardt(config, max_steps: int, n_residuals, end_init=(), xp=jnp):
    """The trust-region Levenberg-Marquardt step of ``config`` (a ``LevenbergMarquardt``) as an
    optax transformation over z (..., k), with ``xp`` its array module (numpy: on the host).
    ``init(z0)``: the state before the evaluation at z0 (max_steps: the history's length;
    end_init: zeros shaped as the evaluation's end). ``update(updates, state, params,
    evaluate=...)``: the step from the state's point (zero before its first evaluation, which is at
    z0) and the state after ``evaluate`` at the trial point; the step is taken when it lowers the
    cost (``trust_region.advance``)."""

    def init(params):
        return _tr.initial_state(params, max_steps, config, end_init, xp)

    def update(updates, state, params=None, *, evaluate, **extra):
        del updates, params, extra
        n = xp.maximum(xp.asarray(n_residuals, state.z.dtype), 1.0)
        xtol = _tr.xtol_of(config, state.z.dtype)
        z_t, delta = _tr.trial_point(state, xp)
        new = _tr.advance(state, delta, evaluate(z_t), n, xtol, xp)
        return new.z - state.z, new

    return optax.GradientTransformationExtraArgs(init, update)


def lm_solution(s: _tr.State, n_residuals, tol, config, xp=jnp, with_end=False) -> Solution:
    """The ``Solution`` at the trust-region loop's final state (its end evaluation where asked)."""
    n = xp.maximum(xp.asarray(n_residuals, s.z.dtype), 1.0)
    z, loss, gnorm, k, hist, conv, by_decrease = _tr.outcome(s, n, tol, config, xp)
    by_step = conv & ~(gnorm < tol) & ~by_decrease
    code = result_code(loss, gnorm, tol, by_step, by_decrease, xp)
    return Solution(z, loss, gnorm, k, hist, code, s.end if with_end else None)


@dataclasses.dataclass(frozen=True)
class LevenbergMarquardt(AbstractSolver):
    """Trust-region Levenberg-Marquardt on the weighted residuals (``levenberg_marquardt``), the
    default solver.

    initial_radius: trust radius of the first step, in the fit's z-space (log moduli, logit
    tangents): 1 lets the first step change a modulus by up to a factor e; it doubles after each
    step the model predicts well. None: |z0| (or 1 when z0 = 0), scipy's ``least_squares`` rule,
    which in these coordinates (|z0| ~ 25 for moduli of 1e7 Pa) lets the first step jump to a far
    valley.

    xtol: stop when the trust radius falls below xtol (|z| + xtol): no step lowers the cost any
    more; at least 16 eps of the dtype (float32: 1.9e-6).

    ftol: a loop that stops without passing the tests below (the trust radius collapsed: no trial
    step lowered the cost) is converged when the Gauss-Newton model predicts at most ftol times the
    cost for its full step (``RESULTS.DECREASE_BELOW_FTOL``): the model's own noise then hides what
    is left. scipy's ``least_squares`` has the same test with ftol = 1e-8 on the actual and
    predicted decrease.

    Converged: |grad| < tol, or the Gauss-Newton step from the current point, -(J^T J)^+ J^T r, is
    at most xtol (relative), as scipy's ``least_squares`` xtol test (``RESULTS.STEP_BELOW_XTOL``).
    |grad| < tol alone is not enough (along weakly determined directions a small gradient can still
    leave z ~1e-6 off) and not always reachable: on 1000 rows with 2 % noise, |grad| of the mean
    loss scatters over 4e-11-3e-10 at the optimum (steps of 1e-14 in z)."""

    initial_radius: float | None = 1.0
    xtol: float = 1e-10
    ftol: float = 1e-12

    few_steps: ClassVar[bool] = True
    polished: ClassVar[bool] = False
    reports_progress: ClassVar[bool] = False
    host_loop: ClassVar[bool] = True

    def presolver(self):
        return self

    def _transformation(self, objective, max_steps):
        fn, end_init = objective.with_report or (objective.residuals, None)
        has_aux = end_init is not None
        tx = levenberg_marquardt(
            self, max_steps, objective.n_residuals, end_init if has_aux else ()
        )
        return tx, (lambda z: _tr.evaluate(fn, z, has_aux))

    def init(self, objective, z0, tol, max_steps):
        tx, _ = self._transformation(objective, max_steps)
        return tx.init(z0)

    def step(self, objective, state, tol, progress=None):
        tx, evaluate = self._transformation(objective, state.hist.shape[-1])
        _, state = tx.update(None, state, state.z, evaluate=evaluate)
        return state

    def terminate(self, objective, state, tol, max_steps):
        xtol = _tr.xtol_of(self, state.z.dtype)
        return ~_tr.running(state, objective.limit(max_steps), xtol)

    def solution(self, objective, state, tol):
        with_end = objective.with_report is not None
        return lm_solution(state, objective.n_residuals, tol, self, jnp, with_end)

    def minimize_starts_on_host(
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
        """``minimize_starts`` with the iterations run by the host (``solve_on_host``):
        ``evaluate_at(Z) -> ((H, g, cost), end)`` at every row of Z, as host arrays. Returns host
        arrays: the Solution, and with ``with_evaluation`` (Solution, ``evaluate_at``'s output at
        its z)."""
        s = solve_on_host(evaluate_at, Z0, n_residuals, max_steps, self, limit, end_init)
        sol = lm_solution(s, n_residuals, tol, self, np, end_init is not None)
        return (sol, ((s.H, s.g, s.cost), s.end)) if with_evaluation else sol


def solve_on_host(evaluate_at, Z0, n_residuals, max_steps: int, config, limit=None, end_init=None):
    """The ``levenberg_marquardt`` loop from every row of Z0 (S, k) at once, run by the host in
    numpy: ``evaluate_at(Z)`` returns ((H, g, cost), end) at every row of Z as host arrays, one
    compiled program for the model's forward-mode pass; the trust-region steps and the tests take
    microseconds on <= 5 slots. A start that has stopped keeps its state while the others go on, as
    under ``vmap`` of the compiled loop. The program holds no loop of its own, so it compiles faster
    than the whole solve (docs/devdocs/design-log.md). end_init: zeros shaped as one row's end
    (None: no end, and ``evaluate_at`` returns () for it). Returns the final state."""
    Z0 = np.asarray(Z0)
    xtol = _tr.xtol_of(config, Z0.dtype)
    cap = max_steps if limit is None else min(int(limit), max_steps)
    batch_end = (
        ()
        if end_init is None
        else jax.tree_util.tree_map(
            lambda a: np.zeros((Z0.shape[0],) + np.shape(a), np.asarray(a).dtype), end_init
        )
    )
    tx = levenberg_marquardt(config, max_steps, n_residuals, batch_end, np)
    # the same inf and NaN arithmetic as the compiled loop, without warnings
    with np.errstate(all="ignore"):
        s = tx.init(Z0)
        while (go := _tr.running(s, cap, xtol, np)).any():
            _, new = tx.update(None, s, s.z, evaluate=evaluate_at)
            s = _tr._where(go, new, s, np)
    return s
