"""The inverse problem: fit E', E'', G', G'', k_p to impacts. ``fit`` (``fit.py``) composes named
stages: the problem (``problem.py``: packed data, parameterization, start), the run (``run.py``:
    globalization and the local
fits of ``fitting._compile.programs``), the status (``status.py``) and the report (``report.py``:
covariance, identifiability, goodness of fit)."""

from .fit import CLOSED_FORM_WARNING as CLOSED_FORM_WARNING
from .fit import ClosedFormBiasWarning as ClosedFormBiasWarning
from .fit import _constraints as _constraints
from .fit import fit as fit
from .problem import _Problem as _Problem
from .problem import default_initial as default_initial
from .status import _k_p_warnings as _k_p_warnings
from .status import _status_text as _status_text
