"""Sensitivity queries: d output / d parameter for every Material and Scene field, in forward
mode."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import _domain
from ._material import MATERIAL_FIELDS, Material
from ._method.closed_form import ClosedForm
from ._numerics import value_and_jacfwd
from ._rate import constant_material_only
from ._result import TANGENTIAL_FIELDS, Rebound
from ._scene import SCENE_FIELDS, Scene
from ._simulate import _raise_if_failed

PARAMETERS = MATERIAL_FIELDS + SCENE_FIELDS
DEFAULT_OUTPUTS = ("restitution", "contact_time", "v_tangential_exit")
TANGENTIAL_OUTPUTS = frozenset(TANGENTIAL_FIELDS)
FLOAT_FIELDS = tuple(
    f.name
    for f in dataclasses.fields(Rebound)
    if f.name not in ("valid", "status", "small_deformation")
)


def check_outputs(outputs) -> tuple[str, ...]:
    """The requested outputs as a tuple, each a floating Rebound field; ValueError names any
    other."""
    outputs = (outputs,) if isinstance(outputs, str) else tuple(outputs)
    bad = [o for o in outputs if o not in FLOAT_FIELDS]
    if bad or not outputs:
        raise ValueError(
            f"unknown output(s) {bad or outputs!r}; choose from {', '.join(FLOAT_FIELDS)}"
        )
    return outputs


def needs_tangential(outputs, scene) -> bool:
    """Static: trace Eqs. (45)-(74) only if a tangential output is asked for and the scene can move
    sideways."""
    return bool(TANGENTIAL_OUTPUTS.intersection(outputs)) and not _domain.concretely_zero(
        scene.v_tangential, scene.spin
    )


@dataclasses.dataclass(frozen=True)
class Sensitivity:
    """d output / d parameter at each scene: elasticities d ln out / d ln p when ``relative``.

    values: output -> array (batch shape). derivatives: output -> parameter -> array (batch shape).
    valid, status: as in Rebound (derivatives of invalid entries are 0). Elasticities are 0 for a
    parameter that is exactly 0 (the limit p * d out / d p -> 0) and NaN where the output itself is
    exactly 0 (a relative change of 0 is undefined); relative=False gives plain derivatives [output
    unit / parameter unit] with no such cases.
    """

    outputs: tuple
    parameters: tuple
    values: dict
    derivatives: dict
    relative: bool
    valid: np.ndarray
    status: np.ndarray

    def to_frame(self):
        """pandas DataFrame, one row per (scene, output), columns: value, then one per parameter."""
        shape = np.shape(self.valid)
        n = int(np.prod(shape)) if shape else 1
        rows = []
        for i in range(n):
            for o in self.outputs:
                row = {"scene": i, "output": o, "value": float(np.ravel(self.values[o])[i])}
                row.update({p: float(np.ravel(self.derivatives[o][p])[i]) for p in self.parameters})
                rows.append(row)
        # pandas for this table only: imported at the top, every process would pay for its import
        import pandas as pd

        return pd.DataFrame(rows).set_index(["scene", "output"])


@functools.partial(jax.jit, static_argnames=("outputs", "method", "tangential", "no_slip"))
def _values_and_jacobian(X, *, outputs, method, tangential, no_slip=False):
    """X: (n, 12) rows of Material + Scene fields -> values (n, k), jacobian (n, k, 12), valid,
    status.
    no_slip: every friction is inf, so the method's no-slip path runs (the friction column is 0)."""
    nm = len(MATERIAL_FIELDS)

    def one(x):
        fields = list(x[:nm])
        if no_slip:
            fields[MATERIAL_FIELDS.index("friction")] = None
        r = method.simulate(Material(*fields), Scene(*x[nm:]), tangential)
        return jnp.stack([getattr(r, o) for o in outputs]), (r.valid, r.status)

    def with_jac(x):
        (y, aux), J = value_and_jacfwd(one, x, has_aux=True)
        return y, J, aux

    y, J, (valid, status) = jax.vmap(with_jac)(X)
    return y, J, valid, status


def sensitivity(
    material: Material,
    scene: Scene,
    outputs=DEFAULT_OUTPUTS,
    method=None,
    relative: bool = True,
    *,
    throw: bool = True,
) -> Sensitivity:
    """Derivatives of ``outputs`` w.r.t. every Material field [Pa, -] and Scene field [m, kg, m/s,
    rad/s].

    Forward mode (jax.jacfwd, 12 directions; d/d friction is 0 where friction is inf, the no-slip
    model), batched over the broadcast shape of the inputs. relative=True gives log-log elasticities
    d ln out / d ln p [-]. method: ClosedForm() (default) or Numerical(mode="forward"). throw: eager
    calls raise ValueError for inputs outside the domain.
    """
    constant_material_only(material, "sensitivity")
    outputs = check_outputs(outputs)
    method = ClosedForm() if method is None else method
    if not method.forward_mode:
        method = dataclasses.replace(method, mode="forward")
    material, scene = _domain.as_arrays(material, scene)
    leaves = [
        jnp.inf if getattr(material, f) is None else getattr(material, f) for f in MATERIAL_FIELDS
    ]
    leaves += [getattr(scene, f) for f in SCENE_FIELDS]
    shape = jnp.broadcast_shapes(*(jnp.shape(v) for v in leaves))
    X = jnp.stack([jnp.broadcast_to(v, shape).reshape(-1) for v in leaves], axis=1)
    no_slip = _domain.concretely_inf(material.friction)
    if no_slip:  # a finite stand-in keeps the column of inf out of the arithmetic
        X = X.at[:, MATERIAL_FIELDS.index("friction")].set(1.0)
    y, J, valid, status = _values_and_jacobian(
        X,
        outputs=outputs,
        method=method,
        tangential=needs_tangential(outputs, scene),
        no_slip=no_slip,
    )
    if no_slip:
        X = X.at[:, MATERIAL_FIELDS.index("friction")].set(jnp.inf)
    if throw and _domain.is_concrete(material, scene):
        _raise_if_failed(material, scene, np.asarray(status).reshape(shape), np.nan)
    if relative:
        with np.errstate(divide="ignore", invalid="ignore"):
            Jn, Xn, yn = np.asarray(J), np.asarray(X), np.asarray(y)
            E = Jn * Xn[:, None, :] / yn[:, :, None]
            # inf: friction, no slip
            E = np.where((Xn[:, None, :] == 0) | np.isinf(Xn[:, None, :]), 0.0, E)
            E = np.where(yn[:, :, None] == 0, np.nan, E)
        J = E
    J = np.asarray(J)
    y = np.asarray(y)
    values = {o: y[:, i].reshape(shape) for i, o in enumerate(outputs)}
    derivs = {
        o: {p: J[:, i, j].reshape(shape) for j, p in enumerate(PARAMETERS)}
        for i, o in enumerate(outputs)
    }
    return Sensitivity(
        outputs,
        PARAMETERS,
        values,
        derivs,
        relative,
        np.asarray(valid).reshape(shape),
        np.asarray(status).reshape(shape),
    )
