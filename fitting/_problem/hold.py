"""Held parameters: what the data (and the priors) do not determine is held at a stated value, not
reported.

After the fit, the information about the free slots z is I = J^T W J from the data plus the priors'
rows. Its direction of least information v, at 1 sigma, moves the log-parameters by H v /
sqrt(lambda) (H = d log p / dz); where that moves some parameter by more than DETERMINED_LOG_STD (a
relative error of 50 %), the direction is not determined: one parameter along it is held, and the
fit goes on from its optimum with the others (``fitting._fit.run._hold_undetermined``), until every
direction is determined. A slot at a bound (k_p at one of its bounds) is left out: its value is the
bound's.

Which parameter: of those that move by at least MIN_COMPONENT of the largest along v, the first in
HOLD_ORDER: k_p (whose plausible default sqrt(2) is the paper's), then the storage moduli, then the
    loss moduli (held
through their tangent, tan_E or tan_G), then the friction. The value: the user's prior (its median),
else k_p = sqrt(2) (within its bounds), else the parameter's value at the fit's start (for the
moduli, a start from the data: tan_E from the restitution, E' k_p from the contact times, G' =
E'/3).

A hold is exact and costs no compilation: the slot that stands for the parameter keeps its value
through base["hold"] (``Parameterization.parameters``), so its Jacobian column is zero and no solver
moves it.
"""

from __future__ import annotations

import math

import numpy as np

from .transforms import PARAMETERS

DETERMINED_LOG_STD = (
    0.5  # a direction moving a log-parameter by more at 1 sigma is not determined (50 %)
)
MIN_COMPONENT = (
    0.3  # a parameter takes part in a direction with at least this share of its largest component
)
HOLD_ORDER = ("k_p", "E_storage", "G_storage", "E_loss", "G_loss", "friction")
MAX_HOLDS = 5
K_P_DEFAULT = math.sqrt(2.0)
# the slot that holds each parameter; a loss modulus is held through its tangent
HOLD_SLOT = {
    "k_p": ("logit_k_p", "log_k_p"),
    "E_storage": ("log_E",),
    "G_storage": ("log_G",),
    "E_loss": ("logit_tan_E",),
    "G_loss": ("logit_tan_G",),
    "friction": ("log_friction",),
}


def information(at, weights, prior_weight) -> np.ndarray:
    """I = J^T W J + J_p^T J_p over the free slots (k, k): the data's Jacobian with the cells'
    inverse noise variances ``weights``, and the rows of the user's priors (``prior_weight`` > 0
    over PARAMETERS)."""
    J = np.asarray(at["JT"], float).T
    J_p = np.asarray(at["JT_prior"], float).T * (np.asarray(prior_weight) > 0)[:, None]
    return J.T @ (weights[:, None] * J) + J_p.T @ J_p


def loose_direction(I, H, left_out):
    """The slots' direction of least information v (k,), the change of every log-parameter along it,
    H v (over PARAMETERS), and the largest change of a log-parameter at 1 sigma along it; (None,
    None, that change) where it is within DETERMINED_LOG_STD. ``left_out``: the slots not analysed
    (held, or at a bound), by index. A direction without information moves the parameters by inf."""
    keep = [i for i in range(I.shape[0]) if i not in left_out]
    if not keep:
        return None, None, 0.0
    lam, vec = np.linalg.eigh(I[np.ix_(keep, keep)])
    v = np.zeros(I.shape[0])
    v[keep] = vec[:, 0]
    move = np.asarray(H, float) @ v
    scale = float(np.max(np.abs(move)))
    if not scale > 0:
        return None, None, 0.0
    singular = not lam[0] > 1e-12 * max(float(lam[-1]), 1e-300)
    spread = math.inf if singular else scale / math.sqrt(float(lam[0]))
    return (None, None, spread) if spread <= DETERMINED_LOG_STD else (v, move, spread)


def conditional_on(move, name, spread) -> tuple:
    """The parameters other than ``name`` that its loose direction (``loose_direction``'s move and
    spread) moves by more than DETERMINED_LOG_STD at 1 sigma: with ``name`` held they look
    determined, but only given its value."""
    move = np.abs(np.asarray(move, float))
    scale = float(np.max(move))
    return tuple(
        p
        for p, m in zip(PARAMETERS, move)
        if p != name and m > 0 and (math.isinf(spread) or spread * m / scale > DETERMINED_LOG_STD)
    )


def along(values, move, name, value) -> dict:
    """The parameters ``values`` (name -> value) moved along the loose direction, whose change of
    the log-parameters is ``move`` (over PARAMETERS), until parameter ``name`` reaches ``value``:
    the data barely feel that move, so the fit goes on from a point as good as its optimum. A
    parameter that is 0 or inf stays."""
    step = (math.log(value) - math.log(values[name])) / move[PARAMETERS.index(name)]
    out = dict(values)
    for i, n in enumerate(PARAMETERS):
        v = values[n]
        if 0 < v < math.inf:
            out[n] = v * math.exp(step * move[i])
    out[name] = value
    return out


def held_tangent(params, name, start) -> dict:
    """``params`` with a held loss modulus at its tangent's start value (tan_E or tan_G of
    ``start``) times the storage modulus of ``params``: a loss modulus is held through its tangent
    (module docstring)."""
    if name not in ("E_loss", "G_loss"):
        return params
    storage = name.replace("loss", "storage")
    return dict(params, **{name: start[name] / start[storage] * params[storage]})


def parameter_to_hold(move, free, held) -> tuple[str, str] | tuple[None, None]:
    """(parameter, slot) to hold along a direction that moves the log-parameters by ``move`` (over
    PARAMETERS), among the free slots not held (module docstring); (None, None) where none is
    left."""
    size = np.abs(move)
    part = {n for n, s in zip(PARAMETERS, size) if s >= MIN_COMPONENT * size.max()}
    for name in HOLD_ORDER:
        slot = next((s for s in HOLD_SLOT[name] if s in free and s not in held), None)
        if name in part and slot is not None:
            return name, slot
    return None, None


def hold_value(name, priors, start, k_p_bounds) -> tuple[float, str]:
    """The value a held parameter keeps, and where it comes from in words."""
    if name in priors:
        return priors[name].value, "its prior"
    if name == "k_p":
        lo, hi = k_p_bounds or (0.0, math.inf)
        if lo <= K_P_DEFAULT <= hi:
            return K_P_DEFAULT, "the default k_p = sqrt(2)"
        return math.sqrt(lo * hi), "the middle of its bounds"
    tangent = {"E_loss": "tan_E = E''/E' ", "G_loss": "tan_G = G''/G' "}.get(name, "")
    return float(start[name]), f"{tangent}at the fit's start"
