"""Weighted residuals of the forward model against the observed columns."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import viscoimpact_jax as vi
from viscoimpact_jax._factored import factored_observables, scene_factors

TANGENTIAL_OBSERVABLES = ("v_tangential_exit", "spin_exit")


def pack_data(impacts, observables) -> dict:
    """``host_data`` on the device: one ``jax.device_put``."""
    return jax.device_put(host_data(impacts, observables))


def host_data(impacts, observables) -> dict:
    """Arrays for the jitted loss, on the host: scene fields, their closed-form factors, observations
    (n_obs x n_rows, one row per observable), mask, scales.

    Where a sigma is given the residual is (pred - obs) / sigma; elsewhere the column's RMS is the scale,
    so each observable counts by its relative error, and the covariance scales each such observable by its
    own residual variance (``fitting._fit``).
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
    R, m, V, Vy, w = (np.asarray(v, dtype) for v in (impacts.radius, impacts.mass, impacts.v_normal,
                                                      impacts.v_tangential, impacts.spin))
    # on the host (moved by pack_data with one device_put): no compiled program (a jitted unpacking cost 0.2 s
    # of XLA compile per observable set in a cold CLI run)
    return {"radius": R, "mass": m, "v_normal": V, "v_tangential": Vy, "spin": w,
            "factors": scene_factors(R, m, V, Vy, w, xp=np),
            "obs": np.where(mask, obs, 0.0).astype(dtype), "mask": mask, "scale": scale.astype(dtype)}


def statuses(material, data, observables, method):
    """Model values (a tuple: one (n_rows,) array per observable) and ``Status`` codes (n_rows,). The closed form
    runs on the precomputed scene factors (``viscoimpact_jax._factored``); other methods through ``simulate``.
    Kept apart, not stacked: stacking the forward-mode tangents tripled the cost of the normal equations
    (docs/architecture.md, "Measured design choices")."""
    if method.scene_factored:
        m = material
        out, status = factored_observables(m.E_storage, m.E_loss, m.G_storage, m.G_loss, m.k_p, m.k_h,
                                           data["factors"], outputs=observables, return_status=True)
        return tuple(out[o] for o in observables), status
    r = simulated(material, data, observables, method)
    return tuple(getattr(r, o) for o in observables), r.status


def simulated(material, data, observables, method) -> vi.Rebound:
    """``simulate`` on the packed scenes (any material, rate models included), tracing the tangential model
    only when an observable needs it."""
    scene = vi.Scene(data["radius"], data["mass"], data["v_normal"], data["v_tangential"], data["spin"])
    tangential = any(o in TANGENTIAL_OBSERVABLES for o in observables)
    return vi.simulate(material, scene, method=method, tangential=tangential, throw=False)


INVALID_RESIDUAL = 1e3  # the weighted residual of each observed value of a row outside the domain


def weighted(pred, valid, data):
    """(pred - obs) / scale where observed and valid, 0 where not observed: a tuple of (n_rows,) arrays, one
    per observable.

    A row that is invalid at this point (outside the domain, or a solver status) is never compared with the
    data: its predictions are fillers. Each of its observed values contributes INVALID_RESIDUAL instead, a
    constant wall. Any step that makes a row invalid raises the loss by far more than the residuals of valid
    rows could lower it, so the optimisers (which accept only steps that lower the loss) stay in the domain,
    and the grid of the globalisation never picks such a point while a valid one exists."""
    return tuple(jnp.where(data["mask"][j], jnp.where(valid, (p - data["obs"][j]) / data["scale"][j],
                                                      INVALID_RESIDUAL), 0.0) for j, p in enumerate(pred))


def residuals(material, data, observables, method):
    """Weighted residuals of the model for ``material`` (see ``weighted``)."""
    pred, status = statuses(material, data, observables, method)
    return weighted(pred, status == 0, data)
