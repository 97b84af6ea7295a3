"""The DEM export (fitting._dem): the JAX replica of the engines' Hertz-Mindlin law against the real
LAMMPS (its Python module, the dem extra) and LIGGGHTS (Debian's binary), against the law's own
closed-form limits, and the exported coefficients against the viscoimpact model in the real
engine."""

import dataclasses
import json
import math

import jax
import pytest
from helpers import cli_in_process, write_fit_json

import fitting
import viscoimpact_jax as vi
from fitting._dem import engines
from fitting._dem.export import export_dem
from fitting._dem.lines import input_lines
from fitting._dem.replica import EngineParameters, bounce

R, RHO = 0.005, 7800.0
M = 4.0 / 3.0 * math.pi * R**3 * RHO
LAW = EngineParameters(7.6e7, 0.3, 0.56, 0.74, 0.3, 1.58e7)
DT = 2e-7
# a sticking and a sliding bounce, backspin and topspin, and normal incidence
CASES = [(1.0, 0.5, 20.0), (0.6, 1.5, -40.0), (2.0, 0.2, 0.0), (1.0, 0.0, 0.0), (0.4, 0.8, 90.0)]


def _replica(p, v_n, v_t, spin, pair=False, liggghts=False):
    with jax.enable_x64(True):
        b = bounce(p, R, M, v_n, v_t, spin, DT, 100_000, pair=pair, liggghts=liggghts)
        return {k: float(v) for k, v in b._asdict().items()}


def _close(engine, replica, v_n, v_t, spin):
    """1e-3 on e_n, beta and the exit velocity and spin (relative to the incoming speed), and the
    contact time within one step (the engine counts the steps in contact)."""
    speed = math.hypot(v_n, v_t) + R * abs(spin)
    assert engine["restitution"] == pytest.approx(replica["restitution"], rel=1e-3)
    assert abs(engine["contact_time"] - replica["contact_time"]) <= DT * 1.001
    assert abs(engine["v_tangential_exit"] - replica["v_tangential_exit"]) <= 1e-3 * speed
    assert abs(engine["spin_exit"] - replica["spin_exit"]) * R <= 1e-3 * speed
    assert abs(engine["beta"] - replica["beta"]) <= 1e-3


@pytest.mark.parametrize("v_n, v_t, spin", CASES)
def test_replica_matches_lammps_on_a_wall(v_n, v_t, spin):
    got = engines.lammps_bounce(LAW, R, M, v_n, v_t, spin, DT, 20_000)
    _close(got, _replica(LAW, v_n, v_t, spin), v_n, v_t, spin)


def test_replica_matches_lammps_for_two_spheres_head_on():
    """Two equal spheres through pair_style granular, head on (an oblique pair's contact normal
    turns during the contact, which the replica's fixed normal does not follow)."""
    got = engines.lammps_bounce(LAW, R, M, 1.0, 0.0, 0.0, DT, 20_000, pair=True)
    _close(got, _replica(LAW, 1.0, 0.0, 0.0, pair=True), 1.0, 0.0, 0.0)


# the full tier: it needs Debian's liggghts binary, which .ci/run installs (README)
@pytest.mark.slow
@pytest.mark.parametrize("v_n, v_t", [(1.0, 0.5), (0.6, 1.5), (2.0, 0.0)])
def test_replica_matches_liggghts_on_a_wall(v_n, v_t):
    assert engines.liggghts_available(), "the liggghts binary (Debian's liggghts) is missing"
    law = LAW._replace(tangential_stiffness=float("nan"))
    got = engines.liggghts_bounce(law, R, M, v_n, v_t, 0.0, DT, 20_000)
    _close(got, _replica(law, v_n, v_t, 0.0, liggghts=True), v_n, v_t, 0.0)


def test_replica_normal_limits():
    """coeff_restitution gives the restitution e at every speed, and at e -> 1 the contact time
    tends to Hertz's elastic one, 2.8683 (m^2 / (R E*^2 v))^(1/5) (Johnson 1985, Eq. 11.24)."""
    for v in (0.1, 1.0, 5.0):
        assert _replica(LAW, v, 0.0, 0.0)["restitution"] == pytest.approx(0.56, rel=2e-4)
    elastic = LAW._replace(restitution=0.999999)
    E_star = LAW.youngs_modulus / (2 * (1 - LAW.poisson**2))
    hertz = 2.8683 * (M**2 / (R * E_star**2 * 1.0)) ** 0.2
    assert _replica(elastic, 1.0, 0.0, 0.0)["contact_time"] == pytest.approx(hertz, rel=1e-3)


MATERIAL = vi.Material(2.98e7, 4.48e6, 1.2e7, 2.79e6, math.sqrt(2.0))


@pytest.fixture(scope="module")
def exported():
    with jax.enable_x64(True):
        return export_dem(
            MATERIAL, radius=R, mass=M, speeds=[0.5, 1.0, 2.0], angles_deg=[0, 20, 40, 60]
        )


def test_export_matches_the_model_in_lammps(exported):
    """LAMMPS run with the exported coefficients agrees with the viscoimpact model within the
    mismatch the export reports (plus the 1e-3 of the replica's agreement with LAMMPS)."""
    x, worst = exported, {k: 0.0 for k in exported.mismatch}
    for i, v in enumerate(x.speeds):
        for j, a in enumerate(x.angles):
            v_n, v_t = v * math.cos(math.radians(a)), v * math.sin(math.radians(a))
            steps = int(3 * x.model["contact_time"][i, j] / x.dt)
            got = engines.lammps_bounce(x.parameters, R, M, v_n, v_t, 0.0, x.dt, steps)
            m = {k: x.model[k][i, j] for k in x.model}
            worst["restitution"] = max(
                worst["restitution"], abs(got["restitution"] / m["restitution"] - 1)
            )
            worst["contact_time"] = max(
                worst["contact_time"], abs(got["contact_time"] / m["contact_time"] - 1)
            )
            worst["v_tangential_exit"] = max(
                worst["v_tangential_exit"],
                abs(got["v_tangential_exit"] - m["v_tangential_exit"]) / v,
            )
            worst["spin_exit"] = max(
                worst["spin_exit"], R * abs(got["spin_exit"] - m["spin_exit"]) / v
            )
            worst["beta"] = max(worst["beta"], abs(got["beta"] - m["beta"]))
    for k, w in worst.items():
        assert w <= x.mismatch[k] + 1e-3, (k, w, x.mismatch[k])
    assert x.mismatch["restitution"] < 1e-3 and x.mismatch["contact_time"] < 1e-3


def test_export_states_what_the_engine_cannot_carry(exported):
    text = input_lines(exported)
    assert "pair_coeff * * hertz/material" in text and "fix wall all wall/gran granular" in text
    assert "tan_G" in text and "no sliding" in text and "mismatch" in text


@pytest.mark.slow
def test_a_rate_dependent_model_has_speed_dependent_restitution_reported():
    zener = vi.Zener(
        E_relaxed=2e8, E_unrelaxed=3.2e8, tau_E=1.2e-4, k_p=math.sqrt(2.0), tie_poisson=0.5
    )
    with jax.enable_x64(True):
        x = export_dem(zener, radius=0.01, mass=0.005, speeds=[0.5, 5.0], angles_deg=[0])
    assert any("varies over these speeds" in n for n in x.limitations)
    assert any("loading rate" in n for n in x.limitations)


@pytest.mark.slow
def test_cli_export_from_a_fit_json(tmp_path, monkeypatch, capsys):
    ranges = {
        "radius_m": [R, R, R],
        "mass_kg": [M, M, M],
        "speed_mps": [0.5, 1.0, 2.0],
        "angle_from_normal_deg": [10.0, 30.0, 60.0],
    }
    material = dataclasses.replace(MATERIAL, friction=0.4)
    path = write_fit_json(tmp_path / "fit.json", material, ranges)
    out = tmp_path / "export.json"
    rc, text, _ = cli_in_process(
        monkeypatch, capsys, "export", path, "--to", "liggghts", "--json", out
    )
    assert rc == 0
    assert "fix m4 all property/global coefficientFriction peratomtypepair 1 0.4" in text
    data = json.loads(out.read_text())
    assert data["engine"] == "liggghts" and data["parameters"]["friction"] == 0.4
    assert cli_in_process(monkeypatch, capsys, "export", str(path), "--speeds", "2:1")[0] == 2


def test_pair_scene_is_the_pair_s_impulse_law():
    """Two unequal solid spheres: a tangential impulse J_t (and the normal one) applied to each
    sphere by the rigid-body laws changes the contact points' relative sliding as it changes the
    effective sphere's of Scene.pair (R*, m*, omega* = (R1 w1 + R2 w2) / R*)."""
    R1, m1, R2, m2, w1, w2 = 0.004, 0.002, 0.007, 0.011, 30.0, -12.0
    s = vi.Scene.pair(R1, m1, R2, m2, 1.1, 0.6, w1, w2)
    u_pair = 0.6 - (R1 * w1 + R2 * w2)
    assert float(s.v_contact) == pytest.approx(u_pair, rel=1e-14)
    J = -0.3 * 1e-3  # a tangential impulse on sphere 1, the opposite on sphere 2 [N s]
    dv = J / m1 + J / m2
    dRw = R1 * (-R1 * J / (0.4 * m1 * R1**2)) + R2 * (-R2 * J / (0.4 * m2 * R2**2))
    I_eff = 0.4 * float(s.mass) * float(s.radius) ** 2
    assert dv == pytest.approx(J / float(s.mass), rel=1e-12)
    assert dRw == pytest.approx(float(s.radius) * (-float(s.radius) * J / I_eff), rel=1e-12)


@pytest.fixture(scope="module")
def pair_export():
    """Two equal spheres of radius R and mass M: the export at their effective sphere."""
    eff = vi.Scene.pair(R, M, R, M, 1.0)
    with jax.enable_x64(True):
        x = export_dem(
            MATERIAL,
            radius=float(eff.radius),
            mass=float(eff.mass),
            speeds=[0.5, 1.0, 2.0],
            angles_deg=[0, 10, 20],
        )
    return x, eff


@pytest.mark.slow
def test_two_spheres_head_on_in_lammps_match_the_model(pair_export):
    """A head-on collision of two equal spheres in LAMMPS (pair_style granular, the exported
    coefficients) against the viscoimpact model of its effective sphere (Scene.pair)."""
    x, _ = pair_export
    for i, v in enumerate(x.speeds):
        got = engines.lammps_bounce(x.parameters, R, M, v / 2, 0.0, 0.0, x.dt, 30_000, pair=True)
        m = {k: x.model[k][i, 0] for k in ("restitution", "contact_time")}
        assert got["restitution"] == pytest.approx(
            m["restitution"], rel=x.mismatch["restitution"] + 1e-3
        )
        assert abs(got["contact_time"] - m["contact_time"]) <= x.dt + m["contact_time"] * (
            x.mismatch["contact_time"] + 1e-3
        )


@pytest.mark.slow
def test_two_spheres_oblique_in_lammps_turn_their_contact_normal(pair_export):
    """Oblique, the pair's line of centres turns during the contact (by about v_t t_c / (2 R)),
    which the half-space model and its effective sphere leave out: LAMMPS's restitution stays
    within 1 %, beta within 0.03 of the model at 10 and 20 deg."""
    x, _ = pair_export
    for j in (1, 2):
        a = math.radians(x.angles[j])
        v_n, v_t = math.cos(a), math.sin(a)
        got = engines.lammps_bounce(
            x.parameters, R, M, v_n / 2, v_t / 2, 0.0, x.dt, 30_000, pair=True
        )
        assert got["restitution"] == pytest.approx(x.model["restitution"][1, j], rel=1e-2)
        assert abs(got["beta"] - x.model["beta"][1, j]) <= 0.03


def test_pair_columns_read_as_the_effective_sphere(tmp_path):
    path = tmp_path / "pairs.csv"
    path.write_text(
        "radius_m,mass_kg,radius_2_m,mass_2_kg,v_normal_mps,v_tangential_center_mps,spin_radps,"
        "spin_2_radps,restitution,beta\n0.004,0.002,0.007,0.011,1.1,0.6,30,-12,0.7,0.3\n"
    )
    imp = fitting.load_impacts(path)
    s = vi.Scene.pair(0.004, 0.002, 0.007, 0.011, 1.1, 0.6, 30.0, -12.0)
    for k in ("radius", "mass", "v_normal", "v_tangential", "spin"):
        assert getattr(imp, k)[0] == pytest.approx(float(getattr(s, k)), rel=1e-14), k
    bad = tmp_path / "bad.csv"
    bad.write_text(path.read_text().replace(",beta\n", ",spin_exit_radps\n"))
    with pytest.raises(fitting.DataError, match="two spheres"):
        fitting.load_impacts(bad)


def test_cli_export_of_a_no_slip_fit(tmp_path, monkeypatch, capsys):
    """The fast tier's export through the command line: a fit without friction (the default
    no-slip model) to LAMMPS lines, its JSON, and a bad range refused (exit 2)."""
    path = write_fit_json(tmp_path / "fit.json", MATERIAL)
    out = tmp_path / "export.json"
    argv = ["export", path, "--radius", R, "--mass", M, "--speeds", "0.5:2:2", "--angles", "0:40:2"]
    rc, text, _ = cli_in_process(monkeypatch, capsys, *argv, "--json", out)
    assert rc == 0 and "fix wall all wall/gran granular hertz/material" in text
    assert json.loads(out.read_text())["parameters"]["friction"] == 1000.0
    assert cli_in_process(monkeypatch, capsys, *argv[:-1], "90:10")[0] == 2
