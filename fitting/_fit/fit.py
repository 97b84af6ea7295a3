"""``fit``: the inverse problem's entry point, composing the problem, the run, the held directions
and the report."""

from __future__ import annotations

import functools
import math
import warnings

import numpy as np

import viscoimpact_jax as vi

from .._compile.variants import for_derivatives
from .._problem.data import Impacts
from .._problem.errors import FitInputError
from .._problem.priors import MAX_DEFORMATION, Constraints
from .._problem.reach import unreachable_rows
from .._problem.transforms import K_P_BOUNDS
from .._solver.solvers import as_solver
from .globalization import Globalization
from .problem import _Problem
from .report import _report
from .run import _build_and_run, _hold_undetermined


class ClosedFormBiasWarning(UserWarning):
    """A fit with the closed form: the paper's approximation, biased on rebounds of the nonlinear
    equations."""


CLOSED_FORM_WARNING = (
    "the closed form is the paper's equal-work approximation of Eqs. (25), (53); fitted to "
    "rebounds of the "
    "nonlinear equations it misstates the moduli (E'' by +170 % at tan_E = 0.12, with error bars "
    "that do not "
    "show it; docs/verdicts.md). Use the default --method similarity for measured data."
)


def fit(
    impacts: Impacts,
    *,
    method=None,
    init=None,
    fix=None,
    tie_poisson=None,
    optimizer=None,
    max_steps: int = 500,
    tol: float = 1e-10,
    n_starts: int = 1,
    seed: int = 0,
    progress=None,
    globalize: bool | None = None,
    globalization: Globalization | None = None,
    drop_unreachable: bool = False,
    fit_friction: bool = False,
    bounds=None,
    max_deformation: float | None = MAX_DEFORMATION,
    priors=None,
    hold: bool = True,
):
    """Fit the material to ``impacts``; see the module and README for the model of the data.

    Args:
        impacts: ``Impacts`` (from ``load_impacts`` or ``Impacts.from_arrays``).
        method: ``Similarity()`` (default: the nonlinear Eqs. 25 and 53), ``Numerical(...)`` (the
            same, adaptively integrated) or ``ClosedForm()`` (the paper's approximation; biased on
            measured data).
        init: starting values, a dict of parameter -> value or a ``Material``; default: data-driven.
        fix: parameter -> value to hold (E_storage, E_loss, G_storage, G_loss, k_p, tan_E, tan_G,
            k_h, friction).
        tie_poisson: nu, to tie G' = E' / (2 (1 + nu)).
        optimizer: ``fitting.LevenbergMarquardt()`` (default), ``fitting.LBFGS()``,
            ``fitting.Optax(...)`` or a bare optax GradientTransformation.
        max_steps: stop after max_steps optimizer steps.
        tol: stop when |grad| of the mean loss < tol (in z-space); the LM also stops when its step
            is below xtol.
        n_starts: > 1 runs a vmapped multi-start around init (log-uniform over two decades).
        progress: optional callable(step, loss), called every 25 steps from inside the jitted loop.
        globalize: move each start into the best basin first (None: True but for the numerical
            method).
        globalization: the globalization's grids and thresholds (``Globalization()`` by default).
        fit_friction: fit the Coulomb mu too (Numerical only; docs/fitting.md, "Friction").
        drop_unreachable: leave out the rows the model cannot produce
            (``FitResult.unreachable_rows``).
        bounds: {"k_p": (low, high)}, the range of a fitted k_p through the parameterization
            (default (0.5, 4)); {"k_p": None}: unbounded.
        max_deformation: the largest max_compression / radius of a valid row (default 0.1, the
            paper's small-deformation premise); None: no limit.
        priors: name -> (value, rel) or ``fitting.Prior``: log-normal priors (median, relative
            standard deviation) on E_storage, E_loss, G_storage, G_loss, k_p or friction, in the fit
            and its covariance.
        hold: hold each parameter that the data and priors do not determine
            (``fitting._problem.hold``).

    The result says whether the model describes the data (``adequate``), and what is held
    (``held``).
    """
    constraints = _constraints(bounds, max_deformation, priors, hold)
    user_method = vi.Similarity() if method is None else method
    _check_friction(fix, user_method, fit_friction)
    optimizer = as_solver(optimizer)
    if user_method.approximate:
        warnings.warn(CLOSED_FORM_WARNING, ClosedFormBiasWarning, stacklevel=2)
    method = for_derivatives(user_method, impacts.n_rows)
    unreachable = unreachable_rows(impacts, user_method)
    kept = _kept_rows(impacts, unreachable, drop_unreachable)
    fitted = impacts if kept.size == impacts.n_rows else impacts.subset(kept)
    globalize = not method.expensive_to_compile if globalize is None else globalize
    g = Globalization() if globalization is None else globalization
    build = functools.partial(
        _Problem.build, fitted, fix, tie_poisson, init, fit_friction, constraints=constraints
    )
    kw = dict(
        max_steps=max_steps,
        tol=tol,
        n_starts=n_starts,
        seed=seed,
        progress=progress,
        globalize=globalize,
    )
    problem, run = _build_and_run(build, method, optimizer, g, kw)
    held = {}
    if constraints.hold:
        problem, run, held = _hold_undetermined(problem, run, method, optimizer, g, kw)
    return _report(
        problem,
        run,
        impacts,
        kept,
        unreachable,
        user_method,
        optimizer,
        drop_unreachable,
        g,
        tol,
        max_steps,
        held,
    )


def _constraints(bounds, max_deformation, priors, hold) -> Constraints:
    """The ``Constraints`` of fit's arguments (bounds: {"k_p": (low, high) or None}, None: the
    default)."""
    bounds = dict(bounds or {})
    unknown = set(bounds) - {"k_p"}
    if unknown:
        raise FitInputError(
            f"bounds apply to k_p only, got {sorted(unknown)}; a modulus known from elsewhere "
            "takes "
            "a prior (priors=) or a fix (fix=)"
        )
    return Constraints(bounds.get("k_p", K_P_BOUNDS), max_deformation, priors or {}, hold)


def _kept_rows(impacts, unreachable, drop_unreachable) -> np.ndarray:
    """The indices of the rows to fit: all, or all but the unreachable ones with
    ``drop_unreachable``; never the rows beyond the arithmetic's range (status OUT_OF_RANGE: the
    model gives them no value)."""
    kept = np.arange(impacts.n_rows)
    dropped = [u.index for u in unreachable if drop_unreachable or u.status == "OUT_OF_RANGE"]
    if dropped:
        kept = np.setdiff1d(kept, dropped)
        if kept.size == 0:
            raise FitInputError(
                "every row is unreachable by the method (see unreachable_rows); nothing to fit"
            )
    return kept


def _check_friction(fix, method, fit_friction=False) -> None:
    """A finite fixed friction, or a fitted one, is a Coulomb limit, which only a stick-slip method
    integrates."""
    mu = dict(fix or {}).get("friction", math.inf)
    if fit_friction and not method.stick_slip:
        raise FitInputError(
            f"fit_friction needs method=Numerical() (--method numerical): {type(method).__name__} "
            "is a "
            "no-slip method, on which friction has no effect"
        )
    if mu != math.inf and not method.stick_slip:
        raise FitInputError(
            f"friction = {mu:g} is a Coulomb limit, which only Numerical() integrates: use "
            "method=Numerical() "
            f"(--method numerical). {type(method).__name__} is a no-slip method: it fits friction "
            "= inf and reports "
            "friction_required, the smallest mu at which its solution does not slide "
            "(FitResult.slip_check)"
        )
