"""The lab's convention (docs/csv.md, "Signs"): the centre's velocities and the spin as measured, in
the Scene and in the CSV columns; the paper's V0y derived inside."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest

import fitting
import viscoimpact_jax as vi

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import scipy_model  # noqa: E402
from helpers import cli_in_process  # noqa: E402

MATERIAL = vi.Material(2e6, 4e5, 8e5, 2e5, math.sqrt(2.0))
R, M = 0.01, 0.0327


@pytest.mark.parametrize("method", [vi.ClosedForm(), vi.Similarity(), vi.Numerical()])
@pytest.mark.parametrize("v_t, spin", [(0.8, -60.0), (0.3, 45.0), (-0.5, 20.0), (0.0, 80.0)])
def test_angular_momentum_about_the_contact_point_is_conserved(method, v_t, spin):
    """The contact force acts at the contact point, so m R (v_t + (2/5) R omega) of a solid sphere
    is the same after the impact as before, with v_t the centre's velocity and omega the spin (rigid
    body mechanics, independent of the contact law)."""
    r = vi.simulate(MATERIAL, vi.Scene(R, M, 1.0, v_t, spin), method=method)
    before = v_t + 0.4 * R * spin
    after = float(r.v_tangential_exit) + 0.4 * R * float(r.spin_exit)
    assert after == pytest.approx(before, rel=1e-9, abs=1e-12)
    assert abs(float(r.v_tangential_exit) - v_t) > 1e-3  # the impact did change the motion


def test_a_spinning_impact_against_an_independent_integration():
    """A backspinning ball given as measured (the centre's v_t, the spin) against scipy's DOP853
    integration of Eqs. (25), (53), which converts to the paper's V0y = v_t - R omega itself."""
    scene = vi.Scene(R, M, 1.2, 0.9, -70.0)
    r = vi.simulate(MATERIAL, scene, method=vi.Numerical(rtol=1e-10, atol=1e-12))
    cf = vi.simulate(MATERIAL, scene, method=vi.ClosedForm())
    ref = scipy_model.integrate(MATERIAL, scene, float(cf.omega_x), float(cf.omega_s))
    assert float(r.v_tangential_exit) == pytest.approx(ref["v_tangential_exit"], rel=1e-7)
    assert float(r.spin_exit) == pytest.approx(ref["spin_exit"], rel=1e-7)
    assert float(r.restitution) == pytest.approx(ref["restitution"], rel=1e-8)


def test_the_paper_variables_give_the_same_impact():
    """Scene.paper(V0y) is the lab's Scene with v_t = V0y + R omega, and its v_contact is V0y."""
    lab = vi.Scene(R, M, 1.0, 0.9 + R * -70.0, -70.0)
    paper = vi.Scene.paper(R, M, 1.0, 0.9, -70.0)
    assert float(paper.v_tangential) == pytest.approx(float(lab.v_tangential), rel=1e-15)
    assert float(lab.v_contact) == pytest.approx(0.9, rel=1e-15)


@pytest.mark.parametrize(
    "kw", [dict(angle_from_normal_deg=30.0), dict(angle_from_surface_deg=60.0)]
)
def test_scene_from_speed_and_angle(kw):
    s = vi.Scene.from_speed(R, M, 2.0, **kw, spin=5.0)
    assert float(s.v_normal) == pytest.approx(2.0 * math.cos(math.radians(30.0)), rel=1e-6)
    assert float(s.v_tangential) == pytest.approx(1.0, rel=1e-6)
    with pytest.raises(ValueError, match="exactly one"):
        vi.Scene.from_speed(R, M, 2.0)


def _csv(path, header, rows):
    path.write_text(",".join(header) + "\n" + "\n".join(",".join(map(str, r)) for r in rows))
    return path


OBS = ("restitution", "contact_time_s")


def _impacts_file(tmp_path, name, velocity_header, velocity_rows):
    header = ["radius_m", "mass_kg", *velocity_header, *OBS]
    rows = [[R, M, *v, 0.7, 1e-3] for v in velocity_rows]
    return _csv(tmp_path / name, header, rows)


def test_old_tangential_column_with_spin_is_refused_and_read_under_the_paper_convention(tmp_path):
    """v_tangential_mps with a nonzero spin meant the paper's V0y: the lab's reader refuses it,
    naming the row and the new column; --convention paper reads it as V0y, the same impacts as the
    lab's column of centre velocities."""
    old = _impacts_file(
        tmp_path,
        "old.csv",
        ["v_normal_mps", "v_tangential_mps", "spin_radps"],
        [(1.0, 0.5, 0.0), (1.0, 0.9, -70.0)],
    )
    with pytest.raises(fitting.DataError) as err:
        fitting.load_impacts(old)
    for words in ("row 3", '"spin_radps"', "v_tangential_center_mps", "--convention paper"):
        assert words in str(err.value)
    lab = _impacts_file(
        tmp_path,
        "lab.csv",
        ["v_normal_mps", "v_tangential_center_mps", "spin_radps"],
        [(1.0, 0.5, 0.0), (1.0, 0.9 + R * -70.0, -70.0)],
    )
    a, b = fitting.load_impacts(old, convention="paper"), fitting.load_impacts(lab)
    np.testing.assert_allclose(a.v_tangential, b.v_tangential, rtol=1e-15)
    np.testing.assert_allclose(a.v_contact, [0.5, 0.9], rtol=1e-14)


def test_old_tangential_column_without_spin_reads_as_before(tmp_path):
    f = _impacts_file(
        tmp_path, "nospin.csv", ["v_normal_mps", "v_tangential_mps", "spin_radps"], [(1.0, 0.5, 0)]
    )
    assert fitting.load_impacts(f).v_tangential.tolist() == [0.5]


def test_cli_names_the_new_columns(tmp_path, monkeypatch, capsys):
    old = _impacts_file(
        tmp_path, "old.csv", ["v_normal_mps", "v_tangential_mps", "spin_radps"], [(1.0, 0.9, -70)]
    )
    rc, _, err = cli_in_process(monkeypatch, capsys, "fit", old, "--quiet")
    assert rc == 2
    assert "v_tangential_center_mps" in err and "--convention paper" in err


def test_speed_and_angle_columns(tmp_path):
    f = _impacts_file(
        tmp_path,
        "angles.csv",
        ["speed_mps", "angle_from_normal_deg", "spin_radps"],
        [(2.0, 30.0, 5.0), (1.0, 0.0, 0.0)],
    )
    imp = fitting.load_impacts(f)
    np.testing.assert_allclose(imp.v_normal, [math.sqrt(3.0), 1.0], rtol=1e-15)
    np.testing.assert_allclose(imp.v_tangential, [1.0, 0.0], rtol=1e-15, atol=1e-300)
    g = _impacts_file(
        tmp_path, "surface.csv", ["speed_mps", "angle_from_surface_deg"], [(2.0, 60.0)]
    )
    np.testing.assert_allclose(fitting.load_impacts(g).v_tangential, [1.0], rtol=1e-15)


@pytest.mark.parametrize(
    "header, row, words",
    [
        (["speed_mps", "angle_from_normal_deg"], (1.0, 95.0), ['row 2, column "angle_from_normal']),
        (["speed_mps", "v_normal_mps"], (1.0, 1.0), ['"speed_mps" and "v_normal_mps"']),
        (["speed_mps"], (1.0,), ["angle_from_normal_deg or angle_from_surface_deg"]),
        (["v_normal_mps", "angle_from_normal_deg"], (1.0, 3.0), ['needs "speed_mps"']),
        (
            ["v_normal_mps", "v_tangential_mps", "v_tangential_center_mps"],
            (1.0, 1.0, 1.0),
            ["give the same velocity"],
        ),
    ],
)
def test_velocity_column_errors(tmp_path, header, row, words):
    f = _impacts_file(tmp_path, "bad.csv", header, [row])
    with pytest.raises(fitting.DataError) as err:
        fitting.load_impacts(f)
    for w in words:
        assert w in str(err.value)
