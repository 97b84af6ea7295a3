"""Derivatives through the numerical method against central finite differences (float64): the
Sundman-transformed system of viscoimpact_jax._method.nonlinear is smooth, so AD must match FD to
1e-4."""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import ALL_FIELDS, assert_jacobian_close, observables_fn, rows_with_changes

import viscoimpact_jax as vi

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_accuracy  # noqa: E402

OUTPUTS = (
    "restitution",
    "contact_time",
    "compression_time",
    "max_compression",
    "v_tangential_exit",
    "spin_exit",
)
TIGHT = dict(rtol=1e-10, atol=1e-13)

# Named points across the domain; each is a change to the worked example (E' = 2 MPa, tan_E = 0.25,
# ...).
POINTS = {
    "example": {},
    "near_elastic": dict(E_loss=2e6 * 1e-4, G_loss=(2e6 / 3) * 1e-4),  # tan_E, tan_G -> 0
    "near_bounds": dict(E_loss=2e6 * 0.33, G_loss=(2e6 / 3) * 0.99),  # tan_E -> 1/3, tan_G -> 1
    "stiff_fast": dict(
        E_storage=2e11, E_loss=2e10, G_storage=8e10, G_loss=8e9, v_normal=30.0, v_tangential=5.0
    ),
    "grazing_backspin": dict(v_normal=0.1, v_tangential=1.1, spin=-50.0),
    "soft_slow": dict(
        E_storage=1e6, E_loss=1e5, G_storage=3e5, G_loss=6e4, v_normal=0.01, v_tangential=0.02
    ),
}


def _observables(method):
    f = observables_fn(method, OUTPUTS)
    return lambda p: f(p)[0]


def _points(example):
    return rows_with_changes(*example, POINTS.values())


def _fd_points(P, rel_step=1e-5):
    """The central-difference perturbations of each row of P: (2 n d, d) points and the steps H (n,
    d)."""
    n, d = P.shape
    H = np.where(P != 0, rel_step * np.abs(P), rel_step)
    plus = P[:, None, :] + np.eye(d)[None] * H[:, None, :]
    minus = P[:, None, :] - np.eye(d)[None] * H[:, None, :]
    return np.concatenate([plus.reshape(-1, d), minus.reshape(-1, d)]), H


def _fd_from(out, H):
    """Central differences (n, outputs, fields) from f at the points of ``_fd_points``."""
    n, d = H.shape
    fp, fm = out[: n * d].reshape(n, d, -1), out[n * d :].reshape(n, d, -1)
    return np.moveaxis((fp - fm) / (2 * H[:, :, None]), 1, 2)


# jax.jacfwd at the worked example (the first row of _points), per contact end, from the test below:
# the reverse-mode test compares with it instead of compiling another forward-mode program of the
# integrator
_EXAMPLE_JACOBIAN = {}


@pytest.mark.slow
@pytest.mark.parametrize("contact_end", ["overlap", "force"])
def test_jacfwd_matches_central_differences(example, contact_end):
    """Every observable w.r.t. every Material and Scene field, at every named point, to 1e-4
    (elasticities). An extra row at tan_E = tan_G = 0 exactly (beta = 0: FD would step outside the
    domain there) is checked for finite values and gradients and for restitution = 1."""
    f = _observables(vi.Numerical(contact_end=contact_end, **TIGHT))
    P = _points(example)
    elastic = P[0].copy()
    elastic[ALL_FIELDS.index("E_loss")] = elastic[ALL_FIELDS.index("G_loss")] = 0.0
    # and 40 scenes of the benchmark grid (tan_E to 0.33, tan_G to 0.99, 0.01-30 m/s, 1 MPa-200 GPa)
    g = bench_accuracy.grid(40, seed=3)
    G = np.stack([g[k] for k in ALL_FIELDS], axis=1)
    rows = np.vstack([P, elastic[None], G])
    J_ad = np.asarray(jax.jit(jax.vmap(jax.jacfwd(f)))(jnp.asarray(rows)))
    _EXAMPLE_JACOBIAN[contact_end] = J_ad[0]
    perturbed, H = _fd_points(P)
    # one program for both
    out = np.asarray(jax.jit(jax.vmap(f))(jnp.asarray(np.vstack([rows, perturbed]))))
    values, J_fd = out[: len(rows)], _fd_from(out[len(rows) :], H)
    assert np.isfinite(J_ad).all() and np.isfinite(values).all()
    assert values[len(P), 0] == pytest.approx(1.0, abs=1e-9)
    for i, name in enumerate(POINTS):
        assert_jacobian_close(
            J_ad[i], J_fd[i], P[i], values[i], rtol=1e-4, msg=f"{contact_end}/{name}"
        )


@pytest.mark.slow
def test_reverse_mode_matches_forward_mode(example):
    """jax.grad (mode="reverse") equals jax.jacfwd (mode="forward") at the worked example; the
    reverse mode with the looped Runge-Kutta stages (a third of the compile time), the forward mode
    with the default unrolled ones, so that the two variants' derivatives are compared too."""
    p = jnp.asarray(_points(example)[0])
    J = _EXAMPLE_JACOBIAN.get("overlap")
    if J is None:  # run on its own
        J = np.asarray(jax.jit(jax.jacfwd(_observables(vi.Numerical(**TIGHT))))(p))
    fwd = J[[0, 4]]
    rev_f = _observables(vi.Numerical(mode="reverse", unroll_stages=False, **TIGHT))
    # restitution + 1e3 v_t_exit
    rev = jax.jit(jax.grad(lambda q: rev_f(q)[0] + 1e3 * rev_f(q)[4]))(p)
    np.testing.assert_allclose(
        np.asarray(rev), np.asarray(fwd[0] + 1e3 * fwd[1]), rtol=1e-8, atol=1e-20
    )
