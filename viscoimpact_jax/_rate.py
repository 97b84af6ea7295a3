"""Rate-dependent material models: complex moduli E*(omega) = E'(omega) + i E''(omega), and G*
alike.

The paper's moduli are the values at the impact's loading frequency (docs/rate.md). Each model here
is a pytree with ``.at(omega) -> Material``; ``impact_frequency`` finds the self-consistent omega* =
omega_x(model.at(omega*)) of Eq. (78), at which ``simulate`` evaluates it.

Shear has parameters of the same form as compression, or is tied by ``tie_poisson = nu``: G*(omega)
= E*(omega) / (2 (1 + nu)). k_p, k_h and the friction coefficient mu are constants. Every model
broadcasts like ``Material``.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from ._material import Material
from ._normal import frequency_ratio, max_compression, restitution_coefficient

# Safeguarded Newton in u = log omega: a Newton step where it stays inside the bracket, else
# bisection. The root lies within the range of the map u -> log omega_x(model.at(e^u)), which spans
# 0.4 log(E_u / E_r) plus the loss-tangent terms: BRACKET = 20 covers E_u / E_r up to e^40.
# ITERATIONS bisections alone narrow 2
# * BRACKET
# to 40 / 2^48 ~ 1e-13 in u, so the relative error in omega is below 1e-12 even where Newton never
# helps.
BRACKET = 20.0
ITERATIONS = 48


def _static(default=None):
    return dataclasses.field(default=default, metadata={"static": True})


class _RateModel:
    """Shared code: ``at``, the shear tie, and the model's parameter names (``parameter_names``)."""

    rate_dependent: ClassVar[bool] = True  # simulate evaluates it at impact_frequency
    relaxation_time: ClassVar[bool] = False  # it has a fitted relaxation time tau (Zener types)
    # parameter names of one complex modulus, "{}" standing for E or G
    FORM: ClassVar[tuple[str, ...]]
    SHARED: ClassVar[tuple[str, ...]] = ()  # parameters shared by E and G (Prony's taus)

    @classmethod
    def parameter_names(cls, tie_poisson=None) -> tuple[str, ...]:
        """The fields that describe the material, in order (shear left out when tied)."""
        pairs = ("E",) if tie_poisson is not None else ("E", "G")
        names = tuple(f.format(p) for p in pairs for f in cls.FORM)
        return names + tuple(n for n in cls.SHARED if n not in names) + ("k_p", "k_h")

    def _params(self, pair):
        return [getattr(self, f.format(pair)) for f in self.FORM]

    def modulus(self, pair: str, omega):
        """(storage, loss) of E* (pair "E") or G* ("G") at omega [rad/s], in Pa."""
        if pair == "G" and self.tie_poisson is not None:
            S, L = self.modulus("E", omega)
            return S / (2.0 * (1.0 + self.tie_poisson)), L / (2.0 * (1.0 + self.tie_poisson))
        return self._complex(*self._params(pair), omega)

    def at(self, omega) -> Material:
        """The constant-modulus ``Material`` at angular frequency omega [rad/s]."""
        E_s, E_l = self.modulus("E", omega)
        G_s, G_l = self.modulus("G", omega)
        return Material(E_s, E_l, G_s, G_l, self.k_p, self.k_h, self.friction)


def _standard_linear(relaxed, unrelaxed, z):
    """E_r + (E_u - E_r) z / (1 + z) for complex z = (i omega tau)^alpha, as (storage, loss)
    [Pa]."""
    w = z / (1.0 + z)
    d = unrelaxed - relaxed
    return relaxed + d * jnp.real(w), d * jnp.imag(w)


def _standard_linear_matching(storage, loss, omega, omega_tau, alpha) -> dict:
    """E_r, E_u, tau with E'(omega) = storage, E''(omega) = loss [Pa] at omega tau = omega_tau (host
    floats); where that would put E_r below 5 % of storage, less loss."""
    z = (1j * omega_tau) ** alpha
    w = z / (1 + z)
    d = loss / w.imag
    relaxed = storage - d * w.real
    if relaxed <= 0.05 * storage:
        d, relaxed = 0.95 * storage / max(w.real, 1e-300), 0.05 * storage
    return {"{}_relaxed": relaxed, "{}_unrelaxed": relaxed + d, "tau_{}": omega_tau / omega}


def _i_power(omega_tau, alpha):
    """(i omega tau)^alpha = (omega tau)^alpha e^(i pi alpha / 2), complex; omega tau >= 0."""
    r = jnp.exp(
        alpha * jnp.log(jnp.maximum(omega_tau, jnp.finfo(jnp.result_type(omega_tau, float)).tiny))
    )
    phase = 0.5 * jnp.pi * alpha
    return jax.lax.complex(r * jnp.cos(phase), r * jnp.sin(phase))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class KelvinVoigt(_RateModel):
    """Kelvin-Voigt: E'(omega) = E, E''(omega) = omega eta_E (G alike).

    With it the damping term of Eq. (25), 4 k_p (E''/omega_x) R^(1/2) x' x^(1/2), is 4 k_p eta_E
    R^(1/2) x' x^(1/2) at omega = omega_x: the viscoelastic Hertz law of Brilliantov et al. (1996),
    F = k (x^(3/2) + (3/2) A x^(1/2) x'), k = (4/3) k_p E R^(1/2), A = 2 eta_E / E.

    Attributes: E, G [Pa] > 0; eta_E, eta_G [Pa s] >= 0; k_p, k_h [-]; tie_poisson: nu, or None.
    """

    E: jax.Array | float
    eta_E: jax.Array | float
    k_p: jax.Array | float
    G: jax.Array | float | None = None
    eta_G: jax.Array | float | None = None
    k_h: jax.Array | float = 1.0
    friction: jax.Array | float | None = None
    tie_poisson: float | None = _static()

    FORM: ClassVar[tuple[str, ...]] = ("{}", "eta_{}")

    @staticmethod
    def _complex(storage, eta, omega):
        return storage + 0.0 * omega, omega * eta

    @classmethod
    def matching(cls, storage, loss, omega, **_) -> dict:
        """Parameters of one modulus ("{}" for E or G) with E'(omega) = storage, E''(omega) = loss
        [Pa]."""
        return {"{}": storage, "eta_{}": loss / omega}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Zener(_RateModel):
    """Standard linear solid: E*(omega) = E_r + (E_u - E_r) i omega tau / (1 + i omega tau) (G
    alike).

    E_relaxed E_r [Pa] > 0 is the limit omega tau -> 0, E_unrelaxed E_u [Pa] >= E_r the limit omega
    tau -> inf; the loss peaks at omega tau = 1. tau_E, tau_G [s] > 0. k_p, k_h [-]; tie_poisson:
    nu, or None.
    """

    E_relaxed: jax.Array | float
    E_unrelaxed: jax.Array | float
    tau_E: jax.Array | float
    k_p: jax.Array | float
    G_relaxed: jax.Array | float | None = None
    G_unrelaxed: jax.Array | float | None = None
    tau_G: jax.Array | float | None = None
    k_h: jax.Array | float = 1.0
    friction: jax.Array | float | None = None
    tie_poisson: float | None = _static()

    FORM: ClassVar[tuple[str, ...]] = ("{}_relaxed", "{}_unrelaxed", "tau_{}")
    relaxation_time: ClassVar[bool] = True

    @staticmethod
    def _complex(relaxed, unrelaxed, tau, omega):
        return _standard_linear(relaxed, unrelaxed, _i_power(omega * tau, 1.0))

    @classmethod
    def matching(cls, storage, loss, omega, *, omega_tau=1.0, **_) -> dict:
        """Parameters of one modulus with E'(omega) = storage, E''(omega) = loss [Pa] and omega tau
        = omega_tau."""
        return _standard_linear_matching(storage, loss, omega, omega_tau, 1.0)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FractionalZener(_RateModel):
    """Fractional Zener: E*(omega) = E_r + (E_u - E_r) (i omega tau)^a / (1 + (i omega tau)^a), 0 <
    a <= 1 (G alike); a = 1 is ``Zener``. Causal (Kramers-Kronig consistent); the loss peak broadens
    as a falls.

    E_relaxed, E_unrelaxed [Pa]; tau_E [s]; alpha_E [-]; the same for G; k_p, k_h [-]; tie_poisson:
    nu, or None.
    """

    E_relaxed: jax.Array | float
    E_unrelaxed: jax.Array | float
    tau_E: jax.Array | float
    alpha_E: jax.Array | float
    k_p: jax.Array | float
    G_relaxed: jax.Array | float | None = None
    G_unrelaxed: jax.Array | float | None = None
    tau_G: jax.Array | float | None = None
    alpha_G: jax.Array | float | None = None
    k_h: jax.Array | float = 1.0
    friction: jax.Array | float | None = None
    tie_poisson: float | None = _static()

    FORM: ClassVar[tuple[str, ...]] = ("{}_relaxed", "{}_unrelaxed", "tau_{}", "alpha_{}")
    relaxation_time: ClassVar[bool] = True

    @staticmethod
    def _complex(relaxed, unrelaxed, tau, alpha, omega):
        return _standard_linear(relaxed, unrelaxed, _i_power(omega * tau, alpha))

    @classmethod
    def matching(cls, storage, loss, omega, *, omega_tau=1.0, alpha=0.6, **_) -> dict:
        """Parameters of one modulus with E'(omega) = storage, E''(omega) = loss [Pa], omega tau =
        omega_tau and the fractional order alpha."""
        return {
            **_standard_linear_matching(storage, loss, omega, omega_tau, alpha),
            "alpha_{}": alpha,
        }


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Prony(_RateModel):
    """Generalized Maxwell (Prony series): E*(omega) = E_inf + sum_i E_i i omega tau_i / (1 + i
    omega tau_i).

    taus: the relaxation times tau_i [s], shape (N,), given by the user (log-spaced over the
        frequencies of
    interest), shared by E and G; E_weights, G_weights: E_i, G_i [Pa] >= 0, shape (N,); E_inf, G_inf
    [Pa] > 0. The form DMA software exports and FE codes import. k_p, k_h [-]; tie_poisson: nu, or
    None.
    """

    E_inf: jax.Array | float
    E_weights: jax.Array
    taus: jax.Array
    k_p: jax.Array | float
    G_inf: jax.Array | float | None = None
    G_weights: jax.Array | None = None
    k_h: jax.Array | float = 1.0
    friction: jax.Array | float | None = None
    tie_poisson: float | None = _static()

    FORM: ClassVar[tuple[str, ...]] = ("{}_inf", "{}_weights")
    SHARED: ClassVar[tuple[str, ...]] = ("taus",)

    @classmethod
    def matching(cls, storage, loss, omega, *, taus, **_) -> dict:
        """Equal weights and E_inf with E'(omega) = storage, E''(omega) = loss [Pa] for the given
        taus [s] (less loss where that would make E_inf < 5 % of storage)."""
        wt = omega * np.asarray(taus)
        re, im = wt**2 / (1 + wt**2), wt / (1 + wt**2)
        c = loss / max(float(im.sum()), 1e-300)
        inf = storage - c * re.sum()
        if inf <= 0.05 * storage:
            c, inf = 0.95 * storage / re.sum(), 0.05 * storage
        return {"{}_inf": float(inf), "{}_weights": np.full(len(taus), c)}

    def _complex(self, inf, weights, omega):
        omega = jnp.asarray(omega)[..., None]
        taus, weights = jnp.asarray(self.taus), jnp.asarray(weights)
        rank = max(omega.ndim, taus.ndim, weights.ndim)
        omega, taus, weights = (
            a.reshape((1,) * (rank - a.ndim) + a.shape) for a in (omega, taus, weights)
        )
        wt = omega * taus
        denom = 1.0 + wt * wt
        return inf + jnp.sum(weights * wt * wt / denom, axis=-1), jnp.sum(
            weights * wt / denom, axis=-1
        )


def loading_frequency(material: Material, radius, mass, v_normal):
    """Eq. (78): omega_x = c_x(tan_E) V0x k_x^(1/2) / x_m [rad/s], the closed form's normal
    frequency.

    Args: material (only E', E'', k_p are used) [Pa, Pa, -]; radius R [m]; mass m [kg]; v_normal V0x
        [m/s].
    tan_E is clipped to the domain [0, 1/3] of Eq. (78), so that the map is finite at every trial
    frequency; the method flags a material outside the domain at the solution.
    """
    tan_E = jnp.clip(material.E_loss / material.E_storage, 0.0, 1.0 / 3.0)
    k_x = restitution_coefficient(tan_E)
    x_m = max_compression(mass, v_normal, material.k_p, material.E_storage, radius, k_x)
    return frequency_ratio(tan_E, 3.0) * v_normal * jnp.sqrt(k_x) / x_m


def _log_map(u, model, scene):
    """log omega_x(model.at(e^u)) for the scene: the fixed-point map in log frequency."""
    return jnp.log(
        loading_frequency(model.at(jnp.exp(u)), scene.radius, scene.mass, scene.v_normal)
    )


@jax.custom_jvp
def _solve_log_frequency(model, scene):
    def F(u):
        return _log_map(u, model, scene)

    dtype = jnp.result_type(scene.v_normal, float)
    u0 = F(jnp.asarray(jnp.log(1e3), dtype))  # within the range of F, where the root lies too
    lo, hi = u0 - BRACKET, u0 + BRACKET

    def newton_or_bisect(_, carry):
        # g(u) = F(u) - u decreases (F's slope is below 1), so the sign of g moves the bracket
        u, lo, hi = carry
        f, slope = jax.jvp(F, (u,), (jnp.ones_like(u),))
        g = f - u
        lo, hi = jnp.where(g > 0, u, lo), jnp.where(g > 0, hi, u)
        newton = u + g / (1.0 - slope)
        # at the root (g = 0) the bracket closes on u itself
        inside = (newton >= lo) & (newton <= hi)
        return jnp.where(inside, newton, 0.5 * (lo + hi)), lo, hi

    return jax.lax.fori_loop(0, ITERATIONS, newton_or_bisect, (u0, lo, hi))[0]


@_solve_log_frequency.defjvp
def _solve_log_frequency_jvp(primals, tangents):
    """Implicit derivative of u = F(u; model, scene): du = dF / (1 - dF/du)."""
    model, scene = primals
    u = _solve_log_frequency(model, scene)
    dF = jax.jvp(lambda m, s: _log_map(u, m, s), primals, tangents)[1]
    slope = jax.jvp(lambda uu: _log_map(uu, model, scene), (u,), (jnp.ones_like(u),))[1]
    return u, dF / (1.0 - slope)


def impact_frequency(model, scene):
    """omega* [rad/s] with omega* = omega_x(model.at(omega*)) (Eq. 78): the self-consistent loading
    frequency.

    Safeguarded Newton in log omega inside jit (a fixed number of steps, so it vmaps), with implicit
    derivatives (custom_jvp; reverse mode works through it). The map omega ->
    omega_x(model.at(omega)) scales as E'(omega)^(2/5) and falls with tan_E, so its log-slope is
    below 1 and the root is unique.
    Args: model: a rate model (or ``Material``, whose omega* is its omega_x); scene: ``Scene`` [m,
        kg, m/s].
    """
    return jnp.exp(_solve_log_frequency(model, scene))


def frequency_residual(model, scene, omega):
    """|omega - omega_x(model.at(omega))| / omega [-]: how well omega solves the fixed point."""
    w = loading_frequency(model.at(omega), scene.radius, scene.mass, scene.v_normal)
    return jnp.abs(omega - w) / omega


def constant_material_only(material, where: str) -> None:
    """TypeError for a rate model where only a constant ``Material`` is supported yet."""
    if material.rate_dependent:
        raise TypeError(
            f"{where} takes a constant Material; for a {type(material).__name__} model use "
            "jax.vmap(viscoimpact_jax.simulate), or evaluate it first with "
            "model.at(viscoimpact_jax.impact_frequency(model, scene))"
        )
