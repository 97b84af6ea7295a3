"""The viscoelastic material of the half-space (Goloshchapov 2019, sections 2-3)."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Material:
    """Effective dynamic moduli of the contact, as a JAX pytree.

    Any field may be an array; fields broadcast against each other and against the Scene's.

    Attributes:
        E_storage: E', storage (elastic) modulus in compression [Pa], > 0.
        E_loss: E'', loss (viscous) modulus in compression [Pa], >= 0, E''/E' < 1/3 (Eq. 79).
        G_storage: G', storage modulus in shear [Pa], > 0.
        G_loss: G'', loss modulus in shear [Pa], >= 0, G''/G' < 1 (Eq. 83).
        k_p: coefficient of the contact-area radius, Eqs. (22)-(24) [-], > 0 (the paper's example:
            sqrt(2)).
        k_h: coefficient of the depth of the contact surface in P_x, Eq. (46) [-], >= 0 (default 1).
        friction: mu, the Coulomb coefficient of sliding friction at the contact [-], >= 0. None
            (the default) or ``math.inf``: the paper's no-slip model, Eqs. 45-74. None is an empty
            pytree node, so a jitted or vmapped call keeps the no-slip program; an array of inf
            takes the stick-slip one, which never slips. A finite value limits the tangential force
            to mu max(F_n, 0): ``Numerical`` integrates the stick-slip motion; the no-slip methods
            (``ClosedForm``, ``Similarity``) flag ``Status.SLIDING`` where mu <
            ``Rebound.friction_required`` (docs/model.md, "Sliding").
    """

    E_storage: jax.Array | float
    E_loss: jax.Array | float
    G_storage: jax.Array | float
    G_loss: jax.Array | float
    k_p: jax.Array | float
    k_h: jax.Array | float = 1.0
    friction: jax.Array | float | None = None

    rate_dependent: ClassVar[bool] = False  # constant moduli: ``at`` gives the material itself

    def at(self, omega) -> "Material":
        """The moduli at angular frequency omega [rad/s]: constant, so the material itself."""
        return self

    @classmethod
    def from_loss_tangents(
        cls, E_storage, tan_E, G_storage, tan_G, k_p, k_h=1.0, friction=None
    ) -> "Material":
        """Build from storage moduli [Pa], loss tangents tan_E = E''/E', tan_G = G''/G' [-] and mu
        [-]."""
        return cls(E_storage, tan_E * E_storage, G_storage, tan_G * G_storage, k_p, k_h, friction)

    @classmethod
    def from_poisson(
        cls, E_storage, tan_E, poisson_ratio, tan_G, k_p, k_h=1.0, friction=None
    ) -> "Material":
        """Build with G' = E' / (2 (1 + nu)) (docs/model.md A21: the paper's example needs nu = 0.5,
        G' = E'/3).

        Args:
            E_storage: E' [Pa]. tan_E: E''/E' [-]. poisson_ratio: nu [-], in (-1, 0.5].
            tan_G: G''/G' [-]. k_p, k_h: contact coefficients [-]. friction: mu [-].
        """
        G_storage = E_storage / (2.0 * (1.0 + poisson_ratio))
        return cls.from_loss_tangents(E_storage, tan_E, G_storage, tan_G, k_p, k_h, friction)

    @property
    def tan_E(self):
        """Loss tangent in compression, tg(beta_E) = E''/E' (Eq. 79) [-]."""
        return jnp.asarray(self.E_loss) / jnp.asarray(self.E_storage)

    @property
    def tan_G(self):
        """Loss tangent in shear, tg(beta_G) = G''/G' (Eq. 83) [-]."""
        return jnp.asarray(self.G_loss) / jnp.asarray(self.G_storage)


MATERIAL_FIELDS = tuple(f.name for f in dataclasses.fields(Material))
