"""The plot of a rate-dependent fit: each normal observable against v_normal with the fitted curve,
and the residuals against v_normal."""

from __future__ import annotations

import numpy as np

import viscoimpact_jax as vi
from viscoimpact_jax._io import atomic_savefig

from .._report.text import _figure

UNITS = {
    "restitution": "restitution [-]",
    "contact_time": "contact time [s]",
    "v_tangential_exit": "tangential exit velocity [m/s]",
    "spin_exit": "exit spin [rad/s]",
    "beta": "beta [-]",
    "rebound_angle": "rebound angle [deg]",
    "tangential_restitution": "tangential restitution [-]",
}
CURVE_POINTS = 60


def _curve(res, impacts, observable):
    """The fitted model's ``observable`` over the measured v_normal range [m/s], for the median
    sphere (radius and mass) of the data, at each speed's own impact frequency: (speeds, values),
    NaN where invalid."""
    v = np.geomspace(float(np.min(impacts.v_normal)), float(np.max(impacts.v_normal)), CURVE_POINTS)
    scene = vi.Scene(float(np.median(impacts.radius)), float(np.median(impacts.mass)), v)
    r = vi.simulate(res.model, scene, method=res.method, tangential=False, throw=False)
    return v, np.where(np.asarray(r.valid), np.asarray(getattr(r, observable)), np.nan)


def plot_rate_fit(res, impacts, path) -> None:
    """Measured (with their sigmas) and predicted against v_normal, with the fitted curve for the
    median sphere (top row), and the residuals measured - predicted against v_normal (bottom row),
    one column per observable; written atomically."""

    obs = [o for o in res.predictions if o in ("restitution", "contact_time")] or list(
        res.predictions
    )
    fig = _figure(2, len(obs), (4.5, 3.2))
    axes = fig.subplots(2, len(obs), squeeze=False)
    v = impacts.v_normal
    for j, o in enumerate(obs):
        y, p = impacts.observed[o], res.predictions[o]
        seen = ~np.isnan(y)
        sig = impacts.sigma.get(o)
        top, bottom = axes[0, j], axes[1, j]
        top.errorbar(
            v[seen],
            y[seen],
            yerr=None if sig is None else sig[seen],
            fmt="o",
            ms=3,
            label="measured",
        )
        top.plot(v[seen], p[seen], "x", ms=4, label="fitted, each row")
        if o in ("restitution", "contact_time"):
            top.plot(
                *_curve(res, impacts, o), "-", lw=1.2, label=f"{res.model_name}, median sphere"
            )
        top.set_xscale("log")
        top.set_xlabel("v_normal [m/s]")
        top.set_ylabel(UNITS[o])
        top.legend(fontsize=7)
        r = res.residuals[o]
        bottom.plot(v, -r, "o", ms=3)  # measured - predicted
        bottom.axhline(0.0, color="k", lw=0.8)
        bottom.set_xscale("log")
        bottom.set_xlabel("v_normal [m/s]")
        bottom.set_ylabel(f"{o}: measured - predicted [{'sigma' if sig is not None else 'rel.'}]")
    fig.suptitle(
        f"viscoimpact fit, material model {res.model_name}: the observables against the speed"
    )
    fig.tight_layout()
    atomic_savefig(fig, path)
