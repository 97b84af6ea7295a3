"""The lab's oblique-impact observables (beta, the rebound angle, the centre's tangential
restitution): their definitions against Walton's law and rigid-body kinematics, `fit` taking them as
measurements, and `simulate` writing them."""

import math

import numpy as np
import pytest
from helpers import cli_in_process, write_fit_json
from lookalike import walton_rebound

import fitting
import viscoimpact_jax as vi
from fitting._dem.walton import walton_beta, walton_chart
from viscoimpact_jax._observables import lab_defined, lab_observable

R, RHO = 0.004, 7800.0
M = 4.0 / 3.0 * math.pi * R**3 * RHO
TRUTH = vi.Material(3e7, 4.5e6, 1.2e7, 3e6, math.sqrt(2.0))


def test_beta_of_walton_s_law_is_its_beta():
    """Walton's law (tests/lookalike.py, written from his paper) returns the exit velocity, spin
    and the beta it applied; lab_observable recovers that beta and the angle from them."""
    v_n, v_t, spin = np.full(5, 1.0), np.linspace(0.1, 3.0, 5), np.linspace(-30, 30, 5)
    v_out, w_out, b = walton_rebound(v_n, v_t, spin, R, 0.8, 0.3, 0.4)
    values = {"v_tangential_exit": v_out, "spin_exit": w_out, "restitution": np.full(5, 0.8)}
    got = lab_observable("beta", values, R, v_n, v_t, spin, xp=np)
    np.testing.assert_allclose(got, b, rtol=1e-12)
    angle = lab_observable("rebound_angle", values, R, v_n, v_t, spin, xp=np)
    np.testing.assert_allclose(np.tan(np.radians(angle)), v_out / (0.8 * v_n), rtol=1e-12)
    e_t = lab_observable("tangential_restitution", values, R, v_n, v_t, spin, xp=np)
    np.testing.assert_allclose(e_t, v_out / v_t, rtol=1e-12)


def test_undefined_where_the_denominator_is_zero():
    assert not bool(lab_defined("beta", R, 0.4, 0.4 / R, xp=np))  # rolling in: no sliding
    assert not bool(lab_defined("tangential_restitution", R, 0.0, 5.0, xp=np))
    assert bool(lab_defined("rebound_angle", R, 0.0, 0.0, xp=np))


def _lab_impacts(observed):
    theta = np.radians(np.linspace(10.0, 70.0, 12))
    speed = np.tile([0.8, 1.6], 6)
    scene = vi.Scene(R, M, speed * np.cos(theta), speed * np.sin(theta), 0.0)
    r = vi.simulate(TRUTH, scene, method=vi.Similarity())
    values = {
        k: np.asarray(getattr(r, k)) for k in ("restitution", "v_tangential_exit", "spin_exit")
    }
    n = theta.size
    v_n, v_t = np.asarray(scene.v_normal), np.asarray(scene.v_tangential)
    obs = {
        k: (
            np.asarray(getattr(r, k))
            if k in ("restitution", "contact_time")
            else np.asarray(lab_observable(k, values, R, v_n, v_t, 0.0, xp=np))
        )
        for k in observed
    }
    return fitting.Impacts.from_arrays(np.full(n, R), np.full(n, M), v_n, v_t, 0.0, **obs)


def test_fit_from_lab_observables_recovers_the_moduli():
    """Restitution, contact time, beta and the rebound angle of one sphere over speeds and angles
    (no exit velocity column), noise-free, k_p held at the truth: the four moduli come back."""
    imp = _lab_impacts(("restitution", "contact_time", "beta", "rebound_angle"))
    res = fitting.fit(imp, fix={"k_p": math.sqrt(2.0)}, init=dict(G_storage=4e6, G_loss=0.5e6))
    assert res.converged, res.status
    for name in ("E_storage", "E_loss", "G_storage", "G_loss"):
        assert res.parameters[name] == pytest.approx(getattr(TRUTH, name), rel=1e-4), name


def test_beta_column_where_undefined_is_an_error(tmp_path):
    path = tmp_path / "b.csv"
    path.write_text(
        "radius_m,mass_kg,v_normal_mps,v_tangential_center_mps,spin_radps,beta\n"
        f"{R},{M},1.0,0.5,0,0.3\n{R},{M},1.0,0.4,{0.4 / R},0.3\n"
    )
    with pytest.raises(fitting.DataError, match=r'row 3, column "beta": undefined'):
        fitting.load_impacts(path)


def test_simulate_writes_lab_observables_with_empty_cells_where_undefined(
    tmp_path, monkeypatch, capsys
):
    scenes = tmp_path / "s.csv"
    scenes.write_text(
        f"radius_m,mass_kg,v_normal_mps,v_tangential_center_mps\n{R},{M},1.0,0.5\n{R},{M},1.0,0.0\n"
    )
    out = tmp_path / "o.csv"
    material = "E_storage=3e7,E_loss=4.5e6,G_storage=1.2e7,G_loss=3e6,k_p=1.4142"
    argv = ["simulate", str(scenes), "--material", material, "--out", str(out), "--quiet"]
    assert (
        cli_in_process(
            monkeypatch, capsys, *argv, "--outputs", "restitution,beta,tangential_restitution"
        )[0]
        == 0
    )
    header, first, second = out.read_text().splitlines()
    assert header.split(",")[5:8] == ["restitution", "beta", "tangential_restitution"]
    assert first.split(",")[6] != "" and second.split(",")[6:8] == ["", ""]
    assert cli_in_process(monkeypatch, capsys, *argv, "--outputs", "betta")[0] == 2


def test_walton_curve_is_the_lookalike_law():
    """walton_beta(psi) = min(beta_0, 1/psi - 1) is the beta of Walton's impulse law as
    tests/lookalike.py writes it, with psi = 2 |u_in| / (7 mu (1 + e) v_n)."""
    v_n, v_t = np.full(6, 1.0), np.linspace(0.05, 4.0, 6)
    e, mu, beta_0 = 0.8, 0.25, 0.4
    _, _, b = walton_rebound(v_n, v_t, 0.0, R, e, mu, beta_0)
    psi = 2 * v_t / (7 * mu * (1 + e) * v_n)
    np.testing.assert_allclose(walton_beta(psi, beta_0), b, rtol=1e-12)


@pytest.mark.slow
def test_walton_chart_of_a_sliding_material_follows_the_impulse_law():
    """With Coulomb friction (the stick-slip method), the model's beta at large psi, where the
    contact slides all through, follows the rigid-body impulse law's 1/psi - 1."""
    m = vi.Material(3e7, 4.5e6, 1.2e7, 3e6, math.sqrt(2.0), friction=0.1)
    c = walton_chart(m, radius=R, mass=M, speed=1.0, angles_deg=[10, 65, 75, 80])
    assert c.friction == 0.1 and c.beta_0 == pytest.approx(c.beta_model[0], abs=1e-3)
    sliding = c.psi > 3.5
    assert sliding.sum() == 3
    np.testing.assert_allclose(c.beta_model[sliding], 1 / c.psi[sliding] - 1, atol=5e-3)


def test_cli_walton_prints_the_three_parameters(tmp_path, monkeypatch, capsys):
    path = write_fit_json(tmp_path / "fit.json", TRUTH)
    argv = ["walton", path, "--speed", "1", "--angles", "10:60:6", "--radius", R, "--mass", M]
    rc, out, _ = cli_in_process(monkeypatch, capsys, *argv)
    assert rc == 0
    assert "e_n    = 0.56" in out and "mu     = inf" in out and "beta_0 =" in out
    assert len([line for line in out.splitlines() if line.strip()[:2].isdigit()]) == 6
    rc, _, err = cli_in_process(monkeypatch, capsys, "walton", path, "--speed", "1")
    assert rc == 2 and "--radius" in err
