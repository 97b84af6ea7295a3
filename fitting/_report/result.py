"""``FitResult``: what a fit found, how far to trust it, and its JSON form."""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import numpy as np

import viscoimpact_jax as vi
from viscoimpact_jax._result import StatusEnum
from viscoimpact_jax._scene import SCENE_FIELDS

from .._compile.quick import quick_compile_jit
from .._compile.stored import serialized
from .._compile.variants import for_one_run
from .._problem.loss import TANGENTIAL_OBSERVABLES
from .._problem.priors import Constraints
from .._problem.reach import RowIssue as RowIssue
from .._problem.transforms import PARAMETERS
from .._uncertainty.identifiability import (
    ROW_SPACE_TOL,
    Identifiability,
    WeakDirections,
    weak_directions,
)
from . import advice as _advice
from .goodness import GoodnessOfFit

MATERIAL_FIELDS = PARAMETERS + ("k_h",)
COMBINATION_MAX_REL = (
    0.5  # a combination with a larger relative standard error is not called determined
)


def _finite_or_none(v):
    return None if v is None or not math.isfinite(v) else float(v)


def _finite_values(values) -> list:
    """Combination values (``FitResult._combination_values``) with null for a non-finite value or
    error."""
    return [
        dict(d, value=_finite_or_none(d["value"]), std_error=_finite_or_none(d["std_error"]))
        for d in values
    ]


def _json_value(v):
    return v if isinstance(v, (bool, int, float, str, type(None))) else repr(v)


def describe(obj) -> dict:
    """A method or optimizer as JSON: its class name and, for a dataclass, its options (a value that
    JSON cannot hold, such as an optax transformation, as its repr)."""
    fields = dataclasses.fields(obj) if dataclasses.is_dataclass(obj) else ()
    return {
        "name": type(obj).__name__,
        "options": {f.name: _json_value(getattr(obj, f.name)) for f in fields},
    }


class FitStatus(StatusEnum):
    """How a fit ended (``FitResult.result``; ``FitResult.status`` is the same in words, with the
    numbers)."""

    GRADIENT_BELOW_TOL = 0, "converged: |grad| of the mean loss below tol"
    STEP_BELOW_XTOL = (
        1,
        "converged: the Gauss-Newton step below xtol (the rounding floor of the problem)",
    )
    DECREASE_BELOW_FTOL = (
        2,
        "converged: the Gauss-Newton model predicts a decrease below ftol (the model's noise "
        "floor)",
    )
    MAX_STEPS = 3, "not converged: max_steps reached"
    STALLED = (
        4,
        "not converged: the solver stopped before max_steps, as no step lowered the loss, without "
        "passing a test",
    )
    RAN_OFF = 5, "not converged: every candidate ran off along an undetermined direction"
    INVALID_ROWS = (
        6,
        "not a fit: rows are invalid (outside the domain, a solver status, too deep) at the end "
        "point",
    )
    NONFINITE_LOSS = 7, "not converged: the loss is not finite at any start"

    @property
    def converged(self) -> bool:
        return self in (
            FitStatus.GRADIENT_BELOW_TOL,
            FitStatus.STEP_BELOW_XTOL,
            FitStatus.DECREASE_BELOW_FTOL,
        )


@dataclasses.dataclass(frozen=True)
class FitResult:
    """Outcome of ``fit``. Parameters in Pa (moduli) and - (k_p, k_h).

    material: the fitted ``Material``; parameters / std_errors: name -> value (NaN std error: not
        determined;
    0: fixed or tied); correlation: over PARAMETERS (NaN rows/cols for fixed or undetermined ones);
    residuals: observable -> weighted residuals per row (NaN where not observed or invalid);
        predictions:
    observable -> model values per row; result: how it ended (``FitStatus``), status: the same in
    words;
    goodness: chi^2, trends and the verdict (``adequate``);
    invalid_rows: rows outside the domain at the optimum; unreachable_rows: rows whose observations
        the method
    cannot produce (dropped from the fit when ``fit(drop_unreachable=True)``); method, optimizer:
    what ran.
    """

    material: vi.Material
    parameters: dict
    std_errors: dict
    correlation: np.ndarray
    residuals: dict
    predictions: dict
    loss_history: np.ndarray
    loss: float
    converged: bool
    status: str
    identifiability: Identifiability
    fixed: tuple
    n_rows: int
    n_steps: int
    starts: dict  # multi-start: "loss" (n_starts,), "parameters" name -> (n_starts,), "converged"
    goodness: GoodnessOfFit
    result: FitStatus = FitStatus.GRADIENT_BELOW_TOL
    invalid_rows: tuple = ()
    unreachable_rows: tuple = ()
    dropped_unreachable: bool = False
    method: object = None
    optimizer: object = None
    observables: tuple = ()
    scenes: object = None  # the fitted rows' vi.Scene, for slip_check
    # at the optimum, over the fitted rows: "free" slots, "observables", weighted residuals "r"
    # (n_obs * rows,) and "JT", their Jacobian over the free slots (k, n_obs * rows); the bootstrap
    # starts its refits from them
    linearization: dict | None = dataclasses.field(default=None, repr=False, compare=False)
    # cov(log p) (5, 5) over PARAMETERS, the Gauss-Newton pseudo-inverse without the undetermined
    # directions
    log_covariance: np.ndarray | None = dataclasses.field(default=None, repr=False, compare=False)
    # the k_p bounds, deformation limit, priors and holding of the fit
    constraints: Constraints = Constraints()
    # name -> {"value", "source": where the value comes from, "spread_1sigma": the 1-sigma factor of
    # the direction it was held along, in log}: parameters the data and priors do not determine
    # (``fitting._problem.hold``)
    held: dict = dataclasses.field(default_factory=dict)
    # free parameter -> "data", "prior", "data and prior"
    sources: dict = dataclasses.field(default_factory=dict)
    # {"k_p": bound} where the fitted k_p sits at one
    at_bound: dict = dataclasses.field(default_factory=dict)

    def combination(self, exponents: dict) -> tuple[float, float]:
        """The combination prod_k p_k^e_k of the fitted parameters (exponents: parameter -> power;
        e.g. {"E_storage": 1, "k_p": 1} for E' k_p [Pa]) and its Gauss-Newton standard error [the
        same unit]: the delta method on ``log_covariance``. Finite for a combination the data
        determine (in the row space of J^T J, ``identifiability``), even where its factors are not:
        at a stiff material, where the contact stays small, the data determine E' k_p and tan_E but
        neither E' nor k_p (docs/fitting.md, "Calibration"). NaN for a combination with a component
        above ROW_SPACE_TOL along an undetermined direction (of its unit vector in log-parameter
        space); fixed parameters contribute no variance."""
        unknown = set(exponents) - set(self.parameters)
        if unknown:
            raise ValueError(
                f"unknown parameter(s) {sorted(unknown)}; use {', '.join(self.parameters)}"
            )
        value = math.prod(self.parameters[k] ** e for k, e in exponents.items())
        names = list(self.identifiability.names)
        a = np.array([float(exponents.get(n, 0.0)) for n in names])
        if not a.any():
            return value, 0.0
        if (
            self.identifiability.null_component(a / np.linalg.norm(a)) > ROW_SPACE_TOL
            or self.log_covariance is None
        ):
            return value, math.nan
        idx = [PARAMETERS.index(n) for n in names]
        return value, abs(value) * math.sqrt(
            max(float(a @ self.log_covariance[np.ix_(idx, idx)] @ a), 0.0)
        )

    def determined_values(self) -> list:
        """Each combination the data determine (``identifiability``) as {"combination": its text,
        "exponents", "value", "std_error"} (``combination``): only those whose relative standard
        error is at most COMBINATION_MAX_REL (50 %); a combination known to worse than that is not
        determined."""
        ident = self.identifiability
        values = self._combination_values(
            zip(ident.determined_combinations, ident.determined_forms)
        )
        return [d for d in values if d["std_error"] <= COMBINATION_MAX_REL * abs(d["value"])]

    def _combination_values(self, pairs) -> list:
        """{"combination", "exponents", "value", "std_error"} of each (text, exponents) in pairs."""
        return [
            dict(
                zip(
                    ("combination", "exponents", "value", "std_error"),
                    (text, form, *self.combination(form)),
                )
            )
            for text, form in pairs
        ]

    @functools.cached_property
    def weak_directions(self) -> WeakDirections:
        """The determined parameters the data pin down only loosely (standard error above
        WEAK_LOG_STD in log), the directions along which they trade, and the well-determined pairs
        among them (``_identifiability.weak_directions``; ``weak_values`` gives the pairs'
        values)."""
        names = [
            n for n in self.identifiability.names if self.determined.get(n) and n not in self.fixed
        ]
        if self.log_covariance is None or not names:
            return WeakDirections()
        idx = [PARAMETERS.index(n) for n in names]
        return weak_directions(self.log_covariance[np.ix_(idx, idx)], names)

    def weak_values(self) -> list:
        """Each well-determined pair of ``weak_directions`` as {"combination", "exponents", "value",
        "std_error"} (``combination``)."""
        return self._combination_values(self.weak_directions.combinations)

    @functools.cached_property
    def slip_check(self) -> dict | None:
        """The Coulomb check at the optimum over the fitted rows (None without a tangential
        observable): "sliding_rows", how many rows slid (always 0 for a no-slip method at friction =
        inf), and "friction_required", the largest Rebound.friction_required: the smallest mu for
        which no row's no-slip solution slides. Computed on first use (one more compiled forward
        run)."""
        if self.scenes is None or not any(o in TANGENTIAL_OBSERVABLES for o in self.observables):
            return None
        valid, status, required, sliding = jax.device_get(
            _slip_arrays(
                self.material,
                self.scenes,
                method=for_one_run(self.method, int(np.size(self.scenes.radius))),
            )
        )
        need = required[valid | (status == int(vi.Status.SLIDING))]
        return {
            "sliding_rows": int(np.sum(sliding)),
            "friction_required": float(np.max(need)) if need.size else None,
        }

    @property
    def determined(self) -> dict:
        return self.identifiability.determined

    @property
    def suggestions(self) -> tuple:
        """What might help (``goodness.suggestions``, checked against the data:
        ``fitting._report.advice``), and for an oblique no-slip fit whose solution needs an
        implausible friction, the stick-slip fit."""
        tips = list(self.goodness.suggestions)
        check = self.slip_check if self.goodness.adequate is False else None
        if check is not None:
            tip = _advice.friction_required_tip(self.context, check["friction_required"])
            if tip and not any("--fit-friction" in t for t in tips):
                tips.append(tip)
        return tuple(tips)

    @property
    def context(self) -> "_advice.Context":
        """What the fit had (observables, fixed and held parameters, method, friction), for the
        advice."""
        friction = (
            "fitted"
            if "friction" in self.parameters and "friction" not in self.fixed
            else "fixed"
            if "friction" in self.fixed
            else "no-slip"
        )
        return _advice.Context(
            tuple(self.observables),
            tuple(self.fixed),
            tuple(self.held),
            bool(self.method.approximate),
            bool(self.method.stick_slip),
            friction,
        )

    @property
    def adequate(self) -> bool | None:
        """True: the model describes the data; False: it does not (``goodness.problems`` say why);
        None: it cannot be judged (no sigmas, no significant trend)."""
        return self.goodness.adequate

    def to_json(self) -> dict:
        g = self.goodness
        return {
            "version": vi.__version__,
            "method": describe(self.method),
            "optimizer": describe(self.optimizer),
            "observables": list(self.observables),
            "parameters": {
                k: float(getattr(self.material, k)) for k in MATERIAL_FIELDS if k != "friction"
            }
            | {
                "friction": None
                if self.material.friction is None
                else _finite_or_none(float(self.material.friction))
            },
            "slip_check": self.slip_check,
            "data_ranges": data_ranges(self.scenes),
            "std_errors": {k: _finite_or_none(v) for k, v in self.std_errors.items()},
            "determined": {k: bool(v) for k, v in self.determined.items()},
            "fixed": list(self.fixed),
            "converged": bool(self.converged),
            "result": self.result.name,
            "status": self.status,
            "adequate": g.adequate,
            "chi2": g.chi2,
            "dof": g.dof,
            "chi2_per_dof": g.chi2_per_dof,
            "p_value": g.p_value,
            "goodness": dict(g.to_json(), suggestions=list(self.suggestions)),
            "invalid_rows": [r.to_json() for r in self.invalid_rows],
            "unreachable_rows": [r.to_json() for r in self.unreachable_rows],
            "dropped_unreachable": self.dropped_unreachable,
            "loss": float(self.loss),
            "n_rows": int(self.n_rows),
            "n_steps": int(self.n_steps),
            "held": {
                n: {
                    "value": float(h["value"]),
                    "source": h["source"],
                    "slot": h["slot"],
                    "z": h["z"],
                    "factor_1sigma": _finite_or_none(math.exp(min(h["spread_1sigma"], 700.0))),
                    # the parameters determined only given this held value
                    "given": list(h.get("given", ())),
                }
                for n, h in self.held.items()
            },
            "sources": dict(self.sources),
            "at_bound": dict(self.at_bound),
            "constraints": self.constraints.to_json(),
            "suggestions": list(self.suggestions),
            "condition_number": _finite_or_none(self.identifiability.condition_number),
            "determined_combinations": self.identifiability.determined_combinations,
            "determined_combination_values": _finite_values(self.determined_values()),
            "undetermined_combinations": self.identifiability.undetermined_combinations,
            "weakly_determined": list(self.weak_directions.parameters),
            "weak_directions": [
                {"direction": t, "factor_1sigma": _finite_or_none(f)}
                for t, f in self.weak_directions.directions
            ],
            "well_determined_combination_values": _finite_values(self.weak_values()),
            "warnings": self.identifiability.warnings,
        }


def data_ranges(scenes) -> dict | None:
    """The fitted rows' sizes and incoming speeds (the centre's |v| [m/s] and its angle from the
    normal [deg]): what ``viscoimpact export`` chooses engine values for by default."""
    if scenes is None:
        return None
    R, m, v_n, v_t = (np.asarray(getattr(scenes, k), float) for k in SCENE_FIELDS[:4])
    speed, angle = np.hypot(v_n, v_t), np.degrees(np.arctan2(np.abs(v_t), v_n))
    return {
        "radius_m": [float(R.min()), float(np.median(R)), float(R.max())],
        "mass_kg": [float(m.min()), float(np.median(m)), float(m.max())],
        "speed_mps": [float(speed.min()), float(np.median(speed)), float(speed.max())],
        "angle_from_normal_deg": [float(angle.min()), float(np.median(angle)), float(angle.max())],
    }


@quick_compile_jit(static_argnames=("method",))
def _slip_arrays(material, scenes, method):
    """The Coulomb check's per-row arrays of ``vi.simulate``: valid, status, friction_required,
    sliding."""
    r = vi.simulate(material, scenes, method, throw=False)
    return r.valid, r.status, r.friction_required, r.sliding


_slip_arrays = serialized(_slip_arrays, ("method",))
