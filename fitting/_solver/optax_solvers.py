"""Gradient solvers on the mean loss: any optax optimizer (``Optax``) and optax's L-BFGS with its
zoom line search (``LBFGS``), in ``AbstractSolver``'s loop."""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import optax

from . import trust_region as _tr
from .base import AbstractSolver, Solution, result_code
from .levenberg_marquardt import LevenbergMarquardt

# consecutive stalled steps: one failed line search is often followed by steps that succeed
STALLS = 3


class GradientState(NamedTuple):
    """The loop's state: the latest iterate z and the optimizer's state, the step count, the loss
    history, the point whose gradient was evaluated last and |grad| there, and the run of stalled
    steps."""

    z: Any
    opt_state: Any
    k: Any
    hist: Any
    z_eval: Any
    gnorm_eval: Any
    stalls: Any


class GradientSolver(AbstractSolver):
    """An optax ``GradientTransformationExtraArgs`` on the mean loss, until |grad| < tol or the step
    limit. With a line search (``line_search_failed``) it also stops, as ``RESULTS.STALLED``, after
    ``STALLS`` consecutive steps whose line search failed with a step below xtol (|z| + xtol): the
    loss is flat to its own rounding along the steps. Under vmap the body runs for every start until
    the last one stops, so a start that has stopped gets a zero gradient, whose line search ends at
    its first trial; with its real gradient a stalled start made every step of the batch run the
    line search's 20 trials. The solution is the point whose gradient passed where one did, else the
    latest iterate."""

    few_steps: ClassVar[bool] = False
    polished: ClassVar[bool] = True
    reports_progress: ClassVar[bool] = True

    def transformation(self) -> optax.GradientTransformationExtraArgs:
        raise NotImplementedError

    def ranking_solver(self) -> AbstractSolver:
        """Levenberg-Marquardt: the ranking only picks each start's basin, in short fits of every
        candidate, which L-BFGS needs about 150 steps with line searches for where
        Levenberg-Marquardt needs 12 (the ranking was most of an L-BFGS fit's time:
        docs/devdocs/design-log.md); the local fit from the pick is this solver's own."""
        return LevenbergMarquardt()

    def value_and_grad(self, objective, z, opt_state):
        return jax.value_and_grad(objective.loss)(z)

    def line_search_failed(self, opt_state):
        return False

    def stall_xtol(self, dtype) -> float:
        """The step below which a failed line search counts as stalled (0: never)."""
        return 0.0

    def init(self, objective, z0, tol, max_steps):
        hist = jnp.full((max_steps,), jnp.nan, dtype=z0.dtype)
        zero = jnp.asarray(0, jnp.int32)
        inf = jnp.asarray(jnp.inf, z0.dtype)
        return GradientState(z0, self.transformation().init(z0), zero, hist, z0, inf, zero)

    def _going(self, objective, s, tol, max_steps):
        limit = objective.limit(max_steps)
        return (s.k == 0) | ((s.k < limit) & (s.gnorm_eval >= tol) & (s.stalls < STALLS))

    def terminate(self, objective, state, tol, max_steps):
        return ~self._going(objective, state, tol, max_steps)

    def step(self, objective, state, tol, progress=None):
        s = state
        value, grad = self.value_and_grad(objective, s.z, s.opt_state)
        going = self._going(objective, s, tol, s.hist.shape[-1])
        grad = jnp.where(going, grad, jnp.zeros_like(grad))
        gnorm = jnp.linalg.norm(grad)
        updates, opt_state = self.transformation().update(
            grad, s.opt_state, s.z, value=value, grad=grad, value_fn=objective.loss
        )
        if progress is not None:  # filtered on the host: under vmap a lax.cond runs both branches
            jax.debug.callback(
                lambda kk, vv: progress(kk, vv) if int(kk) % 25 == 0 else None, s.k, value
            )
        xtol = self.stall_xtol(s.z.dtype)
        small = jnp.linalg.norm(updates) <= xtol * (jnp.linalg.norm(s.z) + xtol)
        stalled = small & self.line_search_failed(opt_state) & (gnorm >= tol)
        stalls = jnp.where(stalled, s.stalls + 1, 0)
        z = optax.apply_updates(s.z, updates)
        return GradientState(z, opt_state, s.k + 1, s.hist.at[s.k].set(value), s.z, gnorm, stalls)

    def solution(self, objective, state, tol):
        s = state
        z = jnp.where(s.gnorm_eval < tol, s.z_eval, s.z)
        value, grad = jax.value_and_grad(objective.loss)(z)
        gnorm = jnp.linalg.norm(grad)
        code = result_code(value, gnorm, tol, False, stalled=s.stalls >= STALLS)
        return Solution(z, value, gnorm, s.k, s.hist, code)


@dataclasses.dataclass(frozen=True)
class Optax(GradientSolver):
    """Any optax optimizer (``optax.GradientTransformation``), e.g. ``Optax(optax.adam(1e-2))``:
    minimizes the mean loss until |grad| < tol; with the closed form its result is polished by
    Gauss-Newton steps."""

    transform: Any

    def transformation(self):
        return optax.with_extra_args_support(self.transform)

    def presolver(self):
        return LBFGS()


@dataclasses.dataclass(frozen=True)
class LBFGS(GradientSolver):
    """optax.lbfgs() with its zoom line search, in the same loop as ``Optax``; with the closed form
    its result is polished by Gauss-Newton steps. Slower end to end than ``LevenbergMarquardt`` (the
    default) with the nonlinear methods (docs/fitting.md).

    xtol: stop, not converged (``RESULTS.STALLED``), after 3 consecutive steps whose line search
    failed with a step below xtol (|z| + xtol); at least 16 eps of the dtype (float32: 1.9e-6), as
    ``LevenbergMarquardt``'s."""

    xtol: float = 1e-10

    def transformation(self):
        return optax.lbfgs()

    def presolver(self):
        return self

    def stall_xtol(self, dtype) -> float:
        return _tr.xtol_of(self, dtype)

    def value_and_grad(self, objective, z, opt_state):
        # the line search's last evaluation, where it holds one: no second evaluation per step
        return optax.value_and_grad_from_state(objective.loss)(z, state=opt_state)

    def line_search_failed(self, opt_state):
        """Whether optax's zoom line search ended without meeting its sufficient-decrease and its
        curvature conditions."""
        info = optax.tree.get(opt_state, "info")
        return (info.decrease_error > 0) | (info.curvature_error > 0)
