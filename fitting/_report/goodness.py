"""Goodness of fit: chi^2 and its p-value, trends of the residuals, and the verdict ``adequate``.

A fit can converge and still not describe the data. Two tests say so:

- chi^2 (where the CSV gives sigmas): the weighted residuals of a model that describes the data are
  standard normal, so chi^2 follows the chi^2 distribution with n - k degrees of freedom. Per
  observable, the k fitted parameters are shared out by the observable's share of the observed
  values.
- trends (with or without sigmas): residuals of a model that describes the data do not depend on the
  conditions of the impact. For each observable and each of v_normal, the incidence angle and the
  radius, a weighted straight line through the residuals against the condition is tested against a
  constant by its likelihood ratio (the drop of chi^2 with the slope, on 1 degree of freedom;
  without sigmas an F test against the residuals' own scatter). A trend fails the fit only when it
  is both significant (p < P_INADEQUATE) and
  material: the line moves by more than TREND_EFFECT sigma across the condition's range (without
      sigmas, of
  the residuals' scatter) and by more than NOISE_FACTOR times the method's own relative noise. A
  trend of residuals far below the sigmas (data at the model's noise floor) is never material.

A p-value below P_INADEQUATE (1e-3) in chi^2, or a significant and material trend, makes
``adequate`` False.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.special import betainc, fdtrc, gammaincc

from .._uncertainty.covariance import observable_dof
from . import advice as _advice

P_INADEQUATE = 1e-3  # p-values below this make a fit inadequate (chi^2 or a trend)
# a trend is material beyond this many sigma (or residual scatters) across the condition's range
TREND_EFFECT = 0.5
# ... and beyond this many times the method's relative noise (in the residuals' own units)
NOISE_FACTOR = 100.0
MIN_TREND_ROWS = 10  # fewer observed rows: no trend test
# residuals whose RMS is below this (in sigmas, or relative to the column's scale) reproduce the
# data to far better than any measurement: their ranks follow the rounding of the model's
# evaluation, so they get no trend test
TREND_FLOOR = 1e-9
COVARIATES = ("v_normal", "incidence_angle", "radius")
COVARIATE_TEXT = {
    "v_normal": "v_normal",
    "incidence_angle": "the incidence angle",
    "radius": "the radius",
}


def chi2_sf(chi2: float, dof: float) -> float:
    """P(X >= chi2) for X ~ chi^2(dof): the regularized upper incomplete gamma Q(dof / 2, chi2 /
    2)."""
    return float(gammaincc(dof / 2.0, chi2 / 2.0))


def average_ranks(v):
    """Ranks 1..n of v, ties sharing their average rank (scipy.stats.rankdata's default: importing
    scipy.stats took 0.55 s, in a fit that otherwise does not need it)."""
    order = np.argsort(v, kind="stable")
    sorted_v = v[order]
    group = np.cumsum(np.r_[True, sorted_v[1:] != sorted_v[:-1]]) - 1
    mean_rank = np.bincount(group, weights=np.arange(1.0, v.size + 1.0)) / np.bincount(group)
    ranks = np.empty(v.size)
    ranks[order] = mean_rank[group]
    return ranks


def spearman(x, y) -> tuple[float, float]:
    """Spearman's rank correlation rho of x and y (average ranks for ties) and its two-sided p-value
    from t = rho sqrt((n - 2) / (1 - rho^2)) with n - 2 degrees of freedom."""
    rx, ry = (average_ranks(np.asarray(v, float)) for v in (x, y))
    rx, ry = rx - rx.mean(), ry - ry.mean()
    den = math.sqrt(float(np.sum(rx**2) * np.sum(ry**2)))
    if den == 0.0:
        return 0.0, 1.0
    rho = float(np.clip(np.sum(rx * ry) / den, -1.0, 1.0))
    df = len(rx) - 2
    if abs(rho) == 1.0:
        return rho, 0.0
    t2 = rho**2 * df / (1.0 - rho**2)
    return rho, float(betainc(df / 2.0, 0.5, df / (df + t2)))


@dataclasses.dataclass(frozen=True)
class ObservableFit:
    """chi^2 of one observable (None where it has no sigma column), its degrees of freedom and
    p-value, and the RMS of its weighted residuals."""

    n: int
    rms: float
    chi2: float | None = None
    dof: float | None = None
    p_value: float | None = None

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class Trend:
    """A straight line through one observable's residuals (measured - predicted) against one
    covariate: ``effect``, its change across the covariate's range in sigma (or, without sigmas, in
        the residuals' scatter),
    ``p_value`` of its likelihood-ratio test against a constant (``delta_chi2`` its statistic),
    ``material`` whether the change exceeds TREND_EFFECT and the method's noise; ``rho``, Spearman's
    rank correlation, as a description."""

    observable: str
    covariate: str
    rho: float
    p_value: float
    n: int
    effect: float = 0.0
    delta_chi2: float = 0.0
    material: bool = True

    @property
    def significant(self) -> bool:
        """Both significant (p < P_INADEQUATE) and material: a trend that fails the fit."""
        return self.p_value < P_INADEQUATE and self.material

    @property
    def text(self) -> str:
        way = "rise" if self.effect > 0 else "fall"
        small = "" if self.material else ", below what is material"
        return (
            f"{self.observable} residuals (measured - predicted) {way} with "
            f"{COVARIATE_TEXT[self.covariate]} "
            f"by {abs(self.effect):.2g} sigma across its range (likelihood-ratio p = "
            f"{self.p_value:.2g}, "
            f"Spearman rho = {self.rho:+.2f}, n = {self.n}{small})"
        )

    def to_json(self) -> dict:
        return dict(dataclasses.asdict(self), significant=self.significant)


@dataclasses.dataclass(frozen=True)
class GoodnessOfFit:
    """The verdict on a fit. chi2, dof, chi2_per_dof, p_value: totals (None unless every fitted
    observable has sigmas); per_observable: observable -> ObservableFit; trends: every trend tested;
    problems: why the fit does not describe the data, in plain words (empty when adequate);
        suggestions: what might help;
    adequate: True, False, or None when it cannot be judged (no sigmas and no significant trend)."""

    per_observable: dict
    trends: tuple
    problems: tuple
    suggestions: tuple
    adequate: bool | None
    chi2: float | None = None
    dof: float | None = None
    chi2_per_dof: float | None = None
    p_value: float | None = None

    @property
    def worst_trend(self) -> Trend | None:
        """The significant and material trend of lowest p, else the trend of lowest p."""
        failing = [t for t in self.trends if t.significant]
        return min(failing or self.trends, key=lambda t: t.p_value, default=None)

    def to_json(self) -> dict:
        return {
            "chi2": self.chi2,
            "dof": self.dof,
            "chi2_per_dof": self.chi2_per_dof,
            "p_value": self.p_value,
            "adequate": self.adequate,
            "problems": list(self.problems),
            "suggestions": list(self.suggestions),
            "per_observable": {o: v.to_json() for o, v in self.per_observable.items()},
            "trends": [t.to_json() for t in self.trends],
        }


def covariates(impacts) -> dict:
    """The conditions of each impact that residuals are tested against: v_normal [m/s], the
    incidence angle atan(|v_tangential| / v_normal) [deg], radius [m]."""
    angle = np.degrees(np.arctan2(np.abs(impacts.v_tangential), impacts.v_normal))
    return {"v_normal": impacts.v_normal, "incidence_angle": angle, "radius": impacts.radius}


def _observable_fits(residuals, sigma_given, n_params):
    dofs = observable_dof([np.sum(~np.isnan(r)) for r in residuals.values()], n_params)
    out = {}
    for (o, r), dof in zip(residuals.items(), dofs):
        rr = r[~np.isnan(r)]
        fit = ObservableFit(
            n=int(rr.size), rms=float(np.sqrt(np.mean(rr**2))) if rr.size else math.nan
        )
        if sigma_given[o] and rr.size:
            dof = float(dof)
            chi2 = float(np.sum(rr**2))
            fit = dataclasses.replace(fit, chi2=chi2, dof=dof, p_value=chi2_sf(chi2, dof))
        out[o] = fit
    return out


def _trends(residuals, covs, per, sigma_given, noise=0.0):
    out = []
    for o, r in residuals.items():
        # NaN (no row) fails too
        if not per[o].rms >= max(TREND_FLOOR, 1e3 * np.finfo(r.dtype).eps):
            continue
        seen = ~np.isnan(r)
        for c in COVARIATES:
            x = covs[c][seen]
            if seen.sum() < MIN_TREND_ROWS or np.unique(x).size < 3:
                continue
            # FitResult.residuals are (predicted - measured) / scale
            y = -np.asarray(r[seen], float)
            rho, _ = spearman(x, y)
            out.append(_line_trend(o, c, np.asarray(x, float), y, sigma_given[o], rho, noise))
    return tuple(out)


def _line_trend(observable, covariate, x, y, with_sigma, rho, noise) -> Trend:
    """The weighted straight line of y (residuals, in sigma or relative units) against x, tested
    against a
    constant: with sigmas, delta chi^2 = chi^2(constant) - chi^2(line) on 1 degree of freedom;
        without, the F
    test of the same drop against the line's own residual variance. Its effect across x's range in
    sigma (or in that residual scatter), and whether it is material (module docstring)."""
    n = y.size
    # residuals of 1e200 sigma overflow to inf: a trend of p = 0, not an error
    with np.errstate(all="ignore"):
        u = x - x.mean()
        slope = np.float64(np.sum(u * (y - y.mean())) / np.sum(u * u))
        drop = float(slope**2 * np.sum(u * u))  # chi^2(constant) - chi^2(line) at unit variance
        change = float(slope * np.ptp(x))  # the line's change across the range, in y's units
        if with_sigma:
            p, scale = chi2_sf(drop, 1.0) if math.isfinite(drop) else 0.0, 1.0
        else:
            rest = float(np.sum((y - y.mean() - slope * u) ** 2)) / max(n - 2, 1)
            scale = math.sqrt(max(rest, 1e-300)) if math.isfinite(rest) else math.inf
            p = (
                float(fdtrc(1.0, max(n - 2, 1), drop / max(rest, 1e-300)))
                if math.isfinite(drop)
                else 0.0
            )
        effect = float(np.float64(change) / scale)
    effect = effect if math.isfinite(effect) else math.copysign(math.inf, change)
    material = abs(effect) > TREND_EFFECT and abs(change) > NOISE_FACTOR * max(
        noise, float(np.finfo(float).eps)
    )
    return Trend(observable, covariate, rho, p, n, effect, drop / scale**2, material)


def assess(
    residuals: dict,
    sigma_given: dict,
    n_params: int,
    covs: dict,
    *,
    approximate_method: bool = False,
    unreachable=(),
    invalid_rows=(),
    noise: float = 0.0,
    context=None,
) -> GoodnessOfFit:
    """The verdict from the weighted residuals at the optimum (observable -> (n_rows,), NaN where
    not observed or invalid), whether each observable has sigmas, the number of fitted parameters,
    the covariates (``covariates``), whether the method is an approximation of the model's equations
    (the closed form), the rows the method cannot produce or that are invalid at the optimum, the
    method's relative noise (``noise``: a trend within NOISE_FACTOR of it is not material) and what
    the fit had (``context``, a ``fitting._report.advice.Context``: the suggestions are checked
    against it)."""
    per = _observable_fits(residuals, sigma_given, n_params)
    trends = _trends(residuals, covs, per, sigma_given, noise)
    problems = []
    if unreachable:
        problems.append(
            f"{len(unreachable)} row(s) ask for observations the model cannot produce at any "
            "parameter value (see unreachable rows)"
        )
    if invalid_rows:
        problems.append(
            f"{len(invalid_rows)} row(s) are invalid at the optimum: outside the domain, beyond "
            "the "
            "deformation limit or a solver status (see invalid rows)"
        )
    judged = [o for o, f in per.items() if f.p_value is not None]
    total = {}
    if judged and len(judged) == len(per):
        chi2 = sum(per[o].chi2 for o in judged)
        dof = max(sum(per[o].n for o in judged) - n_params, 1)
        total = dict(chi2=chi2, dof=dof, chi2_per_dof=chi2 / dof, p_value=chi2_sf(chi2, dof))
        if total["p_value"] < P_INADEQUATE:
            problems.append(
                f"chi^2 / dof = {chi2 / dof:.3g} (chi^2 = {chi2:.4g}, dof = {dof}, "
                f"p = {total['p_value']:.2g}): the residuals are larger than the sigmas allow"
            )
    failing = []
    for o in judged:
        f = per[o]
        if f.p_value < P_INADEQUATE:
            failing.append(o)
            if len(judged) > 1 or not total:
                problems.append(
                    f"{o}: chi^2 / dof = {f.chi2 / f.dof:.3g} (p = {f.p_value:.2g}), "
                    f"RMS residual {f.rms:.3g} sigma"
                )
    bad_trends = sorted((t for t in trends if t.significant), key=lambda t: t.p_value)
    problems += [t.text for t in bad_trends]
    adequate = False if problems else (True if judged else None)
    ctx = (
        context
        if context is not None
        else _advice.Context(observables=tuple(residuals), approximate=approximate_method)
    )
    tips = _advice.suggestions(ctx, bad_trends, failing, invalid_rows) if problems else ()
    return GoodnessOfFit(per, trends, tuple(problems), tips, adequate, **total)
