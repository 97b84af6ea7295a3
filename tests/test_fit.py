"""fitting.fit on synthetic data from known parameters (closed form)."""

from __future__ import annotations

import functools
import math
import threading

import jax
import numpy as np
import pytest
from helpers import LOWERING, jax_events, simulate_jit

import fitting
import viscoimpact_jax as vi

# These tests exercise the fitting machinery on closed-form data, with the closed form and L-BFGS
# they were written for (the defaults before Similarity and LevenbergMarquardt;
# tests/test_fit_accuracy.py covers the defaults on data of the nonlinear equations).
pytestmark = pytest.mark.filterwarnings("ignore::fitting.ClosedFormBiasWarning")


# the fitting machinery as these tests were written for it: no deformation limit (three of the
# scenes below reach max_compression / radius = 0.10-0.12 at TRUTH, beyond the default 0.1), k_p
# unbounded and nothing held, so that the tests see every parameter the optimizer fitted.
# tests/test_trust.py covers the defaults.
AS_FITTED = dict(max_deformation=None, hold=False, bounds={"k_p": None})


def fit_cf(impacts, **kw):
    """fitting.fit with the closed form and L-BFGS unless a test names its own, as fitted
    (``AS_FITTED``)."""
    kw.setdefault("method", vi.ClosedForm())
    kw.setdefault("optimizer", fitting.LBFGS())
    for k, v in AS_FITTED.items():
        kw.setdefault(k, v)
    return fitting.fit(impacts, **kw)


# Away from every default guess (fitting._fit.default_initial: G' = E'/3, tan_G = 0.2, k_p =
# sqrt(2)): a fit that stays in the start's basin fails these tests. tan_E 0.05, G' 0.6 E', tan_G
# 0.6
TRUTH = dict(E_storage=30e6, E_loss=1.5e6, G_storage=18e6, G_loss=10.8e6, k_p=0.9)
N_ROWS = 30


def scenes(n=N_ROWS, seed=0):
    rng = np.random.default_rng(seed)
    R = rng.uniform(0.002, 0.01, n)
    speed, ang = rng.uniform(0.3, 2.5, n), np.deg2rad(rng.uniform(15, 75, n))
    spin = rng.uniform(-50, 50, n)
    # the contact point's velocity (the paper's V0y) drawn at the angle; the centre's is V0y + R w
    return (
        R,
        4 / 3 * np.pi * R**3 * 7800,
        speed * np.sin(ang),
        speed * np.cos(ang) + R * spin,
        spin,
    )


def truth_observations(material=None, sc=None, method=None):
    sc = scenes() if sc is None else sc
    r = simulate_jit(material or vi.Material(**TRUTH), vi.Scene(*sc), method=method, throw=False)
    return sc, {
        k: np.asarray(getattr(r, k))
        for k in ("restitution", "contact_time", "v_tangential_exit", "spin_exit")
    }


def assert_recovers(res, truth, label=""):
    """A noise-free fit: converged, and every parameter within 1e-6 relative of the truth."""
    assert res.converged, res.status
    for k, v in truth.items():
        assert res.parameters[k] == pytest.approx(v, rel=1e-6), (label, k)


@pytest.mark.slow
def test_noise_free_recovers_every_parameter():
    sc, obs = truth_observations()
    res = fit_cf(fitting.Impacts.from_arrays(*sc, **obs))
    assert_recovers(res, TRUTH)
    assert all(res.determined.values())


def _noisy(obs, rng, level=0.02):
    sig = {k: level * np.abs(v) for k, v in obs.items()}
    return {k: v + sig[k] * rng.standard_normal(v.shape) for k, v in obs.items()}, sig


# The calibration truth of the coverage test below. At TRUTH (away from the default guesses) 2 %
# noise leaves k_p trading against G' (Eq. 46) along a curved valley: over 12 draws the 1-sigma
# coverage was 0.50 and the worst error 28 standard errors, with the fit at a lower loss than the
# local fit from the truth (measured; Gauss-Newton bars do not describe such a valley, which is
# issue 16's subject). The coverage test keeps the truth where the valley is straight enough for
# Gauss-Newton to be calibrated.
CALIBRATION_TRUTH = dict(
    E_storage=30e6, E_loss=4.5e6, G_storage=10e6, G_loss=2.5e6, k_p=math.sqrt(2.0)
)


@pytest.mark.slow
def test_two_percent_noise_within_three_sigma_and_coverage():
    """50 seeded 2 % noise draws: the 1-sigma intervals cover the truth 55-80 % of the time. A draw
    whose optimum lies on the tan_G = 0 boundary reports G'' as undetermined (no error bar); at most
    2 may."""
    TRUTH = CALIBRATION_TRUTH
    sc, obs = truth_observations(vi.Material(**TRUTH))
    inside, total, boundary = 0, 0, 0
    for seed in range(50):
        noisy, sig = _noisy(obs, np.random.default_rng(1000 + seed))
        res = fit_cf(fitting.Impacts.from_arrays(*sc, sigma=sig, **noisy))
        assert res.converged, (seed, res.status)
        if not all(res.determined.values()):
            boundary += 1
            assert all(np.isfinite(res.std_errors[k]) == res.determined[k] for k in TRUTH)
            continue
        for k, v in TRUTH.items():
            se = res.std_errors[k]
            assert np.isfinite(se) and se > 0
            if seed == 0:
                assert abs(res.parameters[k] - v) < 3 * se, (k, res.parameters[k], se)
                assert not res.weak_directions.parameters, res.weak_directions  # every error 9-22 %
            inside += abs(res.parameters[k] - v) < se
            total += 1
    assert boundary <= 2, boundary
    coverage = inside / total
    assert 0.55 <= coverage <= 0.80, coverage


@pytest.mark.slow
def test_multistart_keeps_the_global_optimum():
    """20 starts spread over two decades around the data-driven start, not the truth (log-uniform
    +-1 decade in E', G', k_p, +-2 in the logits): at least 19 reach the optimum of a fit started at
    the truth.

    The closed form's tangential exit velocity oscillates with omega_s / omega_x (Eq. 70) and k_p
    trades against G' (P_x of Eq. 46), so plain local fits from such starts reach 3 of 20
    (measured); fit() globalizes each start first (fitting._fit.globalization)."""
    sc, obs = truth_observations()
    noisy, sig = _noisy(obs, np.random.default_rng(7))
    impacts = fitting.Impacts.from_arrays(*sc, sigma=sig, **noisy)
    from_truth = fit_cf(impacts, init=TRUTH, globalize=False)
    res = fit_cf(impacts, n_starts=20, seed=3)
    assert res.converged and from_truth.converged
    assert res.loss <= from_truth.loss * (1 + 1e-9)
    for k, v in from_truth.parameters.items():
        assert res.parameters[k] == pytest.approx(v, rel=1e-5), k
    assert np.all(np.isfinite(res.starts["loss"]))
    same = np.ones(20, bool)
    for k, v in from_truth.parameters.items():
        same &= np.abs(res.starts["parameters"][k] / v - 1) < 1e-4
    assert same.sum() >= 19, same.sum()


@pytest.mark.slow
def test_normal_only_reports_what_is_undetermined():
    sc, obs = truth_observations()
    res = fit_cf(
        fitting.Impacts.from_arrays(
            *sc, restitution=obs["restitution"], contact_time=obs["contact_time"]
        ),
        init=dict(TRUTH, E_storage=1e7, E_loss=1e6, G_storage=3.3e6, G_loss=7e5),
    )
    assert res.converged
    assert not res.determined["G_storage"] and not res.determined["G_loss"]
    assert res.parameters["G_storage"] == pytest.approx(3.3e6) and res.parameters[
        "G_loss"
    ] == pytest.approx(7e5)
    assert not res.determined["E_storage"] and not res.determined["k_p"]
    combos = res.identifiability.determined_combinations
    assert "E''/E'" in combos and "E'*k_p" in combos
    # the determined combinations are recovered
    p = res.parameters
    assert p["E_storage"] * p["k_p"] == pytest.approx(TRUTH["E_storage"] * TRUTH["k_p"], rel=1e-6)
    assert p["E_loss"] / p["E_storage"] == pytest.approx(
        TRUTH["E_loss"] / TRUTH["E_storage"], rel=1e-6
    )
    fixed = fit_cf(
        fitting.Impacts.from_arrays(
            *sc, restitution=obs["restitution"], contact_time=obs["contact_time"]
        ),
        fix={"k_p": TRUTH["k_p"]},
    )
    assert fixed.determined["E_storage"] and fixed.determined["E_loss"] and "k_p" in fixed.fixed
    assert fixed.parameters["E_storage"] == pytest.approx(TRUTH["E_storage"], rel=1e-6)


@pytest.mark.slow
def test_a_determined_combination_has_the_error_bar_of_the_fit_that_fixes_the_rest():
    """Normal observables depend on E' and k_p only through E' k_p (Eq. 31): a fit with k_p free
    determines E' k_p and E''/E' but neither E' nor k_p. ``FitResult.combination`` gives E' k_p the
    standard error that a fit with k_p fixed gives E' (sigma columns: no residual-variance scaling),
    from the pseudo-inverse of a singular J^T J against the inverse of a regular one; the report
    names both combinations with their errors, and a combination along the undetermined direction
    (E' alone) has none."""
    from fitting._report import text as _report

    sc, obs = truth_observations()
    rng = np.random.default_rng(5)
    noisy = {
        k: obs[k] * (1 + 0.01 * rng.standard_normal(obs[k].size))
        for k in ("restitution", "contact_time")
    }
    imp = fitting.Impacts.from_arrays(*sc, sigma={k: 0.01 * np.abs(obs[k]) for k in noisy}, **noisy)
    start = dict(TRUTH, E_storage=1e7, E_loss=1e6, G_storage=3.3e6, G_loss=7e5)
    free = fit_cf(imp, init=start)
    fixed = fit_cf(imp, init=start, fix={"k_p": TRUTH["k_p"]})
    value, se = free.combination({"E_storage": 1.0, "k_p": 1.0})
    assert value == pytest.approx(fixed.parameters["E_storage"] * TRUTH["k_p"], rel=1e-6)
    assert se / value == pytest.approx(
        fixed.std_errors["E_storage"] / fixed.parameters["E_storage"], rel=1e-3
    )
    tan, tan_se = free.combination({"E_loss": 1.0, "E_storage": -1.0})
    assert tan_se / tan == pytest.approx(
        fixed.combination({"E_loss": 1.0, "E_storage": -1.0})[1] / tan, rel=1e-3
    )
    assert np.isnan(free.combination({"E_storage": 1.0})[1])
    line = next(
        x for x in _report.quality(free).splitlines() if x.startswith("determined combinations")
    )
    assert "E'*k_p = " in line and "E''/E' = " in line and " %" in line


def test_weak_directions_of_a_covariance_built_from_its_eigen_directions():
    """cov(log p) = V diag(s^2) V^T with one loose direction (E' against k_p, s = 2: a factor e^2 at
    1 sigma) and four tight ones (s = 0.01): E' and k_p are weakly determined (standard error
    2/sqrt(2) in log), the others not, and E' k_p, across the loose direction, is the
    well-determined pair (0.01 sqrt(2) in log)."""
    from fitting._uncertainty.identifiability import weak_directions

    names = ["E_storage", "E_loss", "G_storage", "G_loss", "k_p"]
    loose = np.array([1.0, 0.0, 0.0, 0.0, -1.0]) / math.sqrt(2.0)
    V = np.linalg.qr(np.column_stack([loose, np.random.default_rng(0).standard_normal((5, 4))]))[0]
    cov = V @ np.diag([2.0**2] + [0.01**2] * 4) @ V.T
    w = weak_directions(cov, names)
    assert w.parameters == ("E_storage", "k_p")
    assert len(w.directions) == 1 and w.directions[0][0] in ("E'/k_p", "k_p/E'")
    assert w.directions[0][1] == pytest.approx(math.exp(2.0), rel=1e-12)
    assert [t for t, _ in w.combinations] == ["E'*k_p"]
    assert weak_directions(np.diag([0.3**2] * 5), names).parameters == ()
    # a spread beyond what exp() holds (few rows, large sigmas) is an infinite factor, not an
    # OverflowError
    assert weak_directions(np.diag([1e6**2] + [0.01**2] * 4), names).directions == (
        ("E'", math.inf),
    )


@pytest.mark.slow
def test_tie_poisson():
    m = vi.Material.from_poisson(30e6, 0.15, 0.5, 0.25, math.sqrt(2.0))
    sc, obs = truth_observations(m)
    res = fit_cf(fitting.Impacts.from_arrays(*sc, **obs), tie_poisson=0.5)
    assert res.converged
    assert res.parameters["G_storage"] == pytest.approx(res.parameters["E_storage"] / 3, rel=1e-12)
    assert res.parameters["E_storage"] == pytest.approx(30e6, rel=1e-6)


def test_fix_validation():
    sc, obs = truth_observations()
    with pytest.raises(ValueError, match="tan_E = 0.4 must be < 1/3"):
        fit_cf(fitting.Impacts.from_arrays(*sc, **obs), fix={"tan_E": 0.4})
    with pytest.raises(ValueError, match="cannot fix 'nu'"):
        fit_cf(fitting.Impacts.from_arrays(*sc, **obs), fix={"nu": 0.4})


def test_another_fixed_value_runs_the_programs_already_compiled():
    """Fixed values are data of the fit's programs, not constants compiled into them
    (``Parameterization.split``): a fit with another fixed k_p, of data made with that k_p, lowers
    no new program, and recovers that material exactly, so the new value did reach the programs. A
    fixed value held as a static argument (as before) lowered every program again: about 6 s per fit
    through the closed form."""
    with jax_events(LOWERING) as lowered:
        for k_p in (0.9, 1.25):
            truth = dict(TRUTH, k_p=k_p)
            sc, obs = truth_observations(vi.Material(**truth))
            before = len(lowered)
            res = fitting.fit(
                fitting.Impacts.from_arrays(*sc, **obs),
                method=vi.ClosedForm(),
                fix={"k_p": k_p},
                **AS_FITTED,
            )
            assert_recovers(res, truth, f"k_p = {k_p}")
            assert res.fixed == ("k_p",)
    assert before == len(lowered), "the second fit lowered programs of its own"
    assert before > 0  # the listener sees the first fit's programs


@pytest.mark.slow
def test_start_outside_the_domain_is_pulled_inside():
    sc, obs = truth_observations()
    res = fit_cf(
        fitting.Impacts.from_arrays(*sc, **obs), init=dict(TRUTH, E_loss=0.5 * TRUTH["E_storage"])
    )
    assert res.converged
    assert res.parameters["E_loss"] == pytest.approx(TRUTH["E_loss"], rel=1e-6)


@pytest.mark.parametrize(
    "fix", [{}, {"k_p": 1.3}, {"tan_G": 0.2}], ids=["free", "fixed", "other-fixed"]
)
def test_k_p_on_the_host_is_the_parameterization_s_k_p(fix):
    """The ranking's plausibility rule reads k_p on the host (``Parameterization.k_p_on_host``): it
    must be the k_p that ``parameters`` maps every point to, with k_p free (a slot), fixed (a value
    in base) or free beside another fixed parameter."""
    import jax

    from fitting._problem.transforms import Parameterization

    param, fixed = Parameterization.build(fix).split()
    slots = param.all_slots_from_parameters(dict(TRUTH))
    base = jax.device_put(
        {
            **{s: np.asarray(v) for s, v in slots.items()},
            "fixed": {n: np.asarray(v) for n, v in fixed.items()},
        }
    )
    z = np.random.default_rng(3).normal(size=(2, 3, len(param.free)))
    want = np.array(
        [[float(param.parameters(jax.numpy.asarray(zz), base)["k_p"]) for zz in row] for row in z]
    )
    np.testing.assert_allclose(param.k_p_on_host(z, base), want, rtol=1e-14)


def test_the_coulomb_check_is_computed_on_first_use_from_the_method_s_own_simulate():
    """``FitResult.slip_check`` runs nothing until it is read (no thread, no program compiled by the
    fit for it): reading it lowers its program then, once, and its friction_required is the largest
    of the method's own ``simulate`` at the fitted material (an independent compiled run)."""
    sc, obs = truth_observations(sc=scenes(9, seed=11))
    res = fitting.fit(
        fitting.Impacts.from_arrays(*sc, **obs), method=vi.ClosedForm(), fix={"k_p": TRUTH["k_p"]}
    )
    assert not [t for t in threading.enumerate() if t.name.startswith("viscoimpact")]
    assert "slip_check" not in vars(res)
    with jax_events(LOWERING) as lowered:
        check = res.slip_check
    assert lowered
    with jax_events(LOWERING) as again:
        assert res.slip_check is check
    assert again == []
    r = simulate_jit(res.material, vi.Scene(*sc), method=vi.ClosedForm(), throw=False)
    assert check["sliding_rows"] == 0
    assert check["friction_required"] == pytest.approx(
        float(np.max(np.asarray(r.friction_required))), rel=1e-12
    )


def test_slots_no_column_depends_on_are_found_when_the_ranking_checks_them():
    """Where the globalization ranks its candidates through the host loop, ``fit`` reads which slots
    the data depend on from that loop's first evaluation instead of compiling a check of its own.
    Without a tangential column, G' and G'' move no residual (the closed form's Eq. 39', 41 have no
    shear modulus): the fit must drop them and say why, as the structural check does where it runs
    first (no globalization). With every column, every slot stays free."""
    sc, obs = truth_observations()
    normal = fitting.Impacts.from_arrays(
        *sc, restitution=obs["restitution"], contact_time=obs["contact_time"]
    )
    for globalize in (None, False):
        res = fitting.fit(
            normal,
            method=vi.ClosedForm(),
            fix={"k_p": TRUTH["k_p"]},
            globalize=globalize,
            **AS_FITTED,
        )
        assert res.converged, res.status
        for pretty, name in (("G'", "G_storage"), ("G''", "G_loss")):
            assert any(
                f"{pretty} ({name}): no observed column depends on it" in w
                for w in res.identifiability.warnings
            ), (globalize, res.identifiability.warnings)
        for name in ("E_storage", "E_loss"):
            assert res.parameters[name] == pytest.approx(TRUTH[name], rel=1e-6), (globalize, name)
    full = fitting.fit(
        fitting.Impacts.from_arrays(*sc, **obs),
        method=vi.ClosedForm(),
        fix={"k_p": TRUTH["k_p"]},
        **AS_FITTED,
    )
    assert not any("no observed column" in w for w in full.identifiability.warnings)
    assert full.fixed == ("k_p",) and all(
        full.determined[n] for n in ("E_storage", "E_loss", "G_storage", "G_loss")
    )


def test_the_local_fit_starts_from_the_ranking_s_evaluation_at_its_picks(monkeypatch):
    """After the ranking on the same rows, the local fit's first iteration takes the ranking's
    evaluation at each start's pick instead of evaluating the model there again. It must be that
    evaluation, bitwise (a fresh evaluation at the local fit's starts), and the fit must end where
    it ends without it."""
    from fitting._compile import programs as _programs
    from fitting._fit import run as _fit

    seen, real = [], _fit._local_fit

    def spy(Z0, flagged, drop=False, **kw):
        seen.append((np.array(Z0), dict(kw)))
        if drop:
            kw["first_evaluation"] = None
        return real(Z0, flagged, **kw)

    sc, obs = truth_observations()
    imp = fitting.Impacts.from_arrays(*sc, **obs)
    fits = []
    for drop in (False, True):
        monkeypatch.setattr(_fit, "_local_fit", functools.partial(spy, drop=drop))
        fits.append(
            fitting.fit(imp, method=vi.ClosedForm(), fix={"k_p": TRUTH["k_p"]}, **AS_FITTED)
        )
    Z0, kw = seen[0]
    assert kw["first_evaluation"] is not None and kw["pad_to"] > len(Z0)
    # the program the ranking ran: its starts padded to pad_to rows (another row count compiles
    # another program)
    Zp = np.concatenate([Z0, np.repeat(Z0[-1:], kw["pad_to"] - len(Z0), axis=0)])
    fresh = _programs.evaluate_starts(
        Zp,
        kw["base"],
        kw["data"],
        observables=kw["observables"],
        method=kw["method"],
        param=kw["param"],
    )
    got = jax.tree_util.tree_leaves(kw["first_evaluation"])
    want = [a[: len(Z0)] for a in jax.tree_util.tree_leaves(fresh)]
    assert len(got) == len(want) and all(np.array_equal(a, b) for a, b in zip(got, want))
    assert fits[0].parameters == fits[1].parameters and fits[0].converged


# --- the numerical method
# ------------------------------------------------------------------------------

NUMERICAL = vi.Numerical(rtol=1e-9, atol=1e-12)


@pytest.mark.slow
def test_numerical_method_noise_free_and_two_percent_noise():
    """Data from the numerical model, fitted with it and the default optimizer (Levenberg-Marquardt,
    not globalized: Numerical is expensive to compile): exact recovery, then 2 % noise within 3
    sigma. With scipy's first trust radius, |z0| ~ 25 in log-moduli, the noisy fit's first step left
    for a far valley (E' = 6.8 kPa, k_p = 3850) and ended not converged at 12 times the optimum's
    loss."""
    sc, obs = truth_observations(sc=scenes(12, seed=5), method=NUMERICAL)
    assert_recovers(
        fitting.fit(fitting.Impacts.from_arrays(*sc, **obs), method=NUMERICAL, **AS_FITTED), TRUTH
    )
    noisy, sig = _noisy(obs, np.random.default_rng(42))
    res = fitting.fit(
        fitting.Impacts.from_arrays(*sc, sigma=sig, **noisy), method=NUMERICAL, **AS_FITTED
    )
    assert res.converged, res.status
    for k, v in TRUTH.items():
        se = res.std_errors[k]
        assert np.isfinite(se) and se > 0 and abs(res.parameters[k] - v) < 3 * se, (
            k,
            res.parameters[k],
            se,
        )


# --- the fit at the edges of the domain
# ----------------------------------------------------------------

EDGE_TRUTHS = {
    "tan_E=0.001": dict(
        E_storage=30e6, E_loss=30e3, G_storage=10e6, G_loss=2.5e6, k_p=math.sqrt(2.0)
    ),
    "tan_E=0.33": dict(
        E_storage=30e6, E_loss=9.9e6, G_storage=10e6, G_loss=2.5e6, k_p=math.sqrt(2.0)
    ),
    # stiff, away from defaults
    "E=10GPa": dict(E_storage=1e10, E_loss=5e8, G_storage=6e9, G_loss=3.6e9, k_p=0.9),
}


@pytest.mark.slow
@pytest.mark.parametrize("edge", list(EDGE_TRUTHS))
def test_fit_at_the_edges(edge):
    """Noise-free: recovers the truth to 1e-6. With 2 % noise: converges (or says it did not), no
    NaN, inside the domain. (Within 3 standard errors is not asserted here: at these edges k_p and
    G' trade against each other (Eq. 46) and the Gauss-Newton error bars are optimistic; the
    identifiability report says so.)"""
    truth = EDGE_TRUTHS[edge]
    sc, obs = truth_observations(vi.Material(**truth))
    assert_recovers(fit_cf(fitting.Impacts.from_arrays(*sc, **obs)), truth, edge)
    noisy, sig = _noisy(obs, np.random.default_rng(11))
    noisy["restitution"] = np.minimum(noisy["restitution"], 1.0)  # a measured restitution is <= 1
    res = fit_cf(fitting.Impacts.from_arrays(*sc, sigma=sig, **noisy))
    p = res.parameters
    assert all(np.isfinite(v) for v in p.values()) and np.isfinite(res.loss)
    assert p["E_loss"] / p["E_storage"] < 1 / 3 and p["G_loss"] / p["G_storage"] < 1
    assert all(v > 0 for v in p.values())
    assert all(np.isfinite(v) or not res.determined[k] for k, v in res.std_errors.items())
    if not res.converged:
        assert "not converged" in res.status or "ran off" in res.status


@pytest.mark.slow
def test_levenberg_marquardt_noise_free_and_against_scipy_least_squares():
    """The LM option recovers the truth noise-free, and with 2 % noise reaches the optimum that
    scipy's least_squares finds on the independent numpy model (benchmarks/numpy_model.py), same
    residuals."""
    lm = fitting.LevenbergMarquardt()
    sc, obs = truth_observations()
    assert_recovers(
        fit_cf(fitting.Impacts.from_arrays(*sc, **obs), optimizer=lm, globalize=False), TRUTH
    )

    _assert_at_the_scipy_optimum(lm, sc, obs)


@pytest.mark.slow
def test_optimistix_reaches_the_scipy_optimum():
    """fitting.Optimistix (optimistix's LM behind the same interface) reaches the optimum that
    scipy's least_squares finds on the independent numpy model, with 2 % noise: a local fit (not
    globalized, to keep the test short) from 30 % off the truth."""
    start = {k: v * (1.3 if i % 2 else 0.7) for i, (k, v) in enumerate(TRUTH.items())}
    _assert_at_the_scipy_optimum(
        fitting.Optimistix(), *truth_observations(), globalize=False, init=start
    )


def test_levenberg_marquardt_over_row_chunks_reaches_the_scipy_optimum(monkeypatch):
    """Large data are evaluated in chunks of rows (``fitting._compile.chunks``), their
    J^T J and J^T r summed, from the optimum of one chunk: cut into chunks of 7 rows (30 rows: the
    last chunk padded), the fit reaches scipy's optimum on the independent numpy model, a prior
    counted once."""
    from fitting._compile import chunks
    from fitting._fit import run

    monkeypatch.setattr(chunks, "CHUNK_ROWS", 7)
    calls, first = [], []
    monkeypatch.setattr(chunks, "in_row_order", _counting(chunks.in_row_order, calls))
    monkeypatch.setattr(run, "solve_starts", _counting(run.solve_starts, first))
    _assert_at_the_scipy_optimum(
        fitting.LevenbergMarquardt(),
        *truth_observations(),
        globalize=False,
        priors={"k_p": fitting.Prior(1.1, 0.2)},
    )
    assert calls, "the fit's evaluations were not chunked"
    assert first, "the fit did not start from one chunk's optimum"


def _counting(fun, calls):
    def counted(*a, **k):
        calls.append(1)
        return fun(*a, **k)

    return counted


def _assert_at_the_scipy_optimum(optimizer, sc, obs, **fit_kw):
    import sys
    from pathlib import Path

    from scipy.optimize import least_squares

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import numpy_model

    noisy, sig = _noisy(obs, np.random.default_rng(7))
    res = fit_cf(
        fitting.Impacts.from_arrays(*sc, sigma=sig, **noisy), optimizer=optimizer, **fit_kw
    )
    assert res.converged, res.status

    priors = fit_kw.get("priors", {})
    slot = {"E_storage": 0, "G_storage": 2, "k_p": 4}  # the log slots of the numpy model

    def resid(z):
        r = numpy_model.weighted_residuals(
            np.exp(z[0]), z[1], np.exp(z[2]), z[3], np.exp(z[4]), sc, noisy, sig
        )
        prior = [(z[slot[k]] - math.log(p.value)) / p.log_sigma for k, p in priors.items()]
        return np.concatenate([r, prior])

    p = res.parameters
    z = np.array(
        [
            math.log(p["E_storage"]),
            p["E_loss"] / p["E_storage"],
            math.log(p["G_storage"]),
            p["G_loss"] / p["G_storage"],
            math.log(p["k_p"]),
        ]
    )
    ref = least_squares(resid, z * (1 + 0.01), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    assert ref.success
    n_res = 4 * len(sc[0])
    assert res.loss * n_res == pytest.approx(ref.cost, rel=1e-9)
    np.testing.assert_allclose(z, ref.x, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize(
    "method",
    [vi.ClosedForm(), vi.Similarity(contact_end="force")],
    ids=["closed-form", "similarity"],
)
def test_the_normal_presolve_on_the_host_is_the_levenberg_marquardt_optimum(method):
    """The globalization's normal presolve (step 2) solves the normal observables' least squares on
    the host (``_normal_optimum``: tan_E from the weighted mean restitution, then k_p E' from the
    contact times by linear least squares). It equals the Levenberg-Marquardt presolve it replaces,
    run as before on the device, from two different starts, and the method's ``normal_curves`` equal
    its ``simulate`` to rounding."""
    from fitting._compile import programs as _programs
    from fitting._fit import _Problem
    from fitting._fit import globalization as G
    from fitting._solver.solvers import LevenbergMarquardt
    from viscoimpact_jax._factored import scene_factors

    sc, obs = truth_observations()
    noisy, sig = _noisy(obs, np.random.default_rng(5))
    impacts = fitting.Impacts.from_arrays(*sc, sigma=sig, **noisy)
    pr = _Problem.build(
        impacts, None, None, None, constraints=fitting.Constraints(None, None, hold=False)
    )
    spread = np.zeros(len(pr.param.free))
    spread[:2] = (0.7, -1.5)
    z0s = np.stack([pr.z0, pr.z0 + spread])
    normal, slots = ("restitution", "contact_time"), ["log_E", "logit_tan_E"]
    assert list(pr.param.free[:2]) == slots
    host = G._normal_optimum(z0s[:, :2], impacts, pr.base, normal, method, pr.param, slots)
    assert host is not None
    lm = np.asarray(
        _programs._solve_quick_compile(
            z0s[:, :2],
            pr.base,
            G.pack_data(impacts, normal),
            np.asarray(1e-10),
            observables=normal,
            method=method,
            param=pr.param.with_free(slots),
            optimizer=LevenbergMarquardt(),
            max_steps=300,
            progress=None,
        )[0]
    )
    np.testing.assert_allclose(host, lm, rtol=0, atol=1e-8)
    assert np.ptp(lm, axis=0).max() < 1e-8  # one optimum from both starts

    tan_E = np.array([1e-4, 0.05, 0.2, 0.33])
    E, k_p = 3e7, 1.1
    r = simulate_jit(
        vi.Material(E, tan_E * E, 0.4 * E, 0.1 * E, k_p),
        vi.Scene(*(np.full(4, v[0]) for v in sc)),
        method=method,
        throw=False,
    )
    rho, tau = method.normal_curves(tan_E)
    contact = scene_factors(*(v[0] for v in sc), xp=np).time_scale * tau * (k_p * E) ** -0.4
    np.testing.assert_allclose(rho, np.asarray(r.restitution), rtol=1e-13)
    np.testing.assert_allclose(contact, np.asarray(r.contact_time), rtol=1e-13)


def test_large_fits_differentiate_the_unrolled_stages():
    """From ``LARGE_BATCH_ROWS`` rows the fit's derivative programs and its Coulomb check take
    Similarity's unrolled stages (75x faster on 1e4 rows), below it the looped ones (a shorter
    compile); the closed form has no stages and keeps its derivative variant."""
    from fitting._compile import variants

    sim, big = vi.Similarity(), variants.LARGE_BATCH_ROWS
    assert variants.for_derivatives(sim, big) == vi.Similarity(unroll_stages=True, slip_check=False)
    assert variants.for_derivatives(sim, big - 1).unroll_stages is False
    assert variants.for_one_run(sim, big).unroll_stages is True
    assert variants.for_one_run(sim, 10).unroll_stages is False
    cf = vi.ClosedForm()
    assert variants.for_derivatives(cf, big) == variants.for_derivatives(cf)
