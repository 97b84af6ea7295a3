"""The closed form against the spec's reference numbers, finite differences, and its own limits."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    ALL_FIELDS,
    assert_jacobian_close,
    central_fd,
    pack,
    simulate_jit,
    trajectory_jit,
    unpack,
)

import viscoimpact_jax as vi
from viscoimpact_jax import _example

# Reference numbers of the worked example from an independent float64 implementation, 6 significant
# digits.
REFERENCE = {
    "restitution": 0.679281,
    "max_compression": 1.40173e-3,
    "C_x": 11295.5,
    "omega_0x": 587.978,
    "omega_x": 557.805,
    "B_x": 12.1499,
    "delta_x": 185.935,
    "compression_time": 2.23922e-3,
    "contact_time": 5.63206e-3,
    "P_xm": 0.0119913,
    "q_xm": 0.0107907,
    "C_s": 25178.2,
    "omega_0s": 877.851,
    "omega_s": 873.405,
    "B_s": 5.76552,
    "delta_s": 88.2319,
    "u_xm": 1.20061e-3,
    "F_s": 7.28848,
    "A": 9.94442e-5,
    "B": -4.64199e-4,
    "C": 1.43136e-3,
}
REF_TABLE_MM = {  # t, x, y_s, y_phi, y at the five sampling times
    "t": (0.89924, 1.79847, 2.23922, 3.59695, 5.63206),
    "x": (0.72928, 1.08198, 1.12156, 0.83270, 0.00000),
    "y_s": (0.73396, 0.88339, 0.71050, -0.39041, -0.96416),
    "y_phi": (0.11805, 0.65363, 1.09194, 2.84811, 4.71159),
    "y": (0.85202, 1.53702, 1.80244, 2.45770, 3.74743),
}
REF_VELOCITIES = {"x_dot": -0.350920, "y_s_dot": 0.439597, "y_dot": 0.839885, "y_phi_dot": 0.400288}
OBSERVABLES = ("restitution", "contact_time", "v_tangential_exit", "spin_exit")


def test_mass_of_the_example(example):
    _, scene = example
    assert float(scene.mass) == pytest.approx(0.0326726, rel=1e-5)


@pytest.mark.parametrize("name", sorted(REFERENCE))
def test_reference_numbers(example, name):
    r = simulate_jit(*example)
    assert float(getattr(r, name)) == pytest.approx(REFERENCE[name], rel=1e-5)
    assert bool(r.valid)


def test_reference_displacements_and_velocities(example):
    r = simulate_jit(*example)
    t = jnp.asarray(_example.sample_times(r))
    np.testing.assert_allclose(np.asarray(t) * 1e3, REF_TABLE_MM["t"], rtol=1e-5)
    tr = trajectory_jit(*example, t)
    for key in ("x", "y_s", "y_phi", "y"):
        got = np.asarray(getattr(tr, key)) * 1e3
        np.testing.assert_allclose(got, REF_TABLE_MM[key], rtol=1e-5, atol=5e-6, err_msg=key)
    for key, ref in REF_VELOCITIES.items():
        assert float(getattr(tr, key)[-1]) == pytest.approx(ref, rel=1e-5), key
    assert float(r.v_tangential_exit) == pytest.approx(0.839885, rel=1e-5)
    assert float(r.spin_exit) == pytest.approx(0.400288 / 0.01, rel=1e-5)
    assert float(r.v_normal_exit) == pytest.approx(0.679281, rel=1e-5)


def test_printed_numbers_as_model_B_says(example):
    """kx, x_m, m to their printed digits; omega_x and omega_s within 1.1 %."""
    material, scene = example
    r = simulate_jit(material, scene)
    assert f"{float(r.restitution):.2f}" == "0.68"
    assert f"{float(r.max_compression) * 1e3:.1f}" == "1.4"
    assert f"{float(scene.mass) * 1e3:.2f}" == "32.67"
    assert abs(float(r.omega_x) / 563.6 - 1) < 0.011
    assert abs(float(r.omega_s) / 881.0 - 1) < 0.011
    tr = trajectory_jit(material, scene, jnp.asarray(_example.sample_times(r)))
    rows = {row["quantity"]: row["status"] for row in _example.example_rows(r, tr, scene)}
    for q in ("m", "k_x (39)", "x_m (41)"):
        assert rows[q] == "reproduced"
    for q in ("omega_x (78)", "omega_s (82)", "tau_s = pi/omega_s", "pi/(4 omega_s)"):
        assert rows[q].startswith("within"), (q, rows[q])
    for q in ("tau_x = pi/omega_x", "tau_1", "pi/(2 omega_s)", "y_s(tau_1)"):
        assert rows[q].startswith("not reproducible (docs/model.md B"), (q, rows[q])


# --- gradients
# --------------------------------------------------------------------------------------


def _observables(p):
    r = vi.simulate(*unpack(p), throw=False)
    return jnp.stack([getattr(r, k) for k in OBSERVABLES])


_obs_jit = jax.jit(_observables)
_jac_jit = jax.jit(jax.jacfwd(_observables))


@pytest.mark.parametrize(
    "point",
    [
        dict(),  # the worked example
        dict(spin=-35.0, v_tangential=2.0),  # backspin
        dict(E_loss=1e4, G_loss=2e3, v_normal=5.0),  # nearly elastic, faster
        # stiff
        dict(E_storage=2e9, E_loss=5e8, G_storage=8e8, G_loss=4e8, v_normal=10.0, spin=50.0),
    ],
)
def test_jacfwd_matches_central_differences(example, point):
    material, scene = example
    p = np.array(pack(material, scene))
    for k, v in point.items():
        p[ALL_FIELDS.index(k)] = v
    J_ad = np.asarray(_jac_jit(jnp.asarray(p)))
    J_fd = central_fd(_obs_jit, p)
    assert_jacobian_close(J_ad, J_fd, p, _obs_jit(jnp.asarray(p)), rtol=1e-6, msg=str(point))


@pytest.mark.slow
def test_jax_grad_works(example):
    material, scene = example
    g = jax.grad(lambda m: vi.simulate(m, scene).v_tangential_exit)(material)
    assert all(
        np.isfinite(float(getattr(g, f)))
        for f in ("E_storage", "E_loss", "G_storage", "G_loss", "k_p")
    )


# --- trajectory kinematics
# --------------------------------------------------------------------------


@pytest.mark.parametrize("spin", [0.0, 60.0, -60.0])
def test_trajectory_velocities_are_derivatives(example, spin):
    """Analytic velocities vs central differences of the displacements (checks docs/model.md
    A16)."""
    material, scene = example
    scene = vi.Scene.paper(scene.radius, scene.mass, scene.v_normal, scene.v_contact, spin)
    tau = float(simulate_jit(material, scene).contact_time)
    t = jnp.linspace(0.02 * tau, 0.98 * tau, 25)
    h = 1e-6 * tau
    tr, tp, tm = (trajectory_jit(material, scene, t + d) for d in (0.0, h, -h))
    for pos, vel in (("x", "x_dot"), ("y_s", "y_s_dot"), ("y_phi", "y_phi_dot"), ("y", "y_dot")):
        fd = (np.asarray(getattr(tp, pos)) - np.asarray(getattr(tm, pos))) / (2 * h)
        np.testing.assert_allclose(
            np.asarray(getattr(tr, vel)), fd, rtol=1e-6, atol=1e-8, err_msg=vel
        )
    # y = y_s + y_phi (6); Eq. (18) and Eq. (20)
    V, R = float(scene.v_contact), float(scene.radius)  # the paper's V0y
    tt = np.asarray(t)
    np.testing.assert_allclose(
        np.asarray(tr.y), np.asarray(tr.y_s) + np.asarray(tr.y_phi), rtol=1e-12, atol=1e-15
    )
    np.testing.assert_allclose(
        np.asarray(tr.y),
        5 / 7 * V * tt + 2 / 7 * np.asarray(tr.y_s) + R * spin * tt,
        rtol=1e-12,
        atol=1e-15,
    )
    np.testing.assert_allclose(
        np.asarray(tr.y_phi),
        5 / 7 * V * tt - 5 / 7 * np.asarray(tr.y_s) + R * spin * tt,
        rtol=1e-12,
        atol=1e-15,
    )
    # initial conditions: x(0) = 0, x'(0) = V0x, y_s'(0) = V0y, spin(0) = omega_zi
    t0 = trajectory_jit(material, scene, jnp.asarray(0.0))
    assert float(t0.x) == 0.0 and float(t0.y_s) == 0.0
    assert float(t0.x_dot) == pytest.approx(float(scene.v_normal), rel=1e-12)
    assert float(t0.y_s_dot) == pytest.approx(V, rel=1e-12)
    assert float(t0.y_phi_dot) / R == pytest.approx(spin, abs=1e-9)


def test_contact_ends_at_tau_x(example):
    r = simulate_jit(*example)
    tr = trajectory_jit(*example, r.contact_time)
    assert abs(float(tr.x)) < 1e-15


# --- batching
# ---------------------------------------------------------------------------------------


def _random_params(n, seed=0):
    rng = np.random.default_rng(seed)
    E1 = 10 ** rng.uniform(5, 11, n)
    G1 = E1 / (2 * (1 + rng.uniform(0.0, 0.5, n)))
    return dict(
        E_storage=E1,
        E_loss=E1 * rng.uniform(0, 0.33, n),
        G_storage=G1,
        G_loss=G1 * rng.uniform(0, 0.99, n),
        k_p=rng.uniform(0.8, 2.0, n),
        k_h=rng.uniform(0.0, 2.0, n),
        radius=10 ** rng.uniform(-4, -1, n),
        mass=None,
        v_normal=10 ** rng.uniform(-2, 1.3, n),
        v_tangential=rng.uniform(-5, 5, n),
        spin=rng.uniform(-100, 100, n),
        density=10 ** rng.uniform(3, 4.3, n),
    )


def test_vmap_equals_loop():
    n = 10_000
    p = _random_params(n)
    p["mass"] = 4 / 3 * math.pi * p["radius"] ** 3 * p.pop("density")
    mat = vi.Material(
        *(jnp.asarray(p[f]) for f in ("E_storage", "E_loss", "G_storage", "G_loss", "k_p", "k_h"))
    )
    sc = vi.Scene(
        *(jnp.asarray(p[f]) for f in ("radius", "mass", "v_normal", "v_tangential", "spin"))
    )
    axes = (vi.Material(0, 0, 0, 0, 0, 0, None), 0)  # friction: the default (no slip) for every row
    batched = jax.jit(jax.vmap(lambda m, s: vi.simulate(m, s, throw=False), in_axes=axes))(mat, sc)
    single = jax.jit(lambda m, s: vi.simulate(m, s, throw=False, tangential=True))
    status = np.asarray(batched.status)
    assert np.mean(status == 0) > 0.9 and set(np.unique(status)) <= {
        0,
        int(vi.Status.DEFORMATION_TOO_LARGE),
    }
    fields = (
        "status",
        "restitution",
        "contact_time",
        "max_compression",
        "v_tangential_exit",
        "spin_exit",
        "compression_time",
    )
    # one scene at a time: lax.map runs the scalar program sequentially (as a Python loop of
    # `single` would, 20 s slower)
    mapped = jax.jit(
        lambda m, s: jax.lax.map(
            lambda ms: single(dataclasses.replace(ms[0], friction=math.inf), ms[1]),
            (dataclasses.replace(m, friction=None), s),
        )
    )(mat, sc)
    loop = {f: np.asarray(getattr(mapped, f), dtype=np.float64) for f in fields}
    for f in fields:
        # vector and scalar code paths of exp/log/sin may differ by an ulp, amplified by
        # cancellation
        scale = np.max(np.abs(loop[f]))
        np.testing.assert_allclose(
            np.asarray(getattr(batched, f)), loop[f], rtol=1e-10, atol=1e-13 * scale, err_msg=f
        )
    # broadcasting gives the same as vmap
    broadcast = simulate_jit(mat, sc, throw=False)
    np.testing.assert_allclose(np.asarray(broadcast.contact_time), loop["contact_time"], rtol=1e-12)


# --- limits and precision
# ---------------------------------------------------------------------------


def test_elastic_limit_values_and_gradients(example):
    material, scene = example
    elastic = vi.Material(
        material.E_storage, 0.0, material.G_storage, 0.0, material.k_p, material.k_h
    )
    r = simulate_jit(elastic, scene)
    assert float(r.restitution) == 1.0
    assert float(r.contact_time) == pytest.approx(
        math.pi * float(r.max_compression) / float(scene.v_normal), rel=1e-12
    )
    assert float(r.compression_time) == pytest.approx(float(r.contact_time) / 2, rel=1e-12)
    p = pack(elastic, scene)
    J = np.asarray(_jac_jit(p))
    assert np.all(np.isfinite(J))
    for leaf in jax.tree_util.tree_leaves(r):
        assert np.all(np.isfinite(np.asarray(leaf, dtype=float)))


def test_float32_matches_float64(example):
    material, scene = example
    r64 = simulate_jit(material, scene)

    def f32(tree):
        return jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float32), tree)

    r32 = simulate_jit(f32(material), f32(scene))
    assert r32.restitution.dtype == jnp.float32 and r32.v_tangential_exit.dtype == jnp.float32
    for name in vi.Rebound.__dataclass_fields__:
        a, b = np.asarray(getattr(r32, name)), np.asarray(getattr(r64, name))
        if b.dtype == bool or np.issubdtype(b.dtype, np.integer):
            assert np.array_equal(a, b), name
        else:
            np.testing.assert_allclose(a, b, rtol=1e-4, err_msg=name)


def test_follows_input_dtype_without_global_x64_change(example):
    material, scene = example
    r = simulate_jit(
        jax.tree_util.tree_map(lambda v: jnp.float32(v), material),
        jax.tree_util.tree_map(lambda v: jnp.float32(v), scene),
    )
    assert r.contact_time.dtype == jnp.float32
    assert jax.config.jax_enable_x64  # unchanged by the library
