"""Shared jitted functions (compiled once per session) and finite-difference utilities."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np

import viscoimpact_jax as vi
from viscoimpact_jax._numerics import value_and_jacfwd

# the paper's six material fields; friction keeps its default (inf, no slip): tests/test_friction.py
# covers it
MATERIAL_FIELDS = tuple(f.name for f in dataclasses.fields(vi.Material) if f.name != "friction")
SCENE_FIELDS = tuple(f.name for f in dataclasses.fields(vi.Scene))
ALL_FIELDS = MATERIAL_FIELDS + SCENE_FIELDS


def pack(material, scene):
    return jnp.stack(
        [jnp.asarray(getattr(material, f), dtype=float) for f in MATERIAL_FIELDS]
        + [jnp.asarray(getattr(scene, f), dtype=float) for f in SCENE_FIELDS]
    )


def unpack(p):
    n = len(MATERIAL_FIELDS)
    return vi.Material(*[p[i] for i in range(n)]), vi.Scene(
        *[p[n + i] for i in range(len(SCENE_FIELDS))]
    )


LOWERING = "/jax/core/compile/jaxpr_to_mlir_module_duration"  # a program traced and lowered to MLIR
BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"  # XLA's compile of a lowered program


@contextlib.contextmanager
def jax_events(name):
    """The durations [s] of the JAX monitoring events called ``name`` while the block runs, as a
    list."""
    from jax import monitoring

    seen = []

    def listen(event, duration, **_):
        if event == name:
            seen.append(duration)

    monitoring.register_event_duration_secs_listener(listen)
    try:
        yield seen
    finally:
        monitoring.unregister_event_duration_listener(listen)


simulate_jit = jax.jit(vi.simulate, static_argnames=("method", "tangential", "throw"))
trajectory_jit = jax.jit(vi.trajectory, static_argnames=("method", "throw"))


def central_fd(f, p, rel_step=1e-5):
    """Central finite differences of vector-valued f at parameter vector p (float64), relative
    steps.

    Fields that are zero (spin, v_tangential) get an absolute step."""
    p = np.asarray(p, dtype=np.float64)
    cols = []
    for i in range(p.size):
        h = rel_step * abs(p[i]) if p[i] != 0 else rel_step
        e = np.zeros_like(p)
        e[i] = h
        cols.append(
            (np.asarray(f(jnp.asarray(p + e))) - np.asarray(f(jnp.asarray(p - e)))) / (2 * h)
        )
    return np.stack(cols, axis=-1)


def assert_jacobian_close(J_ad, J_fd, p, f, rtol, floor=1e-3, msg=""):
    """Compare Jacobians as elasticities N_ij = J_ij s_j / |f_i| (s_j = |p_j|, or 1 where p_j = 0):
    |N_ad - N_fd| <= rtol * max(|N_fd|, floor). An exactly-zero derivative is held to rtol *
    floor."""
    p, f = np.asarray(p, dtype=float), np.asarray(f, dtype=float)
    s = np.where(p != 0, np.abs(p), 1.0)

    def norm(J):
        return np.asarray(J, dtype=float) * s / np.maximum(np.abs(f), 1e-300)[..., None]

    a, b = norm(J_ad), norm(J_fd)
    err = np.abs(a - b)
    tol = rtol * np.maximum(np.abs(b), floor)
    bad = err > tol
    assert not bad.any(), (
        f"{msg}: worst |dN| / tol = {np.max(err / tol):.3g} at {np.argwhere(bad)[:5].tolist()}"
    )


def rows_with_changes(material, scene, changes):
    """One 11-vector (ALL_FIELDS order) per dict of field -> value changes to (material, scene)."""
    base = np.array(pack(material, scene))
    rows = []
    for change in changes:
        p = base.copy()
        for k, v in change.items():
            p[ALL_FIELDS.index(k)] = v
        rows.append(p)
    return np.stack(rows)


def observables_fn(method, outputs):
    """p (11-vector, ALL_FIELDS order) -> (stacked outputs, valid), without raising."""

    def f(p):
        r = vi.simulate(*unpack(p), method=method, throw=False)
        return jnp.stack([getattr(r, o) for o in outputs]), r.valid

    return f


@functools.lru_cache(maxsize=None)
def values_and_jacobian(method, outputs):
    """jit(vmap(p -> (values, valid, jacfwd of values))), shared across tests (one compile per
    dtype)."""
    f = observables_fn(method, outputs)

    def both(p):
        (y, valid), J = value_and_jacfwd(f, p, has_aux=True)
        return y, valid, J

    return jax.jit(jax.vmap(both))


def cli_in_process(monkeypatch, capsys, *args):
    """``viscoimpact`` in this process (its jitted programs are shared with the other tests),
    without the persistent compilation cache: (exit code, stdout, stderr)."""
    from fitting.cli import main

    monkeypatch.setenv("VISCOIMPACT_CACHE_DIR", "off")
    rc = main([str(a) for a in args])
    out = capsys.readouterr()
    return rc, out.out, out.err


def write_fit_json(path, material, data_ranges=None):
    """A fit JSON as ``viscoimpact fit --json`` writes its "parameters" (friction null for no slip)
    for ``material`` (a ``vi.Material``), with an optional "data_ranges" block; the path."""
    names = ("E_storage", "E_loss", "G_storage", "G_loss", "k_p", "k_h")
    params = {k: float(getattr(material, k)) for k in names}
    params["friction"] = None if material.friction is None else float(material.friction)
    fit = {"parameters": params} | ({} if data_ranges is None else {"data_ranges": data_ranges})
    path.write_text(json.dumps(fit))
    return path


def closed_form_normal_observations(R, m, V):
    """Restitution and contact time of the closed-form material Material(30e6, 1.5e6, 12e6, 1.2e6,
    k_p = 1.2) for spheres of radius R [m] and mass m [kg] at v_normal V [m/s]."""
    r = vi.simulate(
        vi.Material(30e6, 1.5e6, 12e6, 1.2e6, 1.2),
        vi.Scene(R, m, V),
        method=vi.ClosedForm(),
        tangential=False,
    )
    return {k: np.asarray(getattr(r, k)) for k in ("restitution", "contact_time")}
