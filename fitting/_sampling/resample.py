"""The bootstrap's resamples: the cases' draws and their padded batches, the residuals' resampled
observations, and each resample's Gauss-Newton start from the fit's own Jacobian."""

from __future__ import annotations

import math

import numpy as np


def _case_counts(n_rows, rng, n):
    """How often each of n resamples draws each row (n, n_rows)."""
    # row numbers, offset per resample
    draws = rng.integers(0, n_rows, (n, n_rows)) + n_rows * np.arange(n)[:, None]
    return np.bincount(draws.ravel(), minlength=n * n_rows).reshape(n, n_rows)


def slots_for(n_rows: int) -> int:
    """Rows per cases refit: the mean number of distinct rows among n_rows draws with replacement
    (about 63 %), plus 6 standard deviations, rounded up to a multiple of 8; one width for every
    resample and seed of the data, so one program serves them all. A resample beyond it (probability
    about 1e-9) runs its chunk on all rows."""
    n = n_rows
    p1, p2 = (1.0 - 1.0 / n) ** n, (1.0 - 2.0 / n) ** n
    mean = n * (1.0 - p1)
    var = max(n * p1 + n * (n - 1) * p2 - n * n * p1 * p1, 0.0)
    return min(n, 8 * math.ceil((mean + 6.0 * math.sqrt(var) + 1.0) / 8.0))


def _case_batch(counts, m):
    """The rows each resample draws, first m of them (padding slots get count 0)."""
    rows = np.argsort(counts == 0, axis=1, kind="stable")[:, :m]
    return {
        "rows": rows.astype(np.int32),
        "counts": np.take_along_axis(counts, rows, axis=1).astype(np.int32),
    }


def _residual_batch(data, pred, r, rng, b):
    """Observations = prediction + a weighted residual of the same observable drawn with
    replacement, times the row's scale; every row once."""
    mask = np.asarray(data["mask"])
    scale = np.asarray(data["scale"])
    obs = np.empty((b,) + mask.shape)
    for j in range(mask.shape[0]):
        pool = r[j][np.isfinite(r[j])]
        draws = (
            rng.choice(pool, size=(b, mask.shape[1])) if pool.size else np.zeros((b, mask.shape[1]))
        )
        # residuals are (predicted - measured) / scale
        obs[:, j] = pred[j][None] - draws * scale[j][None]
    n = mask.shape[1]
    return {
        "rows": np.broadcast_to(np.arange(n, dtype=np.int32), (b, n)),
        "counts": np.ones((b, n), np.int32),
        "obs": np.where(mask[None], obs, 0.0),
    }


def _linearization(res, problem):
    """The fit's weighted residuals and their Jacobian at the optimum, if it fitted the same free
    slots, observables and rows as ``problem``, else None: "JT" (k, n_obs * n) over the observed
    cells (the others, and non-finite entries, zeroed), "keep" (n_obs, n), the observed cells, and
    per row i "P" = J_i^T J_i flattened (n, k * k) and "Q" = J_i^T r_i (n, k)."""
    lin = getattr(res, "linearization", None)
    n_obs, n = problem.data["mask"].shape
    k = len(problem.param.free)
    if (
        lin is None
        or tuple(lin["free"]) != tuple(problem.param.free)
        or tuple(lin["observables"]) != tuple(problem.observables)
        or len(lin["rows"]) != n
        or lin["JT"].shape != (k, n_obs * n)
    ):
        return None
    keep = np.asarray(problem.data["mask"])
    r = np.where(keep, np.nan_to_num(lin["r"].reshape(n_obs, n), posinf=0.0, neginf=0.0), 0.0)
    J = np.where(
        keep[None], np.nan_to_num(lin["JT"].reshape(k, n_obs, n), posinf=0.0, neginf=0.0), 0.0
    )
    P, Q = np.einsum("koi,loi->ikl", J, J).reshape(n, k * k), np.einsum("koi,oi->ik", J, r)
    return {
        "JT": J.reshape(k, -1),
        "keep": keep,
        "P": np.ascontiguousarray(P),
        "Q": np.ascontiguousarray(Q),
    }


def _case_normal_equations(lin, counts):
    """H = sum_i c_i J_i^T J_i (b, k, k) and g = sum_i c_i J_i^T r_i (b, k) at the point estimate,
    for the cases resamples with row counts c (b, n)."""
    k = lin["Q"].shape[1]
    # an integer matrix product would not use BLAS: 6 ms against 0.2 ms
    c = counts.astype(lin["P"].dtype)
    return (c @ lin["P"]).reshape(-1, k, k), c @ lin["Q"]


def _residual_normal_equations(lin, obs, pred, scale):
    """H = J^T J and g = J^T r (r = (pred - obs) / scale) at the point estimate, for the residuals
    resamples with observations obs (b, n_obs, n)."""
    k = lin["Q"].shape[1]
    r = np.where(lin["keep"][None], np.nan_to_num((pred[None] - obs) / scale[None]), 0.0)
    H = lin["P"].sum(axis=0).reshape(k, k)
    return np.broadcast_to(H, (obs.shape[0], k, k)), r.reshape(obs.shape[0], -1) @ lin["JT"].T


def _gauss_newton_starts(z0, H, g, radius):
    """Each refit's start: the Gauss-Newton step -H^+ g from the point estimate z0 (k,) for its
    resample, from the fit's Jacobian there (``_case_normal_equations``,
    ``_residual_normal_equations``): no model evaluation. The start is then about the step's square
    away from the refit's optimum, so the refit needs one pass of the model fewer
    (``benchmarks/bench_bootstrap.py``). Directions with an eigenvalue of H below 1e-12 of the
    largest are left alone, as in the refits' own steps; a step that is not finite starts at z0. A
    step longer than ``radius`` (the refit's first trust radius) is shortened to it: along a
    direction the data barely determine, the linear model's step is long and wrong, and the refit's
    own trust region would not take it either (docs/fitting.md, "Calibration")."""
    lam, V = np.linalg.eigh(H)
    kept = lam > 1e-12 * np.maximum(lam[:, -1:], np.finfo(float).tiny)
    c = np.einsum("bkl,bk->bl", V, g)
    step = -np.einsum("bkl,bl->bk", V, np.where(kept, c / np.where(kept, lam, 1.0), 0.0))
    norm = np.linalg.norm(step, axis=1, keepdims=True)
    step = step * np.minimum(1.0, radius / np.where(norm > 0, norm, 1.0))
    z = np.asarray(z0, float)[None] + step
    return np.where(np.all(np.isfinite(z), axis=1, keepdims=True), z, np.asarray(z0, float)[None])
