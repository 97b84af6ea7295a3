"""viscoimpact simulate / sensitivity (subprocess): outputs, atomic writes, row/column errors, exit
codes."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from test_cli import run_cli

import viscoimpact_jax as vi

MAT = "E_storage=2e6,E_loss=4e5,G_storage=6.67e5,G_loss=1.33e5,k_p=1.4142"
MATERIAL = vi.Material(2e6, 4e5, 6.67e5, 1.33e5, 1.4142)


def _scenes_csv(path, n=25, seed=0):
    rng = np.random.default_rng(seed)
    df = pd.DataFrame(
        {
            "radius_m": rng.uniform(0.005, 0.02, n),
            "density_kgm3": 7800.0,
            "v_normal_mps": rng.uniform(0.1, 2, n),
            "v_tangential_mps": rng.uniform(0, 2, n),
        }
    )
    df.to_csv(path, index=False, sep=";")
    return df


@pytest.mark.slow
def test_simulate_streams_chunks_and_matches_the_library(tmp_path):
    src = tmp_path / "scenes.csv"
    df = _scenes_csv(src)
    out = tmp_path / "res.csv"
    p = run_cli(
        "simulate",
        str(src),
        "--material",
        MAT,
        "--out",
        str(out),
        "--outputs",
        "restitution,v_tangential_exit",
        "--chunk-rows",
        "10",
    )
    assert p.returncode == 0, p.stderr
    res = pd.read_csv(out)
    assert list(res.columns) == [
        "radius_m",
        "mass_kg",
        "v_normal_mps",
        "v_tangential_center_mps",
        "spin_radps",
        "restitution",
        "v_tangential_exit",
        "valid",
        "status",
    ]
    sc = vi.Scene.sphere(
        df.radius_m.to_numpy(), 7800.0, df.v_normal_mps.to_numpy(), df.v_tangential_mps.to_numpy()
    )
    r = vi.simulate(MATERIAL, sc, throw=False)
    np.testing.assert_allclose(res.v_tangential_exit, np.asarray(r.v_tangential_exit), rtol=1e-12)
    np.testing.assert_allclose(res.restitution, np.asarray(r.restitution), rtol=1e-12)
    assert len(res) == 25 and res.valid.all()
    assert not [f for f in tmp_path.iterdir() if f.name.startswith(".")]  # no temporary file left


@pytest.mark.slow
def test_simulate_bad_row_reports_row_and_column_and_keeps_old_output(tmp_path):
    src = tmp_path / "scenes.csv"
    rows = ["radius_m,mass_kg,v_normal_mps"] + ["0.01,0.03,1.0"] * 12 + ["0.01,0.03,-2"]
    src.write_text("\n".join(rows) + "\n")
    out = tmp_path / "res.csv"
    out.write_text("previous results\n")
    p = run_cli(
        "simulate", str(src), "--material", MAT, "--out", str(out), "--chunk-rows", "5", "--quiet"
    )
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert 'row 14, column "v_normal_mps": -2 must be > 0' in p.stderr
    assert out.read_text() == "previous results\n"  # atomic: the failed run did not touch it
    p = run_cli("simulate", str(src), "--material", MAT, "--out", str(src))
    assert p.returncode == 2 and "refusing to overwrite" in p.stderr


def test_simulate_material_from_fit_json_and_bad_material(tmp_path):
    src = tmp_path / "scenes.csv"
    _scenes_csv(src, n=3)
    js = tmp_path / "fit.json"
    js.write_text(
        json.dumps(
            {
                "parameters": dict(
                    E_storage=2e6, E_loss=4e5, G_storage=6.67e5, G_loss=1.33e5, k_p=1.4142
                )
            }
        )
    )
    out = tmp_path / "res.csv"
    assert (
        run_cli(
            "simulate", str(src), "--material", str(js), "--out", str(out), "--quiet"
        ).returncode
        == 0
    )
    p = run_cli("simulate", str(src), "--material", "E_storage=2e6,k_p=1", "--out", str(out))
    assert p.returncode == 2 and "missing E_loss" in p.stderr


def test_sensitivity_cli_table_and_json(tmp_path):
    js = tmp_path / "s.json"
    p = run_cli(
        "sensitivity",
        "--material",
        MAT,
        "--radius",
        "0.01",
        "--density",
        "7800",
        "--v-normal",
        "1",
        "--v-tangential",
        "1",
        "--json",
        str(js),
    )
    assert p.returncode == 0, p.stderr
    assert "elasticities" in p.stdout and "k_p" in p.stdout and "-0.4" in p.stdout
    data = json.loads(js.read_text())
    assert data["relative"] is True and data["outputs"] == [
        "restitution",
        "contact_time",
        "v_tangential_exit",
    ]
    assert abs(data["sensitivities"]["contact_time"]["k_p"][0] + 0.4) < 1e-12
    p = run_cli("sensitivity", "--material", MAT, "--radius", "0.01")
    assert p.returncode == 2 and "--v-normal" in p.stderr
