"""The paper's closed-form solution (equal-work constant coefficients), Eqs. (31)-(74)."""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from .. import _domain
from .._kinematics import (
    rolling_displacement,
    rolling_velocity,
    total_tangential_displacement,
    total_tangential_velocity,
)
from .._material import Material
from .._normal import (
    frequency_ratio,
    normal_displacement,
    normal_solution,
    normal_velocity,
    restitution_coefficient,
)
from .._result import TANGENTIAL_CONSTANTS, TANGENTIAL_FIELDS, Rebound, Status, Trajectory
from .._scene import Scene
from .._slip_check import closed_form_friction_required, sliding_status
from .._tangential import (
    rolling_factor,
    shear_displacement,
    shear_velocity,
    shear_velocity_at_contact_end,
    tangential_solution,
)
from .base import AbstractMethod


@dataclasses.dataclass(frozen=True)
class ClosedForm(AbstractMethod):
    """The paper's closed form: Eqs. (34)-(44) for x(t), (66)-(74) for y(t). Fast, approximate
    (docs/model.md C); the default of ``simulate``, not of fitting.

    slip_check: compute ``Rebound.friction_required`` (``_slip_check``). False (the variant of
        programs that
    differentiate, ``fitting._compile.variants``, which never need it) reports it as inf, the value
    that flags any finite friction ``Status.SLIDING``: an unchecked contact is never passed as not
    sliding.
    """

    slip_check: bool = True

    approximate: ClassVar[bool] = (
        True  # the equal-work approximation of Eqs. (25), (53): docs/model.md C
    )
    expensive_to_compile: ClassVar[bool] = False
    stick_slip: ClassVar[bool] = (
        False  # a no-slip method: a finite Material.friction flags Status.SLIDING
    )
    relative_noise: ClassVar[float] = 0.0  # closed formulas: rounding only
    scene_factored: ClassVar[bool] = True  # its observables run on per-scene factors (_factored)
    cache_blocked: ClassVar[bool] = (
        True  # its tangential batches run in cache-sized blocks (_batch._chunking)
    )
    reverse_mode: ClassVar[bool] = True  # jax.grad works through it
    forward_mode: ClassVar[bool] = True  # jax.jvp and jacfwd work through it

    def simulate(self, material: Material, scene: Scene, tangential: bool = True) -> Rebound:
        return closed_form_rebound(material, scene, tangential, self.slip_check)

    def normal_curves(self, tan_E):
        """On the host (numpy) at tan_E [-]: the restitution k_x [-] (Eq. 39) and tau = k_x^(-1/10)
        / c_x [-] (Eqs. 41, 78), with which the contact time is time_scale tau (k_p E')^(-2/5) [s]
        (``scene_factors``)."""
        tan_E = np.asarray(tan_E, float)
        k_x = restitution_coefficient(tan_E)
        return k_x, np.exp(-0.1 * np.log(k_x)) / frequency_ratio(tan_E, 3.0, np)

    def trajectory(self, material: Material, scene: Scene, t) -> Trajectory:
        return closed_form_trajectory(material, scene, t)

    def restitution_floor(self) -> float:
        """The smallest restitution [-] the closed form gives at any material and scene: Eq. (39')
        at the domain edge tan_E -> 1/3, k_x = (pi - 1) / (pi + 1)."""
        return (math.pi - 1.0) / (math.pi + 1.0)


def _checked_inputs(material: Material, scene: Scene):
    """Cast, flag and sanitize the inputs; returns (material, scene, status)."""
    material, scene = _domain.as_arrays(material, scene)
    status = _domain.input_status(material, scene)
    m, s = _domain.sanitize(material, scene)
    return m, s, status


def _solutions(m: Material, s: Scene, status, tangential: bool):
    """Normal and tangential constants; adds the deformation (q_xm > 0) and resonance flags."""
    normal = normal_solution(m.E_storage, m.E_loss, m.k_p, s.radius, s.mass, s.v_normal)
    # Deformation bound q_xm > 0 (x_m < 1.4 R, Eq. 57). The normal motion stays finite beyond it;
    # the
    # tangential one would not, so it gets a harmless x_m there (its outputs are fillers, flagged).
    too_deep = rolling_factor(normal.x_m, s.radius) <= 0
    status = jnp.where((status == 0) & too_deep, int(Status.DEFORMATION_TOO_LARGE), status).astype(
        jnp.int32
    )
    tang = None
    if tangential:
        safe_normal = normal._replace(x_m=jnp.where(too_deep, 0.1 * s.radius, normal.x_m))
        tang = tangential_solution(
            safe_normal, m.G_storage, m.G_loss, m.k_p, m.k_h, s.radius, s.mass, s.v_contact, s.spin
        )
        # Exact resonance without shear damping: (66), (67) divide by zero.
        # scaled by omega_x^4
        resonant = tang.denominator <= jnp.finfo(tang.denominator.dtype).eps ** 2
        status = jnp.where((status == 0) & resonant, int(Status.RESONANCE), status).astype(
            jnp.int32
        )
    return normal, tang, status


def closed_form_rebound(
    material: Material, scene: Scene, tangential: bool = True, slip_check: bool = True
) -> Rebound:
    """Rebound of the closed form. ``tangential=False`` skips Eqs. (45)-(74) entirely (their fields
    are 0); ``slip_check=False`` reports friction_required as inf (``ClosedForm``)."""
    m, s, status = _checked_inputs(material, scene)
    normal, tang, status = _solutions(m, s, status, tangential)
    ratio = normal.x_m / s.radius
    shape = status.shape
    zeros = jnp.zeros(shape, dtype=normal.x_m.dtype)

    def b(v):
        return jnp.broadcast_to(v, shape)

    if tang is not None:
        y_s_dot_end = shear_velocity_at_contact_end(tang, normal.omega_x)
        # Eq. (72)
        v_t_exit = total_tangential_velocity(y_s_dot_end, s.v_contact, s.radius, s.spin)
        # Eq. (74)
        spin_exit = rolling_velocity(y_s_dot_end, s.v_contact, s.radius, s.spin) / s.radius
        tangential_fields = {k: getattr(tang, k) for k in TANGENTIAL_CONSTANTS}
        tangential_fields.update(v_tangential_exit=v_t_exit, spin_exit=spin_exit)
    else:
        tangential_fields = dict.fromkeys(TANGENTIAL_FIELDS, zeros)
    if tang is None:
        required = zeros
    else:
        required = b(closed_form_friction_required(s, normal, tang) if slip_check else jnp.inf)
    sliding, status = sliding_status(
        status == 0, None, None if m.friction is None else b(m.friction), required, b(status)
    )
    return Rebound(
        friction_required=required,
        sliding=sliding,
        restitution=b(normal.k_x),
        max_compression=b(normal.x_m),
        compression_time=b(normal.tau_1),
        contact_time=b(normal.tau_x),
        omega_x=b(normal.omega_x),
        delta_x=b(normal.delta_x),
        v_normal_exit=b(normal.k_x * s.v_normal),
        C_x=b(normal.C_x),
        B_x=b(normal.B_x),
        omega_0x=b(normal.omega_0x),
        deformation_ratio=b(ratio),
        small_deformation=b(ratio <= _domain.SMALL_DEFORMATION_LIMIT),
        omega_eval=b(normal.omega_x),
        valid=status == 0,
        status=status,
        **{k: b(v) for k, v in tangential_fields.items()},
    )


def closed_form_trajectory(material: Material, scene: Scene, t) -> Trajectory:
    """Eqs. (34), (35), (69)-(74) at times ``t`` [s] (broadcast against the parameters), 0 <= t <=
    tau_x."""
    m, s, status = _checked_inputs(material, scene)
    normal, tang, status = _solutions(m, s, status, True)
    t = jnp.asarray(t, dtype=normal.x_m.dtype)
    x = normal_displacement(t, s.v_normal, normal.omega_x, normal.delta_x)
    x_dot = normal_velocity(t, s.v_normal, normal.omega_x, normal.delta_x)
    y_s = shear_displacement(t, tang, normal.omega_x)
    y_s_dot = shear_velocity(t, tang, normal.omega_x)
    y = total_tangential_displacement(t, y_s, s.v_contact, s.radius, s.spin)
    y_phi = rolling_displacement(t, y_s, s.v_contact, s.radius, s.spin)
    y_dot = total_tangential_velocity(y_s_dot, s.v_contact, s.radius, s.spin)
    y_phi_dot = rolling_velocity(y_s_dot, s.v_contact, s.radius, s.spin)
    shape = jnp.broadcast_shapes(x.shape, y.shape, status.shape)

    def b(v):
        return jnp.broadcast_to(v, shape)

    return Trajectory(
        t=b(t),
        x=b(x),
        x_dot=b(x_dot),
        y=b(y),
        y_dot=b(y_dot),
        y_s=b(y_s),
        y_s_dot=b(y_s_dot),
        y_phi=b(y_phi),
        y_phi_dot=b(y_phi_dot),
        valid=b(status == 0),
        status=b(status),
    )
