"""Similarity method: the nonlinear Eqs. (25) and (53) at close to closed-form cost.

Normal motion.  In Hertz units, X = x / x_h and T = t V0x / x_h with x_h = (5 m V0x^2 / (4 k))^(2/5)
and k = (4/3) k_p E' R^(1/2), Eq. (25) becomes

    (4/5) X'' + beta X' X^(1/2) + X^(3/2) = 0,   X(0) = 0, X'(0) = 1,   beta = 3 tan_E k_x^(-1/10) /
    c_x,

where k_x is Eq. (39) and c_x = omega_x / omega_0x Eq. (78): beta, and so the restitution, the
scaled contact time T_end, compression time T_1 and maximum compression X_m, depend on tan_E alone.
They are precomputed once (scripts/make_similarity_table.py, scipy DOP853 at rtol 1e-13) as
Chebyshev series in beta (overlap end) and in u = (beta / beta_max)^(1/2) (force end, whose distance
from the overlap end grows like beta^(1/2)); the series reproduce a fresh integration to 4e-13.

Tangential motion.  Eq. (53) is linear in the shear state (Y, Y') = (y_s / x_h, y_s' / V0x) given
x(t). It is integrated with the normal motion in the Sundman time theta of the numerical method (dT
= 2 X^(1/2) dtheta, which makes every right-hand side a polynomial in S = X^(1/2), smooth through
both contact ends), from 0 to the tabulated theta_end, with a fixed number of Dormand-Prince 8(7)
steps (diffrax's tableau) in a ``lax.scan``: no adaptive loop, no while_loop, so values and jvp/vjp
derivatives come from one straight-line program. With P0 = 2 k_p (R x_h)^(1/2), the scaled Eq. (53)
is

    Y'' = -S (1 + kappa S) [(1 - rho S^2)(d1 Y' + d2 Y) + S^2 (f1 T + f0)], kappa = k_h x_h / P0,
    rho = 5 x_h / (7 R), a = t_h P0 / (V0x m), d1 = (7/2) a V0x G'' / omega_s, d2 = (7/2) a x_h G',
    (f1, f0) = (7/2) a (x_h / R) (5/7 V0y + R omega_zi) (G' t_h, G'' / omega_s),

with omega_s of Eq. (82), as in ``Numerical``. The step count is static: each step's embedded error
estimate of y_s' (the difference of the 8th- and 7th-order solutions) is summed; over a random grid
of the domain the true error never exceeded 0.07 times that sum (docs/accuracy.md), so
ESTIMATE_SCALE = 0.1 times it is the error estimate, and impacts where it exceeds ``tolerance``
(relative to |V0y| + R |omega_zi| + V0x) are flagged ``Status.INACCURATE`` rather than returned as a
silent approximation. The default of 24 steps is the fewest that keeps the tangential outputs within
1e-7 of |v| for G'/E' up to 5 (``benchmarks/bench_similarity_steps.py``, docs/accuracy.md).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from .. import _forces
from .._kinematics import rolling_velocity, total_tangential_velocity
from .._material import Material
from .._normal import frequency_ratio, restitution_coefficient
from .._numerics import safe_sqrt
from .._result import Rebound, Status
from .._scene import Scene
from . import dopri8 as _dopri8
from . import rk as _rk
from . import similarity_table as _table
from .base import AbstractMethod
from .nonlinear import _args, _normal_acceleration, _scales, per_impact_rebound

_NORMAL = ("restitution", "T_end", "T_1", "X_m")

ESTIMATE_SCALE = (
    0.1  # measured bound of (true error) / (summed embedded estimate): 0.07 (module docstring)
)
_A = ((),) + _dopri8.A_LOWER  # diffrax.Dopri8's tableau (viscoimpact_jax/_method/dopri8.py)
_B = _dopri8.B_SOL
_B_ERR = _dopri8.B_ERROR
_A_MATRIX = np.array([row + (0.0,) * (len(_B) - len(row)) for row in _A])


@dataclasses.dataclass(frozen=True)
class Similarity(AbstractMethod):
    """Eqs. (25) and (53) solved through their similarity structure (module docstring).

    contact_end: "overlap" (x returns to 0, the paper's criterion) or "force" (the normal force of
        Eq. (24)
    returns to 0), as in ``Numerical``. steps: fixed Dormand-Prince 8 steps for the tangential Eq.
    (53) (the default 24: module docstring).
    tolerance: an impact whose estimated error of y_s' (module docstring) exceeds tolerance * (|V0y|
        +
    R |omega_zi| + V0x) gets ``Status.INACCURATE`` (use more steps or ``Numerical``).
    unroll_stages: True writes the 14 Runge-Kutta stages out in the step (fastest to run); False
        loops over
    them (``lax.fori_loop``, the tableau as a matrix): the same values to rounding, 2-5x faster to
        compile
    under jacfwd/grad and about 6x slower to run (docs/accuracy.md). ``fitting.fit``, whose time
    goes into compiling, uses False in its programs with derivatives. slip_check: compute
    ``Rebound.friction_required`` from the steps' cubic Hermite interpolants of |F_t| / F_n (to
    ~3e-5 relative at 16 steps); False (the fit's derivative programs,
    ``fitting._compile.variants``) reports it as inf, which flags any finite friction
    ``Status.SLIDING``.

    Accuracy against ``Numerical(rtol=1e-11)`` and cost: docs/accuracy.md. Rebounds only:
    ``trajectory`` needs ``Numerical``.
    """

    contact_end: str = "overlap"
    steps: int = 24
    tolerance: float = 1e-6
    unroll_stages: bool = True
    slip_check: bool = True

    def __post_init__(self):
        if self.contact_end not in ("overlap", "force"):
            raise ValueError(f"contact_end must be 'overlap' or 'force', got {self.contact_end!r}")
        if not (isinstance(self.steps, int) and self.steps >= 1):
            raise ValueError(f"steps must be an integer >= 1, got {self.steps!r}")
        if not self.tolerance > 0:
            raise ValueError(f"tolerance must be > 0, got {self.tolerance!r}")

    approximate: ClassVar[bool] = False
    expensive_to_compile: ClassVar[bool] = False
    stick_slip: ClassVar[bool] = (
        False  # a no-slip method: a finite Material.friction flags Status.SLIDING
    )
    # the relative error of its outputs against Numerical(rtol=1e-11): the normal tables 2e-12, the
    # fixed
    # tangential steps 6.1e-8 of |v| (tests/test_similarity.py); its Status.INACCURATE flags more
    relative_noise: ClassVar[float] = 1e-7
    scene_factored: ClassVar[bool] = False  # see ClosedForm.scene_factored
    cache_blocked: ClassVar[bool] = False  # see ClosedForm.cache_blocked
    reverse_mode: ClassVar[bool] = True  # jax.grad works through it
    forward_mode: ClassVar[bool] = True  # jax.jvp and jacfwd work through it

    def simulate(self, material: Material, scene: Scene, tangential: bool = True) -> Rebound:
        def one(m, s, omega_x, omega_s):
            return _single(self, m, s, omega_x, omega_s)

        # normal only, the solution cannot fail: invalid entries keep its values at the sanitized
        # inputs
        return per_impact_rebound(
            one, material, scene, tangential, elementwise=True, own_fillers=not tangential
        )

    def restitution_floor(self) -> float:
        """The smallest restitution [-] of Eq. (25) at any material and scene: the restitution falls
        with beta, and beta is largest at the domain edge tan_E -> 1/3
        (``similarity_parameter``)."""
        return restitution_floor(self.contact_end)

    def normal_curves(self, tan_E):
        """The restitution [-] and the scaled contact time tau [-] at tan_E [-] (``normal_curves``),
        on the host."""
        return normal_curves(tan_E, self.contact_end)

    def trajectory(self, material: Material, scene: Scene, t):
        raise NotImplementedError(
            "Similarity computes rebounds only (restitution, times, exit velocities); for x(t) and "
            "y(t) use "
            "method=Numerical() or ClosedForm()"
        )


def similarity_parameter(tan_E, xp=jnp):
    """beta = 3 tan_E k_x^(-1/10) / c_x [-] of the scaled Eq. (25), for tan_E = E''/E' in [0, 1/3]
    [-]: 3 tan_E V0x / (omega_x x_h), with omega_x (78) and x_m = x_h k_x^(2/5) (41). xp: the array
    module."""
    k_x = restitution_coefficient(tan_E)
    return 3.0 * tan_E * xp.exp(-0.1 * xp.log(k_x)) / frequency_ratio(tan_E, 3.0, xp)


def normal_curves(tan_E, contact_end):
    """Eq. (25) on the host (numpy) at tan_E [-]: the restitution [-] and tau = T_end / pi [-], with
    which the contact time is time_scale tau (k_p E')^(-2/5) [s] (time_scale [Pa^(2/5) s] of
    ``scene_factors``, E' [Pa]). Both depend on tan_E alone (module docstring)."""
    n = scaled_normal(
        similarity_parameter(np.asarray(tan_E, float), np), contact_end, tangential=False, xp=np
    )
    return n["restitution"], n["T_end"] / np.pi


def _chebyshev(series, x, xp=jnp):
    """{name: sum_k c_k T_k(x)} at x in [-1, 1] for each coefficient tuple of ``series`` (one basis
    for all)."""
    basis = [xp.ones_like(x), x]
    for _ in range(2, max(len(c) for c in series.values())):
        basis.append(2.0 * x * basis[-1] - basis[-2])
    return {k: sum(c_k * t_k for c_k, t_k in zip(c, basis)) for k, c in series.items()}


def restitution_floor(contact_end: str) -> float:
    """Restitution [-] of the scaled Eq. (25) at beta = BETA_MAX (tan_E = 1/3), for either contact
    end: the series of ``scaled_normal`` at the end of their ranges, evaluated on the host (no
        compiled program)."""
    e = np.polynomial.chebyshev.chebval(1.0, _table.OVERLAP["restitution"])
    if contact_end == "force":  # u = 1 there
        e += np.polynomial.chebyshev.chebval(1.0, _table.FORCE["restitution"])
    return float(e)


def scaled_normal(beta, contact_end, tangential=True, xp=jnp):
    """Hertz-scaled observables of Eq. (25) at beta [-]: dict restitution, T_end, T_1, X_m and, when
    ``tangential``, theta_end (the Sundman time of the contact end, the range of the Eq. (53)
    integration).
    xp: the array module (numpy: on the host)."""
    names = _NORMAL + (("theta_end",) if tangential else ())
    out = _chebyshev({k: _table.OVERLAP[k] for k in names}, 2.0 * beta / _table.BETA_MAX - 1.0, xp)
    if contact_end == "overlap":
        return out
    u = safe_sqrt(beta / _table.BETA_MAX, xp)  # derivative 0 at beta = 0, where both ends coincide
    diff = _chebyshev({k: v for k, v in _table.FORCE.items() if k in names}, 2.0 * u - 1.0, xp)
    for k, d in diff.items():
        out[k] = out[k] + (u if k == "theta_end" else u * u) * d
    return out


def _shear_constants(m, s, x_h, t_h, omega_s):
    """(kappa, rho, d1, d2, f1, f0) of the scaled Eq. (53) (module docstring)."""
    P0 = 2.0 * m.k_p * jnp.sqrt(s.radius * x_h)
    a = t_h * P0 / (s.v_normal * s.mass)
    u_vel = (5.0 / 7.0) * s.v_contact + s.radius * s.spin
    forcing = 3.5 * a * (x_h / s.radius) * u_vel
    return (
        m.k_h * x_h / P0,
        5.0 * x_h / (7.0 * s.radius),
        3.5 * a * s.v_normal * m.G_loss / omega_s,
        3.5 * a * x_h * m.G_storage,
        forcing * m.G_storage * t_h,
        forcing * m.G_loss / omega_s,
    )


def _rhs(z, beta, c):
    """d z / d theta for z = (S, X', T, Y, Y'): the scaled Eqs. (25) and (53) in Sundman time."""
    S, Xd, T, Y, Yd = z
    kappa, rho, d1, d2, f1, f0 = c
    S2 = S * S
    Xdd = _normal_acceleration(S2, S, Xd, beta)
    Ydd = -S * (1.0 + kappa * S) * ((1.0 - rho * S2) * (d1 * Yd + d2 * Y) + S2 * (f1 * T + f0))
    two_s = 2.0 * S
    return (Xd, two_s * Xdd, two_s, two_s * Yd, two_s * Ydd)


def _combine(z, h, weights, ks):
    """z + h sum_j w_j k_j per state, skipping zero weights."""
    return tuple(
        zi + h * sum(w * k[i] for w, k in zip(weights, ks) if w != 0.0) for i, zi in enumerate(z)
    )


def _unrolled_step(z, h, beta, c):
    """One Dopri8 step with the stages written out: (z_new, error estimate of Y')."""
    ks = []
    for i in range(len(_B)):
        ks.append(_rhs(_combine(z, h, _A[i], ks) if i else z, beta, c))
    return _combine(z, h, _B, ks), h * sum(w * k[4] for w, k in zip(_B_ERR, ks) if w != 0.0)


def _looped_step(z, h, beta, c):
    """One Dopri8 step, looping over the stages with the tableau as a matrix (a small program to
    compile). The weighted sums over the stages are products and sums, not ``tensordot``: XLA fuses
    them with the right-hand side, where a dot ran as a kernel of its own per stage
    (docs/devdocs/design-log.md)."""
    z = jnp.stack(z)
    dtype = z.dtype
    A, b, b_err = (jnp.asarray(v, dtype) for v in (_A_MATRIX, _B, _B_ERR))
    h_states = h[None]  # (1, ...) against the (5, ...) state
    n_stages = len(_B)

    def weighted(w, K):  # sum_j w_j K_j over the leading (stage) axis
        return jnp.sum(w.reshape((n_stages,) + (1,) * (K.ndim - 1)) * K, axis=0)

    def stage(i, K):
        zi = z + h_states * weighted(A[i], K)
        return K.at[i].set(jnp.stack(_rhs(tuple(zi), beta, c)))

    K = jax.lax.fori_loop(0, n_stages, stage, jnp.zeros((n_stages,) + z.shape, dtype))
    return tuple(z + h_states * weighted(b, K)), h * weighted(b_err, K[:, 4])


def shear_exit(beta, c, theta_end, Yd0, steps, unroll_stages=True, check=None):
    """Y' at theta_end (fixed Dopri8 steps from the start of contact), the summed |error estimate|
    of Y' and, with ``check`` = (forces args of ``_forces``, level of the end of the checked part),
    the largest
    |F_t| / F_n over the checked part (``_ratio_peak``; 0 without)."""
    h = theta_end / steps
    zero = jnp.zeros_like(theta_end)
    z0 = (zero, jnp.ones_like(zero), zero, zero, Yd0 + zero)
    one_step = _unrolled_step if unroll_stages else _looped_step
    monitor = _ratio_monitor(beta, c, h, *check) if check is not None else None

    def step(carry, _):
        z, err, m = carry
        z_new, e = one_step(z, h, beta, c)
        m = monitor(z_new, m) if monitor is not None else m
        return (z_new, err + jnp.abs(e), m), None

    m0 = monitor.start(z0) if monitor is not None else (zero,)
    (z, err, m), _ = jax.lax.scan(step, (z0, zero, m0), None, length=steps)
    return z[4], err, m[-1]


def _ratio_monitor(beta, c, h, p, level):
    """The running peak of |F_t| / F_n over the part of the contact before the normal force falls,
    in restitution, to ``level`` (``_forces``; ``nonlinear`` takes the same part): per step, the
    peak of the cubic Hermite interpolant (``_rk.hermite_peak``), cut where the interpolant of F_n -
    level crosses 0."""

    def values(z):
        rate = _rhs(z, beta, c)
        (ratio, d_ratio) = jax.jvp(lambda y: _forces.force_ratio(y, p), (z,), (rate,))
        (excess, d_excess) = jax.jvp(
            lambda y: _forces.normal_force(y, p) * y[0] - level, (z,), (rate,)
        )
        return ratio, h * d_ratio, excess, h * d_excess, (z[1] > 0) | (excess >= 0)

    def update(z_new, m):
        r0, dr0, g0, dg0, in0, peak = m
        r1, dr1, g1, dg1, in1 = values(z_new)
        upto = jnp.where(in1, 1.0, _rk.hermite_root(g0, g1, dg0, dg1))
        peak = jnp.where(in0, jnp.maximum(peak, _rk.hermite_peak(r0, r1, dr0, dr1, upto)), peak)
        return (r1, dr1, g1, dg1, in1 & in0, peak)

    update.start = lambda z0: values(z0) + (jnp.abs(values(z0)[0]),)
    return update


def _single(method: Similarity, m: Material, s: Scene, omega_x, omega_s):
    """SI observables, elementwise over broadcast fields; omega_s None: the normal motion only."""
    _, x_h, t_h = _scales(m, s)
    if omega_s is None:  # from tan_E alone: a normal-only program then needs no closed-form field
        beta = similarity_parameter(m.E_loss / m.E_storage)
    # = similarity_parameter(tan_E), from the closed form's omega_x (78) at the cost of one division
    else:
        beta = 3.0 * (m.E_loss / m.E_storage) * s.v_normal / (omega_x * x_h)
    n = scaled_normal(beta, method.contact_end, tangential=omega_s is not None)
    V = s.v_normal
    out = dict(
        restitution=n["restitution"],
        contact_time=t_h * n["T_end"],
        compression_time=t_h * n["T_1"],
        max_compression=x_h * n["X_m"],
        v_normal_exit=V * n["restitution"],
        status=jnp.zeros((), jnp.int32),
    )
    if omega_s is None:
        return out
    c = _shear_constants(m, s, x_h, t_h, omega_s)
    # F_n(tau_1) = (5/4) X_m^(3/2) in Hertz units
    level = _forces.CHECK_END_FORCE * 1.25 * n["X_m"] ** 1.5
    p = _args(m, s, omega_x, omega_s)
    Yd_end, err, peak = shear_exit(
        beta,
        c,
        n["theta_end"],
        s.v_contact / V,
        method.steps,
        method.unroll_stages,
        check=(p, level) if method.slip_check else None,
    )
    out["friction_required"] = (
        _forces.uncapped(peak) if method.slip_check else jnp.full_like(peak, jnp.inf)
    )
    ys_dot_end = V * Yd_end
    out["v_tangential_exit"] = total_tangential_velocity(ys_dot_end, s.v_contact, s.radius, s.spin)
    out["spin_exit"] = rolling_velocity(ys_dot_end, s.v_contact, s.radius, s.spin) / s.radius
    scale = jnp.abs(s.v_contact) + s.radius * jnp.abs(s.spin) + V
    inaccurate = jax.lax.stop_gradient(ESTIMATE_SCALE * V * err > method.tolerance * scale)
    out["status"] = jnp.where(inaccurate, int(Status.INACCURATE), 0).astype(jnp.int32)
    return out
