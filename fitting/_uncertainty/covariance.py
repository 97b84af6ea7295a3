"""Gauss-Newton covariance at the optimum, in log-parameter space, with one noise variance per
observable."""

from __future__ import annotations

import math

import numpy as np

from .._problem.data import OBSERVATIONS, SIGMA_SUFFIX
from .._problem.transforms import PARAMETERS
from .identifiability import NULL_RTOL

# the parameter a slot moves when nothing else decides it (a saturated logit moves nothing to first
# order)
SLOT_PARAMETER = {
    "log_E": "E_storage",
    "logit_tan_E": "E_loss",
    "log_G": "G_storage",
    "logit_tan_G": "G_loss",
    "log_k_p": "k_p",
    "logit_k_p": "k_p",
    "log_friction": "friction",
}


def observable_dof(counts, n_params) -> np.ndarray:
    """Degrees of freedom of each observable: its n_j observed values less its share n_j / n of the
    k fitted parameters (at least 1). counts: (n_obs,) observed values per observable."""
    n_j = np.asarray(counts, dtype=np.float64)
    return np.maximum(n_j - n_params * n_j / max(n_j.sum(), 1.0), 1.0)


def observable_variances(r, cells, sigma_given, n_params) -> np.ndarray:
    """The noise variance of each observable's weighted residuals: 1 where the CSV gives sigmas;
    else the observable's own residual variance sum(r^2) / (n_j - k n_j / n), with the k fitted
    parameters shared out by the observable's share n_j / n of the observed values. r, cells:
    (n_obs, n_rows) residuals and the observed, valid cells; sigma_given: (n_obs,) bool."""
    dof = observable_dof(cells.sum(axis=1), n_params)
    own = np.where(cells, r, 0.0) ** 2
    # noise-free data: error bars of zero size, not a division by zero
    floor = np.finfo(np.float64).eps ** 2
    return np.where(sigma_given, 1.0, np.maximum(own.sum(axis=1) / dof, floor))


def unknown_noise(observables, sigma_given, n_cells, n_fitted) -> str | None:
    """Why no noise variance, and so no std error, can be estimated (a clause), or None where it
    can: some observable has no sigma column, and the n_cells observed values leave no degree of
    freedom over the n_fitted parameters (n_cells <= n_fitted: ``observable_dof`` before its clamp
    to 1)."""
    if all(sigma_given) or n_cells > n_fitted:
        return None
    column = {field: col for col, field in OBSERVATIONS.items()}
    missing = ", ".join(column[o] + SIGMA_SUFFIX for o, s in zip(observables, sigma_given) if not s)
    return (
        f"with {_count(n_cells, 'observed value')} for {_count(n_fitted, 'fitted parameter')}, no "
        f"degree of freedom is left to estimate the noise, and the data have no sigma column "
        f"({missing}). Give the sigma columns, or more rows"
    )


def _count(n, noun) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")


def slot_parameters(H, free) -> list:
    """For each free slot (columns of H = d log(parameter) / d z, (5, k)), the index of the
    parameter it stands
    for: the first parameter it moves that no earlier slot took, else its natural one
        (``SLOT_PARAMETER``),
    else the first one not taken. Never raises."""
    taken = []
    for k, slot in enumerate(free):
        moved = [i for i in range(len(PARAMETERS)) if H[i, k] != 0 and i not in taken]
        natural = PARAMETERS.index(SLOT_PARAMETER[slot])
        rest = [i for i in range(len(PARAMETERS)) if i not in taken]
        taken.append(moved[0] if moved else natural if natural not in taken else rest[0])
    return taken


def log_parameter_covariance(J_z, weights, H) -> np.ndarray:
    """cov(log p) = H (J^T W J)^+ H^T (5, 5): J_z (n, k) the Jacobian of the weighted residuals in
    z, weights (n,) the inverse noise variances, H (5, k) = d log p / d z. The pseudo-inverse drops
    directions below NULL_RTOL of the largest eigenvalue (undetermined ones: their std errors are
    reported as NaN)."""
    JTJ = J_z.T @ (weights[:, None] * J_z)
    return H @ np.linalg.pinv(JTJ, rcond=NULL_RTOL, hermitian=True) @ H.T


def standard_errors(cov_logp, values, undetermined, fixed):
    """Std errors [parameter units] and the correlation matrix from cov(log p): NaN for undetermined
    parameters, 0 for fixed ones."""
    sd = np.sqrt(np.clip(np.diag(cov_logp), 0, None))
    std = {}
    for i, n in enumerate(PARAMETERS):
        std[n] = math.nan if n in undetermined else 0.0 if n in fixed else values[n] * float(sd[i])
    corr = np.full((len(PARAMETERS), len(PARAMETERS)), np.nan)
    ok = [
        i
        for i, n in enumerate(PARAMETERS)
        if sd[i] > 0 and n not in undetermined and n not in fixed
    ]
    for i in ok:
        for j in ok:
            corr[i, j] = cov_logp[i, j] / (sd[i] * sd[j])
    return std, corr
