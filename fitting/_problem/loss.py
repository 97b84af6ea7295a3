"""Weighted residuals of the forward model against the observed columns."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import viscoimpact_jax as vi
from viscoimpact_jax._factored import factored_observables, scene_factors
from viscoimpact_jax._observables import LAB_OBSERVABLES, lab_observable

TANGENTIAL_OBSERVABLES = ("v_tangential_exit", "spin_exit", *LAB_OBSERVABLES)


def pack_data(impacts, observables) -> dict:
    """``host_data`` on the device: one ``jax.device_put``."""
    return jax.device_put(host_data(impacts, observables))


def host_data(impacts, observables) -> dict:
    """Arrays for the jitted loss, on the host: scene fields, their closed-form factors,
    observations (n_obs x n_rows, one row per observable), mask, scales.

    Where a sigma is given the residual is (pred - obs) / sigma; elsewhere the column's RMS is the
    scale, so each observable counts by its relative error, and the covariance scales each such
    observable by its own residual variance (``fitting._fit``).
    """
    obs = np.stack([impacts.observed[o] for o in observables])
    mask = ~np.isnan(obs)
    scale = np.empty_like(obs)
    for j, o in enumerate(observables):
        col = obs[j, mask[j]]
        rms = float(np.sqrt(np.mean(col**2))) if col.size else 1.0
        sig = impacts.sigma.get(o)
        scale[j] = sig if sig is not None else (rms if rms > 0 else 1.0)
    scale = np.where(np.isnan(scale), 1.0, scale)
    dtype = jax.dtypes.canonicalize_dtype(np.float64)  # float64 under x64, else float32
    R, m, V, v_t, w = (
        np.asarray(v, dtype)
        for v in (
            impacts.radius,
            impacts.mass,
            impacts.v_normal,
            impacts.v_tangential,
            impacts.spin,
        )
    )
    # on the host (moved by pack_data with one device_put): no compiled program (a jitted unpacking
    # cost 0.2 s of XLA compile per observable set in a cold CLI run)
    return {
        "radius": R,
        "mass": m,
        "v_normal": V,
        "v_tangential": v_t,
        "spin": w,
        "factors": scene_factors(R, m, V, v_t - R * w, w, xp=np),  # V0y = v_t - R omega
        "obs": np.where(mask, obs, 0.0).astype(dtype),
        "mask": mask,
        "scale": scale.astype(dtype),
    }


def base_fields(observables) -> tuple:
    """The Rebound fields the observables are computed from (a lab observable's, or itself)."""
    return tuple(dict.fromkeys(f for o in observables for f in LAB_OBSERVABLES.get(o, (o,))))


def predictions(values, observables, data) -> tuple:
    """Each observable from ``values`` (Rebound field -> (n_rows,) array) and the packed scenes:
    a Rebound field itself, or a lab observable (``viscoimpact_jax._observables``)."""
    scene = (data["radius"], data["v_normal"], data["v_tangential"], data["spin"])
    return tuple(
        lab_observable(o, values, *scene) if o in LAB_OBSERVABLES else values[o]
        for o in observables
    )


def statuses(material, data, observables, method, max_deformation=None):
    """Model values (a tuple: one (n_rows,) array per observable) and ``Status`` codes (n_rows,).
    The closed form runs on the precomputed scene factors (``viscoimpact_jax._factored``); other
    methods through ``simulate``. Kept apart, not stacked: stacking the forward-mode tangents
    tripled the cost of the normal equations (docs/devdocs/design-log.md). A valid row whose
    max_compression / radius exceeds ``max_deformation`` (a scalar, inf: no limit) gets
    ``Status.LARGE_DEFORMATION``. Third: x_m / R per row."""
    base = base_fields(observables)
    if method.scene_factored:
        m = material
        out, status = factored_observables(
            m.E_storage,
            m.E_loss,
            m.G_storage,
            m.G_loss,
            m.k_p,
            m.k_h,
            data["factors"],
            outputs=base + ("deformation_ratio",),
            return_status=True,
        )
        pred, ratio = predictions(out, observables, data), out["deformation_ratio"]
    else:
        r = simulated(material, data, observables, method)
        values = {f: getattr(r, f) for f in base}
        pred, status, ratio = predictions(values, observables, data), r.status, r.deformation_ratio
    if max_deformation is not None:
        status = jnp.where(
            (status == 0) & (ratio > max_deformation), int(vi.Status.LARGE_DEFORMATION), status
        )
    return pred, status, ratio


def hertz_excess(material, data, max_deformation):
    """log(x_H / (max_deformation R)) where positive, else 0, per row: x_H = (15 m V0x^2 / (16 k_p
    E' R^(1/2)))^(2/5) is the elastic (Hertz) maximum compression, Eq. (41) with k_x = 1, an upper
    bound of every method's x_m. Smooth and finite at any positive material, inside the domain or
    not: the graded part of the wall that pushes rows beyond the deformation limit back
        (``weighted``)."""
    log_ratio = jnp.log(data["factors"].s1_over_R) - 0.4 * jnp.log(
        material.k_p * material.E_storage
    )
    # a finite stand-in for an infinite limit: log(ratio / inf) = -inf has a NaN reverse-mode
    # derivative
    log_limit = jnp.where(
        jnp.isfinite(max_deformation), jnp.log(jnp.minimum(max_deformation, 1e30)), 1e30
    )
    return jnp.maximum(log_ratio - log_limit, 0.0)


def simulated(material, data, observables, method) -> vi.Rebound:
    """``simulate`` on the packed scenes (any material, rate models included), tracing the
    tangential model only when an observable needs it."""
    scene = vi.Scene(
        data["radius"], data["mass"], data["v_normal"], data["v_tangential"], data["spin"]
    )
    tangential = any(o in TANGENTIAL_OBSERVABLES for o in observables)
    return vi.simulate(material, scene, method=method, tangential=tangential, throw=False)


INVALID_RESIDUAL = 1e3  # the weighted residual of each observed value of a row outside the domain


def weighted(pred, valid, data, excess=None):
    """(pred - obs) / scale where observed and valid, 0 where not observed: a tuple of (n_rows,)
    arrays, one per observable.

    A row that is invalid at this point (outside the domain, or a solver status) is never compared
    with the
    data: its predictions are fillers. Each of its observed values contributes INVALID_RESIDUAL (1 +
        excess)
    instead: a wall, graded by ``excess`` (``hertz_excess``, 0 where None) where the row is too
        deep, so that
    a point where every row is too deep still has a gradient back towards the limit. Any step that
    makes a row invalid raises the loss by far more than the residuals of valid rows could lower it,
    so the optimizers (which accept only steps that lower the loss) stay in the domain, and the grid
    of the globalization never picks such a point while a valid one exists."""
    wall = INVALID_RESIDUAL if excess is None else INVALID_RESIDUAL * (1.0 + excess)
    return tuple(
        jnp.where(
            data["mask"][j], jnp.where(valid, (p - data["obs"][j]) / data["scale"][j], wall), 0.0
        )
        for j, p in enumerate(pred)
    )


def residuals(material, data, observables, method, max_deformation=None):
    """Weighted residuals of the model for ``material`` (see ``weighted``), rows beyond
    ``max_deformation`` invalid."""
    pred, status, _ = statuses(material, data, observables, method, max_deformation)
    excess = None if max_deformation is None else hertz_excess(material, data, max_deformation)
    return weighted(pred, status == 0, data, excess)


def prior_residuals(log_values, base):
    """The priors' residuals (log p - log p0) / s per parameter, 0 where a parameter has none:
    ``log_values`` (n,) over PRIOR_NAMES, base["prior"] = {"mean": log p0 (n,), "weight": 1 / s
    (n,), 0 where none}. A log-normal prior on p with median p0 and log-standard deviation s is a
    Gaussian residual in log p."""
    w = base["prior"]["weight"]
    return jnp.where(
        w > 0,
        w * (jnp.where(jnp.isfinite(log_values), log_values, 0.0) - base["prior"]["mean"]),
        0.0,
    )
