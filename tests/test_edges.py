"""Named edge cases (jaxoplanet-style edge grid): values and gradients at the limits of the domain,
for both methods, float64 with a float32 subset. Values are checked against limits known in closed
form or against scipy DOP853 (benchmarks/scipy_model.py); gradients against central differences
where a step fits."""

from __future__ import annotations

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
    rows_with_changes,
    unpack,
    values_and_jacobian,
)

import viscoimpact_jax as vi

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import scipy_model  # noqa: E402

OUTPUTS = ("restitution", "contact_time", "max_compression", "v_tangential_exit", "spin_exit")
E0 = 2e6
G0 = E0 / 3


def _sphere_mass(R):
    return 4 / 3 * math.pi * R**3 * 7800.0


# name -> changes to the worked example (E' = 2 MPa, tan_E = tan_G = 0.2, R = 1 cm, 1 m/s at 45
# degrees)
EDGES = {
    "tan_E=0": dict(E_loss=0.0),
    "tan_E=1e-12": dict(E_loss=E0 * 1e-12),
    "tan_E=1/3-1e-9": dict(E_loss=E0 * (1 / 3 - 1e-9)),
    "tan_G=0": dict(G_loss=0.0),
    "tan_G=1-1e-9": dict(G_loss=G0 * (1 - 1e-9)),
    "normal_incidence": dict(v_tangential=0.0, spin=0.0),
    "v=1e-4": dict(v_normal=1e-4, v_tangential=1e-4),
    "v=100": dict(
        E_storage=2e11, E_loss=2e10, G_storage=8e10, G_loss=8e9, v_normal=100.0, v_tangential=30.0
    ),
    "E=1e5": dict(
        E_storage=1e5, E_loss=2e4, G_storage=1e5 / 3, G_loss=2e4 / 3, v_normal=0.1, v_tangential=0.1
    ),
    "E=1e12": dict(E_storage=1e12, E_loss=2e11, G_storage=1e12 / 3, G_loss=2e11 / 3),
    "R=1e-5": dict(radius=1e-5, mass=_sphere_mass(1e-5)),
    "R=1": dict(
        radius=1.0,
        mass=_sphere_mass(1.0),
        E_storage=2e9,
        E_loss=4e8,
        G_storage=2e9 / 3,
        G_loss=4e8 / 3,
    ),
    "backspin": dict(spin=-100.0, v_tangential=2.0),
}
# FD needs both x - h and x + h inside the domain
NO_FD = {"tan_E=0", "tan_E=1/3-1e-9", "tan_G=0", "tan_G=1-1e-9"}


def _edge_matrix(example):
    return rows_with_changes(*example, EDGES.values())


def _evaluate(method, dtype, P):
    """Values, validity and jacfwd of OUTPUTS at every edge row (one compile per method and
    dtype)."""
    y, valid, J = values_and_jacobian(method, OUTPUTS)(jnp.asarray(P, dtype=dtype))
    return np.asarray(y, dtype=np.float64), np.asarray(valid), np.asarray(J, dtype=np.float64)


METHODS = {"closed_form": vi.ClosedForm(), "numerical": vi.Numerical(rtol=1e-10, atol=1e-13)}


@pytest.mark.parametrize("name", list(METHODS))
def test_edge_grid_float64(example, name):
    method = METHODS[name]
    P = _edge_matrix(example)
    y, valid, J = _evaluate(method, jnp.float64, P)
    assert valid.all(), [e for e, v in zip(EDGES, valid) if not v]
    assert np.isfinite(y).all() and np.isfinite(J).all()
    assert np.all((y[:, 0] > 0) & (y[:, 0] <= 1 + 1e-12)) and np.all(y[:, 1] > 0)
    cf = vi.simulate(*unpack(jnp.asarray(P.T)), throw=False)
    g = jax.jit(lambda q: observables_fn(method, OUTPUTS)(q)[0])
    for i, edge in enumerate(EDGES):
        row = dict(zip(OUTPUTS, y[i]))
        mat, sc = unpack(jnp.asarray(P[i]))
        V = float(sc.v_normal)
        if name == "numerical":  # the nonlinear equations: an independent integration
            ref = scipy_model.integrate(mat, sc, float(cf.omega_x[i]), float(cf.omega_s[i]))
            speed = math.hypot(V, float(sc.v_tangential))
            for k in ("restitution", "contact_time", "max_compression"):
                assert row[k] == pytest.approx(ref[k], rel=1e-7), (edge, k)
            assert abs(row["v_tangential_exit"] - ref["v_tangential_exit"]) <= 1e-7 * speed, edge
        if edge == "tan_E=0":
            assert row["restitution"] == pytest.approx(1.0, abs=1e-9)
            x_m = row["max_compression"]  # = Hertz's x_max here
            # closed form: pi x_m / V (docs/model.md C)
            hertz = 2.9432752 if name == "numerical" else math.pi
            assert row["contact_time"] == pytest.approx(hertz * x_m / V, rel=1e-6)
        if edge == "tan_E=1e-12":
            assert 1 - 1e-10 < row["restitution"] < 1
            assert J[i, 0, ALL_FIELDS.index("E_loss")] < 0
        if edge == "tan_E=1/3-1e-9" and name == "closed_form":
            # Eq. (39)
            assert row["restitution"] == pytest.approx((math.pi - 1) / (math.pi + 1), rel=1e-8)
        if edge == "normal_incidence":
            assert row["v_tangential_exit"] == 0.0 and row["spin_exit"] == 0.0
        if edge not in NO_FD:
            p = P[i]
            assert_jacobian_close(
                J[i],
                central_fd(g, p),
                p,
                y[i],
                rtol=1e-6 if name == "closed_form" else 1e-4,
                msg=f"{name}/{edge}",
            )


@pytest.mark.parametrize("name", list(METHODS))
def test_edge_grid_float32(example, name):
    """Float32 subset: finite values and gradients everywhere; values near float64. 1/3 - 1e-9 and 1
    - 1e-9 round to the bounds in float32 (eps 1.2e-7), so the float32 grid uses margins of 1e-6."""
    method = METHODS[name] if name == "closed_form" else vi.Numerical(rtol=1e-6, atol=1e-9)
    P = _edge_matrix(example)
    names = list(EDGES)
    P[names.index("tan_E=1/3-1e-9"), ALL_FIELDS.index("E_loss")] = E0 * (1 / 3 - 1e-6)
    P[names.index("tan_G=1-1e-9"), ALL_FIELDS.index("G_loss")] = G0 * (1 - 1e-6)
    y32, valid, J32 = _evaluate(method, jnp.float32, P)
    y64, _, _ = _evaluate(METHODS[name], jnp.float64, P)
    assert valid.all() and np.isfinite(y32).all() and np.isfinite(J32).all()
    speed = np.hypot(P[:, ALL_FIELDS.index("v_normal")], P[:, ALL_FIELDS.index("v_tangential")])
    scale = np.abs(y64).copy()
    scale[:, 3] = np.maximum(scale[:, 3], speed)  # v_tangential_exit relative to |v|
    scale[:, 4] = np.maximum(scale[:, 4], speed / P[:, ALL_FIELDS.index("radius")])
    err = np.abs(y32 - y64) / scale
    assert err.max() < (1e-4 if name == "closed_form" else 2e-5), (
        list(EDGES)[int(err.max(1).argmax())],
        err.max(),
    )


@pytest.mark.parametrize("name", list(METHODS))
def test_trajectory_at_contact_start_and_end(example, name):
    """x -> 0 at t = 0 and t = contact_time: values 0, velocities and gradients finite."""
    method = METHODS[name]
    p0 = np.array(pack(*example))
    tau = float(vi.simulate(*unpack(jnp.asarray(p0)), method=method).contact_time)

    def traj(p):
        tr = vi.trajectory(
            *unpack(p), jnp.asarray([0.0, 0.5 * tau, tau]), method=method, throw=False
        )
        return jnp.stack([tr.x, tr.x_dot, tr.y, tr.y_dot, tr.y_s, tr.y_s_dot, tr.y_phi])

    v = np.asarray(jax.jit(traj)(jnp.asarray(p0)))
    J = np.asarray(jax.jit(jax.jacfwd(traj))(jnp.asarray(p0)))
    assert np.isfinite(v).all() and np.isfinite(J).all()
    x_m = float(vi.simulate(*unpack(jnp.asarray(p0)), method=method).max_compression)
    # x(tau) = 0 on the method's own contact end
    assert v[0, 0] == 0.0 and abs(v[0, 2]) < 1e-6 * x_m
    assert v[1, 0] == pytest.approx(float(example[1].v_normal))  # x'(0) = V0x
    np.testing.assert_allclose(v[2], v[4] + v[6], rtol=1e-12, atol=1e-18)  # y = y_s + y_phi
