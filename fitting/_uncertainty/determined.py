"""What the data and the priors determine at the optimum: the Gauss-Newton covariance of the
log-parameters, the identifiability report, and per parameter where its value comes from.

The information about the free log-parameters theta (one per free slot,
``_covariance.slot_parameters``) is I = J_d^T W J_d + J_p^T J_p: the data's weighted Jacobian and
the user's priors' rows (``fitting._problem.priors``). Held parameters (``fitting._problem.hold``)
are conditioned out: their rows and columns are dropped before the inverse, so the other parameters'
error bars are those at the held values. cov(log p) over every parameter follows through H = d log p
/ d z.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .._problem.transforms import PARAMETERS
from . import covariance as _covariance
from .identifiability import NULL_RTOL, Identifiability, identifiability

DATA_SHARE = (
    0.9  # a parameter with a prior counts as determined by the data where they remove 90 % of its
)
# prior variance, by the prior where they remove less than 10 %
DETERMINED_LOG_STD = (
    0.5  # as fitting._problem.hold's: the data alone determine a parameter to 50 % in log
)


@dataclasses.dataclass(frozen=True)
class Determined:
    """identifiability: the report over the free parameters not held (their priors counted as
    information);
    log_covariance: cov(log p) (6, 6) over PARAMETERS; sources: free parameter -> "data", "prior" or
    "data and prior"."""

    identifiability: Identifiability
    log_covariance: np.ndarray
    sources: dict


def determined(
    at, free, weights, prior_weight, left_out, not_fitted, structural_zero
) -> Determined:
    """``Determined`` at the optimum from the report arrays ``at``
    (``fitting._compile.optimum._at_optimum``), the free slots, the cells' inverse noise variances
    ``weights``, the user's priors' weights (over PARAMETERS, 0 where none), the slots left out
    (held, or at a bound: by index), the parameters not fitted (fixed, held, at a bound) and those
    no column depends on."""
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
    cov_theta = (
        np.linalg.pinv(A.T @ A, rcond=NULL_RTOL, hermitian=True) if keep else np.zeros((0, 0))
    )
    cov_logp = H_k @ to_theta @ cov_theta @ to_theta.T @ H_k.T
    return Determined(ident, cov_logp, _sources(names, J_d, cov_theta, prior_weight))


def _sources(names, J_d, cov_theta, prior_weight) -> dict:
    """Fitted parameter -> "data", "prior" or "data and prior". "data": the data alone determine it
    (not along a direction without their information, and to DETERMINED_LOG_STD in log), and they
    remove at least DATA_SHARE of its own prior's variance. "prior": its own prior, of which the
    data remove less than 1 - DATA_SHARE, or which the data do not determine alone. "data and prior"
    otherwise (for one without a prior of its own: determined only through another's)."""
    w = np.array([float(prior_weight[PARAMETERS.index(n)]) for n in names])
    data_cov = (
        np.linalg.pinv(J_d.T @ J_d, rcond=NULL_RTOL, hermitian=True) if names else np.zeros((0, 0))
    )
    lam, vec = np.linalg.eigh(J_d.T @ J_d) if names else (np.zeros(0), np.zeros((0, 0)))
    null = vec[:, lam <= NULL_RTOL * max(float(lam.max()) if lam.size else 0.0, 1e-300)]
    out = {}
    for i, n in enumerate(names):
        by_data = (
            not (null.shape[1] and np.any(np.abs(null[i]) > 1e-4))
            and data_cov[i, i] <= DETERMINED_LOG_STD**2
        )
        # 1 - posterior / prior variance
        share = 1.0 - cov_theta[i, i] * w[i] ** 2 if w[i] > 0 else 1.0
        if by_data and share >= DATA_SHARE:
            out[n] = "data"
        elif w[i] > 0 and (share <= 1.0 - DATA_SHARE or not by_data):
            out[n] = "prior"
        else:
            out[n] = "data and prior"
    return out
