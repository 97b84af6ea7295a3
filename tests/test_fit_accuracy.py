"""The default fit on rebounds of the nonlinear equations: data made with Numerical (adaptive, rtol
1e-10), not with the Similarity method the fit uses, at 1 % noise and k_p fixed. The default fit
recovers the moduli; the closed form, fitted to the same data, is biased (a documented fact,
asserted with its measured size)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import simulate_jit

import fitting
import viscoimpact_jax as vi

TRUTH = dict(E_storage=5e6, E_loss=0.6e6, G_storage=1.6e6, G_loss=0.56e6, k_p=1.2)
# 5 MPa at up to 2.5 m/s: the fastest rows reach max_compression / radius beyond the default limit
# 0.1
WIDE = dict(max_deformation=None)
MODULI = ("E_storage", "E_loss", "G_storage", "G_loss")


@pytest.fixture(scope="module")
def numerical_impacts():
    rng = np.random.default_rng(2026)
    n = 60
    R = rng.uniform(0.003, 0.01, n)
    speed, angle = rng.uniform(0.3, 2.5, n), np.deg2rad(rng.uniform(20, 70, n))
    sc = (
        R,
        4 / 3 * np.pi * R**3 * 7800,
        speed * np.sin(angle),
        speed * np.cos(angle),
        rng.uniform(-40, 40, n),
    )
    r = simulate_jit(
        vi.Material(**TRUTH),
        vi.Scene(*sc),
        method=vi.Numerical(rtol=1e-10, atol=1e-12),
        throw=False,
    )
    assert np.asarray(r.valid).all()
    obs, sig = {}, {}
    for k in ("restitution", "contact_time", "v_tangential_exit", "spin_exit"):
        true = np.asarray(getattr(r, k))
        sig[k] = 0.01 * np.abs(true)
        obs[k] = true + sig[k] * rng.standard_normal(n)
    return fitting.Impacts.from_arrays(*sc, sigma=sig, **obs)


@pytest.mark.slow
def test_default_fit_recovers_moduli_of_the_nonlinear_equations(numerical_impacts):
    """From the data-driven start (G' = E'/3, tan_G = 0.2: away from the truth) and 2 starts spread
    around it (log-uniform +-1 decade in E' and G', +-2 in the logits), k_p fixed at its value:
    every start reaches the optimum of a plain local fit started at the truth, with E', E'', G', G''
    within 3 sigma, E' and E'' within 2 %. The globalization screens its grid with the closed form
    (``Globalization.grid_method``) and ranks the candidates through Similarity; plain local fits
    (``globalize=False``) from the two spread starts miss that optimum (measured)."""
    fix = {"k_p": TRUTH["k_p"]}
    res = fitting.fit(numerical_impacts, fix=fix, n_starts=3, seed=3, **WIDE)
    from_truth = fitting.fit(numerical_impacts, fix=fix, init=TRUTH, globalize=False, **WIDE)
    assert res.converged and from_truth.converged, (res.status, from_truth.status)
    assert res.loss <= from_truth.loss * (1 + 1e-9)
    for k in MODULI:
        reached = np.abs(res.starts["parameters"][k] / from_truth.parameters[k] - 1) < 1e-4
        assert reached.all(), (k, res.starts["parameters"][k], from_truth.parameters[k])
    for k in MODULI:
        err = abs(res.parameters[k] - TRUTH[k])
        assert err <= 3 * res.std_errors[k], (k, res.parameters[k], res.std_errors[k])
    for k in ("E_storage", "E_loss"):
        assert res.parameters[k] == pytest.approx(TRUTH[k], rel=0.02), k
    # the right model describes its data: chi^2 and every residual trend pass (p >= 1e-3)
    assert res.adequate is True, res.goodness.problems
    assert 0.7 < res.goodness.chi2_per_dof < 1.3


def test_closed_form_fit_of_the_same_data_is_biased(numerical_impacts):
    """The closed form absorbs its own error into the moduli: E'' comes out more than doubled (+170
    % measured), many of its own standard errors away, with residuals no worse than the right
    answer's. The fit warns."""
    with pytest.warns(fitting.ClosedFormBiasWarning, match="E''"):
        res = fitting.fit(
            numerical_impacts, method=vi.ClosedForm(), fix={"k_p": TRUTH["k_p"]}, **WIDE
        )
    bias = res.parameters["E_loss"] / TRUTH["E_loss"] - 1
    assert 1.2 < bias < 2.2, bias
    assert abs(res.parameters["E_loss"] - TRUTH["E_loss"]) > 20 * res.std_errors["E_loss"]
    rms = [math.sqrt(np.nanmean(v**2)) for v in res.residuals.values()]
    assert max(rms) < 1.5, rms  # the residuals cannot tell: no goodness-of-fit test would catch it
