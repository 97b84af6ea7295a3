"""Honest verdicts: goodness of fit, the model's reach, validity in the loss and at the optimum,
exit code 4."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import scipy.integrate
import scipy.stats

import fitting
import viscoimpact_jax as vi
from fitting._compile.variants import for_values
from fitting._problem import loss as _loss
from fitting._report import goodness as _goodness
from fitting._uncertainty import covariance as _covariance

pytestmark = pytest.mark.filterwarnings("ignore::fitting.ClosedFormBiasWarning")


from helpers import cli_in_process as cli

# soft_impacts and noisy_normal_impacts (20 MPa, steel balls up to 3 m/s) reach max_compression /
# radius of 0.1-0.2, beyond the default deformation limit: their fits lift it
WIDE = dict(max_deformation=None)


def write_csv(path, columns: dict) -> None:
    names = list(columns)
    n = len(next(iter(columns.values())))
    rows = [",".join(names)]
    for i in range(n):
        rows.append(
            ",".join("" if np.isnan(columns[c][i]) else repr(float(columns[c][i])) for c in names)
        )
    path.write_text("\n".join(rows) + "\n")


# --- the statistics, against scipy
# ---------------------------------------------------------------------


def test_chi2_and_spearman_against_scipy():
    for chi2, dof in ((3.0, 5.0), (250.0, 200.0), (40.0, 10.5), (1e4, 30.0)):
        assert _goodness.chi2_sf(chi2, dof) == pytest.approx(
            scipy.stats.chi2.sf(chi2, dof), rel=1e-9, abs=1e-300
        )
    rng = np.random.default_rng(0)
    x = np.round(rng.uniform(0, 5, 40))  # ties
    for y in (rng.standard_normal(40), x + 0.5 * rng.standard_normal(40), -(x**3)):
        rho, p = _goodness.spearman(x, y)
        ref = scipy.stats.spearmanr(x, y)
        assert rho == pytest.approx(ref.statistic, abs=1e-12)
        assert p == pytest.approx(ref.pvalue, rel=1e-8, abs=1e-300)


# --- user case 1: a speed trend that constant moduli cannot follow
# ---------------------------------------


def drop_tests(tmp_path):
    """Drop tests of a solid polymer ball on a rigid target (made to show the failure): the
    restitution falls from 0.86 at 0.5 m/s to 0.80 at 6 m/s (sigma 0.003), two contact times
    measured (sigma 2 %)."""
    v = np.geomspace(0.5, 6.0, 24)
    rng = np.random.default_rng(5)
    e = 0.86 - 0.06 * np.log(v / 0.5) / np.log(12.0) + 0.003 * rng.standard_normal(v.size)
    R, rho = 0.02, 1150.0
    m = 4 / 3 * math.pi * R**3 * rho
    tau = np.full(v.size, np.nan)
    ref = vi.simulate(
        vi.Material(626e6, 19e6, 209e6, 20e6, math.sqrt(2.0)),
        vi.Scene(R, m, v[[0, -1]]),
        method=vi.ClosedForm(),
        tangential=False,
    )
    tau[[0, -1]] = np.asarray(ref.contact_time)
    csv = tmp_path / "drops.csv"
    write_csv(
        csv,
        {
            "radius_m": np.full(v.size, R),
            "mass_kg": np.full(v.size, m),
            "v_normal_mps": v,
            "v_tangential_mps": np.zeros(v.size),
            "restitution": e,
            "restitution_sigma": np.full(v.size, 0.003),
            "contact_time_s": tau,
            "contact_time_s_sigma": 0.02 * tau,
        },
    )
    return csv


def png_size(path):
    data = path.read_bytes()
    assert data[:4] == b"\x89PNG"
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


@pytest.mark.slow
def test_speed_trend_is_inadequate_exit_4(tmp_path, monkeypatch, capsys):
    import matplotlib

    csv, out, png = drop_tests(tmp_path), tmp_path / "fit.json", tmp_path / "fit.png"
    backend = matplotlib.get_backend()
    rc, stdout, _ = cli(monkeypatch, capsys, "fit", csv, "--quiet", "--json", out, "--plot", png)
    assert rc == 4, stdout
    assert "converged" in stdout and "does NOT describe the data" in stdout
    assert "restitution residuals (measured - predicted) fall with v_normal" in stdout
    assert "rate-dependent" in stdout  # a suggestion, not a promise
    data = json.loads(out.read_text())
    assert data["converged"] is True and data["adequate"] is False
    assert data["result"] in ("GRADIENT_BELOW_TOL", "STEP_BELOW_XTOL", "DECREASE_BELOW_FTOL")
    assert data["chi2_per_dof"] > 10 and data["p_value"] < 1e-3
    worst = min(data["goodness"]["trends"], key=lambda t: t["p_value"])
    assert (
        worst["observable"] == "restitution"
        and worst["covariate"] == "v_normal"
        and worst["rho"] < -0.9
    )
    # no tangential column: G' and G'' are structurally undetermined, and said so
    assert any("G' (G_storage): no observed column depends on it" in w for w in data["warnings"])
    # the plot: measured against predicted, then residuals against 3 conditions (4 rows of 3 in, 2
    # columns of 4)
    width, height = png_size(png)
    assert height / width == pytest.approx(12 / 8, rel=0.02)
    assert matplotlib.get_backend() == backend


# --- user case 2: a restitution the closed form cannot reach
# ----------------------------------------------


def soft_impacts(n=18, seed=2):
    rng = np.random.default_rng(seed)
    R = rng.uniform(0.004, 0.01, n)
    m = 4 / 3 * math.pi * R**3 * 7800
    V, Vy = rng.uniform(0.5, 3.0, n), rng.uniform(0.0, 2.0, n)
    r = vi.simulate(
        vi.Material(20e6, 5e6, 12e6, 6e6, 0.9), vi.Scene(R, m, V, Vy), method=vi.ClosedForm()
    )
    return R, m, V, Vy, np.asarray(r.restitution), np.asarray(r.contact_time), rng


def scaled_restitution_floor(contact_end):
    """Eq. (25) in Hertz units at tan_E = 1/3, integrated by scipy: (4/5) X'' + beta X' X^(1/2) +
    X^(3/2) = 0."""
    from viscoimpact_jax._method.similarity import similarity_parameter

    beta = float(similarity_parameter(np.float64(1.0 / 3.0)))

    def rhs(t, y):
        X = max(y[0], 0.0)
        return [y[1], -1.25 * (beta * y[1] * math.sqrt(X) + X**1.5)]

    def end(t, y):
        X = max(y[0], 0.0)
        return y[0] if contact_end == "overlap" else beta * y[1] * math.sqrt(X) + X**1.5

    end.terminal, end.direction = True, -1
    sol = scipy.integrate.solve_ivp(
        rhs,
        (0, 20),
        [1e-14, 1.0],
        method="DOP853",
        rtol=1e-12,
        atol=1e-14,
        events=end,
        first_step=1e-8,
    )
    # the force end: the first zero of the force after the maximum compression
    if contact_end == "force":
        assert sol.t_events[0].size
    return abs(sol.y_events[0][0][1])


@pytest.mark.parametrize("contact_end", ["overlap", "force"])
def test_restitution_floor_against_an_independent_integration(contact_end):
    assert vi.Similarity(contact_end=contact_end).restitution_floor() == pytest.approx(
        scaled_restitution_floor(contact_end), rel=1e-6
    )
    assert (
        vi.Numerical(contact_end=contact_end).restitution_floor()
        == vi.Similarity(contact_end=contact_end).restitution_floor()
    )
    near = vi.simulate(
        vi.Material(1e7, 1e7 / 3 * (1 - 1e-12), 3e6, 1e5, 1.0),
        vi.Scene(0.01, 0.03, 1.0),
        method=vi.ClosedForm(),
        tangential=False,
    )
    assert vi.ClosedForm().restitution_floor() == pytest.approx(float(near.restitution), rel=1e-9)


# --- validity in the loss and at the optimum
# --------------------------------------------------------------


def test_invalid_rows_contribute_the_wall_not_fillers():
    """A row too deep for q_xm > 0 (Eq. 57) at this material: its residuals are INVALID_RESIDUAL,
    whatever the filler prediction is."""
    R = np.array([0.01, 0.01])
    impacts = fitting.Impacts.from_arrays(
        R,
        4 / 3 * math.pi * R**3 * 7800,
        [1.0, 400.0],
        [1.0, 1.0],
        restitution=[0.7, 0.7],
        v_tangential_exit=[0.5, 0.5],
    )
    data = _loss.pack_data(impacts, ("restitution", "v_tangential_exit"))
    m = vi.Material(2e6, 4e5, 2e6 / 3, 1e5, math.sqrt(2.0))
    r = _loss.residuals(m, data, ("restitution", "v_tangential_exit"), vi.ClosedForm())
    assert [float(x[1]) for x in r] == [_loss.INVALID_RESIDUAL] * 2
    assert all(abs(float(x[0])) < 10 for x in r)


def test_rows_invalid_at_the_optimum_are_listed(tmp_path):
    """Only G'' is free: the too-deep row (v_normal = 400 m/s) stays invalid, is listed with its
    status, is left out of the residuals, and makes the fit inadequate."""
    R, m, V, Vy, e, tau, _ = soft_impacts(12, seed=4)
    truth = vi.Material(20e6, 5e6, 12e6, 6e6, 0.9)
    V = V.copy()
    V[5] = 400.0
    r = vi.simulate(truth, vi.Scene(R, m, V, Vy), method=vi.ClosedForm(), throw=False)
    impacts = fitting.Impacts.from_arrays(
        R, m, V, Vy, v_tangential_exit=np.asarray(r.v_tangential_exit)
    )
    res = fitting.fit(
        impacts,
        method=vi.ClosedForm(),
        fix=dict(E_storage=20e6, E_loss=5e6, G_storage=12e6, k_p=0.9),
        init=dict(E_storage=20e6, E_loss=5e6, G_storage=12e6, G_loss=2e6, k_p=0.9),
        **WIDE,
    )
    # an end point with an invalid row is never a plain convergence: exit 4, the row named
    assert res.result is fitting.FitStatus.INVALID_ROWS and not res.converged, res.status
    assert (
        res.status.startswith("not a fit: 1 of 12 rows invalid")
        and "DEFORMATION_TOO_LARGE" in res.status
    )
    assert [(i.index, i.status) for i in res.invalid_rows] == [(5, "DEFORMATION_TOO_LARGE")]
    assert np.isnan(res.residuals["v_tangential_exit"][5])
    assert res.parameters["G_loss"] == pytest.approx(6e6, rel=1e-6)
    assert res.adequate is False and "invalid at the optimum" in res.goodness.problems[0]
    from fitting.cli.fit import fit_exit_code

    assert fit_exit_code(res) == 4


# --- defects of the review
# ---------------------------------------------------------------------------------


@pytest.mark.slow
def test_fix_loss_modulus_zero_is_an_elastic_pair():
    """--fix E_loss=0 used to give E' = 0 / tan_E and a LinAlgError: now tan_E = 0, E' is fitted."""
    R, m, V, Vy, *_ = soft_impacts(10, seed=6)
    truth = vi.Material(20e6, 0.0, 12e6, 6e6, 0.9)
    r = vi.simulate(truth, vi.Scene(R, m, V, Vy), method=vi.ClosedForm())
    impacts = fitting.Impacts.from_arrays(
        R,
        m,
        V,
        Vy,
        contact_time=np.asarray(r.contact_time),
        v_tangential_exit=np.asarray(r.v_tangential_exit),
    )
    res = fitting.fit(
        impacts,
        method=vi.ClosedForm(),
        fix=dict(E_loss=0.0, k_p=0.9),
        globalize=False,
        init=dict(E_storage=15e6, E_loss=0.0, G_storage=9e6, G_loss=4e6, k_p=0.9),
        **WIDE,
    )
    assert res.converged, res.status
    assert res.parameters["E_loss"] == 0.0 and "E_loss" in res.fixed
    for k in ("E_storage", "G_storage", "G_loss"):
        assert res.parameters[k] == pytest.approx(getattr(truth, k), rel=1e-6), k


def noisy_normal_impacts(n=40):
    """Restitution with 0.2 % noise and contact times with 5 % (closed form, k_p = 0.9)."""
    rng = np.random.default_rng(8)
    R = rng.uniform(0.004, 0.01, n)
    m, V = 4 / 3 * math.pi * R**3 * 7800, rng.uniform(0.5, 3.0, n)
    r = vi.simulate(
        vi.Material(20e6, 2e6, 8e6, 1e6, 0.9),
        vi.Scene(R, m, V),
        method=vi.ClosedForm(),
        tangential=False,
    )
    e = np.asarray(r.restitution) * (1 + 0.002 * rng.standard_normal(n))
    tau = np.asarray(r.contact_time) * (1 + 0.05 * rng.standard_normal(n))
    return R, m, V, e, tau


def test_per_observable_noise_without_sigmas():
    """No sigma columns: the error bars match those of the same fit given the true sigmas, within 30
    % (one pooled variance for both observables cannot: their relative noise differs 25-fold)."""
    R, m, V, e, tau = noisy_normal_impacts()
    kw = dict(method=vi.ClosedForm(), fix={"k_p": 0.9}, **WIDE)
    bare = fitting.fit(fitting.Impacts.from_arrays(R, m, V, restitution=e, contact_time=tau), **kw)
    given = fitting.fit(
        fitting.Impacts.from_arrays(
            R,
            m,
            V,
            restitution=e,
            contact_time=tau,
            sigma=dict(restitution=0.002 * e, contact_time=0.05 * tau),
        ),
        **kw,
    )
    for k in ("E_storage", "E_loss"):
        assert bare.std_errors[k] / given.std_errors[k] == pytest.approx(1.0, abs=0.3), k
    assert bare.adequate is None and given.adequate is True


def test_unreachable_restitution_exits_4_unless_dropped(tmp_path, monkeypatch, capsys):
    """Restitution 0.40 is below (pi - 1)/(pi + 1) = 0.517, the closed form's floor at tan_E -> 1/3:
    the rows are named before the fit and make it exit 4; --drop-unreachable fits the rest (exit 0).
    (The 40 other rows are those of the test above, so the dropped fit reuses its compiled
    programs.)"""
    R, m, V, e, tau = noisy_normal_impacts()
    R, m, V, tau = (np.insert(a, [2, 7], a[[2, 7]]) for a in (R, m, V, tau))
    e = np.insert(e, [2, 7], 0.40)
    csv = tmp_path / "low.csv"
    write_csv(
        csv,
        {
            "radius_m": R,
            "mass_kg": m,
            "v_normal_mps": V,
            "restitution": e,
            "restitution_sigma": 0.002 * e,
            "contact_time_s": tau,
            "contact_time_s_sigma": 0.05 * tau,
        },
    )
    wide = ("--max-deformation", "none")
    rc, stdout, _ = cli(
        monkeypatch,
        capsys,
        "fit",
        csv,
        "--method",
        "closed-form",
        "--quiet",
        "--fix",
        "k_p=0.9",
        *wide,
    )
    assert rc == 4, stdout
    assert "unreachable rows: 2" in stdout and "row 4:" in stdout and "row 10:" in stdout
    assert "below 0.5171" in stdout
    png, out = tmp_path / "dropped.png", tmp_path / "dropped.json"
    rc, stdout, _ = cli(
        monkeypatch,
        capsys,
        "fit",
        csv,
        "--method",
        "closed-form",
        "--quiet",
        "--fix",
        "k_p=0.9",
        "--drop-unreachable",
        "--plot",
        png,
        "--json",
        out,
        *wide,
    )
    assert rc == 0, stdout
    assert "unreachable rows (dropped): 2" in stdout
    # the per-row arrays keep the CSV's rows (NaN at the dropped ones), so the plot lines them up
    # with the data
    assert png_size(png)[0] > 0
    res = fitting.fit(
        fitting.load_impacts(csv),
        method=vi.ClosedForm(),
        fix={"k_p": 0.9},
        drop_unreachable=True,
        **WIDE,
    )
    assert (
        res.predictions["restitution"].shape == (42,)
        and np.isnan(res.predictions["restitution"][[2, 8]]).all()
    )
    assert np.isfinite(res.predictions["restitution"][[0, 1, 3, 7, 9]]).all()


def test_covariance_never_raises_on_a_saturated_slot():
    """A logit at its bound moves no parameter (a zero column of d log p / dz): the slot still maps
    to one."""
    H = np.zeros((len(fitting.PARAMETERS), 3))
    H[0, 0] = 1.0  # log_E -> E' (and E'' with it)
    H[1, 0] = 1.0
    H[4, 2] = 1.0  # log_k_p; logit_tan_E (column 1) saturated
    assert _covariance.slot_parameters(H, ("log_E", "logit_tan_E", "log_k_p")) == [0, 1, 4]
    cov = _covariance.log_parameter_covariance(np.ones((4, 3)), np.ones(4), H)
    assert np.all(np.isfinite(cov))


@pytest.mark.slow
def test_final_k_p_outside_the_plausible_range_is_warned():
    R, m, V, Vy, *_ = soft_impacts(10, seed=9)
    truth = vi.Material(20e6, 3e6, 6e6, 2e6, 6.0)
    r = vi.simulate(truth, vi.Scene(R, m, V, Vy), method=vi.ClosedForm())
    impacts = fitting.Impacts.from_arrays(
        R,
        m,
        V,
        Vy,
        restitution=np.asarray(r.restitution),
        contact_time=np.asarray(r.contact_time),
        v_tangential_exit=np.asarray(r.v_tangential_exit),
        spin_exit=np.asarray(r.spin_exit),
    )
    # unbounded (bounds={"k_p": None}), the plausibility rule of the Globalization warns about k_p =
    # 6
    kw = dict(
        method=vi.ClosedForm(),
        globalize=False,
        fix=dict(G_storage=6e6),
        hold=False,
        init=dict(E_storage=25e6, E_loss=2e6, G_storage=6e6, G_loss=1e6, k_p=5.0),
        **WIDE,
    )
    res = fitting.fit(impacts, bounds={"k_p": None}, **kw)
    assert res.converged, res.status
    assert res.parameters["k_p"] == pytest.approx(6.0, rel=1e-5)
    assert any(
        "fitted k_p = 6 lies outside the plausible range" in w for w in res.identifiability.warnings
    )
    # the range is the Globalization's: widened, the same fit is not warned about
    wide = fitting.fit(
        impacts,
        bounds={"k_p": None},
        globalization=fitting.Globalization(k_p_range=(0.5, 8.0)),
        **kw,
    )
    assert not any("plausible range" in w for w in wide.identifiability.warnings)
    # by default k_p is bounded to 0.5-4 through the transform: the fit stops at the bound and says
    # so
    bounded = fitting.fit(impacts, **kw)
    assert bounded.parameters["k_p"] == pytest.approx(4.0, rel=1e-3) and "k_p" in bounded.at_bound
    assert any("sits at its bound 4" in w for w in bounded.identifiability.warnings)


def test_globalization_is_validated():
    for bad in (
        dict(k_p_range=(4.0, 0.5)),
        dict(tan_G_grid=(0.1, 1.0)),
        dict(g_points=0),
        dict(runaway=0.0),
    ):
        with pytest.raises(ValueError, match="Globalization needs"):
            fitting.Globalization(**bad)
    for bad in (dict(lead_candidates=0), dict(grid_method="closed-form")):
        with pytest.raises(ValueError, match="Globalization needs"):
            fitting.Globalization(**bad)
    g = fitting.Globalization(k_p_range=(1.0, 2.0), k_p_points=3)
    np.testing.assert_allclose(g.k_p_grid, [1.0, 2**0.5, 2.0])


def test_the_grid_screens_with_the_closed_form_unless_the_fit_slides():
    """The grid's losses come from Globalization.grid_method (the closed form) for a no-slip fit,
    and from the fit's own method (its values variant) where grid_method is None or the friction is
    finite or fitted."""
    from fitting._problem.transforms import Parameterization

    sim, g = vi.Similarity(), fitting.Globalization()
    no_slip = Parameterization.build({"k_p": 1.2})
    assert g.screening_method(sim, no_slip) == vi.ClosedForm()
    assert fitting.Globalization(grid_method=None).screening_method(sim, no_slip) == for_values(sim)
    for param in (
        Parameterization.build({"friction": 0.3}),
        Parameterization.build(None, fit_friction=True),
    ):
        assert g.screening_method(vi.Numerical(), param) == for_values(vi.Numerical())


def test_with_k_p_fixed_the_grid_proposes_its_local_minima_along_g_first():
    """Beyond lead_candidates values of the lead axis, the per-value bests that are local minima
    along the axis come first, by loss, then the others by loss; up to it, every value's best, in
    the axis' order."""
    from fitting._fit.globalization import _lead_candidates

    # 6 values of the axis, two grid points each; the bests: 3 (point 1), 2 (3), 1 (5), 7 (6), 0.5
    # (8), 9 (10)
    L = np.array([[5.0, 3, 4, 2, 6, 1, 7, 8, 0.5, 9, 9, 9]])
    values = np.repeat(np.arange(6), 2)
    # local minima: 1 (point 5, between 2 and 7) and 0.5 (point 8, between 7 and 9); then 2 (point
    # 3)
    assert _lead_candidates(L, values, 3).tolist() == [[8, 5, 3]]
    assert _lead_candidates(L, values, 6).tolist() == [[1, 3, 5, 6, 8, 10]]


def test_unknown_columns_are_warned_with_a_suggestion(tmp_path):
    csv = tmp_path / "typo.csv"
    csv.write_text(
        "radius_m,mass_kg,v_normal_mps,v_tangential_mps,restituton,contact_time_s\n0.01,0.03,1,0,0.7,1e-3\n"
    )
    with pytest.warns(
        fitting.UnknownColumnWarning, match='"restituton" is not used; did you mean "restitution"'
    ):
        impacts = fitting.load_impacts(csv)
    assert impacts.observables == ("contact_time",)


def test_domain_error_messages_have_no_nan():
    """sensitivity and trajectory have no Rebound to quote x_m / R from: the message gives the bound
    only."""
    m, s = vi.Material(1e3, 100.0, 300.0, 10.0, 1.0), vi.Scene(0.01, 0.03, 30.0)
    for call in (lambda: vi.sensitivity(m, s), lambda: vi.trajectory(m, s, 0.0)):
        with pytest.raises(vi.DomainError, match="x_m / R") as err:
            call()
        assert "nan" not in str(err.value)


def test_simulate_batch_broadcasts_a_length_one_field():
    n = 7
    R = np.linspace(0.005, 0.01, n)
    scenes = vi.Scene(R, 4 / 3 * math.pi * R**3 * 7800, np.ones(n), np.ones(n))
    ref = vi.simulate_batch(vi.Material(2e6, 4e5, 6e5, 1e5, 1.4), scenes, chunk_size=3)
    one = vi.simulate_batch(vi.Material(np.array([2e6]), 4e5, 6e5, 1e5, 1.4), scenes, chunk_size=3)
    for k in ("restitution", "contact_time", "v_tangential_exit"):
        np.testing.assert_array_equal(one[k], ref[k])


def test_plots_leave_the_matplotlib_backend_alone(tmp_path):
    import matplotlib

    from viscoimpact_jax import _example

    before = matplotlib.get_backend()
    material, scene = _example.paper_example()
    _example.plot_figure3(material, scene, vi.simulate(material, scene), tmp_path / "f.png")
    assert matplotlib.get_backend() == before
    assert (tmp_path / "f.png").read_bytes()[:4] == b"\x89PNG"


def test_spin_convention_initial_velocity():
    """y'(0) = V0y + R omega_zi (the paper's convention after Eq. 10), y_s'(0) = V0y, y_phi'(0) = R
    omega_zi; in the lab's convention y'(0) is the centre's velocity, and V0y = v_t - R omega."""
    m, s = (
        vi.Material(2e6, 4e5, 2e6 / 3, 1e5, math.sqrt(2.0)),
        vi.Scene.paper(0.01, 0.0327, 1.0, 0.7, -40.0),
    )
    tr = vi.trajectory(m, s, 0.0, method=vi.ClosedForm())
    assert float(s.v_tangential) == pytest.approx(0.7 + 0.01 * -40.0, rel=1e-15)
    lab = vi.trajectory(m, vi.Scene(0.01, 0.0327, 1.0, 0.3, -40.0), 0.0, method=vi.ClosedForm())
    assert float(lab.y_dot) == pytest.approx(0.3, rel=1e-12)
    assert float(lab.y_s_dot) == pytest.approx(0.3 + 0.01 * 40.0, rel=1e-12)
    assert float(tr.y_dot) == pytest.approx(0.7 + 0.01 * -40.0, rel=1e-12)
    assert float(tr.y_s_dot) == pytest.approx(0.7, rel=1e-12)
    assert float(tr.y_phi_dot) == pytest.approx(0.01 * -40.0, rel=1e-12)


# --- the JSON round trip, and the simulate command
# ---------------------------------------------------------


@pytest.mark.slow
def test_fit_json_is_complete_and_reproduces_the_predictions(tmp_path, monkeypatch, capsys):
    """k_h fixed at 0.5: the JSON lists it under parameters and fixed, names the method, and
    `simulate` and `sensitivity --material fit.json` (which take the fit's method from it) reproduce
    the fit's predictions."""
    R, m, V, Vy, *_ = soft_impacts(10, seed=3)
    truth = vi.Material(20e6, 5e6, 12e6, 6e6, 0.9, 0.5)
    r = vi.simulate(truth, vi.Scene(R, m, V, Vy), method=vi.ClosedForm())
    obs = {
        "restitution": np.asarray(r.restitution),
        "contact_time_s": np.asarray(r.contact_time),
        "v_tangential_exit_mps": np.asarray(r.v_tangential_exit),
    }
    csv = tmp_path / "impacts.csv"
    write_csv(csv, {"radius_m": R, "mass_kg": m, "v_normal_mps": V, "v_tangential_mps": Vy, **obs})
    res = fitting.fit(
        fitting.load_impacts(csv),
        method=vi.ClosedForm(),
        fix={"k_h": 0.5, "k_p": 0.9},
        globalize=False,
        init=dict(E_storage=25e6, E_loss=4e6, G_storage=10e6, G_loss=5e6, k_p=0.9),
        **WIDE,
    )
    assert res.converged, res.status
    from viscoimpact_jax._io import atomic_write_json

    atomic_write_json(tmp_path / "fit.json", res.to_json())
    data = json.loads((tmp_path / "fit.json").read_text())
    assert data["parameters"]["k_h"] == 0.5 and set(data["fixed"]) == {"k_h", "k_p"}
    assert data["method"] == {"name": "ClosedForm", "options": {"slip_check": True}}
    assert data["optimizer"]["name"] == "LevenbergMarquardt" and data["version"] == vi.__version__
    assert data["observables"] == ["restitution", "contact_time", "v_tangential_exit"]
    for key in ("chi2", "dof", "chi2_per_dof", "p_value", "adequate", "invalid_rows"):
        assert key in data
    rc, _, err = cli(
        monkeypatch,
        capsys,
        "simulate",
        csv,
        "--material",
        tmp_path / "fit.json",
        "--out",
        tmp_path / "sim.csv",
        "--outputs",
        "restitution,contact_time,v_tangential_exit",
        "--quiet",
    )
    assert rc == 0, err
    import pandas as pd

    sim = pd.read_csv(tmp_path / "sim.csv")
    for o in ("restitution", "contact_time", "v_tangential_exit"):
        np.testing.assert_allclose(sim[o], res.predictions[o], rtol=1e-10, atol=0)
    rc, _, err = cli(
        monkeypatch,
        capsys,
        "sensitivity",
        "--material",
        tmp_path / "fit.json",
        "--scenes",
        csv,
        "--outputs",
        "v_tangential_exit",
        "--json",
        tmp_path / "s.json",
    )
    assert rc == 0, err
    values = json.loads((tmp_path / "s.json").read_text())["values"]["v_tangential_exit"]
    np.testing.assert_allclose(values, res.predictions["v_tangential_exit"], rtol=1e-10, atol=0)


def test_simulate_counts_invalid_rows_strict_progress_and_umask(tmp_path, monkeypatch, capsys):
    import os

    n = 9
    R = np.full(n, 0.01)
    V = np.linspace(0.5, 2.0, n)
    V[[3, 6]] = 400.0  # too deep: q_xm <= 0 (Eq. 57)
    csv = tmp_path / "scenes.csv"
    write_csv(
        csv,
        {
            "radius_m": R,
            "density_kgm3": np.full(n, 7800.0),
            "v_normal_mps": V,
            "v_tangential_mps": np.ones(n),
        },
    )
    material = "E_storage=2e6,E_loss=4e5,G_storage=6.7e5,G_loss=1.3e5,k_p=1.414"
    old = os.umask(0o027)
    try:
        rc, _, err = cli(
            monkeypatch,
            capsys,
            "simulate",
            csv,
            "--material",
            material,
            "--out",
            tmp_path / "o.csv",
            "--chunk-rows",
            3,
        )
    finally:
        os.umask(old)
    assert rc == 0
    assert "2 of 9 scenes are invalid (DEFORMATION_TOO_LARGE: 2; rows 5, 8)" in err
    # the bar moves with the chunks
    assert " 33% 3 of 9 scenes" in err and "100% 9 of 9 scenes" in err
    assert (tmp_path / "o.csv").stat().st_mode & 0o777 == 0o640
    rc, _, err = cli(
        monkeypatch,
        capsys,
        "simulate",
        csv,
        "--material",
        material,
        "--out",
        tmp_path / "o.csv",
        "--strict",
        "--quiet",
    )
    assert rc == 4 and "error: 2 of 9 scenes are invalid" in err
    rc, _, err = cli(
        monkeypatch,
        capsys,
        "simulate",
        csv,
        "--material",
        material.replace("E_loss=4e5", "E_loss=1.5e6"),
        "--out",
        tmp_path / "o2.csv",
        "--quiet",
    )
    assert rc == 2 and "tan_E = E_loss / E_storage = 0.75" in err and "< 1/3" in err
    assert not (tmp_path / "o2.csv").exists()


def test_exit_codes_bad_input_solver_failure_and_bugs(monkeypatch, capsys):
    """Only input errors are exit 2; a solver failure is one line and exit 4; any other ValueError
    (a LinAlgError, a shape error) is a bug and keeps its traceback."""
    import argparse

    import fitting.cli as cli_module

    def failing(exc):
        def build_parser():
            parser = argparse.ArgumentParser()
            parser.set_defaults(func=lambda args: (_ for _ in ()).throw(exc))
            return parser

        return build_parser

    monkeypatch.setenv("VISCOIMPACT_CACHE_DIR", "off")
    for exc, rc in (
        (fitting.DataError('f.csv: row 3, column "x": bad'), 2),
        (vi.DomainError("tan_E"), 2),
        (vi.SolverError("NO_SEPARATION"), 4),
    ):
        monkeypatch.setattr(cli_module, "build_parser", failing(exc))
        assert cli_module.main([]) == rc
        assert capsys.readouterr().err.count("\n") == 1
    monkeypatch.setattr(
        cli_module, "build_parser", failing(np.linalg.LinAlgError("SVD did not converge"))
    )
    with pytest.raises(np.linalg.LinAlgError):
        cli_module.main([])


# --- statuses, flags and warnings that were never exercised
# -----------------------------------------------


def test_resonance_status_in_the_closed_form_and_the_fit_loss():
    """G'' = 0 and omega_0s = omega_x: Eqs. (66), (67) divide by zero; RESONANCE, not a NaN. G' is
    found from omega_0s ~ G'^(1/2) (Eq. 82) at G' = 1 Pa."""
    s = vi.Scene(0.01, 0.0327, 1.0, 1.0)
    unit = vi.simulate(vi.Material(2e6, 4e5, 1.0, 0.0, 1.4), s, method=vi.ClosedForm(), throw=False)
    G = float((unit.omega_x / unit.omega_0s) ** 2)
    m = vi.Material(2e6, 4e5, G, 0.0, 1.4)
    r = vi.simulate(m, s, method=vi.ClosedForm(), throw=False)
    assert int(r.status) == vi.Status.RESONANCE and not bool(r.valid)
    assert np.isfinite(float(r.v_tangential_exit))
    with pytest.raises(vi.DomainError, match="RESONANCE"):
        vi.simulate(m, s, method=vi.ClosedForm())
    impacts = fitting.Impacts.from_arrays(0.01, 0.0327, 1.0, 1.0, v_tangential_exit=0.5)
    data = _loss.pack_data(impacts, ("v_tangential_exit",))
    found = set()
    # the fit's factored closed form rounds omega_0s / omega_x its own way
    for ulps in range(-4, 5):
        mu = vi.Material(2e6, 4e5, G * (1 + ulps * 2.2e-16), 0.0, 1.4)
        found.add(int(_loss.statuses(mu, data, ("v_tangential_exit",), vi.ClosedForm())[1][0]))
    assert int(vi.Status.RESONANCE) in found


def test_runaway_flag_and_its_status():
    from fitting._compile.programs import ran_off
    from fitting._fit import _status_text
    from fitting._problem.transforms import Parameterization

    RUNAWAY = fitting.Globalization().runaway
    # slots log_E, logit_tan_E, log_G, logit_tan_G, log_k_p
    param = Parameterization.build({}, None)
    z0 = np.zeros((1, 5))
    assert not ran_off(z0 + RUNAWAY * 0.9, z0, param, RUNAWAY).any()
    # log G' ran off
    assert ran_off(z0 + np.array([0, 0, RUNAWAY + 1, 0, 0]), z0, param, RUNAWAY).all()
    # a logit may saturate
    assert not ran_off(z0 + np.array([0, RUNAWAY + 1, 0, 0, 0]), z0, param, RUNAWAY).any()
    run = {
        "loss": np.array([np.inf]),
        "runaway": np.array([True]),
        "converged": np.array([False]),
        "steps": np.array([7]),
        "gnorm": np.array([1.0]),
    }
    result, text = _status_text(run, 0, 1e-10, 500, RUNAWAY)
    assert result is fitting.FitStatus.RAN_OFF and not result.converged
    assert "ran off along an undetermined direction" in text


def test_passed_over_implausible_k_p_is_warned():
    from fitting._fit import _k_p_warnings

    run = {"implausible": np.array([[0.40, 0.21, 0.44]])}
    (text,) = _k_p_warnings(run, 0, {"k_p": 1.3}, True, fitting.Globalization())
    assert (
        "lower loss (0.4 against 0.44" in text and "k_p = 0.21" in text and "was not chosen" in text
    )


def _csv_of(path, sc, obs, sig=None):
    R, m, V, Vy, w = sc
    cols = {
        "radius_m": R,
        "mass_kg": m,
        "v_normal_mps": V,
        "v_tangential_center_mps": Vy,
        "spin_radps": w,
    }
    names = {
        "restitution": "restitution",
        "contact_time": "contact_time_s",
        "v_tangential_exit": "v_tangential_exit_mps",
        "spin_exit": "spin_exit_radps",
    }
    for k, v in obs.items():
        cols[names[k]] = v
        if sig is not None:
            cols[names[k] + "_sigma"] = sig[k]
    write_csv(path, cols)
    return path


@pytest.mark.slow
def test_cli_tie_poisson_and_starts(tmp_path, monkeypatch, capsys):
    """--tie-poisson and --starts reach fit(): the CLI's answer equals the library's on the data of
    tests/test_fit.py, with the default optimizer (Levenberg-Marquardt: a third of L-BFGS's compile
    time)."""
    from test_fit import _noisy, fit_cf, truth_observations

    sc, obs = truth_observations(vi.Material.from_poisson(30e6, 0.15, 0.5, 0.25, math.sqrt(2.0)))
    csv, out = _csv_of(tmp_path / "tied.csv", sc, obs), tmp_path / "tied.json"
    # test_fit's scenes reach max_compression / radius = 0.12, its fits run unbounded and hold
    # nothing (AS_FITTED)
    as_fitted = ("--max-deformation", "none", "--bounds", "k_p=none", "--no-hold")
    rc, stdout, err = cli(
        monkeypatch,
        capsys,
        "fit",
        csv,
        "--method",
        "closed-form",
        "--tie-poisson",
        0.5,
        "--quiet",
        "--json",
        out,
        *as_fitted,
    )
    assert rc == 0, stdout + err
    p = json.loads(out.read_text())["parameters"]
    assert p["G_storage"] == pytest.approx(p["E_storage"] / 3, rel=1e-12)
    assert p["E_storage"] == pytest.approx(30e6, rel=1e-6)

    sc, obs = truth_observations()
    noisy, sig = _noisy(obs, np.random.default_rng(7))
    csv = _csv_of(tmp_path / "multi.csv", sc, noisy, sig)
    rc, stdout, err = cli(
        monkeypatch,
        capsys,
        "fit",
        csv,
        "--method",
        "closed-form",
        "--starts",
        20,
        "--quiet",
        "--json",
        out,
        *as_fitted,
    )
    assert rc in (0, 4), stdout + err
    ref = fit_cf(
        fitting.Impacts.from_arrays(*sc, sigma=sig, **noisy),
        n_starts=20,
        seed=0,
        optimizer=fitting.LevenbergMarquardt(),
    )
    for k, v in json.loads(out.read_text())["parameters"].items():
        if k == "friction":  # inf, the no-slip default, is written as null
            assert v is None and "friction" not in ref.parameters
            continue
        assert v == pytest.approx(ref.parameters[k] if k != "k_h" else 1.0, rel=1e-9), k


def test_no_separation_status_and_solver_error(monkeypatch):
    """A Sundman-time window shorter than the contact (it ends near theta = 2): NO_SEPARATION under
    throw=False, a one-line SolverError when eager. (Inside the domain the contact always ends
    within the default window of 50, so the window is shortened here; a method option no other test
    uses keeps the compiled program fresh.)"""
    from viscoimpact_jax._method import nonlinear as _ode

    monkeypatch.setattr(_ode, "THETA_WINDOW", 0.5)
    method = vi.Numerical(max_steps=777)
    m, s = vi.Material(2e6, 4e5, 2e6 / 3, 1e5, 1.4), vi.Scene(0.01, 0.0327, 1.0)
    r = vi.simulate(m, s, method=method, tangential=False, throw=False)
    assert int(r.status) == vi.Status.NO_SEPARATION and not bool(r.valid)
    with pytest.raises(vi.SolverError, match="NO_SEPARATION"):
        vi.simulate(m, s, method=method, tangential=False)


def test_fixed_shear_loss_zero_is_an_elastic_pair():
    from fitting._problem.transforms import Parameterization

    param = Parameterization.build({"G_loss": 0.0}, None)
    assert "logit_tan_G" not in param.free and "log_G" in param.free
    z = np.array([math.log(2e6), 0.0, math.log(7e5), math.log(1.2)])
    p = param.parameters(z, {s: 0.0 for s in fitting._problem.transforms.SLOTS})
    assert float(p["G_loss"]) == 0.0 and float(p["G_storage"]) == pytest.approx(7e5)


def test_fit_help_states_the_exit_codes(monkeypatch, capsys):
    from fitting.cli import main

    with pytest.raises(SystemExit):
        main(["fit", "--help"])
    text = capsys.readouterr().out
    for line in (
        "0  converged",
        "2  bad input",
        "3  not converged",
        "4  converged, but the model does not",
    ):
        assert line in text


@pytest.mark.slow
def test_cli_method_numerical(tmp_path, monkeypatch, capsys):
    """--method numerical reaches fit(): 4 normal impacts made by the numerical method itself, k_p
    fixed: E' and E'' recovered, adequate (the rows have sigmas)."""
    R = np.array([0.004, 0.006, 0.008, 0.01])
    m, V = 4 / 3 * math.pi * R**3 * 7800, np.array([0.5, 1.0, 1.5, 2.0])
    method = vi.Numerical(rtol=1e-10, atol=1e-13)
    r = vi.simulate(
        vi.Material(5e6, 0.6e6, 1.6e6, 0.5e6, 1.2),
        vi.Scene(R, m, V),
        method=method,
        tangential=False,
    )
    e, tau = np.asarray(r.restitution), np.asarray(r.contact_time)
    csv, out = tmp_path / "num.csv", tmp_path / "num.json"
    write_csv(
        csv,
        {
            "radius_m": R,
            "mass_kg": m,
            "v_normal_mps": V,
            "restitution": e,
            "restitution_sigma": 1e-3 * e,
            "contact_time_s": tau,
            "contact_time_s_sigma": 1e-3 * tau,
        },
    )
    rc, stdout, err = cli(
        monkeypatch,
        capsys,
        "fit",
        csv,
        "--method",
        "numerical",
        "--fix",
        "k_p=1.2",
        "--quiet",
        "--json",
        out,
        "--max-deformation",
        "none",
    )  # 5 MPa at 2 m/s: x_m / R = 0.2
    assert rc == 0, stdout + err
    data = json.loads(out.read_text())
    assert data["method"]["name"] == "Numerical" and data["adequate"] is True
    assert data["parameters"]["E_storage"] == pytest.approx(5e6, rel=1e-4)
    assert data["parameters"]["E_loss"] == pytest.approx(0.6e6, rel=1e-4)


def test_rounding_level_residuals_get_no_trend_test():
    """Residuals that rise perfectly with v_normal are a trend at 1e-3 and rounding at 1e-15 (a
    noise-free fit)."""
    v = np.linspace(0.5, 3.0, 30)
    covs = {
        "v_normal": v,
        "incidence_angle": np.linspace(1.0, 60.0, 30),
        "radius": np.full(30, 0.01),
    }
    for size, flagged in ((1e-3, True), (1e-15, False)):
        g = _goodness.assess(
            {"restitution": size * (v - v.mean())}, {"restitution": False}, 2, covs
        )
        assert (g.adequate is False) == flagged and (len(g.trends) > 0) == flagged, size
