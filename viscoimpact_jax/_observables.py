"""The lab's oblique-impact observables, from a rebound and its scene (the lab's convention:
``Scene``): the contact point's tangential restitution beta, the rebound angle and the centre's
tangential restitution. Each is defined where its denominator is not zero; ``lab_defined`` says
where."""

from __future__ import annotations

import jax.numpy as jnp

# name -> the Rebound fields it is computed from
LAB_OBSERVABLES = {
    "beta": ("v_tangential_exit", "spin_exit"),
    "rebound_angle": ("restitution", "v_tangential_exit"),
    "tangential_restitution": ("v_tangential_exit",),
}


def _safe_ratio(num, den, xp):
    defined = den != 0
    return xp.where(defined, num / xp.where(defined, den, 1.0), 0.0)


def beta(v_tangential_exit, spin_exit, radius, v_contact, xp=jnp):
    """The contact point's tangential restitution beta = -(v_t - R omega)_out / (v_t - R omega)_in
    [-] (Maw, Barber and Fawcett 1976; Walton 1993). v_tangential_exit [m/s], spin_exit [rad/s],
    radius [m], v_contact = (v_t - R omega)_in [m/s]; 0 where v_contact = 0 (undefined there)."""
    return _safe_ratio(-(v_tangential_exit - radius * spin_exit), v_contact, xp)


def rebound_angle(restitution, v_tangential_exit, v_normal, xp=jnp):
    """The rebound angle from the normal [deg]: atan2(v_t,out, e_n v_n,in), negative where the
    centre leaves backwards. restitution [-], v_tangential_exit [m/s], v_normal [m/s]."""
    return xp.degrees(xp.arctan2(v_tangential_exit, restitution * v_normal))


def tangential_restitution(v_tangential_exit, v_tangential, xp=jnp):
    """The centre's tangential restitution v_t,out / v_t,in [-]; 0 where v_t,in = 0 (undefined
    there). v_tangential_exit, v_tangential [m/s]."""
    return _safe_ratio(v_tangential_exit, v_tangential, xp)


def lab_observable(name, values, radius, v_normal, v_tangential, spin, xp=jnp):
    """The lab observable ``name`` (a key of ``LAB_OBSERVABLES``) from ``values`` (a mapping of the
    Rebound fields it needs) and the scene's radius [m], v_normal, v_tangential [m/s] (the
    centre's) and spin [rad/s]; xp: the array module."""
    if name == "beta":
        v_contact = v_tangential - radius * spin
        return beta(values["v_tangential_exit"], values["spin_exit"], radius, v_contact, xp)
    if name == "rebound_angle":
        return rebound_angle(values["restitution"], values["v_tangential_exit"], v_normal, xp)
    if name == "tangential_restitution":
        return tangential_restitution(values["v_tangential_exit"], v_tangential, xp)
    raise ValueError(f"unknown lab observable {name!r}; choose from {', '.join(LAB_OBSERVABLES)}")


def lab_defined(name, radius, v_tangential, spin, xp=jnp):
    """Where ``name`` is defined: beta where the contact point slides in (v_t - R omega != 0), the
    tangential restitution where v_t != 0, the rebound angle everywhere."""
    if name == "beta":
        return (v_tangential - radius * spin) != 0
    if name == "tangential_restitution":
        return xp.asarray(v_tangential) != 0
    return xp.ones(xp.shape(v_tangential), bool)
