"""viscoimpact_jax: viscoelastic impact of a sphere on a half-space (Goloshchapov 2019) in JAX."""

from ._batch import simulate_batch as simulate_batch
from ._domain import DomainError as DomainError
from ._domain import LargeDeformationWarning as LargeDeformationWarning
from ._domain import SolverError as SolverError
from ._material import Material as Material
from ._method.base import AbstractMethod as AbstractMethod
from ._method.closed_form import ClosedForm as ClosedForm
from ._method.numerical import Numerical as Numerical
from ._method.similarity import Similarity as Similarity
from ._observables import LAB_OBSERVABLES as LAB_OBSERVABLES
from ._observables import lab_defined as lab_defined
from ._observables import lab_observable as lab_observable
from ._rate import FractionalZener as FractionalZener
from ._rate import KelvinVoigt as KelvinVoigt
from ._rate import Prony as Prony
from ._rate import Zener as Zener
from ._rate import impact_frequency as impact_frequency
from ._result import Rebound as Rebound
from ._result import Status as Status
from ._result import Trajectory as Trajectory
from ._scene import Scene as Scene
from ._sensitivity import Sensitivity as Sensitivity
from ._sensitivity import sensitivity as sensitivity
from ._simulate import simulate as simulate
from ._simulate import trajectory as trajectory

__version__ = "0.1.0"

__all__ = [
    "LAB_OBSERVABLES",
    "lab_defined",
    "lab_observable",
    "AbstractMethod",
    "ClosedForm",
    "DomainError",
    "FractionalZener",
    "KelvinVoigt",
    "LargeDeformationWarning",
    "Material",
    "Numerical",
    "Prony",
    "Rebound",
    "Scene",
    "Sensitivity",
    "Similarity",
    "SolverError",
    "Status",
    "Trajectory",
    "Zener",
    "__version__",
    "impact_frequency",
    "sensitivity",
    "simulate",
    "simulate_batch",
    "trajectory",
]
