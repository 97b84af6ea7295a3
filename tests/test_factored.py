"""The factored closed form (scene factors computed once, used by the fit) equals the closed form:
against the independent numpy model, against ClosedForm in both dtypes and at the domain's edges,
and in its derivatives (against finite differences of the numpy model)."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import viscoimpact_jax as vi
from viscoimpact_jax._factored import OUTPUTS, factored_observables, scene_factors

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import numpy_model  # noqa: E402
from helpers import simulate_jit  # noqa: E402

KEYS = ("E1", "E2", "G1", "G2", "k_p", "k_h", "R", "m", "V", "vt", "w")


@jax.jit
def _factored(E1, E2, G1, G2, k_p, k_h, R, m, V, v_t, w):
    """The factored closed form of a scene in the lab's convention (v_t the centre's velocity):
    scene_factors takes the paper's V0y = v_t - R w."""
    f = scene_factors(R, m, V, v_t - R * w, w)
    out, valid = factored_observables(E1, E2, G1, G2, k_p, k_h, f)
    return out, valid


def _edge_inputs(dtype=np.float64):
    """Random impacts plus the edges: tan_E -> 0 and 1/3, tan_G -> 0 and 1, no tangential motion,
    pure spin, soft and stiff, slow and fast, and deformations too large for the tangential motion
    (q_xm <= 0)."""
    d = numpy_model.random_inputs(64, seed=11)
    d["E2"][:4] = d["E1"][:4] * np.array([0.0, 1e-12, 1 / 3 - 1e-9, 0.3333])
    d["G2"][4:8] = d["G1"][4:8] * np.array([0.0, 1e-12, 1 - 1e-9, 0.9999])
    d["vt"][8], d["w"][8] = 0.0, 0.0
    d["vt"][9], d["w"][9] = 0.0, 30.0
    for i, E1, V in (
        (10, 1e3, 20.0),
        (11, 1e12, 1e-3),
    ):  # soft and fast (x_m > 1.4 R); stiff and slow
        d["E1"][i], d["E2"][i], d["G1"][i], d["G2"][i], d["V"][i] = (
            E1,
            0.1 * E1,
            E1 / 3,
            0.05 * E1,
            V,
        )
    return {k: v.astype(dtype) for k, v in d.items()}


def test_matches_numpy_model():
    d = numpy_model.random_inputs(200, seed=5)
    ref = numpy_model.closed_form(*(d[k] for k in KEYS))
    out, valid = _factored(*(jnp.asarray(d[k]) for k in KEYS))
    assert np.all(np.asarray(valid))
    for name, want in zip(OUTPUTS, ref):
        np.testing.assert_allclose(
            np.asarray(out[name]), want, rtol=1e-10, atol=1e-12, err_msg=name
        )


@pytest.mark.parametrize("dtype, rtol", [(np.float64, 1e-12), (np.float32, 2e-5)])
def test_matches_closed_form_at_the_edges(dtype, rtol):
    d = _edge_inputs(dtype)
    r = simulate_jit(
        vi.Material(*(d[k] for k in KEYS[:6])), vi.Scene(*(d[k] for k in KEYS[6:])), throw=False
    )
    out, valid = _factored(*(jnp.asarray(d[k]) for k in KEYS))
    # float32 rounds tan_E = 1/3 - 1e-9 onto the bound: outside the domain there
    ok = np.asarray(r.valid)
    assert ok.sum() >= len(ok) - 3
    assert not ok[10] and not np.asarray(valid)[10]  # too deep: flagged by both
    assert np.all(np.asarray(valid)[ok])
    for name in OUTPUTS:
        got, want = np.asarray(out[name]), np.asarray(getattr(r, name))
        assert got.dtype == dtype
        assert np.all(np.isfinite(got)), name  # fillers where flagged
        scale = np.max(np.abs(want[ok]))  # the tangential outputs cross zero
        np.testing.assert_allclose(got[ok], want[ok], rtol=rtol, atol=rtol * scale, err_msg=name)


def test_only_the_requested_outputs():
    d = numpy_model.random_inputs(8, seed=2)
    fac = scene_factors(*(d[k] for k in KEYS[6:]))
    out, _ = factored_observables(*(d[k] for k in KEYS[:6]), fac, outputs=("contact_time",))
    assert set(out) == {"contact_time"}
    with pytest.raises(ValueError, match="unknown outputs"):
        factored_observables(*(d[k] for k in KEYS[:6]), fac, outputs=("max_compression",))


def test_material_derivatives_against_finite_differences():
    """d outputs / d (E', E'', G', G'', k_p) by forward mode, against central differences of the
    numpy model."""
    d = numpy_model.random_inputs(16, seed=9)
    scenes = [d[k] for k in KEYS[6:]]
    R, m, V, v_t, w = (jnp.asarray(v) for v in scenes)
    fac = scene_factors(R, m, V, v_t - R * w, w)  # it takes the paper's V0y
    p0 = np.array([3e7, 4e6, 1e7, 2e6, 1.4])

    def f(p):
        out, _ = factored_observables(p[0], p[1], p[2], p[3], p[4], 1.0, fac)
        return jnp.stack([out[o] for o in OUTPUTS])

    J = np.asarray(jax.jit(jax.jacfwd(f))(jnp.asarray(p0)))  # (4, 16, 5)
    for i in range(5):
        h = 1e-6 * p0[i]
        up, dn = p0.copy(), p0.copy()
        up[i] += h
        dn[i] -= h

        def model(p):
            return np.stack(np.broadcast_arrays(*numpy_model.closed_form(*p, 1.0, *scenes)))

        fd = (model(up) - model(dn)) / (2 * h)
        scale = np.max(np.abs(fd), axis=1, keepdims=True) + 1e-300
        np.testing.assert_allclose(
            J[..., i] / scale, fd / scale, atol=1e-6, err_msg=f"parameter {i}"
        )
