"""Priors on the material parameters, the held parameters and the k_p bounds of a fit.

A prior ``NAME=VALUE:REL`` is log-normal: median VALUE, relative standard deviation REL, so that log
p ~ N(log VALUE, s^2) with s^2 = log(1 + REL^2). In the fit (a maximum a posteriori estimate) it is
one more weighted residual, (log p - log VALUE) / s (``fitting._problem.loss.prior_residuals``), and
in the covariance one more row of the Jacobian: it counts as information, and the identifiability
report says which parameters the data determine and which only the priors.

Priors are values in the fit's programs, never static: a fit with other priors runs the programs it
has already compiled.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .errors import FitInputError
from .transforms import K_P_BOUNDS, PARAMETERS, check_k_p_bounds

PRIOR_NAMES = PARAMETERS  # the parameters a prior may name, in the order of base["prior"]


@dataclasses.dataclass(frozen=True)
class Prior:
    """A log-normal prior: median ``value`` [the parameter's unit], relative standard deviation
    ``rel`` [-]."""

    value: float
    rel: float

    def __post_init__(self):
        for what, v in (("value", self.value), ("relative standard deviation", self.rel)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise FitInputError(f"a prior's {what} must be a finite number > 0, got {v!r}")

    @property
    def log_sigma(self) -> float:
        """s [-], the standard deviation of log p: s^2 = log(1 + rel^2)."""
        return math.sqrt(math.log1p(self.rel**2))

    def text(self, name) -> str:
        return f"{name} = {self.value:.6g} +- {100 * self.rel:.3g} % (log-normal)"


def as_priors(priors, fix=None, k_p_bounds=K_P_BOUNDS) -> dict:
    """``priors`` (name -> ``Prior`` or (value, rel)) checked: names of PRIOR_NAMES, not fixed, a
    k_p within its bounds. ValueError naming the prior otherwise."""
    out = {}
    fixed = set(fix or {})
    for name, p in dict(priors or {}).items():
        if name not in PRIOR_NAMES:
            raise FitInputError(
                f"no prior can be set on {name!r}: priors apply to {', '.join(PRIOR_NAMES)}"
            )
        if name in fixed:
            raise FitInputError(
                f"{name} is fixed; a prior on it has no effect (drop the prior or the fix)"
            )
        try:
            prior = p if isinstance(p, Prior) else Prior(*(float(v) for v in p))
        except TypeError:
            raise FitInputError(
                f"prior {name}: expected (value, relative standard deviation), got {p!r}"
            ) from None
        except ValueError as e:
            raise FitInputError(f"prior {name}: {e}") from None
        bounds = check_k_p_bounds(k_p_bounds)
        if name == "k_p" and bounds and not bounds[0] <= prior.value <= bounds[1]:
            raise FitInputError(
                f"prior k_p = {prior.value:g} lies outside the k_p bounds "
                f"{bounds[0]:g}-{bounds[1]:g}; "
                "widen them (--bounds k_p=LOW:HIGH)"
            )
        out[name] = prior
    return out


def prior_arrays(priors: dict, dtype=np.float64) -> dict:
    """base["prior"]: {"mean": log median (n,), "weight": 1 / s (n,)} over PRIOR_NAMES, 0 where a
    parameter has no prior."""
    mean, weight = np.zeros(len(PRIOR_NAMES)), np.zeros(len(PRIOR_NAMES))
    for name, p in priors.items():
        i = PRIOR_NAMES.index(name)
        mean[i], weight[i] = math.log(p.value), 1.0 / p.log_sigma
    return {"mean": mean.astype(dtype), "weight": weight.astype(dtype)}


MAX_DEFORMATION = 0.1  # x_m / R: the paper's small-deformation premise


@dataclasses.dataclass(frozen=True)
class Constraints:
    """What keeps a fit's answer physically plausible, and what the report states of it.

    k_p_bounds: (low, high) of a fitted k_p [-], a bound through the parameterization ((0.5, 4) by
        default);
        None: unbounded.
    max_deformation: the largest max_compression / radius [-] of a valid row (the paper's
        small-deformation premise, 0.1 by default); a row beyond it is invalid in the loss, as a row
        outside the domain is. None: no limit.
    priors: name -> ``Prior`` (or (value, rel)): log-normal priors of the maximum a posteriori fit.
    hold: hold each parameter the data (and priors) do not determine at a stated value
        (``fitting._problem.hold``), instead of reporting whatever value the optimizer stopped at.
    """

    k_p_bounds: tuple | None = K_P_BOUNDS
    max_deformation: float | None = MAX_DEFORMATION
    priors: dict = dataclasses.field(default_factory=dict)
    hold: bool = True

    def __post_init__(self):
        object.__setattr__(self, "k_p_bounds", check_k_p_bounds(self.k_p_bounds))
        d = self.max_deformation
        if d is not None and not (isinstance(d, (int, float)) and 0 < d < math.inf):
            raise FitInputError(
                f"max_deformation = {d!r} must be a number in (0, inf), or None for no limit"
            )
        object.__setattr__(self, "priors", as_priors(self.priors, k_p_bounds=self.k_p_bounds))

    @property
    def deformation_limit(self) -> float:
        """max_deformation as a number (inf: no limit)."""
        return math.inf if self.max_deformation is None else float(self.max_deformation)

    def to_json(self) -> dict:
        return {
            "k_p_bounds": None if self.k_p_bounds is None else list(self.k_p_bounds),
            "max_deformation": self.max_deformation,
            "priors": {n: {"value": p.value, "rel": p.rel} for n, p in self.priors.items()},
            "hold": self.hold,
        }

    def text(self) -> str:
        """One line for the report."""
        bounds = (
            "k_p unbounded"
            if self.k_p_bounds is None
            else f"k_p in [{self.k_p_bounds[0]:g}, {self.k_p_bounds[1]:g}]"
        )
        limit = (
            "no deformation limit"
            if self.max_deformation is None
            else f"valid rows need max_compression / radius <= {self.max_deformation:g}"
        )
        priors = (
            "; priors: " + ", ".join(p.text(n) for n, p in self.priors.items())
            if self.priors
            else ""
        )
        return f"constraints: {bounds}; {limit}{priors}"
