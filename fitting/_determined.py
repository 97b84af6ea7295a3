"""What the data and the priors determine at the optimum: the Gauss-Newton covariance of the log-parameters,
the identifiability report, and per parameter where its value comes from.

The information about the free log-parameters theta (one per free slot, ``_covariance.slot_parameters``) is
I = J_d^T W J_d + J_p^T J_p: the data's weighted Jacobian and the user's priors' rows (``fitting._priors``).
Held parameters (``fitting._hold``) are conditioned out: their rows and columns are dropped before the inverse,
so the other parameters' error bars are those at the held values. cov(log p) over every parameter follows
through H = d log p / d z.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from . import _covariance
from ._identifiability import NULL_RTOL, Identifiability, identifiability
from ._transforms import PARAMETERS

DATA_SHARE = 0.9  # a parameter with a prior counts as determined by the data where they remove 90 % of its
# prior variance, by the prior where they remove less than 10 %


@dataclasses.dataclass(frozen=True)
class Determined:
    """identifiability: the report over the free parameters not held (their priors counted as information);
    log_covariance: cov(log p) (6, 6) over PARAMETERS; sources: free parameter -> "data", "prior" or
    "data and prior"."""

    identifiability: Identifiability
    log_covariance: np.ndarray
    sources: dict


def determined(at, free, weights, prior_weight, left_out, not_fitted, structural_zero) -> Determined:
    """``Determined`` at the optimum from the report arrays ``at`` (``_programs._at_optimum``), the free slots,
    the cells' inverse noise variances ``weights``, the user's priors' weights (over PARAMETERS, 0 where none),
    the slots left out (held, or at a bound: by index), the parameters not fitted (fixed, held, at a bound) and
    those no column depends on."""
    H = np.asarray(at["dlogp_dz"], float)
    keep = [i for i in range(len(free)) if i not in left_out]
    H_k = H[:, keep]
    idx = _covariance.slot_parameters(H_k, [free[i] for i in keep])
    names = [PARAMETERS[i] for i in idx]
    to_theta = np.linalg.pinv(H_k[idx]) if keep else np.zeros((0, 0))  # dz / dtheta
    with_prior = np.asarray(prior_weight, float) > 0
    J_d = np.sqrt(weights)[:, None] * (np.asarray(at["JT"], float).T[:, keep] @ to_theta)
    J_p = (np.asarray(at["JT_prior"], float).T[:, keep] * with_prior[:, None]) @ to_theta
    A = np.vstack([J_d, J_p])
    ident = identifiability(A, names, structural_zero, tuple(not_fitted))
    cov_theta = np.linalg.pinv(A.T @ A, rcond=NULL_RTOL, hermitian=True) if keep else np.zeros((0, 0))
    cov_logp = H_k @ to_theta @ cov_theta @ to_theta.T @ H_k.T
    return Determined(ident, cov_logp, _sources(names, J_d, cov_theta, prior_weight))


def _sources(names, J_d, cov_theta, prior_weight) -> dict:
    """Fitted parameter -> "data", "prior" or "data and prior": by the share of its prior variance that the data
    remove (``DATA_SHARE``); "data" where it has no prior."""
    out = {}
    for i, n in enumerate(names):
        w = float(prior_weight[PARAMETERS.index(n)])
        if w <= 0:
            out[n] = "data"
            continue
        share = 1.0 - cov_theta[i, i] * w**2  # 1 - posterior variance / prior variance (1 / w^2)
        out[n] = "data" if share >= DATA_SHARE else "prior" if share <= 1.0 - DATA_SHARE else "data and prior"
    return out
