"""Property-based tests (hypothesis) over the whole validity domain, both methods.

Each example is a batch of BATCH scenes evaluated by one jitted function per method and dtype, so
that hypothesis never triggers a recompile; seeded (derandomize=True) and kept small. Heavy sweeps
live in benchmarks/stability_map.py and benchmarks/bench_accuracy.py."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import ALL_FIELDS, observables_fn, unpack, values_and_jacobian
from hypothesis import given, settings
from hypothesis import strategies as st

import viscoimpact_jax as vi

BATCH = 6
OUTPUTS = ("restitution", "contact_time", "v_tangential_exit", "spin_exit")
SETTINGS = dict(max_examples=12, deadline=None, derandomize=True, database=None)
METHODS = {"closed_form": vi.ClosedForm(), "numerical": vi.Numerical()}


@st.composite
def scene_rows(draw):
    """One point of the domain as the 11-vector of Material + Scene fields (SI units)."""
    u = lambda lo, hi: draw(st.floats(lo, hi, allow_nan=False, allow_infinity=False))  # noqa: E731
    E1 = 10 ** u(5, 12)
    tan_E = u(0, 0.3333)
    G1 = E1 / (2 * (1 + u(0, 0.5)))
    tan_G = u(0, 0.999)
    R = 10 ** u(-5, 0)
    speed = 10 ** u(-4, 2)
    angle = math.radians(u(1, 89))
    row = dict(
        E_storage=E1,
        E_loss=tan_E * E1,
        G_storage=G1,
        G_loss=tan_G * G1,
        k_p=u(0.5, 3),
        k_h=u(0, 2),
        radius=R,
        mass=4 / 3 * math.pi * R**3 * u(1000, 20000),
        v_normal=speed * math.sin(angle),
        v_tangential=speed * math.cos(angle),
        spin=u(-100, 100),
    )
    return [row[k] for k in ALL_FIELDS]


batches = st.lists(scene_rows(), min_size=BATCH, max_size=BATCH).map(np.asarray)


def evaluate(name, P, dtype=jnp.float64):
    """(values (n, 4), valid (n,), jacobian (n, 4, 11)) in one compiled call per (method, dtype)."""
    return tuple(
        np.asarray(a)
        for a in values_and_jacobian(METHODS[name], OUTPUTS)(jnp.asarray(P, dtype=dtype))
    )


def _with(P, field, values):
    Q = P.copy()
    Q[:, ALL_FIELDS.index(field)] = values
    return Q


def _check_batch(name, P, dtype):
    y, valid, J = evaluate(name, P, dtype)
    # valid or not: finite values and gradients
    assert np.isfinite(y).all() and np.isfinite(J).all()
    ok = valid
    assert np.all((y[ok, 0] > 0) & (y[ok, 0] <= 1 + 1e-6))  # restitution in (0, 1]
    assert np.all(y[ok, 1] > 0)  # contact_time > 0
    # restitution falls as tan_E rises (E'' up by 1 % of E', staying in the domain)
    i_E, i_L = ALL_FIELDS.index("E_storage"), ALL_FIELDS.index("E_loss")
    tan_up = np.minimum(P[:, i_L] / P[:, i_E] + 0.01, 0.3333)
    up = evaluate(name, _with(P, "E_loss", tan_up * P[:, i_E]), dtype)
    moved = ok & up[1] & (tan_up > P[:, i_L] / P[:, i_E] + 1e-3)
    assert np.all(up[0][moved, 0] < y[moved, 0])
    # contact_time falls as v_normal rises (by 10 %)
    faster = evaluate(name, _with(P, "v_normal", 1.1 * P[:, ALL_FIELDS.index("v_normal")]), dtype)
    both = ok & faster[1]
    assert np.all(faster[0][both, 1] < y[both, 1])
    return y, valid


@settings(**SETTINGS)
@given(batches)
def test_properties_closed_form_float64(P):
    _check_batch("closed_form", P, jnp.float64)


@pytest.mark.slow
@settings(**SETTINGS)
@given(batches)
def test_properties_numerical_float64(P):
    _check_batch("numerical", P, jnp.float64)


@pytest.mark.slow
@settings(**dict(SETTINGS, max_examples=6))
@given(batches)
def test_properties_float32_subset(P):
    for name in METHODS:
        _check_batch(name, P, jnp.float32)


def _values(name):
    return lambda p: observables_fn(METHODS[name], OUTPUTS)(p)[0]


_single = {name: jax.jit(_values(name)) for name in METHODS}
_batched = {name: jax.jit(jax.vmap(_values(name))) for name in METHODS}


@pytest.mark.slow
@settings(**SETTINGS)
@given(batches)
def test_vmap_equals_loop(P):
    """A batch equals its rows one by one, to 1e-12, for the closed form and the adaptive
    integration. Both sides are the same value program (the primal of the forward-mode program of
    ``evaluate`` is compiled differently and differs from it by ~1e-13: the step-size control then
    amplifies last bits)."""
    for name in METHODS:
        batch = np.asarray(_batched[name](jnp.asarray(P)))
        loop = np.stack([np.asarray(_single[name](jnp.asarray(p))) for p in P])
        np.testing.assert_allclose(batch, loop, rtol=1e-12, atol=1e-300, err_msg=name)


_traj = jax.jit(jax.vmap(lambda p, t: _traj_one(p, t)))


def _traj_one(p, frac):
    m, s = unpack(p)
    tau = vi.simulate(m, s, throw=False).contact_time
    tr = vi.trajectory(m, s, frac * tau, throw=False)
    return tr.y, tr.y_s, tr.y_phi, tr.valid


@settings(**SETTINGS)
@given(batches, st.lists(st.floats(0, 1), min_size=BATCH, max_size=BATCH))
def test_total_displacement_is_shear_plus_rolling(P, fracs):
    y, y_s, y_phi, valid = (np.asarray(a) for a in _traj(jnp.asarray(P), jnp.asarray(fracs)))
    scale = np.maximum(np.abs(y_s), np.abs(y_phi))
    # Eq. (6); the floor: subnormals
    assert np.all(np.abs(y - (y_s + y_phi)) <= 1e-12 * scale + 1e-300)


# --- extremes: never NaN or inf, never valid beyond what the arithmetic holds
# ---------------------------------

EXTREME_FIELDS = (
    "E_storage",
    "E_loss",
    "G_storage",
    "G_loss",
    "k_p",
    "k_h",
    "radius",
    "mass",
    "v_normal",
    "v_tangential",
    "spin",
)
_extreme_run = {}


def _extremes(dtype, method):
    """jit(simulate) per (method, dtype), every float field of the Rebound."""
    key = (type(method).__name__, dtype)
    if key not in _extreme_run:
        _extreme_run[key] = jax.jit(lambda m, s: vi.simulate(m, s, method=method, throw=False))
    return _extreme_run[key]


@settings(max_examples=6, deadline=None, derandomize=True, database=None)
@given(
    st.lists(st.floats(-300.0, 300.0), min_size=11 * 24, max_size=11 * 24),
    st.sampled_from(["closed_form", "similarity"]),
    st.sampled_from([np.float64, np.float32]),
)
def test_log_uniform_extremes_are_never_nan_or_valid_beyond_range(exponents, method_name, dtype):
    """24 scenes whose every field is 10^u, u log-uniform over -300-300 (the sign of v_tangential
    and spin drawn too), through ClosedForm and Similarity, in float64 and float32: no output of any
    entry is NaN or inf (friction_required may be +inf), and a valid entry has its fields within the
    precision's range (``viscoimpact_jax._domain.RANGES``)."""
    from viscoimpact_jax._domain import range_of

    method = {"closed_form": vi.ClosedForm(), "similarity": vi.Similarity()}[method_name]
    with np.errstate(over="ignore", under="ignore"):
        u = np.asarray(exponents, float).reshape(24, 11)
        values = (10.0**u) * np.where(np.arange(11) >= 9, np.sign(np.sin(7 * u)), 1.0)
        # overflow to inf, underflow to 0: edges the domain must flag too
        values = values.astype(dtype)
    fields = dict(zip(EXTREME_FIELDS, (jnp.asarray(values[:, i]) for i in range(11))))
    material = vi.Material(*(fields[k] for k in EXTREME_FIELDS[:6]))
    scene = vi.Scene(*(fields[k] for k in EXTREME_FIELDS[6:]))
    r = _extremes(dtype, method)(material, scene)
    for f in r.__dataclass_fields__:
        v = np.asarray(getattr(r, f))
        if v.dtype.kind == "f":
            ok = np.isfinite(v) | ((f == "friction_required") & (v == np.inf))
            assert ok.all(), (f, method_name, dtype, v[~ok][:3])
    valid = np.asarray(r.valid)
    lo, hi = range_of(dtype)
    positive = values[:, [0, 2, 4, 6, 7, 8]]
    assert np.all((positive[valid] >= lo) & (positive[valid] <= hi))
    assert np.all(np.abs(values[valid]) <= hi)
    assert np.all(np.asarray(r.status)[~valid] != 0)


def test_the_cases_that_gave_nan_with_valid_true():
    """The hostile inputs of the review: a normal speed of 1e-300 (main: valid with NaN tangential
    outputs), k_p = 1e300 (the CLI wrote NaN rows with valid = 1), v_normal = 1e300 (inf and NaN
    fillers): each entry is invalid with a status, every output finite, and an eager call names the
    value and the range."""
    m = vi.Material(2e6, 4e5, 2e6 / 3, 1e5, 1.4)
    cases = [
        (m, vi.Scene(0.005, 0.004, 1e-300, 1.0, 0.0)),
        (m, vi.Scene(0.005, 0.004, 1e300, 1.0, 0.0)),
        (vi.Material(2e6, 4e5, 2e6 / 3, 1e5, 1e300), vi.Scene(0.005, 0.004, 1.0, 1.0, 0.0)),
    ]
    for method in (vi.ClosedForm(), vi.Similarity()):
        for material, scene in cases:
            r = vi.simulate(material, scene, method=method, throw=False)
            assert not bool(r.valid) and int(r.status) == vi.Status.OUT_OF_RANGE
            assert all(np.isfinite(float(getattr(r, o))) for o in OUTPUTS)
            with pytest.raises(vi.DomainError, match="lies beyond the range 1e-150-1e\\+150"):
                vi.simulate(material, scene, method=method)
    with pytest.raises(TypeError, match="float16 inputs are not supported"):
        vi.simulate(
            vi.Material(*(jnp.float16(x) for x in (2e6, 4e5, 6e5, 1e5, 1.4, 1.0))),
            vi.Scene(*(jnp.float16(x) for x in (0.005, 0.004, 1.0, 1.0, 0.0))),
        )
