"""Validity domain of the model (Eqs. 79, 83, and q_xm > 0), status flags and eager errors.

Under jit, entries outside the domain are replaced by the paper's worked example before any physics
is evaluated (so their outputs are finite filler values and their gradients are zero), and flagged
through ``Rebound.valid`` / ``Rebound.status``. Eager calls with concrete values raise
``ValueError`` instead.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from ._material import MATERIAL_FIELDS, Material
from ._result import Status
from ._scene import SCENE_FIELDS, Scene

# The worked example of section 5 (docs/model.md B): the filler for entries outside the domain.
_REFERENCE = {
    "E_storage": 2e6,
    "E_loss": 4e5,
    "G_storage": 2e6 / 3.0,
    "G_loss": 2e6 / 15.0,
    "k_p": math.sqrt(2.0),
    "k_h": 1.0,
    "friction": math.inf,
    "radius": 0.01,
    "mass": 4.0 / 3.0 * math.pi * 0.01**3 * 7800.0,
    "v_normal": 1.0,
    "v_tangential": 1.0,
    "spin": 0.0,
}

SMALL_DEFORMATION_LIMIT = (
    0.1  # x_m / R above which the paper's small-deformation premise is stretched
)

# The magnitudes within which the model's arithmetic stays finite in each precision (powers up to
# V0x^2 and quotients of several fields): every positive field, and |v_tangential|, |spin|, k_h,
# E'', G'' and a finite friction, at most RANGES[dtype][1], and the positive fields at least
# RANGES[dtype][0]. Beyond them the entry is Status.OUT_OF_RANGE; a result that overflows inside
# them is Status.NONFINITE_RESULT (``finite_or_flagged``).
RANGES = {"float64": (1e-150, 1e150), "float32": (1e-30, 1e30)}
UNSUPPORTED_DTYPES = ("float16", "bfloat16")


def as_arrays(material: Material, scene: Scene) -> tuple[Material, Scene]:
    """Cast every field to one floating dtype (the promotion of the inputs; Python floats are
    weak)."""
    leaves = [getattr(material, f) for f in MATERIAL_FIELDS if getattr(material, f) is not None]
    leaves += [getattr(scene, f) for f in SCENE_FIELDS]
    dtype = jnp.result_type(*leaves, 1.0)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    if jnp.dtype(dtype).name in UNSUPPORTED_DTYPES:
        raise TypeError(
            f"{jnp.dtype(dtype).name} inputs are not supported: the model's arithmetic overflows "
            "in "
            "them (V0x^2 and the moduli alone leave float16's range); use float32 or float64"
        )

    def cast(v):
        return jnp.asarray(v, dtype=dtype)

    return jax.tree_util.tree_map(cast, material), jax.tree_util.tree_map(cast, scene)


def input_status(material: Material, scene: Scene):
    """Status code of each entry from the inputs alone (finite, signs, Eqs. 79 and 83)."""
    m, s = material, scene
    leaves = [getattr(m, f) for f in MATERIAL_FIELDS if f != "friction"] + [
        getattr(s, f) for f in SCENE_FIELDS
    ]
    # an array: ~ of a Python bool is an int
    mu = jnp.asarray(jnp.inf if m.friction is None else m.friction)
    finite = functools.reduce(jnp.logical_and, [jnp.isfinite(v) for v in leaves]) & ~jnp.isnan(mu)
    positive = functools.reduce(
        jnp.logical_and,
        [
            m.E_storage > 0,
            m.G_storage > 0,
            m.k_p > 0,
            s.radius > 0,
            s.mass > 0,
            s.v_normal > 0,
            m.E_loss >= 0,
            m.G_loss >= 0,
            m.k_h >= 0,
            ~(mu < 0),
        ],
    )
    lo, hi = range_of(jnp.result_type(m.E_storage, s.v_normal))
    bounded = [
        m.E_storage,
        m.G_storage,
        m.k_p,
        s.radius,
        s.mass,
        s.v_normal,
        m.E_loss,
        m.G_loss,
        m.k_h,
        jnp.abs(s.v_tangential),
        jnp.abs(s.spin),
        jnp.where(mu < jnp.inf, mu, 0.0),
    ]
    in_range = functools.reduce(jnp.logical_and, [v <= hi for v in bounded]) & functools.reduce(
        jnp.logical_and,
        [v >= lo for v in (m.E_storage, m.G_storage, m.k_p, s.radius, s.mass, s.v_normal)],
    )
    # Compare through the quotient so that the status agrees with ``Material.tan_E`` exactly.
    tan_E_ok = 3.0 * (m.E_loss / jnp.where(m.E_storage > 0, m.E_storage, 1.0)) < 1.0  # Eq. (79)
    tan_G_ok = m.G_loss / jnp.where(m.G_storage > 0, m.G_storage, 1.0) < 1.0  # Eq. (83)
    status = jnp.where(~tan_G_ok, int(Status.TAN_G_OUT_OF_DOMAIN), int(Status.SUCCESSFUL))
    status = jnp.where(~tan_E_ok, int(Status.TAN_E_OUT_OF_DOMAIN), status)
    status = jnp.where(~in_range, int(Status.OUT_OF_RANGE), status)
    status = jnp.where(~positive, int(Status.NONPOSITIVE_INPUT), status)
    status = jnp.where(~finite, int(Status.NONFINITE_INPUT), status)
    return status.astype(jnp.int32)


_POSITIVE_FIELDS = ("E_storage", "G_storage", "k_p", "radius", "mass", "v_normal")
_NONNEGATIVE_FIELDS = ("E_loss", "G_loss", "k_h")


def range_of(dtype) -> tuple[float, float]:
    """RANGES of a floating dtype (float64's for any wider one)."""
    return RANGES["float32"] if jnp.dtype(dtype).itemsize <= 4 else RANGES["float64"]


def finite_outputs(out: dict, valid, status) -> dict:
    """``out`` (name -> values) with "valid" and "status": an entry with a non-finite value is
    Status.NONFINITE_RESULT and invalid, and every non-finite value 0 (``finite_or_flagged``, for
    the outputs a batch keeps). friction_required may be +inf."""
    fine = {
        k: jnp.isfinite(v) | ((k == "friction_required") & (v == jnp.inf)) for k, v in out.items()
    }
    ok = functools.reduce(jnp.logical_and, fine.values(), jnp.ones_like(valid))
    cleaned = {k: jnp.where(fine[k], v, jnp.zeros_like(v)) for k, v in out.items()}
    cleaned["valid"] = valid & ok
    cleaned["status"] = jnp.where(ok | (status != 0), status, int(Status.NONFINITE_RESULT)).astype(
        status.dtype
    )
    return cleaned


def finite_or_flagged(result):
    """``result`` (a ``Rebound``) with every entry whose outputs are not all finite flagged
    Status.NONFINITE_RESULT (invalid), and every non-finite float value 0: neither NaN nor inf is
    ever valid or a filler. friction_required may be +inf (F_n vanishing before F_t)."""
    fields = {f.name: getattr(result, f.name) for f in dataclasses.fields(result)}
    floats = {k: v for k, v in fields.items() if jnp.issubdtype(jnp.result_type(v), jnp.floating)}
    ok = functools.reduce(
        jnp.logical_and,
        [
            jnp.isfinite(v) | ((k == "friction_required") & (v == jnp.inf))
            for k, v in floats.items()
        ],
    )
    out = {
        k: jnp.where(
            jnp.isfinite(v) | ((k == "friction_required") & (v == jnp.inf)), v, jnp.zeros_like(v)
        )
        for k, v in floats.items()
    }
    status = jnp.where(ok | (fields["status"] != 0), fields["status"], int(Status.NONFINITE_RESULT))
    return dataclasses.replace(
        result, **out, status=status.astype(fields["status"].dtype), valid=fields["valid"] & ok
    )


def sanitize(material: Material, scene: Scene) -> tuple[Material, Scene]:
    """Valid, finite stand-ins for invalid fields, field by field (so each reads one or two inputs).

    A non-finite or non-positive E', G', k_p, R, m or V0x becomes its value in the worked example; a
    non-finite or negative E'', G'', k_h becomes 0, and so does an E'' or G'' beyond Eqs. (79),
    (83). The stand-ins only keep the arithmetic (values and gradients) finite; the outputs of such
    entries are finite filler values, flagged by the status. Field by field, because a shared
    validity mask is fused into, and recomputed by, every consumer: it made the closed form 1.5x
    slower (bench_forward.py).
    """

    def clean(name, v):
        lo, hi = range_of(v.dtype)
        # +inf (no slip) is valid; NaN, negative or beyond the range becomes +inf
        if name == "friction":
            return jnp.where(
                (v >= 0) & ((v <= hi) | (v == jnp.inf)), v, jnp.asarray(math.inf, dtype=v.dtype)
            )
        finite = jnp.isfinite(v) & (jnp.abs(v) <= hi)
        if name in _POSITIVE_FIELDS:
            return jnp.where(finite & (v >= lo), v, jnp.asarray(_REFERENCE[name], dtype=v.dtype))
        if name in _NONNEGATIVE_FIELDS:
            return jnp.where(finite & (v >= 0), v, jnp.zeros_like(v))
        return jnp.where(finite, v, jnp.zeros_like(v))

    m = {
        f: None if getattr(material, f) is None else clean(f, getattr(material, f))
        for f in MATERIAL_FIELDS
    }
    s = {f: clean(f, getattr(scene, f)) for f in SCENE_FIELDS}
    m["E_loss"] = jnp.where(
        3.0 * m["E_loss"] < m["E_storage"], m["E_loss"], jnp.zeros_like(m["E_loss"])
    )
    m["G_loss"] = jnp.where(m["G_loss"] < m["G_storage"], m["G_loss"], jnp.zeros_like(m["G_loss"]))
    return Material(**m), Scene(**s)


def is_concrete(*trees) -> bool:
    """True when no leaf is a tracer (an eager call with concrete values)."""
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(trees))


def concretely_zero(*values) -> bool:
    """True when every value is concrete and exactly zero (used to skip the tangential model)."""
    if not is_concrete(values):
        return False
    return all(bool(np.all(np.asarray(v) == 0)) for v in values)


def concretely_inf(value) -> bool:
    """True when the value is concrete and +inf everywhere (the default friction: no slip)."""
    if value is None:
        return True
    if not is_concrete(value):
        return False
    return bool(np.all(np.isposinf(np.asarray(value))))


def _first_bad(mask) -> tuple[tuple[int, ...], str]:
    idx = tuple(int(i) for i in np.argwhere(mask)[0]) if mask.ndim else ()
    return idx, (f" at index {idx if len(idx) > 1 else idx[0]}" if idx else "")


def _value(arr, idx):
    a = np.asarray(arr)
    return a[idx] if a.ndim else a.item()


def raise_for_status(material: Material, scene: Scene, status, deformation_ratio) -> None:
    """Raise ``DomainError`` naming the parameter, its value and the bound for the first invalid
    entry."""
    status = np.asarray(status)
    bad = status != int(Status.SUCCESSFUL)
    if not bad.any():
        return
    idx, where = _first_bad(bad)
    code = Status(int(status[idx] if status.ndim else status))
    shape = status.shape

    def get(obj, name):
        v = getattr(obj, name)
        return _value(np.broadcast_to(np.asarray(math.inf if v is None else v), shape), idx)

    n_bad = int(bad.sum())
    suffix = f" ({n_bad} of {bad.size} entries invalid)" if bad.size > 1 else ""
    if code == Status.NONFINITE_INPUT:
        for obj, names in ((material, MATERIAL_FIELDS), (scene, SCENE_FIELDS)):
            for name in names:
                v = get(obj, name)
                if np.isnan(v) or (name != "friction" and not np.isfinite(v)):
                    raise DomainError(f"{name} = {v}{where} must be finite{suffix}")
    if code == Status.NONPOSITIVE_INPUT:
        strict = {"E_storage", "G_storage", "k_p", "radius", "mass", "v_normal"}
        for obj, names in ((material, MATERIAL_FIELDS), (scene, SCENE_FIELDS)):
            for name in names:
                v = get(obj, name)
                if name in strict and not v > 0:
                    raise DomainError(f"{name} = {v}{where} must be > 0{suffix}")
                if name in ("E_loss", "G_loss", "k_h", "friction") and not v >= 0:
                    raise DomainError(f"{name} = {v}{where} must be >= 0{suffix}")
        if get(material, "G_loss") == 0 and np.isfinite(get(material, "friction")):
            raise DomainError(
                f"G_loss = 0{where} must be > 0 with a finite friction: the stick-slip law of "
                f"Numerical needs shear damping (docs/model.md, 'Sliding'){suffix}"
            )
    if code == Status.OUT_OF_RANGE:
        lo, hi = range_of(np.asarray(get(material, "E_storage")).dtype)
        for obj, names in ((material, MATERIAL_FIELDS), (scene, SCENE_FIELDS)):
            for name in names:
                v = get(obj, name)
                if name == "friction" and v == math.inf:
                    continue
                low = lo if name in _POSITIVE_FIELDS else 0.0
                if not low <= abs(v) <= hi:
                    raise DomainError(
                        f"{name} = {v:g}{where} lies beyond the range {low:g}-{hi:g} in which the "
                        f"model's arithmetic stays finite in {np.asarray(v).dtype}{suffix}"
                    )
    if code == Status.TAN_E_OUT_OF_DOMAIN:
        tan = get(material, "E_loss") / get(material, "E_storage")
        raise DomainError(
            f"tan_E = E_loss / E_storage = {tan:.6g}{where} is outside the validity domain tan_E < "
            "1/3 "
            f"(Eq. 79; beyond it the contact is plastic, Eq. 80){suffix}"
        )
    if code == Status.TAN_G_OUT_OF_DOMAIN:
        tan = get(material, "G_loss") / get(material, "G_storage")
        raise DomainError(
            f"tan_G = G_loss / G_storage = {tan:.6g}{where} is outside the validity domain tan_G < "
            "1 "
            f"(Eq. 83){suffix}"
        )
    if code == Status.DEFORMATION_TOO_LARGE:
        ratio = _value(np.broadcast_to(np.asarray(deformation_ratio), shape), idx)
        # callers without a Rebound pass NaN
        value = f" = {ratio:.6g}" if np.isfinite(ratio) else ""
        raise DomainError(
            f"max_compression / radius = x_m / R{value}{where} must be < 1.4 "
            f"(q_xm = P_xm (1 - 5 x_m / (7 R)) > 0, Eq. 57){suffix}"
        )
    raise DomainError(f"{code.name}{where}: {code.message}{suffix}")


def warn_large_deformation(deformation_ratio) -> None:
    ratio = np.asarray(deformation_ratio)
    if np.any(ratio > SMALL_DEFORMATION_LIMIT):
        warnings.warn(
            f"max_compression / radius = {float(np.max(ratio)):.3g} exceeds "
            f"{SMALL_DEFORMATION_LIMIT}: the "
            "paper's small-deformation premise is stretched (results are computed anyway; see "
            "Rebound.small_deformation)",
            LargeDeformationWarning,
            stacklevel=3,
        )


class DomainError(ValueError):
    """Inputs outside the model's validity domain; the message names the parameter, its value and
    the bound."""


class SolverError(RuntimeError):
    """A numerical method could not produce a valid result (a solver ``Status``, e.g.
    NO_SEPARATION)."""


class LargeDeformationWarning(UserWarning):
    """x_m / R > 0.1: outside the small-deformation premise of the paper, computed anyway."""
