"""Validity domain: eager errors name parameter, value and bound; under jit, flags and finite
fillers."""

from __future__ import annotations

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import BACKEND_COMPILE, jax_events, simulate_jit

import viscoimpact_jax as vi

BASE_M = dict(
    E_storage=2e6, E_loss=4e5, G_storage=2e6 / 3, G_loss=2e6 / 15, k_p=math.sqrt(2), k_h=1.0
)
BASE_S = dict(radius=0.01, mass=0.0326726, v_normal=1.0, v_tangential=1.0, spin=0.0)


def _make(**kw):
    m = {**BASE_M, **{k: v for k, v in kw.items() if k in BASE_M}}
    s = {**BASE_S, **{k: v for k, v in kw.items() if k in BASE_S}}
    return vi.Material(**m), vi.Scene(**s)


CASES = [
    (dict(E_loss=0.4 * 2e6), "TAN_E_OUT_OF_DOMAIN", ["tan_E", "0.4", "1/3", "Eq. 79"]),
    (dict(E_loss=2e6 / 3), "TAN_E_OUT_OF_DOMAIN", ["tan_E", "0.333333", "1/3"]),
    (dict(G_loss=2e6 / 3), "TAN_G_OUT_OF_DOMAIN", ["tan_G", "= 1 ", "< 1", "Eq. 83"]),
    (dict(mass=-1.0), "NONPOSITIVE_INPUT", ["mass", "-1.0", "> 0"]),
    (dict(radius=0.0), "NONPOSITIVE_INPUT", ["radius", "0.0", "> 0"]),
    (dict(v_normal=-2.0), "NONPOSITIVE_INPUT", ["v_normal", "-2.0", "> 0"]),
    (dict(E_storage=-5.0), "NONPOSITIVE_INPUT", ["E_storage", "-5.0", "> 0"]),
    (dict(k_p=0.0), "NONPOSITIVE_INPUT", ["k_p", "0.0", "> 0"]),
    (dict(G_loss=-1.0), "NONPOSITIVE_INPUT", ["G_loss", "-1.0", ">= 0"]),
    (dict(v_normal=float("nan")), "NONFINITE_INPUT", ["v_normal", "nan", "finite"]),
    (
        dict(E_storage=1e3, E_loss=100.0, v_normal=30.0),
        "DEFORMATION_TOO_LARGE",
        ["x_m / R", "< 1.4", "q_xm"],
    ),
]


@pytest.mark.parametrize("kw,status,words", CASES)
def test_eager_error_names_parameter_value_and_bound(kw, status, words):
    m, s = _make(**kw)
    with pytest.raises(ValueError) as info:
        vi.simulate(m, s)
    for w in words:
        assert w in str(info.value), (w, str(info.value))


@pytest.mark.parametrize("kw,status,words", CASES)
def test_under_jit_flag_and_finite_filler(kw, status, words):
    m, s = _make(**kw)
    r = simulate_jit(m, s)
    assert not bool(r.valid)
    assert vi.Status(int(r.status)).name == status
    for leaf in jax.tree_util.tree_leaves(r):
        assert np.all(np.isfinite(np.asarray(leaf, dtype=float)))


def test_batch_error_names_index_and_jit_flags_only_bad_entries():
    m = vi.Material(
        jnp.array([2e6, 2e6, 2e6]), jnp.array([4e5, 9e5, 4e5]), 2e6 / 3, 2e6 / 15, math.sqrt(2)
    )
    s = vi.Scene(0.01, 0.0326726, 1.0, 1.0)
    with pytest.raises(ValueError, match=r"tan_E = E_loss / E_storage = 0.45 at index 1 .*1 of 3"):
        vi.simulate(m, s)
    r = simulate_jit(m, s)
    np.testing.assert_array_equal(np.asarray(r.valid), [True, False, True])


def test_gradient_of_invalid_entry_is_zero_not_nan():
    s = vi.Scene(0.01, 0.0326726, 1.0, 1.0)

    def f(e2):
        m = vi.Material(2e6, e2, 2e6 / 3, 2e6 / 15, 1.4)
        return vi.simulate(m, s, throw=False).v_tangential_exit

    g = jax.grad(f)(1.5e6)
    assert float(g) == 0.0


def test_large_deformation_warns_and_flags():
    m, s = _make()  # the paper's example: x_m / R = 0.14
    with pytest.warns(vi.LargeDeformationWarning, match="0.14"):
        r = vi.simulate(m, s)
    assert not bool(r.small_deformation) and bool(r.valid)
    m2, s2 = _make(E_storage=2e8, E_loss=4e7)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r2 = vi.simulate(m2, s2)
    assert bool(r2.small_deformation)


def test_status_enum_messages():
    for code in vi.Status:
        assert isinstance(code.message, str) and code.message


@pytest.mark.parametrize("method", [vi.ClosedForm(), vi.Similarity(), vi.Numerical()], ids=type)
def test_a_second_eager_call_of_the_same_shapes_compiles_nothing(method):
    """Eager simulate used to run the model op by op, tracing and compiling its loops (the slip
    check's bisection, the tangential scan, the adaptive integrator) again at every call: 0.3-5 s
    per call. A second call with other values of the same shapes and dtypes now compiles nothing,
    and its values are its own."""
    first = vi.simulate(*_make(), method=method)
    with jax_events(BACKEND_COMPILE) as compiles:
        second = vi.simulate(*_make(E_loss=2e5, v_normal=1.5), method=method)
    assert compiles == []
    # half the loss modulus: a livelier rebound
    assert float(second.restitution) > float(first.restitution)
