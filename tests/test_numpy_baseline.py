"""The benchmarks' numpy baseline computes the same numbers as the library (else its timings mean
nothing)."""

import sys
from pathlib import Path

import numpy as np

import viscoimpact_jax as vi

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import numpy_model  # noqa: E402
from helpers import simulate_jit  # noqa: E402


def test_numpy_model_matches_library():
    d = numpy_model.random_inputs(200, seed=3)
    kx, tau, vt, spin = numpy_model.closed_form(
        *(d[k] for k in ("E1", "E2", "G1", "G2", "k_p", "k_h", "R", "m", "V", "vt", "w"))
    )
    r = simulate_jit(
        vi.Material(d["E1"], d["E2"], d["G1"], d["G2"], d["k_p"], d["k_h"]),
        vi.Scene(d["R"], d["m"], d["V"], d["vt"], d["w"]),
        throw=False,
    )
    assert np.all(np.asarray(r.valid))
    np.testing.assert_allclose(np.asarray(r.restitution), kx, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(r.contact_time), tau, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(r.v_tangential_exit), vt, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(r.spin_exit), spin, rtol=1e-9, atol=1e-9)
