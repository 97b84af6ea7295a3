"""The impacting sphere and its incoming velocity (Goloshchapov 2019, Fig. 1, Eqs. 1-21)."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Scene:
    """One impact (or a batch, when fields are arrays), as a JAX pytree.

    Attributes:
        radius: R, sphere radius [m], > 0.
        mass: m, sphere mass [kg], > 0.
        v_normal: V0x, normal approach speed [m/s], > 0.
        v_tangential: V0y, the initial tangential velocity of the direct shear, y_s'(0) [m/s]
            (default 0); without spin it is the tangential speed of the centre of mass.
        spin: omega_zi, initial spin about the centre of mass [rad/s]; positive when the surface
            velocity R*omega_zi points along V0y (section 2), negative for backspin (default 0).

    Spin convention (the paper's, stated after its Eq. 10): the rolling part starts at y_phi'(0) = R
    omega_zi, so the total tangential velocity starts at y'(0) = y_s'(0) + y_phi'(0) = V0y + R
    omega_zi, and the constant of Eq. (10) is C = V0y + (7/5) R omega_zi.
    ``Rebound.v_tangential_exit`` is y'(tau_x) in the same convention. tests/test_verdicts.py checks
    y'(0) and the exit velocities with spin.
    """

    radius: jax.Array | float
    mass: jax.Array | float
    v_normal: jax.Array | float
    v_tangential: jax.Array | float = 0.0
    spin: jax.Array | float = 0.0

    @classmethod
    def sphere(cls, radius, density, v_normal, v_tangential=0.0, spin=0.0) -> "Scene":
        """A solid sphere of ``density`` [kg/m^3]: m = (4/3) pi R^3 rho (section 5)."""
        mass = (4.0 / 3.0) * math.pi * radius**3 * density
        return cls(radius, mass, v_normal, v_tangential, spin)

    @classmethod
    def from_angle(cls, radius, mass, speed, angle_deg, spin=0.0) -> "Scene":
        """From the speed V0 [m/s] and the angle of attack alpha [deg] to the surface (Fig. 1): V0x
        = V0 sin(alpha), V0y = V0 cos(alpha)."""
        a = jnp.deg2rad(angle_deg)
        return cls(radius, mass, speed * jnp.sin(a), speed * jnp.cos(a), spin)


SCENE_FIELDS = tuple(f.name for f in dataclasses.fields(Scene))
