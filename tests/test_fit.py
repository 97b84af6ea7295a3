"""fitting.fit on synthetic data from known parameters (closed form)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import fitting
import viscoimpact_jax as vi

from helpers import simulate_jit

TRUTH = dict(E_storage=30e6, E_loss=4.5e6, G_storage=10e6, G_loss=2.5e6, k_p=math.sqrt(2.0))
N_ROWS = 30


def scenes(n=N_ROWS, seed=0):
    rng = np.random.default_rng(seed)
    R = rng.uniform(0.002, 0.01, n)
    speed, ang = rng.uniform(0.3, 2.5, n), np.deg2rad(rng.uniform(15, 75, n))
    return R, 4 / 3 * np.pi * R**3 * 7800, speed * np.sin(ang), speed * np.cos(ang), rng.uniform(-50, 50, n)


def truth_observations(material=None, sc=None, method=None):
    sc = scenes() if sc is None else sc
    r = simulate_jit(material or vi.Material(**TRUTH), vi.Scene(*sc), method=method, throw=False)
    return sc, {k: np.asarray(getattr(r, k)) for k in ("restitution", "contact_time", "v_tangential_exit", "spin_exit")}


def test_noise_free_recovers_every_parameter():
    sc, obs = truth_observations()
    res = fitting.fit(fitting.Impacts.from_arrays(*sc, **obs))
    assert res.converged, res.status
    assert all(res.determined.values())
    for k, v in TRUTH.items():
        assert res.parameters[k] == pytest.approx(v, rel=1e-6), k


def _noisy(obs, rng, level=0.02):
    sig = {k: level * np.abs(v) for k, v in obs.items()}
    return {k: v + sig[k] * rng.standard_normal(v.shape) for k, v in obs.items()}, sig


def test_two_percent_noise_within_three_sigma_and_coverage():
    sc, obs = truth_observations()
    inside, total = 0, 0
    for seed in range(50):
        noisy, sig = _noisy(obs, np.random.default_rng(1000 + seed))
        res = fitting.fit(fitting.Impacts.from_arrays(*sc, sigma=sig, **noisy))
        assert res.converged, (seed, res.status)
        for k, v in TRUTH.items():
            se = res.std_errors[k]
            assert np.isfinite(se) and se > 0
            if seed == 0:
                assert abs(res.parameters[k] - v) < 3 * se, (k, res.parameters[k], se)
            inside += abs(res.parameters[k] - v) < se
            total += 1
    coverage = inside / total
    assert 0.55 <= coverage <= 0.80, coverage


def test_multistart_keeps_the_global_optimum():
    """20 starts spread over two decades: the best is the optimum reached from the truth.

    Not every start gets there: the closed form's tangential exit velocity oscillates with
    omega_s / omega_x (cos(pi omega_s / omega_x) in Eq. 70), so G' spread over two decades crosses several
    basins (measured: 3 of 20 starts reach the best optimum; see docs and the closing note of issue 4)."""
    sc, obs = truth_observations()
    noisy, sig = _noisy(obs, np.random.default_rng(7))
    impacts = fitting.Impacts.from_arrays(*sc, sigma=sig, **noisy)
    res = fitting.fit(impacts, n_starts=20, seed=3)
    from_truth = fitting.fit(impacts, init=TRUTH)
    assert res.converged and from_truth.converged
    assert res.loss <= from_truth.loss * (1 + 1e-9)
    for k, v in from_truth.parameters.items():
        assert res.parameters[k] == pytest.approx(v, rel=1e-5), k
    assert np.all(np.isfinite(res.starts["loss"]))
    same = np.ones(20, bool)
    for k, v in res.parameters.items():
        same &= np.abs(res.starts["parameters"][k] / v - 1) < 1e-4
    assert same.sum() >= 2  # the best start and at least one other


def test_normal_only_reports_what_is_undetermined():
    sc, obs = truth_observations()
    res = fitting.fit(fitting.Impacts.from_arrays(*sc, restitution=obs["restitution"], contact_time=obs["contact_time"]),
                      init=dict(TRUTH, E_storage=1e7, E_loss=1e6, G_storage=3.3e6, G_loss=7e5))
    assert res.converged
    assert not res.determined["G_storage"] and not res.determined["G_loss"]
    assert res.parameters["G_storage"] == pytest.approx(3.3e6) and res.parameters["G_loss"] == pytest.approx(7e5)
    assert not res.determined["E_storage"] and not res.determined["k_p"]
    combos = res.identifiability.determined_combinations
    assert "E''/E'" in combos and "E'*k_p" in combos
    # the determined combinations are recovered
    p = res.parameters
    assert p["E_storage"] * p["k_p"] == pytest.approx(TRUTH["E_storage"] * TRUTH["k_p"], rel=1e-6)
    assert p["E_loss"] / p["E_storage"] == pytest.approx(0.15, rel=1e-6)
    fixed = fitting.fit(fitting.Impacts.from_arrays(*sc, restitution=obs["restitution"], contact_time=obs["contact_time"]),
                        fix={"k_p": math.sqrt(2.0)})
    assert fixed.determined["E_storage"] and fixed.determined["E_loss"] and "k_p" in fixed.fixed
    assert fixed.parameters["E_storage"] == pytest.approx(TRUTH["E_storage"], rel=1e-6)


def test_tie_poisson():
    m = vi.Material.from_poisson(30e6, 0.15, 0.5, 0.25, math.sqrt(2.0))
    sc, obs = truth_observations(m)
    res = fitting.fit(fitting.Impacts.from_arrays(*sc, **obs), tie_poisson=0.5)
    assert res.converged
    assert res.parameters["G_storage"] == pytest.approx(res.parameters["E_storage"] / 3, rel=1e-12)
    assert res.parameters["E_storage"] == pytest.approx(30e6, rel=1e-6)


def test_fix_validation():
    sc, obs = truth_observations()
    with pytest.raises(ValueError, match="tan_E = 0.4 must be < 1/3"):
        fitting.fit(fitting.Impacts.from_arrays(*sc, **obs), fix={"tan_E": 0.4})
    with pytest.raises(ValueError, match="cannot fix 'nu'"):
        fitting.fit(fitting.Impacts.from_arrays(*sc, **obs), fix={"nu": 0.4})


def test_start_outside_the_domain_is_pulled_inside():
    sc, obs = truth_observations()
    res = fitting.fit(fitting.Impacts.from_arrays(*sc, **obs), init=dict(TRUTH, E_loss=0.5 * TRUTH["E_storage"]))
    assert res.converged
    assert res.parameters["E_loss"] == pytest.approx(TRUTH["E_loss"], rel=1e-6)


# --- the numerical method ------------------------------------------------------------------------------

NUMERICAL = vi.Numerical(rtol=1e-9, atol=1e-12)


def test_numerical_method_noise_free_and_two_percent_noise():
    """Data from the numerical model, fitted with it: exact recovery, then 2 % noise within 3 sigma."""
    sc, obs = truth_observations(sc=scenes(12, seed=5), method=NUMERICAL)
    res = fitting.fit(fitting.Impacts.from_arrays(*sc, **obs), method=NUMERICAL)
    assert res.converged, res.status
    for k, v in TRUTH.items():
        assert res.parameters[k] == pytest.approx(v, rel=1e-6), k
    noisy, sig = _noisy(obs, np.random.default_rng(42))
    res = fitting.fit(fitting.Impacts.from_arrays(*sc, sigma=sig, **noisy), method=NUMERICAL)
    assert res.converged, res.status
    for k, v in TRUTH.items():
        se = res.std_errors[k]
        assert np.isfinite(se) and se > 0 and abs(res.parameters[k] - v) < 3 * se, (k, res.parameters[k], se)
