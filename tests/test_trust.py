"""Trustworthy answers on measurements shaped as published ones (tests/lookalike.py builds them with
laws independent of the model): physically plausible parameters or none, no "converged" at an
invalid end point, verdicts that do not trip on noise, advice that fits the data, a model comparison
a referee would accept, every option of `fit` with every material model, and rows no parameter can
explain named before the fit."""

from __future__ import annotations

import json
import math

import lookalike as L
import numpy as np
import pytest
from helpers import cli_in_process as cli
from helpers import closed_form_normal_observations

import fitting
import viscoimpact_jax as vi
from fitting._report import goodness as _goodness


def alumina(n=11, spin=False, noise=0.01, seed=1):
    a = L.ALUMINA_ON_GLASS
    return L.oblique_chart(
        a["speed"],
        np.linspace(2, 60, n),
        a["radius"],
        a["density"],
        a["e"],
        a["mu"],
        a["beta0"],
        spin=spin,
        noise=noise,
        sigma=0.01,
        seed=seed,
    )


def cellulose(noise=0.01, seed=2):
    c = L.CELLULOSE_ACETATE
    return L.oblique_chart(
        c["speed"],
        np.linspace(5, 70, 14),
        c["radius"],
        c["density"],
        c["e"],
        c["mu"],
        c["beta0"],
        noise=noise,
        sigma=0.01,
        seed=seed,
    )


def _plausible(data):
    """Every parameter of a fit JSON is a result the data determine to 50 % (a relative standard
    error), or is marked: fixed, held or at a bound; k_p lies in its bounds; no combination worse
    than 50 % is 'determined'."""
    marked = set(data["fixed"]) | set(data["held"]) | set(data["at_bound"])
    for name, value in data["parameters"].items():
        if name in marked or name in ("k_h", "friction") or not data["determined"].get(name, False):
            continue
        se = data["std_errors"][name]
        assert se is not None and se <= 0.5 * abs(value), (name, value, se)
    lo, hi = data["constraints"]["k_p_bounds"]
    assert lo <= data["parameters"]["k_p"] <= hi
    for d in data["determined_combination_values"]:
        assert d["std_error"] is not None and d["std_error"] <= 0.5 * abs(d["value"]), d


# --- case 1: small ceramic spheres on glass, one speed, 2-60 degrees
# -------------------------------------------


@pytest.mark.slow
def test_no_slip_fit_of_sliding_impacts_says_so_and_points_to_the_friction_fit(
    tmp_path, monkeypatch, capsys
):
    """Walton's law at mu = 0.092 (the contact slides over most of the chart): the no-slip fit does
    not describe the data (exit 4), and its advice is the stick-slip fit. Without contact times the
    stiffness scale is not determined: E' is held (or at a limit), never reported as a result in Pa
    of a rubber (main gave E' = 102 Pa and k_p = 2890); k_p stays within 0.5-4."""
    csv, out = tmp_path / "alumina.csv", tmp_path / "fit.json"
    L.write_csv(csv, alumina())
    rc, stdout, _ = cli(monkeypatch, capsys, "fit", csv, "--quiet", "--json", out)
    data = json.loads(out.read_text())
    assert rc == 4, stdout
    assert "does NOT describe the data" in stdout
    assert any("--method numerical --fit-friction" in t for t in data["suggestions"]), data[
        "suggestions"
    ]
    assert "E_storage" in set(data["held"]) | set(data["at_bound"]), data["held"]
    _plausible(data)
    assert "rate-dependent" not in stdout  # the tangential trends follow the angle, not the speed
    assert "contact_time" not in data["observables"] and any(
        "contact_time_s" in line for line in stdout.splitlines() if line.startswith("held")
    )


def test_an_end_point_where_every_row_is_invalid_is_no_fit():
    """E' fixed at 3 MPa for the alumina chart: every row is deeper than the small-deformation limit
    (x_m / R about 0.3; 0.2 even at k_p's bound), whatever the other parameters do. The fit must say
    'not a fit', name the rows, and exit 4, never 'converged' (main reported 'converged: |grad| = 0
    after 1 steps' on such a plateau)."""
    from fitting.cli.fit import fit_exit_code

    res = fitting.fit(alumina(), fix={"E_storage": 3e6}, method=vi.ClosedForm())
    assert res.result is fitting.FitStatus.INVALID_ROWS and not res.converged
    assert res.status.startswith("not a fit: every row invalid")
    assert len(res.invalid_rows) == 11 and {r.status for r in res.invalid_rows} <= {
        "LARGE_DEFORMATION",
        "DEFORMATION_TOO_LARGE",
    }
    assert fit_exit_code(res) == 4 and res.adequate is False
    assert not res.held  # nothing is held at an invalid end point
    assert res.fixed == ("E_storage",)  # main called the parameters stuck on the plateau "fixed"


# --- case 2: a Walton chart of cellulose acetate spheres
# ---------------------------------------------------------


@pytest.mark.slow
def test_no_slip_fit_stays_within_the_small_deformation_premise():
    """Walton's chart of cellulose acetate (e = 0.87, mu = 0.25, beta_0 = 0.43): main fitted E' =
    1.9 Pa and k_p = 8845, x_m close to the radius, without a word. Now every valid row keeps
    max_compression / radius <= 0.1 (the validity of the loss), and what the data do not determine
    is held."""
    res = fitting.fit(cellulose())
    data = json.loads(json.dumps(res.to_json()))
    _plausible(data)
    scenes = vi.Scene(
        *(getattr(res.scenes, f) for f in ("radius", "mass", "v_normal", "v_tangential", "spin"))
    )
    r = vi.simulate(res.material, scenes, method=vi.Similarity(), throw=False)
    ratio = np.asarray(r.deformation_ratio)[np.asarray(r.valid)]
    assert ratio.size and np.all(ratio <= 0.1 * (1 + 1e-6)), ratio.max()
    assert data["constraints"]["max_deformation"] == 0.1


# --- case 3: a verdict at the noise floor
# -----------------------------------------------------------------------


def test_a_trend_far_below_the_sigmas_does_not_fail_the_fit():
    """Residuals of 9e-5 sigma that rise perfectly with v_normal (the noise-free chart of main's
    case, where Spearman's rho = +0.87 made it exit 4): the straight line moves them by 9e-5 sigma
    across the range, neither significant against the sigmas nor material, and the fit describes the
    data. The same trend at 3 sigma fails it, and so does one of 3 residual scatters without sigmas;
    without sigmas at the method's noise floor (a 1e-9 relative trend) it does not."""
    v = np.linspace(1.0, 3.0, 14)
    covs = {
        "v_normal": v,
        "incidence_angle": np.linspace(5.0, 70.0, 14),
        "radius": np.full(14, 0.003),
    }
    for size, sigma, failed in (
        (9e-5, True, False),
        (3.0, True, True),
        (3.0, False, True),
        (1e-7, False, False),
    ):
        # measured - predicted = -r
        r = size * (v - v.mean()) / np.ptp(v) + 1e-2 * size * np.sin(7 * v)
        g = _goodness.assess({"restitution": -r}, {"restitution": sigma}, 2, covs, noise=1e-7)
        worst = max(g.trends, key=lambda t: abs(t.rho))
        # a perfect rank trend, whatever its size
        assert worst.covariate == "v_normal" and worst.rho > 0.99
        assert worst.significant == failed and (g.adequate is False) == failed, (size, sigma, worst)
        if sigma:
            assert worst.effect == pytest.approx(size, rel=0.05)


# --- case 4: drop tests of a hard polymer ball
# -------------------------------------------------------------------


@pytest.fixture(scope="module")
def drops():
    return L.hard_polymer_drops()


@pytest.mark.slow
def test_comparison_calls_close_models_indistinguishable_and_picks_a_plausible_one(drops):
    """main recommended the fractional Zener "at delta BIC = 0.575" with k_p = 11.6 and tau = 20 ns.
    Now k_p is bounded in every model, models within delta BIC 2 are indistinguishable (listed), and
    the pick among them is the simplest with nothing at a bound: the advice never asks for the
    contact times the file has."""
    c = fitting.compare_models(drops)
    assert c.recommended is not None, c.reason
    best = c.fits[c.recommended]
    assert not best.at_bound and best.converged and best.adequate is not False
    assert c.recommended in c.indistinguishable
    lowest = min(f.bic for f in c.fits.values() if f.converged and f.adequate is not False)
    assert sorted(c.indistinguishable) == sorted(
        k
        for k, f in c.fits.items()
        if f.converged and f.adequate is not False and not f.invalid_rows and f.bic - lowest < 2.0
    )
    for f in c.fits.values():
        k_p = f.parameters.get("k_p", f.fixed.get("k_p"))
        assert 0.5 * (1 - 1e-9) <= k_p <= 4.0 * (1 + 1e-9), (f.model_name, k_p)
        assert not any(
            "contact_time fixes" in n or "add observations: contact_time" in n for n in f.notes
        ), f.notes
    assert json.loads(json.dumps(c.to_json()))["indistinguishable"] == list(c.indistinguishable)


@pytest.mark.slow
def test_a_rate_fit_with_k_p_fixed_never_asks_to_fix_k_p(drops):
    """Restitution only (the contact times left out): the fractional Zener model's four parameters
    are not all determined. The note asks for a prior or a fix of those that are free and for the
    contact times the file lacks; main asked to "fix one (k_p, ...)" with k_p fixed. With the
    contact times it never asks for them."""
    bare = fitting.Impacts.from_arrays(
        drops.radius,
        drops.mass,
        drops.v_normal,
        restitution=drops.observed["restitution"],
        sigma={"restitution": drops.sigma["restitution"]},
    )
    res = fitting.fit_rate_model(bare, vi.FractionalZener, fix={"k_p": 1.0}, tie_poisson=0.5)
    rank_note = [n for n in res.notes if n.startswith("the data determine only")]
    assert rank_note, res.notes
    named = rank_note[0].split("one of ")[1].split(", or add")[0]  # the parameters it offers to fix
    assert "k_p" not in named and "alpha_E" in named and "contact_time_s fixes" in rank_note[0], (
        rank_note
    )
    assert "v_tangential_exit_mps" not in rank_note[0]  # no shear parameter is free (tie_poisson)
    timed = fitting.fit_rate_model(drops, vi.FractionalZener, fix={"k_p": 1.0}, tie_poisson=0.5)
    assert not any("contact_time_s fixes" in n for n in timed.notes), timed.notes


@pytest.mark.slow
def test_rate_fits_plot_and_bootstrap(tmp_path, monkeypatch, capsys, drops):
    """--plot and --bootstrap work with a rate model (main refused the one and ignored the
    other)."""
    csv, png, out = tmp_path / "drops.csv", tmp_path / "zener.png", tmp_path / "zener.json"
    L.write_csv(csv, drops)
    rc, stdout, err = cli(
        monkeypatch,
        capsys,
        "fit",
        csv,
        "--material-model",
        "zener",
        "--tie-poisson",
        "0.5",
        "--plot",
        png,
        "--bootstrap",
        "40",
        "--json",
        out,
        "--quiet",
    )
    assert rc in (0, 4), stdout + err
    assert png.read_bytes()[:4] == b"\x89PNG"
    data = json.loads(out.read_text())
    iv = data["intervals"]
    assert iv["method"] == "bootstrap-cases" and iv["n"] == 40 and iv["converged_fraction"] > 0.5
    for name in ("E_relaxed", "E_unrelaxed", "tau_E"):
        q = iv["intervals"][name]
        assert q["p2.5"] <= q["p50"] <= q["p97.5"] and q["p16"] < q["p84"], (name, q)
        assert (
            q["p16"] <= data["parameters"][name] * 1.5
            and q["p84"] >= data["parameters"][name] / 1.5
        )


# --- case 5: one oblique impact of a rubber ball
# -----------------------------------------------------------------


def _one_rubber_row(tmp_path, broken=0.06):
    """One impact (restitution, exit velocity, spin) whose exit velocity and spin break v_t + (2/5)
    R omega by ``broken`` of its value."""
    R, m, V, Vt = 0.02, 0.03, 2.0, 1.5
    v_out, w_out, _ = L.walton_rebound(V, Vt, 0.0, R, 0.8, 0.8, 0.5)
    L_in = Vt
    v_out = v_out + broken * L_in  # the angular momentum is off by `broken`
    imp = fitting.Impacts.from_arrays(
        [R],
        [m],
        [V],
        [Vt],
        restitution=[0.8],
        v_tangential_exit=[float(v_out)],
        spin_exit=[float(w_out)],
        sigma={"restitution": [0.01], "v_tangential_exit": [0.01], "spin_exit": [1.0]},
    )
    path = tmp_path / "rubber.csv"
    L.write_csv(path, imp)
    return path, imp


def test_a_row_that_breaks_angular_momentum_is_unreachable(tmp_path):
    """The contact force acts at the contact point: v_t + (2/5) R omega is conserved by any contact
    law (Walton's here, by construction). A row 6 % off (many sigmas) is named before the fit; one
    that keeps it is not."""
    _, imp = _one_rubber_row(tmp_path)
    bad = fitting._problem.reach.momentum_rows(imp)
    assert len(bad) == 1 and bad[0].status == "UNREACHABLE" and "angular momentum" in bad[0].message
    _, good = _one_rubber_row(tmp_path, broken=0.0)
    assert fitting._problem.reach.momentum_rows(good) == ()
    res = fitting.fit(imp, method=vi.ClosedForm(), fix={"k_p": 1.0})
    assert res.unreachable_rows and res.adequate is False


def test_bootstrap_of_too_few_rows_is_refused(tmp_path, monkeypatch, capsys):
    path, _ = _one_rubber_row(tmp_path)
    rc, _, err = cli(monkeypatch, capsys, "fit", path, "--bootstrap", "200", "--quiet")
    assert rc == 2 and "--bootstrap needs at least 10 rows" in err and "has 1" in err
    assert len(err.strip().splitlines()) == 1


# --- every option against every mode
# --------------------------------------------------------------------------

OPTIONS = {
    "--fit-friction": [],
    "--starts": ["3"],
    "--optimizer": ["lbfgs"],
    "--posterior": [],
    "--prior": ["E_storage=1e9:0.3"],
    "--no-hold": [],
    "--samples": ["100"],
    "--warmup": ["10"],
    "--chains": ["1"],
    "--plot": ["x.png"],
    "--bootstrap": ["20"],
    "--bootstrap-kind": ["residuals"],
    "--max-steps": ["50"],
    "--bounds": ["k_p=0.5:4"],
    "--max-deformation": ["0.2"],
    "--tie-poisson": ["0.5"],
    "--drop-unreachable": [],
    "--fix": ["k_p=1.2"],
    "--method": ["closed-form"],
    "--json": ["x.json"],
}
MODE_ARGS = {
    "constant": [],
    "rate": ["--material-model", "zener"],
    "compare": ["--material-model", "compare"],
}


@pytest.mark.parametrize("mode", list(MODE_ARGS))
@pytest.mark.parametrize("option", list(OPTIONS))
def test_every_option_with_every_mode_applies_or_is_refused(option, mode):
    """Each option either applies to the mode, or the command line refuses it with one reason (exit
    2) before any fit: nothing is silently ignored."""
    from fitting.cli import build_parser
    from fitting.cli.common import UsageError
    from fitting.cli.fit import OPTION_MODES, check_options

    argv = ["fit", "data.csv", *MODE_ARGS[mode], option, *OPTIONS[option]]
    args = build_parser().parse_args(argv)
    name = option[2:].replace("-", "_")
    modes = OPTION_MODES.get(name, (("constant", "rate", "compare"), None))[0]
    needs = {
        "bootstrap_kind": "--bootstrap",
        "samples": "--posterior",
        "warmup": "--posterior",
        "chains": "--posterior",
    }
    if mode not in modes:
        with pytest.raises(UsageError, match=f"{option} does not apply to"):
            check_options(args)
    elif name in needs:
        with pytest.raises(UsageError, match=f"applies to {needs[name]} only"):
            check_options(args)
    elif name == "bootstrap_kind" and mode == "rate":
        with pytest.raises(UsageError):
            check_options(args)
    else:
        check_options(args)  # applies: the fit uses it (the tests of each option run it)


# --- priors
# ------------------------------------------------------------------------------------------------


def _normal_only(n=30, seed=0):
    """Restitution and contact times (1 % noise, sigma columns) of a closed-form material, k_p =
    1.2: they fix E' k_p and tan_E (Eqs. 31, 39), never E' and k_p apart."""
    rng = np.random.default_rng(seed)
    R = rng.uniform(0.002, 0.006, n)
    m, V = 4 / 3 * np.pi * R**3 * 7800, rng.uniform(0.3, 1.5, n)
    obs = closed_form_normal_observations(R, m, V)
    sig = {k: 0.01 * v for k, v in obs.items()}
    return fitting.Impacts.from_arrays(
        R, m, V, sigma=sig, **{k: v * (1 + 0.01 * rng.standard_normal(n)) for k, v in obs.items()}
    )


def test_a_value_determined_only_given_a_held_one_says_so():
    """Normal observations fix E' k_p and tan_E: with k_p held, E' and E'' carry error bars, but
    they hold only given k_p. The table says "yes, given k_p", and the JSON names them."""
    from fitting._report import text as _report

    res = fitting.fit(_normal_only(), method=vi.ClosedForm())
    assert "k_p" in res.held
    assert set(res.held["k_p"]["given"]) >= {"E_storage", "E_loss"}
    table = _report.table(res)
    for name in ("E_storage", "E_loss"):
        row = next(line for line in table.splitlines() if line.startswith(name))
        assert row.endswith("yes, given k_p"), row
    assert "E_storage" in res.to_json()["held"]["k_p"]["given"]


@pytest.mark.slow
def test_a_prior_is_information_and_the_report_says_where_each_value_comes_from():
    """Normal observations determine E' k_p, not E' or k_p. Without a prior k_p is held; with a
    log-normal prior k_p = 1.2 +- 5 % it is determined by the prior, E' and E'' by the data and that
    prior together, and E' k_p keeps the data's own error; the MAP estimate of k_p stays within the
    prior's width of its median, and the JSON states the prior."""
    imp = _normal_only()
    free = fitting.fit(imp, method=vi.ClosedForm())
    assert "k_p" in free.held
    res = fitting.fit(imp, method=vi.ClosedForm(), priors={"k_p": (1.2, 0.05)})
    assert not res.held and res.converged, (res.held, res.status)
    assert res.sources["k_p"] == "prior" and res.sources["E_storage"] == "data and prior"
    assert res.sources["E_loss"] == "data and prior"
    assert abs(math.log(res.parameters["k_p"] / 1.2)) < 0.05
    assert res.std_errors["k_p"] / res.parameters["k_p"] == pytest.approx(0.05, rel=0.05)
    value, se = res.combination({"E_storage": 1.0, "k_p": 1.0})
    fixed = fitting.fit(imp, method=vi.ClosedForm(), fix={"k_p": float(res.parameters["k_p"])})
    assert se / value == pytest.approx(
        fixed.std_errors["E_storage"] / fixed.parameters["E_storage"], rel=0.02
    )
    data = res.to_json()
    assert data["constraints"]["priors"] == {"k_p": {"value": 1.2, "rel": 0.05}}
    from fitting._report import text as _report

    assert "yes (from the prior)" in _report.table(res)
    with pytest.raises(ValueError, match="k_p is fixed; a prior on it has no effect"):
        fitting.fit(imp, method=vi.ClosedForm(), fix={"k_p": 1.0}, priors={"k_p": (1.2, 0.05)})
    with pytest.raises(ValueError, match="priors apply to E_storage"):
        fitting.fit(imp, method=vi.ClosedForm(), priors={"tan_E": (0.05, 0.1)})


@pytest.mark.slow
def test_the_bootstrap_refits_use_the_fit_s_priors():
    """With the prior on k_p only it keeps k_p from wandering along E' k_p: the refits' spread of
    log k_p is the prior's (the data do not move it), that of log(E' k_p) the data's."""
    imp = _normal_only()
    res = fitting.fit(imp, method=vi.ClosedForm(), priors={"k_p": (1.2, 0.05)})
    b = fitting.bootstrap(imp, n=200, result=res, seed=1)
    assert b.converged_fraction > 0.95
    s = b.samples
    # the data alone leave it free: held near the prior's median
    assert np.std(np.log(s["k_p"])) < 0.02
    stiff = np.log(s["E_storage"] * s["k_p"])
    value, se = res.combination({"E_storage": 1.0, "k_p": 1.0})
    assert np.std(stiff) == pytest.approx(se / value, rel=0.3)


def test_prior_options_are_parsed_strictly(tmp_path, monkeypatch, capsys):
    csv = tmp_path / "n.csv"
    L.write_csv(csv, _normal_only(12))
    for bad, words in (
        (["--prior", "E_storage=1e9"], "--prior expects NAME=VALUE:REL"),
        (["--prior", "nu=0.3:0.1"], "priors apply to"),
        (["--prior", "k_p=1_2:0.1"], "--prior expects NAME=VALUE:REL"),
        (["--prior", "k_p=-1:0.1"], "must be finite and > 0"),
        (["--prior", "k_p=1:0.1", "--prior", "k_p=1.1:0.1"], "given twice"),
        (["--bounds", "k_p=4:0.5"], "needs 0 < LOW < HIGH"),
        (["--bounds", "E_storage=1:2"], "--bounds expects k_p=LOW:HIGH"),
        (["--max-deformation", "-1"], "--max-deformation -1: needs a number > 0"),
    ):
        rc, _, err = cli(monkeypatch, capsys, "fit", csv, "--quiet", *bad)
        assert rc == 2 and words in err and len(err.strip().splitlines()) == 1, (bad, err)


# --- the stick-slip fit of the same charts (the numerical method: the full tier)
# ----------------------------------

NUMERICAL = vi.Numerical()


@pytest.mark.slow
def test_friction_fit_of_sliding_impacts_finds_mu_and_holds_what_the_chart_cannot_tell():
    """`--method numerical --fit-friction`, nothing fixed, on the alumina chart: main found the
    friction (0.0965 against 0.092) but reported E' = 556 Pa and k_p = 9326 with 'E'*k_p = 5.18e+06
    +- 111 %' as determined. Now mu is found within 3 standard errors of Walton's 0.092, and E' and
    k_p, which a chart without contact times cannot tell, are held."""
    res = fitting.fit(alumina(14), method=NUMERICAL, fit_friction=True)
    assert res.converged and res.adequate, (res.status, res.goodness.problems)
    mu, se = res.parameters["friction"], res.std_errors["friction"]
    assert abs(mu - 0.092) < 3 * se and se < 0.05 * mu, (mu, se)
    assert {"E_storage", "k_p"} <= set(res.held) | set(res.at_bound), res.held
    _plausible(json.loads(json.dumps(res.to_json())))


@pytest.mark.slow
def test_at_the_noise_floor_converged_and_the_verdict_agree():
    """E' and k_p fixed at the pair's values (alumina on glass: 63 GPa), friction fitted: main said
    "not converged: no trial step lowered the cost" (exit 3) and on the next line "the model
    describes the data". The stick-slip fit stops where the Gauss-Newton model predicts a decrease
    within the integrator's own noise: converged, by one rule for the status and the exit code. The
    noise-free cellulose acetate chart, fitted the same way at E' = 2.2 GPa, k_p = 1: main exited 4
    for a restitution 'trend' of 9e-5 sigma; it describes the data (exit 0), with mu within 3
    standard errors of 0.25."""
    from fitting.cli.fit import fit_exit_code

    fix = {"E_storage": L.ALUMINA_HERTZ_MODULUS, "k_p": 1.0}
    res = fitting.fit(alumina(14), method=NUMERICAL, fit_friction=True, fix=fix)
    assert res.converged and res.adequate is True and fit_exit_code(res) == 0, (
        res.status,
        res.goodness.problems,
    )
    clean = fitting.fit(
        cellulose(noise=0.0),
        method=NUMERICAL,
        fit_friction=True,
        fix={"E_storage": 2.2e9, "k_p": 1.0},
    )
    assert clean.converged and clean.adequate is True and fit_exit_code(clean) == 0, (
        clean.goodness.problems
    )
    assert abs(clean.parameters["friction"] - 0.25) < 3 * clean.std_errors["friction"]


def _one_closed_form_row(sigma):
    R = np.array([0.004])
    m, V = 4 / 3 * np.pi * R**3 * 7800, np.array([0.8])
    obs = closed_form_normal_observations(R, m, V)
    sig = {k: sigma * v for k, v in obs.items()} if sigma else None
    return fitting.Impacts.from_arrays(R, m, V, sigma=sig, **obs), (R, m, V)


def _normal_observables(E, tan_E, k_p, scene):
    """Closed-form restitution and contact time, (2, rows), at E' [Pa], tan_E, k_p and the scene
    (R, m, V)."""
    r = vi.simulate(
        vi.Material(E, tan_E * E, 12e6, 1.2e6, k_p),
        vi.Scene(*scene),
        method=vi.ClosedForm(),
        tangential=False,
    )
    return np.stack([np.asarray(r.restitution), np.asarray(r.contact_time)])


def _log_observables(E, tan_E, k_p, scene):
    return np.log(_normal_observables(E, tan_E, k_p, scene)[:, 0])


@pytest.mark.filterwarnings("ignore::fitting.ClosedFormBiasWarning")
def test_one_row_without_sigmas_has_no_error_bars_and_with_sigmas_has_the_gauss_newton_ones():
    """Two observations (restitution, contact time) for two fitted parameters (E', tan_E; k_p is
    held) leave no degree of freedom: without sigma columns no noise, so no std error, can be
    estimated, and the fit says so. With 1 % sigmas the std error of E' is the Gauss-Newton one,
    from central finite differences of the simulated observables in (ln E', tan_E)."""
    imp, _ = _one_closed_form_row(None)
    res = fitting.fit(imp, method=vi.ClosedForm())
    assert "k_p" in res.held
    for name in ("E_storage", "E_loss"):
        assert math.isnan(res.std_errors[name]), res.std_errors
        assert np.isfinite(res.parameters[name]) and res.parameters[name] > 0
    why = [w for w in res.identifiability.warnings if w.startswith("std errors: not estimated")]
    assert why and "restitution_sigma" in why[0] and "contact_time_s_sigma" in why[0], why
    assert "E_storage" in res.to_json()["held"]["k_p"]["given"]

    imp, scene = _one_closed_form_row(0.01)
    res = fitting.fit(imp, method=vi.ClosedForm())
    p = res.parameters
    x0, h = np.array([math.log(p["E_storage"]), p["E_loss"] / p["E_storage"]]), 1e-5
    J = np.empty((2, 2))
    for j in range(2):
        dx = np.eye(2)[j] * h
        up = _log_observables(math.exp((x0 + dx)[0]), (x0 + dx)[1], p["k_p"], scene)
        down = _log_observables(math.exp((x0 - dx)[0]), (x0 - dx)[1], p["k_p"], scene)
        J[:, j] = (up - down) / (2 * h) / 0.01
    sd_log_E = math.sqrt(np.linalg.inv(J.T @ J)[0, 0])
    assert res.std_errors["E_storage"] / p["E_storage"] == pytest.approx(sd_log_E, rel=1e-4)
    assert not any(w.startswith("std errors") for w in res.identifiability.warnings)


@pytest.mark.filterwarnings("ignore::fitting.ClosedFormBiasWarning")
def test_without_sigmas_the_noise_counts_only_the_fitted_parameters():
    """Six rows of restitution and contact time with 1 % noise and no sigma columns: k_p is held,
    so two parameters (E', tan_E) are fitted, and each observable's noise variance is its residual
    sum of squares over n_j - 2 n_j / n degrees of freedom. The std error of E' is then the
    Gauss-Newton one from central finite differences of the simulated observables in (ln E',
    tan_E), with those variances; counting the held k_p as fitted makes it 5 % wider."""
    rng = np.random.default_rng(3)
    R = rng.uniform(0.002, 0.006, 6)
    m, V = 4 / 3 * np.pi * R**3 * 7800, rng.uniform(0.3, 1.5, 6)
    obs = {
        k: v * (1 + 0.01 * rng.standard_normal(6))
        for k, v in closed_form_normal_observations(R, m, V).items()
    }
    res = fitting.fit(fitting.Impacts.from_arrays(R, m, V, **obs), method=vi.ClosedForm())
    assert "k_p" in res.held and res.converged
    p = res.parameters

    def observables(x):
        return _normal_observables(math.exp(x[0]), x[1], p["k_p"], (R, m, V))

    x0, h = np.array([math.log(p["E_storage"]), p["E_loss"] / p["E_storage"]]), 1e-6
    J = np.stack(
        [(observables(x0 + h * e) - observables(x0 - h * e)) / (2 * h) for e in np.eye(2)], axis=-1
    )  # (observable, row, parameter)
    pred = observables(x0)
    measured = np.stack([obs["restitution"], obs["contact_time"]])
    s2 = np.sum((pred - measured) ** 2, axis=1) / (6 - 2 * 6 / 12)
    info = sum(J[j].T @ J[j] / s2[j] for j in range(2))
    sd_log_E = math.sqrt(np.linalg.inv(info)[0, 0])
    assert res.std_errors["E_storage"] / p["E_storage"] == pytest.approx(sd_log_E, rel=1e-3)
