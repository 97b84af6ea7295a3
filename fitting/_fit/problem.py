"""The fit's problem: packed data, parameterization, start (``_Problem``), and the structural checks
on it."""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import numpy as np

import viscoimpact_jax as vi
from viscoimpact_jax._factored import scene_factors
from viscoimpact_jax._scene import SCENE_FIELDS

from .._compile.optimum import _slot_dependence
from .._problem.data import Impacts
from .._problem.errors import FitInputError
from .._problem.loss import pack_data
from .._problem.priors import Constraints, as_priors, prior_arrays
from .._problem.transforms import PARAMETERS, SLOTS, Parameterization
from .._uncertainty import covariance as _covariance

DEPENDENCE_ROWS = 16  # rows of the first structural-dependence check (_dependent_slots)


START_DEFORMATION = (
    0.5  # without contact times, the start keeps every row within half the deformation limit
)


def default_initial(impacts: Impacts, fix: dict, tie_poisson, max_deformation=math.inf) -> dict:
    """A data-driven start: tan_E from the mean restitution (Eq. 39'), k_p E' from the contact times
    (contact_time scales as (k_p E')^(-2/5) at fixed tan_E), G' = E'/3, tan_G = 0.2, k_p = sqrt(2).
    Without contact times E' = 1e7 Pa, or the softest E' that keeps every row's elastic (Hertz)
    compression within START_DEFORMATION of ``max_deformation`` (x_m / R)."""
    obs = impacts.observed
    k_p = fix.get("k_p", math.sqrt(2.0))
    tan_E = fix.get("tan_E", 0.1)
    if "restitution" in obs and np.any(~np.isnan(obs["restitution"])) and "tan_E" not in fix:
        kx = float(np.nanmean(obs["restitution"]))
        tan_E = min(max(math.pi / 3 * (1 - kx) / (1 + kx), 0.003), 0.3)  # Eq. (39')
    E1 = fix.get("E_storage", 1e7)
    if "contact_time" in obs and np.any(~np.isnan(obs["contact_time"])) and "E_storage" not in fix:
        K0 = 1e7 * k_p
        # the closed form's contact times at k_p E' = K0 (Eqs. 41, 78), on the host: no compiled
        # program
        f = scene_factors(
            impacts.radius, impacts.mass, impacts.v_normal, impacts.v_contact, impacts.spin, xp=np
        )
        tau0 = f.time_scale * vi.ClosedForm().normal_curves(tan_E)[1] * K0**-0.4
        ratio = np.nanmedian(tau0 / obs["contact_time"])
        E1 = K0 * ratio**2.5 / k_p
    elif "E_storage" not in fix and math.isfinite(max_deformation):
        f = scene_factors(impacts.radius, impacts.mass, impacts.v_normal, xp=np)
        # x_H / R = s_1 / R (k_p E')^(-2/5) (Eq. 41 with k_x = 1)
        E1 = max(
            E1, (float(np.max(f.s1_over_R)) / (START_DEFORMATION * max_deformation)) ** 2.5 / k_p
        )
    params = {"E_storage": E1, "E_loss": tan_E * E1, "k_p": k_p}
    G1 = E1 / 3.0 if tie_poisson is None else E1 / (2 * (1 + tie_poisson))
    G1 = fix.get("G_storage", G1)
    params.update(G_storage=G1, G_loss=fix.get("tan_G", 0.2) * G1)
    if "E_loss" in fix:
        params["E_loss"] = fix["E_loss"]
        params["E_storage"] = max(params["E_storage"], fix["E_loss"] / 0.25)
    if "G_loss" in fix:
        params["G_loss"] = fix["G_loss"]
        params["G_storage"] = max(params["G_storage"], fix["G_loss"] / 0.5)
    return params


@dataclasses.dataclass(frozen=True)
class _Problem:
    """The packed data and the parameterization of one fit: observables, device data, the slots'
    base values, the slots the data depend on (``param``; every free slot where
    ``dependence_checked`` is False), the start z0 and the parameters no column depends on."""

    impacts: Impacts
    observables: tuple
    data: dict
    base: dict
    param: Parameterization
    z0: np.ndarray
    structural_zero: tuple
    dependence_checked: bool = True
    # name -> Prior (``fitting._problem.priors``)
    priors: dict = dataclasses.field(default_factory=dict)
    constraints: Constraints = Constraints()

    def holding(self, slots: dict) -> "_Problem":
        """This problem with the free slots of ``slots`` (slot -> value) held
        (``fitting._problem.hold``): new values in base, the same programs."""
        return dataclasses.replace(
            self, base=dict(self.base, hold=_hold_arrays(slots, self.z0.dtype))
        )

    @classmethod
    def build(
        cls,
        impacts,
        fix,
        tie_poisson,
        init,
        fit_friction=False,
        check_dependence=True,
        constraints=None,
    ) -> "_Problem":
        """check_dependence False: every free slot is kept, and ``dependence_checked`` is False (the
        caller checks, ``_every_slot_moves``). constraints: the bounds, deformation limit and priors
        (``Constraints``; the defaults where None)."""
        fix = dict(fix or {})
        c = Constraints() if constraints is None else constraints
        param = Parameterization.build(fix, tie_poisson, fit_friction, c.k_p_bounds)
        priors = as_priors(c.priors, fix, c.k_p_bounds)
        observables = tuple(
            o for o in impacts.observables if np.any(~np.isnan(impacts.observed[o]))
        )
        if not observables:
            raise FitInputError("no observed values to fit")
        data = pack_data(impacts, observables)
        if isinstance(init, vi.Material):
            init = {n: float(getattr(init, n)) for n in PARAMETERS}
        unknown = set(init or {}) - set(PARAMETERS)
        if unknown:
            raise FitInputError(f"unknown init keys {sorted(unknown)}; use {', '.join(PARAMETERS)}")
        start = (
            {}
            if set(init or {}) >= set(PARAMETERS[:5])
            else default_initial(
                impacts,
                {**{n: p.value for n, p in priors.items()}, **param.fixed_dict},
                tie_poisson,
                c.deformation_limit,
            )
        )
        start.update({k: float(v) for k, v in (init or {}).items()})
        slots = param.all_slots_from_parameters(start)
        # fixed values as data: another value runs the same compiled programs
        param, fixed = param.split()
        dtype = data["obs"].dtype
        base = jax.device_put(
            {
                **{s: np.asarray(v) for s, v in slots.items()},
                "fixed": {n: np.asarray(v) for n, v in fixed.items()},
                "prior": prior_arrays(priors, dtype=dtype),
                "max_deformation": np.asarray(c.deformation_limit, dtype),
            }
        )
        used = (
            _dependent_slots(
                np.asarray([slots[s] for s in param.free], data["obs"].dtype),
                base,
                data,
                observables,
                param,
            )
            if check_dependence
            else list(param.free)
        )
        if not used:
            raise FitInputError("no free parameter affects the observed columns")
        structural_zero = tuple(_covariance.SLOT_PARAMETER[s] for s in param.free if s not in used)
        param_used = param.with_free(used)
        z0 = np.asarray([slots[s] for s in param_used.free], data["obs"].dtype)
        base = dict(base, hold=_hold_arrays({}, z0.dtype))
        return cls(
            impacts,
            observables,
            data,
            base,
            param_used,
            z0,
            structural_zero,
            check_dependence,
            priors,
            c,
        )


def _hold_arrays(slots, dtype) -> dict:
    """base["hold"]: for every slot of SLOTS, whether it is held (``slots``: slot -> value) and at
    what value."""
    return jax.device_put(
        {
            s: {"held": np.asarray(s in slots), "z": np.asarray(slots.get(s, 0.0), dtype)}
            for s in SLOTS
        }
    )


def _dependent_slots(z, base, data, observables, param) -> list:
    """The free slots whose Jacobian column is not exactly zero at z (structural dependence; the
    closed form has the same structure as the other methods and compiles in a fraction of their
    time)."""
    # without the deformation limit: its wall moves no residual but through k_p E'
    unlimited = dict(base, max_deformation=np.asarray(math.inf, z.dtype))
    check = functools.partial(
        _slot_dependence,
        z,
        unlimited,
        data,
        observables=observables,
        method=vi.ClosedForm(),
        param=param,
    )
    # the first rows settle it when
    dependence, _ = (np.asarray(a) for a in check(rows=DEPENDENCE_ROWS))
    if not dependence.all():  # every slot matters
        dependence, any_valid = (np.asarray(a) for a in check())
        # every row invalid at the start: the fit says so at its end
        if not dependence.any() and not any_valid:
            return list(param.free)
    # the closed form has no Coulomb limit: a fitted friction is kept (fit() admits it with
    # Numerical only)
    return [s for s, d in zip(param.free, dependence) if d or s == "log_friction"]


def _every_slot_moves(evaluation) -> bool:
    """Whether every free slot moves some weighted residual at some start: a nonzero diagonal of J^T
    J in ``evaluate_starts``' output (structural dependence, as ``_dependent_slots``)."""
    H = evaluation[0][0]
    return bool(np.all(np.any(np.diagonal(H, axis1=-2, axis2=-1) != 0, axis=0)))


def _fitted_scenes(problem) -> vi.Scene:
    """The fitted rows' scenes, as ``FitResult.scenes`` holds them for its Coulomb check."""
    return vi.Scene(*(np.asarray(getattr(problem.impacts, f)) for f in SCENE_FIELDS))


def _without_friction(d: dict) -> dict:
    return {k: v for k, v in d.items() if k != "friction"}
