"""Bounded parameterization: an unconstrained vector z maps onto the validity domain.

Slots of z (each present only when it is free):
  log_E: log E' [log Pa]     logit_tan_E: tan_E = (1/3) sigmoid(z) (Eq. 79)
  log_G: log G' [log Pa]     logit_tan_G: tan_G = sigmoid(z) (Eq. 83)
  logit_k_p: k_p = lo (hi / lo)^sigmoid(z) within ``k_p_bounds`` (lo, hi), (0.5, 4) by default;
  log_k_p: log k_p, where the bounds are None (unbounded)
  log_friction: log mu (only with ``fit_friction``; otherwise mu is fixed, inf by default)
Fixed values (``fix``) and the Poisson tie G' = E' / (2 (1 + nu)) remove slots; a fixed loss modulus
turns its pair around (S = L / tan). Every z maps to positive moduli with tan_E < 1/3 and tan_G < 1.

The fit's programs take a parameterization whose fixed values are data (``Parameterization.split``):
which parameters are fixed is static, their values travel in ``base["fixed"]``, so a fit with
another fixed value runs the programs already compiled. A fixed friction stays static: at inf (no
slip) the methods take another code path.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

import viscoimpact_jax as vi

from .errors import FitInputError

PARAMETERS = ("E_storage", "E_loss", "G_storage", "G_loss", "k_p", "friction")
FIXABLE = PARAMETERS + (
    "tan_E",
    "tan_G",
    "k_h",
)  # friction: the Coulomb mu, fixed at inf (no slip) by default
SLOTS = ("log_E", "logit_tan_E", "log_G", "logit_tan_G", "logit_k_p", "log_k_p", "log_friction")
# The plausible range of k_p (Hertz: 1; the paper's example: sqrt(2)): a bound through the transform
# by default. Outside it the data trade k_p against G' (Eq. 46) rather than measure it.
K_P_BOUNDS = (0.5, 4.0)
FRICTION_START = 0.3  # the start of a fitted mu without init
TAN_MAX = {"E": 1.0 / 3.0, "G": 1.0}
# fixed values that ``split`` moves into base
FIXED_AS_DATA = tuple(n for n in FIXABLE if n != "friction")


@dataclasses.dataclass(frozen=True)
class Parameterization:
    """Static description of which parameters are free and which fixed. Hashable (a jit static
    argument); the programs get it from ``split``, with the fixed values (friction's aside) moved
    into their data."""

    fixed: tuple[tuple[str, float], ...] = ()
    tie_poisson: float | None = None
    free: tuple[str, ...] = tuple(s for s in SLOTS if s != "log_k_p")  # free slots, in SLOTS order
    k_p_bounds: tuple[float, float] | None = K_P_BOUNDS  # (lo, hi) of a free k_p; None: unbounded

    @classmethod
    def build(
        cls, fix=None, tie_poisson=None, fit_friction=False, k_p_bounds=K_P_BOUNDS
    ) -> "Parameterization":
        fix = dict(fix or {})
        k_p_bounds = check_k_p_bounds(k_p_bounds)
        if fit_friction and "friction" in fix:
            raise FitInputError("friction cannot be both fixed and fitted (fit_friction)")
        for k, v in fix.items():
            if k not in FIXABLE:
                raise FitInputError(
                    f"cannot fix {k!r}: fixable parameters are {', '.join(FIXABLE)}"
                )
            if k == "friction" and isinstance(v, (int, float)) and v == math.inf:
                continue
            if (
                not (isinstance(v, (int, float)) and math.isfinite(v))
                or (v <= 0 and k not in ("E_loss", "G_loss", "tan_E", "tan_G", "k_h", "friction"))
                or v < 0
            ):
                raise FitInputError(
                    f"fixed {k} = {v!r} must be a finite number > 0 (>= 0 for loss moduli, "
                    "tangents, k_h "
                    "and friction; friction may also be inf)"
                )
        for S, L, T in (("E_storage", "E_loss", "tan_E"), ("G_storage", "G_loss", "tan_G")):
            # an elastic pair: tan = 0 whatever the storage modulus
            if fix.get(L) == 0 and T not in fix:
                del fix[L]
                fix[T] = 0.0
        if "tan_E" in fix and not fix["tan_E"] < 1 / 3:
            raise FitInputError(f"fixed tan_E = {fix['tan_E']} must be < 1/3 (Eq. 79)")
        if "tan_G" in fix and not fix["tan_G"] < 1:
            raise FitInputError(f"fixed tan_G = {fix['tan_G']} must be < 1 (Eq. 83)")
        for S, L, T in (("E_storage", "E_loss", "tan_E"), ("G_storage", "G_loss", "tan_G")):
            if sum(k in fix for k in (S, L, T)) > 2:
                raise FitInputError(f"fix at most two of {S}, {L}, {T}")
        if tie_poisson is not None:
            if not (-1.0 < tie_poisson <= 0.5):
                raise FitInputError(f"tie_poisson = {tie_poisson} must lie in (-1, 0.5]")
            if "G_storage" in fix:
                raise FitInputError(
                    "G_storage cannot be both fixed and tied to E_storage by tie_poisson"
                )
        free = []
        for pair, (S, L, T) in (
            ("E", ("E_storage", "E_loss", "tan_E")),
            ("G", ("G_storage", "G_loss", "tan_G")),
        ):
            storage_given = S in fix or (pair == "G" and tie_poisson is not None)
            if not storage_given and L not in fix and T not in fix:
                free += [f"log_{pair}", f"logit_tan_{pair}"]
            elif not storage_given and T in fix and L not in fix:
                free.append(f"log_{pair}")
            elif not storage_given and L in fix and T in fix:
                pass
            elif T not in fix and not (storage_given and L in fix):
                free.append(f"logit_tan_{pair}")
        if "k_p" not in fix:
            free.append("log_k_p" if k_p_bounds is None else "logit_k_p")
        if fit_friction:
            free.append("log_friction")
        free = tuple(s for s in SLOTS if s in free)
        return cls(tuple(sorted(fix.items())), tie_poisson, free, k_p_bounds)

    def with_free(self, free) -> "Parameterization":
        return dataclasses.replace(self, free=tuple(s for s in SLOTS if s in free))

    def moved(self, base=None) -> set:
        """The parameters that some free slot moves (``parameters``' structure, whatever the slots'
        values: a saturated logit at an optimum moves nothing to first order, but its parameter is
            fitted, not fixed).
        ``base``: where a split parameterization keeps its fixed values."""
        fix = self.fixed_dict if base is None else self.fixed_values(base)
        free, out = set(self.free), set()
        for pair, (S, L, T) in (
            ("E", ("E_storage", "E_loss", "tan_E")),
            ("G", ("G_storage", "G_loss", "tan_G")),
        ):
            log, logit = f"log_{pair}" in free, f"logit_tan_{pair}" in free
            tied = pair == "G" and self.tie_poisson is not None and "E_storage" in out
            if log or tied or (L in fix and logit):
                out.add(S)
            # L = tan S; 0: elastic
            if L not in fix and (logit or (S in out and float(fix.get(T, 1.0)) != 0)):
                out.add(L)
        out |= {"k_p"} if self.k_p_slot in free else set()
        out |= {"friction"} if "log_friction" in free else set()
        return out

    @property
    def fixed_dict(self) -> dict:
        """The fixed parameters and their values (None for a value that ``split`` moved into
        base)."""
        return dict(self.fixed)

    def split(self) -> tuple["Parameterization", dict]:
        """(this parameterization with the fixed values of FIXED_AS_DATA replaced by None, those
        values): the first is the programs' static argument, the second goes into their base as
        ``base["fixed"]``."""
        values = {n: float(v) for n, v in self.fixed if n in FIXED_AS_DATA and v is not None}
        fixed = tuple((n, None if n in values else v) for n, v in self.fixed)
        return dataclasses.replace(self, fixed=fixed), values

    def fixed_values(self, base: dict) -> dict:
        """The fixed parameters and their values, those of a split parameterization read from
        base["fixed"]."""
        return {n: base["fixed"][n] if v is None else v for n, v in self.fixed}

    # --- z <-> parameters
    # --------------------------------------------------------------------------

    def parameters(self, z, base: dict) -> dict:
        """Map the free slots ``z`` (and ``base`` values for slots not free) to the five parameters.
        Slots that base["hold"] holds (slot -> {"held": bool, "z": value},
        ``fitting._problem.hold``) keep their held values, whatever z says: their Jacobian columns
        are zero, so no solver moves them."""
        slot = {s: z[i] for i, s in enumerate(self.free)}
        if "hold" in base:
            slot = {
                s: jnp.where(base["hold"][s]["held"], base["hold"][s]["z"], v)
                for s, v in slot.items()
            }
        fix = self.fixed_values(base)
        out = {}
        for pair, (S, L, T) in (
            ("E", ("E_storage", "E_loss", "tan_E")),
            ("G", ("G_storage", "G_loss", "tan_G")),
        ):
            tan_max = TAN_MAX[pair]

            def get_slot(name, default):
                return slot[name] if name in slot else default

            if pair == "G" and self.tie_poisson is not None:
                storage = out["E_storage"] / (2.0 * (1.0 + self.tie_poisson))
            elif S in fix:
                storage = fix[S]
            else:
                storage = None
            if T in fix:
                tan = fix[T]
            elif L in fix and storage is not None:
                tan = fix[L] / storage
            else:
                tan = tan_max * jax.nn.sigmoid(
                    get_slot(f"logit_tan_{pair}", base[f"logit_tan_{pair}"])
                )
            if storage is None:
                storage = (
                    fix[L] / tan
                    if L in fix
                    else jnp.exp(get_slot(f"log_{pair}", base[f"log_{pair}"]))
                )
            out[S] = storage
            out[L] = fix[L] if L in fix else tan * storage
        out["k_p"] = (
            fix["k_p"]
            if "k_p" in fix
            else jnp.exp(self.log_k_p(slot.get(self.k_p_slot, base[self.k_p_slot])))
        )
        # a Python float unless fitted: at inf the methods take their no-slip path
        out["friction"] = (
            jnp.exp(slot["log_friction"])
            if "log_friction" in slot
            else float(fix.get("friction", math.inf))
        )
        return out

    @property
    def k_p_slot(self) -> str:
        """The slot of k_p: "logit_k_p" within ``k_p_bounds``, "log_k_p" without them."""
        return "log_k_p" if self.k_p_bounds is None else "logit_k_p"

    def log_k_p(self, u, xp=jnp):
        """log k_p at the k_p slot's value u (any array module ``xp``)."""
        if self.k_p_bounds is None:
            return u
        a, b = (math.log(v) for v in self.k_p_bounds)
        return a + (b - a) / (1.0 + xp.exp(-u))

    def k_p_slot_value(self, k_p) -> np.ndarray:
        """The k_p slot's value for k_p (host arrays), kept off the saturated ends of a bounded slot
        (a start at the bound has no gradient)."""
        log_k = np.log(np.asarray(k_p, float))
        if self.k_p_bounds is None:
            return log_k
        a, b = (math.log(v) for v in self.k_p_bounds)
        u = np.clip((log_k - a) / (b - a), 1e-3, 1.0 - 1e-3)
        return np.log(u / (1.0 - u))

    def k_p_on_host(self, z, base: dict) -> np.ndarray:
        """k_p [-] at every point of z (..., k) as ``parameters`` maps it, on the host (no compiled
        program)."""
        fix = self.fixed_values(base)
        slot = self.k_p_slot
        if "k_p" in fix:
            log_k_p = np.log(np.asarray(fix["k_p"], float))
        else:
            u = z[..., self.free.index(slot)] if slot in self.free else np.asarray(base[slot])
            log_k_p = self.log_k_p(np.asarray(u, float), np)
        return np.broadcast_to(np.exp(log_k_p), np.shape(z)[:-1])

    def material(self, z, base: dict, dtype=None) -> vi.Material:
        p = self.parameters(z, base)
        k_h = self.fixed_values(base).get("k_h", 1.0)
        cast = (lambda v: jnp.asarray(v, dtype)) if dtype is not None else jnp.asarray
        mu = p["friction"]
        # None: no slip
        friction = (None if mu == math.inf else mu) if isinstance(mu, float) else cast(mu)
        return vi.Material(*(cast(p[n]) for n in PARAMETERS[:5]), cast(k_h), friction)

    def all_slots_from_parameters(self, params: dict) -> dict:
        """Slot values (all five) for given parameter values (used for initial points)."""
        tE = params["E_loss"] / params["E_storage"]
        tG = params["G_loss"] / params["G_storage"]

        def logit(u):
            return math.log(u / (1.0 - u))

        # keep starts off the saturated ends of the sigmoid (a start at the bound has no gradient)
        def clip(u):
            return min(max(u, 1e-3), 0.95)

        return {
            "log_E": math.log(params["E_storage"]),
            "logit_tan_E": logit(clip(3.0 * tE)),
            "log_G": math.log(params["G_storage"]),
            "logit_tan_G": logit(clip(tG)),
            "log_k_p": math.log(params["k_p"]),
            "logit_k_p": float(self.k_p_slot_value(params["k_p"])) if self.k_p_bounds else 0.0,
            "log_friction": math.log(
                params["friction"]
                if 0 < params.get("friction", math.inf) < math.inf
                else FRICTION_START
            ),
        }


def check_k_p_bounds(bounds):
    """``bounds`` (lo, hi) of a fitted k_p as a tuple of floats, 0 < lo < hi < inf; None:
    unbounded."""
    if bounds is None:
        return None
    try:
        lo, hi = (float(v) for v in bounds)
    except (TypeError, ValueError):
        raise FitInputError(f"k_p bounds must be (low, high) or None, got {bounds!r}") from None
    if not (0 < lo < hi < math.inf):
        raise FitInputError(f"k_p bounds ({lo:g}, {hi:g}) must satisfy 0 < low < high < inf")
    return lo, hi
