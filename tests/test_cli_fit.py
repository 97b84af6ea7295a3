"""viscoimpact fit: exit codes (subprocess), JSON keys, the input file is never overwritten."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from test_cli import CACHE_DIR, ROOT, run_cli


@pytest.mark.slow
def test_fit_bundled_data_exit_0_json_plot(tmp_path):
    """The main job with its defaults (Similarity, Levenberg-Marquardt) on data of the nonlinear
    equations."""
    out, png = tmp_path / "fit.json", tmp_path / "fit.png"
    p = run_cli("fit", "data/impacts.csv", "--json", str(out), "--plot", str(png), "--quiet")
    assert p.returncode == 0, p.stderr
    assert "determined" in p.stdout and "E_storage" in p.stdout
    data = json.loads(out.read_text())
    for key in ("parameters", "std_errors", "determined", "converged", "loss", "n_rows"):
        assert key in data
    assert data["n_rows"] == 60 and data["converged"] is True
    # k_p trades against the moduli along a direction the data leave loose (a factor 7.6 at 1
    # sigma): it is held at the default sqrt(2), marked so, with no standard error; the moduli are
    # then determined, and the truth of data/make_impacts.py lies within 3 standard errors of each
    truth = dict(E_storage=30e6, E_loss=4.5e6, G_storage=12e6, G_loss=3e6)
    assert set(data["held"]) == {"k_p"} and abs(data["held"]["k_p"]["value"] - 2**0.5) < 1e-12
    assert data["std_errors"]["k_p"] is None and "held: the default k_p = sqrt(2)" in p.stdout
    for k, v in truth.items():
        assert abs(data["parameters"][k] - v) < 3 * data["std_errors"][k], k
        assert data["std_errors"][k] < 0.5 * v and data["determined"][k], k
    assert not data["weakly_determined"]
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert "warning" not in p.stderr
    # a second run loads the programs the first stored (fitting._compile.stored) and must give the
    # same fit; it stores none of its own: a program fed by a loaded one's results gets the same key
    # (no weak types there)
    stored = set((Path(CACHE_DIR) / "programs").glob("*.jax"))
    assert stored
    again = tmp_path / "again.json"
    p = run_cli("fit", "data/impacts.csv", "--json", str(again), "--quiet")
    assert p.returncode == 0, p.stderr
    assert set((Path(CACHE_DIR) / "programs").glob("*.jax")) == stored
    second = json.loads(again.read_text())
    for key in ("parameters", "std_errors", "loss", "chi2", "n_steps"):
        assert second[key] == data[key], key


@pytest.mark.slow
def test_fit_closed_form_warns_in_one_line(tmp_path):
    """--method closed-form: exit 0, and one warning line naming the bias (--optimizer lbfgs:
    test_fit_not_converged)."""
    out = tmp_path / "fit.json"
    p = run_cli("fit", "data/impacts.csv", "--method", "closed-form", "--json", str(out), "--quiet")
    assert p.returncode == 0, p.stderr
    warn = [line for line in p.stderr.splitlines() if line.startswith("viscoimpact: warning")]
    assert len(warn) == 1 and "E''" in warn[0] and "similarity" in warn[0]
    assert json.loads(out.read_text())["converged"] is True


def test_fit_bad_input_exit_2_one_line(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("radius_m,mass_kg,v_normal_mps,v_tangential_mps,restitution\n0.01,x,1,1,0.7\n")
    p = run_cli("fit", str(bad))
    assert p.returncode == 2
    assert "Traceback" not in p.stderr
    err = [l for l in p.stderr.splitlines() if l.startswith("viscoimpact: error")]
    assert len(err) == 1 and "row 2" in err[0] and "mass_kg" in err[0]
    p = run_cli("fit", str(tmp_path / "missing.csv"))
    assert p.returncode == 2 and "Traceback" not in p.stderr


@pytest.mark.slow
def test_fit_not_converged_exit_3():
    p = run_cli(
        "fit",
        "data/impacts.csv",
        "--method",
        "closed-form",
        "--optimizer",
        "lbfgs",
        "--max-steps",
        "2",
        "--quiet",
    )
    assert p.returncode == 3, (p.returncode, p.stderr)
    assert "not converged" in p.stdout


def test_fit_refuses_to_overwrite_input(tmp_path):
    src = (ROOT / "data" / "paper_example.csv").read_text()
    f = tmp_path / "in.csv"
    f.write_text(src)
    p = run_cli("fit", str(f), "--json", str(f))
    assert p.returncode == 2 and f.read_text() == src


def test_fit_unknown_method_is_exit_2():
    p = run_cli("fit", "data/paper_example.csv", "--method", "exact", "--quiet")
    assert p.returncode == 2 and "Traceback" not in p.stderr and "--method must be" in p.stderr


def test_fit_unknown_optimizer_is_exit_2():
    p = run_cli("fit", "data/paper_example.csv", "--optimizer", "adam", "--quiet")
    assert p.returncode == 2 and "Traceback" not in p.stderr and "--optimizer must be" in p.stderr


def test_fit_optimistix_without_the_package_is_exit_2_with_the_pip_command(monkeypatch, capsys):
    import sys

    from helpers import cli_in_process

    # as if the [optimistix] extra were not installed
    monkeypatch.setitem(sys.modules, "optimistix", None)
    rc, _, err = cli_in_process(
        monkeypatch, capsys, "fit", "data/paper_example.csv", "--optimizer", "optimistix", "--quiet"
    )
    assert rc == 2 and "pip install 'viscoimpact-jax[optimistix]'" in err
