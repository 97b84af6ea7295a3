"""Similarity (the nonlinear Eqs. 25 and 53 through their similarity structure) against independent
references: the Hertz elastic limit, the scaled-solution figures checked to 10 digits in the issue
that asked for the method, Numerical(rtol=1e-11) on a seeded random grid over the domain (both
contact ends, values and gradients, float64 and a float32 subset), scipy DOP853 on the worked
example and at the named edges, and central differences."""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    ALL_FIELDS,
    assert_jacobian_close,
    central_fd,
    observables_fn,
    pack,
    unpack,
    values_and_jacobian,
)

import viscoimpact_jax as vi
from viscoimpact_jax._method.similarity import scaled_normal, similarity_parameter

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import scipy_model  # noqa: E402
import similarity_grid  # noqa: E402
from test_edges import EDGES, NO_FD, _edge_matrix  # noqa: E402

NORMAL = ("restitution", "contact_time", "compression_time", "max_compression")
OUTPUTS = NORMAL + ("v_tangential_exit", "spin_exit")
ENDS = ("overlap", "force")


def random_grid(n, seed):
    """n seeded scenes (11-vectors) over the validity domain, G'/E' up to 5
    (``similarity_grid.grid``, whose docstring gives the ranges): the grid of
    benchmarks/bench_similarity_steps.py."""
    return similarity_grid.grid(n, seed)


@functools.lru_cache(maxsize=None)
def _vmapped(method):
    return jax.jit(jax.vmap(observables_fn(method, OUTPUTS)))


# every grid is padded to it: one compile of the reference per contact end, whatever its size
REFERENCE_ROWS = 40


def _reference(P, contact_end):
    n = P.shape[0]
    padded = np.concatenate([P, np.repeat(P[-1:], -n % REFERENCE_ROWS, axis=0)])
    y, valid = _vmapped(vi.Numerical(rtol=1e-11, atol=1e-13, contact_end=contact_end))(
        jnp.asarray(padded)
    )
    assert np.asarray(valid).all()
    return np.asarray(y)[:n]


def _errors(y, ref, P):
    """Relative errors of the normal observables; tangential ones relative to |V0y| + R |omega| +
    V0x."""
    speed = (
        np.abs(P[:, ALL_FIELDS.index("v_tangential")])
        + np.abs(P[:, ALL_FIELDS.index("radius")] * P[:, ALL_FIELDS.index("spin")])
        + P[:, ALL_FIELDS.index("v_normal")]
    )
    normal = np.abs(y[:, :4] / ref[:, :4] - 1)
    tangential = np.abs(y[:, 4:] - ref[:, 4:]) / speed[:, None]
    tangential[:, 1] *= P[:, ALL_FIELDS.index("radius")]
    return normal, tangential


def test_similarity_parameter_and_hertz_limit():
    """beta(0) = 0 gives Hertz: restitution 1, T_end = 2.9432752, X_m = 1; beta = 3 tan_E
    V0x/(omega_x x_h)."""
    n = scaled_normal(jnp.asarray(0.0), "overlap")
    assert float(n["restitution"]) == pytest.approx(1.0, abs=1e-12)
    assert float(n["T_end"]) == pytest.approx(2.9432752, rel=1e-7)  # Hertz: 2.94327 x_h / V0x
    assert float(n["X_m"]) == pytest.approx(1.0, abs=1e-12)
    assert float(n["T_1"]) == pytest.approx(2.9432752 / 2, rel=1e-7)
    material = vi.Material(3e6, 3e6 * 0.17, 1e6, 2e5, 1.1)
    scene = vi.Scene.sphere(0.004, 1200.0, 2.5)
    r = vi.simulate(material, scene)
    k = 4 / 3 * 1.1 * 3e6 * math.sqrt(0.004)
    x_h = (5 * float(scene.mass) * 2.5**2 / (4 * k)) ** 0.4
    beta = 3 * 0.17 * 2.5 / (float(r.omega_x) * x_h)
    assert float(similarity_parameter(jnp.asarray(0.17))) == pytest.approx(beta, rel=1e-13)


@pytest.mark.parametrize(
    "tan_E, expected",
    [
        (0.05, (0.8283252629, 3.0049786213, 0.9299047647)),
        (0.2, (0.4520931075, 3.2942105599, 0.7625023959)),
    ],
)
def test_scaled_observables_depend_on_tan_E_alone(tan_E, expected):
    """Restitution, contact_time V0x/X and max_compression/X at one tan_E are the same across E'
    1-200 MPa, R 5-20 mm, densities 1000-7800 kg/m^3 and V0x 0.1-4 m/s, and equal the 10-digit
    reference figures."""
    E = np.array([1e6, 2e8, 3e7, 5e6])
    R = np.array([0.005, 0.02, 0.01, 0.008])
    rho = np.array([1000.0, 7800.0, 2500.0, 7800.0])
    V = np.array([0.1, 4.0, 1.0, 2.2])
    material = vi.Material(E, tan_E * E, E / 3, 0.1 * E / 3, 1.3)
    scene = vi.Scene.sphere(R, rho, V)
    r = vi.simulate(material, scene, vi.Similarity())
    k = 4 / 3 * 1.3 * E * np.sqrt(R)
    X = (5 * np.asarray(scene.mass) * V**2 / (4 * k)) ** 0.4
    np.testing.assert_allclose(np.asarray(r.restitution), expected[0], rtol=1e-9)
    np.testing.assert_allclose(np.asarray(r.contact_time) * V / X, expected[1], rtol=1e-9)
    np.testing.assert_allclose(np.asarray(r.max_compression) / X, expected[2], rtol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("contact_end", ENDS)
def test_against_numerical_on_random_grid(contact_end):
    """Normal observables within 1e-8 relative, tangential outputs within 1e-7 of |v|, over 40
    seeded scenes."""
    P = random_grid(40, seed=11)
    ref = _reference(P, contact_end)
    y, valid = _vmapped(vi.Similarity(contact_end=contact_end))(jnp.asarray(P))
    assert np.asarray(valid).all()
    normal, tangential = _errors(np.asarray(y), ref, P)
    assert normal.max() < 1e-8, normal.max()
    assert tangential.max() < 1e-7, tangential.max()
    y_looped, _ = _vmapped(vi.Similarity(contact_end=contact_end, unroll_stages=False))(
        jnp.asarray(P)
    )
    np.testing.assert_allclose(np.asarray(y_looped), np.asarray(y), rtol=1e-12, atol=1e-14)


@pytest.mark.slow
def test_inaccurate_flag_is_honest():
    """Too few steps for a stiff shear (G'/E' = 4): flagged INACCURATE, never a silent
    approximation; eagerly a RuntimeError. Every unflagged entry of a coarse run still meets the
    tolerance (1e-6 of |v|)."""
    P = random_grid(24, seed=5)
    P[:4, ALL_FIELDS.index("G_storage")] = 4.0 * P[:4, ALL_FIELDS.index("E_storage")]
    P[:4, ALL_FIELDS.index("G_loss")] = 0.05 * P[:4, ALL_FIELDS.index("G_storage")]
    coarse = vi.Similarity(steps=6)
    ref = _reference(P, "overlap")
    y, valid = _vmapped(coarse)(jnp.asarray(P))
    valid = np.asarray(valid)
    _, tangential = _errors(np.asarray(y), ref, P)
    assert (~valid).sum() >= 1
    assert tangential[valid].max() < coarse.tolerance
    assert tangential[~valid].max() > 1e-7  # the flagged ones were really off
    r = vi.simulate(*unpack(jnp.asarray(P[~valid][0])), method=coarse, throw=False)
    assert vi.Status(int(r.status)) == vi.Status.INACCURATE
    with pytest.raises(RuntimeError, match="INACCURATE.*steps"):
        vi.simulate(*unpack(jnp.asarray(P[~valid][0])), method=coarse)


@pytest.mark.slow
@pytest.mark.parametrize("contact_end", ENDS)
def test_gradients_against_central_differences(contact_end):
    """jacfwd within 1e-6 of central differences (as elasticities); jacrev of the looped-stage
    variant (the one fitting.fit uses) equal to the unrolled variant's jacfwd (reverse mode works:
    no while_loop)."""
    method = vi.Similarity(contact_end=contact_end)
    P = random_grid(2, seed=3)
    y, valid, J = values_and_jacobian(method, OUTPUTS)(jnp.asarray(P))
    f = jax.jit(lambda q: observables_fn(method, OUTPUTS)(q)[0])
    for i in range(P.shape[0]):
        assert_jacobian_close(
            np.asarray(J[i]),
            central_fd(f, P[i]),
            P[i],
            np.asarray(y[i]),
            rtol=1e-6,
            msg=f"{contact_end} row {i}",
        )
    looped = dataclasses.replace(method, unroll_stages=False)
    Jr = jax.jit(jax.jacrev(lambda q: observables_fn(looped, OUTPUTS)(q)[0]))(jnp.asarray(P[0]))
    np.testing.assert_allclose(
        np.asarray(Jr), np.asarray(J[0]), rtol=1e-9, atol=1e-12 * np.abs(np.asarray(J[0])).max()
    )


@pytest.mark.slow
def test_float32_subset():
    """float32 inputs give float32 outputs within 2e-5 of the float64 reference, finite values and
    jacobians."""
    P = random_grid(12, seed=8)
    ref = _reference(P, "overlap")
    y, valid, J = values_and_jacobian(vi.Similarity(), OUTPUTS)(jnp.asarray(P, jnp.float32))
    assert y.dtype == jnp.float32 and np.asarray(valid).all()
    assert np.isfinite(np.asarray(y)).all() and np.isfinite(np.asarray(J)).all()
    normal, tangential = _errors(np.asarray(y, np.float64), ref, P)
    assert normal.max() < 2e-5 and tangential.max() < 2e-5, (normal.max(), tangential.max())


@pytest.mark.parametrize("contact_end", ENDS)
def test_worked_example_and_edges_against_scipy(example, contact_end):
    """The worked example and the named edges against scipy DOP853 (rtol 1e-12) of Eqs. (25), (53)
    in SI units; values and jacobians finite everywhere; gradients against central differences where
    a step fits. With the looped stages that fitting.fit uses (equal to the unrolled ones to 1e-12,
    test_against_numerical...)."""
    method = vi.Similarity(contact_end=contact_end, unroll_stages=False)
    P = np.concatenate([np.array(pack(*example))[None], _edge_matrix(example)])
    names = ["example"] + list(EDGES)
    y, valid, J = values_and_jacobian(method, OUTPUTS)(jnp.asarray(P))
    y, J = np.asarray(y), np.asarray(J)
    assert np.asarray(valid).all() and np.isfinite(y).all() and np.isfinite(J).all()
    cf = vi.simulate(*unpack(jnp.asarray(P.T)), throw=False)
    f = jax.jit(lambda q: observables_fn(method, OUTPUTS)(q)[0])
    for i, name in enumerate(names):
        mat, sc = unpack(jnp.asarray(P[i]))
        ref = scipy_model.integrate(
            mat, sc, float(cf.omega_x[i]), float(cf.omega_s[i]), contact_end=contact_end
        )
        speed = math.hypot(float(sc.v_normal), float(sc.v_tangential))
        row = dict(zip(OUTPUTS, y[i]))
        for k in ("restitution", "contact_time", "max_compression"):
            assert row[k] == pytest.approx(ref[k], rel=1e-8), (name, k)
        assert abs(row["v_tangential_exit"] - ref["v_tangential_exit"]) <= 1e-7 * speed, name
        if name not in NO_FD:
            assert_jacobian_close(
                J[i], central_fd(f, P[i]), P[i], y[i], rtol=1e-6, msg=f"{contact_end}/{name}"
            )


def test_normal_only_and_trajectory_errors(example):
    """tangential=False computes Eq. (25) alone (tangential fields 0, normal ones unchanged);
    trajectories need Numerical and say so."""
    full = vi.simulate(*example, vi.Similarity())
    normal = vi.simulate(*example, vi.Similarity(), tangential=False)
    assert float(normal.v_tangential_exit) == 0.0 and float(normal.spin_exit) == 0.0
    assert float(normal.restitution) == float(full.restitution)
    with pytest.raises(NotImplementedError, match="Numerical"):
        vi.trajectory(*example, jnp.linspace(0, 1e-3, 3), method=vi.Similarity())
    with pytest.raises(ValueError, match="contact_end"):
        vi.Similarity(contact_end="gap")


def test_normal_only_invalid_entries_are_flagged_with_the_stand_in_s_values(example):
    """Normal only, an entry outside the domain (tan_E = 0.45) is flagged and holds Similarity's own
    finite values at the stand-in inputs of ``_domain.sanitize`` (E'' = 0 there), not closed-form
    ones (the program computes no closed-form field); the valid entries are those of the full
    model."""
    material, scene = example
    E = float(material.E_storage)
    batch = dataclasses.replace(
        material, E_storage=jnp.array([E, E]), E_loss=jnp.array([0.45 * E, 0.1 * E])
    )
    r = vi.simulate(batch, scene, vi.Similarity(), tangential=False, throw=False)
    assert np.asarray(r.valid).tolist() == [False, True]
    assert vi.Status(int(r.status[0])) == vi.Status.TAN_E_OUT_OF_DOMAIN
    stand_in = vi.simulate(
        dataclasses.replace(material, E_loss=0.0), scene, vi.Similarity(), tangential=False
    )
    full = vi.simulate(batch, scene, vi.Similarity(), throw=False)
    for k in (
        "restitution",
        "contact_time",
        "compression_time",
        "max_compression",
        "v_normal_exit",
    ):
        got = np.asarray(getattr(r, k))
        assert got[0] == pytest.approx(float(getattr(stand_in, k)), rel=1e-13), k
        assert got[1] == pytest.approx(float(getattr(full, k)[1]), rel=1e-13), k
    closed_form_time = float(
        vi.simulate(dataclasses.replace(material, E_loss=0.0), scene).contact_time
    )
    # Hertz's time, not the closed form's
    assert abs(float(r.contact_time[0]) / closed_form_time - 1) > 1e-3


def test_shipped_tableau_is_diffraxs_dopri8():
    """viscoimpact_jax/_method/dopri8.py (generated, so that Similarity needs no diffrax import)
    holds diffrax.Dopri8's tableau, and it is consistent: each row of A sums to its c, and the
    weights sum to 1 (the error weights to 0)."""
    import diffrax

    from viscoimpact_jax._method import dopri8 as _dopri8

    t = diffrax.Dopri8.tableau
    assert len(_dopri8.A_LOWER) == len(t.a_lower)
    for got, want in zip(_dopri8.A_LOWER, t.a_lower):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want, dtype=float))
    for name, want in (("B_SOL", t.b_sol), ("B_ERROR", t.b_error), ("C", t.c)):
        np.testing.assert_array_equal(
            np.asarray(getattr(_dopri8, name)), np.asarray(want, dtype=float)
        )
    np.testing.assert_allclose([sum(r) for r in _dopri8.A_LOWER], _dopri8.C, rtol=0, atol=1e-14)
    assert abs(sum(_dopri8.B_SOL) - 1) < 1e-14 and abs(sum(_dopri8.B_ERROR)) < 1e-14
