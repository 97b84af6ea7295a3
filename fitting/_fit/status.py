"""The fit's status line and its k_p warnings: what the optimum is and whether it can be trusted."""

from __future__ import annotations

import math

import numpy as np

from .._report.result import FitStatus
from .._solver.solvers import RESULTS


def _status_text(
    run, best, tol, max_steps, runaway, invalid=(), n_rows=0, at_noise_floor=False
) -> tuple[FitStatus, str]:
    """How the start ``best`` ended, as a ``FitStatus`` and in words. An end point where rows are
    invalid (``invalid``, of ``n_rows``) is never converged. A solver that stopped because no trial
    step lowered the cost is converged where ``at_noise_floor`` (``_at_noise_floor``): one rule for
    the status and the exit code."""
    finite = math.isfinite(float(run["loss"][best]))
    steps, gnorm = int(run["steps"][best]), float(run["gnorm"][best])
    if finite and invalid:
        return FitStatus.INVALID_ROWS, _invalid_text(invalid, n_rows, gnorm, steps)
    if not finite and run["runaway"][best]:
        return FitStatus.RAN_OFF, (
            "every candidate ran off along an undetermined direction (a log-parameter moved "
            f"by more than e^{runaway:g}); fix a parameter or add observations"
        )
    if not finite:
        return FitStatus.NONFINITE_LOSS, "the loss is not finite at any start"
    code = RESULTS(int(run["result"][best]))
    if code == RESULTS.SUCCESSFUL:
        return (
            FitStatus.GRADIENT_BELOW_TOL,
            f"converged: |grad| = {gnorm:.2e} < tol = {tol:g} after {steps} steps",
        )
    if code == RESULTS.STEP_BELOW_XTOL:
        return FitStatus.STEP_BELOW_XTOL, (
            f"converged: the Gauss-Newton step is below xtol (|grad| = {gnorm:.2e}, "
            f"at the rounding floor of this problem) after {steps} steps"
        )
    if code == RESULTS.DECREASE_BELOW_FTOL:
        return FitStatus.DECREASE_BELOW_FTOL, (
            "converged: no trial step lowered the cost and the Gauss-Newton model predicts less "
            "than ftol of it "
            f"(|grad| = {gnorm:.2e}, at the noise floor of the method) after {steps} steps"
        )
    if at_noise_floor and (code == RESULTS.STALLED or steps < max_steps):
        return FitStatus.DECREASE_BELOW_FTOL, (
            "converged: no trial step lowered the cost, and the Gauss-Newton model predicts a "
            "decrease within the "
            f"method's own noise (|grad| = {gnorm:.2e}) after {steps} steps"
        )
    float32 = np.asarray(run["loss"]).dtype == np.float32
    if code == RESULTS.STALLED:
        return FitStatus.STALLED, (
            f"not converged: the line search failed with a step below xtol after {steps} steps, at "
            "|grad| = "
            f"{gnorm:.2e} >= tol = {tol:g}: the loss is flat to its own rounding there ("
            + ("float32: use float64 data or " if float32 else "use ")
            + "the default LevenbergMarquardt solver)"
        )
    if steps < max_steps:
        return FitStatus.STALLED, (
            f"not converged: no trial step lowered the cost after {steps} of max_steps = "
            f"{max_steps} steps, and "
            f"no convergence test passed (|grad| = {gnorm:.2e} >= tol = {tol:g})"
            + ("; float32 data: use float64" if float32 else "")
        )
    return FitStatus.MAX_STEPS, (
        f"not converged: |grad| = {gnorm:.2e} >= tol = {tol:g} after {steps} steps "
        f"(max_steps = {max_steps})"
    )


def _invalid_text(invalid, n_rows, gnorm, steps) -> str:
    """The status of an end point where rows are invalid: how many, why, and a plateau of the
    wall."""
    reasons = sorted({r.status for r in invalid})
    every = len(invalid) >= n_rows
    where = "every row" if every else f"{len(invalid)} of {n_rows} rows"
    plateau = (
        " (a plateau of the validity wall: |grad| = 0, no direction leads back into the domain)"
        if every and gnorm == 0
        else ""
    )
    return (
        f"not a fit: {where} invalid at the end point ({', '.join(reasons)}) after {steps} "
        f"steps{plateau}; "
        "the model's values there are not compared with the data"
    )


AT_BOUND_RTOL = 1e-3  # a fitted k_p within this of a bound is reported at that bound


def _k_p_bounds_at(k_p, k_p_bounds) -> tuple:
    """The bounds of k_p (``k_p_bounds``; None: unbounded) that it sits at, within AT_BOUND_RTOL."""
    return tuple(b for b in k_p_bounds or () if abs(k_p - b) <= AT_BOUND_RTOL * b)


def _left_out(problem, values) -> list:
    """The free slots (by index) that the fit does not estimate: the held ones (``base["hold"]``)
    and a free k_p at one of its bounds, whose value is the bound's. The fitted parameters, the k
    of every degree-of-freedom count in the report, are the other free slots."""
    free = problem.param.free
    out = [i for i, s in enumerate(free) if bool(problem.base["hold"][s]["held"])]
    k_p = problem.param.k_p_slot
    at_bound = _k_p_bounds_at(values["k_p"], problem.param.k_p_bounds)
    if k_p in free and free.index(k_p) not in out and at_bound:
        out.append(free.index(k_p))
    return out


def _at_bound(values, param, names, ratio, valid, limit) -> dict:
    """name -> the bound, in words, of a free parameter that sits at one (within AT_BOUND_RTOL): k_p
    at one of its bounds; E' (the stiffness k_p E') where the deepest valid row's max_compression /
    radius (``ratio``) is at the deformation limit, which then sets the stiffness instead of the
    data."""
    out = {}
    if "k_p" in names:
        out.update(
            {"k_p": f"its bound {b:g}" for b in _k_p_bounds_at(values["k_p"], param.k_p_bounds)}
        )
    ratio = np.asarray(ratio, float)[np.asarray(valid)]
    stiff = next((n for n in ("E_storage", "k_p") if n in names and n not in out), None)
    if (
        stiff
        and math.isfinite(limit)
        and ratio.size
        and float(ratio.max()) >= (1 - AT_BOUND_RTOL) * limit
    ):
        out[stiff] = f"the deformation limit (max_compression / radius = {limit:g})"
    return out


def _at_noise_floor(problem, at, weights, method) -> bool:
    """Whether the Gauss-Newton model's predicted decrease at the optimum, g^T H^+ g / 2 (H = J^T W
    J, g = J^T W r, the priors' rows included), lies within the method's own noise in the cost: the
    sum over the valid cells of |r_i| |p_i| / s_i times the method's relative noise
    (``relative_noise``), plus the cost's rounding. No trial step can then lower the cost, and none
    is needed."""
    J = np.asarray(at["JT"], float).T
    r = np.nan_to_num(np.asarray(at["r"], float))
    pred = np.asarray(at["pred"], float).reshape(-1)
    scale = np.asarray(problem.data["scale"], float).reshape(-1)
    J_p, r_p = np.asarray(at["JT_prior"], float).T, np.asarray(at["r_prior"], float)
    g = J.T @ (weights * r) + J_p.T @ r_p
    H = J.T @ (weights[:, None] * J) + J_p.T @ J_p
    predicted = 0.5 * float(g @ np.linalg.pinv(H, rcond=1e-12, hermitian=True) @ g)
    cost = 0.5 * float(np.sum(weights * r**2) + np.sum(r_p**2))
    eps = float(np.finfo(problem.z0.dtype).eps)
    noise = float(np.sum(weights * np.abs(r) * np.abs(pred) / scale)) * max(
        method.relative_noise, eps
    )
    return predicted <= noise + 16.0 * eps * cost


def _k_p_warnings(run, best, values, k_p_free, g, k_p_bounds=None) -> list:
    """The k_p plausibility rule (``Globalization.k_p_range``) on the final result, a passed-over
    lower-loss candidate, and a k_p at one of its bounds."""
    out = []
    lo, hi = g.k_p_range
    for b in _k_p_bounds_at(values["k_p"], k_p_bounds) if k_p_free else ():
        out.append(
            f"k_p = {values['k_p']:.4g} sits at its bound {b:g}: the data would push it further, "
            "which a plausible contact does not do; the other parameters are fitted at that bound. "
            "Widen the bounds (--bounds k_p=LOW:HIGH) only with a reason."
        )
    if k_p_free and not lo <= values["k_p"] <= hi:
        out.append(
            f"the fitted k_p = {values['k_p']:.3g} lies outside the plausible range {lo:g}-{hi:g}: "
            "the data "
            "may trade k_p against G' (Eq. 46) rather than measure it. Fix k_p (--fix k_p=...) if "
            "it is known."
        )
    imp = run["implausible"]
    if imp is not None and np.isfinite(imp[best, 0]):
        alt, alt_kp, picked = imp[best]
        out.append(
            f"a lower loss ({alt:.6g} against {picked:.6g}, ranking the start candidates) exists "
            "at k_p = "
            f"{alt_kp:.3g}, outside the plausible range {lo:g}-{hi:g}; it trades k_p against G' "
            "(Eq. 46) "
            "and was not chosen. Fix k_p (--fix k_p=...) if it is known."
        )
    return out
