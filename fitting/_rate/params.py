"""Parameterization of a rate-dependent material model for the fit: an unconstrained z onto each
model's domain.

Each free parameter of the model (``model.parameter_names``) gets slots of z:
  alpha_*: alpha = sigmoid(z), in (0, 1);
  *_unrelaxed: E_u = E_r + e^z, above the relaxed modulus;
  *_weights (Prony): E_i = e^(z_i), one slot per relaxation time;
  k_p: lo (hi / lo)^sigmoid(z) within ``k_p_bounds`` ((0.5, 4) by default, as the constant fit's),
      or e^z where they are None;
  every other parameter: e^z, > 0.
``taus`` (Prony) are given, never fitted; k_h is 1 unless fixed. ``fixed`` holds the rest.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

import viscoimpact_jax as vi

from .._problem.errors import FitInputError
from .._problem.transforms import K_P_BOUNDS, check_k_p_bounds

MODELS = {
    "constant": vi.Material,
    "kelvin-voigt": vi.KelvinVoigt,
    "zener": vi.Zener,
    "fractional-zener": vi.FractionalZener,
    "prony": vi.Prony,
}


def model_name(model) -> str:
    """The CLI and JSON name of a model class (``MODELS``)."""
    return next(k for k, v in MODELS.items() if v is model)


def _kind(name, k_p_bounds=None) -> str:
    if name == "k_p" and k_p_bounds is not None:
        return "bounded"
    if name.startswith("alpha_"):
        return "fraction"
    if name.endswith("_unrelaxed"):
        return "above"
    return "positive"


@dataclasses.dataclass(frozen=True)
class RateParameterization:
    """Which parameters of ``model`` are free, and how z maps onto them. Hashable (a jit static
    argument).

    slots: (name, index) per slot of z, index the position in a vector parameter (Prony weights) or
        -1;
    fixed: (name, value) of the fixed ones, a vector as a tuple (the value None after ``split``)."""

    model: type
    tie_poisson: float | None
    fixed: tuple
    slots: tuple
    k_p_bounds: tuple | None = K_P_BOUNDS

    @classmethod
    def build(
        cls, model, fix=None, tie_poisson=None, k_p_bounds=K_P_BOUNDS
    ) -> "RateParameterization":
        fix = dict(fix or {})
        k_p_bounds = check_k_p_bounds(k_p_bounds)
        names = model.parameter_names(tie_poisson)
        unknown = set(fix) - set(names)
        if unknown:
            raise FitInputError(
                f"cannot fix {sorted(unknown)} for {model.__name__}: its parameters are "
                f"{', '.join(names)}"
            )
        if "taus" in names and "taus" not in fix:
            raise FitInputError("a Prony fit needs its relaxation times: fix={'taus': [...]} [s]")
        fix.setdefault("k_h", 1.0)
        if tie_poisson is not None and not (-1.0 < tie_poisson <= 0.5):
            raise FitInputError(f"tie_poisson = {tie_poisson} must lie in (-1, 0.5]")
        n_vec = len(fix["taus"]) if "taus" in fix else 0
        slots = []
        for n in names:
            if n in fix:
                continue
            slots += [(n, i) for i in range(n_vec)] if n.endswith("_weights") else [(n, -1)]
        frozen = tuple(
            (k, tuple(float(x) for x in np.ravel(v)) if np.ndim(v) else float(v))
            for k, v in sorted(fix.items())
        )
        return cls(model, tie_poisson, frozen, tuple(slots), k_p_bounds)

    def split(self) -> tuple["RateParameterization", dict]:
        """(this parameterization with every fixed value replaced by None, those values as arrays):
        the first is the programs' static argument, the second goes into their data as
        ``data["fixed"]``, so that a fit with other fixed values (another data set's held shear
        moduli, other relaxation times) runs the programs already compiled."""
        values = {n: np.asarray(v, float) for n, v in self.fixed}
        return dataclasses.replace(self, fixed=tuple((n, None) for n, _ in self.fixed)), values

    @property
    def free(self) -> tuple:
        """The free parameters, a vector's entries as name[i]."""
        return tuple(n if i < 0 else f"{n}[{i}]" for n, i in self.slots)

    def values(self, z, fixed=None) -> dict:
        """name -> value of every model parameter at z (vectors as arrays); ``fixed``: the values
        that ``split`` took out (None where this parameterization holds them)."""
        dtype = z.dtype
        out = {n: jnp.asarray(fixed[n] if v is None else v, dtype) for n, v in self.fixed}
        raw = {}
        for j, (n, i) in enumerate(self.slots):
            raw.setdefault(n, []).append(z[j])
        for n, zs in raw.items():
            if n.endswith("_weights"):
                out[n] = jnp.exp(jnp.stack(zs))
            elif _kind(n, self.k_p_bounds) == "bounded":
                a, b = (math.log(v) for v in self.k_p_bounds)
                out[n] = jnp.exp(a + (b - a) * jax.nn.sigmoid(zs[0]))
            elif _kind(n) == "fraction":
                out[n] = jax.nn.sigmoid(zs[0])
            elif _kind(n) == "positive":
                out[n] = jnp.exp(zs[0])
        for n, zs in raw.items():  # after the relaxed moduli they sit above
            if _kind(n) == "above":
                out[n] = out[n.replace("_unrelaxed", "_relaxed")] + jnp.exp(zs[0])
        return out

    def model_at(self, z, fixed=None):
        """The model instance at z (``values``)."""
        return self.model(**self.values(z, fixed), tie_poisson=self.tie_poisson)

    def flat_values(self, z, fixed=None):
        """The free parameters' values at z, in ``free`` order, (k,) (``values``)."""
        v = self.values(z, fixed)
        return jnp.stack([v[n] if i < 0 else v[n][i] for n, i in self.slots])

    def z_from(self, params: dict) -> np.ndarray:
        """z for given values of the free parameters (each clipped into its open domain)."""
        z = []
        for n, i in self.slots:
            v = float(np.ravel(params[n])[i]) if i >= 0 else float(params[n])
            if _kind(n, self.k_p_bounds) == "bounded":
                a, b = (math.log(x) for x in self.k_p_bounds)
                u = min(max((math.log(v) - a) / (b - a), 1e-3), 1 - 1e-3)
                z.append(math.log(u / (1 - u)))
            elif _kind(n) == "fraction":
                u = min(max(v, 1e-3), 1 - 1e-3)
                z.append(math.log(u / (1 - u)))
            elif _kind(n) == "above":
                relaxed = params.get(
                    n.replace("_unrelaxed", "_relaxed"),
                    dict(self.fixed).get(n.replace("_unrelaxed", "_relaxed")),
                )
                z.append(math.log(max(v - float(relaxed), 1e-3 * float(relaxed))))
            else:
                z.append(math.log(max(v, 1e-300)))
        return np.asarray(z)
