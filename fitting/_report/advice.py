"""Advice that fits the data supplied: what might help, checked against what the file and the fit
already have.

Every suggestion looks at the observables present, the parameters fixed or held, the method and the
friction (``Context``): a fit whose contact times are present is never asked for them, a fixed
    parameter is never
suggested to be fixed, a rate-dependent material is suggested only where a material speed trend
exists, and an oblique no-slip fit whose contact would need an implausible friction is pointed to
the stick-slip method.
"""

from __future__ import annotations

import dataclasses

from .._problem.loss import TANGENTIAL_OBSERVABLES as TANGENTIAL

# a Coulomb coefficient above this is no plausible friction: a no-slip fit that needs more slides in
# reality
FRICTION_PLAUSIBLE = 1.0

# what each observation column adds, for a fit that lacks it
ADDS = {
    "contact_time": "contact_time_s fixes the stiffness k_p E' (contact_time ~ (k_p E')^(-2/5))",
    "restitution": "restitution fixes tan_E = E''/E'",
    "v_tangential_exit": "v_tangential_exit_mps and spin_exit_radps fix the shear moduli G', G''",
}
FLAGS = {
    "E_storage": "E_storage",
    "E_loss": "E_loss",
    "G_storage": "G_storage",
    "G_loss": "G_loss",
    "k_p": "k_p",
    "friction": "friction",
}


@dataclasses.dataclass(frozen=True)
class Context:
    """What a fit had: observables (Rebound field names), the parameters fixed and held, whether the
    method is the closed-form approximation, whether it integrates stick-slip, the friction
    ("no-slip", "fixed" or "fitted") and whether the material is rate-dependent."""

    observables: tuple = ()
    fixed: tuple = ()
    held: tuple = ()
    approximate: bool = False
    stick_slip: bool = False
    friction: str = "no-slip"
    rate_dependent: bool = False
    shear_free: bool = True  # a shear parameter is fitted (not tied by Poisson's ratio, not fixed)

    @property
    def oblique(self) -> bool:
        return any(o in TANGENTIAL for o in self.observables)


def missing_observations(observables, shear_free=True) -> list:
    """What each observation absent from ``observables`` would add (``ADDS``), in words; the
    tangential ones only where a shear parameter is fitted."""
    present = set(observables)
    tangential = bool(present.intersection(TANGENTIAL))
    return [
        text
        for o, text in ADDS.items()
        if o not in present and not (o == "v_tangential_exit" and (tangential or not shear_free))
    ]


def add_or_fix(ctx: Context, candidates) -> str:
    """'give a prior on / fix one of X, or add Y' for the parameters ``candidates``, leaving out
    fixed and held ones and observations the file already has; empty when nothing is left to say."""
    free = [c for c in candidates if c not in ctx.fixed]
    parts = []
    if free:
        names = ", ".join(free)
        parts.append(
            f"give a prior (--prior NAME=VALUE:REL) or fix (--fix NAME=VALUE) one of {names}"
        )
    missing = missing_observations(ctx.observables, ctx.shear_free)
    parts.append(
        "add observations: " + "; ".join(missing)
        if missing
        else "add impacts over a wider range of speeds, angles and radii"
    )
    return ", or ".join(parts)


def suggestions(ctx: Context, failing_trends, failing_observables, invalid_rows) -> tuple:
    """What might help a fit that does not describe the data (``fitting._report.goodness.assess``):
    each tip only where the data and the fit make it true."""
    tips = []
    if ctx.approximate:
        tips.append(
            "the closed form is an approximation of the model's equations: --method similarity may "
            "fit "
            "better"
        )
    # a normal observable's trend with the speed: the tangential ones follow the incidence angle,
    # with which v_normal varies at one speed
    if not ctx.rate_dependent and any(
        t.covariate == "v_normal" and t.observable not in TANGENTIAL for t in failing_trends
    ):
        tips.append(
            "real moduli depend on the loading rate, which rises with v_normal (omega_x ~ "
            "v_normal^(1/5), "
            "Eq. 78); constant moduli cannot follow that, and a rate-dependent material may "
            "(--material-model compare)"
        )
    tangential = any(t.observable in TANGENTIAL for t in failing_trends) or any(
        o in TANGENTIAL for o in failing_observables
    )
    if tangential and ctx.oblique:
        tips.append(friction_tip(ctx))
    statuses = {r.status for r in invalid_rows}
    if "LARGE_DEFORMATION" in statuses or "DEFORMATION_TOO_LARGE" in statuses:
        tips.append(
            "rows are beyond the small-deformation limit at the optimum: "
            + add_or_fix(ctx, ("E_storage",))
            + "; or raise --max-deformation where larger deformations "
            "are meant"
        )
    if "INACCURATE" in statuses:
        tips.append(
            "Similarity's fixed steps are not accurate enough there: --method numerical integrates "
            "adaptively"
        )
    return tuple(t for t in tips if t)


def friction_tip(ctx: Context) -> str:
    """Where the tangential observations need sliding: what to run."""
    if ctx.friction == "fitted":
        return ""
    if ctx.friction == "fixed":
        return (
            "the tangential observations may need another friction: fit it (--fit-friction) "
            "instead of fixing it"
        )
    return (
        "the no-slip model assumes the contact sticks: --method numerical --fit-friction fits a "
        "Coulomb "
        "friction coefficient with the stick-slip law"
    )


def friction_required_tip(ctx: Context, friction_required) -> str:
    """For a no-slip fit of oblique impacts: the friction its solution needs, and what to run where
    that is no plausible friction (above FRICTION_PLAUSIBLE); empty otherwise."""
    if ctx.friction != "no-slip" or not ctx.oblique or friction_required is None:
        return ""
    if not friction_required > FRICTION_PLAUSIBLE:
        return ""
    return (
        f"the no-slip solution needs friction >= {friction_required:.3g}, more than the about "
        f"{FRICTION_PLAUSIBLE:g} that most contacts have: where this contact slides, --method "
        "numerical "
        "--fit-friction fits a Coulomb friction coefficient with the stick-slip law"
    )
