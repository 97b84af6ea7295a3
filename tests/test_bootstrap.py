"""Bootstrap error bars (fitting.bootstrap) against Gauss-Newton on a well-determined, near-linear
case, their 1-sigma coverage over noise draws, seeded reproducibility, and the CLI's intervals
block. Closed form throughout (data and fits), so that the method's own bias does not enter the
comparison."""

import json

import numpy as np
import pandas as pd
import pytest
from helpers import BACKEND_COMPILE, cli_in_process, closed_form_normal_observations, jax_events

import fitting
import viscoimpact_jax as vi
from fitting._compile.variants import for_batched_derivatives, for_derivatives

CF = vi.ClosedForm()
# the design's fastest rows reach max_compression / radius = 0.12, beyond the default deformation
# limit (0.1); the error bars compared here are those of every fitted parameter, so nothing is held
WIDE = dict(max_deformation=None, hold=False)
# tan_E = 0.05, tan_G = 0.1: the near-linear regime
TRUTH = vi.Material(30e6, 1.5e6, 12e6, 1.2e6, 1.2)
MODULI = ("E_storage", "E_loss", "G_storage", "G_loss")
pytestmark = pytest.mark.filterwarnings("ignore::fitting.ClosedFormBiasWarning")


def design(n, seed, material=TRUTH, speeds=(0.3, 2.5)):
    rng = np.random.default_rng(seed)
    R = rng.uniform(0.002, 0.01, n)
    speed, ang = rng.uniform(*speeds, n), np.deg2rad(rng.uniform(15, 75, n))
    spin = rng.uniform(-50, 50, n)
    # the contact point's velocity (the paper's V0y) drawn at the angle; the centre's is V0y + R w
    sc = (R, 4 / 3 * np.pi * R**3 * 7800, speed * np.sin(ang), speed * np.cos(ang) + R * spin, spin)
    r = vi.simulate(material, vi.Scene(*sc), method=CF, throw=False)
    return sc, {
        k: np.asarray(getattr(r, k))
        for k in ("restitution", "contact_time", "v_tangential_exit", "spin_exit")
    }


def with_sigma_noise(n, seed, noise_seed):
    """n impacts of ``design(n, seed)`` with 1 % of each value as its sigma column and as Gaussian
    noise."""
    sc, obs = design(n, seed)
    rng = np.random.default_rng(noise_seed)
    sig = {k: 0.01 * np.abs(v) for k, v in obs.items()}
    return fitting.Impacts.from_arrays(
        *sc, sigma=sig, **{k: v + sig[k] * rng.standard_normal(v.size) for k, v in obs.items()}
    )


@pytest.fixture(scope="module")
def homoscedastic():
    """200 impacts, 1 % of each column's RMS as noise, no sigma columns: Gauss-Newton then scales
    each observable by its own residual variance, the noise model both bootstrap kinds resample."""
    sc, obs = design(200, 0)
    rng = np.random.default_rng(1)
    noisy = {
        k: v + 0.01 * np.sqrt(np.mean(v**2)) * rng.standard_normal(v.size) for k, v in obs.items()
    }
    imp = fitting.Impacts.from_arrays(*sc, **noisy)
    return imp, fitting.fit(imp, method=CF, fix={"k_p": 1.2}, **WIDE)


@pytest.mark.parametrize("kind, shear_rel", [("residuals", 0.10), ("cases", 0.25)])
def test_bootstrap_agrees_with_gauss_newton_in_the_linear_regime(homoscedastic, kind, shear_rel):
    """Standard errors and 68 % half-widths within 10 % of Gauss-Newton's. The residual bootstrap
    keeps the design, as Gauss-Newton does; the cases bootstrap resamples it too, and the shear
    moduli, which depend on each row's angle and spin, then vary with the draw of rows: their bars
    came out 0.84-1.22 of Gauss-Newton's over three noise draws (the normal moduli 0.96-1.06), so 25
    % is allowed there."""
    imp, res = homoscedastic
    b = fitting.bootstrap(imp, n=1000, kind=kind, result=res, fix={"k_p": 1.2}, seed=0)
    assert b.converged_fraction > 0.99 and b.method == f"bootstrap-{kind}"
    for k in MODULI:
        rel = shear_rel if k.startswith("G") else 0.10
        half_68 = 0.5 * (b.intervals[k]["p84"] - b.intervals[k]["p16"])
        assert b.std_errors[k] == pytest.approx(res.std_errors[k], rel=rel), k
        assert half_68 == pytest.approx(res.std_errors[k], rel=rel), k
        assert (
            b.intervals[k]["p2.5"]
            < b.intervals[k]["p16"]
            < b.intervals[k]["p50"]
            < b.intervals[k]["p84"]
        )
    assert b.std_errors["k_p"] < 1e-12  # fixed: every refit keeps it


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["residuals", "cases"])
def test_refits_over_row_chunks_agree_with_gauss_newton(homoscedastic, kind, monkeypatch):
    """Each refit evaluated in chunks of 48 rows (``fitting._sampling.refit``; 200 rows, 126-200
    slots: the last chunk padded): the standard errors within the same bounds of Gauss-Newton's as
    in one piece (``test_bootstrap_agrees_with_gauss_newton_in_the_linear_regime``)."""
    from fitting._compile import chunks

    monkeypatch.setattr(chunks, "CHUNK_ROWS", 48)
    imp, res = homoscedastic
    b = fitting.bootstrap(imp, n=1000, kind=kind, result=res, fix={"k_p": 1.2}, seed=0)
    assert b.converged_fraction > 0.99
    for k in MODULI:
        rel = 0.25 if (kind == "cases" and k.startswith("G")) else 0.10
        assert b.std_errors[k] == pytest.approx(res.std_errors[k], rel=rel), k


@pytest.mark.slow
def test_refits_over_row_chunks_count_a_prior_once(monkeypatch):
    """With a prior, refits in chunks of 48 rows reach the refits in one piece (same resamples) to
    1e-6: the prior's residual enters each refit once, not once per chunk."""
    from fitting._compile import chunks

    imp = with_sigma_noise(150, 3, 4)
    kw = dict(method=CF, fix={"k_p": 1.2}, priors={"G_loss": (1.2e6, 0.3)}, **WIDE)
    res = fitting.fit(imp, **kw)
    whole = fitting.bootstrap(imp, n=40, result=res, fix={"k_p": 1.2}, seed=5)
    monkeypatch.setattr(chunks, "CHUNK_ROWS", 48)
    cut = fitting.bootstrap(imp, n=40, result=res, fix={"k_p": 1.2}, seed=5)
    for k in MODULI:
        assert cut.std_errors[k] == pytest.approx(whole.std_errors[k], rel=1e-6), k
        assert cut.intervals[k]["p50"] == pytest.approx(whole.intervals[k]["p50"], rel=1e-9), k


def test_seeded_bootstrap_is_reproducible(homoscedastic):
    imp, res = homoscedastic
    a, b, c = (
        fitting.bootstrap(imp, n=300, result=res, fix={"k_p": 1.2}, seed=s) for s in (3, 3, 4)
    )
    assert a.intervals == b.intervals
    assert a.intervals["E_loss"] != c.intervals["E_loss"]


def test_refits_run_each_methods_batched_derivative_variant(homoscedastic, monkeypatch):
    """The refits' program gets ``for_batched_derivatives(method)``: for Similarity the unrolled
    stages (the looped ones' memory traffic grows with the batch) without the slip check, which a
    derivative program cannot run; the others' derivative variant."""
    import fitting._sampling.bootstrap as fb

    sim = vi.Similarity()
    assert for_batched_derivatives(sim) == vi.Similarity(unroll_stages=True, slip_check=False)
    assert for_derivatives(sim).unroll_stages is False
    for method in (CF, vi.Numerical()):
        assert for_batched_derivatives(method) == for_derivatives(method)
    seen, init = [], fb._Calls.__init__

    def spy(self, problem, static, *args):
        seen.append(static["method"])
        init(self, problem, static, *args)

    marker = for_derivatives(CF)
    real = fb.for_batched_derivatives
    monkeypatch.setattr(fb, "for_batched_derivatives", lambda m: marker if m == CF else real(m))
    monkeypatch.setattr(fb._Calls, "__init__", spy)
    imp, res = homoscedastic
    fitting.bootstrap(imp, n=100, result=res, fix={"k_p": 1.2}, seed=5)
    assert len(seen) == 1 and seen[0] is marker


def _draw_fit_and_bootstrap(sc, obs, seed, boot_seed):
    """One draw of 2 % noise (sigma columns), its fit (k_p free) and 200 cases-bootstrap refits."""
    rng = np.random.default_rng(seed)
    sig = {k: 0.02 * np.abs(v) for k, v in obs.items()}
    imp = fitting.Impacts.from_arrays(
        *sc, sigma=sig, **{k: v + sig[k] * rng.standard_normal(v.size) for k, v in obs.items()}
    )
    res = fitting.fit(imp, method=CF, **WIDE)
    return imp, res, fitting.bootstrap(imp, n=200, result=res, seed=boot_seed)


@pytest.mark.slow
def test_bootstrap_coverage_over_noise_draws():
    """50 noise draws at 2 % (sigma columns, k_p free, E' = 30 MPa): the 68 % bootstrap interval
    (cases) holds the truth in 58-78 % of the draws and parameters; Gauss-Newton's coverage is
    computed alongside."""
    sc, obs = design(60, 7)
    truth = {"E_storage": 30e6, "E_loss": 1.5e6, "G_storage": 12e6, "G_loss": 1.2e6, "k_p": 1.2}
    boot, gn = [], []
    for d in range(50):
        imp, res, b = _draw_fit_and_bootstrap(sc, obs, 100 + d, boot_seed=d)
        boot += [b.intervals[k]["p16"] <= t <= b.intervals[k]["p84"] for k, t in truth.items()]
        gn += [abs(res.parameters[k] - t) <= res.std_errors[k] for k, t in truth.items()]
    assert 0.58 <= np.mean(boot) <= 0.78, (np.mean(boot), np.mean(gn))


@pytest.mark.slow
def test_at_the_stiff_edge_the_determined_combinations_are_calibrated():
    """At the k_p-G' edge (E' = 10 GPa: the contact stays near x_m / R = 1 %, k_p trades against G'
    through P_x, Eq. 46) the data determine E' k_p and tan_E, and neither E' nor k_p: over 100 noise
    draws the 68 % intervals of those two combinations hold the truth in 58-78 % of the (draw,
    combination) pairs, from the cases bootstrap (percentiles of the combination over the refits)
    and from Gauss-Newton (``FitResult.combination``). The per-parameter coverage is reported, not
    asserted: no error bar of E', k_p, G' or G'' can be calibrated there (docs/fitting.md,
    "Calibration"). A combination along the undetermined direction has no Gauss-Newton error bar
    (NaN)."""
    E = 10e9
    edge = vi.Material(E, 0.05 * E, 0.4 * E, 0.08 * E, 1.2)
    sc, obs = design(60, 7, edge, speeds=(0.5, 2.0))
    forms = ({"E_storage": 1.0, "k_p": 1.0}, {"E_loss": 1.0, "E_storage": -1.0})
    truth = {k: float(getattr(edge, k)) for k in fitting.PARAMETERS if k != "friction"}
    boot, gn, per_parameter, undetermined = [], [], [], []
    for d in range(100):
        imp, res, b = _draw_fit_and_bootstrap(sc, obs, 1000 + d, boot_seed=d)
        for form in forms:
            t = np.prod([truth[k] ** e for k, e in form.items()])
            v = np.prod([np.asarray(b.samples[k]) ** e for k, e in form.items()], axis=0)
            boot.append(np.percentile(v, 16) <= t <= np.percentile(v, 84))
            value, se = res.combination(form)
            gn.append(abs(value - t) <= se)
        per_parameter += [
            b.intervals[k]["p16"] <= t <= b.intervals[k]["p84"] for k, t in truth.items()
        ]
        undetermined.append(
            np.isnan(res.combination({"k_p": 1.0})[1])
            or not res.identifiability.undetermined_combinations
        )
    assert 0.58 <= np.mean(boot) <= 0.78, (np.mean(boot), np.mean(gn), np.mean(per_parameter))
    assert 0.58 <= np.mean(gn) <= 0.78, (np.mean(boot), np.mean(gn), np.mean(per_parameter))
    assert all(undetermined)
    print(
        f"edge coverage at 1 sigma: combinations {np.mean(boot):.3f} (bootstrap), "
        f"{np.mean(gn):.3f} "
        f"(Gauss-Newton); single parameters {np.mean(per_parameter):.3f} (bootstrap)"
    )


def test_cli_bootstrap_block(tmp_path, monkeypatch, capsys):
    sc, obs = design(40, 2)
    rng = np.random.default_rng(5)
    frame = pd.DataFrame(
        {
            "radius_m": sc[0],
            "mass_kg": sc[1],
            "v_normal_mps": sc[2],
            "v_tangential_center_mps": sc[3],
            "spin_radps": sc[4],
            "restitution": obs["restitution"] * (1 + 0.01 * rng.standard_normal(40)),
            "contact_time_s": obs["contact_time"] * (1 + 0.01 * rng.standard_normal(40)),
        }
    )
    csv = tmp_path / "i.csv"
    frame.to_csv(csv, index=False)
    rc, out, _ = cli_in_process(
        monkeypatch,
        capsys,
        "fit",
        csv,
        "--method",
        "closed-form",
        "--fix",
        "k_p=1.2",
        "--max-deformation",
        "none",
        "--bootstrap",
        "100",
        "--json",
        tmp_path / "f.json",
    )
    assert rc == 0 and "intervals (bootstrap-cases, n = 100" in out
    data = json.loads((tmp_path / "f.json").read_text())
    assert data["intervals"]["method"] == "bootstrap-cases"
    q = data["intervals"]["intervals"]["E_storage"]
    assert q["p2.5"] < q["p16"] < q["p84"] < q["p97.5"]


@pytest.fixture(scope="module")
def normal_only():
    """60 impacts, restitution and contact time with 1 % sigma columns: two free parameters (k_p
    fixed)."""
    sc, obs = design(60, 0)
    rng = np.random.default_rng(1)
    sig = {k: 0.01 * np.abs(obs[k]) for k in ("restitution", "contact_time")}
    imp = fitting.Impacts.from_arrays(
        *sc, sigma=sig, **{k: obs[k] + sig[k] * rng.standard_normal(60) for k in sig}
    )
    return imp, fitting.fit(imp, method=CF, fix={"k_p": 1.2}, **WIDE)


@pytest.mark.slow
def test_posterior_agrees_with_gauss_newton_and_is_reproducible(normal_only):
    """NUTS (2 chains x 400 after 200 warm-up) on a near-linear case with known sigmas: posterior
    standard deviations of E' and E'' within 10 % of Gauss-Newton's, r_hat < 1.05, no divergence;
    the same seed gives the same intervals."""
    imp, res = normal_only
    kw = dict(num_samples=400, num_warmup=200, chains=2, result=res, fix={"k_p": 1.2}, seed=3)
    post = fitting.sample_posterior(imp, **kw)
    d = post.diagnostics
    assert (
        post.method == "posterior-nuts"
        and d["divergences"] == 0
        and max(d["r_hat"].values()) < 1.05
    )
    assert d["warnings"] == [], d
    for k in ("E_storage", "E_loss"):
        assert post.std_errors[k] == pytest.approx(res.std_errors[k], rel=0.10), k
    assert fitting.sample_posterior(imp, **kw).intervals == post.intervals


@pytest.mark.slow
def test_corner_plot_is_written(normal_only, tmp_path):
    from fitting._sampling.intervals import summarize
    from fitting._sampling.posterior import corner_plot

    rng = np.random.default_rng(0)
    samples = {
        k: np.exp(rng.normal(np.log(v), 0.01, 500)) for k, v in normal_only[1].parameters.items()
    }
    samples["k_p"] = np.full(500, 1.2)  # fixed: left out of the plot
    corner_plot(summarize(samples, "posterior-nuts", 500, 1.0), tmp_path / "c.png")
    assert (tmp_path / "c.png").stat().st_size > 10_000


def test_cli_posterior_without_numpyro_exits_2_with_the_pip_command(
    normal_only, tmp_path, monkeypatch, capsys
):
    import sys

    imp, _ = normal_only
    csv = tmp_path / "n.csv"
    pd.DataFrame(
        {
            "radius_m": imp.radius,
            "mass_kg": imp.mass,
            "v_normal_mps": imp.v_normal,
            "restitution": imp.observed["restitution"],
        }
    ).to_csv(csv, index=False)
    monkeypatch.setitem(sys.modules, "numpyro", None)  # as if the [bayes] extra were not installed
    rc, _, err = cli_in_process(
        monkeypatch,
        capsys,
        "fit",
        csv,
        "--method",
        "closed-form",
        "--fix",
        "k_p=1.2",
        "--max-deformation",
        "none",
        "--posterior",
    )
    assert rc == 2 and "pip install 'viscoimpact-jax[bayes]'" in err


@pytest.mark.parametrize(
    "bad", [dict(num_samples=0), dict(num_warmup=-1), dict(chains=0), dict(num_samples=2.5)]
)
def test_posterior_sizes_are_checked_before_anything_runs(normal_only, bad):
    """num_samples = 0 ended in an IndexError inside numpyro's summary."""
    imp, res = normal_only
    name, value = next(iter(bad.items()))
    with pytest.raises(ValueError, match=f"{name} = {value!r} must be an integer"):
        fitting.sample_posterior(imp, result=res, fix={"k_p": 1.2}, **bad)


@pytest.mark.slow
def test_short_chains_warn_that_the_posterior_is_not_sampled(normal_only):
    """2 chains of 30 samples after 10 warm-up cannot give 100 effective samples: the result says
    so, in its diagnostics and as a PosteriorWarning."""
    imp, res = normal_only
    with pytest.warns(fitting.PosteriorWarning, match="too few effective samples"):
        post = fitting.sample_posterior(
            imp, num_samples=30, num_warmup=10, chains=2, result=res, fix={"k_p": 1.2}
        )
    assert any("n_eff" in w for w in post.diagnostics["warnings"])


def test_a_second_posterior_of_the_same_shape_compiles_nothing(normal_only):
    """Each posterior used to compile its sampler afresh and keep it (a process ran out of memory
    maps after about 50): a second call on other observations of the same shape requests no
    compilation at all."""
    imp, res = normal_only
    kw = dict(num_samples=30, num_warmup=10, chains=2, fix={"k_p": 1.2})
    rng = np.random.default_rng(7)
    obs = {k: v * (1 + 0.01 * rng.standard_normal(v.size)) for k, v in imp.observed.items()}
    other = fitting.Impacts.from_arrays(imp.radius, imp.mass, imp.v_normal, sigma=imp.sigma, **obs)
    other_fit = fitting.fit(other, method=CF, fix={"k_p": 1.2}, **WIDE)
    with pytest.warns(fitting.PosteriorWarning):
        fitting.sample_posterior(imp, result=res, **kw)
    with jax_events(BACKEND_COMPILE) as compiles, pytest.warns(fitting.PosteriorWarning):
        post = fitting.sample_posterior(other, result=other_fit, seed=5, **kw)
    assert compiles == [] and post.samples["E_storage"].size == 60


@pytest.mark.slow
def test_a_cases_refit_is_the_fit_of_its_resampled_rows(monkeypatch):
    """Each cases refit equals fitting.fit on the rows its resample draws, repeated as drawn (an
    independent path: no weights, no compaction of the rows into slots), from the point estimate.
    The resamples are numpy's default_rng(seed).integers(0, n_rows, (n, n_rows)), one row of draws
    per refit. With sigma columns, so that the resampled data weigh each row as the full data do."""
    imp = with_sigma_noise(40, 3, 4)
    res = fitting.fit(imp, method=CF, fix={"k_p": 1.2}, **WIDE)
    b = fitting.bootstrap(imp, n=3, kind="cases", result=res, fix={"k_p": 1.2}, seed=5)
    assert b.converged_fraction == 1.0
    draws = np.random.default_rng(5).integers(0, imp.n_rows, (3, imp.n_rows))
    for i, rows in enumerate(draws):
        ref = fitting.fit(
            imp.subset(rows),
            method=CF,
            fix={"k_p": 1.2},
            init=res.parameters,
            globalize=False,
            **WIDE,
        )
        assert ref.converged
        for k in MODULI:
            assert b.samples[k][i] == pytest.approx(ref.parameters[k], rel=1e-7), (i, k)
        # it moved
        assert b.samples["E_storage"][i] != pytest.approx(res.parameters["E_storage"], rel=1e-6)
    # a resample that draws more distinct rows than the width (here: a width of 1) runs its chunk on
    # all rows
    import fitting._sampling.bootstrap as fb

    monkeypatch.setattr(fb, "slots_for", lambda n_rows: 1)
    wide = fitting.bootstrap(imp, n=3, kind="cases", result=res, fix={"k_p": 1.2}, seed=5)
    for k in MODULI:
        np.testing.assert_allclose(wide.samples[k], b.samples[k], rtol=1e-8, err_msg=k)


def test_a_gauss_newton_start_is_at_most_the_first_trust_radius_away():
    """Along a direction the data barely determine (eigenvalue 1e-9 of the largest) the Gauss-Newton
    step is long: the start takes its direction, shortened to the refit's first trust radius; a
    short step is the solve's own. Reference: numpy's solve of H delta = -g."""
    import fitting._sampling.bootstrap as fb

    z0 = np.array([1.0, -2.0, 0.5])
    Q = np.linalg.qr(np.random.default_rng(0).standard_normal((3, 3)))[0]
    H = Q @ np.diag([1.0, 0.3, 1e-9]) @ Q.T
    g_long, g_short = (
        H @ np.array([0.0, 0.0, 0.0]) + Q[:, 2] * 1e-7,
        Q @ np.array([0.01, -0.02, 0.0]),
    )
    starts = fb._gauss_newton_starts(
        z0, np.stack([H, H]), np.stack([g_long, g_short]), fb.START_RADIUS
    )
    long_step, short_step = np.linalg.solve(H, -g_long), np.linalg.solve(H, -g_short)
    assert np.linalg.norm(long_step) > 50 * fb.START_RADIUS
    np.testing.assert_allclose(
        starts[0] - z0, long_step / np.linalg.norm(long_step) * fb.START_RADIUS, rtol=1e-6
    )
    np.testing.assert_allclose(starts[1] - z0, short_step, rtol=1e-6, atol=1e-12)
    assert fb.START_RADIUS == fitting.LevenbergMarquardt().initial_radius


@pytest.mark.parametrize("kind", ["cases", "residuals"])
def test_each_refit_starts_one_gauss_newton_step_from_the_point_estimate(kind):
    """A refit's start is z0 - (J^T J)^-1 J^T r for its resample, from the fit's Jacobian at the
    optimum. The reference forms the resample's own data (its rows, repeated as drawn, or its
    observations) and takes the step by least squares on their forward-mode Jacobian at z0, with no
    counts and no stored Jacobian. The start lies far closer to the refit's optimum than z0 does:
    the step's error is second order."""
    import jax

    import fitting._sampling.bootstrap as fb
    from fitting._compile.objective import _residuals_at
    from fitting._fit import _Problem

    sc, obs = design(40, 3)
    rng = np.random.default_rng(4)
    sig = {k: 0.01 * np.abs(v) for k, v in obs.items()}
    noisy = {k: v + sig[k] * rng.standard_normal(v.size) for k, v in obs.items()}
    imp = fitting.Impacts.from_arrays(*sc, sigma=sig, **noisy)
    fix = {"k_p": 1.2}
    res = fitting.fit(imp, method=CF, fix=fix, **WIDE)
    pr = _Problem.build(imp, fix, None, dict(res.parameters), constraints=res.constraints)
    slots = pr.param.all_slots_from_parameters(res.parameters)
    z0 = np.array([slots[s] for s in pr.param.free])
    lin = fb._linearization(res, pr)
    assert lin is not None
    pred = np.stack([res.predictions[o] for o in pr.observables])
    if kind == "cases":
        draws = np.random.default_rng(5).integers(0, imp.n_rows, (3, imp.n_rows))
        starts = fb._gauss_newton_starts(
            z0,
            *fb._case_normal_equations(
                lin, fb._case_counts(imp.n_rows, np.random.default_rng(5), 3)
            ),
            fb.START_RADIUS,
        )
        resampled = [imp.subset(rows) for rows in draws]
    else:
        r = np.stack([res.residuals[o] for o in pr.observables])
        o_b = fb._residual_batch(pr.data, pred, r, np.random.default_rng(5), 3)["obs"]
        starts = fb._gauss_newton_starts(
            z0,
            *fb._residual_normal_equations(lin, o_b, pred, np.asarray(pr.data["scale"])),
            fb.START_RADIUS,
        )
        resampled = [
            fitting.Impacts.from_arrays(
                *sc, sigma=sig, **{o: o_b[i, j] for j, o in enumerate(pr.observables)}
            )
            for i in range(3)
        ]
    b = fitting.bootstrap(imp, n=3, kind=kind, result=res, fix=fix, seed=5)
    for i, data in enumerate(resampled):
        p = _Problem.build(data, fix, None, dict(res.parameters), constraints=res.constraints)

        def f(z):
            return jax.numpy.concatenate(
                _residuals_at(z, p.base, p.data, p.observables, CF, p.param)
            )

        J, r_i = np.asarray(jax.jacfwd(f)(z0)), np.asarray(f(z0))
        ref = z0 - np.linalg.lstsq(J, r_i, rcond=None)[0]
        np.testing.assert_allclose(starts[i], ref, rtol=1e-9, atol=1e-12, err_msg=str(i))
        end = p.param.all_slots_from_parameters({k: b.samples[k][i] for k in res.parameters})
        z_end = np.array([end[s] for s in pr.param.free])
        assert np.linalg.norm(starts[i] - z_end) < 0.05 * np.linalg.norm(z0 - z_end), i


@pytest.mark.parametrize("kind", ["cases", "residuals"])
def test_taylor_starts_reach_the_same_refits(homoscedastic, kind, monkeypatch):
    """With the Taylor starts (fitting._sampling.taylor_start), every refit ends where the refit
    from one Gauss-Newton step ends (the path without the Taylor model, ``TAYLOR_STARTS = False``),
    to the refits' tolerance."""
    import fitting._sampling.bootstrap as fb

    imp, res = homoscedastic
    taylor = fitting.bootstrap(imp, n=100, kind=kind, result=res, fix={"k_p": 1.2}, seed=7)
    monkeypatch.setattr(fb, "TAYLOR_STARTS", False)
    plain = fitting.bootstrap(imp, n=100, kind=kind, result=res, fix={"k_p": 1.2}, seed=7)
    assert taylor.converged_fraction == plain.converged_fraction == 1.0
    for k in MODULI:
        np.testing.assert_allclose(taylor.samples[k], plain.samples[k], rtol=1e-8, err_msg=k)


@pytest.mark.slow
def test_on_many_rows_most_refits_pass_the_xtol_test_at_their_taylor_start(monkeypatch):
    """1000 impacts with 1 % noise (the benchmark's case): the resamples' spread is small, the cubic
    model's error (its fourth order) smaller than the refits' xtol, and at least 90 of 100 refits
    converge after one evaluation of the model, at their start; the rest go on in a second round.
    From one Gauss-Newton step (about |d|^2 from the optimum) most refits need a second."""
    import fitting._sampling.bootstrap as fb

    imp = with_sigma_noise(1000, 11, 12)
    res = fitting.fit(imp, method=CF, fix={"k_p": 1.2}, **WIDE)
    b = fitting.bootstrap(imp, n=100, result=res, fix={"k_p": 1.2}, seed=3)
    assert b.converged_fraction == 1.0
    assert b.diagnostics["refits_in_second_round"] <= 10 and b.diagnostics["rounds"] == 2, (
        b.diagnostics
    )
    monkeypatch.setattr(fb, "TAYLOR_STARTS", False)
    plain = fitting.bootstrap(imp, n=100, result=res, fix={"k_p": 1.2}, seed=3)
    assert plain.diagnostics["refits_in_second_round"] >= 50, plain.diagnostics


def test_a_refit_resumed_in_rounds_runs_the_iterations_of_one_loop(homoscedastic, monkeypatch):
    """The rounds of ``_refit_all`` go on from each refit's packed state (``_lm.packed``): one pass,
    then 2, then 4, and then the rest, end where one call that runs every refit to its end does, to
    rounding; the Levenberg-Marquardt steps are the same."""
    import fitting._sampling.bootstrap as fb

    seen = []
    whole = fb._refit_all
    monkeypatch.setattr(
        fb,
        "_refit_all",
        lambda calls, chunks, m: (
            seen.append((calls, list(chunks), m)) or whole(calls, iter(seen[-1][1]), m)
        ),
    )
    imp, res = homoscedastic
    fitting.bootstrap(imp, n=100, result=res, fix={"k_p": 1.2}, seed=9)
    calls, chunks, max_steps = seen[0]
    batch = calls.started(chunks[0])
    at_once = calls.fetch(calls.dispatch(batch, max_steps + 1), batch)
    state, unfinished = batch, []
    for passes in (1, 2, 4, max_steps + 1):
        out = calls.fetch(calls.dispatch(state, passes), state)
        state = dict(state, state=out[3])
        unfinished.append(int(out[2].sum()))
    # rounds went on
    assert unfinished[0] >= 10 and unfinished[-1] == at_once[2].sum() == 0, unfinished
    np.testing.assert_array_equal(out[0], at_once[0])
    for k in MODULI:
        np.testing.assert_allclose(out[1][k], at_once[1][k], rtol=1e-13, err_msg=k)
    np.testing.assert_allclose(out[3], at_once[3], rtol=1e-12, atol=1e-300)


def test_a_constant_float32_sample_has_no_spread():
    """numpy's float32 mean of 152 copies of 0.9 is one ulp off, so a float32 std gave a fixed k_p a
    standard error of 6e-8; the summary's must be 0, as for any constant."""
    from fitting._sampling.intervals import summarize

    rng = np.random.default_rng(0)
    samples = {
        "E_storage": rng.lognormal(np.log(3e7), 0.01, 152).astype(np.float32),
        "k_p": np.full(152, 0.9, np.float32),
    }
    out = summarize(samples, "bootstrap-cases", 152, 1.0)
    assert out.std_errors["k_p"] == 0.0
    assert out.std_errors["E_storage"] == pytest.approx(
        np.std(samples["E_storage"].astype(np.float64), ddof=1)
    )


@pytest.mark.slow
def test_a_posterior_without_degrees_of_freedom_says_its_noise_follows_the_prior():
    """One closed-form row of restitution and contact time without sigma columns, E' and tan_E
    sampled (k_p fixed): the likelihood's two values fix the two moduli exactly and leave nothing
    for the noise scales, which then follow their log-uniform prior, and so do the intervals. The
    posterior says so; with sigma columns it does not."""
    R, V = np.array([0.004]), np.array([0.8])
    m = 4 / 3 * np.pi * R**3 * 7800
    obs = closed_form_normal_observations(R, m, V)
    kw = dict(num_samples=30, num_warmup=10, chains=1, fix={"k_p": 1.2}, method=CF)
    for sigma, says in ((None, True), ({k: 0.01 * v for k, v in obs.items()}, False)):
        imp = fitting.Impacts.from_arrays(R, m, V, sigma=sigma, **obs)
        with pytest.warns(fitting.PosteriorWarning):
            post = fitting.sample_posterior(imp, **kw)
        noted = [w for w in post.diagnostics["warnings"] if "follow their prior" in w]
        assert bool(noted) is says, post.diagnostics["warnings"]
        assert not says or "restitution_sigma" in noted[0]
