"""The contract every solution method of the impact keeps (``ClosedForm``, ``Similarity``,
``Numerical``)."""

from __future__ import annotations

import abc
from typing import ClassVar

from .._material import Material
from .._result import Rebound, Trajectory
from .._scene import Scene


class AbstractMethod(abc.ABC):
    """A way to solve the impact of Eqs. (24)-(74) for a ``Material`` and a ``Scene``.

    Each subclass declares every class-level flag below; callers read them directly, never with
    defaults.
    """

    approximate: ClassVar[bool]
    """True when the method solves the equal-work approximation (Eqs. 25', 53') instead of Eqs.
    (25), (53)."""
    stick_slip: ClassVar[bool]
    """True when a finite ``Material.friction`` is integrated (Coulomb slip); False flags it
    Status.SLIDING."""
    expensive_to_compile: ClassVar[bool]
    """True when its derivative programs take minutes to compile (adaptive loops under jacfwd)."""
    scene_factored: ClassVar[bool]
    """True when its observables run on per-scene factors (``viscoimpact_jax._factored``)."""
    cache_blocked: ClassVar[bool]
    """True when its tangential batches run in cache-sized blocks (``viscoimpact_jax._batch``)."""

    @property
    @abc.abstractmethod
    def relative_noise(self) -> float:
        """The relative error [-] of its outputs against the exact solution of the same
        equations."""

    @property
    @abc.abstractmethod
    def reverse_mode(self) -> bool:
        """Whether ``jax.grad`` (reverse mode) works through ``simulate``."""

    @property
    @abc.abstractmethod
    def forward_mode(self) -> bool:
        """Whether ``jax.jvp`` and ``jax.jacfwd`` (forward mode) work through ``simulate``."""

    @abc.abstractmethod
    def simulate(self, material: Material, scene: Scene, tangential: bool = True) -> Rebound:
        """The rebound of each impact: restitution [-], times [s], exit velocities [m/s], spin
        [rad/s]."""

    @abc.abstractmethod
    def trajectory(self, material: Material, scene: Scene, t) -> Trajectory:
        """x(t), y(t) [m] and their rates [m/s] at the times t [s] after first contact."""

    @abc.abstractmethod
    def restitution_floor(self) -> float:
        """The smallest normal restitution [-] the method gives at any material and scene."""

    @abc.abstractmethod
    def normal_curves(self, tan_E):
        """On the host at tan_E [-]: the restitution [-] and the scaled contact time tau [-], with
        which the contact time is time_scale tau (k_p E')^(-2/5) [s]."""
