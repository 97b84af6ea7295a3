"""The contract of the fit's local solvers: ``AbstractSolver`` (``init``, ``step``, ``terminate``,
``solution``), the one loop that runs any of them (``AbstractSolver.minimize``), what they minimize
(``Objective``), what they return (``Solution``) and how a solve ended (``RESULTS``).

A solver is a frozen (hashable) dataclass, so that a compiled program can take it as a static
argument. Its class-level flags say how the fit uses it:

- ``few_steps``: it converges in a few (5-10) steps, so the globalization explores with a shorter
  budget;
- ``polished``: its result is refined by Gauss-Newton steps where that is cheap;
- ``reports_progress``: it calls ``progress(step, loss)`` (a solver that does not gets None, so that
  a fit with and one without a progress callback share their compiled programs);
- ``host_loop``: the host can run its iterations around one compiled evaluation of the model at
  every start (``minimize_starts_on_host``).
"""

from __future__ import annotations

import abc
from typing import Any, Callable, ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from viscoimpact_jax._result import StatusEnum


class RESULTS(StatusEnum):
    """How one local solve ended (an int32 per start inside jit)."""

    SUCCESSFUL = 0, "converged: |grad| of the mean loss below tol"
    STEP_BELOW_XTOL = (
        1,
        "converged: the Gauss-Newton step from the point is below xtol (the rounding floor of the "
        "problem)",
    )
    DECREASE_BELOW_FTOL = (
        2,
        "converged: the Gauss-Newton model predicts a decrease below ftol (the model's noise "
        "floor)",
    )
    MAX_STEPS_REACHED = 3, "not converged: max_steps reached"
    NONFINITE = 4, "not converged: the loss is not finite at the end point"
    STALLED = (
        5,
        "not converged: no step lowers the loss and no test passed (L-BFGS: its line search "
        "failed below xtol, three times running)",
    )

    @classmethod
    def converged(cls, code):
        """Whether a code (or an array of codes) means converged."""
        return code <= cls.DECREASE_BELOW_FTOL


class Objective(NamedTuple):
    """What a solver minimizes.

    residuals: z -> a tuple of weighted-residual arrays; loss: z -> 0.5 |r|^2 / n_residuals (its
    own jitted function, with the gradient mode the method needs); n_residuals: the number of
    observed cells; step_limit: a traced cap on the steps, at most the static max_steps (None:
    max_steps), so that one compiled solve serves both the globalization's short fits and the local
    fit; with_report: (z -> (r, aux), zeros shaped as (r, J^T, aux)), so that a solver that can
    returns them at its end point in ``Solution.at_end`` (None: not asked for)."""

    residuals: Callable
    loss: Callable
    n_residuals: Any
    step_limit: Any = None
    with_report: Any = None

    def limit(self, max_steps):
        return max_steps if self.step_limit is None else jnp.minimum(self.step_limit, max_steps)


class Solution(NamedTuple):
    """A solver's output, per start: z, mean loss, |grad| of the mean loss, steps, loss history
    (max_steps,), the ``RESULTS`` code, and (r, J^T, aux) at z where the objective asked for them
    and the solver provides them (else None)."""

    z: Any
    loss: Any
    gnorm: Any
    steps: Any
    history: Any
    result: Any
    at_end: Any = None


jax.export.register_namedtuple_serialization(
    Solution, serialized_name="viscoimpact.fitting.Solution"
)


def result_code(loss, gnorm, tol, by_step, by_decrease=False, xp=jnp, stalled=False):
    """The ``RESULTS`` code from the end point's loss and gradient and the solver's own step and
    decrease tests (in that order of precedence)."""
    code = xp.where(stalled, RESULTS.STALLED, RESULTS.MAX_STEPS_REACHED)
    code = xp.where(by_decrease, RESULTS.DECREASE_BELOW_FTOL, code)
    code = xp.where(by_step, RESULTS.STEP_BELOW_XTOL, code)
    code = xp.where(gnorm < tol, RESULTS.SUCCESSFUL, code)
    return xp.where(~xp.isfinite(loss), RESULTS.NONFINITE, code).astype(xp.int32)


class AbstractSolver(abc.ABC):
    """A local solver of the fit, in the shape of optimistix's: ``init`` makes the loop's state at
    z0, ``step`` advances it by one iteration, ``terminate`` says whether it is done, and
    ``solution`` reads the ``Solution`` off the final state. ``minimize`` is the one loop that runs
    them, for every solver."""

    few_steps: ClassVar[bool]
    polished: ClassVar[bool]
    reports_progress: ClassVar[bool]
    host_loop: ClassVar[bool] = False

    @abc.abstractmethod
    def init(self, objective: Objective, z0, tol, max_steps: int):
        """The loop's state at z0 (1-D), before any iteration."""

    @abc.abstractmethod
    def step(self, objective: Objective, state, tol, progress=None):
        """The state after one iteration."""

    @abc.abstractmethod
    def terminate(self, objective: Objective, state, tol, max_steps: int):
        """Whether the loop stops at ``state`` (a boolean scalar)."""

    @abc.abstractmethod
    def solution(self, objective: Objective, state, tol) -> Solution:
        """The ``Solution`` at the final state."""

    @abc.abstractmethod
    def presolver(self) -> AbstractSolver:
        """The solver for the globalization's normal-only presolve."""

    def ranking_solver(self) -> AbstractSolver:
        """The solver of the globalization's short fits that rank each start's candidates (only the
        pick goes on to this solver's local fit): itself by default."""
        return self

    def minimize(self, objective, z0, tol, max_steps: int, progress=None) -> Solution:
        """Run ``init``, then ``step`` until ``terminate``, in one ``lax.while_loop``; the state's
        non-array leaves (an optimistix solver's structures) stay outside the loop's carry."""
        state = self.init(objective, z0, tol, max_steps)
        dynamic, static = eqx.partition(state, eqx.is_array)

        def running(d):
            return ~self.terminate(objective, eqx.combine(d, static), tol, max_steps)

        def body(d):
            new = self.step(objective, eqx.combine(d, static), tol, progress)
            return eqx.partition(new, eqx.is_array)[0]

        dynamic = jax.lax.while_loop(running, body, dynamic)
        return self.solution(objective, eqx.combine(dynamic, static), tol)

    def minimize_starts(self, objective, Z0, tol, max_steps: int, progress=None) -> Solution:
        """``minimize`` from every row of Z0 (vmapped); a single start of a few-step solver runs
        unbatched (no start waits for the slowest one)."""
        if self.few_steps and Z0.shape[0] == 1:
            out = self.minimize(objective, Z0[0], tol, max_steps, progress)
            return jax.tree_util.tree_map(lambda a: a[None], out)
        return jax.vmap(lambda z: self.minimize(objective, z, tol, max_steps, progress))(Z0)
