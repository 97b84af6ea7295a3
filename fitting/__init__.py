"""fitting: recover E', E'', G', G'', k_p from measured rebounds (the inverse problem)."""

from ._dem.export import DemExport as DemExport
from ._dem.export import export_dem as export_dem
from ._dem.lines import input_lines as dem_input_lines
from ._dem.replica import EngineParameters as EngineParameters
from ._fit import ClosedFormBiasWarning as ClosedFormBiasWarning
from ._fit import fit as fit
from ._fit.globalization import Globalization as Globalization
from ._problem.data import DataError as DataError
from ._problem.data import Impacts as Impacts
from ._problem.data import UnknownColumnWarning as UnknownColumnWarning
from ._problem.data import load_impacts as load_impacts
from ._problem.errors import FitInputError as FitInputError
from ._problem.priors import Constraints as Constraints
from ._problem.priors import Prior as Prior
from ._problem.reach import RowIssue as RowIssue
from ._problem.transforms import PARAMETERS as PARAMETERS
from ._rate.models import Comparison as Comparison
from ._rate.models import compare_models as compare_models
from ._rate.models import fit_rate_model as fit_rate_model
from ._rate.result import RateFitResult as RateFitResult
from ._rate.sweep import Sweep as Sweep
from ._rate.sweep import SweepPoint as SweepPoint
from ._rate.sweep import frequency_sweep as frequency_sweep
from ._report.goodness import GoodnessOfFit as GoodnessOfFit
from ._report.goodness import Trend as Trend
from ._report.result import FitResult as FitResult
from ._report.result import FitStatus as FitStatus
from ._sampling.bootstrap import bootstrap as bootstrap
from ._sampling.intervals import Intervals as Intervals
from ._sampling.posterior import PosteriorWarning as PosteriorWarning
from ._sampling.posterior import sample_posterior as sample_posterior
from ._solver.solvers import LBFGS as LBFGS
from ._solver.solvers import RESULTS as RESULTS
from ._solver.solvers import AbstractSolver as AbstractSolver
from ._solver.solvers import LevenbergMarquardt as LevenbergMarquardt
from ._solver.solvers import Optax as Optax
from ._solver.solvers import Optimistix as Optimistix
from ._uncertainty.identifiability import Identifiability as Identifiability

__all__ = [
    "dem_input_lines",
    "export_dem",
    "AbstractSolver",
    "ClosedFormBiasWarning",
    "Comparison",
    "Constraints",
    "DataError",
    "DemExport",
    "EngineParameters",
    "FitInputError",
    "FitResult",
    "FitStatus",
    "Globalization",
    "GoodnessOfFit",
    "Identifiability",
    "Impacts",
    "Intervals",
    "LBFGS",
    "LevenbergMarquardt",
    "Optax",
    "Optimistix",
    "PARAMETERS",
    "PosteriorWarning",
    "Prior",
    "RESULTS",
    "RateFitResult",
    "RowIssue",
    "Sweep",
    "SweepPoint",
    "Trend",
    "UnknownColumnWarning",
    "bootstrap",
    "compare_models",
    "fit",
    "fit_rate_model",
    "frequency_sweep",
    "load_impacts",
    "sample_posterior",
]
