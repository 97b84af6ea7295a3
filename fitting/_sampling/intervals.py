"""Error bars as intervals (``Intervals``) from samples of the parameters, whichever resampling or
sampler drew them; and the refusal to resample a fit whose friction was fitted."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .._problem.transforms import PARAMETERS


@dataclasses.dataclass(frozen=True)
class Intervals:
    """Error bars of a fit from resampling or sampling.

    method: "bootstrap-cases", "bootstrap-residuals" or "posterior-nuts"; n: resamples (or samples);
    converged_fraction: refits that converged (bootstrap); intervals: parameter -> {"p2.5", "p16",
        "p50",
    "p84", "p97.5"} [parameter units]; std_errors: parameter -> standard deviation of the refits;
    correlation: (5, 5) over PARAMETERS of the log-parameters (NaN for fixed ones); samples:
        parameter -> (n_used,) values;
    diagnostics: sampler diagnostics (posterior) or {}."""

    method: str
    n: int
    converged_fraction: float
    intervals: dict
    std_errors: dict
    correlation: np.ndarray
    samples: dict
    diagnostics: dict = dataclasses.field(default_factory=dict)

    def to_json(self) -> dict:
        def num(v):
            return None if not math.isfinite(v) else float(v)

        return {
            "method": self.method,
            "n": self.n,
            "converged_fraction": self.converged_fraction,
            "intervals": {k: {q: num(v) for q, v in d.items()} for k, d in self.intervals.items()},
            "std_errors": {k: num(v) for k, v in self.std_errors.items()},
            "diagnostics": self.diagnostics,
        }


def fitted_friction_unsupported(res, what: str) -> None:
    """NotImplementedError for a result whose friction was fitted (``fit(fit_friction=True)``)."""
    if "friction" in res.parameters and "friction" not in res.fixed:
        raise NotImplementedError(
            f"{what} of a fit with a fitted friction is not implemented; fix friction "
            "(fix={'friction': ...}) to resample the other parameters"
        )


def summarize(
    samples: dict, method: str, n: int, converged_fraction: float, diagnostics=None
) -> Intervals:
    """Percentile intervals, standard deviations and the log-parameter correlation of parameter
    samples."""
    qs = {"p2.5": 2.5, "p16": 16.0, "p50": 50.0, "p84": 84.0, "p97.5": 97.5}
    intervals = {
        k: {q: float(np.percentile(v, p)) if v.size else math.nan for q, p in qs.items()}
        for k, v in samples.items()
    }
    # in float64: numpy's float32 mean of a constant is off by an ulp, which gave a fixed parameter
    # a spread
    std = {
        k: float(np.std(np.asarray(v, np.float64), ddof=1)) if v.size > 1 else math.nan
        for k, v in samples.items()
    }
    # a parameter without samples (friction of a no-slip fit) is a constant: log 1 = 0, no
    # correlation
    size = next(iter(samples.values())).size
    logs = np.stack(
        [
            np.log(np.maximum(samples[k], 1e-300)) if k in samples else np.zeros(size)
            for k in PARAMETERS
        ]
    )
    varying = (
        np.array([np.ptp(row) > 0 for row in logs])
        if logs.shape[1] > 1
        else np.zeros(len(PARAMETERS), bool)
    )
    corr = np.full((len(PARAMETERS), len(PARAMETERS)), np.nan)
    if varying.sum() >= 1:
        c = np.corrcoef(logs[varying])
        corr[np.ix_(varying, varying)] = c
    return Intervals(
        method, n, converged_fraction, intervals, std, corr, samples, diagnostics or {}
    )
