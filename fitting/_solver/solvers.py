"""The fit's local solvers, one module each, behind ``AbstractSolver`` (``fitting._solver.base``):
``LevenbergMarquardt`` (the default, an optax transformation run in the solvers' one loop),
``LBFGS`` and ``Optax`` (any optax optimizer) and ``Optimistix`` (the optional extra); and
``as_solver``, which reads ``fit(optimizer=...)``."""

from __future__ import annotations

import optax

from .base import RESULTS as RESULTS
from .base import AbstractSolver as AbstractSolver
from .base import Objective as Objective
from .base import Solution as Solution
from .levenberg_marquardt import LevenbergMarquardt as LevenbergMarquardt
from .optax_solvers import LBFGS as LBFGS
from .optax_solvers import Optax as Optax
from .optimistix_solver import OPTIMISTIX_INSTALL as OPTIMISTIX_INSTALL
from .optimistix_solver import Optimistix as Optimistix


def as_solver(optimizer) -> AbstractSolver:
    """The solver for ``fit(optimizer=...)``: None gives ``LevenbergMarquardt()``; a bare optax
    ``GradientTransformation`` is wrapped in ``Optax``."""
    if optimizer is None:
        return LevenbergMarquardt()
    if isinstance(optimizer, AbstractSolver):
        return optimizer
    if isinstance(optimizer, optax.GradientTransformation):
        return Optax(optimizer)
    raise TypeError(
        "optimizer must be fitting.LevenbergMarquardt(), fitting.LBFGS(), fitting.Optax(...), "
        f"fitting.Optimistix() or an optax GradientTransformation; got {type(optimizer).__name__}"
    )
