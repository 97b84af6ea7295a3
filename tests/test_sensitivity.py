"""viscoimpact_jax.sensitivity: against central differences, and the exact scaling laws of the
closed form."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import ALL_FIELDS, assert_jacobian_close, central_fd, rows_with_changes, unpack

import viscoimpact_jax as vi
from viscoimpact_jax._method import closed_form as _closed_form

OUTPUTS = ("restitution", "contact_time", "v_tangential_exit", "spin_exit")


def _points(example, changes):
    return rows_with_changes(*example, changes)


def _as_inputs(P):
    return unpack(jnp.asarray(P.T))


def _jacobians(S, n):
    """(n, outputs, 11) from a Sensitivity over a batch of n scenes (friction, inf here, left
    out)."""
    return np.stack(
        [
            [
                [np.ravel(S.derivatives[o][p])[i] for p in S.parameters if p != "friction"]
                for o in S.outputs
            ]
            for i in range(n)
        ]
    )


POINTS = [
    dict(),
    dict(spin=-35.0, v_tangential=2.0),
    dict(E_storage=2e9, E_loss=5e8, G_storage=8e8, G_loss=4e8, v_normal=10.0),
]


# the numerical method with the looped stages of the fit's derivative programs (they compile in a
# third of the time; both variants' values are checked against scipy in tests/test_ode.py)
@pytest.mark.parametrize(
    "method, rtol",
    [(vi.ClosedForm(), 1e-6), (vi.Numerical(rtol=1e-10, atol=1e-13, unroll_stages=False), 1e-4)],
    ids=["closed_form", "numerical"],
)
def test_matches_central_differences(example, method, rtol):
    P = _points(example, POINTS)
    S = vi.sensitivity(*_as_inputs(P), outputs=OUTPUTS, method=method, relative=False)
    assert tuple(p for p in S.parameters if p != "friction") == ALL_FIELDS
    # no slip: mu = inf does not act
    assert all(np.all(S.derivatives[o]["friction"] == 0) for o in OUTPUTS)
    J_ad = _jacobians(S, len(P))
    f = jax.jit(
        jax.vmap(
            lambda p: jnp.stack(
                [getattr(vi.simulate(*unpack(p), method=method, throw=False), o) for o in OUTPUTS]
            )
        )
    )
    for i, p in enumerate(P):
        g = lambda q: f(q[None])[0]  # noqa: E731
        assert_jacobian_close(
            J_ad[i], central_fd(g, p), p, g(jnp.asarray(p)), rtol=rtol, msg=f"{method}/{POINTS[i]}"
        )
    # relative=True is the elasticity p/out * d out/d p of the same derivatives
    E = _jacobians(vi.sensitivity(*_as_inputs(P), outputs=OUTPUTS, method=method), len(P))
    vals = np.stack([[np.ravel(S.values[o])[i] for o in OUTPUTS] for i in range(len(P))])
    np.testing.assert_allclose(E, J_ad * P[:, None, :] / vals[:, :, None], rtol=1e-12, atol=1e-300)


def test_exact_scaling_laws_of_the_closed_form():
    rng = np.random.default_rng(4)
    n = 25
    E1 = 10 ** rng.uniform(6, 10, n)
    m = vi.Material(
        E1,
        E1 * rng.uniform(0.01, 0.32, n),
        E1 / 3,
        E1 / 3 * rng.uniform(0.01, 0.9, n),
        rng.uniform(1, 1.6, n),
    )
    R = 10 ** rng.uniform(-3, -1.5, n)
    s = vi.Scene(
        R,
        4 / 3 * np.pi * R**3 * 7800,
        rng.uniform(0.1, 5, n),
        rng.uniform(0.1, 3, n),
        rng.uniform(-30, 30, n),
    )
    S = vi.sensitivity(m, s, outputs=("restitution", "contact_time"))
    assert np.all(S.valid)
    e, t = S.derivatives["restitution"], S.derivatives["contact_time"]
    for p in ("k_p", "v_normal", "mass", "radius"):
        np.testing.assert_allclose(e[p], 0.0, atol=1e-10, err_msg=p)
    np.testing.assert_allclose(e["E_storage"] + e["E_loss"], 0.0, atol=1e-10)
    for p, want in (("k_p", -0.4), ("v_normal", -0.2), ("mass", 0.4), ("radius", -0.2)):
        np.testing.assert_allclose(t[p], want, atol=1e-10, err_msg=p)
    # tau ~ (k_p E')^(-2/5) f(tan_E)
    np.testing.assert_allclose(t["E_storage"] + t["E_loss"], -0.4, atol=1e-10)
    for out in (e, t):
        for p in ("G_storage", "G_loss", "k_h", "v_tangential", "spin"):
            assert np.all(out[p] == 0.0), p  # exactly: the tangential model is not even traced


def test_to_frame_and_undefined_elasticity(example):
    material, scene = example
    normal = vi.Scene(scene.radius, scene.mass, scene.v_normal)  # v_tangential = spin = 0
    S = vi.sensitivity(material, normal, outputs=("restitution", "v_tangential_exit"))
    df = S.to_frame()
    assert list(df.columns) == ["value", *ALL_FIELDS[:6], "friction", *ALL_FIELDS[6:]]
    assert df.shape == (2, 13)
    assert df.loc[(0, "v_tangential_exit"), "value"] == 0.0
    # ln(0) undefined: NaN, documented
    assert np.isnan(df.loc[(0, "v_tangential_exit"), "E_storage"])
    assert df.loc[(0, "restitution"), "spin"] == 0.0  # p = 0: elasticity 0


def test_tangential_model_not_traced_when_not_needed(example, monkeypatch):
    def boom(*a, **k):
        raise AssertionError("tangential model traced")

    monkeypatch.setattr(_closed_form, "tangential_solution", boom)
    material, scene = example
    # fresh batch shapes force a new trace
    scenes = vi.Scene(jnp.full(7, 0.01), scene.mass, scene.v_normal, jnp.full(7, 1.0), 0.0)
    vi.sensitivity(material, scenes, outputs=("restitution", "contact_time"))
    vi.simulate_batch(
        material, vi.Scene(np.full(9, 0.01), 0.03, 1.0, 1.0), outputs=("contact_time",)
    )
    # V0y = spin = 0
    vi.simulate_batch(
        material, vi.Scene(np.full(11, 0.01), 0.03, 1.0), outputs=("v_tangential_exit",)
    )
    with pytest.raises(AssertionError, match="tangential model traced"):
        vi.simulate_batch(
            material, vi.Scene(np.full(13, 0.01), 0.03, 1.0, 1.0), outputs=("v_tangential_exit",)
        )


def test_bad_inputs():
    with pytest.raises(ValueError, match="unknown output"):
        vi.sensitivity(
            vi.Material(2e6, 4e5, 7e5, 1e5, 1.4), vi.Scene(0.01, 0.03, 1.0), outputs=("speed",)
        )
    with pytest.raises(ValueError, match="E_loss"):
        vi.sensitivity(vi.Material(2e6, 9e5, 7e5, 1e5, 1.4), vi.Scene(0.01, 0.03, 1.0))
