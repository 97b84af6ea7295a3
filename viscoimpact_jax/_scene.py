"""The impacting sphere and its incoming velocity (Goloshchapov 2019, Fig. 1, Eqs. 1-21)."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Scene:
    """One impact (or a batch, when fields are arrays), as a JAX pytree, in the lab's convention:
    the velocities are the centre of mass's, as a camera measures them (docs/csv.md, "Signs").

    Attributes:
        radius: R, sphere radius [m], > 0.
        mass: m, sphere mass [kg], > 0.
        v_normal: the centre's normal approach speed V0x [m/s], > 0 (towards the surface).
        v_tangential: the centre's tangential velocity v_t [m/s] along the surface (default 0): it
            defines the positive tangential direction.
        spin: omega, the spin about the centre [rad/s] (default 0); positive is topspin, the sense
            in which a sphere moving along +v_t rolls without sliding (v_t = R omega), negative is
            backspin.

    The contact point slides at ``v_contact`` = v_t - R omega: the paper's V0y = y_s'(0), its
    shear velocity at t = 0 (its convention after Eq. 10: y'(0) = y_s'(0) + R omega_zi is the
    centre's velocity). ``Rebound.v_tangential_exit`` and ``spin_exit`` are the centre's velocity
    and the spin at the end of contact, in the same convention. ``Scene.paper`` builds a scene from
    the paper's V0y.
    """

    radius: jax.Array | float
    mass: jax.Array | float
    v_normal: jax.Array | float
    v_tangential: jax.Array | float = 0.0
    spin: jax.Array | float = 0.0

    @property
    def v_contact(self):
        """V0y = v_t - R omega [m/s]: the contact point's tangential (sliding) velocity at first
        contact, the paper's y_s'(0) (its Eqs. 10-14)."""
        return self.v_tangential - self.radius * self.spin

    @classmethod
    def paper(cls, radius, mass, v_normal, V0y=0.0, spin=0.0) -> "Scene":
        """From the paper's variables: V0y = y_s'(0) [m/s], the contact point's initial tangential
        velocity, and omega_zi [rad/s]; the centre's velocity is V0y + R omega_zi (after its Eq.
        10)."""
        return cls(radius, mass, v_normal, V0y + radius * spin, spin)

    @classmethod
    def pair(
        cls, radius_1, mass_1, radius_2, mass_2, v_normal, v_tangential=0.0, spin_1=0.0, spin_2=0.0
    ) -> "Scene":
        """Two spheres colliding, as the one sphere on a half-space with the same contact: the
        effective radius R* = R1 R2 / (R1 + R2) [m] and mass m* = m1 m2 / (m1 + m2) [kg] (Hertz's
        reduction), sphere 1's velocity relative to sphere 2 (v_normal towards it, v_tangential
        [m/s]), and the spin omega* = (R1 omega_1 + R2 omega_2) / R* [rad/s] of both spheres' spins
        about the same axis (topspin of sphere 1 positive), so that the contact points slide at
        v_t - R* omega* as the pair's do. For solid spheres the impulse laws of the pair and of the
        effective sphere give the same relative exit velocity and beta; the rebound's spin_exit is
        omega*."""
        R = radius_1 * radius_2 / (radius_1 + radius_2)
        m = mass_1 * mass_2 / (mass_1 + mass_2)
        return cls(R, m, v_normal, v_tangential, (radius_1 * spin_1 + radius_2 * spin_2) / R)

    @classmethod
    def sphere(cls, radius, density, v_normal, v_tangential=0.0, spin=0.0) -> "Scene":
        """A solid sphere of ``density`` [kg/m^3]: m = (4/3) pi R^3 rho (section 5)."""
        mass = (4.0 / 3.0) * math.pi * radius**3 * density
        return cls(radius, mass, v_normal, v_tangential, spin)

    @classmethod
    def from_angle(cls, radius, mass, speed, angle_deg, spin=0.0) -> "Scene":
        """From the speed V0 [m/s] and the angle of attack alpha [deg] to the surface (Fig. 1): V0x
        = V0 sin(alpha), v_t = V0 cos(alpha); the same as ``from_speed(...,
        angle_from_surface_deg=alpha)``."""
        return cls.from_speed(radius, mass, speed, angle_from_surface_deg=angle_deg, spin=spin)

    @classmethod
    def from_speed(
        cls,
        radius,
        mass,
        speed,
        *,
        angle_from_normal_deg=None,
        angle_from_surface_deg=None,
        spin=0.0,
    ) -> "Scene":
        """From the centre's speed |v| [m/s] and its angle [deg], from the surface normal (theta:
        v_n = |v| cos theta, v_t = |v| sin theta) or from the surface (alpha = 90 - theta); give
        exactly one angle."""
        if (angle_from_normal_deg is None) == (angle_from_surface_deg is None):
            raise ValueError("give exactly one of angle_from_normal_deg, angle_from_surface_deg")
        if angle_from_normal_deg is None:
            theta = jnp.deg2rad(90.0 - jnp.asarray(angle_from_surface_deg))
        else:
            theta = jnp.deg2rad(jnp.asarray(angle_from_normal_deg))
        return cls(radius, mass, speed * jnp.cos(theta), speed * jnp.sin(theta), spin)


SCENE_FIELDS = tuple(f.name for f in dataclasses.fields(Scene))
