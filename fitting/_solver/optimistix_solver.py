"""optimistix's Levenberg-Marquardt (an optional extra) in ``AbstractSolver``'s loop: its own
``init``, ``step`` and ``terminate``, with the fit's traced step limit."""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from . import trust_region as _tr
from .base import AbstractSolver, Solution, result_code

OPTIMISTIX_INSTALL = "pip install 'viscoimpact-jax[optimistix]'  (or: pip install optimistix)"
TAGS = frozenset()


def _optimistix():
    try:
        # optimistix: the optional optimistix extra
        import optimistix
    except ImportError:
        raise ImportError(f"fitting.Optimistix needs optimistix: {OPTIMISTIX_INSTALL}") from None
    return optimistix


class OptimistixState(NamedTuple):
    """The loop's state: the point, optimistix's solver state, the step count, whether optimistix
    stopped and whether its own test passed, and the (NaN) loss history."""

    z: Any
    inner: Any
    k: Any
    done: Any
    passed: Any
    hist: Any


@dataclasses.dataclass(frozen=True)
class Optimistix(AbstractSolver):
    """optimistix's ``LevenbergMarquardt`` (``pip install optimistix``) behind the fit's solver
    interface: the maintained alternative to ``LevenbergMarquardt``, kept for the end-to-end
    comparison of the two (``benchmarks/bench_cli.py --optimizers lm,optimistix``). It stops when
    optimistix's Cauchy test passes (the step below rtol |z| + atol and the cost's change below rtol
    |cost| + atol), or after the objective's step limit. The loss, |grad| and the report's residuals
    and J^T come from one forward-mode pass at its end point. Converged: |grad| < tol, or
    optimistix's test passed before the step limit (``RESULTS.STEP_BELOW_XTOL``). No loss history
    (NaN). rtol = 1e-8: at 1e-10 its test never passed on a closed-form fit of 30 impacts (500 steps
    at the optimum, where |grad| stayed at 1.2e-10 > tol = 1e-10), while 1e-8 stopped after 10 steps
    at the same loss to 12 digits (``tests/test_fit.py``)."""

    rtol: float = 1e-8
    atol: float = 1e-14

    few_steps: ClassVar[bool] = True
    polished: ClassVar[bool] = False
    reports_progress: ClassVar[bool] = False

    def presolver(self):
        return self

    def _solver(self):
        return _optimistix().LevenbergMarquardt(rtol=self.rtol, atol=self.atol)

    @staticmethod
    def _fn(objective):
        return lambda z, args: (objective.residuals(z), None)

    def init(self, objective, z0, tol, max_steps):
        fn = self._fn(objective)
        f_struct = jax.eval_shape(objective.residuals, z0)
        inner = self._solver().init(fn, z0, None, {}, f_struct, None, TAGS)
        hist = jnp.full((max_steps,), jnp.nan, dtype=z0.dtype)
        no = jnp.asarray(False)
        return OptimistixState(z0, inner, jnp.asarray(0, jnp.int32), no, no, hist)

    def step(self, objective, state, tol, progress=None):
        fn = self._fn(objective)
        z, inner, _ = self._solver().step(fn, state.z, None, {}, state.inner, TAGS)
        done, result = self._solver().terminate(fn, z, None, {}, inner, TAGS)
        passed = done & (result == _optimistix().RESULTS.successful)
        return OptimistixState(z, inner, state.k + 1, done, passed, state.hist)

    def terminate(self, objective, state, tol, max_steps):
        return state.done | (state.k >= objective.limit(max_steps))

    def solution(self, objective, state, tol):
        fn, end_init = objective.with_report or (objective.residuals, None)
        (_, g, cost), end = _tr.evaluate(fn, state.z, end_init is not None)
        n = jnp.maximum(jnp.asarray(objective.n_residuals, state.z.dtype), 1.0)
        loss, gnorm = cost / n, jnp.linalg.norm(g) / n
        code = result_code(loss, gnorm, tol, state.passed)
        at_end = end if end_init is not None else None
        return Solution(state.z, loss, gnorm, state.k, state.hist, code, at_end)
