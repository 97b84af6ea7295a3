"""Fitting rate-dependent material models: recovery of every model from rebounds of the numerical
method (Eq. 25 integrated adaptively) over 0.1-10 m/s at 2 % noise, the model comparison,
identifiability against the probed frequencies, and the CLI with its JSON (simulate --material
fit.json reproduces the predictions). Fits start from a constant-modulus fit, away from the
truth."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from helpers import LOWERING, cli_in_process, jax_events

import fitting
import viscoimpact_jax as vi
from fitting._rate.bootstrap import rate_bootstrap
from fitting._rate.plot import plot_rate_fit

R, RHO, N = 0.01, 1200.0, 30
V = np.geomspace(0.1, 10.0, N)
MASS = 4.0 / 3.0 * np.pi * R**3 * RHO
TAUS = np.array([1e-4, 3e-4, 1e-3])
TRUTHS = {
    "kelvin-voigt": vi.KelvinVoigt(E=25e6, eta_E=1.2e3, k_p=1.2, tie_poisson=0.5),
    "zener": vi.Zener(20e6, 32e6, 3e-4, 1.2, tie_poisson=0.5),
    "fractional-zener": vi.FractionalZener(15e6, 40e6, 3e-4, 0.5, 1.2, tie_poisson=0.5),
    "prony": vi.Prony(18e6, jnp.array([3e6, 6e6, 3e6]), jnp.asarray(TAUS), 1.2, tie_poisson=0.5),
    "constant": vi.Material.from_poisson(25e6, 0.12, 0.5, 0.12, 1.2),
}


@pytest.fixture(scope="module")
def rebounds():
    """Restitution and contact time of every truth at V, from one call of the numerical method: each
    row's material is the model at its own impact frequency (simulate(model) is
    simulate(model.at(omega*)), tests/test_rate.py)."""
    sc = vi.Scene(R, MASS, jnp.asarray(V))
    mats = [m.at(vi.impact_frequency(m, sc)) for m in TRUTHS.values()]
    cat = jax.tree_util.tree_map(
        lambda *a: jnp.concatenate([jnp.broadcast_to(x, (N,)) for x in a]), *mats
    )
    k = len(TRUTHS)
    r = vi.simulate(
        cat,
        vi.Scene(jnp.full(k * N, R), jnp.full(k * N, MASS), jnp.tile(jnp.asarray(V), k)),
        method=vi.Numerical(),
        tangential=False,
    )
    assert np.all(np.asarray(r.status) == 0)
    e, t = (np.asarray(a).reshape(k, N) for a in (r.restitution, r.contact_time))
    return {name: (e[i], t[i]) for i, name in enumerate(TRUTHS)}


# the fastest rows here reach max_compression / radius = 0.16, beyond the default deformation limit
# (0.1): every fit of these data lifts it
WIDE = dict(max_deformation=None)


def impacts(rebounds, name, seed, v=V):
    e, t = rebounds[name]
    rng = np.random.default_rng(seed)
    return fitting.Impacts.from_arrays(
        np.full(N, R),
        np.full(N, MASS),
        v,
        restitution=e * (1 + 0.02 * rng.standard_normal(N)),
        contact_time=t * (1 + 0.02 * rng.standard_normal(N)),
        sigma={"restitution": 0.02 * e, "contact_time": 0.02 * t},
    )


def _truth_value(truth, name):
    base, _, index = name.partition("[")
    return float(np.ravel(getattr(truth, base))[int(index[:-1]) if index else 0])


@pytest.mark.parametrize("name", ["kelvin-voigt", "zener", "fractional-zener", "prony"])
def test_each_model_recovered_within_three_sigma(rebounds, name):
    truth = TRUTHS[name]
    fix = {"k_p": 1.2, **({"taus": TAUS} if name == "prony" else {})}
    res = fitting.fit_rate_model(
        impacts(rebounds, name, seed=1), type(truth), fix=fix, tie_poisson=0.5, **WIDE
    )
    assert isinstance(res, fitting.RateFitResult) and res.converged and res.adequate
    for n, v in res.parameters.items():
        t = _truth_value(truth, n)
        assert abs(v - t) <= 3 * res.std_errors[n], (n, v, t, res.std_errors[n])
        assert res.std_errors[n] < 0.5 * abs(t)  # a measurement, not a bar that covers everything
    lo, hi = res.omega_range
    assert 1e3 < lo < hi < 1e4  # the impacts probe a few krad/s


@pytest.mark.slow
def test_a_rate_fit_over_row_chunks_recovers_the_model(rebounds, monkeypatch):
    """The rate fit's evaluation in chunks of rows (``fitting._compile.chunks``), here of 7 rows,
    the last padded: the Kelvin-Voigt truth within 3 sigma, as in one piece."""
    from fitting._compile import chunks

    monkeypatch.setattr(chunks, "CHUNK_ROWS", 7)
    joined = []
    real = chunks.in_row_order
    monkeypatch.setattr(chunks, "in_row_order", lambda *a: joined.append(1) or real(*a))
    truth = TRUTHS["kelvin-voigt"]
    res = fitting.fit_rate_model(
        impacts(rebounds, "kelvin-voigt", seed=1), type(truth), fix={"k_p": 1.2},
        tie_poisson=0.5, **WIDE,
    )  # fmt: skip
    assert res.converged and res.adequate and joined
    for n, v in res.parameters.items():
        assert abs(v - _truth_value(truth, n)) <= 3 * res.std_errors[n], n


@pytest.mark.slow
def test_compare_picks_the_true_model(rebounds):
    """Zener data: compare recommends zener in at least 9 of 10 seeds; Kelvin-Voigt data
    likewise."""
    models = ("constant", "kelvin-voigt", "zener", "fractional-zener")
    for name in ("zener", "kelvin-voigt"):
        picks = [
            fitting.compare_models(
                impacts(rebounds, name, seed), models, fix={"k_p": 1.2}, **WIDE, tie_poisson=0.5
            ).recommended
            for seed in range(10)
        ]
        assert picks.count(name) >= 9, (name, picks)


def test_compare_does_not_prefer_a_rate_model_on_constant_moduli(rebounds):
    for seed in range(3):
        c = fitting.compare_models(
            impacts(rebounds, "constant", seed), fix={"k_p": 1.2}, tie_poisson=0.5, **WIDE
        )
        assert c.recommended == "constant", (c.recommended, {k: f.bic for k, f in c.fits.items()})
        assert c.fits["constant"].adequate


def test_constant_fit_of_rate_data_is_inadequate_with_a_speed_trend(rebounds):
    res = fitting.fit(impacts(rebounds, "zener", 3), fix={"k_p": 1.2}, tie_poisson=0.5, **WIDE)
    assert res.adequate is False
    assert any("v_normal" in p for p in res.goodness.problems)
    assert any("rate-dependent" in s for s in res.goodness.suggestions)


def test_tau_not_determined_over_a_narrow_speed_range(rebounds):
    """Rebounds at 1.0-1.02 m/s probe omega* over 0.4 % only: a Zener's tau is not determined there
    (its error bar exceeds it), and the note says so with the frequency span."""
    v = np.geomspace(1.0, 1.02, N)
    sc = vi.Scene(R, MASS, jnp.asarray(v))
    r = vi.simulate(TRUTHS["zener"], sc, method=vi.Similarity(), tangential=False)
    rng = np.random.default_rng(0)
    e, t = np.asarray(r.restitution), np.asarray(r.contact_time)
    imp = fitting.Impacts.from_arrays(
        np.full(N, R),
        np.full(N, MASS),
        v,
        restitution=e * (1 + 0.02 * rng.standard_normal(N)),
        contact_time=t * (1 + 0.02 * rng.standard_normal(N)),
        sigma={"restitution": 0.02 * e, "contact_time": 0.02 * t},
    )
    res = fitting.fit_rate_model(imp, vi.Zener, fix={"k_p": 1.2}, tie_poisson=0.5, **WIDE)
    assert any(n.startswith("tau_E is not determined: the data span omega =") for n in res.notes), (
        res.notes
    )


def test_cli_rate_fit_json_and_simulate_reproduce_predictions(
    rebounds, tmp_path, monkeypatch, capsys
):
    imp = impacts(rebounds, "zener", 4)
    csv = tmp_path / "z.csv"
    pd.DataFrame(
        {
            "radius_m": R,
            "mass_kg": MASS,
            "v_normal_mps": V,
            "restitution": imp.observed["restitution"],
            "restitution_sigma": imp.sigma["restitution"],
            "contact_time_s": imp.observed["contact_time"],
            "contact_time_s_sigma": imp.sigma["contact_time"],
        }
    ).to_csv(csv, index=False)
    out_json = tmp_path / "fit.json"
    rc, out, _ = cli_in_process(
        monkeypatch,
        capsys,
        "fit",
        csv,
        "--material-model",
        "zener",
        "--max-deformation",
        "none",
        "--fix",
        "k_p=1.2",
        "--tie-poisson",
        "0.5",
        "--json",
        out_json,
    )
    assert rc == 0 and "tau_E" in out and "verdict: the model describes the data" in out
    data = json.loads(out_json.read_text())
    assert data["material_model"] == "zener" and set(data["parameters"]) >= {
        "E_relaxed",
        "E_unrelaxed",
        "tau_E",
    }
    scenes = tmp_path / "scenes.csv"
    pd.DataFrame({"radius_m": R, "mass_kg": MASS, "v_normal_mps": V}).to_csv(scenes, index=False)
    rc, _, _ = cli_in_process(
        monkeypatch,
        capsys,
        "simulate",
        scenes,
        "--material",
        out_json,
        "--out",
        tmp_path / "o.csv",
        "--outputs",
        "restitution,contact_time",
        "--quiet",
    )
    assert rc == 0
    o = pd.read_csv(tmp_path / "o.csv")
    res = fitting.fit_rate_model(imp, vi.Zener, fix={"k_p": 1.2}, tie_poisson=0.5, **WIDE)
    np.testing.assert_allclose(o["restitution"], res.predictions["restitution"], rtol=1e-10)
    rc, _, err = cli_in_process(monkeypatch, capsys, "fit", csv, "--material-model", "maxwell")
    assert rc == 2 and "--material-model must be one of" in err
    rc, _, err = cli_in_process(monkeypatch, capsys, "fit", csv, "--material-model", "prony")
    assert rc == 2 and "prony:N" in err


def test_frequency_sweep_follows_the_true_moduli(rebounds, tmp_path, monkeypatch, capsys):
    """Five bins of v_normal on Zener data: each group's E' and E'' lie within 3 sigma (plus the
    spread of the truth over the group's own frequencies) of the Zener moduli at the group's median
    omega*; the points come ordered by omega*; the CLI prints the same table and writes JSON; the
    plot is written."""
    from fitting._rate.sweep import plot_sweep

    imp = impacts(rebounds, "zener", 5)
    sweep = fitting.frequency_sweep(imp, bins=5, fix={"k_p": 1.2}, tie_poisson=0.5, **WIDE)
    truth = TRUTHS["zener"]
    assert len(sweep.points) == 5 and sweep.k_p == 1.2
    w = [p.omega[0] for p in sweep.points]
    assert w == sorted(w) and w[-1] > 2 * w[0]
    for p in sweep.points:
        S, L = (float(a) for a in truth.modulus("E", p.omega[0]))
        S_lo, L_lo = (float(a) for a in truth.modulus("E", p.omega[1]))
        S_hi, L_hi = (float(a) for a in truth.modulus("E", p.omega[2]))
        assert abs(p.values["E_storage"] - S) <= 3 * p.std_errors["E_storage"] + abs(S_hi - S_lo)
        assert abs(p.values["E_loss"] - L) <= 3 * p.std_errors["E_loss"] + abs(L_hi - L_lo)
    plot_sweep(sweep, tmp_path / "s.png", {"zener (truth)": truth})
    assert (tmp_path / "s.png").stat().st_size > 10_000
    csv = tmp_path / "z.csv"
    pd.DataFrame(
        {
            "radius_m": R,
            "mass_kg": MASS,
            "v_normal_mps": V,
            "restitution": imp.observed["restitution"],
            "restitution_sigma": imp.sigma["restitution"],
            "contact_time_s": imp.observed["contact_time"],
            "contact_time_s_sigma": imp.sigma["contact_time"],
            "group": np.where(V < 1.0, "slow", "fast"),
        }
    ).to_csv(csv, index=False)
    rc, out, _ = cli_in_process(
        monkeypatch,
        capsys,
        "sweep",
        csv,
        "--max-deformation",
        "none",
        "--fix",
        "k_p=1.2",
        "--tie-poisson",
        "0.5",
        "--json",
        tmp_path / "s.json",
    )
    assert rc == 0 and "slow" in out and "fast" in out
    data = json.loads((tmp_path / "s.json").read_text())
    assert [p["label"] for p in data["points"]] == ["slow", "fast"]


def test_another_fixed_value_runs_the_rate_programs_already_compiled(rebounds):
    """A rate model's fixed values (here k_p; also a Prony fit's relaxation times, and the shear
    moduli held without tangential columns) are data of its programs
    (``RateParameterization.split``): a second fit with another value lowers no program. The value
    reaches them: the fit's predictions are the method's own ``simulate`` of the returned model,
    whose k_p is the new one."""
    imp = impacts(rebounds, "kelvin-voigt", seed=4)
    with jax_events(LOWERING) as lowered:
        # the listener sees a lowering (the first fit may compile none:
        jax.jit(lambda x: x * 1.2345)(1.0)
        assert lowered  # the tests before it ran the same programs)
        for k_p in (1.2, 1.3):
            before = len(lowered)
            res = fitting.fit_rate_model(
                imp, vi.KelvinVoigt, fix={"k_p": k_p}, tie_poisson=0.5, **WIDE
            )
    assert len(lowered) == before, "the second fit lowered programs of its own"
    assert float(res.model.k_p) == 1.3 and res.converged
    r = vi.simulate(
        res.model, vi.Scene(R, MASS, jnp.asarray(V)), method=vi.Similarity(), throw=False
    )
    np.testing.assert_allclose(
        res.predictions["restitution"], np.asarray(r.restitution), rtol=1e-10
    )
    np.testing.assert_allclose(
        res.predictions["contact_time"], np.asarray(r.contact_time), rtol=1e-10
    )


@pytest.mark.slow
def test_one_row_without_sigmas_gives_no_error_bars_and_says_why(rebounds):
    """A Kelvin-Voigt fit of E and eta_E (k_p fixed, G tied) to one row's restitution and contact
    time: two values for two parameters leave no degree of freedom, and without sigma columns no
    noise, so no std error, can be estimated. The notes say so, not "undetermined"."""
    e, t = rebounds["kelvin-voigt"]
    imp = fitting.Impacts.from_arrays(
        np.full(1, R), np.full(1, MASS), V[:1], restitution=e[:1], contact_time=t[:1]
    )
    res = fitting.fit_rate_model(imp, vi.KelvinVoigt, fix={"k_p": 1.2}, tie_poisson=0.5, **WIDE)
    assert set(res.parameters) >= {"E", "eta_E"} and res.n_params == 2, res.parameters
    assert all(math.isnan(s) for s in res.std_errors.values()), res.std_errors
    assert any(n.startswith("std errors: not estimated") for n in res.notes), res.notes
    assert not any("is not determined" in n for n in res.notes), res.notes


def test_rate_fit_bootstrap_and_plot_at_small_size(rebounds, tmp_path):
    """The rate fit's bootstrap (cases) and plot, at the fast tier's size: 50 refits (one compiled
    chunk) of the Kelvin-Voigt fit. Each parameter's bootstrap spread (p16-p84, half) agrees with
    its Gauss-Newton std error within a factor 2 (50 refits estimate a spread to about 10 %), and
    the plot is a PNG."""
    imp = impacts(rebounds, "kelvin-voigt", seed=1)
    res = fitting.fit_rate_model(imp, vi.KelvinVoigt, fix={"k_p": 1.2}, tie_poisson=0.5, **WIDE)
    iv = rate_bootstrap(res, n=50, seed=3)
    assert iv.method == "bootstrap-cases" and iv.n == 50 and iv.converged_fraction > 0.9
    for name, s in res.std_errors.items():
        q = iv.intervals[name]
        half = (q["p84"] - q["p16"]) / 2
        assert 0.5 * s < half < 2.0 * s, (name, half, s)
    png = tmp_path / "kv.png"
    plot_rate_fit(res, imp, png)
    assert png.read_bytes()[:4] == b"\x89PNG"
