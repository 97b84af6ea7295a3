"""Solution methods of the impact: the closed form, the similarity solution and the numerical
integration, each an ``AbstractMethod`` (``base``); ``nonlinear`` holds the scaled system the last
two share."""

from .base import AbstractMethod as AbstractMethod
from .closed_form import ClosedForm as ClosedForm
from .numerical import Numerical as Numerical
from .similarity import Similarity as Similarity
