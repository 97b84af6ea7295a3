"""fitting: recover E', E'', G', G'', k_p from measured rebounds (the inverse problem)."""

from ._data import DataError as DataError
from ._data import Impacts as Impacts
from ._data import load_impacts as load_impacts
from ._fit import ClosedFormBiasWarning as ClosedFormBiasWarning
from ._fit import FitResult as FitResult
from ._fit import LBFGS as LBFGS
from ._fit import Identifiability as Identifiability
from ._fit import fit as fit
from ._lm import LevenbergMarquardt as LevenbergMarquardt
from ._transforms import PARAMETERS as PARAMETERS
