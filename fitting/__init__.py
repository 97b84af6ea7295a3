"""fitting: recover E', E'', G', G'', k_p from measured rebounds (the inverse problem)."""

from ._data import DataError as DataError
from ._data import Impacts as Impacts
from ._data import UnknownColumnWarning as UnknownColumnWarning
from ._data import load_impacts as load_impacts
from ._fit import ClosedFormBiasWarning as ClosedFormBiasWarning
from ._fit import fit as fit
from ._globalization import Globalization as Globalization
from ._goodness import GoodnessOfFit as GoodnessOfFit
from ._goodness import Trend as Trend
from ._identifiability import Identifiability as Identifiability
from ._rate_fit import Comparison as Comparison
from ._rate_fit import RateFitResult as RateFitResult
from ._rate_fit import compare_models as compare_models
from ._rate_fit import fit_rate_model as fit_rate_model
from ._result import FitResult as FitResult
from ._sweep import Sweep as Sweep
from ._sweep import SweepPoint as SweepPoint
from ._sweep import frequency_sweep as frequency_sweep
from ._result import FitStatus as FitStatus
from ._result import RowIssue as RowIssue
from ._solvers import LBFGS as LBFGS
from ._solvers import RESULTS as RESULTS
from ._solvers import LevenbergMarquardt as LevenbergMarquardt
from ._solvers import Optax as Optax
from ._transforms import PARAMETERS as PARAMETERS
