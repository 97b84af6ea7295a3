"""Public entry points: ``simulate`` and ``trajectory``."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import _domain
from ._material import Material
from ._method.closed_form import ClosedForm
from ._rate import impact_frequency
from ._result import SOLVER_STATUSES, Rebound, Status, Trajectory
from ._scene import Scene


def simulate(
    material: Material,
    scene: Scene,
    method=None,
    *,
    tangential: bool | None = None,
    throw: bool = True,
) -> Rebound:
    """Simulate one impact (or a broadcast batch) and return its ``Rebound``.

    Args:
        material: ``Material`` [Pa, Pa, Pa, Pa, -, -], or a rate model (``KelvinVoigt``, ``Zener``,
            ``FractionalZener``, ``Prony``), evaluated at the self-consistent frequency omega* of
            Eq. (78) (``Rebound.omega_eval``); the domain is checked at omega*. scene: ``Scene`` [m,
            kg, m/s, m/s, rad/s].
        method: ``ClosedForm()`` (default, the paper's closed form) or ``Numerical(...)``.
        tangential: compute the tangential model (Eqs. 45-74). ``None``: skip it only when the
            scene's v_tangential and spin are concretely zero, in which case its outputs are exactly
            0 anyway. ``False`` never traces it and fills its fields with 0.
        throw: in an eager call with concrete values, raise ``ValueError`` for inputs outside the
            domain (naming the parameter, its value and the bound) and warn for x_m / R > 0.1. Under
            jit/vmap nothing is raised: read ``valid`` and ``status`` instead.
    """
    method = ClosedForm() if method is None else method
    if tangential is None:
        tangential = not _domain.concretely_zero(scene.v_tangential, scene.spin)
    try:
        hash(method)
    except TypeError:  # a method jit cannot key its cache on: op by op
        result, at_omega = _rebound.__wrapped__(material, scene, method, bool(tangential))
    else:
        result, at_omega = _rebound(material, scene, method, bool(tangential))
    material = material if at_omega is None else at_omega
    if throw and _domain.is_concrete(material, scene, result):
        _raise_if_sliding(material, result, method)
        _raise_if_failed(material, scene, result.status, result.deformation_ratio)
        _domain.warn_large_deformation(result.deformation_ratio)
    return result


@functools.partial(jax.jit, static_argnames=("method", "tangential"))
def _rebound(material, scene, method, tangential: bool) -> Rebound:
    """``simulate``'s model, compiled once per method, tangential flag and input shapes and dtypes
    (inlined under an outer jit or vmap). Run op by op, every eager call traced and compiled the
    slip check's loops anew (``benchmarks/bench_forward.py``, eager rows). A rate model is evaluated
    at the self-consistent frequency of Eq. (78) first. Returns the ``Rebound`` and the rate model's
    ``Material`` there (None for a constant ``Material``)."""
    if not material.rate_dependent:
        return _domain.finite_or_flagged(method.simulate(material, scene, tangential)), None
    omega = impact_frequency(material, scene)
    at_omega = material.at(omega)
    result = method.simulate(at_omega, scene, tangential)
    result = dataclasses.replace(result, omega_eval=jnp.broadcast_to(omega, result.omega_x.shape))
    return _domain.finite_or_flagged(result), at_omega


def _raise_if_sliding(material, result: Rebound, method) -> None:
    """SolverError naming mu, friction_required and the remedy for the first Status.SLIDING
    entry."""
    status = np.asarray(result.status)
    bad = status == int(Status.SLIDING)
    if not bad.any():
        return
    idx = tuple(int(i) for i in np.argwhere(bad)[0]) if bad.ndim else ()
    mu = np.broadcast_to(np.asarray(material.friction), status.shape)[idx]
    need = np.asarray(result.friction_required)[idx]
    where = f" at index {idx if len(idx) > 1 else idx[0]}" if idx else ""
    count = f" ({int(bad.sum())} of {bad.size} entries)" if bad.size > 1 else ""
    raise _domain.SolverError(
        f"SLIDING: friction = {float(mu):.6g}{where} is below friction_required = "
        f"{float(need):.6g}: the no-slip "
        f"solution of {type(method).__name__} slides{count}. Use method=Numerical(), which "
        "integrates the "
        "stick-slip motion (or throw=False to read the no-slip values, flagged invalid)"
    )


def trajectory(
    material: Material, scene: Scene, t, method=None, *, throw: bool = True
) -> Trajectory:
    """Displacements and velocities at times ``t`` [s] (Eqs. 34, 35, 69-74), 0 <= t <= contact_time.

    ``t`` broadcasts against the parameters: a scalar scene with a vector ``t`` gives a time series.
    """
    method = ClosedForm() if method is None else method
    result = method.trajectory(material, scene, t)
    if throw and _domain.is_concrete(material, scene, result):
        _raise_if_failed(material, scene, result.status, np.nan)
    return result


def _raise_if_failed(material, scene, status, ratio) -> None:
    status = np.asarray(status)
    domain_codes = [int(s) for s in Status if s not in SOLVER_STATUSES]
    in_domain = np.isin(status, domain_codes)
    if np.any(in_domain & (status != 0)):
        _domain.raise_for_status(material, scene, np.where(in_domain, status, 0), ratio)
    if np.any(status != 0):
        code = Status(int(status[status != 0].flat[0]))
        raise _domain.SolverError(
            f"{code.name}: {code.message} ({int((status != 0).sum())} entries)"
        )
